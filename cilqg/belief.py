"""Belief dynamics of Sec. IV-A: Algorithm 2 (Variance Propagation).

Along a nominal trajectory the expected-measurement approximation (`eq:fake_measurement`) keeps
the belief mean on the nominal, so only the covariance is propagated.  It depends on the nominal
(through ``A``, ``W`` and ``V`` proportional to speed) but not on the deviation variables of the
inner loop; that is why the outer loop of Algorithm 1 recomputes it (ERRATA item 3).
"""
import numpy as np
from numba import njit

from .linalg import sandwich, sandwich_noise, spd_inverse, symmetrize
from .model import NU, NW, NX, dynamics_jacobians, measurement_covariance, measurement_jacobians

COV_NONE = 0    # CILQR: deterministic, Sigma = 0
COV_CLOSED = 1  # CILQG, GBSP: prior and measurement update
COV_OPEN = 2    # Open CILQG: prior only (ERRATA item 4)


@njit(cache=True)
def kalman_prior(Sigma_m, A, W, sigma_w, out, tmp4, tmp42, wsw):
    """`eq:KF_prior`: ``Sigma^p = A Sigma^m A^T + W Sigma_w W^T``."""
    sandwich(A, Sigma_m, out, tmp4)
    sandwich_noise(W, sigma_w, wsw, tmp42)
    for i in range(NX):
        for j in range(NX):
            out[i, j] += wsw[i, j]


@njit(cache=True)
def kalman_update(Sigma_p, H, R, out, K, scratch):
    """`eq:KF_measurement` (ERRATA item 1), Joseph form.

    ``S = H Sigma^p H^T + R`` with ``R = V Sigma_v V^T``, ``K = Sigma^p H^T S^-1``,
    ``Sigma^m = (I - K H) Sigma^p (I - K H)^T + K R K^T``; ``K`` receives the gain.
    Returns False if ``S`` is singular.  ``scratch`` holds six ``(n, n)`` work blocks (``r = n``).
    """
    PHt, S, Sinv, IKH, tmp, krk = scratch
    n = r = NX
    for i in range(n):
        for j in range(r):
            s = 0.0
            for k in range(n):
                s += Sigma_p[i, k] * H[j, k]
            PHt[i, j] = s
    for i in range(r):
        for j in range(r):
            s = R[i, j]
            for k in range(n):
                s += H[i, k] * PHt[k, j]
            S[i, j] = s
    if not spd_inverse(S, Sinv, tmp):
        return False
    for i in range(n):
        for j in range(r):
            s = 0.0
            for k in range(r):
                s += PHt[i, k] * Sinv[k, j]
            K[i, j] = s
    for i in range(n):
        for j in range(n):
            s = 1.0 if i == j else 0.0
            for k in range(r):
                s -= K[i, k] * H[k, j]
            IKH[i, j] = s
    sandwich(IKH, Sigma_p, out, tmp)
    sandwich(K, R, krk, tmp)
    for i in range(n):
        for j in range(n):
            out[i, j] += krk[i, j]
    symmetrize(out)
    return True


