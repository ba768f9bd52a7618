"""Algorithm 1 (CILQG Algorithm): log-barrier outer loop around an iLQR inner loop (Sec. IV-C).

The four methods of Sec. V are configurations of this one solver (`METHODS`): which belief
covariance tightens the constraints (closed loop, open loop or none, Algorithm 2) and whether the
tightened constraints enter as a barrier or as soft penalties.
"""
import numpy as np
from numba import njit, types

from .barrier import BARRIER
from .belief import variance_propagation
from .chance import chance_constraint
from .ilqr import backward_pass, evaluate, line_search, linearize
from .model import NU, NW, NX, dynamics, rollout

# --- solver settings (a float vector and an int vector, so the kernel has a fixed signature)
F_DT, F_WHEELBASE, F_Z, F_T0, F_MU, F_TMAX, F_DELTA, F_WEIGHT, F_TOL_INNER, F_TOL_X, \
    F_RHO0, F_RHO_MAX, F_MEAS_FLOOR, F_T0_FEASIBLE, F_BACKOFF, F_SPEED_SENS = range(16)
N_FSET = 16
I_MAX_OUTER, I_MAX_INNER, I_MAX_LS, I_COV_MODE, I_PENALTY = range(5)
N_ISET = 5

# --- outputs
S_STATUS, S_OUTER, S_INNER, S_COST, S_CMAX, S_T, S_BACKOFFS, S_FINAL_BACKOFF = range(8)
N_STATS = 8
STATUS_CONVERGED, STATUS_MAX_ITER, STATUS_INFEASIBLE, STATUS_NUMERICAL = 0, 1, 2, 3
STATUS_NAMES = ("converged", "max_iterations", "infeasible", "numerical_failure")

# --- profile phases (seconds, accumulated when profiling is on)
P_LINEARIZE, P_VARIANCE, P_CHANCE, P_BACKWARD, P_FORWARD, P_TOTAL = range(6)
N_PHASES = 6
PHASE_NAMES = ("linearization", "variance propagation", "chance transform", "backward pass",
               "forward pass and line search", "total")

# libc's monotonic clock, callable from nopython code (and cacheable, unlike a ctypes pointer):
# profiling costs two clock reads per phase and nothing when it is off.
_clock_gettime = types.ExternalFunction("clock_gettime", types.int32(types.int32, types.voidptr))
_CLOCK_MONOTONIC = 1


@njit(cache=True)
def _now(buf):
    _clock_gettime(_CLOCK_MONOTONIC, buf.ctypes)
    return buf[0] + 1e-9 * buf[1]


@njit(cache=True)
def _lap(on, buf, prof, phase, t_start):
    """Add the time since ``t_start`` to ``prof[phase]``; returns the new start (no-op when off)."""
    if not on:
        return 0.0
    t = _now(buf)
    prof[phase] += t - t_start
    return t


@njit(cache=True)
def ilqr_inner_loop(x0, X, U, A, B, W, ref, Qk, Rm, cons, u_lo, u_hi, fset, iset, t, rho, work, prof, on, clk):
    """Inner loop of Algorithm 1: iLQR on the barrier-augmented cost with fixed constraint data.

    Stops when the relative cost decrease falls below ``tol_inner``, when no step is accepted even
    at the largest regularization, or after ``max_inner`` iterations.  Returns
    ``(iterations, J, cmax, rho)``; ``(X, U)`` hold the improved plan.
    """
    kff, Kfb, Xn, Un = work
    Gx, mx, gx = cons[0], cons[1], cons[2]
    mode, delta, weight = iset[I_PENALTY], fset[F_DELTA], fset[F_WEIGHT]
    if max_constraint(X, U, Gx, mx, gx, u_lo, u_hi) < 0.0:
        delta = 0.0  # strictly feasible: the exact log barrier (the relaxation is for phase I only)
    J, cmax = evaluate(X, U, ref, Qk, Rm, Gx, mx, gx, u_lo, u_hi, mode, t, delta, weight)
    it = 0
    while it < iset[I_MAX_INNER]:
        it += 1
        t0 = _now(clk) if on else 0.0
        linearize(X, U, fset[F_DT], fset[F_WHEELBASE], A, B, W)
        t0 = _lap(on, clk, prof, P_LINEARIZE, t0)
        ok, dV1, dV2 = backward_pass(X, U, A, B, ref, Qk, Rm, Gx, mx, gx, u_lo, u_hi, mode, t, delta,
                                     weight, rho, kff, Kfb)
        t0 = _lap(on, clk, prof, P_BACKWARD, t0)
        accepted = False
        if ok:
            accepted, Jn, cn, alpha = line_search(x0, X, U, J, cmax, kff, Kfb, dV1, dV2, ref, Qk, Rm, Gx, mx,
                                                  gx, u_lo, u_hi, mode, t, delta, weight, fset[F_DT],
                                                  fset[F_WHEELBASE], iset[I_MAX_LS], Xn, Un)
            t0 = _lap(on, clk, prof, P_FORWARD, t0)
        if not accepted:
            rho = max(rho * 10.0, 1e-6)
            if rho > fset[F_RHO_MAX]:
                break
            continue
        X[:] = Xn
        U[:] = Un
        rel = (J - Jn) / max(1.0, abs(Jn))
        J, cmax = Jn, cn
        rho = max(rho * 0.1, fset[F_RHO0])
        if rel < fset[F_TOL_INNER]:
            break
    return it, J, cmax, rho


