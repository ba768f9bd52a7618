"""CILQG-CL's motion under the truth's non-reversing clamp (notes N30, `model.clamped_acceleration`).

The clamp's moments against samples of the truth's acceleration, their derivatives and the
Jacobians against central differences, the structured products with ``A[2, 2] != 1`` bit for bit
against the dense ones, the one-step mean and covariance against Monte Carlo of the truth's step at
a standstill, and the model without the clamp (the paper's methods, and CILQG-CL at speed) as it was.
"""
import numpy as np
import pytest

from cilqg import linalg, model
from cilqg.problem import METHODS, get_method, motion_clamp
from scenarios.loader import load

DT, L, SA = 0.2, 2.5, 0.3

#: (a, v): commands at and near a standstill, from hard braking to a start, z = (a + v/T)/sigma_a in -13 .. 7
CASES = [(0.0, 0.0), (-0.3, 0.0), (0.2, 0.0), (-4.0, 0.0), (0.0, 0.05), (-1.0, 0.1), (-2.0, 0.5), (1.0, 0.1),
         (-0.5, 0.3), (0.0, 0.4)]


def _moments(a, v):
    h, h_a, h_v, h_vv, g, g_v = model.clamped_acceleration(a, v, DT, SA)
    return np.array([h, h_a, h_v, h_vv, g, g_v])


@pytest.mark.parametrize("a, v", CASES)
def test_clamped_acceleration_is_the_mean_and_std_of_the_truths(a, v):
    w = np.random.default_rng(3).normal(0.0, SA, 4_000_000)
    y = np.maximum(a + w, -v / DT)              # montecarlo.loop.simulator.non_reversing, vectorized
    h, _, _, _, g, _ = _moments(a, v)
    se = y.std() / np.sqrt(y.size)
    assert abs(h - y.mean()) < 5 * se + 1e-12
    assert g * SA == pytest.approx(y.std(), rel=3e-3, abs=1e-9)


@pytest.mark.parametrize("a, v", CASES)
def test_clamped_acceleration_derivatives_vs_central_difference(a, v):
    e = 1e-6
    h_a, h_v, h_vv, g_v = _moments(a, v)[[1, 2, 3, 5]]
    d_a = (_moments(a + e, v) - _moments(a - e, v)) / (2 * e)
    d_v = (_moments(a, v + e) - _moments(a, v - e)) / (2 * e)
    assert h_a == pytest.approx(d_a[0], rel=1e-6, abs=1e-8)
    assert h_v == pytest.approx(d_v[0], rel=1e-6, abs=1e-8)
    assert h_vv == pytest.approx(d_v[2], rel=1e-5, abs=1e-6)
    assert g_v == pytest.approx(d_v[4], rel=1e-5, abs=1e-6)


def test_without_the_clamp_or_far_above_it_the_motion_is_the_models():
    assert model.clamped_acceleration(-0.7, 0.0, DT, 0.0) == (-0.7, 1.0, 0.0, 0.0, 1.0, 0.0)   # the paper's model
    assert model.clamped_acceleration(-4.0, 5.0, DT, SA) == (-4.0, 1.0, 0.0, 0.0, 1.0, 0.0)   # z = 70
    x, u = np.array([1.0, 2.0, 6.0, 0.1]), np.array([-1.5, 0.05])
    for a, b in zip(model.jacobians(x, u, dt=DT, wheelbase=L, clamp=SA), model.jacobians(x, u, dt=DT, wheelbase=L)):
        assert np.array_equal(a, b)


def test_only_cilqg_cl_moves_under_the_clamp():
    problem = load("two-static").problem()
    assert {m: motion_clamp(problem, get_method(m)) for m in METHODS} == {
        "cilqg": 0.0, "cilqr": 0.0, "gbsp": 0.0, "open-cilqg": 0.0, "cilqg-cl": pytest.approx(0.3)}


def _one_step(x, u, clamp):
    X = np.empty((2, 4))
    model.rollout(x, u[None], DT, L, clamp, X)
    return X[1]


