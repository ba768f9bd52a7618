"""Anytime-valid verdicts (montecarlo.results.sequential) and ``cilqg validate --until-settled``
(montecarlo.runs.sequential): the mixture martingale against numerical integration, its error
rate under continuous monitoring by simulation (and the fixed-n Clopper-Pearson test failing it),
its power, the under-sampled pairs, and the batched driver on a cheap scenario."""
import json

import numpy as np
import pytest

from conftest import short_two_static
from scipy.integrate import quad
from scipy.stats import beta

from montecarlo import cli
from montecarlo.results import sequential as sq
from montecarlo.results.stats import clopper_pearson, sidak, summarize
from montecarlo.results.store import Store
from montecarlo.runs.sequential import KEY, run_until_settled

THETA0 = 0.02
ALPHA = 0.05
BATCH, MAX_N = 50, 20_000
LOOKS = np.arange(BATCH, MAX_N + 1, BATCH)          # 400 looks, after every batch of 50 trials
PAIRS = 80
SEQUENCES = 2000
MARGIN = 3.0 * np.sqrt(ALPHA * (1 - ALPHA) / SEQUENCES)   # 3 Monte Carlo standard errors at rate alpha


# ------------------------------------------------------------------ the martingale itself
def _integrated(s, n, upper):
    """``log M`` by direct numerical integration of the likelihood ratio over the truncated prior."""
    a, b = sq.prior(THETA0)

    def f(t):
        return (t / THETA0) ** s * ((1 - t) / (1 - THETA0)) ** (n - s) * beta.pdf(t, a, b)
    if upper:
        return np.log(quad(f, THETA0, 1, points=[0.05, 0.1, 0.3])[0] / beta.sf(THETA0, a, b))
    return np.log(quad(f, 0, THETA0)[0] / beta.cdf(THETA0, a, b))


@pytest.mark.parametrize("s,n", [(0, 1), (1, 1), (0, 10), (1, 10), (3, 20), (10, 40), (0, 300), (12, 200)])
def test_log_m_matches_numerical_integration(s, n):
    assert sq.log_m_plus(s, n, THETA0) == pytest.approx(_integrated(s, n, True), abs=1e-8)
    assert sq.log_m_minus(s, n, THETA0) == pytest.approx(_integrated(s, n, False), abs=1e-8)


def test_log_m_starts_at_zero_and_stays_finite_in_the_far_tails():
    assert sq.log_m_plus(0, 0, THETA0) == pytest.approx(0.0, abs=1e-12)
    assert sq.log_m_minus(0, 0, THETA0) == pytest.approx(0.0, abs=1e-12)
    s = np.array([0, 0, 5000, 20000, 20000])
    n = np.array([20000, 1, 20000, 20000, 20000])
    vals = np.concatenate([sq.log_m_plus(s, n, THETA0), sq.log_m_minus(s, n, THETA0)])
    assert np.all(np.isfinite(vals))
    # all violations: overwhelming evidence of violation, and (polynomially) none of holding
    assert sq.log_m_plus(20000, 20000, THETA0) > 1e4 and sq.log_m_minus(20000, 20000, THETA0) < 0


def test_continued_fraction_tail_agrees_with_scipy_where_both_are_accurate():
    # log sf ~ -392 and log cdf ~ -19: scipy is accurate there, and so must the fallback be
    a, b = 4.0, 20196.0
    cf_sf = sq._log_cdf_cf(np.array([1 - THETA0]), np.array([b]), np.array([a]))[0]
    assert cf_sf == pytest.approx(beta.logsf(THETA0, a, b), rel=1e-10)
    cf_cdf = sq._log_cdf_cf(np.array([THETA0]), np.array([30.0]), np.array([400.0]))[0]
    assert cf_cdf == pytest.approx(beta.logcdf(THETA0, 30.0, 400.0), rel=1e-10)


