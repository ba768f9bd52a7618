"""iLQR kernels of the inner loop (Sec. IV-C): cost, linearization, backward pass, line search.

The cost of a plan is the tracking cost `eq:test_cost_function` on the belief mean,
``sum_k (x_k - r_k)^T Q_k (x_k - r_k) + u_k^T R u_k`` (``Q_N`` is the terminal weight), plus the
constraint cost (``barrier.constraint_cost`` with a `barrier.Penalty`) of every linearized,
tightened constraint of `Constraints`: state constraints ``c = G[k] x_k + m[k] + gamma[k]`` at
``k = 1..N`` (step 0 is the given belief) and control bounds ``u_lo <= u_k <= u_hi`` at
``k = 0..N-1``.  The constraints stay fixed during an inner loop; the outer loop of Algorithm 1
refreshes them.

All kernels use explicit loops over 4x4 / 2x2 blocks and index the trajectory arrays (``X[k, a]``)
rather than taking row views inside the step loops (see `model`).  The per-step cost terms add
into the running total one by one, in the same order wherever a cost is computed, so that the
fused rollout-and-cost of the line search gives exactly the cost `evaluate` gives.
"""
from typing import NamedTuple

import numpy as np

from .jit import njit
from .barrier import BARRIER, constraint_cost
from .linalg import add_motion_transpose_times, add_motion_transpose_times_vector, motion_entries, times_motion
from .model import NU, NX, advance, jacobians_at


class Constraints(NamedTuple):
    """The linearized, tightened constraints of an inner loop (Algorithm 3, ControlChanceConstraint).

    State constraint ``i`` at step ``k = 1..N``: ``G[k, i] x_k + m[k, i] + gamma[k, i] <= 0``;
    controls at ``k = 0..N-1``: ``u_lo <= u_k <= u_hi``.
    """

    G: np.ndarray      # (N+1, nc, 4)
    m: np.ndarray      # (N+1, nc)
    gamma: np.ndarray  # (N+1, nc) the tightenings (Phi^-1(p) sqrt(G Sigma G^T), plus any back-off)
    u_lo: np.ndarray   # (2,) tightened control bounds
    u_hi: np.ndarray   # (2,)


@njit(inline='always')
def state_constraint_value(G, m, gamma, k, i, x):
    """``c = G[k, i] x + m[k, i] + gamma[k, i]`` for the state ``x`` (a 4-tuple); ``<= 0`` when satisfied."""
    c = m[k, i] + gamma[k, i]
    for a in range(NX):
        c += G[k, i, a] * x[a]
    return c


@njit(inline='always')
def control_bound_values(U, k, i, u_lo, u_hi):
    """``(u_k,i - u_hi,i, u_lo,i - u_k,i)``, each ``<= 0`` when satisfied; for ``i = 0, 1`` these are the
    constraints ``problem.CONTROL_CONSTRAINT_NAMES`` in order."""
    return U[k, i] - u_hi[i], u_lo[i] - U[k, i]


@njit(inline='always')
def tracking_cost(J, X, k, ref, Qk):
    """``J + (x_k - r_k)^T Q_k (x_k - r_k)``."""
    for a in range(NX):
        ea = X[k, a] - ref[k, a]
        for b in range(NX):
            J += ea * Qk[k, a, b] * (X[k, b] - ref[k, b])
    return J


@njit(inline='always')
def state_constraint_cost(J, cmax, X, k, cons, penalty):
    """``J`` plus the cost of each state constraint value ``c_i`` at step ``k``; ``max(cmax, c_i)``."""
    G, m, gamma = cons.G, cons.m, cons.gamma
    x = (X[k, 0], X[k, 1], X[k, 2], X[k, 3])
    for i in range(m.shape[1]):
        c = state_constraint_value(G, m, gamma, k, i, x)
        J += constraint_cost(c, penalty)[0]
        cmax = max(cmax, c)
    return J, cmax


@njit(inline='always')
def control_weight_cost(J, U, k, Rm):
    """``J + u_k^T R u_k``."""
    for a in range(NU):
        for b in range(NU):
            J += U[k, a] * Rm[a, b] * U[k, b]
    return J


@njit(inline='always')
def control_cost(J, cmax, U, k, Rm, cons, penalty):
    """``J + u_k^T R u_k`` plus the cost of the bounds of `control_bound_values`; their max."""
    u_lo, u_hi = cons.u_lo, cons.u_hi
    J = control_weight_cost(J, U, k, Rm)
    for i in range(NU):
        hi, lo = control_bound_values(U, k, i, u_lo, u_hi)
        J += constraint_cost(hi, penalty)[0]
        J += constraint_cost(lo, penalty)[0]
        cmax = max(cmax, hi, lo)
    return J, cmax


