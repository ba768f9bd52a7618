"""The range of every number in a scenario file, each with the reason for its limits.

A scenario that `scenarios.loader.load` accepts must plan.  Unbounded numbers break that long
before they describe anything physical: a standard deviation of 1e200 squares to an infinite
variance, and the planner's belief arithmetic then divides by zero; ``horizon = 1e9`` allocates
gigabytes; a tiny wheelbase or barrier parameter makes ``1/L`` or ``1/t`` overflow.  So each number
has a physically generous range here, and the loader's message states it with its reason.  Inside
these ranges every method of `cilqg.problem.solve` returns finite controls (``tests/test_loader.py``
solves a scenario at each limit).
"""
import math
from dataclasses import dataclass

__all__ = ["Range", "Rule"]


@dataclass(frozen=True)
class Range:
    """``lo <= v <= hi`` (``<`` at an open end); ``str`` gives the interval and ``reason``."""

    lo: float
    hi: float
    reason: str = ""
    lo_open: bool = False
    hi_open: bool = False

    def __contains__(self, v):
        above = self.lo < v if self.lo_open else self.lo <= v
        below = v < self.hi if self.hi_open else v <= self.hi
        return above and below

    def __str__(self):
        interval = f"{'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}{')' if self.hi_open else ']'}"
        return f"in {interval}" + (f" ({self.reason})" if self.reason else "")

    def std_as_variance(self):
        """The same limit on a variance (a covariance's diagonal) as this one on a standard deviation."""
        return Range(0.0, self.hi * self.hi, f"variance; std <= {self.hi:g}: {self.reason}")


@dataclass(frozen=True)
class Rule:
    """Any other check: ``predicate(v)`` must hold; ``text`` says what is needed."""

    predicate: object
    text: str

    def __contains__(self, v):
        return bool(self.predicate(v))

    def __str__(self):
        return self.text


TURNS = 10  # angles stay within this many turns either way of 0

# ----------------------------------------------------------------------------- scalars
P = Range(0.5, 1.0, "the chance level", lo_open=True, hi_open=True)
MAX_HORIZON = 1000
HORIZON = Range(2, MAX_HORIZON, "planner steps: its memory and time grow with N; 1000 steps are minutes of "
                "look-ahead")
MAX_EPISODE_STEPS = 10_000
EPISODE_STEPS = Range(1, MAX_EPISODE_STEPS, "closed-loop steps: an episode keeps a record of every step")
DT = Range(1e-3, 10.0, "s: the planner step; the model moves on one arc per step")
SIZE = Range(0.01, 100.0, "m: a vehicle dimension; below 1 cm, 1/L overflows the steering model")
COORDINATE = Range(-1e6, 1e6, "m: 1000 km either way of the origin keeps the geometry exact in double "
                   "precision")
DISTANCE = Range(0.0, 1e6, "m: at most 1000 km")
LENGTH = Range(0.0, 1e6, "m: at most 1000 km", lo_open=True)
RADIUS = Range(0.0, 1e4, "m: the arc becomes a polyline of 0.5 m pieces", lo_open=True)
ANGLE_DEG = Range(-360.0 * TURNS, 360.0 * TURNS, f"deg: {TURNS} turns either way")
HEADING = Range(-2 * math.pi * TURNS, 2 * math.pi * TURNS, f"rad: {TURNS} turns either way")
MARGIN = Range(0.0, 100.0, "m: a safety margin")
SPEED = Range(0.0, 100.0, "m/s: 360 km/h")
REFERENCE_SPEED = Range(0.0, 100.0, "m/s: 360 km/h", lo_open=True)
STOP_DISTANCE = Range(0.0, math.inf, "m", lo_open=True, hi_open=True)
ACCEL = Range(-100.0, 100.0, "m/s^2: about 10 g")
CURVATURE = Range(-10.0, 10.0, "1/m: a 0.1 m turning radius")

# ----------------------------------------------------------------------------- standard deviations
ACCEL_STD = Range(0.0, 100.0, "m/s^2: about 10 g")
CURVATURE_STD = Range(0.0, 10.0, "1/m: a 0.1 m turning radius")
ACTUATOR_STD = (ACCEL_STD, CURVATURE_STD)
POSITION_STD = Range(0.0, 1e3, "m: 1 km")
SPEED_STD = Range(0.0, 100.0, "m/s: 360 km/h")
HEADING_STD = Range(0.0, math.pi, "rad: a wider spread carries no heading information")
STATE_STD = (POSITION_STD, POSITION_STD, SPEED_STD, HEADING_STD)
MEASUREMENT_STD = Range(0.0, 10.0, "the noise grows with the speed, y = x + v m: a std s here is s * v m of "
                        "position noise at v m/s, 1 km at 100 m/s for s = 10")
MEASUREMENT_FLOOR = Range(0.0, 1e6, "a variance, std at most 1 km, and above 0: at a standstill it alone keeps the "
                          "EKF's innovation covariance invertible, notes N22", lo_open=True)
OBSTACLE_STD = (POSITION_STD, POSITION_STD)
COV_RATE_STD = Range(0.0, 1e3, "m/sqrt(s): 1 km of spread after a second")

# ----------------------------------------------------------------------------- cost and solver
WEIGHT = Range(0.0, 1e6, "a cost weight: only ratios of weights matter")
_BARRIER_T = Range(1e-3, 1e12, "the barrier parameter t: the cost divides by it")
ITERATIONS = Range(1, 1000, "an iteration limit")
SOLVER = {  # fields of cilqg.problem.SolverSettings; integer fields use ITERATIONS, booleans none
    "t0": _BARRIER_T,
    "t0_warm": _BARRIER_T,
    "t_max": _BARRIER_T,
    "mu": Range(1.0, 1e6, "the barrier's growth factor per outer iteration", lo_open=True),
    "relax_delta": Range(1e-9, 10.0, "m: the barrier's relaxation slack; its curvature is 1/delta^2"),
    "soft_weight": Range(0.0, 1e12, "the soft penalty weight", lo_open=True),
    "tol_inner": Range(0.0, 1.0, "a relative cost decrease", lo_open=True),
    "tol_x": Range(0.0, 1e3, "state units", lo_open=True),
    "backoff": Range(0.0, 10.0, "m: extra slack on each chance constraint"),
    "rho0": Range(0.0, 1e12, "a regularization", lo_open=True),
    "rho_max": Range(0.0, 1e12, "a regularization", lo_open=True),
}
