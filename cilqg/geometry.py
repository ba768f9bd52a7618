"""Obstacle geometry: signed distance to convex polygons (Sec. IV-B-1) and footprints.

Polygons are stored padded: ``verts[i, :nv[i]]`` are the counter-clockwise vertices of obstacle
``i``.  The signed distance ``phi`` is positive outside, negative inside, and its gradient is the
unit vector from the closest boundary point to the query point (outside) or the outward normal of
the closest edge (inside).  Because ``phi`` is convex outside a convex polygon, its linearization
``phi(x_bar) + grad phi (x - x_bar)`` under-estimates it: the half space of the convex feasible set
lies entirely outside the obstacle.
"""
import numpy as np

from .jit import njit


@njit(inline='always')
def polygon_distance(px, py, verts, nv):
    """``(phi, dphi/dpx, dphi/dpy)``: signed distance from ``(px, py)`` to the convex CCW polygon
    ``verts[:nv]`` and its gradient.

    A distance is only taken (``sqrt``) for an edge whose squared distance beats the best so far:
    ``sqrt`` is monotonic, so the others could not have won the comparison ``dist < best``.
    """
    best, best2 = np.inf, np.inf
    inside = True
    max_sep = -np.inf
    nx_in, ny_in = 0.0, 0.0
    gx, gy = 0.0, 0.0
    for i in range(nv):
        ax, ay = verts[i, 0], verts[i, 1]
        j = i + 1 if i + 1 < nv else 0
        bx, by = verts[j, 0], verts[j, 1]
        ex, ey = bx - ax, by - ay
        elen = np.sqrt(ex * ex + ey * ey)
        nx, ny = ey / elen, -ex / elen  # outward normal of a CCW polygon
        sep = nx * (px - ax) + ny * (py - ay)
        if sep > 0.0:
            inside = False
        if sep > max_sep:
            max_sep = sep
            nx_in, ny_in = nx, ny
        t = ((px - ax) * ex + (py - ay) * ey) / (elen * elen)
        t = min(1.0, max(0.0, t))
        cx, cy = ax + t * ex, ay + t * ey
        dx, dy = px - cx, py - cy
        d2 = dx * dx + dy * dy
        if d2 >= best2:
            continue
        dist = np.sqrt(d2)
        if dist < best:
            best, best2 = dist, d2
            if dist > 1e-12:
                gx, gy = dx / dist, dy / dist
            else:
                gx, gy = nx, ny
    if inside:
        return max_sep, nx_in, ny_in
    return best, gx, gy


@njit
def polygon_signed_distance(px, py, verts, nv, grad):
    """Signed distance from ``(px, py)`` to the convex CCW polygon ``verts[:nv]``; ``grad`` gets its gradient."""
    phi, grad[0], grad[1] = polygon_distance(px, py, verts, nv)
    return phi


@njit
def _distances(points, verts, phi, grad):
    for v in range(points.shape[0]):
        phi[v], grad[v, 0], grad[v, 1] = polygon_distance(points[v, 0], points[v, 1], verts, verts.shape[0])


def signed_distances(points, polygon):
    """`signed_distance` of many ``points (n, 2)`` to one polygon ``(V, 2)``: ``phi (n,)``, ``grad (n, 2)``."""
    points = np.ascontiguousarray(np.reshape(points, (-1, 2)), dtype=float)
    phi, grad = np.empty(len(points)), np.empty((len(points), 2))
    _distances(points, np.ascontiguousarray(polygon, dtype=float), phi, grad)
    return phi, grad


def signed_distance(point, polygon):
    """numpy-facing signed distance and gradient for one polygon ``(V, 2)``."""
    verts = np.ascontiguousarray(polygon, dtype=float)
    grad = np.empty(2)
    d = polygon_signed_distance(float(point[0]), float(point[1]), verts, verts.shape[0], grad)
    return d, grad


def oriented_boxes(cx, cy, heading, length, width):
    """CCW corners ``(n, 4, 2)`` of ``n`` ``length x width`` boxes centred at ``(cx[i], cy[i])`` with
    ``heading[i]`` (arrays of ``n``, or scalars broadcast against them)."""
    cx, cy, heading = (np.asarray(a, dtype=float).reshape(-1, 1) for a in (cx, cy, heading))
    c, s = np.cos(heading), np.sin(heading)
    hl, hw = 0.5 * length, 0.5 * width
    lx, ly = np.array([[hl, hl, -hl, -hl]]), np.array([[-hw, hw, hw, -hw]])
    return np.stack([cx + c * lx - s * ly, cy + s * lx + c * ly], axis=-1)


