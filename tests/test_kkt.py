"""The adjoint of Algorithm 2 (`cilqg.coupling`) against finite differences of Algorithms 2-3, and the
KKT test of plans (`cilqg.kkt`) against IPOPT's solutions: they pass it, and the plans Algorithm 1
returns for the tightened problem today do not (notes N31)."""
import numpy as np
import pytest

from cilqg.belief import COV_CLOSED, COV_OPEN, COV_PRIOR, variance_propagation
from cilqg.chance import chance_constraint
from cilqg.coupling import tightening_gradient
from cilqg.kkt import kkt_residual
from cilqg.oracle import solve_oracle
from cilqg.problem import kernel_belief, solve
from scenarios.loader import load

STATIONARY = 1e-2  # kkt_residual's stationarity below which a plan counts as a KKT point here


@pytest.fixture(scope="module")
def problems():
    return {name: load(name).problem() for name in ("two-static", "dynamic")}


def _psi(problem, X, U, lam, mode):
    """``sum lam[k, i] gamma_{k,i}`` straight from Algorithms 2 and 3 (`variance_propagation`, `chance_constraint`)."""
    b, obstacles = kernel_belief(problem), problem.obstacle_arrays()
    N, nc = U.shape[0], lam.shape[1]
    S, dS = np.empty((N + 1, 4, 4)), np.empty((N + 1, 4, 4))
    variance_propagation(X, U, b.Sigma0, b.sigma_w, b.sigma_v, problem.meas_floor, problem.dt, problem.wheelbase,
                         mode, S, dS)
    G, m, g, gam, dg = np.empty((nc, 4)), np.empty(nc), np.empty(nc), np.empty(nc), np.empty(nc)
    extra, tight = np.empty((nc, 2, 2)), np.empty(nc, bool)
    total = 0.0
    for k in range(1, N + 1):
        chance_constraint(X[k], k, S[k], dS[k], problem.z, obstacles, G, m, gam, dg, extra, tight, g)
        total += sum(lam[k, i] * gam[i] for i in range(nc) if tight[i])
    return total


@pytest.mark.parametrize("mode", [COV_CLOSED, COV_PRIOR, COV_OPEN], ids=["closed", "prior", "open"])
@pytest.mark.parametrize("name", ["two-static", "dynamic"])
def test_the_tightening_gradient_is_the_derivative_of_algorithms_2_and_3(problems, name, mode):
    """Every state and control of a plan (taken as independent arguments), moved alone: the adjoint's
    gradient equals the central difference of the multiplier-weighted tightenings."""
    problem = problems[name]
    plan = solve(problem, "cilqg")
    rng = np.random.default_rng(3)
    X = plan.states + rng.normal(0.0, [0.05, 0.05, 0.1, 0.02], plan.states.shape)
    U = plan.controls + rng.normal(0.0, [0.1, 0.01], plan.controls.shape)
    N, nc = U.shape[0], len(problem.constraint_names())
    lam = rng.uniform(0.0, 2.0, (N + 1, nc))
    b = kernel_belief(problem)
    gx, gu = np.empty((N + 1, 4)), np.empty((N, 2))
    psi = tightening_gradient(X, U, b.Sigma0, b.sigma_w, b.sigma_v, problem.meas_floor, problem.dt,
                              problem.wheelbase, mode, problem.z, problem.obstacle_arrays(), lam, gx, gu)
    assert psi == pytest.approx(_psi(problem, X, U, lam, mode), rel=1e-12)
    h = 1e-6
    fx, fu = np.zeros_like(gx), np.zeros_like(gu)
    for k in range(1, N + 1):
        for a in range(4):
            Xp, Xm = X.copy(), X.copy()
            Xp[k, a] += h
            Xm[k, a] -= h
            fx[k, a] = (_psi(problem, Xp, U, lam, mode) - _psi(problem, Xm, U, lam, mode)) / (2 * h)
    for k in range(N):
        for a in range(2):
            Up, Um = U.copy(), U.copy()
            Up[k, a] += h
            Um[k, a] -= h
            fu[k, a] = (_psi(problem, X, Up, lam, mode) - _psi(problem, X, Um, lam, mode)) / (2 * h)
    scale = max(np.abs(fx).max(), np.abs(fu).max())
    assert scale > 1e-3  # the tightening does depend on the plan
    np.testing.assert_allclose(gx[1:], fx[1:], atol=1e-6 * scale)
    np.testing.assert_allclose(gu, fu, atol=1e-6 * scale)


@pytest.fixture(scope="module")
def cilqg_and_oracle(problems):
    out = {}
    for name, problem in problems.items():
        plan = solve(problem, "cilqg")
        out[name] = plan, solve_oracle(problem, "cilqg", plan.states, plan.controls)
    return out


@pytest.mark.parametrize("name", ["two-static", "dynamic"])
def test_ipopts_solution_is_a_kkt_point_and_the_cilqg_plan_is_not(problems, cilqg_and_oracle, name):
    problem = problems[name]
    plan, oracle = cilqg_and_oracle[name]
    assert oracle.success and oracle.cost < plan.cost
    at_optimum = kkt_residual(problem, "cilqg", oracle.controls)
    assert at_optimum.active > 0 and at_optimum.max_constraint <= 1e-6
    assert at_optimum.stationarity < 1e-6, at_optimum.stationarity
    assert (at_optimum.multipliers >= 0.0).all()
    returned = kkt_residual(problem, "cilqg", plan.controls)
    assert returned.max_constraint < 0.0   # feasible for its own belief, and yet
    assert returned.stationarity > STATIONARY, returned.stationarity


def test_the_kkt_test_passes_cilqrs_plans_and_fails_a_slowed_one(problems):
    """CILQR's plans are within 1 % of IPOPT's (`test_oracle`): stationary to the barrier's accuracy.
    Braking for the last two seconds keeps the plan feasible and makes it clearly not stationary."""
    for problem in problems.values():
        plan = solve(problem, "cilqr")
        assert kkt_residual(problem, "cilqr", plan.controls).stationarity < STATIONARY
    problem = problems["two-static"]
    U = solve(problem, "cilqr").controls.copy()
    U[-10:, 0] -= 1.0
    slowed = kkt_residual(problem, "cilqr", U)
    assert slowed.max_constraint < 0.0 and slowed.stationarity > 10 * STATIONARY
