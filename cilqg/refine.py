"""Belief-coupled refinement of a plan (notes N31): iLQR on the state augmented with its belief.

Algorithm 1 tightens each step with the belief frozen along the nominal (Algorithm 3), and folds
in only a uniform change of speed (notes N17).  But ``gamma_{k,i}`` depends on every earlier state
and control through Algorithm 2, and a plan the outer loop no longer moves is then not a local
optimum of the belief-coupled problem (`cilqg.kkt`).  The refinement makes the inner loop's model
exact to first order.  The covariance the constraints use, ``sigma_k`` (its upper triangle, 10
numbers), joins the state as a deviation ``ds_k`` from the nominal, with Algorithm 2 linearized::

    Sigma_{k+1} = Phi(Sigma_k, x_k, u_k)                          (`belief_step`: Algorithm 2's step)
    ds_{k+1} = T_k ds_k + D_k [dx_k; du_k],   T_k ds = M_k ds M_k^T,  M_k = (I - K') A_k (I - K)

(the Joseph form is stationary in the gain, so only the congruence by ``M_k`` acts on ``ds``;
``D_k`` is a central difference of ``Phi`` at fixed ``Sigma_k``).  Each chance constraint is then
linear in the augmented deviation ``xi_k = (dx_k, ds_k)``::

    c_{k,i} = G_i x_k + m_i + gamma_{k,i} + s_{k,i} . ds_k + h_{k,i} . (p_k - p_bar_k) <= 0
    s_{k,i} = Phi^-1(p)^2 G_i^T G_i / (2 gamma)     (packed)      h = d gamma / d p at fixed Sigma

and iLQR runs on the 14-dimensional ``xi`` with the exact log barrier at ``t_max``: the same cost,
control bounds and line search as Algorithm 1's inner loop.  The outer iteration re-linearizes at
the new plan, keeps it if it is strictly feasible for its own belief (otherwise it halves the step
towards the last plan), and stops when the plan moves less than ``TOL_MOVE``.

The constraints carry no back-off (notes N18): that slack is room for the belief Algorithm 1
freezes, which the refinement follows to first order, and every plan it keeps is strictly feasible
for its own belief by the check above.  The refined plan is a local optimum of the problem the
oracle solves (`cilqg.oracle`), up to the barrier's own gap at ``t_max``.
"""
import numpy as np
from numba import njit

from .barrier import Penalty, constraint_cost
from .barrier import BARRIER
from .belief import COV_CLOSED, COV_PRIOR, Belief, kalman_prior, kalman_update_call, variance_propagation
from .chance import Obstacles, chance_constraint_call, n_state_constraints
from .coupling import FD_STEP, position_gradient
from .ilqr import (Constraints, control_bound_values, control_cost_derivatives, gains_and_value, linearize,
                   max_constraint)
from .model import NU, NW, NX, advance, jacobians_call, measurement_covariance_at_speed, rollout
from .solver import Settings

NS = 10                                   # packed covariance: the upper triangle of a 4x4
NZ = NX + NS                              # the augmented state
PI = np.array([0, 0, 0, 0, 1, 1, 1, 2, 2, 3])
PJ = np.array([0, 1, 2, 3, 1, 2, 3, 2, 3, 3])
TOL_MOVE = 1e-4       # [state units] the refinement stops when an iteration moves the plan less
MAX_REFINE = 12       # outer iterations of the refinement
MAX_INNER = 30        # iLQR iterations per outer iteration
TOL_INNER = 1e-5      # relative cost decrease at which an inner loop stops


@njit(cache=True)
def step_scratch():
    """The scratch arrays of `belief_step`, allocated once per caller."""
    return (np.empty((1, NX, NX)), np.empty((1, NX, NU)), np.empty((1, NX, NW)), np.empty((8, NX, NX)),
            np.empty((NX, NW)))


