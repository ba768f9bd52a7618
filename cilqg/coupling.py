"""The belief's first-order dependence on the plan (notes N31): Algorithm 2 linearized, the chance
constraints exact to first order, and their gradient in every state and control.

The tightening ``gamma_{k,i} = Phi^-1(p) sqrt(G_i(x_k) (Sigma_k + Sigma_obs) G_i(x_k)^T)`` depends on the
whole nominal: ``Sigma_k`` through Algorithm 2 on every ``(x_j, u_j)``, ``j < k`` (``A``, ``W`` and the
speed-dependent measurement noise, notes N3), and ``G_i`` on ``x_k`` itself.  Algorithm 1 freezes it
along the nominal (Algorithm 3) but for the uniform speed term of notes N17.  Here the covariance
the constraints use, ``sigma_k`` (its upper triangle, 10 numbers), is followed as a deviation ``ds_k``::

    Sigma_{k+1} = Phi(Sigma_k, x_k, u_k)                          (`belief_step`: Algorithm 2's step)
    ds_{k+1} = T_k ds_k + D_k [dx_k; du_k],   T_k ds = M_k ds M_k^T,  M_k = (I - K') A_k (I - K)

(`linearize_belief`: the Joseph form is stationary in the gain, so only the congruence by ``M_k``
acts on ``ds``; ``D_k`` is a central difference of ``Phi`` at fixed ``Sigma_k``), and each chance
constraint is linear in ``(x_k, ds_k)`` (`augmented_constraints`)::

    c_{k,i} = G_i x_k + m_i + gamma_{k,i} + s_{k,i} . ds_k + h_{k,i} . (p_k - p_bar_k)
    s_{k,i} = Phi^-1(p)^2 G_i^T G_i / (2 gamma)     (packed)      h = d gamma / d p at fixed Sigma

The refinement (`cilqg.refine`) runs iLQR on that model; the KKT test (`cilqg.kkt`) takes the
constraints' gradients from it (`constraint_gradient`, the adjoint of the linearized recursion).
"""
import numpy as np

from .jit import njit
from .belief import COV_CLOSED, COV_PRIOR, covariance_along, kalman_prior, kalman_update_call
from .chance import chance_constraint, state_constraints_call
from .linalg import is_diagonal, motion_entries
from .model import NU, NW, NX, clamped_acceleration, jacobians_at, measurement_covariance_at_speed

NS = 10                                   # packed covariance: the upper triangle of a 4x4
NZ = NX + NS                              # the state augmented with it
PI = np.array([0, 0, 0, 0, 1, 1, 1, 2, 2, 3])
PJ = np.array([0, 1, 2, 3, 1, 2, 3, 2, 3, 3])
FD_STEP = 1e-6  # relative step of the central differences of Algorithm 2's step and the constraint gradients


@njit
def step_scratch():
    """The scratch arrays of `belief_step`, allocated once per caller."""
    return (np.empty((1, NX, NX)), np.empty((1, NX, NU)), np.empty((1, NX, NW)), np.empty((8, NX, NX)),
            np.empty((NX, NW)))


@njit
def belief_step(S, v, th, a, de, first, mode, dt, wheelbase, clamp, sigma_w, sigma_v, floor, out, K1, K2, A, scratch):
    """Algorithm 2's step from the covariance ``S`` the constraints use at step ``k`` to the next, ``out``.

    COV_CLOSED: prior then the update at ``v_{k+1} = v + a T``.  COV_PRIOR: ``S`` is a prior; the
    update at ``v`` comes first (not at ``first``, where ``S`` is the initial belief), then the prior.
    COV_OPEN: the prior only.  ``K1``/``K2`` receive the gains of the updates before and after the
    prior (zero where there is none), ``A`` the Jacobian.  Returns False if an update was singular.
    ``scratch`` is `step_scratch`'s; ``clamp``: `model.jacobians_at` (notes N30).
    """
    A1, B1, W1, blk, t3 = scratch
    jacobians_at(v, th, a, de, dt, wheelbase, clamp, A1, B1, W1, 0)
    A[:] = A1[0]
    Sm, R, IKH, Sd, Sinv, t4, krk, Sp = blk[0], blk[1], blk[2], blk[3], blk[4], blk[5], blk[6], blk[7]
    K1[:] = 0.0
    K2[:] = 0.0
    ok, diagonal = True, is_diagonal(sigma_v)
    Sm[:] = S
    if mode == COV_PRIOR and not first:
        measurement_covariance_at_speed(v, sigma_v, floor, R)
        ok = kalman_update_call(S, R, Sm, K1, IKH, Sd, Sinv, t4, krk, diagonal)
    kalman_prior(Sm, motion_entries(A1, 0), W1[0], sigma_w, Sp, t4, t3, krk)
    out[:] = Sp
    if mode == COV_CLOSED:
        measurement_covariance_at_speed(v + clamped_acceleration(a, v, dt, clamp)[0] * dt, sigma_v, floor, R)
        ok = kalman_update_call(Sp, R, out, K2, IKH, Sd, Sinv, t4, krk, diagonal) and ok
    return ok


