"""The closed loop: simulator, EKF in the loop, receding-horizon episode."""
import numpy as np
import pytest

from montecarlo.loop import episode as episode_mod
from montecarlo.loop import simulator as sim
from montecarlo.loop.episode import run_episode
from montecarlo.loop.estimator import BicycleEKF, nees
from montecarlo.results.stats import nees_band
from scenarios.loader import load, loads

from conftest import OPEN_ROAD



def test_seeds_depend_on_the_episode_index_alone():
    a, b = sim.episode_streams(7, 3), sim.episode_streams(7, 3)
    for name in sim.STREAMS:
        assert np.array_equal(a[name].standard_normal(5), b[name].standard_normal(5))
    c = sim.episode_streams(7, 4)
    assert not np.array_equal(sim.episode_streams(7, 3)["actuator"].standard_normal(5), c["actuator"].standard_normal(5))


def test_episode_is_reproducible_and_methods_share_the_noise():
    sc = load("two-static")
    r1 = run_episode(sc, "cilqg", 5, 11, keep_plans=False)
    r2 = run_episode(sc, "cilqg", 5, 11, keep_plans=False)
    assert r1.status == "ok" and len(r1.steps) == len(r2.steps)
    for s1, s2 in zip(r1.steps, r2.steps):
        assert np.array_equal(s1.true_state, s2.true_state) and np.array_equal(s1.estimate, s2.estimate)
    other = run_episode(sc, "cilqr", 5, 11, keep_plans=False)
    # common random numbers: same initial truth, and the same actuator noise on the first step
    # (the same commanded control at step 0 is not required, so compare the noise, not the state)
    w_cilqg = r1.steps[0].applied - np.array([r1.steps[0].control[0], 0.0])
    w_cilqr = other.steps[0].applied - np.array([other.steps[0].control[0], 0.0])
    assert w_cilqg[0] == pytest.approx(w_cilqr[0], abs=1e-12)


def test_vehicle_never_reverses():
    sc = loads(OPEN_ROAD)
    streams = sim.episode_streams(0, 0)
    world = sim.initial_world(sc, streams)
    for _ in range(40):
        world, applied = sim.advance(sc, world, np.array([-4.0, 0.0]), streams)
        assert world.x[2] >= 0.0
        assert applied[0] >= -4.0 - 10 * np.sqrt(sc.actuator_cov[0, 0])
    assert world.x[2] == pytest.approx(0.0, abs=1e-12)  # braked to a standstill, not beyond


def test_the_vehicle_is_commanded_within_the_control_bounds():
    """`simulator.command`: a command inside the bounds is the planner's, bit for bit; one outside is
    limited to them (the steering angle to the angles of the curvature bounds)."""
    sc = loads(OPEN_ROAD)
    (amin, amax), (kmin, kmax) = sc.accel_bounds, sc.curvature_bounds
    inside = np.array([0.3 * amax, np.arctan(0.5 * kmax * sc.wheelbase)])
    assert np.array_equal(sim.command(sc, inside), inside)
    sent = sim.command(sc, np.array([-99.5, 1.2]))
    assert sent[0] == amin and np.tan(sent[1]) / sc.wheelbase == pytest.approx(kmax, rel=1e-12)
    sent = sim.command(sc, np.array([42.9, -1.2]))
    assert sent[0] == amax and np.tan(sent[1]) / sc.wheelbase == pytest.approx(kmin, rel=1e-12)


def test_an_infeasible_plan_beyond_the_bounds_is_applied_within_them(monkeypatch):
    """A plan far outside the control bounds (an infeasible one can be) reaches the vehicle limited to
    them: the applied acceleration is the bound plus the actuator noise, the EKF predicts with the
    same command, and the step records what the planner asked for."""
    sc = loads(OPEN_ROAD)
    real = episode_mod.solve

    def wild(problem, method, **kw):
        plan = real(problem, method, **kw)
        plan.controls[:, 0] = 60.0 if problem.x0[2] < 20.0 else -60.0
        return plan

    monkeypatch.setattr(episode_mod, "solve", wild)
    r = run_episode(sc, "cilqg", 0, 1, keep_plans=False)
    assert r.status == "ok" and len(r.steps) >= 10
    sigma_a = float(np.sqrt(sc.actuator_cov[0, 0]))
    amin, amax = sc.accel_bounds
    for s in r.steps:
        assert abs(s.control[0]) == 60.0
        assert amin - 6 * sigma_a <= s.applied[0] <= amax + 6 * sigma_a
    v = np.array([s.true_state[2] for s in r.steps])
    assert np.all(np.diff(v) <= (amax + 6 * sigma_a) * sc.dt)  # no faster than the bound allows
    assert np.mean([s.nees for s in r.steps]) < 20.0          # the filter knows what was commanded


