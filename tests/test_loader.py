"""Scenario files: the built-ins, the loader's API, one test per validation rule, and the limits of
every number (a scenario at a limit plans with every method; just past it, the loader names the field)."""
import dataclasses
import math
import pathlib
import pickle

import numpy as np
import pytest

from cilqg.geometry import is_convex_ccw, polygon_area
from cilqg.problem import METHODS, Problem, SolverSettings, solve
from cilqg.reference import Path
from scenarios import limits, loader
from scenarios.loader import BUILTIN_DIR, ScenarioError, builtin_names, load, loads
from scenarios.scenario import Cost, Scenario

BUILTINS = ["curved-static", "dynamic", "slalom", "two-static", "two-static-999"]

# A valid scenario using every section; each case below breaks exactly one field of it.
BASE = """\
name = "base"
description = "test scenario"
p = 0.98
horizon = 20
dt = 0.2

[vehicle]
wheelbase = 2.5
length = 4.0
width = 1.8

[noise]
actuator_std = [0.3, 0.02]
measurement_std = [0.1, 0.1, 0.05, 0.02]
measurement_floor = 1e-6

[initial]
mean = [0.0, 0.0, 6.0, 0.0]
std = [0.1, 0.1, 0.1, 0.01]

[reference]
speed = 6.0
points = [[0.0, 0.0], [200.0, 0.0]]

[bounds]
accel = [-4.0, 2.0]
curvature = [-0.2, 0.2]

[cost]
q_lat = 1.0
r_accel = 1.0

[solver]
t0 = 1.0
mu = 8.0
t_max = 1000.0
max_outer = 12

[[obstacles]]
vertices = [[25.0, 2.2], [31.0, 2.2], [31.0, 6.0], [25.0, 6.0]]
margin = 1.0

[[obstacles]]
box = { center = [28.0, -3.4], length = 6.0, width = 5.2, heading_deg = 0.0 }
margin = 1.0

[[moving_obstacles]]
path = [[0.0, 10.0], [100.0, 10.0]]
speed = 4.0
start = 0.0
cov0_std = [0.2, 0.2]
cov_rate_std = [0.3, 0.3]
margin = 3.0

[episode]
steps = 60
stop_distance = 80.0
"""

ARC = "arc = { center = [0.0, 30.0], radius = 30.0, start_deg = -90.0, end_deg = 0.0, lead_in = 10.0, lead_out = 40.0 }"
POINTS = "points = [[0.0, 0.0], [200.0, 0.0]]"
VERTS0 = "vertices = [[25.0, 2.2], [31.0, 2.2], [31.0, 6.0], [25.0, 6.0]]"
BOX1 = "box = { center = [28.0, -3.4], length = 6.0, width = 5.2, heading_deg = 0.0 }"


def mutate(*pairs, text=BASE):
    """``text`` with each ``(old, new)`` replaced; ``old`` must occur exactly once."""
    for old, new in pairs:
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    return text