@njit
def linearize_belief(X, U, Sigma, mode, dt, wheelbase, clamp, sigma_w, sigma_v, floor, T, D):
    """``T[k]`` ``(10, 10)`` and ``D[k]`` ``(10, 6)`` of ``ds_{k+1} = T_k ds_k + D_k [dx_k; du_k]`` along the
    nominal ``(X, U)`` with its covariances ``Sigma`` (Algorithm 2 in ``mode``)."""
    K1, K2, A, M, tmp = np.empty((NX, NX)), np.empty((NX, NX)), np.empty((NX, NX)), np.empty((NX, NX)), \
        np.empty((NX, NX))
    Sp, Sm = np.empty((NX, NX)), np.empty((NX, NX))
    q, scratch = np.empty(4), step_scratch()
    for k in range(U.shape[0]):
        belief_step(Sigma[k], X[k, 2], X[k, 3], U[k, 0], U[k, 1], k == 0, mode, dt, wheelbase, clamp, sigma_w, sigma_v,
                    floor, Sp, K1, K2, A, scratch)
        for i in range(NX):                               # M = (I - K2) A (I - K1)
            for j in range(NX):
                s = 0.0
                for c in range(NX):
                    s += A[i, c] * ((1.0 if c == j else 0.0) - K1[c, j])
                tmp[i, j] = s
        for i in range(NX):
            for j in range(NX):
                s = 0.0
                for c in range(NX):
                    s += ((1.0 if i == c else 0.0) - K2[i, c]) * tmp[c, j]
                M[i, j] = s
        for n in range(NS):                               # T ds = pack(M unpack(ds) M^T)
            a_, b_ = PI[n], PJ[n]
            for mm in range(NS):
                i, j = PI[mm], PJ[mm]
                T[k, n, mm] = M[a_, i] * M[b_, j] + (M[a_, j] * M[b_, i] if i != j else 0.0)
        D[k] = 0.0
        q[0], q[1], q[2], q[3] = X[k, 2], X[k, 3], U[k, 0], U[k, 1]
        for c in range(4):                                # columns v, theta (states 2, 3), a, delta (controls)
            h = FD_STEP * max(1.0, abs(q[c]))
            q[c] += h
            belief_step(Sigma[k], q[0], q[1], q[2], q[3], k == 0, mode, dt, wheelbase, clamp, sigma_w, sigma_v,
                        floor, Sp, K1, K2, tmp, scratch)
            q[c] -= 2.0 * h
            belief_step(Sigma[k], q[0], q[1], q[2], q[3], k == 0, mode, dt, wheelbase, clamp, sigma_w, sigma_v,
                        floor, Sm, K1, K2, tmp, scratch)
            q[c] += h
            col = c + 2
            for n in range(NS):
                D[k, n, col] = (Sp[PI[n], PJ[n]] - Sm[PI[n], PJ[n]]) / (2.0 * h)


@njit
def augmented_constraints(X, Sigma, obstacles, z, backoff, Ga, ma):
    """The state constraints of the refinement: ``c = Ga[k, i] . (x_k, ds_k) + ma[k, i] <= 0`` at ``k = 1..N``."""
    nc = Ga.shape[1]
    G, m, g, gam, dgv = np.empty((nc, NX)), np.empty(nc), np.empty(nc), np.empty(nc), np.empty(nc)
    extra, tight, zero4 = np.empty((nc, 2, 2)), np.empty(nc, np.bool_), np.zeros((NX, NX))
    xs, Gp, Gm, ep, tp, pos = np.empty(NX), np.empty((nc, NX)), np.empty((nc, NX)), np.empty((nc, 2, 2)), \
        np.empty(nc, np.bool_), np.empty(2)
    Ga[:] = 0.0
    ma[:] = 0.0
    for k in range(1, X.shape[0]):
        chance_constraint(X[k], k, Sigma[k], zero4, z, obstacles, G, m, gam, dgv, extra, tight, g)
        for i in range(nc):
            for a in range(NX):
                Ga[k, i, a] = G[i, a]
            ma[k, i] = m[i] + gam[i]
            if not tight[i] or gam[i] <= 0.0:
                continue
            ma[k, i] += backoff
            position_gradient(X[k], k, i, Sigma[k], extra, G, gam[i], z, obstacles, xs, g, Gp, Gm, ep, tp, pos)
            for a in range(2):
                Ga[k, i, a] += pos[a]
                ma[k, i] -= pos[a] * X[k, a]
            w = z * z / (2.0 * gam[i])
            for n in range(NS):
                Ga[k, i, NX + n] = w * G[i, PI[n]] * G[i, PJ[n]] * (1.0 if PI[n] == PJ[n] else 2.0)


