"""The planning problem, the four methods of Sec. V and CILQG-CL (notes N27), and the plan a solve returns."""
import time
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy.special import ndtri

from .barrier import BARRIER, SOFT
from .belief import COV_CLOSED, COV_NONE, COV_OPEN, COV_PRIOR, Belief, covariance_along
from .chance import Obstacles, control_chance_constraint, n_state_constraints, state_constraints, tightening
from .model import NU, NX, curvature
from . import solver as _k
from .infeasible import BRAKING, ZERO, cold_runs, run_plan
from .timing import PHASE_NAMES, timer as phase_timer
from .guess import blocking_obstacle, detours, obstacle_gates, other_side, track
from .ilqr import plan_tracking_cost
from .interrupts import critical
from .refine import run_refine


@dataclass(frozen=True)
class Method:
    """A configuration of the one solver of Algorithm 1."""

    name: str
    covariance: int      # COV_CLOSED, COV_OPEN, COV_NONE or COV_PRIOR: which belief tightens the constraints
    penalty: int         # BARRIER (hard, log barrier) or SOFT (quadratic penalty)
    tighten: bool        # False: deterministic planning, gamma = 0 (CILQR)
    label: str = ""
    recover: bool = False  # an infeasible plan is recovered within the least relaxation (notes N30)
    clamp: bool = False    # its motion is the mean under the truth's non-reversing clamp (notes N30)


METHODS = {
    "cilqg": Method("cilqg", COV_CLOSED, BARRIER, True, "CILQG"),
    "cilqr": Method("cilqr", COV_NONE, BARRIER, False, "CILQR"),
    "gbsp": Method("gbsp", COV_CLOSED, SOFT, True, "GBSP"),
    "open-cilqg": Method("open-cilqg", COV_OPEN, BARRIER, True, "Open CILQG"),
    "cilqg-cl": Method("cilqg-cl", COV_PRIOR, BARRIER, True, "CILQG-CL", recover=True, clamp=True),
}


def get_method(name):
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r} (choose from {', '.join(METHODS)})") from None


@lru_cache(maxsize=64)
def inverse_normal(p):
    """``Phi^-1(p)`` (scipy's ``ndtri``, which ``scipy.stats.norm.ppf`` calls), cached: a replanning loop
    asks for the same p every step.  ``scipy.special`` rather than ``scipy.stats``: the latter takes a
    second or more to import, in every command and every worker."""
    return float(ndtri(p))


@dataclass(frozen=True)
class SolverSettings:
    """Barrier schedule and iteration limits of Algorithm 1."""

    t0: float = 30.0           # initial barrier parameter t (a cold start)
    t0_warm: float = 1000.0    # initial t from a strictly feasible warm start (a shifted, converged plan)
    mu: float = 15.0           # t <- mu t per outer iteration
    t_max: float = 1000.0      # final t: the barrier's duality gap is (number of constraints)/t
    relax_delta: float = 1e-3  # slack below which the log barrier continues as a quadratic
    soft_weight: float = 50.0  # GBSP: weight of the soft penalty w max(0, c)^2
    tol_inner: float = 1e-2    # inner loop: stop when the relative cost decrease is below this
    tol_x: float = 5e-2        # outer loop: converged when the plan moved less than this [state units]
    backoff: float = 1e-3      # extra slack on each chance constraint [its units], room for the belief's change
    speed_sensitivity: bool = True  # the tightening's first-order change with speed enters the inner loop
    refine: bool = False       # refine Algorithm 1's plan on the belief-coupled problem (cilqg.refine, notes N31)
    strong_phase1: bool = False  # an infeasible warm start's phase I drops t to t0/mu where t0 makes no headway (N25)
    cold_first: bool = False   # an infeasible warm start: the cold run from zero controls first, phase I if it fails
    strong_retry: bool = True  # a solve without a warm start whose plan stops before an obstacle, or passes one on
    #                            the other side from the reference: retried with phase I dropping t to t0/mu where
    #                            t0 makes no headway, from zero controls and from the reference (notes N26)
    max_outer: int = 12
    max_inner: int = 8
    max_line_search: int = 12
    rho0: float = 1e-6
    rho_max: float = 1e6