@njit(cache=True)
def linearize_chance_constraints(X, Sigma, dSigma_dv, z, obstacles, cons, backoff, speed_sensitivity):
    """Algorithm 3 at every step ``k = 1..N`` of the nominal.

    ``Gg, mg`` are the geometric linearizations and ``gx`` the tightenings.  The barrier sees
    ``Gx x + mx + gx`` which adds (``speed_sensitivity = 1``) the tightening's first-order change
    with the speed, ``gamma(v) ~ gamma + dgamma/dv (v - v_bar)``: slowing down shrinks the belief,
    and the inner loop can see it (with 0, the paper's fixed tightening).  ``backoff`` is a small
    extra slack on every chance constraint, room for the belief to change between outer iterations
    so that the inner loop's plan stays feasible for its own belief.
    """
    Gx, mx, gx, Gg, mg, Ex, tight = cons
    poly_verts, poly_nv, poly_margin, mov_mean, mov_cov, mov_margin = obstacles
    dg, g = np.empty(mx.shape[1]), np.empty(mx.shape[1])
    for k in range(1, X.shape[0]):
        chance_constraint(X[k], k, Sigma[k], dSigma_dv[k], z, poly_verts, poly_nv, poly_margin, mov_mean,
                          mov_cov, mov_margin, Gg[k], mg[k], gx[k], dg, Ex[k], tight[k], g)
        for i in range(mx.shape[1]):
            for a in range(NX):
                Gx[k, i, a] = Gg[k, i, a]
            Gx[k, i, 2] += speed_sensitivity * dg[i]
            mx[k, i] = mg[k, i] - speed_sensitivity * dg[i] * X[k, 2]
            if tight[k, i]:
                gx[k, i] += backoff


@njit(cache=True)
def max_constraint(X, U, Gx, mx, gx, u_lo, u_hi):
    """Largest linearized, tightened constraint value of a plan (``< 0``: strictly feasible)."""
    cmax = -np.inf
    for k in range(1, X.shape[0]):
        for i in range(mx.shape[1]):
            c = mx[k, i] + gx[k, i]
            for a in range(NX):
                c += Gx[k, i, a] * X[k, a]
            cmax = max(cmax, c)
    for k in range(U.shape[0]):
        for i in range(NU):
            cmax = max(cmax, U[k, i] - u_hi[i], u_lo[i] - U[k, i])
    return cmax


@njit(cache=True)
def belief_and_constraints(x0, X, U, Sigma, dSv, z, obstacles, u_lo, u_hi, belief, cons, prof, profile, clk):
    """Algorithm 2 then Algorithm 3 along the nominal; returns its largest tightened constraint value."""
    Sigma0, sigma_w, sigma_v, floor, cov_mode, _, dt, wheelbase, backoff, speed_sensitivity = belief
    t0 = _now(clk) if profile else 0.0
    variance_propagation(X, U, Sigma0, sigma_w, sigma_v, floor, dt, wheelbase, cov_mode, Sigma, dSv)
    t0 = _lap(profile, clk, prof, P_VARIANCE, t0)
    linearize_chance_constraints(X, Sigma, dSv, z, obstacles, cons, backoff, speed_sensitivity)
    _lap(profile, clk, prof, P_CHANCE, t0)
    return max_constraint(X, U, cons[0], cons[1], cons[2], u_lo, u_hi)


