"""The optimality oracle (`cilqg.oracle`) and ``cilqg optimality``: the CasADi model and belief equal
the planner's kernels, the oracle confirms an optimal plan and exposes a suboptimal one, and the
command's error paths are one line and exit status 2."""
import json
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest

from cilqg import model
from cilqg.belief import COV_CLOSED, COV_OPEN, COV_PRIOR
from cilqg.geometry import signed_distance
from cilqg.ilqr import plan_tracking_cost
from cilqg.oracle import (GAP_FLOOR, INSTALL_HINT, NS, _polygon_value, active_features, casadi_belief_step, casadi_dynamics,
                          own_covariance, own_max_constraint, pack, solve_oracle)
from cilqg.problem import solve, state_margins
from montecarlo import cli
from scenarios.loader import load

from test_defects_input import assert_one_line_error, run_cli


@pytest.fixture(scope="module")
def two_static():
    return load("two-static").problem()


@pytest.fixture(scope="module")
def plans(two_static):
    """The CILQR and CILQG plans of two-static."""
    return {m: solve(two_static, m) for m in ("cilqr", "cilqg")}


@pytest.fixture(scope="module")
def cilqr_oracle(two_static, plans):
    plan = plans["cilqr"]
    return solve_oracle(two_static, "cilqr", plan.states, plan.controls)


# ----------------------------------------------------------------------------- the model in CasADi
def test_casadi_dynamics_equal_the_model():
    dt, L = 0.2, 2.5
    f = casadi_dynamics(dt, L)
    rng = np.random.default_rng(7)
    for n in range(300):
        x = rng.uniform([-50, -50, 0, -np.pi], [50, 50, 12, np.pi])
        u = rng.uniform([-4, -0.5], [2, 0.5])
        w = rng.normal(0, [0.3, 0.02])
        if n % 3 == 0:  # near the straight line: phi inside and just outside the series branch
            u[1], w[1] = rng.normal(0, 1e-3), rng.normal(0, 1e-3)
        if n % 5 == 0:
            u[1], w[1] = 0.0, 0.0
        got = np.asarray(f(x, u, w)).ravel()
        np.testing.assert_allclose(got, model.step(x, u, w, dt=dt, wheelbase=L), rtol=1e-12, atol=1e-10)


def test_casadi_jacobians_equal_the_models():
    dt, L = 0.2, 2.5
    x, u, w = ca.SX.sym("x", 4), ca.SX.sym("u", 2), ca.SX.sym("w", 2)
    fx = casadi_dynamics(dt, L)(x, u, w)
    jac = ca.Function("jacobians", [x, u, w], [ca.jacobian(fx, x), ca.jacobian(fx, u), ca.jacobian(fx, w)])
    rng = np.random.default_rng(8)
    for n in range(100):
        xv = rng.uniform([-5, -5, 0, -np.pi], [5, 5, 12, np.pi])
        uv = rng.uniform([-4, -0.5], [2, 0.5]) if n % 2 else np.array([rng.uniform(-4, 2), rng.normal(0, 1e-3)])
        got = [np.asarray(J) for J in jac(xv, uv, np.zeros(2))]
        for a, b in zip(got, model.jacobians(xv, uv, dt=dt, wheelbase=L)):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-10)