@dataclass
class Problem:
    """One planning problem: initial belief, reference, costs, noise, obstacles over the horizon."""

    x0: np.ndarray                 # (4,) belief mean
    cov0: np.ndarray               # (4, 4) belief covariance
    ref: np.ndarray                # (N+1, 4) reference states
    Q: np.ndarray                  # (N+1, 4, 4) state weights, Q[N] the terminal weight Q_f
    R: np.ndarray                  # (2, 2) control weight
    sigma_w: np.ndarray            # (2, 2) actuator noise [w_a, w_kappa]
    sigma_v: np.ndarray            # (4, 4) measurement noise m
    accel_bounds: np.ndarray       # (2,) [a_min, a_max]
    curvature_bounds: np.ndarray   # (2,) [kappa_min, kappa_max]
    dt: float
    wheelbase: float
    p: float
    polygons: list = field(default_factory=list)       # convex CCW (V, 2) arrays
    poly_margin: np.ndarray = field(default_factory=lambda: np.zeros(0))
    mov_mean: np.ndarray = None    # (M, N+1, 2) predicted obstacle positions
    mov_cov: np.ndarray = None     # (M, N+1, 2, 2) their covariances
    mov_margin: np.ndarray = field(default_factory=lambda: np.zeros(0))
    meas_floor: float = 1e-6
    settings: SolverSettings = field(default_factory=SolverSettings)

    def __post_init__(self):
        _check(self)
        N = self.horizon
        if self.mov_mean is None:
            self.mov_mean = np.zeros((0, N + 1, 2))
            self.mov_cov = np.zeros((0, N + 1, 2, 2))
        self._z = inverse_normal(float(self.p))
        vmax = max([len(p) for p in self.polygons], default=3)
        self._verts = np.zeros((len(self.polygons), vmax, 2))
        self._nv = np.zeros(len(self.polygons), dtype=np.int64)
        for i, poly in enumerate(self.polygons):
            self._verts[i, :len(poly)] = poly
            self._nv[i] = len(poly)

    @property
    def horizon(self):
        return self.ref.shape[0] - 1

    @property
    def z(self):
        """``Phi^-1(p)``, the tightening factor of `eq:calculate-gamma`."""
        return self._z

    def obstacle_arrays(self):
        """The obstacles as the kernels take them, a `chance.Obstacles`."""
        return Obstacles(self._verts, self._nv, np.ascontiguousarray(self.poly_margin, float),
                         np.ascontiguousarray(self.mov_mean, float), np.ascontiguousarray(self.mov_cov, float),
                         np.ascontiguousarray(self.mov_margin, float))

    def constraint_names(self):
        """Names of the state constraints in the kernels' order (`chance.state_constraints`)."""
        return state_constraint_names(len(self.polygons), len(self.mov_margin))


def _check(problem):
    """Refuse, with one message naming the field, a problem no solve could mean: a chance level
    outside (0.5, 1), a step or wheelbase that is not positive, or arrays of the wrong shape.  (The
    scenario loader's limits are narrower; this guards the library's own entry.)"""
    if not 0.5 < problem.p < 1.0:
        raise ValueError(f"Problem.p = {problem.p!r}: the chance level must be in (0.5, 1)")
    for name in ("dt", "wheelbase"):
        value = getattr(problem, name)
        if not 0.0 < value < np.inf:
            raise ValueError(f"Problem.{name} = {value!r}: must be positive and finite")
    ref = np.shape(problem.ref)
    if len(ref) != 2 or ref[0] < 2 or ref[1] != NX:
        raise ValueError(f"Problem.ref has shape {ref}; expected (N+1, {NX}) with a horizon N >= 1")
    shapes = {"x0": (NX,), "cov0": (NX, NX), "Q": (ref[0], NX, NX), "R": (NU, NU), "sigma_w": (NU, NU),
              "sigma_v": (NX, NX), "accel_bounds": (2,), "curvature_bounds": (2,)}
    for name, shape in shapes.items():
        if np.shape(getattr(problem, name)) != shape:
            raise ValueError(f"Problem.{name} has shape {np.shape(getattr(problem, name))}; expected {shape}")


