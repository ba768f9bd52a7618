"""iLQR kernels of the inner loop (Sec. IV-C): cost, linearization, backward pass, line search.

The cost of a plan is the tracking cost `eq:test_cost_function` on the belief mean,
``sum_k (x_k - r_k)^T Q_k (x_k - r_k) + u_k^T R u_k`` (``Q_N`` is the terminal weight), plus the
constraint cost of every linearized, tightened constraint (``barrier.constraint_cost``): state
constraints ``C[k] = Gx[k] x_k + mx[k] + gx[k]`` at ``k = 1..N`` (step 0 is the given belief) and
control bounds ``u_lo <= u_k <= u_hi`` at ``k = 0..N-1``.  The constraint data stay fixed during
an inner loop; the outer loop of Algorithm 1 refreshes them.

All kernels use explicit loops over 4x4 / 2x2 blocks.
"""
import numpy as np
from numba import njit

from .barrier import constraint_cost
from .model import NU, NX, dynamics, dynamics_jacobians


@njit(cache=True)
def control_constraint_values(u, u_lo, u_hi, out):
    """``out = [u0 - hi0, lo0 - u0, u1 - hi1, lo1 - u1]`` (each ``<= 0`` when satisfied)."""
    for i in range(NU):
        out[2 * i] = u[i] - u_hi[i]
        out[2 * i + 1] = u_lo[i] - u[i]


@njit(cache=True)
def evaluate(X, U, ref, Qk, Rm, Gx, mx, gx, u_lo, u_hi, mode, t, delta, weight):
    """Total cost of the plan ``(X, U)`` and the largest constraint value ``max c`` over it."""
    N = U.shape[0]
    nc = mx.shape[1]
    J = 0.0
    cmax = -np.inf
    e = np.empty(NX)
    cu = np.empty(2 * NU)
    for k in range(N + 1):
        for a in range(NX):
            e[a] = X[k, a] - ref[k, a]
        for a in range(NX):
            for b in range(NX):
                J += e[a] * Qk[k, a, b] * e[b]
        if k >= 1:
            for i in range(nc):
                c = mx[k, i] + gx[k, i]
                for a in range(NX):
                    c += Gx[k, i, a] * X[k, a]
                J += constraint_cost(c, mode, t, delta, weight)[0]
                cmax = max(cmax, c)
        if k < N:
            for a in range(NU):
                for b in range(NU):
                    J += U[k, a] * Rm[a, b] * U[k, b]
            control_constraint_values(U[k], u_lo, u_hi, cu)
            for i in range(2 * NU):
                J += constraint_cost(cu[i], mode, t, delta, weight)[0]
                cmax = max(cmax, cu[i])
    return J, cmax


@njit(cache=True)
def linearize(X, U, dt, wheelbase, A, B, W):
    """``A_k, B_k`` (and ``W_k``) along the nominal, `eq:linearize` / `eq:coefficient`."""
    for k in range(U.shape[0]):
        dynamics_jacobians(X[k], U[k], dt, wheelbase, A[k], B[k], W[k])


@njit(cache=True)
def state_cost_derivatives(x, k, ref, Qk, Gx, mx, gx, mode, t, delta, weight, lx, lxx):
    """``l_x``, ``l_xx`` of the stage cost at ``x_k``: tracking plus constraint costs (ERRATA 13)."""
    for a in range(NX):
        s = 0.0
        for b in range(NX):
            s += 2.0 * Qk[k, a, b] * (x[b] - ref[k, b])
            lxx[a, b] = 2.0 * Qk[k, a, b]
        lx[a] = s
    if k == 0:
        return
    for i in range(mx.shape[1]):
        c = mx[k, i] + gx[k, i]
        for a in range(NX):
            c += Gx[k, i, a] * x[a]
        _, d1, d2 = constraint_cost(c, mode, t, delta, weight)
        for a in range(NX):
            ga = Gx[k, i, a]
            if ga == 0.0:
                continue
            lx[a] += d1 * ga
            for b in range(NX):
                lxx[a, b] += d2 * ga * Gx[k, i, b]


