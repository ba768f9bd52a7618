"""Algorithm 1 (CILQG Algorithm): log-barrier outer loop around an iLQR inner loop (Sec. IV-C).

The four methods of Sec. V and CILQG-CL (notes N27) are configurations of this one solver
(`METHODS`): which belief covariance tightens the constraints (closed loop, its a-priori part,
open loop or none, Algorithm 2) and whether the tightened constraints enter as a barrier or as
soft penalties.  `infeasible.plan` runs Algorithm 1 for a solve, with the way out of an
infeasible start.
"""
from typing import NamedTuple

import numpy as np

from .jit import njit
from .barrier import BARRIER, Penalty
from .belief import variance_propagation
from .chance import chance_constraint, n_state_constraints
from .ilqr import Constraints, backward_pass, evaluate, line_search, linearize, max_constraint, plan_tracking_cost
from .model import NU, NW, NX, rollout
from .timing import P_BACKWARD, P_CHANCE, P_FORWARD, P_LINEARIZE, P_TOTAL, P_VARIANCE, Timer, lap, tic


class Settings(NamedTuple):
    """The solver settings as the kernels take them (`problem.kernel_settings` builds them).

    numba types a named tuple by the values in it: floats must be floats and ints ints, as
    annotated, or the kernels compile once more for the other types.
    """

    dt: float                 # sampling time T [s]
    wheelbase: float          # L [m]
    clamp: float              # sigma_a: the motion is the mean under the truth's clamp (CILQG-CL, N30); 0: eq:model
    z: float                  # Phi^-1(p), the tightening factor (0: no tightening, CILQR)
    t0: float                 # initial barrier parameter t (a cold start)
    t0_feasible: float        # initial t from a strictly feasible start
    t_strong: float           # phase I drops to it where t0 makes no headway (t0: never; notes N25)
    t_strong_cold: float      # the same for the cold runs (zero controls, braking) of this solve (notes N20, N25)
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
    cold_first: int           # 1: from an infeasible warm start, the cold run from zero controls first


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

@njit
def constraints(N, nc, u_lo, u_hi):
    """Zeroed `Constraints` of ``nc`` state constraints over ``N`` steps, with the control bounds."""
    return Constraints(np.zeros((N + 1, nc, NX)), np.zeros((N + 1, nc)), np.zeros((N + 1, nc)), u_lo, u_hi)


@njit
def workspace(N, nc):
    """The `Workspace` of a horizon of ``N`` steps and ``nc`` state constraints."""
    return Workspace(A=np.empty((N, NX, NX)), B=np.empty((N, NX, NU)), W=np.empty((N, NX, NW)),
                     kff=np.zeros((N, NU)), Kfb=np.zeros((N, NU, NX)), Xn=np.empty((N + 1, NX)), Un=np.empty((N, NU)),
                     Xprev=np.empty((N + 1, NX)), Uprev=np.empty((N, NU)), Utry=np.empty((N, NU)),
                     dSigma_dv=np.zeros((N + 1, NX, NX)), Gk=np.empty((nc, NX)), mk=np.empty(nc), gk=np.empty(nc),
                     dgamma_dv=np.empty(nc), obstacle_cov=np.empty((nc, 2, 2)), tightened=np.empty(nc, np.bool_),
                     relax=np.zeros((N + 1, nc)))


@njit(inline='always')
def fresh_start(N, nc, u_lo, u_hi):
    """A `Start` that Algorithm 1 rolls out and evaluates itself (line 1)."""
    return Start(False, np.inf, constraints(N, nc, u_lo, u_hi), workspace(N, nc))


@njit(inline='always')
def evaluate_start(x0, Ub, belief, obstacles, u_lo, u_hi, settings, X, Sigma, timer):
    """The control sequence ``Ub`` rolled out into ``X`` and through Algorithms 2 and 3 (``Sigma``),
    unrelaxed: how infeasible a start it is, and a `Start` Algorithm 1 resumes from without
    repeating that evaluation (not profiled: a look at a start)."""
    start = fresh_start(Ub.shape[0], n_state_constraints(obstacles), u_lo, u_hi)
    rollout(x0, Ub, settings.dt, settings.wheelbase, settings.clamp, X)
    cmax = belief_and_constraints(X, Ub, belief, obstacles, settings, Sigma, start.cons, start.work,
                                  Timer(False, timer.clock, timer.seconds))
    return Start(True, cmax, start.cons, start.work)


@njit(inline='always')
def inner_penalty(settings, t, feasible):
    """The constraint cost of an inner loop at barrier parameter ``t``: the exact log barrier from a
    strictly feasible plan, the relaxed one otherwise (its relaxation is for phase I only)."""
    return Penalty(settings.penalty, t, 0.0 if feasible else settings.delta, settings.weight)


