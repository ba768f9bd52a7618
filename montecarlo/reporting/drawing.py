"""What the plots draw into one axes: the top-down scene (static obstacles over their margins, the
reference, plans with their p-ellipses, moving obstacles' predictions, equal-aspect limits) and the
per-step panels of the paper figures (speed, constraint function).

Shared by `montecarlo.reporting.figures` (Fig. 2-5), `montecarlo.reporting.planning` (``cilqg plan
--plot``) and the report's trajectory fan (`draw_obstacles`).  matplotlib is imported inside the
functions.
"""
import numpy as np

from cilqg.geometry import ellipse_points, grown_polygon
from cilqg.problem import state_margins

from .style import (MARGIN_COLOR, MOVING_COLOR, OBSTACLE_COLOR, REFERENCE_COLOR, VIOLATED_BAND_COLOR,
                    method_color, method_label, method_zorder)


# ============================================================================ geometry
def every(n, stride):
    """``0, stride, 2 stride, ..., n`` (always including ``n``)."""
    ks = list(range(0, n + 1, stride))
    if ks[-1] != n:
        ks.append(n)
    return ks


def constraint_function(problem, states, cov):
    """``(N,)``: for ``k = 1..N`` the largest obstacle chance-constraint value (-inf without obstacles)."""
    sm = state_margins(problem, states, cov)[1:, :-1]  # drop step 0 and the (hard) speed bound
    if sm.shape[1] == 0:
        return np.full(sm.shape[0], -np.inf)
    return sm.max(axis=1)


def headings(points):
    """Headings of a polyline of positions ``(n, 2)`` from finite differences."""
    d = np.gradient(points, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def grown_obstacles(polygons, margins):
    """Each static obstacle grown by its safety margin ``eta`` (a Minkowski sum with a disc): the region
    its constraint keeps the vehicle's reference point out of; a list of ``(n_i, 2)`` vertex arrays."""
    return [grown_polygon(poly, float(eta)) for poly, eta in zip(polygons, margins)]


def obstacle_bbox(polygons, margins):
    """``(lo (2,), hi (2,))``: the bounding box of the obstacles grown by their margins."""
    g = np.vstack(grown_obstacles(polygons, margins))
    return g.min(axis=0), g.max(axis=0)


def zoom_box(points, xlim):
    """y-range of ``points`` whose x lies in ``xlim``."""
    sel = points[(points[:, 0] >= xlim[0]) & (points[:, 0] <= xlim[1])]
    return (sel[:, 1].min(), sel[:, 1].max()) if sel.size else (points[:, 1].min(), points[:, 1].max())


def ellipse_polys(states, cov, steps, r2):
    """The ``r2``-ellipses of the position marginals ``cov[k, :2, :2]`` around ``states[k, :2]``."""
    return [ellipse_points(states[k, :2], cov[k, :2, :2], r2) for k in steps]


# ============================================================================ the top-down scene
def draw_obstacles(ax, polygons, margins, legend=None):
    """Static obstacles (dark red) over their safety margins (light red); legend entries are appended
    to ``legend`` when given.  Returns the grown polygons (what the axis limits must hold)."""
    from matplotlib.patches import Patch, Polygon
    grown = grown_obstacles(polygons, margins)
    for poly, g in zip(polygons, grown):
        ax.add_patch(Polygon(g, closed=True, fc=MARGIN_COLOR, ec="none", zorder=1))
        ax.add_patch(Polygon(np.asarray(poly), closed=True, fc=OBSTACLE_COLOR, ec="none", zorder=2))
    if legend is not None and grown:
        legend.append(Patch(fc=OBSTACLE_COLOR, label="static obstacle"))
        legend.append(Patch(fc=MARGIN_COLOR, label=r"safety margin $\eta$"))
    return grown


def reference_points(scenario, problem, extra=15.0):
    """Points of the reference path from ``extra`` metres behind the start to ``extra`` beyond the
    horizon's reach (the problem's reference points without a scenario)."""
    if scenario is None:
        return problem.ref[:, :2]
    s0 = scenario.reference.project(problem.x0[:2])
    s1 = s0 + scenario.ref_speed * scenario.dt * scenario.horizon + extra
    pos, _ = scenario.reference.sample(np.linspace(s0 - extra, s1, 400))
    return pos


def draw_reference(ax, scenario, problem, legend=None):
    """The reference path, dashed grey (`reference_points`)."""
    from matplotlib.lines import Line2D
    ref = reference_points(scenario, problem)
    ax.plot(ref[:, 0], ref[:, 1], ls="--", color=REFERENCE_COLOR, lw=1.1, zorder=2.5)
    if legend is not None:
        legend.append(Line2D([], [], ls="--", color=REFERENCE_COLOR, lw=1.1, label="reference"))


def draw_plan(ax, method, states, cov, steps, r2, legend=None, label=None, fill=0.10, lw=0.9,
              line=True, color=None, zorder=None):
    """One method: its planned mean positions and p-ellipses at ``steps``; returns the drawn points."""
    from matplotlib.collections import PolyCollection
    from matplotlib.colors import to_rgba
    from matplotlib.lines import Line2D
    color = color or method_color(method)
    z = method_zorder(method) if zorder is None else zorder
    polys = ellipse_polys(states, cov, steps, r2)
    ax.add_collection(PolyCollection(polys, facecolors=[to_rgba(color, fill)], edgecolors=[to_rgba(color, 0.9)],
                                     linewidths=lw, zorder=z))
    if line:
        ax.plot(states[:, 0], states[:, 1], color=color, lw=1.6, zorder=z + 0.5)
        ax.plot(states[0, 0], states[0, 1], "o", color=color, ms=4, zorder=z + 0.5)
    if legend is not None:
        legend.append(Line2D([], [], color=color, lw=1.6, label=label or method_label(method)))
    return np.vstack(polys + [states[:, :2]])


def draw_moving(ax, problem, steps, r2, legend=None, margin_steps=(), cmap_name="Reds", marks=()):
    """Moving obstacles: predicted means, p-ellipses of their own covariance (light -> dark with ``k``),
    margin circles at ``margin_steps`` and step labels at ``marks`` (above the marks of obstacles 0,
    2, ..., below those of 1, 3, ...: two obstacles' labels of nearby marks do not overlap); returns
    the drawn points (the circles' extremes among them)."""
    from matplotlib import colormaps
    from matplotlib.collections import PolyCollection
    from matplotlib.colors import to_rgba
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle
    cmap = colormaps[cmap_name]
    N = problem.horizon
    pts = []
    for j in range(problem.mov_mean.shape[0]):
        mean, cov, eta = problem.mov_mean[j], problem.mov_cov[j], float(problem.mov_margin[j])
        ax.plot(mean[:, 0], mean[:, 1], ls="-", color=MOVING_COLOR, lw=1.0, alpha=0.8, zorder=2.6)
        polys = ellipse_polys(mean, cov, steps, r2)
        cols = [cmap(0.35 + 0.6 * k / max(N, 1)) for k in steps]
        ax.add_collection(PolyCollection(polys, facecolors=[to_rgba(c, 0.10) for c in cols], edgecolors=cols,
                                         linewidths=0.8, zorder=2.7))
        for k in margin_steps:
            ax.add_patch(Circle(mean[k], eta, fill=False, ec=MOVING_COLOR, ls=(0, (2, 2)), lw=0.8, zorder=2.7))
            pts.append(mean[k] + eta * np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]))
        above = j % 2 == 0
        for k in marks:
            ax.plot(*mean[k], "s", color=cmap(0.35 + 0.6 * k / max(N, 1)), mec="k", mew=0.5, ms=4.5, zorder=7)
            ax.annotate(f"{k}", mean[k], xytext=(0, 6 if above else -6), textcoords="offset points", ha="center",
                        va="bottom" if above else "top", fontsize=7.5, color=MOVING_COLOR, zorder=7)
        pts.extend(polys)
        pts.append(mean)
    if legend is not None and problem.mov_mean.shape[0]:
        legend.append(Line2D([], [], color=MOVING_COLOR, lw=1.0, marker="o", mfc="none", ms=6,
                             label="obstacle prediction, p-ellipses"))
        if len(margin_steps):
            legend.append(Line2D([], [], color=MOVING_COLOR, lw=0.8, ls=(0, (2, 2)), label=r"its margin $\eta$"))
    return np.vstack(pts) if pts else np.zeros((0, 2))


