"""Honest statistics for the planner's chance-constraint promise ``Pr(g_i(x_k) <= 0) >= p``.

Every (constraint ``i``, step ``k``) pair is a binomial experiment: over the episodes that reach
step ``k``, count how often the true state violated constraint ``i``.  The promise is a statement
about *all* pairs at once, so the per-pair exact (Clopper-Pearson) bounds are Šidák-corrected to
a family-wise confidence.  All public functions return plain Python types (JSON-serialisable),
with ``None`` for undefined values, never NaN.
"""
import numpy as np
from scipy.stats import beta, chi2

from cilqg.problem import PLAN_STARTS  # where a replan's plan comes from; "" in a fallback, not counted

from ..loop.simulator import command_bounds

_SIDES = ("two", "upper", "lower")
#: Why a method of a scenario without obstacles has no verdict: it has no state chance constraint.
NO_STATE_CONSTRAINTS = "no state constraint to test (the scenario has no obstacle)"
_MAX_SETTLE = 10**9


def _num(x):
    """Plain float, or None when ``x`` is None / not finite."""
    return None if x is None or not np.isfinite(x) else float(x)


def clopper_pearson(k, n, confidence=0.95, side="two"):
    """Exact (Clopper-Pearson) binomial interval for ``k`` successes in ``n`` trials.

    With ``a = 1 - confidence`` (two-sided: each tail gets ``a/2``, i.e. ``q = (1+confidence)/2``;
    one-sided: ``q = confidence``)::

        lower = Beta.ppf(1 - q; k, n - k + 1)   (0 when k = 0)
        upper = Beta.ppf(q;     k + 1, n - k)   (1 when k = n)

    ``side="upper"`` returns ``(0, upper)``, ``side="lower"`` returns ``(lower, 1)``.  ``n = 0``
    gives the vacuous ``(0, 1)``.  Scalars in -> floats out; arrays in -> arrays out.
    """
    if side not in _SIDES:
        raise ValueError(f"side must be one of {_SIDES}, got {side!r}")
    k, n = np.broadcast_arrays(np.asarray(k, float), np.asarray(n, float))
    q = (1.0 + confidence) / 2.0 if side == "two" else float(confidence)
    # Safe shape parameters where the closed-form edge applies (avoids NaN from Beta(0, .)).
    lo = np.where(k > 0, beta.ppf(1.0 - q, np.maximum(k, 1), n - k + 1), 0.0)
    hi = np.where(k < n, beta.ppf(q, k + 1, np.maximum(n - k, 1)), 1.0)
    if side == "upper":
        lo = np.zeros_like(lo)
    elif side == "lower":
        hi = np.ones_like(hi)
    if lo.ndim == 0:
        return float(lo), float(hi)
    return lo, hi


def sidak(confidence, m):
    """Per-comparison confidence ``confidence ** (1/m)`` giving family-wise ``confidence`` over
    ``m`` independent comparisons (``1 - (1 - a)**m = a_fw``).  ``m <= 0`` returns ``confidence``."""
    return float(confidence) if m <= 0 else float(confidence) ** (1.0 / m)


def _settles(r, n, target, c):
    """True if rate ``r`` at ``n`` trials (count ``round(r*n)``) decides against ``target``:
    ``U <= target`` when ``r < target``, ``L > target`` when ``r > target``."""
    k = round(r * n)
    if r < target:
        return clopper_pearson(k, n, c, "upper")[1] <= target
    return clopper_pearson(k, n, c, "lower")[0] > target


def _episodes_to_settle(r, target, c):
    """``n'`` with ``settles(n')`` and not ``settles(n'-1)``: double ``hi`` from 1 until it settles
    (capped at 10**9, else None), then bisect keeping ``settles(lo) = False``, ``settles(hi) = True``.

    Caveat: the rounding ``round(r*n')`` makes ``settles`` a sawtooth, monotone only in the large,
    so the boundary found may lie a few percent above the very first (lucky-rounding) ``n'``.
    """
    if r == target:
        return None
    lo, hi = 0, 1
    while not _settles(r, hi, target, c):
        if hi >= _MAX_SETTLE:
            return None
        lo, hi = hi, min(2 * hi, _MAX_SETTLE)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if _settles(r, mid, target, c) else (mid, hi)
    return int(hi)


def min_trials(target, c):
    """The fewest trials at which a pair with no violation at all has ``U <= target`` at per-pair
    confidence ``c``: ``(1 - target)**n <= 1 - c``.  A pair with fewer can never show "holds"."""
    return int(np.ceil(np.log1p(-c) / np.log1p(-target)))


