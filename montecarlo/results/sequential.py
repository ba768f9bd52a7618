"""Anytime-valid verdicts for the chance-constraint promise, safe under optional stopping.

The promise: every (state constraint ``i``, step ``k``) pair is violated with probability
``<= theta0 = 1 - p``.  `montecarlo.results.stats.verdict` tests it with fixed-n Clopper-Pearson
bounds, valid only if the episode count was fixed in advance.  Here each pair's binomial rate is
tested by two one-sided *mixture martingales* (Robbins 1970), which may be looked at after every
batch and the campaign stopped as soon as they decide.

Test of one pair, ``s`` violations in ``n`` trials, prior ``pi = Beta(a, b)`` with
``a = 200 theta0``, ``b = 200 (1 - theta0)`` (`PRIOR_STRENGTH`; centred on ``theta0``, standard
deviation about ``0.01`` for ``theta0 = 0.02``)::

    M+_n = int_{theta > theta0} (theta/theta0)^s ((1-theta)/(1-theta0))^(n-s) dpi(theta) / pi(theta > theta0)
    log M+_n = betaln(a+s, b+n-s) - betaln(a, b)
               + log sf_{Beta(a+s, b+n-s)}(theta0) - log sf_{Beta(a, b)}(theta0)
               - s log theta0 - (n-s) log(1-theta0)

and the mirror ``M-`` over ``theta < theta0`` (``cdf`` in place of ``sf``).  ``M+`` is a mixture of
likelihood ratios ``theta/theta0`` with ``theta > theta0``: a nonnegative supermartingale with
``M+_0 = 1`` whenever the true rate is ``<= theta0``, so Ville's inequality (Ville 1939) gives
``P(sup_n M+_n >= 1/a') <= a'``: crossing ``log(1/a')`` at *any* ``n`` is evidence of violation at
level ``a'``, however the looks and the stopping were chosen.  Likewise ``M-`` crossing is evidence
that the rate is ``< theta0``.  The set of ``theta`` whose martingales have not crossed is a
confidence sequence (Howard, Ramdas, McAuliffe, Sekhon 2021, "Time-uniform, nonparametric,
nonasymptotic confidence sequences", Ann. Statist. 49(2); Robbins 1970, "Statistical methods related
to the law of the iterated logarithm", Ann. Math. Statist. 41(5)): `confidence_band`.

Family-wise decision at level ``alpha`` over ``m`` pairs (`sequential_verdict`), Bonferroni
(the pairs share episodes, so they are not independent and Šidák does not apply), threshold
``log(m / alpha)``:

* "violated" as soon as some pair has ``log M+ >= log(m/alpha)``;
* "holds" once every *decidable* pair has ``log M- >= log(m/alpha)``;
* else "inconclusive" (continue).

``m`` is fixed before any data: every pair of the episode (``episode_steps x constraints``), never
adapted to the data.  A union bound over the pairs whose null is true then bounds the probability
of a wrong verdict by ``alpha``, whatever set of pairs the "holds" rule looked at.

Decidable pairs.  A pair with ``n`` trials can show "holds" only if ``n >= n_min``
(`min_trials_to_hold`: the smallest ``n`` at which ``log M-`` crosses with zero violations).  Steps
that episodes rarely reach (episodes end at ``stop_distance``) gain trials slowly.  A pair is
*under-sampled* when ``n < n_min`` and ``n * max_episodes / episodes < n_min``: even at the
campaign's budget, at the rate its step is reached so far, it could not reach ``n_min``.  The
"holds" verdict is over the other pairs and says how many were under-sampled; under-sampled pairs
still count in ``m`` and can still show "violated".

The test must see episodes in index order (0, 1, ..., n-1), never in completion order: slow episodes
finish late and are disproportionately the violating ones.  `prefix_summary` takes the prefix.
All public functions return plain Python types (JSON-serialisable), ``None`` for undefined values.
"""
import numpy as np
from scipy.optimize import brentq
from scipy.special import betaln
from scipy.stats import beta