@njit(cache=True)
def belief_step(S, v, th, a, de, first, mode, dt, wheelbase, sigma_w, sigma_v, floor, out, K1, K2, A, scratch):
    """Algorithm 2's step from the covariance ``S`` the constraints use at step ``k`` to the next, ``out``.

    COV_CLOSED: prior then the update at ``v_{k+1} = v + a T``.  COV_PRIOR: ``S`` is a prior; the
    update at ``v`` comes first (not at ``first``, where ``S`` is the initial belief), then the prior.
    COV_OPEN: the prior only.  ``K1``/``K2`` receive the gains of the updates before and after the
    prior (zero where there is none), ``A`` the Jacobian.  Returns False if an update was singular.
    ``scratch`` is `step_scratch`'s.
    """
    A1, B1, W1, blk, t3 = scratch
    jacobians_call(v, th, a, de, dt, wheelbase, A1, B1, W1, 0)
    A[:] = A1[0]
    Sm, R, IKH, Sd, Sinv, t4, krk, Sp = blk[0], blk[1], blk[2], blk[3], blk[4], blk[5], blk[6], blk[7]
    K1[:] = 0.0
    K2[:] = 0.0
    ok = True
    Sm[:] = S
    if mode == COV_PRIOR and not first:
        measurement_covariance_at_speed(v, sigma_v, floor, R)
        ok = kalman_update_call(S, R, Sm, K1, IKH, Sd, Sinv, t4, krk)
    kalman_prior(Sm, A, W1[0], sigma_w, Sp, t4, t3, krk)
    out[:] = Sp
    if mode == COV_CLOSED:
        measurement_covariance_at_speed(v + a * dt, sigma_v, floor, R)
        ok = kalman_update_call(Sp, R, out, K2, IKH, Sd, Sinv, t4, krk) and ok
    return ok


@njit(cache=True)
def linearize_belief(X, U, Sigma, mode, dt, wheelbase, sigma_w, sigma_v, floor, T, D):
    """``T[k]`` ``(10, 10)`` and ``D[k]`` ``(10, 6)`` of ``ds_{k+1} = T_k ds_k + D_k [dx_k; du_k]`` along the
    nominal ``(X, U)`` with its covariances ``Sigma`` (Algorithm 2 in ``mode``)."""
    K1, K2, A, M, tmp = np.empty((NX, NX)), np.empty((NX, NX)), np.empty((NX, NX)), np.empty((NX, NX)), \
        np.empty((NX, NX))
    Sp, Sm = np.empty((NX, NX)), np.empty((NX, NX))
    q, scratch = np.empty(4), step_scratch()
    for k in range(U.shape[0]):
        belief_step(Sigma[k], X[k, 2], X[k, 3], U[k, 0], U[k, 1], k == 0, mode, dt, wheelbase, sigma_w, sigma_v,
                    floor, Sp, K1, K2, A, scratch)
        for i in range(NX):                               # M = (I - K2) A (I - K1)
            for j in range(NX):
                s = 0.0
                for c in range(NX):
                    s += A[i, c] * ((1.0 if c == j else 0.0) - K1[c, j])
                tmp[i, j] = s
        for i in range(NX):
            for j in range(NX):
                s = 0.0
                for c in range(NX):
                    s += ((1.0 if i == c else 0.0) - K2[i, c]) * tmp[c, j]
                M[i, j] = s
        for n in range(NS):                               # T ds = pack(M unpack(ds) M^T)
            a_, b_ = PI[n], PJ[n]
            for mm in range(NS):
                i, j = PI[mm], PJ[mm]
                T[k, n, mm] = M[a_, i] * M[b_, j] + (M[a_, j] * M[b_, i] if i != j else 0.0)
        D[k] = 0.0
        q[0], q[1], q[2], q[3] = X[k, 2], X[k, 3], U[k, 0], U[k, 1]
        for c in range(4):                                # columns v, theta (states 2, 3), a, delta (controls)
            h = FD_STEP * max(1.0, abs(q[c]))
            q[c] += h
            belief_step(Sigma[k], q[0], q[1], q[2], q[3], k == 0, mode, dt, wheelbase, sigma_w, sigma_v, floor,
                        Sp, K1, K2, tmp, scratch)
            q[c] -= 2.0 * h
            belief_step(Sigma[k], q[0], q[1], q[2], q[3], k == 0, mode, dt, wheelbase, sigma_w, sigma_v, floor,
                        Sm, K1, K2, tmp, scratch)
            q[c] += h
            col = c + 2
            for n in range(NS):
                D[k, n, col] = (Sp[PI[n], PJ[n]] - Sm[PI[n], PJ[n]]) / (2.0 * h)


