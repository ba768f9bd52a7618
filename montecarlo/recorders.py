"""Per-episode recordings of a closed-loop run: Foxglove MCAP and Rerun ``.rrd``.

Both recorders share one interface::

    rec = McapRecorder(path, scenario, method, index, seed_info)   # or RerunRecorder(...)
    for step in ...:
        rec.step(step_record)        # once per closed-loop step, flushed to disk
    rec.close()                      # success: <path>.part is renamed to <path>
    rec.abort()                      # failure: <path>.part is deleted

Data goes to ``<path>.part`` and is flushed after every step, so a crash loses at most the step in
flight and the final name never holds a half-written file (``close`` renames atomically).
Used as a context manager, a recorder closes on normal exit and aborts on an exception.

`record_episode` writes both formats from a finished `EpisodeResult` (for runs that decide to log
an episode only after it ended, e.g. "only violating episodes").

MCAP files are deterministic: the same inputs give the same bytes (all times are simulated time,
no wall clock, fixed header and metadata, JSON with sorted keys).  Rerun files are not byte-stable
(the SDK stamps chunk and row ids), but their recording id is derived from method, index and seed;
on `close` the per-step chunks of an ``.rrd`` are merged (see `RerunRecorder._compact`).

Scene conventions (both formats): frame ``world``; static obstacles dark red with their safety
margin (the polygon's Minkowski sum with a disc of radius ``margin``) light red; the ego footprint
at the true pose (blue, magenta at a collision), the estimated footprint with the p-confidence
ellipse of the position marginal (Mahalanobis radius^2 ``-2 ln(1 - p)``), the plan with predicted
ellipses every few knots, moving obstacles' true footprints and predicted means with ellipses.
"""
import hashlib
import json
import math
import os
import uuid
from pathlib import Path as _FsPath

import numpy as np

from cilqg.geometry import confidence_radius2, ellipse_points, grown_polygon, oriented_box
from cilqg.problem import CONTROL_CONSTRAINT_NAMES

APPLICATION_ID = "cilqg"
FORMAT_VERSION = "1"
MCAP_LIBRARY = "cilqg.montecarlo.recorders/" + FORMAT_VERSION

# colours (RGB 0..255); the obstacle colours are looked for by the screenshot test
OBSTACLE_RGB = (170, 30, 30)
MARGIN_RGB = (250, 150, 150)
REFERENCE_RGB = (130, 130, 130)
EGO_TRUE_RGB = (40, 100, 230)
EGO_EST_RGB = (120, 200, 255)
TRAIL_RGB = (70, 130, 220)
PLAN_RGB = (60, 200, 90)
PLAN_ELLIPSE_RGB = (150, 230, 160)
MOVING_RGB = (235, 160, 30)
MOVING_PRED_RGB = (250, 215, 120)
MOVING_PATH_RGB = (110, 95, 60)
COLLISION_RGB = (255, 0, 255)


# --------------------------------------------------------------------------- geometry helpers
def hatch_polygon(vertices, spacing):
    """Segments ``(n, 2, 2)`` that fill the convex polygon ``vertices`` with diagonal lines ``spacing`` apart."""
    v = np.asarray(vertices, dtype=float)
    d = np.array([1.0, 1.0]) / math.sqrt(2.0)   # line direction
    nrm = np.array([-d[1], d[0]])               # lines are {x: nrm.x = c}
    proj = v @ nrm
    segs = []
    cs = np.arange(proj.min() + 0.5 * spacing, proj.max(), spacing)
    for c in cs:
        pts = []
        for i in range(len(v)):
            a, b = v[i], v[(i + 1) % len(v)]
            pa, pb = proj[i], proj[(i + 1) % len(v)]
            if (pa - c) * (pb - c) <= 0.0 and pa != pb:
                pts.append(a + (c - pa) / (pb - pa) * (b - a))
        if len(pts) >= 2:
            pts = np.array(pts)
            t = pts @ d
            segs.append([pts[np.argmin(t)], pts[np.argmax(t)]])
    return np.array(segs, dtype=float).reshape(-1, 2, 2)


def closed(points):
    """The polyline ``points`` with its first point repeated at the end."""
    pts = np.asarray(points, dtype=float)
    return np.concatenate([pts, pts[:1]], axis=0)


def _ellipse_indices(n_points, every):
    idx = list(range(0, n_points, max(1, int(every))))
    if n_points and idx[-1] != n_points - 1:
        idx.append(n_points - 1)
    return idx