@njit
def evaluate(X, U, ref, Qk, Rm, cons, penalty):
    """Total cost of the plan ``(X, U)`` and the largest constraint value ``max c`` over it."""
    N = U.shape[0]
    J = 0.0
    cmax = -np.inf
    for k in range(N + 1):
        J = tracking_cost(J, X, k, ref, Qk)
        if k >= 1:
            J, cmax = state_constraint_cost(J, cmax, X, k, cons, penalty)
        if k < N:
            J, cmax = control_cost(J, cmax, U, k, Rm, cons, penalty)
    return J, cmax


@njit
def plan_tracking_cost(X, U, ref, Qk, Rm):
    """The tracking cost `eq:test_cost_function` of the plan ``(X, U)`` (notes N16), without any
    constraint cost: ``sum_{k=0..N} (x_k - r_k)^T Q_k (x_k - r_k) + sum_{k=0..N-1} u_k^T R u_k``,
    ``Q_N`` the terminal weight (the ``k = 0`` term is the given belief's and does not depend on the
    plan).  The cost a user reads (`problem.Plan.cost`); `evaluate` adds the same terms in the same
    order, so ``evaluate - plan_tracking_cost`` is the constraint part."""
    N = U.shape[0]
    J = 0.0
    for k in range(N + 1):
        J = tracking_cost(J, X, k, ref, Qk)
        if k < N:
            J = control_weight_cost(J, U, k, Rm)
    return J


@njit
def max_constraint(X, U, cons):
    """Largest constraint value of the plan ``(X, U)`` (``< 0``: strictly feasible)."""
    G, m, gamma, u_lo, u_hi = cons.G, cons.m, cons.gamma, cons.u_lo, cons.u_hi
    cmax = -np.inf
    for k in range(1, X.shape[0]):
        x = (X[k, 0], X[k, 1], X[k, 2], X[k, 3])
        for i in range(m.shape[1]):
            cmax = max(cmax, state_constraint_value(G, m, gamma, k, i, x))
    for k in range(U.shape[0]):
        for i in range(NU):
            hi, lo = control_bound_values(U, k, i, u_lo, u_hi)
            cmax = max(cmax, hi, lo)
    return cmax


@njit
def linearize(X, U, dt, wheelbase, clamp, A, B, W):
    """``A_k, B_k`` (and ``W_k``) along the nominal, `eq:linearize` / `eq:coefficient`."""
    for k in range(U.shape[0]):
        jacobians_at(X[k, 2], X[k, 3], U[k, 0], U[k, 1], dt, wheelbase, clamp, A, B, W, k)


@njit(inline='always')
def state_cost_derivatives(x, k, ref, Qk, G, m, gamma, penalty, lx, lxx):
    """``l_x``, ``l_xx`` of the stage cost at ``x_k``: tracking plus the costs of the state constraints
    ``G[k] x + m[k] + gamma[k]`` (notes N13)."""
    xk = (x[0], x[1], x[2], x[3])  # read once: the stores below could alias x and force reloads
    for a in range(NX):
        s = 0.0
        for b in range(NX):
            s += 2.0 * Qk[k, a, b] * (xk[b] - ref[k, b])
            lxx[a, b] = 2.0 * Qk[k, a, b]
        lx[a] = s
    if k == 0:
        return
    for i in range(m.shape[1]):
        _, d1, d2 = constraint_cost(state_constraint_value(G, m, gamma, k, i, xk), penalty)
        for a in range(NX):
            ga = G[k, i, a]
            if ga == 0.0:
                continue
            lx[a] += d1 * ga
            for b in range(NX):
                lxx[a, b] += d2 * ga * G[k, i, b]


@njit(inline='always')
def control_cost_derivatives(U, k, Rm, u_lo, u_hi, penalty, lu, luu):
    """``l_u``, ``l_uu`` of the stage cost at ``u_k``: the control weight and the costs of the control
    bounds (their ``G`` is ``+-e_i``)."""
    for a in range(NU):
        s = 0.0
        for b in range(NU):
            s += 2.0 * Rm[a, b] * U[k, b]
            luu[a, b] = 2.0 * Rm[a, b]
        hi, lo = control_bound_values(U, k, a, u_lo, u_hi)
        _, d1h, d2h = constraint_cost(hi, penalty)
        _, d1l, d2l = constraint_cost(lo, penalty)
        lu[a] = s + d1h - d1l
        luu[a, a] += d2h + d2l


