"""One moment of a Rerun recording: the time cursor at a step, the scene framed on the vehicle and
the constraint it violated (for the picture of a worst episode, or of an episode's first violation).

Everything is read from the ``.rrd`` itself (no scenario needed): the true ego footprint at the
step (``world/ego/true``), the safety margins of the static obstacles (``world/obstacles/margins``,
one strip per obstacle in the scenario's order, so ``obstacle<i>`` is strip ``i``), the moving
obstacles' footprints and predicted paths at the step (``world/moving/<j>``, ``.../prediction``)
and the margins of every step (``metrics/margin/<name>``: `margin_series`, `first_violation`).
`focused_copy` writes the recording again with a default blueprint that holds the cursor at the
step, shows those bounds and fixes the margins plot's y range to show the largest margin above
its zero line (`margin_range`; `montecarlo.recording.rerun_blueprint`).
"""
import re
from typing import NamedTuple

import numpy as np

from cilqg.problem import CONTROL_CONSTRAINT_NAMES

from .rerun_blueprint import copy_recording
from .scene import padded_bounds

__all__ = ["focus_bounds", "focused_copy", "margin_series", "first_violation", "margin_range", "Violation",
           "MARGIN_DEPTH", "MARGIN_HEADROOM"]

_STRIPS = "LineStrips2D:strips"
_SCALARS = "Scalars:scalars"
_MARGIN = "/metrics/margin/"
#: The margins plot of a picture reaches at least this far below its top (the largest margin, or 0),
#: and four times the largest margin's size when that is more, so a few centimetres stand out.
MARGIN_DEPTH = 0.1
#: Space above the top, as a share of the plot's depth.
MARGIN_HEADROOM = 0.15


def _strips_at(rrd_path, entities, step):
    """``{entity: [strip (m, 2), ...]}``: the strips of each of ``entities`` as of ``step`` (the latest
    row at or before it; static data for static entities)."""
    from rerun.chunk import RrdReader

    best = {}   # entity -> (row step, strips); static rows rank above every step
    for chunk in RrdReader(rrd_path).stream():
        ent = chunk.entity_path
        if ent not in entities:
            continue
        rb = chunk.to_record_batch()
        if _STRIPS not in rb.schema.names:
            continue
        strips = rb.column(_STRIPS).to_pylist()
        ranks = [float("inf")] * len(strips) if chunk.is_static else rb.column("step").to_pylist()
        for k, value in zip(ranks, strips):
            if value is not None and (chunk.is_static or k <= step) and (ent not in best or k >= best[ent][0]):
                best[ent] = (k, value)
    return {ent: [np.asarray(s, dtype=float).reshape(-1, 2) for s in v] for ent, (_, v) in best.items()}


def focus_bounds(rrd_path, step, constraint=None):
    """Visual bounds ``(x_range, y_range)`` framing, at ``step`` of the recording, the true ego
    footprint and the geometry of ``constraint``: ``"obstacle<i>"`` that obstacle's safety margin,
    ``"moving<j>"`` that obstacle's footprint and safety margin at the step (its predicted path in a
    recording made before the margin was drawn); any other name (the
    speed bound, a control bound) or None: the ego alone.  Padded by a vehicle length (at least).
    Raises ``LookupError`` when the recording holds no ego pose up to ``step``."""
    name = constraint or ""
    m = re.fullmatch(r"(obstacle|moving)(\d+)", name)
    wanted = {"/world/ego/true"}
    if m and m.group(1) == "obstacle":
        wanted.add("/world/obstacles/margins")
    elif m:
        base = f"/world/moving/{m.group(2)}"
        wanted |= {base, f"{base}/margin", f"{base}/prediction"}
    found = _strips_at(rrd_path, wanted, int(step))
    ego = found.get("/world/ego/true")
    if not ego:
        raise LookupError(f"{rrd_path}: no ego pose at or before step {step}")
    pts = list(ego)
    if m and m.group(1) == "obstacle":
        margins = found.get("/world/obstacles/margins", [])
        if int(m.group(2)) < len(margins):
            pts.append(margins[int(m.group(2))])
    elif m:
        base = f"/world/moving/{m.group(2)}"
        pts += found.get(base, []) + (found.get(f"{base}/margin") or found.get(f"{base}/prediction", []))
    box = ego[0]
    length = float(np.max(np.linalg.norm(np.diff(box, axis=0), axis=1))) if len(box) > 1 else 1.0
    return padded_bounds(pts, max(length, 1.0), 0.1)


def margin_series(rrd_path):
    """``{name: (steps (n,), values (n,))}``: every margin of the recording (``metrics/margin/<name>``,
    the state constraints' and the control bounds'), in step order."""
    from rerun.chunk import RrdReader

    rows = {}
    for chunk in RrdReader(rrd_path).stream():
        ent = chunk.entity_path
        if not ent.startswith(_MARGIN) or chunk.is_static:
            continue
        rb = chunk.to_record_batch()
        if _SCALARS not in rb.schema.names:
            continue
        got = rows.setdefault(ent[len(_MARGIN):], [])
        for k, v in zip(rb.column("step").to_pylist(), rb.column(_SCALARS).to_pylist()):
            if k is not None and v:
                got.append((int(k), float(v[0])))
    out = {}
    for name, pairs in rows.items():
        pairs.sort()
        out[name] = (np.array([k for k, _ in pairs], dtype=np.int64), np.array([v for _, v in pairs], dtype=float))
    return out


class Violation(NamedTuple):
    """A violated state constraint at a step of a recording."""

    step: int
    constraint: str
    margin: float


def first_violation(rrd_path, series=None):
    """The recording's first `Violation`: the earliest step at which a state constraint's margin (an
    obstacle's, not a control bound's) is above 0, and the largest such margin there; None if none is.
    ``series``: `margin_series` of the recording, when already read."""
    series = margin_series(rrd_path) if series is None else series
    best = None
    for name, (steps, values) in series.items():
        if name in CONTROL_CONSTRAINT_NAMES:
            continue
        hit = np.nonzero(values > 0.0)[0]
        if len(hit):
            cand = (int(steps[hit[0]]), -float(values[hit[0]]), name)
            best = cand if best is None or cand < best else best
    return None if best is None else Violation(best[0], best[2], -best[1])


def margin_range(series):
    """``(low, high)`` of a picture's margins plot for ``series`` (`margin_series`): from its top, the
    largest margin or 0 if that is higher, down `MARGIN_DEPTH` (or four times the largest margin's
    size, if more; never below the lowest margin), and up `MARGIN_HEADROOM` of that depth; None
    without a finite margin."""
    values = np.concatenate([v for _, v in series.values()]) if series else np.zeros(0)
    values = values[np.isfinite(values)]
    if not values.size:
        return None
    top = max(float(values.max()), 0.0)
    low = max(float(values.min()), top - max(MARGIN_DEPTH, 4.0 * abs(float(values.max()))))
    if top - low < 1e-9:
        low = top - MARGIN_DEPTH
    return low, top + MARGIN_HEADROOM * (top - low)


def focused_copy(rrd_path, dst, step, constraint=None, bounds=None):
    """Write ``rrd_path`` to ``dst`` with a default blueprint that holds the time cursor at ``step``,
    frames ``bounds`` ``(x_range, y_range)`` (default: `focus_bounds` of ``constraint``) and shows the
    margins over `margin_range`; returns ``dst``."""
    if bounds is None:
        bounds = focus_bounds(rrd_path, step, constraint)
    copy_recording(rrd_path, dst, bounds, step=int(step), margins=margin_range(margin_series(rrd_path)))
    return dst
