"""What a solve reports and how good its plan is, beyond the mathematics of `test_planner_math`:
the cost a user reads is the paper's tracking cost of the returned plan; closed-loop replans
(warm starts) resume the barrier schedule; a cold solve whose zero-control rollout runs into an
obstacle still finds a way past it, and a plan that stops before an obstacle says so."""
import numpy as np
import pytest

from cilqg.timing import timer
from cilqg.problem import METHODS, solve
from conftest import without_retry
from scenarios.loader import load


def tracking_cost_numpy(problem, states, controls):
    """``sum_{k=0..N} (x_k - r_k)^T Q_k (x_k - r_k) + sum_{k=0..N-1} u_k^T R u_k`` (eq:test_cost_function,
    notes N16: Q[N] is the terminal weight Q_f), written with numpy alone."""
    e = states - problem.ref
    return float(np.einsum("ka,kab,kb->", e, problem.Q, e) + np.einsum("ka,ab,kb->", controls, problem.R, controls))


@pytest.mark.parametrize("method", list(METHODS))
def test_cost_is_the_tracking_cost_of_the_returned_plan(method):
    problem = load("two-static").problem()
    plan = solve(problem, method)
    assert plan.states.shape[0] == problem.Q.shape[0]  # k = 0..N, Q[N] the terminal weight
    assert plan.cost == pytest.approx(tracking_cost_numpy(problem, plan.states, plan.controls), rel=1e-12)
    # the barrier (GBSP: penalty) part is reported apart; a barrier on a strictly feasible plan is finite
    assert np.isfinite(plan.barrier_cost)
    if method != "gbsp":
        assert plan.barrier_cost != 0.0


def test_cost_of_a_warm_started_replan_is_its_tracking_cost():
    from cilqg.problem import shift
    problem = load("curved-static").problem()
    first = solve(problem, "cilqg")
    again = solve(problem, "cilqg", warm_start=shift(first.controls))
    assert again.cost == pytest.approx(tracking_cost_numpy(problem, again.states, again.controls), rel=1e-12)


# =========================================================================== warm-started replans
@pytest.mark.parametrize("name", ["two-static", "curved-static", "dynamic"])
def test_a_strictly_feasible_warm_start_resumes_at_t_max_and_converges_at_once(name):
    """The converged plan, given back as the warm start of the same belief, is strictly feasible:
    Algorithm 1 starts at the final barrier parameter and stops after one outer iteration with a
    few inner ones (a cold solve needs several outer iterations of the schedule)."""
    problem = load(name).problem()
    cold = solve(problem, "cilqg")
    warm = solve(problem, "cilqg", warm_start=cold.controls)
    assert cold.status == warm.status == "converged"
    assert warm.barrier_t == problem.settings.t_max
    assert warm.outer_iterations == 1 and warm.inner_iterations <= 3
    assert warm.cost == pytest.approx(cold.cost, rel=1e-2)


@pytest.mark.parametrize("name, dy, feasible", [("two-static", 0.0, True), ("two-static", 0.3, False),
                                                ("dynamic", 0.0, False)])
def test_algorithm_1_from_an_evaluated_start_is_algorithm_1_from_its_controls(name, dy, feasible):
    """`solver.evaluate_start` hands Algorithm 1 a start already through Algorithms 2 and 3, and the
    first outer iteration skips that evaluation: the plan, its belief and its result are those of
    Algorithm 1 rolling the same controls out itself, bit for bit.  The start: the cold plan shifted,
    from its state at step 1 moved ``dy`` to the side (strictly feasible, or not)."""
    from cilqg import solver as K
    from cilqg.chance import n_state_constraints
    from cilqg.problem import control_bounds, get_method, kernel_belief, kernel_settings, shift
    problem = load(name).problem()
    m = get_method("cilqg")
    u_lo, u_hi = control_bounds(problem, m)
    N, nc = problem.horizon, n_state_constraints(problem.obstacle_arrays())
    cold = solve(problem, "cilqg")
    x0, start_controls = cold.states[1] + np.array([0.0, dy, 0.0, 0.0]), shift(cold.controls)
    args = (problem.ref, problem.Q, problem.R, kernel_belief(problem), problem.obstacle_arrays(), u_lo, u_hi,
            kernel_settings(problem, m, warm=True))
    runs = []
    for evaluated in (False, True):
        X, U, S, relax = np.empty((N + 1, 4)), np.empty((N, 2)), np.empty((N + 1, 4, 4)), np.zeros((N + 1, nc))
        start = K.fresh_start(N, nc, u_lo, u_hi)
        if evaluated:
            start = K.evaluate_start(x0, start_controls, *args[3:], X, S, timer(False))
            assert (start.cmax < 0.0) == feasible
        r = K.cilqg_algorithm(x0, start_controls, *args, X, U, S, timer(False), relax, start)
        runs.append((r, X, U, S))
    (r0, *plan0), (r1, *plan1) = runs
    assert r0 == r1 and r0.outer_iterations >= 1
    for a, b in zip(plan0, plan1):
        assert np.array_equal(a, b)


