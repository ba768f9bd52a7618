"""Belief-coupled refinement of a plan (notes N31): iLQR on the state augmented with its belief.

Algorithm 1 tightens each step with the belief frozen along the nominal (Algorithm 3), and folds
in only a uniform change of speed (notes N17).  But ``gamma_{k,i}`` depends on every earlier state
and control through Algorithm 2, and a plan the outer loop no longer moves is then not a local
optimum of the belief-coupled problem (`cilqg.kkt`).  The refinement makes the inner loop's model
exact to first order: the covariance the constraints use joins the state as a deviation ``ds_k``
with Algorithm 2 linearized (`coupling.linearize_belief`), and each chance constraint is linear in
the augmented deviation ``xi_k = (dx_k, ds_k)`` (`coupling.augmented_constraints`).  iLQR runs on
the 14-dimensional ``xi`` with the exact log barrier at ``t_max``: the same cost, control bounds,
Riccati recursion and line search as Algorithm 1's inner loop.  The outer iteration re-linearizes
at the new plan, keeps it if it is strictly feasible for its own belief (otherwise it halves the
step towards the last plan), and stops when the plan moves less than ``TOL_MOVE``.

The constraints carry no back-off (notes N18): that slack is room for the belief Algorithm 1
freezes, which the refinement follows to first order, and every plan it keeps is strictly feasible
for its own belief by the check above.  The refined plan is a local optimum of the problem the
oracle solves (`cilqg.oracle`), up to the barrier's own gap at ``t_max``.
"""
import numpy as np

from .jit import njit
from .barrier import BARRIER, Penalty, constraint_cost
from .belief import Belief, variance_propagation
from .chance import Obstacles, n_state_constraints
from .coupling import NS, NZ, augmented_constraints, linearize_belief
from .ilqr import (Constraints, control_cost, control_cost_derivatives, gains_and_value, linearize, max_constraint,
                   tracking_cost)
from .model import NU, NW, NX, advance, rollout
from .solver import Settings, max_change

TOL_MOVE = 1e-4       # [state units] the refinement stops when an iteration moves the plan less
MAX_REFINE = 12       # outer iterations of the refinement
MAX_INNER = 30        # iLQR iterations per outer iteration
TOL_INNER = 1e-5      # relative cost decrease at which an inner loop stops


@njit(inline='always')
def _constraint(Ga, ma, k, i, x, ds):
    c = ma[k, i]
    for a in range(NX):
        c += Ga[k, i, a] * x[a]
    for n in range(NS):
        c += Ga[k, i, NX + n] * ds[n]
    return c


@njit
def _stage(X, S, U, k, ref, Qk, Rm, Ga, ma, bounds, penalty):
    """The cost of step ``k`` of the augmented plan and its largest constraint: tracking and control
    terms as in `ilqr.evaluate` (``bounds``: the control bounds), barriers on the augmented constraints."""
    J, cmax = tracking_cost(0.0, X, k, ref, Qk), -np.inf
    if k >= 1:
        for i in range(ma.shape[1]):
            c = _constraint(Ga, ma, k, i, X[k], S[k])
            J += constraint_cost(c, penalty)[0]
            cmax = max(cmax, c)
    if k < U.shape[0]:
        J, cmax = control_cost(J, cmax, U, k, Rm, bounds, penalty)
    return J, cmax


@njit
def _rollout_cost(x0, X, Sbar, U, X0, U0, kff, Kfb, alpha, T, D, ref, Qk, Rm, Ga, ma, bounds, penalty, dt,
                  wheelbase, clamp, Xn, Sn, Un):
    """The forward pass of the augmented iLQR: ``u_k = u_bar_k + alpha k_k + K_k (xi_k - xi_bar_k)`` about
    the inner loop's plan ``(X, Sbar, U)``, the state through the model, ``ds`` through Algorithm 2
    linearized at ``(X0, U0)``; returns ``(J, cmax)``."""
    N = U.shape[0]
    Xn[0] = x0
    Sn[0] = 0.0
    J, cmax = 0.0, -np.inf
    dz = np.empty(NX + NU)
    for k in range(N + 1):
        if k < N:
            for i in range(NU):
                s = U[k, i] + alpha * kff[k, i]
                for a in range(NX):
                    s += Kfb[k, i, a] * (Xn[k, a] - X[k, a])
                for n in range(NS):
                    s += Kfb[k, i, NX + n] * (Sn[k, n] - Sbar[k, n])
                Un[k, i] = s
        Jk, ck = _stage(Xn, Sn, Un, k, ref, Qk, Rm, Ga, ma, bounds, penalty)
        J += Jk
        cmax = max(cmax, ck)
        if k == N:
            break
        advance(Xn, Un, k, dt, wheelbase, clamp)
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


@njit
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


@njit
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


