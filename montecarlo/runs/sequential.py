"""``cilqg validate SCENARIO --until-settled [--max-episodes N] [--batch B]``: run each method's
episodes in batches until its anytime-valid verdict (`montecarlo.results.sequential`) settles.

The loop: every method still open gets ``B`` more episodes (`run_campaign` with ``episodes = n + B``,
``resume=True`` and ``methods`` the open ones: the campaign keys episodes by index alone and runs
only the missing ones, so results stay deterministic and resumable), then its verdict is recomputed
from the store over episodes ``0 .. n+B-1`` -- in index order, whatever the completion order inside
the batch.  A method stops as soon as its verdict is "violated" or "holds", or at ``N`` episodes
(then "inconclusive").

What was decided and when is kept in the run's metadata under ``sequential`` (`KEY`), written after
every batch::

    {"test", "alpha", "pairs", "theta0", "prior", "threshold", "min_trials", "batch", "max_episodes",
     "methods": {method: {"rule": "until-settled", "alpha", "verdict", "decided_at_episode", "episodes",
                          "history": [{"n", "verdict", "worst": [k, name], "worst_rate",
                                       "worst_log_m_plus", "min_log_m_minus", "undersampled"}, ...]}}}

``alpha`` and ``pairs`` (every (step, constraint) pair of an episode) are fixed by the first call and
reused on resume: the test may be continued (``--until-settled --resume --out DIR``, also with a
larger ``--max-episodes``), never re-tuned.  Episodes already in the store (an interrupted batch, an
earlier fixed-n campaign) are used as they come in index order, and are not run again.
"""
import sys
import time


from ..errors import UsageError
from ..names import state_constraint_names
from ..results.sequential import (DEFAULT_ALPHA, STATE_KEY, TEST, UNTIL_SETTLED, min_trials_to_hold, prefix_summary,
                                  prior, threshold)
from ..results.store import Store, has_store
from ..results.weighted import run_summary
from .campaign import _check_episodes, _check_int, _plan, _resume_hint, run_campaign

__all__ = ["run_until_settled", "stops_when_settled", "DEFAULT_MAX_EPISODES", "DEFAULT_BATCH", "KEY"]

DEFAULT_MAX_EPISODES = 20000
DEFAULT_BATCH = 200
KEY = STATE_KEY


def _new_state(scenario):
    """The ``sequential`` entry of a campaign starting now: ``pairs`` = every (step, constraint)
    pair of an episode, fixed before any data."""
    theta0 = 1.0 - scenario.p
    pairs = int(scenario.episode_steps) * len(state_constraint_names(scenario))
    level = threshold(pairs, DEFAULT_ALPHA)
    return {"test": TEST, "alpha": DEFAULT_ALPHA, "pairs": pairs, "theta0": theta0, "prior": list(prior(theta0)),
            "threshold": level, "min_trials": min_trials_to_hold(theta0, level), "methods": {}}


def _method_state(state, method):
    """``method``'s entry of ``state["methods"]`` (created, not started, if missing)."""
    return state["methods"].setdefault(method, {"rule": UNTIL_SETTLED, "alpha": state["alpha"],
                                                "verdict": "inconclusive", "decided_at_episode": None,
                                                "episodes": 0, "history": []})


def _is_open(ms, max_episodes):
    return ms["decided_at_episode"] is None and ms["episodes"] < max_episodes


def _look(store, method, n, scenario, state_names, state, max_episodes):
    """Evaluate ``method`` on episodes ``0 .. n-1``; record the look in ``state``; the summary."""
    s = prefix_summary(store, method, n, scenario.p, state_names, state["pairs"], state["alpha"], max_episodes)
    vd, ms = s["verdict_detail"], _method_state(state, method)
    ms["history"].append({"n": n, "verdict": vd["verdict"], "worst": vd["worst"], "worst_rate": vd["worst_rate"],
                          "worst_log_m_plus": vd["worst_log_m_plus"], "min_log_m_minus": vd["min_log_m_minus"],
                          "undersampled": vd["undersampled"]})
    ms.update(episodes=n, verdict=vd["verdict"])
    if vd["verdict"] != "inconclusive":
        ms["decided_at_episode"] = n
    return s


def _progress_line(n, method, s, level):
    vd = s["verdict_detail"]
    lp, lm = vd["worst_log_m_plus"], vd["min_log_m_minus"]
    return (f"until-settled {method} at {n} episodes: {vd['verdict']} (max log M+ "
            f"{'-' if lp is None else f'{lp:.2f}'}, min log M- {'-' if lm is None else f'{lm:.2f}'}, "
            f"threshold {level:.2f}, {vd['undersampled']} pairs under-sampled)")