def set_limits(ax, points, pad=1.5, xlim=None, ylim=None):
    """Equal-aspect limits around the finite ``points`` (plus ``pad``), unless given."""
    pts = np.asarray(points, float)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if xlim is None:
        xlim = (pts[:, 0].min() - pad, pts[:, 0].max() + pad)
    if ylim is None:
        ylim = (pts[:, 1].min() - pad, pts[:, 1].max() + pad)
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal", adjustable="box")


def topdown_labels(ax, title):
    """Title and x/y labels [m] of a top-down panel."""
    ax.set_title(title)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


# ============================================================================ per-step panels
def plot_speed(ax, problem, plans, methods, title, ref_speed=None):
    """The planned speed ``v_k`` of each method against the reference speed."""
    from matplotlib.lines import Line2D
    k = np.arange(problem.horizon + 1)
    handles = []
    for m in methods:
        ax.plot(k, plans[m].states[:, 2], color=method_color(m), lw=1.6, zorder=method_zorder(m))
        handles.append(Line2D([], [], color=method_color(m), lw=1.6, label=method_label(m)))
    v_ref = float(problem.ref[0, 2]) if ref_speed is None else ref_speed
    ax.axhline(v_ref, ls="--", color=REFERENCE_COLOR, lw=1.0, zorder=1)
    handles.append(Line2D([], [], ls="--", color=REFERENCE_COLOR, lw=1.0, label="reference speed"))
    lo = min(float(plans[m].states[:, 2].min()) for m in methods)
    hi = max(max(float(plans[m].states[:, 2].max()) for m in methods), v_ref)
    span = max(hi - lo, 0.5)
    ax.set_ylim(max(0.0, lo - 0.15 * span) if lo >= 0 else lo - 0.15 * span, hi + 0.25 * span)
    ax.set_xlim(0, problem.horizon)
    ax.set_title(title)
    ax.set_xlabel(f"step k  (T = {problem.dt:g} s)")
    ax.set_ylabel(r"speed $v_k$ [m/s]")
    ax.legend(handles=handles, loc="best")