def test_ekf_nees_stays_in_its_band():
    """A well-posed case (open road, moderate noise): the average NEES over episodes per step is
    chi-square consistent at nearly every step."""
    sc = loads(OPEN_ROAD)
    runs = 40
    values = np.array([[s.nees for s in run_episode(sc, "cilqg", i, 3, keep_plans=False).steps]
                       for i in range(runs)])
    lo, hi = nees_band(4, runs)
    per_step = values.mean(axis=0)
    inside = (per_step >= lo) & (per_step <= hi)
    assert inside.mean() >= 0.85, (per_step, lo, hi)
    overall_lo, overall_hi = nees_band(4, values.size)
    assert 0.7 * overall_lo < values.mean() < 1.3 * overall_hi


def test_ekf_uses_the_planner_model():
    sc = loads(OPEN_ROAD)
    ekf = BicycleEKF(sc)
    x0 = ekf.mean
    u = np.array([0.5, 0.02])
    ekf.step(u, x0)  # a measurement equal to the prediction's start does not matter for the prior
    from cilqg.model import step
    assert ekf.x_prior[:, 0] == pytest.approx(step(x0, u, dt=sc.dt, wheelbase=sc.wheelbase))
    assert nees(x0, x0, np.eye(4)) == 0.0


def test_planner_failure_falls_back_and_the_episode_goes_on(monkeypatch):
    sc = loads(OPEN_ROAD)
    calls = {"n": 0}
    real = episode_mod.solve

    def flaky(problem, method, warm_start=None):
        calls["n"] += 1
        if calls["n"] % 3 == 0:
            raise RuntimeError("planner exploded")
        return real(problem, method, warm_start=warm_start)

    monkeypatch.setattr(episode_mod, "solve", flaky)
    r = run_episode(sc, "cilqg", 0, 1, keep_plans=False)
    assert r.status == "ok" and len(r.steps) == sc.episode_steps
    fallbacks = [s for s in r.steps if s.fallback]
    assert fallbacks and all(s.status == "fallback" for s in fallbacks)


def test_an_error_inside_an_episode_is_its_status(monkeypatch):
    sc = loads(OPEN_ROAD)

    def broken(*args, **kwargs):
        raise ValueError("sensor on fire")

    monkeypatch.setattr(sim, "sense", broken)
    r = run_episode(sc, "cilqg", 0, 1)
    assert r.status == "error" and "sensor on fire" in r.error and "Traceback" in r.error


def test_nees_is_its_definition_with_the_heading_wrapped():
    """`nees` against ``e^T P^-1 e`` in numpy, the heading error wrapped by ``angle(exp(i e))``: random
    beliefs, heading errors of several turns, covariances from near-singular to large."""
    rng = np.random.default_rng(7)
    for _ in range(300):
        L = rng.standard_normal((4, 4)) * rng.uniform(0.01, 3.0, 4)
        P = L @ L.T + 1e-6 * np.eye(4)
        x, mean = rng.standard_normal(4) * 3.0, rng.standard_normal(4) * 3.0
        x[3] += 2 * np.pi * rng.integers(-3, 4)
        e = x - mean
        e[3] = np.angle(np.exp(1j * e[3]))
        assert nees(x, mean, P) == pytest.approx(float(e @ np.linalg.solve(P, e)), rel=1e-12)
    # a full turn of heading error is no error
    assert nees([0, 0, 1, 2 * np.pi], [0, 0, 1, 0], np.eye(4)) == pytest.approx(0.0, abs=1e-24)