def _states(rng, n):
    """(v, theta, a, delta) at and near a standstill (the clamp acts) and a few at speed (it does not)."""
    v = np.concatenate([np.zeros(n // 4), rng.uniform(0.0, 0.6, n - n // 4)])
    v[: n // 8] = rng.uniform(2.0, 8.0, n // 8)
    return zip(v, rng.uniform(-np.pi, np.pi, n), rng.uniform(-4.0, 2.0, n), rng.uniform(-0.5, 0.5, n))


def test_clamped_jacobians_vs_central_difference_of_the_motion():
    rng, e = np.random.default_rng(5), 1e-6
    for v, th, a, de in _states(rng, 120):
        x, u = np.array([0.4, -1.0, v, th]), np.array([a, de])
        A, B, W = model.jacobians(x, u, dt=DT, wheelbase=L, clamp=SA)
        for j in range(4):
            dx = np.eye(4)[j] * e
            np.testing.assert_allclose(A[:, j], (_one_step(x + dx, u, SA) - _one_step(x - dx, u, SA)) / (2 * e),
                                       rtol=1e-6, atol=1e-8)
        for j in range(2):
            du = np.eye(2)[j] * e
            np.testing.assert_allclose(B[:, j], (_one_step(x, u + du, SA) - _one_step(x, u - du, SA)) / (2 * e),
                                       rtol=1e-6, atol=1e-8)
        h, h_a, _, _, g, _ = model.clamped_acceleration(a, v, DT, SA)
        plain = model.jacobians(x, np.array([h, de]), dt=DT, wheelbase=L)[2]   # the model at acceleration h
        np.testing.assert_allclose(W[:, 0], g * plain[:, 0], rtol=1e-12, atol=1e-15)
        np.testing.assert_array_equal(W[:, 1], plain[:, 1])


def test_clamped_speed_jacobians_vs_central_difference():
    rng, e = np.random.default_rng(6), 1e-6
    dA, dW = np.empty((4, 4)), np.empty((4, 2))
    for v, th, a, de in _states(rng, 120):
        v = max(v, 2 * e)
        model.speed_jacobians(v, th, a, de, DT, L, SA, dA, dW)
        xp, xm, u = np.array([0.0, 0.0, v + e, th]), np.array([0.0, 0.0, v - e, th]), np.array([a, de])
        Ap, _, Wp = model.jacobians(xp, u, dt=DT, wheelbase=L, clamp=SA)
        Am, _, Wm = model.jacobians(xm, u, dt=DT, wheelbase=L, clamp=SA)
        np.testing.assert_allclose(dA, (Ap - Am) / (2 * e), rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(dW, (Wp - Wm) / (2 * e), rtol=1e-5, atol=1e-7)


def test_clamped_jacobians_keep_the_pattern_of_the_structured_products():
    rng = np.random.default_rng(9)
    tangent = set(linalg.MOTION_ENTRIES[:4]) | {(2, 2), (3, 2)}
    dA, dW = np.empty((4, 4)), np.empty((4, 2))
    for v, th, a, de in _states(rng, 200):
        A = model.jacobians(np.array([0.0, 0.0, v, th]), np.array([a, de]), dt=DT, wheelbase=L, clamp=SA)[0]
        model.speed_jacobians(v, th, a, de, DT, L, SA, dA, dW)
        for i in range(4):
            for j in range(4):
                if (i, j) not in linalg.MOTION_ENTRIES:
                    assert A[i, j] == (1.0 if i == j else 0.0)
                if (i, j) not in tangent:
                    assert dA[i, j] == 0.0


def test_clamped_products_and_tangent_equal_the_dense_sums_bit_for_bit():
    from test_kernels_fast import (_dense, _dense_sandwich, _dense_tangent_prior, _matrices, _motion_products,
                                   _tangent_prior)
    rng = np.random.default_rng(10)
    sigma_w = np.array([[0.09, 0.001], [0.001, 4e-4]])
    dA, dW = np.empty((4, 4)), np.empty((4, 2))
    states = list(_states(rng, 40))
    for n, M in enumerate(_matrices(rng, 40)):
        v, th, a, de = states[n]
        A, _, W = model.jacobians(np.array([0.0, 0.0, v, th]), np.array([a, de]), dt=DT, wheelbase=L, clamp=SA)
        model.speed_jacobians(v, th, a, de, DT, L, SA, dA, dW)
        C, c, m = rng.normal(size=(4, 4)), rng.normal(size=4), M[:, 1].copy()
        out, vec = _motion_products(A, M, C, c, m)
        np.testing.assert_array_equal(out[0], _dense(A, M))
        np.testing.assert_array_equal(out[2], _dense(M, A))
        np.testing.assert_array_equal(out[3], _dense(A, M, transpose_a=True, start=C))
        np.testing.assert_array_equal(vec, _dense(A, m[:, None], transpose_a=True, start=c[:, None])[:, 0])
        np.testing.assert_allclose(out[4], _dense_sandwich(A, M), rtol=1e-14, atol=1e-14)
        dS = rng.normal(size=(4, 4))
        np.testing.assert_allclose(_tangent_prior(M, dS, A, dA, W, dW, sigma_w),
                                   _dense_tangent_prior(M, dS, A, dA, W, dW, sigma_w), rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("a, v", [(0.0, 0.0), (-0.15, 0.02), (0.3, 0.05), (-1.0, 0.3)])
def test_one_step_mean_and_covariance_at_a_standstill_against_the_truth(a, v):
    """The truth's step (the simulator's clamp on the true speed) sampled from the belief ``N(x, P)``
    against the clamp's one-step mean ``f`` and ``A P A^T + W Sigma_w W^T``: right in mean and spread
    along the track, where the model without the clamp has the vehicle roll back half the time."""
    rng = np.random.default_rng(11)
    x = np.array([3.0, 0.5, v, 0.05])
    u = np.array([a, 0.01])
    P = np.diag([1e-4, 1e-4, 1e-6, 1e-6])
    Sw = np.diag([SA ** 2, 0.02 ** 2])
    n = 200_000
    xs = rng.multivariate_normal(x, P, n)
    xs[:, 2] = np.maximum(xs[:, 2], 0.0)         # the truth's speed is never negative
    ws = rng.multivariate_normal(np.zeros(2), Sw, n)
    nxt = np.empty((n, 4))
    for i in range(n):
        acc = max(u[0] + ws[i, 0], -xs[i, 2] / DT)   # montecarlo.loop.simulator.non_reversing
        nxt[i] = model.step(xs[i], u, np.array([acc - u[0], ws[i, 1]]), dt=DT, wheelbase=L)
    A, _, W = model.jacobians(x, u, dt=DT, wheelbase=L, clamp=SA)
    mean = _one_step(x, u, SA)
    cov = A @ P @ A.T + W @ Sw @ W.T
    got_mean, got_cov = nxt.mean(axis=0), np.cov(nxt.T)
    for i in (0, 2):                                 # along the track (x, heading ~ 0) and the speed
        sd = np.sqrt(got_cov[i, i])
        assert abs(mean[i] - got_mean[i]) < 5 * sd / np.sqrt(n) + 0.02 * sd
        assert np.sqrt(cov[i, i]) == pytest.approx(sd, rel=0.06)
    plain = _one_step(x, u, 0.0)
    if a + v / DT < SA:                              # without the clamp the mean lags by a share of the spread
        assert abs(plain[2] - got_mean[2]) > 0.2 * np.sqrt(got_cov[2, 2])


def test_cilqg_cl_plans_at_speed_are_those_without_the_clamp():
    """Far above the clamp the kernels take the plain model: the built-in scenarios' CILQG-CL plans,
    cold and warm, are bit for bit those of the same method without it."""
    from dataclasses import replace

    from cilqg.problem import shift, shift_states, solve
    cl = get_method("cilqg-cl")
    plain = replace(cl, clamp=False)
    for name in ("two-static", "dynamic"):
        problem = load(name).problem()
        a, b = solve(problem, cl), solve(problem, plain)
        assert np.array_equal(a.controls, b.controls) and np.array_equal(a.cov, b.cov)
        warm = dict(warm_start=shift(a.controls), warm_states=shift_states(a.states, problem.dt))
        assert np.array_equal(solve(problem, cl, **warm).controls, solve(problem, plain, **warm).controls)


def test_open_loop_belief_from_a_standstill_against_sampled_truths():
    """From a standstill, Algorithm 2 without updates under the clamp's motion against the truth's
    open-loop rollouts (the simulator's clamp on every sample's own speed) of the same controls: the
    along-track mean and spread over ten steps.  Without the clamp the mean lags the truth's drift by
    up to 1.6 standard deviations and the spread is twice the truth's."""
    from dataclasses import replace

    from cilqg.belief import COV_OPEN, covariance_along
    problem = load("two-static").problem()
    x0 = np.array([20.0, 0.0, 0.0, 0.0])
    K = 10
    U = np.column_stack([np.array([0.0, -0.1, 0.1, 0.0, -0.3, 0.2, 0.0, 0.0, -0.05, 0.05]), np.zeros(K)])
    P0 = np.diag([1e-6, 1e-6, 1e-8, 1e-8])
    problem = replace(problem, x0=x0, cov0=P0, ref=problem.ref[:K + 1], Q=problem.Q[:K + 1], mov_mean=None,
                      mov_cov=None)
    rng = np.random.default_rng(12)
    n = 20_000
    xs = rng.multivariate_normal(x0, P0, n)
    xs[:, 2] = np.maximum(xs[:, 2], 0.0)
    truth = np.empty((K, n))
    for k in range(K):
        w = rng.normal(0.0, [SA, 0.02], (n, 2))
        for i in range(n):
            acc = max(U[k, 0] + w[i, 0], -xs[i, 2] / DT)
            xs[i] = model.step(xs[i], U[k], np.array([acc - U[k, 0], w[i, 1]]), dt=DT, wheelbase=L)
        truth[k] = xs[:, 0]
    err, spread = {}, {}
    for clamp in (SA, 0.0):
        X = np.empty((K + 1, 4))
        model.rollout(x0, U, DT, L, clamp, X)
        Sigma = covariance_along(problem, X, U, COV_OPEN, clamp)
        err[clamp] = np.abs(X[1:, 0] - truth.mean(axis=1)) / truth.std(axis=1)
        spread[clamp] = np.sqrt(Sigma[1:, 0, 0]) / truth.std(axis=1)
    assert err[SA][0] < 0.02 and abs(spread[SA][0] - 1.0) < 0.03      # one step: the moments
    # then closer than without the clamp, in mean and spread (the clamp acts on each sample's own speed,
    # the motion at the nominal's: ten steps open loop, 0.30 standard deviations behind, spread 0.82)
    assert np.all(err[SA] < err[0.0]) and np.all(np.abs(spread[SA] - 1.0) < np.abs(spread[0.0] - 1.0))
