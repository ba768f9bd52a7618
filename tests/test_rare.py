"""Importance sampling of rare violations (`montecarlo.results.rare`), validated where the truth is known.

The known case: a lateral-deviation closed loop ``x_{k+1} = a x_k + b u_k + s_w xi_w``, measured
``y = x + s_v xi_v``, filtered by a time-varying Kalman filter and driven by ``u = -L (x_hat - r)``,
over ``K`` steps: ``2K`` standard normals per episode.  Everything is linear, so every true state
is ``x_k = A_k . xi + c_k`` exactly (checked against the loop), the margin ``g_k = x_k - wall`` has
``P(g_k > 0) = Phi((c_k - wall) / ||A_k||)``, and a two-gate union has its truth by quadrature.
"""
import numpy as np
import pytest
from scipy.integrate import quad
from scipy.stats import norm

from montecarlo.results.rare import (INSUFFICIENT, MixtureProposal, crude_episodes_needed, fit_linear_margins,
                                     is_episodes_needed, is_estimate, linear_margin_probability, mixture_proposal,
                                     shifts_for_linear_margins)

K = 80                     # steps: 2K = 160 Gaussian inputs per episode
A_, B_, L_, R_ = 1.0, 1.0, 0.4, 0.2
SW, SV, P0 = 0.1, 0.3, 0.01
N, RUNS = 2000, 200


def simulate(xi):
    """True states ``(n, K)`` of the loop for standard normals ``xi`` ``(n, 2K)`` (vectorised)."""
    n = xi.shape[0]
    x, xh, P = np.zeros(n), np.zeros(n), P0
    out = np.empty((n, K))
    for k in range(K):
        u = -L_ * (xh - R_)
        x = A_ * x + B_ * u + SW * xi[:, 2 * k]
        xh, P = A_ * xh + B_ * u, A_ * A_ * P + SW * SW
        gain = P / (P + SV * SV)
        xh = xh + gain * (x + SV * xi[:, 2 * k + 1] - xh)
        P = (1.0 - gain) * P
        out[:, k] = x
    return out


C0 = simulate(np.zeros((1, 2 * K)))[0]                 # (K,) the noise-free states
AK = (simulate(np.eye(2 * K)) - C0).T                  # (K, 2K) x_k = AK[k] . xi + C0[k]
SIGMA = np.linalg.norm(AK, axis=1)


def wall_for(p, k):
    """The wall putting ``P(x_k > wall)`` at exactly ``p``."""
    return C0[k] + SIGMA[k] * norm.isf(p)


def test_the_loop_is_exactly_linear_in_its_noise():
    xi = np.random.default_rng(0).standard_normal((50, 2 * K))
    np.testing.assert_allclose(simulate(xi), xi @ AK.T + C0, rtol=1e-10, atol=1e-12)


def test_shift_puts_the_mean_on_the_failure_boundary_and_the_probability_is_exact():
    k, wall = 50, wall_for(1e-4, 50)
    beta = shifts_for_linear_margins(AK[k], [C0[k] - wall])
    assert beta.shape == (1, 2 * K)
    assert AK[k] @ beta[0] + C0[k] - wall == pytest.approx(0.0, abs=1e-12)
    assert linear_margin_probability(AK[k], [C0[k] - wall])[0] == pytest.approx(1e-4, rel=1e-9)
    assert not shifts_for_linear_margins([[1.0, 2.0]], [0.5]).any()   # violated at the mean: no shift
    with pytest.raises(ValueError, match="row 1"):
        shifts_for_linear_margins([[1.0, 0.0], [0.0, 0.0]], [-1.0, -1.0])


