"""Initial control sequences for Algorithm 1 ("Feasible initial control sequence", notes N19, N25-N26).

Algorithm 1 starts from a control sequence and its zero-noise rollout (line 1).  Two starts are
built here from a *path of states to follow* by one simple feedback rollout (`track`):

* a warm start (notes N25): the previous plan, shifted by one step, followed from the new belief
  mean.  Its controls alone, applied open loop from a mean the filter has moved, drift away from
  the plan they came from (a heading error grows into a lateral one along the horizon), and the
  shifted plan, which rested on its chance constraints, turns infeasible; followed in closed loop
  the rollout returns onto the previous plan (its violation is typically ten times smaller, though
  often not yet negative: `infeasible.plan` takes the less violating of the two starts);
* a detour (notes N26): the reference shifted sideways around an obstacle it runs into
  (`detours`).  A cold start from zero controls heads straight on; when that rollout runs into a
  static obstacle and the reference into its margin, the barrier's push is symmetric about the
  obstacle's axis and the plan can end braking in front of it.  Each detour passes the obstacle
  on one side, and `cilqg.problem.solve` keeps the best plan of all the starts.

`blocking_obstacle` tells a plan that does not get past an obstacle (``Plan.blocked``).

The feedback law (in the frame of the target state ``r_k``, errors ``e = x - r``) is the target's
control plus a critically damped correction: along the path ``a = a_r - e_v / tau - e_lon / tau^2``,
across it a curvature ``kappa = kappa_r - e_lat / l^2 - 2 e_theta / l`` over the distance
``l = max(v, 1 m/s) tau`` (so the lateral error decays over about ``l`` whatever the speed), clipped
strictly inside the tightened control bounds.
"""
import numpy as np

from .jit import njit
from .belief import COV_NONE, covariance_along
from .geometry import polygon_distance
from .model import NX, advance, curvature, rollout

TAU = 1.0     # [s] time constant of the tracking feedback
INSET = 1e-3  # the controls stay this share of the bound's range inside it: a barrier start is strictly feasible


@njit
def track(x0, Xr, Ur, u_lo, u_hi, dt, wheelbase, clamp, X, U):
    """Roll the model out from ``x0`` under the feedback law of the module docstring following the
    states ``Xr`` (N+1, 4) with feedforward controls ``Ur`` (N, 2); the controls into ``U``, the
    rollout into ``X`` (`model.advance` with ``clamp``, no row views); returns ``(X, U)``."""
    for a in range(NX):
        X[0, a] = x0[a]
    for k in range(U.shape[0]):
        px, py, v, th = X[k, 0], X[k, 1], X[k, 2], X[k, 3]
        c, s = np.cos(Xr[k, 3]), np.sin(Xr[k, 3])
        dx, dy = px - Xr[k, 0], py - Xr[k, 1]
        e_lon, e_lat = c * dx + s * dy, -s * dx + c * dy
        e_v = v - Xr[k, 2]
        e_th = np.arctan2(np.sin(th - Xr[k, 3]), np.cos(th - Xr[k, 3]))
        ell = max(v, 1.0) * TAU
        acc = Ur[k, 0] - e_v / TAU - e_lon / (TAU * TAU)
        kappa = curvature(Ur[k, 1], wheelbase) - e_lat / (ell * ell) - 2.0 * e_th / ell
        for i, want in ((0, acc), (1, np.arctan(wheelbase * kappa))):  # strictly inside the bounds
            inset = INSET * (u_hi[i] - u_lo[i])
            U[k, i] = min(max(want, u_lo[i] + inset), u_hi[i] - inset)
        advance(X, U, k, dt, wheelbase, clamp)
    return X, U


DETOUR_CLEARANCE = 0.5  # [m] a detour passes this far outside the obstacle's margin
DETOUR_RAMP = 8.0       # [m] least length of a detour's lateral ramp (or twice its offset, if longer)
NEAR_REFERENCE = 1.0    # [m] an obstacle whose margin comes this near the reference is on the way


@njit
def margins_entered(points, verts, nv, margin):
    """``(P,)`` bool: whether any of the positions ``points`` (K, 2+) lies inside polygon ``i``'s
    margin (signed distance < ``margin[i]``)."""
    out = np.zeros(verts.shape[0], np.bool_)
    for i in range(verts.shape[0]):
        for k in range(points.shape[0]):
            if polygon_distance(points[k, 0], points[k, 1], verts[i], nv[i])[0] < margin[i]:
                out[i] = True
                break
    return out


@njit
def _in_the_way(x0, ref, verts, nv, margin, dt, wheelbase, clamp):
    """`obstacles_in_the_way` on arrays, in one call: the zero-control rollout enters polygon ``i``
    and the reference its margin (steps 1..N)."""
    N = ref.shape[0] - 1
    X = np.empty((N + 1, NX))
    rollout(x0, np.zeros((N, 2)), dt, wheelbase, clamp, X)
    return margins_entered(ref[1:], verts, nv, margin) & margins_entered(X[1:], verts, nv, np.zeros_like(margin))


