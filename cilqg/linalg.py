"""Small dense linear algebra on the model's fixed block sizes, with explicit loops for numba.

Inside ``njit`` code explicit loops with compile-time bounds (``NX = 4``, ``NU = NW = 2``) beat ``@``
and ``np.linalg`` several times over on these tiny blocks: no temporaries, no BLAS calls, and LLVM
unrolls them.
"""
import numpy as np

from .jit import njit
from .model import NW, NX


@njit(inline='always')
def sandwich(A, S, out, tmp):
    """``out = A S A^T`` for ``A (4, 4)``, ``S (4, 4)`` (``tmp`` is a 4x4 scratch)."""
    for i in range(NX):
        for j in range(NX):
            s = 0.0
            for k in range(NX):
                s += A[i, k] * S[k, j]
            tmp[i, j] = s
    for i in range(NX):
        for j in range(NX):
            s = 0.0
            for k in range(NX):
                s += tmp[i, k] * A[j, k]
            out[i, j] = s


@njit(inline='always')
def sandwich_noise(W, S, out, tmp):
    """``out = W S W^T`` for ``W (4, 2)``, ``S (2, 2)`` (``tmp`` is a 4x2 scratch)."""
    for i in range(NX):
        for j in range(NW):
            s = 0.0
            for k in range(NW):
                s += W[i, k] * S[k, j]
            tmp[i, j] = s
    for i in range(NX):
        for j in range(NX):
            s = 0.0
            for k in range(NW):
                s += tmp[i, k] * W[j, k]
            out[i, j] = s


@njit(inline='always')
def symmetrize(S):
    for i in range(NX):
        for j in range(i + 1, NX):
            a = 0.5 * (S[i, j] + S[j, i])
            S[i, j] = a
            S[j, i] = a


@njit(inline='always')
def spd_inverse(S, out, L):
    """``out = S^{-1}`` for a symmetric positive definite 4x4 ``S`` by Cholesky (``L`` is scratch).

    Returns False (and leaves ``out`` undefined) when ``S`` is not positive definite.
    """
    for j in range(NX):
        d = S[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if d <= 0.0:
            return False
        L[j, j] = np.sqrt(d)
        for i in range(j + 1, NX):
            s = S[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
    # out <- L^{-1} (lower triangular), column by column
    for c in range(NX):
        for i in range(NX):
            s = 1.0 if i == c else 0.0
            for k in range(i):
                s -= L[i, k] * out[k, c]
            out[i, c] = s / L[i, i]
    # S^{-1} = L^{-T} L^{-1}; the upper triangle of L is free scratch
    for i in range(NX):
        for j in range(i, NX):
            s = 0.0
            for k in range(j, NX):
                s += out[k, i] * out[k, j]
            L[i, j] = s
    for i in range(NX):
        for j in range(i, NX):
            out[i, j] = L[i, j]
            out[j, i] = L[i, j]
    return True
