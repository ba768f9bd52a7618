"""``cilqg validate``: a closed-loop Monte Carlo validation campaign, resumable, in parallel.

::

    cilqg validate SCENARIO [--methods cilqg,cilqr,gbsp,open-cilqg] [--episodes N] [--jobs J]
                   [--seed S] [--out DIR] [--resume] [--log none|violations|sample:K|all]
                   [--backend loky|dask] [--scheduler ADDRESS] [--on-workers-lost wait|stop[:S]] [--json]
                   [--estimator crude|is [--pilot N]]

Every (method, episode index) pair is one work unit; episode ``i`` meets the noise of
``(seed, i)`` whatever the method or the worker (common random numbers), so results do not depend
on ``--jobs``, the backend or interruptions.  Units not yet in the store are grouped into
batches of one method (up to `MAX_BATCH` episodes) and run in worker processes (joblib/loky, or
Dask); the parent commits every finished episode to the store (`montecarlo.results.store`, one
transaction per episode) as it arrives.  Ctrl-C (and SIGTERM, which the command line turns into
the same) stops dispatching, keeps what is committed and prints how to resume (``--resume --out
DIR`` and the flags that chose the backend: only the missing pairs run); the workers also exit
by themselves when the parent dies.  The statistics are always computed from the store, so a
resumed run reports all its episodes, and the episodes a run committed are counted there too.

Before anything is written: every flag is checked, the run directory must be writable (the
default ``logs/<scenario>-<UTC time>`` uses the scenario's name made a safe path component), a
resumed store must be writable, ``--episodes`` is at most `MAX_EPISODES` and what the statistics
can hold in this machine's memory, and ``--jobs`` is clamped to the usable cores and to the
episodes to run (the clamp is printed).

Resuming: the scenario text and the seed must be the stored ones (``--seed`` defaults to the
stored seed); ``--methods``/``--episodes``/``--log`` default to the stored values and may extend
the campaign (the run's metadata then lists the union of the methods and the largest episode
count).

Importance sampling (``--estimator is``, `montecarlo.runs.importance`): before anything is written
each method's proposal is fitted on a pilot (or, on resume, read back from the run directory); the
tasks carry it, the workers run the episodes with its shifted noise, and the parent commits each
episode's log-weight and mixture component with it; the summaries are then the weighted ones
(`montecarlo.results.weighted`).

Recording (``--log``): ``none``; ``violations`` (episodes with a state-constraint violation or a
collision); ``sample:K`` (the same K indices for every method, ``default_rng(seed).choice(
episodes, K, replace=False)``); ``all``.  Recordings (`montecarlo.recording.recorders.record_episode`,
``DIR/episodes/<method>-<index>.{mcap,rrd}``) are written by the worker when it shares the
parent's file system (loky, local Dask cluster), else by the parent; the episode row points to
them only once they exist.  A campaign that stops (Ctrl-C, a crash) removes, once its workers are
gone, the recordings of the episodes it did not commit, and a resume those a killed run left
(`montecarlo.recording.catalog.remove_unstored_recordings`): every recording has its row.
Episodes always run with ``keep_plans=True`` (the one-step-ahead prediction the store keeps comes
from the plan); the plan arrays are cut down to the first two rows in the worker unless the
episode is recorded by the parent.
"""
import contextlib
import datetime as _dt
import os
import platform
import shlex
import sys
import time

import numpy as np

from cilqg.problem import METHODS
from scenarios.loader import builtin_names, load, loads, same_values

from .. import package_version
from ..errors import CampaignAborted, UsageError
from ..names import method_names, state_constraint_names
from ..recording.catalog import remove_unstored_recordings
from ..records import EPISODE_OK
from ..results.store import Store, has_store, store_path
from ..results.weighted import run_summary
from ..warmup import warm_up
from ..words import counted
from .backends import (BACKENDS, batch_size, batches, iter_inprocess, iter_loky, parse_workers_lost, start_dask,
                       usable_cores)
from .importance import check_estimator, meta_value, prepare_aims, save_aims, scenario_sha256
from .policy import parse_log_policy
from .progress import Progress
from .rundir import check_path_text, check_resumable, check_writable, create_store, default_run_dir
from .worker import Task, record

