"""`cilqg compare`: methods of several campaigns side by side, its closed-loop cost and obstacle passage."""
import json
import os

import numpy as np
import pytest

from montecarlo import cli
from montecarlo.results.compare import closed_loop_cost, compare_runs, passed_obstacles
from montecarlo.reporting.data import stored_scenario
from montecarlo.results.stats import arrays_summary
from montecarlo.results.store import Store
from montecarlo.runs.campaign import run_campaign
from scenarios.loader import load, loads

from conftest import OPEN_ROAD


def test_closed_loop_cost_of_a_lateral_offset_is_q_lat_d_squared_per_step():
    sc = loads(OPEN_ROAD, "<open-road>")
    E, K, d = 2, 6, 0.4
    x = np.zeros((E, K, 4))
    x[:, :, 0] = np.linspace(0.0, 10.0, K)[None]   # on the straight reference, at its speed and heading
    x[:, :, 1] = d
    x[:, :, 2] = sc.ref_speed
    u = np.zeros((E, K, 2))
    u[1, :, 0] = 0.5                                # the second episode also accelerates
    valid = np.ones((E, K), bool)
    valid[:, 0] = False                             # column 0 is not a step
    cost = closed_loop_cost(sc, x, u, valid)
    assert cost[0] == pytest.approx((K - 1) * sc.cost.q_lat * d ** 2)
    assert cost[1] - cost[0] == pytest.approx((K - 1) * sc.cost.r_accel * 0.25)


def test_passed_obstacles_is_progress_beyond_the_last_margin():
    sc = load("two-static")
    far_end = max(max(v[0] for v in ob.vertices) + ob.margin for ob in sc.obstacles)  # straight road along x
    x = np.zeros((3, 4, 4))
    x[0, 1:, 0] = [10.0, 20.0, far_end + 0.5]   # past the obstacles
    x[1, 1:, 0] = [10.0, 20.0, far_end - 0.5]   # still inside the passage
    x[2, 1:3, 0] = [10.0, far_end + 3.0]        # past, and its last step is the third column
    valid = np.zeros((3, 4), bool)
    valid[0, 1:] = valid[1, 1:] = True
    valid[2, 1:3] = True
    assert passed_obstacles(sc, x, valid).tolist() == [True, False, True]
    assert passed_obstacles(load("dynamic"), x, valid) is None  # no static obstacle to pass


@pytest.mark.slow
def test_compare_rows_and_cli(scenario_file, tmp_path, capsys):
    out = tmp_path / "run"
    run_campaign(scenario_file, "cilqr,cilqg-cl", 3, 1, 0, out, progress=False)
    rows = compare_runs([out], stored_scenario)
    assert [r["method"] for r in rows] == ["cilqr", "cilqg-cl"]
    for r in rows:
        assert r["episodes"] == 3 and 0.0 <= r["infeasible_replans"] <= 1.0 and r["tracking_cost_mean"] > 0.0
        assert r["workers"] == [1]   # in-process: the solve times were taken with one worker at a time
        assert r["verdict"] in ("holds", "violated", "inconclusive")
        with Store(out, readonly=True) as st:
            by = arrays_summary(st.arrays(r["method"]), p=0.98)["violations_by_replan"]
        unmet = by["infeasible"]["violated"] + by["recovered"]["violated"]
        seen = sum(v["violated"] for v in by.values())
        assert r["unmet_violation_share"] == (pytest.approx(unmet / seen) if seen else None)
    assert cli.main(["compare", str(out), "--json"]) == 0
    assert [r["method"] for r in json.loads(capsys.readouterr().out)] == ["cilqr", "cilqg-cl"]
    assert cli.main(["compare", str(out)]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].startswith("| scenario | method |") and len(table) == 4
    assert table[0].endswith("| solve ms mean / p95 (workers at once) |")
    assert all(ln.endswith(" (1) |") for ln in table[2:])
    # the same run twice (here once through a relative path) is refused, not shown twice
    assert cli.main(["compare", str(out), os.path.relpath(out)]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.count("\n") == 1 and "the same run directory as" in captured.err
    # two runs of the same methods: each row says which run it is (they looked the same before)
    other = tmp_path / "other"
    run_campaign(scenario_file, "cilqr", 2, 1, 1, other, progress=False)
    assert cli.main(["compare", str(out), str(other)]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].startswith("| run | scenario | method |")
    assert [ln.split(" | ")[0] for ln in table[2:]] == [f"| {out}", f"| {out}", f"| {other}"]


def test_compare_without_a_store_is_one_line_and_exit_2(tmp_path, capsys):
    assert cli.main(["compare", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no campaign store" in err[0]


@pytest.mark.slow
def test_compare_counts_failed_episodes_as_validate_does(scenario_file, tmp_path, monkeypatch, capsys):
    """Episode 1 raises inside the worker (stored with status error): validate says 3 episodes, 1
    failed; compare says the same (the table's episodes and failed columns, the JSON's keys)."""
    from montecarlo.runs import worker
    real = worker.run_episode

    def run_episode(scenario, method, index, *args, **kw):
        if index == 1:
            raise RuntimeError("injected failure")
        return real(scenario, method, index, *args, **kw)

    monkeypatch.setattr(worker, "run_episode", run_episode)
    out = tmp_path / "run"
    s = run_campaign(scenario_file, "cilqr", 3, 1, 0, out, progress=False)["methods"]["cilqr"]
    assert (s["episodes"], s["failed_episodes"]) == (2, 1)
    (row,) = compare_runs([out], stored_scenario)
    assert (row["episodes"], row["failed_episodes"]) == (2, 1)
    assert cli.main(["compare", str(out)]) == 0
    head, _, line = capsys.readouterr().out.splitlines()[:3]
    assert head.startswith("| scenario | method | episodes | failed | worst pair |")
    assert line.startswith("| two-static | cilqr | 3 | 1 | ")