def state_constraint_names(scenario, n=None):
    """Names of the recorded state margins: the planner's order without the speed bound."""
    names = [f"obstacle{i}" for i in range(len(scenario.obstacles))]
    names += [f"moving{j}" for j in range(len(scenario.moving_obstacles))]
    if n is not None and len(names) != n:
        names = [f"state{i}" for i in range(n)]
    return names


class _Scene:
    """The geometry both recorders draw, computed once per scenario and once per step."""

    def __init__(self, scenario, ellipse_every=4, ellipse_points_n=40):
        self.scenario = scenario
        self.r2 = confidence_radius2(scenario.p)
        self.ellipse_every = ellipse_every
        self.n_ell = ellipse_points_n
        self.obstacles = [np.asarray(o.vertices, dtype=float) for o in scenario.obstacles]
        self.margins = [grown_polygon(o.vertices, o.margin) for o in scenario.obstacles]
        self.reference = np.asarray(scenario.reference.points, dtype=float)
        self.moving_paths = [np.asarray(ob.path.points, dtype=float) for ob in scenario.moving_obstacles]

    def ellipse(self, mean, cov):
        return ellipse_points(np.asarray(mean, float)[:2], np.asarray(cov, float)[:2, :2], self.r2, n=self.n_ell)

    def frame(self, rec):
        """Per-step geometry of `StepRecord` ``rec`` as a dict of numpy arrays and lists."""
        sc = self.scenario
        x, xh = np.asarray(rec.true_state, float), np.asarray(rec.estimate, float)
        f = {
            "ego_true": oriented_box(x[0], x[1], x[3], sc.vehicle_length, sc.vehicle_width),
            "ego_est": oriented_box(xh[0], xh[1], xh[3], sc.vehicle_length, sc.vehicle_width),
            "ego_est_ellipse": self.ellipse(xh[:2], np.asarray(rec.cov, float)[:2, :2]),
            "plan": None, "plan_ellipses": [], "moving": [],
        }
        if rec.plan_states is not None and len(rec.plan_states):
            ps = np.asarray(rec.plan_states, float)
            f["plan"] = ps[:, :2].copy()
            if rec.plan_cov is not None:
                pc = np.asarray(rec.plan_cov, float)
                f["plan_ellipses"] = [self.ellipse(ps[k, :2], pc[k, :2, :2])
                                      for k in _ellipse_indices(len(ps), self.ellipse_every)]
        for j, ob in enumerate(sc.moving_obstacles):
            m = {"footprint": None, "mean": None, "ellipses": []}
            if rec.obstacle_true is not None and j < len(rec.obstacle_true):
                _, heading = ob.nominal([rec.t])
                c = np.asarray(rec.obstacle_true[j], float)
                m["footprint"] = oriented_box(c[0], c[1], float(heading[0]), ob.length, ob.width)
            if rec.obstacle_mean is not None and j < len(rec.obstacle_mean):
                mean = np.asarray(rec.obstacle_mean[j], float)
                m["mean"] = mean
                if rec.obstacle_cov is not None:
                    cov = np.asarray(rec.obstacle_cov[j], float)
                    m["ellipses"] = [self.ellipse(mean[k], cov[k])
                                     for k in _ellipse_indices(len(mean), self.ellipse_every)]
            f["moving"].append(m)
        return f


def _finite_or_none(v):
    v = float(v)
    return v if math.isfinite(v) else None


def _floats(a):
    """Nested lists of floats (non-finite values as ``None``: JSON has no NaN/inf)."""
    arr = np.asarray(a, dtype=float)
    if arr.ndim == 0:
        return _finite_or_none(arr)
    return [_floats(x) for x in arr]


def _seed_json(seed_info):
    return json.dumps(seed_info or {}, sort_keys=True, default=str)