__all__ = ["run_campaign", "DEFAULT_EPISODES", "DEFAULT_SEED", "MAX_EPISODES", "STATS_BYTES_PER_STEP"]

DEFAULT_EPISODES = 1000
DEFAULT_SEED = 0
#: Episodes per method at most: the store keeps every step of every episode (~400 bytes a step on
#: disk) and the statistics read one method's steps into memory at once.
MAX_EPISODES = 1_000_000
#: Peak memory of the statistics per stored step (measured: ~1.5 kB); with the scenario's episode
#: length it bounds ``--episodes`` by this machine's memory before anything is written.
STATS_BYTES_PER_STEP = 1600


def _check_int(flag, value, minimum):
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise UsageError(f"{flag}: expected an integer, got {value!r}")
    if value < minimum:
        raise UsageError(f"{flag} must be >= {minimum}, got {value}")
    return int(value)


def _physical_memory():
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, OSError, ValueError):
        return None


def _check_episodes(episodes, scenario):
    """`MAX_EPISODES`, and the statistics' memory (`STATS_BYTES_PER_STEP`) against this machine's."""
    if episodes > MAX_EPISODES:
        raise UsageError(f"--episodes {episodes}: at most {MAX_EPISODES} per method (every step of every episode is "
                         "stored, and the statistics read one method's steps into memory)")
    memory = _physical_memory()
    steps = max(1, int(scenario.episode_steps))
    if memory and episodes * steps * STATS_BYTES_PER_STEP > memory:
        fit = memory // (steps * STATS_BYTES_PER_STEP)
        raise UsageError(f"--episodes {episodes}: the statistics of {episodes} episodes of up to {steps} steps need "
                         f"~{episodes * steps * STATS_BYTES_PER_STEP / 2**30:.0f} GiB of memory, this machine has "
                         f"{memory / 2**30:.0f} GiB: at most {fit} episodes per method here")


def _resume_hint(scenario_arg, plan, backend, scheduler):
    """The command that resumes this run: its scenario (a file as an absolute path), ``--out``, and
    the flags that chose where it runs (``--jobs``, ``--backend``, ``--scheduler``,
    ``--on-workers-lost``); methods, episodes, seed and ``--log`` are stored."""
    scen = str(scenario_arg)
    if scen not in builtin_names() and os.path.isfile(scen):
        scen = os.path.abspath(scen)
    words = ["cilqg", "validate", scen, "--resume", "--out", str(plan["run_dir"])]
    if plan["jobs_arg"] is not None:
        words += ["--jobs", str(plan["jobs_arg"])]
    if backend != "loky":
        words += ["--backend", backend]
    if scheduler:
        words += ["--scheduler", str(scheduler)]
    if plan["on_workers_lost_arg"] is not None:
        words += ["--on-workers-lost", str(plan["on_workers_lost_arg"])]
    return shlex.join(words)


def _check_out(out, resume):
    """The run directory ``--out`` names, absolute; every reason it cannot serve is a `UsageError`."""
    if not resume:
        run_dir = check_writable("--out", out)
        if has_store(run_dir):
            raise UsageError(f"--out {str(run_dir)!r} already holds a campaign store; pass --resume to continue it "
                             "or choose another --out")
        if run_dir.is_dir() and any(run_dir.iterdir()):
            raise UsageError(f"--out {str(run_dir)!r} holds other files and no campaign store; a new campaign "
                             "needs a new or empty folder (its store, recordings and reports go there)")
        return run_dir
    run_dir = check_path_text("--out", out)
    store = store_path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise UsageError(f"--out {str(run_dir)!r} exists and is not a directory")
    if store.exists() and not store.is_file():
        raise UsageError(f"--resume: {str(store)!r} exists and is not a campaign store file")
    if not has_store(run_dir):
        raise UsageError(f"--resume: no campaign store in {str(run_dir)!r} (expected {str(store)!r})")
    check_resumable(run_dir)
    return run_dir


