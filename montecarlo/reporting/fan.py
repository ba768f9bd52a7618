"""The report's trajectory fan: the true closed-loop paths (x, y) of the episodes over the scenario's
obstacles and reference, one panel per method, the episodes that violate a state constraint in red on
top (`fan_figure`, `plot_fan`).  matplotlib is imported inside the function."""
import numpy as np

from .derived import fan_selection
from .drawing import draw_obstacles, grown_obstacles
from .plots import DPI
from .style import OBSTACLE_COLOR, RC, REFERENCE_COLOR, VIOLATION_COLOR, pyplot, save_png

__all__ = ["plot_fan", "fan_figure", "spaced_labels", "MAX_FAN_PATHS"]

MAX_FAN_PATHS = 300          # paths drawn per method


def plot_fan(data, scenario, path, max_paths=MAX_FAN_PATHS, seed=0):
    """`fan_figure` written to ``path`` as a PNG; returns ``path``."""
    return save_png(fan_figure(data, scenario, max_paths, seed), path, DPI)


def fan_figure(data, scenario, max_paths=MAX_FAN_PATHS, seed=0):
    """The fan: per method up to ``max_paths`` true paths (every violating episode first, the rest a
    uniform sample drawn with ``seed``) over the stored scenario's obstacles, shown whole with their
    margins, the moving obstacles' mean paths and the reference (none of them when ``scenario`` is None)."""
    plt = pyplot()
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D
    from matplotlib.patheffects import withStroke
    halo = withStroke(linewidth=2.0, foreground="white")
    rng = np.random.default_rng(seed)
    sel = {md.name: fan_selection(md, max_paths, rng) for md in data}
    pts = []
    for md in data:
        bad, good = sel[md.name]
        for e in bad + good:
            xy = md.a["true_state"][e][md.a["valid"][e]][:, :2]
            pts.append(xy)
    if scenario is not None:
        pts += grown_obstacles([ob.vertices for ob in scenario.obstacles], [ob.margin for ob in scenario.obstacles])
        for mo in scenario.moving_obstacles:
            mp, _ = mo.nominal(np.linspace(0.0, scenario.dt * max(1, scenario.episode_steps), 50))
            pts.append(mp)
    allpts = np.concatenate(pts) if pts else np.zeros((0, 2))
    if scenario is not None and allpts.size == 0:
        allpts = np.asarray(scenario.initial_mean[:2], float)[None]
    if allpts.size == 0:
        allpts = np.zeros((1, 2))
    lo, hi = allpts.min(axis=0), allpts.max(axis=0)
    ext = hi - lo
    pad = np.maximum(2.5, 0.04 * ext)
    lo, hi = lo - pad, hi + pad
    ext = hi - lo
    wide = ext[0] > 2.0 * ext[1]
    panel_w = 10.0 if wide else 5.8
    true_h = panel_w * ext[1] / ext[0]
    panel_h = float(np.clip(true_h, 2.4, 7.0))
    stretched = true_h < 2.4 * 0.999
    cols = 1 if (len(data) == 1 or wide) else 2
    rows = int(np.ceil(len(data) / cols))
    with plt.rc_context(RC):
        size = (panel_w * cols + (3.0 if wide else 0.0), (panel_h + 0.9) * rows + 0.9)
        fig, axes = plt.subplots(rows, cols, figsize=size, squeeze=False,
                                 layout="constrained")
        flat = list(axes.ravel())
        for ax in flat[len(data):]:
            ax.set_visible(False)
        ref = None
        time_labels = []   # per moving obstacle and panel: its squares' time labels, in time order
        if scenario is not None:
            s_lo = min(scenario.reference.project(q) for q in (lo, hi, [lo[0], hi[1]], [hi[0], lo[1]]))
            s_hi = max(scenario.reference.project(q) for q in (lo, hi, [lo[0], hi[1]], [hi[0], lo[1]]))
            ref, _ = scenario.reference.sample(np.linspace(s_lo - 5.0, s_hi + 5.0, 600))
        for md, ax in zip(data, flat):
            handles = []
            if scenario is not None:
                draw_obstacles(ax, [ob.vertices for ob in scenario.obstacles],
                               [ob.margin for ob in scenario.obstacles], handles)
                t_end = scenario.dt * max(1, scenario.episode_steps)
                for mo in scenario.moving_obstacles:
                    mp, _ = mo.nominal(np.linspace(0.0, t_end, 200))
                    ax.plot(mp[:, 0], mp[:, 1], color=OBSTACLE_COLOR, lw=1.8, ls="-.", zorder=2.2)
                    tm = np.arange(0.0, t_end + 1e-9, 2.0)
                    mk, _ = mo.nominal(tm)
                    ax.plot(mk[:, 0], mk[:, 1], "s", color=OBSTACLE_COLOR, ms=4, zorder=2.3)
                    time_labels.append([ax.annotate(f"{tt:g} s", q, xytext=(0, 5), textcoords="offset points",
                                                    ha="center", fontsize=7, color=OBSTACLE_COLOR, zorder=6,
                                                    path_effects=[halo])   # readable over the paths
                                        for tt, q in zip(tm, mk)])
                if scenario.moving_obstacles:
                    handles.append(Line2D([], [], color=OBSTACLE_COLOR, lw=1.8, ls="-.", marker="s", ms=4,
                                          label="moving obstacle: mean path\n(squares: its position at t)"))
                ax.plot(ref[:, 0], ref[:, 1], ls="--", color=REFERENCE_COLOR, lw=1.1, zorder=2.5)
                handles.append(Line2D([], [], ls="--", color=REFERENCE_COLOR, lw=1.1, label="reference"))
            bad, good = sel[md.name]
            segs_good = [md.a["true_state"][e][md.a["valid"][e]][:, :2] for e in good]
            segs_bad = [md.a["true_state"][e][md.a["valid"][e]][:, :2] for e in bad]
            alpha = float(np.clip(25.0 / max(1, len(good)), 0.18, 0.7))
            ax.add_collection(LineCollection(segs_good, colors=md.color, linewidths=0.8, alpha=alpha, zorder=3))
            alpha = float(np.clip(25.0 / max(1, len(bad)), 0.3, 0.8))
            ax.add_collection(LineCollection(segs_bad, colors=VIOLATION_COLOR, linewidths=0.9, alpha=alpha, zorder=5))
            vxy = [md.a["true_state"][e][md.a["valid"][e] & md.a["state_viol"][e].any(axis=1)][:, :2] for e in bad]
            if vxy:
                vxy = np.concatenate(vxy)
                ax.plot(vxy[:, 0], vxy[:, 1], "o", color="#7b0000", ms=2.2, mew=0, zorder=5.5)
            n_ok = int(md.ok.sum())
            n_viol = int(md.a["state_viol"][md.ok].any(axis=(1, 2)).sum())
            handles.append(Line2D([], [], color=md.color, lw=1.0,
                                  label=f"episode without violation ({len(good)} drawn)"))
            handles.append(Line2D([], [], color=VIOLATION_COLOR, lw=1.4,
                                  label=f"episode with a violation ({len(bad)} drawn of {n_viol})"))
            if n_viol:
                handles.append(Line2D([], [], color="#7b0000", marker="o", ls="", ms=3, mew=0,
                                      label="step with a violation"))
            col = md.a["collision"] & md.a["valid"]
            hit = [e for e in bad + good if col[e].any()]
            if hit:
                cxy = np.array([md.a["true_state"][e][np.argmax(col[e])][:2] for e in hit])
                ax.plot(cxy[:, 0], cxy[:, 1], "kx", ms=4.5, mew=1.0, zorder=6)
                handles.append(Line2D([], [], color="k", marker="x", ls="", ms=4.5, mew=1.0,
                                      label=f"first collision of the footprint ({len(hit)} drawn)"))
            if scenario is not None:
                x0 = np.asarray(scenario.initial_mean[:2])
                ax.plot(*x0, marker="o", color="k", ms=4, zorder=6)
                handles.append(Line2D([], [], color="k", marker="o", ls="", ms=4,
                                      label="initial mean position (the paths start at step 1)"))
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
            if not stretched:
                ax.set_aspect("equal", adjustable="box")
            drawn = len(bad) + len(good)
            ax.set_title(f"{md.label}: {drawn} of {n_ok} episodes drawn, {n_viol} violate a state constraint")
            ax.set_xlabel("x [m]")
            ax.set_ylabel("y [m]" + ("  (axes not to scale)" if stretched else ""))
            if wide:   # legend beside the long, flat panel
                ax.legend(handles=handles, loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=7.5)
            else:
                ax.legend(handles=handles, loc="best", fontsize=7)
        fig.suptitle("True closed-loop paths (x, y) of the episodes over the obstacles")
        if time_labels:   # where the panel is laid out, a slow obstacle's labels would lie on each other
            fig.draw_without_rendering()
            for group in time_labels:
                keep = set(spaced_labels([t.get_window_extent() for t in group]))
                for i, t in enumerate(group):
                    if i not in keep:
                        t.remove()
        return fig


def spaced_labels(boxes):
    """Indices of the labels to keep of those whose display ``boxes`` (matplotlib ``Bbox``) are given in
    order: each that overlaps none of those kept before it."""
    keep = []
    for i, b in enumerate(boxes):
        if not any(b.overlaps(boxes[j]) for j in keep):
            keep.append(i)
    return keep