def verdict(counts, n, target, confidence=0.95):
    """Family-wise test of ``Pr(violation) <= target`` for every pair (entry of ``counts``).

    Over the ``m`` pairs with ``n > 0`` (pairs without trials are not tested), per-pair confidence
    ``c = confidence**(1/m)``; one-sided CP bounds ``U`` (side="upper") and ``L`` (side="lower")
    at ``c``.  "violated" if some ``L > target``.  A pair with fewer than `min_trials` trials can
    never show ``U <= target``, whatever it counts: such pairs (``undersampled``, e.g. late steps
    few episodes reach) are left out of "holds", which needs ``U <= target`` on every other pair
    and at least one of them, and the verdict says how many there were.  Else "inconclusive" (also
    when ``m = 0``).  ``worst`` is the pair with the strongest evidence of violation, the largest ``L``
    (ties: the larger observed rate, then the more trials) -- not simply the largest observed
    rate, which a pair with a handful of trials (a step few episodes reach) would win by chance;
    ``episodes_to_settle`` (only when inconclusive) is the smallest common
    per-pair ``n'`` at which the worst rate ``r``, counts ``round(r*n')``, would decide.
    """
    counts = np.asarray(counts, float)
    n = np.broadcast_to(np.asarray(n, float), counts.shape)
    tested = n > 0
    m = int(tested.sum())
    c = sidak(confidence, m)
    out = {"verdict": "inconclusive", "pairs": m, "pair_confidence": c, "worst": None,
           "worst_rate": None, "worst_upper": None, "worst_lower": None, "episodes_to_settle": None,
           "undersampled": 0, "min_trials": None}
    if m == 0:
        return out
    k, nn = counts[tested], n[tested]
    rate = k / nn
    upper = clopper_pearson(k, nn, c, "upper")[1]
    lower = clopper_pearson(k, nn, c, "lower")[0]
    needed = min_trials(target, c)
    decidable = nn >= needed
    out.update(undersampled=int((~decidable).sum()), min_trials=needed)
    j = np.lexsort((nn, rate, lower))[-1]      # primary key: lower bound, tie-breaks: rate, then trials
    worst = tuple(int(a[j]) for a in np.nonzero(tested))
    if np.any(lower > target):
        out["verdict"] = "violated"
    elif decidable.any() and np.all(upper[decidable] <= target):
        out["verdict"] = "holds"
    else:
        out["episodes_to_settle"] = _episodes_to_settle(float(rate[j]), target, c)
    out.update(worst=worst, worst_rate=float(rate[j]), worst_upper=float(upper[j]),
               worst_lower=float(lower[j]))
    return out


def rate_with_interval(k, n, confidence=0.95):
    """``{"rate": k/n, "lower95", "upper95"}``: two-sided CP interval at ``confidence`` (key names
    fixed).  All None when ``n = 0``."""
    if n <= 0:
        return {"rate": None, "lower95": None, "upper95": None}
    lo, hi = clopper_pearson(k, n, confidence, "two")
    return {"rate": float(k) / float(n), "lower95": lo, "upper95": hi}


def nees_band(dof, runs, confidence=0.95):
    """ANEES acceptance band: the mean of ``runs`` independent chi2(dof) samples satisfies
    ``runs * mean ~ chi2(dof*runs)``, so the band is
    ``(chi2.ppf((1-c)/2, dof*runs)/runs, chi2.ppf((1+c)/2, dof*runs)/runs)``."""
    df = dof * runs
    return (float(chi2.ppf((1 - confidence) / 2, df) / runs),
            float(chi2.ppf((1 + confidence) / 2, df) / runs))


