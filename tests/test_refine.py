"""The belief-coupled refinement (`cilqg.refine`, notes N31): the linearized Algorithm 2 and the
constraints it runs on (`cilqg.coupling`) against the exact ones along perturbed plans, its Riccati
recursion against Algorithm 1's where the belief plays no part, and its plans against IPOPT's and
the KKT test."""
import dataclasses
import json

import numpy as np
import pytest

from cilqg import coupling, ilqr, refine
from cilqg.barrier import BARRIER, Penalty
from cilqg.belief import COV_CLOSED, COV_OPEN, COV_PRIOR
from cilqg.kkt import kkt_residual
from cilqg.model import rollout
from cilqg.oracle import own_max_constraint, solve_oracle
from cilqg.problem import covariance_along, solve, state_margins
from scenarios.loader import load, loads

from test_defects_input import run_cli
from test_kkt import STATIONARY


@pytest.fixture(scope="module")
def problems():
    return {name: load(name).problem() for name in ("two-static", "dynamic")}


def _pack(S):
    return S[..., coupling.PI, coupling.PJ]


def _perturbed(problem, U, dU):
    X = np.empty((U.shape[0] + 1, 4))
    rollout(problem.x0, U + dU, problem.dt, problem.wheelbase, 0.0, X)
    return X


@pytest.mark.parametrize("mode", [COV_CLOSED, COV_PRIOR, COV_OPEN], ids=["closed", "prior", "open"])
def test_the_linearized_belief_predicts_algorithm_2_to_first_order(problems, mode):
    """``ds_{k+1} = T_k ds_k + D_k [dx_k; du_k]`` along a perturbed rollout, against Algorithm 2 run on
    it: the error of the prediction falls with the square of the perturbation."""
    problem = problems["dynamic"]
    plan = solve(problem, "cilqg")
    X, U = plan.states, plan.controls
    N = U.shape[0]
    S, T, D, _, _ = coupling.first_order_model(problem, X, U, mode, problem.z)
    direction = np.random.default_rng(5).normal(0.0, [0.3, 0.02], U.shape)
    errors = []
    for eps in (1e-2, 1e-3):
        Xp = _perturbed(problem, U, eps * direction)
        exact = _pack(covariance_along(problem, Xp, U + eps * direction, mode)) - _pack(S)
        ds = np.zeros((N + 1, coupling.NS))
        for k in range(N):
            ds[k + 1] = T[k] @ ds[k] + D[k] @ np.concatenate([Xp[k] - X[k], eps * direction[k]])
        assert np.abs(exact).max() > 10 * eps * 1e-3  # the belief does move with the plan
        errors.append(np.abs(ds - exact).max() / np.abs(exact).max())
    assert errors[0] < 0.05 and errors[1] < 0.2 * errors[0], errors


def test_the_augmented_constraints_are_the_chance_constraints_to_first_order(problems):
    problem = problems["two-static"]
    plan = solve(problem, "cilqg")
    X, U = plan.states, plan.controls
    N = U.shape[0]
    S, T, D, Ga, ma = coupling.first_order_model(problem, X, U, COV_CLOSED, problem.z)
    np.testing.assert_allclose(np.einsum("kia,ka->ki", Ga[1:, :, :4], X[1:]) + ma[1:],
                               state_margins(problem, X, S)[1:], atol=1e-12)
    direction = np.random.default_rng(6).normal(0.0, [0.3, 0.02], U.shape)
    errors = []
    for eps in (1e-2, 1e-3):
        Up = U + eps * direction
        Xp = _perturbed(problem, U, eps * direction)
        ds = np.zeros((N + 1, coupling.NS))
        for k in range(N):
            ds[k + 1] = T[k] @ ds[k] + D[k] @ np.concatenate([Xp[k] - X[k], eps * direction[k]])
        model = np.einsum("kia,ka->ki", Ga[1:, :, :4], Xp[1:]) + np.einsum("kin,kn->ki", Ga[1:, :, 4:], ds[1:]) + ma[1:]
        exact = state_margins(problem, Xp, covariance_along(problem, Xp, Up, COV_CLOSED))[1:]
        errors.append(np.abs(model - exact)[:, :-1].max())
    assert errors[1] < 0.03 * errors[0], errors