class _AtomicFile:
    """``<path>.part`` while writing; renamed to ``<path>`` on `commit`, removed on `discard`."""

    def __init__(self, path):
        self.path = _FsPath(path)
        self.part = self.path.with_name(self.path.name + ".part")
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def commit(self):
        if not self.part.exists():
            raise RuntimeError(f"recording {self.part} was not written")
        with open(self.part, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(self.part, self.path)

    def discard(self):
        try:
            self.part.unlink()
        except FileNotFoundError:
            pass


class _RecorderBase:
    def __init__(self, path, scenario, method, index, seed_info=None, state_names=None):
        self.path = _FsPath(path)
        self.scenario = scenario
        self.method = str(method)
        self.index = int(index)
        self.seed_info = dict(seed_info or {})
        self.state_names = list(state_names) if state_names else None
        self.control_names = list(CONTROL_CONSTRAINT_NAMES)
        self.scene = _Scene(scenario)
        self.n_steps = 0
        self._file = _AtomicFile(path)
        self._done = False

    @property
    def part_path(self):
        return self._file.part

    def _names(self, n):
        if self.state_names is not None and len(self.state_names) == n:
            return self.state_names
        return state_constraint_names(self.scenario, n)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False

    def step(self, rec):
        if self._done:
            raise RuntimeError("recorder already closed")
        try:
            self._step(rec)
        except BaseException:
            self.abort()
            raise
        self.n_steps += 1

    def close(self):
        if self._done:
            return self.path
        try:
            self._finish()
            self._file.commit()
        except BaseException:
            self._done = True
            try:
                self._release()
            finally:
                self._file.discard()
            raise
        self._done = True
        return self.path

    def abort(self):
        if self._done:
            return
        self._done = True
        try:
            self._release()
        finally:
            self._file.discard()


# --------------------------------------------------------------------------- MCAP (Foxglove)
def _schema(title, properties):
    return {"$schema": "http://json-schema.org/draft-07/schema#", "title": title, "type": "object",
            "properties": properties}


_NUM = {"type": ["number", "null"]}
_VEC = {"type": "array", "items": _NUM}
_MAT = {"type": "array", "items": _VEC}
_NUM_MAP = {"type": "object", "additionalProperties": _NUM}

JSON_SCHEMAS = {
    "/state": _schema("cilqg.State", {"k": {"type": "integer"}, "t": _NUM, "true_state": _VEC,
                                      "estimate": _VEC, "cov": _MAT}),
    "/control": _schema("cilqg.Control", {"k": {"type": "integer"}, "t": _NUM, "control": _VEC,
                                          "applied": _VEC}),
    "/margins": _schema("cilqg.Margins", {"k": {"type": "integer"}, "t": _NUM, "state": _NUM_MAP,
                                          "control": _NUM_MAP}),
    "/planner": _schema("cilqg.Planner", {
        "k": {"type": "integer"}, "t": _NUM, "status": {"type": "string"}, "solve_ms": _NUM,
        "outer_iterations": {"type": "integer"}, "inner_iterations": {"type": "integer"},
        "fallback": {"type": "boolean"}, "nees": _NUM, "collision": {"type": "boolean"}}),
}


class McapRecorder(_RecorderBase):
    """Foxglove-compatible MCAP: ``/scene`` (SceneUpdate), ``/tf`` (FrameTransform) and JSON channels."""

    def __init__(self, path, scenario, method, index, seed_info=None, state_names=None):
        super().__init__(path, scenario, method, index, seed_info, state_names)
        from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
        from mcap.well_known import MessageEncoding, SchemaEncoding
        from mcap.writer import CompressionType, Writer
        from mcap_protobuf.schema import register_schema

        self._fh = open(self._file.part, "wb")
        try:
            self._writer = Writer(self._fh, compression=CompressionType.ZSTD)
            self._writer.start(profile="", library=MCAP_LIBRARY)
            self._channels = {}
            for topic, cls in (("/scene", SceneUpdate), ("/tf", FrameTransform)):
                sid = register_schema(self._writer, cls)
                self._channels[topic] = self._writer.register_channel(
                    topic=topic, message_encoding=MessageEncoding.Protobuf, schema_id=sid)
            for topic, schema in JSON_SCHEMAS.items():
                sid = self._writer.register_schema(
                    name=schema["title"], encoding=SchemaEncoding.JSONSchema,
                    data=json.dumps(schema, sort_keys=True).encode())
                self._channels[topic] = self._writer.register_channel(
                    topic=topic, message_encoding=MessageEncoding.JSON, schema_id=sid)
            self._writer.add_metadata("episode", self._metadata())
            self._writer.flush()
        except BaseException:
            self._fh.close()
            self._file.discard()
            raise

    def _metadata(self):
        sc = self.scenario
        md = {"method": self.method, "index": str(self.index), "scenario": sc.name,
              "seed_info": _seed_json(self.seed_info), "p": repr(float(sc.p)), "dt": repr(float(sc.dt)),
              "horizon": str(sc.horizon), "format_version": FORMAT_VERSION}
        for k, v in sorted(self.seed_info.items()):
            md[f"seed.{k}"] = v if isinstance(v, str) else json.dumps(v, sort_keys=True, default=str)
        return md

    # -- protobuf builders
    @staticmethod
    def _color(rgb, a=1.0):
        from foxglove_schemas_protobuf.Color_pb2 import Color
        return Color(r=rgb[0] / 255.0, g=rgb[1] / 255.0, b=rgb[2] / 255.0, a=a)

    @staticmethod
    def _points(xy, z=0.0):
        from foxglove_schemas_protobuf.Point3_pb2 import Point3
        return [Point3(x=float(p[0]), y=float(p[1]), z=z) for p in xy]

    def _line(self, xy, rgb, thickness, loop=False, a=1.0, z=0.0):
        from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
        return LinePrimitive(type=LinePrimitive.LINE_LOOP if loop else LinePrimitive.LINE_STRIP,
                             thickness=thickness, scale_invariant=False, points=self._points(xy, z),
                             color=self._color(rgb, a))

    def _fill(self, poly, rgb, a=0.85, z=0.0):
        from foxglove_schemas_protobuf.TriangleListPrimitive_pb2 import TriangleListPrimitive
        tri = []
        for i in range(1, len(poly) - 1):  # fan of a convex polygon
            tri.extend([poly[0], poly[i], poly[i + 1]])
        return TriangleListPrimitive(points=self._points(tri, z), color=self._color(rgb, a))

    def _entity(self, stamp, eid, lines=(), triangles=()):
        from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
        return SceneEntity(timestamp=stamp, frame_id="world", id=eid, lines=list(lines), triangles=list(triangles))

    def _scene_update(self, rec, stamp):
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
        s, f = self.scene, self.scene.frame(rec)
        ents = [
            self._entity(stamp, "static/obstacles",
                         lines=[self._line(p, OBSTACLE_RGB, 0.08, loop=True) for p in s.obstacles],
                         triangles=[self._fill(p, OBSTACLE_RGB) for p in s.obstacles]),
            self._entity(stamp, "static/margins",
                         lines=[self._line(p, MARGIN_RGB, 0.05, loop=True) for p in s.margins]),
            self._entity(stamp, "static/reference", lines=[self._line(s.reference, REFERENCE_RGB, 0.04)]),
        ]
        if s.moving_paths:
            ents.append(self._entity(stamp, "static/moving_paths",
                                     lines=[self._line(p, MOVING_PATH_RGB, 0.03) for p in s.moving_paths]))
        true_rgb = COLLISION_RGB if rec.collision else EGO_TRUE_RGB
        ents.append(self._entity(stamp, "ego/true", lines=[self._line(f["ego_true"], true_rgb, 0.08, loop=True, z=0.02)],
                                 triangles=[self._fill(f["ego_true"], true_rgb, a=0.6, z=0.01)]))
        ents.append(self._entity(stamp, "ego/estimate", lines=[
            self._line(f["ego_est"], EGO_EST_RGB, 0.05, loop=True, z=0.03),
            self._line(f["ego_est_ellipse"], EGO_EST_RGB, 0.04, z=0.03)]))
        plan_lines = []
        if f["plan"] is not None:
            plan_lines.append(self._line(f["plan"], PLAN_RGB, 0.06, z=0.04))
            plan_lines += [self._line(e, PLAN_ELLIPSE_RGB, 0.03, z=0.04) for e in f["plan_ellipses"]]
        ents.append(self._entity(stamp, "plan", lines=plan_lines))
        for j, m in enumerate(f["moving"]):
            lines, tris = [], []
            if m["footprint"] is not None:
                lines.append(self._line(m["footprint"], MOVING_RGB, 0.08, loop=True, z=0.02))
                tris.append(self._fill(m["footprint"], MOVING_RGB, a=0.6, z=0.01))
            if m["mean"] is not None:
                lines.append(self._line(m["mean"], MOVING_PRED_RGB, 0.05, z=0.03))
                lines += [self._line(e, MOVING_PRED_RGB, 0.03, z=0.03) for e in m["ellipses"]]
            ents.append(self._entity(stamp, f"moving/{j}", lines=lines, triangles=tris))
        return SceneUpdate(entities=ents)

    def _write_proto(self, topic, msg, t_ns, seq):
        self._writer.add_message(channel_id=self._channels[topic], log_time=t_ns, publish_time=t_ns,
                                 sequence=seq, data=msg.SerializeToString(deterministic=True))

    def _write_json(self, topic, obj, t_ns, seq):
        self._writer.add_message(channel_id=self._channels[topic], log_time=t_ns, publish_time=t_ns,
                                 sequence=seq, data=json.dumps(obj, sort_keys=True, allow_nan=False).encode())

    def _step(self, rec):
        from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
        from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
        from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
        from google.protobuf.timestamp_pb2 import Timestamp

        t_ns = int(round(float(rec.t) * 1e9))
        seq = int(rec.k)
        stamp = Timestamp(seconds=t_ns // 1_000_000_000, nanos=t_ns % 1_000_000_000)
        x = np.asarray(rec.true_state, float)
        self._write_proto("/scene", self._scene_update(rec, stamp), t_ns, seq)
        half = 0.5 * float(x[3])
        self._write_proto("/tf", FrameTransform(
            timestamp=stamp, parent_frame_id="world", child_frame_id="ego",
            translation=Vector3(x=float(x[0]), y=float(x[1]), z=0.0),
            rotation=Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))), t_ns, seq)
        head = {"k": seq, "t": _finite_or_none(rec.t)}
        self._write_json("/state", {**head, "true_state": _floats(rec.true_state), "estimate": _floats(rec.estimate),
                                    "cov": _floats(rec.cov)}, t_ns, seq)
        self._write_json("/control", {**head, "control": _floats(rec.control), "applied": _floats(rec.applied)},
                         t_ns, seq)
        sm = np.atleast_1d(np.asarray(rec.state_margins, float))
        cm = np.atleast_1d(np.asarray(rec.control_margins, float))
        self._write_json("/margins", {
            **head, "state": {n: _finite_or_none(v) for n, v in zip(self._names(len(sm)), sm)},
            "control": {n: _finite_or_none(v) for n, v in zip(self.control_names, cm)}}, t_ns, seq)
        self._write_json("/planner", {
            **head, "status": str(rec.status), "solve_ms": _finite_or_none(rec.solve_ms),
            "outer_iterations": int(rec.outer_iterations), "inner_iterations": int(rec.inner_iterations),
            "fallback": bool(rec.fallback), "nees": _finite_or_none(rec.nees), "collision": bool(rec.collision)},
            t_ns, seq)
        self._writer.flush()  # closes the chunk and flushes the file: a crash loses at most this step

    def _finish(self):
        self._writer.finish()
        self._fh.close()

    def _release(self):
        try:
            self._fh.close()
        except Exception:
            pass