@njit
def _inner(x0, X, U, B, T, D, ref, Qk, Rm, Ga, ma, u_lo, u_hi, penalty, dt, wheelbase, clamp):
    """iLQR on the augmented model, linearized at the strictly feasible plan ``(X, U)``, which it
    improves in place (the ``A_k, B_k`` of each iteration's own nominal, the belief's ``T, D`` of the
    linearization point); returns its iterations."""
    N = U.shape[0]
    kff, Kfb = np.zeros((N, NU)), np.zeros((N, NU, NZ))
    X0, U0 = X.copy(), U.copy()
    A, W = np.empty((N, NX, NX)), np.empty((N, NX, NW))
    Xn, Sn, Un, Sbar = np.empty_like(X), np.zeros((N + 1, NS)), np.empty_like(U), np.zeros((N + 1, NS))
    bounds = Constraints(Ga[:, :, :NX], ma, np.zeros_like(ma), u_lo, u_hi)
    J = 0.0
    for k in range(N + 1):
        J += _stage(X, Sbar, U, k, ref, Qk, Rm, Ga, ma, bounds, penalty)[0]
    rho, it = 1e-6, 0
    while it < MAX_INNER:
        it += 1
        linearize(X, U, dt, wheelbase, clamp, A, B, W)
        ok, dV1, dV2 = _backward(X, Sbar, U, A, B, T, D, ref, Qk, Rm, Ga, ma, u_lo, u_hi, penalty, rho, kff, Kfb)
        accepted, alpha, Jn = False, 1.0, J
        if ok:
            for _ in range(12):
                Jn, cn = _rollout_cost(x0, X, Sbar, U, X0, U0, kff, Kfb, alpha, T, D, ref, Qk, Rm, Ga, ma, bounds,
                                       penalty, dt, wheelbase, clamp, Xn, Sn, Un)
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


@njit
def _at_plan(X, U, belief, obstacles, u_lo, u_hi, settings, Sigma, dS, Ga, ma):
    """The plan's own belief (Algorithm 2 into ``Sigma``) and its chance constraints to first order
    (`coupling.augmented_constraints` into ``Ga, ma``, no back-off); returns its largest constraint
    value, Algorithm 3's at ``ds = 0``, with the control bounds."""
    variance_propagation(X, U, belief.Sigma0, belief.sigma_w, belief.sigma_v, settings.meas_floor, settings.dt,
                         settings.wheelbase, settings.clamp, settings.cov_mode, Sigma, dS)
    augmented_constraints(X, Sigma, obstacles, settings.z, 0.0, Ga, ma)
    return max_constraint(X, U, Constraints(Ga[:, :, :NX], ma, np.zeros_like(ma), u_lo, u_hi))


@njit
def refine(x0, X, U, Sigma, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, settings):
    """Refine the strictly feasible plan ``(X, U)`` of Algorithm 1 on the belief-coupled problem, in place
    (``Sigma`` receives its belief); returns ``(outer iterations, inner iterations)``.

    Sigma <- Algorithm 2 along the plan; c <- its chance constraints to first order in (dx, ds)   (`_at_plan`)
    repeat:
        T, D <- Algorithm 2 linearized                                           (`linearize_belief`)
        iLQR on the augmented state at t_max                                     (`_inner`)
        Sigma, c at the new plan; while it outgrew its own belief, halve its step towards the last one
    until the plan moved less than TOL_MOVE
    """
    N = U.shape[0]
    nc = n_state_constraints(obstacles)
    T, D = np.empty((N, NS, NS)), np.empty((N, NS, NX + NU))
    Ga, ma, B = np.empty((N + 1, nc, NZ)), np.empty((N + 1, nc)), np.empty((N, NX, NU))
    dS = np.empty_like(Sigma)
    penalty = Penalty(BARRIER, settings.t_max, 0.0, 0.0)
    _at_plan(X, U, belief, obstacles, u_lo, u_hi, settings, Sigma, dS, Ga, ma)
    outer, inner = 0, 0
    while outer < MAX_REFINE:
        outer += 1
        linearize_belief(X, U, Sigma, settings.cov_mode, settings.dt, settings.wheelbase, settings.clamp,
                         belief.sigma_w, belief.sigma_v, settings.meas_floor, T, D)
        Xp, Up = X.copy(), U.copy()
        inner += _inner(x0, X, U, B, T, D, ref, Qk, Rm, Ga, ma, u_lo, u_hi, penalty, settings.dt, settings.wheelbase,
                        settings.clamp)
        Ustep = U.copy()
        beta = 1.0
        while _at_plan(X, U, belief, obstacles, u_lo, u_hi, settings, Sigma, dS, Ga, ma) >= 0.0:
            beta *= 0.5
            if beta < 0.01:                     # no step is feasible: the last plan stands
                X[:], U[:] = Xp, Up
                _at_plan(X, U, belief, obstacles, u_lo, u_hi, settings, Sigma, dS, Ga, ma)
                break
            for k in range(N):
                for i in range(NU):
                    U[k, i] = Up[k, i] + beta * (Ustep[k, i] - Up[k, i])
            rollout(x0, U, settings.dt, settings.wheelbase, settings.clamp, X)
        if max_change(X, Xp) < TOL_MOVE:
            break
    return outer, inner


@njit
def _refine_of_tuples(x0, X, U, Sigma, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, settings):
    return refine(x0, X, U, Sigma, ref, Qk, Rm, Belief(*belief), Obstacles(*obstacles), u_lo, u_hi,
                  Settings(*settings))


def run_refine(x0, X, U, Sigma, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, settings):
    """`refine` called from Python (the named tuples cross as plain tuples, as in `infeasible.run_plan`)."""
    return _refine_of_tuples(x0, X, U, Sigma, ref, Qk, Rm, tuple(belief), tuple(obstacles), u_lo, u_hi,
                             tuple(settings))
