"""Where a campaign's batches run: in this process, a joblib/loky pool, or a Dask cluster.

Every backend yields the outcomes of one batch at a time, in completion order; the parent
commits them.  Worker processes start with every thread pool pinned to one thread (`THREAD_VARS`):
the parallelism is one episode per core.  Worker processes leave Ctrl-C, which reaches the whole
process group, to the parent, which stops them: loky workers ignore it and watch the parent's pid
(`montecarlo.runs.worker.start_worker`), exiting when it is gone; the workers of a local Dask
cluster ignore it once they have started (`ignore_interrupts`) and exit by themselves.  A Dask
campaign whose cluster has no worker left says so on the console and, as ``--on-workers-lost``
tells (`parse_workers_lost`), waits for one or stops (`WorkersLost`).
"""
import contextlib
import logging
import math
import os
import time
import warnings

from joblib import Parallel, delayed, parallel_config

from cilqg.interrupts import critical

from ..errors import UsageError
from ..words import counted
from .worker import ignore_interrupts, run_task, start_worker

__all__ = ["BACKENDS", "MAX_BATCH", "THREAD_VARS", "WORKERS_LOST_GRACE_S", "batches", "batch_size",
           "usable_cores", "iter_inprocess", "iter_loky", "DaskBackend", "start_dask", "WorkersLost",
           "parse_workers_lost", "worker_env"]

BACKENDS = ("loky", "dask")
MAX_BATCH = 16
#: Seconds a Dask campaign without workers waits for one to come back before it stops (``--on-workers-lost stop``).
WORKERS_LOST_GRACE_S = 60.0
_POLL_S = 0.1           # how often the Dask loop looks for finished batches
_WORKER_CHECK_S = 1.0   # how often it asks the scheduler how many workers it has
_GATHER_MAX_S = 30.0    # the longest a gather waits before it asks again
#: Thread-pool sizes pinned to 1 in the workers (one episode per core).
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
               "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS", "NUMBA_NUM_THREADS")


def batches(pending, batch_size):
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


