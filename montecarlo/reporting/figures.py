"""``cilqg figures``: the paper's Fig. 2-5 for the built-in scenarios.

Every scenario is solved once from its initial belief with every method of `cilqg.problem.METHODS`.
The drawings follow Sec. V of the paper:

* dark red: static obstacles; light red: their safety margin ``eta`` (the polygon grown by a disc of
  radius ``eta``, a Minkowski sum);
* dashed grey: the reference path;
* per method a line (the planned mean positions) and p-confidence ellipses of the 2-D position
  marginal of the belief along the plan, ``{x: (x - mean)^T Sigma^-1 (x - mean) <= chi2_2^-1(p)}``
  (notes N12).  The belief is the closed-loop one (Algorithm 2, `closed_loop_covariance`) for
  every method, except Open CILQG in Fig. 3, which shows its own open-loop covariance ``plan.cov``;
* "constraint function": for each step ``k = 1..N`` the largest obstacle chance-constraint value
  ``g + Phi^-1(p) sqrt(dg Sigma dg^T)`` (`state_margins` without the speed bound), ``<= 0`` where all
  of them hold as planned; with the closed-loop belief, except in Fig. 3, where Open CILQG is shown
  with its own covariance (solid) and with the closed-loop one (dotted).  The axis is cut at -5 m.

Each ellipse is the 2-D p-region (radius ``sqrt(chi2_2^-1(p))`` = 2.80 standard deviations at
p = 0.98) while each constraint is tightened by ``Phi^-1(p)`` = 2.05 standard deviations along its own
gradient, so the ellipse of a plan that satisfies every chance constraint may still reach into a
margin; the figures with static obstacles say so in a footnote.

Figures (only those whose scenario is selected with ``--scenarios``):

=========================  ==============  ====================================================
``fig2_two_static.png``    two-static      CILQG, GBSP, CILQR: ellipses (full view, zoom on the
                                           gap), speed ``v_k``, constraint function
``fig3_open_closed.png``   two-static      CILQG vs Open CILQG: ellipses, speed, constraint function
``fig4_curved_static.png`` curved-static   CILQG, GBSP, CILQR: ellipses (full view, zoom on the
                                           obstacle), curvature ``kappa_k = tan(delta_k)/L``
                                           against its bound and the tightened bound, constraint
                                           function
``fig5_dynamic.png``       dynamic         all methods and the moving obstacle's prediction
                                           (time-matched snapshots), speed, constraint function
=========================  ==============  ====================================================

``figures.json`` beside them: ``{"p": {scenario: p}, "figures": [file, ...], "results": {scenario:
{method: {...}}}}`` where each result holds ``status``, ``solve_ms`` (one solve, after a discarded
warm-up solve that loads the compiled kernels), ``chance_margin`` and
``control_margin`` (`plan_margins`: ``<= 0`` means every chance constraint holds as planned, with the
closed-loop belief), ``min_speed`` and ``final_speed`` [m/s], ``cost``, ``outer_iterations``,
``inner_iterations`` and ``final_position`` [m].

Every top-down panel shows each static obstacle whole, with its margin, except the panels titled
"zoom", which show a detail of the figure's full view.  All files are written to a temporary name in
the target folder and renamed (`montecarlo.files.atomic_write`), so an interrupted run leaves no
half-written PNG.  The drawing helpers are in `montecarlo.reporting.drawing` and
`montecarlo.reporting.layout`, the look in `montecarlo.reporting.style`.
"""
import json
import os

import numpy as np

from cilqg.geometry import confidence_radius2, ellipse_points, oriented_box
from cilqg.model import curvature
from cilqg.problem import METHODS, closed_loop_covariance, inverse_normal, plan_margins, solve
from scenarios.loader import load

from ..files import atomic_write
from ..warmup import warm_up
from .drawing import (constraint_function, draw_moving, draw_obstacles, draw_plan, draw_reference, every,
                      grown_obstacles, headings, obstacle_bbox, plot_constraint, plot_speed, set_limits,
                      topdown_labels, zoom_box)
from .layout import fit_rows, gs_figure
from .style import (MOVING_COLOR, RC, REFERENCE_COLOR, VIOLATION_COLOR, method_color, method_label, method_zorder,
                    pyplot, save_png)

__all__ = ["FIGURES", "DEFAULT_OUT", "Solved", "solve_scenario", "build_figure", "write_figure", "write_figures"]

