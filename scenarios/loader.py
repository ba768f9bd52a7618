"""Load and validate scenario files (TOML) into `scenarios.scenario.Scenario`.

A scenario is one TOML file.  The built-in ones live next to this module (``scenarios/*.toml``;
their file stems are the names `load` accepts, see `builtin_names`); a user adds a scenario by
writing such a file anywhere and passing its path to `load`.

File format
-----------
Units are SI (m, s, rad) except where a key says ``_deg``.  State ``x = [px, py, v, theta]``,
control noise ``w = [w_a, w_kappa]`` (acceleration, curvature).  Integers may be written where a
float is expected (``dt = 1``), but not the other way round, and booleans are never numbers.

::

    name = "two-static"              # str, required: one line, printable, no '|'
    description = "..."              # str, optional
    p = 0.98                         # chance level, 0.5 < p < 1
    horizon = 50                     # N, integer in [2, 1000]
    dt = 0.2                         # T [s], in [0.001, 10]

    [vehicle]                        # required
    wheelbase = 2.5                  # L [m], > 0
    length = 4.0                     # footprint [m], > 0 (centred on the state point)
    width = 1.8                      # [m], > 0

    [noise]                          # required
    actuator_std = [0.3, 0.02]       # std of [w_a, w_kappa] -> Sigma_w = diag(std^2)
    # actuator_cov = [[0.09, 0.0], [0.0, 0.0004]]   # ... or the full 2x2 Sigma_w
    measurement_std = [0.1, 0.1, 0.05, 0.02]        # -> Sigma_v = diag(std^2) (4x4)
    # measurement_cov = [[...], [...], [...], [...]]  # ... or the full 4x4 Sigma_v
    measurement_floor = 1e-6         # > 0, optional (default 1e-6)

    [initial]                        # required: the initial belief N(mean, cov)
    mean = [0.0, 0.0, 6.0, 0.0]      # [px, py, v, theta]; v >= 0; the footprint there off every
                                     # obstacle (a moving one at t = 0), the position outside them
    std = [0.1, 0.1, 0.1, 0.01]      # -> diag(std^2)
    # cov = [[...], ...]             # ... or the full 4x4 covariance

    [reference]                      # required
    speed = 6.0                      # reference speed [m/s], > 0
    points = [[0.0, 0.0], [200.0, 0.0]]   # polyline: >= 2 points, consecutive points distinct
    # ... or a circular arc with optional straight lead-in / lead-out along its tangents:
    # arc = { center = [0.0, 30.0], radius = 30.0, start_deg = -90.0, end_deg = 0.0,
    #         lead_in = 10.0, lead_out = 40.0 }

    [bounds]                         # required
    accel = [-4.0, 2.0]              # [min, max] [m/s^2], min < 0 < max
    curvature = [-0.2, 0.2]          # [min, max] [1/m], min < 0 < max

    [cost]                           # optional: any fields of scenarios.scenario.Cost, each >= 0
    q_lat = 1.0

    [solver]                         # optional: any fields of cilqg.problem.SolverSettings
    t_max = 1000.0                   # integer fields must be integers; all > 0; mu > 1; t_max >= t0

    [[obstacles]]                    # zero or more static convex polygons
    vertices = [[25.0, 2.2], [31.0, 2.2], [31.0, 6.0], [25.0, 6.0]]
    # ... or an oriented box: box = { center = [28.0, 4.1], length = 6.0, width = 3.8, heading_deg = 0.0 }
    margin = 1.0                     # eta [m], >= 0

    [[moving_obstacles]]             # zero or more
    path = [[0.0, 0.0], [100.0, 0.0]]   # its mean path (polyline, like reference.points)
    speed = 4.0                      # along the path [m/s], >= 0
    start = 0.0                      # arclength at t = 0 [m], >= 0
    cov0_std = [0.2, 0.2]            # perception uncertainty -> diag(std^2); or cov0 = 2x2
    cov_rate_std = [0.3, 0.3]        # diffusion: Sigma(tau) = cov0 + tau * cov_rate, with
                                     # cov_rate = diag(std^2) [m^2/s]; or cov_rate = 2x2
    margin = 3.0                     # [m], >= 0
    length = 4.5                     # optional footprint [m], > 0 (default 4.5)
    width = 1.8                      # optional (default 1.8)

    [episode]                        # optional
    steps = 60                       # closed-loop length, integer >= 1 (default 60)
    stop_distance = 80.0             # optional: stop once the ego travelled this far along the
                                     # reference [m], > 0 (default: never)

Alternatives.  Exactly one of each pair must be given: ``actuator_std``/``actuator_cov``,
``measurement_std``/``measurement_cov``, ``initial.std``/``initial.cov``, ``reference.points``/
``reference.arc``, ``obstacles[i].vertices``/``obstacles[i].box``, ``cov0_std``/``cov0``,
``cov_rate_std``/``cov_rate``.  Neither is reported as the first key of the pair missing, both as an
error on the second key.

Arcs.  ``arc`` keys: ``center`` ([x, y]), ``radius`` (> 0), ``start_deg`` and ``end_deg`` (polar
angles of the arc's end points about ``center``; counter-clockwise if ``end_deg > start_deg``,
clockwise if smaller; ``0 < |end_deg - start_deg| <= 360``), ``lead_in`` and ``lead_out`` (optional,
>= 0, default 0): straight pieces before the arc and after it along its tangents.  The polyline is
`cilqg.reference.arc_points` (0.5 m spacing) plus those straight pieces.

Polygons.  ``vertices`` are ``(V >= 3, 2)``; they may be given counter-clockwise or clockwise
(clockwise input is reversed to counter-clockwise, which the planner needs).  The polygon must be
strictly convex (no reflex and no collinear consecutive vertices) and non-degenerate (no repeated
vertices, area not ~ 0).  ``box`` keys: ``center``, ``length`` (> 0, along ``heading_deg``),
``width`` (> 0), ``heading_deg`` (optional, default 0).  The initial position must lie outside
every static polygon (signed distance > 0).

Covariances given in full must be symmetric (to 1e-9 relative to their largest entry) and positive
semi-definite (eigenvalues >= -1e-12); ``*_std`` entries must be >= 0.  All numbers must be finite.

Limits.  A scenario the loader accepts must plan, so every number has a physically generous range
(`scenarios.limits`, where each range has its reason; the messages quote it): among them
``horizon <= 1000`` steps, ``episode.steps <= 10000``, coordinates within 1000 km of the origin,
speeds <= 100 m/s, control bounds within 100 m/s^2 and 10 1/m, actuator noise std <= 100 m/s^2 and
10 1/m, initial std <= 1 km, 100 m/s, pi rad, ``measurement_std <= 10`` (per m/s of speed), margins
<= 100 m, vehicle dimensions in [0.01, 100] m, cost weights <= 1e6, solver iteration limits <= 1000.
(Without them, a std of 1e200 squares to an infinite variance on which the planner divides by zero.)

Encoding.  UTF-8; a leading byte order mark is ignored.

Errors.  Every problem raises `ScenarioError` naming the first bad field by its dotted name
(``p``, ``noise.actuator_cov``, ``reference.arc.radius``, ``obstacles[1].vertices``, ...; an
unknown key or table such as ``[nosie]`` or ``margn`` is named itself).  Fields are checked in the
order of the format above; in each table unknown keys are reported before anything else.
"""
import dataclasses
import difflib
import math
import os
import re
import tomllib
from pathlib import Path as FilePath

