"""The summary of an importance-sampled method (``--estimator is``), in the keys of a crude one.

`weighted_summary` starts from `montecarlo.results.stats.summarize` of the stored episodes (their
counts, solve times and replan mix, which describe the episodes as run) and replaces every
probability by its importance-sampling estimate under the episodes' stored log-weights
(`montecarlo.results.rare.is_estimate`):

* ``step_violation``: the worst (step, constraint) pair, the one of largest estimate, with the
  upper end of its two-sided asymptotic 95 % interval; ``episode_violation``: the any-violation
  estimate of the union (Owen, Maximov & Chertkov 2019); ``rate_intervals``: both intervals, of
  kind ``asymptotic`` (`montecarlo.results.stats.rate_intervals`); ``collision_rate``: the same for a collision;
  ``per_step``: each step's largest pair estimate and its upper bound;
* ``time_average_violation``, ``control_violation_rate``, ``nees.mean``: self-normalised
  weighted means (``nees.band95`` is None: the chi-square band is for unweighted episodes);
* the verdict tests every pair against ``target = 1 - p`` at the Šidák pair confidence, as the
  crude one does, with the asymptotic intervals (``verdict_detail.interval = "asymptotic"``):
  "violated" if a usable pair's lower bound exceeds the target, "holds" if every pair's upper
  bound is below it; and *no verdict* (None, ``no_verdict`` says why) when the worst pair's
  estimate is not usable (failure ESS < 100 or relative SE > 10 %) or an episode failed (leaving
  it out can bias the estimate).  A pair no weighted episode violated has estimate 0: it is judged
  only as well as the proposal aims at it (``estimator.proposal``: the pairs aimed at and the
  fitted probability ``left_out`` of the others).

``estimator`` = ``{name: "is", ess: {worst_pair: {failure, weight}, any: {failure, weight}},
worst_pair, any, proposal}`` (the full `is_estimate` dicts of the worst pair and the union).
"""
import numpy as np

from .rare import INSUFFICIENT, MAX_RELATIVE_SE, MIN_FAILURE_ESS, is_estimate
from .sequential import STATE_KEY, sequential_summary
from .stats import (NO_STATE_CONSTRAINTS, SUMMARIZE_KEYS, arrays_summary, limited_commands, progress_summary,
                    rate_intervals, sidak, summarize)
from ..words import counted

__all__ = ["weighted_summary", "is_weighted", "method_weighted_summary", "run_summary", "ASYMPTOTIC"]

ASYMPTOTIC = "asymptotic"


def _ess(est):
    return {"failure": est["failure_ess"], "weight": est["weight_ess"]}


def _weighted_mean(x, mask, w):
    """``sum w x / sum w`` over ``mask & isfinite(x)`` (``w`` per episode), None when empty."""
    sel = mask & np.isfinite(x)
    ww = np.where(sel, w.reshape((-1,) + (1,) * (x.ndim - 1)), 0.0)
    tot = float(ww.sum())
    return float(np.sum(ww * np.where(sel, x, 0.0)) / tot) if tot > 0 else None


def _refusal(worst, est, failed):
    if failed:
        return f"{counted(failed, 'episode')} failed (leaving them out can bias the estimate); {INSUFFICIENT}"
    if worst is None:
        return f"no weighted episode violated any constraint; {INSUFFICIENT}"
    rel = "-" if est["relative_se"] is None else f"{100 * est['relative_se']:.1f} %"
    return (f"worst pair k={worst[0]} {worst[1]}: {INSUFFICIENT} (failure ESS {est['failure_ess']:.1f}, needs "
            f">= {MIN_FAILURE_ESS:g}; relative SE {rel}, needs <= {100 * MAX_RELATIVE_SE:g} %)")


def is_weighted(meta):
    """True if the run's metadata says its episodes are importance-sampled (``estimator.name = "is"``)."""
    return ((meta or {}).get("estimator") or {}).get("name") == "is"


def method_weighted_summary(store, method, meta, p=None, state_names=None, confidence=0.95, arrays=None):
    """`weighted_summary` of ``method``'s episodes in ``store`` (``meta``: the run's metadata, whose
    ``estimator.proposals`` describe each method's proposal; ``p``/``state_names`` default to it;
    ``arrays``: the method's `Store.arrays`, when the caller has read them)."""
    return weighted_summary(store.arrays(method) if arrays is None else arrays, store.weights(method),
                            float(meta["p"] if p is None else p),
                            meta["state_names"] if state_names is None else state_names,
                            meta["estimator"]["proposals"][method], confidence)


def run_summary(store, method, meta, scenario, arrays=None):
    """The summary of ``method`` in a run's ``store`` that ``cilqg validate`` prints (and ``cilqg
    compare`` shows): `method_weighted_summary` for an importance-sampled run, the until-settled
    test's `sequential_summary` (over the episodes it looked at) for a run that stops when settled,
    else the crude `arrays_summary` with the ``scenario``'s progress (``meta``: the run's metadata;
    ``arrays``: the method's `Store.arrays`, read here once if not given)."""
    state = meta.get(STATE_KEY)
    a = store.arrays(method) if arrays is None else arrays
    if is_weighted(meta):
        s, looked = method_weighted_summary(store, method, meta, p=scenario.p, arrays=a), None
    elif isinstance(state, dict) and method in (state.get("methods") or {}):
        s = sequential_summary(store, method, state, scenario.p, meta["state_names"], arrays=a)
        looked = int(state["methods"][method]["episodes"])
    else:
        return arrays_summary(a, p=scenario.p, state_names=meta["state_names"], scenario=scenario)
    # the progress of the episodes as drawn (those the test looked at)
    sel = np.ones(len(a["index"]), bool) if looked is None else np.asarray(a["index"]) < looked
    s["progress"] = progress_summary(a["episodes_ok"][sel], a["valid"][sel], scenario.episode_steps, scenario.dt)
    s["commands_limited"] = limited_commands(a["episodes_ok"][sel], a["valid"][sel], a["control"][sel], scenario)
    return s