@njit(cache=True)
def augmented_constraints(X, Sigma, obstacles, z, backoff, Ga, ma):
    """The state constraints of the refinement: ``c = Ga[k, i] . (x_k, ds_k) + ma[k, i] <= 0`` at ``k = 1..N``."""
    nc = Ga.shape[1]
    G, m, g, gam, dgv = np.empty((nc, NX)), np.empty(nc), np.empty(nc), np.empty(nc), np.empty(nc)
    extra, tight, zero4 = np.empty((nc, 2, 2)), np.empty(nc, np.bool_), np.zeros((NX, NX))
    xs, Gp, Gm, ep, tp, pos = np.empty(NX), np.empty((nc, NX)), np.empty((nc, NX)), np.empty((nc, 2, 2)), \
        np.empty(nc, np.bool_), np.empty(2)
    Ga[:] = 0.0
    ma[:] = 0.0
    for k in range(1, X.shape[0]):
        chance_constraint_call(X[k], k, Sigma[k], zero4, z, obstacles, G, m, gam, dgv, extra, tight, g)
        for i in range(nc):
            for a in range(NX):
                Ga[k, i, a] = G[i, a]
            ma[k, i] = m[i] + gam[i]
            if not tight[i] or gam[i] <= 0.0:
                continue
            ma[k, i] += backoff
            position_gradient(X[k], k, i, Sigma[k], extra, G, gam[i], z, obstacles, xs, g, Gp, Gm, ep, tp, pos)
            for a in range(2):
                Ga[k, i, a] += pos[a]
                ma[k, i] -= pos[a] * X[k, a]
            w = z * z / (2.0 * gam[i])
            for n in range(NS):
                Ga[k, i, NX + n] = w * G[i, PI[n]] * G[i, PJ[n]] * (1.0 if PI[n] == PJ[n] else 2.0)


@njit(cache=True, inline='always')
def _constraint(Ga, ma, k, i, x, ds):
    c = ma[k, i]
    for a in range(NX):
        c += Ga[k, i, a] * x[a]
    for n in range(NS):
        c += Ga[k, i, NX + n] * ds[n]
    return c


@njit(cache=True)
def _stage(X, S, U, k, ref, Qk, Rm, Ga, ma, u_lo, u_hi, penalty):
    """The cost of step ``k`` of the augmented plan (tracking, control, barriers) and its largest constraint."""
    J, cmax = 0.0, -np.inf
    for a in range(NX):
        for b in range(NX):
            J += (X[k, a] - ref[k, a]) * Qk[k, a, b] * (X[k, b] - ref[k, b])
    if k >= 1:
        for i in range(ma.shape[1]):
            c = _constraint(Ga, ma, k, i, X[k], S[k])
            J += constraint_cost(c, penalty)[0]
            cmax = max(cmax, c)
    if k < U.shape[0]:
        for a in range(NU):
            for b in range(NU):
                J += U[k, a] * Rm[a, b] * U[k, b]
            hi, lo = control_bound_values(U, k, a, u_lo, u_hi)
            J += constraint_cost(hi, penalty)[0] + constraint_cost(lo, penalty)[0]
            cmax = max(cmax, hi, lo)
    return J, cmax