DEFAULT_OUT = os.path.join("logs", "figures")
DPI = 150

# (file, scenario, builder name): the paper's figures for our scenarios
FIGURES = (
    ("fig2_two_static.png", "two-static", "_fig2"),
    ("fig3_open_closed.png", "two-static", "_fig3"),
    ("fig4_curved_static.png", "curved-static", "_fig4"),
    ("fig5_dynamic.png", "dynamic", "_fig5"),
)


# ============================================================================ solving
class Solved:
    """One scenario solved from its initial belief with every method."""

    def __init__(self, scenario, problem, plans, closed, summary):
        self.scenario, self.problem, self.plans, self.closed, self.summary = scenario, problem, plans, closed, summary


def solve_scenario(scenario, methods=None):
    """`Solved`: the scenario solved from its initial belief with each method (default: all), the
    closed-loop belief along each plan and the per-method summary of ``figures.json``."""
    methods = list(methods or METHODS)
    problem = scenario.problem()
    plans, closed, summary = {}, {}, {}
    for m in methods:
        plan = solve(problem, m)
        plans[m] = plan
        closed[m] = closed_loop_covariance(problem, plan.states, plan.controls)
        chance, control = plan_margins(problem, plan)
        v = plan.states[:, 2]
        summary[m] = {
            "status": plan.status, "solve_ms": round(float(plan.solve_ms), 3),
            "chance_margin": float(chance), "control_margin": float(control),
            "min_speed": float(v.min()), "final_speed": float(v[-1]), "cost": float(plan.cost),
            "outer_iterations": plan.outer_iterations, "inner_iterations": plan.inner_iterations,
            "final_position": [float(plan.states[-1, 0]), float(plan.states[-1, 1])],
        }
    return Solved(scenario, problem, plans, closed, summary)


# ============================================================================ shared by the figures
def _ellipse_note(p):
    """The footnote of the figures with static obstacles: ellipse radius vs constraint tightening."""
    return (f"Ellipses: the p-region of the 2-D position belief, Mahalanobis radius √χ²₂⁻¹(p) = "
            f"{np.sqrt(confidence_radius2(p)):.2f}. Each obstacle constraint is tightened by Φ⁻¹(p) = "
            f"{inverse_normal(p):.2f} standard deviations along its own gradient only, so the ellipse of a plan that "
            f"satisfies every chance constraint can still reach into the light red margin.")


def _scene(points, problem):
    """``points`` and the vertices of every static obstacle grown by its margin: what a full top-down
    view must hold."""
    return np.vstack([points] + grown_obstacles(problem.polygons, problem.poly_margin))


def _topdown_panel(ax, solved, methods, stride, covs=None, labels=None, fill=0.10, legend=None):
    """Static obstacles, reference and the methods' plans with ellipses; returns the drawn points."""
    pb, sc = solved.problem, solved.scenario
    r2 = confidence_radius2(pb.p)
    covs, labels = covs or {}, labels or {}
    draw_obstacles(ax, pb.polygons, pb.poly_margin, legend)
    draw_reference(ax, sc, pb, legend)
    return np.vstack([draw_plan(ax, m, solved.plans[m].states, covs.get(m, solved.closed[m]),
                                 every(pb.horizon, stride), r2, legend, label=labels.get(m), fill=fill)
                      for m in methods])


def _constraint_series(solved, methods, covs=None):
    """`plot_constraint` series of ``methods`` (closed-loop belief unless ``covs`` gives another)."""
    covs = covs or {}
    out = []
    for m in methods:
        color, zo = method_color(m), method_zorder(m)
        cov = covs.get(m, solved.closed[m])
        out.append((method_label(m), constraint_function(solved.problem, solved.plans[m].states, cov), color, "-",
                    zo))
    return out


