"""``cilqg validate``: a closed-loop Monte Carlo validation campaign, resumable, in parallel.

::

    cilqg validate SCENARIO [--methods cilqg,cilqr,gbsp,open-cilqg] [--episodes N] [--jobs J]
                   [--seed S] [--out DIR] [--resume] [--log none|violations|sample:K|all]
                   [--backend loky|dask] [--scheduler ADDRESS] [--json]

Every (method, episode index) pair is one work unit; episode ``i`` meets the noise of
``(seed, i)`` whatever the method or the worker (common random numbers), so results do not depend
on ``--jobs``, the backend or interruptions.  Units not yet in the store are grouped into
batches of one method (up to `MAX_BATCH` episodes) and run in worker processes (joblib/loky, or
Dask); the parent commits every finished episode to the store (`montecarlo.store`, one
transaction per episode) as it arrives.  Ctrl-C stops dispatching, keeps what is committed and
prints how to resume (``--resume --out DIR``: only the missing pairs run).  The statistics are
always computed from the store, so a resumed run reports all its episodes.

Resuming: the scenario text and the seed must be the stored ones (``--seed`` defaults to the
stored seed); ``--methods``/``--episodes``/``--log`` default to the stored values and may extend
the campaign (the run's metadata then lists the union of the methods and the largest episode
count).

Recording (``--log``): ``none``; ``violations`` (episodes with a state-constraint violation or a
collision); ``sample:K`` (the same K indices for every method, ``default_rng(seed).choice(
episodes, K, replace=False)``); ``all``.  Recordings (`montecarlo.recorders.record_episode`,
``DIR/episodes/<method>-<index>.{mcap,rrd}``) are written by the worker when it shares the
parent's file system (loky, local Dask cluster), else by the parent; the episode row points to
them only once they exist.  Episodes always run with ``keep_plans=True`` (the one-step-ahead
prediction the store keeps comes from the plan); the plan arrays are cut down to the first two
rows in the worker unless the episode is recorded by the parent.
"""
import contextlib
import datetime as _dt
import hashlib
import importlib.metadata
import math
import os
import platform
import shlex
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cilqg.problem import METHODS

from .records import EPISODE_ERROR, EPISODE_OK, EpisodeResult
from .store import Store, has_store, store_path

__all__ = ["add_validate_arguments", "run_validate", "run_campaign", "format_table", "LogPolicy",
           "parse_log_policy", "CampaignAborted", "DEFAULT_EPISODES", "MAX_BATCH"]

DEFAULT_EPISODES = 1000
DEFAULT_SEED = 0
MAX_BATCH = 16
BACKENDS = ("loky", "dask")
RECORD_FORMATS = ("mcap", "rrd")
#: Thread-pool sizes pinned to 1 in the workers (one episode per core).
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
               "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS", "NUMBA_NUM_THREADS")


class CampaignAborted(RuntimeError):
    """The campaign stopped on an error that is not the user's (e.g. a worker process died); what
    was committed stays in the store and the message says how to resume."""


def _usage(message):
    from .cli import UsageError
    return UsageError(message)


# ============================================================================ log policy
@dataclass(frozen=True)
class LogPolicy:
    """Which episodes are recorded: ``mode`` in none/violations/sample/all; ``sample`` the indices
    (mode "sample")."""

    mode: str = "none"
    k: int = 0
    sample: frozenset = frozenset()

    @property
    def spec(self):
        return f"sample:{self.k}" if self.mode == "sample" else self.mode

    def maybe(self, index):
        """Could episode ``index`` be recorded (known before it runs)?"""
        return self.mode in ("all", "violations") or (self.mode == "sample" and int(index) in self.sample)

    def wants(self, result):
        """Record this finished episode?"""
        if self.mode == "none" or not result.steps:
            return False
        if self.mode == "violations":
            return bool(result.any_violation or result.any_collision)
        return self.maybe(result.index)


