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

    name = "two-static"              # str, required
    description = "..."              # str, optional
    p = 0.98                         # chance level, 0.5 < p < 1
    horizon = 50                     # N, integer >= 2
    dt = 0.2                         # T [s], > 0

    [vehicle]                        # required
    wheelbase = 2.5                  # L [m], > 0
    length = 4.0                     # footprint [m], > 0 (centred on the state point)
    width = 1.8                      # [m], > 0

    [noise]                          # required
    actuator_std = [0.3, 0.02]       # std of [w_a, w_kappa] -> Sigma_w = diag(std^2)
    # actuator_cov = [[0.09, 0.0], [0.0, 0.0004]]   # ... or the full 2x2 Sigma_w
    measurement_std = [0.1, 0.1, 0.05, 0.02]        # -> Sigma_v = diag(std^2) (4x4)
    # measurement_cov = [[...], [...], [...], [...]]  # ... or the full 4x4 Sigma_v
    measurement_floor = 1e-6         # >= 0, optional (default 1e-6)

    [initial]                        # required: the initial belief N(mean, cov)
    mean = [0.0, 0.0, 6.0, 0.0]      # [px, py, v, theta]; v >= 0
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

from cilqg.geometry import is_convex_ccw, oriented_box, polygon_area, signed_distance
from cilqg.problem import SolverSettings
from cilqg.reference import Path, arc_points

from .scenario import Cost, MovingObstacle, Scenario, StaticObstacle

__all__ = ["ScenarioError", "BUILTIN_DIR", "builtin_names", "load", "loads"]

BUILTIN_DIR = FilePath(__file__).resolve().parent

_UNKNOWN_SOURCE = (None, "", "<string>")
_REQUIRED = object()
_SYM_RTOL = 1e-9
_PSD_ATOL = 1e-12


class ScenarioError(ValueError):
    """A scenario file that cannot be used: ``field`` (dotted name) and what is wrong with it."""

    def __init__(self, field, message, source=None):
        super().__init__(field, message)
        self.field = field
        self.message = message
        self.source = source

    def __str__(self):
        if self.source not in _UNKNOWN_SOURCE:
            return f"{self.source}: {self.field}: {self.message}"
        return f"{self.field}: {self.message}"

    def __reduce__(self):
        return (type(self), (self.field, self.message, self.source))


# ---------------------------------------------------------------------------- entry points
def builtin_names():
    """Sorted names of the built-in scenarios (the ``*.toml`` stems in `BUILTIN_DIR`)."""
    return sorted(p.stem for p in BUILTIN_DIR.glob("*.toml") if p.is_file())


def load(name_or_path):
    """The `Scenario` of a built-in name (``"two-static"``) or of a ``.toml`` file path."""
    names = builtin_names()
    choices = f"built-in scenarios: {', '.join(names) or '(none)'}; or give the path of a .toml file"
    if isinstance(name_or_path, str) and name_or_path in names:
        path = BUILTIN_DIR / f"{name_or_path}.toml"
    elif isinstance(name_or_path, (str, os.PathLike)):
        path = FilePath(name_or_path)
        looks_like_path = (not isinstance(name_or_path, str) or path.suffix == ".toml"
                           or os.sep in name_or_path or "/" in name_or_path)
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
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError("scenario", f"cannot read {str(path)!r}: {exc}") from None
    return loads(text, source=str(path))


def loads(text, source="<string>"):
    """The `Scenario` of TOML ``text``; ``source`` names where it came from (for messages)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("toml", _toml_message(exc), source) from None
    try:
        return _build(_Table(data, ""), text, source)
    except ScenarioError as exc:
        exc.source = source
        raise exc from None


def _toml_message(exc):
    """``line L, column C: <tomllib's message>`` (tomllib ends its messages with the position)."""
    msg = str(exc)
    m = re.search(r"\(at line (\d+), column (\d+)\)\s*$", msg)
    if m:
        return f"line {m.group(1)}, column {m.group(2)}: {msg[:m.start()].strip()}"
    return msg