# --------------------------------------------------------------------------- Rerun
def recording_id(method, index, seed_info=None):
    """Deterministic recording id (a UUID) of episode ``method``/``index`` with ``seed_info``."""
    key = f"cilqg/{method}/{int(index)}/{_seed_json(seed_info)}"
    return str(uuid.UUID(bytes=hashlib.sha256(key.encode()).digest()[:16], version=5))


def _bbox(arrays):
    pts = [np.asarray(a, float).reshape(-1, 2) for a in arrays if a is not None and np.size(a)]
    pts = [p[np.all(np.isfinite(p), axis=1)] for p in pts]
    pts = [p for p in pts if len(p)]
    if not pts:
        return np.array([-10.0, -10.0]), np.array([10.0, 10.0])
    allp = np.concatenate(pts)
    return allp.min(axis=0), allp.max(axis=0)


def scene_bounds(scenario, trajectory=None, extra=()):
    """Visual bounds ``(x_range, y_range)`` around obstacles, the reference and the ego trajectory.

    ``trajectory (n, 2)``: ego positions the view must show (e.g. a finished episode's); the
    reference is then framed over the stretch the trajectory covers.  Without it (an episode that
    is still running) the trajectory is predicted: the reference from the initial position for
    ``episode_steps`` steps at ``ref_speed`` (at most ``stop_distance``), and the moving obstacles'
    mean paths over the same time.  ``extra``: more point arrays to include.
    """
    ref = scenario.reference
    pts = [grown_polygon(o.vertices, o.margin) for o in scenario.obstacles]
    x0 = np.asarray(scenario.initial_mean, float)[:2]
    s0 = ref.project(x0)
    pts.append(x0)
    if trajectory is None or not len(trajectory):
        duration = scenario.episode_steps * scenario.dt
        s1 = s0 + min(scenario.stop_distance, 1.1 * scenario.ref_speed * duration + scenario.vehicle_length)
        times = np.linspace(0.0, duration, 32)
        pts += [ob.nominal(times)[0] for ob in scenario.moving_obstacles]
    else:
        traj = np.asarray(trajectory, float).reshape(-1, 2)
        traj = traj[np.all(np.isfinite(traj), axis=1)]
        proj = [ref.project(p) for p in traj] or [s0]
        s0, s1 = min(proj), max(proj)
        pts.append(traj)
    if s1 > s0:
        pts.append(ref.sample(np.linspace(s0, s1, 64))[0])
    pts.extend(extra)
    lo, hi = _bbox(pts)
    pad = max(1.5 * scenario.vehicle_length, 0.06 * float(np.max(hi - lo)))
    lo, hi = lo - pad, hi + pad
    return [float(lo[0]), float(hi[0])], [float(lo[1]), float(hi[1])]