def obstacles_in_the_way(problem, clamp=0.0):
    """Indices of the static obstacles whose margin the reference runs into and whose polygon the
    zero-control rollout from the belief mean heads straight at (steps ``k = 1..N``): the cold start
    of the symmetric trap.  (A reference that only grazes a margin, beside a polygon the rollout
    misses, is an ordinary problem: the barrier pushes it to the free side.)  ``clamp``: the method's
    motion (`model.advance`)."""
    if not len(problem.polygons):
        return []
    obs = problem.obstacle_arrays()
    hit = _in_the_way(np.ascontiguousarray(problem.x0, float), np.ascontiguousarray(problem.ref, float),
                      obs.poly_verts, obs.poly_nv, obs.poly_margin, float(problem.dt), float(problem.wheelbase),
                      float(clamp))
    return [int(i) for i in np.flatnonzero(hit)]


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def reference_frame(problem, points):
    """``(s, along, lateral)``: the reference's arc length at each of its states, and each point's
    position along it (arc length) and across it (left positive), taken at its nearest reference state."""
    points = np.ascontiguousarray(np.atleast_2d(points)[:, :2], float)
    s, along, lateral = np.empty(problem.ref.shape[0]), np.empty(len(points)), np.empty(len(points))
    _reference_frame(np.ascontiguousarray(problem.ref, float), points, s, along, lateral)
    return s, along, lateral


@njit
def _reference_frame(ref, points, s, along, lateral):
    """`reference_frame` on arrays, into ``s``, ``along``, ``lateral``."""
    s[0] = 0.0
    for k in range(1, ref.shape[0]):
        dx, dy = ref[k, 0] - ref[k - 1, 0], ref[k, 1] - ref[k - 1, 1]
        s[k] = s[k - 1] + np.sqrt(dx * dx + dy * dy)
    for v in range(points.shape[0]):
        j, best = 0, np.inf
        for k in range(ref.shape[0]):  # the nearest reference state (the first of equals)
            dx, dy = ref[k, 0] - points[v, 0], ref[k, 1] - points[v, 1]
            d = np.sqrt(dx * dx + dy * dy)
            if d < best:
                j, best = k, d
        rx, ry = points[v, 0] - ref[j, 0], points[v, 1] - ref[j, 1]
        c, sn = np.cos(ref[j, 3]), np.sin(ref[j, 3])
        along[v] = s[j] + (rx * c + ry * sn)
        lateral[v] = rx * -sn + ry * c


def other_side(problem, states):
    """Indices of the static obstacles that the positions ``states`` (K, 2+) pass on the other side from
    the reference: an obstacle wholly on the left of the reference passed on its left (beside it
    along the reference, margin included, and further left than its leftmost vertex), or one on the
    right passed on its right.  An obstacle the reference runs through has no side of its own here
    (N26's detours), and one the reference does not get past within the horizon is not counted."""
    if not len(problem.polygons):
        return []
    s, along, lateral = reference_frame(problem, states)
    out = []
    for i in range(len(problem.polygons)):
        _, s_in, s_out, lo, hi = obstacle_extent(problem, i)
        beside = lateral[(along >= s_in) & (along <= s_out)]
        if s[-1] <= s_out or not beside.size:
            continue
        if lo > 0.0 and beside.max() > hi or hi < 0.0 and beside.min() < lo:
            out.append(i)
    return out


def obstacle_extent(problem, i):
    """``(s, s_in, s_out, lateral_min, lateral_max)``: the reference's arc length at its states, and
    static obstacle ``i`` in its frame (`reference_frame` of the vertices): where along the reference
    its margin begins and ends, and how far to either side its polygon reaches (left positive)."""
    margin = float(problem.poly_margin[i])
    s, along, lateral = reference_frame(problem, problem.polygons[i])
    return s, along.min() - margin, along.max() + margin, lateral.min(), lateral.max()


def detour_states(problem, i, side, clearance=DETOUR_CLEARANCE):
    """The reference shifted sideways (``side`` +1: left of it, -1: right) so that it passes
    obstacle ``i`` ``clearance`` outside its margin, ramped in and out smoothly along the
    reference's arc length: ``(N+1, 4)`` states at the reference speed."""
    ref = problem.ref
    margin = float(problem.poly_margin[i])
    s, s_in, s_out, lo, hi = obstacle_extent(problem, i)
    offset = hi + margin + clearance if side > 0 else lo - margin - clearance
    ramp = max(DETOUR_RAMP, 4.0 * abs(offset))
    shape = _smoothstep((s - s_in + ramp) / ramp) * (1.0 - _smoothstep((s - s_out) / ramp))
    heading = ref[:, 3]
    out = ref.copy()
    out[:, :2] = ref[:, :2] + (offset * shape)[:, None] * np.column_stack([-np.sin(heading), np.cos(heading)])
    d = np.gradient(out[:, :2], axis=0)
    out[:, 3] = np.arctan2(d[:, 1], d[:, 0])
    return out


