"""Load the planner's compiled kernels once per process, untimed.

The first solve in a process loads the numba kernels from the on-disk cache (or, with no cache
yet, compiles them: one and a half to two minutes on this project's machine, README).  That time
belongs to no measurement: campaigns, the bench, the profile, ``cilqg plan``, ``cilqg record`` and
the figures call `warm_up` before they time anything.
"""
import time

from cilqg.problem import shift, shift_states, solve

__all__ = ["warm_up"]

_WARM = set()


def warm_up(problem, method="cilqg"):
    """Two discarded solves of ``problem`` with ``method`` the first time this process asks for
    ``method``: a cold one, and a replan from it as the closed loop makes them (its plan shifted and
    followed from the mean), which loads the kernels of warm starts; returns their wall time in
    seconds (0.0 when already warm).  Never raises: whatever goes wrong will show in the solve
    that is measured."""
    if method in _WARM:
        return 0.0
    t0 = time.perf_counter()
    try:
        plan = solve(problem, method)
        solve(problem, method, warm_start=shift(plan.controls), warm_states=shift_states(plan.states, problem.dt))
    except Exception:
        pass
    _WARM.add(method)
    return time.perf_counter() - t0