from .stats import SUMMARIZE_KEYS, label_crude, summarize

__all__ = ["PRIOR_STRENGTH", "DEFAULT_ALPHA", "FIXED_N", "UNTIL_SETTLED", "TEST", "prior", "threshold",
           "log_m_plus", "log_m_minus", "boundaries", "min_trials_to_hold", "confidence_band", "pair_counts",
           "sequential_verdict", "prefix_summary", "sequential_summary", "mark_fixed_n", "STATE_KEY"]

#: Where a sequential campaign keeps its state (rule, alpha, looks, decisions) in the run metadata.
STATE_KEY = "sequential"

PRIOR_STRENGTH = 200.0
DEFAULT_ALPHA = 0.05
#: ``stopping.rule`` of a verdict: the episode count fixed in advance, or stopped once settled.
FIXED_N, UNTIL_SETTLED = "fixed-n", "until-settled"
TEST = "beta-binomial mixture martingale (Robbins), Ville's inequality, Bonferroni over pairs"

_DEEP = -500.0      # below this (or -inf) scipy's log tail is replaced by the continued fraction
_CF_ITER = 1000


def prior(theta0, strength=PRIOR_STRENGTH):
    """``(a, b) = (strength * theta0, strength * (1 - theta0))``: the Beta prior centred on ``theta0``."""
    return float(strength * theta0), float(strength * (1.0 - theta0))


def threshold(pairs, alpha=DEFAULT_ALPHA):
    """The Bonferroni crossing level ``log(pairs / alpha)`` of each pair's ``log M``."""
    return float(np.log(max(int(pairs), 1) / float(alpha)))


def _log_cdf_cf(x, a, b):
    """``log I_x(a, b)`` by its continued fraction (modified Lentz), accurate where it converges
    fast, ``x < (a+1)/(a+b+2)``: the far lower tail, where ``I_x`` underflows in double precision::

        I_x(a, b) = x^a (1-x)^b / (a B(a, b)) * 1/(1+ d1/(1+ d2/(1+ ...)))
    """
    tiny = 1e-300

    def clip(v):
        return np.where(np.abs(v) < tiny, tiny, v)

    c = np.ones_like(x)
    d = 1.0 / clip(1.0 - (a + b) * x / (a + 1.0))
    h = d.copy()
    for j in range(1, _CF_ITER + 1):
        for num in (j * (b - j) * x / ((a + 2 * j - 1) * (a + 2 * j)),
                    -(a + j) * (a + b + j) * x / ((a + 2 * j) * (a + 2 * j + 1))):
            d = 1.0 / clip(1.0 + num * d)
            c = clip(1.0 + num / c)
            h = h * d * c
        if np.all(np.abs(d * c - 1.0) < 1e-15):
            break
    return a * np.log(x) + b * np.log1p(-x) - np.log(a) - betaln(a, b) + np.log(h)


def _log_tail(x, a, b, upper):
    """``log P(X > x)`` (``upper``) or ``log P(X <= x)`` of ``X ~ Beta(a, b)``, elementwise: scipy,
    and the continued fraction `_log_cdf_cf` where scipy's value underflows (far tails)."""
    x, a, b = (np.array(v, float) for v in np.broadcast_arrays(x, a, b))
    out = np.asarray(beta.logsf(x, a, b) if upper else beta.logcdf(x, a, b), float).copy()
    deep = ~(out > _DEEP)
    if deep.any():
        xd, ad, bd = x[deep], a[deep], b[deep]
        out[deep] = _log_cdf_cf(1.0 - xd, bd, ad) if upper else _log_cdf_cf(xd, ad, bd)
    return out