@njit(cache=True)
def max_change(X, Xprev):
    """``max |X - Xprev|`` over the plan: how far an outer iteration moved it."""
    moved = 0.0
    for k in range(X.shape[0]):
        for a in range(NX):
            moved = max(moved, abs(X[k, a] - Xprev[k, a]))
    return moved


@njit(cache=True)
def back_off(x0, X, U, Xprev, Uprev, Utry, Sigma, dSv, z, obstacles, u_lo, u_hi, belief, cons, fset,
             prof, profile, clk):
    """The new plan outgrew its own belief: blend its controls with the last feasible plan's,
    ``U = U_prev + beta (U_new - U_prev)`` for ``beta = 1/2, 1/4, ...``, until the plan is strictly
    feasible for its own belief (Algorithms 2 and 3 on it); else return to the last feasible plan.
    Returns the plan's largest tightened constraint value."""
    N = U.shape[0]
    Utry[:] = U
    beta, cmax = 0.5, np.inf
    while cmax >= 0.0 and beta > 0.01:
        for k in range(N):
            for i in range(NU):
                U[k, i] = Uprev[k, i] + beta * (Utry[k, i] - Uprev[k, i])
        rollout(x0, U, fset[F_DT], fset[F_WHEELBASE], X)
        cmax = belief_and_constraints(x0, X, U, Sigma, dSv, z, obstacles, u_lo, u_hi, belief, cons,
                                      prof, profile, clk)
        beta *= 0.5
    if cmax >= 0.0:
        U[:] = Uprev
        X[:] = Xprev
        cmax = belief_and_constraints(x0, X, U, Sigma, dSv, z, obstacles, u_lo, u_hi, belief, cons,
                                      prof, profile, clk)
    return cmax


@njit(cache=True)
def braking_sequence(x0, u_lo, u_hi, dt, wheelbase, U):
    """Decelerate within the (tightened) bound to a crawl, wheels straight: the feasibility fallback."""
    x, xn, w = x0.copy(), np.empty(NX), np.zeros(2)
    for k in range(U.shape[0]):
        U[k, 0] = min(max((V_CRAWL - x[2]) / dt, u_lo[0]), u_hi[0])
        U[k, 1] = min(max(0.0, u_lo[1]), u_hi[1])
        dynamics(x, U[k], w, dt, wheelbase, xn)
        x[:] = xn


V_CRAWL = 0.02  # [m/s] the braking fallback's final speed (strictly inside v >= 0)


