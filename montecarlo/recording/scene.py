"""The geometry both recorders draw: the scene of a scenario and of each closed-loop step.

Conventions (both formats): frame ``world``; static obstacles dark red with their safety margin
(the polygon's Minkowski sum with a disc of radius ``margin``) light red; the ego footprint at the
true pose (blue, magenta at a collision), the estimated footprint with the p-confidence ellipse of
the position marginal (Mahalanobis radius^2 ``-2 ln(1 - p)``), the plan with predicted ellipses
every few knots, moving obstacles' true footprints with their safety margin (the circle of radius
``margin`` about the true centre, which the ego's position must stay out of) and predicted means
with ellipses.

`scene_bounds` frames a whole episode (the recordings' default view).
"""
import math

import numpy as np

from cilqg.geometry import confidence_radius2, ellipse_boundaries, ellipse_points, grown_polygon, oriented_boxes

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
#: The margins plot's lines: strong, distinct colours for the state constraints (in their order), bluish
#: greys for the control bounds, so that an obstacle's margin is never mistaken for a bound's.  None of
#: them, nor their blends with the dark background, is a colour of the scene (`scene_share` counts those).
STATE_MARGIN_RGBS = ((160, 90, 250), (0, 200, 210), (235, 225, 40), (170, 240, 40), (90, 200, 255), (255, 110, 180))
CONTROL_MARGIN_RGBS = ((150, 150, 190), (110, 110, 150), (175, 175, 235), (90, 90, 125))
_EYE2 = np.eye(2)   # a circle's covariance, for `ellipse_points`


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


class Scene:
    """The geometry both recorders draw, computed once per scenario and once per step (or, for a
    finished episode, for all steps at once: `frames`)."""

    def __init__(self, scenario, ellipse_every=4, ellipse_points_n=24):
        self.scenario = scenario
        self.r2 = confidence_radius2(scenario.p)
        self.ellipse_every = ellipse_every
        self.n_ell = ellipse_points_n
        self.obstacles = [np.asarray(o.vertices, dtype=float) for o in scenario.obstacles]
        self.margins = [grown_polygon(o.vertices, o.margin) for o in scenario.obstacles]
        self.reference = np.asarray(scenario.reference.points, dtype=float)
        self.moving_paths = [np.asarray(ob.path.points, dtype=float) for ob in scenario.moving_obstacles]
        self.cache = {}   # per-format static content, built on first use (`RecorderBase.static`)
        self._last = None  # (key, the objects it refers to, frames) of the last `frames` call

    def ellipse(self, mean, cov):
        return ellipse_boundaries(np.asarray(mean, float)[:2], np.asarray(cov, float)[:2, :2], self.r2, self.n_ell)[0]

    def frame(self, rec):
        """Per-step geometry of `StepRecord` ``rec`` as a dict of numpy arrays and lists."""
        return self.frames([rec])[0]

    def frames(self, steps):
        """`frame` of each of ``steps``, with all their ellipses computed in one batch.

        Keys: ``ego_true``, ``ego_est`` (4, 2) boxes, ``ego_est_ellipse`` (n+1, 2), ``plan`` (K, 2)
        or None, ``plan_ellipses`` (m, n+1, 2), ``moving``: per moving obstacle a dict with
        ``footprint`` (4, 2) or None, ``mean`` (K, 2) or None, ``ellipses`` (m, n+1, 2).

        The result of the last call is kept: the formats of one episode are usually written one
        after the other (by separate `record_episode` calls), from the same records.  It is reused
        only for the very same record objects holding the very same arrays (the cache keeps them
        alive, so identities are not recycled); the returned frames must not be modified.
        """
        held = [x for s in steps for x in (s, s.true_state, s.estimate, s.cov, s.plan_states, s.plan_cov,
                                            s.obstacle_true, s.obstacle_mean, s.obstacle_cov)]
        key = (tuple(map(id, held)), tuple(float(s.t) for s in steps))
        last = self._last
        if last is not None and last[0] == key:
            return last[2]
        frames = self._frames(steps)
        self._last = (key, held, frames) if len(steps) > 1 else None
        return frames

    def _frames(self, steps):
        sc, n = self.scenario, len(steps)
        if not n:
            return []
        x = np.array([np.asarray(s.true_state, float)[:4] for s in steps])
        xh = np.array([np.asarray(s.estimate, float)[:4] for s in steps])
        ego_true = oriented_boxes(x[:, 0], x[:, 1], x[:, 3], sc.vehicle_length, sc.vehicle_width)
        ego_est = oriented_boxes(xh[:, 0], xh[:, 1], xh[:, 3], sc.vehicle_length, sc.vehicle_width)
        # ellipse requests (means, covariances), evaluated together at the end; slices into the result
        req_m = [xh[:, :2]]
        req_c = [np.array([np.asarray(s.cov, float)[:2, :2] for s in steps])]
        count = n

        def request(means, covs):
            nonlocal count
            req_m.append(means)
            req_c.append(covs)
            count += len(means)
            return count - len(means), count

        frames = []
        for i, s in enumerate(steps):
            f = {"ego_true": ego_true[i], "ego_est": ego_est[i], "ego_est_ellipse": i,
                 "plan": None, "plan_ellipses": (0, 0), "moving": []}
            if s.plan_states is not None and len(s.plan_states):
                ps = np.asarray(s.plan_states, float)
                f["plan"] = ps[:, :2].copy()
                if s.plan_cov is not None:
                    idx = _ellipse_indices(len(ps), self.ellipse_every)
                    f["plan_ellipses"] = request(ps[idx, :2], np.asarray(s.plan_cov, float)[idx, :2, :2])
            frames.append(f)
        times = np.array([float(s.t) for s in steps])
        for j, ob in enumerate(sc.moving_obstacles):
            headings = None
            for i, s in enumerate(steps):
                m = {"footprint": None, "margin": None, "mean": None, "ellipses": (0, 0)}
                if s.obstacle_true is not None and j < len(s.obstacle_true):
                    if headings is None:
                        headings = np.asarray(ob.nominal(times)[1], float).reshape(-1)
                    c = np.asarray(s.obstacle_true[j], float)
                    m["footprint"] = oriented_boxes(c[0], c[1], headings[i], ob.length, ob.width)[0]
                    m["margin"] = ellipse_points(c[:2], _EYE2, ob.margin ** 2, 64)   # the circle |x - c| = margin
                if s.obstacle_mean is not None and j < len(s.obstacle_mean):
                    mean = np.asarray(s.obstacle_mean[j], float)
                    m["mean"] = mean
                    if s.obstacle_cov is not None:
                        idx = _ellipse_indices(len(mean), self.ellipse_every)
                        m["ellipses"] = request(mean[idx, :2], np.asarray(s.obstacle_cov[j], float)[idx, :2, :2])
                frames[i]["moving"].append(m)
        ell = ellipse_boundaries(np.concatenate(req_m), np.concatenate(req_c), self.r2, self.n_ell)
        for f in frames:
            f["ego_est_ellipse"] = ell[f["ego_est_ellipse"]]
            f["plan_ellipses"] = ell[slice(*f["plan_ellipses"])]
            for m in f["moving"]:
                m["ellipses"] = ell[slice(*m["ellipses"])]
        return frames


