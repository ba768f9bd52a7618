"""An independent optimality check of a plan: the belief-coupled NLP solved by IPOPT (CasADi).

Algorithm 1 reaches a local optimum of a sequence of barrier problems with constraints linearized
around the previous nominal (Algorithm 3) and a belief frozen along it (Algorithm 2, notes N3).
The oracle states the problem those approximate and hands it to a general NLP solver, started from
the plan:

    min  sum_{k=0..N} (x_k - r_k)^T Q_k (x_k - r_k) + sum_{k=0..N-1} u_k^T R u_k   (plan_tracking_cost)
    s.t. x_0 = belief mean,  x_{k+1} = f(x_k, u_k, 0)          (exact-arc model, multiple shooting)
         Sigma_0 = belief covariance,  Sigma_{k+1} = Algorithm 2 (x_k, u_k, x_{k+1}, Sigma_k)
         g_i(x_k) + Phi^-1(p) sqrt(G_i(x_k) (Sigma_k + Sigma_obs) G_i(x_k)^T) <= 0,  k = 1..N
         u_lo <= u_k <= u_hi (ControlChanceConstraint),  v_k >= 0

with the method's belief (closed loop for CILQG and GBSP, prior only for Open CILQG, none and
``Phi^-1(p) = 0`` for CILQR) and without the solver's back-off.  Everything is written again in
CasADi: the model (``S``, ``C`` and their series near ``phi = 0``), ``A`` and ``W`` as CasADi
Jacobians of it, the Kalman prior and Joseph update with ``R = v^2 Sigma_v + floor I``, the
constraint gradients ``G`` as Jacobians of the constraint values.  The covariances are lifted:
``Sigma_k`` (its upper triangle) is a variable tied to ``(X, U)`` by Algorithm 2's recursion as an
equality constraint, so at every feasible point it is exactly Algorithm 2 along the plan, and the
NLP stays sparse.

Polygon distance: the exact distance to the *active feature* of each polygon and step, an edge
(``n . (p - a)``) or a vertex (``||p - v||``), taken from the start plan and kept during a solve
(the distance is not smooth where the feature changes).  If the features at the IPOPT solution
differ, the NLP is rebuilt with them and solved again from that solution (``rounds``).

The result is judged by the project's own kernels, not by the CasADi formulation: the solution's
controls are rolled out with `model.rollout`, the cost is `ilqr.plan_tracking_cost`, the belief is
`belief.variance_propagation` and the constraint values are `problem.state_margins` and
`problem.control_margins` (Algorithm 3 at the solution).

CasADi is an optional dependency (the ``oracle`` extra): it is imported inside the functions here,
and the planner never imports this module.
"""
import time
from dataclasses import dataclass

import numpy as np

from .belief import COV_CLOSED, COV_NONE, COV_OPEN, COV_PRIOR, covariance_along
from .ilqr import plan_tracking_cost
from .model import _CLAMP_FREE, _SERIES, NU, NW, NX, rollout
from .problem import control_bounds, control_margins, get_method, motion_clamp, state_margins

__all__ = ["INSTALL_HINT", "OracleUnavailable", "OracleResult", "available", "solve_oracle",
           "casadi_dynamics", "casadi_belief_step", "own_covariance", "own_max_constraint", "active_features"]

INSTALL_HINT = "install the oracle extra: pip install -e '.[oracle]'"
GAP_FLOOR = 1e-6  # an oracle cost at or below this gives no relative gap (`OracleResult.gap`)

_TRIU = [(i, j) for i in range(NX) for j in range(i, NX)]  # packing order of a symmetric 4x4
NS = len(_TRIU)                                              # 10


class OracleUnavailable(ImportError):
    """CasADi is not installed; the message says how to install it."""


def _casadi():
    try:
        import casadi
    except ImportError:
        raise OracleUnavailable(INSTALL_HINT) from None
    return casadi


def available():
    """Whether CasADi can be imported."""
    try:
        _casadi()
    except OracleUnavailable:
        return False
    return True