def detours(problem, u_lo, u_hi, z=0.0, cov_mode=COV_NONE, clamp=0.0):
    """The detour starts of the obstacles in the way (`obstacles_in_the_way`): for each, the controls
    of `track` following `detour_states` on its left and on its right; an empty list for an
    ordinary problem.  The clearance is ``DETOUR_CLEARANCE`` plus ``z`` lateral standard deviations
    of the method's belief (``cov_mode``, Algorithm 2 along the zero-control rollout) at the end
    of the horizon: room for the chance constraint's tightening.  ``clamp``: the method's motion
    (`model.advance`)."""
    ahead = obstacles_in_the_way(problem, clamp)
    if not ahead:
        return []
    N = problem.horizon
    x0 = np.ascontiguousarray(problem.x0, float)
    X, U = np.empty((N + 1, NX)), np.zeros((N, 2))
    rollout(x0, U, float(problem.dt), float(problem.wheelbase), float(clamp), X)
    Sigma = covariance_along(problem, X, U, cov_mode, clamp)
    n = np.array([-np.sin(X[-1, 3]), np.cos(X[-1, 3])])
    clearance = DETOUR_CLEARANCE + z * float(np.sqrt(max(n @ Sigma[-1, :2, :2] @ n, 0.0)))
    starts = []
    for i in ahead:
        for side in (1, -1):
            Xr = np.ascontiguousarray(detour_states(problem, i, side, clearance))
            starts.append(track(x0, Xr, np.zeros((N, 2)), u_lo, u_hi, float(problem.dt), float(problem.wheelbase),
                                float(clamp), np.empty((N + 1, NX)), np.empty((N, 2)))[1])
    return starts


def obstacle_gates(problem):
    """``(s_end, gates)``: the reference's arc length at its last state, and ``(i, s_in, s_out)`` for
    each static obstacle whose margin comes within ``NEAR_REFERENCE`` of the reference, the arc
    lengths along the reference where its margin begins and ends (``s_end = None``, no gates: none).
    The arc lengths are `reference_frame`'s ``along`` of the polygon's vertices, widened by its margin."""
    if not len(problem.polygons):
        return None, []
    obs = problem.obstacle_arrays()
    n = len(problem.polygons)
    gate, s_in, s_out = np.empty(n, np.int64), np.empty(n), np.empty(n)
    s_end, count = _gates(np.ascontiguousarray(problem.ref, float), obs.poly_verts, obs.poly_nv, obs.poly_margin,
                          NEAR_REFERENCE, gate, s_in, s_out)
    if not count:
        return None, []
    return s_end, [(int(gate[g]), s_in[g], s_out[g]) for g in range(count)]


@njit
def _gates(ref, verts, nv, margin, near, gate, s_in, s_out):
    """`obstacle_gates` on arrays, in one call: the gates into ``gate``, ``s_in``, ``s_out``; returns
    ``(s_end, number of gates)``."""
    entered = margins_entered(ref, verts, nv, margin + near)
    s, along, lateral = np.empty(ref.shape[0]), np.empty(verts.shape[1]), np.empty(verts.shape[1])
    count = 0
    for i in range(verts.shape[0]):
        if not entered[i]:
            continue
        _reference_frame(ref, verts[i, :nv[i]], s, along, lateral)
        gate[count] = i
        s_in[count] = along[:nv[i]].min() - margin[i]
        s_out[count] = along[:nv[i]].max() + margin[i]
        count += 1
    return s[-1], count


def blocking_obstacle(problem, states, gates=None):
    """Index of the static obstacle a plan does not get past, or None: an obstacle whose margin
    comes within ``NEAR_REFERENCE`` of the reference, which the reference passes within the
    horizon while the plan ends in front of it or beside it, before the far end of its margin
    (the nearest such one).  ``gates``: `obstacle_gates` of ``problem``, if already at hand."""
    s_end, gates = obstacle_gates(problem) if gates is None else gates
    if not gates:
        return None
    end = _along(np.ascontiguousarray(problem.ref, float), float(states[-1, 0]), float(states[-1, 1]))
    blocked, first = None, np.inf
    for i, s_in, s_out in gates:
        if end < s_out and s_end > s_out and s_in < first:
            blocked, first = i, s_in
    return blocked


@njit
def _along(ref, x, y):
    """`reference_frame`'s ``along`` of the one point ``(x, y)``."""
    points, s, along, lateral = np.empty((1, 2)), np.empty(ref.shape[0]), np.empty(1), np.empty(1)
    points[0, 0], points[0, 1] = x, y
    _reference_frame(ref, points, s, along, lateral)
    return along[0]