@njit(cache=True)
def backward_pass(X, U, A, B, ref, Qk, Rm, Gx, mx, gx, u_lo, u_hi, mode, t, delta, weight, rho, kff, Kfb):
    """Riccati recursion of `eq:backward-definition` with ERRATA item 14.

    Q_x = l_x + A^T V_x'             Q_u = l_u + B^T V_x'
    Q_xx = l_xx + A^T V_xx' A        Q_ux = l_ux + B^T V_xx' A       Q_uu = l_uu + B^T V_xx' B
    k = -(Q_uu + rho I)^-1 Q_u       K = -(Q_uu + rho I)^-1 Q_ux
    V_x = Q_x + K^T Q_uu k + K^T Q_u + Q_ux^T k
    V_xx = Q_xx + K^T Q_uu K + K^T Q_ux + Q_ux^T K   (symmetrized)
    Returns ``(ok, dV1, dV2)``: the model predicts a cost change ``alpha dV1 + alpha^2 dV2``.
    """
    N = U.shape[0]
    Vx, Vxx = np.empty(NX), np.empty((NX, NX))
    lx, lxx = np.empty(NX), np.empty((NX, NX))
    Qx, Qu = np.empty(NX), np.empty(NU)
    Qxx, Qux, Quu = np.empty((NX, NX)), np.empty((NU, NX)), np.empty((NU, NU))
    VA, VB = np.empty((NX, NX)), np.empty((NX, NU))
    cu = np.empty(2 * NU)
    state_cost_derivatives(X[N], N, ref, Qk, Gx, mx, gx, mode, t, delta, weight, Vx, Vxx)
    dV1, dV2 = 0.0, 0.0
    for k in range(N - 1, -1, -1):
        Ak, Bk, u = A[k], B[k], U[k]
        state_cost_derivatives(X[k], k, ref, Qk, Gx, mx, gx, mode, t, delta, weight, lx, lxx)
        # l_u, l_uu: control weight and the control-bound costs (their G is +-e_i)
        control_constraint_values(u, u_lo, u_hi, cu)
        for a in range(NU):
            s = 0.0
            for b in range(NU):
                s += 2.0 * Rm[a, b] * u[b]
                Quu[a, b] = 2.0 * Rm[a, b]
            _, d1h, d2h = constraint_cost(cu[2 * a], mode, t, delta, weight)
            _, d1l, d2l = constraint_cost(cu[2 * a + 1], mode, t, delta, weight)
            Qu[a] = s + d1h - d1l
            Quu[a, a] += d2h + d2l
        for a in range(NX):
            for b in range(NX):
                s = 0.0
                for c in range(NX):
                    s += Vxx[a, c] * Ak[c, b]
                VA[a, b] = s
            for b in range(NU):
                s = 0.0
                for c in range(NX):
                    s += Vxx[a, c] * Bk[c, b]
                VB[a, b] = s
        for a in range(NX):
            s = lx[a]
            for c in range(NX):
                s += Ak[c, a] * Vx[c]
            Qx[a] = s
            for b in range(NX):
                s = lxx[a, b]
                for c in range(NX):
                    s += Ak[c, a] * VA[c, b]
                Qxx[a, b] = s
        for a in range(NU):
            s = Qu[a]
            for c in range(NX):
                s += Bk[c, a] * Vx[c]
            Qu[a] = s
            for b in range(NX):
                s = 0.0
                for c in range(NX):
                    s += Bk[c, a] * VA[c, b]
                Qux[a, b] = s
            for b in range(NU):
                s = Quu[a, b]
                for c in range(NX):
                    s += Bk[c, a] * VB[c, b]
                Quu[a, b] = s
        # (Q_uu + rho I)^-1 for the gains; a non-positive-definite block asks for more rho
        r00, r01, r11 = Quu[0, 0] + rho, 0.5 * (Quu[0, 1] + Quu[1, 0]), Quu[1, 1] + rho
        det = r00 * r11 - r01 * r01
        if r00 <= 0.0 or det <= 1e-12 * max(1.0, r00 * r11):
            return False, 0.0, 0.0
        i00, i01, i11 = r11 / det, -r01 / det, r00 / det
        kff[k, 0] = -(i00 * Qu[0] + i01 * Qu[1])
        kff[k, 1] = -(i01 * Qu[0] + i11 * Qu[1])
        for b in range(NX):
            Kfb[k, 0, b] = -(i00 * Qux[0, b] + i01 * Qux[1, b])
            Kfb[k, 1, b] = -(i01 * Qux[0, b] + i11 * Qux[1, b])
        kk, KK = kff[k], Kfb[k]
        for a in range(NU):
            dV1 += kk[a] * Qu[a]
            for b in range(NU):
                dV2 += 0.5 * kk[a] * Quu[a, b] * kk[b]
        # value function update with the unregularized Q_uu (ERRATA item 14)
        for a in range(NX):
            s = Qx[a]
            for i in range(NU):
                qk = 0.0
                for j in range(NU):
                    qk += Quu[i, j] * kk[j]
                s += KK[i, a] * (qk + Qu[i]) + Qux[i, a] * kk[i]
            Vx[a] = s
            for b in range(NX):
                s = Qxx[a, b]
                for i in range(NU):
                    qK = 0.0
                    for j in range(NU):
                        qK += Quu[i, j] * KK[j, b]
                    s += KK[i, a] * (qK + Qux[i, b]) + Qux[i, a] * KK[i, b]
                Vxx[a, b] = s
        for a in range(NX):
            for b in range(a + 1, NX):
                s = 0.5 * (Vxx[a, b] + Vxx[b, a])
                Vxx[a, b] = s
                Vxx[b, a] = s
    return True, dV1, dV2