def test_log_weights_are_phi_over_q_bounded_and_average_one():
    shifts = np.array([[2.0, 0.0, 1.0], [-1.0, 3.0, 0.0]])
    q = mixture_proposal(shifts, alpha0=0.2, weights=[3.0, 1.0])
    assert q.alphas == pytest.approx([0.2, 0.6, 0.2])
    xi, log_w = q.sample(np.random.default_rng(1), 200_000)
    phi = lambda z: np.exp(-0.5 * np.sum(z * z, axis=1))   # noqa: E731 (common constant cancels)
    direct = phi(xi) / (0.2 * phi(xi) + 0.6 * phi(xi - shifts[0]) + 0.2 * phi(xi - shifts[1]))
    np.testing.assert_allclose(np.exp(log_w[:1000]), direct[:1000], rtol=1e-12)
    assert log_w.max() <= -np.log(0.2) + 1e-12
    assert np.exp(log_w).mean() == pytest.approx(1.0, abs=0.01)     # E_q[w] = 1
    again, log_again = q.sample(np.random.default_rng(1), 200_000)    # reproducible from the seed
    assert np.array_equal(again, xi) and np.array_equal(log_again, log_w)
    with pytest.raises(ValueError, match="alpha0"):
        mixture_proposal(shifts, alpha0=0.0)


