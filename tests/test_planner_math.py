"""The planner's mathematics against independent evidence.

Every test compares a kernel of ``cilqg`` with something computed another way: numerical
integration of the continuous kinematics, finite differences, Monte Carlo simulation, scipy's
normal quantile, a brute-force geometric reference, or an explicit stationarity check of a
converged plan.  They pin the numbers the numba kernels must keep producing (the paper is
arXiv:2108.06533; where the printed equations need correcting, ``docs/reading-the-paper.md`` is followed).
"""
import dataclasses

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.spatial import ConvexHull
from scipy.special import erfinv
from scipy.stats import norm

from cilqg import ilqr, model
from cilqg import solver as K
from cilqg.barrier import BARRIER, SOFT, Penalty, constraint_cost
from cilqg.timing import timer
from cilqg.belief import COV_CLOSED, COV_NONE, COV_OPEN, COV_PRIOR, variance_propagation
from cilqg.chance import Obstacles, chance_constraint, control_chance_constraint, tightening
from cilqg.geometry import signed_distance
from cilqg.model import NU, NW, NX, jacobians, measure, measurement_matrices, measurement_noise, step
from cilqg.ilqr import Constraints
from cilqg.problem import control_bounds, get_method, kernel_belief, kernel_settings, solve
from scenarios.loader import load

L = 2.5  # wheelbase of the unit tests [m]


def kappa_of(delta, wheelbase=L):
    return np.tan(delta) / wheelbase


def delta_of(kappa, wheelbase=L):
    return np.arctan(wheelbase * kappa)


# =========================================================================== 1. model vs ODE
def continuous_step(x, u, w, dt, wheelbase):
    """Integrate the continuous kinematics with constant (a + w_a, kappa + w_kappa) over ``dt``."""
    acc = u[0] + w[0]
    k = kappa_of(u[1], wheelbase) + w[1]

    def rhs(_, s):
        return [s[2] * np.cos(s[3]), s[2] * np.sin(s[3]), acc, k * s[2]]

    sol = solve_ivp(rhs, (0.0, dt), np.asarray(x, float), method="DOP853", rtol=1e-10, atol=1e-12)
    assert sol.success
    return sol.y[:, -1]


def _ode_cases():
    rng = np.random.default_rng(1)
    cases = []
    # special curvatures: exactly 0, ~1e-9 (both signs, from delta and from w_kappa), strongly negative
    specials = [(0.0, 0.0), (delta_of(1e-9), 0.0), (delta_of(-1e-9), 0.0), (0.0, 1e-9), (0.0, -1e-9),
                (delta_of(-0.3), 0.0), (delta_of(0.2), -0.05), (delta_of(-1.0), 0.0), (delta_of(1.0), 0.02)]
    for delta, wk in specials:
        for v, a, dt in [(0.05, 0.3, 0.2), (6.0, -1.0, 0.2), (30.0, 2.0, 0.2), (12.0, -3.0, 1.0)]:
            cases.append((np.array([1.0, -2.0, v, 0.7]), np.array([a, delta]), np.array([0.1, wk]), dt))
    for _ in range(40):
        v = rng.choice([rng.uniform(0.01, 0.5), rng.uniform(0.5, 10.0), rng.uniform(10.0, 40.0)])
        dt = rng.choice([0.1, 0.2, 0.5])
        a, wa = rng.uniform(-4.0, 3.0), rng.normal(0.0, 0.3)
        if v + (a + wa) * dt <= 0.01:   # keep v > 0 over the step (notes N5-N6)
            a = -wa
        x = np.array([rng.normal(0, 20), rng.normal(0, 20), v, rng.uniform(-np.pi, np.pi)])
        u = np.array([a, rng.uniform(-0.6, 0.6)])
        cases.append((x, u, np.array([wa, rng.normal(0.0, 0.05)]), dt))
    return cases


def test_model_matches_integrated_continuous_arc():
    worst = 0.0
    for x, u, w, dt in _ode_cases():
        assert x[2] + (u[0] + w[0]) * dt > 0.0 and x[2] > 0.0
        got = step(x, u, w, dt=dt, wheelbase=L)
        ref = continuous_step(x, u, w, dt, L)
        err = np.abs(got - ref) / (1.0 + np.abs(ref))
        worst = max(worst, err.max())
        assert np.all(err < 1e-7), (x, u, w, dt, got, ref)
    assert worst < 1e-7


