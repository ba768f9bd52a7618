"""Kinematic bicycle model of Sec. V (`eq:model`, notes N5-N6) and the measurement model.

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

Measurement (notes N2): ``y = x + v m`` with ``m ~ N(0, Sigma_v)``, so ``H = I``,
``V = v I`` and ``R = v^2 Sigma_v`` (plus a small noise floor, so that ``S`` stays invertible at
``v -> 0``).

All kernels are ``numba.njit`` with explicit loops and write into preallocated arrays.  Three rules
keep the per-step loops (here and in `belief`, `chance`, `ilqr`) fast on these tiny blocks:

* small per-step kernels are ``inline='always'``: a call with many array arguments costs about as
  much as their arithmetic.  Being compiled into their callers, they make the numba cache stale
  when edited (it only tracks a function's own file): clear the caches after editing one;
* per-step code reads trajectories by index (``X[k, a]``, or kernels taking ``X, U, k``) or
  through scalars read once, not through row views ``X[k]`` inside the loop;
* a kernel that takes a named tuple of arrays (``ilqr.Constraints``, ``chance.Obstacles``, ...)
  reads the arrays it loops over into locals first: a field read inside a loop can cost a
  reference count update at every read.
"""
import math

import numpy as np

from .jit import njit

NX = 4  # px, py, v, theta
NU = 2  # a, delta
NW = 2  # w_a, w_kappa

_SERIES = 1e-2  # |phi| below which S, C and their derivatives use their Taylor series
_CLAMP_FREE = 8.0  # z above which the motion under the clamp is the plain model (its corrections < 1e-15)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


@njit(inline='always')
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


@njit(inline='always')
def curvature(delta, wheelbase):
    """``kappa(delta) = tan(delta) / L``."""
    return np.tan(delta) / wheelbase


@njit(inline='always')
def clamped_acceleration(a, v, dt, clamp):
    """The acceleration of the motion under the truth's non-reversing clamp, by moments (notes N30).

    The truth applies ``y = max(a + w_a, -v/T)`` with ``w_a ~ N(0, sigma_a^2)`` (N23).  With
    ``z = (a + v/T) / sigma_a`` (how far the command lies above the clamp), ``m1 = z Phi(z) + phi(z)``
    and ``r = (z^2 + 1) Phi(z) + z phi(z) - m1^2`` (the censored normal's moments)::

        h    = E[y] = a + sigma_a (phi(z) - z Phi(-z))      h_a = dh/da = Phi(z)
        h_v  = dh/dv = -Phi(-z) / T                         h_vv = dh_v/dv = phi(z) / (sigma_a T^2)
        g    = std(y) / sigma_a = sqrt(r)                   g_v = dg/dv = m1 Phi(-z) / (g sigma_a T)

    The model's motion is the mean, ``h``, and the noise enters with the gain ``g``, so that the
    one-step covariance holds the clamped acceleration's variance.  Returns ``(h, h_a, h_v, h_vv, g,
    g_v)``; ``clamp = sigma_a``: 0 (the paper's model) or ``z >= 8`` gives the plain ``(a, 1, 0, 0, 1, 0)``.
    """
    if clamp <= 0.0:
        return a, 1.0, 0.0, 0.0, 1.0, 0.0
    z = (a + v / dt) / clamp
    if z >= _CLAMP_FREE:
        return a, 1.0, 0.0, 0.0, 1.0, 0.0
    pdf = _INV_SQRT_2PI * math.exp(-0.5 * z * z)
    tail = 0.5 * math.erfc(z / math.sqrt(2.0))  # Phi(-z)
    cdf = 0.5 * math.erfc(-z / math.sqrt(2.0))  # Phi(z)
    m1 = z * cdf + pdf
    r = max((z * z + 1.0) * cdf + z * pdf - m1 * m1, 0.0)
    g = math.sqrt(r)
    g_v = m1 * tail / (g * clamp * dt) if g > 0.0 else 0.0
    return a + clamp * (pdf - z * tail), cdf, -tail / dt, pdf / (clamp * dt * dt), g, g_v