def _log_mixture(s, n, theta, upper, ab):
    """``log M`` of ``s`` violations in ``n`` trials against rate ``theta``, mixing over
    ``theta' > theta`` (``upper``, M+) or ``theta' < theta`` (M-) with the Beta prior ``ab``."""
    a, b = ab
    s, n, theta = np.broadcast_arrays(np.asarray(s, float), np.asarray(n, float), np.asarray(theta, float))
    f = n - s
    return (betaln(a + s, b + f) - betaln(a, b) + _log_tail(theta, a + s, b + f, upper)
            - _log_tail(theta, a, b, upper) - s * np.log(theta) - f * np.log1p(-theta))


def _out(x):
    x = np.asarray(x, float)
    return float(x) if x.ndim == 0 else x


def log_m_plus(s, n, theta0, ab=None):
    """``log M+`` (evidence that the rate exceeds ``theta0``) of ``s`` violations in ``n`` trials;
    ``ab`` the prior (default `prior`). Broadcasts; scalars in -> float out."""
    return _out(_log_mixture(s, n, theta0, True, prior(theta0) if ab is None else ab))


def log_m_minus(s, n, theta0, ab=None):
    """``log M-`` (evidence that the rate is below ``theta0``); see `log_m_plus`."""
    return _out(_log_mixture(s, n, theta0, False, prior(theta0) if ab is None else ab))


def boundaries(n, theta0, level, ab=None):
    """The decision boundaries at trial counts ``n`` (int array): ``(s_violated, s_holds)`` with
    ``s_violated`` the fewest violations with ``log M+ >= level`` (``n + 1`` if none) and
    ``s_holds`` the most violations with ``log M- >= level`` (``-1`` if none).  ``log M+`` rises and
    ``log M-`` falls with ``s`` (the likelihood ratios do), so both are found by bisection."""
    ab = prior(theta0) if ab is None else ab
    n = np.asarray(n, np.int64)
    lo, hi = np.zeros_like(n), n + 1               # s_violated in [lo, hi]: crossing at hi (virtually)
    while np.any(hi > lo):
        mid = (lo + hi) // 2
        up = _log_mixture(mid, n, theta0, True, ab) >= level
        lo, hi = np.where(up, lo, mid + 1), np.where(up, mid, hi)
    s_viol = hi
    lo, hi = np.full_like(n, -1), n.copy()          # s_holds in [lo, hi]: crossing at lo (virtually)
    while np.any(hi > lo):
        mid = (lo + hi + 1) // 2
        ok = _log_mixture(np.maximum(mid, 0), n, theta0, False, ab) >= level
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid - 1)
    return s_viol, lo


def min_trials_to_hold(theta0, level, ab=None, limit=10**9):
    """``n_min``: the fewest trials at which zero violations give ``log M- >= level`` (``log M-(0, n)``
    rises with ``n``); None if not within ``limit``."""
    def crossed(n):
        return log_m_minus(0, n, theta0, ab) >= level
    lo, hi = 0, 1
    while not crossed(hi):
        if hi >= limit:
            return None
        lo, hi = hi, min(2 * hi, limit)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if crossed(mid) else (mid, hi)
    return int(hi)


def confidence_band(s, n, level, ab):
    """``(lower, upper)``: the rates ``theta`` whose martingales have not crossed ``level`` with
    ``s`` violations in ``n`` trials, ``{theta: log M+(theta) < level and log M-(theta) < level}``
    (prior ``ab`` truncated at ``theta``), for plots.  With ``level = log(m/alpha)`` the
    one-sided bounds match `sequential_verdict`: ``lower > theta0`` exactly when ``log M+ >= level``
    at ``theta0`` (the same prior).  Each bound is the root (`scipy.optimize.brentq`) between the
    observed rate ``s/n`` (where ``log M <= 0``) and 0 or 1; ``(0, 1)`` for ``n = 0``.  The prior
    is the test's, concentrated near ``theta0``: the band is tight near ``theta0``, where the
    verdict is decided, and loose for rates far from it (e.g. ``[0.14, 0.73]`` for 75 of 200)."""
    s, n = int(s), int(n)
    if n <= 0:
        return 0.0, 1.0
    eps = 1e-12
    rate = min(max(s / n, 2 * eps), 1 - 2 * eps)
    lo = 0.0 if s == 0 else brentq(
        lambda t: float(_log_mixture(s, n, t, True, ab)) - level, eps, rate, xtol=1e-10)
    hi = 1.0 if s == n else brentq(
        lambda t: float(_log_mixture(s, n, t, False, ab)) - level, rate, 1 - eps, xtol=1e-10)
    return float(lo), float(hi)