def test_model_straight_line_and_noise_free_default():
    # kappa = 0 exactly: px + d cos(theta), py + d sin(theta) (notes N5's limit)
    x, u, dt = np.array([3.0, 4.0, 5.0, 0.4]), np.array([1.5, 0.0]), 0.3
    d = 5.0 * dt + 0.5 * 1.5 * dt ** 2
    expect = [3.0 + d * np.cos(0.4), 4.0 + d * np.sin(0.4), 5.0 + 1.5 * dt, 0.4]
    np.testing.assert_allclose(step(x, u, dt=dt, wheelbase=L), expect, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(step(x, u, None, dt=dt, wheelbase=L), step(x, u, np.zeros(2), dt=dt, wheelbase=L))


# =========================================================================== 2. Jacobians vs FD
def fd_jacobians(x, u, dt, wheelbase, h=1e-6):
    A, B, W = np.empty((NX, NX)), np.empty((NX, NU)), np.empty((NX, NW))
    w0 = np.zeros(NW)
    for j in range(NX):
        e = np.zeros(NX); e[j] = h
        A[:, j] = (step(x + e, u, w0, dt=dt, wheelbase=wheelbase) - step(x - e, u, w0, dt=dt, wheelbase=wheelbase)) / (2 * h)
    for j in range(NU):
        e = np.zeros(NU); e[j] = h
        B[:, j] = (step(x, u + e, w0, dt=dt, wheelbase=wheelbase) - step(x, u - e, w0, dt=dt, wheelbase=wheelbase)) / (2 * h)
    for j in range(NW):
        e = np.zeros(NW); e[j] = h
        W[:, j] = (step(x, u, e, dt=dt, wheelbase=wheelbase) - step(x, u, -e, dt=dt, wheelbase=wheelbase)) / (2 * h)
    return A, B, W


def _jac_cases():
    rng = np.random.default_rng(2)
    cases = []
    for delta in [0.0, 1e-9, -1e-9, 5e-7, -5e-7, 1e-3, -1e-3, 0.3, -0.5, 0.7]:
        for v, dt in [(0.0, 0.2), (1e-4, 0.2), (6.0, 0.2), (25.0, 1.0)]:
            cases.append((np.array([2.0, -1.0, v, -2.3]), np.array([0.4, delta]), dt))
    for _ in range(30):
        x = np.array([rng.normal(0, 30), rng.normal(0, 30), rng.uniform(0, 30), rng.uniform(-4, 4)])
        cases.append((x, np.array([rng.uniform(-4, 2), rng.uniform(-0.7, 0.7)]), rng.choice([0.1, 0.2, 0.5])))
    return cases


def test_jacobians_match_finite_differences():
    for x, u, dt in _jac_cases():
        A, B, W = jacobians(x, u, dt=dt, wheelbase=L)
        Af, Bf, Wf = fd_jacobians(x, u, dt, L)
        for name, M, Mf in (("A", A, Af), ("B", B, Bf), ("W", W, Wf)):
            scale = max(1.0, np.abs(Mf).max())
            assert np.abs(M - Mf).max() <= 1e-6 * scale, (name, x, u, dt, M, Mf)
        # structure: the acceleration column of B is W's w_a column; B's steering column is
        # W's curvature column times dkappa/ddelta = sec^2(delta)/L
        np.testing.assert_allclose(B[:, 0], W[:, 0], rtol=0, atol=0)
        np.testing.assert_allclose(B[:, 1], W[:, 1] / (L * np.cos(u[1]) ** 2), rtol=1e-12, atol=1e-15)


def _boundary_delta(v, a, dt, sign):
    """Steering angle whose turned angle ``phi = kappa d`` is exactly the series boundary."""
    d = v * dt + 0.5 * a * dt * dt
    return delta_of(sign * model._SERIES / d)


@pytest.mark.parametrize("v,dt", [(6.0, 0.2), (25.0, 1.0), (0.5, 0.2)])
def test_kappa_to_zero_limit_is_smooth(v, dt):
    x, a = np.array([0.5, 1.5, v, 0.9]), 0.3
    J = lambda delta: np.concatenate([M.ravel() for M in jacobians(x, [a, delta], dt=dt, wheelbase=L)])
    F = lambda delta: step(x, [a, delta], dt=dt, wheelbase=L)
    # across kappa = 0: tiny curvatures of either sign agree with the straight line
    # across kappa = 0: no kink (second difference ~ 0) and the slope from +-1e-9 steps equals the
    # slope from +-1e-4 steps, i.e. the straight-line branch joins the arcs of either sign smoothly
    for G in (J, F):
        scale = max(1.0, np.abs(G(0.0)).max())
        tiny, small = 1e-9, 1e-4
        assert np.abs(G(tiny) + G(-tiny) - 2 * G(0.0)).max() < 1e-12 * scale
        slope_tiny = (G(tiny) - G(-tiny)) / (2 * tiny)
        slope_small = (G(small) - G(-small)) / (2 * small)
        assert np.abs(slope_tiny - slope_small).max() < 1e-5 * max(1.0, np.abs(slope_small).max())
    # +-1e-3 rad: the same values from both sides as a finite difference of the exact model
    for delta in (1e-3, -1e-3):
        Af, Bf, Wf = fd_jacobians(x, np.array([a, delta]), dt, L)
        Jf = np.concatenate([Af.ravel(), Bf.ravel(), Wf.ravel()])
        assert np.abs(J(delta) - Jf).max() < 1e-6 * max(1.0, np.abs(Jf).max())
    # at the series/closed-form boundary |phi| = model._SERIES: no jump in f, A, B, W, nor in their slope
    for sign in (1.0, -1.0):
        db = _boundary_delta(v, a, dt, sign)
        lo, hi = db * (1 - 1e-10), db * (1 + 1e-10)
        slope_f = jacobians(x, [a, db], dt=dt, wheelbase=L)[1][:, 1]
        assert np.abs(F(hi) - F(lo) - slope_f * (hi - lo)).max() < 1e-13
        assert np.abs(J(hi) - J(lo)).max() < 1e-9 * max(1.0, np.abs(J(db)).max())
        h = 1e-5 * abs(db)
        slope_in = (J(db) - J(db - sign * h)) / h       # entirely on one branch ...
        slope_out = (J(db + sign * h) - J(db)) / h      # ... entirely on the other
        assert np.abs(slope_in - slope_out).max() < 1e-4 * max(1.0, np.abs(slope_in).max())


def test_arc_factors_match_closed_forms():
    # S = sin(phi)/phi, C = (1 - cos phi)/phi = 2 sin^2(phi/2)/phi, around the series switch
    for phi in np.concatenate([np.geomspace(1e-6, 0.5, 40), -np.geomspace(1e-6, 0.5, 40),
                               model._SERIES * np.array([1 - 1e-9, 1 + 1e-9, -1 + 1e-9, -1 - 1e-9])]):
        s, c, ds, dc = model.arc_factors(phi)
        assert s == pytest.approx(np.sin(phi) / phi, rel=1e-14)
        assert c == pytest.approx(2 * np.sin(phi / 2) ** 2 / phi, rel=1e-12)
        h = 1e-4
        sp, cp, _, _ = model.arc_factors(phi + h)
        sm, cm, _, _ = model.arc_factors(phi - h)
        assert ds == pytest.approx((sp - sm) / (2 * h), abs=1e-8)
        assert dc == pytest.approx((cp - cm) / (2 * h), abs=1e-8)
    assert model.arc_factors(0.0) == (1.0, 0.0, 0.0, 0.5)


# =========================================================================== 3. measurement model
def test_measurement_jacobians_and_covariance():
    rng = np.random.default_rng(3)
    sigma_v = np.array([[0.01, 0.002, 0, 0], [0.002, 0.02, 0, 0], [0, 0, 0.0025, 0.0001], [0, 0, 0.0001, 0.0004]])
    for _ in range(10):
        x = np.array([rng.normal(0, 10), rng.normal(0, 10), rng.uniform(0, 20), rng.uniform(-3, 3)])
        m = rng.normal(0, 0.1, NX)
        H, V = measurement_matrices(x)
        h = 1e-6
        Hf = np.column_stack([(measure(x + h * e, np.zeros(NX)) - measure(x - h * e, np.zeros(NX))) / (2 * h)
                              for e in np.eye(NX)])
        Vf = np.column_stack([(measure(x, h * e) - measure(x, -h * e)) / (2 * h) for e in np.eye(NX)])
        np.testing.assert_allclose(H, Hf, atol=1e-8)
        np.testing.assert_allclose(V, Vf, atol=1e-8)
        np.testing.assert_allclose(H, np.eye(NX), atol=0)
        np.testing.assert_allclose(V, x[2] * np.eye(NX), atol=0)
        # the measurement is linear in m: y = x + v m exactly
        np.testing.assert_allclose(measure(x, m), x + x[2] * m, rtol=1e-15, atol=1e-14)
        floor = 10.0 ** rng.uniform(-8, -3)
        np.testing.assert_allclose(measurement_noise(x, sigma_v, floor), x[2] ** 2 * sigma_v + floor * np.eye(NX),
                                   rtol=1e-14, atol=1e-18)
        np.testing.assert_allclose(measurement_noise(x, sigma_v, floor), V @ sigma_v @ V.T + floor * np.eye(NX),
                                   rtol=1e-14, atol=1e-18)


# =========================================================================== 4. covariance vs Monte Carlo
@pytest.fixture(scope="module")
def nominal():
    sc = load("two-static")
    prob = sc.problem()
    plan = solve(prob, "cilqg")
    return prob, np.ascontiguousarray(plan.states), np.ascontiguousarray(plan.controls)


def propagate(prob, X, U, mode):
    N = U.shape[0]
    Sigma, dS = np.empty((N + 1, NX, NX)), np.empty((N + 1, NX, NX))
    ok = variance_propagation(np.ascontiguousarray(X, float), np.ascontiguousarray(U, float),
                              np.ascontiguousarray(prob.cov0, float), np.ascontiguousarray(prob.sigma_w, float),
                              np.ascontiguousarray(prob.sigma_v, float), prob.meas_floor, prob.dt, prob.wheelbase,
                              0.0, mode, Sigma, dS)
    assert ok
    return Sigma, dS


def cov_error_bounds(S, n, z=3.5):
    """MC tolerances of the sample covariance of ``n`` zero-mean Gaussian draws with covariance ``S``.

    E||S_hat - S||_F^2 = (tr(S)^2 + ||S||_F^2) / n; whitened: E||S^-1/2 S_hat S^-1/2 - I||_F^2 = d(d+1)/n.
    """
    rel = z * np.sqrt((np.trace(S) ** 2 + np.sum(S * S)) / n) / np.linalg.norm(S)
    white = z * np.sqrt(NX * (NX + 1) / n)
    return rel, white


def gaussian(rng, cov, n):
    """``n`` zero-mean draws with covariance ``cov`` (Cholesky once; faster than multivariate_normal)."""
    return rng.standard_normal((n, cov.shape[0])) @ np.linalg.cholesky(cov).T


def check_sample_cov(E, S, label):
    n = E.shape[0]
    C = E.T @ E / n   # the deviation has known zero mean
    rel_tol, white_tol = cov_error_bounds(S, n)
    rel = np.linalg.norm(C - S) / np.linalg.norm(S)
    assert rel < rel_tol, (label, rel, rel_tol)
    # whitened comparison: checks the thin directions too (the tracking-relevant small variances)
    w, Q = np.linalg.eigh(S)
    Wh = Q @ np.diag(w ** -0.5) @ Q.T
    white = np.linalg.norm(Wh @ C @ Wh - np.eye(NX))
    assert white < white_tol, (label, white, white_tol)


CHECK_STEPS = (1, 5, 12, 25, 37, 50)


def test_open_loop_covariance_matches_monte_carlo(nominal):
    prob, X, U = nominal
    Sigma, _ = propagate(prob, X, U, COV_OPEN)
    n, N = 40000, U.shape[0]
    rng = np.random.default_rng(4)
    e = gaussian(rng, prob.cov0, n)
    for k in range(N):
        A, _, W = jacobians(X[k], U[k], dt=prob.dt, wheelbase=prob.wheelbase)
        w = gaussian(rng, prob.sigma_w, n)
        e = e @ A.T + w @ W.T
        if k + 1 in CHECK_STEPS:
            check_sample_cov(e, Sigma[k + 1], f"open k={k + 1}")
    np.testing.assert_allclose(Sigma[0], prob.cov0, atol=0)


def kalman_reference(prob, X, U):
    """Independent numpy Kalman recursion on the linearization (standard form, not Joseph)."""
    N = U.shape[0]
    P = prob.cov0.copy()
    Ps, gains = [P.copy()], []
    for k in range(N):
        A, _, W = jacobians(X[k], U[k], dt=prob.dt, wheelbase=prob.wheelbase)
        Pp = A @ P @ A.T + W @ prob.sigma_w @ W.T
        H, V = measurement_matrices(X[k + 1])
        R = V @ prob.sigma_v @ V.T + prob.meas_floor * np.eye(NX)
        S = H @ Pp @ H.T + R
        Kg = np.linalg.solve(S, H @ Pp).T
        P = (np.eye(NX) - Kg @ H) @ Pp
        P = 0.5 * (P + P.T)
        Ps.append(P)
        gains.append(Kg)
    return np.array(Ps), gains


def test_closed_loop_covariance_matches_kalman_filter_monte_carlo(nominal):
    prob, X, U = nominal
    Sigma, _ = propagate(prob, X, U, COV_CLOSED)
    Pref, gains = kalman_reference(prob, X, U)
    for k in range(len(Pref)):
        np.testing.assert_allclose(Sigma[k], Pref[k], rtol=1e-9, atol=1e-12 * np.abs(Pref[k]).max())
    # simulate truth and filter on the linearization: the estimation error has covariance Sigma_k
    n, N = 40000, U.shape[0]
    rng = np.random.default_rng(5)
    e = gaussian(rng, prob.cov0, n)   # truth deviation; the estimate starts at 0
    e_hat = np.zeros_like(e)
    for k in range(N):
        A, _, W = jacobians(X[k], U[k], dt=prob.dt, wheelbase=prob.wheelbase)
        e = e @ A.T + gaussian(rng, prob.sigma_w, n) @ W.T
        H, V = measurement_matrices(X[k + 1])
        m = gaussian(rng, prob.sigma_v, n)
        floor_noise = np.sqrt(prob.meas_floor) * rng.standard_normal((n, NX))   # the documented noise floor
        zmeas = e @ H.T + m @ V.T + floor_noise
        prior = e_hat @ A.T
        e_hat = prior + (zmeas - prior @ H.T) @ gains[k].T
        if k + 1 in CHECK_STEPS:
            check_sample_cov(e - e_hat, Sigma[k + 1], f"closed k={k + 1}")
    # the measurement update must shrink the belief relative to the open-loop prior
    Sopen, _ = propagate(prob, X, U, COV_OPEN)
    assert all(np.trace(Sigma[k]) < np.trace(Sopen[k]) for k in range(1, N + 1))


@pytest.mark.parametrize("gain", [0.0, 0.3])
def test_prior_covariance_is_the_one_step_prediction_error_in_closed_loop(nominal, gain):
    """COV_PRIOR (CILQG-CL, notes N27): ``Sigma[k]`` is the covariance of the true deviation at step k
    about the prediction made from the estimate at step k-1 -- the closed-loop quantity a replan at
    k-1 constrains -- whatever feedback the estimates drive (``du = -gain * e_hat``)."""
    prob, X, U = nominal
    Sigma, _ = propagate(prob, X, U, COV_PRIOR)
    Sm, _ = propagate(prob, X, U, COV_CLOSED)
    _, gains = kalman_reference(prob, X, U)
    n, N = 40000, U.shape[0]
    rng = np.random.default_rng(6)
    e = gaussian(rng, prob.cov0, n)   # truth deviation about the nominal; the estimate starts at 0
    e_hat = np.zeros_like(e)
    np.testing.assert_allclose(Sigma[0], prob.cov0, atol=0)
    for k in range(N):
        A, B, W = jacobians(X[k], U[k], dt=prob.dt, wheelbase=prob.wheelbase)
        du = -gain * e_hat[:, :NU]        # a feedback on the estimate, as replanning applies
        predicted = e_hat @ A.T + du @ B.T
        e = e @ A.T + du @ B.T + gaussian(rng, prob.sigma_w, n) @ W.T
        if k + 1 in CHECK_STEPS:
            check_sample_cov(e - predicted, Sigma[k + 1], f"prior k={k + 1}")
        H, V = measurement_matrices(X[k + 1])
        zmeas = e @ H.T + gaussian(rng, prob.sigma_v, n) @ V.T + np.sqrt(prob.meas_floor) * rng.standard_normal((n, NX))
        e_hat = predicted + (zmeas - predicted @ H.T) @ gains[k].T
    # the prior is the posterior widened by one step of noise: larger than Sigma^m, never smaller
    for k in range(1, N + 1):
        assert np.linalg.eigvalsh(Sigma[k] - Sm[k]).min() > 0.0


def test_cov_none_is_zero(nominal):
    prob, X, U = nominal
    Sigma = np.full((U.shape[0] + 1, NX, NX), 7.0)
    dS = np.full_like(Sigma, 7.0)
    variance_propagation(X, U, np.ascontiguousarray(prob.cov0), np.ascontiguousarray(prob.sigma_w),
                         np.ascontiguousarray(prob.sigma_v), prob.meas_floor, prob.dt, prob.wheelbase, 0.0, COV_NONE,
                         Sigma, dS)
    assert not Sigma.any() and not dS.any()


@pytest.mark.parametrize("mode", [COV_CLOSED, COV_OPEN, COV_PRIOR])
def test_dsigma_dv_matches_uniform_speed_shift(nominal, mode):
    prob, X, U = nominal
    _, dS = propagate(prob, X, U, mode)
    eps = 1e-4
    Xp, Xm = X.copy(), X.copy()
    Xp[:, 2] += eps
    Xm[:, 2] -= eps
    fd = (propagate(prob, Xp, U, mode)[0] - propagate(prob, Xm, U, mode)[0]) / (2 * eps)
    assert not dS[0].any()
    for k in range(1, U.shape[0] + 1):
        rel = np.linalg.norm(dS[k] - fd[k]) / np.linalg.norm(fd[k])
        assert rel < 1e-5, (mode, k, rel)


# =========================================================================== 5. Algorithm 3
def random_spd(rng, n, scale=1.0):
    M = rng.normal(0, scale, (n, n))
    return M @ M.T + 1e-3 * scale ** 2 * np.eye(n)


def test_tightening_is_normal_quantile():
    rng = np.random.default_rng(6)
    for p in (0.6, 0.9, 0.98, 0.999):
        z = norm.ppf(p)
        for _ in range(20):
            G, Sigma, extra = rng.normal(size=NX), random_spd(rng, NX, 0.3), random_spd(rng, 2, 0.2)
            E4 = np.zeros((NX, NX)); E4[:2, :2] = extra
            got = tightening(G, Sigma, extra, z)
            S = G @ (Sigma + E4) @ G
            assert got == pytest.approx(z * np.sqrt(S), rel=1e-12)
            assert got == pytest.approx(np.sqrt(2 * S) * erfinv(2 * p - 1), rel=1e-10)   # notes N8
            assert tightening(G, Sigma, np.zeros((2, 2)), z) == pytest.approx(z * np.sqrt(G @ Sigma @ G), rel=1e-12)
    assert norm.ppf(0.98) == pytest.approx(2.054, abs=1e-3)


def box_sd(px, py, xmin, xmax, ymin, ymax):
    """Independent signed distance to an axis-aligned box."""
    dx, dy = max(xmin - px, 0.0, px - xmax), max(ymin - py, 0.0, py - ymax)
    if dx > 0 or dy > 0:
        return np.hypot(dx, dy)
    return -min(px - xmin, xmax - px, py - ymin, ymax - py)


BOXES = [(25.0, 31.0, 2.2, 6.0), (25.0, 31.0, -6.0, -0.8)]


def _obstacles(N):
    verts = np.array([[[a, c], [b, c], [b, d], [a, d]] for a, b, c, d in BOXES])
    nv = np.array([4, 4], dtype=np.int64)
    margin = np.array([1.0, 0.7])
    k = np.arange(N + 1)
    mov_mean = np.stack([40.0 + 0.8 * k, -1.0 + 0.0 * k], axis=-1)[None]
    mov_cov = np.array([[[0.04 + 0.02 * i, 0.01], [0.01, 0.05 + 0.01 * i]] for i in k])[None]
    mov_margin = np.array([3.0])
    return Obstacles(verts, nv, margin, mov_mean, mov_cov, mov_margin)


def g_independent(x, k, obs):
    verts, nv, margin, mov_mean, mov_cov, mov_margin = obs
    out = [margin[i] - box_sd(x[0], x[1], *BOXES[i]) for i in range(2)]
    out.append(mov_margin[0] - np.hypot(x[0] - mov_mean[0, k, 0], x[1] - mov_mean[0, k, 1]))
    out.append(-x[2])
    return np.array(out)


def test_chance_constraint_linearization_and_tightening():
    rng = np.random.default_rng(7)
    N, z = 20, norm.ppf(0.98)
    obs = _obstacles(N)
    nc = 4
    G, m, gamma, dgam = np.empty((nc, NX)), np.empty(nc), np.empty(nc), np.empty(nc)
    extra, tight, g = np.empty((nc, 2, 2)), np.empty(nc, dtype=np.bool_), np.empty(nc)
    for trial in range(40):
        # points around the boxes and the moving obstacle, avoiding the boxes' medial axes
        while True:
            xb = np.array([rng.uniform(15, 55), rng.uniform(-8, 8), rng.uniform(0.5, 10), rng.uniform(-1, 1)])
            if box_sd(xb[0], xb[1], *BOXES[0]) > 0.05 and box_sd(xb[0], xb[1], *BOXES[1]) > 0.05:
                break
        k = int(rng.integers(1, N + 1))
        Sigma, dSv = random_spd(rng, NX, 0.2), rng.normal(0, 0.01, (NX, NX))
        dSv = dSv + dSv.T
        chance_constraint(xb, k, Sigma, dSv, z, obs, G, m, gamma, dgam, extra, tight, g)
        gi = g_independent(xb, k, obs)
        np.testing.assert_allclose(g, gi, rtol=0, atol=1e-12)
        np.testing.assert_allclose(G @ xb + m, gi, rtol=0, atol=1e-10)     # notes N7
        h = 1e-6
        Gf = np.column_stack([(g_independent(xb + h * e, k, obs) - g_independent(xb - h * e, k, obs)) / (2 * h)
                              for e in np.eye(NX)])
        np.testing.assert_allclose(G, Gf, rtol=0, atol=1e-7)
        assert list(tight) == [True, True, True, False]
        ext = [np.zeros((2, 2)), np.zeros((2, 2)), obs.mov_cov[0, k], np.zeros((2, 2))]
        for i in range(nc):
            E4 = np.zeros((NX, NX)); E4[:2, :2] = ext[i]
            np.testing.assert_allclose(extra[i], ext[i], atol=0)
            expect = z * np.sqrt(G[i] @ (Sigma + E4) @ G[i]) if tight[i] else 0.0
            assert gamma[i] == pytest.approx(expect, rel=1e-12, abs=1e-15)
            # dgamma/dv vs a finite difference of gamma along Sigma + s dSigma/dv
            if tight[i]:
                s = 1e-4
                fd = (z * np.sqrt(G[i] @ (Sigma + s * dSv + E4) @ G[i]) -
                      z * np.sqrt(G[i] @ (Sigma - s * dSv + E4) @ G[i])) / (2 * s)
                assert dgam[i] == pytest.approx(fd, rel=1e-5, abs=1e-9)
            else:
                assert dgam[i] == 0.0


def test_tightened_linear_constraint_holds_with_probability_p():
    rng = np.random.default_rng(8)
    n = 400000
    for p in (0.9, 0.98):
        z = norm.ppf(p)
        for _ in range(3):
            G, Sigma = rng.normal(size=NX), random_spd(rng, NX, 0.3)
            gamma = tightening(G, Sigma, np.zeros((2, 2)), z)
            # a mean on the tightened boundary G xbar + m + gamma = 0
            xbar = rng.normal(size=NX)
            m = -gamma - G @ xbar
            x = rng.multivariate_normal(xbar, Sigma, size=n)
            freq = np.mean(x @ G + m <= 0.0)
            assert abs(freq - p) < 5 * np.sqrt(p * (1 - p) / n), (p, freq)
    # the polygon constraint is convex outside the box: its linearization is conservative, so the
    # nonlinear chance constraint holds with at least probability p at the tightened boundary
    z, p = norm.ppf(0.98), 0.98
    verts = np.array([[25.0, -6.0], [31.0, -6.0], [31.0, -0.8], [25.0, -0.8]])
    Sigma = np.diag([0.3, 0.3, 0.01, 0.01])
    for corner_dir in ([1.0, 1.0], [0.0, 1.0]):
        d = np.asarray(corner_dir) / np.linalg.norm(corner_dir)
        for eta in (0.5, 1.0):
            # move along d from the corner/edge until g + gamma = 0
            base = np.array([31.0, -0.8]) if corner_dir[0] else np.array([28.0, -0.8])
            r = eta + z * np.sqrt(0.3)
            xbar = np.array([*(base + r * d), 5.0, 0.0])
            phi, grad = signed_distance(xbar[:2], verts)
            gval = eta - phi
            gam = z * np.sqrt(grad @ Sigma[:2, :2] @ grad)
            assert gval + gam == pytest.approx(0.0, abs=1e-9)
            pts = rng.multivariate_normal(xbar[:2], Sigma[:2, :2], size=20000)
            ok = np.array([signed_distance(q, verts)[0] >= eta for q in pts])
            assert ok.mean() >= p - 5 * np.sqrt(p * (1 - p) / len(pts))


# =========================================================================== 6. polygon distance
def brute_signed_distance(p, poly, per_edge=4000):
    """Dense boundary sampling + half-plane inside test; returns (value, sampling step)."""
    pts, hmax = [], 0.0
    for i in range(len(poly)):
        a, b = poly[i], poly[(i + 1) % len(poly)]
        t = np.linspace(0.0, 1.0, per_edge + 1)
        pts.append(a[None] + t[:, None] * (b - a)[None])
        hmax = max(hmax, np.linalg.norm(b - a) / per_edge)
    pts = np.concatenate(pts)
    dist = np.min(np.hypot(pts[:, 0] - p[0], pts[:, 1] - p[1]))
    edges = np.roll(poly, -1, axis=0) - poly
    cross = edges[:, 0] * (p[1] - poly[:, 1]) - edges[:, 1] * (p[0] - poly[:, 0])
    inside = np.all(cross >= 0.0)
    return (-dist if inside else dist), hmax


def _random_polygons(rng):
    polys = [np.array([[25.0, 2.2], [31.0, 2.2], [31.0, 6.0], [25.0, 6.0]])]
    for _ in range(5):
        P = rng.normal(0, 3, (12, 2)) + rng.normal(0, 5, 2)
        hull = ConvexHull(P)
        polys.append(P[hull.vertices])      # 2-D hull vertices are counter-clockwise
    ang = np.linspace(0, 2 * np.pi, 7)[:-1] + 0.3
    polys.append(np.column_stack([2 * np.cos(ang), np.sin(ang)]) + [1.0, -1.0])
    return polys


def test_polygon_signed_distance_vs_brute_force():
    rng = np.random.default_rng(9)
    n_in = n_out = 0
    for poly in _random_polygons(rng):
        c, span = poly.mean(axis=0), np.ptp(poly, axis=0).max()
        for _ in range(60):
            q = c + rng.uniform(-1.0, 1.0, 2) * span
            phi, grad = signed_distance(q, poly)
            ref, hstep = brute_signed_distance(q, poly)
            if ref < 0:
                n_in += 1
            else:
                n_out += 1
            assert np.sign(phi) == np.sign(ref), (q, poly, phi, ref)
            # sampling can only over-estimate |distance|, by at most half a sampling step
            assert -1e-12 <= abs(ref) - abs(phi) <= 0.5 * hstep + 1e-12, (q, phi, ref)
            assert np.linalg.norm(grad) == pytest.approx(1.0, abs=1e-12)
    assert n_in >= 30 and n_out >= 100


def test_polygon_signed_distance_gradient_vs_fd():
    rng = np.random.default_rng(10)
    checked = 0
    for poly in _random_polygons(rng):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.column_stack([edges[:, 1], -edges[:, 0]]) / np.linalg.norm(edges, axis=1)[:, None]
        c, span = poly.mean(axis=0), np.ptp(poly, axis=0).max()
        for _ in range(60):
            q = c + rng.uniform(-1.0, 1.0, 2) * span
            phi, grad = signed_distance(q, poly)
            if abs(phi) < 1e-3:
                continue     # on the boundary
            if phi < 0:
                seps = np.sort(normals @ q - np.sum(normals * poly, axis=1))
                if seps[-1] - seps[-2] < 1e-3:
                    continue   # on the medial axis inside
            h = 1e-6
            fd = np.array([(signed_distance(q + h * e, poly)[0] - signed_distance(q - h * e, poly)[0]) / (2 * h)
                           for e in np.eye(2)])
            np.testing.assert_allclose(grad, fd, atol=1e-6)
            checked += 1
    assert checked > 300


# =========================================================================== 7. barrier
@pytest.mark.parametrize("t,delta", [(30.0, 1e-3), (1000.0, 1e-3), (5.0, 0.1)])
def test_relaxed_barrier_derivatives_and_junction(t, delta):
    val = lambda c: constraint_cost(c, Penalty(BARRIER, t, delta, 0.0))
    cs = np.concatenate([-np.geomspace(1.5 * delta, 10.0, 12),        # log branch: slack above delta
                         -np.linspace(0.05, 0.95, 7) * delta,          # relaxed branch: slack below delta
                         [0.0, 0.5 * delta, 0.3, 2.0]])                  # infeasible: the quadratic continues
    for c in cs:
        f, d1, d2 = val(c)
        h = 1e-5 * max(abs(c), delta)
        assert d1 == pytest.approx((val(c + h)[0] - val(c - h)[0]) / (2 * h), rel=1e-6)
        assert d2 == pytest.approx((val(c + h)[1] - val(c - h)[1]) / (2 * h), rel=1e-6)
        s = -c
        if s > delta:
            assert f == pytest.approx(-np.log(s) / t, rel=1e-14, abs=1e-15)
        else:   # the quadratic matching value, slope and curvature of -log(s)/t at s = delta
            taylor = (-np.log(delta) - (s - delta) / delta + 0.5 * ((s - delta) / delta) ** 2) / t
            assert f == pytest.approx(taylor, rel=1e-12, abs=1e-14)
    # the junction s = delta: value, slope and curvature continuous
    for eps in (1e-9, 1e-12):
        a, b = val(-delta * (1 + eps)), val(-delta * (1 - eps))
        for x, y in zip(a, b):
            assert x == pytest.approx(y, rel=1e-6)
    f, d1, d2 = val(-delta)
    assert (f, d1, d2) == pytest.approx((-np.log(delta) / t, 1 / (t * delta), 1 / (t * delta ** 2)), rel=1e-12)


def test_soft_penalty_derivatives():
    w = 50.0
    val = lambda c: constraint_cost(c, Penalty(SOFT, 1.0, 1e-3, w))
    for c in (-3.0, -1e-6, 1e-4, 0.2, 5.0):
        f, d1, d2 = val(c)
        h = 1e-6
        assert f == pytest.approx(w * max(c, 0.0) ** 2, abs=1e-15)
        assert d1 == pytest.approx((val(c + h)[0] - val(c - h)[0]) / (2 * h), rel=1e-6, abs=1e-9)
        assert d2 == pytest.approx((val(c + h)[1] - val(c - h)[1]) / (2 * h), rel=1e-6, abs=1e-9)
    assert val(0.0) == (0.0, 0.0, 0.0)
    assert val(1e-9)[0] == pytest.approx(0.0, abs=1e-15) and val(1e-9)[1] == pytest.approx(0.0, abs=1e-6)


def test_barrier_gradient_and_hessian_in_x_errata_form():
    rng = np.random.default_rng(11)
    t, delta = 100.0, 1e-3
    for _ in range(20):
        G, x = rng.normal(size=NX), rng.normal(size=NX)
        gamma = abs(rng.normal())
        m = -G @ x - gamma - rng.uniform(0.05, 2.0)     # strictly feasible with slack above delta
        c = G @ x + m + gamma
        cost = lambda y: constraint_cost(G @ y + m + gamma, Penalty(BARRIER, t, delta, 0.0))[0]
        _, d1, d2 = constraint_cost(c, Penalty(BARRIER, t, delta, 0.0))
        grad, hess = d1 * G, d2 * np.outer(G, G)
        np.testing.assert_allclose(grad, G / (t * (-c)), rtol=1e-13)
        np.testing.assert_allclose(hess, np.outer(G, G) / (t * c * c), rtol=1e-13)
        h = 1e-5
        fd = np.array([(cost(x + h * e) - cost(x - h * e)) / (2 * h) for e in np.eye(NX)])
        np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-10)
        # Hessian: central differences of the value's FD-checked gradient d1(c(x)) G
        gradf = lambda y: constraint_cost(G @ y + m + gamma, Penalty(BARRIER, t, delta, 0.0))[1] * G
        fdh = np.column_stack([(gradf(x + 1e-6 * e) - gradf(x - 1e-6 * e)) / 2e-6 for e in np.eye(NX)])
        np.testing.assert_allclose(hess, fdh, rtol=1e-6, atol=1e-8 * np.abs(hess).max())


