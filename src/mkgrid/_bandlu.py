r"""Compiled (numba) band LU without pivoting for the small 2-D direct levels (:class:`mkgrid.linalg.DirectSolver`).

The matrices of a 2-D vertex grid couple each vertex with its 8 neighbours (reflected at the boundary), so in
the grid's ``ij`` order (the last axis fastest) every row's columns lie within ``N_1 + 2`` of the diagonal,
``N_1`` the last axis's cell count; numbered with the first axis fastest instead (the transposed order, taken
where that axis is shorter) within ``N_0 + 2``.  Gaussian elimination without pivoting keeps the fill inside
that band: :math:`n\,k_l k_u` multiply-adds for ``n`` unknowns, 0.1 Mflop at :math:`17^2` vertices and 1.3 at
:math:`33^2`, in a dense ``(n, k_l + k_u + 1)`` array whose rows are contiguous.  SuperLU's general sparse
factorisation costs its set-up and supernode bookkeeping there: measured 1.0 ms at :math:`17^2` and 4.7 ms at
:math:`33^2` (COLAMD), the band LU a small fraction of that (``benchmarks/small_grids.py``, the module's tests).

Why no pivoting: the pinned Newton matrices (:func:`mkgrid.solvers.newton._null_space_step`) are the monotone
operator :math:`L_A` with one doubled diagonal (a nonsingular, irreducibly diagonally dominant M-matrix, for
which elimination without pivoting is stable) plus the density's linearisation, a small perturbation of it.
Where that fails, :func:`factor` says so: a pivot below :data:`PIVOT_RTOL` of its row's largest original entry,
or an entry of the factors grown beyond :data:`MAX_GROWTH` times the matrix's largest (or not finite), and the
caller falls back to SuperLU (partial pivoting).

Imported only where numba is installed.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["BandLU", "bandwidths", "factor", "transposed_order", "warm_up", "PIVOT_RTOL", "MAX_GROWTH"]

_JIT = {"cache": True, "error_model": "numpy", "nogil": True}
_u = np.uint64

#: a pivot smaller than this fraction of its row's largest entry (of the matrix as given) refuses the factorisation
PIVOT_RTOL = 1e-8
#: an entry of the factors larger than this many times the matrix's largest entry refuses the factorisation
MAX_GROWTH = 1e8


@njit(**_JIT)
def _bandwidths(indptr, indices, order):
    """``(kl, ku)`` of the matrix renumbered by ``order`` (``order[old] = new``; an empty ``order``: as it is)."""
    n = indptr.size - 1
    kl = 0
    ku = 0
    renumber = order.size > 0
    for i in range(n):
        r = order[i] if renumber else i
        for p in range(indptr[i], indptr[i + 1]):
            c = order[indices[p]] if renumber else indices[p]
            if c < r:
                kl = max(kl, r - c)
            else:
                ku = max(ku, c - r)
    return kl, ku


@njit(**_JIT)
def _factor(indptr, indices, data, order, kl, ku, ab, pivot_rtol, max_growth):
    """Band LU of the CSR matrix renumbered by ``order`` into ``ab`` (row ``i``, column ``j`` at
    ``ab[i, kl + j - i]``; L's unit diagonal implied); returns 0, or ``1 + row`` of the first refused pivot,
    or ``-1`` for growth (or a non-finite entry)."""
    n = indptr.size - 1
    w = kl + ku + 1
    renumber = order.size > 0
    ab[:, :] = 0.0
    scale = np.zeros(n)
    amax = 0.0
    for i in range(n):
        r = order[i] if renumber else i
        for p in range(indptr[i], indptr[i + 1]):
            c = order[indices[p]] if renumber else indices[p]
            ab[r, kl + c - r] += data[p]
            a = abs(data[p])
            if a > scale[r]:
                scale[r] = a
        if scale[r] > amax:
            amax = scale[r]
    bound = max_growth * amax
    # the elimination on the flat array with unsigned offsets (no wrap-around test: the inner loop vectorises)
    flat = ab.reshape(-1)
    uw = _u(w)
    for k in range(n):
        uk = _u(k)
        piv = flat[uk * uw + _u(kl)]
        if not abs(piv) > pivot_rtol * scale[k]:
            return 1 + k
        inv = 1.0 / piv
        length = _u(min(n - 1, k + ku) - k)
        bk = uk * uw + _u(kl + 1)  # row k, column k + 1
        for i in range(k + 1, min(n - 1, k + kl) + 1):
            s = _u(i) * uw + _u(kl + k - i)  # row i, column k
            m = flat[s] * inv
            if m == 0.0:
                continue
            flat[s] = m
            s += _u(1)
            for t in range(length):
                flat[s + t] -= m * flat[bk + t]
    for p in range(flat.size):
        if not abs(flat[p]) <= bound:
            return -1
    return 0


@njit(**_JIT)
def _dot(flat, base, y, lo, hi):
    """``sum(flat[base + j] * y[j] for j in lo .. hi - 1)`` in four interleaved partial sums (they vectorise
    without fast-math, and round the same on every machine)."""
    s0 = s1 = s2 = s3 = 0.0
    j = lo
    while j + 4 <= hi:
        uj = _u(j)
        s0 += flat[base + uj] * y[uj]
        s1 += flat[base + uj + _u(1)] * y[uj + _u(1)]
        s2 += flat[base + uj + _u(2)] * y[uj + _u(2)]
        s3 += flat[base + uj + _u(3)] * y[uj + _u(3)]
        j += 4
    while j < hi:
        s0 += flat[base + _u(j)] * y[_u(j)]
        j += 1
    return (s0 + s1) + (s2 + s3)


@njit(**_JIT)
def _solve(ab, kl, ku, order, B, X):
    """``X = A^{-1} B`` from the factors of :func:`_factor` (``B``, ``X`` shaped ``(n, m)`` in the original
    numbering; may be the same array)."""
    n, m = B.shape
    w = ab.shape[1]
    flat = ab.reshape(-1)
    renumber = order.size > 0
    Y = np.empty((m, n))
    for i in range(n):
        r = order[i] if renumber else i
        for c in range(m):
            Y[c, r] = B[i, c]
    for c in range(m):
        y = Y[c]
        for i in range(n):  # L y = b (unit lower); row i, column j at i * w + kl + j - i
            y[i] -= _dot(flat, _u(i * w + kl - i), y, max(0, i - kl), i)
        for i in range(n - 1, -1, -1):  # U x = y
            y[i] = (y[i] - _dot(flat, _u(i * w + kl - i), y, i + 1, min(n, i + ku + 1))) / flat[_u(i * w + kl)]
    for i in range(n):
        r = order[i] if renumber else i
        for c in range(m):
            X[i, c] = Y[c, r]


_NO_ORDER = np.empty(0, dtype=np.int64)


def transposed_order(shape) -> np.ndarray:
    """``order[old] = new`` numbering a 2-D vertex grid of ``shape`` with the first axis fastest."""
    n0, n1 = (int(s) for s in shape)
    return np.arange(n0 * n1, dtype=np.int64).reshape(n1, n0).T.reshape(-1).copy()


def bandwidths(matrix, order=None) -> tuple[int, int]:
    """``(kl, ku)``: the lower and upper half-bandwidths of a CSR matrix (renumbered by ``order``)."""
    return _bandwidths(matrix.indptr, matrix.indices, _NO_ORDER if order is None else order)


class BandLU:
    """The factors of one matrix; :meth:`solve` takes right-hand sides shaped ``(n,)`` or ``(n, m)``."""

    __slots__ = ("ab", "kl", "ku", "order", "n")

    def __init__(self, ab, kl, ku, order):
        self.ab, self.kl, self.ku, self.order, self.n = ab, kl, ku, order, ab.shape[0]

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        b = np.asarray(rhs, dtype=float)
        B = b.reshape(self.n, -1)
        if not B.flags.c_contiguous:
            B = np.ascontiguousarray(B)
        X = np.empty(B.shape)
        _solve(self.ab, self.kl, self.ku, self.order, B, X)
        return X.reshape(b.shape)


def factor(matrix, order=None, bands=None) -> BandLU | None:
    """Band LU of a square CSR ``matrix`` (numbered by ``order``: ``order[old] = new``, default as it is), or
    ``None`` where a pivot is refused or the factors grow (module notes).  ``bands``: its ``(kl, ku)`` if known."""
    order = _NO_ORDER if order is None else np.asarray(order, dtype=np.int64)
    kl, ku = bands if bands is not None else _bandwidths(matrix.indptr, matrix.indices, order)
    n = matrix.shape[0]
    ab = np.empty((n, kl + ku + 1))
    data = np.asarray(matrix.data, dtype=float)
    status = _factor(matrix.indptr, matrix.indices, data, order, kl, ku, ab, PIVOT_RTOL, MAX_GROWTH)
    if status != 0:
        return None
    return BandLU(ab, kl, ku, order)


def warm_up() -> None:
    """Load (or compile) the kernels on a tiny matrix, with and without a renumbering, int32 and int64 indices."""
    import scipy.sparse as sp

    A = sp.csr_matrix(np.array([[4.0, -1.0, 0.0, 0.0], [-1.0, 4.0, -1.0, 0.0], [0.0, -1.0, 4.0, -1.0],
                                [0.0, 0.0, -1.0, 4.0]]))
    for dtype in (np.int32, np.int64):
        M = sp.csr_matrix((A.data, A.indices.astype(dtype), A.indptr.astype(dtype)), shape=A.shape)
        for order in (None, transposed_order((2, 2))):
            lu = factor(M, order)
            lu.solve(np.ones(4))
            lu.solve(np.ones((4, 2)))