def parse_log_policy(spec, episodes, seed):
    """`LogPolicy` of a ``--log`` value; a bad value is a usage error naming the flag."""
    spec = str(spec).strip()
    if spec in ("none", "violations", "all"):
        return LogPolicy(spec)
    if spec.startswith("sample:"):
        raw = spec[len("sample:"):]
        try:
            k = int(raw)
        except ValueError:
            k = None
        if k is None or k < 1:
            raise _usage(f"--log sample:K: K must be an integer >= 1, got {raw!r}")
        if k > episodes:
            raise _usage(f"--log sample:{k}: K must not exceed the {episodes} episodes per method")
        idx = np.random.default_rng(seed).choice(episodes, k, replace=False)
        return LogPolicy("sample", k, frozenset(int(i) for i in idx))
    raise _usage(f"--log: expected none, violations, sample:K or all, got {spec!r}")


# ============================================================================ worker side
@dataclass(frozen=True)
class _Task:
    """One batch: episodes ``indices`` of ``method`` (everything a worker needs, small to pickle)."""

    text: str
    source: str
    method: str
    indices: tuple
    seed: int
    policy: LogPolicy
    record_dir: str = None  # the worker records into this run directory (None: the parent does)


@dataclass
class _Outcome:
    result: EpisodeResult
    files: dict = field(default_factory=dict)  # {"mcap": relpath, "rrd": relpath} written by the worker
    record_here: bool = False                  # the parent must record it (result keeps its plans)
    warnings: list = field(default_factory=list)


_WORKER_SCENARIO = [None, None]  # (sha256 of the text, Scenario): the scenario of this worker's last task
_THREADS_LIMITED = [False]


def _limit_threads():
    """Pin BLAS pools to one thread in this process (threadpoolctl when installed; the pools
    are also created with the `THREAD_VARS` environment set to 1)."""
    if _THREADS_LIMITED[0]:
        return
    _THREADS_LIMITED[0] = True
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return
    threadpool_limits(1)


def _scenario(text, source):
    from scenarios.loader import loads
    key = hashlib.sha256(text.encode("utf-8")).hexdigest()
    if _WORKER_SCENARIO[0] != key:
        _WORKER_SCENARIO[:] = [key, loads(text, source)]
    return _WORKER_SCENARIO[1]


def _compact(result):
    """Drop what the store does not keep: plans cut to their first two rows, no obstacle arrays."""
    for rec in result.steps:
        if rec.plan_states is not None:
            rec.plan_states = np.array(rec.plan_states[:2])
        if rec.plan_cov is not None:
            rec.plan_cov = np.array(rec.plan_cov[:2])
        rec.obstacle_true = rec.obstacle_mean = rec.obstacle_cov = None
    return result


def _seed_info(seed, index):
    return {"campaign_seed": int(seed), "episode_index": int(index)}


def _record(run_dir, scenario, result, seed):
    """Write the episode's recordings; ``({fmt: path relative to run_dir}, [warnings])``.  One
    format failing does not stop the other (nor the campaign)."""
    from .recorders import record_episode  # only imported when something is recorded
    files, warnings = {}, []
    for fmt in RECORD_FORMATS:
        try:
            out = record_episode(run_dir, scenario, result, formats=(fmt,), seed_info=_seed_info(seed, result.index))
            files[fmt] = os.path.relpath(out[fmt], run_dir)
        except Exception as exc:
            warnings.append(f"{result.method}-{result.index}: {fmt} recording failed: {type(exc).__name__}: {exc}")
    return files, warnings


def _error_result(method, index, tb):
    return EpisodeResult(method=method, index=int(index), status=EPISODE_ERROR, error=tb)


_WARM = set()


def _warm_up(scenario, method):
    """One untimed solve per process and method: the first call of the kernels loads (or, with no
    cache yet, compiles) them, which must not be recorded as an episode's solve time."""
    if method in _WARM:
        return
    from cilqg.problem import solve
    try:
        solve(scenario.problem(), method)
    except Exception:  # the episode itself will record what goes wrong
        pass
    _WARM.add(method)


