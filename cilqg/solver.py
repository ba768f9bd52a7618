"""Algorithm 1 (CILQG Algorithm): log-barrier outer loop around an iLQR inner loop (Sec. IV-C).

The four methods of Sec. V and CILQG-CL (notes N27) are configurations of this one solver
(`METHODS`): which belief covariance tightens the constraints (closed loop, its a-priori part,
open loop or none, Algorithm 2) and whether the tightened constraints enter as a barrier or as
soft penalties.
"""
from typing import NamedTuple

import numpy as np
from numba import njit

from .barrier import BARRIER, Penalty
from .belief import Belief, variance_propagation
from .chance import Obstacles, chance_constraint, n_state_constraints
from .ilqr import (Constraints, backward_pass, evaluate, line_search, linearize, max_constraint,
                   plan_tracking_cost, state_constraint_value)
from .model import NU, NW, NX, dynamics, rollout
from .timing import P_BACKWARD, P_CHANCE, P_FORWARD, P_LINEARIZE, P_TOTAL, P_VARIANCE, Timer, lap, tic


class Settings(NamedTuple):
    """The solver settings as the kernels take them (`problem.kernel_settings` builds them).

    numba types a named tuple by the values in it: floats must be floats and ints ints, as
    annotated, or the kernels compile once more for the other types.
    """

    dt: float                 # sampling time T [s]
    wheelbase: float          # L [m]
    z: float                  # Phi^-1(p), the tightening factor (0: no tightening, CILQR)
    t0: float                 # initial barrier parameter t (a cold start)
    t0_feasible: float        # initial t from a strictly feasible start
    t_strong: float           # phase I drops to it where t0 makes no headway (t0: never; notes N25)
    mu: float                 # t <- mu t per outer iteration
    t_max: float              # final t
    delta: float              # the relaxed barrier's slack threshold (phase I)
    weight: float             # GBSP's soft penalty weight w
    tol_inner: float          # inner loop: relative cost decrease to stop at
    tol_x: float              # outer loop: largest move of a converged plan
    rho0: float               # initial (and least) regularization of Q_uu
    rho_max: float            # largest regularization before an inner loop gives up
    meas_floor: float         # noise floor added to the measurement covariance
    backoff: float            # extra slack on each chance constraint (0 without tightening)
    speed_sensitivity: float  # 1.0: the tightening's first-order change with speed enters the inner loop
    max_outer: int
    max_inner: int
    max_line_search: int
    cov_mode: int             # belief.COV_CLOSED, COV_OPEN, COV_NONE or COV_PRIOR
    penalty: int              # barrier.BARRIER or SOFT
    recover: int              # 1: an infeasible plan is recovered within its least relaxation (`recover`, N30)


class Result(NamedTuple):
    """What a run of Algorithm 1 returns besides the plan (the fields of `problem.Plan` of the same names)."""

    status: int               # STATUS_*
    outer_iterations: int
    inner_iterations: int
    cost: float               # the plan's tracking cost, eq:test_cost_function (ilqr.plan_tracking_cost)
    barrier_cost: float       # the constraint part of the last inner loop's objective (barrier at barrier_t; GBSP: penalty)
    max_constraint: float     # largest linearized, tightened constraint value of the plan
    barrier_t: float          # the barrier parameter t of the last inner loop
    backoffs: int             # outer iterations that backed off towards the last feasible plan
    final_backoff: bool       # the plan is such a back-off


class Workspace(NamedTuple):
    """Scratch arrays of one run of Algorithm 1 (`workspace`), allocated once."""

    A: np.ndarray             # (N, 4, 4) Jacobians of the dynamics along the nominal
    B: np.ndarray             # (N, 4, 2)
    W: np.ndarray             # (N, 4, 2) noise Jacobians
    kff: np.ndarray           # (N, 2) feedforward gains k_k of the backward pass
    Kfb: np.ndarray           # (N, 2, 4) feedback gains K_k
    Xn: np.ndarray            # (N+1, 4) the line search's trial plan
    Un: np.ndarray            # (N, 2)
    Xprev: np.ndarray         # (N+1, 4) the plan an outer iteration started from
    Uprev: np.ndarray         # (N, 2)
    Utry: np.ndarray          # (N, 2) the back-off's blend
    dSigma_dv: np.ndarray     # (N+1, 4, 4) tangent of the belief along the nominal speed (Algorithm 2)
    Gk: np.ndarray            # (nc, 4) Algorithm 3 at one step: the geometric linearization G, m,
    mk: np.ndarray            # (nc,)
    gk: np.ndarray            # (nc,) the constraint values,
    dgamma_dv: np.ndarray     # (nc,) the tightening's change with speed,
    obstacle_cov: np.ndarray  # (nc, 2, 2) each constraint's obstacle position covariance,
    tightened: np.ndarray     # (nc,) bool: and whether it is a chance constraint
    relax: np.ndarray         # (N+1, nc) slack allowed on each constraint (zeros: the problem as posed; notes N30)