# ---------------------------------------------------------------------------- the scenario
def _build(top, text, source):
    top.check_keys(["name", "description", "p", "horizon", "dt", "vehicle", "noise", "initial", "reference",
                    "bounds", "cost", "solver", "obstacles", "moving_obstacles", "episode"])
    name = top.string("name")
    if not name.strip():
        raise ScenarioError("name", "must not be empty")
    description = top.string("description", default="")
    p = top.number("p", check=(lambda v: 0.5 < v < 1.0, "in (0.5, 1)"))
    horizon = top.integer("horizon", check=(lambda v: v >= 2, ">= 2"))
    dt = top.number("dt", check=_POSITIVE)

    veh = top.table("vehicle")
    veh.check_keys(["wheelbase", "length", "width"])
    wheelbase = veh.number("wheelbase", check=_POSITIVE)
    veh_length = veh.number("length", check=_POSITIVE)
    veh_width = veh.number("width", check=_POSITIVE)

    noise = top.table("noise")
    noise.check_keys(["actuator_std", "actuator_cov", "measurement_std", "measurement_cov", "measurement_floor"])
    actuator_cov = noise.covariance("actuator_std", "actuator_cov", 2)
    measurement_cov = noise.covariance("measurement_std", "measurement_cov", 4)
    floor = noise.number("measurement_floor", default=1e-6, check=_NONNEGATIVE)

    ini = top.table("initial")
    ini.check_keys(["mean", "std", "cov"])
    mean = ini.vector("mean", 4)
    if mean[2] < 0:
        raise ScenarioError(ini.name("mean"), f"initial speed v = mean[2] must be >= 0, got {float(mean[2])!r}")
    initial_cov = ini.covariance("std", "cov", 4)

    ref = top.table("reference")
    ref.check_keys(["speed", "points", "arc"])
    ref_speed = ref.number("speed", check=_POSITIVE)
    reference = Path(_reference_points(ref))

    bnd = top.table("bounds")
    bnd.check_keys(["accel", "curvature"])
    accel = bnd.bounds("accel")
    curv = bnd.bounds("curvature")

    cost = Cost(**_dataclass_table(top, "cost", Cost))
    solver = SolverSettings(**_dataclass_table(top, "solver", SolverSettings))

    obstacles = tuple(_static_obstacle(t) for t in top.table_array("obstacles"))
    moving = tuple(_moving_obstacle(t) for t in top.table_array("moving_obstacles"))

    defaults = {f.name: f.default for f in dataclasses.fields(Scenario)}
    steps, stop = defaults["episode_steps"], defaults["stop_distance"]
    ep = top.table("episode", required=False)
    if ep is not None:
        ep.check_keys(["steps", "stop_distance"])
        steps = ep.integer("steps", default=steps, check=(lambda v: v >= 1, ">= 1"))
        stop = ep.number("stop_distance", default=stop, check=_POSITIVE)

    for i, ob in enumerate(obstacles):
        d, _ = signed_distance(mean[:2], ob.vertices)
        if not d > 0:
            raise ScenarioError(ini.name("mean"), f"initial position ({mean[0]:g}, {mean[1]:g}) is inside "
                                f"obstacles[{i}] (signed distance {d:.3g} m; it must be > 0)")

    return Scenario(
        name=name, description=description, p=p, horizon=horizon, dt=dt, wheelbase=wheelbase,
        vehicle_length=veh_length, vehicle_width=veh_width, actuator_cov=actuator_cov,
        measurement_cov=measurement_cov, measurement_floor=floor, initial_mean=mean, initial_cov=initial_cov,
        reference=reference, ref_speed=ref_speed, accel_bounds=accel, curvature_bounds=curv, cost=cost,
        solver=solver, obstacles=obstacles, moving_obstacles=moving, episode_steps=steps, stop_distance=stop,
        source=source, text=text)


