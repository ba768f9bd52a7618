"""Load the planner's compiled kernels once per process, untimed.

The first solve in a process loads the numba kernels from the on-disk cache (or, with no cache
yet, compiles them: one and a half to two minutes on this project's machine, README).  That time
belongs to no measurement: campaigns, the bench, the profile, ``cilqg plan`` and the figures call
`warm_up` before they time anything.
"""
import time

from cilqg.problem import solve

__all__ = ["warm_up"]

_WARM = set()


def warm_up(problem, method="cilqg"):
    """One discarded solve of ``problem`` with ``method`` the first time this process asks for
    ``method``; returns its wall time in seconds (0.0 when already warm).  Never raises: whatever
    goes wrong will show in the solve that is measured."""
    if method in _WARM:
        return 0.0
    t0 = time.perf_counter()
    try:
        solve(problem, method)
    except Exception:
        pass
    _WARM.add(method)
    return time.perf_counter() - t0
