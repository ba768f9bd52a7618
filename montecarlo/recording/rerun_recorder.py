"""Rerun ``.rrd`` recordings of an episode.

One `rerun.RecordingStream` per episode, its recording id derived from method, index and seed
(`montecarlo.recording.base.recording_id`); the files are not byte-stable (the SDK stamps chunk
and row ids).  Entities: ``world/...`` (the scene, y up; `montecarlo.recording.scene`),
``metrics/...`` (speed, curvature and its bounds, every margin, solve time, NEES), ``state/...``
and ``planner/status``; timelines ``step`` and ``sim_time`` only (no wall clock).  The default
blueprint is `montecarlo.recording.rerun_blueprint.rerun_blueprint`.
"""
import os
import warnings

import numpy as np

from ..names import state_constraint_names
from .base import APPLICATION_ID, RecorderBase, recording_id, seed_json
from .rerun_blueprint import cleanup_orphaned_streams, copy_recording, save_with_blueprint, stream_with_blueprint
from .scene import (COLLISION_RGB, CONTROL_MARGIN_RGBS, EGO_EST_RGB, EGO_TRUE_RGB, MARGIN_RGB, MOVING_PATH_RGB,
                    MOVING_PRED_RGB, MOVING_RGB, OBSTACLE_RGB, PLAN_ELLIPSE_RGB, PLAN_RGB, REFERENCE_RGB,
                    STATE_MARGIN_RGBS, TRAIL_RGB, closed, hatch_polygon, scene_bounds)

__all__ = ["RerunRecorder"]