@njit(cache=True)
def cilqg_algorithm(x0, Sigma0, U0, ref, Qk, Rm, sigma_w, sigma_v, u_lo, u_hi, obstacles,
                    fset, iset, X, U, Sigma, stats, prof, profile):
    """Algorithm 1 (CILQG Algorithm), from the control sequence ``U0``.

    x_bar <- forward simulation of u_bar under zero noise                          (line 1)
    while not converged:                                                           (outer loop)
        Sigma <- VariancePropagation(x_bar, u_bar, x0, Sigma0)                     (Algorithm 2)
        G, m, gamma <- StateChanceConstraint(x_bar_k, Sigma_k) for every k         (Algorithm 3)
        (control bounds u_lo/u_hi come tightened from ControlChanceConstraint)
        l <- l - 1/t log(-(G x + m + gamma))  (or GBSP's soft penalty)            (ERRATA 13)
        iLQR inner loop: backward pass, line search                                (ERRATA 14-15)
        t <- mu t
    Converged when ``t`` has reached ``t_max`` (barrier methods) and the last outer iteration moved
    the plan by less than ``tol_x`` (so the tightening along the plan is the one it was solved for).
    """
    N = U0.shape[0]
    nc = obstacles[1].shape[0] + obstacles[5].shape[0] + 1
    z, mode = fset[F_Z], iset[I_PENALTY]
    clk = np.zeros(2, np.int64)
    t_begin = _now(clk) if profile else 0.0
    belief = (Sigma0, sigma_w, sigma_v, fset[F_MEAS_FLOOR], iset[I_COV_MODE], z, fset[F_DT], fset[F_WHEELBASE],
              fset[F_BACKOFF], fset[F_SPEED_SENS])
    A, B, W = np.empty((N, NX, NX)), np.empty((N, NX, NU)), np.empty((N, NX, NW))
    Gx, mx, gx = np.zeros((N + 1, nc, NX)), np.zeros((N + 1, nc)), np.zeros((N + 1, nc))
    Gg, mg = np.zeros((N + 1, nc, NX)), np.zeros((N + 1, nc))
    Ex, tight = np.zeros((N + 1, nc, 2, 2)), np.zeros((N + 1, nc), dtype=np.bool_)
    cons = (Gx, mx, gx, Gg, mg, Ex, tight)
    dSv = np.zeros((N + 1, NX, NX))
    work = (np.zeros((N, NU)), np.zeros((N, NU, NX)), np.empty((N + 1, NX)), np.empty((N, NU)))
    Xprev, Uprev, Utry = np.empty((N + 1, NX)), np.empty((N, NU)), np.empty((N, NU))
    U[:] = U0
    rollout(x0, U, fset[F_DT], fset[F_WHEELBASE], X)                                         # line 1
    t = fset[F_T0] if mode == BARRIER else 1.0
    rho = fset[F_RHO0]
    status, outer, inner, J = STATUS_MAX_ITER, 0, 0, np.inf
    moved, was_feasible, backoffs, backed_off = np.inf, False, 0, False
    worst = np.full(4, np.inf)  # the violation of the last outer iterations, to stop a hopeless phase I
    while True:
        cmax = belief_and_constraints(x0, X, U, Sigma, dSv, z, obstacles, u_lo, u_hi, belief, cons,
                                      prof, profile, clk)                                  # Algorithms 2, 3
        backed_off = mode == BARRIER and was_feasible and cmax >= 0.0
        if backed_off:
            backoffs += 1
            cmax = back_off(x0, X, U, Xprev, Uprev, Utry, Sigma, dSv, z, obstacles, u_lo, u_hi, belief, cons,
                            fset, prof, profile, clk)
            moved = max_change(X, Xprev)
        feasible = cmax < 0.0
        if outer == 0 and feasible and mode == BARRIER:
            t = fset[F_T0_FEASIBLE]  # a strictly feasible warm start resumes the barrier schedule
        # converged: at the final t, strictly feasible for its own belief, and barely moved.  Either
        # the last inner loop's plan stands as it came out (a stationary point of its barrier
        # problem), or the back-off stopped it on the boundary of its own belief's chance constraint.
        if (mode != BARRIER or (t >= fset[F_TMAX] and feasible)) and moved < fset[F_TOL_X]:
            status = STATUS_CONVERGED
            break
        if outer >= iset[I_MAX_OUTER]:
            break
        if not feasible:
            worst[outer % 4] = cmax
            if outer >= 3 and cmax > 0.9 * worst[(outer - 3) % 4]:
                break  # infeasible and no 10 % progress in three outer iterations: give up
        if outer > 0 and mode == BARRIER and feasible:
            t = min(t * fset[F_MU], fset[F_TMAX])                                           # t <- mu t
        outer += 1
        was_feasible = feasible
        Xprev[:] = X
        Uprev[:] = U
        it, J, _, rho = ilqr_inner_loop(x0, X, U, A, B, W, ref, Qk, Rm, cons, u_lo, u_hi,     # inner loop
                                        fset, iset, t, rho, work, prof, profile, clk)
        inner += it
        if not np.isfinite(J):
            status = STATUS_NUMERICAL
            break
        moved = max_change(X, Xprev)
    if status != STATUS_NUMERICAL and cmax >= 0.0:
        status = STATUS_INFEASIBLE
    stats[S_STATUS], stats[S_OUTER], stats[S_INNER] = status, outer, inner
    if backed_off:  # the cost of the plan returned, on its own linearization
        J = evaluate(X, U, ref, Qk, Rm, Gx, mx, gx, u_lo, u_hi, mode, t, 0.0 if cmax < 0.0 else fset[F_DELTA],
                     fset[F_WEIGHT])[0]
    stats[S_COST], stats[S_CMAX], stats[S_T] = J, cmax, t
    stats[S_BACKOFFS], stats[S_FINAL_BACKOFF] = backoffs, backed_off
    if profile:
        prof[P_TOTAL] += _now(clk) - t_begin


