"""Defects a new user met in the command line's output: JSON that no reader accepts, files that are not
stores, an until-settled run resumed as a fixed-n one, interrupts without a word, pictures named
anything, a user's scenario passing for a built-in, and refinements skipped in silence."""
import json
import math
import subprocess
import sys
import warnings

import numpy as np
import pytest

from cilqg.oracle import GAP_FLOOR, OracleResult
from montecarlo import cli
from montecarlo.cli import validate as cli_validate
from montecarlo.cli.jsonout import json_text, strict
from montecarlo.results.store import Store
from montecarlo.runs import sequential
from montecarlo.runs.campaign import run_campaign
from montecarlo.runs.sequential import run_until_settled, stops_when_settled
from montecarlo.words import signed
from scenarios.loader import BUILTIN_DIR

TWO_STATIC = (BUILTIN_DIR / "two-static.toml").read_text()


def run_cli(argv, capsys):
    """``(exit status, stdout, stderr lines)`` of ``cilqg argv``."""
    capsys.readouterr()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, [line for line in err.splitlines() if line.strip()]


def no_obstacles(tmp_path):
    """two-static without its obstacles: no state chance constraint at all."""
    head, tail = TWO_STATIC.split("[[obstacles]]", 1)
    path = tmp_path / "empty-road.toml"
    path.write_text(head + tail[tail.index("[episode]"):])
    return path


def strict_loads(text):
    """``json.loads`` that refuses ``Infinity`` and ``NaN``, as every other JSON reader does."""
    def refuse(name):
        raise ValueError(f"not JSON: {name}")
    return json.loads(text, parse_constant=refuse)


# ----------------------------------------------------------------------------- strict JSON
def test_json_text_writes_non_finite_numbers_as_null():
    value = {"a": -math.inf, "b": [np.float64("nan"), np.int64(3), (1.5, np.inf)], "c": np.array([1.0, np.nan])}
    assert strict_loads(json_text(value)) == {"a": None, "b": [None, 3, [1.5, None]], "c": [1.0, None]}
    assert strict({"k": 2.0}) == {"k": 2.0}


def test_plan_json_of_a_scenario_without_obstacles_is_json(tmp_path, capsys):
    path = no_obstacles(tmp_path)
    rc, out, lines = run_cli(["plan", path, "--json"], capsys)
    assert rc == 0 and lines == []
    doc = strict_loads(out)  # before: "chance_margin": -Infinity
    assert doc["chance_margin"] is None and doc["control_margin"] < 0
    rc, out, _ = run_cli(["plan", path], capsys)
    assert rc == 0 and "chance_margin  -  " in out and "no state chance constraint" in out and "inf" not in out


@pytest.mark.parametrize("flags, needle", [
    (["--until-settled", "--batch", "10", "--max-episodes", "30"], "--until-settled"),
    (["--estimator", "is", "--pilot", "20", "--episodes", "10"], "--estimator is")], ids=["until-settled", "is"])
def test_a_scenario_without_obstacles_has_nothing_to_settle_or_aim_at(flags, needle, tmp_path, capsys):
    """A sequential test and an importance-sampling proposal need state constraints: they crashed
    (ZeroDivisionError over 0 pairs, after the first batch was stored, so the folder could not be
    resumed or compared; a reshape of 0 columns) where a fixed-n run says it has no verdict."""
    path = no_obstacles(tmp_path)
    out = tmp_path / "run"
    rc, _, lines = run_cli(["validate", path, "--methods", "cilqr", "--jobs", "1", "--out", out, *flags], capsys)
    assert rc == 2 and len(lines) == 1 and needle in lines[0] and "no obstacle" in lines[0], lines
    assert not out.exists()