# Names of the control constraints in the kernels' order (`ilqr.control_bound_values`) and of the
# columns of `control_margins`.
CONTROL_CONSTRAINT_NAMES = ("accel_max", "accel_min", "curvature_max", "curvature_min")


def state_constraint_names(n_polygons, n_moving):
    """Names of the state constraints in the kernels' order and in the order of every margins array:
    ``obstacle<i>`` per polygon, ``moving<j>`` per moving obstacle, then the (hard) ``speed`` bound."""
    return [f"obstacle{i}" for i in range(n_polygons)] + [f"moving{j}" for j in range(n_moving)] + ["speed"]


@dataclass
class Plan:
    """What a solve returns."""

    method: str
    states: np.ndarray        # (N+1, 4)
    controls: np.ndarray      # (N, 2)
    cov: np.ndarray           # (N+1, 4, 4): the method's own belief covariance along the plan
    status: str
    solve_ms: float
    outer_iterations: int
    inner_iterations: int
    cost: float               # tracking cost eq:test_cost_function of the plan (notes N16), no constraint terms
    max_constraint: float     # largest linearized, tightened constraint value the solver saw
    barrier_t: float = 0.0    # the barrier parameter t of the last inner loop
    backoffs: int = 0         # outer iterations that backed off towards the last feasible plan
    final_backoff: bool = False  # the returned plan is such a back-off (not the last inner loop's output)
    profile: dict = None      # phase -> seconds, when solved with profile=True
    blocked_by: str = ""      # the obstacle (``obstacle<i>``) the plan does not get past (`guess.blocking_obstacle`)
    starts: int = 1           # the starts Algorithm 1 ran from (more: the detours of N26, the cold starts of N29)
    barrier_cost: float = 0.0  # the constraint part of the last inner loop's objective (barrier at barrier_t,
                               # GBSP: soft penalty); cost + barrier_cost is the objective it minimized
    relaxation: float = 0.0   # status ``recovered``: the largest slack of its relaxed constraints [m] (notes N30)
    relaxed_steps: int = 0    # and the last step with a relaxed constraint
    refine_iterations: int = 0  # outer iterations of the belief-coupled refinement (0: not refined, notes N31)
    not_refined: str = ""     # with SolverSettings.refine: why the plan was not refined (`not_refinable`), "" if it was
    start: str = ""           # the start the plan comes from (`PLAN_STARTS`): Algorithm 1's, before any recovery (N30)

    @property
    def blocked(self):
        """The plan stops before it gets past an obstacle (its status alone would not say so)."""
        return bool(self.blocked_by)


def shift(controls):
    """Warm start for the next receding-horizon step: drop ``u_0``, repeat the last control."""
    return np.concatenate([controls[1:], controls[-1:]], axis=0)


def shift_states(states, dt):
    """The states a shifted plan follows (`solve(warm_states=...)`): drop ``x_0``, extend the last
    state by one step at its speed and heading."""
    last = states[-1].copy()
    last[0] += dt * last[2] * np.cos(last[3])
    last[1] += dt * last[2] * np.sin(last[3])
    return np.concatenate([states[1:], last[None]], axis=0)


def kernel_settings(problem, method, warm=False):
    """The `solver.Settings` of ``problem`` solved with ``method``; ``warm``: from a warm start."""
    return _settings(*_settings_key(problem), method, bool(warm))


def motion_clamp(problem, method):
    """The kernels' ``clamp`` (`solver.Settings.clamp`) for ``method`` on ``problem``: the actuator's
    acceleration std ``sigma_a`` for a method whose motion is that under the truth's clamp (CILQG-CL,
    notes N30), else 0."""
    return kernel_settings(problem, method).clamp


def _settings_key(problem):
    """What of ``problem`` its kernel settings depend on, by value (the cache key of `_settings`)."""
    return (problem.settings, float(problem.dt), float(problem.wheelbase), float(problem.z), float(problem.meas_floor),
            float(np.sqrt(problem.sigma_w[0, 0])))


@lru_cache(maxsize=64)
def _settings_by_start(s, dt, wheelbase, z, meas_floor, accel_std, method, warm):
    """`solve`'s kernel settings, ``{from a warm start?: Settings}``, for ``warm`` and the cold starts (one
    look-up a solve)."""
    return {w: _settings(s, dt, wheelbase, z, meas_floor, accel_std, method, w) for w in {warm, False}}


