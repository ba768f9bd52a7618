"""The look shared by every plot of the project (`cilqg figures`, `cilqg plan --plot`, `cilqg report`).

One matplotlib rc style (`RC`), one colour per method (`method_color`; CILQG drawn on top,
`method_zorder`), the methods' display names (`method_label`, from `cilqg.problem.METHODS`), the
colours of the scene (obstacles, their margins, the reference...), the lazily imported pyplot with
the non-interactive backend (`pyplot`) and the one way a figure reaches the disk (`save_png`:
atomic, the figure closed afterwards).  matplotlib is imported inside the functions only.
"""
import hashlib

from cilqg.problem import METHODS

from ..files import atomic_write

__all__ = ["RC", "METHOD_COLORS", "method_color", "method_zorder", "method_label", "pyplot", "save_png",
           "OBSTACLE_COLOR", "MARGIN_COLOR", "REFERENCE_COLOR", "MOVING_COLOR", "VIOLATION_COLOR",
           "VIOLATED_BAND_COLOR", "TARGET_COLOR"]

#: The rc parameters every plot is drawn under (``with pyplot().rc_context(RC):``).
RC = {
    "font.size": 10, "axes.titlesize": 11, "axes.labelsize": 10, "legend.fontsize": 8.5,
    "xtick.labelsize": 9, "ytick.labelsize": 9, "figure.titlesize": 12.5, "axes.grid": True,
    "grid.alpha": 0.3, "grid.linewidth": 0.6, "legend.framealpha": 0.92,
}

#: One colour per method, the same in every plot.
METHOD_COLORS = {"cilqg": "#1f77b4", "gbsp": "#2ca02c", "cilqr": "#ff7f0e", "open-cilqg": "#9467bd",
                 "cilqg-cl": "#17becf"}
#: Drawing order of the methods where they overlap: the closed-loop CILQG variants on top.
_METHOD_ZORDER = {"cilqg-cl": 7, "cilqg": 6, "gbsp": 5, "cilqr": 4, "open-cilqg": 3}
_EXTRA_COLORS = ("#8c564b", "#e377c2", "#bcbd22", "#7f7f7f")

OBSTACLE_COLOR = "#8b1a1a"        # static obstacles (filled)
MARGIN_COLOR = "#f5b7b1"          # their safety margin eta (the polygon grown by eta)
REFERENCE_COLOR = "0.5"           # the reference path and speed (dashed)
MOVING_COLOR = "#7b241c"          # moving obstacles and their predictions
VIOLATION_COLOR = "#d62728"       # episodes and bounds that violate
VIOLATED_BAND_COLOR = "#fdecea"   # background of the violated (> 0) band of a constraint axis
TARGET_COLOR = "#c0392b"          # the target violation rate 1 - p


def method_label(name):
    """The display name of a method (``METHODS[name].label``), else the name itself."""
    m = METHODS.get(name)
    return m.label if m is not None and m.label else str(name)


def method_color(name):
    """The method's colour; an unknown name gets a stable one of a few spare colours."""
    if name in METHOD_COLORS:
        return METHOD_COLORS[name]
    return _EXTRA_COLORS[int(hashlib.sha256(str(name).encode()).hexdigest(), 16) % len(_EXTRA_COLORS)]


def method_zorder(name):
    """The method's drawing order (higher on top; unknown methods at the bottom)."""
    return _METHOD_ZORDER.get(name, 3)


def pyplot():
    """``matplotlib.pyplot`` with the non-interactive Agg backend (imported on first use)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def save_png(fig, path, dpi):
    """Write ``fig`` as a PNG at ``path`` atomically (`montecarlo.files.atomic_write`) and close it,
    also when the save fails; returns ``path``.  The picture is cut to what is drawn, labels and
    legends beside the axes included (``bbox_inches="tight"``: a layout engine cannot always fit them
    around axes of a fixed aspect, and cut the fan plot's y label and legend)."""
    import matplotlib.pyplot as plt
    try:
        with atomic_write(path, "wb") as fh:
            fig.savefig(fh, format="png", dpi=dpi, bbox_inches="tight", pad_inches=0.08)
    finally:
        plt.close(fig)
    return path