class Start(NamedTuple):
    """The buffers a run of Algorithm 1 starts with (`fresh_start`), or a start whose plan has already
    been through Algorithms 2 and 3 (`evaluate_start`): ``X``, ``Sigma`` and ``cons`` then hold it."""

    evaluated: bool
    cmax: float               # evaluated: the start's largest tightened constraint value
    cons: Constraints
    work: Workspace


STATUS_CONVERGED, STATUS_MAX_ITER, STATUS_INFEASIBLE, STATUS_NUMERICAL, STATUS_RECOVERED = 0, 1, 2, 3, 4
STATUS_NAMES = ("converged", "max_iterations", "infeasible", "numerical_failure", "recovered")

@njit(cache=True)
def constraints(N, nc, u_lo, u_hi):
    """Zeroed `Constraints` of ``nc`` state constraints over ``N`` steps, with the control bounds."""
    return Constraints(np.zeros((N + 1, nc, NX)), np.zeros((N + 1, nc)), np.zeros((N + 1, nc)), u_lo, u_hi)


@njit(cache=True)
def workspace(N, nc):
    """The `Workspace` of a horizon of ``N`` steps and ``nc`` state constraints."""
    return Workspace(A=np.empty((N, NX, NX)), B=np.empty((N, NX, NU)), W=np.empty((N, NX, NW)),
                     kff=np.zeros((N, NU)), Kfb=np.zeros((N, NU, NX)), Xn=np.empty((N + 1, NX)), Un=np.empty((N, NU)),
                     Xprev=np.empty((N + 1, NX)), Uprev=np.empty((N, NU)), Utry=np.empty((N, NU)),
                     dSigma_dv=np.zeros((N + 1, NX, NX)), Gk=np.empty((nc, NX)), mk=np.empty(nc), gk=np.empty(nc),
                     dgamma_dv=np.empty(nc), obstacle_cov=np.empty((nc, 2, 2)), tightened=np.empty(nc, np.bool_),
                     relax=np.zeros((N + 1, nc)))


@njit(cache=True)
def fresh_start(N, nc, u_lo, u_hi):
    """A `Start` that Algorithm 1 rolls out and evaluates itself (line 1)."""
    return Start(False, np.inf, constraints(N, nc, u_lo, u_hi), workspace(N, nc))


@njit(cache=True)
def evaluate_start(x0, Ub, belief, obstacles, u_lo, u_hi, settings, X, Sigma, timer):
    """The control sequence ``Ub`` rolled out into ``X`` and through Algorithms 2 and 3 (``Sigma``),
    unrelaxed: how infeasible a start it is, and a `Start` Algorithm 1 resumes from without
    repeating that evaluation (not profiled: a look at a start)."""
    start = fresh_start(Ub.shape[0], n_state_constraints(obstacles), u_lo, u_hi)
    rollout(x0, Ub, settings.dt, settings.wheelbase, X)
    cmax = belief_and_constraints(X, Ub, belief, obstacles, settings, Sigma, start.cons, start.work,
                                  Timer(False, timer.clock, timer.seconds))
    return Start(True, cmax, start.cons, start.work)


@njit(cache=True, inline='always')
def inner_penalty(settings, t, feasible):
    """The constraint cost of an inner loop at barrier parameter ``t``: the exact log barrier from a
    strictly feasible plan, the relaxed one otherwise (its relaxation is for phase I only)."""
    return Penalty(settings.penalty, t, 0.0 if feasible else settings.delta, settings.weight)