@lru_cache(maxsize=64)
def _settings(s, dt, wheelbase, z, meas_floor, accel_std, method, warm):
    """`kernel_settings` by value: a campaign's problems share a few (`solve` asks through `_settings_by_start`)."""
    tighten = method.tighten
    return _k.Settings(
        dt=dt, wheelbase=wheelbase, clamp=accel_std if method.clamp else 0.0, z=z if tighten else 0.0,
        t0=float(s.t0), t0_feasible=float(s.t0_warm if warm else s.t0),
        t_strong=float(s.t0 / s.mu if warm and s.strong_phase1 else s.t0), t_strong_cold=float(s.t0),  # notes N25
        mu=float(s.mu), t_max=float(s.t_max),
        delta=float(s.relax_delta), weight=float(s.soft_weight), tol_inner=float(s.tol_inner),
        tol_x=float(s.tol_x), rho0=float(s.rho0), rho_max=float(s.rho_max), meas_floor=meas_floor,
        backoff=float(s.backoff) if tighten else 0.0, speed_sensitivity=1.0 if s.speed_sensitivity else 0.0,
        max_outer=int(s.max_outer), max_inner=int(s.max_inner), max_line_search=int(s.max_line_search),
        cov_mode=int(method.covariance), penalty=int(method.penalty), recover=int(method.recover),
        cold_first=int(warm and s.cold_first))


def kernel_belief(problem):
    """The `belief.Belief` of ``problem``."""
    return Belief(np.ascontiguousarray(problem.cov0, float), np.ascontiguousarray(problem.sigma_w, float),
                  np.ascontiguousarray(problem.sigma_v, float))


def control_bounds(problem, method):
    """Tightened ``(u_lo, u_hi)`` of the method (ControlChanceConstraint, notes N11), new arrays."""
    a, k, w = problem.accel_bounds, problem.curvature_bounds, problem.sigma_w
    lo, hi = _control_bounds(float(a[0]), float(a[1]), float(k[0]), float(k[1]), float(w[0, 0]), float(w[1, 1]),
                             problem.z if method.tighten else 0.0, float(problem.wheelbase))
    return lo.copy(), hi.copy()


@lru_cache(maxsize=64)
def _control_bounds(a_min, a_max, k_min, k_max, var_a, var_k, z, wheelbase):
    """`control_bounds` by value (a replanning loop asks for the same ones at every step); only the
    diagonal of ``Sigma_w`` enters."""
    return control_chance_constraint((a_min, a_max), (k_min, k_max), np.diag([var_a, var_k]), z, wheelbase)


_NO_START = np.zeros((0, NU))  # `infeasible.plan` without a second warm start
_TIMER_OFF = phase_timer(False)  # the kernels neither read nor write a timer that is off: one for every solve

#: Where a plan comes from (`Plan.start`): the warm start (the previous plan shifted, or followed from
#: the new mean), zero controls, the braking sequence (notes N20), or a detour (N26).
PLAN_STARTS = ("warm", "cold", "braking", "detour")
_FROM_COLD_RUN = {ZERO: "cold", BRAKING: "braking"}


def cold_starts(problem, method, u_lo, u_hi, detour=True):
    """The cold starts of ``problem`` as `solve` runs them, ``(U0, U1, warm, name)`` each: zero controls, then
    (``detour``) the detours around any static obstacle the zero-control rollout runs into (`guess.detours`)."""
    N = problem.horizon
    z = problem.z if method.tighten else 0.0
    found = detours(problem, u_lo, u_hi, z, method.covariance, motion_clamp(problem, method)) if detour else []
    return [(U, _NO_START, False, "cold" if j == 0 else "detour") for j, U in enumerate([np.zeros((N, NU))] + found)]


