"""Plain data objects that flow from an episode to the store, the statistics and the recorders."""
from dataclasses import dataclass, field

import numpy as np

EPISODE_OK = "ok"
EPISODE_ERROR = "error"


@dataclass
class StepRecord:
    """One closed-loop step ``k``: the state of the world before the control is applied, and the plan.

    Margins follow the planner's sign: positive means violated.  ``state_margins[i]`` is
    ``g_i(x_true)`` of state constraint ``i`` (the planner's order: static obstacles, moving
    obstacles; the speed bound is left out); ``control_margins`` the four box bounds on the
    applied (noisy) ``a + w_a`` and ``kappa + w_kappa``.
    """

    k: int
    t: float
    true_state: np.ndarray        # (4,)
    estimate: np.ndarray          # (4,) EKF mean
    cov: np.ndarray               # (4, 4) EKF covariance
    control: np.ndarray           # (2,) commanded [a, delta]
    applied: np.ndarray           # (2,) applied [a + w_a, kappa(delta) + w_kappa]
    status: str                   # planner status ("converged", ..., "fallback")
    solve_ms: float
    outer_iterations: int
    inner_iterations: int
    state_margins: np.ndarray     # (n_state,)
    control_margins: np.ndarray   # (4,)
    collision: bool
    nees: float
    fallback: bool
    plan_states: np.ndarray = None     # (N+1, 4) planned mean trajectory
    plan_cov: np.ndarray = None        # (N+1, 4, 4) planner's belief covariance along it
    obstacle_true: np.ndarray = None   # (M, 2) true moving-obstacle positions
    obstacle_mean: np.ndarray = None   # (M, N+1, 2) their predicted means given to the planner
    obstacle_cov: np.ndarray = None    # (M, N+1, 2, 2) and covariances
    blocked_by: str = ""               # the obstacle the plan does not get past (`cilqg.problem.Plan.blocked_by`)
    relaxation: float = 0.0            # status "recovered": its relaxation's largest slack [m] (`Plan.relaxation`)
    start: str = ""                    # the start its plan comes from (`cilqg.problem.Plan.start`), "" in a fallback


@dataclass
class EpisodeResult:
    method: str
    index: int
    status: str = EPISODE_OK
    error: str = ""
    steps: list = field(default_factory=list)
    state_names: tuple = ()
    elapsed_s: float = 0.0

    @property
    def any_violation(self):
        return any(bool(np.any(s.state_margins > 0.0)) for s in self.steps)

    @property
    def any_collision(self):
        return any(s.collision for s in self.steps)

    @property
    def any_control_violation(self):
        return any(bool(np.any(s.control_margins > 0.0)) for s in self.steps)