def test_boundaries_are_the_crossing_counts():
    level = sq.threshold(PAIRS, ALPHA)
    n = np.array([1, 50, 700, 5000])
    s_viol, s_hold = sq.boundaries(n, THETA0, level)
    for nn, sv, sh in zip(n, s_viol, s_hold):
        if sv <= nn:
            assert sq.log_m_plus(sv, nn, THETA0) >= level
        if sv >= 1:
            assert sq.log_m_plus(sv - 1, nn, THETA0) < level
        if sh >= 0:
            assert sq.log_m_minus(sh, nn, THETA0) >= level
        assert sq.log_m_minus(sh + 1, nn, THETA0) < level
    assert s_hold[0] == -1 and s_hold[-1] > 0          # one trial can never show "holds"
    n_min = sq.min_trials_to_hold(THETA0, level)
    assert sq.boundaries([n_min - 1, n_min], THETA0, level)[1].tolist() == [-1, 0]


@pytest.mark.parametrize("s,n", [(60, 2000), (40, 2000), (0, 2000), (3, 10), (5, 5)])
def test_confidence_band_matches_the_test(s, n):
    level = sq.threshold(PAIRS, ALPHA)
    lo, hi = sq.confidence_band(s, n, level, sq.prior(THETA0))
    assert lo <= s / n <= hi
    assert (lo > THETA0) == (sq.log_m_plus(s, n, THETA0) >= level)
    assert (hi < THETA0) == (sq.log_m_minus(s, n, THETA0) >= level)
    if 0 < lo:
        assert sq._log_mixture(s, n, lo, True, sq.prior(THETA0)) == pytest.approx(level, abs=1e-6)
    if hi < 1:
        assert sq._log_mixture(s, n, hi, False, sq.prior(THETA0)) == pytest.approx(level, abs=1e-6)


# ------------------------------------------------------------------ error rate under continuous monitoring
def _cp_boundary(n, confidence):
    """Fewest violations with a one-sided Clopper-Pearson lower bound (beta.ppf) above THETA0."""
    lo, hi = np.zeros_like(n), n + 1
    while np.any(hi > lo):
        mid = (lo + hi) // 2
        up = clopper_pearson(mid, n, confidence, "lower")[0] > THETA0
        lo, hi = np.where(up, lo, mid + 1), np.where(up, mid, hi)
    return hi


@pytest.fixture(scope="module")
def null_monitoring():
    """``SEQUENCES`` campaigns of ``PAIRS`` independent pairs, every rate exactly THETA0, each test
    looked at after every batch: did it EVER declare "violated"?"""
    rng = np.random.default_rng(20240601)
    mixture = sq.boundaries(LOOKS, THETA0, sq.threshold(PAIRS, ALPHA))[0]
    cp_sidak = _cp_boundary(LOOKS, sidak(1 - ALPHA, PAIRS))
    cp_bonferroni = _cp_boundary(LOOKS, 1 - ALPHA / PAIRS)
    counts = np.zeros((SEQUENCES, PAIRS), np.int64)
    ever = {name: np.zeros(SEQUENCES, bool) for name in ("mixture", "cp_sidak", "cp_bonferroni")}
    for j in range(len(LOOKS)):
        counts += rng.binomial(BATCH, THETA0, size=counts.shape)
        worst = counts.max(axis=1)
        ever["mixture"] |= worst >= mixture[j]
        ever["cp_sidak"] |= worst >= cp_sidak[j]
        ever["cp_bonferroni"] |= worst >= cp_bonferroni[j]
    return {name: float(v.mean()) for name, v in ever.items()}


def test_mixture_test_keeps_its_level_under_continuous_monitoring(null_monitoring):
    assert null_monitoring["mixture"] <= ALPHA + MARGIN