# ----------------------------------------------------------------------------- files that are not stores
@pytest.mark.parametrize("contents", [b"hello\n", b""], ids=["not-sqlite", "empty"])
def test_a_file_that_is_not_a_store_is_one_line_and_stays_untouched(contents, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    store = run / "campaign.sqlite"
    store.write_bytes(contents)
    for argv in (["compare", run], ["validate", "two-static", "--resume", "--out", run, "--jobs", "1"],
                 ["report", run]):
        rc, out, lines = run_cli(argv, capsys)  # before: a traceback of sqlite3, exit 1 (compare, resume)
        assert rc == 2 and len(lines) == 1, (argv, lines)
        assert "is not a" in lines[0] and "campaign store" in lines[0] and str(store) in lines[0], lines[0]
    assert store.read_bytes() == contents
    assert sorted(p.name for p in run.iterdir()) == ["campaign.sqlite"]


def test_compare_and_replay_name_a_file_that_is_not_a_run(tmp_path, capsys):
    path = tmp_path / "scenario.toml"
    path.write_text(TWO_STATIC)
    for argv in (["compare", path], ["replay", path, "--print"]):
        rc, _, lines = run_cli(argv, capsys)
        assert rc == 2 and len(lines) == 1 and "a file, not a run directory or a campaign store" in lines[0], lines


def test_replay_takes_the_store_file_of_a_run(small_scenario, tmp_path, capsys):
    out = tmp_path / "run"
    run_campaign(small_scenario, "cilqr", 2, 1, 0, out, log="all", progress=False)
    rc_dir, by_dir, _ = run_cli(["replay", out, "--print"], capsys)
    rc_file, by_file, lines = run_cli(["replay", out / "campaign.sqlite", "--print"], capsys)
    assert rc_dir == rc_file == 0 and lines == [] and by_file == by_dir and ".rrd" in by_file


# ----------------------------------------------------------------------------- scenarios and run folders
def test_check_refuses_a_zero_measurement_floor(tmp_path, capsys):
    path = tmp_path / "exact.toml"  # at a standstill R = floor I: zero makes the innovation covariance singular
    path.write_text(TWO_STATIC.replace("measurement_floor = 1e-6", "measurement_floor = 0.0", 1))
    assert "measurement_floor = 0.0" in path.read_text()
    rc, _, lines = run_cli(["check", path], capsys)
    assert rc == 2 and len(lines) == 1 and "noise.measurement_floor" in lines[0] and "(0, " in lines[0], lines


def test_a_new_campaign_refuses_a_folder_holding_other_files(tmp_path, capsys):
    folder = tmp_path / "logs"
    (folder / "an-earlier-run").mkdir(parents=True)
    rc, _, lines = run_cli(["validate", "two-static", "--episodes", "1", "--jobs", "1", "--out", folder], capsys)
    assert rc == 2 and len(lines) == 1 and "holds other files and no campaign store" in lines[0], lines
    assert [p.name for p in folder.iterdir()] == ["an-earlier-run"]


# ----------------------------------------------------------------------------- until settled, interrupted
def _interrupting(after, call=1):
    """`run_campaign` that raises Ctrl-C after ``after`` committed episodes of its ``call``-th call."""
    calls = []

    def run(*args, **kw):
        calls.append(1)
        if len(calls) == call:
            def stop(method, index, n_done):
                if n_done >= after:
                    raise KeyboardInterrupt
            kw["on_episode"] = stop
        return run_campaign(*args, **kw)
    return run


@pytest.mark.slow
def test_a_resume_continues_the_until_settled_test_interrupted_in_its_first_batch(
        small_scenario, tmp_path, capsys, monkeypatch):
    whole = run_until_settled(small_scenario, "cilqr", max_episodes=12, batch=4, jobs=1, seed=2,
                              out=tmp_path / "whole", progress=False)
    out = tmp_path / "cut"
    monkeypatch.setattr(sequential, "run_campaign", _interrupting(2))
    with pytest.raises(KeyboardInterrupt):
        run_until_settled(small_scenario, "cilqr", max_episodes=12, batch=4, jobs=1, seed=2, out=out, progress=False)
    hints = [line for line in capsys.readouterr().err.splitlines() if "resume with" in line]
    assert len(hints) == 1, hints  # before: two, the first of which resumed a fixed-n campaign
    assert "; 2 episodes of this run committed, 2 in the store " in hints[0], hints
    assert stops_when_settled(out)  # the test's state is stored before its first episode
    monkeypatch.undo()
    rc, stdout, _ = run_cli(["validate", small_scenario, "--resume", "--out", out, "--jobs", "1", "--json"], capsys)
    assert rc == 0
    resumed = json.loads(stdout)["methods"]["cilqr"]
    for key in ("verdict", "episodes", "stopping"):
        assert resumed[key] == whole["methods"]["cilqr"][key], key
    assert resumed["stopping"]["rule"] == sequential.UNTIL_SETTLED
    rc, _, lines = run_cli(["validate", small_scenario, "--resume", "--out", out, "--episodes", "30"], capsys)
    assert rc == 2 and "--episodes: the run in" in lines[0] and "stops when its verdict is settled" in lines[0]


@pytest.mark.slow
def test_an_until_settled_run_counts_all_its_batches(small_scenario, tmp_path, capsys, monkeypatch):
    """Interrupted in its third batch, an until-settled run said '1 episode of this run committed,
    9/12 in the store' (its batch's count, and the batch's target as the total), and every batch of
    one invocation was stored as a resume of its own."""
    out = tmp_path / "run"
    monkeypatch.setattr(sequential, "run_campaign", _interrupting(1, call=3))
    with pytest.raises(KeyboardInterrupt):
        run_until_settled(small_scenario, "cilqr", max_episodes=12, batch=4, jobs=1, seed=2, out=out, progress=False)
    hints = [line for line in capsys.readouterr().err.splitlines() if "resume with" in line]
    assert len(hints) == 1 and "; 9 episodes of this run committed, 9 in the store " in hints[0], hints
    monkeypatch.undo()
    with Store(out, readonly=True) as st:
        assert st.run_meta()["resumes"] == []   # one invocation, three batches
    done = run_until_settled(small_scenario, None, jobs=1, out=out, resume=True, progress=False)
    with Store(out, readonly=True) as st:
        assert len(st.run_meta()["resumes"]) == 1 and st.count() == 12
    # a budget below what the test has looked at is said, not silently accepted
    capsys.readouterr()
    again = run_until_settled(small_scenario, None, max_episodes=8, jobs=1, out=out, resume=True, progress=False,
                              announce=True)
    err = capsys.readouterr().err
    assert "--max-episodes 8 is below the episodes the test has looked at (cilqr 12): none is removed" in err, err
    assert again["episodes_run"] == 0 and again["methods"]["cilqr"]["verdict"] == done["methods"]["cilqr"]["verdict"]


def test_an_interrupt_before_the_campaign_says_so(monkeypatch, capsys):
    def interrupted(hint):
        def campaign(*a, **k):
            exc = KeyboardInterrupt()
            if hint:
                exc.resume_hint_printed = True
            raise exc
        return campaign
    for hint, expected in ((False, ["cilqg: interrupted"]), (True, [])):
        monkeypatch.setattr(cli_validate, "_campaign", lambda args, h=hint: interrupted(h))
        rc, _, lines = run_cli(["validate", "two-static", "--episodes", "1"], capsys)
        assert (rc, lines) == (130, expected)


LOAD_AND_INTERRUPT = """
import builtins, os, signal
real = builtins.__import__
def importing(name, *args, **kw):
    if name == "cilqg.interrupts":  # the first import after the command line's handler is set
        os.kill(os.getpid(), signal.SIGINT)
    return real(name, *args, **kw)
builtins.__import__ = importing
import montecarlo.cli
print("loaded")
"""


def test_ctrl_c_while_the_command_line_loads_is_one_line():
    proc = subprocess.run([sys.executable, "-c", LOAD_AND_INTERRUPT], capture_output=True, text=True, timeout=120)
    assert (proc.returncode, proc.stdout, proc.stderr.strip()) == (130, "", "cilqg: interrupted")


def test_the_version(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["--version"])
    assert exit_.value.code == 0 and capsys.readouterr().out.startswith("cilqg ")


# ----------------------------------------------------------------------------- bench, plan, optimality
def test_bench_names_a_users_scenario_by_its_file(tmp_path, capsys):
    path = tmp_path / "my-two-static.toml"  # another layout under the built-in's name
    path.write_text(TWO_STATIC.replace("[[25.0, 3.3], [31.0, 3.3]", "[[26.0, 3.3], [31.0, 3.3]", 1))
    assert path.read_text() != TWO_STATIC
    rc, out, _ = run_cli(["bench", "--runs", "1", "--methods", "cilqg", "--scenarios", f"{path},two-static"], capsys)
    assert rc == 0
    mine, builtin = [line for line in out.splitlines() if line.split()[1:2] == ["cilqg"]]
    assert mine.startswith(str(path)) and not mine.rstrip().endswith("ms")  # no paper figure beside it
    assert builtin.startswith("two-static ") and builtin.rstrip().endswith("ms")
    assert "1 cold solve each" in out and "solve time [ms]" in out   # the columns' unit
    # --json carries the paper's figure too, for the built-in alone
    rc, out, _ = run_cli(["bench", "--runs", "1", "--methods", "cilqg", "--scenarios", f"{path},two-static",
                          "--json"], capsys)
    rows = strict_loads(out)
    assert [r["paper_ms"] for r in rows] == [None, {"mean": 5.56, "std": 0.93}]


def test_a_refinement_that_cannot_be_made_says_why(capsys):
    rc, out, _ = run_cli(["plan", "dynamic", "--method", "gbsp", "--refine"], capsys)
    assert rc == 0 and "not refined (--refine): gbsp's constraints are soft penalties" in out
    rc, out, _ = run_cli(["plan", "dynamic", "--method", "gbsp", "--refine", "--json"], capsys)
    assert json.loads(out)["not_refined"] == "gbsp's constraints are soft penalties"
    rc, out, _ = run_cli(["plan", "dynamic", "--method", "gbsp"], capsys)
    assert rc == 0 and "not refined" not in out


def test_the_oracle_gives_no_relative_gap_to_a_cost_near_zero():
    def result(cost, start, changed=0):
        return OracleResult(method="cilqg", cost=cost, ipopt_cost=cost, start_cost=start, max_constraint=-1.0,
                            start_max_constraint=-1.0, status="Solve_Succeeded", success=True, iterations=1,
                            solves=1, features_changed=changed, defect=0.0, states=None, controls=None, cov=None,
                            seconds=0.0)
    assert result(2.0, 2.5).gap == pytest.approx(0.25)
    assert math.isnan(result(GAP_FLOOR / 10, 1e-4).gap)  # before: a gap of +1.2e16 %
    assert result(2.0, 2.5).settled and not result(2.0, 2.5, changed=4).settled


def test_a_finished_campaign_leaves_its_store_alone_in_its_folder(small_scenario, tmp_path, capsys):
    out = tmp_path / "run"
    for extra in ([], ["--resume", "--episodes", "2"]):
        rc, _, _ = run_cli(["validate", small_scenario, "--methods", "cilqr", "--episodes", "1", "--jobs", "1",
                            "--out", out, *extra], capsys)
        assert rc == 0
        # before: campaign.sqlite-wal and -shm too, left by the read-only look at the failures
        assert sorted(p.name for p in out.iterdir()) == ["campaign.sqlite"]


def test_plan_says_when_a_chance_constraint_does_not_hold_and_keeps_a_tiny_margins_sign(capsys):
    rc, out, _ = run_cli(["plan", "two-static", "--method", "cilqr"], capsys)  # untightened: over the margin
    assert rc == 0 and "(> 0: a state chance constraint does not hold under the closed-loop belief)" in out
    assert "holds as planned" not in out
    # an active constraint: a margin of about -1e-9, which '-0.0000' and '+0.0000' both misread
    rc, out, _ = run_cli(["plan", "two-static", "--refine", "--json"], capsys)
    margin = json.loads(out)["chance_margin"]
    rc, out, _ = run_cli(["plan", "two-static", "--refine"], capsys)
    assert rc == 0 and "0.0000" not in out and f"chance_margin  {margin:+.1e}  (<= 0: every state" in out
    assert -5e-5 < margin < 0
    assert [signed(v) for v in (-5.6e-06, 0.0, 0.0123, None)] == ["-5.6e-06", "+0.0000", "+0.0123", "-"]


@pytest.mark.slow
def test_until_settled_and_weighted_summaries_say_how_far_the_vehicles_got(small_scenario, tmp_path, capsys):
    """validate printed "reached stop distance / mean time  -" for both: their summaries had no progress."""
    for extra in (["--until-settled", "--batch", "4", "--max-episodes", "4"],
                  ["--estimator", "is", "--pilot", "20", "--episodes", "4"]):
        out = tmp_path / extra[0].strip("-")
        rc, stdout, _ = run_cli(["validate", small_scenario, "--methods", "cilqr", "--jobs", "1", "--out", out,
                                 "--json", *extra], capsys)
        assert rc == 0
        progress = json.loads(stdout)["methods"]["cilqr"]["progress"]
        assert 0.0 <= progress["reached_stop"] <= 1.0, extra


def test_a_report_names_its_store_by_its_absolute_path(small_scenario, tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    run_campaign(small_scenario, "cilqr", 1, 1, 0, out, progress=False)
    monkeypatch.chdir(tmp_path)
    rc, _, _ = run_cli(["report", "run", "--no-screenshots"], capsys)  # a relative path, as a user types it
    text = (out / "report.md").read_text()
    assert rc == 0 and f"`{out / 'campaign.sqlite'}`" in text and f"cilqg replay {out} " in text
    # the violated steps by replan status list CILQR too (its plans expect nothing: no belief), as its plot does
    assert "| `cilqr` | `converged` | " in text and " | — | — | " in text


def test_a_campaign_keeps_its_scenario_file_by_its_absolute_path(small_scenario, tmp_path, monkeypatch, capsys):
    """The report's re-run command named the scenario file as typed to validate, relative to where it ran."""
    import shutil
    work = tmp_path / "work"
    work.mkdir()
    shutil.copy(small_scenario, work / "mine.toml")
    monkeypatch.chdir(work)
    rc, _, _ = run_cli(["validate", "mine.toml", "--methods", "cilqr", "--episodes", "1", "--jobs", "1",
                        "--out", "run"], capsys)
    assert rc == 0
    monkeypatch.chdir(tmp_path)
    rc, _, _ = run_cli(["report", "work/run", "--no-screenshots"], capsys)
    text = (work / "run" / "report.md").read_text()
    assert rc == 0 and f"`cilqg record {work / 'mine.toml'} --method METHOD" in text


def test_plan_says_what_of_an_infeasible_plan_a_vehicle_cannot_do(tmp_path, capsys):
    """dynamic with a moving obstacle of kilometre-wide uncertainty (the loader's limit): no plan is
    feasible, and the least violating one asks for -99 m/s^2 and reverses.  `plan` says so; in closed
    loop the vehicle is commanded within the bounds (`simulator.command`)."""
    text = (BUILTIN_DIR / "dynamic.toml").read_text()
    text = text.replace("cov0_std = [0.2, 0.2]", "cov0_std = [1000.0, 1000.0]")
    text = text.replace("cov_rate_std = [0.3, 0.3]", "cov_rate_std = [1000.0, 1000.0]")
    path = tmp_path / "fog.toml"
    path.write_text(text)
    rc, out, _ = run_cli(["plan", path], capsys)
    assert rc == 0 and "cilqg: infeasible" in out
    assert "its acceleration leaves its bounds (" in out and "against [-4, 2]): in closed loop it is commanded" in out
    assert "its speed goes below 0" in out
    rc, out, _ = run_cli(["plan", "dynamic"], capsys)
    assert rc == 0 and "leaves its bounds" not in out and "below 0" not in out
    # in closed loop: the summary counts the steps commanded within the bounds instead of the plan's control
    rc, out, _ = run_cli(["validate", path, "--methods", "cilqg", "--episodes", "1", "--jobs", "1",
                          "--out", tmp_path / "run", "--json"], capsys)
    limited = json.loads(out)["methods"]["cilqg"]["commands_limited"]
    assert rc == 0 and 0.2 < limited <= 1.0
    rc, out, _ = run_cli(["compare", tmp_path / "run"], capsys)
    assert rc == 0


def test_scenarios_format_prints_the_file_format(capsys):
    """The format was documented only in the loader's docstring, out of reach of a user who installed
    the package; `cilqg scenarios --format` prints it, every table of a scenario file included."""
    rc, out, _ = run_cli(["scenarios", "--format"], capsys)
    assert rc == 0 and out.startswith("File format\n")
    for table in ("[vehicle]", "[noise]", "[initial]", "[reference]", "[bounds]", "[cost]", "[solver]",
                  "[[obstacles]]", "[[moving_obstacles]]", "[episode]"):
        assert table in out, table
    assert "Errors." in out