def test_casadi_motion_under_the_clamp_equals_the_models():
    """CILQG-CL's motion under the truth's clamp (notes N30): the mean and the Jacobians at ``w = 0``
    of CasADi's model equal `model.rollout`'s and `model.jacobians`' at and near a standstill."""
    dt, L, sa = 0.2, 2.5, 0.3
    x, u, w = ca.SX.sym("x", 4), ca.SX.sym("u", 2), ca.SX.sym("w", 2)
    fx = casadi_dynamics(dt, L, sa)(x, u, w)
    jac = ca.Function("jacobians", [x, u, w], [fx, ca.jacobian(fx, x), ca.jacobian(fx, u), ca.jacobian(fx, w)])
    rng = np.random.default_rng(9)
    clamped = 0
    for n in range(100):
        xv = rng.uniform([-5, -5, 0, -np.pi], [5, 5, 0.6 if n % 4 else 8.0, np.pi])
        uv = rng.uniform([-4, -0.5], [2, 0.5])
        got = [np.asarray(J) for J in jac(xv, uv, np.zeros(2))]
        X = np.empty((2, 4))
        model.rollout(xv, uv[None], dt, L, sa, X)
        np.testing.assert_allclose(got[0].ravel(), X[1], rtol=1e-12, atol=1e-12)
        A, B, W = model.jacobians(xv, uv, dt=dt, wheelbase=L, clamp=sa)
        np.testing.assert_allclose(got[1], A, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(got[2], B, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(got[3][:, 1], W[:, 1], rtol=1e-9, atol=1e-10)
        _, _, h_v, _, g, _ = model.clamped_acceleration(uv[0], xv[2], dt, sa)
        # CasADi has no erfc: its Phi(z) = (1 + erf) / 2 loses all digits of the noise gain g far below the
        # clamp (the kernel's g agrees with quadrature to 1e-11 there); both are then below 1e-5
        if g > 1e-5:
            np.testing.assert_allclose(got[3][:, 0], W[:, 0], rtol=1e-7, atol=1e-12)
        else:
            assert np.abs(got[3][:, 0]).max() < 1e-5 * dt and np.abs(W[:, 0]).max() < 1e-5 * dt
        clamped += h_v != 0.0
    assert clamped > 50


@pytest.mark.parametrize("mode", [COV_CLOSED, COV_OPEN, COV_PRIOR], ids=["closed", "open", "prior"])
def test_symbolic_algorithm_2_equals_variance_propagation(two_static, plans, mode):
    method = {COV_CLOSED: "cilqg", COV_OPEN: "open-cilqg", COV_PRIOR: "cilqg-cl"}[mode]
    X, U = plans["cilqg"].states, plans["cilqg"].controls
    step = casadi_belief_step(two_static, mode)
    s = pack(two_static.cov0)
    want = pack(own_covariance(two_static, method, X, U))           # what the method tightens with
    carried = pack(own_covariance(two_static, "open-cilqg" if mode == COV_OPEN else "cilqg", X, U))
    assert s.shape == (NS,)
    for k in range(two_static.horizon):
        s, prior = (np.asarray(out).ravel() for out in step(s, X[k], U[k], X[k + 1]))
        np.testing.assert_allclose(s, carried[k + 1], rtol=1e-9, atol=1e-14)
        np.testing.assert_allclose(prior if mode == COV_PRIOR else s, want[k + 1], rtol=1e-9, atol=1e-14)


def test_feature_distance_is_the_polygon_distance_where_the_feature_is_active(two_static):
    rng = np.random.default_rng(9)
    pts = rng.uniform([20, -9], [36, 10], size=(400, 2))
    X = np.column_stack([pts, np.zeros((400, 2))])
    features = active_features(two_static, X)
    kinds = set()
    for p, verts in enumerate(two_static.polygons):
        for (px, py), feature in zip(pts, features[:, p]):
            kinds.add(feature >= len(verts))
            got = float(_polygon_value(ca, ca.DM(px), ca.DM(py), np.asarray(verts, float), feature))
            assert got == pytest.approx(signed_distance((px, py), verts)[0], abs=1e-12)
    assert kinds == {True, False}, "both edges and vertices were active somewhere"


# ----------------------------------------------------------------------------- the oracle
def test_the_oracle_confirms_the_cilqr_plan(two_static, plans, cilqr_oracle):
    plan, r = plans["cilqr"], cilqr_oracle
    assert r.success, r.status
    assert r.start_cost == pytest.approx(plan.cost, rel=1e-12)
    assert abs(r.gap) < 0.01, f"CILQR {plan.cost:.4f} vs oracle {r.cost:.4f}"
    assert r.max_constraint <= 1e-6
    assert r.ipopt_cost == pytest.approx(r.cost, rel=1e-7)
    assert r.defect < 1e-8


@pytest.mark.parametrize("name", ["two-static", "dynamic"])
def test_the_oracle_solution_holds_its_chance_constraints(name, two_static, plans):
    problem = two_static if name == "two-static" else load(name).problem()
    plan = plans["cilqg"] if name == "two-static" else solve(problem, "cilqg")
    r = solve_oracle(problem, "cilqg", plan.states, plan.controls)
    assert r.success, r.status
    assert r.cost <= plan.cost * (1 + 1e-6)
    # judged by the planner's own Algorithms 2-3 at the rolled-out solution: it holds, and some
    # chance constraint (a static polygon, a moving obstacle with its own covariance) is active
    assert r.max_constraint <= 1e-6
    assert state_margins(problem, r.states, r.cov)[1:, :-1].max() > -1e-6
    assert own_max_constraint(problem, "cilqg", r.states, r.controls) == r.max_constraint
    np.testing.assert_allclose(r.cov, own_covariance(problem, "cilqg", r.states, r.controls))
    assert r.features_changed == 0


def test_the_oracle_detects_a_slowed_plan(two_static, plans, cilqr_oracle):
    plan = plans["cilqr"]
    U = plan.controls.copy()
    U[-10:, 0] -= 1.0   # brake for the last two seconds, past the gap: feasible, clearly not optimal
    X = np.empty_like(plan.states)
    model.rollout(two_static.x0, U, two_static.dt, two_static.wheelbase, 0.0, X)
    assert own_max_constraint(two_static, "cilqr", X, U) < 0.0
    slow_cost = plan_tracking_cost(X, U, two_static.ref, two_static.Q, two_static.R)
    r = solve_oracle(two_static, "cilqr", X, U)
    assert r.success, r.status
    assert r.start_cost == pytest.approx(slow_cost)
    assert r.cost < 0.5 * slow_cost and r.gap > 1.0
    assert r.cost == pytest.approx(cilqr_oracle.cost, rel=0.01)
    assert r.max_constraint <= 1e-6


# ----------------------------------------------------------------------------- cilqg optimality
def test_optimality_prints_a_row_per_scenario_and_method(scenario_file, capsys):
    rc, out, lines = run_cli(["optimality", scenario_file, "--methods", "cilqr,cilqg", "--json"], capsys)
    assert rc == 0, lines
    rows = json.loads(out)
    assert [r["method"] for r in rows] == ["cilqr", "cilqg"]
    for r in rows:
        assert r["ipopt_success"] and r["holds"]
        if r["oracle_cost"] > GAP_FLOOR:
            assert r["gap_pct"] == pytest.approx(100 * (r["plan_cost"] - r["oracle_cost"]) / r["oracle_cost"])
        else:  # a relative gap of two costs near 0 says nothing (it printed +8e15 %)
            assert r["gap_pct"] is None
        assert r["oracle_kkt_stationarity"] < 1e-6 <= r["plan_kkt_stationarity"]
    rc, out, _ = run_cli(["optimality", scenario_file, "--methods", "cilqr"], capsys)
    assert rc == 0
    table = out.splitlines()
    assert table[2].split()[:3] == ["scenario", "method", "plan"]
    assert table[3].split()[1] == "cilqr" and table[3].split()[6] == "-" and len(table) == 5
    assert table[4].startswith("(gap -: the oracle's cost is 1e-06 or less")


@pytest.mark.parametrize("argv, expected", [
    (["optimality", "no-such-scenario"], "unknown scenario 'no-such-scenario'"),
    (["optimality", "two-static", "--methods", "cilqg,nope"], "--methods: unknown method 'nope'"),
    (["optimality", "two-static", "--methods", ","], "--methods: no method given"),
    (["optimality", "--runs", "3"], "unrecognized arguments: --runs"),
], ids=["scenario", "method", "no-method", "flag"])
def test_optimality_bad_input_is_one_line(argv, expected, capsys):
    rc, out, lines = run_cli(argv, capsys)
    assert_one_line_error(rc, lines, expected)
    assert out == ""


def test_optimality_without_casadi_says_how_to_install_it(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "casadi", None)   # `import casadi` raises ImportError
    rc, out, lines = run_cli(["optimality", "two-static"], capsys)
    assert_one_line_error(rc, lines, INSTALL_HINT)
    assert out == ""


def test_the_planner_and_the_command_line_do_not_import_casadi():
    code = "import sys, cilqg, cilqg.oracle, montecarlo.cli; sys.exit(int('casadi' in sys.modules))"
    assert subprocess.run([sys.executable, "-c", code], timeout=120).returncode == 0
    assert "optimality" in cli.SUBCOMMANDS
