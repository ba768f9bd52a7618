"""The stochastic truth an episode runs against: vehicle, moving obstacles, sensor.

Randomness comes only from `numpy.random.Generator` streams, one per noise source, spawned from
``SeedSequence(root_seed)`` by a key derived from the episode index alone (`episode_streams`).
The method is not part of the key, so every method meets the same noise in the same episode
(common random numbers).

Moving obstacles.  The planner is told that obstacle ``j`` is at ``N(nominal_j(t + tau) + o_j,
cov0_j + tau cov_rate_j)`` ``tau`` seconds ahead, where ``o_j`` is the observed deviation from its
nominal path.  The truth realizes exactly that: the deviation ``e_j`` starts at ``N(0, cov0)`` and
is a random walk with increments ``N(0, cov_rate dt)``; each step the planner observes
``o_j = e_j + n`` with ``n ~ N(0, cov0)``.  So, given the observation, the future deviation is
``N(o_j, cov0 + tau cov_rate)`` (flat prior), the prediction the planner uses.
"""
from dataclasses import dataclass

import numpy as np

from cilqg.chance import control_chance_constraint
from cilqg.geometry import oriented_box, polygon_signed_distance, polygons_overlap
from cilqg.model import curvature, measure, step

STREAMS = ("initial", "actuator", "sensor", "obstacle")


def gaussian(rng, cov):
    """One draw of ``N(0, cov)`` for a PSD ``cov``: standard normals through a cached square root."""
    key = cov.tobytes()
    root = _ROOTS.get(key)
    if root is None:
        vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
        root = _ROOTS[key] = vecs * np.sqrt(np.clip(vals, 0.0, None))
    return root @ rng.standard_normal(cov.shape[0])


_ROOTS = {}


def episode_streams(root_seed, index):
    """One Generator per noise source for episode ``index``, independent of workers and methods."""
    seq = np.random.SeedSequence(int(root_seed), spawn_key=(int(index),))
    return dict(zip(STREAMS, (np.random.default_rng(s) for s in seq.spawn(len(STREAMS)))))


@dataclass
class World:
    """True state of the vehicle and of the moving obstacles' deviations at time ``t``."""

    t: float
    x: np.ndarray          # (4,) true vehicle state
    deviation: np.ndarray  # (M, 2) moving obstacles' deviation from their nominal paths


def initial_world(scenario, streams):
    x = scenario.initial_mean + gaussian(streams["initial"], scenario.initial_cov)
    x[2] = max(x[2], 0.0)
    dev = np.array([gaussian(streams["obstacle"], ob.cov0) for ob in scenario.moving_obstacles]).reshape(-1, 2)
    return World(0.0, x, dev)


def observe_obstacles(scenario, world, streams):
    """Observed deviations ``(M, 2)`` of the moving obstacles (perception noise ``cov0``)."""
    rng = streams["obstacle"]
    return np.array([world.deviation[j] + gaussian(rng, ob.cov0)
                     for j, ob in enumerate(scenario.moving_obstacles)]).reshape(-1, 2)


def non_reversing(accel, speed, dt):
    """The acceleration actually achieved: the vehicle brakes to a standstill at most, never reverses."""
    return max(accel, -max(speed, 0.0) / dt)


def command_bounds(scenario):
    """``(lo, hi)`` of the command ``u = [a, delta]`` the vehicle can be given: the control bounds
    untightened (`cilqg.chance.control_chance_constraint` at ``z = 0``; the steering angle's are the
    angles of ``curvature_bounds``)."""
    return control_chance_constraint(scenario.accel_bounds, scenario.curvature_bounds, np.zeros((2, 2)), 0.0,
                                     scenario.wheelbase)


def command(scenario, u, bounds=None):
    """The command the vehicle is given for the planner's control ``u = [a, delta]``: each input
    limited to its `command_bounds` (``bounds``, if already at hand).  A plan the planner could not
    make feasible may ask for more than the vehicle can be commanded; within the bounds the command
    is ``u`` itself, bit for bit.  The actuator noise then acts on the command (`advance`), so the
    applied input can still leave them."""
    lo, hi = command_bounds(scenario) if bounds is None else bounds
    return np.minimum(np.maximum(u, lo), hi)


