"""How every kernel of the planner is compiled: ``numba.njit`` with an on-disk cache and numpy's
error model.

Python's error model (numba's default for ``njit``) tests every floating-point division for a zero
divisor, to raise ``ZeroDivisionError``; numpy's gives ``inf`` or ``nan`` instead, as a numpy array
operation does.  The kernels already treat a non-finite cost as a numerical failure (Algorithm 1's
``STATUS_NUMERICAL``), and a division the test would have stopped gives no result at all.  Without
the test each division is a single instruction and loops that divide can be vectorized; the
arithmetic is the same, so every plan is bit for bit the one Python's error model gives.
"""
from functools import partial

import numba

njit = partial(numba.njit, cache=True, error_model="numpy")
