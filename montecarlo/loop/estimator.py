"""The estimator in the loop: filterpy's ExtendedKalmanFilter with the planner's own model functions.

Predict: the nonlinear model ``f(x, u, 0)`` with ``F = A`` and ``Q = W Sigma_w W^T``, knowing, like
the truth, that the vehicle does not reverse (a braking command beyond a standstill stops it).

Update: ``H`` and the measurement noise ``R = E[V Sigma_v V^T] + floor I`` under the predicted
belief.  ``V = v I`` grows with the *true* speed, which the filter does not know: with ``v ~
N(v_hat, P_vv)``, ``E[v^2] = v_hat^2 + P_vv``, so ``R`` is the model's `measurement_noise`
at the root-mean-square speed ``sqrt(v_hat^2 + P_vv)``.  Evaluated at ``v_hat`` alone it is too
small wherever ``P_vv`` is not small against ``v_hat^2`` (a vehicle slowed to a crawl), and the
filter turns overconfident.  Every function comes from `cilqg.model`, the same one the planner uses.
"""
import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from cilqg.jit import njit
from cilqg.model import NX, jacobians, measure, measurement_matrices, measurement_noise, step
from .simulator import non_reversing


class BicycleEKF(ExtendedKalmanFilter):
    def __init__(self, scenario):
        super().__init__(dim_x=NX, dim_z=NX)
        self.scenario = scenario
        self.x = np.asarray(scenario.initial_mean, dtype=float).reshape(NX, 1).copy()
        self.P = np.asarray(scenario.initial_cov, dtype=float).copy()
        self._u = np.zeros(2)

    @property
    def mean(self):
        return self.x[:, 0].copy()

    def predict_x(self, u=0):
        """``x <- f(x, u, 0)`` (filterpy's hook for a nonlinear prediction)."""
        self.x = step(self.x[:, 0], self._u, dt=self.scenario.dt, wheelbase=self.scenario.wheelbase).reshape(NX, 1)

    def transition(self, u):
        """``(F, Q)`` of the prediction with command ``u`` from the current estimate (sets the applied input)."""
        sc = self.scenario
        self._u = np.array([non_reversing(u[0], self.x[2, 0], sc.dt), u[1]], dtype=float)
        A, _, W = jacobians(self.x[:, 0], self._u, dt=sc.dt, wheelbase=sc.wheelbase)
        return A, W @ sc.actuator_cov @ W.T

    def measurement_cov(self):
        """``R`` under the current (predicted) belief: the model's at the RMS speed ``sqrt(v^2 + P_vv)``."""
        sc = self.scenario
        rms = np.zeros(NX)
        rms[2] = np.sqrt(self.x[2, 0] ** 2 + max(self.P[2, 2], 0.0))
        return measurement_noise(rms, sc.measurement_cov, sc.measurement_floor)

    def step(self, u, y):
        """One predict with control ``u`` and one update with measurement ``y``."""
        self.F, self.Q = self.transition(u)
        self.predict()
        self.update(np.asarray(y, dtype=float).reshape(NX, 1),                 # z as a column (filterpy)
                    lambda x: measurement_matrices(x[:, 0])[0],
                    lambda x: measure(x[:, 0], np.zeros(NX)).reshape(NX, 1), R=self.measurement_cov())
        self.P = 0.5 * (self.P + self.P.T)


def nees(x_true, mean, cov):
    """Normalized estimation error squared ``e^T P^-1 e`` (heading error wrapped to (-pi, pi])."""
    return float(_nees(np.ascontiguousarray(x_true, dtype=float), np.ascontiguousarray(mean, dtype=float),
                       np.ascontiguousarray(cov, dtype=float)))


@njit
def _nees(x_true, mean, cov):
    """`nees` in one call (a step's 12 us of numpy calls in 1 us; the same value, bit for bit: LAPACK's
    solve, and the wrap ``atan2(sin e, cos e)`` that ``angle(exp(i e))`` is)."""
    e = x_true - mean
    e[3] = np.arctan2(np.sin(e[3]), np.cos(e[3]))
    s = np.linalg.solve(cov, e)
    r = 0.0
    for i in range(NX):
        r += e[i] * s[i]
    return r