import numpy as np

from cilqg.geometry import oriented_box, polygons_overlap, signed_distance
from cilqg.problem import SolverSettings
from cilqg.reference import Path, arc_points

from . import limits as L
from .scenario import Cost, MovingObstacle, Scenario, StaticObstacle
from .table import ScenarioError, Table

__all__ = ["ScenarioError", "BUILTIN_DIR", "builtin_names", "load", "loads", "same_values"]

BUILTIN_DIR = FilePath(__file__).resolve().parent

_BOM = "\ufeff"  # a UTF-8 byte order mark, decoded
# ---------------------------------------------------------------------------- entry points
def scenario_format():
    """The file format of this module's docstring (its "File format" section on), as `cilqg scenarios
    --format` prints it."""
    doc = __doc__
    return doc[doc.index("File format"):].rstrip() + "\n"


def builtin_names():
    """Sorted names of the built-in scenarios (the ``*.toml`` stems in `BUILTIN_DIR`)."""
    return sorted(p.stem for p in BUILTIN_DIR.glob("*.toml") if p.is_file())


def load(name_or_path):
    """The `Scenario` of a built-in name (``"two-static"``) or of a ``.toml`` file path."""
    names = builtin_names()
    choices = f"built-in scenarios: {', '.join(names) or '(none)'}; or give the path of a .toml file"
    if isinstance(name_or_path, str) and not name_or_path.strip():
        raise ScenarioError("scenario", f"no scenario given ({choices})")
    if isinstance(name_or_path, str) and name_or_path in names:
        path = BUILTIN_DIR / f"{name_or_path}.toml"
    elif isinstance(name_or_path, (str, os.PathLike)):
        path = FilePath(name_or_path)
        looks_like_path = (not isinstance(name_or_path, str) or path.suffix == ".toml"
                           or os.sep in name_or_path or "/" in name_or_path)
        if path.is_dir():
            raise ScenarioError("scenario", f"{str(path)!r} is a directory, not a scenario file ({choices})")
        if path.exists() and not path.is_file():
            raise ScenarioError("scenario", f"{str(path)!r} is not a regular file ({choices})")
        if not path.is_file():
            if looks_like_path:
                raise ScenarioError("scenario", f"no such scenario file {str(path)!r} ({choices})")
            close = difflib.get_close_matches(name_or_path, names, n=1)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise ScenarioError("scenario", f"unknown scenario {name_or_path!r} ({hint}{choices})")
    else:
        raise ScenarioError("scenario", f"expected a name or a path, got {type(name_or_path).__name__} ({choices})")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ScenarioError("scenario", f"cannot read {str(path)!r}: not UTF-8 text (byte {exc.start}: "
                            f"{exc.reason})") from None
    except OSError as exc:
        raise ScenarioError("scenario", f"cannot read {str(path)!r}: {exc.strerror or exc}") from None
    return loads(text, source=str(path))