def test_an_infeasible_warm_start_recovers_and_ends_at_t_max():
    """Zero controls as a warm start of two-static run into the lower box's margin: phase I on the
    cold schedule up to t_max (notes N25), converged and strictly feasible."""
    problem = load("two-static").problem()
    N = problem.horizon
    from cilqg.problem import control_bounds, get_method, kernel_belief, kernel_settings
    m = get_method("cilqg")
    u_lo, u_hi = control_bounds(problem, m)
    zeros = np.zeros((N, 2))
    assert _start_violation(problem, zeros, (kernel_belief(problem), problem.obstacle_arrays(), u_lo, u_hi),
                            kernel_settings(problem, m, warm=True)) > 0.0
    plan = solve(problem, "cilqg", warm_start=zeros)
    assert plan.status == "converged" and plan.max_constraint < 0.0
    assert plan.barrier_t == problem.settings.t_max


def test_an_infeasible_warm_start_that_phase_i_cannot_mend_at_t0_gets_a_stronger_barrier():
    """Notes N25 (``SolverSettings.strong_phase1``, off by default): most two-static warm starts violate
    their new belief's constraints by millimetres; phase I at t0 settles just outside and the cold
    retry does the work.  Dropping t to t0/mu when an outer iteration does not halve the violation
    converges in fewer outer iterations, and to a plan strictly feasible for its own belief."""
    import copy
    from dataclasses import replace
    from cilqg import solver as K
    from cilqg.guess import track
    from cilqg.infeasible import run_plan
    from cilqg.problem import control_bounds, get_method, kernel_belief, kernel_settings
    m = get_method("cilqg")
    outer = {"t0/mu": 0, "t0": 0}
    starts = 0
    for problem, U0, X0 in _closed_loop_problems("two-static", "cilqg", 1, 25):
        if U0 is None:
            continue
        N, nc = problem.horizon, len(problem.constraint_names())
        u_lo, u_hi = control_bounds(problem, m)
        U1 = track(problem.x0, X0, U0, u_lo, u_hi, problem.dt, problem.wheelbase, 0.0, np.empty((N + 1, 4)),
                   np.empty((N, 2)))[1]
        args = (kernel_belief(problem), problem.obstacle_arrays(), u_lo, u_hi)
        default = kernel_settings(problem, m, warm=True)
        strong = copy.copy(problem)
        strong.settings = replace(problem.settings, strong_phase1=True)
        warm = kernel_settings(strong, m, warm=True)
        assert default.t_strong == default.t0 and warm == default._replace(t_strong=default.t0 / default.mu)
        assert kernel_settings(problem, m).t_strong == warm.t0   # a cold start keeps t0
        if _start_violation(problem, U1, args, warm) <= 0.0:
            continue
        starts += 1
        for name, s in (("t0/mu", warm), ("t0", warm._replace(t_strong=warm.t0))):
            X, U, S = np.empty((N + 1, 4)), np.empty((N, 2)), np.empty((N + 1, 4, 4))
            r = run_plan(problem.x0, U0, U1, problem.ref, problem.Q, problem.R, *args, s, X, U, S, timer(False),
                         np.empty((N + 1, nc)))
            outer[name] += r.outer_iterations
            if name == "t0/mu" and r.status == K.STATUS_CONVERGED:
                assert r.max_constraint < 0.0 and r.barrier_t == warm.t_max
    assert starts >= 5
    assert outer["t0/mu"] < 0.75 * outer["t0"]


def test_strong_phase1_is_a_solver_setting_of_the_scenario_file():
    from scenarios.loader import loads
    from scenarios.table import ScenarioError
    lines = open(load("two-static").source).read().splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("[solver]"))
    with_line = lambda line: "\n".join(lines[:at + 1] + [line] + lines[at + 1:])
    assert loads(with_line("strong_phase1 = true")).problem().settings.strong_phase1 is True
    assert loads(with_line("strong_retry = false")).problem().settings.strong_retry is False
    assert load("two-static").problem().settings.strong_phase1 is False
    with pytest.raises(ScenarioError, match="strong_phase1"):
        loads(with_line("strong_phase1 = 1"))