@critical  # a signal during the solve is handled when it returns (numba's dispatch must not raise)
def solve(problem, method="cilqg", warm_start=None, profile=False, warm_states=None, detour=True):
    """Plan from ``problem``'s initial belief with ``method``; never raises on a hard instance.

    ``warm_start`` is an ``(N, 2)`` control sequence (e.g. ``shift(previous.controls)``); the
    default starts from zero controls.  With ``warm_states`` (``(N+1, 4)``, e.g.
    ``shift_states(previous.states)``) the warm start follows those states from the new belief
    mean in closed loop (`guess.track`, notes N25), and that is the start if it is strictly
    feasible or less violating than ``warm_start`` applied open loop.  A cold start whose zero-control rollout and reference run into
    a static obstacle's margin also tries the detours around it (``detour``, `guess.detours`, notes
    N26) and keeps the best plan: one that gets past the obstacles, converged,
    feasible, then of least tracking cost; its iterations and time are those of all the starts (a cold
    run that several starts need is made once, `infeasible.ColdRuns`).
    A warm start that ends at ``max_iterations``, or whose plan does not get past an obstacle, is
    compared in the same way with the cold starts (notes N29): a shifted plan can sit in a slow
    basin (a crawl after phase I or a braking fallback) that the outer loop leaves only a little
    per iteration, or not at all.  A solve without a warm start whose plan does not get past, or
    passes an obstacle on the other side from the reference, is retried with a stronger phase I
    (`strong_retry`, ``SolverSettings.strong_retry``).
    The returned plan always holds controls; its ``status`` says whether the solver converged,
    ``blocked_by`` whether it stopped before it got past an obstacle, and ``start`` which start it
    comes from (a warm solve's ``cold`` or ``braking``: its warm start was replaced).
    """
    m = get_method(method) if isinstance(method, str) else method
    N = problem.horizon
    u_lo, u_hi = control_bounds(problem, m)
    timer = phase_timer(True) if profile else _TIMER_OFF
    t0 = time.perf_counter()
    x0 = np.ascontiguousarray(problem.x0, float)
    warm = warm_start is not None
    settings = _settings_by_start(*_settings_key(problem), m, warm)
    if warm:
        U0, U1 = np.ascontiguousarray(warm_start, dtype=float), _NO_START
        if warm_states is not None:
            U1 = track(x0, np.ascontiguousarray(warm_states, float), U0, u_lo, u_hi, float(problem.dt),
                       float(problem.wheelbase), settings[True].clamp, np.empty((N + 1, NX)), np.empty((N, NU)))[1]
        starts = [(U0, U1, True, "warm")]
    else:
        starts = cold_starts(problem, m, u_lo, u_hi, detour)
    common = (np.ascontiguousarray(problem.ref, float), np.ascontiguousarray(problem.Q, float),
              np.ascontiguousarray(problem.R, float), kernel_belief(problem), problem.obstacle_arrays(), u_lo, u_hi)
    # whether a plan gets past the obstacles decides between starts (also between a cold solve's retries, N26)
    compared = warm or len(starts) > 1 or problem.settings.strong_retry
    gates = obstacle_gates(problem)
    nc = n_state_constraints.py_func(common[4])  # the kernel's own count, without a call into numba
    cold = cold_runs(N)  # the cold runs its starts share (notes N29)

    def attempt(U_start, U_alt, from_warm, name, kernel=None, shared=cold):
        """One run of Algorithm 1 from the start ``name`` (with ``settings[from_warm]``, or ``kernel``):
        ``(key, result, X, U, Sigma, blocked, relax, start)``, the least key the best; ``start``: where
        its plan comes from (`PLAN_STARTS`); ``shared``: the cold runs it shares."""
        X, U, Sigma = np.empty((N + 1, NX)), np.empty((N, NU)), np.empty((N + 1, NX, NX))
        relax, source = np.empty((N + 1, nc)), np.empty(1, np.int64)
        r = run_plan(x0, U_start, U_alt, *common, settings[from_warm] if kernel is None else kernel, X, U, Sigma,
                     timer, relax, runs=shared, source=source)
        blocked = blocking_obstacle(problem, X, gates) if compared else None
        return _start_key(r, blocked), r, X, U, Sigma, blocked, relax, _FROM_COLD_RUN.get(int(source[0]), name)

    runs = [attempt(*start) for start in starts]
    if warm and (runs[0][1].status == _k.STATUS_MAX_ITER or runs[0][5] is not None):
        runs += [attempt(*start) for start in cold_starts(problem, m, u_lo, u_hi, detour)]  # notes N29
    if not warm and problem.settings.strong_retry:
        runs = strong_retry(problem, runs, gates, attempt, settings[False], u_lo, u_hi)  # notes N26
    _, r, X, U, Sigma, blocked, relax, start = min(runs, key=lambda run: run[0])
    relaxation = float(relax.max(initial=0.0)) if r.status == _k.STATUS_RECOVERED else 0.0  # else zeros
    relaxed_steps = int(np.flatnonzero(relax.max(axis=1) > 0.0)[-1]) if relaxation > 0.0 else 0
    outer = sum(run[1].outer_iterations for run in runs)
    inner = sum(run[1].inner_iterations for run in runs)
    cost, barrier_cost, max_c, refined = r.cost, r.barrier_cost, r.max_constraint, 0
    not_refined = not_refinable(m, r.max_constraint, relaxation) if problem.settings.refine else ""
    if problem.settings.refine and not not_refined:
        refined, more = run_refine(x0, X, U, Sigma, *common, settings[False])   # notes N31
        inner += more
        cost = plan_tracking_cost(X, U, *common[:3])
        c = np.concatenate([state_margins(problem, X, Sigma, tighten=m.tighten)[1:].ravel(),
                            (U - u_hi).ravel(), (u_lo - U).ravel()])
        max_c, barrier_cost = float(c.max()), float(-np.log(-c).sum() / problem.settings.t_max)
    solve_ms = 1e3 * (time.perf_counter() - t0)
    if not compared:  # a report on the plan, not part of the solve
        blocked = blocking_obstacle(problem, X, gates)
    prof_dict = None
    if profile:
        prof_dict = {name: float(timer.seconds[i]) for i, name in enumerate(PHASE_NAMES)}
    return Plan(method=m.name, states=X, controls=U, cov=Sigma, status=_k.STATUS_NAMES[r.status],
                solve_ms=solve_ms, outer_iterations=outer, inner_iterations=inner, cost=cost,
                barrier_cost=barrier_cost, max_constraint=max_c, barrier_t=r.barrier_t,
                backoffs=r.backoffs, final_backoff=r.final_backoff, profile=prof_dict,
                blocked_by="" if blocked is None else f"obstacle{blocked}", starts=len(runs),
                relaxation=relaxation, relaxed_steps=relaxed_steps,
                refine_iterations=int(refined), not_refined=not_refined, start=start)


