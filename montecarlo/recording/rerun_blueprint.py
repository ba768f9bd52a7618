"""The Rerun blueprint of an episode recording, and the sinks that carry it as their default.

`rerun_blueprint`: the scene on the left (y up, fixed visual bounds), the metrics on the right (the
margins plot twice as tall as the others, `ROW_SHARES`, so that its legend of every margin fits),
the time panel collapsed.  Without ``step`` the time cursor follows the latest step; with ``step``
it stays at that step: the time panel plays in a loop over the one-step selection ``[step, step]``
at a frame rate high enough to reach it on the first frame (the 0.41 blueprint has no time-cursor
field, and a paused panel starts at the first step).  ``margins`` fixes the margins plot's y range
(a picture of a violation: the viewer's own fit ends the axis at the data's top, where a
violation of a few centimetres is not seen).

The blueprint is written as the *default* blueprint of the sink (first in the file), never sent a
second time: with rerun 0.41 a second, activated blueprint left the headless viewer drawing no
temporal data at all.  `copy_recording` rewrites a recording with another default blueprint
(merged chunks; a focused copy for a screenshot).  rerun is imported inside the functions.
"""
import contextlib
import functools

__all__ = ["rerun_blueprint", "save_with_blueprint", "stream_with_blueprint", "copy_recording",
           "cleanup_orphaned_streams", "FOCUS_FPS"]

# frames per step when the cursor is held at one step: any jump beyond the one-step loop lands back
# on it, so the first frame already shows that step
FOCUS_FPS = 1e6
#: The scene and the plots side by side, in these shares of the width (the scene on the left).
COLUMN_SHARES = (3, 2)
#: The heights of the plots: speed, curvature, margins (a legend of six or more entries), solve time.
ROW_SHARES = (1, 1, 2, 1)


def _visual_bounds(x_range, y_range):
    import rerun.blueprint as rrb

    # the scene view sits at "/" and `world` carries a y-mirror (2-D views draw y downwards), so its
    # bounds are given in the mirrored frame
    return rrb.VisualBounds2D(x_range=x_range, y_range=[-y_range[1], -y_range[0]])


def _time_panel(step):
    import rerun.blueprint as rrb

    if step is None:
        return rrb.TimePanel(state="collapsed", timeline="step", play_state="following")
    from rerun.encodings import AbsoluteTimeRange

    return rrb.TimePanel(state="collapsed", timeline="step", play_state="playing", loop_mode="selection",
                         time_selection=AbsoluteTimeRange(int(step), int(step)), fps=FOCUS_FPS)


def rerun_blueprint(x_range, y_range, step=None, margins=None):
    """Scene on the left (y up, bounds ``x_range``, ``y_range``), metrics on the right, the time
    cursor at the latest step (``step=None``) or held at ``step``; the margins plot's y range
    ``margins`` ``(low, high)`` (None: fitted by the viewer)."""
    import rerun.blueprint as rrb

    scene = rrb.Spatial2DView(name="scene", origin="/", contents=["world/**"],
                              visual_bounds=_visual_bounds(x_range, y_range))
    metrics = rrb.Vertical(
        rrb.TimeSeriesView(name="speed [m/s]", origin="metrics", contents=["metrics/speed"]),
        rrb.TimeSeriesView(name="curvature [1/m]", origin="metrics",
                           contents=["metrics/curvature", "metrics/curvature_max", "metrics/curvature_min"]),
        rrb.TimeSeriesView(name="margins (> 0: violated)", origin="metrics", contents=["metrics/margin/**"],
                           axis_y=None if margins is None else rrb.ScalarAxis(range=[float(v) for v in margins])),
        rrb.TimeSeriesView(name="solve [ms]", origin="metrics", contents=["metrics/solve_ms"]),
        row_shares=list(ROW_SHARES), name="metrics")
    return rrb.Blueprint(
        rrb.Horizontal(scene, metrics, column_shares=list(COLUMN_SHARES)),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        _time_panel(step),
    )


def cleanup_orphaned_streams():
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


class _LogCapture:
    """Stands in for a stream: keeps the ``log`` calls made on it."""

    def __init__(self):
        self.calls = []

    def log(self, *args, **kwargs):
        self.calls.append((args, kwargs))


