"""`Plan.start`: the start a plan comes from (warm, cold, braking, detour), through the records, the
store and the summary (`stats.start_mix`)."""
import sqlite3

import numpy as np
import pytest

from cilqg.problem import PLAN_STARTS, solve
from conftest import without_retry
from montecarlo.records import EpisodeResult, StepRecord
from montecarlo.results import stats
from montecarlo.results.store import Store
from scenarios.loader import load


def test_the_summary_names_the_starts_the_planner_names():
    assert stats.PLAN_STARTS == PLAN_STARTS


def test_the_start_mix_counts_the_replans_that_have_a_plan():
    start = np.array([["", "warm", "cold", "warm"], ["", "braking", "", "other"]], dtype=object)
    valid = np.array([[False, True, True, True], [False, True, True, False]])
    mix = stats.start_mix(start, valid)
    assert list(mix) == list(PLAN_STARTS)    # "other" is not a valid step, "" (a fallback) not a start
    assert mix == {"warm": 0.5, "cold": 0.25, "braking": 0.25, "detour": 0.0}
    assert stats.start_mix(np.full((1, 3), "", object), np.ones((1, 3), bool))["warm"] is None


def _step(k, start):
    z2, z4 = np.zeros(2), np.zeros(4)
    return StepRecord(k=k, t=0.2 * k, true_state=z4, estimate=z4, cov=np.eye(4), control=z2, applied=z2,
                      status="converged", solve_ms=1.0, outer_iterations=1, inner_iterations=2,
                      state_margins=-np.ones(2), control_margins=-np.ones(4), collision=False, nees=4.0,
                      fallback=False, start=start)


def test_the_store_keeps_the_start_and_an_older_store_reads_it_empty(tmp_path):
    run = tmp_path / "run"
    with Store(run, create=True) as st:
        st.write_episode(EpisodeResult(method="m", index=0, steps=[_step(1, "warm"), _step(2, "cold")]))
        a = st.arrays("m")
    assert list(a["start"][0]) == ["", "warm", "cold"]
    s = stats.summarize(a["episodes_ok"], a["state_viol"], a["valid"], a["control_viol"], a["collision"], a["nees"],
                        a["solve_ms"], p=0.98, status=a["status"], start=a["start"])
    assert s["replan_starts"] == {"warm": 0.5, "cold": 0.5, "braking": 0.0, "detour": 0.0}
    db = sqlite3.connect(str(run / "campaign.sqlite"))
    db.execute("ALTER TABLE steps DROP COLUMN start")
    db.commit()
    db.close()
    with Store(run, readonly=True) as st:
        assert list(st.arrays("m")["start"][0]) == ["", "", ""] and st.step_rows("m")[0]["start"] == ""
    with Store(run) as st:
        st.write_episode(EpisodeResult(method="m", index=1, steps=[_step(1, "braking")]))
        assert st.arrays("m")["start"][1, 1] == "braking"


def _replans(name, method, index):
    """Every solve of closed-loop episode ``index`` (seed 0): ``(problem, warm_start, warm_states, plan)``."""
    import montecarlo.loop.episode as episode
    calls = []

    def spy(problem, method, warm_start=None, warm_states=None, **kw):
        plan = solve(problem, method, warm_start=warm_start, warm_states=warm_states, **kw)
        calls.append((problem, warm_start, warm_states, plan))
        return plan
    real, episode.solve = episode.solve, spy
    try:
        result = episode.run_episode(load(name), method, index, 0, keep_plans=False)
    finally:
        episode.solve = real
    assert result.status == "ok"
    assert [s.start for s in result.steps] == [c[3].start for c in calls]   # what the records keep
    return calls