@njit(cache=True)
def _rollout_cost(x0, X, Sbar, U, X0, U0, kff, Kfb, alpha, T, D, ref, Qk, Rm, Ga, ma, u_lo, u_hi, penalty, dt,
                  wheelbase, Xn, Sn, Un):
    """The forward pass of the augmented iLQR: ``u_k = u_bar_k + alpha k_k + K_k (xi_k - xi_bar_k)`` about
    the inner loop's plan ``(X, Sbar, U)``, the state through the model, ``ds`` through Algorithm 2
    linearized at ``(X0, U0)``; returns ``(J, cmax)``."""
    N = U.shape[0]
    Xn[0] = x0
    Sn[0] = 0.0
    J, cmax = 0.0, -np.inf
    dz = np.empty(NZ + NU)
    for k in range(N + 1):
        if k < N:
            for i in range(NU):
                s = U[k, i] + alpha * kff[k, i]
                for a in range(NX):
                    s += Kfb[k, i, a] * (Xn[k, a] - X[k, a])
                for n in range(NS):
                    s += Kfb[k, i, NX + n] * (Sn[k, n] - Sbar[k, n])
                Un[k, i] = s
        Jk, ck = _stage(Xn, Sn, Un, k, ref, Qk, Rm, Ga, ma, u_lo, u_hi, penalty)
        J += Jk
        cmax = max(cmax, ck)
        if k == N:
            break
        advance(Xn, Un, k, dt, wheelbase)
        for a in range(NX):
            dz[a] = Xn[k, a] - X0[k, a]
        for i in range(NU):
            dz[NX + i] = Un[k, i] - U0[k, i]
        for n in range(NS):
            s = 0.0
            for mm in range(NS):
                s += T[k, n, mm] * Sn[k, mm]
            for c in range(NX + NU):
                s += D[k, n, c] * dz[c]
            Sn[k + 1, n] = s
    return J, cmax


@njit(cache=True)
def _stage_derivatives(X, Sbar, U, k, ref, Qk, Rm, Ga, ma, u_lo, u_hi, penalty, lz, lzz, lu, luu):
    """``l_xi, l_xixi`` (and ``l_u, l_uu`` for ``k < N``) of step ``k`` at the plan ``(X, Sbar, U)``."""
    lz[:] = 0.0
    lzz[:] = 0.0
    for a in range(NX):
        for b in range(NX):
            lz[a] += 2.0 * Qk[k, a, b] * (X[k, b] - ref[k, b])
            lzz[a, b] = 2.0 * Qk[k, a, b]
    if k >= 1:
        for i in range(ma.shape[1]):
            _, d1, d2 = constraint_cost(_constraint(Ga, ma, k, i, X[k], Sbar[k]), penalty)
            for a in range(NZ):
                ga = Ga[k, i, a]
                if ga == 0.0:
                    continue
                lz[a] += d1 * ga
                for b in range(NZ):
                    lzz[a, b] += d2 * ga * Ga[k, i, b]
    if k < U.shape[0]:
        control_cost_derivatives(U, k, Rm, u_lo, u_hi, penalty, lu, luu)


@njit(cache=True)
def _backward(X, Sbar, U, A, B, T, D, ref, Qk, Rm, Ga, ma, u_lo, u_hi, penalty, rho, kff, Kfb):
    """The Riccati recursion of Algorithm 1's backward pass (`ilqr.backward_pass`, notes N14) on the
    augmented state, ``F_xi = [[A, 0], [D_x, T]]``, ``F_u = [B; D_u]``; returns ``(ok, dV1, dV2)``."""
    N = U.shape[0]
    Vz, Vzz, lz, lzz = np.empty(NZ), np.empty((NZ, NZ)), np.empty(NZ), np.empty((NZ, NZ))
    Fz, Fu, VF, VFu = np.zeros((NZ, NZ)), np.zeros((NZ, NU)), np.empty((NZ, NZ)), np.empty((NZ, NU))
    Qz, Qzz, Quz = np.empty(NZ), np.empty((NZ, NZ)), np.empty((NU, NZ))
    lu, luu, Qu, Quu = np.empty(NU), np.empty((NU, NU)), np.empty(NU), np.empty((NU, NU))
    _stage_derivatives(X, Sbar, U, N, ref, Qk, Rm, Ga, ma, u_lo, u_hi, penalty, Vz, Vzz, lu, luu)
    dV1, dV2 = 0.0, 0.0
    for k in range(N - 1, -1, -1):
        _stage_derivatives(X, Sbar, U, k, ref, Qk, Rm, Ga, ma, u_lo, u_hi, penalty, lz, lzz, lu, luu)
        for i in range(NX):
            for j in range(NX):
                Fz[i, j] = A[k, i, j]
            for j in range(NU):
                Fu[i, j] = B[k, i, j]
        for n in range(NS):
            for j in range(NX):
                Fz[NX + n, j] = D[k, n, j]
            for mm in range(NS):
                Fz[NX + n, NX + mm] = T[k, n, mm]
            for j in range(NU):
                Fu[NX + n, j] = D[k, n, NX + j]
        for i in range(NZ):
            for j in range(NZ):
                s = 0.0
                for c in range(NZ):
                    s += Vzz[i, c] * Fz[c, j]
                VF[i, j] = s
            for j in range(NU):
                s = 0.0
                for c in range(NZ):
                    s += Vzz[i, c] * Fu[c, j]
                VFu[i, j] = s
        for i in range(NZ):
            s = lz[i]
            for c in range(NZ):
                s += Fz[c, i] * Vz[c]
            Qz[i] = s
            for j in range(NZ):
                s = lzz[i, j]
                for c in range(NZ):
                    s += Fz[c, i] * VF[c, j]
                Qzz[i, j] = s
        for i in range(NU):
            s = lu[i]
            for c in range(NZ):
                s += Fu[c, i] * Vz[c]
            Qu[i] = s
            for j in range(NZ):
                s = 0.0
                for c in range(NZ):
                    s += Fu[c, i] * VF[c, j]
                Quz[i, j] = s
            for j in range(NU):
                s = luu[i, j]
                for c in range(NZ):
                    s += Fu[c, i] * VFu[c, j]
                Quu[i, j] = s
        ok, dv1, dv2 = gains_and_value(NZ, k, Qz, Qzz, Quz, Qu, Quu, rho, kff, Kfb, Vz, Vzz)
        if not ok:
            return False, 0.0, 0.0
        dV1 += dv1
        dV2 += dv2
    return True, dV1, dV2