# ---------------------------------------------------------------- the model in CasADi
def _arc_factors(ca, phi):
    """``S = sin(phi)/phi``, ``C = (1 - cos(phi))/phi``, their Taylor series for ``|phi| < _SERIES``
    as in `model.arc_factors` (the exact branch sees a guarded ``phi`` so that it stays finite)."""
    small = ca.fabs(phi) < _SERIES
    p2 = phi * phi
    safe = ca.if_else(small, 1.0, phi)
    s = ca.if_else(small, 1.0 - p2 / 6.0 + p2 * p2 / 120.0, ca.sin(safe) / safe)
    c = ca.if_else(small, phi * (0.5 - p2 / 24.0 + p2 * p2 / 720.0), (1.0 - ca.cos(safe)) / safe)
    return s, c


def casadi_dynamics(dt, wheelbase, clamp=0.0):
    """The CasADi function ``f(x, u, w)`` of `eq:model` (notes N5): acceleration ``u0 + w0`` and
    curvature ``tan(u1)/L + w1`` on an exact arc of length ``d = v T + acc T^2/2``.  With ``clamp =
    sigma_a > 0`` the acceleration is ``h + g w0``, the truth's clamp by its moments
    (`model.clamped_acceleration`, notes N30), whose Jacobians at ``w = 0`` are `model.jacobians_at`'s."""
    ca = _casadi()
    x, u, w = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("w", NW)
    acc = u[0] + w[0]
    if clamp > 0.0:
        z = (u[0] + x[2] / dt) / clamp
        pdf, cdf = ca.exp(-0.5 * z * z) / np.sqrt(2.0 * np.pi), 0.5 * (1.0 + ca.erf(z / np.sqrt(2.0)))
        m1 = z * cdf + pdf
        g = ca.sqrt(ca.fmax((z * z + 1.0) * cdf + z * pdf - m1 * m1, 1e-300))  # finite derivative at g = 0
        h = u[0] + clamp * (pdf - z * (1.0 - cdf))
        acc = ca.if_else(z >= _CLAMP_FREE, acc, h + g * w[0])
    k = ca.tan(u[1]) / wheelbase + w[1]
    d = x[2] * dt + 0.5 * acc * dt * dt
    phi = k * d
    s, c = _arc_factors(ca, phi)
    ct, st = ca.cos(x[3]), ca.sin(x[3])
    out = ca.vertcat(x[0] + d * (ct * s - st * c), x[1] + d * (st * s + ct * c), x[2] + acc * dt, x[3] + phi)
    return ca.Function("f", [x, u, w], [out], ["x", "u", "w"], ["x_next"])


def _unpack(ca, s):
    """The symmetric 4x4 matrix of a packed upper triangle."""
    M = ca.SX.zeros(NX, NX)
    for n, (i, j) in enumerate(_TRIU):
        M[i, j] = s[n]
        M[j, i] = s[n]
    return M


def _pack(ca, M):
    return ca.vertcat(*[M[i, j] for i, j in _TRIU])


def pack(M):
    """The packed upper triangle ``(NS,)`` of a numpy 4x4 (or ``(..., NS)`` of ``(..., 4, 4)``)."""
    M = np.asarray(M, dtype=float)
    return np.stack([M[..., i, j] for i, j in _TRIU], axis=-1)


def casadi_belief_step(problem, mode, clamp=0.0):
    """Algorithm 2's step as a CasADi function ``(s_k, x_k, u_k, x_{k+1}) -> (s_{k+1}, p_{k+1})`` on
    packed covariances: ``A``, ``W`` are CasADi Jacobians of `casadi_dynamics` at ``w = 0``,
    ``p = Sigma^p = A Sigma A^T + W Sigma_w W^T``; with ``mode`` COV_CLOSED or COV_PRIOR the Joseph
    update with ``H = I`` and ``R = v_{k+1}^2 Sigma_v + floor I`` follows (symmetrized, as in
    `belief`) and gives ``s``; COV_OPEN: ``s = p``.  ``clamp``: `casadi_dynamics`."""
    ca = _casadi()
    f = casadi_dynamics(problem.dt, problem.wheelbase, clamp)
    x, u, w = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("w", NW)
    s, xn = ca.SX.sym("s", NS), ca.SX.sym("xn", NX)
    fx = f(x, u, w)
    jac = ca.Function("noise_jacobians", [x, u, w], [ca.jacobian(fx, x), ca.jacobian(fx, w)])
    A, W = jac(x, u, ca.DM.zeros(NW))
    Sw = ca.DM(np.asarray(problem.sigma_w, float))
    Sp = A @ _unpack(ca, s) @ A.T + W @ Sw @ W.T
    if mode in (COV_CLOSED, COV_PRIOR):
        R = xn[2] ** 2 * ca.DM(np.asarray(problem.sigma_v, float)) + problem.meas_floor * ca.DM.eye(NX)
        K = ca.solve(Sp + R, Sp).T          # Sigma^p S^-1 (S, Sigma^p symmetric)
        IK = ca.DM.eye(NX) - K
        Sm = IK @ Sp @ IK.T + K @ R @ K.T
        Sm = 0.5 * (Sm + Sm.T)
    elif mode == COV_OPEN:
        Sm = Sp
    else:
        raise ValueError(f"no belief to propagate in covariance mode {mode}")
    return ca.Function("belief_step", [s, x, u, xn], [_pack(ca, Sm), _pack(ca, Sp)], ["s", "x", "u", "x_next"],
                       ["s_next", "prior_next"])