def pair_counts(episodes_ok, state_viol, valid):
    """``(counts (K, C), trials (K,))`` over the finished episodes (failed ones dropped, as in
    `montecarlo.results.stats.summarize`): ``trials[k]`` episodes reach step ``k``, ``counts[k, i]``
    of them violate constraint ``i`` there."""
    ok = np.asarray(episodes_ok, bool)
    valid = np.asarray(valid, bool)[ok]
    sv = np.asarray(state_viol, bool)[ok] & valid[:, :, None]
    return sv.sum(axis=0), valid.sum(axis=0)


def _num(x):
    return None if x is None or not np.isfinite(x) else float(x)


def sequential_verdict(counts, trials, episodes, theta0, pairs, alpha=DEFAULT_ALPHA, max_episodes=None):
    """The anytime-valid family-wise verdict (module docstring) from ``counts (K, C)`` and
    ``trials`` (broadcast to ``counts``) after ``episodes`` episodes, with ``pairs = m`` fixed up
    front (at least the pairs with trials) and the campaign's budget ``max_episodes`` (None: no
    budget, only pairs without any trial are under-sampled).

    Returns ``verdict`` ("violated", "holds", "inconclusive"), ``interval: "anytime-valid"``,
    ``pairs``, ``pair_confidence = 1 - alpha/m``, ``alpha``, ``threshold``, ``prior``; ``worst``
    ``(k, i)`` the pair with the largest ``log M+`` (ties: the larger rate) with ``worst_rate``,
    ``worst_trials``, ``worst_log_m_plus`` and its band ``worst_lower``/``worst_upper``;
    ``min_log_m_minus`` over the decidable pairs; ``min_trials`` (``n_min``), ``decidable``,
    ``undersampled`` (``m - decidable``) and ``undersampled_from_step`` (the first step with an
    under-sampled pair that has trials, else the first step without trials; steps are reached by
    fewer and fewer episodes, so these are the pairs from that step on); ``episodes_to_settle``
    None (kept for the fixed-n key set).
    """
    counts = np.asarray(counts, float)
    if counts.ndim != 2:
        raise ValueError(f"counts must be (steps, constraints), got shape {counts.shape}")
    trials = np.broadcast_to(np.asarray(trials, float), counts.shape)
    tested = trials > 0
    m = int(pairs)
    if tested.sum() > m:
        raise ValueError(f"pairs = {m} is fewer than the {int(tested.sum())} pairs with trials")
    ab = prior(theta0)
    level = threshold(m, alpha)
    n_min = min_trials_to_hold(theta0, level, ab)
    out = {"verdict": "inconclusive", "interval": "anytime-valid", "test": TEST, "pairs": m,
           "pair_confidence": 1.0 - alpha / m, "alpha": float(alpha), "threshold": level, "prior": list(ab),
           "worst": None, "worst_rate": None, "worst_trials": None, "worst_log_m_plus": None,
           "worst_lower": None, "worst_upper": None, "min_log_m_minus": None, "min_trials": n_min,
           "decidable": 0, "undersampled": m, "undersampled_from_step": None, "episodes_to_settle": None}
    if not tested.any():
        return out
    lp = np.where(tested, log_m_plus(counts, np.maximum(trials, 1), theta0, ab), -np.inf)
    lm = np.where(tested, log_m_minus(counts, np.maximum(trials, 1), theta0, ab), -np.inf)
    rate = np.divide(counts, trials, out=np.zeros_like(counts), where=tested)
    grow = trials * (max_episodes / max(episodes, 1)) if max_episodes is not None else np.where(tested, np.inf, 0)
    decidable = (trials >= n_min) | (grow >= n_min)
    j = np.lexsort((rate.ravel(), lp.ravel()))[-1]
    k, i = np.unravel_index(j, counts.shape)
    lower, upper = confidence_band(counts[k, i], trials[k, i], level, ab)
    n_dec = int(decidable.sum())
    under = np.nonzero((~decidable & tested).any(axis=1))[0]
    first_under = int(under[0]) if under.size else (int(np.nonzero(tested.any(axis=1))[0][-1]) + 1
                                                      if n_dec < m else None)
    out.update(worst=(int(k), int(i)), worst_rate=float(rate[k, i]), worst_trials=int(trials[k, i]),
               worst_log_m_plus=float(lp[k, i]), worst_lower=lower, worst_upper=upper,
               min_log_m_minus=_num(lm[decidable].min()) if n_dec else None, decidable=n_dec,
               undersampled=m - n_dec, undersampled_from_step=first_under)
    if lp[k, i] >= level:
        out["verdict"] = "violated"
    elif n_dec and np.all(lm[decidable] >= level):
        out["verdict"] = "holds"
    return out