def rerun_blueprint(x_range, y_range):
    """Scene on the left (y up, fixed bounds), metrics on the right, time cursor at the latest step."""
    import rerun.blueprint as rrb

    # the scene view sits at "/" and `world` carries a y-mirror (2-D views draw y downwards), so its
    # bounds are given in the mirrored frame
    scene = rrb.Spatial2DView(name="scene", origin="/", contents=["world/**"],
                              visual_bounds=rrb.VisualBounds2D(x_range=x_range, y_range=[-y_range[1], -y_range[0]]))
    metrics = rrb.Vertical(
        rrb.TimeSeriesView(name="speed [m/s]", origin="metrics", contents=["metrics/speed"]),
        rrb.TimeSeriesView(name="curvature [1/m]", origin="metrics",
                           contents=["metrics/curvature", "metrics/curvature_max", "metrics/curvature_min"]),
        rrb.TimeSeriesView(name="margins (> 0: violated)", origin="metrics", contents=["metrics/margin/**"]),
        rrb.TimeSeriesView(name="solve [ms]", origin="metrics", contents=["metrics/solve_ms"]),
        name="metrics")
    return rrb.Blueprint(
        rrb.Horizontal(scene, metrics, column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="step", play_state="following"),
    )


def _cleanup_orphaned_streams():
    """Let the SDK free dropped recording streams.

    rerun-sdk 0.41 keeps ~2 threads and a few MB per `RecordingStream` that was disconnected and
    dropped until this sweep runs (``rr.init`` does the same); a campaign recording many episodes
    in one process would pile them up otherwise.
    """
    try:
        import rerun_bindings

        rerun_bindings.flush_and_cleanup_orphaned_recordings()
    except Exception:
        pass