def _run_task(task):
    """Run one batch; never raises (an exception becomes the episodes' error status)."""
    from .episode import run_episode
    out = []
    try:
        _limit_threads()
        scenario = _scenario(task.text, task.source)
    except Exception:
        tb = traceback.format_exc()
        return [_Outcome(_error_result(task.method, i, tb)) for i in task.indices]
    _warm_up(scenario, task.method)
    for i in task.indices:
        try:
            res = run_episode(scenario, task.method, i, task.seed, keep_plans=True)
            oc = _Outcome(res)
            if task.policy.wants(res):
                if task.record_dir is None:
                    oc.record_here = True
                else:
                    oc.files, oc.warnings = _record(task.record_dir, scenario, res, task.seed)
            if not oc.record_here:
                _compact(res)
            out.append(oc)
        except Exception:
            out.append(_Outcome(_error_result(task.method, i, traceback.format_exc())))
    return out


# ============================================================================ scheduling
def _batches(pending, batch_size):
    """Tasks' ``(method, indices)``: each method's pending indices in chunks of ``batch_size``,
    interleaved across methods (chunk 0 of every method first), so a partial run covers the
    methods evenly."""
    chunks = {m: [tuple(idx[j:j + batch_size]) for j in range(0, len(idx), batch_size)]
              for m, idx in pending.items()}
    out = []
    for c in range(max((len(v) for v in chunks.values()), default=0)):
        for m, v in chunks.items():
            if c < len(v):
                out.append((m, v[c]))
    return out


def _batch_size(n_pending, workers):
    """~4 batches per worker for load balance, 1..`MAX_BATCH` episodes each."""
    return int(min(MAX_BATCH, max(1, math.ceil(n_pending / (4 * max(1, workers))))))


@contextlib.contextmanager
def _worker_env():
    """`THREAD_VARS` = 1 while pools start (inherited by the workers); restored afterwards."""
    saved = {v: os.environ.get(v) for v in THREAD_VARS}
    os.environ.update({v: "1" for v in THREAD_VARS})
    try:
        yield
    finally:
        for v, old in saved.items():
            if old is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = old


def _iter_inprocess(tasks):
    for t in tasks:
        yield _run_task(t)


def _iter_loky(tasks, jobs):
    from joblib import Parallel, delayed, parallel_config
    with _worker_env(), parallel_config(backend="loky", inner_max_num_threads=1):
        gen = Parallel(n_jobs=jobs, return_as="generator_unordered")(delayed(_run_task)(t) for t in tasks)
        try:
            for out in gen:  # not `yield from`: that would close gen outside the filter below
                yield out
        finally:
            import warnings
            with warnings.catch_warnings():  # "tasks ... have been cancelled": intended on an interrupt
                warnings.simplefilter("ignore", UserWarning)
                gen.close()  # stop dispatching, shut the workers down


class _Dask:
    """A Dask client: connected to ``scheduler``, or to a fresh loopback `LocalCluster` of
    ``jobs`` single-threaded worker processes."""

    def __init__(self, scheduler, jobs):
        import logging
        from distributed import Client, LocalCluster
        self.cluster = None
        if scheduler:
            try:
                self.client = Client(scheduler, timeout="10s")
            except (OSError, TimeoutError, ValueError) as exc:
                raise _usage(f"--scheduler {scheduler}: cannot connect ({type(exc).__name__}: {exc})") from None
        else:
            with _worker_env():
                self.cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, host="127.0.0.1",
                                            dashboard_address=None, silence_logs=logging.ERROR,
                                            env={v: "1" for v in THREAD_VARS})
            self.client = Client(self.cluster)

    @property
    def workers(self):
        try:
            n = sum(int(w.get("nthreads", 1)) for w in self.client.scheduler_info()["workers"].values())
        except Exception:
            n = 0
        return max(1, n)

    def iterate(self, tasks):
        from distributed import as_completed
        futures = self.client.map(_run_task, tasks, pure=False)
        pending = set(futures)
        ac = as_completed(futures, with_results=True)
        del futures
        try:
            for fut, out in ac:
                pending.discard(fut)
                fut.release()
                yield out
        finally:
            if pending:
                self.client.cancel(list(pending))

    def close(self):
        with contextlib.suppress(Exception):
            self.client.close()
        if self.cluster is not None:
            with contextlib.suppress(Exception):
                self.cluster.close()