@njit(inline='always')
def arc_step(px, py, v, theta, acc, k, dt):
    """`eq:model` on scalars: the state after one step with acceleration ``acc``, curvature ``k``."""
    d = v * dt + 0.5 * acc * dt * dt
    phi = k * d
    s, c, _, _ = arc_factors(phi)
    ct, st = np.cos(theta), np.sin(theta)
    return px + d * (ct * s - st * c), py + d * (st * s + ct * c), v + acc * dt, theta + phi


@njit
def dynamics(x, u, w, dt, wheelbase, out):
    """``out = f(x, u, w)``, one step of `eq:model` (notes N5)."""
    out[0], out[1], out[2], out[3] = arc_step(x[0], x[1], x[2], x[3], u[0] + w[0],
                                              curvature(u[1], wheelbase) + w[1], dt)


@njit(inline='always')
def advance(X, U, k, dt, wheelbase, clamp):
    """``X[k+1] = f(X[k], U[k], 0)`` in place along a trajectory; with ``clamp = sigma_a > 0`` the mean
    motion under the truth's clamp, the acceleration `clamped_acceleration`'s ``h`` (notes N30)."""
    h = clamped_acceleration(U[k, 0], X[k, 2], dt, clamp)[0]
    X[k + 1, 0], X[k + 1, 1], X[k + 1, 2], X[k + 1, 3] = arc_step(
        X[k, 0], X[k, 1], X[k, 2], X[k, 3], h, curvature(U[k, 1], wheelbase), dt)


@njit(inline='always')
def arc_terms(v, theta, a, delta, dt, wheelbase):
    """Terms shared by the Jacobians at ``w = 0``: ``k, d, phi, cos theta, sin theta`` and
    ``P = cos(theta) S - sin(theta) C``, ``Qy = sin(theta) S + cos(theta) C`` with their
    ``phi``-derivatives ``P_phi``, ``Qy_phi`` (``px' = px + d P``, ``py' = py + d Qy``)."""
    k = curvature(delta, wheelbase)
    d = v * dt + 0.5 * a * dt * dt
    phi = k * d
    s, c, ds, dc = arc_factors(phi)
    ct, st = np.cos(theta), np.sin(theta)
    return k, d, phi, ct, st, ct * s - st * c, st * s + ct * c, ct * ds - st * dc, st * ds + ct * dc


@njit(inline='always')
def jacobians_at(v, theta, a, delta, dt, wheelbase, clamp, A, B, W, j):
    """``A[j] = df/dx``, ``B[j] = df/du``, ``W[j] = df/dw`` at ``(v, theta, a, delta)``, ``w = 0``
    (`eq:coefficient`; they do not depend on ``px, py``).

    With ``clamp = sigma_a > 0`` they are those of the motion under the clamp (notes N30): the
    acceleration is `clamped_acceleration`'s ``h``, its column ``c = df/dacc`` enters ``B`` with
    ``h_a = Phi(z)`` and ``W`` with ``g``, and ``A``'s speed column gains ``h_v c`` (``A[2, 2] = Phi(z)``).
    """
    h, h_a, h_v, _, g, _ = clamped_acceleration(a, v, dt, clamp)
    k, d, phi, _, _, P, Qy, P_phi, Qy_phi = arc_terms(v, theta, h, delta, dt, wheelbase)
    dk_ddelta = (1.0 + np.tan(delta) ** 2) / wheelbase  # sec^2(delta) / L
    # d(d P)/d(d) along a change of d with fixed k: P + d P_phi k = P + phi P_phi
    Px_d = P + phi * P_phi
    Py_d = Qy + phi * Qy_phi
    half_t2 = 0.5 * dt * dt
    for i in range(NX):
        for b in range(NX):
            A[j, i, b] = 1.0 if i == b else 0.0
    A[j, 0, 2] = dt * Px_d
    A[j, 0, 3] = -d * Qy
    A[j, 1, 2] = dt * Py_d
    A[j, 1, 3] = d * P
    A[j, 3, 2] = k * dt
    # acceleration enters d and v: the same column for u[0] and w[0]
    W[j, 0, 0] = half_t2 * Px_d
    W[j, 1, 0] = half_t2 * Py_d
    W[j, 2, 0] = dt
    W[j, 3, 0] = k * half_t2
    # curvature: d/dk of (d P, d Qy, phi) = (d^2 P_phi, d^2 Qy_phi, d)
    W[j, 0, 1] = d * d * P_phi
    W[j, 1, 1] = d * d * Qy_phi
    W[j, 2, 1] = 0.0
    W[j, 3, 1] = d
    for i in range(NX):
        B[j, i, 0] = W[j, i, 0]
        B[j, i, 1] = W[j, i, 1] * dk_ddelta
    if h_v != 0.0:  # under the clamp (notes N30)
        for i in range(NX):
            c = W[j, i, 0]
            A[j, i, 2] += h_v * c
            B[j, i, 0] = h_a * c
            W[j, i, 0] = g * c