def _start_key(result, blocked, discarded=False):
    """`solve`'s order of the plans of its starts (notes N26), least first: getting past the obstacles,
    converged, feasible, not recovered, then least tracking cost (a ``discarded`` plan last of all)."""
    return (discarded, blocked is not None, result.status != _k.STATUS_CONVERGED, not result.max_constraint < 0.0,
            result.status != _k.STATUS_RECOVERED, result.cost)


def strong_retry(problem, runs, gates, attempt, cold, u_lo, u_hi):
    """Notes N26: a solve without a warm start whose plan (the best of its ``runs``, `solve`'s attempts)
    stops before an obstacle that the reference passes, or passes one on the other side from the
    reference (`guess.other_side`: a start heading away from the reference), may have met a phase I
    that stalled in front of the obstacle, or never had a start on the reference's side.  Two more
    attempts, whose phase I drops ``t`` to ``t0/mu`` where ``t0`` makes no headway (``cold``: the solve's
    kernel settings; each with cold runs of its own), start from zero controls and from the reference
    followed by `guess.track` (a detour of no offset).  Returns ``runs`` and the retries; a retry that
    does not get past on the reference's side is kept out of the choice (its iterations and time
    count, like every start's).  (``runs`` are keyed by whether they get past: `solve`'s ``compared``.)"""
    N, best = problem.horizon, min(runs, key=lambda run: run[0])
    if best[5] is None and not other_side(problem, best[2]):
        return runs
    along = track(np.ascontiguousarray(problem.x0, float), np.ascontiguousarray(problem.ref, float),
                  np.zeros((N, NU)), u_lo, u_hi, float(problem.dt), float(problem.wheelbase), cold.clamp,
                  np.empty((N + 1, NX)), np.empty((N, NU)))[1]
    t = cold.t0 / cold.mu
    strong = cold._replace(t_strong=t, t_strong_cold=t)
    retries = [attempt(U, _NO_START, False, name, strong, cold_runs(N))
               for U, name in ((np.zeros((N, NU)), "cold"), (along, "detour"))]
    return runs + [(_start_key(r, blocked, blocked is not None or bool(other_side(problem, X))), r, X, U, Sigma,
                    blocked, relax, start) for _, r, X, U, Sigma, blocked, relax, start in retries]