def test_stage_cost_derivatives_vs_fd():
    """``ilqr.state_cost_derivatives``: tracking plus every constraint's barrier, against FD."""
    rng = np.random.default_rng(12)
    N, nc, t, delta = 4, 3, 50.0, 1e-3
    ref = rng.normal(size=(N + 1, NX))
    Qk = np.array([random_spd(rng, NX) for _ in range(N + 1)])
    Gx = rng.normal(size=(N + 1, nc, NX))
    x = rng.normal(size=NX)
    k = 2
    slack = np.array([0.5, 4e-4, -0.2])          # log branch, relaxed branch, infeasible
    mx = np.zeros((N + 1, nc)); gx = np.abs(rng.normal(size=(N + 1, nc)))
    mx[k] = -Gx[k] @ x - gx[k] - slack
    def stage(y):
        e = y - ref[k]
        c = Gx[k] @ y + mx[k] + gx[k]
        return e @ Qk[k] @ e + sum(constraint_cost(ci, Penalty(BARRIER, t, delta, 0.0))[0] for ci in c)
    lx, lxx = np.empty(NX), np.empty((NX, NX))
    ilqr.state_cost_derivatives(x, k, ref, Qk, Gx, mx, gx, Penalty(BARRIER, t, delta, 0.0), lx, lxx)
    h = 1e-6
    fd = np.array([(stage(x + h * e) - stage(x - h * e)) / (2 * h) for e in np.eye(NX)])
    np.testing.assert_allclose(lx, fd, rtol=1e-6, atol=1e-6)
    fdh = np.array([[(stage(x + h * (a + b)) - stage(x + h * (a - b)) - stage(x - h * (a - b)) + stage(x - h * (a + b)))
                     / (4 * h * h) for b in np.eye(NX)] for a in np.eye(NX)])
    np.testing.assert_allclose(lxx, fdh, rtol=1e-3, atol=1e-3)