def test_fixed_n_clopper_pearson_fails_under_continuous_monitoring(null_monitoring):
    # valid at one fixed n, the exact test rejects a true promise far more often than alpha when
    # it is looked at after every batch and stopped at the first rejection
    assert null_monitoring["cp_sidak"] > 3 * ALPHA
    assert null_monitoring["cp_bonferroni"] > 3 * ALPHA


def test_single_pair_both_directions_keep_their_level():
    """One pair at exactly THETA0 with level log(1/alpha): neither "violated" nor "holds" is ever
    declared with probability above alpha."""
    rng = np.random.default_rng(7)
    reps = 20_000
    s_viol, s_hold = sq.boundaries(LOOKS, THETA0, sq.threshold(1, ALPHA))
    counts = np.zeros(reps, np.int64)
    viol, hold = np.zeros(reps, bool), np.zeros(reps, bool)
    for j in range(len(LOOKS)):
        counts += rng.binomial(BATCH, THETA0, size=reps)
        viol |= counts >= s_viol[j]
        hold |= counts <= s_hold[j]
    margin = 3.0 * np.sqrt(ALPHA * (1 - ALPHA) / reps)
    assert viol.mean() <= ALPHA + margin
    assert hold.mean() <= ALPHA + margin


# ------------------------------------------------------------------ power: how soon it settles
def _first_look(decided):
    """Index of the first True along axis 1 (len if never)."""
    return np.where(decided.any(axis=1), decided.argmax(axis=1), decided.shape[1])


def test_a_3_percent_pair_is_found_violated_long_before_10000_trials():
    """One pair at 3 % among 120 (threshold log(120/alpha)): the worst case, no other pair helps."""
    rng = np.random.default_rng(3)
    reps, m = 1000, 120
    s_viol = sq.boundaries(LOOKS, THETA0, sq.threshold(m, ALPHA))[0]
    counts = np.cumsum(rng.binomial(BATCH, 0.03, size=(reps, len(LOOKS))), axis=1)
    first = _first_look(counts >= s_viol)
    assert np.mean(first < len(LOOKS)) > 0.99                  # settled within 20,000 trials
    n_used = LOOKS[np.minimum(first, len(LOOKS) - 1)]
    assert n_used.mean() < 5000                                # far fewer than 10,000 on average


def test_a_1_percent_campaign_is_shown_to_hold():
    rng = np.random.default_rng(1)
    reps, m = 300, 120
    s_hold = sq.boundaries(LOOKS, THETA0, sq.threshold(m, ALPHA))[1]
    counts = np.zeros((reps, m), np.int64)
    settled = np.zeros((reps, len(LOOKS)), bool)
    for j in range(len(LOOKS)):
        counts += rng.binomial(BATCH, 0.01, size=counts.shape)
        settled[:, j] = counts.max(axis=1) <= s_hold[j]        # every pair's log M- crossed
    first = _first_look(settled)
    assert np.mean(first < len(LOOKS)) > 0.99
    assert LOOKS[np.minimum(first, len(LOOKS) - 1)].mean() < 9000     # about 7,000: the last of 120 pairs