# ============================================================================ the figures
def _fig2(plt, solved):
    """Two static obstacles: CILQG, GBSP, CILQR."""
    methods = [m for m in ("cilqg", "gbsp", "cilqr") if m in solved.plans]
    pb, sc = solved.problem, solved.scenario
    fig, gs = gs_figure(plt, (11, 10), [1.0, 1.0, 1.0], ncols=2)
    ax_a = fig.add_subplot(gs[0, :])
    ax_b = fig.add_subplot(gs[1, :])
    ax_c, ax_d = fig.add_subplot(gs[2, 0]), fig.add_subplot(gs[2, 1])
    lo, hi = obstacle_bbox(pb.polygons, pb.poly_margin)
    legend = []
    pts = _topdown_panel(ax_a, solved, methods, 3, legend=legend)
    set_limits(ax_a, _scene(pts, pb), pad=1.0)
    topdown_labels(ax_a, f"(a) planned paths with p = {pb.p:g} ellipses of the closed-loop belief (every 3 steps)")
    pts = _topdown_panel(ax_b, solved, methods, 2, legend=None)
    xlim = (lo[0] - 7.0, hi[0] + 7.0)
    ylo, yhi = zoom_box(pts, xlim)
    set_limits(ax_b, pts, xlim=xlim, ylim=(ylo - 0.9, yhi + 0.9))
    topdown_labels(ax_b, "(b) zoom on the gap (every 2 steps)")
    plot_speed(ax_c, pb, solved.plans, methods, "(c) speed profile")
    plot_constraint(ax_d, pb, _constraint_series(solved, methods), "(d) constraint function (closed-loop belief)")
    fit_rows(fig, gs, [[ax_a], [ax_b], 3.6], f"Fig. 2  Two static obstacles ({sc.name}, p = {pb.p:g})",
              legend=legend, note=_ellipse_note(pb.p))
    return fig


def _fig3(plt, solved):
    """Closed-loop CILQG vs Open CILQG (with its own open-loop covariance)."""
    methods = [m for m in ("cilqg", "open-cilqg") if m in solved.plans]
    pb, sc = solved.problem, solved.scenario
    own = {"open-cilqg": solved.plans["open-cilqg"].cov} if "open-cilqg" in solved.plans else {}
    labels = {"cilqg": "CILQG (closed-loop \u03a3)", "open-cilqg": "Open CILQG (its open-loop \u03a3)"}
    fig, gs = gs_figure(plt, (11, 8), [1.0, 1.0], ncols=2)
    ax_a = fig.add_subplot(gs[0, :])
    ax_b, ax_c = fig.add_subplot(gs[1, 0]), fig.add_subplot(gs[1, 1])
    legend = []
    pts = _topdown_panel(ax_a, solved, methods, 3, covs=own, labels=labels, fill=0.06, legend=legend)
    set_limits(ax_a, _scene(pts, pb), pad=1.0)
    topdown_labels(ax_a, f"(a) planned paths with p = {pb.p:g} ellipses (every 3 steps)")
    plot_speed(ax_b, pb, solved.plans, methods, "(b) speed profile")
    series = []
    for m in methods:
        color, zo = method_color(m), method_zorder(m)
        cov = own.get(m, solved.closed[m])
        series.append((labels[m].replace("its ", ""), constraint_function(pb, solved.plans[m].states, cov),
                       color, "-", zo))
    if "open-cilqg" in methods:
        color, zo = method_color("open-cilqg"), method_zorder("open-cilqg")
        series.append(("Open CILQG (closed-loop \u03a3)",
                       constraint_function(pb, solved.plans["open-cilqg"].states, solved.closed["open-cilqg"]),
                       color, ":", zo))
    plot_constraint(ax_c, pb, series, "(c) constraint function")
    fit_rows(fig, gs, [[ax_a], 3.6], f"Fig. 3  Closed-loop and open-loop CILQG ({sc.name}, p = {pb.p:g})",
              legend=legend, legend_ncol=5)
    return fig


def _reference_curvature(scenario, problem, h=2.0):
    """Signed curvature of the reference path at the reference points ``k = 0..N-1``: the circle through
    the path points ``h`` metres behind, at and ahead (positions are exact on a polyline, headings are not)."""
    if scenario is None:
        P = problem.ref[:, :2]
        a, b, c = P[:-2], P[1:-1], P[2:]
        pad = True
    else:
        s0 = scenario.reference.project(problem.x0[:2])
        s = s0 + scenario.ref_speed * scenario.dt * np.arange(problem.horizon)
        a, b, c = (scenario.reference.sample(s + d)[0] for d in (-h, 0.0, h))
        pad = False
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    lens = np.hypot(*(b - a).T) * np.hypot(*(c - b).T) * np.hypot(*(c - a).T)
    kappa = 2.0 * cross / np.maximum(lens, 1e-12)
    return np.concatenate([kappa[:1], kappa]) if pad else kappa