# ---------------------------------------------------------------- the project's own evaluation
def own_covariance(problem, method, X, U):
    """The method's belief along ``(X, U)`` by `belief.variance_propagation` (zeros for CILQR)."""
    m = get_method(method) if isinstance(method, str) else method
    return covariance_along(problem, X, U, m.covariance, motion_clamp(problem, m))


def own_max_constraint(problem, method, X, U):
    """Largest constraint value of the plan ``(X, U)`` in the method's own problem, by the project's
    kernels: Algorithm 3 with the method's belief (Algorithm 2) at ``k = 1..N`` (obstacles and the
    speed bound) and the method's control bounds.  ``<= 0``: every constraint holds."""
    m = get_method(method) if isinstance(method, str) else method
    sm = state_margins(problem, X, own_covariance(problem, m, X, U), tighten=m.tighten)[1:]
    return float(max(sm.max(), control_margins(problem, U, tighten=m.tighten).max()))


def active_features(problem, X):
    """``(N+1, P)`` active features of each polygon at each state of ``X``, as `geometry.polygon_distance`
    finds them: ``e`` (``0 <= e < nv``) the edge ``e`` (closest point inside the edge, or the state is
    inside the polygon: the edge of largest separation), ``nv + j`` the vertex ``j``."""
    out = np.zeros((X.shape[0], len(problem.polygons)), dtype=np.int64)
    for p, verts in enumerate(problem.polygons):
        verts = np.asarray(verts, float)
        nv = len(verts)
        a, e = verts, np.roll(verts, -1, axis=0) - verts
        elen2 = np.sum(e * e, axis=1)
        normal = np.column_stack([e[:, 1], -e[:, 0]]) / np.sqrt(elen2)[:, None]
        for k, x in enumerate(X):
            rel = x[:2] - a
            sep = np.sum(normal * rel, axis=1)
            if np.all(sep <= 0.0):
                out[k, p] = int(np.argmax(sep))
                continue
            t = np.clip(np.sum(rel * e, axis=1) / elen2, 0.0, 1.0)
            i = int(np.argmin(np.sum((rel - t[:, None] * e) ** 2, axis=1)))
            out[k, p] = i if 0.0 < t[i] < 1.0 else nv + (i if t[i] == 0.0 else (i + 1) % nv)
    return out


# ---------------------------------------------------------------- the NLP
@dataclass
class OracleResult:
    """What `solve_oracle` returns; ``cost`` and ``max_constraint`` are the project kernels' values at
    the solution (its controls rolled out with `model.rollout`)."""

    method: str
    cost: float             # ilqr.plan_tracking_cost of the solution
    ipopt_cost: float       # IPOPT's objective at the solution (the same cost in CasADi)
    start_cost: float       # plan_tracking_cost of the start plan
    max_constraint: float   # own_max_constraint of the solution (<= 0: its chance constraints hold)
    start_max_constraint: float  # the same for the start plan
    status: str             # IPOPT's return status of the last solve
    success: bool
    iterations: int         # IPOPT iterations over all solves
    solves: int             # NLPs solved (more than one when the active features changed)
    features_changed: int   # polygon features active at the solution that differ from the last NLP's
    defect: float           # max |X_ipopt - rollout(U_ipopt)|: how exactly IPOPT met the dynamics
    states: np.ndarray      # (N+1, 4) the rolled-out solution
    controls: np.ndarray    # (N, 2)
    cov: np.ndarray         # (N+1, 4, 4) the method's belief along it
    seconds: float

    @property
    def gap(self):
        """How much higher the start plan's cost is than the oracle's, relative to the oracle's; NaN where
        the oracle's cost is below `GAP_FLOOR` (a relative gap of two costs near 0 says nothing)."""
        return (self.start_cost - self.cost) / self.cost if self.cost > GAP_FLOOR else float("nan")

    @property
    def settled(self):
        """Whether the last NLP was built with the polygon features active at its solution (else its
        solution answers a neighbouring problem, after ``rounds`` NLPs)."""
        return self.features_changed == 0


