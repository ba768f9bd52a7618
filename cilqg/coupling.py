"""The tightening's full first-order dependence on the plan (notes N31).

The tightening ``gamma_{k,i} = Phi^-1(p) sqrt(G_i(x_k) (Sigma_k + Sigma_obs) G_i(x_k)^T)`` depends on
the whole nominal: ``Sigma_k`` through Algorithm 2 on every ``(x_j, u_j)``, ``j < k`` (``A``, ``W`` and
the speed-dependent measurement noise, notes N3), and ``G_i`` on ``x_k`` itself.  A local optimum
of the belief-coupled problem is a KKT point of it,

    grad J + sum_{k,i} lambda_{k,i} (grad g_{k,i} + grad gamma_{k,i}) = 0,

while Algorithm 1's inner loop, with ``gamma`` frozen along the nominal (Algorithm 3), sees only
``grad g`` and the uniform speed term of notes N17.  The gradient of the tightening part is the
gradient of one scalar,

    Psi(X, U) = sum_{k,i} lambda_{k,i} gamma_{k,i}(X, U)      (lambda fixed)

which `tightening_gradient` computes in one reverse sweep through Algorithm 2 (the adjoint of the
Kalman recursion).  The KKT test of plans (`cilqg.kkt`) is built on it.
"""
import numpy as np
from numba import njit

from .belief import COV_NONE, COV_OPEN, COV_PRIOR, kalman_prior, kalman_update_call
from .chance import chance_constraint_call, state_constraints_call
from .linalg import sandwich
from .model import NU, NW, NX, jacobians_at, jacobians_call, measurement_covariance_at_speed

FD_STEP = 1e-6  # relative step of the central differences of the model's Jacobians and the constraint gradients


@njit(cache=True, inline='always')
def _pair(P, X, Y):
    """``<P, X Y^T> = sum_ab P_ab (X Y^T)_ab`` for ``X (4, n)``, ``Y (4, n)``."""
    s = 0.0
    for a in range(NX):
        for b in range(NX):
            xy = 0.0
            for c in range(X.shape[1]):
                xy += X[a, c] * Y[b, c]
            s += P[a, b] * xy
    return s


@njit(cache=True)
def _prior_gradient(P, Sm, v, theta, a, delta, dt, wheelbase, sigma_w, A1, B1, W1, Wsw, SmAt, grad4):
    """``grad4 = d <P, A Sm A^T + W Sigma_w W^T> / d(v, theta, a, delta)`` at fixed ``Sm`` (``P`` symmetric):
    ``2 <P, dA Sm A^T> + 2 <P, dW Sigma_w W^T>``, with ``dA``, ``dW`` central differences of `eq:coefficient`."""
    jacobians_call(v, theta, a, delta, dt, wheelbase, A1, B1, W1, 0)
    for i in range(NX):
        for j in range(NX):
            s = 0.0
            for c in range(NX):
                s += Sm[i, c] * A1[0, j, c]
            SmAt[i, j] = s                      # Sm A^T
        for j in range(NW):
            s = 0.0
            for c in range(NW):
                s += W1[0, i, c] * sigma_w[c, j]
            Wsw[i, j] = s                       # W Sigma_w
    A0, W0 = A1[0].copy(), W1[0].copy()
    x = np.array([v, theta, a, delta])
    for q in range(4):
        h = FD_STEP * max(1.0, abs(x[q]))
        xp, xm = x.copy(), x.copy()
        xp[q] += h
        xm[q] -= h
        jacobians_call(xp[0], xp[1], xp[2], xp[3], dt, wheelbase, A1, B1, W1, 0)
        Ap, Wp = A1[0].copy(), W1[0].copy()
        jacobians_call(xm[0], xm[1], xm[2], xm[3], dt, wheelbase, A1, B1, W1, 0)
        dA, dW = (Ap - A1[0]) / (2.0 * h), (Wp - W1[0]) / (2.0 * h)
        s = 0.0
        for i in range(NX):
            for j in range(NX):
                t = 0.0
                for c in range(NX):
                    t += dA[i, c] * SmAt[c, j]
                s += P[i, j] * t
        grad4[q] = 2.0 * s + 2.0 * _pair(P, dW, Wsw)
    A1[0] = A0
    W1[0] = W0


