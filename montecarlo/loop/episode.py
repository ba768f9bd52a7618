"""One closed-loop, receding-horizon episode: plan from the EKF belief, apply, simulate, measure, filter.

Step ``k`` (``k = 0 .. steps-1``):
  1. observe the moving obstacles; plan from the EKF belief ``(mean, P)`` at time ``t_k``, warm
     started from the previous plan shifted by one step (its controls, following its states in
     closed loop from the new mean: `cilqg.problem.solve` with ``warm_states``, notes N25);
  2. command ``u_k`` limited to the control bounds (`simulator.command`) and apply it with sampled
     actuator noise to the truth; move the obstacles;
  3. measure ``y_{k+1} = h(x_{k+1}, m)``; EKF predict with the command, update with ``y_{k+1}``;
  4. record step ``k+1``: the true state, the estimate, the control that led there, the true
     margins of every constraint, collision, NEES, and the planner's statistics of that solve.
The episode ends after ``scenario.episode_steps`` steps or once the vehicle has travelled
``scenario.stop_distance`` along the reference.

Planner fallback: a plan whose controls are not finite, or a planner that raises, is replaced by
the previous plan shifted by one step (or, on the first step, by full braking with straight
wheels); the step records ``fallback = True`` and status ``fallback``.  A plan the planner reports
``infeasible`` is its least-violating plan, one it reports ``recovered`` the optimum within the least
relaxation of it (CILQG-CL, notes N30); either is applied as it is (status and relaxation recorded),
its control limited to the control bounds like any other; the step records the planner's control.
"""
import time
import traceback

import numpy as np

from cilqg.problem import shift, shift_states, solve

from ..names import state_constraint_names
from ..records import EPISODE_ERROR, EpisodeResult, StepRecord
from . import simulator as sim
from .estimator import BicycleEKF, nees


def _fallback_controls(scenario, previous):
    if previous is not None:
        return shift(previous)
    U = np.zeros((scenario.horizon, 2))
    U[:, 0] = scenario.accel_bounds[0]
    return U


def run_episode(scenario, method, index, root_seed, on_step=None, keep_plans=True, streams=None):
    """Run episode ``index`` of ``method``; never raises: an exception becomes the episode's status.

    ``streams`` replaces the episode's noise generators (default `simulator.episode_streams`), e.g.
    by the shifted ones of an importance-sampled episode (`montecarlo.runs.rare`)."""
    result = EpisodeResult(method=method, index=int(index), state_names=tuple(state_constraint_names(scenario)))
    t_start = time.perf_counter()
    try:
        if streams is None:
            streams = sim.episode_streams(root_seed, index)
        _run(scenario, streams, method, result, on_step, keep_plans)
    except Exception:  # one episode's failure is recorded, never raised
        result.status = EPISODE_ERROR
        result.error = traceback.format_exc()
    result.elapsed_s = time.perf_counter() - t_start
    return result


def _run(scenario, streams, method, result, on_step, keep_plans):
    world = sim.initial_world(scenario, streams)
    ekf = BicycleEKF(scenario)
    s_start = scenario.reference.project(world.x[:2])
    previous, previous_states = None, None
    bounds = sim.command_bounds(scenario)
    for k in range(scenario.episode_steps):
        offsets = sim.observe_obstacles(scenario, world, streams)
        problem = scenario.problem(ekf.mean, ekf.P, world.t, offsets)
        fallback, plan = False, None
        try:
            plan = solve(problem, method, warm_start=None if previous is None else shift(previous),
                         warm_states=None if previous_states is None else shift_states(previous_states, problem.dt))
            controls = plan.controls
            if not np.all(np.isfinite(controls)) or plan.status == "numerical_failure":
                raise FloatingPointError(plan.status)
        except Exception:
            fallback = True
            controls = _fallback_controls(scenario, previous)
        previous, previous_states = controls, None if fallback else plan.states
        u = controls[0].copy()
        sent = sim.command(scenario, u, bounds)   # within the control bounds
        world, applied = sim.advance(scenario, world, sent, streams)
        y = sim.sense(scenario, world, streams)
        ekf.step(sent, y)
        if not np.all(np.isfinite(world.x)) or not np.all(np.isfinite(ekf.x)):
            raise FloatingPointError(f"non-finite state at step {k + 1}")
        positions = sim.obstacle_positions(scenario, world)
        margins = sim.true_margins(scenario, world, positions)
        rec = StepRecord(
            k=k + 1, t=world.t, true_state=world.x.copy(), estimate=ekf.mean, cov=ekf.P.copy(),
            control=u, applied=applied,
            status="fallback" if fallback else plan.status,
            solve_ms=plan.solve_ms if plan is not None else float("nan"),
            outer_iterations=plan.outer_iterations if plan is not None else 0,
            inner_iterations=plan.inner_iterations if plan is not None else 0,
            state_margins=margins,
            control_margins=sim.control_margins(scenario, applied),
            collision=sim.collision(scenario, world, margins, positions),
            nees=nees(world.x, ekf.mean, ekf.P), fallback=fallback,
            blocked_by="" if fallback else plan.blocked_by,
            relaxation=0.0 if fallback else plan.relaxation,
            start="" if fallback else plan.start,
        )
        if keep_plans and plan is not None:
            rec.plan_states, rec.plan_cov = plan.states, plan.cov
            rec.obstacle_true, rec.obstacle_mean, rec.obstacle_cov = positions[0], problem.mov_mean, problem.mov_cov
        result.steps.append(rec)
        if on_step is not None:
            on_step(rec)
        if scenario.reference.project(world.x[:2]) - s_start >= scenario.stop_distance:
            break