def _plan(scenario_arg, methods, episodes, jobs, seed, out, resume, log, backend, scheduler, on_workers_lost,
          estimator=None, pilot=None):
    """Validate everything and decide what to run; writes nothing.  Returns a dict."""
    methods = None if methods is None else method_names(methods)
    episodes = _check_int("--episodes", episodes, 1)
    jobs_arg = jobs = _check_int("--jobs", jobs, 1)
    seed = _check_int("--seed", seed, 0)
    if backend not in BACKENDS:
        raise UsageError(f"--backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
    if scheduler and backend != "dask":
        raise UsageError("--scheduler needs --backend dask")
    if on_workers_lost is not None and backend != "dask":
        raise UsageError("--on-workers-lost needs --backend dask")
    workers_lost = parse_workers_lost(on_workers_lost)
    if resume and out is None:
        raise UsageError("--resume needs --out DIR (the run directory to continue)")
    run_dir = None if out is None else _check_out(out, resume)
    scenario = load(scenario_arg)
    sha = scenario_sha256(scenario)

    stored, finished, notes = None, {}, []   # notes: printed under the first line
    if resume:
        with Store(run_dir, readonly=True) as st:
            stored = st.run_meta()
            if stored.get("scenario_sha256") != sha:
                if not same_values(stored.get("scenario_text"), scenario.text):
                    raise UsageError(f"--resume: scenario {scenario_arg!r} ({scenario.source}) differs from the one "
                                     f"stored in {str(run_dir)!r} ({stored.get('scenario_name')!r}, sha256 "
                                     f"{str(stored.get('scenario_sha256'))[:12]} vs {sha[:12]})")
                notes.append(f"scenario {scenario.source} differs from the one stored in {str(run_dir)!r} in "
                             "its comments and layout only: the run goes on with the stored text")
                scenario, sha = loads(stored["scenario_text"], source=scenario.source), stored["scenario_sha256"]
            if seed is not None and seed != stored.get("seed"):
                raise UsageError(f"--resume: --seed {seed} differs from the stored seed {stored.get('seed')}")
            seed = int(stored["seed"])
            methods = methods or list(stored.get("methods") or METHODS)
            episodes = episodes or int(stored.get("episodes") or DEFAULT_EPISODES)
            log = log if log is not None else stored.get("log_policy", "none")
            finished = {m: st.finished(m) for m in methods}
    else:
        seed = DEFAULT_SEED if seed is None else seed
        methods = methods or list(METHODS)
        episodes = episodes or DEFAULT_EPISODES
        log = "none" if log is None else log
        run_dir = run_dir or check_writable("--out (default)", default_run_dir(scenario.name))
    _check_episodes(episodes, scenario)
    spec = check_estimator(estimator, pilot, stored, run_dir, scenario)
    policy = parse_log_policy(log, episodes, seed, (stored or {}).get("log_sample") if
                              log == (stored or {}).get("log_policy") else None)
    pending = {m: [i for i in range(episodes) if i not in finished.get(m, ())] for m in methods}

    # Workers: no more than the cores, nor than the episodes to run (each worker runs one at a time).
    n_pending = sum(len(v) for v in pending.values())
    cores = usable_cores()
    wanted = jobs or cores
    jobs = max(1, min(wanted, cores, n_pending))
    if jobs_arg is not None and jobs < jobs_arg and not scheduler:
        why = f"{counted(n_pending, 'episode')} to run" if n_pending <= cores else f"{cores} usable cores"
        notes.append(f"--jobs {jobs_arg} clamped to {jobs} ({why})")
    n_finished = sum(len(v) for v in finished.values())
    if stored is not None and log != stored.get("log_policy", "none") and n_finished:
        notes.append(f"--log {log}: for the {counted(n_pending, 'episode')} this resume runs; the "
                     f"{counted(n_finished, 'stored episode')} are not run again, and the run's own policy stays "
                     f"{stored.get('log_policy', 'none')} (cilqg record re-runs one episode with its recordings)")
    return {"scenario": scenario, "sha": sha, "methods": methods, "episodes": episodes, "jobs": jobs,
            "jobs_arg": jobs_arg, "notes": notes, "seed": seed, "run_dir": run_dir, "stored": stored,
            "policy": policy, "pending": pending, "workers_lost": workers_lost,
            "on_workers_lost_arg": on_workers_lost, "estimator": spec}


def run_campaign(scenario_arg, methods=None, episodes=None, jobs=None, seed=None, out=None, resume=False, log=None,
                 backend="loky", scheduler=None, progress=True, on_episode=None, argv=None, on_workers_lost=None,
                 announce=None, estimator=None, pilot=None, meta=None, batch_of=None):
    """Run (or resume) a campaign and return the ``--json`` dict (statistics from the store).

    ``methods``: list or comma-separated string (default all, or the stored ones on resume);
    ``episodes`` per method (default 1000 / stored, at most `MAX_EPISODES`); ``jobs`` worker
    processes (default all cores; 1 runs in this process; clamped to the cores and to the episodes
    to run); ``seed`` (default 0 / stored); ``out`` the run directory (default
    ``logs/<scenario>-<UTC time>``, the name made a safe path component); ``log`` a ``--log`` value
    (default none / stored); ``on_workers_lost`` (Dask) ``wait``, ``stop`` or ``stop:SECONDS``.
    ``progress``: the bar (on a terminal); ``announce`` (default: ``progress``): the first line on
    stderr, with the absolute run directory, and any clamp of ``jobs``.  ``estimator``: ``crude``
    (default / stored) or ``is``, importance sampling after a ``pilot`` of crude episodes per method
    (`montecarlo.runs.importance`; its proposal is saved in the run directory and reused on resume).
    ``on_episode(method, index, n_done)`` is called after each episode is committed (a
    KeyboardInterrupt raised there acts like Ctrl-C).  User errors raise
    `montecarlo.errors.UsageError` / `scenarios.loader.ScenarioError` before anything is written.
    On Ctrl-C (any KeyboardInterrupt) the committed episodes stay, the resume command is printed on
    stderr and the same exception is re-raised; a crashed worker or a Dask cluster left without
    workers raises `CampaignAborted`.  A method whose every episode failed has ``verdict`` None
    and says why in ``no_verdict``; every method has ``first_error`` (None without failures).
    ``meta``: the caller's entries of the run's metadata, written with the run's own before the first
    episode (the until-settled test's state, so that a resume interrupted in its first batch knows it).
    ``batch_of``: for the batches of `run_until_settled`, ``{"episodes_run": n, "first": bool}``, the
    episodes its invocation ran before this batch: a later batch adds no entry to the run's
    ``resumes``, and the Ctrl-C message counts the invocation's episodes and the whole store.
    """
    t0 = time.perf_counter()
    plan = _plan(scenario_arg, methods, episodes, jobs, seed, out, resume, log, backend, scheduler, on_workers_lost,
                 estimator, pilot)
    plan["batch_of"] = batch_of
    announce = progress if announce is None else announce
    for note in plan["notes"] if announce else ():
        print(note, file=sys.stderr)
    every = list(dict.fromkeys(list((plan["stored"] or {}).get("methods") or []) + plan["methods"]))
    plan["aims"] = prepare_aims(plan["estimator"], plan["scenario"], every, plan["seed"], plan["run_dir"],
                                plan["stored"], announce)   # an is campaign's proposals (its pilots run here)
    dask = start_dask(scheduler, plan["jobs"]) if backend == "dask" else None  # connect before writing anything
    try:
        with contextlib.ExitStack() as closing:   # the store, then the Dask client (and its local cluster)
            if dask is not None:
                closing.callback(dask.close)
            if plan["stored"] is not None:
                remove_unstored_recordings(plan["run_dir"])   # left by a run that was killed before its commits
            store = closing.enter_context(Store(plan["run_dir"]) if plan["stored"] is not None
                                          else create_store(plan["run_dir"]))
            return _execute(store, scenario_arg, plan, backend, scheduler, dask, progress, announce, on_episode,
                            sys.argv if argv is None else argv, t0, meta)
    except BaseException:   # stopped, its workers gone: what they recorded of episodes it did not commit goes
        with contextlib.suppress(Exception):   # never in place of the reason it stopped
            remove_unstored_recordings(plan["run_dir"])
        raise


def _write_meta(store, plan, scenario, argv, workers, backend, extra=None):
    """The run's parameters; ``workers``: how many worker processes run at once (the solve times depend
    on it: workers that share cores slow each other's solves), stored for the run and for each resume;
    ``extra``: the caller's entries (`run_campaign`'s ``meta``)."""
    if extra:
        store.write_run(dict(extra))
    stored = plan["stored"]
    now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    if stored is None:
        store.write_run({
            "scenario_name": scenario.name, "scenario_text": scenario.text, "scenario_sha256": plan["sha"],
            "scenario_source": os.path.abspath(scenario.source) if os.path.isfile(scenario.source) else scenario.source,
            "seed": plan["seed"], "package_version": package_version(),
            "methods": plan["methods"], "episodes": plan["episodes"], "p": scenario.p, "horizon": scenario.horizon,
            "dt": scenario.dt, "state_names": state_constraint_names(scenario), "created": now,
            "machine": {"platform": platform.platform(), "python": platform.python_version(),
                        "cpu_count": os.cpu_count()},
            "argv": list(argv), "log_policy": plan["policy"].spec, "log_sample": sorted(plan["policy"].sample),
            "workers": workers, "backend": backend,
            "store_version": 1, "resumes": []})
        return
    methods = list(dict.fromkeys(list(stored.get("methods") or []) + plan["methods"]))
    episodes = max(int(stored.get("episodes") or 0), plan["episodes"])
    if plan["batch_of"] is not None and not plan["batch_of"]["first"]:   # the same invocation, its next batch
        store.write_run({"methods": methods, "episodes": episodes})
        return
    # the run keeps the recording policy it began with; a resume with another `--log` says so in its own entry
    store.write_run({"methods": methods, "episodes": episodes,
                     "resumes": list(stored.get("resumes") or []) + [{"time": now, "argv": list(argv),
                                                                      "package_version": package_version(),
                                                                      "log_policy": plan["policy"].spec,
                                                                      "workers": workers, "backend": backend}]})


def _method_result(store, method, scenario, meta):
    """`run_summary` of ``method`` (weighted for an ``--estimator is`` run) plus ``first_error`` (the
    error line of its first failed episode, or None); a method without a single measured episode has
    no verdict (None) and ``no_verdict`` says why."""
    s = run_summary(store, method, meta, scenario)
    first = store.failures(method, limit=1)
    s["first_error"] = first[0][2] if first else None
    if s["verdict"] is None and not s["episodes"]:
        s["no_verdict"] = (f"all {s['failed_episodes']} episodes failed: {s['first_error']}" if s["failed_episodes"]
                           else "no episode stored")
    return s


def _stream(tasks, in_process, backend, dask, jobs, plan, say):
    if in_process or not tasks:
        return iter_inprocess(tasks)
    if dask is not None:
        return dask.iterate(tasks, plan["workers_lost"], say)
    return iter_loky(tasks, jobs)


def _execute(store, scenario_arg, plan, backend, scheduler, dask, progress, announce, on_episode, argv, t0,
             extra_meta=None):
    scenario, methods, episodes, jobs, seed, policy, run_dir, pending = (
        plan[k] for k in ("scenario", "methods", "episodes", "jobs", "seed", "policy", "run_dir", "pending"))
    in_process = backend == "loky" and jobs == 1
    workers = dask.workers if dask is not None else jobs
    engine = "in-process" if in_process else backend   # what ran the episodes: `--jobs 1` starts no loky pool
    _write_meta(store, plan, scenario, argv, workers, engine, extra_meta)
    aims = plan["aims"]
    if aims:
        save_aims(run_dir, aims)
        store.write_run({"estimator": meta_value(plan["estimator"], aims, plan["stored"])})
    meta = store.run_meta()
    n_pending = sum(len(v) for v in pending.values())
    n_total = len(methods) * episodes
    stored_before = store.count(methods)  # what this run commits is counted in the store, not in the loop

    size = 1 if in_process else batch_size(n_pending, workers)
    # workers write recordings themselves when they see the parent's file system
    record_dir = str(run_dir) if (dask is None or dask.cluster is not None) else None
    tasks = [Task(scenario.text, scenario.source, m, idx, seed, policy, record_dir,
                  proposal=aims[m].proposal if m in aims else None)
             for m, idx in batches({m: v for m, v in pending.items() if v}, size)]

    if announce:
        where = "in-process" if in_process else counted(workers, f"{backend} worker")
        print(f"validate {scenario.name}: {counted(len(methods), 'method')} x {counted(episodes, 'episode')}, "
              f"{n_pending} to run "
              f"({n_total - n_pending} of them already stored), {where}; run dir {run_dir}", file=sys.stderr)
        if stored_before > n_total - n_pending:   # a resume asking for fewer episodes than the run holds
            held = {m: store.count([m]) for m in methods}
            more = ", ".join(f"{counted(n, 'episode')} of {m}" for m, n in held.items() if n > episodes)
            print(f"--episodes {episodes} is below what this run holds ({more}): none is removed, and the summary "
                  "counts them all", file=sys.stderr)
    bar = Progress(n_total, n_total - n_pending, workers=1 if in_process else min(workers, len(tasks)),
                   enabled=progress and sys.stderr.isatty())
    n_done, interrupted, crashed, stream = 0, None, None, None
    try:
        for m in methods:   # compile (or load) the kernels here first: workers then load the on-disk cache
            if pending[m]:
                warm_up(scenario.problem(), m)
        stream = _stream(tasks, in_process, backend, dask, jobs, plan, bar.write)
        for outcomes in stream:
            failed = 0
            for oc in outcomes:
                res = oc.result
                files, warnings = oc.files, list(oc.warnings)
                if oc.record_here:
                    files, more = record(str(run_dir), scenario, res, seed)
                    warnings += more
                store.write_episode(res, mcap=files.get("mcap"), rrd=files.get("rrd"), weight=oc.weight)
                n_done += 1
                failed += res.status != EPISODE_OK
                for w in warnings:
                    bar.write(f"warning: {w}")
                if on_episode is not None:
                    on_episode(res.method, res.index, n_done)
            bar.update(len(outcomes), failed)
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM made one by the command line
        interrupted = exc
    except Exception as exc:  # a dead worker, a broken pool, a cluster without workers, the disk
        crashed = exc
    finally:
        if stream is not None:
            with contextlib.suppress(BaseException):
                stream.close()
        bar.close()
    stored_now = store.count(methods)
    committed = stored_now - stored_before
    if interrupted is not None or crashed is not None:
        what = "interrupted" if interrupted is not None else f"stopped: {type(crashed).__name__}: {crashed}"
        if plan["batch_of"] is None:
            done, held = committed, f"{stored_now}/{n_total}"
        else:   # an until-settled run: no fixed total
            done, held = plan["batch_of"]["episodes_run"] + committed, f"{store.count()}"
        msg = (f"campaign {what}; {counted(done, 'episode')} of this run committed, {held} in the store "
               f"{store.path}; resume with: {_resume_hint(scenario_arg, plan, backend, scheduler)}")
        if interrupted is not None:
            print(msg, file=sys.stderr)
            interrupted.resume_hint_printed = True  # a caller that runs campaigns in turn need not repeat it
            raise interrupted
        raise CampaignAborted(msg) from crashed
    elapsed = time.perf_counter() - t0

    summaries = {m: _method_result(store, m, scenario, meta) for m in meta["methods"]}
    return {
        "run_dir": str(run_dir), "store": str(store.path), "scenario": scenario.name, "p": scenario.p,
        "seed": seed, "episodes": int(meta["episodes"]), "episodes_run": committed, "elapsed_s": elapsed,
        "episodes_per_s": (committed / elapsed) if committed and elapsed > 0 else None,
        "backend": engine, "jobs": workers, "log_policy": policy.spec, "estimator": plan["estimator"]["name"],
        "failed_episodes": sum(s["failed_episodes"] for s in summaries.values()),
        "methods": summaries,
    }