@njit
def cold_start(settings):
    """``settings`` with the cold barrier schedule: ``t0`` also from a strictly feasible start, and
    the cold runs' phase I (``t_strong_cold``)."""
    s = settings
    return Settings(dt=s.dt, wheelbase=s.wheelbase, clamp=s.clamp, z=s.z, t0=s.t0, t0_feasible=s.t0,
                    t_strong=s.t_strong_cold, t_strong_cold=s.t_strong_cold, mu=s.mu, t_max=s.t_max, delta=s.delta,
                    weight=s.weight, tol_inner=s.tol_inner, tol_x=s.tol_x, rho0=s.rho0, rho_max=s.rho_max,
                    meas_floor=s.meas_floor, backoff=s.backoff, speed_sensitivity=s.speed_sensitivity,
                    max_outer=s.max_outer, max_inner=s.max_inner, max_line_search=s.max_line_search,
                    cov_mode=s.cov_mode, penalty=s.penalty, recover=s.recover, cold_first=0)


@njit(inline='always')
def ilqr_inner_loop(x0, X, U, ref, Qk, Rm, cons, feasible, settings, t, rho, work, timer):
    """Inner loop of Algorithm 1: iLQR on the barrier-augmented cost with fixed constraints ``cons``;
    ``feasible``: the plan ``(X, U)`` it starts from is strictly feasible for them.

    Stops when the relative cost decrease falls below ``tol_inner``, when no step is accepted even
    at the largest regularization, or after ``max_inner`` iterations.  Returns
    ``(iterations, J, cmax, rho)``; ``(X, U)`` hold the improved plan.
    """
    A, B, W, kff, Kfb, Xn, Un = work.A, work.B, work.W, work.kff, work.Kfb, work.Xn, work.Un
    dt, wheelbase, clamp = settings.dt, settings.wheelbase, settings.clamp
    penalty = inner_penalty(settings, t, feasible)
    J, cmax = evaluate(X, U, ref, Qk, Rm, cons, penalty)
    it = 0
    while it < settings.max_inner:
        it += 1
        t_lap = tic(timer)
        linearize(X, U, dt, wheelbase, clamp, A, B, W)
        t_lap = lap(timer, P_LINEARIZE, t_lap)
        ok, dV1, dV2 = backward_pass(X, U, A, B, ref, Qk, Rm, cons, penalty, rho, kff, Kfb)
        t_lap = lap(timer, P_BACKWARD, t_lap)
        accepted = False
        if ok:
            accepted, Jn, cn, alpha = line_search(x0, X, U, J, cmax, kff, Kfb, dV1, dV2, ref, Qk, Rm, cons, penalty,
                                                  dt, wheelbase, clamp, settings.max_line_search, Xn, Un)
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


@njit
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


@njit(inline='always')
def belief_and_constraints(X, U, belief, obstacles, settings, Sigma, cons, work, timer):
    """Algorithm 2 then Algorithm 3 along the nominal; returns its largest tightened constraint value."""
    t_lap = tic(timer)
    variance_propagation(X, U, belief.Sigma0, belief.sigma_w, belief.sigma_v, settings.meas_floor, settings.dt,
                         settings.wheelbase, settings.clamp, settings.cov_mode, Sigma, work.dSigma_dv)
    t_lap = lap(timer, P_VARIANCE, t_lap)
    linearize_chance_constraints(X, Sigma, obstacles, settings, cons, work)
    lap(timer, P_CHANCE, t_lap)
    return max_constraint(X, U, cons)


@njit
def max_change(X, Xprev):
    """``max |X - Xprev|`` over the plan: how far an outer iteration moved it."""
    moved = 0.0
    for k in range(X.shape[0]):
        for a in range(NX):
            moved = max(moved, abs(X[k, a] - Xprev[k, a]))
    return moved


@njit(inline='always')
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
        rollout(x0, U, settings.dt, settings.wheelbase, settings.clamp, X)
        cmax = belief_and_constraints(X, U, belief, obstacles, settings, Sigma, cons, work, timer)
        beta *= 0.5
    if cmax >= 0.0:
        U[:] = Uprev
        X[:] = Xprev
        cmax = belief_and_constraints(X, U, belief, obstacles, settings, Sigma, cons, work, timer)
    return cmax


@njit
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
        rollout(x0, U, settings.dt, settings.wheelbase, settings.clamp, X)                 # line 1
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


@njit
def with_iterations(r, outer, inner):
    """The `Result` ``r`` with the iteration counts ``outer``, ``inner``."""
    return Result(status=r.status, outer_iterations=outer, inner_iterations=inner, cost=r.cost,
                  barrier_cost=r.barrier_cost, max_constraint=r.max_constraint, barrier_t=r.barrier_t, backoffs=r.backoffs,
                  final_backoff=r.final_backoff)
