"""Chance constraints of Sec. IV-B: Algorithm 3 (Chance-Constraint).

State constraints ``g_i(x) <= 0`` at step ``k``, in this order:

* polygon obstacle ``i`` (Sec. IV-B-1, notes N9): ``g = eta_i - phi_i(px, py)``;
* moving obstacle ``j`` (Sec. IV-B-2, notes N10): ``g = eta_j - ||p - p_obs_jk||`` whose
  uncertainty adds ``Sigma_obs_jk`` to the ego position covariance;
* the speed bound ``g = -v`` (notes N6), a hard bound that is not tightened.

Algorithm 3 linearizes each at the nominal state, ``G = dg/dx``, ``m = g(x_bar) - G x_bar``
(`eq:linearize_constraint2`, notes N7), and tightens it by
``gamma = sqrt(G Sigma G^T) Phi^-1(p)`` (`eq:calculate-gamma`, notes N8), so that
``G x + m + gamma <= 0`` holds the chance constraint to first order.
"""
from typing import NamedTuple

import numpy as np

from .jit import njit
from .geometry import polygon_distance
from .model import NX


class Obstacles(NamedTuple):
    """The obstacles of a problem over the horizon, as the kernels take them (`Problem.obstacle_arrays`)."""

    poly_verts: np.ndarray   # (P, V, 2) convex CCW polygons, padded: poly_verts[i, :poly_nv[i]]
    poly_nv: np.ndarray      # (P,) int64 vertex counts
    poly_margin: np.ndarray  # (P,) safety margin eta_i of each polygon
    mov_mean: np.ndarray     # (M, N+1, 2) predicted positions of the moving obstacles
    mov_cov: np.ndarray      # (M, N+1, 2, 2) their covariances
    mov_margin: np.ndarray   # (M,) safety margin eta_j of each moving obstacle


@njit
def n_state_constraints(obstacles):
    """Number of state constraints: one per polygon, one per moving obstacle, and the speed bound."""
    return obstacles.poly_nv.shape[0] + obstacles.mov_margin.shape[0] + 1


@njit(inline='always')
def state_constraints(x, k, obstacles, g, dg, extra_cov, tighten):
    """Values ``g[i]``, gradients ``dg[i] = dg_i/dx`` at ``x``; ``extra_cov[i]`` the 2x2 obstacle
    position covariance added to the ego's; ``tighten[i]`` whether it is a chance constraint."""
    poly_verts, poly_nv, poly_margin = obstacles.poly_verts, obstacles.poly_nv, obstacles.poly_margin
    mov_mean, mov_cov, mov_margin = obstacles.mov_mean, obstacles.mov_cov, obstacles.mov_margin
    px, py, v = x[0], x[1], x[2]  # read once: the stores below could alias x and force reloads
    i = 0
    for p in range(poly_nv.shape[0]):
        phi, gpx, gpy = polygon_distance(px, py, poly_verts[p], poly_nv[p])
        g[i] = poly_margin[p] - phi
        dg[i, 0], dg[i, 1], dg[i, 2], dg[i, 3] = -gpx, -gpy, 0.0, 0.0
        extra_cov[i, 0, 0], extra_cov[i, 0, 1], extra_cov[i, 1, 0], extra_cov[i, 1, 1] = 0.0, 0.0, 0.0, 0.0
        tighten[i] = True
        i += 1
    for j in range(mov_margin.shape[0]):
        dx, dy = px - mov_mean[j, k, 0], py - mov_mean[j, k, 1]
        dist = max(np.sqrt(dx * dx + dy * dy), 1e-9)
        g[i] = mov_margin[j] - dist
        dg[i, 0], dg[i, 1], dg[i, 2], dg[i, 3] = -dx / dist, -dy / dist, 0.0, 0.0
        for a in range(2):
            for b in range(2):
                extra_cov[i, a, b] = mov_cov[j, k, a, b]
        tighten[i] = True
        i += 1
    g[i] = -v
    dg[i, 0], dg[i, 1], dg[i, 2], dg[i, 3] = 0.0, 0.0, -1.0, 0.0
    extra_cov[i, 0, 0], extra_cov[i, 0, 1], extra_cov[i, 1, 0], extra_cov[i, 1, 1] = 0.0, 0.0, 0.0, 0.0
    tighten[i] = False


@njit
def state_constraints_call(x, k, obstacles, g, dg, extra_cov, tighten):
    """`state_constraints` called rather than inlined (one compiled copy for central differences)."""
    state_constraints(x, k, obstacles, g, dg, extra_cov, tighten)