@njit(cache=True)
def braking_violation(x0, Ub, Sigma0, sigma_w, sigma_v, u_lo, u_hi, obstacles, fset, iset):
    """Largest tightened constraint value of the braking sequence's own plan."""
    N = Ub.shape[0]
    nc = obstacles[1].shape[0] + obstacles[5].shape[0] + 1
    X, S, dS = np.empty((N + 1, NX)), np.empty((N + 1, NX, NX)), np.empty((N + 1, NX, NX))
    cons = (np.zeros((N + 1, nc, NX)), np.zeros((N + 1, nc)), np.zeros((N + 1, nc)), np.zeros((N + 1, nc, NX)),
            np.zeros((N + 1, nc)), np.zeros((N + 1, nc, 2, 2)), np.zeros((N + 1, nc), dtype=np.bool_))
    belief = (Sigma0, sigma_w, sigma_v, fset[F_MEAS_FLOOR], iset[I_COV_MODE], fset[F_Z], fset[F_DT], fset[F_WHEELBASE],
              fset[F_BACKOFF], fset[F_SPEED_SENS])
    rollout(x0, Ub, fset[F_DT], fset[F_WHEELBASE], X)
    return belief_and_constraints(x0, X, Ub, S, dS, fset[F_Z], obstacles, u_lo, u_hi, belief, cons,
                                  np.zeros(N_PHASES), False, np.zeros(2, np.int64))


@njit(cache=True)
def plan(x0, Sigma0, U0, ref, Qk, Rm, sigma_w, sigma_v, u_lo, u_hi, obstacles, fset, iset,
         X, U, Sigma, stats, prof, profile):
    """Algorithm 1 from the warm start, with the documented way out of an infeasible start.

    Algorithm 1 asks for a feasible initial control sequence, which closed-loop replanning cannot
    promise.  (1) From an infeasible start the relaxed barrier pulls the plan inside.  (2) If the
    result is still infeasible, Algorithm 1 runs again from zero controls (a cold start) and then,
    if need be, from a braking sequence that starts less violating; the least violating plan is
    returned.  Either way the caller gets controls and a status.
    """
    cilqg_algorithm(x0, Sigma0, U0, ref, Qk, Rm, sigma_w, sigma_v, u_lo, u_hi, obstacles, fset, iset,
                    X, U, Sigma, stats, prof, profile)
    if iset[I_PENALTY] != BARRIER:
        return
    Ub, Xb, Sb, sb = np.empty_like(U), np.empty_like(X), np.empty_like(Sigma), np.zeros(N_STATS)
    for attempt in range(2):
        if stats[S_STATUS] != STATUS_INFEASIBLE:
            return
        if attempt == 0:
            Ub[:] = 0.0                                         # a cold start
        else:
            braking_sequence(x0, u_lo, u_hi, fset[F_DT], fset[F_WHEELBASE], Ub)
            if braking_violation(x0, Ub, Sigma0, sigma_w, sigma_v, u_lo, u_hi, obstacles, fset, iset) >= stats[S_CMAX]:
                return  # braking is no better a start: keep the least-violating plan found
        f_cold = fset.copy()
        f_cold[F_T0_FEASIBLE] = fset[F_T0]                     # the cold barrier schedule
        cilqg_algorithm(x0, Sigma0, Ub, ref, Qk, Rm, sigma_w, sigma_v, u_lo, u_hi, obstacles, f_cold, iset,
                        Xb, Ub, Sb, sb, prof, profile)
        sb[S_OUTER] += stats[S_OUTER]
        sb[S_INNER] += stats[S_INNER]
        if sb[S_CMAX] < stats[S_CMAX]:
            X[:], U[:], Sigma[:], stats[:] = Xb, Ub, Sb, sb
        else:
            stats[S_OUTER], stats[S_INNER] = sb[S_OUTER], sb[S_INNER]
