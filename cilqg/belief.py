"""Belief dynamics of Sec. IV-A: Algorithm 2 (Variance Propagation).

Along a nominal trajectory the expected-measurement approximation (`eq:fake_measurement`) keeps
the belief mean on the nominal, so only the covariance is propagated.  It depends on the nominal
(through ``A``, ``W`` and ``V`` proportional to speed) but not on the deviation variables of the
inner loop; that is why the outer loop of Algorithm 1 recomputes it (notes N3).
"""
from typing import NamedTuple

import numpy as np

from .jit import njit
from .linalg import (is_diagonal, motion_entries, motion_sandwich, sandwich, sandwich_diagonal, sandwich_noise,
                     spd_inverse, symmetrize, times_motion_transpose)
from .model import NU, NW, NX, jacobians_at, measurement_covariance_at_speed, speed_jacobians

COV_NONE = 0    # CILQR: deterministic, Sigma = 0
COV_CLOSED = 1  # CILQG, GBSP: prior and measurement update
COV_OPEN = 2    # Open CILQG: prior only (notes N4)
COV_PRIOR = 3   # CILQG-CL: prior and update propagated, the a-priori Sigma^p_k returned (notes N27)


class Belief(NamedTuple):
    """The initial belief covariance and the noises that drive Algorithm 2 (C-contiguous float arrays).

    Its scalars (sampling time, wheelbase, measurement floor, covariance mode) are solver settings
    (`solver.Settings`).
    """

    Sigma0: np.ndarray   # (4, 4) initial belief covariance
    sigma_w: np.ndarray  # (2, 2) actuator noise Sigma_w of [w_a, w_kappa]
    sigma_v: np.ndarray  # (4, 4) measurement noise Sigma_v of m


@njit(inline='always')
def kalman_prior(Sigma_m, a, W, sigma_w, out, tmp4, tmp42, wsw):
    """`eq:KF_prior`: ``Sigma^p = A Sigma^m A^T + W Sigma_w W^T`` (``A``, ``W`` of `model.jacobians_at`;
    ``a``: ``A``'s `linalg.motion_entries`)."""
    motion_sandwich(a, Sigma_m, out, tmp4)
    sandwich_noise(W, sigma_w, wsw, tmp42)
    for i in range(NX):
        for j in range(NX):
            out[i, j] += wsw[i, j]


@njit(inline='always')
def kalman_update_identity(Sigma_p, R, out, K, IKH, S, Sinv, tmp, krk, diagonal):
    """`eq:KF_measurement` (notes N1) for ``H = I``, the measurement model of `model.measurement_jacobians`.

    ``S = Sigma^p + R``, ``K = Sigma^p S^-1``, ``Sigma^m = (I - K) Sigma^p (I - K)^T + K R K^T``;
    ``K`` and ``IKH = I - K`` receive the gain; returns False if ``S`` is singular.  ``diagonal``:
    ``R``'s off-diagonal entries are zero (a diagonal ``Sigma_v``, `linalg.sandwich_diagonal`).
    """
    for i in range(NX):
        for j in range(NX):
            S[i, j] = R[i, j] + Sigma_p[i, j]
    if not spd_inverse(S, Sinv, tmp):
        return False
    for i in range(NX):
        for j in range(NX):
            s = 0.0
            for k in range(NX):
                s += Sigma_p[i, k] * Sinv[k, j]
            K[i, j] = s
    for i in range(NX):
        for j in range(NX):
            IKH[i, j] = (1.0 if i == j else 0.0) - K[i, j]
    sandwich(IKH, Sigma_p, out, tmp)
    sandwich_diagonal(K, R, krk, tmp, diagonal)
    for i in range(NX):
        for j in range(NX):
            out[i, j] += krk[i, j]
    symmetrize(out)
    return True


@njit
def kalman_update_call(Sigma_p, R, out, K, IKH, S, Sinv, tmp, krk, diagonal):
    """`kalman_update_identity` called rather than inlined (one compiled copy where it is used twice)."""
    return kalman_update_identity(Sigma_p, R, out, K, IKH, S, Sinv, tmp, krk, diagonal)


