"""How every kernel of the planner is compiled: ``numba.njit`` with an on-disk cache and numpy's
error model.

Python's error model (numba's default for ``njit``) tests the divisor of every floating-point
division and raises ``ZeroDivisionError`` on zero; numpy's returns ``inf`` or ``nan``, as numpy's
array operations do.  Where no divisor is zero the arithmetic is the same, so every plan is bit for
bit the one Python's error model gives.  A zero divisor, which raised out of the solve, now gives a
non-finite value, which the solver's checks meet: a non-finite trial fails the line search, a
non-finite cost is Algorithm 1's ``STATUS_NUMERICAL``, and the closed loop replaces a plan whose
controls are not finite (`montecarlo.loop.episode`).  Without the test a division is one
instruction and no branch: the same campaign episodes ran 12-19 % faster (README, "Speed").

A kernel compiled on its own is linked with every kernel it calls and the whole is optimized
again, so each level of calls re-optimizes the tree below it.  The thin levels of Algorithm 1's
call tree (`infeasible.plan`, `cold_run`, `recover`; `solver.evaluate_start`, `back_off`,
`belief_and_constraints`, `ilqr_inner_loop`, `fresh_start`) are therefore ``inline='always'``:
numba inlines them into their callers, and a fresh clone's first solve compiles in about a fifth
less time, with the same plans, bit for bit, and no slower (README, "Speed").  The 4x4 blocks of
Algorithm 2 (`belief`) stay inlined: compiled as calls, they made the solves 5-10 % slower.
"""
from functools import partial

import numba

njit = partial(numba.njit, cache=True, error_model="numpy")