@njit(cache=True)
def cold_start(settings):
    """``settings`` with the cold barrier schedule: ``t0`` also from a strictly feasible start."""
    s = settings
    return Settings(dt=s.dt, wheelbase=s.wheelbase, z=s.z, t0=s.t0, t0_feasible=s.t0, t_strong=s.t0, mu=s.mu,
                    t_max=s.t_max, delta=s.delta, weight=s.weight, tol_inner=s.tol_inner, tol_x=s.tol_x, rho0=s.rho0,
                    rho_max=s.rho_max, meas_floor=s.meas_floor, backoff=s.backoff,
                    speed_sensitivity=s.speed_sensitivity, max_outer=s.max_outer, max_inner=s.max_inner,
                    max_line_search=s.max_line_search, cov_mode=s.cov_mode, penalty=s.penalty, recover=s.recover)


@njit(cache=True)
def ilqr_inner_loop(x0, X, U, ref, Qk, Rm, cons, feasible, settings, t, rho, work, timer):
    """Inner loop of Algorithm 1: iLQR on the barrier-augmented cost with fixed constraints ``cons``;
    ``feasible``: the plan ``(X, U)`` it starts from is strictly feasible for them.

    Stops when the relative cost decrease falls below ``tol_inner``, when no step is accepted even
    at the largest regularization, or after ``max_inner`` iterations.  Returns
    ``(iterations, J, cmax, rho)``; ``(X, U)`` hold the improved plan.
    """
    A, B, W, kff, Kfb, Xn, Un = work.A, work.B, work.W, work.kff, work.Kfb, work.Xn, work.Un
    dt, wheelbase = settings.dt, settings.wheelbase
    penalty = inner_penalty(settings, t, feasible)
    J, cmax = evaluate(X, U, ref, Qk, Rm, cons, penalty)
    it = 0
    while it < settings.max_inner:
        it += 1
        t_lap = tic(timer)
        linearize(X, U, dt, wheelbase, A, B, W)
        t_lap = lap(timer, P_LINEARIZE, t_lap)
        ok, dV1, dV2 = backward_pass(X, U, A, B, ref, Qk, Rm, cons, penalty, rho, kff, Kfb)
        t_lap = lap(timer, P_BACKWARD, t_lap)
        accepted = False
        if ok:
            accepted, Jn, cn, alpha = line_search(x0, X, U, J, cmax, kff, Kfb, dV1, dV2, ref, Qk, Rm, cons, penalty,
                                                  dt, wheelbase, settings.max_line_search, Xn, Un)
            t_lap = lap(timer, P_FORWARD, t_lap)
        if not accepted:
            rho = max(rho * 10.0, 1e-6)
            if rho > settings.rho_max:
                break
            continue
        X[:] = Xn
        U[:] = Un
        rel = (J - Jn) / max(1.0, abs(Jn))
        J, cmax = Jn, cn
        rho = max(rho * 0.1, settings.rho0)
        if rel < settings.tol_inner:
            break
    return it, J, cmax, rho


@njit(cache=True)
def linearize_chance_constraints(X, Sigma, obstacles, settings, cons, work):
    """Algorithm 3 at every step ``k = 1..N`` of the nominal, into ``cons`` (with the speed term of notes N17).

    At each step ``Gk, mk`` are the geometric linearizations and ``gamma`` the tightenings
    (`chance.chance_constraint`).  The barrier sees ``G x + m + gamma`` which adds
    (``speed_sensitivity = 1``) the tightening's first-order change with the speed,
    ``gamma(v) ~ gamma + dgamma/dv (v - v_bar)``: slowing down shrinks the belief, and the inner
    loop can see it (with 0, the paper's fixed tightening).  ``backoff`` is a small extra slack on
    every chance constraint, room for the belief to change between outer iterations so that the
    inner loop's plan stays feasible for its own belief.  ``work.relax`` is subtracted from every
    tightening: the slack the recovery of an infeasible plan allows (`recover`, zeros otherwise).
    """
    G, m, gamma = cons.G, cons.m, cons.gamma
    Gk, mk, gk, dgamma_dv, extra, tight = work.Gk, work.mk, work.gk, work.dgamma_dv, work.obstacle_cov, work.tightened
    dSigma_dv, relax = work.dSigma_dv, work.relax
    nc, z, sens, backoff = m.shape[1], settings.z, settings.speed_sensitivity, settings.backoff
    for k in range(1, X.shape[0]):
        chance_constraint(X[k], k, Sigma[k], dSigma_dv[k], z, obstacles, Gk, mk, gamma[k], dgamma_dv, extra,
                          tight, gk)
        for i in range(nc):
            for a in range(NX):
                G[k, i, a] = Gk[i, a]
            G[k, i, 2] += sens * dgamma_dv[i]
            m[k, i] = mk[i] - sens * dgamma_dv[i] * X[k, 2]
            if tight[i]:
                gamma[k, i] += backoff
            gamma[k, i] -= relax[k, i]


