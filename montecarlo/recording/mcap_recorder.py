"""Foxglove-compatible MCAP recordings of an episode.

Channels: ``/scene`` (``foxglove.SceneUpdate``: obstacles, margins, reference, ego, plan, moving
obstacles; every message complete), ``/tf`` (``foxglove.FrameTransform`` world -> ego) and the JSON
channels ``/state``, ``/control``, ``/margins``, ``/planner`` (schemas in `JSON_SCHEMAS`).

MCAP files are deterministic: the same inputs give the same bytes (all times are simulated time,
no wall clock, fixed header and metadata, JSON with sorted keys).
"""
import functools
import io
import json
import math

import numpy as np

from .base import FORMAT_VERSION, RecorderBase, seed_json
from .protobuf_wire import SceneEncoder
from .scene import (COLLISION_RGB, EGO_EST_RGB, EGO_TRUE_RGB, MARGIN_RGB, MOVING_PATH_RGB, MOVING_PRED_RGB,
                    MOVING_RGB, OBSTACLE_RGB, PLAN_ELLIPSE_RGB, PLAN_RGB, REFERENCE_RGB)

MCAP_LIBRARY = "cilqg.montecarlo.recorders/" + FORMAT_VERSION   # in every file's header: do not change

__all__ = ["JSON_SCHEMAS", "McapRecorder"]


def _finite_or_none(v):
    v = float(v)
    return v if math.isfinite(v) else None


def _floats(a):
    """Nested lists of floats (non-finite values as ``None``: JSON has no NaN/inf)."""
    arr = np.asarray(a, dtype=float)
    if np.isfinite(arr).all():
        return arr.tolist()
    if arr.ndim == 0:
        return _finite_or_none(arr)
    return [_floats(x) for x in arr]


def _float_rows(arrays):
    """`_floats` of each of ``arrays`` (one conversion for all when they stack to a finite array)."""
    try:
        a = np.array([np.asarray(x, dtype=float) for x in arrays], dtype=float)
    except ValueError:   # different shapes
        return [_floats(x) for x in arrays]
    return a.tolist() if np.isfinite(a).all() else [_floats(x) for x in a]


_json_encode = json.JSONEncoder(sort_keys=True, allow_nan=False).encode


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
        "fallback": {"type": "boolean"}, "nees": _NUM, "collision": {"type": "boolean"},
        "blocked_by": {"type": "string"}, "relaxation": _NUM, "start": {"type": "string"}}),
}


@functools.lru_cache(maxsize=None)
def _tf_classes():
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
    from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
    from google.protobuf.timestamp_pb2 import Timestamp

    return FrameTransform, Quaternion, Vector3, Timestamp


@functools.lru_cache(maxsize=None)
def _mcap_schemas():
    """``[(topic, name, encoding, data, message_encoding)]`` of the channels (built once per process)."""
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from mcap.well_known import MessageEncoding, SchemaEncoding
    from mcap_protobuf.schema import build_file_descriptor_set

    out = [(topic, cls.DESCRIPTOR.full_name, SchemaEncoding.Protobuf,
            build_file_descriptor_set(cls).SerializeToString(deterministic=True), MessageEncoding.Protobuf)
           for topic, cls in (("/scene", SceneUpdate), ("/tf", FrameTransform))]
    out += [(topic, schema["title"], SchemaEncoding.JSONSchema, json.dumps(schema, sort_keys=True).encode(),
             MessageEncoding.JSON) for topic, schema in JSON_SCHEMAS.items()]
    return tuple(out)


