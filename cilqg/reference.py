"""Paths parametrized by arclength: the ego reference and the mean paths of moving obstacles."""
from dataclasses import dataclass

import numpy as np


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
        object.__setattr__(self, "_heading", np.unwrap(np.arctan2(seg[:, 1], seg[:, 0])))

    @property
    def length(self):
        return float(self._s[-1])

    def sample(self, s):
        """Positions ``(len(s), 2)`` and headings at arclengths ``s`` (beyond the ends: straight on)."""
        s = np.atleast_1d(np.asarray(s, dtype=float))
        i = np.clip(np.searchsorted(self._s, s, side="right") - 1, 0, len(self._s) - 2)
        h = self._heading[i]
        ds = s - self._s[i]
        pos = self.points[i] + ds[:, None] * np.column_stack([np.cos(h), np.sin(h)])
        return pos, h

    def project(self, p):
        """Arclength of the point of the path closest to ``p`` (the ends extended)."""
        a, b = self.points[:-1], self.points[1:]
        ab = b - a
        L2 = np.maximum(np.sum(ab * ab, axis=1), 1e-300)
        t = np.sum((np.asarray(p, dtype=float)[None, :] - a) * ab, axis=1) / L2
        lo = np.where(np.arange(len(t)) == 0, -np.inf, 0.0)
        hi = np.where(np.arange(len(t)) == len(t) - 1, np.inf, 1.0)
        t = np.clip(t, lo, hi)
        closest = a + t[:, None] * ab
        d = np.sum((closest - p) ** 2, axis=1)
        j = int(np.argmin(d))
        return float(self._s[j] + t[j] * np.sqrt(L2[j]))


def arc_points(center, radius, start_angle, end_angle, spacing=0.5):
    """Polyline of a circular arc (angles in radians, counter-clockwise when end > start)."""
    n = max(2, int(np.ceil(abs(end_angle - start_angle) * radius / spacing)) + 1)
    ang = np.linspace(start_angle, end_angle, n)
    return np.column_stack([center[0] + radius * np.cos(ang), center[1] + radius * np.sin(ang)])