@njit(cache=True)
def belief_and_constraints(X, U, belief, obstacles, settings, Sigma, cons, work, timer):
    """Algorithm 2 then Algorithm 3 along the nominal; returns its largest tightened constraint value."""
    t_lap = tic(timer)
    variance_propagation(X, U, belief.Sigma0, belief.sigma_w, belief.sigma_v, settings.meas_floor, settings.dt,
                         settings.wheelbase, settings.cov_mode, Sigma, work.dSigma_dv)
    t_lap = lap(timer, P_VARIANCE, t_lap)
    linearize_chance_constraints(X, Sigma, obstacles, settings, cons, work)
    lap(timer, P_CHANCE, t_lap)
    return max_constraint(X, U, cons)


@njit(cache=True)
def max_change(X, Xprev):
    """``max |X - Xprev|`` over the plan: how far an outer iteration moved it."""
    moved = 0.0
    for k in range(X.shape[0]):
        for a in range(NX):
            moved = max(moved, abs(X[k, a] - Xprev[k, a]))
    return moved


@njit(cache=True)
def back_off(x0, X, U, belief, obstacles, settings, Sigma, cons, work, timer):
    """Notes N18.  The new plan outgrew its own belief: blend its controls with the last feasible plan's
    ``(work.Xprev, work.Uprev)``, ``U = U_prev + beta (U_new - U_prev)`` for ``beta = 1/2, 1/4, ...``,
    until the plan is strictly feasible for its own belief (Algorithms 2 and 3 on it); else return
    to the last feasible plan.  Returns the plan's largest tightened constraint value."""
    N = U.shape[0]
    Xprev, Uprev, Utry = work.Xprev, work.Uprev, work.Utry
    Utry[:] = U
    beta, cmax = 0.5, np.inf
    while cmax >= 0.0 and beta > 0.01:
        for k in range(N):
            for i in range(NU):
                U[k, i] = Uprev[k, i] + beta * (Utry[k, i] - Uprev[k, i])
        rollout(x0, U, settings.dt, settings.wheelbase, X)
        cmax = belief_and_constraints(X, U, belief, obstacles, settings, Sigma, cons, work, timer)
        beta *= 0.5
    if cmax >= 0.0:
        U[:] = Uprev
        X[:] = Xprev
        cmax = belief_and_constraints(X, U, belief, obstacles, settings, Sigma, cons, work, timer)
    return cmax


@njit(cache=True)
def braking_sequence(x0, u_lo, u_hi, dt, wheelbase, U):
    """Decelerate within the (tightened) bound to a crawl, wheels straight: the feasibility fallback (notes N20)."""
    x, xn, w = x0.copy(), np.empty(NX), np.zeros(2)
    for k in range(U.shape[0]):
        U[k, 0] = min(max((V_CRAWL - x[2]) / dt, u_lo[0]), u_hi[0])
        U[k, 1] = min(max(0.0, u_lo[1]), u_hi[1])
        dynamics(x, U[k], w, dt, wheelbase, xn)
        x[:] = xn


V_CRAWL = 0.02  # [m/s] the braking fallback's final speed (strictly inside v >= 0)


