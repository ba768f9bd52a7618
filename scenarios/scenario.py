"""A scenario: everything a planning problem and a closed-loop episode need, as plain data.

The loader (``scenarios.loader``) builds a validated `Scenario` from a TOML file; `Scenario.problem`
turns it, with a belief and a time, into the planner's `cilqg.problem.Problem`.
"""
from dataclasses import dataclass, field, replace
from functools import cached_property
from types import SimpleNamespace

import numpy as np

from cilqg.jit import njit
from cilqg.problem import Problem, SolverSettings
from cilqg.reference import Path


@njit
def _weights(h, q_lon, q_lat, q_speed, q_heading, terminal_scale, Q):
    """`Scenario.weights` into ``Q (N+1, 4, 4)``, one kernel call (numpy's operations, in their order)."""
    Q[:] = 0.0
    for k in range(h.shape[0]):
        ch, sh = np.cos(h[k]), np.sin(h[k])
        Q[k, 0, 0] = q_lon * (ch * ch) + q_lat * (sh * sh)
        Q[k, 1, 1] = q_lon * (sh * sh) + q_lat * (ch * ch)
        Q[k, 0, 1] = Q[k, 1, 0] = (q_lon - q_lat) * ch * sh
        Q[k, 2, 2] = q_speed
        Q[k, 3, 3] = q_heading
    last = h.shape[0] - 1
    for a in range(4):
        for b in range(4):
            Q[last, a, b] *= terminal_scale


@dataclass(frozen=True)
class Cost:
    """Weights of `eq:test_cost_function`; position weights act along and across the reference."""

    q_lon: float = 0.0
    q_lat: float = 1.0
    q_speed: float = 1.0
    q_heading: float = 1.0
    r_accel: float = 1.0
    r_steer: float = 10.0
    terminal_scale: float = 2.0


@dataclass(frozen=True)
class StaticObstacle:
    vertices: np.ndarray  # (V, 2) convex, counter-clockwise
    margin: float         # eta: safety margin around it [m]