# =========================================================================== 8. control chance constraint
def test_control_chance_constraint_bounds():
    rng = np.random.default_rng(13)
    for _ in range(10):
        acc = np.array([-rng.uniform(2, 6), rng.uniform(1, 3)])
        curv = np.array([-rng.uniform(0.1, 0.4), rng.uniform(0.1, 0.4)])
        sw = np.diag([rng.uniform(0.01, 0.2), rng.uniform(1e-5, 1e-3)])
        sw[0, 1] = sw[1, 0] = 0.3 * np.sqrt(sw[0, 0] * sw[1, 1])
        p = rng.choice([0.9, 0.98, 0.995])
        z, wb = norm.ppf(p), rng.uniform(2, 4)
        lo, hi = control_chance_constraint(acc, curv, sw, z, wb)
        ga, gk = norm.ppf(p) * np.sqrt(sw[0, 0]), norm.ppf(p) * np.sqrt(sw[1, 1])
        np.testing.assert_allclose([lo[0], hi[0]], [acc[0] + ga, acc[1] - ga], rtol=1e-14)
        np.testing.assert_allclose([lo[1], hi[1]], [np.arctan(wb * (curv[0] + gk)), np.arctan(wb * (curv[1] - gk))],
                                   rtol=1e-14)
        np.testing.assert_allclose(kappa_of(hi[1], wb), curv[1] - gk, rtol=1e-12)
    # noise too large for the box: the interval collapses to its midpoint
    lo, hi = control_chance_constraint(np.array([-1.0, 3.0]), np.array([-0.1, 0.3]), np.diag([100.0, 1.0]), 2.0, 2.5)
    np.testing.assert_allclose(lo, hi)
    np.testing.assert_allclose(lo, [1.0, np.arctan(2.5 * 0.1)], rtol=1e-14)


