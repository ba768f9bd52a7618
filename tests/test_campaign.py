"""`cilqg validate` (montecarlo.campaign) and its results store (montecarlo.store), on a cheap scenario."""
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from montecarlo import cli
from montecarlo.cli import validate as campaign
from montecarlo.loop import simulator
from montecarlo.runs.campaign import run_campaign
from montecarlo.runs.policy import LogPolicy, parse_log_policy
from montecarlo.records import EpisodeResult
from montecarlo.results.stats import SUMMARIZE_KEYS, method_summary
from montecarlo.results.store import Store, has_store
from scenarios.loader import loads

pytestmark = pytest.mark.slow  # runs campaigns

METHODS = "cilqg,gbsp"
EPISODES = 8
TOP_KEYS = {"run_dir", "scenario", "p", "episodes", "elapsed_s", "episodes_per_s", "methods"}
METHOD_KEYS = {"episodes", "failed_episodes", "step_violation", "episode_violation", "collision_rate",
               "control_violation_rate", "nees", "solve_ms", "verdict"}
TIMING = {"solve_ms", "elapsed_s"}


@pytest.fixture(scope="module")
def reference(scenario_file, tmp_path_factory):
    """The uninterrupted in-process run every other run is compared with."""
    out = tmp_path_factory.mktemp("ref") / "run"
    res = run_campaign(scenario_file, METHODS, EPISODES, 1, 0, out, progress=False)
    return out, res


def rows(run_dir):
    """(episode rows, step rows) without the wall-clock columns."""
    with Store(run_dir) as st:
        eps = [{k: v for k, v in r.items() if k not in TIMING} for r in st.episode_rows()]
        steps = [{k: v for k, v in r.items() if k not in TIMING} for r in st.step_rows()]
    return eps, steps


def stats_without_timing(res):
    return {m: {k: v for k, v in s.items() if k != "solve_ms"} for m, s in res["methods"].items()}


def assert_same_run(run_dir, res, ref):
    ref_dir, ref_res = ref
    ref_eps, ref_steps = rows(ref_dir)
    eps, steps = rows(run_dir)
    assert len(ref_eps) == 2 * EPISODES and len(ref_steps) > 2 * EPISODES
    assert eps == ref_eps
    assert steps == ref_steps
    assert stats_without_timing(res) == stats_without_timing(ref_res)


# ------------------------------------------------------------------ determinism across workers/backends
def test_jobs_1_and_2_identical(reference, tmp_path):
    res = run_campaign(reference_scenario(reference), METHODS, EPISODES, 2, 0, tmp_path / "run", progress=False)
    assert res["episodes_run"] == 2 * EPISODES and res["jobs"] == 2
    assert_same_run(tmp_path / "run", res, reference)


def reference_scenario(reference):
    with Store(reference[0]) as st:
        return st.run_meta()["scenario_source"]


def test_dask_local_cluster_matches_loky(reference, tmp_path):
    res = run_campaign(reference_scenario(reference), METHODS, EPISODES, 2, 0, tmp_path / "run", backend="dask",
                       progress=False)
    assert res["backend"] == "dask"
    assert_same_run(tmp_path / "run", res, reference)


def test_dask_scheduler_address_records_in_the_parent(reference, tmp_path):
    """With --scheduler the workers may not share our disk: the parent writes the recordings."""
    pytest.importorskip("mcap")
    import logging
    from distributed import LocalCluster
    out = tmp_path / "run"
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None,
                      silence_logs=logging.ERROR) as cluster:
        res = run_campaign(reference_scenario(reference), "gbsp", 3, None, 0, out, log="all", backend="dask",
                           scheduler=cluster.scheduler_address, progress=False)
    with Store(out) as st:
        eps = st.episode_rows("gbsp")
    assert [r["mcap"] for r in eps] == [f"episodes/gbsp-{i}.mcap" for i in range(3)]
    assert all((out / r["mcap"]).is_file() for r in eps)
    ref_eps, _ = rows(reference[0])
    strip = lambda r: {k: v for k, v in r.items() if k not in TIMING | {"mcap", "rrd"}}  # noqa: E731
    assert [strip(r) for r in eps] == [strip(r) for r in ref_eps if r["method"] == "gbsp"][:3]
    assert res["methods"]["gbsp"]["episodes"] == 3


