"""Quantities the report derives from a method's arrays and summary (no plotting, no text).

`calibration` of the plan's one-step prediction, `predicted_risk` (the violations the plans
themselves expect, against those observed) and `risk_by_replan` (the same by the status of the
replan that led to each step), `episode_extremes` and `worst_episodes` (the
episodes with the largest state margin), `per_step_band` (the per-step violation rate with its
intervals, from the summary's real counts), `sequential_track` (the until-settled test look by
look), `fan_selection` (which paths the fan draws), the solve times (`solve_values`, `cold_solves`)
and the episodes' `progress` along the reference.
"""
import numpy as np
from scipy.stats import norm

from cilqg.geometry import signed_distances

from ..results.sequential import confidence_band, pair_counts
from ..results.stats import clopper_pearson, statuses_seen

__all__ = ["calibration", "predicted_risk", "risk_by_replan", "episode_extremes", "worst_episodes", "per_step_band",
           "sequential_track", "fan_selection", "solve_values", "cold_solves", "progress", "WORST_PER_METHOD"]

WORST_PER_METHOD = 3         # episodes listed (and drawn) per method among the worst


def calibration(a):
    """One-step-ahead calibration of the plan's position prediction (ok episodes, valid steps with a
    finite, positive-definite ``pred_cov``).

    Returns a dict: ``d2 (n,)`` the normalized squared residuals ``r^T P^-1 r``, ``step (n,)`` their
    step, ``n`` and ``mean`` of d2, ``per_step_mean``/``per_step_n`` (K,), and along/across the true
    heading: ``bias`` (mean residual, m), ``rms_emp`` (root mean square residual, m), ``rms_pred``
    (root of the mean predicted variance, m) and ``ratio`` (mean square residual / mean predicted
    variance; 1 if calibrated).  ``n = 0`` when the method predicts no covariance (CILQR).
    """
    ok = np.asarray(a["episodes_ok"], bool)
    valid = np.asarray(a["valid"], bool)[ok]
    r = a["true_state"][ok][..., :2] - a["pred_mean"][ok]
    P = a["pred_cov"][ok]
    theta = a["true_state"][ok][..., 3]
    K = valid.shape[1] if valid.ndim == 2 else 0
    det = P[..., 0, 0] * P[..., 1, 1] - P[..., 0, 1] * P[..., 1, 0]
    tr = P[..., 0, 0] + P[..., 1, 1]
    with np.errstate(invalid="ignore"):
        use = (valid & np.all(np.isfinite(r), axis=-1) & np.all(np.isfinite(P), axis=(-1, -2)) & np.isfinite(theta)
               & (tr > 0) & (det > 1e-12 * tr ** 2))
    r, P, theta, det = r[use], P[use], theta[use], det[use]
    steps = np.nonzero(use)[1]
    d2 = (P[:, 1, 1] * r[:, 0] ** 2 - 2.0 * P[:, 0, 1] * r[:, 0] * r[:, 1] + P[:, 0, 0] * r[:, 1] ** 2) / det
    n_k = np.bincount(steps, minlength=K) if K else np.zeros(0, int)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_k = np.bincount(steps, weights=d2, minlength=K) / n_k if K else np.zeros(0)
    out = {"d2": d2, "step": steps, "n": int(d2.size), "mean": float(d2.mean()) if d2.size else None,
           "per_step_mean": mean_k, "per_step_n": n_k}
    for name, (c, s) in {"along": (np.cos(theta), np.sin(theta)), "across": (-np.sin(theta), np.cos(theta))}.items():
        proj = r[:, 0] * c + r[:, 1] * s
        var_pred = P[:, 0, 0] * c * c + 2.0 * P[:, 0, 1] * c * s + P[:, 1, 1] * s * s
        if proj.size:
            ms = float(np.mean(proj ** 2))
            vp = float(np.mean(var_pred))
            out[name] = {"bias": float(proj.mean()), "rms_emp": float(np.sqrt(ms)), "rms_pred": float(np.sqrt(vp)),
                         "std_emp": float(proj.std()), "ratio": ms / vp if vp > 0 else None}
        else:
            out[name] = None
    return out