def test_control_bound_violation_probability_monte_carlo():
    prob = load("two-static").problem()
    lo, hi = control_bounds(prob, get_method("cilqg"))
    rng = np.random.default_rng(14)
    n, p = 400000, prob.p
    w = rng.multivariate_normal(np.zeros(NW), prob.sigma_w, size=n)
    tol = 5 * np.sqrt(p * (1 - p) / n)
    (amin, amax), (kmin, kmax) = prob.accel_bounds, prob.curvature_bounds
    # steering at the tightened bound: the applied curvature leaves the untightened box with prob 1 - p
    assert np.mean(kappa_of(hi[1], prob.wheelbase) + w[:, 1] > kmax) == pytest.approx(1 - p, abs=tol)
    assert np.mean(kappa_of(lo[1], prob.wheelbase) + w[:, 1] < kmin) == pytest.approx(1 - p, abs=tol)
    assert np.mean(hi[0] + w[:, 0] > amax) == pytest.approx(1 - p, abs=tol)
    assert np.mean(lo[0] + w[:, 0] < amin) == pytest.approx(1 - p, abs=tol)
    # the CILQR baseline does not tighten
    lo0, hi0 = control_bounds(prob, get_method("cilqr"))
    np.testing.assert_allclose(hi0, [amax, np.arctan(prob.wheelbase * kmax)])
    np.testing.assert_allclose(lo0, [amin, np.arctan(prob.wheelbase * kmin)])


