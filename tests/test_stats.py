"""Tests of montecarlo.stats against textbook values, scipy identities and simulation."""
import json

import numpy as np
import pytest
from scipy.stats import beta, binom, binomtest, chi2, norm

from montecarlo.results.stats import (clopper_pearson, nees_band, rate_with_interval, sidak, summarize,
                              verdict)


def mc_tol(p, reps, z=4.0):
    """Monte-Carlo tolerance on an empirical frequency of ``reps`` draws with probability ``p``."""
    return z * np.sqrt(p * (1 - p) / reps)


# --------------------------------------------------------------------------- Clopper-Pearson
def test_cp_textbook_values():
    assert clopper_pearson(0, 10) == pytest.approx((0.0, 0.3085), abs=1e-4)
    assert clopper_pearson(5, 10) == pytest.approx((0.1871, 0.8129), abs=1e-4)
    assert clopper_pearson(10, 10) == pytest.approx((0.6915, 1.0), abs=1e-4)
    # k = 0 one-sided: 1 - alpha**(1/n) (the "rule of three" family); k = n two-sided: (alpha/2)**(1/n)
    assert clopper_pearson(0, 10, side="upper") == pytest.approx((0.0, 1 - 0.05 ** 0.1), abs=1e-12)
    assert clopper_pearson(0, 300, side="upper")[1] == pytest.approx(3 / 300, rel=0.01)
    assert clopper_pearson(20, 20)[0] == pytest.approx(0.025 ** (1 / 20), abs=1e-12)
    assert clopper_pearson(20, 20, side="lower") == pytest.approx((0.05 ** (1 / 20), 1.0), abs=1e-12)


@pytest.mark.parametrize("k,n", [(1, 7), (3, 40), (17, 50), (99, 100), (0, 1), (1, 1)])
@pytest.mark.parametrize("conf", [0.9, 0.95, 0.999])
def test_cp_matches_beta_binomtest_and_duality(k, n, conf):
    lo, hi = clopper_pearson(k, n, conf)
    a = 1 - conf
    ref = binomtest(k, n).proportion_ci(confidence_level=conf, method="exact")
    assert (lo, hi) == pytest.approx((ref.low, ref.high), abs=1e-10)
    if 0 < k:
        assert lo == pytest.approx(beta.ppf(a / 2, k, n - k + 1), abs=1e-12)
        assert binom.sf(k - 1, n, lo) == pytest.approx(a / 2, rel=1e-6)   # P(X >= k | lo) = a/2
    if k < n:
        assert hi == pytest.approx(beta.ppf(1 - a / 2, k + 1, n - k), abs=1e-12)
        assert binom.cdf(k, n, hi) == pytest.approx(a / 2, rel=1e-6)      # P(X <= k | hi) = a/2


