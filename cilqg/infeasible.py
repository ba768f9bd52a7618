"""The way out of an infeasible start (notes N19, N20, N25) and the recovery of CILQG-CL (N30):
`plan` runs Algorithm 1 (`solver.cilqg_algorithm`) from the warm or cold start a solve gives it,
and again from cold starts when that plan is infeasible, so that every solve returns controls and
a status."""
from typing import NamedTuple

import numpy as np

from .jit import njit
from .barrier import BARRIER
from .belief import Belief
from .chance import Obstacles, n_state_constraints
from .ilqr import max_constraint, state_constraint_value
from .model import NU, NX, dynamics, rollout
from .solver import (STATUS_INFEASIBLE, STATUS_NUMERICAL, STATUS_RECOVERED, Result, Settings, Start,
                     belief_and_constraints, cilqg_algorithm, cold_start, constraints, evaluate_start, fresh_start,
                     with_iterations, workspace)
from .timing import Timer


@njit
def braking_sequence(x0, u_lo, u_hi, dt, wheelbase, U):
    """Decelerate within the (tightened) bound to a crawl, wheels straight: the feasibility fallback (notes N20)."""
    x, xn, w = x0.copy(), np.empty(NX), np.zeros(2)
    for k in range(U.shape[0]):
        U[k, 0] = min(max((V_CRAWL - x[2]) / dt, u_lo[0]), u_hi[0])
        U[k, 1] = min(max(0.0, u_lo[1]), u_hi[1])
        dynamics(x, U[k], w, dt, wheelbase, xn)
        x[:] = xn


V_CRAWL = 0.02  # [m/s] the braking fallback's final speed (strictly inside v >= 0)


RECOVERY_SLACK = 1e-3  # [constraint units, m] room left inside each relaxed constraint: a strictly feasible start
RECOVERY_INSET = 1e-5  # a control at its bound is moved inside by this fraction of the bounds' range


class ColdRuns(NamedTuple):
    """The cold runs of Algorithm 1 that one solve has made (notes N20, N29): from zero controls
    (``ZERO``) and from the braking sequence (``BRAKING``), on the cold schedule, as `cold_run` made
    them.  They depend on the problem alone, and a solve makes them from several of its starts:
    the way out of an infeasible warm start, then the cold starts it is compared with."""

    done: np.ndarray          # (2,) bool: the run has been made
    result: np.ndarray        # (2, 9) its `Result`, field by field
    X: np.ndarray             # (2, N+1, 4) its plan
    U: np.ndarray             # (2, N, 2)
    Sigma: np.ndarray         # (2, N+1, 4, 4) and the plan's belief


ZERO, BRAKING = 0, 1
START_GIVEN = -1  # `plan`'s ``source``: its plan comes from the start it was handed, else from cold run ZERO or BRAKING


def cold_runs(N):
    """No cold run made yet, for a horizon of ``N`` steps."""
    return ColdRuns(np.zeros(2, np.bool_), np.empty((2, len(Result._fields))), np.empty((2, N + 1, NX)),
                    np.empty((2, N, NU)), np.empty((2, N + 1, NX, NX)))  # read only once ``done``


@njit
def is_cold_zero_start(U0, U1, settings):
    """The run from ``U0`` is the cold run from zero controls: no second start, the cold schedule."""
    if U1.shape[0] == U0.shape[0] or settings != cold_start(settings):
        return False
    for k in range(U0.shape[0]):
        for i in range(NU):
            if U0[k, i] != 0.0:
                return False
    return True


@njit(inline='always')
def cold_run(which, x0, Ub, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, settings, X, U, Sigma, timer, relax, runs,
             start):
    """Algorithm 1 from the cold start ``Ub`` (``which``: ``ZERO`` or ``BRAKING``) on the cold schedule,
    unrelaxed, with the buffers ``start`` (`solver.Start`: ``Ub`` evaluated into ``X``, ``Sigma``, or
    fresh).  Made once per solve (``runs``); asked again, it gives the same plan, bit for bit, with
    no iterations, since none were run."""
    if runs.done[which]:
        X[:], U[:], Sigma[:] = runs.X[which], runs.U[which], runs.Sigma[which]
        f = runs.result[which]
        return Result(status=int(f[0]), outer_iterations=0, inner_iterations=0, cost=f[3], barrier_cost=f[4],
                      max_constraint=f[5], barrier_t=f[6], backoffs=int(f[7]), final_backoff=f[8] != 0.0)
    r = cilqg_algorithm(x0, Ub, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, cold_start(settings), X, U, Sigma, timer,
                        relax, start)
    runs.X[which], runs.U[which], runs.Sigma[which] = X, U, Sigma
    f = runs.result[which]
    f[0], f[1], f[2], f[3], f[4] = r.status, r.outer_iterations, r.inner_iterations, r.cost, r.barrier_cost
    f[5], f[6], f[7], f[8] = r.max_constraint, r.barrier_t, r.backoffs, 1.0 if r.final_backoff else 0.0
    runs.done[which] = True
    return r