@njit(cache=True)
def variance_propagation(X, U, Sigma0, sigma_w, sigma_v, meas_floor, dt, wheelbase, mode, Sigma, dSigma_dv):
    """Algorithm 2 (Variance Propagation): ``Sigma[k]`` for ``k = 0..N`` along the nominal ``(X, U)``.

    for k = 0 .. N-1:
        A_k, W_k at (x_k, u_k); H_{k+1}, V_{k+1} at x_{k+1}          # eq:linearize, eq:coefficient
        Sigma^p_{k+1} = A_k Sigma^m_k A_k^T + W_k Sigma_w W_k^T         # eq:KF_prior
        Sigma^m_{k+1} = Joseph update with S = H Sigma^p H^T + V Sigma_v V^T   # eq:KF_measurement
    ``mode`` is COV_CLOSED (with the update), COV_OPEN (prior only) or COV_NONE (Sigma = 0).

    ``dSigma_dv[k]`` is the tangent of ``Sigma_k`` along a uniform change of the nominal speed
    (every ``v_j``, ``j <= k``, moved together): ERRATA item 3's dependence of the belief on the
    nominal, to first order.  Propagated alongside, with ``A' = dA/dv``, ``W' = dW/dv``::

        dSigma^p = A dSigma^m A^T + A' Sigma^m A^T + A Sigma^m A'^T + W' Sigma_w W^T + W Sigma_w W'^T
        dSigma^m = (I - K H) dSigma^p (I - K H)^T + K dR K^T,   dR = 2 v Sigma_v

    (at the optimal gain the Joseph form is stationary in ``K``).  Returns False if an innovation
    covariance was singular.
    """
    N = U.shape[0]
    A, B, W = np.empty((NX, NX)), np.empty((NX, NU)), np.empty((NX, NW))
    Ae, We = np.empty((NX, NX)), np.empty((NX, NW))
    H, V, R = np.empty((NX, NX)), np.empty((NX, NX)), np.empty((NX, NX))
    Sp, dSp, K = np.empty((NX, NX)), np.empty((NX, NX)), np.empty((NX, NX))
    t1, t2, t3 = np.empty((NX, NX)), np.empty((NX, NX)), np.empty((NX, NW))
    xe = np.empty(NX)
    scratch = (np.empty((NX, NX)), np.empty((NX, NX)), np.empty((NX, NX)), np.empty((NX, NX)),
               np.empty((NX, NX)), np.empty((NX, NX)))
    IKH = scratch[3]
    eps = 1e-6
    ok = True
    dSigma_dv[:] = 0.0
    Sigma[:] = 0.0
    if mode == COV_NONE:
        return ok
    Sigma[0] = Sigma0
    for k in range(N):
        dynamics_jacobians(X[k], U[k], dt, wheelbase, A, B, W)
        kalman_prior(Sigma[k], A, W, sigma_w, Sp, t1, t3, t2)
        xe[:] = X[k]
        xe[2] += eps
        dynamics_jacobians(xe, U[k], dt, wheelbase, Ae, B, We)
        for i in range(NX):
            for j in range(NX):
                Ae[i, j] = (Ae[i, j] - A[i, j]) / eps
            for j in range(NW):
                We[i, j] = (We[i, j] - W[i, j]) / eps
        tangent_prior(Sigma[k], dSigma_dv[k], A, Ae, W, We, sigma_w, dSp, t1, t3)
        if mode == COV_OPEN:
            Sigma[k + 1] = Sp
            dSigma_dv[k + 1] = dSp
            continue
        measurement_jacobians(X[k + 1], H, V)
        measurement_covariance(X[k + 1], sigma_v, meas_floor, R)
        if not kalman_update(Sp, H, R, Sigma[k + 1], K, scratch):
            Sigma[k + 1] = Sp
            dSigma_dv[k + 1] = dSp
            ok = False
            continue
        sandwich(IKH, dSp, dSigma_dv[k + 1], t1)
        sandwich(K, sigma_v, t2, t1)
        two_v = 2.0 * X[k + 1, 2]
        for i in range(NX):
            for j in range(NX):
                dSigma_dv[k + 1, i, j] += two_v * t2[i, j]
    return ok


@njit(cache=True)
def tangent_prior(S, dS, A, dA, W, dW, sigma_w, out, t1, t3):
    """``out = A dS A^T + dA S A^T + A S dA^T + dW Sigma_w W^T + W Sigma_w dW^T`` (tangent of eq:KF_prior)."""
    sandwich(A, dS, out, t1)
    for i in range(NX):          # t1 = S A^T
        for j in range(NX):
            s = 0.0
            for k in range(NX):
                s += S[i, k] * A[j, k]
            t1[i, j] = s
    for i in range(NX):          # + dA (S A^T) and its transpose
        for j in range(NX):
            s = 0.0
            for k in range(NX):
                s += dA[i, k] * t1[k, j] + dA[j, k] * t1[k, i]
            out[i, j] += s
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
