"""Sec. V-A/B of the paper, on the built-in scenarios: one plan per method from the initial belief.

The margins are computed the same way for every method (`cilqg.problem.plan_margins`): the
closed-loop belief along the returned plan tightens every chance constraint, and ``<= 0`` means
the plan keeps its p-confidence region out of the safety margins (state) or the noisy control
inside its bounds (control).
"""
import numpy as np
import pytest

from cilqg.problem import METHODS, plan_margins, solve
from scenarios.loader import load


@pytest.fixture(scope="module")
def results():
    out = {}
    for name in ("two-static", "curved-static", "dynamic"):
        sc = load(name)
        problem = sc.problem()
        for method in METHODS:
            plan = solve(problem, method)
            out[name, method] = (sc, problem, plan, *plan_margins(problem, plan))
    return out


def test_every_plan_has_controls_and_a_status(results):
    for (name, method), (sc, problem, plan, chance, control) in results.items():
        assert plan.controls.shape == (sc.horizon, 2) and np.all(np.isfinite(plan.controls)), (name, method)
        assert plan.status in ("converged", "max_iterations", "infeasible"), (name, method, plan.status)


def test_two_static_only_cilqg_keeps_its_ellipses_out_of_the_margins(results):
    chance = {m: results["two-static", m][3] for m in METHODS}
    assert chance["cilqg"] <= 0.0
    assert chance["cilqr"] > 0.0
    assert chance["gbsp"] > 0.0
    assert results["two-static", "cilqg"][2].status == "converged"


def test_two_static_cilqg_slows_before_the_gap_passes_and_speeds_up(results):
    sc, problem, plan, _, _ = results["two-static", "cilqg"]
    x_start = min(float(ob.vertices[:, 0].min()) for ob in sc.obstacles)
    x_end = max(float(ob.vertices[:, 0].max()) for ob in sc.obstacles)
    px, v = plan.states[:, 0], plan.states[:, 2]
    k_slow = int(np.argmin(v))
    assert v[k_slow] < sc.ref_speed - 0.3                      # a real slow-down ...
    assert x_start - 15.0 < px[k_slow] < x_end                 # ... before/at the gap, not elsewhere
    assert px[-1] > x_end + 5.0                                # it passes the gap
    assert v[-1] > v[k_slow] + 0.5 and v[-1] > 0.9 * sc.ref_speed  # and speeds up again after


def test_two_static_open_cilqg_is_feasible_but_stops_before_the_obstacles(results):
    sc, problem, plan, chance, control = results["two-static", "open-cilqg"]
    x_start = min(float(ob.vertices[:, 0].min()) for ob in sc.obstacles)
    assert chance <= 0.0 and control <= 0.0
    assert plan.states[:, 0].max() + 0.5 * sc.vehicle_length < x_start
    assert plan.states[-1, 2] < 0.5 * sc.ref_speed


def test_curved_static_only_cilqg_holds_state_and_control_chance_constraints(results):
    _, _, _, chance, control = results["curved-static", "cilqg"]
    assert chance <= 0.0 and control <= 0.0
    for method in ("cilqr", "gbsp"):                            # the paper's Fig. 4 comparison
        _, _, _, chance, control = results["curved-static", method]
        assert chance > 0.0, method                             # ellipses enter the margin
        assert control > 0.0, method                            # curvature beyond its tightened bound


def test_dynamic_cilqg_overtakes_safely_and_the_deterministic_baselines_do_not(results):
    sc, problem, plan, chance, _ = results["dynamic", "cilqg"]
    assert chance <= 0.0
    obstacle_end = problem.mov_mean[0, -1]
    assert plan.states[-1, 0] > obstacle_end[0] + sc.vehicle_length  # ahead of the obstacle at the end
    for method in ("cilqr", "gbsp"):
        assert results["dynamic", method][3] > 0.0, method