def _masked_mean(x, mask, axis=None):
    """Mean of ``x`` over ``mask & isfinite(x)``; NaN where nothing is selected."""
    sel = mask & np.isfinite(x)
    tot = np.where(sel, x, 0.0).sum(axis=axis)
    cnt = sel.sum(axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"):
        return tot / cnt


def _fraction(hits, total):
    """``hits / total`` as a float, None when ``total = 0``."""
    return float(hits) / float(total) if total > 0 else None


def _solve_stats(solve_ms, valid):
    """Mean, median, 95th/99th percentile and max of the valid solve times (None if empty)."""
    x = solve_ms[valid & np.isfinite(solve_ms)]
    if x.size == 0:
        return {key: None for key in ("mean", "p50", "p95", "p99", "max")}
    p50, p95, p99 = np.percentile(x, [50, 95, 99])
    return {"mean": float(x.mean()), "p50": float(p50), "p95": float(p95), "p99": float(p99),
            "max": float(x.max())}


#: The replan statuses every status mix names (`replan_mix`), besides any other the planner reported.
REPLAN_STATUSES = ("converged", "infeasible", "recovered", "max_iterations", "fallback")


def _mix(values, valid, known):
    """``{name: share}`` of the non-empty ``values`` (where ``valid``, default all): every name of
    ``known`` (0.0 when absent), then any other seen; ``None`` shares when there is none."""
    values = np.asarray(values, dtype=object)
    sel = values != "" if valid is None else np.asarray(valid, bool) & (values != "")
    seen = values[sel]
    names = list(known) + sorted(set(seen.tolist()) - set(known))
    return {name: _fraction(int((seen == name).sum()), seen.size) for name in names}


def replan_mix(status, valid=None):
    """Share of each planner status among the replans: ``{status: share}`` with every name of
    `REPLAN_STATUSES` (0.0 when absent) and any other status seen; ``None`` shares when there is no
    replan.  ``status``: an array of status strings (per episode and step), ``valid``: which of its
    entries are real steps (default: all non-empty ones)."""
    return _mix(status, valid, REPLAN_STATUSES)


def start_mix(start, valid=None):
    """Share of each start among the replans that have a plan (`PLAN_STARTS`, then any other seen):
    where the plans applied come from; ``warm`` below 1 means the warm start was replaced by a cold
    one (its run ended infeasible, at ``max_iterations`` or before an obstacle).  None shares when
    no replan says (a fallback, or a store made before the column)."""
    return _mix(start, valid, PLAN_STARTS)


def statuses_seen(status):
    """The distinct statuses among ``status`` (any iterable of strings), in `REPLAN_STATUSES` order,
    then any other sorted."""
    seen = set(status)
    return [n for n in REPLAN_STATUSES if n in seen] + sorted(seen - set(REPLAN_STATUSES))


def violations_by_replan(status, state_viol, valid):
    """Where the violations come from: the steps by the planner status of the replan whose control
    led to them (a step's status is that of the plan applied to reach it, `montecarlo.results.store`).

    ``{status: {"steps", "violated", "rate", "share"}}`` over the statuses of `replan_mix`:
    ``steps`` reached after a replan of that status, ``violated`` those where the true state
    violates any state constraint, ``rate = violated / steps`` and ``share = violated`` over all
    violated steps (None where undefined).  A status whose replans meet their chance constraints
    has a rate of at most about ``1 - p`` per constraint; the replans that could not meet them
    (``infeasible``, ``recovered``) carry the rest."""
    status = np.asarray(status, dtype=object)
    sel = np.asarray(valid, bool) & (status != "")
    hit = np.asarray(state_viol, bool).any(axis=2)[sel]
    seen = status[sel]
    total = int(hit.sum())
    out = {}
    for name in replan_mix(status, valid):
        mine = seen == name
        n, v = int(mine.sum()), int(hit[mine].sum())
        out[name] = {"steps": n, "violated": v, "rate": _fraction(v, n), "share": _fraction(v, total)}
    return out


def limited_commands(episodes_ok, valid, control, scenario):
    """The share of the measured steps whose control the closed loop commanded limited to the control
    bounds (`montecarlo.loop.simulator.command`: outside its `command_bounds`; an infeasible plan's,
    most likely); None without a measured step."""
    ok = np.asarray(episodes_ok, bool)
    valid = np.asarray(valid, bool)[ok]
    u = np.asarray(control, float)[ok]
    lo, hi = command_bounds(scenario)
    outside = ((u < lo) | (u > hi)).any(axis=-1)
    return _fraction(int((outside & valid).sum()), int(valid.sum()))


def progress_summary(episodes_ok, valid, episode_steps, dt):
    """How far the measured episodes got: ``{"reached_stop", "time_to_stop_s": {mean, p50, p95}}``.

    An episode ends early once the vehicle has travelled the scenario's stop distance, else after
    ``episode_steps`` steps; ``reached_stop`` is the share that ended early (one stopping exactly at
    the last step counts as not reached), and ``time_to_stop_s`` their steps times ``dt``.
    """
    steps = np.asarray(valid, bool)[np.asarray(episodes_ok, bool)].sum(axis=1)
    reached = steps < int(episode_steps)
    t = steps[reached] * float(dt)
    times = ({"mean": float(t.mean()), "p50": float(np.median(t)), "p95": float(np.percentile(t, 95))} if t.size
             else {"mean": None, "p50": None, "p95": None})
    return {"reached_stop": _fraction(int(reached.sum()), steps.size), "time_to_stop_s": times}


def _per_step(counts, trials, nees, valid, confidence):
    """Per step ``k``: max-over-constraints rate, the Šidák-corrected (over all tested pairs)
    one-sided upper bound of that constraint, its count of violating episodes (``violations``,
    the numerator of the rate; 0 where no trials), trials, and the mean NEES."""
    K, C = counts.shape
    n = np.broadcast_to(trials[:, None], counts.shape)
    c = sidak(confidence, int((n > 0).sum()))
    rate = np.divide(counts, n, out=np.full(counts.shape, np.nan), where=n > 0)
    upper = clopper_pearson(counts, n, c, "upper")[1]
    rates, uppers, violations = [None] * K, [None] * K, [0] * K
    for k in range(K):
        if trials[k] > 0 and C > 0:
            i = int(np.lexsort((upper[k], rate[k]))[-1])
            rates[k], uppers[k], violations[k] = float(rate[k, i]), float(upper[k, i]), int(counts[k, i])
    return {"violation_rate": rates, "upper95": uppers, "violations": violations,
            "trials": [int(t) for t in trials],
            "nees_mean": [_num(v) for v in _masked_mean(nees, valid, axis=0)]}


def summarize(episodes_ok, state_viol, valid, control_viol, collision, nees, solve_ms, p,
              state_names=None, confidence=0.95, status=None, blocked_by=None, relaxation=None, start=None):
    """One method's campaign summary (see the module docstring).  Failed episodes
    (``episodes_ok = False``) are dropped before anything else; a pair ``(k, i)`` has
    ``trials[k] = #episodes reaching step k`` and ``counts[k, i] = #those violating i at k``;
    the verdict tests ``counts/trials`` against ``target = 1 - p`` with family-wise ``confidence``
    (None, and ``no_verdict`` says why, without a measured episode or without a state constraint).
    ``status`` (the per-step planner statuses, optional) adds ``replans``, their `replan_mix`, and
    ``violations_by_replan`` (`violations_by_replan`);
    ``blocked_by`` (per step, the obstacle the plan did not get past, or ``""``) adds
    ``replans_blocked``, the share of those replans whose plan did not get past an obstacle;
    ``relaxation`` (per step, the largest slack of a ``recovered`` plan's relaxation, notes N30) adds
    ``recovery_relaxation``, its ``{n, p50, p95, max}`` [m] over the recovered replans; ``start`` (per
    step, the start its plan came from) adds ``replan_starts``, their `start_mix`.
    """
    ok = np.asarray(episodes_ok, bool)
    valid = np.asarray(valid, bool)[ok]
    sv = np.asarray(state_viol, bool)[ok] & valid[:, :, None]
    cv = np.asarray(control_viol, bool)[ok] & valid[:, :, None]
    col = np.asarray(collision, bool)[ok] & valid
    nees = np.asarray(nees, float)[ok]
    solve_ms = np.asarray(solve_ms, float)[ok]
    replans = {}
    if status is not None:
        status = np.asarray(status, dtype=object)[ok]
        replans["replans"] = replan_mix(status, valid)
        replans["violations_by_replan"] = violations_by_replan(status, sv, valid)
        if blocked_by is not None:
            replanned = valid & (status != "")
            stopped = replanned & (np.asarray(blocked_by, dtype=object)[ok] != "")
            replans["replans_blocked"] = _fraction(int(stopped.sum()), int(replanned.sum()))
        if relaxation is not None:
            slack = np.asarray(relaxation, float)[ok][valid & (status == "recovered")]
            slack = slack[np.isfinite(slack)]
            replans["recovery_relaxation"] = {"n": int(slack.size), **{
                key: float(np.percentile(slack, q)) if slack.size else None
                for key, q in (("p50", 50), ("p95", 95), ("max", 100))}}
    if start is not None:
        replans["replan_starts"] = start_mix(np.asarray(start, dtype=object)[ok], valid)
    E, K, C = sv.shape
    names = list(state_names) if state_names is not None else [str(i) for i in range(C)]

    trials = valid.sum(axis=0)                       # (K,)
    counts = sv.sum(axis=0)                          # (K, C)
    n_pairs = np.broadcast_to(trials[:, None], counts.shape)
    vd = verdict(counts, n_pairs, 1.0 - p, confidence)
    step = {"max_rate": None, "max_rate_upper95": None, "worst_step": None, "worst_constraint": None}
    if vd["worst"] is not None:
        k, i = vd["worst"]
        step = {"max_rate": vd["worst_rate"],
                "max_rate_upper95": clopper_pearson(counts[k, i], trials[k], confidence, "upper")[1],
                "worst_step": int(k), "worst_constraint": names[i]}
        vd["worst"] = [int(k), names[i]]

    n_steps = int(valid.sum())
    n_violating = int(sv.any(axis=(1, 2)).sum())
    # nothing was measured, or nothing to test: there is no verdict to give, not an inconclusive one
    why = f"no measured episode ({int((~ok).sum())} failed)" if E == 0 else NO_STATE_CONSTRAINTS if C == 0 else None
    if why:
        vd["verdict"] = None
    return {
        "episodes": int(E),
        "failed_episodes": int((~ok).sum()),
        "step_violation": step,
        # the interval of the episodes with any violation, and their count (the k of k / episodes)
        "episode_violation": {**rate_with_interval(n_violating, E, confidence), "violations": n_violating},
        "time_average_violation": _fraction(sv.any(axis=2).sum(), n_steps),
        "collision_rate": _fraction(col.any(axis=1).sum(), E),
        "control_violation_rate": _fraction(cv.any(axis=2).sum(), n_steps),
        "nees": {"mean": _num(_masked_mean(nees, valid)), "band95": list(nees_band(4, E, confidence)) if E else None},
        "solve_ms": _solve_stats(solve_ms, valid),
        **replans,
        "verdict": vd["verdict"],
        "verdict_detail": vd,
        **({"no_verdict": why} if why else {}),
        "per_step": _per_step(counts, trials, nees, valid, confidence),
    }


#: The kind of a Clopper-Pearson interval (a rate's ``interval.kind``; importance sampling's are
#: ``asymptotic``, `montecarlo.results.weighted`).
EXACT = "exact"


def rate_intervals(episode, step, kind):
    """``{episode_violation: {lower, upper, kind}, step_violation: ...}``: the intervals of a summary's
    two rates (``(lower, upper)`` pairs, None when there is no rate) with the kind of each."""
    def one(b):
        return None if b is None or b[1] is None else {"lower": b[0], "upper": b[1], "kind": kind}
    return {"episode_violation": one(episode), "step_violation": one(step)}


def label_crude(summary):
    """Say in a `summarize` dict which estimator produced its numbers: ``estimator = {name: "crude",
    ess: None}`` and `rate_intervals` of kind ``exact``: the any-violation rate's two-sided interval
    and the worst pair's one-sided upper bound (lower 0).  The keys ``cilqg validate --json`` adds
    for every method.  Returns ``summary``."""
    ev, sv = summary["episode_violation"], summary["step_violation"]
    summary["rate_intervals"] = rate_intervals((ev["lower95"], ev["upper95"]), (0.0, sv["max_rate_upper95"]), EXACT)
    summary["estimator"] = {"name": "crude", "ess": None}
    return summary


#: The keys of `montecarlo.results.store.Store.arrays` that are the array arguments of `summarize`.
SUMMARIZE_KEYS = ("episodes_ok", "state_viol", "valid", "control_viol", "collision", "nees", "solve_ms", "status",
                  "blocked_by", "relaxation", "start")


def method_summary(store, method, p=None, state_names=None, confidence=0.95, scenario=None):
    """`arrays_summary` of ``method``'s episodes in ``store`` (``p`` and ``state_names`` default to the
    run's metadata)."""
    meta = store.run_meta() if p is None or state_names is None else {}
    return arrays_summary(store.arrays(method), p=float(meta["p"] if p is None else p),
                          state_names=meta.get("state_names") if state_names is None else state_names,
                          confidence=confidence, scenario=scenario)


def arrays_summary(a, p, state_names=None, confidence=0.95, scenario=None):
    """`summarize` of a method's `Store.arrays` ``a``, labelled as crude Monte Carlo's (`label_crude`);
    with the run's ``scenario``, also its ``progress`` (`progress_summary`)."""
    out = label_crude(summarize(**{key: a[key] for key in SUMMARIZE_KEYS}, p=p, state_names=state_names,
                                confidence=confidence))
    if scenario is not None:
        out["progress"] = progress_summary(a["episodes_ok"], a["valid"], scenario.episode_steps, scenario.dt)
        out["commands_limited"] = limited_commands(a["episodes_ok"], a["valid"], a["control"], scenario)
    return out
