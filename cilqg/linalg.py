"""Small dense linear algebra on the model's fixed block sizes, with explicit loops for numba.

Inside ``njit`` code explicit loops with compile-time bounds (``NX = 4``, ``NU = NW = 2``) beat ``@``
and ``np.linalg`` several times over on these tiny blocks: no temporaries, no BLAS calls, and LLVM
unrolls them.

Products with the motion Jacobian ``A`` of `model.jacobians_at` (`motion_sandwich`) and with a
diagonal covariance (`sandwich_diagonal`) leave out the terms an exact zero multiplies and take
those an exact one multiplies as they are, adding the rest in the dense loops' order from the same
``0.0``: bit for bit the dense products for finite entries, in about half the multiplications.
"""
import numpy as np

from .jit import njit
from .model import NW, NX


@njit(inline='always')
def times_transpose(M, A, out):
    """``out = M A^T`` for ``M (4, 4)``, ``A (4, 4)``."""
    for i in range(NX):
        for j in range(NX):
            s = 0.0
            for k in range(NX):
                s += M[i, k] * A[j, k]
            out[i, j] = s


@njit(inline='always')
def sandwich(A, S, out, tmp):
    """``out = A S A^T`` for ``A (4, 4)``, ``S (4, 4)`` (``tmp`` is a 4x4 scratch)."""
    for i in range(NX):
        for j in range(NX):
            s = 0.0
            for k in range(NX):
                s += A[i, k] * S[k, j]
            tmp[i, j] = s
    times_transpose(tmp, A, out)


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


#: The entries of a motion Jacobian (`model.jacobians_at`) that are not those of the identity: the
#: position's change with speed and heading, the speed's with itself (1 but under the clamp of notes
#: N30, where it is ``Phi(z)``) and the heading's with speed.  Its speed tangent
#: (`model.speed_jacobians`) is zero but for the first four (and, under the clamp, ``(2, 2)``, ``(3, 2)``).
#: The products below take them as the tuple ``a = (a02, a03, a12, a13, a22, a32)`` of `motion_entries`.
MOTION_ENTRIES = ((0, 2), (0, 3), (1, 2), (1, 3), (2, 2), (3, 2))


@njit(inline='always')
def motion_entries(A, k):
    """The entries `MOTION_ENTRIES` of the motion Jacobian ``A[k]``, as the tuple the products take."""
    return A[k, 0, 2], A[k, 0, 3], A[k, 1, 2], A[k, 1, 3], A[k, 2, 2], A[k, 3, 2]


@njit(inline='always')
def motion_times(a, M, out):
    """``out = A M`` for ``M (4, 4)`` and the motion Jacobian ``A`` of the entries ``a``."""
    a02, a03, a12, a13, a22, a32 = a
    for j in range(NX):
        m0, m1, m2, m3 = M[0, j], M[1, j], M[2, j], M[3, j]
        out[0, j] = 0.0 + m0 + a02 * m2 + a03 * m3
        out[1, j] = 0.0 + m1 + a12 * m2 + a13 * m3
        out[2, j] = 0.0 + a22 * m2
        out[3, j] = 0.0 + a32 * m2 + m3


@njit(inline='always')
def times_motion_transpose(M, a, out):
    """``out = M A^T`` for ``M (4, 4)`` and the motion Jacobian ``A`` of the entries ``a``."""
    a02, a03, a12, a13, a22, a32 = a
    for i in range(NX):
        m0, m1, m2, m3 = M[i, 0], M[i, 1], M[i, 2], M[i, 3]
        out[i, 0] = 0.0 + m0 + m2 * a02 + m3 * a03
        out[i, 1] = 0.0 + m1 + m2 * a12 + m3 * a13
        out[i, 2] = 0.0 + m2 * a22
        out[i, 3] = 0.0 + m2 * a32 + m3


@njit(inline='always')
def times_motion(M, a, out):
    """``out = M A`` for ``M (4, 4)`` and the motion Jacobian ``A`` of the entries ``a``."""
    a02, a03, a12, a13, a22, a32 = a
    for i in range(NX):
        m0, m1, m2, m3 = M[i, 0], M[i, 1], M[i, 2], M[i, 3]
        out[i, 0] = 0.0 + m0
        out[i, 1] = 0.0 + m1
        out[i, 2] = 0.0 + m0 * a02 + m1 * a12 + m2 * a22 + m3 * a32
        out[i, 3] = 0.0 + m0 * a03 + m1 * a13 + m3


@njit(inline='always')
def add_motion_transpose_times(C, a, M, out):
    """``out = C + A^T M`` for ``C``, ``M (4, 4)`` and the motion Jacobian ``A`` of the entries ``a``
    (each sum begun at ``C``'s entry)."""
    a02, a03, a12, a13, a22, a32 = a
    for j in range(NX):
        m0, m1, m2, m3 = M[0, j], M[1, j], M[2, j], M[3, j]
        out[0, j] = C[0, j] + m0
        out[1, j] = C[1, j] + m1
        out[2, j] = C[2, j] + a02 * m0 + a12 * m1 + a22 * m2 + a32 * m3
        out[3, j] = C[3, j] + a03 * m0 + a13 * m1 + m3


@njit(inline='always')
def add_motion_transpose_times_vector(c, a, m, out):
    """``out = c + A^T m`` for vectors ``c``, ``m`` (4,) and the motion Jacobian ``A`` of the entries ``a``."""
    a02, a03, a12, a13, a22, a32 = a
    m0, m1, m2, m3 = m[0], m[1], m[2], m[3]
    out[0] = c[0] + m0
    out[1] = c[1] + m1
    out[2] = c[2] + a02 * m0 + a12 * m1 + a22 * m2 + a32 * m3
    out[3] = c[3] + a03 * m0 + a13 * m1 + m3


@njit(inline='always')
def motion_sandwich(a, S, out, tmp):
    """`sandwich` ``out = A S A^T`` for the motion Jacobian ``A`` of the entries ``a`` (``tmp`` a 4x4 scratch)."""
    motion_times(a, S, tmp)
    times_motion_transpose(tmp, a, out)


@njit(inline='always')
def is_diagonal(S):
    """Whether the off-diagonal entries of the 4x4 ``S`` are all zero."""
    for i in range(NX):
        for j in range(NX):
            if i != j and S[i, j] != 0.0:
                return False
    return True


@njit(inline='always')
def sandwich_diagonal(A, S, out, tmp, diagonal):
    """`sandwich` ``out = A S A^T``; ``diagonal``: ``S``'s off-diagonal entries are zero (`is_diagonal`),
    and ``A S`` is taken column by column as ``A[:, j] S[j, j]``."""
    if not diagonal:
        sandwich(A, S, out, tmp)
        return
    for i in range(NX):
        for j in range(NX):
            tmp[i, j] = 0.0 + A[i, j] * S[j, j]
    times_transpose(tmp, A, out)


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