@njit(cache=True)
def forward_pass(x0, X, U, kff, Kfb, alpha, dt, wheelbase, Xn, Un):
    """Roll out ``u_k = u_bar_k + alpha k_k + K_k (x_k - x_bar_k)`` (ERRATA item 15)."""
    w = np.zeros(2)
    for a in range(NX):
        Xn[0, a] = x0[a]
    for k in range(U.shape[0]):
        for i in range(NU):
            s = U[k, i] + alpha * kff[k, i]
            for a in range(NX):
                s += Kfb[k, i, a] * (Xn[k, a] - X[k, a])
            Un[k, i] = s
        dynamics(Xn[k], Un[k], w, dt, wheelbase, Xn[k + 1])


@njit(cache=True)
def line_search(x0, X, U, J, cmax, kff, Kfb, dV1, dV2, ref, Qk, Rm, Gx, mx, gx, u_lo, u_hi,
                mode, t, delta, weight, dt, wheelbase, max_steps, Xn, Un):
    """Backtracking on ``alpha = 1, 1/2, ...`` (the paper's ``u_bar := alpha u*``, ERRATA item 15).

    A step is accepted when the constraint-augmented cost decreases (Armijo, 1e-4 of the predicted
    decrease) and, for a plan that was strictly feasible, every linearized tightened constraint stays
    strictly feasible.  Returns ``(accepted, J_new, cmax_new, alpha)``; on acceptance ``(Xn, Un)``
    hold the new plan.
    """
    alpha = 1.0
    keep_feasible = mode == 0 and cmax < 0.0
    for _ in range(max_steps):
        forward_pass(x0, X, U, kff, Kfb, alpha, dt, wheelbase, Xn, Un)
        Jn, cn = evaluate(Xn, Un, ref, Qk, Rm, Gx, mx, gx, u_lo, u_hi, mode, t, delta, weight)
        predicted = -(alpha * dV1 + alpha * alpha * dV2)
        if np.isfinite(Jn) and Jn < J - 1e-4 * max(predicted, 0.0) and (cn < 0.0 or not keep_feasible):
            return True, Jn, cn, alpha
        alpha *= 0.5
    return False, J, cmax, 0.0
