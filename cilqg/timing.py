"""Profiling of the phases of Algorithm 1: a `Timer` the kernels carry, two clock reads per phase when
it is on and none when it is off."""
from typing import NamedTuple

import numpy as np
from numba import types

from .jit import njit


class Timer(NamedTuple):
    """Profiling of the phases of Algorithm 1 (`timer`): two clock reads per phase when on, none when off."""

    on: bool
    clock: np.ndarray         # (2,) int64: a timespec for clock_gettime
    seconds: np.ndarray       # (N_PHASES,) seconds accumulated per phase, in the order of PHASE_NAMES


# --- profile phases (seconds, accumulated when profiling is on)
PHASE_NAMES = ("linearization", "variance propagation", "chance transform", "backward pass",
               "forward pass and line search", "total")
P_LINEARIZE, P_VARIANCE, P_CHANCE, P_BACKWARD, P_FORWARD, P_TOTAL = range(len(PHASE_NAMES))
N_PHASES = len(PHASE_NAMES)


def timer(on=False):
    """A `Timer` with zeroed phase times."""
    return Timer(bool(on), np.zeros(2, np.int64), np.zeros(N_PHASES))


# libc's monotonic clock, callable from nopython code (and cacheable, unlike a ctypes pointer):
# profiling costs two clock reads per phase and nothing when it is off.
_clock_gettime = types.ExternalFunction("clock_gettime", types.int32(types.int32, types.voidptr))
_CLOCK_MONOTONIC = 1


@njit
def _now(buf):
    _clock_gettime(_CLOCK_MONOTONIC, buf.ctypes)
    return buf[0] + 1e-9 * buf[1]


@njit
def _clock(timer):
    return _now(timer.clock)


@njit
def _add_lap(timer, phase, t_start):
    t = _now(timer.clock)
    timer.seconds[phase] += t - t_start
    return t


# tic and lap are inlined so that with profiling off they cost a test of the flag; the clock is
# read in a call (reading the tuple's arrays in the caller's loops would cost reference counts)
@njit(inline='always')
def tic(timer):
    """The clock now (0 when profiling is off)."""
    return _clock(timer) if timer.on else 0.0


@njit(inline='always')
def lap(timer, phase, t_start):
    """Add the time since ``t_start`` to ``timer.seconds[phase]``; returns the new start (no-op when off)."""
    return _add_lap(timer, phase, t_start) if timer.on else 0.0