@njit(inline='always')
def tangent_update(IKH, K, dSp, sigma_v, two_v, out, t1, t2, diagonal):
    """``out = (I - K H) dSigma^p (I - K H)^T + K dR K^T`` with ``dR = 2 v Sigma_v`` (tangent of
    eq:KF_measurement; the Joseph form is stationary in ``K`` at the optimal gain); ``diagonal``:
    ``Sigma_v`` is."""
    sandwich(IKH, dSp, out, t1)
    sandwich_diagonal(K, sigma_v, t2, t1, diagonal)
    for i in range(NX):
        for j in range(NX):
            out[i, j] += two_v * t2[i, j]


@njit(inline='always')
def _store(dst, k, src):
    """``dst[k] = src`` for a ``(4, 4)`` block (no row view)."""
    for i in range(NX):
        for j in range(NX):
            dst[k, i, j] = src[i, j]


@njit(inline='always')
def _copy(dst, src):
    for i in range(NX):
        for j in range(NX):
            dst[i, j] = src[i, j]


@njit
def variance_propagation(X, U, Sigma0, sigma_w, sigma_v, meas_floor, dt, wheelbase, clamp, mode, Sigma, dSigma_dv):
    """Algorithm 2 (Variance Propagation): ``Sigma[k]`` for ``k = 0..N`` along the nominal ``(X, U)``.

    for k = 0 .. N-1:
        A_k, W_k at (x_k, u_k); H_{k+1}, V_{k+1} at x_{k+1}          # eq:linearize, eq:coefficient
        Sigma^p_{k+1} = A_k Sigma^m_k A_k^T + W_k Sigma_w W_k^T         # eq:KF_prior
        Sigma^m_{k+1} = Joseph update with S = H Sigma^p H^T + V Sigma_v V^T   # eq:KF_measurement
    ``mode`` is COV_CLOSED (with the update), COV_OPEN (prior only) or COV_NONE (Sigma = 0).
    COV_PRIOR propagates as COV_CLOSED but returns ``Sigma[k+1] = Sigma^p_{k+1}``: the covariance
    of the true state at step ``k+1`` given the measurements up to step ``k``, the information of
    the replan that last acts before step ``k+1`` in closed loop (notes N27).
    The measurement model has ``H = I`` (`model.measurement_jacobians`), so the update is
    `kalman_update_identity`, and ``V Sigma_v V^T + floor I`` is `model.measurement_covariance`.

    ``dSigma_dv[k]`` is the tangent of ``Sigma_k`` along a uniform change of the nominal speed
    (every ``v_j``, ``j <= k``, moved together): notes N3's dependence of the belief on the
    nominal, to first order.  Propagated alongside, with ``A' = dA/dv``, ``W' = dW/dv``
    (`model.speed_jacobians`)::

        dSigma^p = A dSigma^m A^T + A' Sigma^m A^T + A Sigma^m A'^T + W' Sigma_w W^T + W Sigma_w W'^T
        dSigma^m = (I - K H) dSigma^p (I - K H)^T + K dR K^T,   dR = 2 v Sigma_v

    (at the optimal gain the Joseph form is stationary in ``K``).  ``clamp = sigma_a > 0``: the
    Jacobians are those of the mean motion under the truth's clamp (`model.jacobians_at`, notes N30).
    Returns False if an innovation covariance was singular.
    """
    N = U.shape[0]
    ok = True
    dSigma_dv[:] = 0.0
    Sigma[:] = 0.0
    if mode == COV_NONE:
        return ok
    # scratch allocated once per call; the step loop below makes no views of the trajectories
    A1, B1, W1 = np.empty((1, NX, NX)), np.empty((1, NX, NU)), np.empty((1, NX, NW))
    W = W1[0]
    blk = np.empty((14, NX, NX))
    dA, R, Sm, dSm, Sp, dSp, K, IKH = blk[0], blk[1], blk[2], blk[3], blk[4], blk[5], blk[6], blk[7]
    S, Sinv, t1, t2, t4, krk = blk[8], blk[9], blk[10], blk[11], blk[12], blk[13]
    nblk = np.empty((2, NX, NW))
    dW, t3 = nblk[0], nblk[1]
    diagonal = is_diagonal(sigma_v)
    for i in range(NX):
        for j in range(NX):
            Sm[i, j] = Sigma0[i, j]
            dSm[i, j] = 0.0
    _store(Sigma, 0, Sm)
    for k in range(N):
        v, th, a, delta = X[k, 2], X[k, 3], U[k, 0], U[k, 1]
        jacobians_at(v, th, a, delta, dt, wheelbase, clamp, A1, B1, W1, 0)
        speed_jacobians(v, th, a, delta, dt, wheelbase, clamp, dA, dW)
        a_k = motion_entries(A1, 0)
        kalman_prior(Sm, a_k, W, sigma_w, Sp, t1, t3, t2)
        tangent_prior(Sm, dSm, a_k, dA, W, dW, sigma_w, dSp, t1, t3)
        updated = False
        if mode != COV_OPEN:
            measurement_covariance_at_speed(X[k + 1, 2], sigma_v, meas_floor, R)
            updated = kalman_update_identity(Sp, R, Sm, K, IKH, S, Sinv, t4, krk, diagonal)
            ok = ok and updated
        if updated:
            tangent_update(IKH, K, dSp, sigma_v, 2.0 * X[k + 1, 2], dSm, t1, t2, diagonal)
        else:
            _copy(Sm, Sp)
            _copy(dSm, dSp)
        if mode == COV_PRIOR:
            _store(Sigma, k + 1, Sp)
            _store(dSigma_dv, k + 1, dSp)
        else:
            _store(Sigma, k + 1, Sm)
            _store(dSigma_dv, k + 1, dSm)
    return ok