def advance(scenario, world, u, streams):
    """Apply ``u`` with sampled actuator noise for one step; returns the new world and the applied input.

    The applied input is ``[a + w_a, kappa(delta) + w_kappa]``.  The vehicle never reverses: the
    acceleration is limited so that the speed ends the step at zero at the lowest.
    """
    w = gaussian(streams["actuator"], scenario.actuator_cov)
    a_eff = non_reversing(u[0] + w[0], world.x[2], scenario.dt)
    w = np.array([a_eff - u[0], w[1]])
    x = step(world.x, u, w, dt=scenario.dt, wheelbase=scenario.wheelbase)
    x[2] = max(x[2], 0.0)
    rng = streams["obstacle"]
    dev = np.array([world.deviation[j] + gaussian(rng, scenario.dt * ob.cov_rate)
                    for j, ob in enumerate(scenario.moving_obstacles)]).reshape(-1, 2)
    applied = np.array([a_eff, curvature(u[1], scenario.wheelbase) + w[1]])
    return World(world.t + scenario.dt, x, dev), applied


def sense(scenario, world, streams):
    """Measurement ``y = h(x, m) = x + v m``, ``m ~ N(0, Sigma_v)`` (notes N2)."""
    m = gaussian(streams["sensor"], scenario.measurement_cov)
    return measure(world.x, m)


def obstacle_positions(scenario, world):
    """True positions ``(M, 2)`` and headings of the moving obstacles."""
    pos, head = [], []
    for j, ob in enumerate(scenario.moving_obstacles):
        p, h = ob.nominal([world.t])
        pos.append(p[0] + world.deviation[j])
        head.append(h[0])
    return np.array(pos).reshape(-1, 2), np.array(head)


def true_margins(scenario, world, positions):
    """``g_i(x_true)`` of every state chance constraint (positive = violated), in the planner's order."""
    x = world.x
    grad = np.empty(2)
    out = [ob.margin - polygon_signed_distance(x[0], x[1], ob.vertices, len(ob.vertices), grad)
           for ob in scenario.obstacles]
    pos, _ = positions
    out += [ob.margin - float(np.hypot(*(x[:2] - pos[j]))) for j, ob in enumerate(scenario.moving_obstacles)]
    return np.array(out)


def control_margins(scenario, applied):
    """The four box bounds on the applied ``[a + w_a, kappa + w_kappa]`` (positive = violated)."""
    (amin, amax), (kmin, kmax) = scenario.accel_bounds, scenario.curvature_bounds
    a, k = applied
    return np.array([a - amax, amin - a, k - kmax, kmin - k])


def collision(scenario, world, margins, positions):
    """True if the vehicle's footprint at its true pose overlaps an obstacle's footprint.

    ``margins``/``positions`` are this step's `true_margins` and `obstacle_positions`: an obstacle
    farther from the reference point than the footprints' circumradii cannot touch it, and only
    the near ones get the separating-axis test.
    """
    x = world.x
    ego_r = 0.5 * np.hypot(scenario.vehicle_length, scenario.vehicle_width)
    ego = None
    for i, ob in enumerate(scenario.obstacles):
        if ob.margin - margins[i] > ego_r:      # signed distance beyond the ego's circumradius
            continue
        ego = oriented_box(x[0], x[1], x[3], scenario.vehicle_length, scenario.vehicle_width) if ego is None else ego
        if polygons_overlap(ego, ob.vertices):
            return True
    pos, head = positions
    n = len(scenario.obstacles)
    for j, ob in enumerate(scenario.moving_obstacles):
        if ob.margin - margins[n + j] > ego_r + 0.5 * np.hypot(ob.length, ob.width):
            continue
        ego = oriented_box(x[0], x[1], x[3], scenario.vehicle_length, scenario.vehicle_width) if ego is None else ego
        if polygons_overlap(ego, oriented_box(pos[j, 0], pos[j, 1], head[j], ob.length, ob.width)):
            return True
    return False