def _reference_points(ref):
    if ref.exactly_one("points", "arc") == "points":
        return ref.polyline("points")
    arc = ref.table("arc")
    arc.check_keys(["center", "radius", "start_deg", "end_deg", "lead_in", "lead_out"])
    center = arc.vector("center", 2)
    radius = arc.number("radius", check=_POSITIVE)
    start = arc.number("start_deg")
    end = arc.number("end_deg", check=(lambda v: 0 < abs(v - start) <= 360, f"!= start_deg ({start:g}) "
                                       f"and within 360 of it"))
    lead_in = arc.number("lead_in", default=0.0, check=_NONNEGATIVE)
    lead_out = arc.number("lead_out", default=0.0, check=_NONNEGATIVE)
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
        c = box.vector("center", 2)
        length = box.number("length", check=_POSITIVE)
        width = box.number("width", check=_POSITIVE)
        heading = box.number("heading_deg", default=0.0)
        verts = oriented_box(c[0], c[1], math.radians(heading), length, width)
    margin = t.number("margin", check=_NONNEGATIVE)
    return StaticObstacle(vertices=np.ascontiguousarray(verts, dtype=float), margin=margin)


def _moving_obstacle(t):
    t.check_keys(["path", "speed", "start", "cov0", "cov0_std", "cov_rate", "cov_rate_std", "margin",
                  "length", "width"])
    defaults = {f.name: f.default for f in dataclasses.fields(MovingObstacle)}
    path = Path(t.polyline("path"))
    speed = t.number("speed", check=_NONNEGATIVE)
    start = t.number("start", check=_NONNEGATIVE)
    cov0 = t.covariance("cov0_std", "cov0", 2)
    cov_rate = t.covariance("cov_rate_std", "cov_rate", 2)
    margin = t.number("margin", check=_NONNEGATIVE)
    length = t.number("length", default=defaults["length"], check=_POSITIVE)
    width = t.number("width", default=defaults["width"], check=_POSITIVE)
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
        if cls is Cost or name == "backoff":
            out[name] = t.number(name, check=_NONNEGATIVE)
        elif isinstance(f.default, bool):
            out[name] = t.boolean(name)
        elif isinstance(f.default, int):
            out[name] = t.integer(name, check=_POSITIVE)
        elif name == "mu":
            out[name] = t.number(name, check=(lambda v: v > 1, "> 1"))
        else:
            out[name] = t.number(name, check=_POSITIVE)
    if cls is SolverSettings:
        s = SolverSettings(**out)
        if not s.t_max >= s.t0:
            raise ScenarioError(t.name("t_max" if "t_max" in out else "t0"),
                                f"need t_max >= t0, got t0 = {s.t0!r}, t_max = {s.t_max!r}")
        if not s.rho_max >= s.rho0:
            raise ScenarioError(t.name("rho_max" if "rho_max" in out else "rho0"),
                                f"need rho_max >= rho0, got rho0 = {s.rho0!r}, rho_max = {s.rho_max!r}")
    return out


# ---------------------------------------------------------------------------- typed access
_POSITIVE = (lambda v: v > 0, "> 0")
_NONNEGATIVE = (lambda v: v >= 0, ">= 0")


def _toml_type(v):
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, int):
        return "an integer"
    if isinstance(v, float):
        return "a float"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, list):
        return "an array"
    if isinstance(v, dict):
        return "a table"
    return f"a {type(v).__name__}"


def _is_number(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool)