# ============================================================================ the campaign
def _parse_methods(methods):
    if methods is None:
        return None
    names = [m.strip() for m in methods.split(",")] if isinstance(methods, str) else [str(m).strip() for m in methods]
    names = [m for m in names if m]
    if not names:
        raise _usage("--methods: no method given")
    for name in names:
        if name not in METHODS:
            raise _usage(f"--methods: unknown method {name!r} (choose from {', '.join(METHODS)})")
    return list(dict.fromkeys(names))


def _check_int(flag, value, minimum):
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise _usage(f"{flag}: expected an integer, got {value!r}")
    if value < minimum:
        raise _usage(f"{flag} must be >= {minimum}, got {value}")
    return int(value)


def _default_out(scenario_name):
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    base = Path("logs") / f"{scenario_name}-{stamp}"
    out, n = base, 1
    while out.exists():
        n += 1
        out = base.with_name(f"{base.name}-{n}")
    return out


def _package_version():
    try:
        return importlib.metadata.version("cilqg")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _state_names(scenario):
    # the order of montecarlo.episode / simulator.true_margins: static obstacles, then moving ones
    return [f"obstacle{i}" for i in range(len(scenario.obstacles))] + \
           [f"moving{j}" for j in range(len(scenario.moving_obstacles))]


def _resume_hint(scenario_arg, run_dir):
    return f"cilqg validate {shlex.quote(str(scenario_arg))} --resume --out {shlex.quote(str(run_dir))}"