@njit
def dynamics_jacobians(x, u, dt, wheelbase, clamp, A, B, W):
    """``A = df/dx``, ``B = df/du``, ``W = df/dw`` at ``w = 0`` (`eq:coefficient`): `jacobians_at`
    for one state."""
    A1, B1, W1 = np.empty((1, NX, NX)), np.empty((1, NX, NU)), np.empty((1, NX, NW))
    jacobians_at(x[2], x[3], u[0], u[1], dt, wheelbase, clamp, A1, B1, W1, 0)
    A[:] = A1[0]
    B[:] = B1[0]
    W[:] = W1[0]


@njit(inline='always')
def arc_factors_second(phi):
    """``S''`` and ``C''`` of ``S = sin(phi)/phi``, ``C = (1-cos(phi))/phi`` (series near 0)."""
    if abs(phi) < _SERIES:
        p2 = phi * phi
        return -1.0 / 3.0 + p2 / 10.0 - p2 * p2 / 168.0, phi * (-0.25 + p2 / 36.0 - p2 * p2 / 960.0)
    sp, cp = np.sin(phi), np.cos(phi)
    p3 = phi * phi * phi
    return ((2.0 - phi * phi) * sp - 2.0 * phi * cp) / p3, ((phi * phi - 2.0) * cp - 2.0 * phi * sp + 2.0) / p3


@njit(inline='always')
def speed_jacobians(v, theta, a, delta, dt, wheelbase, clamp, dA, dW):
    """``dA = dA/dv``, ``dW = dW/dv`` of `eq:coefficient` (Algorithm 2's tangent along the speed).

    ``d = v T + h T^2/2`` and ``phi = k d`` move with ``v`` (``e = dd/dv = T + h_v T^2/2``,
    ``dphi/dv = k e``; without the clamp ``h = a``, ``e = T``), so with ``P_pp = cos(theta) S'' -
    sin(theta) C''`` (``Qy_pp`` alike) and ``Px_d = P + phi P_phi``::

        dPx_d/dv = k e (2 P_phi + phi P_pp)        dPy_d/dv = k e (2 Qy_phi + phi Qy_pp)
        dA[0, 2] = e dPx_d/dv    dA[0, 3] = -e Py_d    dA[1, 2] = e dPy_d/dv    dA[1, 3] = e Px_d
        dW[:, 0] = T^2/2 (dPx_d/dv, dPy_d/dv, 0, 0)
        dW[:, 1] = (d e (2 P_phi + phi P_pp), d e (2 Qy_phi + phi Qy_pp), 0, e)
    and every other entry (the identity, ``A[3, 2] = k T``, ``W[2, 0] = T``) is constant in ``v``.
    Under the clamp (notes N30: ``A[:, 2] = e (Px_d, Py_d, *, k)`` with ``A[2, 2] = 1 + T h_v``, and
    ``W[:, 0] = g c``) the terms of ``h_vv`` and ``g_v`` (`clamped_acceleration`) join them::

        dA[0, 2] += T^2/2 h_vv Px_d   dA[1, 2] += T^2/2 h_vv Py_d   dA[2, 2] = T h_vv   dA[3, 2] = k T^2/2 h_vv
        dW[:, 0] = g (the column above) + g_v c,   c = (T^2/2 Px_d, T^2/2 Py_d, T, k T^2/2)
    Algorithm 2 (`belief.variance_propagation`) propagates its belief tangent with these.
    """
    h, _, h_v, h_vv, g, g_v = clamped_acceleration(a, v, dt, clamp)
    k, d, phi, ct, st, P, Qy, P_phi, Qy_phi = arc_terms(v, theta, h, delta, dt, wheelbase)
    dds, ddc = arc_factors_second(phi)
    Px_g = 2.0 * P_phi + phi * (ct * dds - st * ddc)   # d(Px_d)/dphi
    Py_g = 2.0 * Qy_phi + phi * (st * dds + ct * ddc)  # d(Py_d)/dphi
    half_t2 = 0.5 * dt * dt
    e = dt + half_t2 * h_v  # dt itself without the clamp (h_v = 0)
    for i in range(NX):
        for b in range(NX):
            dA[i, b] = 0.0
    dA[0, 2] = e * k * e * Px_g
    dA[0, 3] = -e * (Qy + phi * Qy_phi)
    dA[1, 2] = e * k * e * Py_g
    dA[1, 3] = e * (P + phi * P_phi)
    dW[0, 0] = half_t2 * k * e * Px_g
    dW[1, 0] = half_t2 * k * e * Py_g
    dW[2, 0] = 0.0
    dW[3, 0] = 0.0
    dW[0, 1] = d * e * Px_g
    dW[1, 1] = d * e * Py_g
    dW[2, 1] = 0.0
    dW[3, 1] = e
    if h_v != 0.0:  # under the clamp (notes N30)
        Px_d = P + phi * P_phi
        Py_d = Qy + phi * Qy_phi
        dA[0, 2] += half_t2 * h_vv * Px_d
        dA[1, 2] += half_t2 * h_vv * Py_d
        dA[2, 2] = dt * h_vv
        dA[3, 2] = k * half_t2 * h_vv
        dW[0, 0] = g * dW[0, 0] + g_v * half_t2 * Px_d
        dW[1, 0] = g * dW[1, 0] + g_v * half_t2 * Py_d
        dW[2, 0] = g_v * dt
        dW[3, 0] = g_v * k * half_t2