def usable_cores():
    """The number of cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def batch_size(n_pending, workers):
    """~4 batches per worker for load balance, 1..`MAX_BATCH` episodes each."""
    return int(min(MAX_BATCH, max(1, math.ceil(n_pending / (4 * max(1, workers))))))


@contextlib.contextmanager
def worker_env():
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


def iter_inprocess(tasks):
    for t in tasks:
        yield run_task(t)


def iter_loky(tasks, jobs):
    """Run ``tasks`` in ``jobs`` loky workers, each watching this process (`start_worker`)."""
    with worker_env(), parallel_config(backend="loky", inner_max_num_threads=1, initializer=start_worker,
                                       initargs=(os.getpid(),)):
        gen = Parallel(n_jobs=jobs, return_as="generator_unordered")(delayed(run_task)(t) for t in tasks)
        try:
            for out in gen:  # not `yield from`: that would close gen outside the filter below
                yield out
        finally:
            with warnings.catch_warnings():  # "tasks ... have been cancelled": intended on an interrupt
                warnings.simplefilter("ignore", UserWarning)
                gen.close()  # stop dispatching, shut the workers down


class WorkersLost(RuntimeError):
    """The Dask cluster had no worker for longer than the grace period of ``--on-workers-lost stop``."""


def parse_workers_lost(spec):
    """``(mode, grace_s)`` of an ``--on-workers-lost`` value: ``wait`` (for ever), ``stop`` (after
    `WORKERS_LOST_GRACE_S`) or ``stop:SECONDS``; ``None`` means ``stop``."""
    text = "stop" if spec is None else str(spec).strip()
    if text == "wait":
        return "wait", None
    if text == "stop":
        return "stop", WORKERS_LOST_GRACE_S
    if text.startswith("stop:"):
        try:
            grace = float(text[len("stop:"):])
        except ValueError:
            grace = None
        if grace is not None and math.isfinite(grace) and grace >= 0:
            return "stop", grace
        raise UsageError(f"--on-workers-lost stop:SECONDS: SECONDS must be a number >= 0, got {text[5:]!r}")
    raise UsageError(f"--on-workers-lost: expected wait, stop or stop:SECONDS, got {text!r}")


class _WorkerWatch:
    """Notices a cluster without workers: says so (``say(line)``) once, says so again when a
    worker is back, and raises `WorkersLost` after ``grace`` seconds in mode ``stop``."""

    def __init__(self, backend, mode, grace, say):
        self.backend, self.mode, self.grace, self.say = backend, mode, grace, say
        self.next_check = 0.0
        self.lost_since = None
        self.seen = bool(backend.count_workers())   # else the cluster has had no worker yet, not lost them

    def check(self):
        now = time.monotonic()
        if now < self.next_check:
            return
        self.next_check = now + _WORKER_CHECK_S
        n = self.backend.count_workers()
        if n is None:  # the scheduler did not answer: the client's own timeouts will tell
            return
        if n > 0:
            self.seen = True
            if self.lost_since is not None:
                self.say(f"Dask: {counted(n, 'worker')} back on {self.backend.address}; continuing")
                self.lost_since = None
            return
        if self.lost_since is None:
            self.lost_since = now
            then = ("waiting for one to join (--on-workers-lost wait)" if self.mode == "wait" else
                    f"stopping in {self.grace:g} s unless one joins (--on-workers-lost wait keeps waiting)")
            what = "lost all workers" if self.seen else "no worker has joined"
            self.say(f"Dask: {what}: the scheduler {self.backend.address} has none; {then}")
        elif self.mode == "stop" and now - self.lost_since >= self.grace:
            raise WorkersLost(f"no Dask worker on {self.backend.address} for {self.grace:g} s")


def _gather(future, watch):
    """The finished ``future``'s result.  A worker that leaves takes the results it holds with it, and
    the scheduler computes them again once a worker is there: while it waits, ``watch`` (a
    `_WorkerWatch`) says so and stops the campaign as ``--on-workers-lost`` tells.  Each try waits
    twice as long as the last (1 s to `_GATHER_MAX_S`), so that a result slow to transfer arrives."""
    timeout = _WORKER_CHECK_S
    while True:
        try:
            return future.result(timeout=timeout)
        except TimeoutError:
            watch.check()
            timeout = min(2.0 * timeout, _GATHER_MAX_S)


def start_dask(scheduler, jobs):
    """A connected `DaskBackend`.  A Ctrl-C while it starts is handled once it has (`cilqg.interrupts`):
    a local cluster interrupted while its workers started could not be closed ("AssertionError:
    Status.init" at exit); it is closed, and the interrupt raised."""
    started = []
    try:
        critical(lambda: started.append(DaskBackend(scheduler, jobs)))()
    except BaseException:
        if started:
            started[0].close()
        raise
    return started[0]


class DaskBackend:
    """A Dask client: connected to ``scheduler``, or to a fresh loopback `LocalCluster` of
    ``jobs`` single-threaded worker processes."""

    def __init__(self, scheduler, jobs):
        from distributed import Client, LocalCluster  # heavy: imported only for a Dask campaign
        self.cluster = None
        if scheduler:
            try:
                self.client = Client(scheduler, timeout="10s")
            except (OSError, TimeoutError, ValueError) as exc:
                raise UsageError(f"--scheduler {scheduler}: cannot connect ({type(exc).__name__}: {exc})") from None
        else:
            with worker_env():
                self.cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, host="127.0.0.1",
                                            dashboard_address=None, silence_logs=logging.ERROR,
                                            env={v: "1" for v in THREAD_VARS})
            self.client = Client(self.cluster)
            self.client.run(ignore_interrupts)  # Ctrl-C reaches them too; it is this process's to handle

    @property
    def address(self):
        return self.client.scheduler.address

    def count_workers(self):
        """Worker threads the scheduler has now (one episode each), None if it does not answer."""
        try:
            return sum(int(n) for n in self.client.nthreads().values())
        except Exception:
            return None

    @property
    def workers(self):
        """Worker threads now: 0 for a scheduler none has joined yet (or that does not answer)."""
        return self.count_workers() or 0

    def iterate(self, tasks, on_workers_lost=("stop", WORKERS_LOST_GRACE_S), say=print):
        """Yield the tasks' outcomes as they complete; ``on_workers_lost``: a `parse_workers_lost`
        pair for a cluster left without workers, ``say(line)`` prints to the console."""
        from distributed import as_completed
        futures = self.client.map(run_task, tasks, pure=False)
        pending = set(futures)
        # Results are gathered here (`_gather`), not by as_completed(with_results=True): its gathers
        # run on the client's loop, and one still in flight when an interrupted campaign closes the
        # client printed a CommClosedError traceback from tornado.
        ac = as_completed(futures)
        del futures
        watch = _WorkerWatch(self, *on_workers_lost, say)
        try:
            while not ac.is_empty():
                if not ac.has_ready():
                    watch.check()
                    time.sleep(_POLL_S)
                    continue
                fut = next(ac)
                out = _gather(fut, watch)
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
