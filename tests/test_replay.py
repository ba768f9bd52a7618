"""Replay: campaign logging policies, re-recording an episode from its seed, and the replay command."""
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from cilqg.problem import solve
from montecarlo import cli, warmup
from montecarlo.recording import catalog
from montecarlo.runs import worker
from montecarlo.runs.campaign import run_campaign
from montecarlo.reporting.timing import PHASES, profile
from montecarlo.results.store import Store
from scenarios.loader import load

pytestmark = pytest.mark.slow  # runs campaigns


@pytest.fixture(scope="module")
def violations_run(small_scenario, tmp_path_factory):
    out = tmp_path_factory.mktemp("viol") / "run"
    res = run_campaign(small_scenario, "cilqr", 10, 1, 3, out, log="violations", progress=False)
    return out, res


def test_log_violations_writes_exactly_the_violating_episodes(violations_run):
    out, _ = violations_run
    with Store(out) as store:
        rows = store.episode_rows("cilqr")
    violating = {r["idx"] for r in rows if r["any_violation"] or r["any_collision"]}
    logged = {r["idx"] for r in rows if r["rrd"] and r["mcap"]}
    assert violating, "the scenario should make CILQR violate in some episodes"
    assert len(violating) < len(rows), "and not in all of them"
    assert logged == violating
    files = {p.name for p in (Path(out) / "episodes").iterdir()}
    assert files == {f"cilqr-{i}.{ext}" for i in violating for ext in ("mcap", "rrd")}
    for r in rows:
        if r["idx"] in logged:  # the store points to complete files
            for rel in (r["rrd"], r["mcap"]):
                assert (Path(out) / rel).is_file() and not (Path(out) / (rel + ".part")).exists()


def test_recorded_episode_matches_the_store(violations_run):
    out, _ = violations_run
    with Store(out) as store:
        row = next(r for r in store.episode_rows("cilqr") if r["mcap"])
        steps = [s for s in store.step_rows("cilqr") if s["idx"] == row["idx"]]
    with open(Path(out) / row["mcap"], "rb") as f:
        reader = make_reader(f)
        import json
        states = [json.loads(m.data)["true_state"] for _, ch, m in reader.iter_messages(topics=["/state"])]
    assert len(states) == len(steps) == row["steps"]
    stored = np.array([np.frombuffer(s["true_state"], "<f8") for s in steps])
    np.testing.assert_allclose(np.array(states, dtype=float), stored, rtol=0, atol=1e-12)


def test_record_reproduces_the_campaign_row_from_its_seed(violations_run, small_scenario, tmp_path, capsys,
                                                         monkeypatch):
    out, _ = violations_run
    solves = []  # the warm-up: a cold solve and a replan from it, before the episode's first step
    real_solve, real_run = warmup.solve, catalog.run_episode
    monkeypatch.setattr(warmup, "_WARM", set())
    monkeypatch.setattr(warmup, "solve", lambda *a, **k: solves.append(k.get("warm_start") is not None)
                        or real_solve(*a, **k))
    monkeypatch.setattr(catalog, "run_episode", lambda *a, **k: solves.append("episode") or real_run(*a, **k))
    with Store(out) as store:
        row = store.episode_rows("cilqr")[4]
        steps = [s for s in store.step_rows("cilqr") if s["idx"] == row["idx"]]
    rc = cli.main(["record", small_scenario, "--method", "cilqr", "--episode", str(row["idx"]), "--seed", "3",
                   "--out", str(tmp_path)])
    assert rc == 0
    assert solves == [False, True, "episode"]
    mcap = tmp_path / "episodes" / f"cilqr-{row['idx']}.mcap"
    assert mcap.is_file() and (tmp_path / "episodes" / f"cilqr-{row['idx']}.rrd").is_file()
    import json
    with open(mcap, "rb") as f:
        msgs = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/state"])]
    assert len(msgs) == len(steps)
    for msg, s in zip(msgs, steps):
        np.testing.assert_array_equal(np.array(msg["true_state"], float), np.frombuffer(s["true_state"], "<f8"))
        np.testing.assert_array_equal(np.array(msg["estimate"], float), np.frombuffer(s["estimate"], "<f8"))


def test_replay_print_picks_the_first_violating_episode(violations_run, capsys):
    out, _ = violations_run
    assert cli.main(["replay", str(out), "--print"]) == 0
    text = capsys.readouterr().out
    with Store(out) as store:
        first = min(r["idx"] for r in store.episode_rows("cilqr") if r["rrd"])
    assert f"cilqr-{first}.rrd" in text and f"cilqr-{first}.mcap" in text