@functools.lru_cache(maxsize=1)
def _blueprint_calls():
    """The ``log`` calls that write `rerun_blueprint` (built once per process), and the index of the
    one that logs the scene view's bounds (the only part that differs between episodes)."""
    from rerun.blueprint.archetypes import VisualBounds2D

    cap = _LogCapture()
    rerun_blueprint([0.0, 1.0], [0.0, 1.0]).to_blueprint()._log_to_stream(cap)
    (i,) = [i for i, (args, _) in enumerate(cap.calls) if len(args) == 2 and isinstance(args[1], VisualBounds2D)]
    return tuple(cap.calls), i


def _log_blueprint(stream, x_range, y_range, step=None, margins=None):
    """``rerun_blueprint(x_range, y_range, step, margins)`` logged to ``stream`` (the episode blueprint
    by replaying the cached calls)."""
    try:
        if step is not None or margins is not None:
            raise LookupError("only the episode blueprint is cached")
        calls, i_bounds = _blueprint_calls()
    except Exception:   # a focused blueprint, or unexpected SDK internals: build it the ordinary way
        rerun_blueprint(x_range, y_range, step, margins).to_blueprint()._log_to_stream(stream)
        return
    for i, (args, kwargs) in enumerate(calls):
        if i == i_bounds:
            args = (args[0], _visual_bounds(x_range, y_range))
        stream.log(*args, **kwargs)


@contextlib.contextmanager
def _blueprint_storage(application_id, bounds, step, margins=None):
    """The blueprint's in-memory storage, for a sink's ``default_blueprint``; None if the SDK
    internals differ (then the caller uses the public API).

    The public calls build the blueprint in a temporary stream that rerun-sdk 0.41 never frees (two
    threads per call); here that stream is in hand, and closed when the block ends.
    """
    try:
        import rerun_bindings as bindings
        from rerun.recording_stream import RecordingStream

        bp_stream = RecordingStream._from_native(bindings.new_blueprint(
            application_id=application_id, make_default=False, make_thread_default=False, default_enabled=True))
    except Exception:
        yield None
        return
    try:
        bp_stream.set_time("blueprint", sequence=0)
        _log_blueprint(bp_stream, *bounds, step=step, margins=margins)
        yield bp_stream.memory_recording().storage
    finally:
        bp_stream.disconnect()


def save_with_blueprint(rec, path, bounds, step=None, margins=None):
    """``rec.save(path, default_blueprint=rerun_blueprint(*bounds, step, margins))``: ``rec`` streams
    to the file ``path`` (written by the SDK's own thread)."""
    import rerun_bindings as bindings

    with _blueprint_storage(_application_id(rec), bounds, step, margins) as storage:
        if storage is None:
            rec.save(path, default_blueprint=rerun_blueprint(*bounds, step, margins))
            return
        bindings.save(path=str(path), default_blueprint=storage, recording=rec.to_native(), write_footer=True)


def stream_with_blueprint(rec, bounds):
    """``rec`` streams into memory with ``rerun_blueprint(*bounds)`` as its default blueprint; returns
    the `rerun.BinaryStream` (its ``read()`` gives the ``.rrd`` bytes, ending with the footer once
    ``rec`` is disconnected).  The SDK writes nothing to disk."""
    import rerun_bindings as bindings
    from rerun.recording_stream import BinaryStream

    stream = rec.binary_stream()
    with _blueprint_storage(_application_id(rec), bounds, None) as storage:
        if storage is None:
            rec.set_sinks(stream, default_blueprint=rerun_blueprint(*bounds))
        else:
            bindings.set_sinks([BinaryStream(stream.storage)], default_blueprint=storage, recording=rec.to_native())
    return stream


def _application_id(rec):
    from rerun.recording_stream import get_application_id

    return get_application_id(recording=rec) or "cilqg"


def copy_recording(src, dst, bounds, step=None, margins=None):
    """Write the recording of the ``.rrd`` file ``src`` to ``dst`` with ``rerun_blueprint(*bounds,
    step, margins)`` as its default blueprint: the same rows and properties, chunks merged.
    Raises on failure (``dst`` may then be incomplete; the caller owns it)."""
    import rerun as rr
    from rerun.chunk import OptimizationProfile, RrdReader

    reader = RrdReader(src)
    (entry,) = reader.recordings()
    store = reader.stream().collect(optimize=OptimizationProfile.LIVE)
    rec = rr.RecordingStream(entry.application_id, recording_id=entry.recording_id, send_properties=False)
    try:
        rec.set_log_time_enabled(False)
        rec.set_log_tick_enabled(False)
        save_with_blueprint(rec, dst, bounds, step, margins)
        rec.send_chunks(store)
        rec.flush()
    finally:
        rec.disconnect()
        del rec, store
        cleanup_orphaned_streams()