# ------------------------------------------------------------------ the verdict on (step, constraint) arrays
def test_verdict_follows_the_boundaries():
    rng = np.random.default_rng(11)
    level = sq.threshold(PAIRS, ALPHA)
    for _ in range(20):
        n = int(rng.integers(50, 5000))
        counts = rng.binomial(n, rng.choice([0.005, 0.02, 0.04]), size=(PAIRS // 2, 2))
        vd = sq.sequential_verdict(counts, n, n, THETA0, PAIRS, ALPHA, max_episodes=MAX_N)
        s_viol, s_hold = sq.boundaries(np.array([n]), THETA0, level)
        expect = ("violated" if counts.max() >= s_viol[0] else "holds" if counts.max() <= s_hold[0]
                  else "inconclusive")
        assert vd["verdict"] == expect
        assert vd["interval"] == "anytime-valid" and vd["threshold"] == pytest.approx(level)
        assert vd["worst_log_m_plus"] == pytest.approx(sq.log_m_plus(counts.max(), n, THETA0))


def _campaign(episodes, reach, rate, steps=10, constraints=2, seed=0):
    """(counts (K, C), trials (K,)) of ``episodes`` episodes: step ``k`` (1..steps) reached with
    probability ``reach[k-1]``, each constraint violated there with probability ``rate``."""
    rng = np.random.default_rng(seed)
    trials = np.zeros(steps + 1, np.int64)
    trials[1:] = rng.binomial(episodes, reach)
    counts = np.zeros((steps + 1, constraints), np.int64)
    counts[1:] = rng.binomial(trials[1:, None], rate, size=(steps, constraints))
    return counts, trials


def test_rarely_reached_steps_are_undersampled_and_do_not_block_holds():
    steps, c = 10, 2
    m = steps * c
    reach = np.array([1.0] * 7 + [0.01, 0.002, 0.0])            # the last 3 steps: episodes ended before
    counts, trials = _campaign(4000, reach, 0.0, steps, c)
    n_min = sq.min_trials_to_hold(THETA0, sq.threshold(m, ALPHA))
    vd = sq.sequential_verdict(counts, trials[:, None], 4000, THETA0, m, ALPHA, max_episodes=MAX_N)
    assert trials[8] * MAX_N / 4000 < n_min                     # even at the budget: too few
    assert vd["verdict"] == "holds"
    assert vd["pairs"] == m and vd["undersampled"] == 3 * c and vd["decidable"] == 7 * c
    assert vd["undersampled_from_step"] == 8
    # without a budget a reached pair keeps growing: it must be shown too, so no verdict yet
    vd = sq.sequential_verdict(counts, trials[:, None], 4000, THETA0, m, ALPHA, max_episodes=None)
    assert vd["verdict"] == "inconclusive" and vd["undersampled"] == 1 * c


def test_a_step_reached_by_a_growing_share_must_be_shown_before_holds():
    steps, c = 10, 2
    reach = np.array([1.0] * 9 + [0.3])                        # step 10: 30 %, enough by the budget
    counts, trials = _campaign(1000, reach, 0.0, steps, c)
    vd = sq.sequential_verdict(counts, trials[:, None], 1000, THETA0, steps * c, ALPHA, max_episodes=MAX_N)
    assert trials[10] < vd["min_trials"] and vd["verdict"] == "inconclusive" and vd["undersampled"] == 0


def test_an_undersampled_pair_can_still_show_violated():
    steps, c = 10, 2
    counts, trials = _campaign(2000, np.array([1.0] * 9 + [0.02]), 0.0, steps, c)
    counts[10, 1] = trials[10]                                  # always violated on the rare step
    vd = sq.sequential_verdict(counts, trials[:, None], 2000, THETA0, steps * c, ALPHA, max_episodes=MAX_N)
    assert vd["verdict"] == "violated" and vd["worst"] == (10, 1) and vd["worst_lower"] > THETA0


def test_pairs_are_fixed_up_front():
    counts, trials = _campaign(100, np.ones(10), 0.0)
    with pytest.raises(ValueError, match="pairs"):
        sq.sequential_verdict(counts, trials[:, None], 100, THETA0, 5, ALPHA)
    vd = sq.sequential_verdict(np.zeros((1, 2)), np.zeros(1), 0, THETA0, 20, ALPHA)
    assert vd["verdict"] == "inconclusive" and vd["undersampled"] == 20 and vd["worst"] is None


def test_mark_fixed_n_labels_the_exact_verdict():
    E, K, C = 30, 4, 2
    valid = np.ones((E, K), bool)
    valid[:, 0] = False
    s = summarize(np.ones(E, bool), np.zeros((E, K, C), bool), valid, np.zeros((E, K, 4), bool),
                  np.zeros((E, K), bool), np.full((E, K), 4.0), np.ones((E, K)), p=0.98)
    out = sq.mark_fixed_n(s)
    assert out["stopping"] == {"rule": "fixed-n", "decided_at_episode": None}   # 30 episodes: inconclusive
    assert out["verdict_detail"]["interval"] == "exact"
    json.dumps(out, allow_nan=False)


# ------------------------------------------------------------------ the batched driver on a cheap scenario
@pytest.fixture(scope="module")
def hopeless_scenario(tmp_path_factory):
    """two-static with a 20-step horizon, 8-step episodes and a lower-box margin of 30 m that
    covers the start: every step violates it, so the test settles on "violated" in a few batches."""
    return short_two_static(tmp_path_factory.mktemp("scenario"), name="hopeless.toml",
                            subs=[(r"(\[25\.0, -2\.0\]\]  # counter-clockwise corners \[m\]\nmargin = )2\.2", r"\g<1>30.0")])


@pytest.fixture(scope="module")
def settled_run(hopeless_scenario, tmp_path_factory):
    """Budget 4 (not settled), then resumed with budget 12 in batches of 4: settles at 12."""
    out = tmp_path_factory.mktemp("seq") / "run"
    first = run_until_settled(hopeless_scenario, "cilqr", max_episodes=4, batch=4, jobs=1, out=out, progress=False)
    second = run_until_settled(hopeless_scenario, None, max_episodes=12, jobs=1, out=out, resume=True,
                               progress=False)
    return out, first, second


@pytest.mark.slow
def test_driver_stops_at_the_budget_when_not_settled(settled_run):
    _, first, _ = settled_run
    s = first["methods"]["cilqr"]
    assert first["episodes_run"] == 4 and s["episodes"] == 4
    assert s["verdict"] == "inconclusive" and s["stopping"] == {"rule": "until-settled", "decided_at_episode": None}


@pytest.mark.slow
def test_driver_resumes_and_stops_once_settled(settled_run):
    out, _, second = settled_run
    s = second["methods"]["cilqr"]
    assert second["episodes_run"] == 8 and s["episodes"] + s["failed_episodes"] == 12
    assert s["verdict"] == "violated" and s["verdict_detail"]["interval"] == "anytime-valid"
    assert s["stopping"] == {"rule": "until-settled", "decided_at_episode": 12}
    with Store(out) as st:
        state = st.run_meta()[KEY]
        assert st.finished("cilqr") == set(range(12))
    ms = state["methods"]["cilqr"]
    assert state["pairs"] == 8 * 2 and state["batch"] == 4 and state["max_episodes"] == 12
    assert (ms["rule"], ms["alpha"], ms["verdict"], ms["decided_at_episode"]) == ("until-settled", ALPHA, "violated", 12)
    assert [h["n"] for h in ms["history"]] == [4, 8, 12]
    assert [h["verdict"] for h in ms["history"]] == ["inconclusive", "inconclusive", "violated"]
    lp = [h["worst_log_m_plus"] for h in ms["history"]]
    assert lp[-1] >= state["threshold"] > lp[1]


@pytest.mark.slow
def test_cli_json_and_table_after_settling(settled_run, capsys):
    out, _, second = settled_run
    assert cli.main(["validate", "two-static", "--until-settled", "--resume", "--out", str(out)]) == 2
    assert "differs" in capsys.readouterr().err                 # not the stored scenario
    with Store(out, readonly=True) as st:
        scenario = st.run_meta()["scenario_source"]
    # a settled campaign resumed with a larger budget runs nothing more
    assert cli.main(["validate", scenario, "--until-settled", "--resume", "--out", str(out),
                     "--max-episodes", "40", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    s = res["methods"]["cilqr"]
    assert res["episodes_run"] == 0 and s["stopping"] == {"rule": "until-settled", "decided_at_episode": 12}
    assert s["verdict_detail"]["interval"] == "anytime-valid"
    assert set(second["methods"]["cilqr"]) <= set(s)
    assert cli.main(["validate", scenario, "--until-settled", "--resume", "--out", str(out)]) == 0
    table = capsys.readouterr().out
    assert "stopping rule" in table and "anytime-valid: settled at 12" in table


@pytest.mark.parametrize("argv,flag", [
    (["--until-settled", "--episodes", "10"], "--episodes"),
    (["--batch", "10"], "--until-settled"),
    (["--max-episodes", "10"], "--until-settled"),
    (["--until-settled", "--batch", "0"], "--batch"),
    (["--until-settled", "--max-episodes", "0"], "--max-episodes"),
    (["--until-settled", "--log", "sample:3"], "--log"),
])
def test_cli_usage_errors(argv, flag, tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["validate", "two-static", "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and flag in err[0]
    assert not out.exists()


def test_interrupted_campaign_continues_from_its_stored_looks(hopeless_scenario, tmp_path, monkeypatch, capsys):
    """Ctrl-C during the second batch keeps the first look; ``--resume`` finishes the same looks."""
    from montecarlo.runs import sequential as driver
    out, calls, real = tmp_path / "run", [], driver.run_campaign

    def interrupted(*args, **kwargs):
        calls.append(kwargs)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)
    monkeypatch.setattr(driver, "run_campaign", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_until_settled(hopeless_scenario, "cilqr", max_episodes=8, batch=4, jobs=1, out=out, progress=False)
    hints = [line for line in capsys.readouterr().err.splitlines() if "resume with:" in line]
    assert len(hints) == 1 and f"--resume --out {out}" in hints[0]  # a plain --resume continues the test
    with Store(out) as st:
        assert [h["n"] for h in st.run_meta()[KEY]["methods"]["cilqr"]["history"]] == [4]
    monkeypatch.setattr(driver, "run_campaign", real)
    res = run_until_settled(hopeless_scenario, None, jobs=1, out=out, resume=True, progress=False)
    with Store(out) as st:
        ms = st.run_meta()[KEY]["methods"]["cilqr"]
    assert [h["n"] for h in ms["history"]] == [4, 8] and ms["episodes"] == 8
    assert res["methods"]["cilqr"]["episodes"] + res["methods"]["cilqr"]["failed_episodes"] == 8


def test_cli_fixed_n_json_and_table_name_their_stopping_rule(hopeless_scenario, tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["validate", hopeless_scenario, "--methods", "cilqr", "--episodes", "3", "--jobs", "1",
                     "--out", str(out), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)["methods"]["cilqr"]
    settled = 3 if s["verdict"] != "inconclusive" else None
    assert s["stopping"] == {"rule": "fixed-n", "decided_at_episode": settled}
    assert s["verdict_detail"]["interval"] == "exact"
    assert cli.main(["validate", hopeless_scenario, "--resume", "--out", str(out)]) == 0
    assert "fixed n (exact CP)" in capsys.readouterr().out


@pytest.mark.slow
def test_compare_shows_the_until_settled_verdict_validate_gives(settled_run, tmp_path, capsys):
    """compare took a fixed-n verdict over every stored episode: a Clopper-Pearson bound looked at after
    every batch, which the until-settled test exists to avoid; it now shows the test's own."""
    from montecarlo import cli
    from montecarlo.reporting.data import stored_scenario
    from montecarlo.results.compare import compare_runs
    out, _, second = settled_run
    (row,) = compare_runs([out], stored_scenario)
    s, vd = second["methods"]["cilqr"], second["methods"]["cilqr"]["verdict_detail"]
    assert (row["verdict"], row["stopping"], row["episodes"]) == (s["verdict"], "until-settled", s["episodes"])
    assert [row[k] for k in ("worst", "worst_rate", "worst_upper")] == [vd[k] for k in ("worst", "worst_rate",
                                                                                       "worst_upper")]
    assert cli.main(["compare", str(out)]) == 0
    assert "| violated, until settled (" in capsys.readouterr().out
