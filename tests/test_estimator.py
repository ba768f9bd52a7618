"""``cilqg validate --estimator crude|is``: the flags, the weighted campaign through the normal
machinery (store, workers, resume), its output, and its estimates against crude Monte Carlo on the
real planner."""
import json
import sqlite3

import numpy as np
import pytest

from montecarlo import cli
from montecarlo.loop.episode import run_episode
from montecarlo.recording.catalog import recorded_episodes
from montecarlo.reporting.data import stored_scenario
from montecarlo.results.compare import compare_runs
from montecarlo.runs import importance
from montecarlo.runs.campaign import run_campaign
from montecarlo.results.store import Store
from montecarlo.runs.importance import read_proposal
from montecarlo.runs.rare import noise_dim, noise_layout, weighted_streams
from scenarios.loader import load

from conftest import SHORT_GAP

PILOT = 30


@pytest.fixture(scope="module")
def gap_file(tmp_path_factory):
    """The short gap (p = 0.9, violations in about one episode of five): a cheap scenario to weigh."""
    path = tmp_path_factory.mktemp("gap") / "gap.toml"
    path.write_text(SHORT_GAP)
    return str(path)


def _rows(run_dir, method="cilqg"):
    """(step rows without wall-clock columns, weights) of a run directory."""
    with Store(run_dir) as st:
        steps = [{k: v for k, v in r.items() if k != "solve_ms"} for r in st.step_rows(method)]
        return steps, [a.tolist() for a in st.weights(method)]


# ------------------------------------------------------------------ flags
@pytest.mark.parametrize("flags, needle", [
    (["--estimator", "nope"], "--estimator"),
    (["--pilot", "40"], "--pilot needs --estimator is"),
    (["--estimator", "crude", "--pilot", "40"], "--pilot needs --estimator is"),
    (["--estimator", "is", "--pilot", "5"], "--pilot must be >= 20"),
    (["--estimator", "is", "--pilot", "x"], "--pilot"),
    (["--estimator", "is", "--until-settled"], "--until-settled"),
    (["--estimator", "nope", "--until-settled"], "--estimator: expected one of crude, is"),
])
def test_bad_estimator_flags_exit_2_and_write_nothing(gap_file, tmp_path, monkeypatch, capsys, flags, needle):
    monkeypatch.chdir(tmp_path)
    rc = cli.main(["validate", gap_file, "--episodes", "4", "--jobs", "1", *flags])
    err = capsys.readouterr().err
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and needle in err, err
    assert list(tmp_path.iterdir()) == []


def test_a_store_without_the_weights_table_still_opens(tmp_path):
    with Store(tmp_path, create=True) as st:
        st.write_run({"p": 0.9})
    db = sqlite3.connect(str(tmp_path / "campaign.sqlite"))
    db.execute("DROP TABLE weights")
    db.commit()
    db.close()
    with Store(tmp_path, readonly=True) as st:                 # an old store, read-only: no weights
        assert [a.size for a in st.weights("cilqg")] == [0, 0, 0]
    with Store(tmp_path) as st:                                # opened for writing: the table is added
        assert [a.size for a in st.weights("cilqg")] == [0, 0, 0]
    with sqlite3.connect(str(tmp_path / "campaign.sqlite")) as db:
        assert db.execute("SELECT count(*) FROM sqlite_master WHERE name = 'weights'").fetchone()[0] == 1


def test_causal_columns_are_the_normals_drawn_before_each_step():
    from montecarlo.runs.rare import causal_columns, noise_layout
    sc = load("dynamic")
    layout = noise_layout(sc)
    cols = causal_columns(sc, layout)
    M = len(sc.moving_obstacles)
    assert cols.shape == (sc.episode_steps, sum(n for _, n in layout.values()))
    first = {name: int(cols[0, off:off + n].sum()) for name, (off, n) in layout.items()}
    assert first == {"initial": 4, "actuator": 2, "sensor": 0, "obstacle": 2 * M + 4 * M}
    assert np.all(cols[1:] >= cols[:-1])                              # later steps see everything earlier ones do
    last = {name: int(cols[-1, off:off + n].sum()) for name, (off, n) in layout.items()}
    assert last == {name: n - (4 if name == "sensor" else 0) for name, (_, n) in layout.items()}
    assert importance.default_pilot(sc) == 2 * (cols.shape[1] + 1)