# ------------------------------------------------------------------ interruption and resume
def test_interrupted_then_resumed_equals_uninterrupted(reference, tmp_path, capsys):
    out = tmp_path / "run"
    scenario = reference_scenario(reference)

    def stop_after_5(method, index, n_done):
        if n_done == 5:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_campaign(scenario, METHODS, EPISODES, 2, 0, out, progress=False, on_episode=stop_after_5)
    err = capsys.readouterr().err
    assert "--resume --out" in err and str(out) in err
    with Store(out) as st:
        done = len(st.episode_rows())
        assert all(st.episode_rows()) and len(st.step_rows()) == sum(r["steps"] for r in st.episode_rows())
    assert 5 <= done < 2 * EPISODES

    res = run_campaign(scenario, out=out, resume=True, jobs=1, progress=False)  # methods/episodes/seed: stored
    assert res["episodes_run"] == 2 * EPISODES - done
    assert_same_run(out, res, reference)

    # lose some episodes (as a crash between commits would), resume again: the same rows come back
    with Store(out) as st:
        for m, i in (("cilqg", 0), ("gbsp", 3), ("gbsp", EPISODES - 1)):
            st.delete_episode(m, i)
        assert st.finished("gbsp") == set(range(EPISODES)) - {3, EPISODES - 1}
    res = run_campaign(scenario, out=out, resume=True, jobs=1, progress=False)
    assert res["episodes_run"] == 3
    assert_same_run(out, res, reference)