def test_the_tracked_warm_start_returns_onto_the_previous_plan():
    """From a belief mean the filter moved sideways and turned, the shifted controls applied open
    loop drift off the previous plan; followed in closed loop (`guess.track`) they come back onto it,
    and the replan from that start converges."""
    from cilqg.guess import track
    from cilqg.model import rollout, step
    from cilqg.problem import control_bounds, get_method, shift, shift_states
    problem = load("two-static").problem()
    first = solve(problem, "cilqg")
    moved = problem.x0 + np.array([problem.dt * problem.x0[2], 0.3, 0.0, 0.04])
    problem.x0 = moved
    N = problem.horizon
    target, U0 = shift_states(first.states, problem.dt), shift(first.controls)
    u_lo, u_hi = control_bounds(problem, get_method("cilqg"))
    X_track, U_track = track(moved, target, U0, u_lo, u_hi, problem.dt, problem.wheelbase, 0.0, np.empty((N + 1, 4)),
                             np.empty((N, 2)))
    X_open = np.empty((N + 1, 4))
    rollout(moved, U0, problem.dt, problem.wheelbase, 0.0, X_open)
    off = lambda X: np.abs(X[N // 2:, 1] - target[N // 2:, 1]).max()  # lateral error, second half
    assert off(X_track) < 0.3 * off(X_open) and off(X_track) < 0.1
    assert np.all(U_track > u_lo) and np.all(U_track < u_hi)          # strictly inside the bounds
    x = moved.copy()                       # its states are the model's zero-noise steps under its controls
    for k in range(N):
        x = step(x, U_track[k], dt=problem.dt, wheelbase=problem.wheelbase)
        assert np.array_equal(X_track[k + 1], x)
    replan = solve(problem, "cilqg", warm_start=U0, warm_states=target)
    assert replan.status == "converged" and replan.barrier_t == problem.settings.t_max


def test_replan_mix_counts_the_valid_steps_only():
    from montecarlo.results.stats import REPLAN_STATUSES, replan_mix
    status = np.array([["converged", "infeasible", ""], ["fallback", "converged", "max_iterations"]], dtype=object)
    valid = np.array([[True, True, False], [True, True, False]])
    mix = replan_mix(status, valid)
    assert list(mix) == list(REPLAN_STATUSES)
    assert mix == {"converged": 0.5, "infeasible": 0.25, "recovered": 0.0, "max_iterations": 0.0, "fallback": 0.25}
    assert replan_mix(np.zeros((0, 3), object))["converged"] is None
    assert replan_mix(np.array(["stopped", "converged"], dtype=object))["stopped"] == 0.5


def test_violations_by_replan_counts_the_violated_steps_under_the_status_that_led_to_them():
    from montecarlo.results.stats import REPLAN_STATUSES, summarize, violations_by_replan
    status = np.array([["", "converged", "recovered", "recovered"], ["", "converged", "converged", "infeasible"],
                       ["", "converged", "fallback", ""]], dtype=object)
    valid = status != ""
    viol = np.zeros(status.shape + (2,), bool)
    viol[0, 2, 1] = viol[0, 3, :] = True     # two violated steps after `recovered` (one of them twice)
    viol[1, 3, 0] = True                     # one after `infeasible`
    viol[2, 3, 0] = True                     # not a step: not counted
    by = violations_by_replan(status, viol, valid)
    assert list(by) == list(REPLAN_STATUSES)
    assert by["converged"] == {"steps": 4, "violated": 0, "rate": 0.0, "share": 0.0}
    assert by["recovered"] == {"steps": 2, "violated": 2, "rate": 1.0, "share": pytest.approx(2 / 3)}
    assert by["infeasible"] == {"steps": 1, "violated": 1, "rate": 1.0, "share": pytest.approx(1 / 3)}
    assert by["fallback"]["steps"] == 1 and by["max_iterations"] == {"steps": 0, "violated": 0, "rate": None,
                                                                     "share": 0.0}
    s = summarize(np.ones(3, bool), viol, valid, np.zeros(status.shape + (4,), bool), np.zeros(status.shape, bool),
                  np.full(status.shape, 4.0), np.ones(status.shape), 0.98, status=status)
    assert s["violations_by_replan"] == by
    assert sum(v["violated"] for v in by.values()) == round(s["time_average_violation"] * valid.sum())
    quiet = violations_by_replan(status, np.zeros_like(viol), valid)
    assert all(v["share"] is None for v in quiet.values())


@pytest.mark.slow
def test_validate_reports_the_replan_status_mix(tmp_path, capsys):
    """``validate --json`` carries each method's replan status mix, equal to the stored statuses."""
    import json
    from conftest import SHORT_GAP
    from montecarlo import cli
    from montecarlo.results.store import Store
    path = tmp_path / "short-gap.toml"
    path.write_text(SHORT_GAP)
    out = tmp_path / "run"
    assert cli.main(["validate", str(path), "--methods", "cilqg", "--episodes", "2", "--jobs", "1",
                     "--out", str(out), "--json"]) == 0
    mix = json.loads(capsys.readouterr().out)["methods"]["cilqg"]["replans"]
    with Store(out) as st:
        a = st.arrays("cilqg")
    stored = a["status"][a["valid"]]
    assert sum(mix.values()) == pytest.approx(1.0)
    for name, share in mix.items():
        assert share == pytest.approx(float(np.mean(stored == name)))
    assert cli.main(["validate", str(path), "--resume", "--out", str(out)]) == 0
    row = [line for line in capsys.readouterr().out.splitlines() if line.startswith("replans")]
    assert len(row) == 1 and f"{100 * mix['converged']:.0f}" in row[0]
    assert cli.main(["validate", str(path), "--resume", "--out", str(out), "--json"]) == 0
    after = json.loads(capsys.readouterr().out)
    by = after["methods"]["cilqg"]["violations_by_replan"]
    hit = a["state_viol"].any(axis=2)[a["valid"]]
    for name, v in by.items():
        assert v["steps"] == int(np.sum(stored == name)) and v["violated"] == int(hit[stored == name].sum())
    starts = a["start"][a["valid"]]
    assert set(starts) <= {"warm", "cold", "braking", "detour"}
    for name, share in after["methods"]["cilqg"]["replan_starts"].items():
        assert share == pytest.approx(float(np.mean(starts == name)))


# =========================================================================== cold starts into an obstacle
BOX_ON_ROAD_BOX = (30.0, 34.0, -1.0, 1.0)  # x from, x to, y from, y to [m]: centred on the reference y = 0


@pytest.fixture(scope="module")
def box_on_road():
    """A straight road with one box centred on the reference within the horizon: the zero-control
    rollout heads straight at it."""
    from conftest import scenario_toml
    from scenarios.loader import loads
    x0, x1, y0, y1 = BOX_ON_ROAD_BOX
    return loads(scenario_toml("box-on-road", horizon=40, dt=0.2, extra=f"""
[[obstacles]]
vertices = [[{x0}, {y0}], [{x1}, {y0}], [{x1}, {y1}], [{x0}, {y1}]]
margin = 2.2
"""), "<box-on-road>").problem()


def test_the_trap_is_detected_only_where_the_rollout_heads_at_an_obstacle(box_on_road):
    from cilqg.guess import obstacles_in_the_way
    assert obstacles_in_the_way(box_on_road) == [0]
    for name in ("two-static", "curved-static", "dynamic"):  # ordinary solves try no detour
        assert obstacles_in_the_way(load(name).problem()) == [], name


def test_without_detours_a_cold_solve_stops_in_front_and_says_so(box_on_road):
    """The symmetric trap: from zero controls CILQR brakes in front of the margin and converges
    there; the plan reports the obstacle it stopped in front of.  The stronger phase I of
    `problem.strong_retry` gets CILQR round but not CILQG: the detours are still needed."""
    plan = solve(without_retry(box_on_road), "cilqr", detour=False)
    assert plan.status == "converged"
    assert plan.states[-1, 0] < BOX_ON_ROAD_BOX[0] - 2.2 and np.abs(plan.states[:, 1]).max() < 0.1
    assert plan.blocked and plan.blocked_by == "obstacle0"
    assert not solve(box_on_road, "cilqr", detour=False).blocked
    assert solve(box_on_road, "cilqg", detour=False).blocked_by == "obstacle0"


@pytest.mark.parametrize("method", list(METHODS))
def test_every_method_finds_a_plan_past_the_box(box_on_road, method):
    plan = solve(box_on_road, method)
    x0, x1, y0, y1 = BOX_ON_ROAD_BOX
    assert not plan.blocked, plan.blocked_by
    assert plan.states[-1, 0] > x1 + 2.2                          # past the box and its margin
    assert plan.states[-1, 2] > 0.8 * box_on_road.ref[-1, 2]      # at speed again
    assert plan.cost == pytest.approx(tracking_cost_numpy(box_on_road, plan.states, plan.controls), rel=1e-12)
    if method != "gbsp":                                          # the barrier methods keep their constraints
        assert plan.status == "converged" and plan.max_constraint < 0.0
        alongside = (plan.states[:, 0] > x0) & (plan.states[:, 0] < x1)
        assert np.all(np.abs(plan.states[alongside, 1]) > y1 + 2.2)  # beside the box, outside its margin
    assert plan.starts == 3                                       # zero controls and a detour either side


def test_two_static_open_cilqg_reports_that_it_stops_before_the_gap():
    """Sec. V-A: Open CILQG stops before the obstacles; its plan says so, and the others do not."""
    problem = load("two-static").problem()
    assert solve(problem, "open-cilqg").blocked
    for method in ("cilqg", "cilqr", "gbsp"):
        plan = solve(problem, method)
        assert not plan.blocked and plan.starts == 1, method


def _two_static(strong_retry=True, horizon=50, heading=0.0):
    """two-static with another ``horizon`` or initial ``heading``, and (``strong_retry=False``) without
    the cold solve's retries."""
    from scenarios.loader import loads
    text = open(load("two-static").source).read()
    text = text.replace("horizon = 50 ", f"horizon = {horizon} ", 1)
    text = text.replace("mean = [0.0, 0.0, 6.0, 0.0]", f"mean = [0.0, 0.0, 6.0, {heading}]")
    problem = loads(text, f"<two-static, horizon {horizon}, heading {heading}>").problem()
    return problem if strong_retry else without_retry(problem)


def test_a_cold_solve_whose_phase_i_stalls_in_the_gap_is_retried_with_a_stronger_barrier():
    """Notes N26 (`problem.strong_retry`): with a 300-step horizon, phase I from zero controls stalls
    in two-static's gap at t0 and is given up, and the braking start converges in front of
    obstacle1.  The retry, whose phase I drops t to t0/mu, gets through at speed."""
    before = solve(_two_static(strong_retry=False, horizon=300), "cilqg")
    assert before.status == "converged" and before.blocked_by == "obstacle1"
    assert before.start == "braking" and before.starts == 1 and before.states[-1, 0] < 25.0
    problem = _two_static(horizon=300)
    plan = solve(problem, "cilqg")
    assert plan.status == "converged" and not plan.blocked and plan.max_constraint < 0.0
    assert plan.starts == 3 and plan.start in ("cold", "detour")   # the retries from zero controls, the reference
    assert plan.states[-1, 0] > 0.95 * problem.ref[-1, 0] and plan.states[:, 2].min() > 4.5
    assert plan.cost < 1e-2 * before.cost
    assert plan.cost == pytest.approx(tracking_cost_numpy(problem, plan.states, plan.controls), rel=1e-12)


def test_other_side_tells_a_path_that_passes_an_obstacle_away_from_the_reference():
    from cilqg.guess import other_side
    problem = load("two-static").problem()
    assert other_side(problem, problem.ref) == []
    above = problem.ref.copy()
    above[:, 1] = 9.0                       # beyond obstacle0 (y 3.3 .. 7), on its far side from the reference
    assert other_side(problem, above) == [0]
    above[:, 1] = -9.0                      # beyond obstacle1 (y -6 .. -2)
    assert other_side(problem, above) == [1]
    above[:, 1] = 1.0                       # through the gap, as the reference
    assert other_side(problem, above) == []
    assert other_side(problem, above[:10]) == []   # not beside the obstacles at all


@pytest.mark.parametrize("method", ["cilqg", "cilqg-cl", "cilqr"])
def test_a_start_heading_away_from_the_reference_is_retried_from_the_reference(method):
    """Notes N26: headed 0.4 rad off the reference, the zero-control rollout passes above obstacle0,
    and the cold plan stays there (the barrier keeps it on that side: cost over 1,000).  The retry
    from the reference itself, followed by `guess.track`, goes through the gap."""
    from cilqg.guess import other_side
    before = solve(_two_static(strong_retry=False, heading=0.4), method)
    problem = _two_static(heading=0.4)
    assert other_side(problem, before.states) == [0] and before.cost > 1000.0
    plan = solve(problem, method)
    assert other_side(problem, plan.states) == [] and not plan.blocked
    assert plan.status == "converged" and plan.start == "detour" and plan.cost < 50.0
    assert plan.cost == pytest.approx(tracking_cost_numpy(problem, plan.states, plan.controls), rel=1e-12)


@pytest.mark.parametrize("name", ["two-static", "curved-static", "dynamic"])
def test_the_retry_leaves_the_plans_of_the_built_in_scenarios_as_they_were(name):
    """At the built-in horizons no cold solve stalls in front of an obstacle: with and without the
    retry every method's plan is the same, bit for bit, Open CILQG's on two-static included, whose
    plan stops before the gap by design: its two retries stop too, and are counted but not taken."""
    problem = load(name).problem()
    off = without_retry(problem)
    assert problem.settings.strong_retry and not off.settings.strong_retry
    for method in METHODS:
        a, b = solve(off, method), solve(problem, method)
        assert np.array_equal(a.controls, b.controls) and a.status == b.status, method
        retried = (name, method) == ("two-static", "open-cilqg")
        assert b.starts == a.starts + (2 if retried else 0), method
        assert (b.inner_iterations > a.inner_iterations) == retried, method
        assert a.blocked_by == b.blocked_by == ("obstacle1" if (name, method) == ("two-static", "open-cilqg")
                                                else ""), method


def test_bench_replans_reports_the_status_mix_next_to_the_cold_mean(tmp_path, capsys):
    import json
    from conftest import SHORT_GAP
    from montecarlo import cli
    path = tmp_path / "short-gap.toml"
    path.write_text(SHORT_GAP)
    assert cli.main(["bench", "--replans", "1", "--runs", "2", "--scenarios", str(path), "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert row["method"] == "cilqg" and row["episodes"] == 1 and row["replans"] > 0
    assert sum(row["status"].values()) == pytest.approx(1.0)
    assert row["ratio_to_cold"] == pytest.approx(row["mean_ms"] / row["cold_mean_ms"])
    assert row["mean_ms"] > 0 and row["p95_ms"] >= 0 and row["outer_iterations"] >= 1
    # the episode's wall time per step holds the solve and the rest of the loop
    assert row["step_ms"] > row["mean_ms"] and row["outside_solver_ms"] > 0 and row["episode_s"] > 0
    assert cli.main(["bench", "--replans", "0"]) == 2
    assert "--replans" in capsys.readouterr().err


def test_bench_replans_times_episodes_after_one_that_loads_the_loop(tmp_path, monkeypatch):
    """The measured episodes come after a discarded one: with no kernel cache, the simulator's and
    the EKF's compilation had made the first scenario's wall time per step 31 ms (1.3 ms loaded)."""
    from conftest import SHORT_GAP
    from montecarlo.reporting import timing
    path = tmp_path / "short-gap.toml"
    path.write_text(SHORT_GAP)
    calls, real = [], timing.run_episode
    monkeypatch.setattr(timing, "run_episode",
                        lambda sc, m, i, seed, **kw: calls.append(i) or real(sc, m, i, seed, **kw))
    row = timing.replans(load(str(path)), "cilqg", 2, cold_runs=1)
    assert calls == [2, 0, 1] and row["episodes"] == 2


@pytest.mark.slow
@pytest.mark.parametrize("index", [116, 353, 420, 768, 1921])
def test_closed_loop_cilqg_does_not_stop_in_the_gap(index):
    """Two-static episodes (seed 0) in which a phase-I shortcut for infeasible warm starts (t = 10,
    then straight to t_max) left the vehicle stopped in the gap, every replan infeasible, until the
    episode's last step (notes N25): with the cold schedule each one passes the gap."""
    from montecarlo.loop.episode import run_episode
    result = run_episode(load("two-static"), "cilqg", index, 0, keep_plans=False)
    last = result.steps[-1].true_state
    assert result.status == "ok"
    assert last[0] >= 40.0 and last[2] > 3.0   # past the stop distance, at speed


@pytest.mark.slow
def test_closed_loop_cilqg_with_strong_phase1_does_not_stop_in_the_gap():
    """Notes N25: with ``strong_phase1`` the strong barrier's least-violating plans brake, and taking
    them replan after replan stopped the vehicle of episode 116 in the gap.  A strong phase I that
    ends infeasible is repeated at t0, and the vehicle passes the gap."""
    from dataclasses import replace
    from montecarlo.loop.episode import run_episode
    scenario = load("two-static")
    scenario = replace(scenario, solver=replace(scenario.solver, strong_phase1=True))
    result = run_episode(scenario, "cilqg", 116, 0, keep_plans=False)
    last = result.steps[-1].true_state
    assert result.status == "ok"
    assert last[0] >= 40.0 and last[2] > 3.0   # past the stop distance, at speed


def _start_violation(problem, U, args, settings):
    """The largest tightened constraint value of the plan of ``U`` from ``problem``'s belief
    (``args``: belief, obstacles, control bounds): how infeasible a start it is."""
    from cilqg import solver as K
    N = problem.horizon
    return K.evaluate_start(problem.x0, U, *args, settings, np.empty((N + 1, 4)), np.empty((N + 1, 4, 4)),
                            timer(False)).cmax


def _closed_loop_problems(name, method, index, steps):
    """The replanning problems of episode ``index`` (seed 0) of ``name`` with their warm starts,
    ``(problem, warm_start, warm_states)`` per step, driven by `solve` as `montecarlo.loop.episode` is."""
    from cilqg.problem import shift, shift_states
    from montecarlo.loop import simulator as sim
    from montecarlo.loop.estimator import BicycleEKF
    scenario = load(name)
    streams = sim.episode_streams(0, index)
    world, ekf = sim.initial_world(scenario, streams), BicycleEKF(scenario)
    plan = None
    for _ in range(steps):
        problem = scenario.problem(ekf.mean, ekf.P, world.t, sim.observe_obstacles(scenario, world, streams))
        start = (None, None) if plan is None else (shift(plan.controls), shift_states(plan.states, problem.dt))
        yield problem, start[0], start[1]
        plan = solve(problem, method, warm_start=start[0], warm_states=start[1])
        world, _ = sim.advance(scenario, world, plan.controls[0].copy(), streams)
        ekf.step(plan.controls[0].copy(), sim.sense(scenario, world, streams))


@pytest.mark.parametrize("method", ["cilqg", "cilqg-cl"])
def test_a_warm_start_that_runs_out_of_iterations_is_compared_with_the_cold_starts(method):
    """Notes N29: in closed loop a shifted plan can sit in a slow basin (a crawl through the gap) that
    Algorithm 1 leaves only a little per outer iteration, so it ends at max_iterations far above
    what a cold start reaches.  `solve` then also runs the cold starts and keeps the better plan."""
    from cilqg import solver as K
    from cilqg.infeasible import run_plan
    from cilqg.problem import get_method, kernel_settings
    m = get_method(method)
    found = 0
    for problem, U0, X0 in _closed_loop_problems("two-static", method, 0, 40):
        if U0 is None:
            continue
        from cilqg.problem import control_bounds, kernel_belief
        from cilqg.guess import track
        N = problem.horizon
        u_lo, u_hi = control_bounds(problem, m)
        U1 = track(problem.x0, X0, U0, u_lo, u_hi, problem.dt, problem.wheelbase, 0.0, np.empty((N + 1, 4)),
                   np.empty((N, 2)))[1]
        X, U, S = np.empty((N + 1, 4)), np.empty((N, 2)), np.empty((N + 1, 4, 4))
        alone = run_plan(problem.x0, U0, U1, problem.ref, problem.Q, problem.R, kernel_belief(problem),
                         problem.obstacle_arrays(), u_lo, u_hi, kernel_settings(problem, m, warm=True), X, U, S,
                         timer(False), np.empty((N + 1, len(problem.constraint_names()))))
        if alone.status != K.STATUS_MAX_ITER:
            continue
        found += 1
        plan = solve(problem, method, warm_start=U0, warm_states=X0)
        cold = solve(without_retry(problem), method)  # the cold starts a replan is compared with
        # compared with the cold starts; their runs that the warm start's way out already made are
        # not made again (`infeasible.cold_run`), so the iterations can stay those of the warm start
        assert plan.starts >= 2 and plan.outer_iterations >= alone.outer_iterations
        assert plan.cost <= alone.cost
        if cold.status == "converged" and cold.max_constraint < 0.0 and not cold.blocked:
            assert plan.status == "converged" and plan.cost <= cold.cost + 1e-9
    assert found >= 1  # the closed loop of this episode does run into such a replan


@pytest.mark.parametrize("method", ["cilqg", "cilqg-cl"])
def test_a_solve_makes_each_cold_run_once(method, monkeypatch):
    """Notes N29: a warm start whose way out (N20) ran Algorithm 1 from zero controls and from the
    braking sequence, and which is then compared with the cold starts, needs those runs again.  A
    solve makes each once (`infeasible.ColdRuns`): against a solve that makes them again for every
    start, the same plans bit for bit, in fewer inner iterations."""
    import cilqg.problem as P
    from cilqg.infeasible import run_plan

    def unshared(*args, **kw):  # every start its own cold runs, as if nothing were kept
        return run_plan(*args, **{**kw, "runs": None})

    fewer = 0
    for problem, U0, X0 in _closed_loop_problems("two-static", method, 3, 40):
        shared = solve(problem, method, warm_start=U0, warm_states=X0)
        with monkeypatch.context() as mp:
            mp.setattr(P, "run_plan", unshared)
            again = solve(problem, method, warm_start=U0, warm_states=X0)
        assert (shared.status, shared.starts, shared.blocked_by) == (again.status, again.starts, again.blocked_by)
        for a, b in ((shared.states, again.states), (shared.controls, again.controls), (shared.cov, again.cov)):
            assert np.array_equal(a, b)
        assert shared.inner_iterations <= again.inner_iterations
        fewer += shared.inner_iterations < again.inner_iterations
    assert fewer >= 1  # the episode has such replans


@pytest.mark.slow
@pytest.mark.parametrize("index", [1825, 5221, 7139, 7462])
def test_closed_loop_cilqg_cl_does_not_stall_inside_a_margin(index):
    """Two-static episodes (seed 0) in which CILQG-CL, warm starting from crawl plans, stopped inside
    obstacle1's margin and violated it until the episode ended (notes N29): with the cold starts
    compared each one passes the gap without a violation."""
    from montecarlo.loop.episode import run_episode
    scenario = load("two-static")
    result = run_episode(scenario, "cilqg-cl", index, 0, keep_plans=False)
    assert result.status == "ok"
    assert len(result.steps) < scenario.episode_steps  # it reached the stop distance
    assert max(float(np.max(s.state_margins[:-1])) for s in result.steps) <= 0.0


def test_a_plan_that_ends_beside_an_obstacle_has_not_got_past_it():
    """`guess.blocking_obstacle`: a plan that ends between the near and far end of an obstacle's
    margin (a crawl into the two-static gap) has not got past it, as one that ends in front of it;
    one that ends beyond the margin has."""
    from cilqg.guess import blocking_obstacle
    problem = load("two-static").problem()
    plan = solve(problem, "cilqg")
    assert blocking_obstacle(problem, plan.states) is None
    xs = np.concatenate([np.asarray(p)[:, 0] for p in problem.polygons])
    for end_x, blocked in ((xs.min() - 3.0, True), (0.5 * (xs.min() + xs.max()), True), (xs.max() + 5.0, False)):
        states = plan.states.copy()
        states[:, 0] = np.minimum(states[:, 0], end_x)
        assert (blocking_obstacle(problem, states) is not None) == blocked, end_x


def test_the_projection_onto_the_reference_is_the_nearest_states_frame():
    """`guess.reference_frame` against its definition, in numpy: the arc length along the reference
    polyline, and each point's offset from its nearest reference state along and across that
    state's heading."""
    from cilqg.geometry import signed_distance
    from cilqg.guess import NEAR_REFERENCE, blocking_obstacle, obstacle_gates, reference_frame
    for name in ("two-static", "curved-static", "slalom"):
        problem = load(name).problem()
        pos, heading = problem.ref[:, :2], problem.ref[:, 3]
        points = np.random.default_rng(0).uniform(pos.min(0) - 5.0, pos.max(0) + 5.0, (400, 2))
        s, along, lateral = reference_frame(problem, points)
        s_ref = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pos, axis=0).T))])
        j = np.argmin(np.linalg.norm(pos[None] - points[:, None], axis=2), axis=1)
        rel = points - pos[j]
        t = np.column_stack([np.cos(heading[j]), np.sin(heading[j])])
        assert np.allclose(s, s_ref, atol=1e-12)
        assert np.allclose(along, s_ref[j] + np.sum(rel * t, axis=1), atol=1e-12)
        assert np.allclose(lateral, rel[:, 1] * t[:, 0] - rel[:, 0] * t[:, 1], atol=1e-12)
        # the gates: the near obstacles' vertices in that frame, widened by the margin, bit for bit
        plan, gates = solve(problem, "cilqg"), obstacle_gates(problem)
        near = [i for i, poly in enumerate(problem.polygons)
                if np.min([signed_distance(p, poly)[0] for p in pos]) < problem.poly_margin[i] + NEAR_REFERENCE]
        expect = [(i, reference_frame(problem, problem.polygons[i])[1].min() - problem.poly_margin[i],
                   reference_frame(problem, problem.polygons[i])[1].max() + problem.poly_margin[i]) for i in near]
        assert gates == ((s[-1], expect) if near else (None, [])) and len(near) >= (name != "curved-static")
        # blocking_obstacle: the gates `solve` finds once give the answers it finds on its own, and
        # where the plan's end lies in that frame decides
        assert blocking_obstacle(problem, plan.states) is None
        for end_x in np.linspace(plan.states[0, 0], plan.states[-1, 0], 7):
            states = plan.states.copy()
            states[:, 0] = np.minimum(states[:, 0], end_x)
            assert blocking_obstacle(problem, states, gates) == blocking_obstacle(problem, states)


@pytest.mark.slow
@pytest.mark.parametrize("index", [13, 51, 54, 151])
def test_closed_loop_cilqg_cl_does_not_crawl_to_a_stop_at_the_gap(index):
    """Two-static episodes (seed 0) in which CILQG-CL's warm starts converged, replan after replan,
    to crawls into the gap that ended beside the obstacles, until the vehicle stopped at the gap's
    entrance (notes N29): with such plans compared with the cold starts, each reaches the stop distance."""
    from montecarlo.loop.episode import run_episode
    scenario = load("two-static")
    result = run_episode(scenario, "cilqg-cl", index, 0, keep_plans=False)
    assert result.status == "ok"
    assert len(result.steps) < scenario.episode_steps