def _plan(scenario_arg, methods, episodes, jobs, seed, out, resume, log, backend, scheduler):
    """Validate everything and decide what to run; writes nothing.  Returns a dict."""
    from scenarios.loader import load
    methods = _parse_methods(methods)
    episodes = _check_int("--episodes", episodes, 1)
    jobs = _check_int("--jobs", jobs, 1)
    seed = _check_int("--seed", seed, 0)
    if backend not in BACKENDS:
        raise _usage(f"--backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
    if scheduler and backend != "dask":
        raise _usage("--scheduler needs --backend dask")
    if resume and out is None:
        raise _usage("--resume needs --out DIR (the run directory to continue)")
    if out is not None:
        out = Path(out)
        if out.exists() and not out.is_dir():
            raise _usage(f"--out {str(out)!r} exists and is not a directory")
        if resume and not has_store(out):
            raise _usage(f"--resume: no campaign store in {str(out)!r} (expected {str(store_path(out))!r})")
        if not resume and has_store(out):
            raise _usage(f"--out {str(out)!r} already holds a campaign store; pass --resume to continue it "
                         "or choose another --out")
    scenario = load(scenario_arg)
    sha = hashlib.sha256(scenario.text.encode("utf-8")).hexdigest()

    stored = None
    if resume:
        with Store(out) as st:
            stored = st.run_meta()
        if stored.get("scenario_sha256") != sha:
            raise _usage(f"--resume: scenario {scenario_arg!r} ({scenario.source}) differs from the one stored in "
                         f"{str(out)!r} ({stored.get('scenario_name')!r}, sha256 {str(stored.get('scenario_sha256'))[:12]}"
                         f" vs {sha[:12]})")
        if seed is not None and seed != stored.get("seed"):
            raise _usage(f"--resume: --seed {seed} differs from the stored seed {stored.get('seed')}")
        seed = int(stored["seed"])
        methods = methods or list(stored.get("methods") or METHODS)
        episodes = episodes or int(stored.get("episodes") or DEFAULT_EPISODES)
        log = log if log is not None else stored.get("log_policy", "none")
    else:
        seed = DEFAULT_SEED if seed is None else seed
        methods = methods or list(METHODS)
        episodes = episodes or DEFAULT_EPISODES
        log = "none" if log is None else log
    policy = parse_log_policy(log, episodes, seed)
    return {"scenario": scenario, "sha": sha, "methods": methods, "episodes": episodes,
            "jobs": jobs or os.cpu_count() or 1, "seed": seed, "out": out, "stored": stored, "policy": policy}


def run_campaign(scenario_arg, methods=None, episodes=None, jobs=None, seed=None, out=None, resume=False, log=None,
                 backend="loky", scheduler=None, progress=True, on_episode=None, argv=None):
    """Run (or resume) a campaign and return the ``--json`` dict (statistics from the store).

    ``methods``: list or comma-separated string (default all, or the stored ones on resume);
    ``episodes`` per method (default 1000 / stored); ``jobs`` worker processes (default all cores;
    1 runs in this process); ``seed`` (default 0 / stored); ``out`` the run directory (default
    ``logs/<scenario>-<UTC time>``); ``log`` a ``--log`` value (default none / stored).
    ``on_episode(method, index, n_done)`` is called after each episode is committed (a
    KeyboardInterrupt raised there acts like Ctrl-C).  User errors raise
    `montecarlo.cli.UsageError` / `scenarios.loader.ScenarioError` before anything is written.
    On Ctrl-C the committed episodes stay, the resume command is printed on stderr and
    KeyboardInterrupt is re-raised; a crashed worker raises `CampaignAborted`.
    """
    t0 = time.perf_counter()
    plan = _plan(scenario_arg, methods, episodes, jobs, seed, out, resume, log, backend, scheduler)
    scenario, methods, episodes, jobs, seed, policy = (plan[k] for k in ("scenario", "methods", "episodes", "jobs",
                                                                          "seed", "policy"))
    dask = _Dask(scheduler, jobs) if backend == "dask" else None  # connect before writing anything
    try:
        run_dir = plan["out"] or _default_out(scenario.name)
        store = Store(run_dir, create=True)
        try:
            result = _execute(store, run_dir, scenario_arg, plan, backend, dask, progress, on_episode,
                              sys.argv if argv is None else argv, t0)
        finally:
            store.close()
    finally:
        if dask is not None:
            dask.close()
    return result


def _write_meta(store, plan, scenario, argv):
    stored = plan["stored"]
    now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    if stored is None:
        store.write_run({
            "scenario_name": scenario.name, "scenario_text": scenario.text, "scenario_sha256": plan["sha"],
            "scenario_source": scenario.source, "seed": plan["seed"], "package_version": _package_version(),
            "methods": plan["methods"], "episodes": plan["episodes"], "p": scenario.p, "horizon": scenario.horizon,
            "dt": scenario.dt, "state_names": _state_names(scenario), "created": now,
            "machine": {"platform": platform.platform(), "python": platform.python_version(),
                        "cpu_count": os.cpu_count()},
            "argv": list(argv), "log_policy": plan["policy"].spec, "store_version": 1, "resumes": []})
        return
    methods = list(dict.fromkeys(list(stored.get("methods") or []) + plan["methods"]))
    store.write_run({"methods": methods, "episodes": max(int(stored.get("episodes") or 0), plan["episodes"]),
                     "log_policy": plan["policy"].spec,
                     "resumes": list(stored.get("resumes") or []) + [{"time": now, "argv": list(argv),
                                                                      "package_version": _package_version()}]})


def _execute(store, run_dir, scenario_arg, plan, backend, dask, progress, on_episode, argv, t0):
    scenario, methods, episodes, jobs, seed, policy = (plan[k] for k in ("scenario", "methods", "episodes", "jobs",
                                                                          "seed", "policy"))
    _write_meta(store, plan, scenario, argv)
    meta = store.run_meta()
    finished = {m: store.finished(m) for m in methods}
    pending = {m: [i for i in range(episodes) if i not in finished[m]] for m in methods}
    n_pending = sum(len(v) for v in pending.values())
    n_total = len(methods) * episodes

    in_process = backend == "loky" and jobs == 1
    workers = dask.workers if dask is not None else jobs
    size = 1 if in_process else _batch_size(n_pending, workers)
    # workers write recordings themselves when they see the parent's file system
    record_dir = str(run_dir) if (dask is None or dask.cluster is not None) else None
    tasks = [_Task(scenario.text, scenario.source, m, idx, seed, policy, record_dir)
             for m, idx in _batches({m: v for m, v in pending.items() if v}, size)]

    if progress:
        where = "in-process" if in_process else f"{workers} {backend} workers"
        print(f"validate {scenario.name}: {len(methods)} method(s) x {episodes} episodes, {n_pending} to run "
              f"({n_total - n_pending} already stored), {where}, run dir {run_dir}", file=sys.stderr)
    from tqdm import tqdm
    bar = tqdm(total=n_total, initial=n_total - n_pending, unit="ep", file=sys.stderr, dynamic_ncols=True,
               disable=not (progress and sys.stderr.isatty()), smoothing=0.05)
    for m in methods:   # compile (or load) the kernels here first: workers then load the on-disk cache
        if pending[m]:
            _warm_up(scenario, m)
    if in_process or not tasks:
        stream = _iter_inprocess(tasks)
    elif dask is not None:
        stream = dask.iterate(tasks)
    else:
        stream = _iter_loky(tasks, jobs)
    n_done, n_failed, interrupted, crashed = 0, 0, False, None
    try:
        for outcomes in stream:
            for oc in outcomes:
                res = oc.result
                files, warnings = oc.files, list(oc.warnings)
                if oc.record_here:
                    files, more = _record(str(run_dir), scenario, res, seed)
                    warnings += more
                store.write_episode(res, mcap=files.get("mcap"), rrd=files.get("rrd"))
                n_done += 1
                n_failed += res.status != EPISODE_OK
                for w in warnings:
                    bar.write(f"warning: {w}", file=sys.stderr)
                bar.update(1)
                if n_failed:
                    bar.set_postfix(failed=n_failed, refresh=False)
                if on_episode is not None:
                    on_episode(res.method, res.index, n_done)
    except KeyboardInterrupt:
        interrupted = True
    except Exception as exc:  # a dead worker, a broken pool, the disk
        crashed = exc
    finally:
        with contextlib.suppress(BaseException):
            stream.close()
        bar.close()
    if interrupted or crashed is not None:
        stored_now = sum(len(store.finished(m)) for m in methods)
        what = "interrupted" if interrupted else f"stopped: {type(crashed).__name__}: {crashed}"
        msg = (f"campaign {what}; {n_done} episode(s) of this run committed, {stored_now}/{n_total} in the store "
               f"{store.path}; resume with: {_resume_hint(scenario_arg, run_dir)}")
        if interrupted:
            print(msg, file=sys.stderr)
            raise KeyboardInterrupt
        raise CampaignAborted(msg) from crashed
    elapsed = time.perf_counter() - t0

    all_methods = list(meta["methods"])
    return {
        "run_dir": str(run_dir), "store": str(store.path), "scenario": scenario.name, "p": scenario.p,
        "seed": seed, "episodes": int(meta["episodes"]), "episodes_run": n_done, "elapsed_s": elapsed,
        "episodes_per_s": (n_done / elapsed) if n_done and elapsed > 0 else None,
        "backend": backend, "jobs": workers, "log_policy": policy.spec,
        "methods": {m: store.summary(m, p=scenario.p, state_names=meta["state_names"]) for m in all_methods},
    }


# ============================================================================ output
def _pct(x, digits=2):
    return "-" if x is None else f"{100.0 * x:.{digits}f}%"


def _num(x, fmt):
    return "-" if x is None else format(x, fmt)


def _cells(s):
    sv, ev, nees, sm = s["step_violation"], s["episode_violation"], s["nees"], s["solve_ms"]
    worst = "-" if sv["worst_step"] is None else f"k={sv['worst_step']} {sv['worst_constraint']}"
    band = nees["band95"]
    nees_txt = _num(nees["mean"], ".2f")
    if band is not None and nees["mean"] is not None:
        flag = " low" if nees["mean"] < band[0] else " HIGH" if nees["mean"] > band[1] else ""
        nees_txt += f" [{band[0]:.2f}, {band[1]:.2f}]{flag}"
    verdict = s["verdict"]
    settle = (s.get("verdict_detail") or {}).get("episodes_to_settle")
    return [
        f"{s['episodes'] + s['failed_episodes']}",
        f"{s['failed_episodes']}",
        "-" if sv["max_rate"] is None else f"{_pct(sv['max_rate'])} (U95 {_pct(sv['max_rate_upper95'])})",
        worst,
        "-" if ev["rate"] is None else f"{_pct(ev['rate'], 1)} [{_pct(ev['lower95'], 1)}, {_pct(ev['upper95'], 1)}]",
        _pct(s["collision_rate"]),
        _pct(s["control_violation_rate"]),
        nees_txt,
        " / ".join(_num(sm[k], ".1f") for k in ("mean", "p95", "max")),
        verdict.upper() if verdict == "violated" else verdict,
        f"~{settle}" if verdict == "inconclusive" and settle else "-",
    ]


_ROW_LABELS = ("episodes", "failed", "max step violation rate", "  worst step / constraint", "episode violation [95%]",
               "collision rate", "control violation rate", "NEES mean [95% band]", "solve ms mean / p95 / max",
               "verdict", "  episodes to settle")


def format_table(summary):
    """The human-readable report of a `run_campaign` dict: one column per method."""
    methods = list(summary["methods"])
    cols = [_cells(summary["methods"][m]) for m in methods]
    w0 = max(len(r) for r in _ROW_LABELS)
    widths = [max(len(m), *(len(c) for c in col)) for m, col in zip(methods, cols)]
    target = 1.0 - summary["p"]
    lines = [f"{summary['scenario']}: p = {summary['p']:g} (each step & constraint violated with probability "
             f"<= {target:.3g}), {summary['episodes']} episodes per method, seed {summary['seed']}", ""]
    lines.append("  ".join([" " * w0] + [m.rjust(w) for m, w in zip(methods, widths)]).rstrip())
    for r, label in enumerate(_ROW_LABELS):
        lines.append("  ".join([label.ljust(w0)] + [col[r].rjust(w) for col, w in zip(cols, widths)]).rstrip())
    rate = summary.get("episodes_per_s")
    lines += ["", f"run dir: {summary['run_dir']}  ({summary['episodes_run']} episodes run in "
                  f"{summary['elapsed_s']:.1f} s" + (f", {rate:.2f} episodes/s)" if rate else ")")]
    return "\n".join(lines)


def _failure_lines(store_file, limit=5):
    """A few ``method-index: last line of the traceback`` of failed episodes."""
    with Store(store_file) as st:
        bad = [r for r in st.episode_rows() if r["status"] != EPISODE_OK]
    out = []
    for r in bad[:limit]:
        last = [ln for ln in (r["error"] or "").strip().splitlines() if ln.strip()]
        out.append(f"failed episode {r['method']}-{r['idx']}: {last[-1].strip() if last else r['status']}")
    if len(bad) > limit:
        out.append(f"... and {len(bad) - limit} more (see the episodes table of {store_file})")
    return out


# ============================================================================ CLI
def add_validate_arguments(p):
    p.add_argument("scenario", help="built-in scenario name or path to a .toml file")
    p.add_argument("--methods", default=None, help=f"comma-separated (default: all of {','.join(METHODS)})")
    p.add_argument("--episodes", type=int, default=None, help=f"episodes per method (default {DEFAULT_EPISODES})")
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default: all cores; 1 = in-process)")
    p.add_argument("--seed", type=int, default=None, help=f"campaign seed (default {DEFAULT_SEED})")
    p.add_argument("--out", default=None, help="run directory (default logs/<scenario>-<UTC time>)")
    p.add_argument("--resume", action="store_true", help="continue the campaign stored in --out DIR")
    p.add_argument("--log", default=None, metavar="none|violations|sample:K|all",
                   help="which episodes to record as MCAP + Rerun files (default none)")
    p.add_argument("--backend", default="loky", choices=BACKENDS, help="process pool (default loky)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS", help="Dask scheduler (with --backend dask)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")


def run_validate(args):
    import json
    try:
        res = run_campaign(args.scenario, methods=args.methods, episodes=args.episodes, jobs=args.jobs,
                           seed=args.seed, out=args.out, resume=args.resume, log=args.log, backend=args.backend,
                           scheduler=args.scheduler, progress=not args.json)
    except KeyboardInterrupt:
        return 130
    except CampaignAborted as exc:
        print(f"cilqg: error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(res, allow_nan=False))
    else:
        print(format_table(res))
        for line in _failure_lines(res["store"]):
            print(line)
    return 0