def test_resume_of_a_finished_run_runs_nothing(reference, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(reference[0], out)
    res = run_campaign(reference_scenario(reference), out=out, resume=True, jobs=1, progress=False)
    assert res["episodes_run"] == 0 and res["episodes_per_s"] is None
    assert stats_without_timing(res) == stats_without_timing(reference[1])


# ------------------------------------------------------------------ a failing episode
def test_error_in_one_episode_is_recorded_and_the_rest_complete(reference, tmp_path, monkeypatch):
    real_streams, real_sense = simulator.episode_streams, simulator.sense

    def streams(root_seed, index):
        s = real_streams(root_seed, index)
        s["_test_index"] = int(index)
        return s

    def sense(scenario, world, streams):
        if streams.get("_test_index") == 3 and world.t > 0.5:
            raise RuntimeError("injected sensor failure")
        return real_sense(scenario, world, streams)

    monkeypatch.setattr(simulator, "episode_streams", streams)
    monkeypatch.setattr(simulator, "sense", sense)
    res = run_campaign(reference_scenario(reference), "cilqg", 6, 1, 0, tmp_path / "run", progress=False)
    with Store(tmp_path / "run") as st:
        eps = {r["idx"]: r for r in st.episode_rows("cilqg")}
        assert set(eps) == set(range(6)) == st.finished("cilqg")
        bad = eps.pop(3)
        assert bad["status"] == "error"
        assert "Traceback" in bad["error"] and "RuntimeError: injected sensor failure" in bad["error"]
        assert bad["steps"] == 2  # the steps before the failure are kept
        assert all(r["status"] == "ok" and r["error"] == "" and r["steps"] == 8 for r in eps.values())
        assert list(st.arrays("cilqg")["episodes_ok"]) == [True, True, True, False, True, True]
    s = res["methods"]["cilqg"]
    assert s["failed_episodes"] == 1 and s["episodes"] == 5
    assert "failed episode cilqg-3: RuntimeError: injected sensor failure" in campaign._failure_lines(res["store"])


# ------------------------------------------------------------------ the store
def test_store_arrays_feed_summarize(reference):
    with Store(reference[0]) as st:
        meta = st.run_meta()
        a = st.arrays("cilqg")
        assert {"scenario_name", "scenario_text", "scenario_sha256", "seed", "package_version", "methods",
                "episodes", "p", "horizon", "dt", "state_names", "created", "machine", "argv",
                "log_policy"} <= set(meta)
        assert meta["methods"] == ["cilqg", "gbsp"] and meta["episodes"] == EPISODES and meta["horizon"] == 20
        E, K = a["valid"].shape
        assert (E, K) == (EPISODES, 9) and not a["valid"][:, 0].any() and a["valid"][:, 1:].all()
        assert a["state_viol"].shape == (E, K, 2) and a["control_viol"].shape == (E, K, 4)
        assert a["true_state"].shape == (E, K, 4) and a["pred_cov"].shape == (E, K, 2, 2)
        assert list(a["index"]) == list(range(EPISODES))
        v = a["valid"]
        assert np.isfinite(a["pred_mean"][v]).all()  # every step had a plan: its one-step prediction
        # the plan one step ahead predicts the recorded position to within a few of its standard deviations
        err = a["true_state"][v][:, :2] - a["pred_mean"][v]
        sd = np.sqrt(np.diagonal(a["pred_cov"][v], axis1=1, axis2=2))
        assert np.all(np.abs(err) < 6 * sd + 1e-6)
        assert all(isinstance(x, str) and x for x in a["status"][v]) and set(a["status"][~v]) == {""}
        # the campaign's per-method result: the summary of the store, plus the first error (none here)
        scenario = loads(meta["scenario_text"], meta["scenario_source"])
        assert {**method_summary(st, "cilqg", scenario=scenario), "first_error": None} == \
            reference[1]["methods"]["cilqg"]
        assert set(SUMMARIZE_KEYS) <= set(a)

        res = EpisodeResult(method="cilqg", index=0)
        with pytest.raises(Exception):  # a finished episode is never written twice
            st.write_episode(res)


# ------------------------------------------------------------------ logging policy
def test_log_policy_selection():
    p = parse_log_policy("sample:3", 10, 7)
    assert p.sample == frozenset(int(i) for i in np.random.default_rng(7).choice(10, 3, replace=False))
    assert parse_log_policy("none", 10, 0) == LogPolicy("none")
    assert p.spec == "sample:3" and parse_log_policy("violations", 5, 0).spec == "violations"


def test_log_sample_records_the_chosen_episodes(reference, tmp_path, capsys):
    pytest.importorskip("mcap")
    out = tmp_path / "run"
    res = run_campaign(reference_scenario(reference), "cilqg", 4, 1, 5, out, log="sample:2", progress=False)
    chosen = set(int(i) for i in np.random.default_rng(5).choice(4, 2, replace=False))
    with Store(out) as st:
        logged = {r["idx"]: r for r in st.episode_rows("cilqg") if r["mcap"] or r["rrd"]}
    assert set(logged) == chosen
    for i, r in logged.items():
        for fmt in ("mcap", "rrd"):
            if r[fmt] is not None:
                assert r[fmt] == f"episodes/cilqg-{i}.{fmt}" and (out / r[fmt]).is_file()
    assert logged and all(r["mcap"] for r in logged.values())
    assert res["log_policy"] == "sample:2"

    # a resume with another policy records the new episodes under it, and the run keeps its own
    capsys.readouterr()
    res = run_campaign(reference_scenario(reference), "cilqg", 6, 1, 5, out, resume=True, log="none", progress=False,
                       announce=True)
    assert res["log_policy"] == "none" and res["episodes_run"] == 2
    assert ("--log none: for the 2 episodes this resume runs; the 4 stored episodes are not run again, and the run's "
            "own policy stays sample:2") in capsys.readouterr().err   # said, not silently half-applied
    with Store(out) as st:
        meta = st.run_meta()
        assert {r["idx"] for r in st.episode_rows("cilqg") if r["mcap"] or r["rrd"]} == chosen
    assert meta["log_policy"] == "sample:2" and [r["log_policy"] for r in meta["resumes"]] == ["none"]
    assert meta["workers"] == 1 and [(r["workers"], r["backend"]) for r in meta["resumes"]] == [(1, "in-process")]

    # a resume under the run's own sample:K, with more episodes, keeps its draw: K recordings in all
    # (it drew K of the new count again, and recorded up to 2K)
    res = run_campaign(reference_scenario(reference), "cilqg", 12, 1, 5, out, resume=True, progress=False)
    assert res["log_policy"] == "sample:2" and res["episodes_run"] == 6
    with Store(out) as st:
        assert {r["idx"] for r in st.episode_rows("cilqg") if r["mcap"] or r["rrd"]} == chosen
        assert st.run_meta()["log_sample"] == sorted(chosen)


# ------------------------------------------------------------------ the command line
@pytest.mark.parametrize("flags, needle", [
    (["--episodes", "-3"], "--episodes"),
    (["--episodes", "0"], "--episodes"),
    (["--jobs", "0"], "--jobs"),
    (["--seed", "-1"], "--seed"),
    (["--methods", "cilqg,nope"], "--methods"),
    (["--resume"], "--resume"),
    (["--resume", "--out", "missing-dir"], "--resume"),
    (["--log", "sample:0"], "--log"),
    (["--log", "sample:x"], "--log"),
    (["--log", "everything"], "--log"),
    (["--log", "sample:99"], "--log"),
    (["--scheduler", "tcp://127.0.0.1:1"], "--scheduler"),
    (["--backend", "threads"], "--backend"),
])
def test_bad_flags_exit_2_and_write_nothing(scenario_file, tmp_path, monkeypatch, capsys, flags, needle):
    monkeypatch.chdir(tmp_path)
    rc = cli.main(["validate", scenario_file, "--episodes", "4", *flags] if flags[0] != "--episodes"
                  else ["validate", scenario_file, *flags])
    err = capsys.readouterr().err
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and needle in err, err
    assert list(tmp_path.iterdir()) == []  # no run directory, no logs/


def test_refuses_to_overwrite_or_resume_something_else(reference, scenario_file, tmp_path, capsys):
    before = rows(reference[0])
    assert cli.main(["validate", scenario_file, "--out", str(reference[0])]) == 2
    assert "--resume" in capsys.readouterr().err
    assert cli.main(["validate", scenario_file, "--resume", "--out", str(reference[0]), "--seed", "1"]) == 2
    assert "seed" in capsys.readouterr().err
    assert cli.main(["validate", "two-static", "--resume", "--out", str(reference[0])]) == 2
    assert "scenario" in capsys.readouterr().err
    assert rows(reference[0]) == before


def test_a_resume_takes_a_scenario_file_changed_in_its_comments_only(reference, scenario_file, tmp_path, capsys):
    """A comment, a blank line and reordered keys change the file's sha256 but not its scenario: the
    resume goes on with the stored text (and says so); a changed value is still refused."""
    run = tmp_path / "run"
    shutil.copytree(reference[0], run)
    with Store(run) as st:
        before = st.run_meta()
    lines = Path(scenario_file).read_text(encoding="utf-8").splitlines()
    first = next(i for i, line in enumerate(lines) if line.startswith("p ="))
    lines[first], lines[first + 1] = lines[first + 1], lines[first]   # two top-level keys swapped
    edited = tmp_path / "edited.toml"
    edited.write_text("# a note for the next reader\n\n" + "\n".join(lines) + "\n", encoding="utf-8")
    assert loads(edited.read_text(encoding="utf-8")).text != before["scenario_text"]
    assert cli.main(["validate", str(edited), "--resume", "--episodes", str(EPISODES + 1), "--methods", "cilqg",
                     "--out", str(run), "--json"]) == 0
    captured = capsys.readouterr()
    head = captured.err.splitlines()
    assert "comments and layout only" in head[0] and "x 9 episodes, 1 to run" in head[1], captured.err
    with Store(run) as st:
        after = st.run_meta()
        assert st.finished("cilqg") == set(range(EPISODES + 1))
    for key in ("scenario_text", "scenario_sha256", "scenario_name"):
        assert after[key] == before[key]

    changed = tmp_path / "changed.toml"
    changed.write_text(edited.read_text(encoding="utf-8").replace("p = 0.98", "p = 0.97"), encoding="utf-8")
    assert "p = 0.97" in changed.read_text(encoding="utf-8")
    assert cli.main(["validate", str(changed), "--resume", "--out", str(run)]) == 2
    assert "differs from the one stored" in capsys.readouterr().err


def test_a_resume_asking_for_fewer_episodes_says_the_run_keeps_them_all(reference, scenario_file, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(reference[0], run)
    assert cli.main(["validate", scenario_file, "--resume", "--episodes", "3", "--out", str(run), "--json"]) == 0
    captured = capsys.readouterr()
    head = captured.err.splitlines()
    assert "x 3 episodes, 0 to run (6 of them already stored)" in head[0]
    assert head[1] == (f"--episodes 3 is below what this run holds ({EPISODES} episodes of cilqg, {EPISODES} episodes "
                       "of gbsp): none is removed, and the summary counts them all")   # it said their sum
    assert all(m["episodes"] == EPISODES for m in json.loads(captured.out)["methods"].values())
    assert rows(run) == rows(reference[0])


def test_cli_json_and_table(scenario_file, tmp_path, capsys):
    out = tmp_path / "run"
    rc = cli.main(["validate", scenario_file, "--methods", "cilqg", "--episodes", "3", "--jobs", "1", "--seed", "2",
                   "--out", str(out), "--json"])
    captured = capsys.readouterr()
    assert rc == 0
    res = json.loads(captured.out)
    assert TOP_KEYS <= set(res)
    assert res["run_dir"] == str(out) and res["scenario"] == "two-static" and res["p"] == 0.98
    assert res["episodes"] == 3 and res["episodes_per_s"] > 0
    assert set(res["methods"]) == {"cilqg"} and METHOD_KEYS <= set(res["methods"]["cilqg"])
    assert res["methods"]["cilqg"]["episodes"] == 3
    assert has_store(out)

    rc = cli.main(["validate", scenario_file, "--resume", "--out", str(out)])
    table = capsys.readouterr().out
    assert rc == 0
    assert "cilqg" in table and "verdict" in table and "NEES" in table and f"run dir: {out}" in table


def test_episodes_per_method_say_each_methods_count_when_they_differ(reference, scenario_file, tmp_path, capsys):
    """A resume adding a method with fewer episodes, then an episode lost (as an interrupted run
    leaves it): validate's header and the report's first paragraph name each method's count."""
    run = tmp_path / "run"
    shutil.copytree(reference[0], run)
    assert cli.main(["validate", scenario_file, "--resume", "--methods", "cilqr", "--episodes", "2", "--jobs", "1",
                     "--out", str(run)]) == 0
    each = f"episodes per method: cilqg {EPISODES}, gbsp {EPISODES}, cilqr 2 stored (at most {EPISODES} requested)"
    assert f"(each step & constraint violated with probability <= 0.02), {each}, seed 0" in capsys.readouterr().out
    with Store(run) as st:
        st.delete_episode("gbsp", 3)
    assert cli.main(["report", str(run), "--no-screenshots"]) == 0
    capsys.readouterr()
    text = (run / "report.md").read_text()
    assert (f"episodes per method: `cilqg` {EPISODES}, `gbsp` {EPISODES - 1}, `cilqr` 2 stored (at most {EPISODES} "
            "requested), seed 0") in text
    assert f"| episodes per method | at most {EPISODES} requested; stored: cilqg {EPISODES}, gbsp {EPISODES - 1}, " \
           "cilqr 2 |" in text
    assert f"{EPISODES} episodes per method" not in text


def test_a_scenario_without_obstacles_says_there_is_nothing_to_test(tmp_path, capsys):
    """No obstacle, so no state constraint: validate's verdict row and its reason line, and the report
    (without a warning or a NaN), say there is nothing to test instead of "inconclusive"."""
    import warnings
    from conftest import OPEN_ROAD
    from montecarlo.results.stats import NO_STATE_CONSTRAINTS
    toml = tmp_path / "open.toml"
    toml.write_text(OPEN_ROAD)
    out = tmp_path / "run"
    assert cli.main(["validate", str(toml), "--methods", "cilqr", "--episodes", "2", "--jobs", "1", "--log", "none",
                     "--out", str(out)]) == 0
    table = capsys.readouterr().out
    assert next(ln for ln in table.splitlines() if ln.startswith("verdict")).split()[1:] == ["no", "verdict"]
    assert f"cilqr: no verdict: {NO_STATE_CONSTRAINTS}" in table and "inconclusive" not in table
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        assert cli.main(["report", str(out), "--no-screenshots"]) == 0
    text = (out / "report.md").read_text()
    assert f"- `cilqr`: {NO_STATE_CONSTRAINTS}." in text and f"**no verdict: {NO_STATE_CONSTRAINTS}**" in text
    assert not re.search(r"\bnan\b", text) and "| **inconclusive" not in text
