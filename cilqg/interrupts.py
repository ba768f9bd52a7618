"""Signals that arrive during a solve are handled when it returns.

Python runs a signal handler between two bytecodes of the main thread, and numba's dispatcher runs
Python code before it enters a kernel: it types the named-tuple arguments of a call.  An exception
raised there, such as Ctrl-C's ``KeyboardInterrupt``, crashed the process with a segmentation
fault: in 3 of 4 interrupts of a loop of solves, and in 4 of 6 interrupts (SIGINT and SIGTERM)
of an in-process campaign (``validate --jobs 1``), which then printed no resume command.

`deferred` wraps a handler so that a signal arriving while a `critical` function runs in the main
thread is only recorded; the handler runs when the outermost such call returns (or raises).  The
command line installs it for SIGINT and for ``validate``'s SIGTERM; `problem.solve` is critical.
Elsewhere a handler behaves as before.
"""
import contextlib
import functools
import signal
import threading

_MAIN = threading.main_thread().ident
_depth = 0      # critical calls under way in the main thread
_pending = []   # (handler, signum) of the signals that arrived during them


def deferred(handler):
    """``handler`` (a signal handler, ``handler(signum, frame)``) postponed while a critical call runs."""
    def postponed(signum, frame):
        if _depth:
            _pending.append((handler, signum))
        else:
            handler(signum, frame)
    return postponed


def critical(fn):
    """Run ``fn`` with the `deferred` handlers postponed (in the main thread; other threads never run
    Python's signal handlers), then call the first postponed one."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        global _depth
        if threading.get_ident() != _MAIN:
            return fn(*args, **kwargs)
        _depth += 1
        try:
            return fn(*args, **kwargs)
        finally:
            _depth -= 1
            if not _depth and _pending:
                handler, signum = _pending[0]
                _pending.clear()
                handler(signum, None)
    return wrapper


@contextlib.contextmanager
def handling(signum, handler=None):
    """While the block runs, ``signum`` goes to ``handler`` (default: its Python handler now), `deferred`;
    the previous handler comes back afterwards.  Nothing changes outside the main thread, nor for
    a default of no Python handler (a signal ignored, as in a shell's background job, stays ignored)."""
    previous = signal.getsignal(signum)
    handler = previous if handler is None else handler
    if threading.get_ident() != _MAIN or not callable(handler):
        yield
        return
    signal.signal(signum, deferred(handler))
    try:
        yield
    finally:
        signal.signal(signum, previous)