class McapRecorder(RecorderBase):
    """Foxglove-compatible MCAP: ``/scene`` (SceneUpdate), ``/tf`` (FrameTransform) and JSON channels.

    Every ``/scene`` message is complete (static geometry included, encoded once per recorder), so
    any message can be shown on its own.  ``stream=False``: the file is built in memory and written
    on `close` (see `montecarlo.recording.base`).
    """

    # chunk compression ("lz4", "zstd" or "none"): the geometry is mostly incompressible floats; zstd
    # makes a 40-step episode ~20 % smaller than lz4 but takes ~2.5x as long
    compression = "lz4"

    def __init__(self, path, scenario, method, index, seed_info=None, state_names=None, stream=True):
        super().__init__(path, scenario, method, index, seed_info, state_names, stream)
        from mcap.writer import CompressionType, Writer

        self._fh = open(self._file.part, "wb") if self.stream else io.BytesIO()
        try:
            self._writer = Writer(self._fh, compression=CompressionType[self.compression.upper()])
            self._writer.start(profile="", library=MCAP_LIBRARY)
            self._channels = {}
            for topic, name, encoding, data, msg_encoding in _mcap_schemas():
                sid = self._writer.register_schema(name=name, encoding=encoding, data=data)
                self._channels[topic] = self._writer.register_channel(
                    topic=topic, message_encoding=msg_encoding, schema_id=sid)
            self._writer.add_metadata("episode", self._metadata())
            if self.stream:
                self._writer.flush()
            self._enc = SceneEncoder()
            self._static = self.static("mcap", self._static_bodies)
        except BaseException:
            self._fh.close()
            self._file.discard()
            raise

    def _metadata(self):
        sc = self.scenario
        md = {"method": self.method, "index": str(self.index), "scenario": sc.name,
              "seed_info": seed_json(self.seed_info), "p": repr(float(sc.p)), "dt": repr(float(sc.dt)),
              "horizon": str(sc.horizon), "format_version": FORMAT_VERSION}
        for k, v in sorted(self.seed_info.items()):
            md[f"seed.{k}"] = v if isinstance(v, str) else json.dumps(v, sort_keys=True, default=str)
        return md

    def _static_bodies(self):
        e, s = self._enc, self.scene
        e.entity("static/obstacles", lines=[e.line(p, OBSTACLE_RGB, 0.08, loop=True) for p in s.obstacles],
                 triangles=[e.fill(p, OBSTACLE_RGB) for p in s.obstacles])
        e.entity("static/margins", lines=[e.line(p, MARGIN_RGB, 0.05, loop=True) for p in s.margins])
        e.entity("static/reference", lines=[e.line(s.reference, REFERENCE_RGB, 0.04)])
        if s.moving_paths:
            e.entity("static/moving_paths", lines=[e.line(p, MOVING_PATH_RGB, 0.03) for p in s.moving_paths])
        return e.bodies()

    def _add_entities(self, rec, f):
        """Adds the per-step entities of step ``rec`` with geometry ``f`` (`_Scene.frames`) to the encoder."""
        e = self._enc
        true_rgb = COLLISION_RGB if rec.collision else EGO_TRUE_RGB
        e.entity("ego/true", lines=[e.line(f["ego_true"], true_rgb, 0.08, loop=True, z=0.02)],
                 triangles=[e.fill(f["ego_true"], true_rgb, a=0.6, z=0.01)])
        e.entity("ego/estimate", lines=[e.line(f["ego_est"], EGO_EST_RGB, 0.05, loop=True, z=0.03),
                                        e.line(f["ego_est_ellipse"], EGO_EST_RGB, 0.04, z=0.03)])
        plan_lines = []
        if f["plan"] is not None:
            plan_lines.append(e.line(f["plan"], PLAN_RGB, 0.06, z=0.04))
            plan_lines += e.lines(f["plan_ellipses"], PLAN_ELLIPSE_RGB, 0.03, z=0.04)
        e.entity("plan", lines=plan_lines)
        for j, m in enumerate(f["moving"]):
            lines, tris = [], []
            if m["footprint"] is not None:
                lines.append(e.line(m["footprint"], MOVING_RGB, 0.08, loop=True, z=0.02))
                tris.append(e.fill(m["footprint"], MOVING_RGB, a=0.6, z=0.01))
                lines.append(e.line(m["margin"], MARGIN_RGB, 0.05, z=0.02))
            if m["mean"] is not None:
                lines.append(e.line(m["mean"], MOVING_PRED_RGB, 0.05, z=0.03))
                lines += e.lines(m["ellipses"], MOVING_PRED_RGB, 0.03, z=0.03)
            e.entity(f"moving/{j}", lines=lines, triangles=tris)

    def _write(self, topic, data, t_ns, seq):
        self._writer.add_message(channel_id=self._channels[topic], log_time=t_ns, publish_time=t_ns,
                                 sequence=seq, data=data)

    def _write_json(self, topic, obj, t_ns, seq):
        self._write(topic, _json_encode(obj).encode(), t_ns, seq)

    _ARRAYS = ("true_state", "estimate", "cov", "control", "applied", "state_margins", "control_margins")

    @classmethod
    def _json_arrays(cls, steps):
        """``{field: [per-step nested lists]}`` of the array fields of ``steps`` (JSON-ready)."""
        out = {}
        for name in cls._ARRAYS:
            arrs = [getattr(s, name) for s in steps]
            if name.endswith("margins"):
                arrs = [np.asarray(a, dtype=float).reshape(-1) for a in arrs]
            out[name] = _float_rows(arrs)
        return out

    def _write_step(self, rec, scene_bodies, arrays=None):
        """All messages of step ``rec``; ``scene_bodies``: its encoded per-step scene entities; ``arrays``:
        its entry of `_json_arrays`."""
        FrameTransform, Quaternion, Vector3, Timestamp = _tf_classes()

        t_ns = int(round(float(rec.t) * 1e9))
        seq = int(rec.k)
        x = np.asarray(rec.true_state, float)
        self._write("/scene", self._enc.message(t_ns, self._static + scene_bodies), t_ns, seq)
        half = 0.5 * float(x[3])
        self._write("/tf", FrameTransform(
            timestamp=Timestamp(seconds=t_ns // 1_000_000_000, nanos=t_ns % 1_000_000_000),
            parent_frame_id="world", child_frame_id="ego",
            translation=Vector3(x=float(x[0]), y=float(x[1]), z=0.0),
            rotation=Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))).SerializeToString(
                deterministic=True), t_ns, seq)
        a = arrays if arrays is not None else {k: v[0] for k, v in self._json_arrays([rec]).items()}
        head = {"k": seq, "t": _finite_or_none(rec.t)}
        self._write_json("/state", {**head, "true_state": a["true_state"], "estimate": a["estimate"],
                                    "cov": a["cov"]}, t_ns, seq)
        self._write_json("/control", {**head, "control": a["control"], "applied": a["applied"]}, t_ns, seq)
        sm, cm = a["state_margins"], a["control_margins"]
        self._write_json("/margins", {
            **head, "state": dict(zip(self._names(len(sm)), sm)),
            "control": dict(zip(self.control_names, cm))}, t_ns, seq)
        self._write_json("/planner", {
            **head, "status": str(rec.status), "solve_ms": _finite_or_none(rec.solve_ms),
            "outer_iterations": int(rec.outer_iterations), "inner_iterations": int(rec.inner_iterations),
            "fallback": bool(rec.fallback), "nees": _finite_or_none(rec.nees), "collision": bool(rec.collision),
            "blocked_by": str(rec.blocked_by), "relaxation": _finite_or_none(rec.relaxation),
            "start": str(rec.start)},
            t_ns, seq)

    def _step(self, rec):
        self._add_entities(rec, self.scene.frame(rec))
        self._write_step(rec, self._enc.bodies())
        if self.stream:
            self._writer.flush()  # closes the chunk and flushes the file: a crash loses at most this step

    def _write_episode(self, steps):
        e, counts = self._enc, []
        for rec, f in zip(steps, self.scene.frames(steps)):   # all points encoded in one go
            n0 = e.n_entities
            self._add_entities(rec, f)
            counts.append(e.n_entities - n0)
        bodies, i = e.bodies(), 0
        arrays = self._json_arrays(steps)
        for j, (rec, c) in enumerate(zip(steps, counts)):
            self._write_step(rec, bodies[i:i + c], {k: v[j] for k, v in arrays.items()})
            i += c

    def _finish(self):
        self._writer.finish()
        if not self.stream:
            with self._fh.getbuffer() as data:
                self._write_part(data)
        self._fh.close()

    def _release(self):
        try:
            self._fh.close()
        except Exception:
            pass