def _runs(proposal, fails, runs=RUNS, n=N, seed=0):
    """``is_estimate`` of ``runs`` independent runs of ``n`` draws; ``fails(xi) -> (n,) bool``."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(runs):
        xi, log_w = proposal.sample(rng, n)
        out.append(is_estimate(fails(xi), log_w))
    return out


def _check_unbiased_and_covering(results, truth):
    est = np.array([r["estimate"] for r in results])
    se_of_mean = est.std(ddof=1) / np.sqrt(len(est))
    assert abs(est.mean() - truth) <= 3 * se_of_mean, (est.mean(), truth, se_of_mean)
    covered = np.mean([r["interval"][0] <= truth <= r["interval"][1] for r in results])
    assert 0.90 <= covered <= 0.99, covered
    return est, covered


@pytest.mark.parametrize("p", [1e-3, 1e-4, 1e-6])
def test_one_pair_is_unbiased_covers_and_beats_crude_monte_carlo(p):
    k = 60
    a, c = AK[k], C0[k] - wall_for(p, k)
    truth = float(linear_margin_probability(a, [c])[0])
    q = mixture_proposal(shifts_for_linear_margins(a, [c]), alpha0=0.1)
    results = _runs(q, lambda xi: xi @ a + c > 0, seed=int(-np.log10(p)))
    _check_unbiased_and_covering(results, truth)
    assert np.mean([r["usable"] for r in results]) >= 0.95
    r = results[0]
    assert r["failure_ess"] >= 100 and r["relative_se"] <= 0.10 and r["kind"] == "asymptotic"
    # (c) efficiency: episodes for a 10 % relative half-width, crude vs weighted.
    crude = crude_episodes_needed(truth, 0.10)
    weighted = np.median([is_episodes_needed(r["estimate"], r["se"], r["n"], 0.10) for r in results])
    assert crude >= 10 * weighted, (crude, weighted)


def _two_gate_truth(ka, kb, p):
    """``P(x_ka > wall_a or x_kb > wall_b)``, each gate at ``p``: ``2p - P(both)``, both by quadrature."""
    rho = AK[ka] @ AK[kb] / (SIGMA[ka] * SIGMA[kb])
    t = norm.isf(p)                               # both standardised thresholds
    both, _ = quad(lambda z: norm.pdf(z) * norm.sf((t - rho * z) / np.sqrt(1 - rho * rho)), t, np.inf,
                   epsabs=0, epsrel=1e-12)
    return 2 * p - both


def test_two_gate_union_is_unbiased_and_covers_its_exact_truth():
    ka, kb, p = 30, 34, 1e-4
    A2 = AK[[ka, kb]]
    c2 = C0[[ka, kb]] - np.array([wall_for(p, ka), wall_for(p, kb)])
    truth = _two_gate_truth(ka, kb, p)
    assert p < truth < 2 * p
    q = mixture_proposal(shifts_for_linear_margins(A2, c2), alpha0=0.1,
                         weights=linear_margin_probability(A2, c2))
    results = _runs(q, lambda xi: np.any(xi @ A2.T + c2 > 0, axis=1), seed=7)
    _check_unbiased_and_covering(results, truth)
    assert crude_episodes_needed(truth, 0.10) >= 10 * is_episodes_needed(
        results[0]["estimate"], results[0]["se"], N, 0.10)


def test_an_episode_stopped_early_weighs_its_drawn_prefix_and_stays_unbiased():
    """The weighted simulator weighs a stopped episode by the mixture restricted to the normals it
    drew.  Here the two-gate episode stops at the first gate when it violates it (it drew the first
    ``2 (ka + 1)`` normals only); the union estimate from the prefix weights covers the exact truth."""
    ka, kb, p = 30, 34, 1e-4
    A2 = AK[[ka, kb]]
    c2 = C0[[ka, kb]] - np.array([wall_for(p, ka), wall_for(p, kb)])
    truth = _two_gate_truth(ka, kb, p)
    q = mixture_proposal(shifts_for_linear_margins(A2, c2), alpha0=0.1, weights=linear_margin_probability(A2, c2))
    m = 2 * (ka + 1)
    prefix = MixtureProposal(shifts=q.shifts[:, :m], alphas=q.alphas)
    rng, results = np.random.default_rng(31), []
    for _ in range(RUNS):
        xi, log_w = q.sample(rng, N)
        g = xi @ A2.T + c2
        stopped = g[:, 0] > 0
        log_w[stopped] = prefix.log_weight(xi[stopped, :m])
        results.append(is_estimate(stopped | (g[:, 1] > 0), log_w))
    _check_unbiased_and_covering(results, truth)


def test_whole_episode_union_matches_crude_monte_carlo_and_its_bounds():
    """Any violation over all K steps (no closed form): a moderate wall against a large crude run,
    and a rare wall against the union bounds ``max_k P_k <= P <= sum_k P_k``."""
    for wall, seed in ((1.05, 3), (1.35, 4)):
        Pk = linear_margin_probability(AK, C0 - wall)
        q = mixture_proposal(shifts_for_linear_margins(AK, C0 - wall), alpha0=0.1, weights=Pk)
        xi, log_w = q.sample(np.random.default_rng(seed), 4 * N)
        r = is_estimate(np.any(simulate(xi) > wall, axis=1), log_w)
        assert r["usable"], r
        assert Pk.max() - 3 * r["se"] <= r["estimate"] <= Pk.sum() + 3 * r["se"]
        if wall < 1.2:
            crude = np.any(simulate(np.random.default_rng(seed + 10).standard_normal((200_000, 2 * K))) > wall, axis=1)
            c_est, c_se = crude.mean(), crude.std(ddof=1) / np.sqrt(crude.size)
            assert abs(r["estimate"] - c_est) <= 3 * np.hypot(r["se"], c_se), (r["estimate"], c_est)


def test_shifts_fitted_on_a_crude_pilot_work_and_a_poor_fit_gets_no_verdict():
    """The pipeline without knowing ``A``: a crude pilot, its margins fitted on its normals, shifts
    aimed along the fit.  The fit is exact when the pilot has more draws than dimensions; a ridge fit
    on a pilot far smaller than the dimension aims off the design point, and the rule refuses."""
    k, p = 60, 1e-4
    wall = wall_for(p, k)
    fails = lambda xi: xi @ AK[k] + C0[k] - wall > 0  # noqa: E731
    pilot = np.random.default_rng(21).standard_normal((400, 2 * K))
    A, c = fit_linear_margins(pilot, simulate(pilot)[:, k] - wall)
    np.testing.assert_allclose(A[0], AK[k], atol=1e-9)
    assert c[0] == pytest.approx(C0[k] - wall, abs=1e-9)
    results = _runs(mixture_proposal(shifts_for_linear_margins(A, c), alpha0=0.1), fails, runs=50, seed=22)
    est = np.array([r["estimate"] for r in results])
    assert abs(est.mean() - p) <= 3 * est.std(ddof=1) / np.sqrt(len(est))
    assert all(r["usable"] for r in results)
    small = pilot[:60]
    A, c = fit_linear_margins(small, simulate(small)[:, k] - wall, ridge=1.0)
    assert A[0] @ AK[k] / (np.linalg.norm(A[0]) * SIGMA[k]) < 0.9                 # a rough direction only
    poor = _runs(mixture_proposal(shifts_for_linear_margins(A, c), alpha0=0.1), fails, runs=20, seed=23)
    assert not any(r["usable"] for r in poor)
    with pytest.raises(ValueError, match="one row per draw"):
        fit_linear_margins(small, np.zeros(5))


def test_a_bad_proposal_or_too_few_draws_gets_no_verdict():
    k, p = 60, 1e-4
    a, c = AK[k], C0[k] - wall_for(p, k)
    good = shifts_for_linear_margins(a, [c])
    fails = lambda xi: xi @ a + c > 0  # noqa: E731
    wrong_way = _runs(mixture_proposal(-good, alpha0=0.1), fails, runs=20, seed=11)
    assert not any(r["usable"] for r in wrong_way)
    assert all(r["reason"] == INSUFFICIENT for r in wrong_way)
    tiny = _runs(mixture_proposal(good, alpha0=0.1), fails, runs=20, n=60, seed=12)
    assert not any(r["usable"] for r in tiny)
    assert all(r["failure_ess"] < 100 for r in tiny)
    # the plain weight ESS would have passed the wrong-way proposal: it is not the criterion
    assert all(r["weight_ess"] > 100 for r in wrong_way)


def test_is_estimate_rejects_mismatched_input_and_returns_plain_types():
    with pytest.raises(ValueError, match="same length"):
        is_estimate([True, False], [0.0])
    r = is_estimate([False, False, False], [0.0, 0.0, 0.0])
    assert r["estimate"] == 0.0 and r["relative_se"] is None and r["variance_ratio"] is None and not r["usable"]
    assert all(type(v) in (float, int, bool, str, list, type(None)) for v in r.values())



def test_is_interval_of_a_probability_lies_in_zero_one():
    """A few heavy weights (two failures weighing 3 in ten draws): the CLT interval P_hat +/- z se
    would reach 1.39 and go below 0; a probability's bounds are clipped to [0, 1], the estimate is not."""
    f = np.array([3.0, 3.0, 0.1, 0.1] + [0.0] * 6)
    ind = f > 0
    log_w = np.log(np.where(ind, f, 1.0))
    r = is_estimate(ind, log_w)
    est, se = f.mean(), f.std(ddof=1) / np.sqrt(f.size)
    assert r["estimate"] == pytest.approx(est) and est + 1.96 * se > 1.0 and est - 1.96 * se < 0.0
    assert r["interval"] == [0.0, 1.0] and all(type(v) is float for v in r["interval"])

