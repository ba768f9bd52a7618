"""Small dense linear algebra with explicit loops, for numba kernels on 4x4 and 2x2 blocks.

Inside ``njit`` code explicit loops over these tiny blocks beat ``@`` and ``np.linalg`` by
several times (no temporaries, no BLAS call overhead).
"""
import numpy as np
from numba import njit


@njit(cache=True)
def mat_mul(A, B, out):
    """``out = A B``."""
    n, p = A.shape
    m = B.shape[1]
    for i in range(n):
        for j in range(m):
            s = 0.0
            for k in range(p):
                s += A[i, k] * B[k, j]
            out[i, j] = s


@njit(cache=True)
def sandwich(A, S, out, tmp):
    """``out = A S A^T`` (``tmp`` has the shape of ``A``)."""
    n, p = A.shape
    for i in range(n):
        for j in range(p):
            s = 0.0
            for k in range(p):
                s += A[i, k] * S[k, j]
            tmp[i, j] = s
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(p):
                s += tmp[i, k] * A[j, k]
            out[i, j] = s


@njit(cache=True)
def quad_form(g, S):
    """``g^T S g``."""
    n = g.shape[0]
    s = 0.0
    for i in range(n):
        gi = g[i]
        if gi == 0.0:
            continue
        for j in range(n):
            s += gi * S[i, j] * g[j]
    return s


@njit(cache=True)
def symmetrize(S):
    n = S.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            a = 0.5 * (S[i, j] + S[j, i])
            S[i, j] = a
            S[j, i] = a


@njit(cache=True)
def spd_inverse(S, out, L):
    """``out = S^{-1}`` for a symmetric positive definite ``S`` by Cholesky (``L`` is scratch).

    Returns False (and leaves ``out`` undefined) when ``S`` is not positive definite.
    """
    n = S.shape[0]
    for j in range(n):
        d = S[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if d <= 0.0:
            return False
        L[j, j] = np.sqrt(d)
        for i in range(j + 1, n):
            s = S[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
        for i in range(j):
            L[i, j] = 0.0
    # out = L^{-T} L^{-1}: invert L (lower triangular) in place column by column into out
    for c in range(n):
        for i in range(n):
            s = 1.0 if i == c else 0.0
            for k in range(i):
                s -= L[i, k] * out[k, c]
            out[i, c] = s / L[i, i]
    # out currently holds L^{-1}; form L^{-T} L^{-1}
    for i in range(n):
        for j in range(i, n):
            s = 0.0
            for k in range(max(i, j), n):
                s += out[k, i] * out[k, j]
            L[i, j] = s
    for i in range(n):
        for j in range(i, n):
            out[i, j] = L[i, j]
            out[j, i] = L[i, j]
    return True