# =========================================================================== 9. optimality of a plan
# Stopping tolerances of the tests' solves: the shipped ones (tol_inner = 1e-2, tol_x = 5e-2) stop
# iLQR early; these make "converged" mean that the last inner loop really reached its minimum, so
# the first-order check below measures the solver, not its early stop.
TIGHT = dict(tol_inner=1e-6, tol_x=1e-4, max_inner=50, max_outer=30)


def barrier_problem(prob, X, U, method="cilqg"):
    """Constraint data (Algorithms 2 and 3) that the outer loop builds at the nominal ``(X, U)``."""
    m = get_method(method)
    u_lo, u_hi = control_bounds(prob, m)
    N, nc = prob.horizon, len(prob.polygons) + len(prob.mov_margin) + 1
    cons = Constraints(np.zeros((N + 1, nc, NX)), np.zeros((N + 1, nc)), np.zeros((N + 1, nc)), u_lo, u_hi)
    K.belief_and_constraints(X.copy(), U.copy(), kernel_belief(prob), prob.obstacle_arrays(), kernel_settings(prob, m),
                             np.zeros((N + 1, NX, NX)), cons, K.workspace(N, nc), timer(False))
    return cons


def total_cost(prob, cons, U, with_constraints=True, delta=None, t=None):
    """J(U): rollout, tracking cost, and (optionally) the barrier of every constraint at t = t_max.

    ``delta`` is the barrier's relaxation (default: the settings'); an inner loop that starts from a
    strictly feasible plan uses the exact log barrier, ``delta = 0``."""
    N = prob.horizon
    X = np.empty((N + 1, NX))
    model.rollout(np.ascontiguousarray(prob.x0, float), U, prob.dt, prob.wheelbase, 0.0, X)
    ref, Q, R = (np.ascontiguousarray(a, float) for a in (prob.ref, prob.Q, prob.R))
    if with_constraints:
        return ilqr.evaluate(X, U, ref, Q, R, cons,
                             Penalty(BARRIER, float(prob.settings.t_max if t is None else t),
                                     float(prob.settings.relax_delta if delta is None else delta), 0.0))
    big = np.full(NU, 1e9)   # soft penalty with zero weight: tracking cost only
    return ilqr.evaluate(X, U, ref, Q, R, cons._replace(u_lo=-big, u_hi=big), Penalty(SOFT, 1.0, 1.0, 0.0))