# --- weighted closed-loop episodes on the real simulator (montecarlo.runs.rare) -------------------

from montecarlo.loop import simulator as sim                          # noqa: E402
from montecarlo.loop.episode import run_episode                       # noqa: E402
from montecarlo.runs import rare as weighted                          # noqa: E402
from scenarios.loader import load, loads                              # noqa: E402

from conftest import OPEN_ROAD, short_two_static                      # noqa: E402


def _drive(scenario, streams, steps):
    """The simulator's draws of ``steps`` episode steps in the episode's order, with zero controls."""
    world = sim.initial_world(scenario, streams)
    for _ in range(steps):
        sim.observe_obstacles(scenario, world, streams)
        world, _ = sim.advance(scenario, world, np.zeros(2), streams)
        sim.sense(scenario, world, streams)
    return world


def _shifted_proposal(d, seed=0, alpha0=0.1):
    return mixture_proposal(0.3 * np.random.default_rng(seed).standard_normal((3, d)), alpha0=alpha0)


def _first_shifted_index(scenario, proposal, seed):
    return next(i for i in range(50) if weighted.weighted_streams(scenario, proposal, seed, i).component > 0)


def test_weighted_streams_shift_the_crude_normals_over_the_whole_noise_layout():
    sc = load("dynamic")
    layout = weighted.noise_layout(sc)
    d = weighted.noise_dim(layout)
    assert d == 4 + sc.episode_steps * (2 + 4 + 4 * len(sc.moving_obstacles)) + 2 * len(sc.moving_obstacles)
    q = _shifted_proposal(d)
    i = _first_shifted_index(sc, q, 5)
    ws = weighted.weighted_streams(sc, q, 5, i)
    plain = weighted.weighted_streams(sc, mixture_proposal(q.shifts, alpha0=1.0), 5, i)   # never shifted
    assert plain.component == 0
    _drive(sc, ws.streams, sc.episode_steps)
    world0 = _drive(sc, plain.streams, sc.episode_steps)
    for name, (offset, count) in layout.items():          # every coordinate drawn, exactly once
        assert ws.streams[name].count == count
        np.testing.assert_allclose(ws.streams[name].drawn() - plain.streams[name].drawn(),
                                   q.shifts[ws.component - 1, offset:offset + count], atol=1e-12)
    xi = np.concatenate([ws.streams[name].drawn() for name in sim.STREAMS])
    assert ws.log_weight() == pytest.approx(float(q.log_weight(xi[None])[0]), abs=1e-12)
    assert plain.log_weight() == 0.0
    # the unshifted component is the crude episode itself
    crude = _drive(sc, sim.episode_streams(5, i), sc.episode_steps)
    assert np.array_equal(crude.x, world0.x) and np.array_equal(crude.deviation, world0.deviation)
    with pytest.raises(RuntimeError, match="noise layout"):
        ws.streams["sensor"].standard_normal(1)