def _one_step_risk(a, obstacles):
    """The steps the plans predicted (ok episodes, valid steps with a finite ``pred_cov``): their
    ``(e, k)`` and, per static obstacle (columns), whether its margin was violated there and the
    probability the plan that led there gave it (`predicted_risk`); None when there is none."""
    ok = np.asarray(a["episodes_ok"], bool)
    valid = np.asarray(a["valid"], bool)[ok]
    mean, P = a["pred_mean"][ok], a["pred_cov"][ok]
    with np.errstate(invalid="ignore"):
        use = valid & np.all(np.isfinite(mean), axis=-1) & np.all(np.isfinite(P), axis=(-1, -2)) & (
            P[..., 0, 0] + P[..., 1, 1] > 0)
    if not use.any():
        return None
    e, k = np.nonzero(use)
    viol = np.asarray(a["state_viol"], bool)[ok][e, k][:, :len(obstacles)]
    prob = np.empty(viol.shape)
    for i, obstacle in enumerate(obstacles):
        phi, grad = signed_distances(mean[e, k], obstacle.vertices)
        sigma = np.sqrt(np.maximum(np.einsum("na,nab,nb->n", grad, P[e, k], grad), 1e-30))
        prob[:, i] = norm.cdf((float(obstacle.margin) - phi) / sigma)
    return e, k, viol, prob


def predicted_risk(a, obstacles):
    """The violations of each static obstacle's margin that the plans themselves expected, against
    those observed (ok episodes, valid steps with a finite ``pred_cov``); ``obstacles``: the
    scenario's static obstacles (``vertices``, ``margin``), in the order of the state constraints.

    The plan made at step ``k - 1`` predicts the position at ``k`` as ``N(pred_mean_k, P_k)``; with the
    signed distance ``phi`` linearized there, it expects the margin violated (``phi < margin``) with
    probability ``Phi((margin - phi(pred_mean)) / sqrt(grad P grad^T))``.  Returns, per obstacle
    ``i``, ``{"observed", "predicted"}`` (counts summed over the steps), and ``observed_rate``,
    ``predicted_rate`` and ``trials`` per step ``(K,)``.  A chance constraint the plans account for
    rightly has observed ~ predicted; observed > predicted means they plan with an over-confident
    belief.  Empty for a method that predicts no covariance.
    """
    risk = _one_step_risk(a, obstacles)
    if risk is None:
        return {}
    e, k, viol, prob = risk
    trials = np.bincount(k, minlength=a["valid"].shape[1])
    out = {}
    for i in range(len(obstacles)):
        seen = viol[:, i]
        with np.errstate(invalid="ignore", divide="ignore"):
            out[i] = {"observed": int(seen.sum()), "predicted": float(prob[:, i].sum()), "trials": trials,
                      "observed_rate": np.bincount(k, weights=seen, minlength=len(trials)) / trials,
                      "predicted_rate": np.bincount(k, weights=prob[:, i], minlength=len(trials)) / trials}
    return out


def risk_by_replan(a, obstacles):
    """`predicted_risk` summed by the planner status of the replan that led to each step:
    ``{status: {"steps", "observed", "predicted"}}`` over the static obstacles' margins (the steps
    with a prediction, the statuses in `REPLAN_STATUSES` order).  It tells whether the plans that met
    their chance constraints ran at the risk they planned for, and how much of the violation the
    replans that could not meet them (``infeasible``, ``recovered``) carry.  Empty as `predicted_risk`."""
    risk = _one_step_risk(a, obstacles)
    if risk is None or not len(obstacles):
        return {}
    e, k, viol, prob = risk
    status = np.asarray(a["status"], dtype=object)[np.asarray(a["episodes_ok"], bool)][e, k]
    out = {}
    for name in statuses_seen(status.tolist()):
        mine = status == name
        out[name] = {"steps": int(mine.sum()), "observed": int(viol[mine].sum()),
                     "predicted": float(prob[mine].sum())}
    return out


def episode_extremes(md):
    """Per ok episode: ``(E,)`` max margin, its step and constraint index (NaN/-1 without steps)."""
    mg = md.margins
    E = mg.shape[0]
    worst = np.full(E, np.nan)
    step = np.full(E, -1)
    cons = np.full(E, -1)
    if mg.size == 0:
        return worst, step, cons
    flat = mg.reshape(E, -1)
    has = np.any(np.isfinite(flat), axis=1)
    if np.any(has):
        j = np.nanargmax(np.where(np.isfinite(flat[has]), flat[has], -np.inf), axis=1)
        worst[has] = flat[has][np.arange(int(has.sum())), j]
        step[has], cons[has] = np.unravel_index(j, mg.shape[1:])
    return worst, step, cons



def worst_episodes(md, n=WORST_PER_METHOD):
    """``[(row e, max margin, step k, constraint c)]`` of the ``n`` ok episodes with the largest margin."""
    value, step, cons = episode_extremes(md)
    cand = [e for e in np.nonzero(md.ok & np.isfinite(value))[0]]
    cand.sort(key=lambda e: (-value[e], int(md.a["index"][e])))
    return [(int(e), float(value[e]), int(step[e]), int(cons[e])) for e in cand[:n]]