@njit
def position_gradient(x, k, i, Sigma, extra, G, gamma, z, obstacles, xs, g, Gp, Gm, ep, tp, out):
    """``out = d gamma_i / d(px, py)`` at fixed ``Sigma`` (``G`` and ``gamma`` of Algorithm 3 at ``x``):
    ``z^2 G (Sigma + Sigma_obs) (dG/dp)^T / gamma``, ``dG/dp`` a central difference of the constraint
    gradient (`chance.state_constraints`; ``xs, g, Gp, Gm, ep, tp`` are its scratch)."""
    for a in range(2):
        h = FD_STEP * max(1.0, abs(x[a]))
        xs[:] = x
        xs[a] += h
        state_constraints_call(xs, k, obstacles, g, Gp, ep, tp)
        xs[a] -= 2.0 * h
        state_constraints_call(xs, k, obstacles, g, Gm, ep, tp)
        s = 0.0
        for b in range(NX):
            sb = 0.0
            for c in range(NX):
                sb += (Sigma[b, c] + (extra[i, b, c] if b < 2 and c < 2 else 0.0)) * G[i, c]
            s += sb * (Gp[i, b] - Gm[i, b]) / (2.0 * h)
        out[a] = z * z * s / gamma


@njit
def constraint_gradient(Ga, T, D, lam, grad_x, grad_u):
    """``grad_x = dPsi/dX``, ``grad_u = dPsi/dU`` of ``Psi = sum_{k>=1,i} lam[k, i] c_{k,i}``, the chance
    constraints of `augmented_constraints` with ``ds`` of `linearize_belief`: one reverse sweep of the
    linearized Algorithm 2 (``a`` the adjoint of ``ds_k``)::

        grad_x[k] += sum_i lam G_i + h_i        a += sum_i lam s_i
        [grad_x[k-1]; grad_u[k-1]] += D_{k-1}^T a        a <- T_{k-1}^T a

    ``D`` takes the next speed as ``v_k + a_k T`` (the model's), so these are derivatives along
    rollouts: `kkt.reduced_gradient` of them is the constraints' gradient in the controls.
    """
    N = T.shape[0]
    grad_x[:] = 0.0
    grad_u[:] = 0.0
    adj, nxt = np.zeros(NS), np.empty(NS)
    for k in range(N, 0, -1):
        for i in range(lam.shape[1]):
            w = lam[k, i]
            if w == 0.0:
                continue
            for a in range(NX):
                grad_x[k, a] += w * Ga[k, i, a]
            for n in range(NS):
                adj[n] += w * Ga[k, i, NX + n]
        for c in range(NX + NU):
            s = 0.0
            for n in range(NS):
                s += D[k - 1, n, c] * adj[n]
            if c < NX:
                grad_x[k - 1, c] += s
            else:
                grad_u[k - 1, c - NX] += s
        for m in range(NS):
            s = 0.0
            for n in range(NS):
                s += T[k - 1, n, m] * adj[n]
            nxt[m] = s
        adj[:] = nxt


def first_order_model(problem, X, U, mode, z, clamp=0.0):
    """The first-order model of `problem` (a `cilqg.problem.Problem`) along the plan ``(X, U)``, with
    the belief of covariance ``mode``, tightening factor ``z`` (0: none) and the motion's ``clamp``
    (`model.jacobians_at`): ``(Sigma, T, D, Ga, ma)``,
    Algorithm 2 (`belief.covariance_along`), its linearization (`linearize_belief`; zeros without a
    tightening) and the constraints (`augmented_constraints`, no back-off)."""
    N, nc = U.shape[0], len(problem.constraint_names())
    X, U = np.ascontiguousarray(X, float), np.ascontiguousarray(U, float)
    Sigma = covariance_along(problem, X, U, mode, clamp)
    T, D = np.zeros((N, NS, NS)), np.zeros((N, NS, NX + NU))
    if z > 0.0:
        linearize_belief(X, U, Sigma, mode, float(problem.dt), float(problem.wheelbase), float(clamp),
                         np.ascontiguousarray(problem.sigma_w, float), np.ascontiguousarray(problem.sigma_v, float),
                         float(problem.meas_floor), T, D)
    Ga, ma = np.empty((N + 1, nc, NZ)), np.empty((N + 1, nc))
    augmented_constraints(X, Sigma, problem.obstacle_arrays(), float(z), 0.0, Ga, ma)
    return Sigma, T, D, Ga, ma
