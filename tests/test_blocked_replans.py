"""Closed-loop replans whose plan does not get past an obstacle (`cilqg.problem.Plan.blocked_by`):
each step records it, the store keeps it (and a store made before the column reads it as none),
the summary counts the share, and `validate`, the report and the recordings show it."""
import json
import sqlite3

import numpy as np
import pytest

from montecarlo.loop.episode import run_episode
from montecarlo.records import EpisodeResult, StepRecord
from montecarlo.results.stats import summarize
from montecarlo.results.store import Store
from scenarios.loader import load


def _step(k, status="converged", blocked_by=""):
    z2, z4 = np.zeros(2), np.zeros(4)
    return StepRecord(k=k, t=0.2 * k, true_state=z4, estimate=z4, cov=np.eye(4), control=z2, applied=z2,
                      status=status, solve_ms=1.0, outer_iterations=1, inner_iterations=2,
                      state_margins=-np.ones(2), control_margins=-np.ones(4), collision=False, nees=4.0,
                      fallback=status == "fallback", blocked_by=blocked_by)


def test_open_cilqg_in_closed_loop_records_the_replans_that_stop_before_the_gap():
    """Open CILQG never reaches the two-static gap: by the end of an episode its plans end in front
    of an obstacle the reference passes, and the steps say which; CILQG's plans pass."""
    scenario = load("two-static")
    open_loop = run_episode(scenario, "open-cilqg", 0, 0, keep_plans=False)
    stopped = [s.blocked_by for s in open_loop.steps if s.blocked_by]
    assert stopped and set(stopped) <= {"obstacle0", "obstacle1"}
    assert open_loop.steps[-1].blocked_by  # still in front of the gap at the episode's end
    closed = run_episode(scenario, "cilqg", 0, 0, keep_plans=False)
    assert not any(s.blocked_by for s in closed.steps[:5])


def test_the_store_keeps_blocked_by_and_the_summary_counts_its_share(tmp_path):
    result = EpisodeResult(method="m", index=0, steps=[_step(1), _step(2, blocked_by="obstacle1"),
                                                       _step(3, "infeasible", "obstacle0"), _step(4, "fallback")])
    with Store(tmp_path / "run", create=True) as st:
        st.write_episode(result)
        a = st.arrays("m")
        rows = st.step_rows("m")
    assert list(a["blocked_by"][0, 1:]) == ["", "obstacle1", "obstacle0", ""]
    assert a["blocked_by"][0, 0] == ""  # column 0 holds no step
    assert [r["blocked_by"] for r in rows] == ["", "obstacle1", "obstacle0", ""]
    s = summarize(a["episodes_ok"], a["state_viol"], a["valid"], a["control_viol"], a["collision"], a["nees"],
                  a["solve_ms"], p=0.98, status=a["status"], blocked_by=a["blocked_by"])
    assert s["replans_blocked"] == pytest.approx(2 / 4)
    assert s["replans"]["converged"] == pytest.approx(2 / 4)  # the status mix is the planner's, unchanged


def test_a_store_made_before_the_column_reads_as_no_blocked_replans_and_gains_it_when_written(tmp_path):
    run = tmp_path / "run"
    with Store(run, create=True) as st:
        st.write_episode(EpisodeResult(method="m", index=0, steps=[_step(1)]))
    db = sqlite3.connect(str(run / "campaign.sqlite"))  # the layout of a store older than the column
    db.execute("ALTER TABLE steps DROP COLUMN blocked_by")
    db.commit()
    db.close()
    with Store(run, readonly=True) as st:
        assert list(st.arrays("m")["blocked_by"][0]) == ["", ""]
        assert st.step_rows("m")[0]["blocked_by"] == ""
    with Store(run) as st:  # opened for writing (a resume): the column is added
        st.write_episode(EpisodeResult(method="m", index=1, steps=[_step(1, blocked_by="obstacle0")]))
        assert list(st.arrays("m")["blocked_by"][:, 1]) == ["", "obstacle0"]


def test_validate_and_the_recording_show_the_blocked_share(tmp_path, capsys):
    from montecarlo import cli
    out = tmp_path / "run"
    assert cli.main(["validate", "two-static", "--methods", "open-cilqg", "--episodes", "1", "--jobs", "1",
                     "--out", str(out), "--json", "--log", "all"]) == 0
    summary = json.loads(capsys.readouterr().out)
    share = summary["methods"]["open-cilqg"]["replans_blocked"]
    assert 0.0 < share <= 1.0
    from mcap.reader import make_reader
    (path,) = sorted((out / "episodes").glob("*.mcap"))
    with open(path, "rb") as f:
        planner = [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages() if ch.topic == "/planner"]
    assert any(p["blocked_by"] for p in planner) and all("blocked_by" in p for p in planner)
    assert np.mean([bool(p["blocked_by"]) for p in planner]) == pytest.approx(share)
