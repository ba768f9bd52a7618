"""CILQG-CL's recovery of an infeasible replan (notes N30): the least violating plan's violated
chance constraints are relaxed by their violation and Algorithm 1 solves within that relaxation.
The plan keeps every other chance constraint at p, violates none more than the least violating plan
did, and says so (status ``recovered`` and its relaxation); the closed loop records, stores,
summarizes and prints it."""
import dataclasses
import json
import sqlite3

import numpy as np
import pytest

import cilqg.problem as P
import cilqg.solver as K
from cilqg.timing import timer
from cilqg.belief import COV_PRIOR, covariance_along
from cilqg.model import rollout
from cilqg.infeasible import RECOVERY_INSET, RECOVERY_SLACK, recover
from montecarlo.loop import episode
from montecarlo.records import EpisodeResult, StepRecord
from montecarlo.results.stats import summarize
from montecarlo.results.store import Store
from scenarios.loader import load

CL = P.METHODS["cilqg-cl"]
CL_WITHOUT_RECOVERY = dataclasses.replace(CL, recover=False)


@pytest.fixture(scope="module")
def recovered_replans(monkeypatch_module):
    """The replans of two-static episode 0 (CILQG-CL, seed 0) as ``(problem, kwargs, plan)``."""
    seen = []

    def spy(problem, method, **kw):
        plan = P.solve(problem, method, **kw)
        seen.append((problem, kw, plan))
        return plan

    monkeypatch_module.setattr(episode, "solve", spy)
    episode.run_episode(load("two-static"), "cilqg-cl", 0, 0, keep_plans=False)
    return seen


@pytest.fixture(scope="module")
def monkeypatch_module():
    with pytest.MonkeyPatch.context() as mp:
        yield mp


def test_the_closed_loop_recovers_every_infeasible_replan_of_an_episode(recovered_replans):
    statuses = [plan.status for _, _, plan in recovered_replans]
    assert "recovered" in statuses and "infeasible" not in statuses
    for _, _, plan in recovered_replans:
        assert (plan.relaxation > 0.0) == (plan.status == "recovered")
        assert (plan.relaxed_steps > 0) == (plan.status == "recovered")


def _constraint_values(problem, X, Sigma):
    """The kernel's constraint values along a plan at its own states: the exact margins, plus the
    back-off on the chance constraints (not on the hard speed bound), steps 1..N."""
    c = P.state_margins(problem, X, Sigma)[1:]
    c[:, :-1] += P.SolverSettings().backoff
    return c


def _recover(problem, least):
    """`infeasible.recover` of the infeasible plan ``least``: ``(result, X, U, Sigma, relax)``."""
    N, nc = problem.horizon, len(problem.constraint_names())
    u_lo, u_hi = P.control_bounds(problem, CL)
    X, U, Sigma, relax = least.states.copy(), least.controls.copy(), least.cov.copy(), np.empty((N + 1, nc))
    given = K.Result(K.STATUS_INFEASIBLE, least.outer_iterations, least.inner_iterations, least.cost, 0.0,
                     least.max_constraint, least.barrier_t, 0, False)
    r = recover(np.asarray(problem.x0, float), problem.ref, problem.Q, problem.R, P.kernel_belief(problem),
                problem.obstacle_arrays(), u_lo, u_hi, P.kernel_settings(problem, CL, warm=True), X, U, Sigma,
                timer(False), given, relax)
    return r, X, U, Sigma, relax


def test_a_recovered_plan_keeps_the_other_constraints_and_violates_none_more_than_the_least_violating_one(
        recovered_replans):
    checked = 0
    for problem, kw, plan in recovered_replans:
        if plan.status != "recovered":
            continue
        least = P.solve(problem, CL_WITHOUT_RECOVERY, **kw)
        assert least.status == "infeasible" and least.max_constraint > 0.0
        r, X, U, Sigma, relax = _recover(problem, least)
        assert K.STATUS_NAMES[r.status] == "recovered"
        assert r.outer_iterations > least.outer_iterations and r.inner_iterations > least.inner_iterations
        # the start: the least violating plan with its controls strictly inside their bounds
        u_lo, u_hi = P.control_bounds(problem, CL)
        inset = RECOVERY_INSET * (u_hi - u_lo)
        U_start = np.clip(least.controls, u_lo + inset, u_hi - inset)
        X_start = np.empty_like(least.states)
        clamp = P.motion_clamp(problem, CL)
        rollout(np.asarray(problem.x0, float), U_start, problem.dt, problem.wheelbase, clamp, X_start)
        c_start = _constraint_values(problem, X_start, covariance_along(problem, X_start, U_start, COV_PRIOR, clamp))
        c = _constraint_values(problem, X, Sigma)
        violated = c_start >= 0.0
        assert np.all(relax[0] == 0.0) and np.all(relax[1:][~violated] == 0.0)      # only the violated pairs
        assert relax[1:][violated] == pytest.approx(c_start[violated] + RECOVERY_SLACK, abs=1e-6)
        assert np.all(c < relax[1:] + 1e-9)                   # within the relaxation: none worse than before
        assert np.all(c[~violated] < 0.0)                      # every other chance constraint held at p
        assert r.max_constraint == pytest.approx(c.max(), abs=1e-6) and r.max_constraint > 0.0
        assert np.all(P.control_margins(problem, U) < 0.0)     # the control bounds are never relaxed
        checked += 1
    assert checked >= 3