def _fig4(plt, solved):
    """Curved reference with one static obstacle: CILQG, GBSP, CILQR; curvature and its bound."""
    from matplotlib.lines import Line2D
    methods = [m for m in ("cilqg", "gbsp", "cilqr") if m in solved.plans]
    pb, sc = solved.problem, solved.scenario
    fig, gs = gs_figure(plt, (11, 10), [1.0, 1.0], ncols=2)
    ax_a, ax_b = fig.add_subplot(gs[0, 0]), fig.add_subplot(gs[0, 1])
    ax_c, ax_d = fig.add_subplot(gs[1, 0]), fig.add_subplot(gs[1, 1])
    lo, hi = obstacle_bbox(pb.polygons, pb.poly_margin)
    legend = []
    pts = _topdown_panel(ax_a, solved, methods, 3, legend=legend)
    allp = _scene(pts, pb)
    c, half = 0.5 * (allp.min(axis=0) + allp.max(axis=0)), 0.5 * np.ptp(allp, axis=0).max() + 1.5
    set_limits(ax_a, allp, xlim=(c[0] - half, c[0] + half), ylim=(c[1] - half, c[1] + half))
    topdown_labels(ax_a, f"(a) p = {pb.p:g} ellipses, closed-loop belief (every 3 steps)")
    pts = _topdown_panel(ax_b, solved, methods, 2)
    c = 0.5 * (lo + hi)
    half = 0.5 * max(hi - lo) + 4.5
    set_limits(ax_b, pts, xlim=(c[0] - half, c[0] + half), ylim=(c[1] - half, c[1] + half))
    topdown_labels(ax_b, "(b) zoom on the obstacle (every 2 steps)")
    # (c) curvature
    k = np.arange(pb.horizon)
    handles, kap_all = [], []
    for m in methods:
        color, zo = method_color(m), method_zorder(m)
        kap = np.array([curvature(d, pb.wheelbase) for d in solved.plans[m].controls[:, 1]])
        kap_all.append(kap)
        ax_c.step(k, kap, where="post", color=color, lw=1.6, zorder=zo)
        handles.append(Line2D([], [], color=color, lw=1.6, label=method_label(m)))
    ref_kappa = _reference_curvature(sc, pb)
    ax_c.plot(k, ref_kappa, color=REFERENCE_COLOR, ls="--", lw=1.0, zorder=1)
    handles.append(Line2D([], [], color=REFERENCE_COLOR, ls="--", lw=1.0, label="reference path"))
    kmin, kmax = (float(b) for b in pb.curvature_bounds)
    gk = pb.z * float(np.sqrt(pb.sigma_w[1, 1]))
    kap_all = np.concatenate(kap_all + [ref_kappa])
    bounds = [(kmax, "--"), (kmax - gk, ":")]
    if kap_all.min() < 0.5 * kmin:
        bounds += [(kmin, "--"), (kmin + gk, ":")]
    for b, ls in bounds:
        ax_c.axhline(b, color=VIOLATION_COLOR, ls=ls, lw=1.3, zorder=2)
    handles.append(Line2D([], [], color=VIOLATION_COLOR, ls="--", lw=1.3, label=rf"bound $\kappa_{{max}}$ = {kmax:g}"))
    handles.append(Line2D([], [], color=VIOLATION_COLOR, ls=":", lw=1.3,
                          label=rf"tightened $\kappa_{{max}} - \Phi^{{-1}}(p)\,\sigma_\kappa$ = {kmax - gk:.4f}"))
    ylo = min(kap_all.min(), min(b for b, _ in bounds))
    yhi = max(kap_all.max(), max(b for b, _ in bounds))
    span = yhi - ylo
    ax_c.set_ylim(ylo - 0.08 * span, yhi + 0.4 * span)
    ax_c.set_xlim(0, pb.horizon)
    ax_c.set_title(r"(c) curvature $\kappa_k = \tan(\delta_k)/L$")
    ax_c.set_xlabel(f"step k  (T = {pb.dt:g} s)")
    ax_c.set_ylabel(r"$\kappa_k$ [1/m]")
    ax_c.legend(handles=handles, loc="upper left", ncol=2, fontsize=8)
    plot_constraint(ax_d, pb, _constraint_series(solved, methods), "(d) constraint function (closed-loop belief)")
    fit_rows(fig, gs, [[ax_a, ax_b], 4.2],
              f"Fig. 4  Curved reference with one static obstacle ({sc.name}, p = {pb.p:g})",
              legend=legend, note=_ellipse_note(pb.p))
    return fig