@njit(cache=True)
def position_gradient(x, k, i, Sigma, extra, G, gamma, z, obstacles, xs, g, Gp, Gm, ep, tp, out):
    """``out = d gamma_i / d(px, py)`` at fixed ``Sigma`` (``G`` and ``gamma`` of Algorithm 3 at ``x``):
    ``z^2 G (Sigma + Sigma_obs) (dG/dp)^T / gamma``, ``dG/dp`` a central difference of the constraint
    gradient (`chance.state_constraints`; ``xs, g, Gp, Gm, ep, tp`` are its scratch)."""
    for a in range(2):
        h = FD_STEP * max(1.0, abs(x[a]))
        xs[:] = x
        xs[a] += h
        state_constraints_call(xs, k, obstacles, g, Gp, ep, tp)
        xs[a] -= 2.0 * h
        state_constraints_call(xs, k, obstacles, g, Gm, ep, tp)
        s = 0.0
        for b in range(NX):
            sb = 0.0
            for c in range(NX):
                sb += (Sigma[b, c] + (extra[i, b, c] if b < 2 and c < 2 else 0.0)) * G[i, c]
            s += sb * (Gp[i, b] - Gm[i, b]) / (2.0 * h)
        out[a] = z * z * s / gamma


@njit(cache=True)
def tightening_gradient(X, U, Sigma0, sigma_w, sigma_v, meas_floor, dt, wheelbase, mode, z, obstacles, lam,
                        grad_x, grad_u):
    """``grad_x = dPsi/dX``, ``grad_u = dPsi/dU`` of ``Psi = sum_{k>=1,i} lam[k, i] gamma_{k,i}(X, U)``,
    ``gamma`` of Algorithm 3 with ``Sigma_k`` of Algorithm 2 in covariance ``mode`` along ``(X, U)``
    taken as independent arguments (``X`` need not be the rollout of ``U``).  Returns ``Psi``.

    Forward: Algorithm 2, keeping ``A_k``, ``K_k``, ``Sigma^m_k``.  Reverse, with ``S_k = dPsi/dSigma_k
    = sum_i lam z^2 G_i^T G_i / (2 gamma)``, ``M`` the adjoint of ``Sigma^m_k`` and ``P`` of ``Sigma^p_k``::

        M <- M + S_k                                  (COV_CLOSED: Sigma_k = Sigma^m_k)
        P = (I - K)^T M (I - K),  dPsi/dv_k += 2 v_k <K^T M K, Sigma_v>   (eq:KF_measurement, R = v^2 Sigma_v + floor I;
                                                       the Joseph form is stationary in K at the optimal gain)
        P <- P + S_k                                  (COV_PRIOR: Sigma_k = Sigma^p_k;  COV_OPEN: P = M)
        dPsi/d(v, theta, a, delta)_{k-1} += 2 <P, dA Sigma^m A^T> + 2 <P, dW Sigma_w W^T>   (eq:KF_prior)
        M = A_{k-1}^T P A_{k-1}

    and the geometric part ``dgamma/dx_k = z^2 G (Sigma_k + Sigma_obs) (dG/dx_k)^T / gamma`` (a central
    difference of the constraint gradient in the position).
    """
    N = U.shape[0]
    nc = lam.shape[1]
    grad_x[:] = 0.0
    grad_u[:] = 0.0
    if mode == COV_NONE or z == 0.0:
        return 0.0
    A1, B1, W1 = np.empty((1, NX, NX)), np.empty((1, NX, NU)), np.empty((1, NX, NW))
    As, Ks, Sm_s, Sp_s = np.empty((N, NX, NX)), np.empty((N + 1, NX, NX)), np.empty((N + 1, NX, NX)), \
        np.empty((N + 1, NX, NX))
    updated = np.zeros(N + 1, np.bool_)
    blk = np.empty((10, NX, NX))
    R, IKH, S, Sinv, t4, krk, M, P, Sk, SmAt = (blk[0], blk[1], blk[2], blk[3], blk[4], blk[5], blk[6], blk[7],
                                                blk[8], blk[9])
    nblk = np.empty((2, NX, NW))
    t3, wsw_scratch = nblk[0], nblk[1]
    wsw, Sp, Sm = np.empty((NX, NX)), np.empty((NX, NX)), Sigma0.copy()
    Sm_s[0] = Sm
    for k in range(N):                                                           # forward: Algorithm 2
        jacobians_at(X[k, 2], X[k, 3], U[k, 0], U[k, 1], dt, wheelbase, A1, B1, W1, 0)
        As[k] = A1[0]
        kalman_prior(Sm, A1[0], W1[0], sigma_w, Sp, t4, t3, wsw)
        Sp_s[k + 1] = Sp
        if mode != COV_OPEN:
            measurement_covariance_at_speed(X[k + 1, 2], sigma_v, meas_floor, R)
            updated[k + 1] = kalman_update_call(Sp, R, Sm, Ks[k + 1], IKH, S, Sinv, t4, krk)
        if not updated[k + 1]:
            Sm[:] = Sp
        Sm_s[k + 1] = Sm
    Gk, mk, gk = np.empty((nc, NX)), np.empty(nc), np.empty(nc)
    gam, dgv, extra, tight = np.empty(nc), np.empty(nc), np.empty((nc, 2, 2)), np.empty(nc, np.bool_)
    Gp, Gm, ep, tp = np.empty((nc, NX)), np.empty((nc, NX)), np.empty((nc, 2, 2)), np.empty(nc, np.bool_)
    zero4, grad4, xs, pos = np.zeros((NX, NX)), np.empty(4), np.empty(NX), np.empty(2)
    psi = 0.0
    M[:] = 0.0
    for k in range(N, 0, -1):                                                    # reverse
        Sigk = Sp_s[k] if mode == COV_PRIOR else Sm_s[k]
        chance_constraint_call(X[k], k, Sigk, zero4, z, obstacles, Gk, mk, gam, dgv, extra, tight, gk)
        Sk[:] = 0.0
        for i in range(nc):
            if not tight[i] or gam[i] <= 0.0 or lam[k, i] == 0.0:
                continue
            psi += lam[k, i] * gam[i]
            w = lam[k, i] * z * z / (2.0 * gam[i])
            for a in range(NX):
                for b in range(NX):
                    Sk[a, b] += w * Gk[i, a] * Gk[i, b]
            position_gradient(X[k], k, i, Sigk, extra, Gk, gam[i], z, obstacles, xs, gk, Gp, Gm, ep, tp, pos)
            grad_x[k, 0] += lam[k, i] * pos[0]
            grad_x[k, 1] += lam[k, i] * pos[1]
        if mode != COV_PRIOR:                                                    # Sigma_k = Sigma^m_k
            M += Sk
        if updated[k]:
            K = Ks[k]
            for a in range(NX):
                for b in range(NX):
                    IKH[a, b] = (1.0 if a == b else 0.0) - K[a, b]
            sandwich(IKH.T, M, P, t4)                                            # P = (I-K)^T M (I-K)
            sandwich(K.T, M, krk, t4)                                            # K^T M K
            s = 0.0
            for a in range(NX):
                for b in range(NX):
                    s += krk[a, b] * sigma_v[a, b]
            grad_x[k, 2] += 2.0 * X[k, 2] * s
        else:
            P[:] = M
        if mode == COV_PRIOR:
            P += Sk
        j = k - 1
        _prior_gradient(P, Sm_s[j], X[j, 2], X[j, 3], U[j, 0], U[j, 1], dt, wheelbase, sigma_w, A1, B1, W1,
                        wsw_scratch, SmAt, grad4)
        grad_x[j, 2] += grad4[0]
        grad_x[j, 3] += grad4[1]
        grad_u[j, 0] += grad4[2]
        grad_u[j, 1] += grad4[3]
        sandwich(As[j].T, P, M, t4)                                              # M = A^T P A
    return psi
