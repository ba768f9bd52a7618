"""Kinematic bicycle model of Sec. V (`eq:model`, ERRATA items 5-6) and the measurement model.

State ``x = [px, py, v, theta]``, control ``u = [a, delta]``, noise ``w = [w_a, w_kappa]``
entering the acceleration and the curvature ``kappa = tan(delta) / L``.  Over one sampling time
``T`` the vehicle travels ``d = v T + 1/2 (a + w_a) T^2`` on an arc of curvature ``k = kappa + w_kappa``;
with ``phi = k d`` the turned angle::

    px' = px + d (cos(theta) S(phi) - sin(theta) C(phi))     # = px + (sin(theta+phi) - sin theta) / k
    py' = py + d (sin(theta) S(phi) + cos(theta) C(phi))     # = py + (cos theta - cos(theta+phi)) / k
    v'  = v + (a + w_a) T
    theta' = theta + phi

with ``S(phi) = sin(phi)/phi`` and ``C(phi) = (1 - cos(phi))/phi``.  Written this way the straight
line limit ``k -> 0`` is smooth: ``S`` and ``C`` (and their derivatives) switch to their Taylor
series near ``phi = 0``, in the model and in its Jacobians alike.

Measurement (ERRATA item 2): ``y = x + v m`` with ``m ~ N(0, Sigma_v)``, so ``H = I``,
``V = v I`` and ``R = v^2 Sigma_v`` (plus a small noise floor, so that ``S`` stays invertible at
``v -> 0``).

All kernels are ``numba.njit`` with explicit loops and write into preallocated arrays.
"""
import numpy as np
from numba import njit

NX = 4  # px, py, v, theta
NU = 2  # a, delta
NW = 2  # w_a, w_kappa

_SERIES = 1e-2  # |phi| below which S, C and their derivatives use their Taylor series


@njit(cache=True)
def arc_factors(phi):
    """``S = sin(phi)/phi``, ``C = (1-cos(phi))/phi`` and their derivatives ``S'``, ``C'``."""
    if abs(phi) < _SERIES:
        p2 = phi * phi
        s = 1.0 - p2 / 6.0 + p2 * p2 / 120.0
        c = phi * (0.5 - p2 / 24.0 + p2 * p2 / 720.0)
        ds = phi * (-1.0 / 3.0 + p2 / 30.0 - p2 * p2 / 840.0)
        dc = 0.5 - p2 / 8.0 + p2 * p2 / 144.0
    else:
        sp, cp = np.sin(phi), np.cos(phi)
        s = sp / phi
        c = (1.0 - cp) / phi
        ds = (phi * cp - sp) / (phi * phi)
        dc = (phi * sp - (1.0 - cp)) / (phi * phi)
    return s, c, ds, dc


@njit(cache=True)
def curvature(delta, wheelbase):
    """``kappa(delta) = tan(delta) / L``."""
    return np.tan(delta) / wheelbase


@njit(cache=True)
def dynamics(x, u, w, dt, wheelbase, out):
    """``out = f(x, u, w)``, one step of `eq:model` (ERRATA item 5)."""
    acc = u[0] + w[0]
    k = curvature(u[1], wheelbase) + w[1]
    d = x[2] * dt + 0.5 * acc * dt * dt
    phi = k * d
    s, c, _, _ = arc_factors(phi)
    ct, st = np.cos(x[3]), np.sin(x[3])
    out[0] = x[0] + d * (ct * s - st * c)
    out[1] = x[1] + d * (st * s + ct * c)
    out[2] = x[2] + acc * dt
    out[3] = x[3] + phi