def _polygon_value(ca, px, py, verts, feature):
    """The signed distance of ``(px, py)`` to one feature of a convex CCW polygon (see `active_features`)."""
    nv = len(verts)
    if feature < nv:
        a, b = verts[feature], verts[(feature + 1) % nv]
        e = b - a
        n = np.array([e[1], -e[0]]) / np.linalg.norm(e)
        return n[0] * (px - a[0]) + n[1] * (py - a[1])
    v = verts[feature - nv]
    return ca.sqrt((px - v[0]) ** 2 + (py - v[1]) ** 2)


def _build(problem, method, features):
    """The NLP dict, bounds and the unpacking of its variable vector ``[U, X_1..N, s_1..N]``."""
    ca = _casadi()
    N = problem.horizon
    belief = method.tighten and method.covariance != COV_NONE
    z = problem.z if method.tighten else 0.0
    clamp = motion_clamp(problem, method)
    f = casadi_dynamics(problem.dt, problem.wheelbase, clamp)
    step = casadi_belief_step(problem, method.covariance, clamp) if belief else None
    U = ca.SX.sym("U", NU, N)
    Xs = ca.SX.sym("X", NX, N)
    S = ca.SX.sym("S", NS, N) if belief else ca.SX.zeros(NS, 0)
    X = ca.horzcat(ca.DM(np.asarray(problem.x0, float)), Xs)
    s_prev = ca.DM(pack(problem.cov0))
    ref, Q, Rm = problem.ref, problem.Q, ca.DM(np.asarray(problem.R, float))
    J = 0.0
    eq, ineq, priors = [], [], []
    xsym = ca.SX.sym("x", NX)
    polys = [np.asarray(v, float) for v in problem.polygons]
    for k in range(N + 1):
        e = X[:, k] - ca.DM(ref[k])
        J += e.T @ ca.DM(Q[k]) @ e
        if k < N:
            J += U[:, k].T @ Rm @ U[:, k]
            eq.append(X[:, k + 1] - f(X[:, k], U[:, k], ca.DM.zeros(NW)))
            if belief:
                s_next, prior_next = step(s_prev, X[:, k], U[:, k], X[:, k + 1])
                eq.append(S[:, k] - s_next)
                priors.append(prior_next)
                s_prev = S[:, k]
        if k == 0:
            continue
        # the tightening's covariance: the variables (Sigma^m, or Sigma^p open loop), or CILQG-CL's prior
        Sigma = None if not belief else _unpack(ca, priors[k - 1] if method.covariance == COV_PRIOR else S[:, k - 1])
        values = [(problem.poly_margin[p] - _polygon_value(ca, xsym[0], xsym[1], v, features[k, p]), None)
                  for p, v in enumerate(polys)]
        for j in range(len(problem.mov_margin)):
            d = xsym[:2] - ca.DM(problem.mov_mean[j, k])
            values.append((problem.mov_margin[j] - ca.sqrt(d.T @ d), problem.mov_cov[j, k]))
        for g, extra in values:
            gx = ca.substitute(g, xsym, X[:, k])
            if belief:
                G = ca.substitute(ca.jacobian(g, xsym), xsym, X[:, k])
                P = Sigma if extra is None else Sigma + ca.diagcat(ca.DM(extra), ca.DM.zeros(2, 2))
                gx = gx + z * ca.sqrt(G @ P @ G.T)
            ineq.append(gx)
    w = ca.veccat(U, Xs, S)
    g = ca.vertcat(*eq, *ineq)
    n_eq = sum(c.shape[0] for c in eq)
    u_lo, u_hi = control_bounds(problem, method)
    lbx = np.concatenate([np.tile(u_lo, N), np.tile([-np.inf, -np.inf, 0.0, -np.inf], N), np.full(S.numel(), -np.inf)])
    ubx = np.concatenate([np.tile(u_hi, N), np.full(N * NX + S.numel(), np.inf)])
    lbg = np.concatenate([np.zeros(n_eq), np.full(len(ineq), -np.inf)])
    ubg = np.zeros(n_eq + len(ineq))
    return {"x": w, "f": J, "g": g}, (lbx, ubx, lbg, ubg), belief