@njit(cache=True)
def cilqg_algorithm(x0, U0, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, settings, X, U, Sigma, timer, relax, start):
    """Algorithm 1 (CILQG Algorithm), from the control sequence ``U0``; returns its `Result`.

    ``relax`` ``(N+1, nc)``: slack on each tightened state constraint, zeros for the problem as posed
    (the recovery of notes N30 solves within a relaxation).  ``start``: its buffers (`fresh_start`), or
    ``U0`` already evaluated into ``X`` and ``Sigma`` (`evaluate_start`, unrelaxed), which the first
    outer iteration then takes as it is.

    x_bar <- forward simulation of u_bar under zero noise                          (line 1)
    while not converged:                                                           (outer loop)
        Sigma <- VariancePropagation(x_bar, u_bar, x0, Sigma0)                     (Algorithm 2)
        G, m, gamma <- StateChanceConstraint(x_bar_k, Sigma_k) for every k         (Algorithm 3)
        (control bounds u_lo/u_hi come tightened from ControlChanceConstraint)
        l <- l - 1/t log(-(G x + m + gamma))  (or GBSP's soft penalty)            (notes N13)
        iLQR inner loop: backward pass, line search                                (notes N14-N15)
        t <- mu t
    Converged when ``t`` has reached ``t_max`` (barrier methods) and the last outer iteration moved
    the plan by less than ``tol_x`` (so the tightening along the plan is the one it was solved for).
    """
    t_begin = tic(timer)
    barrier = settings.penalty == BARRIER
    cons, work = start.cons, start.work
    work.relax[:] = relax
    Xprev, Uprev = work.Xprev, work.Uprev
    U[:] = U0
    if not start.evaluated:
        rollout(x0, U, settings.dt, settings.wheelbase, X)                                 # line 1
    t = settings.t0 if barrier else 1.0
    rho = settings.rho0
    status, outer, inner, J = STATUS_MAX_ITER, 0, 0, np.inf
    moved, was_feasible, backoffs, backed_off = np.inf, False, 0, False
    worst = np.full(4, np.inf)  # the violation of the last outer iterations, to stop a hopeless phase I
    while True:
        if outer == 0 and start.evaluated:
            cmax = start.cmax
        else:
            cmax = belief_and_constraints(X, U, belief, obstacles, settings, Sigma, cons, work,
                                          timer)                                         # Algorithms 2, 3
        backed_off = barrier and was_feasible and cmax >= 0.0
        if backed_off:
            backoffs += 1
            cmax = back_off(x0, X, U, belief, obstacles, settings, Sigma, cons, work, timer)
            moved = max_change(X, Xprev)
        feasible = cmax < 0.0
        if outer == 0 and feasible and barrier:
            t = settings.t0_feasible  # a strictly feasible warm start resumes the barrier schedule
        # converged: at the final t, strictly feasible for its own belief, and barely moved.  Either
        # the last inner loop's plan stands as it came out (a stationary point of its barrier
        # problem), or the back-off stopped it on the boundary of its own belief's chance constraint.
        if (not barrier or (t >= settings.t_max and feasible)) and moved < settings.tol_x:
            status = STATUS_CONVERGED
            break
        if outer >= settings.max_outer:
            break
        if not feasible:
            if outer >= 1 and barrier and cmax > 0.5 * worst[(outer - 1) % 4] and t > settings.t_strong:
                t = settings.t_strong  # phase I did not halve the violation: a stronger barrier (notes N25)
            worst[outer % 4] = cmax
            if outer >= 3 and cmax > 0.9 * worst[(outer - 3) % 4]:
                break  # infeasible and no 10 % progress in three outer iterations: give up
        if outer > 0 and barrier and feasible:
            t = min(t * settings.mu, settings.t_max)                                      # t <- mu t
        outer += 1
        was_feasible = feasible
        Xprev[:] = X
        Uprev[:] = U
        it, J, _, rho = ilqr_inner_loop(x0, X, U, ref, Qk, Rm, cons, feasible, settings, t, rho,  # inner loop
                                        work, timer)
        inner += it
        if not np.isfinite(J):
            status = STATUS_NUMERICAL
            break
        moved = max_change(X, Xprev)
    if status != STATUS_NUMERICAL and cmax >= 0.0:
        status = STATUS_INFEASIBLE
    if backed_off:  # the objective of the plan returned, on its own linearization
        J = evaluate(X, U, ref, Qk, Rm, cons, inner_penalty(settings, t, cmax < 0.0))[0]
    tracking = plan_tracking_cost(X, U, ref, Qk, Rm)  # the cost a user reads; J - tracking: the constraint part
    lap(timer, P_TOTAL, t_begin)
    return Result(status=status, outer_iterations=outer, inner_iterations=inner, cost=tracking,
                  barrier_cost=J - tracking, max_constraint=cmax, barrier_t=t, backoffs=backoffs,
                  final_backoff=backed_off)