@njit(inline='always')
def gains_and_value(n, k, Qx, Qxx, Qux, Qu, Quu, rho, kff, Kfb, Vx, Vxx):
    """The gains of step ``k`` and the value function before it, from the blocks of ``Q`` for a state of
    dimension ``n`` (`backward_pass`; the refinement's augmented state, `cilqg.refine`):

        k = -(Q_uu + rho I)^-1 Q_u      K = -(Q_uu + rho I)^-1 Q_ux
        V_x = Q_x + K^T Q_uu k + K^T Q_u + Q_ux^T k
        V_xx = Q_xx + K^T Q_uu K + K^T Q_ux + Q_ux^T K   (symmetrized; the unregularized Q_uu, notes N14)

    Returns ``(ok, dV1, dV2)``: this step's terms of the predicted cost change, and False (nothing
    written) when ``Q_uu + rho I`` is not positive definite, which asks for more ``rho``.
    """
    r00, r01, r11 = Quu[0, 0] + rho, 0.5 * (Quu[0, 1] + Quu[1, 0]), Quu[1, 1] + rho
    det = r00 * r11 - r01 * r01
    if r00 <= 0.0 or det <= 1e-12 * max(1.0, r00 * r11):
        return False, 0.0, 0.0
    i00, i01, i11 = r11 / det, -r01 / det, r00 / det
    kff[k, 0] = -(i00 * Qu[0] + i01 * Qu[1])
    kff[k, 1] = -(i01 * Qu[0] + i11 * Qu[1])
    for b in range(n):
        Kfb[k, 0, b] = -(i00 * Qux[0, b] + i01 * Qux[1, b])
        Kfb[k, 1, b] = -(i01 * Qux[0, b] + i11 * Qux[1, b])
    dV1, dV2 = 0.0, 0.0
    for a in range(NU):
        dV1 += kff[k, a] * Qu[a]
        for b in range(NU):
            dV2 += 0.5 * kff[k, a] * Quu[a, b] * kff[k, b]
    for a in range(n):
        s = Qx[a]
        for i in range(NU):
            qk = 0.0
            for j in range(NU):
                qk += Quu[i, j] * kff[k, j]
            s += Kfb[k, i, a] * (qk + Qu[i]) + Qux[i, a] * kff[k, i]
        Vx[a] = s
        for b in range(n):
            s = Qxx[a, b]
            for i in range(NU):
                qK = 0.0
                for j in range(NU):
                    qK += Quu[i, j] * Kfb[k, j, b]
                s += Kfb[k, i, a] * (qK + Qux[i, b]) + Qux[i, a] * Kfb[k, i, b]
            Vxx[a, b] = s
    for a in range(n):
        for b in range(a + 1, n):
            s = 0.5 * (Vxx[a, b] + Vxx[b, a])
            Vxx[a, b] = s
            Vxx[b, a] = s
    return True, dV1, dV2


@njit
def backward_pass(X, U, A, B, ref, Qk, Rm, cons, penalty, rho, kff, Kfb):
    """Riccati recursion of `eq:backward-definition` with notes N14.

    Q_x = l_x + A^T V_x'             Q_u = l_u + B^T V_x'
    Q_xx = l_xx + A^T V_xx' A        Q_ux = l_ux + B^T V_xx' A       Q_uu = l_uu + B^T V_xx' B
    k = -(Q_uu + rho I)^-1 Q_u       K = -(Q_uu + rho I)^-1 Q_ux
    V_x = Q_x + K^T Q_uu k + K^T Q_u + Q_ux^T k
    V_xx = Q_xx + K^T Q_uu K + K^T Q_ux + Q_ux^T K   (symmetrized)
    Returns ``(ok, dV1, dV2)``: the model predicts a cost change ``alpha dV1 + alpha^2 dV2``.
    """
    N = U.shape[0]
    blk, vec = np.empty((7, NX, NX)), np.empty((4, NX))  # scratch in two allocations (views below)
    Vxx, lxx, Qxx, VA = blk[0], blk[1], blk[2], blk[3]
    Qux, Quu, VB = blk[4, :NU, :], blk[5, :NU, :NU], blk[6, :, :NU]
    Vx, lx, Qx, Qu = vec[0], vec[1], vec[2], vec[3, :NU]
    G, m, gamma, u_lo, u_hi = cons.G, cons.m, cons.gamma, cons.u_lo, cons.u_hi
    state_cost_derivatives(X[N], N, ref, Qk, G, m, gamma, penalty, Vx, Vxx)
    dV1, dV2 = 0.0, 0.0
    for k in range(N - 1, -1, -1):
        state_cost_derivatives(X[k], k, ref, Qk, G, m, gamma, penalty, lx, lxx)
        control_cost_derivatives(U, k, Rm, u_lo, u_hi, penalty, Qu, Quu)   # l_u, l_uu
        a_k = motion_entries(A, k)  # A_k is a motion Jacobian: its products are structured (linalg)
        times_motion(Vxx, a_k, VA)
        for a in range(NX):
            for b in range(NU):
                s = 0.0
                for c in range(NX):
                    s += Vxx[a, c] * B[k, c, b]
                VB[a, b] = s
        add_motion_transpose_times_vector(lx, a_k, Vx, Qx)
        add_motion_transpose_times(lxx, a_k, VA, Qxx)
        for a in range(NU):
            s = Qu[a]
            for c in range(NX):
                s += B[k, c, a] * Vx[c]
            Qu[a] = s
            for b in range(NX):
                s = 0.0
                for c in range(NX):
                    s += B[k, c, a] * VA[c, b]
                Qux[a, b] = s
            for b in range(NU):
                s = Quu[a, b]
                for c in range(NX):
                    s += B[k, c, a] * VB[c, b]
                Quu[a, b] = s
        ok, dv1, dv2 = gains_and_value(NX, k, Qx, Qxx, Qux, Qu, Quu, rho, kff, Kfb, Vx, Vxx)
        if not ok:
            return False, 0.0, 0.0
        dV1 += dv1
        dV2 += dv2
    return True, dV1, dV2