class _Table:
    """One TOML table and its dotted name, with typed, validating getters."""

    def __init__(self, data, path):
        self.data = data
        self.path = path

    def name(self, key):
        return f"{self.path}.{key}" if self.path else key

    def check_keys(self, allowed):
        for key in self.data:
            if key not in allowed:
                close = difflib.get_close_matches(key, allowed, n=1)
                hint = f"did you mean {close[0]!r}? " if close else ""
                raise ScenarioError(self.name(key), f"unknown key ({hint}allowed: {', '.join(allowed)})")

    def _get(self, key, default):
        if key in self.data:
            return self.data[key]
        if default is _REQUIRED:
            raise ScenarioError(self.name(key), "missing (required)")
        return default

    def exactly_one(self, first, second):
        """Which of the alternative keys is given; an error if neither or both are."""
        has1, has2 = first in self.data, second in self.data
        if has1 and has2:
            raise ScenarioError(self.name(second), f"give either {first} or {second}, not both")
        if not (has1 or has2):
            raise ScenarioError(self.name(first), f"missing (required: give {first} or {second})")
        return first if has1 else second

    # scalars
    def string(self, key, default=_REQUIRED):
        v = self._get(key, default)
        if not isinstance(v, str):
            raise ScenarioError(self.name(key), f"expected a string, got {_toml_type(v)}")
        return v

    def number(self, key, default=_REQUIRED, check=None):
        if key not in self.data and default is not _REQUIRED:
            return default
        v = self._get(key, default)
        if not _is_number(v):
            raise ScenarioError(self.name(key), f"expected a number, got {_toml_type(v)}")
        v = float(v)
        if not math.isfinite(v):
            raise ScenarioError(self.name(key), f"must be finite, got {v!r}")
        if check is not None and not check[0](v):
            raise ScenarioError(self.name(key), f"must be {check[1]}, got {v!r}")
        return v

    def integer(self, key, default=_REQUIRED, check=None):
        if key not in self.data and default is not _REQUIRED:
            return default
        v = self._get(key, default)
        if not isinstance(v, int) or isinstance(v, bool):
            raise ScenarioError(self.name(key), f"expected an integer, got {_toml_type(v)}")
        if check is not None and not check[0](v):
            raise ScenarioError(self.name(key), f"must be {check[1]}, got {v!r}")
        return v

    def boolean(self, key):
        v = self._get(key, _REQUIRED)
        if not isinstance(v, bool):
            raise ScenarioError(self.name(key), f"expected true or false, got {_toml_type(v)}")
        return v

    # arrays
    def array(self, key, rows=None, cols=None, min_rows=None):
        """A finite float array: a vector of ``rows`` numbers (``cols is None``) or ``rows x cols``."""
        v = self._get(key, _REQUIRED)
        field = self.name(key)
        if cols is None:
            what = f"{rows} numbers"
        elif rows is not None:
            what = f"{rows}x{cols} matrix (an array of {rows} arrays of {cols} numbers)"
        else:
            what = f"array of >= {min_rows} points [x, y]"
        if not isinstance(v, list):
            article = "" if cols is None else "a " if rows is not None else "an "
            raise ScenarioError(field, f"expected {article}{what}, got {_toml_type(v)}")
        if cols is None:
            if len(v) != rows:
                raise ScenarioError(field, f"expected {what}, got {len(v)}")
            for i, x in enumerate(v):
                self._check_entry(field, f"[{i}]", x)
            return np.array(v, dtype=float)
        if rows is not None and len(v) != rows:
            raise ScenarioError(field, f"expected a {what}, got {len(v)} rows")
        if rows is None and len(v) < min_rows:
            raise ScenarioError(field, f"expected an {what}, got {len(v)}")
        for i, row in enumerate(v):
            if not isinstance(row, list) or len(row) != cols:
                got = (f"{len(row)} entr{'y' if len(row) == 1 else 'ies'}" if isinstance(row, list)
                       else _toml_type(row))
                raise ScenarioError(field, f"row [{i}]: expected {cols} numbers, got {got}")
            for j, x in enumerate(row):
                self._check_entry(field, f"[{i}][{j}]", x)
        return np.array(v, dtype=float).reshape(len(v), cols)

    @staticmethod
    def _check_entry(field, where, x):
        if not _is_number(x):
            raise ScenarioError(field, f"entry {where}: expected a number, got {_toml_type(x)}")
        if not math.isfinite(x):
            raise ScenarioError(field, f"entry {where}: must be finite, got {float(x)!r}")

    def vector(self, key, n):
        return self.array(key, rows=n)

    def bounds(self, key):
        b = self.vector(key, 2)
        if not (b[0] < 0 < b[1]):
            raise ScenarioError(self.name(key), f"need [min, max] with min < 0 < max, got [{b[0]:g}, {b[1]:g}]")
        return b

    def polyline(self, key):
        pts = self.array(key, cols=2, min_rows=2)
        seg = np.hypot(*np.diff(pts, axis=0).T)
        bad = np.flatnonzero(~(seg > 1e-9))
        if bad.size:
            i = int(bad[0])
            raise ScenarioError(self.name(key), f"points [{i}] and [{i + 1}] coincide (consecutive points must "
                                "be distinct)")
        return pts

    def polygon(self, key):
        """Convex polygon vertices, reversed to counter-clockwise if given clockwise."""
        field = self.name(key)
        v = self._get(key, _REQUIRED)
        if isinstance(v, list) and len(v) < 3:
            raise ScenarioError(field, f"degenerate polygon: needs >= 3 vertices, got {len(v)}")
        verts = self.array(key, cols=2, min_rows=3)
        scale = max(float(np.ptp(verts, axis=0).max()), 1e-300)
        d = np.hypot(*(verts[:, None, :] - verts[None, :, :]).transpose(2, 0, 1))
        i, j = np.triu_indices(len(verts), 1)
        rep = np.flatnonzero(d[i, j] <= 1e-9 * scale)
        if rep.size:
            a, b = int(i[rep[0]]), int(j[rep[0]])
            raise ScenarioError(field, f"degenerate polygon: vertices [{a}] and [{b}] coincide")
        area = polygon_area(verts)
        if abs(area) <= 1e-9 * scale * scale:
            raise ScenarioError(field, f"degenerate polygon: area {area:.3g} ~ 0")
        if area < 0:
            verts = verts[::-1].copy()  # clockwise -> counter-clockwise
        if not is_convex_ccw(verts):
            raise ScenarioError(field, "polygon is not strictly convex (a reflex or collinear vertex, "
                                "or self-intersecting)")
        return verts

    def covariance(self, std_key, cov_key, n):
        """``diag(std^2)`` from ``std_key`` or the symmetric PSD ``n x n`` matrix ``cov_key``."""
        if self.exactly_one(std_key, cov_key) == std_key:
            std = self.vector(std_key, n)
            neg = np.flatnonzero(std < 0)
            if neg.size:
                raise ScenarioError(self.name(std_key), f"entry [{neg[0]}]: a standard deviation must be >= 0, "
                                    f"got {float(std[neg[0]])!r}")
            return np.diag(std ** 2)
        C = self.array(cov_key, rows=n, cols=n)
        field = self.name(cov_key)
        scale = float(np.abs(C).max())
        asym = float(np.abs(C - C.T).max())
        if asym > _SYM_RTOL * scale:
            raise ScenarioError(field, f"covariance is not symmetric (max |C - C^T| = {asym:.3g})")
        C = 0.5 * (C + C.T)
        eig = float(np.linalg.eigvalsh(C).min())
        if eig < -_PSD_ATOL:
            raise ScenarioError(field, f"covariance is not positive semi-definite (smallest eigenvalue {eig:.3g})")
        return C

    # tables
    def table(self, key, required=True):
        if key not in self.data:
            if required:
                raise ScenarioError(self.name(key), "missing (required table)")
            return None
        v = self.data[key]
        if not isinstance(v, dict):
            raise ScenarioError(self.name(key), f"expected a table, got {_toml_type(v)}")
        return _Table(v, self.name(key))

    def table_array(self, key):
        """The tables of an optional ``[[key]]`` array (empty if absent)."""
        v = self.data.get(key, [])
        if not isinstance(v, list):
            raise ScenarioError(self.name(key), f"expected an array of tables ([[{key}]]), got {_toml_type(v)}")
        out = []
        for i, item in enumerate(v):
            if not isinstance(item, dict):
                raise ScenarioError(f"{self.name(key)}[{i}]", f"expected a table, got {_toml_type(item)}")
            out.append(_Table(item, f"{self.name(key)}[{i}]"))
        return out