def _step(k, status="converged", relaxation=0.0):
    z2, z4 = np.zeros(2), np.zeros(4)
    return StepRecord(k=k, t=0.2 * k, true_state=z4, estimate=z4, cov=np.eye(4), control=z2, applied=z2,
                      status=status, solve_ms=1.0, outer_iterations=1, inner_iterations=2,
                      state_margins=-np.ones(2), control_margins=-np.ones(4), collision=False, nees=4.0,
                      fallback=False, relaxation=relaxation)


def test_the_store_keeps_the_relaxation_and_the_summary_gives_its_quantiles(tmp_path):
    steps = [_step(1), _step(2, "recovered", 0.02), _step(3, "recovered", 0.1), _step(4, "infeasible")]
    with Store(tmp_path / "run", create=True) as st:
        st.write_episode(EpisodeResult(method="m", index=0, steps=steps))
        a = st.arrays("m")
    assert list(a["relaxation"][0, 1:]) == [0.0, 0.02, 0.1, 0.0]
    s = summarize(a["episodes_ok"], a["state_viol"], a["valid"], a["control_viol"], a["collision"], a["nees"],
                  a["solve_ms"], p=0.98, status=a["status"], relaxation=a["relaxation"])
    assert s["replans"]["recovered"] == pytest.approx(0.5) and s["replans"]["infeasible"] == pytest.approx(0.25)
    r = s["recovery_relaxation"]
    assert r["n"] == 2 and r["p50"] == pytest.approx(0.06) and r["max"] == pytest.approx(0.1)


def test_a_store_made_before_the_relaxation_column_reads_nan_and_gains_it_when_written(tmp_path):
    run = tmp_path / "run"
    with Store(run, create=True) as st:
        st.write_episode(EpisodeResult(method="m", index=0, steps=[_step(1)]))
    db = sqlite3.connect(str(run / "campaign.sqlite"))
    db.execute("ALTER TABLE steps DROP COLUMN relaxation")
    db.commit()
    db.close()
    with Store(run, readonly=True) as st:
        assert np.isnan(st.arrays("m")["relaxation"][0, 1])
        assert st.step_rows("m")[0]["relaxation"] is None
    with Store(run) as st:
        st.write_episode(EpisodeResult(method="m", index=1, steps=[_step(1, "recovered", 0.03)]))
        assert st.arrays("m")["relaxation"][1, 1] == pytest.approx(0.03)


@pytest.mark.slow
def test_validate_prints_and_records_the_recovered_replans(tmp_path, capsys):
    from montecarlo import cli
    out = tmp_path / "run"
    assert cli.main(["validate", "two-static", "--methods", "cilqg-cl", "--episodes", "2", "--jobs", "1",
                     "--out", str(out), "--json", "--log", "all"]) == 0
    s = json.loads(capsys.readouterr().out)["methods"]["cilqg-cl"]
    assert s["replans"]["recovered"] > 0.0 and s["recovery_relaxation"]["n"] > 0
    from mcap.reader import make_reader
    recorded = []
    for path in sorted((out / "episodes").glob("*.mcap")):
        with open(path, "rb") as f:
            recorded += [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages() if ch.topic == "/planner"]
    recovered = [p for p in recorded if p["status"] == "recovered"]
    assert recovered and all(p["relaxation"] > 0.0 for p in recovered)
    assert s["replans"]["recovered"] == pytest.approx(len(recovered) / len(recorded))
    assert cli.main(["validate", "two-static", "--resume", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    line = next(t for t in text.splitlines() if "recovered: relaxation" in t)
    assert f"{s['recovery_relaxation']['p50']:.3f} / {s['recovery_relaxation']['p95']:.3f} m" in line