def loads(text, source="<string>"):
    """The `Scenario` of TOML ``text``; ``source`` names where it came from (for messages).

    A leading UTF-8 byte order mark (which some editors write) is ignored."""
    text = text.removeprefix(_BOM)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("toml", _toml_message(exc, text), source) from None
    try:
        return _build(Table(data, ""), text, source)
    except ScenarioError as exc:
        exc.source = source
        raise exc from None


def same_values(text_a, text_b):
    """Whether two scenario texts hold the same TOML values: they may differ in comments, blank lines,
    quoting, a byte order mark and the order of keys.  False when either is missing or not TOML."""
    try:
        return (text_a is not None and text_b is not None
                and tomllib.loads(text_a.removeprefix(_BOM)) == tomllib.loads(text_b.removeprefix(_BOM)))
    except tomllib.TOMLDecodeError:
        return False


def _toml_message(exc, text):
    """``line L, column C: <tomllib's message>`` (tomllib ends its messages with the position), with the
    key of that line where tomllib does not name it (a key given twice: "Cannot overwrite a value")."""
    msg = str(exc)
    m = re.search(r"\(at line (\d+), column (\d+)\)\s*$", msg)
    if not m:
        return msg
    line, what = int(m.group(1)), msg[:m.start()].strip()
    lines = text.splitlines()
    if what.startswith("Cannot overwrite") and 0 < line <= len(lines) and "=" in lines[line - 1]:
        what += f" ({lines[line - 1].split('=', 1)[0].strip()!r} is given twice)"
    return f"line {line}, column {m.group(2)}: {what}"