@njit(cache=True)
def dynamics_jacobians(x, u, dt, wheelbase, A, B, W):
    """``A = df/dx``, ``B = df/du``, ``W = df/dw`` at ``w = 0`` (`eq:coefficient`)."""
    k = curvature(u[1], wheelbase)
    dk_ddelta = (1.0 + np.tan(u[1]) ** 2) / wheelbase  # sec^2(delta) / L
    d = x[2] * dt + 0.5 * u[0] * dt * dt
    phi = k * d
    s, c, ds, dc = arc_factors(phi)
    ct, st = np.cos(x[3]), np.sin(x[3])
    P = ct * s - st * c          # px' = px + d P(theta, phi)
    Qy = st * s + ct * c         # py' = py + d Qy(theta, phi)
    P_phi = ct * ds - st * dc
    Qy_phi = st * ds + ct * dc
    # d(d P)/d(d) along a change of d with fixed k: P + d P_phi k = P + phi P_phi
    Px_d = P + phi * P_phi
    Py_d = Qy + phi * Qy_phi
    half_t2 = 0.5 * dt * dt
    for i in range(NX):
        for j in range(NX):
            A[i, j] = 1.0 if i == j else 0.0
    A[0, 2] = dt * Px_d
    A[0, 3] = -d * Qy
    A[1, 2] = dt * Py_d
    A[1, 3] = d * P
    A[3, 2] = k * dt
    # acceleration enters d and v: the same column for u[0] and w[0]
    B[0, 0] = half_t2 * Px_d
    B[1, 0] = half_t2 * Py_d
    B[2, 0] = dt
    B[3, 0] = k * half_t2
    # curvature: d/dk of (d P, d Qy, phi) = (d^2 P_phi, d^2 Qy_phi, d)
    W[0, 1] = d * d * P_phi
    W[1, 1] = d * d * Qy_phi
    W[2, 1] = 0.0
    W[3, 1] = d
    for i in range(NX):
        W[i, 0] = B[i, 0]
        B[i, 1] = W[i, 1] * dk_ddelta


@njit(cache=True)
def measurement(x, m, out):
    """``y = h(x, m) = x + v m`` (ERRATA item 2)."""
    for i in range(NX):
        out[i] = x[i] + x[2] * m[i]


@njit(cache=True)
def measurement_jacobians(x, H, V):
    """``H = dh/dx = I`` and ``V = dh/dm = v I`` at ``m = 0``."""
    for i in range(NX):
        for j in range(NX):
            H[i, j] = 1.0 if i == j else 0.0
            V[i, j] = x[2] if i == j else 0.0


@njit(cache=True)
def measurement_covariance(x, sigma_v, floor, R):
    """``R = V Sigma_v V^T + floor I = v^2 Sigma_v + floor I`` (ERRATA items 1-2)."""
    v2 = x[2] * x[2]
    for i in range(NX):
        for j in range(NX):
            R[i, j] = v2 * sigma_v[i, j] + (floor if i == j else 0.0)


@njit(cache=True)
def rollout(x0, U, dt, wheelbase, X):
    """Noise-free forward simulation ``x_{k+1} = f(x_k, u_k, 0)`` from ``x0`` (Algorithm 1, line 1)."""
    w = np.zeros(NW)
    for i in range(NX):
        X[0, i] = x0[i]
    for k in range(U.shape[0]):
        dynamics(X[k], U[k], w, dt, wheelbase, X[k + 1])


# ---------------------------------------------------------------- numpy-facing conveniences

def step(x, u, w=None, *, dt, wheelbase):
    """One model step for callers outside the kernels (simulator, EKF, tests)."""
    out = np.empty(NX)
    dynamics(np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(u, dtype=float),
             np.zeros(NW) if w is None else np.ascontiguousarray(w, dtype=float), dt, wheelbase, out)
    return out


def jacobians(x, u, *, dt, wheelbase):
    """``(A, B, W)`` at ``(x, u, w = 0)`` as new arrays."""
    A, B, W = np.empty((NX, NX)), np.empty((NX, NU)), np.empty((NX, NW))
    dynamics_jacobians(np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(u, dtype=float),
                       dt, wheelbase, A, B, W)
    return A, B, W


def measure(x, m):
    out = np.empty(NX)
    measurement(np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(m, dtype=float), out)
    return out


def measurement_matrices(x):
    """``(H, V)`` at ``x``."""
    H, V = np.empty((NX, NX)), np.empty((NX, NX))
    measurement_jacobians(np.ascontiguousarray(x, dtype=float), H, V)
    return H, V


def measurement_noise(x, sigma_v, floor):
    """``R(x)`` of the measurement model at state ``x``."""
    R = np.empty((NX, NX))
    measurement_covariance(np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(sigma_v, dtype=float),
                           float(floor), R)
    return R