def _fig5(plt, solved):
    """Dynamic obstacle: all methods, the obstacle's prediction, time-matched snapshots."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle, Patch, Polygon
    methods = [m for m in ("cilqg", "gbsp", "cilqr", "open-cilqg") if m in solved.plans]
    pb, sc = solved.problem, solved.scenario
    r2 = confidence_radius2(pb.p)
    N = pb.horizon
    fig, gs = gs_figure(plt, (11, 10), [1.0, 1.0, 1.0], ncols=2)
    ax_a = fig.add_subplot(gs[0, :])
    ax_b = fig.add_subplot(gs[1, :])
    ax_c, ax_d = fig.add_subplot(gs[2, 0]), fig.add_subplot(gs[2, 1])
    marks = list(range(0, N + 1, 10))
    # (a) overview
    legend = []
    stride = 3
    pts = [_topdown_panel(ax_a, solved, methods, stride, legend=legend)]
    for m in methods:
        color, zo = method_color(m), method_zorder(m)
        X = solved.plans[m].states
        ax_a.plot(X[marks, 0], X[marks, 1], "o", color=color, mec="k", mew=0.5, ms=4.5, zorder=7)
    if "cilqg" in methods:  # step labels on CILQG's path
        for k in marks:
            ax_a.annotate(f"{k}", solved.plans["cilqg"].states[k, :2], xytext=(0, -7), textcoords="offset points",
                          ha="center", va="top", fontsize=7.5, color=method_color("cilqg"), zorder=7)
    pts.append(draw_moving(ax_a, pb, every(N, stride), r2, legend, marks=marks))
    legend.append(Line2D([], [], ls="none", marker="o", color="0.6", mec="k", mew=0.5, ms=4.5,
                         label=f"k = {', '.join(map(str, marks))} (\u25a0 obstacle)"))
    pts = _scene(np.vstack(pts), pb)
    set_limits(ax_a, pts, pad=1.0, ylim=(pts[:, 1].min() - 1.0, pts[:, 1].max() + 1.5))
    topdown_labels(ax_a, f"(a) plans with p = {pb.p:g} ellipses (closed-loop belief, every {stride} steps) and "
                          "the obstacle's prediction")
    # (b) time-matched snapshots around CILQG's tightest step
    ref_m = "cilqg" if "cilqg" in methods else methods[0]
    cf = constraint_function(pb, solved.plans[ref_m].states, solved.closed[ref_m])
    k_star = int(np.argmax(cf)) + 1
    snaps = sorted({min(max(k_star + d, 0), N) for d in (-8, 0, 8)})
    pts = []
    for k, alpha in zip(snaps, np.linspace(0.4, 1.0, len(snaps))):
        for j in range(pb.mov_mean.shape[0]):
            mean, eta = pb.mov_mean[j], float(pb.mov_margin[j])
            ob = sc.moving_obstacles[j] if j < len(sc.moving_obstacles) else None
            if ob is not None:
                box = oriented_box(mean[k, 0], mean[k, 1], headings(mean)[k], ob.length, ob.width)
                ax_b.add_patch(Polygon(box, closed=True, fc=MOVING_COLOR, ec="none", alpha=0.5 * alpha, zorder=3))
            e = ellipse_points(mean[k], pb.mov_cov[j, k], r2)
            ax_b.fill(e[:, 0], e[:, 1], fc=MOVING_COLOR, alpha=0.12 * alpha, ec="none", zorder=3)
            ax_b.plot(e[:, 0], e[:, 1], color=MOVING_COLOR, lw=1.1, alpha=alpha, zorder=3)
            ax_b.add_patch(Circle(mean[k], eta, fill=False, ec=MOVING_COLOR, ls=(0, (2, 2)), lw=0.9, alpha=alpha,
                                  zorder=3))
            top = max(mean[k, 1] + eta, e[:, 1].max())
            ax_b.text(mean[k, 0], top + 0.3, f"k = {k}", ha="center", va="bottom", fontsize=9, color=MOVING_COLOR)
            pts += [e, mean[k][None] + [[eta, eta + 1.2], [-eta, -eta]]]
        low = np.inf
        for m in methods:
            color, zo = method_color(m), method_zorder(m)
            X = solved.plans[m].states
            e = ellipse_points(X[k, :2], solved.closed[m][k, :2, :2], r2)
            ax_b.fill(e[:, 0], e[:, 1], fc=color, alpha=0.15 * alpha, ec="none", zorder=zo)
            ax_b.plot(e[:, 0], e[:, 1], color=color, lw=1.3, alpha=alpha, zorder=zo)
            box = oriented_box(X[k, 0], X[k, 1], X[k, 3], sc.vehicle_length, sc.vehicle_width)
            ax_b.add_patch(Polygon(box, closed=True, fill=False, ec=color, lw=0.8, alpha=alpha,
                                   zorder=zo))
            pts += [e, box]
            if m == ref_m:  # label under the group
                low = min(e[:, 1].min(), box[:, 1].min())
                ax_b.text(X[k, 0], low - 0.3, f"k = {k}", ha="center", va="top", fontsize=9, color=color)
                pts.append(np.array([[X[k, 0], low - 1.3]]))
            elif np.hypot(*(X[k, :2] - solved.plans[ref_m].states[k, :2])) > 2.5:  # away from the group: above
                high = max(e[:, 1].max(), box[:, 1].max())                          # its own footprint
                ax_b.text(X[k, 0], high + 0.3, f"k = {k}", ha="center", va="bottom", fontsize=9, color=color)
                pts.append(np.array([[X[k, 0], high + 1.3]]))
    for m in methods:
        color, zo = method_color(m), method_zorder(m)
        X = solved.plans[m].states
        ax_b.plot(X[:, 0], X[:, 1], color=color, lw=0.9, alpha=0.6, zorder=zo)
    for j in range(pb.mov_mean.shape[0]):
        ax_b.plot(pb.mov_mean[j, :, 0], pb.mov_mean[j, :, 1], color=MOVING_COLOR, lw=0.9, alpha=0.6, zorder=2)
    draw_reference(ax_b, sc, pb)
    legend.append(Patch(fill=False, ec="0.3", lw=0.8, label="ego footprint (b)"))
    legend.append(Patch(fc=MOVING_COLOR, alpha=0.5, ec="none", label="obstacle footprint (b)"))
    legend.append(Line2D([], [], color=MOVING_COLOR, lw=0.9, ls=(0, (2, 2)), label=r"obstacle margin $\eta$"))
    pts = np.vstack(pts)
    set_limits(ax_b, pts, pad=1.0)
    topdown_labels(ax_b, f"(b) time-matched snapshots at k = {', '.join(map(str, snaps))} "
                          f"(k = {k_star}: {method_label(ref_m)}'s tightest step)")
    plot_speed(ax_c, pb, solved.plans, methods, "(c) speed profile")
    plot_constraint(ax_d, pb, _constraint_series(solved, methods), "(d) constraint function (closed-loop belief)")
    fit_rows(fig, gs, [[ax_a], [ax_b], 3.6], f"Fig. 5  Dynamic obstacle ({sc.name}, p = {pb.p:g})",
              legend=legend, legend_ncol=6)
    return fig


def build_figure(name, solved):
    """The matplotlib figure ``name`` (a file name of `FIGURES`) from a solved scenario."""
    plt = pyplot()
    builder = {f: b for f, _, b in FIGURES}[name]
    with plt.rc_context(RC):
        return globals()[builder](plt, solved)


def write_figure(name, solved, out_dir):
    """Draw figure ``name`` and write it into ``out_dir`` (atomically); returns its path."""
    plt = pyplot()
    with plt.rc_context(RC):
        return save_png(build_figure(name, solved), os.path.join(out_dir, name), DPI)


# ============================================================================ all of them
def write_figures(names, out):
    """Solve the built-in scenarios ``names`` with every method and write every figure that uses
    one of them, plus ``figures.json``, into folder ``out``.  Returns ``(written paths,
    json path, {scenario: {method: summary}})``."""
    scenarios = {n: load(n) for n in names}
    warm_up(scenarios[names[0]].problem(), "cilqr")
    solved = {n: solve_scenario(sc) for n, sc in scenarios.items()}
    written = [write_figure(fname, solved[sc_name], out) for fname, sc_name, _ in FIGURES if sc_name in solved]
    results = {n: s.summary for n, s in solved.items()}
    doc = {"p": {n: s.problem.p for n, s in solved.items()},
           "figures": [os.path.basename(w) for w in written], "results": results}
    json_path = os.path.join(out, "figures.json")
    with atomic_write(json_path, "w") as fh:
        fh.write(json.dumps(doc, indent=2) + "\n")
    return written, json_path, results