def weighted_summary(arrays, weights, p, state_names, proposal, confidence=0.95):
    """One importance-sampled method's summary (module docstring).  ``arrays``: `Store.arrays` of the
    method; ``weights``: its `Store.weights` ``(index, log_weight, component)``; ``proposal``: what
    the run's metadata keeps of its proposal (`montecarlo.runs.importance.SHOWN`)."""
    s = summarize(**{key: arrays[key] for key in SUMMARIZE_KEYS}, p=p, state_names=state_names,
                  confidence=confidence)
    ok = np.asarray(arrays["episodes_ok"], bool)
    index = np.asarray(arrays["index"])[ok]
    by_index = dict(zip(weights[0].tolist(), weights[1].tolist()))
    missing = [int(i) for i in index if int(i) not in by_index]
    if missing:
        raise ValueError(f"episode {missing[0]} of an importance-sampled campaign has no stored weight")
    log_w = np.array([by_index[int(i)] for i in index], float)
    w = np.exp(log_w)
    valid = np.asarray(arrays["valid"], bool)[ok][:, 1:]
    ind = np.asarray(arrays["state_viol"], bool)[ok][:, 1:, :] & valid[:, :, None]
    E, K, C = ind.shape
    failed, target = s["failed_episodes"], 1.0 - p
    s["rate_intervals"] = rate_intervals(None, None, ASYMPTOTIC)
    s["estimator"] = {"name": "is", "ess": None, "worst_pair": None, "any": None,
                      "proposal": {key: proposal.get(key) for key in ("components", "alpha0", "aimed", "left_out",
                                                                      "pilot")}}
    s["stopping"] = {"rule": "fixed-n", "decided_at_episode": None}
    if E < 2 or C == 0:
        s.update(verdict=None, no_verdict=(NO_STATE_CONSTRAINTS if C == 0 else
                                           f"{counted(E, 'measured episode')}: {INSUFFICIENT}"))
        s["verdict_detail"].update(verdict=None, interval=ASYMPTOTIC)
        return s

    tested = valid.any(axis=0)                                    # (K,) steps some episode reached
    m = int(tested.sum()) * C
    c = sidak(confidence, m)
    pairs = {(k, i): (is_estimate(ind[:, k, i], log_w, confidence), is_estimate(ind[:, k, i], log_w, c))
             for k in range(K) if tested[k] for i in range(C)}
    any_est = is_estimate(ind.any(axis=(1, 2)), log_w, confidence)
    col = np.asarray(arrays["collision"], bool)[ok][:, 1:] & valid
    worst_key = max(pairs, key=lambda key: (pairs[key][0]["estimate"], pairs[key][0]["failure_ess"]))
    worst95, worst_c = pairs[worst_key]
    worst = None if worst95["estimate"] <= 0 else [worst_key[0] + 1, state_names[worst_key[1]]]

    usable = worst is not None and worst95["usable"] and not failed
    reason = None if usable else _refusal(worst, worst95, failed)
    verdict = None
    if usable:
        if any(e["usable"] and e["interval"][0] > target for _, e in pairs.values()):
            verdict = "violated"
        elif all(e["interval"][1] <= target for _, e in pairs.values()):
            verdict = "holds"
        else:
            verdict = "inconclusive"
    s["verdict"] = verdict
    if verdict in ("holds", "violated"):
        s["stopping"]["decided_at_episode"] = E + failed
    if reason:
        s["no_verdict"] = reason
    s["verdict_detail"] = {"verdict": verdict, "interval": ASYMPTOTIC, "pairs": m, "pair_confidence": c,
                           "worst": worst, "worst_rate": worst95["estimate"], "worst_lower": worst_c["interval"][0],
                           "worst_upper": worst_c["interval"][1], "episodes_to_settle": None, "reason": reason}
    s["step_violation"] = {"max_rate": worst95["estimate"] if worst else None,
                           "max_rate_upper95": worst95["interval"][1] if worst else None,
                           "worst_step": worst[0] if worst else None, "worst_constraint": worst[1] if worst else None}
    s["episode_violation"] = {"rate": any_est["estimate"], "lower95": any_est["interval"][0],
                              "upper95": any_est["interval"][1], "violations": any_est["failures"]}
    s["rate_intervals"] = rate_intervals(any_est["interval"], worst95["interval"] if worst else None, ASYMPTOTIC)
    s["collision_rate"] = is_estimate(col.any(axis=1), log_w, confidence)["estimate"]
    s["time_average_violation"] = _weighted_mean(ind.any(axis=2).astype(float), valid, w)
    cv = np.asarray(arrays["control_viol"], bool)[ok][:, 1:, :].any(axis=2)
    s["control_violation_rate"] = _weighted_mean(cv.astype(float), valid, w)
    s["nees"] = {"mean": _weighted_mean(np.asarray(arrays["nees"], float)[ok][:, 1:], valid, w), "band95": None}
    rates, uppers = [None] * (K + 1), [None] * (K + 1)
    for k in range(K):
        if tested[k]:
            i = max(range(C), key=lambda j: pairs[(k, j)][0]["estimate"])
            rates[k + 1], uppers[k + 1] = pairs[(k, i)][0]["estimate"], pairs[(k, i)][0]["interval"][1]
    s["per_step"].update(violation_rate=rates, upper95=uppers)
    s["estimator"].update(ess={"worst_pair": _ess(worst95), "any": _ess(any_est)}, worst_pair=worst95, any=any_est)
    return s