def _save_with_blueprint(rec, path, blueprint):
    """``rec.save(path, default_blueprint=blueprint)`` without leaking the blueprint's stream.

    The public call builds the blueprint in a temporary stream that rerun-sdk 0.41 never frees (two
    threads per call).  Here the same steps are done with that stream in hand so it can be closed;
    if the SDK internals differ, the public call is used.
    """
    try:
        import rerun_bindings as bindings
        from rerun.recording_stream import RecordingStream

        bp_stream = RecordingStream._from_native(bindings.new_blueprint(
            application_id=APPLICATION_ID, make_default=False, make_thread_default=False, default_enabled=True))
    except Exception:
        rec.save(path, default_blueprint=blueprint)
        return
    try:
        bp_stream.set_time("blueprint", sequence=0)
        blueprint.to_blueprint()._log_to_stream(bp_stream)
        storage = bp_stream.memory_recording().storage
        bindings.save(path=str(path), default_blueprint=storage, recording=rec.to_native(), write_footer=True)
    finally:
        bp_stream.disconnect()


class RerunRecorder(_RecorderBase):
    """Rerun ``.rrd``: one `rerun.RecordingStream` per episode with a default blueprint.

    The blueprint (sent first, as the file sink's default) fixes the scene view's bounds:
    ``view_points (n, 2)``, when given, are positions it must show (`record_episode` passes the
    finished episode's trajectory); otherwise they are predicted from the scenario (`scene_bounds`).
    A blueprint sent again at the end of the stream is not used here: with rerun 0.41 a second,
    activated blueprint left the headless viewer drawing no temporal data at all.
    """

    def __init__(self, path, scenario, method, index, seed_info=None, state_names=None, view_points=None,
                 compact=True):
        super().__init__(path, scenario, method, index, seed_info, state_names)
        import rerun as rr

        self._rr = rr
        self.compact = compact
        self.recording_id = recording_id(self.method, self.index, self.seed_info)
        self._trail = []
        self.view_bounds = scene_bounds(scenario, view_points)
        self._rec = rr.RecordingStream(APPLICATION_ID, recording_id=self.recording_id, default_enabled=True)
        try:
            self._rec.set_log_time_enabled(False)   # no wall-clock timeline: only `step` and `sim_time`
            self._rec.set_log_tick_enabled(False)
            _save_with_blueprint(self._rec, self._file.part, rerun_blueprint(*self.view_bounds))
            self._rec.send_recording_name(f"{self.method}-{self.index}")
            self._rec.send_property("episode", rr.AnyValues(
                method=self.method, index=self.index, scenario=scenario.name, seed_info=_seed_json(self.seed_info)))
            self._log_static()
            self._rec.flush()
        except BaseException:
            self._release()
            self._file.discard()
            raise

    def _strips(self, strips, rgb, radius, order):
        return self._rr.LineStrips2D([np.asarray(s, float) for s in strips], colors=[rgb], radii=radius,
                                     draw_order=order)

    def _log_static(self):
        rr, rec, s, sc = self._rr, self._rec, self.scene, self.scenario
        rec.log("world", rr.Transform3D(mat3x3=np.diag([1.0, -1.0, 1.0])), static=True)  # y up
        if s.obstacles:
            hatch = [seg for p in s.obstacles for seg in hatch_polygon(p, 0.35)]
            rec.log("world/obstacles", self._strips([closed(p) for p in s.obstacles] + hatch, OBSTACLE_RGB,
                                                    0.07, 10.0), static=True)
            rec.log("world/obstacles/margins", self._strips([closed(p) for p in s.margins], MARGIN_RGB,
                                                            0.06, 11.0), static=True)
        rec.log("world/reference", self._strips([s.reference], REFERENCE_RGB, 0.04, 5.0), static=True)
        if s.moving_paths:
            rec.log("world/moving_paths", self._strips(s.moving_paths, MOVING_PATH_RGB, 0.03, 6.0), static=True)
        series = {"metrics/speed": ("speed", EGO_TRUE_RGB), "metrics/curvature": ("curvature", PLAN_RGB),
                  "metrics/curvature_max": ("curvature_max", REFERENCE_RGB),
                  "metrics/curvature_min": ("curvature_min", REFERENCE_RGB),
                  "metrics/solve_ms": ("solve_ms", MOVING_RGB)}
        for ent, (name, rgb) in series.items():
            rec.log(ent, rr.SeriesLines(names=name, colors=[rgb]), static=True)
        rec.log("state/true", rr.SeriesLines(names=["px", "py", "v", "theta"]), static=True)
        rec.log("state/estimate", rr.SeriesLines(names=["px", "py", "v", "theta"]), static=True)

    def _step(self, rec_):
        rr, rec, sc = self._rr, self._rec, self.scenario
        f = self.scene.frame(rec_)
        rec.set_time("step", sequence=int(rec_.k))
        rec.set_time("sim_time", duration=float(rec_.t))
        x = np.asarray(rec_.true_state, float)
        self._trail.append(x[:2].copy())
        true_rgb = COLLISION_RGB if rec_.collision else EGO_TRUE_RGB
        rec.log("world/ego/true", rr.LineStrips2D([closed(f["ego_true"])], colors=[true_rgb], radii=0.08,
                                                  draw_order=30.0,
                                                  labels=["collision"] if rec_.collision else None))
        rec.log("world/ego/trail", self._strips([np.array(self._trail)], TRAIL_RGB, 0.04, 25.0))
        rec.log("world/ego/estimate", self._strips([closed(f["ego_est"])], EGO_EST_RGB, 0.05, 31.0))
        rec.log("world/ego/estimate/ellipse", self._strips([f["ego_est_ellipse"]], EGO_EST_RGB, 0.04, 31.0))
        if f["plan"] is not None:
            rec.log("world/plan", self._strips([f["plan"]], PLAN_RGB, 0.05, 20.0))
            rec.log("world/plan/ellipses", self._strips(f["plan_ellipses"], PLAN_ELLIPSE_RGB, 0.03, 19.0))
        else:
            rec.log("world/plan", rr.Clear(recursive=True))
        for j, m in enumerate(f["moving"]):
            base = f"world/moving/{j}"
            if m["footprint"] is not None:
                rec.log(base, self._strips([closed(m["footprint"])], MOVING_RGB, 0.08, 28.0))
            if m["mean"] is not None:
                rec.log(f"{base}/prediction", self._strips([m["mean"]], MOVING_PRED_RGB, 0.04, 21.0))
                rec.log(f"{base}/ellipses", self._strips(m["ellipses"], MOVING_PRED_RGB, 0.03, 21.0))
        # time series
        rec.log("metrics/speed", rr.Scalars(float(x[2])))
        rec.log("metrics/curvature", rr.Scalars(float(np.asarray(rec_.applied, float)[1])))
        rec.log("metrics/curvature_max", rr.Scalars(float(sc.curvature_bounds[1])))
        rec.log("metrics/curvature_min", rr.Scalars(float(sc.curvature_bounds[0])))
        sm = np.atleast_1d(np.asarray(rec_.state_margins, float))
        for name, v in zip(self._names(len(sm)), sm):
            rec.log(f"metrics/margin/{name}", rr.Scalars(float(v)))
        for name, v in zip(self.control_names, np.atleast_1d(np.asarray(rec_.control_margins, float))):
            rec.log(f"metrics/margin/{name}", rr.Scalars(float(v)))
        rec.log("metrics/solve_ms", rr.Scalars(float(rec_.solve_ms)))
        rec.log("metrics/nees", rr.Scalars(float(rec_.nees)))
        rec.log("state/true", rr.Scalars(x))
        rec.log("state/estimate", rr.Scalars(np.asarray(rec_.estimate, float)))
        rec.log("state/cov", rr.Scalars(np.asarray(rec_.cov, float).ravel()))
        rec.log("planner/status", rr.TextLog(f"{rec_.status} outer={int(rec_.outer_iterations)} "
                                             f"inner={int(rec_.inner_iterations)} fallback={bool(rec_.fallback)}",
                                             level="WARN" if (rec_.fallback or rec_.collision) else "INFO"))
        rec.flush()  # blocks until the file sink has the step: a crash loses at most this step

    def _finish(self):
        self._rec.flush()
        self._rec.disconnect()  # finishes the file sink (footer)
        self._rec = None
        _cleanup_orphaned_streams()
        if self.compact:
            self._compact()

    def _compact(self):
        """Rewrite ``.part`` with merged chunks (one chunk per entity and step otherwise).

        Flushing every step leaves ~one chunk per entity and step; such a file is ~10x larger and
        the headless viewer, which screenshots a fixed number of frames after start, may not have
        ingested it by then.  The rewritten file holds the same rows, properties and blueprint.
        """
        import warnings

        from rerun.chunk import OptimizationProfile, RrdReader

        part = self._file.part
        tmp = part.with_name(part.name + ".compact")
        rec2 = None
        try:
            store = RrdReader(part).stream().collect(optimize=OptimizationProfile.LIVE)
            rec2 = self._rr.RecordingStream(APPLICATION_ID, recording_id=self.recording_id, send_properties=False)
            rec2.set_log_time_enabled(False)
            rec2.set_log_tick_enabled(False)
            _save_with_blueprint(rec2, tmp, rerun_blueprint(*self.view_bounds))
            rec2.send_chunks(store)
            rec2.flush()
            rec2.disconnect()
            rec2 = store = None
            os.replace(tmp, part)
        except Exception as exc:  # keep the uncompacted (complete) recording
            warnings.warn(f"rerun recording {self.path.name} left uncompacted: {exc}", RuntimeWarning)
            if rec2 is not None:
                try:
                    rec2.disconnect()
                except Exception:
                    pass
            rec2 = None
            tmp.unlink(missing_ok=True)
        finally:
            _cleanup_orphaned_streams()

    def _release(self):
        if getattr(self, "_rec", None) is not None:
            try:
                self._rec.disconnect()
            except Exception:
                pass
            self._rec = None
            _cleanup_orphaned_streams()