@njit(cache=True)
def _inner(x0, X, U, B, T, D, ref, Qk, Rm, Ga, ma, u_lo, u_hi, penalty, dt, wheelbase):
    """iLQR on the augmented model, linearized at the strictly feasible plan ``(X, U)``, which it
    improves in place (the ``A_k, B_k`` of each iteration's own nominal, the belief's ``T, D`` of the
    linearization point); returns its iterations."""
    N = U.shape[0]
    kff, Kfb = np.zeros((N, NU)), np.zeros((N, NU, NZ))
    X0, U0 = X.copy(), U.copy()
    A, W = np.empty((N, NX, NX)), np.empty((N, NX, NW))
    Xn, Sn, Un, Sbar = np.empty_like(X), np.zeros((N + 1, NS)), np.empty_like(U), np.zeros((N + 1, NS))
    J = 0.0
    for k in range(N + 1):
        J += _stage(X, Sbar, U, k, ref, Qk, Rm, Ga, ma, u_lo, u_hi, penalty)[0]
    rho, it = 1e-6, 0
    while it < MAX_INNER:
        it += 1
        linearize(X, U, dt, wheelbase, A, B, W)
        ok, dV1, dV2 = _backward(X, Sbar, U, A, B, T, D, ref, Qk, Rm, Ga, ma, u_lo, u_hi, penalty, rho, kff, Kfb)
        accepted, alpha, Jn = False, 1.0, J
        if ok:
            for _ in range(12):
                Jn, cn = _rollout_cost(x0, X, Sbar, U, X0, U0, kff, Kfb, alpha, T, D, ref, Qk, Rm, Ga, ma, u_lo,
                                       u_hi, penalty, dt, wheelbase, Xn, Sn, Un)
                if np.isfinite(Jn) and cn < 0.0 and Jn < J - 1e-4 * max(-(alpha * dV1 + alpha * alpha * dV2), 0.0):
                    accepted = True
                    break
                alpha *= 0.5
        if not accepted:
            rho *= 10.0
            if rho > 1e6:
                break
            continue
        rel = (J - Jn) / max(1.0, abs(Jn))
        X[:], U[:], Sbar[:] = Xn, Un, Sn
        J = Jn
        rho = max(rho * 0.1, 1e-6)
        if rel < TOL_INNER:
            break
    return it