@njit(inline='always')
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
    rollout(x0, Ur, settings.dt, settings.wheelbase, settings.clamp, Xr)
    belief_and_constraints(Xr, Ur, belief, obstacles, settings, Sr, cons, work, timer)
    G, m, gamma = cons.G, cons.m, cons.gamma
    for k in range(1, N + 1):
        x = (Xr[k, 0], Xr[k, 1], Xr[k, 2], Xr[k, 3])
        for i in range(nc):
            c = state_constraint_value(G, m, gamma, k, i, x)
            if c >= 0.0:
                relax[k, i] = c + RECOVERY_SLACK
            gamma[k, i] -= relax[k, i]  # the start within its relaxation, as Algorithm 3 relaxes it
    start = Start(True, max_constraint(Xr, Ur, cons), cons, work)
    r = cilqg_algorithm(x0, Ur, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, settings, Xr, Ur, Sr, timer, relax, start)
    outer, inner = result.outer_iterations + r.outer_iterations, result.inner_iterations + r.inner_iterations
    if r.status == STATUS_NUMERICAL or not r.max_constraint < 0.0:
        relax[:] = 0.0
        return with_iterations(result, outer, inner)
    X[:], U[:], Sigma[:] = Xr, Ur, Sr
    work.relax[:] = 0.0  # the run left its relaxation in the start's workspace
    unrelaxed = belief_and_constraints(X, U, belief, obstacles, settings, Sr, cons, work, timer)
    return Result(status=STATUS_RECOVERED, outer_iterations=outer, inner_iterations=inner, cost=r.cost,
                  barrier_cost=r.barrier_cost, max_constraint=unrelaxed, barrier_t=r.barrier_t, backoffs=r.backoffs,
                  final_backoff=r.final_backoff)