def oriented_box(cx, cy, heading, length, width):
    """CCW corners ``(4, 2)`` of a ``length x width`` box centred at ``(cx, cy)`` with ``heading``."""
    return oriented_boxes(cx, cy, heading, length, width)[0]


def polygons_overlap(P, Q):
    """Separating-axis test for two convex polygons ``(n, 2)``, ``(m, 2)``: True if they intersect."""
    for poly in (P, Q):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.column_stack([edges[:, 1], -edges[:, 0]])
        pa, pb = P @ normals.T, Q @ normals.T
        if np.any(pa.max(axis=0) < pb.min(axis=0)) or np.any(pb.max(axis=0) < pa.min(axis=0)):
            return False
    return True


def polygon_area(poly):
    """Signed area (positive for counter-clockwise vertices)."""
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def is_convex_ccw(poly, tol=1e-12):
    """True if ``poly`` is a strictly convex, counter-clockwise, non-degenerate polygon: every turn a
    left turn, and the turns adding up to one revolution (a star or a polygon listed twice turns
    left at every vertex too, twice round)."""
    if poly.shape[0] < 3 or polygon_area(poly) <= tol:
        return False
    e1 = np.roll(poly, -1, axis=0) - poly
    e2 = np.roll(e1, -1, axis=0)
    cross = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    turns = np.arctan2(cross, np.sum(e1 * e2, axis=1))   # exterior angle at each vertex
    return bool(np.all(cross > tol)) and abs(float(turns.sum()) - 2.0 * np.pi) < 1e-6


def confidence_radius2(p):
    """Squared Mahalanobis radius of the p-region of a 2-D Gaussian, ``chi2_2^-1(p)`` (notes N12)."""
    from scipy.stats import chi2
    return float(chi2.ppf(p, 2))


def grown_polygon(vertices, margin, max_step=np.pi / 24):
    """Boundary ``(n, 2)`` of a convex CCW polygon grown by a disc of radius ``margin`` (Minkowski sum):
    the edge of an obstacle's safety margin."""
    verts = np.asarray(vertices, dtype=float)
    if margin <= 0:
        return verts.copy()
    nv = len(verts)
    out = []
    for i in range(nv):
        e_in, e_out = verts[i] - verts[i - 1], verts[(i + 1) % nv] - verts[i]
        a0 = np.arctan2(-e_in[0], e_in[1])    # outward normal (ey, -ex) of a CCW edge
        a1 = np.arctan2(-e_out[0], e_out[1])
        da = (a1 - a0) % (2 * np.pi)
        ang = a0 + np.linspace(0.0, da, max(2, int(np.ceil(da / max_step)) + 1))
        out.append(verts[i] + margin * np.column_stack([np.cos(ang), np.sin(ang)]))
    return np.vstack(out)


_CIRCLES = {}   # n -> the unit circle (2, n+1) `ellipse_boundaries` scales


def ellipse_boundaries(means, covs, radius2, n=48):
    """Boundaries ``(m, n+1, 2)`` of the ``m`` ellipses ``{x: (x-mean)^T cov^-1 (x-mean) = radius2}``
    (closed polylines) of stacks ``means (m, 2)`` and ``covs (m, 2, 2)``, in one batched
    eigendecomposition.  A covariance with a non-finite entry gives NaN points."""
    means = np.asarray(means, dtype=float).reshape(-1, 2)
    covs = np.asarray(covs, dtype=float).reshape(-1, 2, 2)
    out = np.full((len(means), n + 1, 2), np.nan)
    ok = np.all(np.isfinite(covs), axis=(1, 2))
    if not ok.any():
        return out
    circle = _CIRCLES.get(n)
    if circle is None:
        ang = np.linspace(0.0, 2 * np.pi, n + 1)
        circle = _CIRCLES[n] = np.stack([np.cos(ang), np.sin(ang)])
    c = covs[ok]
    vals, vecs = np.linalg.eigh(0.5 * (c + c.transpose(0, 2, 1)))
    pts = vecs @ (np.sqrt(radius2 * np.clip(vals, 0.0, None))[:, :, None] * circle)
    out[ok] = pts.transpose(0, 2, 1) + means[ok][:, None, :]
    return out


def ellipse_points(mean, cov, radius2, n=48):
    """Boundary ``(n+1, 2)`` of ``{x: (x-mean)^T cov^-1 (x-mean) = radius2}`` (closed polyline; the
    first two entries of ``mean`` and the 2x2 ``cov``)."""
    return ellipse_boundaries(np.asarray(mean, dtype=float)[:2], cov, radius2, n)[0]