#: The fewest steps of each curve that a constraint-function panel shows (`plot_constraint`).
SHOWN_STEPS = 4


def plot_constraint(ax, problem, series, title, floor=-5.0):
    """``series``: list of (label, values (N,), colour, linestyle, zorder); values below ``floor`` are
    clipped, the floor lowered where a curve would show fewer than `SHOWN_STEPS` steps above it (each
    curve's maximum, which its legend entry prints, is then on the panel with the steps around it)."""
    from matplotlib.lines import Line2D
    k = np.arange(1, problem.horizon + 1)
    tops = [float(np.sort(v[np.isfinite(v)])[::-1][:SHOWN_STEPS][-1]) for _, v, _, _, _ in series
            if np.isfinite(v).any()]
    if tops:
        floor = min(floor, min(tops) - 0.25)
    handles = []
    hi = 0.0
    lo = 0.0
    for label, vals, color, ls, z in series:
        lw = 1.6 if ls == "-" else 1.3
        ax.plot(k, vals, color=color, ls=ls, lw=lw, zorder=z)
        finite = vals[np.isfinite(vals)]
        if finite.size:
            label = f"{label}  {finite.max():+.3f}"
            hi, lo = max(hi, float(finite.max())), min(lo, float(finite.min()))
        handles.append(Line2D([], [], color=color, ls=ls, lw=lw, label=label))
    top = hi + 0.15 * max(hi - max(lo, floor), 1.0)
    bottom = max(lo, floor) - 0.05 * (top - max(lo, floor))
    ax.axhspan(0.0, top + 1e3 * (top - bottom), color=VIOLATED_BAND_COLOR, zorder=0)
    ax.axhline(0.0, color="k", lw=1.0, zorder=1)
    ax.set_ylim(bottom, top)
    ax.set_xlim(0, problem.horizon)
    ax.set_title(title)
    ax.set_xlabel(f"step k  (T = {problem.dt:g} s)")
    ax.set_ylabel(r"max$_i$ $g_i + \Phi^{-1}(p)\sqrt{\nabla g_i \Sigma_k \nabla g_i^{\top}}$ [m]")
    kw = {"title": "max over k [m]", "title_fontsize": 8, "fontsize": 8}
    ax.legend(handles=handles, loc="best", **kw)  # replaced by a placement that fits the final layout
    ax._place_legend = lambda: _place_constraint_legend(ax, [v for _, v, _, _, _ in series], handles, kw)
    _place_constraint_legend(ax, [v for _, v, _, _, _ in series], handles, kw)


def _place_constraint_legend(ax, values, handles, kw):
    """Put the legend of a constraint-function panel into a corner no curve passes through.

    A lower corner if one is free; else an upper corner (in the violated band), raising the top of the
    axis as far as needed for the legend to clear the curves below it.
    """
    renderer = ax.figure.canvas.get_renderer()
    leg = ax.legend(handles=handles, loc="upper left", **kw)
    lb, ab = leg.get_window_extent(renderer), ax.get_window_extent(renderer)
    w, h = lb.width / ab.width + 0.03, lb.height / ab.height + 0.04
    bottom, top = ax.get_ylim()
    span = top - bottom
    x0, x1 = ax.get_xlim()
    k = np.arange(1, len(values[0]) + 1)
    vals = np.vstack([np.where(np.isfinite(v), v, bottom - 1.0) for v in values])
    choices = []
    for side in ("left", "right"):
        lo_k, hi_k = (x0, x0 + w * (x1 - x0)) if side == "left" else (x1 - w * (x1 - x0), x1)
        sel = (k >= lo_k - 1.0) & (k <= hi_k + 1.0)  # one step more: the segments into the corner
        v = vals[:, sel]
        if not np.any((v >= bottom) & (v <= bottom + h * span)):
            choices.append((0, top, f"lower {side}"))
        m = float(v.max()) if v.size else bottom
        need = (m - h * bottom) / (1.0 - h) + 0.02 * span if h < 0.95 else np.inf
        choices.append((1, max(top, need), f"upper {side}"))
    rank, new_top, loc = min(choices, key=lambda c: (c[0], c[1]))
    if new_top > top + 1.5 * span:
        loc, new_top = "best", top
    ax.set_ylim(bottom, new_top)
    leg.remove()
    anchor = (0.0, 0.0, 1.0, 1.0) if loc == "best" else (0.005, 0.01, 0.99, 0.98)
    ax.legend(handles=handles, loc=loc, bbox_to_anchor=anchor, **kw)
    for t in list(ax.texts):
        if getattr(t, "_violated_label", False):
            t.remove()
    right = not loc.endswith("right")
    t = ax.text(0.99 if right else 0.01, 0.985, "violated (> 0)", transform=ax.transAxes, fontsize=7.5,
                color="#a93226", ha="right" if right else "left", va="top")
    t._violated_label = True