def run_until_settled(scenario_arg, methods=None, max_episodes=None, batch=None, jobs=None, seed=None, out=None,
                      resume=False, log=None, backend="loky", scheduler=None, on_workers_lost=None, progress=True,
                      announce=None, argv=None, episodes=None):
    """Run (or continue, ``resume``) a sequential campaign; return the `run_campaign` ``--json``
    dict with each method's summary over the episodes its test used, the anytime-valid verdict and
    ``stopping = {rule: "until-settled", decided_at_episode}``.  ``max_episodes`` per method
    (default `DEFAULT_MAX_EPISODES`), ``batch`` episodes per look (default `DEFAULT_BATCH`), both
    defaulting to the stored values on resume; the other arguments as for `run_campaign`.  Bad input
    raises `UsageError` before anything is written; on Ctrl-C the looks so far are kept and the
    command to continue is printed.  ``episodes`` must be None (the count is what the test decides)."""
    t0 = time.perf_counter()
    if episodes is not None:
        raise UsageError("--episodes cannot be combined with --until-settled (use --max-episodes)")
    max_episodes = _check_int("--max-episodes", max_episodes, 1)
    batch = _check_int("--batch", batch, 1)
    if log is not None and str(log).strip().startswith("sample:"):
        raise UsageError("--log sample:K cannot be combined with --until-settled (the episode count is not fixed); "
                         "use none, violations or all")
    plan = _plan(scenario_arg, methods, None, jobs, seed, out, resume, log, backend, scheduler,
                 on_workers_lost)  # validates all
    scenario, stored = plan["scenario"], plan["stored"]
    if plan["estimator"]["name"] != "crude":
        raise UsageError(f"--until-settled: the campaign in {str(plan['run_dir'])!r} is importance-sampled "
                         "(--estimator is); its anytime-valid test is for crude episodes")
    if resume and str((stored or {}).get("log_policy", "")).startswith("sample:"):
        raise UsageError("--until-settled --resume: the stored --log sample:K needs a fixed episode count")
    if not state_constraint_names(scenario):
        raise UsageError(f"--until-settled: scenario {scenario.name!r} has no obstacle, so no state constraint to test "
                         "and no verdict to settle; run it with --episodes N for its other rates")
    state = dict((stored or {}).get(KEY) or {})
    max_episodes = max_episodes or state.get("max_episodes") or DEFAULT_MAX_EPISODES
    batch = batch or state.get("batch") or DEFAULT_BATCH
    state = {**(state or _new_state(scenario)), "batch": batch, "max_episodes": max_episodes}
    names = state_constraint_names(scenario)
    _check_episodes(max_episodes, scenario)
    run_dir = plan["run_dir"]
    methods = plan["methods"]
    for m in methods:
        _method_state(state, m)
    looked = {m: state["methods"][m]["episodes"] for m in methods}
    beyond = [f"{m} {n}" for m, n in looked.items() if n > max_episodes]
    if beyond and (progress if announce is None else announce):
        print(f"--max-episodes {max_episodes} is below the episodes the test has looked at ({', '.join(beyond)}): "
              "none is removed, and their verdicts stay those of their last look", file=sys.stderr)
    last, n_run, is_resume, first = None, 0, resume, True
    try:
        while True:
            open_ = [m for m in methods if _is_open(state["methods"][m], max_episodes)]
            if not open_:
                break
            targets = {m: min(state["methods"][m]["episodes"] + batch, max_episodes) for m in open_}
            for target in sorted(set(targets.values())):
                group = [m for m in open_ if targets[m] == target]
                if not is_resume or not _stored_prefix(run_dir, group, target):
                    last = run_campaign(scenario_arg, group, target, jobs, plan["seed"], run_dir, resume=is_resume,
                                        log=log, backend=backend, scheduler=scheduler,
                                        on_workers_lost=on_workers_lost, progress=progress,
                                        announce=announce if n_run == 0 else False, argv=argv, meta={KEY: state},
                                        batch_of={"episodes_run": n_run, "first": first})
                    first = False
                    n_run += last["episodes_run"]
                    is_resume = True
                with Store(run_dir) as st:
                    for m in group:
                        s = _look(st, m, target, scenario, names, state, max_episodes)
                        if progress:
                            print(_progress_line(target, m, s, state["threshold"]), file=sys.stderr)
                    st.write_run({KEY: state})
    except KeyboardInterrupt as exc:
        if not getattr(exc, "resume_hint_printed", False):  # interrupted between two batches
            print("sequential campaign interrupted; resume with: "
                  f"{_resume_hint(scenario_arg, plan, backend, scheduler)}", file=sys.stderr)
            exc.resume_hint_printed = True
        raise
    return _result(run_dir, scenario, state, methods, plan, last, n_run, time.perf_counter() - t0, backend)


def stops_when_settled(out):
    """True if the run directory ``out`` holds a store whose run stops when its verdict is settled
    (its test's state, stored before its first episode): its ``--resume`` continues that test."""
    if out is None or not has_store(out):
        return False
    with Store(out, readonly=True) as st:
        return isinstance(st.run_meta().get(KEY), dict)


def _stored_prefix(run_dir, methods, n):
    """True if episodes ``0 .. n-1`` of every method are in the store already."""
    with Store(run_dir) as st:
        return all(set(range(n)) <= st.finished(m) for m in methods)


def _result(run_dir, scenario, state, methods, plan, last, n_run, elapsed, backend):
    """The ``--json`` dict: `run_campaign`'s fields, each method summarised over its test's episodes."""
    out = {}
    with Store(run_dir) as st:
        meta = st.run_meta()
        for m in methods:
            out[m] = run_summary(st, m, {**meta, KEY: state}, scenario)  # validate's and compare's summary
        store_file = str(st.path)
    return {
        "run_dir": str(run_dir), "store": store_file, "scenario": scenario.name, "p": scenario.p,
        "seed": int(meta["seed"]), "episodes": max(state["methods"][m]["episodes"] for m in methods),
        "episodes_run": n_run, "elapsed_s": elapsed,
        "episodes_per_s": n_run / elapsed if n_run and elapsed > 0 else None,
        "backend": last["backend"] if last else backend, "jobs": last["jobs"] if last else plan["jobs"],
        "log_policy": meta.get("log_policy"),
        "methods": out,
    }