def covariance_along(problem, states, controls, mode, clamp=0.0):
    """Algorithm 2 (`variance_propagation`) in covariance ``mode`` along any plan ``(states, controls)``
    of ``problem`` (a `cilqg.problem.Problem`), from its initial belief: ``Sigma (N+1, 4, 4)`` (``clamp``:
    `model.jacobians_at`)."""
    Sigma = np.empty((problem.horizon + 1, NX, NX))
    variance_propagation(np.ascontiguousarray(states, float), np.ascontiguousarray(controls, float),
                         np.ascontiguousarray(problem.cov0, float), np.ascontiguousarray(problem.sigma_w, float),
                         np.ascontiguousarray(problem.sigma_v, float), float(problem.meas_floor), float(problem.dt),
                         float(problem.wheelbase), float(clamp), int(mode), Sigma, np.empty_like(Sigma))
    return Sigma


@njit(inline='always')
def tangent_prior(S, dS, a, dA, W, dW, sigma_w, out, t1, t3):
    """``out = A dS A^T + dA S A^T + A S dA^T + dW Sigma_w W^T + W Sigma_w dW^T`` (tangent of eq:KF_prior).

    ``A`` (its entries ``a``), ``dA`` of `model.jacobians_at` and `model.speed_jacobians`: ``dA`` is zero but for rows 0
    and 1 of columns 2 and 3, so ``dA (S A^T)`` and its transpose have their terms there alone
    (in the order of the dense sum ``sum_k dA[i, k] t1[k, j] + dA[j, k] t1[k, i]``, bit for bit), and, under
    the clamp (notes N30), for ``dA[2, 2]`` and ``dA[3, 2]``, added after them.
    """
    motion_sandwich(a, dS, out, t1)
    times_motion_transpose(S, a, t1)  # t1 = S A^T
    for i in range(2):                # + dA (S A^T) and its transpose
        di2, di3 = dA[i, 2], dA[i, 3]
        for j in range(2):
            dj2, dj3 = dA[j, 2], dA[j, 3]
            out[i, j] += 0.0 + (di2 * t1[2, j] + dj2 * t1[2, i]) + (di3 * t1[3, j] + dj3 * t1[3, i])
        for j in range(2, NX):
            s = 0.0 + di2 * t1[2, j] + di3 * t1[3, j]
            out[i, j] += s
            out[j, i] += s
    for i in range(2, NX):       # + the clamp's dA[2, 2], dA[3, 2] (zero without it)
        di2 = dA[i, 2]
        if di2 != 0.0:
            for j in range(NX):
                s = di2 * t1[2, j]
                out[i, j] += s
                out[j, i] += s
    for i in range(NX):          # t3 = W Sigma_w
        for j in range(NW):
            s = 0.0
            for k in range(NW):
                s += W[i, k] * sigma_w[k, j]
            t3[i, j] = s
    for i in range(NX):          # + (W Sigma_w) dW^T and its transpose
        for j in range(NX):
            s = 0.0
            for k in range(NW):
                s += t3[i, k] * dW[j, k] + t3[j, k] * dW[i, k]
            out[i, j] += s
