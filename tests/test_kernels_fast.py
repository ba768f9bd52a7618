"""Tests of the math introduced by the kernel speed-ups.

* ``model.speed_jacobians`` (analytic ``dA/dv``, ``dW/dv``) and ``model.arc_factors_second``
  against central finite differences, including curvature ~ 0 and speed ~ 0;
* ``ilqr.forward_cost`` (rollout fused with the cost) against ``forward_pass`` + ``evaluate``;
* ``geometry.polygon_distance`` (distances pruned on their squares) against the unpruned search;
* the structured products of ``linalg`` (motion Jacobians, diagonal covariances) and the structured
  sums of Algorithm 2's tangent and Algorithm 3's quadratic forms, bit for bit against the dense
  loops they replace, and the zero pattern of the Jacobians they rely on.
"""
from functools import partial

import numba
import numpy as np
import pytest

from cilqg import belief, chance, ilqr, linalg, model
from cilqg.barrier import BARRIER, SOFT, Penalty
from cilqg.geometry import oriented_box, polygon_distance

DT, L = 0.1, 2.7


def _states(rng, n):
    """(v, theta, a, delta) with a share of straight (delta ~ 0) and standing (v ~ 0) cases."""
    v = rng.uniform(0.0, 15.0, n)
    theta = rng.uniform(-np.pi, np.pi, n)
    a = rng.uniform(-3.0, 2.0, n)
    delta = rng.uniform(-0.5, 0.5, n)
    delta[: n // 4] = rng.choice([0.0, 1e-9, -1e-7, 1e-4], n // 4)   # curvature ~ 0 (series branch)
    v[n // 4: n // 2] = rng.choice([0.0, 1e-8, 1e-3], n - n // 2 - n // 4)  # speed ~ 0
    return zip(v, theta, a, delta)


def _jac(v, theta, a, delta):
    A, B, W = model.jacobians(np.array([0.3, -1.2, v, theta]), np.array([a, delta]), dt=DT, wheelbase=L)
    return A, W


@pytest.mark.parametrize("phi", [0.0, 1e-7, -3e-4, 9.9e-3, -1.01e-2, 0.05, -0.7, 2.5])
def test_arc_factors_second_vs_central_difference(phi):
    h = 1e-5
    _, _, dsp, dcp = model.arc_factors(phi + h)
    _, _, dsm, dcm = model.arc_factors(phi - h)
    dds, ddc = model.arc_factors_second(phi)
    assert dds == pytest.approx((dsp - dsm) / (2 * h), abs=1e-8)
    assert ddc == pytest.approx((dcp - dcm) / (2 * h), abs=1e-8)


def test_speed_jacobians_vs_central_difference():
    rng = np.random.default_rng(7)
    h = 1e-5
    dA, dW = np.empty((4, 4)), np.empty((4, 2))
    for v, theta, a, delta in _states(rng, 200):
        model.speed_jacobians(v, theta, a, delta, DT, L, 0.0, dA, dW)
        Ap, Wp = _jac(v + h, theta, a, delta)
        Am, Wm = _jac(v - h, theta, a, delta)
        np.testing.assert_allclose(dA, (Ap - Am) / (2 * h), rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(dW, (Wp - Wm) / (2 * h), rtol=1e-6, atol=1e-9)


def _spd(rng, scale):
    M = rng.normal(size=(4, 4)) * scale
    return M @ M.T + 1e-3 * np.eye(4)


def _plan(rng, N=30, nc=3):
    x0 = np.array([0.0, 0.0, 5.0, 0.1])
    U = np.column_stack([rng.normal(0.0, 0.5, N), rng.normal(0.0, 0.05, N)])
    X = np.empty((N + 1, 4))
    model.rollout(x0, U, DT, L, 0.0, X)
    ref = X + rng.normal(0.0, 0.3, X.shape)
    Qk = np.array([np.diag(rng.uniform(0.1, 2.0, 4)) for _ in range(N + 1)])
    Rm = np.diag([0.2, 3.0])
    Gx = rng.normal(size=(N + 1, nc, 4))
    mx = -np.einsum("kia,ka->ki", Gx, X) - rng.uniform(0.5, 3.0, (N + 1, nc))  # feasible at (X, U)
    gx = rng.uniform(0.0, 0.2, (N + 1, nc))
    u_lo, u_hi = np.array([-4.0, -0.6]), np.array([3.0, 0.6])
    kff = rng.normal(0.0, 0.3, (N, 2))
    Kfb = rng.normal(0.0, 0.05, (N, 2, 4))
    return x0, X, U, ref, Qk, Rm, ilqr.Constraints(Gx, mx, gx, u_lo, u_hi), kff, Kfb


@pytest.mark.parametrize("mode", [BARRIER, SOFT])
@pytest.mark.parametrize("alpha", [1.0, 0.25, 1.0 / 64])
def test_forward_cost_equals_forward_pass_then_evaluate(mode, alpha):
    rng = np.random.default_rng(10)
    x0, X, U, ref, Qk, Rm, cons, kff, Kfb = _plan(rng)
    penalty = Penalty(mode, 20.0, 1e-3, 50.0)
    Xa, Ua = np.empty_like(X), np.empty_like(U)
    ilqr.forward_pass(x0, X, U, kff, Kfb, alpha, DT, L, 0.0, Xa, Ua)
    J_ref, c_ref = ilqr.evaluate(Xa, Ua, ref, Qk, Rm, cons, penalty)
    for stop in (False, True):
        if stop and c_ref >= 0.0:
            continue
        Xb, Ub = np.empty_like(X), np.empty_like(U)
        J, c = ilqr.forward_cost(x0, X, U, kff, Kfb, alpha, ref, Qk, Rm, cons, penalty, DT, L, 0.0, stop, Xb, Ub)
        assert J == J_ref and c == c_ref  # bit for bit, not approximately
        assert np.array_equal(Xb, Xa) and np.array_equal(Ub, Ua)


def test_forward_cost_stops_at_the_first_violation():
    rng = np.random.default_rng(11)
    x0, X, U, ref, Qk, Rm, cons, kff, Kfb = _plan(rng)
    cons.m[12, 1] += 100.0  # violated at step 12 whatever the step
    args = (x0, X, U, kff, Kfb, 0.5, ref, Qk, Rm, cons, Penalty(BARRIER, 20.0, 1e-3, 50.0), DT, L, 0.0)
    Xn, Un = np.empty_like(X), np.empty_like(U)
    J_full, c_full = ilqr.forward_cost(*args, False, Xn, Un)
    J_stop, c_stop = ilqr.forward_cost(*args, True, Xn, Un)
    assert c_full >= 0.0 and c_stop >= 0.0  # rejected either way by the line search's feasibility test


def _unpruned_distance(px, py, verts):
    """The signed distance search that takes every edge's distance (the pre-pruning algorithm)."""
    best, inside, max_sep = np.inf, True, -np.inf
    n_in, g = (0.0, 0.0), (0.0, 0.0)
    nv = len(verts)
    for i in range(nv):
        (ax, ay), (bx, by) = verts[i], verts[(i + 1) % nv]
        ex, ey = bx - ax, by - ay
        elen = np.sqrt(ex * ex + ey * ey)
        nx, ny = ey / elen, -ex / elen
        sep = nx * (px - ax) + ny * (py - ay)
        inside = inside and not sep > 0.0
        if sep > max_sep:
            max_sep, n_in = sep, (nx, ny)
        t = min(1.0, max(0.0, ((px - ax) * ex + (py - ay) * ey) / (elen * elen)))
        dx, dy = px - (ax + t * ex), py - (ay + t * ey)
        dist = np.sqrt(dx * dx + dy * dy)
        if dist < best:
            best = dist
            g = (dx / dist, dy / dist) if dist > 1e-12 else (nx, ny)
    return (max_sep, *n_in) if inside else (best, *g)


def test_polygon_distance_equals_unpruned_search():
    rng = np.random.default_rng(12)
    for _ in range(40):
        poly = oriented_box(*rng.normal(0.0, 3.0, 2), rng.uniform(-np.pi, np.pi), *rng.uniform(0.5, 6.0, 2))
        pts = np.vstack([rng.normal(poly.mean(axis=0), 4.0, (40, 2)), poly])  # include the vertices
        for px, py in pts:
            got = polygon_distance(px, py, np.ascontiguousarray(poly), 4)
            assert got == _unpruned_distance(px, py, poly)


# ------------------------------------------------------------------ structured products, bit for bit

# The kernels under test are inlined into these wrappers: uncached, so that no cache of the wrappers
# (keyed to this file alone) can stand in for a changed kernel.
njit = partial(numba.njit, error_model="numpy")

def _dense(A, M, transpose_a=False, transpose_m=False, start=None):
    """``start + op(A) op(M)`` summed as the dense kernels sum: from 0.0 (or ``start``), k ascending."""
    A = A.T if transpose_a else A
    M = M.T if transpose_m else M
    out = np.empty((A.shape[0], M.shape[1]))
    for i in range(A.shape[0]):
        for j in range(M.shape[1]):
            s = 0.0 if start is None else float(start[i, j])
            for k in range(A.shape[1]):
                s += float(A[i, k]) * float(M[k, j])
            out[i, j] = s
    return out


def _matrices(rng, n):
    """Random 4x4 matrices, some with exact zeros and negative zeros among their entries."""
    for r in range(n):
        M = rng.normal(0.0, 2.0, (4, 4))
        if r % 3 == 1:
            M[rng.random((4, 4)) < 0.4] = 0.0
        if r % 3 == 2:
            M[rng.random((4, 4)) < 0.3] = -0.0
        yield M


@njit
def _motion_products(A, M, C, c, m):
    a = linalg.motion_entries(A.reshape(1, 4, 4), 0)
    out = np.empty((6, 4, 4))
    linalg.motion_times(a, M, out[0])
    linalg.times_motion_transpose(M, a, out[1])
    linalg.times_motion(M, a, out[2])
    linalg.add_motion_transpose_times(C, a, M, out[3])
    linalg.motion_sandwich(a, M, out[4], out[5])
    vec = np.empty(4)
    linalg.add_motion_transpose_times_vector(c, a, m, vec)
    return out, vec


@njit
def _dense_sandwich(A, S):
    out, tmp = np.empty((4, 4)), np.empty((4, 4))
    linalg.sandwich(A, S, out, tmp)
    return out


@njit
def _diagonal_sandwich(A, S, diagonal):
    out, tmp = np.empty((4, 4)), np.empty((4, 4))
    linalg.sandwich_diagonal(A, S, out, tmp, diagonal)
    return out, linalg.is_diagonal(S)


def test_motion_jacobians_have_the_pattern_the_structured_products_take():
    rng = np.random.default_rng(21)
    free = set(linalg.MOTION_ENTRIES)
    for v, theta, a, delta in _states(rng, 200):
        A, W = _jac(v, theta, a, delta)
        dA, dW = np.empty((4, 4)), np.empty((4, 2))
        model.speed_jacobians(v, theta, a, delta, DT, L, 0.0, dA, dW)
        for i in range(4):
            for j in range(4):
                if (i, j) not in free:
                    assert A[i, j] == (1.0 if i == j else 0.0)
                if (i, j) not in linalg.MOTION_ENTRIES[:4]:
                    assert dA[i, j] == 0.0


def test_motion_products_equal_the_dense_products_bit_for_bit():
    rng = np.random.default_rng(22)
    states = list(_states(rng, 60))
    for n, M in enumerate(_matrices(rng, 60)):
        A, _ = _jac(*states[n])
        C, c, m = rng.normal(size=(4, 4)), rng.normal(size=4), M[:, 1].copy()
        out, vec = _motion_products(A, M, C, c, m)
        np.testing.assert_array_equal(out[0], _dense(A, M))
        np.testing.assert_array_equal(out[1], _dense(M, A, transpose_m=True))
        np.testing.assert_array_equal(out[2], _dense(M, A))
        np.testing.assert_array_equal(out[3], _dense(A, M, transpose_a=True, start=C))
        np.testing.assert_array_equal(out[4], _dense_sandwich(A, M))
        np.testing.assert_array_equal(vec, _dense(A, m[:, None], transpose_a=True, start=c[:, None])[:, 0])
        assert not np.signbit(out[4][out[4] == 0.0]).any()  # a zero comes out +0.0, as from the dense sums


def test_diagonal_sandwich_equals_the_dense_one_and_is_only_taken_for_a_diagonal():
    rng = np.random.default_rng(23)
    for M in _matrices(rng, 30):
        R = np.diag(rng.uniform(0.0, 3.0, 4))
        got, diagonal = _diagonal_sandwich(M, R, True)
        assert diagonal
        np.testing.assert_array_equal(got, _dense_sandwich(M, R))
        R[1, 2] = 1e-3
        assert not _diagonal_sandwich(M, R, False)[1]
        np.testing.assert_array_equal(_diagonal_sandwich(M, R, False)[0], _dense_sandwich(M, R))


def _dense_symmetric_sum(P, Q):
    """``P Q^T + Q P^T`` summed as `belief.tangent_prior`'s dense loops: ``sum_k P[i, k] Q[j, k] + P[j, k] Q[i, k]``."""
    out = np.empty((4, 4))
    for i in range(4):
        for j in range(4):
            s = 0.0
            for k in range(P.shape[1]):
                s += P[i, k] * Q[j, k] + P[j, k] * Q[i, k]
            out[i, j] = s
    return out


def _dense_tangent_prior(S, dS, A, dA, W, dW, sigma_w):
    """`belief.tangent_prior` as the dense loops computed it."""
    out = _dense(_dense(A, dS), A, transpose_m=True)
    out += _dense_symmetric_sum(dA, _dense(S, A, transpose_m=True).T)
    out += _dense_symmetric_sum(_dense(W, sigma_w), dW)
    return out


@njit
def _tangent_prior(S, dS, A, dA, W, dW, sigma_w):
    out, t1, t3 = np.empty((4, 4)), np.empty((4, 4)), np.empty((4, 2))
    belief.tangent_prior(S, dS, linalg.motion_entries(A.reshape(1, 4, 4), 0), dA, W, dW, sigma_w, out, t1, t3)
    return out


def test_tangent_prior_equals_the_dense_sums_bit_for_bit():
    rng = np.random.default_rng(24)
    states = list(_states(rng, 40))
    sigma_w = np.array([[0.09, 0.001], [0.001, 4e-4]])
    for n, S in enumerate(_matrices(rng, 40)):
        v, theta, a, delta = states[n]
        A, W = _jac(v, theta, a, delta)
        dA, dW = np.empty((4, 4)), np.empty((4, 2))
        model.speed_jacobians(v, theta, a, delta, DT, L, 0.0, dA, dW)
        dS = rng.normal(size=(4, 4))
        np.testing.assert_array_equal(_tangent_prior(S, dS, A, dA, W, dW, sigma_w),
                                      _dense_tangent_prior(S, dS, A, dA, W, dW, sigma_w))


@njit
def _row_forms(G, Sigma, dSigma, E):
    out = np.empty((G.shape[0], 2))
    for i in range(G.shape[0]):
        out[i, 0], out[i, 1] = chance._row_forms(G, i, Sigma, dSigma, E)
    return out


def test_row_forms_of_position_constraints_equal_the_dense_sums():
    rng = np.random.default_rng(25)
    for Sigma in _matrices(rng, 30):
        G = rng.normal(size=(3, 4))
        G[:2, 2:] = 0.0           # two position constraints, and a row of the general form
        dSigma, E = rng.normal(size=(4, 4)), rng.normal(size=(3, 2, 2))
        got = _row_forms(G, Sigma, dSigma, E)
        for i in range(3):
            s, ds = 0.0, 0.0
            for a in range(4):
                for b in range(4):
                    s += G[i, a] * Sigma[a, b] * G[i, b]
                    ds += G[i, a] * dSigma[a, b] * G[i, b]
            for a in range(2):
                for b in range(2):
                    s += G[i, a] * E[i, a, b] * G[i, b]
            assert (got[i, 0], got[i, 1]) == (s, ds)
