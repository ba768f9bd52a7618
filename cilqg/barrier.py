"""Constraint costs of Algorithm 1 (notes N13) and of the GBSP baseline.

For a linearized, tightened constraint ``c = G x + m + gamma < 0`` the barrier methods add
``-(1/t) log(-c)`` to the stage cost, whose gradient is ``G^T / (t (-c))`` and Hessian
``G^T G / (t c^2)``.

Way out of an infeasible start: a log barrier needs ``c < 0``, which closed-loop replanning does
not guarantee (a new belief can tighten a constraint past the warm start).  We use the *relaxed*
log barrier (Hauser & Saccon 2006): for a slack ``s = -c`` below ``delta`` it continues as the
quadratic that matches value, slope and curvature at ``s = delta``::

    B(s) = -log(s) / t                                              s >  delta
    B(s) = ( 1/2 ((s - 2 delta)/delta)^2 - 1/2 - log(delta) ) / t    s <= delta

so the cost stays finite and smooth, and the iLQR steps push an infeasible plan back inside.  The
relaxation is only for that phase: an inner loop that starts from a strictly feasible plan uses
the exact log barrier (``delta = 0``), and its line search (notes N15) keeps the plan strictly
feasible.  (A relaxed barrier on feasible plans would cap the barrier's push-back at ``2/(t delta)``,
and a converged plan would stall on the boundary instead of being a stationary point.)

GBSP instead uses the soft penalty ``w max(0, c)^2``.

The kernels take the penalty's parameters as one `Penalty`.
"""
from typing import NamedTuple

import numpy as np

from .jit import njit

BARRIER = 0  # relaxed log barrier, weight 1/t
SOFT = 1     # quadratic hinge, weight w


class Penalty(NamedTuple):
    """How a constraint value enters the cost (ints and floats exactly as typed: numba types them)."""

    mode: int      # BARRIER or SOFT
    t: float       # barrier parameter: the barrier is -(1/t) log(-c)
    delta: float   # the barrier's relaxation: below a slack delta it continues as a quadratic (0: exact)
    weight: float  # SOFT: the weight w of w max(0, c)^2


@njit(inline='always')
def constraint_cost(c, penalty):
    """``(value, d value/dc, d^2 value/dc^2)`` of the cost of one constraint value ``c``."""
    t, delta, weight = penalty.t, penalty.delta, penalty.weight
    if penalty.mode == SOFT:
        if c <= 0.0:
            return 0.0, 0.0, 0.0
        return weight * c * c, 2.0 * weight * c, 2.0 * weight
    s = -c
    if delta <= 0.0 and s <= 0.0:
        return np.inf, np.inf, np.inf  # exact log barrier outside its domain
    if s > delta:
        return -np.log(s) / t, 1.0 / (t * s), 1.0 / (t * s * s)
    r = (s - 2.0 * delta) / delta
    return (0.5 * r * r - 0.5 - np.log(delta)) / t, -r / (t * delta), 1.0 / (t * delta * delta)