class RerunRecorder(RecorderBase):
    """Rerun ``.rrd``: one `rerun.RecordingStream` per episode with a default blueprint.

    The blueprint (sent first, as the sink's default) fixes the scene view's bounds:
    ``view_points (n, 2)``, when given, are positions it must show (`record_episode` passes the
    finished episode's trajectory); otherwise they are predicted from the scenario (`scene_bounds`).

    `step` logs row by row (flushed per step to the SDK's file sink when ``stream``; the chunks are
    merged on `close` when ``compact``); `write_episode` sends a finished episode column-wise, one
    chunk per entity (`rerun.send_columns`), which needs neither.  ``stream=False``: the SDK encodes
    into memory and `close` writes the file in one go (a disk error is then a Python `OSError`,
    not a message of the SDK's writer thread).
    """

    def __init__(self, path, scenario, method, index, seed_info=None, state_names=None, view_points=None,
                 compact=True, stream=True):
        super().__init__(path, scenario, method, index, seed_info, state_names, stream)
        import rerun as rr

        self._rr = rr
        self.compact = compact
        self.recording_id = recording_id(self.method, self.index, self.seed_info)
        self._trail = []
        self._memory = None   # the in-memory sink (stream=False)
        self.view_bounds = scene_bounds(scenario, view_points)
        self._rec = rr.RecordingStream(APPLICATION_ID, recording_id=self.recording_id, default_enabled=True)
        try:
            self._rec.set_log_time_enabled(False)   # no wall-clock timeline: only `step` and `sim_time`
            self._rec.set_log_tick_enabled(False)
            if self.stream:
                save_with_blueprint(self._rec, self._file.part, self.view_bounds)
            else:
                self._memory = stream_with_blueprint(self._rec, self.view_bounds)
            self._rec.send_recording_name(f"{self.method}-{self.index}")
            self._rec.send_property("episode", rr.AnyValues(
                method=self.method, index=self.index, scenario=scenario.name, seed_info=seed_json(self.seed_info)))
            self._log_static()
            if self.stream:
                self._rec.flush()
        except BaseException:
            self._release()
            self._file.discard()
            raise

    def _strips(self, strips, rgb, radius, order):
        return self._rr.LineStrips2D([np.asarray(s, float) for s in strips], colors=[rgb], radii=radius,
                                     draw_order=order)

    def _static_archetypes(self):
        """``[(entity, archetype)]`` logged as static data (the same for every episode of a scenario)."""
        rr, s = self._rr, self.scene
        out = [("world", rr.Transform3D(mat3x3=np.diag([1.0, -1.0, 1.0])))]  # y up
        if s.obstacles:
            hatch = [seg for p in s.obstacles for seg in hatch_polygon(p, 0.35)]
            out.append(("world/obstacles", self._strips([closed(p) for p in s.obstacles] + hatch, OBSTACLE_RGB,
                                                        0.07, 10.0)))
            out.append(("world/obstacles/margins", self._strips([closed(p) for p in s.margins], MARGIN_RGB,
                                                                0.06, 11.0)))
        out.append(("world/reference", self._strips([s.reference], REFERENCE_RGB, 0.04, 5.0)))
        if s.moving_paths:
            out.append(("world/moving_paths", self._strips(s.moving_paths, MOVING_PATH_RGB, 0.03, 6.0)))
        series = {"metrics/speed": ("speed", EGO_TRUE_RGB), "metrics/curvature": ("curvature", PLAN_RGB),
                  "metrics/curvature_max": ("curvature_max", REFERENCE_RGB),
                  "metrics/curvature_min": ("curvature_min", REFERENCE_RGB),
                  "metrics/solve_ms": ("solve_ms", MOVING_RGB)}
        series.update({f"metrics/margin/{name}": (name, STATE_MARGIN_RGBS[i % len(STATE_MARGIN_RGBS)])
                       for i, name in enumerate(self.state_names or state_constraint_names(self.scenario))})
        series.update({f"metrics/margin/{name}": (name, CONTROL_MARGIN_RGBS[i % len(CONTROL_MARGIN_RGBS)])
                       for i, name in enumerate(self.control_names)})
        for ent, (name, rgb) in series.items():
            out.append((ent, rr.SeriesLines(names=name, colors=[rgb])))
        out.append(("state/true", rr.SeriesLines(names=["px", "py", "v", "theta"])))
        out.append(("state/estimate", rr.SeriesLines(names=["px", "py", "v", "theta"])))
        return out

    def _log_static(self):
        for ent, arch in self.static("rerun", self._static_archetypes):
            self._rec.log(ent, arch, static=True)

    def _step(self, rec_):
        rr, rec, sc = self._rr, self._rec, self.scenario
        f = self.scene.frames([rec_])[0]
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
                rec.log(f"{base}/margin", self._strips([m["margin"]], MARGIN_RGB, 0.05, 27.0))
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
        if self.stream:
            rec.flush()  # blocks until the file sink has the step: a crash loses at most this step

    # -- column-wise (finished episode)
    def _send(self, entity, rows, columns):
        """`send_columns` of ``columns`` at the steps ``rows`` (indices into the episode; None: all)."""
        rr = self._rr
        if rows is None:
            indexes = self._all_rows
        else:
            rows = np.asarray(rows, dtype=np.int64)
            if not len(rows):
                return
            indexes = [rr.TimeColumn("step", sequence=self._k[rows]),
                       rr.TimeColumn("sim_time", duration=self._t_ns[rows])]
        self._rec.send_columns(entity, indexes=indexes, columns=columns)

    def _n_rows(self, rows):
        return len(self._k) if rows is None else len(rows)

    def _send_strips(self, entity, rows, points, lengths, counts, rgb, radius, order, colors=None, labels=None):
        """LineStrips2D at the steps ``rows``: ``counts[i]`` strips at row ``i``, of ``lengths`` points each,
        taken in order from ``points (P, 2)``."""
        import pyarrow as pa
        from rerun.components import LineStrip2DBatch

        rr, n = self._rr, self._n_rows(rows)
        if not n:
            return
        strip_type = LineStrip2DBatch._ARROW_DATATYPE
        offsets = np.zeros(len(lengths) + 1, dtype=np.int32)
        np.cumsum(lengths, out=offsets[1:])
        values = pa.FixedSizeListArray.from_arrays(
            pa.array(np.asarray(points, dtype=np.float32).reshape(-1)), type=strip_type.value_type)
        strips = pa.ListArray.from_arrays(pa.array(offsets), values, type=strip_type)
        cols = [*rr.LineStrips2D.columns(strips=strips).partition(counts)]
        colors = np.tile(np.array(rgb, dtype=np.uint8), (n, 1)) if colors is None else colors
        cols += rr.LineStrips2D.columns(colors=np.asarray(colors, dtype=np.uint8).reshape(n, 3),
                                        radii=np.full(n, radius, dtype=np.float32),
                                        draw_order=np.full(n, order, dtype=np.float32))
        if labels is not None and any(labels):
            cols += rr.LineStrips2D.columns(labels=[lb for lb in labels if lb]).partition(
                [1 if lb else 0 for lb in labels])
        self._send(entity, rows, cols)

    def _send_stack(self, entity, rows, stack, rgb, radius, order, **kw):
        """One strip ``stack[i] (m, 2)`` per step ``rows[i]``."""
        stack = np.asarray(stack, dtype=float)
        self._send_strips(entity, rows, stack.reshape(-1, 2), np.full(len(stack), stack.shape[1]),
                          np.ones(len(stack), dtype=np.int64), rgb, radius, order, **kw)

    def _send_groups(self, entity, rows, groups, rgb, radius, order):
        """The strips of ``groups[i]`` (a list of (m, 2) arrays, or one (s, m, 2) array) at step ``rows[i]``."""
        pts, lengths, counts = [], [], []
        for g in groups:
            if isinstance(g, np.ndarray) and g.ndim == 3:
                pts.append(g.reshape(-1, 2))
                lengths.append(np.full(len(g), g.shape[1], dtype=np.int64))
            else:
                g = [np.asarray(a, dtype=float).reshape(-1, 2) for a in g]
                pts += g
                lengths.append(np.array([len(a) for a in g], dtype=np.int64))
            counts.append(len(g))
        self._send_strips(entity, rows, np.concatenate(pts) if pts else np.zeros((0, 2)),
                          np.concatenate(lengths) if lengths else np.zeros(0, np.int64), counts, rgb, radius, order)

    def _send_scalars(self, entity, rows, values):
        """Scalars at the steps ``rows``: ``values (n,)`` one per step, ``(n, w)`` or a list of 1-D arrays."""
        if not self._n_rows(rows):
            return
        try:
            v = np.asarray(values, dtype=float)
        except ValueError:   # rows of different lengths
            v = None
        if v is not None and v.ndim == 1:
            cols = self._rr.Scalars.columns(scalars=v)
        elif v is not None and v.ndim == 2:
            cols = self._rr.Scalars.columns(scalars=v.reshape(-1)).partition(np.full(len(v), v.shape[1]))
        else:
            vals = [np.asarray(x, dtype=float).reshape(-1) for x in values]
            cols = self._rr.Scalars.columns(scalars=np.concatenate(vals)).partition([len(x) for x in vals])
        self._send(entity, rows, cols)

    def _send_margins(self, steps):
        """``metrics/margin/<name>``: the state margins (named like `step` does) and the control margins."""
        for attr, names_of in (("state_margins", self._names), ("control_margins", lambda n: self.control_names)):
            vals = [np.asarray(getattr(s, attr), dtype=float).reshape(-1) for s in steps]
            if len({len(v) for v in vals}) == 1:   # the usual case: the same constraints at every step
                m = np.array(vals)
                for j, name in enumerate(names_of(m.shape[1])[:m.shape[1]]):
                    self._send_scalars(f"metrics/margin/{name}", None, m[:, j])
                continue
            series = {}
            for i, v in enumerate(vals):
                for name, x in zip(names_of(len(v)), v):
                    series.setdefault(name, ([], []))
                    series[name][0].append(i)
                    series[name][1].append(x)
            for name, (rows, xs) in series.items():
                self._send_scalars(f"metrics/margin/{name}", rows, np.array(xs))

    def _write_episode(self, steps):
        rr, sc, n = self._rr, self.scenario, len(steps)
        if not n:
            return
        frames = self.scene.frames(steps)
        self._k = np.array([int(s.k) for s in steps], dtype=np.int64)
        # sim_time in whole nanoseconds, rounded like `set_time` does (a float duration would be truncated)
        self._t_ns = np.array([round(float(s.t) * 1e9) for s in steps], dtype=np.int64).astype("timedelta64[ns]")
        self._all_rows = [rr.TimeColumn("step", sequence=self._k), rr.TimeColumn("sim_time", duration=self._t_ns)]
        x = np.array([np.asarray(s.true_state, float) for s in steps])
        coll = [bool(s.collision) for s in steps]

        def closed_stack(key):
            b = np.array([f[key] for f in frames])
            return np.concatenate([b, b[:, :1]], axis=1)

        self._send_stack("world/ego/true", None, closed_stack("ego_true"), EGO_TRUE_RGB, 0.08, 30.0,
                         colors=[COLLISION_RGB if c else EGO_TRUE_RGB for c in coll],
                         labels=["collision" if c else None for c in coll])
        trail0 = len(self._trail)
        self._trail += list(x[:, :2].copy())
        ends = np.arange(trail0 + 1, trail0 + n + 1)
        self._send_strips("world/ego/trail", None, np.array(self._trail)[np.concatenate([np.arange(e) for e in ends])],
                          ends, np.ones(n, dtype=np.int64), TRAIL_RGB, 0.04, 25.0)
        self._send_stack("world/ego/estimate", None, closed_stack("ego_est"), EGO_EST_RGB, 0.05, 31.0)
        self._send_stack("world/ego/estimate/ellipse", None, np.array([f["ego_est_ellipse"] for f in frames]),
                         EGO_EST_RGB, 0.04, 31.0)
        planned = [i for i, f in enumerate(frames) if f["plan"] is not None]
        self._send_groups("world/plan", planned, [[frames[i]["plan"]] for i in planned], PLAN_RGB, 0.05, 20.0)
        self._send_groups("world/plan/ellipses", planned, [frames[i]["plan_ellipses"] for i in planned],
                          PLAN_ELLIPSE_RGB, 0.03, 19.0)
        unplanned = [i for i, f in enumerate(frames) if f["plan"] is None]
        self._send("world/plan", unplanned, rr.Clear.columns(is_recursive=[True] * len(unplanned)))
        for j in range(len(sc.moving_obstacles)):
            base = f"world/moving/{j}"
            ms = [f["moving"][j] for f in frames]
            rows = [i for i, m in enumerate(ms) if m["footprint"] is not None]
            self._send_groups(base, rows, [[closed(ms[i]["footprint"])] for i in rows], MOVING_RGB, 0.08, 28.0)
            self._send_groups(f"{base}/margin", rows, [[ms[i]["margin"]] for i in rows], MARGIN_RGB, 0.05, 27.0)
            rows = [i for i, m in enumerate(ms) if m["mean"] is not None]
            self._send_groups(f"{base}/prediction", rows, [[ms[i]["mean"]] for i in rows], MOVING_PRED_RGB,
                              0.04, 21.0)
            self._send_groups(f"{base}/ellipses", rows, [ms[i]["ellipses"] for i in rows], MOVING_PRED_RGB,
                              0.03, 21.0)
        # time series
        self._send_scalars("metrics/speed", None, x[:, 2])
        self._send_scalars("metrics/curvature", None, [np.asarray(s.applied, float)[1] for s in steps])
        self._send_scalars("metrics/curvature_max", None, np.full(n, float(sc.curvature_bounds[1])))
        self._send_scalars("metrics/curvature_min", None, np.full(n, float(sc.curvature_bounds[0])))
        self._send_margins(steps)
        self._send_scalars("metrics/solve_ms", None, [float(s.solve_ms) for s in steps])
        self._send_scalars("metrics/nees", None, [float(s.nees) for s in steps])
        self._send_scalars("state/true", None, x)
        self._send_scalars("state/estimate", None, [np.asarray(s.estimate, float) for s in steps])
        self._send_scalars("state/cov", None, [np.asarray(s.cov, float).reshape(-1) for s in steps])
        self._send("planner/status", None, rr.TextLog.columns(
            text=[f"{s.status} outer={int(s.outer_iterations)} inner={int(s.inner_iterations)} "
                  f"fallback={bool(s.fallback)}" for s in steps],
            level=["WARN" if (s.fallback or s.collision) else "INFO" for s in steps]))

    def _finish(self):
        self._rec.flush()
        self._rec.disconnect()  # finishes the sink (footer)
        self._rec = None
        cleanup_orphaned_streams()
        if not self.stream:
            self._write_part(self._memory.read(flush=False) or b"")
            self._memory = None
        elif self.compact:
            self._compact()

    def _compact(self):
        """Rewrite ``.part`` with merged chunks (one chunk per entity and step otherwise).

        Flushing every step leaves ~one chunk per entity and step; such a file is ~10x larger and
        the headless viewer, which screenshots a fixed number of frames after start, may not have
        ingested it by then.  The rewritten file holds the same rows, properties and blueprint.
        """
        part = self._file.part
        tmp = part.with_name(part.name + ".compact")
        try:
            copy_recording(part, tmp, self.view_bounds)
            os.replace(tmp, part)
        except Exception as exc:  # keep the uncompacted (complete) recording
            warnings.warn(f"rerun recording {self.path.name} left uncompacted: {exc}", RuntimeWarning)
            tmp.unlink(missing_ok=True)

    def _release(self):
        """Disconnect the stream and drop the recording.  The in-memory sink's bytes are read first:
        rerun-sdk 0.41 logs "WARN re_sdk::binary_stream_sink: Dropping data in BinaryStreamStorage"
        (with colour codes, on stderr) when a `BinaryStream` holding unread data is freed, as an
        episode interrupted while it was written (Ctrl-C in a campaign) would leave it."""
        if getattr(self, "_rec", None) is not None:
            try:
                self._rec.disconnect()
            except Exception:
                pass
            self._rec = None
            cleanup_orphaned_streams()
        if getattr(self, "_memory", None) is not None:
            try:
                self._memory.read(flush=False)   # discarded: the recording is abandoned
            except Exception:
                pass
        self._memory = None