def test_replay_without_recordings_is_a_usage_error(small_scenario, tmp_path, capsys):
    out = tmp_path / "run"
    run_campaign(small_scenario, "cilqg", 2, 1, 0, out, log="none", progress=False)
    assert cli.main(["replay", str(out), "--print"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no recorded" in err
    assert cli.main(["replay", str(tmp_path / "missing")]) == 2


def test_killed_worker_leaves_no_file_the_store_points_to(small_scenario, tmp_path):
    """SIGKILL a campaign that logs every episode while it runs; every file the store points to is complete."""
    out = tmp_path / "run"
    code = textwrap.dedent(f"""
        from montecarlo.runs.campaign import run_campaign
        run_campaign({small_scenario!r}, "cilqg", 40, 1, 0, {str(out)!r}, log="all", progress=False)
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline:
        ep = out / "episodes"
        if ep.is_dir() and len(list(ep.glob("*.rrd"))) >= 2:
            break
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    with Store(out) as store:
        rows = store.episode_rows()
    assert rows, "the campaign should have finished a few episodes before the kill"
    for r in rows:
        for rel in (r["rrd"], r["mcap"]):
            if rel:
                assert (out / rel).is_file()
    with open(out / rows[0]["mcap"], "rb") as f:
        assert sum(1 for _ in make_reader(f).iter_messages(topics=["/state"])) == rows[0]["steps"]
    pointed = {r["rrd"] for r in rows if r["rrd"]} | {r["mcap"] for r in rows if r["mcap"]}
    finals = {str(p.relative_to(out)) for p in (out / "episodes").glob("*") if not p.name.endswith(".part")}
    assert pointed <= finals



def _recordings(out):
    return sorted(p.name for p in (Path(out) / "episodes").iterdir())


def _pointed(out):
    with Store(out, readonly=True) as store:
        return sorted(Path(r[fmt]).name for r in store.episode_rows() for fmt in ("rrd", "mcap") if r[fmt])


def _stop_before_committing(monkeypatch, index):
    """Ctrl-C as the row of episode ``index`` is about to be committed (its recordings complete)."""
    real = Store.write_episode

    def write_episode(self, result, **kw):
        if result.index == index:
            raise KeyboardInterrupt
        return real(self, result, **kw)
    monkeypatch.setattr(Store, "write_episode", write_episode)


def _stop_between_the_formats(monkeypatch, index):
    """Ctrl-C while episode ``index`` is recorded: its .mcap written, its .rrd not."""
    real = worker.record_episode

    def record_episode(dir, scenario, result, formats=("mcap", "rrd"), seed_info=None):
        if result.index == index and formats == ("rrd",):
            raise KeyboardInterrupt
        return real(dir, scenario, result, formats=formats, seed_info=seed_info)
    monkeypatch.setattr(worker, "record_episode", record_episode)


@pytest.mark.parametrize("stop", [_stop_before_committing, _stop_between_the_formats],
                         ids=["before-the-commit", "between-the-formats"])
def test_an_interrupted_campaign_leaves_no_recording_without_its_row(small_scenario, tmp_path, monkeypatch, stop):
    """``--log all`` stopped by Ctrl-C after an episode was (partly) recorded but before its row was
    committed: that episode's recordings are removed, the committed ones' stay."""
    out = tmp_path / "run"
    stop(monkeypatch, 2)
    with pytest.raises(KeyboardInterrupt):
        run_campaign(small_scenario, "cilqg", 5, 1, 0, out, log="all", progress=False)
    assert _pointed(out) == ["cilqg-0.mcap", "cilqg-0.rrd", "cilqg-1.mcap", "cilqg-1.rrd"]
    assert _recordings(out) == _pointed(out)


def test_a_resume_removes_the_recordings_a_killed_run_left(small_scenario, tmp_path):
    """A run killed between recording an episode and committing it (SIGKILL: nothing of it can
    clean up) leaves recordings the store does not hold; the resume removes them before it starts."""
    out = tmp_path / "run"
    run_campaign(small_scenario, "cilqg", 2, 1, 0, out, log="all", progress=False)
    episodes = out / "episodes"
    (episodes / "cilqg-7.mcap").write_bytes((episodes / "cilqg-0.mcap").read_bytes())
    (episodes / "cilqg-7.rrd.part").write_bytes(b"half")
    (episodes / "cilqg-8.rrd.part.compact").write_bytes(b"half")
    (episodes / "notes.txt").write_text("a user's own file")
    res = run_campaign(small_scenario, out=out, resume=True, episodes=3, jobs=1, progress=False)
    assert res["episodes_run"] == 1
    assert _recordings(out) == sorted(_pointed(out) + ["notes.txt"])
    assert _pointed(out) == [f"cilqg-{i}.{fmt}" for i in range(3) for fmt in ("mcap", "rrd")]

def test_profile_phases_are_disjoint_parts_of_the_total():
    # Structure, not timing (the machine's load varies 3x): in every profiled solve each phase is a
    # set of sub-intervals of the solve, read on the same clock, so the phases are positive and add
    # up to no more than the total; the rest is bookkeeping.  How much of the total the phases
    # explain is a measurement, printed by `cilqg profile`.
    problem = load("two-static").problem()
    for _ in range(5):
        plan = solve(problem, "cilqg", profile=True)
        parts = [plan.profile[p] for p in PHASES]
        assert all(v > 0.0 for v in parts)
        assert sum(parts) <= plan.profile["total"] * (1 + 1e-9)
    out = profile(load("two-static"), "cilqg", runs=3)
    phases = out["phases"]
    assert set(phases) == set(PHASES) | {"bookkeeping"}
    measured = sum(phases[p]["median_ms"] for p in PHASES)
    assert measured + phases["bookkeeping"]["median_ms"] == pytest.approx(out["total_ms"])
    assert sum(ph["share"] for ph in phases.values()) == pytest.approx(1.0)
    assert out["outer_iterations"] >= 1 and out["inner_iterations"] >= out["outer_iterations"]