@njit
def tightening(G, Sigma, extra_cov, z):
    """``gamma = Phi^-1(p) sqrt(G (Sigma + Sigma_obs) G^T)`` (`eq:calculate-gamma`)."""
    s = 0.0
    for a in range(NX):
        for b in range(NX):
            s += G[a] * Sigma[a, b] * G[b]
    for a in range(2):
        for b in range(2):
            s += G[a] * extra_cov[a, b] * G[b]
    return z * np.sqrt(max(s, 0.0))


@njit(inline='always')
def _row_forms(G, i, Sigma, dSigma, E):
    """``G_i (Sigma + Sigma_obs) G_i^T`` (summed as in `tightening`) and ``G_i dSigma G_i^T`` for row ``i``.

    A chance constraint of `state_constraints` depends on the position alone (``G_i = [gx, gy, 0, 0]``):
    the terms with a zero factor are left out, the others summed in `tightening`'s order, bit for bit."""
    s, ds = 0.0, 0.0
    n = 2 if G[i, 2] == 0.0 and G[i, 3] == 0.0 else NX
    for a in range(n):
        for b in range(n):
            s += G[i, a] * Sigma[a, b] * G[i, b]
            ds += G[i, a] * dSigma[a, b] * G[i, b]
    for a in range(2):
        for b in range(2):
            s += G[i, a] * E[i, a, b] * G[i, b]
    return s, ds


@njit(inline='always')
def chance_constraint(xbar, k, Sigma, dSigma_dv, z, obstacles, G, m, gamma, dgamma_dv, extra, tighten, g):
    """Algorithm 3 (Chance-Constraint) at step ``k``: ``G``, ``m``, ``gamma`` of every state constraint.

    G = dg/dx (x_bar);  m = g(x_bar) - G x_bar            # eq:linearize_constraint2 (notes N7)
    gamma = sqrt(G Sigma G^T) Phi^-1(p)                  # eq:calculate-gamma (notes N8)
    ``dgamma_dv`` is the first-order change of ``gamma`` with the speed of the nominal at this step
    (``belief.variance_propagation``): ``Phi^-1(p) G dSigma/dv G^T / (2 sqrt(G Sigma G^T))``.
    ``extra``/``tighten`` receive each constraint's obstacle covariance and whether it is tightened;
    ``g`` receives the constraint values.
    """
    nc = G.shape[0]
    x = (xbar[0], xbar[1], xbar[2], xbar[3])
    state_constraints(xbar, k, obstacles, g, G, extra, tighten)
    for i in range(nc):
        gx = 0.0
        for a in range(NX):
            gx += G[i, a] * x[a]
        m[i] = g[i] - gx
        gamma[i] = 0.0
        dgamma_dv[i] = 0.0
        if tighten[i]:
            s, ds = _row_forms(G, i, Sigma, dSigma_dv, extra)
            gamma[i] = z * np.sqrt(max(s, 0.0))
            if gamma[i] > 0.0:
                dgamma_dv[i] = 0.5 * z * z * ds / gamma[i]


def control_chance_constraint(accel_bounds, curvature_bounds, sigma_w, z, wheelbase):
    """Algorithm 3 for the controls (notes N11): bounds on ``u = [a, delta]``.

    The noise enters the acceleration and the curvature, so the box holds on ``a + w_a`` and
    ``kappa(delta) + w_kappa``; each bound is tightened by ``sqrt(Sigma_w,ii) Phi^-1(p)``.  Since
    ``kappa(delta) = tan(delta)/L`` is monotonic, the curvature bound is the bound
    ``atan(L kappa)`` on ``delta``.  Returns ``(u_lo, u_hi)``; an empty interval (noise too large
    for the box) collapses to its midpoint.
    """
    ga, gk = z * np.sqrt(max(sigma_w[0, 0], 0.0)), z * np.sqrt(max(sigma_w[1, 1], 0.0))
    a_lo, a_hi = accel_bounds[0] + ga, accel_bounds[1] - ga
    k_lo, k_hi = curvature_bounds[0] + gk, curvature_bounds[1] - gk
    if a_lo > a_hi:
        a_lo = a_hi = 0.5 * (a_lo + a_hi)
    if k_lo > k_hi:
        k_lo = k_hi = 0.5 * (k_lo + k_hi)
    lo = np.array([a_lo, np.arctan(wheelbase * k_lo)])
    hi = np.array([a_hi, np.arctan(wheelbase * k_hi)])
    return lo, hi