_SCENES = {}


def scene_for(scenario):
    """The `Scene` of ``scenario``, shared by the recorders of one process (a campaign records many
    episodes of few scenarios; the static geometry is computed once per scenario)."""
    s = _SCENES.get(id(scenario))
    if s is None or s.scenario is not scenario:
        s = Scene(scenario)
        while len(_SCENES) >= 8:
            _SCENES.pop(next(iter(_SCENES)))
        _SCENES[id(scenario)] = s   # the scene holds the scenario, so its id is not reused meanwhile
    return s


def _bbox(arrays):
    pts = [np.asarray(a, float).reshape(-1, 2) for a in arrays if a is not None and np.size(a)]
    pts = [p[np.all(np.isfinite(p), axis=1)] for p in pts]
    pts = [p for p in pts if len(p)]
    if not pts:
        return np.array([-10.0, -10.0]), np.array([10.0, 10.0])
    allp = np.concatenate(pts)
    return allp.min(axis=0), allp.max(axis=0)


def _project_many(path, pts):
    """``[path.project(p) for p in pts]`` (the closest point of the polyline, its end segments
    extended) for many points at once."""
    pts = np.asarray(pts, dtype=float).reshape(-1, 2)
    P, s_cum = getattr(path, "points", None), getattr(path, "_s", None)
    if P is None or s_cum is None or len(P) < 2:
        return [path.project(p) for p in pts]
    a, e = P[:-1], P[1:] - P[:-1]
    L2 = np.maximum(e[:, 0] * e[:, 0] + e[:, 1] * e[:, 1], 1e-300)
    px, py = pts[:, :1], pts[:, 1:]
    t = ((px - a[:, 0]) * e[:, 0] + (py - a[:, 1]) * e[:, 1]) / L2
    t[:, 1:] = np.maximum(t[:, 1:], 0.0)
    t[:, :-1] = np.minimum(t[:, :-1], 1.0)
    dx, dy = a[:, 0] + t * e[:, 0] - px, a[:, 1] + t * e[:, 1] - py
    j = np.argmin(dx * dx + dy * dy, axis=1)
    return (s_cum[j] + t[np.arange(len(pts)), j] * np.sqrt(L2[j])).tolist()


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
        proj = _project_many(ref, traj) if len(traj) else [s0]
        s0, s1 = min(proj), max(proj)
        pts.append(traj)
    if s1 > s0:
        pts.append(ref.sample(np.linspace(s0, s1, 64))[0])
    pts.extend(extra)
    return padded_bounds(pts, 1.5 * scenario.vehicle_length, 0.06)


def padded_bounds(arrays, pad, rel=0.0):
    """Visual bounds ``(x_range, y_range)``: the box around the finite points of ``arrays`` (each
    ``(.., 2)``) grown on every side by ``max(pad, rel * its longer side)``."""
    lo, hi = _bbox(arrays)
    pad = max(pad, rel * float(np.max(hi - lo)))
    lo, hi = lo - pad, hi + pad
    return [float(lo[0]), float(hi[0])], [float(lo[1]), float(hi[1])]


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