# ---------------------------------------------------------------------------- the scenario
def _build(top, text, source):
    top.check_keys(["name", "description", "p", "horizon", "dt", "vehicle", "noise", "initial", "reference",
                    "bounds", "cost", "solver", "obstacles", "moving_obstacles", "episode"])
    name = top.string("name")
    if not name.strip():
        raise ScenarioError("name", "must not be empty")
    unfit = [c for c in name if not c.isprintable() or c == "|"]
    if unfit:  # it heads one-line summaries and the cells of Markdown tables
        raise ScenarioError("name", f"must be one line of printable text without '|' (it has {unfit[0]!r})")
    description = top.string("description", default="")
    p = top.number("p", check=L.P)
    horizon = top.integer("horizon", check=L.HORIZON)
    dt = top.number("dt", check=L.DT)

    veh = top.table("vehicle")
    veh.check_keys(["wheelbase", "length", "width"])
    wheelbase = veh.number("wheelbase", check=L.SIZE)
    veh_length = veh.number("length", check=L.SIZE)
    veh_width = veh.number("width", check=L.SIZE)

    noise = top.table("noise")
    noise.check_keys(["actuator_std", "actuator_cov", "measurement_std", "measurement_cov", "measurement_floor"])
    actuator_cov = noise.covariance("actuator_std", "actuator_cov", L.ACTUATOR_STD)
    measurement_cov = noise.covariance("measurement_std", "measurement_cov", (L.MEASUREMENT_STD,) * 4)
    floor = noise.number("measurement_floor", default=1e-6, check=L.MEASUREMENT_FLOOR)

    ini = top.table("initial")
    ini.check_keys(["mean", "std", "cov"])
    mean = ini.vector("mean", 4, check=(L.COORDINATE, L.COORDINATE, L.SPEED, L.HEADING))
    initial_cov = ini.covariance("std", "cov", L.STATE_STD)

    ref = top.table("reference")
    ref.check_keys(["speed", "points", "arc"])
    ref_speed = ref.number("speed", check=L.REFERENCE_SPEED)
    reference = Path(_reference_points(ref))

    bnd = top.table("bounds")
    bnd.check_keys(["accel", "curvature"])
    accel = bnd.bounds("accel", L.ACCEL)
    curv = bnd.bounds("curvature", L.CURVATURE)

    cost = Cost(**_dataclass_table(top, "cost", Cost))
    solver = SolverSettings(**_dataclass_table(top, "solver", SolverSettings))

    obstacles = tuple(_static_obstacle(t) for t in top.table_array("obstacles"))
    moving = tuple(_moving_obstacle(t) for t in top.table_array("moving_obstacles"))

    defaults = {f.name: f.default for f in dataclasses.fields(Scenario)}
    steps, stop = defaults["episode_steps"], defaults["stop_distance"]
    ep = top.table("episode", required=False)
    if ep is not None:
        ep.check_keys(["steps", "stop_distance"])
        steps = ep.integer("steps", default=steps, check=L.EPISODE_STEPS)
        stop = ep.number("stop_distance", default=stop, check=L.STOP_DISTANCE)

    _check_start(ini.name("mean"), mean, veh_length, veh_width, obstacles, moving)

    return Scenario(
        name=name, description=description, p=p, horizon=horizon, dt=dt, wheelbase=wheelbase,
        vehicle_length=veh_length, vehicle_width=veh_width, actuator_cov=actuator_cov,
        measurement_cov=measurement_cov, measurement_floor=floor, initial_mean=mean, initial_cov=initial_cov,
        reference=reference, ref_speed=ref_speed, accel_bounds=accel, curvature_bounds=curv, cost=cost,
        solver=solver, obstacles=obstacles, moving_obstacles=moving, episode_steps=steps, stop_distance=stop,
        source=source, text=text)


def _check_start(field, mean, length, width, obstacles, moving):
    """The vehicle must not start in a collision: its position outside every static obstacle, and its
    footprint off every static obstacle and off every moving obstacle's footprint at t = 0 (every
    episode would begin with one).  A start inside a safety margin is allowed (`start_in_margins`)."""
    where = f"initial position ({mean[0]:g}, {mean[1]:g})"
    footprint = oriented_box(mean[0], mean[1], mean[3], length, width)
    for i, ob in enumerate(obstacles):
        d, _ = signed_distance(mean[:2], ob.vertices)
        if not d > 0:
            raise ScenarioError(field, f"{where} is inside obstacles[{i}] (signed distance {d:.3g} m; it must be > 0)")
        if polygons_overlap(footprint, ob.vertices):
            raise ScenarioError(field, f"the vehicle's footprint at the {where} overlaps obstacles[{i}]")
    for j, ob in enumerate(moving):
        (centre,), (heading,) = ob.nominal([0.0])
        if polygons_overlap(footprint, oriented_box(centre[0], centre[1], heading, ob.length, ob.width)):
            raise ScenarioError(field, f"the vehicle's footprint at the {where} overlaps moving_obstacles[{j}] "
                                       f"at t = 0 (at ({centre[0]:g}, {centre[1]:g}))")


def start_in_margins(scenario):
    """The safety margins the initial belief mean starts inside, one sentence each: the static ones,
    and the moving ones about their positions at t = 0.  Every episode begins with those chance
    constraints violated (`cilqg check` says so)."""
    x = scenario.initial_mean
    out = []
    for i, ob in enumerate(scenario.obstacles):
        d, _ = signed_distance(x[:2], ob.vertices)
        if d < ob.margin:
            out.append(f"the start lies inside the safety margin of obstacles[{i}] (signed distance {d:.3g} m, "
                       f"margin {ob.margin:g} m)")
    for j, ob in enumerate(scenario.moving_obstacles):
        d = float(np.hypot(*(x[:2] - ob.nominal([0.0])[0][0])))
        if d < ob.margin:
            out.append(f"the start lies inside the safety margin of moving_obstacles[{j}] at t = 0 (distance "
                       f"{d:.3g} m, margin {ob.margin:g} m)")
    return out