@dataclass(frozen=True)
class MovingObstacle:
    """An obstacle whose predicted position is ``N(mean_k, Sigma_k)``.

    Mean: the point at arclength ``start + speed * t`` along ``path``.  Covariance after ``tau``
    seconds of prediction: ``cov0 + tau * cov_rate`` (``cov0`` is the perception uncertainty of the
    current position, ``cov_rate`` the diffusion of its deviation from the mean path).
    """

    path: Path
    speed: float
    start: float
    cov0: np.ndarray
    cov_rate: np.ndarray
    margin: float
    length: float = 4.5
    width: float = 1.8

    def nominal(self, times):
        """Mean positions ``(len(times), 2)`` and headings of the obstacle's own path."""
        return self.path.sample(self.start + self.speed * np.asarray(times, dtype=float))


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    p: float
    horizon: int
    dt: float
    wheelbase: float
    vehicle_length: float
    vehicle_width: float
    actuator_cov: np.ndarray        # (2, 2) Sigma_w over [w_a, w_kappa]
    measurement_cov: np.ndarray     # (4, 4) Sigma_v
    measurement_floor: float
    initial_mean: np.ndarray        # (4,)
    initial_cov: np.ndarray         # (4, 4)
    reference: Path
    ref_speed: float
    accel_bounds: np.ndarray        # (2,)
    curvature_bounds: np.ndarray    # (2,)
    cost: Cost = field(default_factory=Cost)
    solver: SolverSettings = field(default_factory=SolverSettings)
    obstacles: tuple = ()           # StaticObstacle, ...
    moving_obstacles: tuple = ()    # MovingObstacle, ...
    episode_steps: int = 60
    stop_distance: float = float("inf")  # an episode ends once the ego has travelled this far along the reference
    source: str = ""                # file the scenario came from
    text: str = ""                  # that file's contents (stored with campaign results)

    # ------------------------------------------------------------------ planner inputs
    def reference_states(self, s0):
        """Reference ``(N+1, 4)``: the path point ``ref_speed * k * dt`` ahead of arclength ``s0``."""
        pos, heading = self.reference.sample(s0 + self._fixed.ahead)
        ref = np.empty((self.horizon + 1, 4))
        ref[:, :2] = pos
        ref[:, 2] = self.ref_speed
        ref[:, 3] = heading
        return ref

    def weights(self, ref):
        """``Q_k`` ``(N+1, 4, 4)``: ``q_lon``/``q_lat`` along/across the reference heading; ``Q_N`` scaled."""
        c = self.cost
        Q = np.empty((ref.shape[0], 4, 4))
        _weights(np.ascontiguousarray(ref[:, 3], dtype=float), float(c.q_lon), float(c.q_lat), float(c.q_speed),
                 float(c.q_heading), float(c.terminal_scale), Q)
        return Q

    def obstacle_prediction(self, t, offsets=None):
        """Predicted means ``(M, N+1, 2)`` and covariances ``(M, N+1, 2, 2)`` of the moving obstacles.

        ``offsets (M, 2)``: the observed deviation of each obstacle from its mean path at time ``t``
        (``None``: the unconditional prediction from ``t = 0``, whose covariance has grown since).
        """
        mean = np.zeros((len(self.moving_obstacles), self.horizon + 1, 2))
        tau = self._fixed.tau
        for j, ob in enumerate(self.moving_obstacles):
            pos, _ = ob.nominal(t + tau)
            mean[j] = pos if offsets is None else pos + offsets[j]
        if offsets is not None:  # the prediction from an observation: the same at every t
            return mean, self._fixed.observed_cov.copy()
        return mean, self._predicted_cov(tau + t)

    def _predicted_cov(self, elapsed):
        """Covariances ``(M, N+1, 2, 2)`` of the moving obstacles ``elapsed`` seconds into their prediction."""
        cov = np.zeros((len(self.moving_obstacles), self.horizon + 1, 2, 2))
        for j, ob in enumerate(self.moving_obstacles):
            cov[j] = ob.cov0[None] + elapsed[:, None, None] * ob.cov_rate[None]
        return cov

    @cached_property
    def _fixed(self):
        """What every `problem` of this scenario shares, computed once (a replanning loop builds one a step)."""
        N = self.horizon
        tau = self.dt * np.arange(N + 1)
        return SimpleNamespace(
            tau=tau, observed_cov=self._predicted_cov(tau + 0.0), ahead=self.ref_speed * self.dt * np.arange(N + 1),
            R=np.diag([self.cost.r_accel, self.cost.r_steer]), polygons=[o.vertices for o in self.obstacles],
            poly_margin=np.array([o.margin for o in self.obstacles], dtype=float),
            mov_margin=np.array([o.margin for o in self.moving_obstacles], dtype=float))

    def refined(self):
        """This scenario with the belief-coupled refinement of every plan on (``[solver] refine = true``)."""
        return replace(self, solver=replace(self.solver, refine=True))

    def problem(self, mean=None, cov=None, t=0.0, offsets=None):
        """The planning problem from belief ``(mean, cov)`` (default: the initial belief) at time ``t``."""
        mean = self.initial_mean if mean is None else np.asarray(mean, dtype=float)
        cov = self.initial_cov if cov is None else np.asarray(cov, dtype=float)
        ref = self.reference_states(self.reference.project(mean[:2]))
        ref[:, 3] += 2 * np.pi * round(float((mean[3] - ref[0, 3]) / (2 * np.pi)))  # same turn as the belief
        mov_mean, mov_cov = self.obstacle_prediction(t, offsets)
        fixed = self._fixed
        return Problem(
            x0=mean.copy(), cov0=cov.copy(), ref=ref, Q=self.weights(ref), R=fixed.R.copy(), sigma_w=self.actuator_cov,
            sigma_v=self.measurement_cov, accel_bounds=self.accel_bounds, curvature_bounds=self.curvature_bounds,
            dt=self.dt, wheelbase=self.wheelbase, p=self.p, polygons=list(fixed.polygons),
            poly_margin=fixed.poly_margin.copy(), mov_mean=mov_mean, mov_cov=mov_cov,
            mov_margin=fixed.mov_margin.copy(), meas_floor=self.measurement_floor, settings=self.solver)