def not_refinable(method, max_constraint, relaxation):
    """Why Algorithm 1's plan is not refined on the belief-coupled problem (notes N31), "" if it is: the
    refinement keeps hard, strictly feasible constraints, so not a method's soft ones (GBSP) nor a plan
    that misses its tightened constraints (``max_constraint >= 0``, or one recovered within a relaxation)."""
    if method.penalty != BARRIER:
        return f"{method.name}'s constraints are soft penalties"
    if not max_constraint < 0.0 or relaxation:
        return "the plan does not meet its tightened constraints"
    return ""


def closed_loop_covariance(problem, states, controls):
    """Algorithm 2 (closed loop) along any plan: the belief the vehicle would actually have."""
    return covariance_along(problem, states, controls, COV_CLOSED)


def state_margins(problem, states, cov, tighten=True):
    """``g_i(x_k) + Phi^-1(p) sqrt(dg_i Sigma_k dg_i^T)`` for every step and state constraint.

    ``(N+1, nc)``; ``<= 0`` where the chance constraint holds as planned.  Row 0 is the given
    initial belief.  The speed bound is a hard bound and is not tightened.
    """
    obstacles = problem.obstacle_arrays()
    nc = n_state_constraints(obstacles)
    g, dg = np.empty(nc), np.empty((nc, NX))
    extra, tight = np.empty((nc, 2, 2)), np.empty(nc, dtype=bool)
    z = problem.z if tighten else 0.0
    out = np.empty((states.shape[0], nc))
    for k in range(states.shape[0]):
        x = np.ascontiguousarray(states[k], float)
        state_constraints(x, k, obstacles, g, dg, extra, tight)
        for i in range(nc):
            out[k, i] = g[i] + (tightening(dg[i], np.ascontiguousarray(cov[k]), extra[i], z) if tight[i] else 0.0)
    return out


def control_margins(problem, controls, tighten=True):
    """``g_j(u_k) + Phi^-1(p) sqrt(Sigma_w,jj)`` for the acceleration and curvature bounds, ``(N, 4)``,
    the columns in the order of `CONTROL_CONSTRAINT_NAMES`.

    The bounds hold on the applied ``a + w_a`` and ``kappa(delta) + w_kappa`` (notes N11), so the
    curvature margins are in curvature units.
    """
    z = problem.z if tighten else 0.0
    ga, gk = z * np.sqrt(problem.sigma_w[0, 0]), z * np.sqrt(problem.sigma_w[1, 1])
    a = controls[:, 0]
    kappa = np.array([curvature(d, problem.wheelbase) for d in controls[:, 1]])
    (amin, amax), (kmin, kmax) = problem.accel_bounds, problem.curvature_bounds
    return np.column_stack([a - amax + ga, amin - a + ga, kappa - kmax + gk, kmin - kappa + gk])


def plan_margins(problem, plan):
    """``(chance_margin, control_margin)`` of a plan, the same way for every method.

    chance_margin: max over k = 1..N and the obstacle constraints of ``g + Phi^-1(p) sqrt(dg Sigma dg^T)``
    with the closed-loop belief covariance (Algorithm 2) along the plan; control_margin: the same for
    the control chance constraints.  ``<= 0`` means the constraints hold as planned.
    """
    cov = closed_loop_covariance(problem, plan.states, plan.controls)
    sm = state_margins(problem, plan.states, cov)[1:, :-1]  # drop step 0 and the (hard) speed bound
    chance = float(sm.max()) if sm.size else float("-inf")
    return chance, float(control_margins(problem, plan.controls).max())