@njit(cache=True)
def start_violation(x0, Ub, belief, obstacles, u_lo, u_hi, settings, timer):
    """Largest tightened constraint value of the plan of the control sequence ``Ub`` (its rollout,
    Algorithms 2 and 3 along it; not profiled): how infeasible a start it is."""
    N = Ub.shape[0]
    return evaluate_start(x0, Ub, belief, obstacles, u_lo, u_hi, settings, np.empty((N + 1, NX)),
                          np.empty((N + 1, NX, NX)), timer).cmax


@njit(cache=True)
def with_iterations(r, outer, inner):
    """The `Result` ``r`` with the iteration counts ``outer``, ``inner``."""
    return Result(status=r.status, outer_iterations=outer, inner_iterations=inner, cost=r.cost,
                  barrier_cost=r.barrier_cost, max_constraint=r.max_constraint, barrier_t=r.barrier_t, backoffs=r.backoffs,
                  final_backoff=r.final_backoff)


RECOVERY_SLACK = 1e-3  # [constraint units, m] room left inside each relaxed constraint: a strictly feasible start
RECOVERY_INSET = 1e-5  # a control at its bound is moved inside by this fraction of the bounds' range


@njit(cache=True)
def recover(x0, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, settings, X, U, Sigma, timer, result, relax):
    """Notes N30.  Recover the least violating plan ``(X, U)`` of an infeasible ``result``: relax each
    tightened state constraint it violates by that violation, and solve within the relaxation.

        U <- U clipped strictly inside the control bounds (they are not relaxed); X <- its rollout
        s_{k,i} = c_{k,i}(X, U) + slack  where c_{k,i} = G x_k + m + gamma >= 0, else 0
        Algorithm 1 from (X, U) on  G x_k + m + gamma - s_{k,i} <= 0     (a strictly feasible start)

    The chance constraints the plan meets it keeps at p, and the others no worse than the least
    violating plan.  On success ``(X, U, Sigma)`` hold the recovered plan, ``relax`` its ``s``, and the
    `Result` has status ``STATUS_RECOVERED``, the iterations of both runs and the plan's largest
    unrelaxed constraint value (> 0); otherwise ``result`` comes back unchanged with ``relax`` zero.
    """
    N, nc = U.shape[0], n_state_constraints(obstacles)
    cons, work = constraints(N, nc, u_lo, u_hi), workspace(N, nc)
    relax[:] = 0.0
    Xr, Ur, Sr = np.empty_like(X), U.copy(), np.empty_like(Sigma)
    for k in range(N):  # the control bounds are not relaxed: the start's controls strictly inside them
        for i in range(NU):
            inset = RECOVERY_INSET * (u_hi[i] - u_lo[i])
            Ur[k, i] = min(max(Ur[k, i], u_lo[i] + inset), u_hi[i] - inset)
    rollout(x0, Ur, settings.dt, settings.wheelbase, Xr)
    belief_and_constraints(Xr, Ur, belief, obstacles, settings, Sr, cons, work, timer)
    for k in range(1, N + 1):
        x = (Xr[k, 0], Xr[k, 1], Xr[k, 2], Xr[k, 3])
        for i in range(nc):
            c = state_constraint_value(cons.G, cons.m, cons.gamma, k, i, x)
            if c >= 0.0:
                relax[k, i] = c + RECOVERY_SLACK
    r = cilqg_algorithm(x0, Ur, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, settings, Xr, Ur, Sr, timer, relax,
                        fresh_start(N, nc, u_lo, u_hi))
    outer, inner = result.outer_iterations + r.outer_iterations, result.inner_iterations + r.inner_iterations
    if r.status == STATUS_NUMERICAL or not r.max_constraint < 0.0:
        relax[:] = 0.0
        return with_iterations(result, outer, inner)
    X[:], U[:], Sigma[:] = Xr, Ur, Sr
    unrelaxed = belief_and_constraints(X, U, belief, obstacles, settings, Sr, cons, work, timer)
    return Result(status=STATUS_RECOVERED, outer_iterations=outer, inner_iterations=inner, cost=r.cost,
                  barrier_cost=r.barrier_cost, max_constraint=unrelaxed, barrier_t=r.barrier_t, backoffs=r.backoffs,
                  final_backoff=r.final_backoff)


