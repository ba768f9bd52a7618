"""The worker side of a campaign: run a batch of episodes, record the ones the policy wants.

A `Task` is everything a worker needs, small to pickle (the scenario travels as its text).
A task with a ``proposal`` runs importance-sampled episodes (`montecarlo.runs.rare.weighted_streams`:
episode ``i`` is keyed by ``(seed, i, proposal)``, the same whichever worker runs it).  `run_task`
never raises: an exception becomes the episodes' error status, so one bad episode never ends the
campaign's result stream.  `start_worker` (a pool's initializer) makes a worker ignore Ctrl-C,
which the campaign's process handles by stopping its pool (a ``KeyboardInterrupt`` raised inside
numba's dispatch crashed the workers with a segmentation fault: `cilqg.interrupts`), and
`watch_parent` makes it exit by itself when the campaign's process is gone, even after a SIGKILL.
"""
import hashlib
import os
import signal
import threading
import time
import traceback
from dataclasses import dataclass, field

import numpy as np

from scenarios.loader import loads

from ..loop.episode import run_episode
from ..records import EPISODE_ERROR, EpisodeResult
from ..recording.recorders import record_episode
from ..warmup import warm_up
from .policy import LogPolicy
from .rare import weighted_streams

__all__ = ["Task", "Outcome", "run_task", "record", "limit_threads", "start_worker", "ignore_interrupts",
           "watch_parent", "RECORD_FORMATS", "ORPHAN_EXIT_STATUS"]

RECORD_FORMATS = ("mcap", "rrd")


@dataclass(frozen=True)
class Task:
    """One batch: episodes ``indices`` of ``method`` (everything a worker needs, small to pickle)."""

    text: str
    source: str
    method: str
    indices: tuple
    seed: int
    policy: LogPolicy
    record_dir: str = None  # the worker records into this run directory (None: the parent does)
    proposal: object = None  # a `montecarlo.results.rare.MixtureProposal`: weighted episodes (None: crude)


@dataclass
class Outcome:
    result: EpisodeResult
    files: dict = field(default_factory=dict)  # {"mcap": relpath, "rrd": relpath} written by the worker
    record_here: bool = False                  # the parent must record it (result keeps its plans)
    warnings: list = field(default_factory=list)
    weight: tuple = None                       # (log_weight, component) of a weighted episode, else None


_WORKER_SCENARIO = [None, None]  # (sha256 of the text, Scenario): the scenario of this worker's last task
_THREADS_LIMITED = [False]


def limit_threads():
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


#: Exit status of a worker that found its parent gone.
ORPHAN_EXIT_STATUS = 3
_WATCHED = [None]  # the pid this process's watchdog watches


def start_worker(parent_pid):
    """A pool worker's initializer: Ctrl-C is the parent's to handle (`ignore_interrupts`), and the
    worker exits when its parent is gone (`watch_parent`)."""
    ignore_interrupts()
    watch_parent(parent_pid)


def ignore_interrupts():
    """SIGINT ignored in this worker process: a terminal's Ctrl-C reaches the whole process group,
    and the campaign's process stops its workers itself (in the main thread; elsewhere nothing)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def watch_parent(parent_pid, interval=0.5):
    """Start (once per process) a daemon thread that ends this process with `os._exit` as soon as
    its parent is no longer ``parent_pid``: when the parent dies, even by SIGKILL, the kernel hands
    its children to another process, which `os.getppid` reveals.  Without it a pool worker blocked
    on the dead parent's pipes (and the resource trackers waiting on those pipes) would live on.
    A worker whose parent is already gone when this runs (killed while the worker was still
    importing) exits at once: a loky worker is always its parent's own child."""
    parent_pid = int(parent_pid)
    if _WATCHED[0] == parent_pid:
        return
    if os.getppid() != parent_pid:
        os._exit(ORPHAN_EXIT_STATUS)
    _WATCHED[0] = parent_pid

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(interval)
        os._exit(ORPHAN_EXIT_STATUS)  # no cleanup: the parent that would read our results is gone

    threading.Thread(target=watch, name="cilqg-parent-watchdog", daemon=True).start()


def _scenario(text, source):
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


def record(run_dir, scenario, result, seed):
    """Write the episode's recordings; ``({fmt: path relative to run_dir}, [warnings])``.  One
    format failing does not stop the other (nor the campaign)."""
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


def run_task(task):
    """Run one batch; never raises (an exception becomes the episodes' error status)."""
    out = []
    try:
        limit_threads()
        scenario = _scenario(task.text, task.source)
    except Exception:
        tb = traceback.format_exc()
        return [Outcome(_error_result(task.method, i, tb)) for i in task.indices]
    warm_up(scenario.problem(), task.method)
    for i in task.indices:
        try:
            ws = None if task.proposal is None else weighted_streams(scenario, task.proposal, task.seed, i)
            res = run_episode(scenario, task.method, i, task.seed, keep_plans=True,
                              streams=None if ws is None else ws.streams)
            oc = Outcome(res, weight=None if ws is None else (ws.log_weight(), ws.component))
            if task.policy.wants(res):
                if task.record_dir is None:
                    oc.record_here = True
                else:
                    oc.files, oc.warnings = record(task.record_dir, scenario, res, task.seed)
            if not oc.record_here:
                _compact(res)
            out.append(oc)
        except Exception:
            out.append(Outcome(_error_result(task.method, i, traceback.format_exc())))
    return out