def per_step_band(s, confidence=0.95):
    """Per step ``(trials, rate, lower, upper, sidak_upper)`` arrays of a `summarize` result: the
    max-over-constraints rate, its two-sided Clopper-Pearson interval from the stored counts
    (``per_step["violations"]`` of ``per_step["trials"]``) and the summary's Šidák-corrected
    one-sided bound; NaN where a step has no trials."""
    ps = s["per_step"]
    n = np.array(ps["trials"], float)
    k = np.array(ps["violations"], float)
    rate = np.array([np.nan if v is None else v for v in ps["violation_rate"]], float)
    upper = np.array([np.nan if v is None else v for v in ps["upper95"]], float)
    lo, hi = clopper_pearson(k, n, confidence, "two")
    has = (n > 0) & np.isfinite(rate)
    lo, hi = np.where(has, lo, np.nan), np.where(has, hi, np.nan)
    return n, rate, lo, hi, upper


def sequential_track(md, state, names):
    """``md``'s until-settled test look by look, from its stored history (``md.seq["history"]``,
    `montecarlo.runs.sequential`) and the stored arrays: a dict of ``(L,)`` arrays over the ``L``
    looks, ``n`` (episodes looked at), ``log_m_plus`` (the worst pair's), ``min_log_m_minus``
    (NaN without a decidable pair), ``undersampled``, ``rate`` / ``successes`` / ``trials`` of the
    look's worst pair over episodes ``0 .. n-1`` and its confidence-sequence band ``lower`` /
    ``upper`` (`montecarlo.results.sequential.confidence_band` at the stored threshold and prior),
    ``worst`` (``[k, constraint name]`` per look) and ``verdict`` (per look).  ``names``: the
    constraint names the history's worst pairs are named by."""
    level, ab = float(state["threshold"]), tuple(state["prior"])
    a = md.a
    hist = md.seq["history"]
    out = {key: np.full(len(hist), np.nan) for key in ("rate", "successes", "trials", "lower", "upper")}
    for j, h in enumerate(hist):
        k, name = h["worst"] if h.get("worst") is not None else (None, None)
        if name not in names or not 0 <= k < a["valid"].shape[1]:
            continue
        sel = np.asarray(a["index"]) < int(h["n"])
        counts, trials = pair_counts(a["episodes_ok"][sel], a["state_viol"][sel], a["valid"][sel])
        s, n = int(counts[k, names.index(name)]), int(trials[k])
        out["successes"][j], out["trials"][j] = s, n
        out["rate"][j] = s / n if n else np.nan
        out["lower"][j], out["upper"][j] = confidence_band(s, n, level, ab)

    def col(key):
        return np.array([np.nan if h.get(key) is None else float(h[key]) for h in hist], float)
    out.update(n=np.array([int(h["n"]) for h in hist], int), log_m_plus=col("worst_log_m_plus"),
               min_log_m_minus=col("min_log_m_minus"), undersampled=col("undersampled"),
               worst=[h.get("worst") for h in hist], verdict=[h.get("verdict") for h in hist])
    return out


def fan_selection(md, max_paths, rng):
    """Indices (into the arrays) of the ok episodes drawn: violators first, then a uniform subsample."""
    ok = np.nonzero(md.ok)[0]
    viol = md.a["state_viol"].any(axis=(1, 2))
    bad = [e for e in ok if viol[e]]
    good = [e for e in ok if not viol[e]]
    if len(bad) > max_paths:
        bad = sorted(rng.choice(bad, max_paths, replace=False).tolist())
    room = max_paths - len(bad)
    if len(good) > room:
        good = sorted(rng.choice(good, room, replace=False).tolist()) if room > 0 else []
    return bad, good


def solve_values(md):
    """Solve times [ms] of every valid replan of the ok episodes."""
    sel = md.ok[:, None] & md.a["valid"] & np.isfinite(md.a["solve_ms"])
    return md.a["solve_ms"][sel]


def cold_solves(md):
    """Solve times of the first replan of every ok episode (no warm start: the paper's protocol)."""
    out = []
    for e in np.nonzero(md.ok)[0]:
        ks = np.nonzero(md.a["valid"][e] & np.isfinite(md.a["solve_ms"][e]))[0]
        if ks.size:
            out.append(md.a["solve_ms"][e, ks[0]])
    return np.asarray(out, float)


def progress(md, reference, start):
    """``(progress [m], final speed [m/s])`` arrays over the ok episodes with a step: the distance
    along ``reference`` from ``start`` (a position) to the last true position, and the last speed."""
    s0 = reference.project(np.asarray(start, float))
    prog, speed = [], []
    for e in np.nonzero(md.ok)[0]:
        ks = np.nonzero(md.a["valid"][e])[0]
        if ks.size:
            last = md.a["true_state"][e, ks[-1]]
            prog.append(reference.project(last[:2]) - s0)
            speed.append(last[2])
    return np.array(prog, float), np.array(speed, float)