def assert_same(a, b, path="scenario", skip=()):
    """Field-by-field equality of scenarios (numpy arrays compared exactly)."""
    if dataclasses.is_dataclass(a):
        assert type(a) is type(b), path
        for f in dataclasses.fields(a):
            if f.name not in skip:
                assert_same(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, (tuple, list)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{path}[{i}]")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape, path
        np.testing.assert_array_equal(a, b, err_msg=path)
    else:
        assert type(a) is type(b) and a == b, (path, a, b)


def field_of(text):
    with pytest.raises(ScenarioError) as info:
        loads(text)
    return info.value


# ----------------------------------------------------------------------------- built-ins and API
def test_builtin_names():
    assert builtin_names() == BUILTINS
    assert BUILTIN_DIR == pathlib.Path(loader.__file__).resolve().parent
    assert all((BUILTIN_DIR / f"{n}.toml").is_file() for n in BUILTINS)


@pytest.mark.parametrize("name", BUILTINS)
def test_builtin_loads_and_builds_a_problem(name):
    sc = load(name)
    assert isinstance(sc, Scenario) and sc.name == name
    assert sc.source == str(BUILTIN_DIR / f"{name}.toml")
    assert sc.text == (BUILTIN_DIR / f"{name}.toml").read_text()
    for arr, shape in [(sc.actuator_cov, (2, 2)), (sc.measurement_cov, (4, 4)), (sc.initial_mean, (4,)),
                       (sc.initial_cov, (4, 4)), (sc.accel_bounds, (2,)), (sc.curvature_bounds, (2,))]:
        assert isinstance(arr, np.ndarray) and arr.dtype == float and arr.shape == shape
    assert isinstance(sc.reference, Path)
    for ob in sc.obstacles:
        assert is_convex_ccw(ob.vertices)
    pr = sc.problem()
    assert isinstance(pr, Problem) and pr.horizon == sc.horizon
    assert pr.mov_mean.shape == (len(sc.moving_obstacles), sc.horizon + 1, 2)



@pytest.mark.parametrize("name", ["curved-static", "dynamic", "two-static"])
def test_problem_is_its_definition_and_shares_no_array(name):
    """`Scenario.problem` (kernels and arrays computed once per scenario) against its definition in numpy:
    the reference ``ref_speed k dt`` ahead along the path, turned as the belief, the weights along and
    across it, the obstacles' prediction given an observation and without one."""
    sc = load(name)
    rng = np.random.default_rng(3)
    mean = sc.initial_mean + np.array([12.0, 0.4, -1.0, 2 * np.pi + 0.1])   # a belief one turn further round
    t, offsets = 2.4, rng.normal(size=(len(sc.moving_obstacles), 2))
    pr = sc.problem(mean, sc.initial_cov, t, offsets)
    k = np.arange(sc.horizon + 1)
    pos, h = sc.reference.sample(sc.reference.project(mean[:2]) + sc.ref_speed * sc.dt * k)
    h = h + 2 * np.pi * np.round((mean[3] - h[0]) / (2 * np.pi))
    assert np.array_equal(pr.ref[:, :2], pos) and np.array_equal(pr.ref[:, 3], h)
    assert np.all(pr.ref[:, 2] == sc.ref_speed)
    c = sc.cost
    ch, sh = np.cos(h), np.sin(h)
    Q = np.zeros((len(h), 4, 4))
    Q[:, 0, 0] = c.q_lon * ch ** 2 + c.q_lat * sh ** 2
    Q[:, 1, 1] = c.q_lon * sh ** 2 + c.q_lat * ch ** 2
    Q[:, 0, 1] = Q[:, 1, 0] = (c.q_lon - c.q_lat) * ch * sh
    Q[:, 2, 2], Q[:, 3, 3] = c.q_speed, c.q_heading
    Q[-1] *= c.terminal_scale
    assert np.array_equal(pr.Q, Q)
    assert np.array_equal(pr.R, np.diag([c.r_accel, c.r_steer]))
    tau = sc.dt * k
    for j, ob in enumerate(sc.moving_obstacles):
        assert np.array_equal(pr.mov_mean[j], ob.nominal(t + tau)[0] + offsets[j])
        assert np.array_equal(pr.mov_cov[j], ob.cov0 + tau[:, None, None] * ob.cov_rate)
        unconditional = sc.problem(mean, sc.initial_cov, t, None)
        assert np.array_equal(unconditional.mov_cov[j], ob.cov0 + (tau + t)[:, None, None] * ob.cov_rate)
    # a problem's arrays are its own: writing into one leaves the next problem of the scenario as it was
    for a in (pr.R, pr.poly_margin, pr.mov_margin, pr.mov_cov):
        a[...] = -1.0
    pr.polygons.clear()
    again = sc.problem(mean, sc.initial_cov, t, offsets)
    assert np.array_equal(again.R, np.diag([c.r_accel, c.r_steer])) and len(again.polygons) == len(sc.obstacles)
    assert np.array_equal(again.poly_margin, [o.margin for o in sc.obstacles])
    assert np.array_equal(again.mov_margin, [o.margin for o in sc.moving_obstacles])
    assert np.all(again.mov_cov > -1.0) if again.mov_cov.size else True

def test_builtin_values():
    """The loader carries each built-in file's numbers into the Scenario (read independently with tomllib)."""
    import tomllib
    for name in BUILTINS:
        sc = load(name)
        raw = tomllib.loads(sc.text)
        assert (sc.p, sc.horizon, sc.dt) == (raw["p"], raw["horizon"], raw["dt"])
        assert (sc.episode_steps, sc.stop_distance) == (raw["episode"]["steps"], raw["episode"]["stop_distance"])
        np.testing.assert_allclose(sc.actuator_cov, np.diag(raw["noise"]["actuator_std"]) ** 2)
        np.testing.assert_allclose(sc.measurement_cov, np.diag(raw["noise"]["measurement_std"]) ** 2)
        np.testing.assert_allclose(sc.initial_mean, raw["initial"]["mean"])
        np.testing.assert_allclose(sc.curvature_bounds, raw["bounds"]["curvature"])
        assert sc.ref_speed == raw["reference"]["speed"]
        assert sc.cost == Cost(**raw.get("cost", {}))
        for ob, rob in zip(sc.obstacles, raw.get("obstacles", [])):
            assert ob.margin == rob["margin"]
            if "vertices" in rob:
                np.testing.assert_allclose(ob.vertices, rob["vertices"])
            else:
                np.testing.assert_allclose(ob.vertices.mean(axis=0), rob["box"]["center"], atol=1e-9)
        for ob, rob in zip(sc.moving_obstacles, raw.get("moving_obstacles", [])):
            assert (ob.speed, ob.start, ob.margin) == (rob["speed"], rob["start"], rob["margin"])

    cur = load("curved-static")
    pts = cur.reference.points
    np.testing.assert_allclose(pts[0], [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(pts[-1], [30.0, 60.0], atol=1e-12)
    on_arc = pts[1:-1]
    np.testing.assert_allclose(np.hypot(*(on_arc - [10.0, 20.0]).T), 20.0, atol=1e-9)
    assert cur.reference.length == pytest.approx(10 + 20 * math.pi / 2 + 40, rel=1e-3)
    _, heading = cur.reference.sample([5.0, 100.0])
    np.testing.assert_allclose(heading, [0.0, math.pi / 2], atol=1e-12)  # left turn

def test_two_static_999_is_two_static_at_p_0999_with_scaled_noise_and_its_plan_passes_the_gap():
    """The same road, obstacles, margins, horizon, bounds and episode as two-static; p = 0.999; every
    noise standard deviation 0.6 x two-static's; and CILQG's first plan passes the gap feasibly."""
    a, b = load("two-static"), load("two-static-999")
    assert (b.p, b.name) == (0.999, "two-static-999") and a.p == 0.98
    assert (b.horizon, b.dt, b.episode_steps, b.stop_distance, b.ref_speed) == (
        a.horizon, a.dt, a.episode_steps, a.stop_distance, a.ref_speed)
    assert len(a.obstacles) == len(b.obstacles) == 2 and not b.moving_obstacles
    for oa, ob in zip(a.obstacles, b.obstacles):
        np.testing.assert_array_equal(oa.vertices, ob.vertices)
        assert oa.margin == ob.margin
    np.testing.assert_array_equal(a.reference.points, b.reference.points)
    np.testing.assert_array_equal(a.initial_mean, b.initial_mean)
    for cov in ("actuator_cov", "measurement_cov", "initial_cov"):
        np.testing.assert_allclose(getattr(b, cov), 0.36 * getattr(a, cov), rtol=1e-12)
    plan = solve(b.problem(), "cilqg")
    assert plan.status == "converged" and not plan.blocked
    assert plan.states[-1, 0] > 31.0 + 2.2          # past the boxes and their margins within the horizon
    assert plan.states[:, 2].min() > 0.5 * b.ref_speed


def test_user_file_loads_like_builtin(tmp_path):
    for name in BUILTINS:
        user = tmp_path / f"my-{name}.toml"
        user.write_text((BUILTIN_DIR / f"{name}.toml").read_text())
        a, b = load(name), load(user)
        assert_same(a, b, skip=("source",))
        assert b.source == str(user) and a.text == b.text
        assert_same(load(str(user)), b)


def test_loads_sets_source_and_text():
    sc = loads(BASE)
    assert sc.source == "<string>" and sc.text == BASE
    assert loads(BASE, source="x.toml").source == "x.toml"


def test_std_and_cov_round_trip():
    def cov_text(std):
        return "[" + ", ".join("[" + ", ".join(repr(s * s if i == j else 0.0) for j in range(len(std))) + "]"
                               for i, s in enumerate(std)) + "]"

    text = mutate(("actuator_std = [0.3, 0.02]", f"actuator_cov = {cov_text([0.3, 0.02])}"),
                  ("measurement_std = [0.1, 0.1, 0.05, 0.02]",
                   f"measurement_cov = {cov_text([0.1, 0.1, 0.05, 0.02])}"),
                  ("std = [0.1, 0.1, 0.1, 0.01]", f"cov = {cov_text([0.1, 0.1, 0.1, 0.01])}"),
                  ("cov0_std = [0.2, 0.2]", f"cov0 = {cov_text([0.2, 0.2])}"),
                  ("cov_rate_std = [0.3, 0.3]", f"cov_rate = {cov_text([0.3, 0.3])}"))
    assert "_std" not in text
    assert_same(loads(BASE), loads(text), skip=("text",))


def test_defaults():
    sc = loads(mutate(("measurement_floor = 1e-6\n", ""), ("[episode]\nsteps = 60\nstop_distance = 80.0\n", ""),
                      ("[cost]\nq_lat = 1.0\nr_accel = 1.0\n", ""),
                      ("[solver]\nt0 = 1.0\nmu = 8.0\nt_max = 1000.0\nmax_outer = 12\n", ""),
                      ('description = "test scenario"\n', "")))
    assert sc.measurement_floor == 1e-6 and sc.episode_steps == 60 and sc.stop_distance == math.inf
    assert sc.cost == Cost() and sc.solver == SolverSettings() and sc.description == ""
    ob = sc.moving_obstacles[0]
    assert (ob.length, ob.width) == (4.5, 1.8)


def test_values_converted():
    sc = loads(mutate(("dt = 0.2", "dt = 1"), ("max_outer = 12", "max_outer = 7"), ("q_lat = 1.0", "q_lat = 3")))
    assert type(sc.dt) is float and sc.dt == 1.0
    assert type(sc.solver.max_outer) is int and sc.solver.max_outer == 7
    assert type(sc.solver.t_max) is float and type(sc.cost.q_lat) is float and sc.cost.q_lat == 3.0
    np.testing.assert_allclose(sc.obstacles[1].vertices.min(axis=0), [25.0, -6.0])
    assert sc.moving_obstacles[0].nominal([0.0, 1.0])[0].tolist() == [[0.0, 10.0], [4.0, 10.0]]


def test_clockwise_polygon_accepted():
    cw = "vertices = [[25.0, 6.0], [31.0, 6.0], [31.0, 2.2], [25.0, 2.2]]"
    a, b = loads(BASE), loads(mutate((VERTS0, cw)))
    assert polygon_area(b.obstacles[0].vertices) > 0 and is_convex_ccw(b.obstacles[0].vertices)
    np.testing.assert_array_equal(a.obstacles[0].vertices, b.obstacles[0].vertices)


def test_arc_reference():
    sc = loads(mutate((POINTS, ARC)))
    pts = sc.reference.points
    np.testing.assert_allclose(pts[0], [-10.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(pts[1], [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(pts[-2], [30.0, 30.0], atol=1e-12)
    np.testing.assert_allclose(pts[-1], [30.0, 70.0], atol=1e-12)
    # clockwise (right turn), no lead pieces
    cw = loads(mutate((POINTS, "arc = { center = [0.0, -30.0], radius = 30.0, start_deg = 90.0, end_deg = 0.0 }")))
    _, h = cw.reference.sample([0.0, cw.reference.length])
    np.testing.assert_allclose(h, [0.0, -math.pi / 2], atol=0.02)
    np.testing.assert_allclose(cw.reference.points[[0, -1]], [[0.0, 0.0], [30.0, -30.0]], atol=1e-12)


def test_error_str_and_pickle(tmp_path):
    err = field_of(mutate(("p = 0.98", "p = 1.5")))
    assert (err.field, str(err)) == ("p", f"p: {err.message}") and "(0.5, 1)" in err.message
    assert isinstance(err, ValueError)
    f = tmp_path / "bad.toml"
    f.write_text(mutate(("p = 0.98", "p = 1.5")))
    with pytest.raises(ScenarioError) as info:
        load(f)
    assert str(info.value) == f"{f}: p: {info.value.message}" and info.value.source == str(f)
    again = pickle.loads(pickle.dumps(info.value))
    assert (again.field, again.message, str(again)) == ("p", info.value.message, str(info.value))
    assert str(ScenarioError("noise.actuator_cov", "bad")) == "noise.actuator_cov: bad"


def test_first_bad_field_is_reported():
    assert field_of(mutate(("dt = 0.2", "dt = -1.0"), ("p = 0.98", "p = 2.0"))).field == "p"
    assert field_of(mutate(("margin = 3.0", "margin = -3.0"), ("steps = 60", "steps = 0"))).field \
        == "moving_obstacles[0].margin"


def test_unknown_builtin_name_and_missing_file(tmp_path):
    with pytest.raises(ScenarioError) as info:
        load("two-statik")
    assert info.value.field == "scenario"
    assert all(n in info.value.message for n in BUILTINS) and "did you mean 'two-static'" in info.value.message
    with pytest.raises(ScenarioError) as info:
        load(tmp_path / "nope.toml")
    assert info.value.field == "scenario" and "nope.toml" in info.value.message
    with pytest.raises(ScenarioError) as info:
        load(str(tmp_path / "nope.toml"))
    assert info.value.field == "scenario"


def test_toml_syntax_error_line():
    err = field_of(mutate(("horizon = 20", "horizon = ")))
    line = BASE.splitlines().index("horizon = 20") + 1
    assert err.field == "toml" and err.message.startswith(f"line {line},")


def test_unknown_key_suggests():
    err = field_of(mutate(("[noise]", "[nosie]")))
    assert err.field == "nosie" and "'noise'" in err.message


# ----------------------------------------------------------------------------- one case per rule
# (id, replacements, expected field)
CASES = [
    # missing required fields / tables
    ("missing-name", [('name = "base"\n', "")], "name"),
    ("missing-dt", [("dt = 0.2\n", "")], "dt"),
    ("missing-wheelbase", [("wheelbase = 2.5\n", "")], "vehicle.wheelbase"),
    ("missing-table", [("[bounds]\naccel = [-4.0, 2.0]\ncurvature = [-0.2, 0.2]\n", "")], "bounds"),
    ("missing-std-and-cov", [("actuator_std = [0.3, 0.02]\n", "")], "noise.actuator_std"),
    ("missing-points-and-arc", [(POINTS + "\n", "")], "reference.points"),
    ("missing-obstacle-margin", [(VERTS0 + "\nmargin = 1.0\n", VERTS0 + "\n")], "obstacles[0].margin"),
    ("missing-moving-speed", [("speed = 4.0\n", "")], "moving_obstacles[0].speed"),
    ("missing-arc-radius", [(POINTS, ARC.replace("radius = 30.0, ", ""))], "reference.arc.radius"),
    # unknown keys at every level
    ("unknown-table", [("[noise]", "[nosie]")], "nosie"),
    ("unknown-top-key", [("dt = 0.2", "dt = 0.2\nhorizn = 3")], "horizn"),
    ("unknown-obstacle-key", [(VERTS0 + "\nmargin = 1.0", VERTS0 + "\nmargn = 1.0")], "obstacles[0].margn"),
    ("unknown-cost-key", [("q_lat = 1.0", "q_latt = 1.0")], "cost.q_latt"),
    ("unknown-solver-key", [("mu = 8.0", "muu = 8.0")], "solver.muu"),
    ("unknown-arc-key", [(POINTS, ARC.replace("radius", "radiu"))], "reference.arc.radiu"),
    ("unknown-box-key", [(BOX1, BOX1.replace("width", "widht"))], "obstacles[1].box.widht"),
    ("unknown-episode-key", [("steps = 60", "step = 60")], "episode.step"),
    # wrong types
    ("string-as-number", [("dt = 0.2", 'dt = "0.2"')], "dt"),
    ("float-as-int", [("horizon = 20", "horizon = 20.0")], "horizon"),
    ("float-as-solver-int", [("max_outer = 12", "max_outer = 12.5")], "solver.max_outer"),
    ("float-as-steps", [("steps = 60", "steps = 60.0")], "episode.steps"),
    ("number-as-name", [('name = "base"', "name = 3")], "name"),
    ("scalar-as-vector", [("actuator_std = [0.3, 0.02]", "actuator_std = 0.3")], "noise.actuator_std"),
    ("string-in-vector", [("mean = [0.0, 0.0, 6.0, 0.0]", 'mean = [0.0, "0", 6.0, 0.0]')], "initial.mean"),
    ("table-as-number", [("wheelbase = 2.5", "wheelbase = { a = 1 }")], "vehicle.wheelbase"),
    ("number-as-table", [("[vehicle]\nwheelbase = 2.5\nlength = 4.0\nwidth = 1.8\n", "vehicle = 3\n")],
     "vehicle"),
    ("table-not-array-of-tables", [("[[obstacles]]\n" + VERTS0, "[obstacles]\n" + VERTS0),
                                   ("[[obstacles]]\n" + BOX1 + "\nmargin = 1.0\n", "")], "obstacles"),
    ("array-of-numbers", [("[[obstacles]]\n" + VERTS0 + "\nmargin = 1.0\n", ""),
                          ("[[obstacles]]\n" + BOX1 + "\nmargin = 1.0\n", ""),
                          ('dt = 0.2', 'dt = 0.2\nobstacles = [1, 2]')], "obstacles[0]"),
    # booleans are not numbers
    ("bool-dt", [("dt = 0.2", "dt = true")], "dt"),
    ("bool-p", [("p = 0.98", "p = false")], "p"),
    ("bool-horizon", [("horizon = 20", "horizon = true")], "horizon"),
    ("bool-in-std", [("actuator_std = [0.3, 0.02]", "actuator_std = [true, 0.02]")], "noise.actuator_std"),
    ("bool-margin", [("margin = 3.0", "margin = true")], "moving_obstacles[0].margin"),
    # NaN / inf
    ("nan-dt", [("dt = 0.2", "dt = nan")], "dt"),
    ("inf-p", [("p = 0.98", "p = inf")], "p"),
    ("inf-length", [("length = 4.0", "length = inf")], "vehicle.length"),
    ("nan-in-mean", [("mean = [0.0, 0.0, 6.0, 0.0]", "mean = [nan, 0.0, 6.0, 0.0]")], "initial.mean"),
    ("inf-in-points", [(POINTS, "points = [[0.0, 0.0], [inf, 0.0]]")], "reference.points"),
    ("inf-stop-distance", [("stop_distance = 80.0", "stop_distance = inf")], "episode.stop_distance"),
    ("nan-cost", [("r_accel = 1.0", "r_accel = nan")], "cost.r_accel"),
    # p out of (0.5, 1)
    ("p-0.5", [("p = 0.98", "p = 0.5")], "p"),
    ("p-1.0", [("p = 0.98", "p = 1.0")], "p"),
    ("p-1.2", [("p = 0.98", "p = 1.2")], "p"),
    ("p-int-1", [("p = 0.98", "p = 1")], "p"),
    # other ranges
    ("horizon-1", [("horizon = 20", "horizon = 1")], "horizon"),
    ("dt-0", [("dt = 0.2", "dt = 0.0")], "dt"),
    ("wheelbase-negative", [("wheelbase = 2.5", "wheelbase = -2.5")], "vehicle.wheelbase"),
    ("floor-negative", [("measurement_floor = 1e-6", "measurement_floor = -1e-6")], "noise.measurement_floor"),
    ("negative-std", [("actuator_std = [0.3, 0.02]", "actuator_std = [-0.3, 0.02]")], "noise.actuator_std"),
    ("negative-initial-speed", [("mean = [0.0, 0.0, 6.0, 0.0]", "mean = [0.0, 0.0, -1.0, 0.0]")], "initial.mean"),
    ("reference-speed-0", [("speed = 6.0", "speed = 0.0")], "reference.speed"),
    ("negative-cost", [("r_accel = 1.0", "r_accel = -1.0")], "cost.r_accel"),
    ("solver-mu-1", [("mu = 8.0", "mu = 1.0")], "solver.mu"),
    ("solver-int-0", [("max_outer = 12", "max_outer = 0")], "solver.max_outer"),
    ("solver-t-max-below-t0", [("t_max = 1000.0", "t_max = 0.5")], "solver.t_max"),
    ("solver-t0-0", [("t0 = 1.0", "t0 = 0.0")], "solver.t0"),
    ("negative-margin", [(VERTS0 + "\nmargin = 1.0", VERTS0 + "\nmargin = -1.0")], "obstacles[0].margin"),
    ("moving-negative-speed", [("speed = 4.0", "speed = -4.0")], "moving_obstacles[0].speed"),
    ("moving-negative-start", [("start = 0.0", "start = -1.0")], "moving_obstacles[0].start"),
    ("moving-length-0", [("margin = 3.0", "margin = 3.0\nlength = 0.0")], "moving_obstacles[0].length"),
    ("steps-0", [("steps = 60", "steps = 0")], "episode.steps"),
    ("stop-distance-0", [("stop_distance = 80.0", "stop_distance = 0.0")], "episode.stop_distance"),
    ("box-length-0", [(BOX1, BOX1.replace("length = 6.0", "length = 0.0"))], "obstacles[1].box.length"),
    # covariances: symmetric, PSD
    ("non-symmetric-cov", [("actuator_std = [0.3, 0.02]", "actuator_cov = [[0.09, 0.001], [0.0, 0.0004]]")],
     "noise.actuator_cov"),
    ("non-symmetric-initial", [("std = [0.1, 0.1, 0.1, 0.01]",
                                "cov = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0.1, 1.0]]")],
     "initial.cov"),
    ("non-psd-cov", [("actuator_std = [0.3, 0.02]", "actuator_cov = [[1.0, 2.0], [2.0, 1.0]]")],
     "noise.actuator_cov"),
    ("non-psd-diagonal", [("measurement_std = [0.1, 0.1, 0.05, 0.02]",
                           "measurement_cov = [[0.01, 0, 0, 0], [0, 0.01, 0, 0], [0, 0, -0.1, 0], [0, 0, 0, 1]]")],
     "noise.measurement_cov"),
    ("non-psd-rate", [("cov_rate_std = [0.3, 0.3]", "cov_rate = [[0.1, 0.2], [0.2, 0.1]]")],
     "moving_obstacles[0].cov_rate"),
    # shapes
    ("std-length-3", [("actuator_std = [0.3, 0.02]", "actuator_std = [0.3, 0.02, 0.1]")], "noise.actuator_std"),
    ("cov-3x3", [("actuator_std = [0.3, 0.02]", "actuator_cov = [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]")],
     "noise.actuator_cov"),
    ("cov-ragged", [("actuator_std = [0.3, 0.02]", "actuator_cov = [[1.0, 0.0], [0.0]]")], "noise.actuator_cov"),
    ("measurement-std-3", [("measurement_std = [0.1, 0.1, 0.05, 0.02]", "measurement_std = [0.1, 0.1, 0.05]")],
     "noise.measurement_std"),
    ("mean-length-3", [("mean = [0.0, 0.0, 6.0, 0.0]", "mean = [0.0, 0.0, 6.0]")], "initial.mean"),
    ("points-one", [(POINTS, "points = [[0.0, 0.0]]")], "reference.points"),
    ("points-3-columns", [(POINTS, "points = [[0.0, 0.0, 0.0], [200.0, 0.0, 0.0]]")], "reference.points"),
    ("points-repeated", [(POINTS, "points = [[0.0, 0.0], [0.0, 0.0], [200.0, 0.0]]")], "reference.points"),
    ("path-flat", [("path = [[0.0, 10.0], [100.0, 10.0]]", "path = [0.0, 10.0, 100.0, 10.0]")],
     "moving_obstacles[0].path"),
    ("vertex-3-entries", [(VERTS0, "vertices = [[25.0, 2.2, 0.0], [31.0, 2.2], [31.0, 6.0]]")],
     "obstacles[0].vertices"),
    ("bounds-length-3", [("accel = [-4.0, 2.0]", "accel = [-4.0, 0.0, 2.0]")], "bounds.accel"),
    ("box-center-1", [(BOX1, BOX1.replace("[28.0, -3.4]", "[28.0]"))], "obstacles[1].box.center"),
    # exactly one of each alternative
    ("both-actuator", [("actuator_std = [0.3, 0.02]",
                        "actuator_std = [0.3, 0.02]\nactuator_cov = [[0.09, 0.0], [0.0, 0.0004]]")],
     "noise.actuator_cov"),
    ("both-initial", [("std = [0.1, 0.1, 0.1, 0.01]", "std = [0.1, 0.1, 0.1, 0.01]\n"
                       "cov = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]")], "initial.cov"),
    ("both-cov0", [("cov0_std = [0.2, 0.2]", "cov0_std = [0.2, 0.2]\ncov0 = [[0.04, 0.0], [0.0, 0.04]]")],
     "moving_obstacles[0].cov0"),
    ("both-points-arc", [(POINTS, POINTS + "\n" + ARC)], "reference.arc"),
    ("both-vertices-box", [(BOX1, BOX1 + "\n" + VERTS0)], "obstacles[1].box"),
    # polygons
    ("non-convex", [(VERTS0, "vertices = [[25.0, 2.2], [31.0, 2.2], [28.0, 3.0], [31.0, 6.0], [25.0, 6.0]]")],
     "obstacles[0].vertices"),
    ("self-intersecting", [(VERTS0, "vertices = [[25.0, 2.2], [31.0, 6.0], [31.0, 2.2], [25.0, 7.0]]")],
     "obstacles[0].vertices"),
    # every turn a left turn, but twice round: a pentagram, and a square listed twice
    ("star", [(VERTS0, "vertices = [[28.0, 7.0], [26.8244, 3.382], [29.9021, 5.618], [26.0979, 5.618], "
                       "[29.1756, 3.382]]")], "obstacles[0].vertices"),
    ("square-twice", [(VERTS0, "vertices = [[25.0, 2.2], [31.0, 2.2], [31.0, 6.0], [25.0, 6.0], [25.0, 2.2], "
                               "[31.0, 2.2], [31.0, 6.0], [25.0, 6.0]]")], "obstacles[0].vertices"),
    ("degenerate-collinear", [(VERTS0, "vertices = [[25.0, 2.2], [28.0, 2.2], [31.0, 2.2]]")],
     "obstacles[0].vertices"),
    ("degenerate-two-vertices", [(VERTS0, "vertices = [[25.0, 2.2], [31.0, 2.2]]")], "obstacles[0].vertices"),
    ("degenerate-repeated", [(VERTS0, "vertices = [[25.0, 2.2], [31.0, 2.2], [31.0, 2.2], [31.0, 6.0]]")],
     "obstacles[0].vertices"),
    ("degenerate-point", [(VERTS0, "vertices = [[25.0, 2.2], [25.0, 2.2], [25.0, 2.2]]")],
     "obstacles[0].vertices"),
    # a name that would split a one-line summary or a Markdown table's row
    ("name-newline", [('name = "base"', 'name = "two\\nlines"')], "name"),
    ("name-tab", [('name = "base"', 'name = "a\\tb"')], "name"),
    ("name-pipe", [('name = "base"', 'name = "a|b"')], "name"),
    # initial position inside a static obstacle
    ("initial-inside", [("mean = [0.0, 0.0, 6.0, 0.0]", "mean = [28.0, 4.0, 6.0, 0.0]")], "initial.mean"),
    ("initial-inside-box", [("mean = [0.0, 0.0, 6.0, 0.0]", "mean = [28.0, -3.0, 6.0, 0.0]")], "initial.mean"),
    # ... or with its footprint on an obstacle
    ("initial-footprint-overlaps", [("mean = [0.0, 0.0, 6.0, 0.0]", "mean = [23.5, 4.0, 6.0, 0.0]")],
     "initial.mean"),
    ("initial-on-moving", [("mean = [0.0, 0.0, 6.0, 0.0]", "mean = [1.0, 10.5, 6.0, 0.0]")], "initial.mean"),
    # control bounds straddle 0
    ("accel-positive", [("accel = [-4.0, 2.0]", "accel = [0.5, 2.0]")], "bounds.accel"),
    ("accel-max-0", [("accel = [-4.0, 2.0]", "accel = [-4.0, 0.0]")], "bounds.accel"),
    ("accel-swapped", [("accel = [-4.0, 2.0]", "accel = [2.0, -4.0]")], "bounds.accel"),
    ("curvature-min-0", [("curvature = [-0.2, 0.2]", "curvature = [0.0, 0.2]")], "bounds.curvature"),
    # arcs
    ("arc-radius-0", [(POINTS, ARC.replace("radius = 30.0", "radius = 0.0"))], "reference.arc.radius"),
    ("arc-radius-negative", [(POINTS, ARC.replace("radius = 30.0", "radius = -30.0"))], "reference.arc.radius"),
    ("arc-radius-string", [(POINTS, ARC.replace("radius = 30.0", 'radius = "30"'))], "reference.arc.radius"),
    ("arc-empty-sweep", [(POINTS, ARC.replace("end_deg = 0.0", "end_deg = -90.0"))], "reference.arc.end_deg"),
    ("arc-over-360", [(POINTS, ARC.replace("end_deg = 0.0", "end_deg = 400.0"))], "reference.arc.end_deg"),
    ("arc-negative-lead-in", [(POINTS, ARC.replace("lead_in = 10.0", "lead_in = -1.0"))], "reference.arc.lead_in"),
    ("arc-not-table", [(POINTS, "arc = 30.0")], "reference.arc"),
    # TOML syntax
    ("toml-syntax", [("horizon = 20", "horizon = ")], "toml"),
    ("toml-duplicate-key", [("dt = 0.2", "dt = 0.2\ndt = 0.3")], "toml"),
]


@pytest.mark.parametrize("pairs, expected", [pytest.param(p, f, id=i) for i, p, f in CASES])
def test_validation_rule(pairs, expected):
    err = field_of(mutate(*pairs))
    assert err.field == expected, str(err)
    assert str(err) == f"{expected}: {err.message}" and err.message


def test_initial_inside_names_obstacle():
    err = field_of(mutate(("mean = [0.0, 0.0, 6.0, 0.0]", "mean = [28.0, -3.0, 6.0, 0.0]")))
    assert "obstacles[1]" in err.message


@pytest.mark.parametrize("mean, says", [
    ("[23.5, 4.0, 6.0, 0.0]", "the vehicle's footprint at the initial position (23.5, 4) overlaps obstacles[0]"),
    ("[1.0, 10.5, 6.0, 0.0]", "overlaps moving_obstacles[0] at t = 0 (at (0, 10))"),
    ("[22.9, 4.0, 6.0, 0.0]", None),   # the footprint's front 0.1 m short of obstacle0
])
def test_a_start_in_a_collision_is_refused(mean, says):
    text = mutate(("mean = [0.0, 0.0, 6.0, 0.0]", f"mean = {mean}"))
    if says is None:
        assert loads(text).initial_mean[0] == 22.9
        return
    err = field_of(text)
    assert err.field == "initial.mean" and says in err.message, err.message


def test_a_start_inside_a_margin_is_noted(tmp_path, capsys):
    """A start inside a safety margin (static, or moving at t = 0) is a scenario whose every episode
    begins with that constraint violated: `check` accepts it and says so."""
    from montecarlo import cli
    from scenarios.loader import start_in_margins
    assert start_in_margins(loads(BASE)) == []
    sc = loads(mutate(("mean = [0.0, 0.0, 6.0, 0.0]", "mean = [28.0, 1.25, 6.0, 0.0]")))  # footprint clear
    assert start_in_margins(sc) == ["the start lies inside the safety margin of obstacles[0] (signed distance "
                                    "0.95 m, margin 1 m)"]
    sc = loads(mutate(("mean = [0.0, 0.0, 6.0, 0.0]", "mean = [0.0, 8.0, 6.0, 0.0]")))
    assert start_in_margins(sc) == ["the start lies inside the safety margin of moving_obstacles[0] at t = 0 "
                                    "(distance 2 m, margin 3 m)"]
    path = tmp_path / "near.toml"
    path.write_text(mutate(("mean = [0.0, 0.0, 6.0, 0.0]", "mean = [0.0, 8.0, 6.0, 0.0]")))
    capsys.readouterr()
    assert cli.main(["check", str(path)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].endswith("p=0.98)") and out[1] == ("  note: the start lies inside the safety margin of "
                                                     "moving_obstacles[0] at t = 0 (distance 2 m, margin 3 m): every "
                                                     "episode begins with that chance constraint violated")


def test_base_is_valid():
    sc = loads(BASE)
    assert len(sc.obstacles) == 2 and len(sc.moving_obstacles) == 1
    assert isinstance(sc.problem(), Problem)


# ----------------------------------------------------------------------------- encoding and paths
def test_utf8_byte_order_mark_is_accepted(tmp_path):
    f = tmp_path / "bom.toml"
    f.write_bytes(b"\xef\xbb\xbf" + BASE.encode())
    assert_same(load(f), loads(BASE), skip=("source",))
    err = field_of("\ufeff" + mutate(('name = "base"', "name = 3")))  # an error still names its field
    assert err.field == "name"


def test_directory_is_named_as_such(tmp_path):
    (tmp_path / "d.toml").mkdir()
    for given in (tmp_path, tmp_path / "d.toml", str(tmp_path)):
        with pytest.raises(ScenarioError) as info:
            load(given)
        assert info.value.field == "scenario" and "is a directory" in info.value.message
        assert "no such" not in info.value.message


def test_non_utf8_file_is_one_clear_error(tmp_path):
    f = tmp_path / "latin1.toml"
    f.write_bytes('name = "café"\n'.encode("latin-1"))
    with pytest.raises(ScenarioError) as info:
        load(f)
    assert info.value.field == "scenario" and "not UTF-8" in info.value.message and "\n" not in str(info.value)


# ----------------------------------------------------------------------------- limits
def _up(x):
    return math.nextafter(x, math.inf)


def _down(x):
    return math.nextafter(x, -math.inf)


# (id, line of BASE, its replacement with {} for the value, just inside, just outside, expected field[, a start
# clear of the obstacles at that limit])
LIMIT_CASES = [
    ("horizon-max", "horizon = 20", "horizon = {}", limits.MAX_HORIZON, limits.MAX_HORIZON + 1, "horizon"),
    ("dt-max", "dt = 0.2", "dt = {}", 10.0, _up(10.0), "dt"),
    ("dt-min", "dt = 0.2", "dt = {}", 1e-3, _down(1e-3), "dt"),
    ("wheelbase-min", "wheelbase = 2.5", "wheelbase = {}", 0.01, _down(0.01), "vehicle.wheelbase"),
    ("wheelbase-max", "wheelbase = 2.5", "wheelbase = {}", 100.0, _up(100.0), "vehicle.wheelbase"),
    ("vehicle-width-max", "width = 1.8", "width = {}", 100.0, _up(100.0), "vehicle.width",
     "mean = [-200.0, 0.0, 6.0, 0.0]"),
    ("accel-std", "actuator_std = [0.3, 0.02]", "actuator_std = [{}, 0.02]", 100.0, _up(100.0),
     "noise.actuator_std"),
    ("curvature-std", "actuator_std = [0.3, 0.02]", "actuator_std = [0.3, {}]", 10.0, _up(10.0),
     "noise.actuator_std"),
    ("accel-variance", "actuator_std = [0.3, 0.02]", "actuator_cov = [[{}, 0.0], [0.0, 0.0004]]", 1e4, _up(1e4),
     "noise.actuator_cov"),
    ("measurement-std", "measurement_std = [0.1, 0.1, 0.05, 0.02]", "measurement_std = [{}, 0.1, 0.05, 0.02]",
     10.0, _up(10.0), "noise.measurement_std"),
    ("measurement-floor", "measurement_floor = 1e-6", "measurement_floor = {}", 1e6, _up(1e6),
     "noise.measurement_floor"),
    ("initial-x", "mean = [0.0, 0.0, 6.0, 0.0]", "mean = [{}, 0.0, 6.0, 0.0]", -1e6, _down(-1e6), "initial.mean"),
    ("initial-speed", "mean = [0.0, 0.0, 6.0, 0.0]", "mean = [0.0, 0.0, {}, 0.0]", 100.0, _up(100.0),
     "initial.mean"),
    ("initial-heading", "mean = [0.0, 0.0, 6.0, 0.0]", "mean = [0.0, 0.0, 6.0, {}]", 20 * math.pi,
     _up(20 * math.pi), "initial.mean"),
    ("initial-position-std", "std = [0.1, 0.1, 0.1, 0.01]", "std = [{}, 0.1, 0.1, 0.01]", 1e3, _up(1e3),
     "initial.std"),
    ("initial-speed-std", "std = [0.1, 0.1, 0.1, 0.01]", "std = [0.1, 0.1, {}, 0.01]", 100.0, _up(100.0),
     "initial.std"),
    ("initial-heading-std", "std = [0.1, 0.1, 0.1, 0.01]", "std = [0.1, 0.1, 0.1, {}]", math.pi, _up(math.pi),
     "initial.std"),
    ("reference-speed", "speed = 6.0", "speed = {}", 100.0, _up(100.0), "reference.speed"),
    ("reference-point", POINTS, "points = [[0.0, 0.0], [{}, 0.0]]", 1e6, _up(1e6), "reference.points"),
    ("arc-radius", POINTS, ARC.replace("radius = 30.0", "radius = {}"), 1e4, _up(1e4), "reference.arc.radius"),
    ("arc-lead-out", POINTS, ARC.replace("lead_out = 40.0", "lead_out = {}"), 1e6, _up(1e6),
     "reference.arc.lead_out"),
    ("accel-bound", "accel = [-4.0, 2.0]", "accel = [-4.0, {}]", 100.0, _up(100.0), "bounds.accel"),
    ("curvature-bound", "curvature = [-0.2, 0.2]", "curvature = [{}, 0.2]", -10.0, _down(-10.0),
     "bounds.curvature"),
    ("cost-weight", "q_lat = 1.0", "q_lat = {}", 1e6, _up(1e6), "cost.q_lat"),
    ("solver-t0", "t0 = 1.0", "t0 = {}", 1e-3, _down(1e-3), "solver.t0"),
    ("solver-t-max", "t_max = 1000.0", "t_max = {}", 1e12, _up(1e12), "solver.t_max"),
    ("solver-mu", "mu = 8.0", "mu = {}", 1e6, _up(1e6), "solver.mu"),
    ("solver-relax-delta", "mu = 8.0", "mu = 8.0\nrelax_delta = {}", 1e-9, _down(1e-9), "solver.relax_delta"),
    ("solver-backoff", "mu = 8.0", "mu = 8.0\nbackoff = {}", 10.0, _up(10.0), "solver.backoff"),
    ("solver-max-outer", "max_outer = 12", "max_outer = {}", 1000, 1001, "solver.max_outer"),
    ("obstacle-vertex", VERTS0, "vertices = [[25.0, 2.2], [{}, 2.2], [31.0, 6.0], [25.0, 6.0]]", 1e6, _up(1e6),
     "obstacles[0].vertices"),
    ("obstacle-margin", VERTS0 + "\nmargin = 1.0", VERTS0 + "\nmargin = {}", 100.0, _up(100.0),
     "obstacles[0].margin"),
    ("box-length", BOX1, BOX1.replace("length = 6.0", "length = {}"), 1e6, _up(1e6), "obstacles[1].box.length",
     "mean = [0.0, 0.5, 6.0, 0.0]"),
    ("box-heading", BOX1, BOX1.replace("heading_deg = 0.0", "heading_deg = {}"), 3600.0, _up(3600.0),
     "obstacles[1].box.heading_deg"),
    ("moving-speed", "speed = 4.0", "speed = {}", 100.0, _up(100.0), "moving_obstacles[0].speed"),
    ("moving-start", "start = 0.0", "start = {}", 1e6, _up(1e6), "moving_obstacles[0].start"),
    ("moving-cov0-std", "cov0_std = [0.2, 0.2]", "cov0_std = [{}, 0.2]", 1e3, _up(1e3),
     "moving_obstacles[0].cov0_std"),
    ("moving-cov-rate-std", "cov_rate_std = [0.3, 0.3]", "cov_rate_std = [0.3, {}]", 1e3, _up(1e3),
     "moving_obstacles[0].cov_rate_std"),
    ("moving-margin", "margin = 3.0", "margin = {}", 100.0, _up(100.0), "moving_obstacles[0].margin"),
    ("moving-length", "margin = 3.0", "margin = 3.0\nlength = {}", 100.0, _up(100.0), "moving_obstacles[0].length"),
    ("episode-steps", "steps = 60", "steps = {}", limits.MAX_EPISODE_STEPS, limits.MAX_EPISODE_STEPS + 1,
     "episode.steps"),
]


@pytest.mark.parametrize("line, template, inside, outside, expected, start",
                         [pytest.param(*c[1:6], c[6] if len(c) > 6 else None, id=c[0]) for c in LIMIT_CASES])
def test_limit_inside_plans_and_outside_is_named(line, template, inside, outside, expected, start):
    """A scenario the loader accepts plans: at each limit every method returns finite controls;
    just past it the loader names the field and quotes the range.  (``start``: a start the loader
    accepts with the obstacle at that limit, outside its margin.)"""
    clear = [("mean = [0.0, 0.0, 6.0, 0.0]", start)] if start else []
    sc = loads(mutate((line, template.replace("{}", repr(inside))), *clear))
    for method in METHODS:
        plan = solve(sc.problem(), method)
        assert np.all(np.isfinite(plan.controls)), (method, plan.status)
        assert np.all(np.isfinite(plan.states)), (method, plan.status)
    err = field_of(mutate((line, template.replace("{}", repr(outside)))))
    assert err.field == expected, str(err)
    assert "must be in [" in err.message or "must be in (" in err.message, err.message


@pytest.mark.parametrize("line, bad, expected", [
    pytest.param("actuator_std = [0.3, 0.02]", "actuator_std = [1e200, 0.02]", "noise.actuator_std", id="std-1e200"),
    pytest.param("horizon = 20", "horizon = 1000000000", "horizon", id="horizon-1e9"),
    pytest.param("dt = 0.2", "dt = 1e300", "dt", id="dt-1e300"),
    pytest.param("std = [0.1, 0.1, 0.1, 0.01]",
                 "cov = [[1e300, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]", "initial.cov", id="cov-1e300"),
    pytest.param("wheelbase = 2.5", "wheelbase = 1e-300", "vehicle.wheelbase", id="wheelbase-1e-300"),
    pytest.param("mu = 8.0", "mu = 8.0\nrelax_delta = 1e-300", "solver.relax_delta", id="relax-delta-1e-300"),
])
def test_values_that_passed_check_but_crashed_plan_are_rejected(line, bad, expected):
    """Each of these loaded before and then made the planner divide by zero or allocate gigabytes."""
    err = field_of(mutate((line, bad)))
    assert err.field == expected and "must be in" in err.message, str(err)


@pytest.mark.parametrize("edit, same", [
    pytest.param(lambda t: "# a comment\n\n" + t, True, id="comment-and-blank-line"),
    pytest.param(lambda t: "\ufeff" + t, True, id="byte-order-mark"),
    pytest.param(lambda t: t.replace('name = "base"', "name = 'base'"), True, id="quoting"),
    pytest.param(lambda t: t.replace("p = 0.98\nhorizon = 20", "horizon = 20\np = 0.98"), True, id="key-order"),
    pytest.param(lambda t: t.replace("p = 0.98", "p = 0.97"), False, id="a-value"),
    pytest.param(lambda t: t.replace("p = 0.98", "p = 0.98\np = 0.97"), False, id="not-toml"),
])
def test_same_values_tells_a_comment_from_a_change(edit, same):
    """What `cilqg validate --resume` accepts as the stored scenario: the same TOML values."""
    edited = edit(BASE)
    assert edited != BASE
    assert loader.same_values(BASE, edited) is same
    assert loader.same_values(None, BASE) is False