def _reference_points(ref):
    if ref.exactly_one("points", "arc") == "points":
        return ref.polyline("points")
    arc = ref.table("arc")
    arc.check_keys(["center", "radius", "start_deg", "end_deg", "lead_in", "lead_out"])
    center = arc.vector("center", 2, check=L.COORDINATE)
    radius = arc.number("radius", check=L.RADIUS)
    start = arc.number("start_deg", check=L.ANGLE_DEG)
    end = arc.number("end_deg", check=L.ANGLE_DEG)
    if not 0 < abs(end - start) <= 360:
        raise ScenarioError(arc.name("end_deg"), f"must be != start_deg ({start:g}) and within 360 of it, "
                            f"got {end!r}")
    lead_in = arc.number("lead_in", default=0.0, check=L.DISTANCE)
    lead_out = arc.number("lead_out", default=0.0, check=L.DISTANCE)
    a0, a1 = math.radians(start), math.radians(end)
    pts = arc_points(center, radius, a0, a1)
    turn = 1.0 if a1 > a0 else -1.0  # +1: counter-clockwise
    t0 = turn * np.array([-math.sin(a0), math.cos(a0)])
    t1 = turn * np.array([-math.sin(a1), math.cos(a1)])
    pieces = []
    if lead_in > 0:
        pieces.append((pts[0] - lead_in * t0)[None])
    pieces.append(pts)
    if lead_out > 0:
        pieces.append((pts[-1] + lead_out * t1)[None])
    return np.concatenate(pieces, axis=0)


def _static_obstacle(t):
    t.check_keys(["vertices", "box", "margin"])
    if t.exactly_one("vertices", "box") == "vertices":
        verts = t.polygon("vertices")
    else:
        box = t.table("box")
        box.check_keys(["center", "length", "width", "heading_deg"])
        c = box.vector("center", 2, check=L.COORDINATE)
        length = box.number("length", check=L.LENGTH)
        width = box.number("width", check=L.LENGTH)
        heading = box.number("heading_deg", default=0.0, check=L.ANGLE_DEG)
        verts = oriented_box(c[0], c[1], math.radians(heading), length, width)
    margin = t.number("margin", check=L.MARGIN)
    return StaticObstacle(vertices=np.ascontiguousarray(verts, dtype=float), margin=margin)


def _moving_obstacle(t):
    t.check_keys(["path", "speed", "start", "cov0", "cov0_std", "cov_rate", "cov_rate_std", "margin",
                  "length", "width"])
    defaults = {f.name: f.default for f in dataclasses.fields(MovingObstacle)}
    path = Path(t.polyline("path"))
    speed = t.number("speed", check=L.SPEED)
    start = t.number("start", check=L.DISTANCE)
    cov0 = t.covariance("cov0_std", "cov0", L.OBSTACLE_STD)
    cov_rate = t.covariance("cov_rate_std", "cov_rate", (L.COV_RATE_STD,) * 2)
    margin = t.number("margin", check=L.MARGIN)
    length = t.number("length", default=defaults["length"], check=L.SIZE)
    width = t.number("width", default=defaults["width"], check=L.SIZE)
    return MovingObstacle(path=path, speed=speed, start=start, cov0=cov0, cov_rate=cov_rate, margin=margin,
                          length=length, width=width)


def _dataclass_table(top, key, cls):
    """Keyword arguments for ``cls`` from the optional table ``key`` (its keys: the fields of ``cls``)."""
    t = top.table(key, required=False)
    if t is None:
        return {}
    fields = {f.name: f for f in dataclasses.fields(cls)}
    t.check_keys(list(fields))
    out = {}
    for name, f in fields.items():
        if name not in t.data:
            continue
        if cls is Cost:
            out[name] = t.number(name, check=L.WEIGHT)
        elif isinstance(f.default, bool):
            out[name] = t.boolean(name)
        elif isinstance(f.default, int):
            out[name] = t.integer(name, check=L.ITERATIONS)
        else:
            out[name] = t.number(name, check=L.SOLVER[name])
    if cls is SolverSettings:
        s = SolverSettings(**out)
        if not s.t_max >= s.t0:
            raise ScenarioError(t.name("t_max" if "t_max" in out else "t0"),
                                f"need t_max >= t0, got t0 = {s.t0!r}, t_max = {s.t_max!r}")
        if not s.rho_max >= s.rho0:
            raise ScenarioError(t.name("rho_max" if "rho_max" in out else "rho0"),
                                f"need rho_max >= rho0, got rho0 = {s.rho0!r}, rho_max = {s.rho_max!r}")
    return out