@pytest.mark.parametrize("method", ["cilqg", "cilqg-cl"])
def test_a_replan_says_whether_its_plan_comes_from_the_warm_start_or_a_cold_one(method):
    """Two-static's warm starts are often infeasible for the new belief, and a cold run replaces them
    (notes N25).  A converged plan said to come from zero controls is the cold solve's plan, bit for
    bit; one said to come from the warm start is not."""
    calls = _replans("two-static", method, 1)
    assert calls[0][3].start == "cold"                           # the first solve has no warm start
    seen = {"warm": 0, "cold": 0}
    for problem, U0, X0, plan in calls[1:]:
        assert plan.start in PLAN_STARTS
        if plan.status != "converged" or plan.start not in seen:
            continue
        cold = solve(without_retry(problem), method)   # the cold run a replan makes, as a solve
        same = np.array_equal(cold.controls, plan.controls)
        if plan.start == "cold":    # the same cold run from zero controls, which then converged
            assert cold.start == "cold" and same
        elif cold.start == "cold":  # a cold solve whose plan is its run from zero controls
            assert not same
        else:
            continue
        seen[plan.start] += 1
    assert seen["warm"] >= 3 and seen["cold"] >= 3, seen


def _counts(plan):
    return plan.outer_iterations, plan.inner_iterations


def test_cold_first_takes_the_cold_solve_or_else_solves_as_before():
    """``SolverSettings.cold_first``: from a warm start infeasible for the new belief, the cold run from
    zero controls comes first.  Where it ends strictly feasible its plan is taken, bit for bit the cold
    solve's, with fewer iterations than phase I from the warm start and then that run; where it does not,
    the plan is the default's, bit for bit, with the same iterations (the default makes that cold run
    later) or, where phase I from the warm start then succeeds, with the cold run's too."""
    from dataclasses import replace
    from cilqg.problem import get_method, control_bounds, kernel_belief, kernel_settings, motion_clamp
    from cilqg.guess import track
    from cilqg.solver import evaluate_start
    from cilqg.timing import timer
    calls = _replans("two-static", "cilqg-cl", 1)
    seen = {"cold taken": 0, "as before": 0}
    m = get_method("cilqg-cl")
    for problem, U0, X0, plan in calls[1:]:
        N = problem.horizon
        u_lo, u_hi = control_bounds(problem, m)
        x0 = np.ascontiguousarray(problem.x0, float)
        U1 = track(x0, np.ascontiguousarray(X0, float), np.ascontiguousarray(U0, float), u_lo, u_hi, problem.dt,
                   problem.wheelbase, motion_clamp(problem, m), np.empty((N + 1, 4)), np.empty((N, 2)))[1]
        cmax = [evaluate_start(x0, np.ascontiguousarray(U, float), kernel_belief(problem), problem.obstacle_arrays(),
                               u_lo, u_hi, kernel_settings(problem, m, warm=True), np.empty((N + 1, 4)),
                               np.empty((N + 1, 4, 4)), timer(False)).cmax for U in (U1, U0)]
        if min(cmax) < 0.0:
            continue                                              # a feasible warm start: the setting does nothing
        first = replace(problem, settings=replace(problem.settings, cold_first=True))
        quick = solve(first, "cilqg-cl", warm_start=U0, warm_states=X0)
        cold = solve(without_retry(problem), "cilqg-cl")
        if cold.max_constraint < 0.0 and cold.start == "cold":    # the cold run ends strictly feasible
            assert quick.start == "cold" and np.array_equal(quick.controls, cold.controls)
            assert quick.status == cold.status and _counts(quick) == _counts(cold)   # that run alone
            if plan.start == "cold":                                  # the default made phase I, then that run
                assert _counts(plan) > _counts(quick)
            seen["cold taken"] += 1
        elif cold.start == "cold":
            assert np.array_equal(quick.controls, plan.controls)
            assert (quick.status, quick.start) == (plan.status, plan.start)
            if plan.start == "warm":                                  # the default may have made no cold run
                assert _counts(quick) >= _counts(plan)
            else:
                assert _counts(quick) == _counts(plan)
            seen["as before"] += 1
    assert seen["cold taken"] >= 3 and seen["as before"] >= 1, seen