def test_an_early_stop_weighs_only_the_drawn_coordinates_and_replays_from_its_seed():
    sc = load("dynamic")
    layout = weighted.noise_layout(sc)
    q = _shifted_proposal(weighted.noise_dim(layout), seed=1)
    i = _first_shifted_index(sc, q, 9)
    runs = [weighted.weighted_streams(sc, q, 9, i) for _ in range(2)]
    for ws in runs:
        _drive(sc, ws.streams, 3)
    cols = np.concatenate([np.arange(off, off + runs[0].streams[name].count) for name, (off, _) in layout.items()])
    xi = np.concatenate([runs[0].streams[name].drawn() for name in sim.STREAMS])
    b = q.shifts[:, cols]
    by_hand = -np.log(q.alphas[0] + np.sum(q.alphas[1:] * np.exp(b @ xi - 0.5 * np.sum(b * b, axis=1))))
    assert runs[0].log_weight() == pytest.approx(by_hand, rel=1e-12)
    assert runs[1].component == runs[0].component and runs[1].log_weight() == runs[0].log_weight()
    full = runs[0].xi()                                   # zero-padded beyond the drawn prefix
    assert np.array_equal(full[cols], xi) and np.count_nonzero(np.delete(full, cols)) == 0
    with pytest.raises(ValueError, match="dimensions"):
        weighted.weighted_streams(sc, _shifted_proposal(7), 9, i)


def test_a_weighted_closed_loop_episode_runs_replays_and_defaults_to_the_crude_one():
    sc = loads(OPEN_ROAD)
    d = weighted.noise_dim(weighted.noise_layout(sc))
    q = _shifted_proposal(d, seed=2)
    i = _first_shifted_index(sc, q, 3)
    r1, ws1 = weighted.run_weighted_episode(sc, "cilqg", i, 3, q)
    r2, ws2 = weighted.run_weighted_episode(sc, "cilqg", i, 3, q)
    assert r1.status == "ok" and ws1.component > 0 and np.isfinite(ws1.log_weight())
    assert ws1.log_weight() == ws2.log_weight() and np.array_equal(ws1.xi(), ws2.xi())
    assert all(np.array_equal(a.true_state, b.true_state) for a, b in zip(r1.steps, r2.steps))
    crude = run_episode(sc, "cilqg", i, 3, keep_plans=False)
    r0, ws0 = weighted.run_weighted_episode(sc, "cilqg", i, 3, mixture_proposal(q.shifts, alpha0=1.0))
    assert ws0.log_weight() == 0.0 and len(r0.steps) == len(crude.steps)
    assert all(np.array_equal(a.true_state, b.true_state) for a, b in zip(r0.steps, crude.steps))
    assert not np.array_equal(r1.steps[-1].true_state, crude.steps[-1].true_state)
    ind = weighted.violation_indicators(r1, len(r1.state_names), sc.episode_steps)
    assert ind.shape == (sc.episode_steps, len(r1.state_names))