def _vector(problem, method, X, U, belief):
    parts = [U.reshape(-1), X[1:].reshape(-1)]
    if belief:  # the variables hold the propagated belief: Sigma^m (CILQG-CL tightens with its prior)
        carried = COV_CLOSED if method.covariance == COV_PRIOR else method.covariance
        parts.append(pack(covariance_along(problem, X, U, carried, motion_clamp(problem, method))[1:]).reshape(-1))
    return np.concatenate(parts)


IPOPT_OPTIONS = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.max_iter": 3000,
                 "ipopt.tol": 1e-9, "ipopt.constr_viol_tol": 1e-9, "ipopt.acceptable_tol": 1e-7,
                 "ipopt.acceptable_constr_viol_tol": 1e-8, "ipopt.bound_push": 1e-8, "ipopt.bound_frac": 1e-8}


def solve_oracle(problem, method, states, controls, rounds=3, options=None):
    """Solve the belief-coupled NLP of ``problem`` and ``method`` with IPOPT from the plan
    ``(states, controls)``; an `OracleResult` judged by the project's kernels.

    ``rounds``: at most this many NLPs, each from the last solution, while the polygon features
    active at the solution differ from those the NLP was built with.  ``options``: extra CasADi /
    IPOPT options (``{"ipopt.max_iter": 100}``).  Raises `OracleUnavailable` without CasADi.
    """
    ca = _casadi()
    m = get_method(method) if isinstance(method, str) else method
    t0 = time.perf_counter()
    X = np.ascontiguousarray(states, float)
    U = np.ascontiguousarray(controls, float)
    start_cost = float(plan_tracking_cost(X, U, problem.ref, problem.Q, problem.R))
    start_max = own_max_constraint(problem, m, X, U)
    features = active_features(problem, X)
    opts = dict(IPOPT_OPTIONS, **(options or {}))
    iterations = solves = 0
    N = problem.horizon
    for _ in range(max(1, rounds)):
        nlp, (lbx, ubx, lbg, ubg), belief = _build(problem, m, features)
        solver = ca.nlpsol("oracle", "ipopt", nlp, opts)
        sol = solver(x0=_vector(problem, m, X, U, belief), lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        stats = solver.stats()
        solves += 1
        iterations += int(stats.get("iter_count", 0))
        wopt = np.asarray(sol["x"]).ravel()
        U = np.ascontiguousarray(wopt[:N * NU].reshape(N, NU))
        X_ipopt = np.vstack([problem.x0, wopt[N * NU:N * (NU + NX)].reshape(N, NX)])
        X = np.empty((N + 1, NX))
        rollout(np.ascontiguousarray(problem.x0, float), U, problem.dt, problem.wheelbase, motion_clamp(problem, m), X)
        new = active_features(problem, X)
        changed = int(np.sum(new[1:] != features[1:]))
        features = new
        if changed == 0:
            break
    cost = float(plan_tracking_cost(X, U, problem.ref, problem.Q, problem.R))
    return OracleResult(method=m.name, cost=cost, ipopt_cost=float(sol["f"]), start_cost=start_cost,
                        max_constraint=own_max_constraint(problem, m, X, U), start_max_constraint=start_max,
                        status=str(stats.get("return_status", "")), success=bool(stats.get("success", False)),
                        iterations=iterations, solves=solves, features_changed=changed,
                        defect=float(np.abs(X_ipopt - X).max()), states=X, controls=U,
                        cov=own_covariance(problem, m, X, U), seconds=time.perf_counter() - t0)
