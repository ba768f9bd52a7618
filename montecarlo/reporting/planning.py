"""One plan from a scenario's initial belief, with the margins a reader checks it by (``cilqg plan``),
and its drawing (``cilqg plan --plot``: `plan_figure`, `plot_plan`)."""
import numpy as np

from cilqg.geometry import confidence_radius2
from cilqg.problem import closed_loop_covariance, control_margins, plan_margins, solve, state_margins

from ..names import state_constraint_names
from ..warmup import warm_up
from .drawing import (draw_moving, draw_obstacles, draw_plan, draw_reference, every, grown_obstacles, set_limits,
                      topdown_labels)
from .layout import fit_rows, gs_figure
from .style import RC, method_label, pyplot, save_png

__all__ = ["plan_summary", "plan_figure", "plot_plan", "COVARIANCES"]

#: ``plot_plan(covariance=...)``: the closed-loop belief along each plan, or the method's own.
COVARIANCES = ("closed", "own")
DPI = 150


def plan_summary(scenario, method):
    """Solve from the scenario's initial belief; ``(problem, plan, the dict cilqg plan --json prints)``."""
    problem = scenario.problem()
    warm_up(problem, method)  # the process's first solve loads the compiled kernels: not part of the timing
    plan = solve(problem, method)
    chance, control = plan_margins(problem, plan)
    cov_closed = closed_loop_covariance(problem, plan.states, plan.controls)
    return problem, plan, {
        "scenario": scenario.name, "method": method, "p": scenario.p, "horizon": scenario.horizon,
        "dt": scenario.dt, "status": plan.status, "blocked_by": plan.blocked_by or None, "starts": plan.starts,
        "start": plan.start,
        "solve_ms": plan.solve_ms,
        "outer_iterations": plan.outer_iterations, "inner_iterations": plan.inner_iterations,
        "refine_iterations": plan.refine_iterations, "not_refined": plan.not_refined or None, "cost": plan.cost,
        "barrier_cost": plan.barrier_cost,
        "states": plan.states.tolist(), "controls": plan.controls.tolist(),
        "position_cov": plan.cov[:, :2, :2].tolist(),
        "closed_loop_position_cov": cov_closed[:, :2, :2].tolist(),
        "chance_margin": chance, "control_margin": control,
        "state_margins": state_margins(problem, plan.states, cov_closed)[:, :-1].tolist(),
        "control_margins": control_margins(problem, plan.controls).tolist(),
        "constraint_names": state_constraint_names(scenario),
    }


def _near(problem, lo, hi):
    """Indices of the static obstacles whose margin reaches into the box ``[lo, hi]``."""
    grown = grown_obstacles(problem.polygons, problem.poly_margin)
    return [i for i, g in enumerate(grown) if np.all(g.max(axis=0) >= lo) and np.all(g.min(axis=0) <= hi)]


def plan_figure(scenario, problem, plans, stride=None, covariance="closed"):
    """The top-down figure of one or more plans of ``problem`` (``plans``: ``{method: Plan}``).

    ``covariance``: ``"closed"`` draws the closed-loop belief along each plan (Algorithm 2, the same
    for every method); ``"own"`` the covariance the method planned with (``plan.cov``; zero for
    CILQR).  The static obstacles within 3 m of the plans are drawn whole, with their margins.
    """
    if covariance not in COVARIANCES:
        raise ValueError(f"covariance must be 'closed' or 'own', got {covariance!r}")
    plt = pyplot()
    r2 = confidence_radius2(problem.p)
    N = problem.horizon
    stride = stride or (2 if N <= 30 else 3)
    steps = every(N, stride)
    with plt.rc_context(RC):
        fig, gs = gs_figure(plt, (10, 6), [1.0])
        ax = fig.add_subplot(gs[0])
        legend = []
        pts = [problem.ref[:, :2]]
        for m, plan in plans.items():
            cov = plan.cov if covariance == "own" else closed_loop_covariance(problem, plan.states, plan.controls)
            pts.append(draw_plan(ax, m, plan.states, cov, steps, r2, legend,
                                 label=f"{method_label(m)} ({plan.status}"
                                       + (f"; stops before {plan.blocked_by})" if plan.blocked else ")")))
        if problem.mov_mean.shape[0]:
            marks = [k for k in range(0, N + 1, 10)]
            pts.append(draw_moving(ax, problem, steps, r2, legend, margin_steps=marks, marks=marks))
        pts = np.vstack(pts)
        near = _near(problem, pts.min(axis=0) - 3.0, pts.max(axis=0) + 3.0)
        pts = np.vstack([pts] + draw_obstacles(ax, [problem.polygons[i] for i in near],
                                               [problem.poly_margin[i] for i in near], legend))
        draw_reference(ax, scenario, problem, legend)
        set_limits(ax, pts, pad=1.0)
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        if (y1 - y0) / (x1 - x0) > 0.6:  # a tall view: a narrower figure
            fig.set_size_inches(8, 6)
        name = scenario.name if scenario is not None else "plan"
        which = "closed-loop" if covariance == "closed" else "planned"
        topdown_labels(ax, f"planned mean positions and p = {problem.p:g} ellipses of the {which} belief "
                           f"(every {stride} steps)")
        fit_rows(fig, gs, [[ax]], f"{name}: {', '.join(method_label(m) for m in plans)}", legend=legend,
                 legend_ncol=4)
    return fig


def plot_plan(scenario, problem, plans, path, stride=None, covariance="closed"):
    """`plan_figure` saved as a PNG at ``path`` (atomically, its folder created); returns ``path``."""
    fig = plan_figure(scenario, problem, plans, stride, covariance)
    return save_png(fig, path, DPI)