def test_estimate_violations_gives_every_pair_and_the_any_violation():
    rng = np.random.default_rng(4)
    ind = rng.random((500, 6, 2)) < 0.02
    est = weighted.estimate_violations(ind, np.zeros(500))
    assert len(est["pairs"]) == 6 and len(est["pairs"][0]) == 2
    assert est["pairs"][2][1]["estimate"] == pytest.approx(ind[:, 2, 1].mean())
    assert est["any"]["estimate"] == pytest.approx(ind.reshape(500, -1).any(axis=1).mean())


def test_run_weighted_estimates_every_pair_of_a_real_scenario(tmp_path):
    sc = load(short_two_static(tmp_path, steps=4))
    d = weighted.noise_dim(weighted.noise_layout(sc))
    out = weighted.run_weighted(sc, "cilqg", _shifted_proposal(d, seed=3), 3, 8, pilot=True)
    n_state = len(sc.obstacles) + len(sc.moving_obstacles)
    assert out["episodes"] == 3 and out["failed_episodes"] == 0 and len(out["log_weights"]) == 3
    assert len(out["pairs"]) == sc.episode_steps and len(out["pairs"][0]) == n_state
    assert out["xi"].shape == (3, d) and out["margins"].shape == (3, sc.episode_steps, n_state)
    assert not out["any"]["usable"]                                    # three episodes are no verdict
    q, chosen, _ = weighted.proposal_from_pilot(out["xi"], out["margins"], pairs=2, min_episodes=3)
    assert q.dim == d and len(chosen) == 2 and q.alphas[0] == pytest.approx(0.1)
    pilot = weighted.run_weighted(sc, "cilqg", weighted.crude_proposal(sc), 2, 8)
    assert pilot["log_weights"] == [0.0, 0.0] and pilot["components"] == [0, 0]
    again = weighted.run_weighted(sc, "cilqg", _shifted_proposal(d, seed=3), 3, 8)
    assert again["log_weights"] == out["log_weights"] and again["components"] == out["components"]


def test_a_proposal_from_a_pilot_aims_at_the_most_probable_pairs_and_estimates_the_union():
    wall = 1.35
    pilot = np.random.default_rng(41).standard_normal((400, 2 * K))
    margins = (simulate(pilot) - wall)[:, :, None]
    margins[:100, 70:] = np.nan                          # a quarter of the pilot ended at step 70
    Pk = linear_margin_probability(AK, C0 - wall)
    q, chosen, left_out = weighted.proposal_from_pilot(pilot, margins, pairs=20)
    # exact fits: each chosen pair's true probability, and the top 20 (late steps are near-stationary,
    # so their order is decided by rounding: compare values, not indices)
    assert [p for _, _, p in chosen] == pytest.approx([Pk[k - 1] for k, _, _ in chosen], rel=1e-6)
    assert min(p for _, _, p in chosen) >= np.sort(Pk)[-20] * (1 - 1e-6)
    assert left_out == pytest.approx(Pk.sum() - sum(p for _, _, p in chosen), rel=1e-6)
    q, chosen, left_out = weighted.proposal_from_pilot(pilot, margins, pairs=K)     # the whole union
    assert left_out == 0.0 and len(chosen) == K
    xi, log_w = q.sample(np.random.default_rng(42), 4 * N)
    r = is_estimate(np.any(simulate(xi) > wall, axis=1), log_w)
    assert r["usable"] and Pk.max() - 3 * r["se"] <= r["estimate"] <= Pk.sum() + 3 * r["se"]
    with pytest.raises(ValueError, match="pilot episodes"):
        weighted.proposal_from_pilot(pilot[:5], margins[:5])