def prefix_summary(store, method, n, p, state_names, pairs, alpha=DEFAULT_ALPHA, max_episodes=None, arrays=None):
    """``method``'s summary (`montecarlo.results.stats.summarize`) over its episodes ``0 .. n-1``
    (which must all be in ``store``), with the verdict replaced by `sequential_verdict` (its worst
    pair named ``[k, name]``).  Later episodes in the store are ignored: the test sees episodes in
    index order only.  ``arrays``: the method's `Store.arrays`, when the caller has read them."""
    a = store.arrays(method) if arrays is None else arrays
    sel = a["index"] < n
    if int(sel.sum()) != n:
        raise ValueError(f"{method}: episodes 0..{n - 1} are not all in the store ({int(sel.sum())} of {n})")
    args = {key: a[key][sel] for key in SUMMARIZE_KEYS}
    summary = label_crude(summarize(**args, p=p, state_names=state_names, confidence=1.0 - alpha))
    counts, trials = pair_counts(args["episodes_ok"], args["state_viol"], args["valid"])
    vd = sequential_verdict(counts, trials[:, None], n, 1.0 - p, pairs, alpha, max_episodes)
    if vd["worst"] is not None:
        vd["worst"] = [vd["worst"][0], state_names[vd["worst"][1]]]
    summary.update(verdict=vd["verdict"], verdict_detail=vd)
    return summary


def sequential_summary(store, method, state, p, state_names, arrays=None):
    """What a sequential campaign reports for ``method``: `prefix_summary` over the episodes its test
    looked at (``state``: the stored `STATE_KEY` entry), with ``stopping = {rule: "until-settled",
    decided_at_episode}``; ``arrays`` as for `prefix_summary`."""
    ms = state["methods"][method]
    s = prefix_summary(store, method, int(ms["episodes"]), p, state_names, state["pairs"], state["alpha"],
                       state.get("max_episodes"), arrays)
    s["stopping"] = {"rule": UNTIL_SETTLED, "decided_at_episode": ms["decided_at_episode"]}
    return s


def mark_fixed_n(summary):
    """Label a fixed-n summary (`montecarlo.results.stats.summarize`): ``stopping = {rule: "fixed-n",
    decided_at_episode}`` (the episode count, None when inconclusive) and the verdict's interval
    kind ``exact`` (Clopper-Pearson).  Returns ``summary``."""
    settled = summary["verdict"] in ("holds", "violated")
    summary["stopping"] = {"rule": FIXED_N,
                           "decided_at_episode": summary["episodes"] + summary["failed_episodes"] if settled else None}
    summary["verdict_detail"]["interval"] = "exact"
    return summary