@njit(inline='always')
def plan(x0, U0, U1, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, settings, X, U, Sigma, timer, relax, runs, source):
    """Algorithm 1 from the warm start, with the documented way out of an infeasible start (notes N19-N20, N30).

    ``U1``: a second warm start (the previous plan followed in closed loop, notes N25), or an empty
    ``(0, 2)`` array; ``U1`` is taken when its plan is strictly feasible or less violating than ``U0``'s.

    Algorithm 1 asks for a feasible initial control sequence, which closed-loop replanning cannot
    promise.  (1) From an infeasible start the relaxed barrier pulls the plan inside (with
    ``settings.cold_first``, only if the cold run from zero controls, made first, ends infeasible).
    (2) If the result is still infeasible, Algorithm 1 runs again from zero controls (a cold start) and then,
    if need be, from a braking sequence that starts less violating; the least violating plan is
    returned with the iterations of every run.  (3) With ``settings.recover`` that plan is recovered
    within the least relaxation (`recover`), and ``relax`` (``(N+1, nc)``, zeros otherwise) receives
    the relaxation.  Either way the caller gets controls and a status.

    ``runs``: the cold runs of this solve so far (`ColdRuns`); a start of the same solve that needs
    one again takes it from there (`cold_run`).  ``source`` ``(1,)`` receives where the plan returned
    comes from: ``START_GIVEN`` (the start handed in, or its recovery) or the cold run ``ZERO`` or
    ``BRAKING`` that replaced it.
    """
    relax[:] = 0.0
    source[0] = START_GIVEN
    N, nc = U0.shape[0], n_state_constraints(obstacles)
    if U1.shape[0] != N:
        start = fresh_start(N, nc, u_lo, u_hi)
    else:
        start = evaluate_start(x0, U1, belief, obstacles, u_lo, u_hi, settings, X, Sigma, timer)
        if start.cmax < 0.0:
            U0 = U1
        else:  # the tracked start violates: keep the less violating of the two, evaluated (N25)
            Xs, Ss = np.empty_like(X), np.empty_like(Sigma)
            shifted = evaluate_start(x0, U0, belief, obstacles, u_lo, u_hi, settings, Xs, Ss, timer)
            if start.cmax < shifted.cmax:
                U0 = U1
            else:
                X[:], Sigma[:], start = Xs, Ss, shifted
    pre_outer, pre_inner = 0, 0  # notes N25, `cold_first`: the cold run from zero controls before phase I
    if settings.cold_first == 1 and start.evaluated and start.cmax >= 0.0 and settings.penalty == BARRIER:
        Uz, Xz, Sz = np.zeros_like(U), np.empty_like(X), np.empty_like(Sigma)
        first = cold_run(ZERO, x0, Uz, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, settings, Xz, Uz, Sz,
                         timer, relax, runs, fresh_start(N, nc, u_lo, u_hi))
        if first.max_constraint < 0.0:
            X[:], U[:], Sigma[:] = Xz, Uz, Sz
            source[0] = ZERO
            return first
        pre_outer, pre_inner = first.outer_iterations, first.inner_iterations
    if is_cold_zero_start(U0, U1, settings):
        result = cold_run(ZERO, x0, U0, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, settings, X, U, Sigma,
                          timer, relax, runs, start)
    else:
        result = cilqg_algorithm(x0, U0, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, settings, X, U, Sigma, timer,
                                 relax, start)
    result = with_iterations(result, result.outer_iterations + pre_outer, result.inner_iterations + pre_inner)
    if settings.penalty != BARRIER:
        return result
    if (result.status == STATUS_INFEASIBLE and settings.t_strong < cold_start(settings).t_strong
            and result.barrier_t < settings.t0):
        # notes N25: the warm start's strong phase I found no feasible plan, and its least violating plan
        # brakes; the least violating plan is sought from the warm start on the cold schedule instead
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
            cold = fresh_start(N, nc, u_lo, u_hi)
        else:
            braking_sequence(x0, u_lo, u_hi, settings.dt, settings.wheelbase, Ub)
            cold = evaluate_start(x0, Ub, belief, obstacles, u_lo, u_hi, settings, Xb, Sb, timer)
            if cold.cmax >= result.max_constraint:
                break  # braking is no better a start: keep the least-violating plan found
        retry = cold_run(attempt, x0, Ub, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, settings, Xb, Ub, Sb, timer,
                         relax, runs, cold)                            # ZERO, then BRAKING
        outer = result.outer_iterations + retry.outer_iterations
        inner = result.inner_iterations + retry.inner_iterations
        if retry.max_constraint < result.max_constraint:
            X[:], U[:], Sigma[:] = Xb, Ub, Sb
            result = retry
            source[0] = attempt
        result = with_iterations(result, outer, inner)
    if result.status == STATUS_INFEASIBLE and settings.recover:
        result = recover(x0, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, settings, X, U, Sigma, timer, result, relax)
    return result


@njit
def _plan_of_tuples(x0, U0, U1, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, settings, X, U, Sigma, timer, relax,
                    runs, source):
    return plan(x0, U0, U1, ref, Qk, Rm, Belief(*belief), Obstacles(*obstacles), u_lo, u_hi, Settings(*settings),
                X, U, Sigma, Timer(*timer), relax, ColdRuns(*runs), source)


def run_plan(x0, U0, U1, ref, Qk, Rm, belief, obstacles, u_lo, u_hi, settings, X, U, Sigma, timer, relax, runs=None,
             source=None):
    """`plan` called from Python; returns its `Result`.  ``runs``: the `ColdRuns` of the solve this
    run belongs to (default: none yet, `cold_runs`); ``source``: an int ``(1,)`` array that receives
    `plan`'s ``source`` (default: none kept).

    The named tuples cross into numba as plain tuples and are named again inside: numba types a
    plain tuple in its C dispatcher but a named tuple in Python, some microseconds a call.
    """
    runs = cold_runs(U0.shape[0]) if runs is None else runs
    source = np.zeros(1, np.int64) if source is None else source
    return _plan_of_tuples(x0, U0, U1, ref, Qk, Rm, tuple(belief), tuple(obstacles), u_lo, u_hi, tuple(settings),
                           X, U, Sigma, tuple(timer), relax, tuple(runs), source)