def fd_gradient(f, U, h=1e-7):
    g = np.zeros_like(U)
    for k in range(U.shape[0]):
        for i in range(NU):
            Up, Um = U.copy(), U.copy()
            Up[k, i] += h
            Um[k, i] -= h
            g[k, i] = (f(Up) - f(Um)) / (2 * h)
    return g


@pytest.mark.parametrize("name,method", [("two-static", "cilqr"), ("dynamic", "cilqr")])
def test_converged_plan_is_stationary_for_its_barrier_problem(name, method):
    """With tight tolerances, a converged plan that is the last inner loop's own output (no
    back-off towards an earlier plan) is a stationary point of that inner loop's barrier problem.

    (CILQG's belief grows with its own plan; where the inner loop's optimum outgrows it, the outer
    loop backs off and stops on the boundary of the plan's own chance constraint instead — a
    point where the barrier problem's gradient is blocked, not zero; `plan.final_backoff` says
    so.  The inner loop and its barrier are the same for every method, so CILQR, whose
    tightening does not depend on its plan, checks them.)"""
    sc = load(name)
    prob = sc.problem()
    prob.settings = dataclasses.replace(prob.settings, **TIGHT)
    plan = solve(prob, method)
    assert plan.status == "converged"
    assert not plan.final_backoff
    # The barrier problem of the last outer iteration is built at the nominal that iteration
    # started from: the plan after one outer iteration fewer (the solver is deterministic).
    prev_prob = sc.problem()
    prev_prob.settings = dataclasses.replace(prob.settings, max_outer=plan.outer_iterations - 1)
    prev = solve(prev_prob, method)
    cons = barrier_problem(prob, prev.states, prev.controls, method)
    U = np.ascontiguousarray(plan.controls)
    _, c_start = total_cost(prob, cons, np.ascontiguousarray(prev.controls))
    delta = 0.0 if c_start < 0.0 else prob.settings.relax_delta   # the solver's choice for that inner loop
    J, cmax = total_cost(prob, cons, U, delta=delta, t=plan.barrier_t)
    assert J == pytest.approx(plan.cost + plan.barrier_cost, rel=1e-9)  # the reconstruction is the solver's problem
    assert cmax < 0.0                                    # and the plan is strictly feasible in it
    grad_J = fd_gradient(lambda u: total_cost(prob, cons, u, delta=delta, t=plan.barrier_t)[0], U)
    grad_track = fd_gradient(lambda u: total_cost(prob, cons, u, False)[0], U)
    ratio = np.linalg.norm(grad_J) / np.linalg.norm(grad_track)
    # (for scale: a relaxed barrier term pushes back with slope at most 2/(t delta) while feasible)
    assert ratio < 5e-2, (f"{name}: ||dJ/dU|| = {np.linalg.norm(grad_J):.4g} is {ratio:.3f} of the tracking "
                          f"gradient {np.linalg.norm(grad_track):.4g}; max constraint {cmax:.3g}; "
                          f"barrier slope bound 2/(t delta) = {2 / (prob.settings.t_max * prob.settings.relax_delta):.3g}")