def test_the_augmented_riccati_recursion_is_algorithm_1s_without_a_belief():
    """With ``T = D = 0`` and no belief terms in the constraints the refinement's backward pass gives
    the gains of `ilqr.backward_pass` on the state, and no feedback on the belief."""
    rng = np.random.default_rng(7)
    N, nc = 12, 3
    x0 = np.array([0.0, 0.0, 5.0, 0.1])
    U = np.column_stack([rng.normal(0.0, 0.5, N), rng.normal(0.0, 0.05, N)])
    X = np.empty((N + 1, 4))
    rollout(x0, U, 0.2, 2.5, 0.0, X)
    ref = X + rng.normal(0.0, 0.3, X.shape)
    Qk = np.array([np.diag(rng.uniform(0.1, 2.0, 4)) for _ in range(N + 1)])
    Rm = np.diag([0.2, 3.0])
    G = rng.normal(size=(N + 1, nc, 4))
    m = -np.einsum("kia,ka->ki", G, X) - rng.uniform(0.5, 3.0, (N + 1, nc))
    u_lo, u_hi = np.array([-4.0, -0.6]), np.array([3.0, 0.6])
    A, B, W = np.empty((N, 4, 4)), np.empty((N, 4, 2)), np.empty((N, 4, 2))
    ilqr.linearize(X, U, 0.2, 2.5, 0.0, A, B, W)
    penalty = Penalty(BARRIER, 50.0, 0.0, 0.0)
    kff, Kfb = np.empty((N, 2)), np.empty((N, 2, 4))
    ok, dV1, dV2 = ilqr.backward_pass(X, U, A, B, ref, Qk, Rm, ilqr.Constraints(G, m, np.zeros_like(m), u_lo, u_hi),
                                      penalty, 1e-6, kff, Kfb)
    Ga = np.zeros((N + 1, nc, coupling.NZ))
    Ga[:, :, :4] = G
    kz, Kz = np.empty((N, 2)), np.empty((N, 2, coupling.NZ))
    NS = coupling.NS
    okz, dz1, dz2 = refine._backward(X, np.zeros((N + 1, NS)), U, A, B, np.zeros((N, NS, NS)), np.zeros((N, NS, 6)),
                                     ref, Qk, Rm, Ga, m, u_lo, u_hi, penalty, 1e-6, kz, Kz)
    assert ok and okz
    np.testing.assert_allclose(kz, kff, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(Kz[:, :, :4], Kfb, rtol=1e-10, atol=1e-12)
    assert not Kz[:, :, 4:].any()
    assert (dz1, dz2) == pytest.approx((dV1, dV2), rel=1e-10)


@pytest.mark.parametrize("name", ["two-static", "dynamic"])
def test_a_refined_plan_is_a_local_optimum_of_the_belief_coupled_problem(problems, name):
    """Issue 9's goal: within 1 % of the tracking cost IPOPT reaches from the plan, its chance
    constraints held under its own belief, and the KKT test passed."""
    problem = dataclasses.replace(problems[name], settings=dataclasses.replace(problems[name].settings, refine=True))
    plain = solve(problems[name], "cilqg")
    plan = solve(problem, "cilqg")
    assert plan.refine_iterations > 0 and plain.refine_iterations == 0
    assert plan.cost < plain.cost
    assert plan.max_constraint < 0.0 and own_max_constraint(problem, "cilqg", plan.states, plan.controls) < 0.0
    oracle = solve_oracle(problem, "cilqg", plan.states, plan.controls)
    assert oracle.success and abs(oracle.gap) < 0.01, (plan.cost, oracle.cost)
    assert kkt_residual(problem, "cilqg", plan.controls).stationarity < 0.1 * STATIONARY


def test_refine_is_a_solver_setting_of_the_scenario_file():
    lines = open(load("two-static").source).read().splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("[solver]"))
    refined = loads("\n".join(lines[:at + 1] + ["refine = true"] + lines[at + 1:]))
    assert refined.problem().settings.refine is True
    assert load("two-static").problem().settings.refine is False


def test_the_command_line_refines_on_request(capsys):
    """``--refine`` on ``plan`` and ``bench``: the refined plan says so and costs less; the default does not refine."""
    rc, out, lines = run_cli(["plan", "two-static", "--json"], capsys)
    assert rc == 0, lines
    plain = json.loads(out)
    rc, out, lines = run_cli(["plan", "two-static", "--refine", "--json"], capsys)
    assert rc == 0, lines
    refined = json.loads(out)
    assert plain["refine_iterations"] == 0 < refined["refine_iterations"]
    assert refined["cost"] < plain["cost"] and refined["chance_margin"] <= 0.0
    rc, out, lines = run_cli(["bench", "--runs", "1", "--methods", "cilqr", "--scenarios", "two-static", "--refine",
                              "--json"], capsys)
    assert rc == 0, lines
    assert json.loads(out)[0]["refine"] is True
