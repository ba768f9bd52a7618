"""The gradient of the chance constraints through the linearized Algorithm 2 (`cilqg.coupling`)
against finite differences of Algorithms 2-3 along rollouts, and the KKT test of plans
(`cilqg.kkt`) against IPOPT's solutions: they pass it, and the plans Algorithm 1 returns for the
tightened problem today do not (notes N31)."""
import numpy as np
import pytest

from cilqg import coupling, model
from cilqg.belief import COV_CLOSED, COV_OPEN, COV_PRIOR
from cilqg.kkt import kkt_residual, reduced_gradient
from cilqg.model import rollout
from cilqg.oracle import solve_oracle
from cilqg.problem import covariance_along, solve, state_margins
from scenarios.loader import load

STATIONARY = 1e-2  # kkt_residual's stationarity below which a plan counts as a KKT point here


@pytest.fixture(scope="module")
def problems():
    return {name: load(name).problem() for name in ("two-static", "dynamic")}


def _weighted_constraints(problem, U, lam, mode):
    """``sum lam[k, i] c_{k,i}`` of the rollout of ``U``, straight from Algorithms 2 and 3
    (`covariance_along`, `state_margins`)."""
    X = np.empty((U.shape[0] + 1, 4))
    rollout(problem.x0, U, problem.dt, problem.wheelbase, 0.0, X)
    return float((lam * state_margins(problem, X, covariance_along(problem, X, U, mode))).sum())


@pytest.mark.parametrize("mode", [COV_CLOSED, COV_PRIOR, COV_OPEN], ids=["closed", "prior", "open"])
@pytest.mark.parametrize("name", ["two-static", "dynamic"])
def test_the_constraint_gradient_is_the_derivative_of_algorithms_2_and_3(problems, name, mode):
    """Every control of a plan moved alone, the plan rolled out: the gradient of the linearized
    Algorithm 2's adjoint, reduced through the rollout, equals the central difference of the
    multiplier-weighted chance constraints."""
    problem = problems[name]
    rng = np.random.default_rng(3)
    U = solve(problem, "cilqg").controls + rng.normal(0.0, [0.1, 0.01], (problem.horizon, 2))
    N, nc = U.shape[0], len(problem.constraint_names())
    lam = rng.uniform(0.0, 2.0, (N + 1, nc))
    lam[0] = 0.0
    X = np.empty((N + 1, 4))
    rollout(problem.x0, U, problem.dt, problem.wheelbase, 0.0, X)
    _, T, D, Ga, _ = coupling.first_order_model(problem, X, U, mode, problem.z)
    gx, gu = np.empty((N + 1, 4)), np.empty((N, 2))
    coupling.constraint_gradient(Ga, T, D, lam, gx, gu)
    jac = [model.jacobians(X[k], U[k], dt=problem.dt, wheelbase=problem.wheelbase) for k in range(N)]
    grad = reduced_gradient(np.array([j[0] for j in jac]), np.array([j[1] for j in jac]), gx, gu)
    h = 1e-6
    fd = np.zeros_like(U)
    for k in range(N):
        for a in range(2):
            Up, Um = U.copy(), U.copy()
            Up[k, a] += h
            Um[k, a] -= h
            fd[k, a] = (_weighted_constraints(problem, Up, lam, mode) - _weighted_constraints(problem, Um, lam, mode)) \
                / (2 * h)
    scale = np.abs(fd).max()
    assert scale > 1e-3
    np.testing.assert_allclose(grad, fd, atol=1e-6 * scale)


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