def test_cp_one_sided_vs_two_sided_and_vectorised():
    k = np.array([0, 1, 5, 9, 10])
    n = 10
    lo2, hi2 = clopper_pearson(k, n, 0.90, side="two")
    _, hi1 = clopper_pearson(k, n, 0.95, side="upper")
    lo1, _ = clopper_pearson(k, n, 0.95, side="lower")
    # a one-sided bound at c is the two-sided bound at 2c - 1
    np.testing.assert_allclose(hi1, hi2, atol=1e-12)
    np.testing.assert_allclose(lo1, lo2, atol=1e-12)
    # one-sided at c is tighter than two-sided at c (strictly, away from the edges)
    _, hi95 = clopper_pearson(k, n, 0.95, side="two")
    assert np.all(hi1[:-1] < hi95[:-1]) and hi1[-1] == hi95[-1] == 1.0
    assert np.all(clopper_pearson(k, n, 0.95, side="upper")[0] == 0.0)
    assert np.all(clopper_pearson(k, n, 0.95, side="lower")[1] == 1.0)
    assert clopper_pearson(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        clopper_pearson(1, 2, side="both")


@pytest.mark.parametrize("p,n", [(0.02, 100), (0.1, 50), (0.5, 30), (0.003, 400)])
def test_cp_coverage_on_bernoulli_streams(p, n):
    rng = np.random.default_rng(1234)
    reps = 20000
    k = (rng.random((reps, n)) < p).sum(axis=1)
    _, up = clopper_pearson(k, n, 0.95, side="upper")
    lo, hi = clopper_pearson(k, n, 0.95, side="two")
    tol = mc_tol(0.05, reps)
    assert np.mean(up >= p) >= 0.95 - tol
    assert np.mean((lo <= p) & (p <= hi)) >= 0.95 - tol


# --------------------------------------------------------------------------- Šidák and verdict
def test_sidak():
    assert sidak(0.95, 1) == pytest.approx(0.95)
    assert sidak(0.95, 20) ** 20 == pytest.approx(0.95)
    assert sidak(0.95, 20) > 0.997


def test_familywise_false_violation_rate_exact_and_simulated():
    m, n, target = 10, 300, 0.05
    # exact, from scipy.stats.binom only: L(k) > t  <=>  P(X >= k | t) < 1 - c  (CP duality)
    x = np.arange(n + 1)

    def p_violated(c):
        flag = binom.sf(x - 1, n, target) < 1 - c
        per_pair = binom.pmf(x, n, target)[flag].sum()
        return 1 - (1 - per_pair) ** m

    assert p_violated(sidak(0.95, m)) <= 0.05
    assert p_violated(0.95) > 0.10          # without the correction the family error is far worse
    rng = np.random.default_rng(7)
    reps = 400
    hits = sum(verdict(rng.binomial(n, target, m), n, target)["verdict"] == "violated"
               for _ in range(reps))
    assert hits / reps <= 0.05 + mc_tol(0.05, reps, z=3.0)


def test_verdict_holds_and_violated():
    rng = np.random.default_rng(3)
    shape = (30, 3)
    low = verdict(rng.binomial(5000, 0.002, shape), 5000, 0.02)
    assert low["verdict"] == "holds" and low["pairs"] == 90
    assert low["worst_upper"] <= 0.02 and low["episodes_to_settle"] is None
    counts = rng.binomial(500, 0.002, shape)
    counts[17, 1] = 100                      # one pair at 20 % against a 2 % target
    hi = verdict(counts, 500, 0.02)
    assert hi["verdict"] == "violated" and hi["worst"] == (17, 1)
    assert hi["worst_rate"] == pytest.approx(0.2) and hi["worst_lower"] > 0.02
    assert hi["pair_confidence"] == pytest.approx(0.95 ** (1 / 90))
    json.dumps(hi)


def test_verdict_untested_pairs_and_ties():
    counts = np.array([2, 1, 0, 0])
    n = np.array([200, 100, 0, 300])
    v = verdict(counts, n, 0.05)
    assert v["pairs"] == 3
    assert v["worst"] == (0,)                # same rate 1 %: more trials -> stronger evidence (larger L)
    assert verdict(np.zeros(3), np.zeros(3), 0.05)["verdict"] == "inconclusive"
    # a step that few episodes reach does not become the worst pair by a chance high rate
    v = verdict(np.array([1, 31]), np.array([10, 1000]), 0.02)
    assert v["worst"] == (1,) and v["worst_rate"] == pytest.approx(0.031) and v["verdict"] == "violated"


def _scaled_verdict(rates, n_new, target):
    counts = np.array([round(r * n_new) for r in rates])
    return verdict(counts, n_new, target)["verdict"]


@pytest.mark.parametrize("worst_count,n,target,decisive", [
    (2, 200, 0.02, "holds"),       # observed 1 % against 2 %
    (9, 300, 0.02, "violated"),    # observed 3 % against 2 %
    (1, 40, 0.10, "holds"),
])
def test_episodes_to_settle_is_a_minimal_boundary(worst_count, n, target, decisive):
    counts = np.zeros(10, int)
    counts[[0, 4]] = [1, 1]
    counts[6] = worst_count
    v = verdict(counts, n, target)
    assert v["verdict"] == "inconclusive"
    n_settle = v["episodes_to_settle"]
    assert isinstance(n_settle, int) and n_settle > 1
    rates = counts / n
    assert _scaled_verdict(rates, n_settle, target) == decisive
    assert _scaled_verdict(rates, n_settle - 1, target) == "inconclusive"


def test_episodes_to_settle_none_cases():
    assert verdict([4, 1], 200, 0.02)["episodes_to_settle"] is None            # r == target
    v = verdict([20_000_001], 10**9, 0.02)                                     # needs ~1e17
    assert v["verdict"] == "inconclusive" and v["episodes_to_settle"] is None


def test_rate_with_interval():
    r = rate_with_interval(5, 10)
    assert r == pytest.approx({"rate": 0.5, "lower95": 0.1871, "upper95": 0.8129}, abs=1e-4)
    assert set(rate_with_interval(1, 10, 0.99)) == {"rate", "lower95", "upper95"}
    assert rate_with_interval(0, 0)["rate"] is None


# --------------------------------------------------------------------------- NEES
def test_nees_band_values_and_coverage():
    assert nees_band(4, 1) == pytest.approx((chi2.ppf(0.025, 4), chi2.ppf(0.975, 4)))
    assert nees_band(4, 1) == pytest.approx((0.4844, 11.1433), abs=1e-4)
    rng = np.random.default_rng(11)
    reps, runs = 20000, 25
    avg = rng.chisquare(4, (reps, runs)).mean(axis=1)
    lo, hi = nees_band(4, runs)
    inside = np.mean((lo <= avg) & (avg <= hi))
    assert abs(inside - 0.95) <= mc_tol(0.05, reps)


# --------------------------------------------------------------------------- summarize
TOP_KEYS = {"episodes", "failed_episodes", "step_violation", "episode_violation",
            "time_average_violation", "collision_rate", "control_violation_rate", "nees",
            "solve_ms", "verdict", "verdict_detail", "per_step"}


def gaussian_campaign(p_true, E, K, seed, n_failed=0):
    """Scalar x ~ N(mu, sigma^2) per (episode, step), constraint x <= b with
    Pr(x > b) = p_true exactly; the last ``n_failed`` episodes error out (filled with garbage)."""
    rng = np.random.default_rng(seed)
    mu, sigma = 1.0, 0.5
    b = mu + sigma * norm.isf(p_true)
    assert 1 - norm.cdf((b - mu) / sigma) == pytest.approx(p_true)
    x = rng.normal(mu, sigma, (E, K))
    valid = np.ones((E, K), bool)
    valid[: E // 10, K - 2:] = False                     # a tenth of the episodes stop early
    state_viol = (x > b)[:, :, None] & valid[:, :, None]
    ok = np.ones(E, bool)
    ok[E - n_failed:] = False
    state_viol[~ok] = True
    control = np.zeros((E, K, 4), bool)
    control[:, 0, 2] = rng.random(E) < 0.1
    collision = np.zeros((E, K), bool)
    collision[:3, 1] = True
    nees = np.where(valid, rng.chisquare(4, (E, K)), np.nan)
    solve = np.where(valid, rng.gamma(2.0, 5.0, (E, K)), np.nan)
    return dict(episodes_ok=ok, state_viol=state_viol, valid=valid, control_viol=control,
                collision=collision, nees=nees, solve_ms=solve)


@pytest.mark.parametrize("p_true,expected", [(0.005, "holds"), (0.06, "violated")])
def test_summarize_linear_gaussian(p_true, expected):
    E, K = 2000, 5
    data = gaussian_campaign(p_true, E, K, seed=int(p_true * 1e4))
    s = summarize(**data, p=0.98, state_names=["x<=b"])
    assert s["verdict"] == expected
    assert s["episodes"] == E and s["failed_episodes"] == 0
    # per-episode violation probability, accounting for the early-stopped tenth
    p_ep = 0.9 * (1 - (1 - p_true) ** K) + 0.1 * (1 - (1 - p_true) ** (K - 2))
    ev = s["episode_violation"]
    assert ev["lower95"] <= p_ep <= ev["upper95"]
    assert all(u >= p_true for u in s["per_step"]["upper95"])      # Šidák-corrected pair bounds
    assert s["step_violation"]["max_rate_upper95"] >= p_true
    assert s["step_violation"]["worst_constraint"] == "x<=b"
    assert s["per_step"]["trials"] == [E] * (K - 2) + [E - E // 10] * 2
    assert abs(s["time_average_violation"] - p_true) < 4 * np.sqrt(p_true / (E * K * 0.96))
    assert s["collision_rate"] == pytest.approx(3 / E)
    assert s["nees"]["mean"] == pytest.approx(4.0, abs=0.15)
    assert s["nees"]["band95"] == pytest.approx(list(nees_band(4, E)))
    solve = data["solve_ms"][data["valid"]]
    assert s["solve_ms"]["p95"] == pytest.approx(np.percentile(solve, 95))
    assert s["solve_ms"]["max"] == pytest.approx(solve.max())


def test_summarize_keys_json_and_failed_episodes_excluded():
    E, K = 300, 6
    data = gaussian_campaign(0.03, E, K, seed=5, n_failed=40)
    s = summarize(**data, p=0.95, state_names=["wall"])
    json.loads(json.dumps(s, allow_nan=False))
    assert set(s) == TOP_KEYS
    assert set(s["step_violation"]) == {"max_rate", "max_rate_upper95", "worst_step",
                                        "worst_constraint"}
    assert set(s["nees"]) == {"mean", "band95"}
    assert set(s["solve_ms"]) == {"mean", "p50", "p95", "p99", "max"}
    assert set(s["per_step"]) == {"violation_rate", "upper95", "violations", "trials", "nees_mean"}
    assert len(s["per_step"]["violation_rate"]) == K
    assert s["verdict_detail"]["worst"][1] == "wall"
    assert s["episodes"] == E - 40 and s["failed_episodes"] == 40
    ok = data["episodes_ok"]
    only_ok = summarize(**{k: v[ok] for k, v in data.items()}, p=0.95, state_names=["wall"])
    assert {k: v for k, v in s.items() if k != "failed_episodes"} == \
        {k: v for k, v in only_ok.items() if k != "failed_episodes"}
    assert s["episode_violation"]["rate"] < 0.5          # the garbage all-violated episodes are gone


def test_summarize_no_ok_episodes():
    data = gaussian_campaign(0.03, 20, 4, seed=9, n_failed=20)
    s = summarize(**data, p=0.95)
    json.dumps(s, allow_nan=False)
    assert s["episodes"] == 0 and s["failed_episodes"] == 20
    # nothing measured is no verdict at all (not "inconclusive", which promises more episodes would settle it)
    assert s["verdict"] is None and "20 failed" in s["no_verdict"]
    assert s["episode_violation"]["rate"] is None and s["collision_rate"] is None
    assert s["time_average_violation"] is None and s["nees"]["mean"] is None
    assert s["step_violation"]["max_rate"] is None
    assert s["per_step"]["violation_rate"] == [None] * 4


def test_min_trials_is_where_zero_violations_first_hold():
    from montecarlo.results.stats import min_trials
    for target, c in [(0.02, 0.95), (0.02, 0.95 ** (1 / 120)), (0.001, 0.99)]:
        n = min_trials(target, c)
        assert clopper_pearson(0, n, c, "upper")[1] <= target < clopper_pearson(0, n - 1, c, "upper")[1]
    assert min_trials(0.02, 0.95) == 149  # ln(0.05) / ln(0.98) = 148.3


def test_undersampled_pairs_are_counted_not_blocking_holds():
    # 60 pairs with 20,000 trials and 1 % violations, and 3 pairs reached by 50 episodes without a
    # violation: those can never show "holds" (they need min_trials), so they are left out and counted
    counts = np.array([200] * 60 + [0] * 3, float)
    trials = np.array([20000] * 60 + [50] * 3, float)
    v = verdict(counts, trials, 0.02)
    assert v["verdict"] == "holds" and v["undersampled"] == 3 and v["pairs"] == 63
    assert 50 < v["min_trials"] < 20000
    # an undersampled pair still counts as evidence of violation
    v = verdict(np.array([200] * 60 + [30], float), np.array([20000] * 60 + [50], float), 0.02)
    assert v["verdict"] == "violated" and v["worst"] == (60,)
    # nothing decidable: inconclusive, never holds
    v = verdict(np.zeros(3), np.full(3, 50.0), 0.02)
    assert v["verdict"] == "inconclusive" and v["undersampled"] == 3


def test_progress_summary_counts_episodes_that_ended_early():
    from montecarlo.results.stats import progress_summary
    valid = np.zeros((4, 11), bool)
    for e, steps in enumerate([4, 6, 10, 8]):   # the third ran out of steps (episode_steps = 10)
        valid[e, 1:steps + 1] = True             # column k = step k (column 0 unused), as the store lays it out
    ok = np.array([True, True, True, False])     # a failed episode is not measured
    pr = progress_summary(ok, valid, episode_steps=10, dt=0.1)
    assert pr["reached_stop"] == pytest.approx(2 / 3)
    assert pr["time_to_stop_s"]["mean"] == pytest.approx(0.5) and pr["time_to_stop_s"]["p50"] == pytest.approx(0.5)
    none = progress_summary(ok, np.ones((4, 11), bool), 10, 0.1)  # every episode ran out of steps
    assert none["reached_stop"] == 0.0 and none["time_to_stop_s"]["mean"] is None


def test_worst_pair_ties_go_to_the_pair_with_most_trials():
    # no violation anywhere: every lower bound and rate is 0, and the pair shown is the best-measured one,
    # not a late step one episode reached (whose upper bound would read 95 %)
    v = verdict(np.zeros(4), np.array([500.0, 400.0, 20.0, 1.0]), 0.02)
    assert v["worst"] == (0,) and v["worst_upper"] < 0.1


def _constraint_free_arrays(E=3, K=5):
    """`Store.arrays`-like arrays of ``E`` episodes of ``K - 1`` steps on a road without obstacles:
    no state constraint (``C = 0``)."""
    valid = np.ones((E, K), bool)
    valid[:, 0] = False
    return {"episodes_ok": np.ones(E, bool), "state_viol": np.zeros((E, K, 0), bool), "valid": valid,
            "control_viol": np.zeros((E, K, 4), bool), "collision": np.zeros((E, K), bool),
            "nees": np.full((E, K), 4.0), "solve_ms": np.ones((E, K)), "status": np.full((E, K), "converged", object),
            "blocked_by": np.full((E, K), "", object), "relaxation": np.full((E, K), np.nan),
            "start": np.full((E, K), "warm", object), "index": np.arange(E)}


def test_a_scenario_without_state_constraints_has_no_verdict_and_says_why():
    """No obstacle, no pair to test: not "inconclusive" (whatever more episodes), but no verdict with
    the reason, crude and weighted alike."""
    from montecarlo.results.stats import NO_STATE_CONSTRAINTS
    from montecarlo.results.weighted import weighted_summary
    a = _constraint_free_arrays()
    s = summarize(**{k: a[k] for k in ("episodes_ok", "state_viol", "valid", "control_viol", "collision", "nees",
                                       "solve_ms")}, p=0.98, state_names=[])
    assert s["verdict"] is None and s["verdict_detail"]["verdict"] is None and s["verdict_detail"]["pairs"] == 0
    assert s["no_verdict"] == NO_STATE_CONSTRAINTS and "no obstacle" in NO_STATE_CONSTRAINTS
    assert s["per_step"]["violation_rate"] == [None] * 5 and s["episodes"] == 3
    proposal = {"components": 1, "alpha0": 0.1, "aimed": [], "left_out": 0.0, "pilot": {"episodes": 20}}
    w = weighted_summary(a, (np.arange(3), np.zeros(3), np.zeros(3, int)), 0.98, [], proposal)
    assert w["verdict"] is None and w["no_verdict"] == NO_STATE_CONSTRAINTS


def test_limited_commands_counts_the_measured_steps_commanded_beyond_the_bounds():
    """`stats.limited_commands`: a control at its bound is the planner's own; one beyond it (either
    input, either side) was limited; steps not measured and failed episodes are left out."""
    from types import SimpleNamespace
    from montecarlo.results.stats import limited_commands
    sc = SimpleNamespace(accel_bounds=(-4.0, 2.0), curvature_bounds=(-0.2, 0.2), wheelbase=2.5)
    d = float(np.arctan(0.2 * 2.5))
    control = np.array([[[np.nan, np.nan], [2.0, d], [2.5, 0.0], [0.0, -d - 1e-9]],
                        [[np.nan, np.nan], [-4.0, -d], [-4.1, 0.0], [9.0, 9.0]],
                        [[np.nan, np.nan], [9.0, 0.0], [9.0, 0.0], [9.0, 0.0]]])
    valid = np.array([[False, True, True, True], [False, True, True, False], [False, True, True, True]])
    ok = np.array([True, True, False])
    assert limited_commands(ok, valid, control, sc) == pytest.approx(3 / 5)
    assert limited_commands(np.zeros(3, bool), valid, control, sc) is None