# --------------------------------------------------------------------------- after the fact
RECORDERS = {"mcap": McapRecorder, "rrd": RerunRecorder}


def episode_basename(method, index):
    return f"{method}-{int(index)}"


def episode_view_points(result):
    """Positions the scene view of a finished episode must show: the ego's path, its last plan and
    the moving obstacles it met."""
    pts = [np.asarray(s.true_state, float)[:2] for s in result.steps]
    if result.steps and result.steps[-1].plan_states is not None:
        pts += list(np.asarray(result.steps[-1].plan_states, float)[:, :2])
    for s in result.steps:
        if s.obstacle_true is not None:
            pts += list(np.asarray(s.obstacle_true, float).reshape(-1, 2))
    return np.array(pts).reshape(-1, 2) if pts else None


def record_episode(dir, scenario, result, formats=("mcap", "rrd"), seed_info=None):
    """Write ``DIR/episodes/<method>-<index>.<fmt>`` for a finished `EpisodeResult`; returns ``{fmt: path}``."""
    out = {}
    base = _FsPath(dir) / "episodes" / episode_basename(result.method, result.index)
    seed = dict(seed_info or {})
    for fmt in formats:
        if fmt not in RECORDERS:
            raise ValueError(f"unknown recording format {fmt!r} (known: {', '.join(RECORDERS)})")
        kw = {"view_points": episode_view_points(result)} if fmt == "rrd" else {}
        rec = RECORDERS[fmt](base.with_name(base.name + "." + fmt), scenario, result.method, result.index, seed,
                             state_names=[n for n in result.state_names if n != "speed"] or None, **kw)
        with rec:
            for s in result.steps:
                rec.step(s)
        out[fmt] = rec.path
    return out