@njit
def measurement(x, m, out):
    """``y = h(x, m) = x + v m`` (notes N2)."""
    for i in range(NX):
        out[i] = x[i] + x[2] * m[i]


@njit
def measurement_jacobians(x, H, V):
    """``H = dh/dx = I`` and ``V = dh/dm = v I`` at ``m = 0``."""
    for i in range(NX):
        for j in range(NX):
            H[i, j] = 1.0 if i == j else 0.0
            V[i, j] = x[2] if i == j else 0.0


@njit
def measurement_covariance(x, sigma_v, floor, R):
    """``R = V Sigma_v V^T + floor I = v^2 Sigma_v + floor I`` (notes N1-N2)."""
    measurement_covariance_at_speed(x[2], sigma_v, floor, R)


@njit(inline='always')
def measurement_covariance_at_speed(v, sigma_v, floor, R):
    """`measurement_covariance` for a state of speed ``v`` (``R`` depends on nothing else)."""
    v2 = v * v
    for i in range(NX):
        for j in range(NX):
            R[i, j] = v2 * sigma_v[i, j] + (floor if i == j else 0.0)


@njit
def rollout(x0, U, dt, wheelbase, clamp, X):
    """Noise-free forward simulation ``x_{k+1} = f(x_k, u_k, 0)`` from ``x0`` (Algorithm 1, line 1;
    ``clamp``: `advance`)."""
    for i in range(NX):
        X[0, i] = x0[i]
    for k in range(U.shape[0]):
        advance(X, U, k, dt, wheelbase, clamp)


# ---------------------------------------------------------------- numpy-facing conveniences

def step(x, u, w=None, *, dt, wheelbase):
    """One model step for callers outside the kernels (simulator, EKF, tests)."""
    out = np.empty(NX)
    dynamics(np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(u, dtype=float),
             np.zeros(NW) if w is None else np.ascontiguousarray(w, dtype=float), dt, wheelbase, out)
    return out


def jacobians(x, u, *, dt, wheelbase, clamp=0.0):
    """``(A, B, W)`` at ``(x, u, w = 0)`` as new arrays (``clamp``: `jacobians_at`)."""
    A, B, W = np.empty((NX, NX)), np.empty((NX, NU)), np.empty((NX, NW))
    dynamics_jacobians(np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(u, dtype=float),
                       dt, wheelbase, float(clamp), A, B, W)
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