@njit(cache=True)
def _own_max_constraint(X, U, belief, obstacles, u_lo, u_hi, settings, backoff, Sigma, Ga, ma):
    """The plan's largest tightened constraint value under its own belief: Algorithm 2 along it, then
    `augmented_constraints` there (``ds = 0``: Algorithm 3's values, with ``backoff``) and the control bounds."""
    variance_propagation(X, U, belief.Sigma0, belief.sigma_w, belief.sigma_v, settings.meas_floor, settings.dt,
                         settings.wheelbase, settings.cov_mode, Sigma, np.empty_like(Sigma))
    augmented_constraints(X, Sigma, obstacles, settings.z, backoff, Ga, ma)
    return max_constraint(X, U, Constraints(Ga[:, :, :NX], ma, np.zeros_like(ma), u_lo, u_hi))


@njit(cache=True)
def refine(x0, X, U, Sigma, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, settings):
    """Refine the strictly feasible plan ``(X, U)`` of Algorithm 1 on the belief-coupled problem, in place
    (``Sigma`` receives its belief); returns ``(outer iterations, inner iterations)``.

    repeat:
        Sigma <- Algorithm 2 along the plan;  T, D <- Algorithm 2 linearized     (`linearize_belief`)
        c <- the chance constraints, exact to first order in (dx, ds)            (`augmented_constraints`)
        iLQR on the augmented state at t_max                                     (`_inner`)
        the new plan outgrew its own belief: halve its step towards the last one
    until the plan moved less than TOL_MOVE
    """
    N = U.shape[0]
    nc = n_state_constraints(obstacles)
    T, D = np.empty((N, NS, NS)), np.empty((N, NS, NX + NU))
    Ga, ma, B = np.empty((N + 1, nc, NZ)), np.empty((N + 1, nc)), np.empty((N, NX, NU))
    dS = np.empty_like(Sigma)
    penalty = Penalty(BARRIER, settings.t_max, 0.0, 0.0)
    outer, inner = 0, 0
    while outer < MAX_REFINE:
        outer += 1
        variance_propagation(X, U, belief.Sigma0, belief.sigma_w, belief.sigma_v, settings.meas_floor, settings.dt,
                             settings.wheelbase, settings.cov_mode, Sigma, dS)
        linearize_belief(X, U, Sigma, settings.cov_mode, settings.dt, settings.wheelbase, belief.sigma_w,
                         belief.sigma_v, settings.meas_floor, T, D)
        augmented_constraints(X, Sigma, obstacles, settings.z, 0.0, Ga, ma)
        Xp, Up = X.copy(), U.copy()
        inner += _inner(x0, X, U, B, T, D, ref, Qk, Rm, Ga, ma, u_lo, u_hi, penalty, settings.dt, settings.wheelbase)
        Ustep = U.copy()
        beta = 1.0
        while _own_max_constraint(X, U, belief, obstacles, u_lo, u_hi, settings, 0.0, Sigma, Ga, ma) >= 0.0:
            beta *= 0.5
            if beta < 0.01:
                X[:], U[:] = Xp, Up
                break
            for k in range(N):
                for i in range(NU):
                    U[k, i] = Up[k, i] + beta * (Ustep[k, i] - Up[k, i])
            rollout(x0, U, settings.dt, settings.wheelbase, X)
        moved = 0.0
        for k in range(N + 1):
            for a in range(NX):
                moved = max(moved, abs(X[k, a] - Xp[k, a]))
        if moved < TOL_MOVE:
            break
    variance_propagation(X, U, belief.Sigma0, belief.sigma_w, belief.sigma_v, settings.meas_floor, settings.dt,
                         settings.wheelbase, settings.cov_mode, Sigma, dS)
    return outer, inner


@njit(cache=True)
def _refine_of_tuples(x0, X, U, Sigma, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, settings):
    return refine(x0, X, U, Sigma, ref, Qk, Rm, Belief(*belief), Obstacles(*obstacles), u_lo, u_hi,
                  Settings(*settings))


def run_refine(x0, X, U, Sigma, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, settings):
    """`refine` called from Python (the named tuples cross as plain tuples, as in `solver.run_plan`)."""
    return _refine_of_tuples(x0, X, U, Sigma, ref, Qk, Rm, tuple(belief), tuple(obstacles), u_lo, u_hi,
                             tuple(settings))