# ------------------------------------------------------------------ the weighted campaign
@pytest.fixture(scope="module")
def weighted(gap_file, tmp_path_factory):
    """An in-process importance-sampled campaign of 6 episodes."""
    out = tmp_path_factory.mktemp("is") / "run"
    res = run_campaign(gap_file, "cilqg", 6, 1, 0, out, estimator="is", pilot=PILOT, progress=False)
    return out, res


@pytest.mark.slow
def test_weighted_campaign_is_the_same_whatever_jobs_and_resumes_with_its_proposal(weighted, gap_file, tmp_path,
                                                                                    capsys):
    out, res = weighted
    assert res["estimator"] == "is" and res["episodes_run"] == 6
    proposal = importance.proposal_path(out, "cilqg")
    text = proposal.read_text()
    with Store(out) as st:
        meta = st.run_meta()
        idx, log_w, comp = st.weights("cilqg")
    assert meta["estimator"]["name"] == "is" and meta["estimator"]["pilot"] == PILOT
    assert list(idx) == list(range(6)) and np.all(np.isfinite(log_w)) and np.all(log_w <= -np.log(0.1) + 1e-12)
    assert set(comp.tolist()) <= set(range(9)) and (comp > 0).any()
    # two workers: the same episodes, the same weights
    two = tmp_path / "two"
    run_campaign(gap_file, "cilqg", 6, 2, 0, two, estimator="is", pilot=PILOT, progress=False)
    assert importance.proposal_path(two, "cilqg").read_text() == text
    assert _rows(two) == _rows(out)
    # three, then resumed to six: the saved proposal is reused, the rows are the same
    part = tmp_path / "part"
    run_campaign(gap_file, "cilqg", 3, 1, 0, part, estimator="is", pilot=PILOT, progress=False)
    again = run_campaign(gap_file, "cilqg", 6, 1, None, part, resume=True, progress=False)
    assert again["episodes_run"] == 3 and importance.proposal_path(part, "cilqg").read_text() == text
    assert _rows(part) == _rows(out)
    # a resume with another estimator, or another pilot, is refused in one line
    for flags, needle in ((["--estimator", "crude"], "resume it with the same estimator"),
                          (["--pilot", "40"], "resume it without --pilot")):
        assert cli.main(["validate", gap_file, "--resume", "--out", str(part), *flags]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and flags[0] in err[0] and needle in err[0], err
    # a tampered proposal is refused
    importance.proposal_path(part, "cilqg").write_text(text.replace('"alpha0": 0.1', '"alpha0": 0.2'))
    assert cli.main(["validate", gap_file, "--resume", "--out", str(part)]) == 2
    assert "is not the one the campaign stored" in capsys.readouterr().err


@pytest.mark.slow
def test_a_crude_run_labels_its_numbers_and_refuses_a_weighted_resume(gap_file, tmp_path, capsys):
    out = tmp_path / "crude"
    assert cli.main(["validate", gap_file, "--methods", "cilqg", "--episodes", "2", "--jobs", "1", "--out", str(out),
                     "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    s = res["methods"]["cilqg"]
    assert res["estimator"] == "crude" and s["estimator"] == {"name": "crude", "ess": None}
    ev, sv = s["episode_violation"], s["step_violation"]
    assert s["rate_intervals"]["episode_violation"] == {"lower": ev["lower95"], "upper": ev["upper95"], "kind": "exact"}
    assert s["rate_intervals"]["step_violation"] == {"lower": 0.0, "upper": sv["max_rate_upper95"], "kind": "exact"}
    assert s["verdict_detail"]["interval"] == "exact"
    assert cli.main(["validate", gap_file, "--resume", "--out", str(out), "--estimator", "is"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--estimator is" in err[0] and "--estimator crude" in err[0]
    assert not importance.proposal_path(out, "cilqg").exists()
    with Store(out) as st:
        assert "estimator" not in st.run_meta() and st.weights("cilqg")[0].size == 0   # the crude store as ever


@pytest.mark.slow
def test_json_and_table_say_which_estimator_and_a_refusal_is_no_verdict(weighted, capsys):
    out, _ = weighted
    with Store(out) as st:
        source = st.run_meta()["scenario_source"]
    assert cli.main(["validate", source, "--resume", "--out", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    s = res["methods"]["cilqg"]
    assert res["estimator"] == "is" and s["estimator"]["name"] == "is"
    assert set(s["estimator"]["ess"]) == {"worst_pair", "any"}
    assert set(s["estimator"]["ess"]["any"]) == {"failure", "weight"}
    assert {v["kind"] for v in s["rate_intervals"].values()} == {"asymptotic"}
    assert s["verdict_detail"]["interval"] == "asymptotic"
    # six weighted episodes cannot pass the acceptance rule: no verdict, and the reason
    assert s["verdict"] is None and "insufficient effective sample size" in s["no_verdict"]
    assert cli.main(["validate", source, "--resume", "--out", str(out)]) == 0
    table = capsys.readouterr().out
    assert "estimator: importance sampling" in table and "fixed n (IS, asymptotic)" in table
    assert "cilqg: no verdict: " in table and "IS worst pair failure ESS" in table
    assert cli.main(["report", str(out), "--no-screenshots"]) == 0
    capsys.readouterr()
    md = (out / "report.md").read_text()
    section = md[md.index("### Importance sampling"):md.index("\n## ", md.index("### Importance sampling"))]
    assert "pairs aimed at" in section and "α₀ = 0.1" in section and f"pilot of {PILOT}" in section
    assert "failure ESS" in section and "no verdict" in section


# ------------------------------------------------------------------ on the real planner
@pytest.mark.slow
def test_unshifted_proposal_gives_the_crude_episodes_exactly(gap_file, tmp_path, monkeypatch):
    """alpha0 = 1: every weighted episode is drawn from the unshifted component, so it is the crude
    episode of the same (seed, index), weight 1, through the whole campaign machinery."""
    monkeypatch.setattr(importance, "ALPHA0", 1.0)
    run_campaign(gap_file, "cilqg", 4, 1, 3, tmp_path / "is", estimator="is", pilot=PILOT, progress=False)
    run_campaign(gap_file, "cilqg", 4, 1, 3, tmp_path / "crude", progress=False)
    steps, (idx, log_w, comp) = _rows(tmp_path / "is")
    assert idx == [0, 1, 2, 3] and log_w == [0.0] * 4 and comp == [0] * 4
    assert steps == _rows(tmp_path / "crude")[0]


@pytest.mark.slow
def test_weighted_estimates_reproduce_crude_monte_carlo_on_the_real_planner(gap_file, tmp_path, monkeypatch):
    """A weak proposal (half the draws unshifted) on the short gap, where violations are common enough
    for crude Monte Carlo to measure them: the weighted any-violation and worst-pair estimates agree
    with crude estimates from other episodes (another seed), each inside the other's 95 % interval."""
    n = 200
    monkeypatch.setattr(importance, "ALPHA0", 0.5)
    res = run_campaign(gap_file, "cilqg", n, 1, 1, tmp_path / "is", estimator="is", pilot=PILOT, progress=False)
    crude = run_campaign(gap_file, "cilqg", n, 1, 0, tmp_path / "crude", progress=False)
    s, c = res["methods"]["cilqg"], crude["methods"]["cilqg"]
    assert s["failed_episodes"] == c["failed_episodes"] == 0
    ev, cv = s["episode_violation"], c["episode_violation"]
    assert ev["lower95"] <= cv["rate"] <= ev["upper95"], (ev, cv)
    assert cv["lower95"] <= ev["rate"] <= cv["upper95"], (ev, cv)
    assert 0.0 < ev["rate"] < 1.0 and s["rate_intervals"]["episode_violation"]["kind"] == "asymptotic"
    # the worst pair of the weighted run, estimated by crude Monte Carlo too
    k, name = s["verdict_detail"]["worst"]
    with Store(tmp_path / "crude") as st:
        a = st.arrays("cilqg")
        i = st.run_meta()["state_names"].index(name)
    crude_rate = float(np.mean(a["state_viol"][:, k, i] & a["valid"][:, k]))
    lo, hi = s["estimator"]["worst_pair"]["interval"]
    assert lo <= crude_rate <= hi, (crude_rate, lo, hi)
    # the weighted episodes were drawn from the proposal: both components occur, and shifted draws weigh less
    with Store(tmp_path / "is") as st:
        _, log_w, comp = st.weights("cilqg")
    assert (comp == 0).any() and (comp > 0).any()
    assert np.exp(log_w).mean() == pytest.approx(1.0, abs=0.3)     # E_q[w] = 1


@pytest.mark.slow
def test_record_with_the_proposal_replays_the_weighted_episode(weighted, gap_file, tmp_path, capsys):
    run_dir, _ = weighted
    with Store(run_dir, readonly=True) as st:
        stored = [r for r in st.step_rows("cilqg") if r["idx"] == 4]
    proposal = run_dir / "proposal-cilqg.json"
    from montecarlo.runs.importance import scenario_sha256
    assert json.loads(proposal.read_text())["scenario_sha256"] == scenario_sha256(load(gap_file))
    out = tmp_path / "rec"
    assert cli.main(["record", gap_file, "--method", "cilqg", "--episode", "4", "--seed", "0", "--out", str(out),
                     "--proposal", str(proposal)]) == 0
    assert "importance-sampled (component" in capsys.readouterr().out
    rows = recorded_episodes(out, "cilqg")
    assert [r[1] for r in rows] == [4]
    # the recorded episode is the campaign's: the same true states step by step (crude noise would differ)
    sc = load(gap_file)
    ws = weighted_streams(sc, read_proposal(proposal, sc, "cilqg").proposal, 0, 4)
    again = run_episode(sc, "cilqg", 4, 0, streams=ws.streams)
    crude = run_episode(sc, "cilqg", 4, 0)
    got = np.array([s.true_state for s in again.steps])
    want = np.array([np.frombuffer(r["true_state"], "<f8") if isinstance(r["true_state"], bytes) else r["true_state"]
                     for r in stored], float)
    np.testing.assert_array_equal(got, want)
    assert not np.array_equal(np.array([s.true_state for s in crude.steps])[:len(got)], got[:len(crude.steps)])


@pytest.mark.parametrize("content, needle", [(None, "cannot read it"), ("{}", "not a saved importance-sampling"),
                                             ('{"method": "cilqg"}', "not a saved importance-sampling"),
                                             ('{"shifts": [[0.0, 1.0]], "alphas": [1.0]}', "not a saved importance"),
                                             ('{"method": "cilqg", "shifts": [[0.0, 1.0]], "alphas": [1.0]}',
                                              "noise inputs")])
def test_record_with_a_bad_proposal_is_one_line_and_exit_2(gap_file, tmp_path, capsys, content, needle):
    path = tmp_path / "proposal.json"
    if content is not None:
        path.write_text(content)
    rc = cli.main(["record", gap_file, "--method", "cilqg", "--episode", "0", "--seed", "0",
                   "--out", str(tmp_path / "rec"), "--proposal", str(path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and needle in err[0] and "--proposal" in err[0], err
    assert not (tmp_path / "rec").exists()


@pytest.mark.slow
def test_compare_shows_the_weighted_figures_and_the_verdict_validate_gives(weighted, capsys):
    out, res = weighted
    s = res["methods"]["cilqg"]
    vd = s["verdict_detail"]
    (row,) = compare_runs([out], stored_scenario)
    assert (row["estimator"], row["interval"]) == ("is", "asymptotic")
    assert [row[k] for k in ("worst", "worst_rate", "worst_lower", "worst_upper")] == \
        [vd[k] for k in ("worst", "worst_rate", "worst_lower", "worst_upper")]
    assert row["episode_violation"] == s["episode_violation"]["rate"]
    assert row["verdict"] is None and row["no_verdict"] == s["no_verdict"]
    assert cli.main(["compare", str(out)]) == 0
    table = capsys.readouterr().out
    assert f"| no verdict: {s['no_verdict']} |" in table and " (weighted) |" in table
    assert "importance-sampled run (`--estimator is`)" in table


@pytest.mark.slow
def test_weighted_report_prints_the_weighted_rate_and_labels_the_raw_count(weighted):
    out, res = weighted
    ev = res["methods"]["cilqg"]["episode_violation"]
    assert cli.main(["report", str(out), "--no-screenshots"]) == 0
    row = next(ln for ln in (out / "report.md").read_text().splitlines() if ln.startswith("| `cilqg` | 6 | 0 |"))
    assert (f"| {ev['rate']:.4f} [{ev['lower95']:.4f}, {ev['upper95']:.4f}] (weighted; {ev['violations']} of 6 "
            "episodes violated) |") in row
    assert f"{ev['violations']}/6 =" not in row


def test_record_with_another_methods_proposal_is_one_line_and_exit_2(gap_file, tmp_path, capsys):
    """A proposal is fitted on one method's pilot: ``record --method cilqg`` with cilqr's is refused,
    one line naming --proposal, nothing recorded."""
    d = noise_dim(noise_layout(load(gap_file)))
    path = tmp_path / "proposal-cilqr.json"
    path.write_text(json.dumps({"format": 1, "method": "cilqr", "alphas": [0.1, 0.9],
                                "shifts": [[0.0] * d, [0.5] * d]}))
    rc = cli.main(["record", gap_file, "--method", "cilqg", "--episode", "0", "--seed", "0",
                   "--out", str(tmp_path / "rec"), "--proposal", str(path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert err[0] == f"cilqg: error: --proposal {str(path)!r}: a proposal for cilqr, not cilqg"
    assert not (tmp_path / "rec").exists()


@pytest.mark.parametrize("change, argv, needle", [
    ({"scenario_sha256": "0" * 64, "scenario_name": "other"}, [], "fitted on scenario 'other'"),
    ({}, ["--seed", "5"], "the proposal of a campaign of --seed 0, not 5"),
    ({}, ["--episode", "1500000"], "episode 1500000 is a pilot's")], ids=["scenario", "seed", "pilot-episode"])
def test_record_with_a_proposal_of_another_campaign_is_one_line_and_exit_2(gap_file, tmp_path, capsys, change, argv,
                                                                           needle):
    """A proposal belongs to one campaign's scenario and seed, and draws its episodes, not its pilot's:
    another scenario with as many noise inputs, another --seed or a pilot's index recorded an episode
    no campaign drew, labelled importance-sampled."""
    from montecarlo.runs.importance import scenario_sha256
    sc = load(gap_file)
    d = noise_dim(noise_layout(sc))
    rec = {"format": 1, "method": "cilqg", "scenario_name": sc.name, "scenario_sha256": scenario_sha256(sc),
           "pilot": {"episodes": 20, "first_index": 10**6, "failed": 0, "seed": 0},
           "alphas": [0.1, 0.9], "shifts": [[0.0] * d, [0.5] * d], **change}
    path = tmp_path / "proposal-cilqg.json"
    path.write_text(json.dumps(rec))
    flags = {"--episode": "0", "--seed": "0", **dict(zip(argv[::2], argv[1::2]))}
    rc = cli.main(["record", gap_file, "--method", "cilqg", *[x for kv in flags.items() for x in kv],
                   "--out", str(tmp_path / "rec"), "--proposal", str(path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and needle in err[0] and "--proposal" in err[0], err
    assert not (tmp_path / "rec").exists()
    good = {**rec, "scenario_name": sc.name, "scenario_sha256": scenario_sha256(sc)}
    path.write_text(json.dumps(good))
    assert read_proposal(path, sc, "cilqg", seed=0, episode=0).record == good   # the checks refused it, not the file


def test_an_interrupted_pilot_says_that_nothing_was_stored(gap_file, tmp_path, monkeypatch, capsys):
    """Ctrl-C in a pilot printed only 'cilqg: interrupted': no run folder, no resume command, and
    nothing said that the pilot's episodes were lost."""
    from montecarlo.runs import importance

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr(importance, "_fit", interrupted)
    out = tmp_path / "run"
    rc = cli.main(["validate", gap_file, "--methods", "cilqg", "--estimator", "is", "--episodes", "4", "--jobs", "1",
                   "--out", str(out)])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert rc == 130 and err[-1].startswith("campaign interrupted in the pilot of cilqg: this run stored nothing"), err
    assert "cilqg: interrupted" not in err and not out.exists()
    assert not any("ridge regression" in line for line in err)   # the default pilot is large enough
    # a pilot no larger than the noise inputs is said to aim off target, before it runs
    d = noise_dim(noise_layout(load(gap_file)))
    rc = cli.main(["validate", gap_file, "--methods", "cilqg,cilqr", "--estimator", "is", "--pilot", str(d),
                   "--episodes", "4", "--jobs", "1", "--out", str(out)])
    err = [line for line in capsys.readouterr().err.splitlines() if "ridge regression" in line]
    assert rc == 130 and len(err) == 1 and err[0].startswith(f"--pilot {d} is not more than the {d} noise inputs"), err
