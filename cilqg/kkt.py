"""First-order optimality of a plan on the belief-coupled problem (notes N31): a KKT test.

The problem a method's plan should be a local optimum of (the oracle's, `cilqg.oracle`), in the
controls ``U`` alone (``X = rollout(U)``, ``Sigma = Algorithm 2 along (X, U)``):

    min J(U) = plan_tracking_cost      s.t.  c_{k,i}(U) = g_i(x_k) + gamma_{k,i}(X, U) <= 0,   u_lo <= u_k <= u_hi

At a local optimum there are multipliers ``lambda >= 0`` on the constraints that hold with equality
such that the reduced gradient of the Lagrangian vanishes,

    grad J(U) + sum_j lambda_j grad c_j(U) = 0 .

`kkt_residual` takes the constraints within ``active`` of their bound, finds the multipliers by
non-negative least squares (scipy's ``nnls``) and reports what is left of the gradient.  The
gradients are exact: each constraint's through the linearized Algorithm 2
(`coupling.constraint_gradient`), then through the dynamics by the adjoint of the rollout
(`reduced_gradient`).  It uses no barrier parameter and no quantity of Algorithm 1, so it judges a
plan from any solver alike.

The stationarity is relative to ``1 + ||grad J||``.  A gradient can be left where the cost is steep
and yet little is to be gained: an interior-point plan a little inside a bound that is not active at
the optimum (curved-static's CILQR plan, 1 cm inside its steering bound, leaves 0.16 with a cost
within 1e-5 of IPOPT's).  The test reads a plan's first-order conditions, not its cost gap.
"""
from dataclasses import dataclass

import numpy as np
from scipy.optimize import nnls

from .coupling import constraint_gradient, first_order_model
from .model import NU, NX, jacobians, rollout
from .problem import control_bounds, get_method, motion_clamp

__all__ = ["KKTResult", "kkt_residual", "reduced_gradient"]


@dataclass
class KKTResult:
    """What `kkt_residual` finds at a plan."""

    stationarity: float     # ||grad J + sum lambda grad c||_inf / (1 + ||grad J||_inf): 0 at a KKT point
    gradient: float         # ||grad J||_inf, the scale it is relative to (1 + it: an unconstrained optimum has none)
    max_constraint: float   # largest c of the plan (<= 0: feasible for its own belief)
    active: int             # constraints within the activity threshold
    multipliers: np.ndarray  # (active,) the multipliers found
    residual: np.ndarray    # (N, 2) grad J + sum lambda grad c


def reduced_gradient(A, B, gx, gu):
    """The total derivative ``dF/dU`` (``(N, 2)``) of ``F(X(U), U)`` from its partial derivatives
    ``gx = dF/dX`` (``(N+1, 4)``) and ``gu = dF/dU``: the adjoint of the rollout, ``p_N = gx_N``,
    ``dF/du_k = gu_k + B_k^T p_{k+1}``, ``p_k = gx_k + A_k^T p_{k+1}`` (``x_0`` is given)."""
    N = gu.shape[0]
    out, p = np.empty((N, NU)), gx[N].copy()
    for k in range(N - 1, -1, -1):
        out[k] = gu[k] + B[k].T @ p
        p = gx[k] + A[k].T @ p
    return out


def kkt_residual(problem, method, controls, active=1e-2):
    """The KKT test of the plan of ``controls`` for ``method``'s problem on ``problem`` (a `KKTResult`).

    ``active``: a constraint with ``c >= -active`` (m for the obstacles, their own units for the
    control bounds) counts as active.  A plan from an interior-point method sits a little inside its
    constraints, so the threshold must cover that distance.
    """
    m = get_method(method) if isinstance(method, str) else method
    U = np.ascontiguousarray(controls, float)
    N = U.shape[0]
    X = np.empty((N + 1, NX))
    clamp = motion_clamp(problem, m)
    rollout(np.ascontiguousarray(problem.x0, float), U, float(problem.dt), float(problem.wheelbase), clamp, X)
    jac = [jacobians(X[k], U[k], dt=problem.dt, wheelbase=problem.wheelbase, clamp=clamp) for k in range(N)]
    A, B = np.array([j[0] for j in jac]), np.array([j[1] for j in jac])
    gx = np.zeros((N + 1, NX))
    for k in range(N + 1):
        gx[k] = 2.0 * problem.Q[k] @ (X[k] - problem.ref[k])
    grad_J = reduced_gradient(A, B, gx, 2.0 * U @ problem.R.T)

    nc = len(problem.constraint_names())
    _, T, D, Ga, ma = first_order_model(problem, X, U, m.covariance, float(problem.z) if m.tighten else 0.0, clamp)
    c = np.einsum("kia,ka->ki", Ga[:, :, :NX], X) + ma      # Algorithm 3's values along the plan
    rows, worst = [], float(c[1:].max())
    px, pu, one = np.empty((N + 1, NX)), np.empty((N, NU)), np.zeros((N + 1, nc))
    for k, i in zip(*np.nonzero(c[1:] >= -active)):
        one[k + 1, i] = 1.0
        constraint_gradient(Ga, T, D, one, px, pu)
        one[k + 1, i] = 0.0
        rows.append(reduced_gradient(A, B, px, pu).ravel())
    u_lo, u_hi = control_bounds(problem, m)
    for k in range(N):
        for i in range(NU):
            for sign, value in ((1.0, U[k, i] - u_hi[i]), (-1.0, u_lo[i] - U[k, i])):
                worst = max(worst, value)
                if value >= -active:
                    row = np.zeros((N, NU))
                    row[k, i] = sign
                    rows.append(row.ravel())
    C = np.array(rows).reshape(len(rows), N * NU)
    if len(rows):
        lam, _ = nnls(C.T, -grad_J.ravel(), maxiter=50 * len(rows))
    else:
        lam = np.zeros(0)
    residual = (grad_J.ravel() + C.T @ lam).reshape(N, NU)
    scale = float(np.abs(grad_J).max())
    return KKTResult(stationarity=float(np.abs(residual).max()) / (1.0 + scale), gradient=scale,
                     max_constraint=worst, active=len(rows), multipliers=lam, residual=residual)
