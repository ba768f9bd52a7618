"""Paths parametrized by arclength: the ego reference and the mean paths of moving obstacles."""
from dataclasses import dataclass

import numpy as np

from .jit import njit


@njit
def _project(points, s_cum, px, py):
    """Arclength of the closest point of the polyline to ``(px, py)``; the end segments extend."""
    n = points.shape[0] - 1
    best, best_s = np.inf, 0.0
    for j in range(n):
        ax, ay = points[j, 0], points[j, 1]
        ex, ey = points[j + 1, 0] - ax, points[j + 1, 1] - ay
        L2 = max(ex * ex + ey * ey, 1e-300)
        t = ((px - ax) * ex + (py - ay) * ey) / L2
        if j > 0:
            t = max(t, 0.0)
        if j < n - 1:
            t = min(t, 1.0)
        dx, dy = ax + t * ex - px, ay + t * ey - py
        d = dx * dx + dy * dy
        if d < best:
            best, best_s = d, s_cum[j] + t * np.sqrt(L2)
    return best_s


@njit
def _sample(points, s_cum, heading, direction, s, pos, h):
    """Positions ``pos`` and headings ``h`` at arclengths ``s`` on the polyline; the end segments extend."""
    last = s_cum.shape[0] - 2
    for j in range(s.shape[0]):
        i = min(max(np.searchsorted(s_cum, s[j], side="right") - 1, 0), last)
        ds = s[j] - s_cum[i]
        pos[j, 0] = points[i, 0] + ds * direction[i, 0]
        pos[j, 1] = points[i, 1] + ds * direction[i, 1]
        h[j] = heading[i]


@dataclass(frozen=True)
class Path:
    """A polyline ``points (n, 2)`` with its cumulative arclength; extended straight past both ends."""

    points: np.ndarray

    def __post_init__(self):
        pts = np.asarray(self.points, dtype=float)
        object.__setattr__(self, "points", pts)
        seg = np.diff(pts, axis=0)
        lengths = np.hypot(seg[:, 0], seg[:, 1])
        object.__setattr__(self, "_s", np.concatenate([[0.0], np.cumsum(lengths)]))
        heading = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
        object.__setattr__(self, "_heading", heading)
        object.__setattr__(self, "_direction", np.column_stack([np.cos(heading), np.sin(heading)]))

    @property
    def length(self):
        return float(self._s[-1])

    def sample(self, s):
        """Positions ``(len(s), 2)`` and headings at arclengths ``s`` (beyond the ends: straight on)."""
        s = np.atleast_1d(np.asarray(s, dtype=float))
        pos, h = np.empty((s.shape[0], 2)), np.empty(s.shape[0])
        _sample(self.points, self._s, self._heading, self._direction, s, pos, h)
        return pos, h

    def project(self, p):
        """Arclength of the point of the path closest to ``p`` (the ends extended)."""
        return float(_project(self.points, self._s, float(p[0]), float(p[1])))


def arc_points(center, radius, start_angle, end_angle, spacing=0.5):
    """Polyline of a circular arc (angles in radians, counter-clockwise when end > start)."""
    n = max(2, int(np.ceil(abs(end_angle - start_angle) * radius / spacing)) + 1)
    ang = np.linspace(start_angle, end_angle, n)
    return np.column_stack([center[0] + radius * np.cos(ang), center[1] + radius * np.sin(ang)])
