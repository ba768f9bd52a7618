"""Per-episode recordings of a closed-loop run: Foxglove MCAP and Rerun ``.rrd`` (the public entry point).

`record_episode` writes both formats from a finished `EpisodeResult` (for runs that decide to log
an episode only after it ended, e.g. "only violating episodes").  It uses ``write_episode``: the
whole episode at once, column-wise (Rerun: one `rerun.send_columns` chunk per entity; MCAP: the
points of all steps encoded in one go), built in memory and written once to ``<path>.part``,
renamed when complete; any failure removes the ``.part``.  The content is the same as with one
``step`` per record (the streaming interface of `McapRecorder` and `RerunRecorder`, see
`montecarlo.recording.base`).

A signal that arrives while an episode is recorded is handled when `record_episode` returns
(`cilqg.interrupts.critical`): the Rerun SDK runs Python code in its finalizer
(``RecordingStream.__del__``, when a recorder lets its stream go), and a Ctrl-C raised there was
ignored (a traceback on stderr) and lost, and an interrupted campaign went on to its end.

The modules: `scene` (geometry and colours), `protobuf_wire` (the Foxglove scene encoding),
`base` (the recorder protocol), `mcap_recorder`, `rerun_recorder`, `rerun_blueprint`; this one
imports them and none of them imports it.  `focus` (one moment of a recording) serves the viewer.
"""
from pathlib import Path

from cilqg.interrupts import critical

from .base import recording_id
from .mcap_recorder import McapRecorder
from .rerun_blueprint import rerun_blueprint
from .rerun_recorder import RerunRecorder
from .scene import episode_view_points, scene_bounds

__all__ = ["McapRecorder", "RerunRecorder", "RECORDERS", "record_episode", "episode_basename", "episode_dir",
           "recording_id", "episode_view_points", "scene_bounds", "rerun_blueprint"]

RECORDERS = {"mcap": McapRecorder, "rrd": RerunRecorder}


def episode_basename(method, index):
    return f"{method}-{int(index)}"


def episode_dir(dir):
    """The folder of a run folder's recordings: ``DIR/episodes``."""
    return Path(dir) / "episodes"


@critical
def record_episode(dir, scenario, result, formats=("mcap", "rrd"), seed_info=None):
    """Write ``DIR/episodes/<method>-<index>.<fmt>`` for a finished `EpisodeResult`; returns ``{fmt: path}``.

    The whole episode is written at once (`write_episode`: column-wise for Rerun, no per-step
    flush), each file to ``<path>.part`` first and renamed when complete.  A failure (e.g. a full
    disk: `OSError` ENOSPC naming the file) raises after removing that format's ``.part``; the
    formats written before it stay.  A Ctrl-C meanwhile is raised when it returns.
    """
    out = {}
    base = episode_dir(dir) / episode_basename(result.method, result.index)
    seed = dict(seed_info or {})
    for fmt in formats:
        if fmt not in RECORDERS:
            raise ValueError(f"unknown recording format {fmt!r} (known: {', '.join(RECORDERS)})")
        kw = {"view_points": episode_view_points(result), "compact": False} if fmt == "rrd" else {}
        rec = RECORDERS[fmt](base.with_name(base.name + "." + fmt), scenario, result.method, result.index, seed,
                             state_names=[n for n in result.state_names if n != "speed"] or None, stream=False,
                             **kw)
        with rec:
            rec.write_episode(result.steps)
        out[fmt] = rec.path
    return out