@njit(cache=True)
def plan(x0, U0, U1, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, settings, X, U, Sigma, timer, relax):
    """Algorithm 1 from the warm start, with the documented way out of an infeasible start (notes N19-N20, N30).

    ``U1``: a second warm start (the previous plan followed in closed loop, notes N25), or an empty
    ``(0, 2)`` array; ``U1`` is taken when its plan is strictly feasible or less violating than ``U0``'s.

    Algorithm 1 asks for a feasible initial control sequence, which closed-loop replanning cannot
    promise.  (1) From an infeasible start the relaxed barrier pulls the plan inside.  (2) If the
    result is still infeasible, Algorithm 1 runs again from zero controls (a cold start) and then,
    if need be, from a braking sequence that starts less violating; the least violating plan is
    returned with the iterations of every run.  (3) With ``settings.recover`` that plan is recovered
    within the least relaxation (`recover`), and ``relax`` (``(N+1, nc)``, zeros otherwise) receives
    the relaxation.  Either way the caller gets controls and a status.
    """
    relax[:] = 0.0
    N, nc = U0.shape[0], n_state_constraints(obstacles)
    start = fresh_start(N, nc, u_lo, u_hi)
    if U1.shape[0] == N:
        tracked = evaluate_start(x0, U1, belief, obstacles, u_lo, u_hi, settings, X, Sigma, timer)
        if tracked.cmax < 0.0 or tracked.cmax < start_violation(x0, U0, belief, obstacles, u_lo, u_hi, settings, timer):
            U0, start = U1, tracked
    result = cilqg_algorithm(x0, U0, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, settings, X, U, Sigma, timer,
                             relax, start)
    if settings.penalty != BARRIER:
        return result
    if result.status == STATUS_INFEASIBLE and settings.t_strong < settings.t0 and result.barrier_t < settings.t0:
        # notes N25: the strong phase I found no feasible plan, and its least violating plan brakes;
        # the least violating plan is sought from the warm start at t0 instead
        again = cilqg_algorithm(x0, U0, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, cold_start(settings), X, U, Sigma,
                                timer, relax, fresh_start(N, nc, u_lo, u_hi))
        result = with_iterations(again, result.outer_iterations + again.outer_iterations,
                                 result.inner_iterations + again.inner_iterations)
    Ub, Xb, Sb = np.empty_like(U), np.empty_like(X), np.empty_like(Sigma)
    for attempt in range(2):
        if result.status != STATUS_INFEASIBLE:
            return result
        if attempt == 0:
            Ub[:] = 0.0                                         # a cold start
        else:
            braking_sequence(x0, u_lo, u_hi, settings.dt, settings.wheelbase, Ub)
            if start_violation(x0, Ub, belief, obstacles, u_lo, u_hi, settings, timer) >= result.max_constraint:
                break  # braking is no better a start: keep the least-violating plan found
        retry = cilqg_algorithm(x0, Ub, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, cold_start(settings),
                                Xb, Ub, Sb, timer, relax, fresh_start(N, nc, u_lo, u_hi))
        outer = result.outer_iterations + retry.outer_iterations
        inner = result.inner_iterations + retry.inner_iterations
        if retry.max_constraint < result.max_constraint:
            X[:], U[:], Sigma[:] = Xb, Ub, Sb
            result = retry
        result = with_iterations(result, outer, inner)
    if result.status == STATUS_INFEASIBLE and settings.recover:
        result = recover(x0, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, settings, X, U, Sigma, timer, result, relax)
    return result


@njit(cache=True)
def _plan_of_tuples(x0, U0, U1, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, settings, X, U, Sigma, timer, relax):
    return plan(x0, U0, U1, ref, Qk, Rm, Belief(*belief), Obstacles(*obstacles), u_lo, u_hi, Settings(*settings),
                X, U, Sigma, Timer(*timer), relax)


def run_plan(x0, U0, U1, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, settings, X, U, Sigma, timer, relax):
    """`plan` called from Python; returns its `Result`.

    The named tuples cross into numba as plain tuples and are named again inside: numba types a
    plain tuple in its C dispatcher but a named tuple in Python, some microseconds a call.
    """
    return _plan_of_tuples(x0, U0, U1, ref, Qk, Rm, tuple(belief), tuple(obstacles), u_lo, u_hi, tuple(settings),
                           X, U, Sigma, tuple(timer), relax)