@njit(inline='always')
def feedback_control(X, U, kff, Kfb, alpha, k, Xn, Un):
    """``Un[k] = u_bar_k + alpha k_k + K_k (xn_k - x_bar_k)`` (notes N15)."""
    for i in range(NU):
        s = U[k, i] + alpha * kff[k, i]
        for a in range(NX):
            s += Kfb[k, i, a] * (Xn[k, a] - X[k, a])
        Un[k, i] = s


@njit
def forward_pass(x0, X, U, kff, Kfb, alpha, dt, wheelbase, clamp, Xn, Un):
    """Roll out ``u_k = u_bar_k + alpha k_k + K_k (x_k - x_bar_k)`` (notes N15)."""
    for a in range(NX):
        Xn[0, a] = x0[a]
    for k in range(U.shape[0]):
        feedback_control(X, U, kff, Kfb, alpha, k, Xn, Un)
        advance(Xn, Un, k, dt, wheelbase, clamp)


@njit(inline='always')
def forward_cost(x0, X, U, kff, Kfb, alpha, ref, Qk, Rm, cons, penalty, dt, wheelbase, clamp, stop_infeasible, Xn,
                 Un):
    """`forward_pass` fused with `evaluate` of the new plan: ``(J, cmax)`` of ``(Xn, Un)``.

    Each step's terms are added as soon as ``xn_k`` and ``u_k`` are known, in `evaluate`'s order, so
    the result is bit for bit `evaluate`'s.  With ``stop_infeasible`` the rollout stops at the first
    constraint value ``>= 0``: ``cmax`` can only grow, so such a trial fails the line search anyway
    (the partial ``(J, cmax, Xn, Un)`` are then of no use).
    """
    N = U.shape[0]
    for a in range(NX):
        Xn[0, a] = x0[a]
    J, cmax = 0.0, -np.inf
    for k in range(N):
        feedback_control(X, U, kff, Kfb, alpha, k, Xn, Un)
        J = tracking_cost(J, Xn, k, ref, Qk)
        if k >= 1:
            J, cmax = state_constraint_cost(J, cmax, Xn, k, cons, penalty)
        J, cmax = control_cost(J, cmax, Un, k, Rm, cons, penalty)
        if stop_infeasible and cmax >= 0.0:
            return J, cmax
        advance(Xn, Un, k, dt, wheelbase, clamp)
    J = tracking_cost(J, Xn, N, ref, Qk)
    return state_constraint_cost(J, cmax, Xn, N, cons, penalty)


@njit
def line_search(x0, X, U, J, cmax, kff, Kfb, dV1, dV2, ref, Qk, Rm, cons, penalty, dt, wheelbase, clamp,
                max_steps, Xn, Un):
    """Backtracking on ``alpha = 1, 1/2, ...`` (the paper's ``u_bar := alpha u*``, notes N15).

    A step is accepted when the constraint-augmented cost decreases (Armijo, 1e-4 of the predicted
    decrease) and, for a plan that was strictly feasible, every linearized tightened constraint stays
    strictly feasible.  Returns ``(accepted, J_new, cmax_new, alpha)``; on acceptance ``(Xn, Un)``
    hold the new plan.
    """
    alpha = 1.0
    keep_feasible = penalty.mode == BARRIER and cmax < 0.0
    for _ in range(max_steps):
        Jn, cn = forward_cost(x0, X, U, kff, Kfb, alpha, ref, Qk, Rm, cons, penalty, dt, wheelbase, clamp,
                              keep_feasible, Xn, Un)
        predicted = -(alpha * dV1 + alpha * alpha * dV2)
        if np.isfinite(Jn) and Jn < J - 1e-4 * max(predicted, 0.0) and (cn < 0.0 or not keep_feasible):
            return True, Jn, cn, alpha
        alpha *= 0.5
    return False, J, cmax, 0.0
