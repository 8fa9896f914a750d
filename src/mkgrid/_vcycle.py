r"""Compiled (numba) multigrid for :class:`mkgrid.linalg.MultigridSolver`: two V-cycles and a BiCGSTAB.

**The CSR cycle**, :class:`CompiledVCycle`, applies in one compiled call what
``MultilevelSolver.aspreconditioner(cycle="V")`` applies for the hierarchies
of :class:`mkgrid.linalg.MultigridSolver` (PyAMG's ``MultilevelSolver.solve``
with ``maxiter=1`` and a zero initial guess, its recursive ``__solve``):
on every level but the coarsest

1. :math:`x = 0`, one forward Gauss-Seidel sweep on :math:`A x = b`;
2. :math:`r = b - A x`, the coarse right-hand side :math:`R r`, the coarse
   correction :math:`e` from zero by the same cycle one level down;
3. :math:`x \mathrel{+}= P e`, one backward Gauss-Seidel sweep;

and on the coarsest level a solve with the sparse LU factors that
:func:`scipy.sparse.linalg.splu` computes for PyAMG's ``"splu"`` coarse solver.
Why: at small and medium grids PyAMG's cycle costs its Python overhead
(measured 0.77 ms per cycle at :math:`65^2` vertices against 0.21 ms here).
Equality: the sweeps, the residual and the products with :math:`P` and
:math:`R` are the loops of PyAMG's ``amg_core.gauss_seidel`` and SciPy's
``csr_matvec`` in the same order (no fused multiply-adds: numba compiles
without fast-math), so they round identically.  Only the coarsest solve differs:
the same factors :math:`P_r A P_c = L U`, applied by plain column-oriented
triangular solves instead of SuperLU's supernodal ones, which sum in another
order (differences of a few units in the last place on the coarsest grid,
carried up to the finest as relative differences of order :math:`10^{-15}`).
It runs for matrices that are no stencils of the grid (then the hierarchy is
SciPy's products).

**The stencil hierarchy**, :class:`StencilHierarchy` (the default), stores every
level as a stencil of its vertex grid and does all of a solve compiled:

* the Galerkin products :math:`P^T A P` as a fixed tensor contraction
  (:func:`galerkin`, parallel over coarse grid lines): the structure of SciPy's
  ``P.T @ A @ P``, its values to rounding, 4-6x less set-up time than SciPy's
  two sparse products per level at 1025^2, 81^3 and 129^3;
* :math:`P` and :math:`R = P^T` applied matrix-free (bit for bit SciPy's CSR
  products);
* the smoother: multicolour Gauss-Seidel (parallel; its colour classes are
  independent sets) or PyAMG's lexicographic sweeps (with the same matrices
  :class:`CompiledVCycle`'s cycle bit for bit, but for the coarsest solve);
* SciPy's BiCGSTAB algorithm in one call (:func:`krylov_bicgstab`), its vector
  operations fused with their reductions, parallel.

Measured (``benchmarks/vcycle.py``, 2 cores, on the first Newton matrix, to
rtol 1e-8, against SciPy's products + :class:`CompiledVCycle` + SciPy's
``bicgstab``): set-up 17.6 -> 11.1 ms at 257^2, 351 -> 81 ms at 1025^2,
47 -> 23 ms at 41^3, 460 -> 91 ms at 81^3, 1897 -> 324 ms at 129^3; one cycle
3.8 -> 2.3, 58.9 -> 32.5, 5.8 -> 4.9, 44.7 -> 32.6, 181 -> 138 ms; BiCGSTAB
iterations 8 -> 5, 8 -> 5, 6 -> 5, 6 -> 5, 7 -> 5; a solve 79 -> 32, 1344 ->
421, 91 -> 67, 757 -> 459, 3565 -> 1820 ms.

Imported only when numba is installed.
"""

from __future__ import annotations

import sys
import weakref
from functools import cache, lru_cache

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numba import njit, prange

__all__ = ["CompiledVCycle", "StencilHierarchy", "StencilMatrix", "StencilVCycle", "hierarchy_size", "warm_up"]

# Layout of the hierarchy.  The finest level's CSR arrays are passed as they are (the largest: copying them would
# cost memory and set-up time); the smaller ones are packed: their index arrays concatenated into one int64 array
# ``ints``, their values into one float64 array ``reals`` (few arguments keep numba's per-call dispatch cheap).
# ``table`` has one row per packed matrix: level k = 1 .. nlev-1 holds A_k, P_k, R_k in rows 3(k-1) + 0, 1, 2 (CSR),
# then come L and U of the coarsest matrix (CSC) and a last row for the permutations of the coarsest LU.
_PTR, _N, _IND, _DAT, _NNZ = range(5)

# Speed: entries and columns are indexed with unsigned integers, which spares numba's negative-index wrap-around
# test on every access (measured: the CSR residual 52 -> 31 us at 65^2 vertices, SciPy's matvec 39 us), and
# error_model="numpy" drops the zero-division test (the Gauss-Seidel division is guarded as in PyAMG).  The GIL is
# released: a cycle touches no Python object.
_JIT = {"cache": True, "error_model": "numpy", "nogil": True}
_u = np.uint64


@njit(cache=True, inline="always")
def _sparse(ints, reals, table, m):
    """Index pointer, indices and values of packed matrix ``m`` (views)."""
    p, n, i, d, nnz = table[m, _PTR], table[m, _N], table[m, _IND], table[m, _DAT], table[m, _NNZ]
    return ints[p:p + n + 1], ints[i:i + nnz], reals[d:d + nnz]


@njit(**_JIT)
def gauss_seidel(indptr, indices, data, x, b, start, stop, step):
    """One Gauss-Seidel sweep over rows ``start, start + step, ...`` (not ``stop``) of the CSR matrix, in place.

    The loop of PyAMG's ``amg_core.gauss_seidel``: the off-diagonal sum in
    storage order, the (last stored) diagonal entry, rows with a zero diagonal
    left unchanged.
    """
    i = start
    while i != stop:
        rsum = 0.0
        diag = 0.0
        for jj in range(_u(indptr[i]), _u(indptr[i + 1])):
            j = indices[jj]
            if i == j:
                diag = data[jj]
            else:
                rsum += data[jj] * x[_u(j)]
        if diag != 0.0:
            x[i] = (b[i] - rsum) / diag
        i += step


@njit(**_JIT)
def forward_from_zero(indptr, indices, data, x, b):
    """:func:`gauss_seidel` forward over all rows from ``x = 0``, which it writes, with the same result.

    Why it may skip the columns right of the diagonal: their ``x`` is still an
    exact zero, so PyAMG adds exact (signed) zeros, which leave a sum that
    started at ``+0.0`` unchanged; the rounding of every other term is the same.
    Skipping them halves the work and shortens the chain of dependent additions
    that bounds a sweep's speed.
    """
    for i in range(indptr.size - 1):
        rsum = 0.0
        diag = 0.0
        for jj in range(_u(indptr[i]), _u(indptr[i + 1])):
            j = indices[jj]
            if j < i:
                rsum += data[jj] * x[_u(j)]
            elif j == i:
                diag = data[jj]
        x[i] = (b[i] - rsum) / diag if diag != 0.0 else 0.0


@njit(**_JIT)
def matvec(indptr, indices, data, x, y):
    """``y = A x`` for the CSR matrix, summed as SciPy's ``csr_matvec`` sums (from zero, in storage order)."""
    for i in range(indptr.size - 1):
        s = 0.0
        for jj in range(_u(indptr[i]), _u(indptr[i + 1])):
            s += data[jj] * x[_u(indices[jj])]
        y[i] = s


@njit(**_JIT)
def residual(indptr, indices, data, x, b, r):
    """``r = b - A x``: NumPy's ``b - (A @ x)``, with ``A @ x`` summed as :func:`matvec`."""
    for i in range(indptr.size - 1):
        s = 0.0
        for jj in range(_u(indptr[i]), _u(indptr[i + 1])):
            s += data[jj] * x[_u(indices[jj])]
        r[i] = b[i] - s


@njit(**_JIT)
def add_matvec(indptr, indices, data, x, y):
    """``y += A x``: NumPy's ``y += A @ x`` (the product summed first, then added)."""
    for i in range(indptr.size - 1):
        s = 0.0
        for jj in range(_u(indptr[i]), _u(indptr[i + 1])):
            s += data[jj] * x[_u(indices[jj])]
        y[i] += s


@njit(**_JIT)
def lu_solve(Lp, Li, Lx, Up, Ui, Ux, perm_r, perm_c, b, x, work):
    """``x = A^{-1} b`` from ``Pr A Pc = L U`` (CSC factors and permutations as SuperLU gives them).

    ``(Pr b)[perm_r[i]] = b[i]`` and ``x[i] = z[perm_c[i]]`` with ``L U z = Pr b``.
    """
    n = b.size
    for i in range(n):
        work[perm_r[i]] = b[i]
    for j in range(n):  # L y = c, by columns; the diagonal is found before its column is eliminated
        d = 1.0
        for jj in range(Lp[j], Lp[j + 1]):
            if Li[jj] == j:
                d = Lx[jj]
        yj = work[j] / d
        work[j] = yj
        for jj in range(Lp[j], Lp[j + 1]):
            i = Li[jj]
            if i > j:
                work[i] -= Lx[jj] * yj
    for j in range(n - 1, -1, -1):  # U z = y, by columns from the last
        d = 1.0
        for jj in range(Up[j], Up[j + 1]):
            if Ui[jj] == j:
                d = Ux[jj]
        zj = work[j] / d
        work[j] = zj
        for jj in range(Up[j], Up[j + 1]):
            i = Ui[jj]
            if i < j:
                work[i] -= Ux[jj] * zj
    for i in range(n):
        x[i] = work[perm_c[i]]


@njit(**_JIT)
def _down(Ap, Aj, Ax, Rp, Rj, Rx, x, b, r, b_coarse):
    """Pre-smooth ``A x = b`` from zero (into ``x``), ``r = b - A x``, ``b_coarse = R r``."""
    forward_from_zero(Ap, Aj, Ax, x, b)
    residual(Ap, Aj, Ax, x, b, r)
    matvec(Rp, Rj, Rx, r, b_coarse)


@njit(**_JIT)
def _up(Ap, Aj, Ax, Pp, Pj, Px, x, b, x_coarse):
    """``x += P x_coarse``, then one backward sweep on ``A x = b``."""
    add_matvec(Pp, Pj, Px, x_coarse, x)
    gauss_seidel(Ap, Aj, Ax, x, b, x.size - 1, -1, -1)


@njit(**_JIT)
def vcycle(b, fine, ints, reals, table, nlev):
    """One V-cycle from the zero initial guess; returns the new vector ``x``.

    ``fine`` holds the finest level's CSR arrays ``(A, P, R)`` as they are
    (indptr, indices, data each; unused when ``nlev == 0``), the packed
    ``ints`` / ``reals`` / ``table`` the levels ``1 .. nlev - 1`` and the
    coarsest LU (see :class:`_Packer`).
    """
    A0p, A0j, A0x, P0p, P0j, P0x, R0p, R0j, R0x = fine
    n0 = b.size
    c = 3 * max(nlev - 1, 0)  # the table row of the coarsest L (then U, then the permutations)
    # level sizes, and where the vectors of the levels k >= 1 live in the work arrays: start[k]:start[k + 1]
    sizes = np.empty(nlev + 1, dtype=np.int64)
    sizes[0] = n0
    for k in range(1, nlev):
        sizes[k] = table[3 * (k - 1), _N]
    sizes[nlev] = table[c, _N]
    start = np.zeros(nlev + 2, dtype=np.int64)
    for k in range(1, nlev + 1):
        start[k + 1] = start[k] + sizes[k]
    xs = np.empty(start[nlev + 1])
    bs = np.empty(start[nlev + 1])
    r = np.empty(max(n0, sizes[nlev]))
    out = np.empty(n0)

    # down: pre-smooth from zero, restrict the residual
    if nlev > 0:
        _down(A0p, A0j, A0x, R0p, R0j, R0x, out, b, r[:n0], bs[start[1]:start[2]])
    for k in range(1, nlev):
        Ap, Aj, Ax = _sparse(ints, reals, table, 3 * (k - 1))
        Rp, Rj, Rx = _sparse(ints, reals, table, 3 * (k - 1) + 2)
        _down(Ap, Aj, Ax, Rp, Rj, Rx, xs[start[k]:start[k + 1]], bs[start[k]:start[k + 1]], r[:sizes[k]],
              bs[start[k + 1]:start[k + 2]])

    # the coarsest level: the LU solve
    Lp, Li, Lx = _sparse(ints, reals, table, c)
    Up, Ui, Ux = _sparse(ints, reals, table, c + 1)
    nc = table[c + 2, _N]
    perm_r = ints[table[c + 2, _PTR]:table[c + 2, _PTR] + nc]
    perm_c = ints[table[c + 2, _IND]:table[c + 2, _IND] + nc]
    if nlev == 0:
        lu_solve(Lp, Li, Lx, Up, Ui, Ux, perm_r, perm_c, b, out, r[:nc])
        return out
    lu_solve(Lp, Li, Lx, Up, Ui, Ux, perm_r, perm_c, bs[start[nlev]:start[nlev + 1]], xs[start[nlev]:start[nlev + 1]],
             r[:nc])

    # up: prolongate the correction, post-smooth backwards
    for k in range(nlev - 1, 0, -1):
        Ap, Aj, Ax = _sparse(ints, reals, table, 3 * (k - 1))
        Pp, Pj, Px = _sparse(ints, reals, table, 3 * (k - 1) + 1)
        _up(Ap, Aj, Ax, Pp, Pj, Px, xs[start[k]:start[k + 1]], bs[start[k]:start[k + 1]],
            xs[start[k + 1]:start[k + 2]])
    _up(A0p, A0j, A0x, P0p, P0j, P0x, out, b, xs[start[1]:start[2]])
    return out


class _Packer:
    """Collects sparse matrices into the ``ints`` / ``reals`` / ``table`` layout of :func:`vcycle`."""

    def __init__(self):
        self.ints, self.reals, self.rows = [], [], []
        self.ni = self.nr = 0

    def _int(self, a):
        a = np.ascontiguousarray(a, dtype=np.int64)
        self.ints.append(a)
        self.ni += a.size
        return self.ni - a.size

    def add(self, indptr, indices, data):
        n, nnz = indptr.size - 1, data.size
        p, i = self._int(indptr), self._int(indices)
        self.reals.append(np.ascontiguousarray(data, dtype=np.float64))
        self.nr += nnz
        self.rows.append((p, n, i, self.nr - nnz, nnz))

    def add_permutations(self, perm_r, perm_c):
        self.rows.append((self._int(perm_r), perm_r.size, self._int(perm_c), 0, 0))

    def arrays(self):
        cat = lambda parts, dt: np.concatenate(parts).astype(dt, copy=False) if parts else np.empty(0, dt)  # noqa: E731
        return cat(self.ints, np.int64), cat(self.reals, np.float64), np.array(self.rows, dtype=np.int64)


def _as_csr(M) -> sp.csr_matrix:
    """``M`` as CSR without touching its storage order where it already is one (the order fixes the rounding)."""
    return M if sp.issparse(M) and M.format == "csr" else sp.csr_matrix(M)


def _csr_arrays(M: sp.csr_matrix):
    """indptr, indices, data of a CSR matrix, contiguous (copies only where they are not already)."""
    return (np.ascontiguousarray(M.indptr), np.ascontiguousarray(M.indices),
            np.ascontiguousarray(M.data, dtype=np.float64))


class CompiledVCycle(spla.LinearOperator):
    """One compiled V-cycle as a preconditioner: a :class:`~scipy.sparse.linalg.LinearOperator`.

    Parameters
    ----------
    levels : sequence of (A, P, R)
        Per level but the coarsest, finest first: the matrix and the
        prolongation from / restriction to the next coarser level (sparse;
        CSR is used as stored, anything else converted).
    coarse : sparse matrix
        The coarsest matrix, factorised here once with
        :func:`scipy.sparse.linalg.splu` (as PyAMG's ``"splu"`` coarse solver does).

    Notes
    -----
    Smoothing is one forward Gauss-Seidel sweep before and one backward sweep
    after the coarse correction, from a zero initial guess: the cycle of
    ``MultilevelSolver.aspreconditioner(cycle="V")`` with those smoothers and
    ``coarse_solver="splu"`` (see the module docstring for how exactly they agree).
    Each application allocates its own work vectors and releases the GIL, so
    one instance may be applied from several threads at once.
    """

    def __init__(self, levels, coarse):
        levels = [tuple(_as_csr(M) for M in level) for level in levels]
        # the finest level's arrays go in as they are: no copy of the largest matrices (memory, set-up time)
        if levels:
            fine = tuple(a for M in levels[0] for a in _csr_arrays(M))
        else:
            fine = (np.zeros(1, np.int32), np.zeros(0, np.int32), np.zeros(0)) * 3
        pack = _Packer()
        for level in levels[1:]:
            for M in level:
                pack.add(*_csr_arrays(M))
        Ac = sp.csc_matrix(coarse, copy=True)
        Ac.eliminate_zeros()
        if np.any(np.diff(Ac.indptr) == 0):
            # PyAMG would drop empty columns (and their rows) before factorising; the matrices here have none
            raise ValueError("the coarsest matrix has an empty column")
        lu = spla.splu(Ac)
        L, U = lu.L.tocsc(), lu.U.tocsc()
        pack.add(L.indptr, L.indices, L.data)
        pack.add(U.indptr, U.indices, U.data)
        pack.add_permutations(lu.perm_r, lu.perm_c)
        self._fine = fine
        self._ints, self._reals, self._table = pack.arrays()
        self._nlev = len(levels)
        n = levels[0][0].shape[0] if levels else Ac.shape[0]
        super().__init__(np.dtype(np.float64), (n, n))

    @classmethod
    def from_multilevel(cls, ml) -> CompiledVCycle:
        """The V-cycle of a PyAMG ``MultilevelSolver`` (its levels' ``A``, ``P``, ``R``; the last level's ``A``)."""
        return cls([(lvl.A, lvl.P, lvl.R) for lvl in ml.levels[:-1]], ml.levels[-1].A)

    @property
    def levels(self) -> int:
        """Number of levels, the coarsest included."""
        return self._nlev + 1

    def _matvec(self, b):
        b = np.ascontiguousarray(b, dtype=np.float64).reshape(-1)
        return vcycle(b, self._fine, self._ints, self._reals, self._table, self._nlev)


@cache
def warm_up() -> None:
    """Load (or compile, the first time on a machine) the V-cycle kernels on tiny problems, once per process: the
    CSR cycle and, in 2-D and 3-D (their different row kernels), the stencil hierarchy and its BiCGSTAB, on one
    thread and on all."""
    from .grid import Grid
    from .linalg import MultigridSolver, coarsening_levels
    from .stencils import operator_coefficients, pattern

    for d, n in ((2, 8), (3, 4)):
        g = Grid(n, d)
        A = np.broadcast_to(np.eye(d) / d, g.shape + (d, d))
        K = pattern(g).assemble(operator_coefficients(A, g.spacing)) + 1e-3 * sp.identity(g.size, format="csr")
        K = sp.csr_matrix(K)
        b = np.ones(g.size)
        if d == 2:
            ml, _ = MultigridSolver(g.cells, 2)._hierarchy(K)
            CompiledVCycle.from_multilevel(ml).matvec(b)
        for smoother in ("multicolour", "lexicographic"):
            for parallel in (False, True):
                H = StencilHierarchy(K, g.cells, coarsening_levels(g.cells, g.spacing, 2), smoother, parallel)
                H._table[:, _LPAR] = parallel  # the small levels too: load the parallel kernels
                H.bicgstab(K, b, maxiter=2, parallel=parallel)
        # the assembly's matrices share the pattern's read-only index arrays: numba compiles those apart
        for a in (K.indptr, K.indices):
            a.setflags(write=False)
        H = StencilHierarchy(K, g.cells, coarsening_levels(g.cells, g.spacing, 2))
        for parallel in (False, True):
            H.bicgstab(K, b, maxiter=2, parallel=parallel)


# ======================================================================================================================
# The stencil hierarchy: compiled Galerkin products, a multicolour (parallel) cycle and BiCGSTAB
# ======================================================================================================================
#
# Storage ("stencil format"): every matrix here is a stencil on a vertex grid whose entries couple a vertex only with
# its neighbours at displacements in {-1, 0, 1}^d.  A level is stored as ``vals[i * m + k]``: row ``i``, the ``k``-th
# of the level's ``m`` displacement *codes* (``code = 9 (dx + 1) + 3 (dy + 1) + (dz + 1)``, ascending, so that ``k``
# runs in CSR's sorted column order), zero where the neighbour is off the grid.  Grids are handled as 3-D, 2-D ones
# with a leading axis of one vertex.  Why: no column indices to stream (a 9-point row is 72 bytes instead of 108), the
# colour classes of the smoother are slices of the grid, and the Galerkin product is a fixed tensor contraction.
#
# Vectors that a level's stencil is applied to (``x`` of the smoother, the Krylov directions the cycle returns) are
# *padded*: ``pad = max |offset|`` zeros on both sides, so that ``x[pad + i + offset]`` is in bounds for every row and
# code; off-grid neighbours have zero coefficients, and zero times a finite value adds nothing (an exact zero).

_CENTRE = 13  # the code of displacement (0, 0, 0)
_PJIT = {**_JIT, "parallel": True}

# Columns of the level table of the stencil hierarchy (one row per level, the coarsest last).
(_LN, _LM, _LC, _LPAD, _LVST, _LOST, _LS0, _LS1, _LS2, _LH0, _LH1, _LH2, _LXST, _LBST, _LRST, _LPAR,
 _LVAR) = range(17)
_LCOLS = 17


@njit(cache=True, inline="always")
def _disp(code):
    """The displacement ``(dx, dy, dz)`` of a stencil code."""
    return code // 9 - 1, (code // 3) % 3 - 1, code % 3 - 1


@njit(cache=True, inline="always")
def _decode(off, s0, s1):
    """The displacement of a column offset ``dx s0 + dy s1 + dz``: ``dx`` and ``dy`` the nearest multiples of the
    strides, ``dz`` the rest (which names a neighbour only if ``|dz| <= 1``).  Unique where every axis of more than
    one vertex has at least three (checked by the caller)."""
    h0, h1 = s0 // 2, s1 // 2
    dx = (off > h0) - (off < -h0)
    rem = off - dx * s0
    dy = (rem > h1) - (rem < -h1)
    return dx, dy, rem - dy * s1


@njit(**_PJIT)
def csr_stencil_pass(indptr, indices, data, shape, pos, m, vals, used, scatter):
    """Check that a CSR matrix is a stencil of the grid; with ``scatter``, write it in the stencil format.

    Every entry must couple grid neighbours (``|d| <= 1`` per axis, the neighbour inside the grid: an offset of one
    from the end of a grid line to the start of the next is refused).  ``used[line]`` gets the bit mask of the codes
    of the line's entries; with ``scatter``, ``vals[i m + pos[code]]`` the values (duplicates summed in storage
    order).  Returns the number of entries that couple no neighbours, or whose code has ``pos[code] < 0``.

    Why so involved: decoding and checking each of 10^7 entries costs 4x a matrix-vector product.  A stencil's rows
    repeat one pattern of column offsets (the interior rows, and runs of boundary rows), so each line remembers the
    last row's offsets, their codes and the range of their displacements: a row with the same offsets whose
    displacements all stay inside the grid is checked by comparing offsets, and copied (measured 3x faster).
    """
    n0, n1, n2 = shape[0], shape[1], shape[2]
    s0, s1 = n1 * n2, n2
    bad = np.zeros(n0 * n1, np.int64)
    for xy in prange(n0 * n1):
        x, y = xy // n1, xy % n1
        pat_off = np.empty(27, np.int64)
        pat_pos = np.empty(27, np.int64)
        plen, ident, pmask, mask, nbad = -1, False, 0, 0, 0
        lox = hix = loy = hiy = loz = hiz = 0
        for z in range(n2):
            i = xy * n2 + z
            p0, cnt = indptr[i], indptr[i + 1] - indptr[i]
            r = i * m
            same = cnt == plen
            if same:
                for q in range(cnt):
                    if indices[p0 + q] - i != pat_off[q]:
                        same = False
                        break
            if same and 0 <= x + lox and x + hix < n0 and 0 <= y + loy and y + hiy < n1 and 0 <= z + loz and \
                    z + hiz < n2:
                mask |= pmask
                if scatter and ident:
                    for q in range(cnt):
                        vals[r + q] = data[p0 + q]
                elif scatter:
                    for k in range(m):
                        vals[r + k] = 0.0
                    for q in range(cnt):
                        vals[r + pat_pos[q]] += data[p0 + q]
                continue
            # another pattern: decode and check every entry, and remember the row's offsets
            ok = cnt <= 27
            lox = hix = loy = hiy = loz = hiz = 0
            pmask = 0
            if scatter:
                for k in range(m):
                    vals[r + k] = 0.0
            for q in range(cnt):
                off = indices[p0 + q] - i
                dx, dy, dz = _decode(off, s0, s1)
                if dz < -1 or dz > 1 or not (0 <= x + dx < n0 and 0 <= y + dy < n1 and 0 <= z + dz < n2):
                    nbad += 1
                    ok = False
                    continue
                code = 9 * dx + 3 * dy + dz + 13
                if pos[code] < 0:  # a code the caller has no column for
                    nbad += 1
                    ok = False
                    continue
                pmask |= 1 << code
                lox, hix, loy, hiy = min(lox, dx), max(hix, dx), min(loy, dy), max(hiy, dy)
                loz, hiz = min(loz, dz), max(hiz, dz)
                if q < 27:
                    pat_off[q], pat_pos[q] = off, pos[code]
                if scatter:
                    vals[r + pos[code]] += data[p0 + q]
            mask |= pmask
            plen = cnt if ok else -1
            ident = cnt == m
            for q in range(min(cnt, 27)):
                ident = ident and pat_pos[q] == q
        used[xy] = mask
        bad[xy] = nbad
    return bad.sum()


@njit(cache=True, inline="always")
def _axis_window(n, halved):
    """Per axis: the width of the Galerkin window of fine displacements (5 halved, 3 kept, 1 for a single vertex),
    its radius, and the number of coarse displacements (3, or 1 for a single vertex)."""
    if halved:
        return 5, 2, 3
    if n > 1:
        return 3, 1, 3
    return 1, 0, 1


@njit(cache=True, inline="always")
def _contract(src, dst, outer, width, inner, cw, halved):
    """``dst[o, D, q] = sum_f p(f - 2 D) src[o, f, q]`` along one axis of a window (the identity where kept).

    ``p`` is the 1-D linear interpolation weight (1 at 0, 1/2 at +-1), summed in ascending ``f``.
    """
    for o in range(outer):
        for D in range(cw):
            for q in range(inner):
                if halved:
                    c = 2 * D  # window position of f = 2 (D - 1), the centre of coarse displacement D - 1
                    s = src[(o * width + c) * inner + q]
                    if c >= 1:
                        s = 0.5 * src[(o * width + c - 1) * inner + q] + s
                    if c + 1 < width:
                        s = s + 0.5 * src[(o * width + c + 1) * inner + q]
                else:
                    s = src[(o * width + D) * inner + q]
                dst[(o * cw + D) * inner + q] = s


@njit(**_PJIT)
def galerkin(fvals, fm, fcodes, fshape, halved, cshape, cvals):
    r"""The Galerkin product :math:`P^T A P` of a stencil-format matrix for the multilinear prolongation ``P`` that
    halves the axes flagged in ``halved`` (the others kept), written to ``cvals`` in the stencil format with the full
    window of coarse codes.

    Why not two sparse products: for these ``P`` the product is a fixed tensor contraction.  Per coarse row, the
    rows of ``A`` under the row's restriction weights are summed into a dense window of fine displacements
    (:math:`R A`, at most 27 rows of 27 entries), which is then contracted with the 1-D interpolation weights one axis
    at a time (:math:`(R A) P`): a few hundred operations in L1 cache, no index arithmetic or hashing, parallel over
    coarse grid lines.  Values equal SciPy's ``P.T @ A @ P`` up to the order of summation (rounding).
    """
    f0, f1, f2 = fshape[0], fshape[1], fshape[2]
    c0, c1, c2 = cshape[0], cshape[1], cshape[2]
    h0, h1, h2 = halved[0], halved[1], halved[2]
    w0, r0, cw0 = _axis_window(f0, h0)
    w1, r1, cw1 = _axis_window(f1, h1)
    w2, r2, cw2 = _axis_window(f2, h2)
    cm = cw0 * cw1 * cw2
    wpos = np.empty(fm, np.int64)  # window position of each fine code, for a fine row at the window's centre
    for k in range(fm):
        dx, dy, dz = _disp(fcodes[k])
        wpos[k] = ((dx + r0) * w1 + dy + r1) * w2 + dz + r2
    for XY in prange(c0 * c1):
        X, Y = XY // c1, XY % c1
        W = np.empty(w0 * w1 * w2)
        T1 = np.empty(cw0 * w1 * w2)
        T2 = np.empty(cw0 * cw1 * w2)
        T3 = np.empty(cm)
        for Z in range(c2):
            W[:] = 0.0
            for ex in range(-h0, h0 + 1):
                fx = 2 * X + ex if h0 else X
                if fx < 0 or fx >= f0:
                    continue
                wx = 0.5 if ex != 0 else 1.0
                for ey in range(-h1, h1 + 1):
                    fy = 2 * Y + ey if h1 else Y
                    if fy < 0 or fy >= f1:
                        continue
                    wy = wx * (0.5 if ey != 0 else 1.0)
                    for ez in range(-h2, h2 + 1):
                        fz = 2 * Z + ez if h2 else Z
                        if fz < 0 or fz >= f2:
                            continue
                        w = wy * (0.5 if ez != 0 else 1.0)
                        r = ((fx * f1 + fy) * f2 + fz) * fm
                        shift = (ex * w1 + ey) * w2 + ez
                        for k in range(fm):
                            W[shift + wpos[k]] += w * fvals[r + k]
            _contract(W, T1, 1, w0, w1 * w2, cw0, h0)
            _contract(T1, T2, cw0, w1, w2, cw1, h1)
            _contract(T2, T3, cw0 * cw1, w2, 1, cw2, h2)
            r = (XY * c2 + Z) * cm
            for k in range(cm):
                cvals[r + k] = T3[k]


@njit(**_PJIT)
def stencil_row_counts(vals, m, counts):
    """Number of non-zero entries of each row (the CSR structure SciPy's product keeps: it drops exact zeros)."""
    n = counts.size
    for i in prange(n):
        c = 0
        for k in range(m):
            if vals[i * m + k] != 0.0:
                c += 1
        counts[i] = c


@njit(**_PJIT)
def stencil_to_csr(vals, m, off, indptr, indices, data):
    """The non-zero entries of a stencil-format matrix as CSR rows (``indptr`` from :func:`stencil_row_counts`),
    columns ascending."""
    n = indptr.size - 1
    for i in prange(n):
        p = indptr[i]
        for k in range(m):
            v = vals[i * m + k]
            if v != 0.0:
                indices[p] = i + off[k]
                data[p] = v
                p += 1


# ---- the smoother: Gauss-Seidel in the stencil format ----------------------------------------------------------------
#
# Multicolour ordering: the 2^d colour classes of vertices with equal coordinate parities are independent sets of a
# stencil with displacements in {-1, 0, 1}^d, so each class can be relaxed in any order or in parallel; the forward
# sweep takes the classes in lexicographic order of their parity vectors (axis 0 slowest), the backward sweep in the
# reverse order, so that the cycle stays symmetric for symmetric matrices.  The loops below realise that order
# without a pass per colour: along a line (and along the lines of a plane) an element of the first parity is relaxed,
# then the element before it, of the second parity, whose two neighbours of the first parity are now done ("lagged"
# order) -- the same result as the colour-by-colour order, streaming each row once (a pass per colour along a line
# measured 10-15% slower).  Across the outermost axis (planes in 3-D, lines in 2-D) the two parities are two
# parallel loops.  The result depends neither on the number of threads nor on their schedule.
#
# A row's update is the correction form ``x_i += (b_i - A_i x) / a_ii`` (skipped where ``a_ii = 0``): one loop over all
# codes, the diagonal's with the old ``x_i``; it equals PyAMG's update but for rounding.  The full windows of 9 (2-D)
# and 27 codes (3-D, every coarse level) get loops over the displacements with the grid's strides, which LLVM unrolls
# (measured 1.3x faster than a loop over an offset array); other stencils (the 19-point finest level in 3-D) loop
# over their offsets.  Each row update is written out in its line kernel: a numba function called per row is not
# inlined by LLVM and costs the unpacking of its array arguments (measured 7x slower), and numba-level inlining of
# the nested loops made a sweep take minutes to compile.
#
# Speed: rows of one class are independent, so a sweep is bound by memory traffic and throughput, not by the chain
# of dependent divisions of a lexicographic sweep; sequentially it costs about as much (stride-two access along the
# lines costs what the independence saves), in parallel it splits.

_VGEN, _V9, _V27 = 0, 1, 2  # row kernels: offsets from an array, the full 2-D window, the full 3-D window


@njit(**_JIT)
def _mc_line(vals, off, m, c, x, b, pad, i0, n, a):
    """Relax rows ``i0 .. i0 + n - 1`` of one grid line, parity ``a`` first, in the lagged order (any stencil)."""
    for u in range(a, n + 2, 2):  # u of parity a, then u - 1 of the other; past the end to flush the last
        for q in range(2):
            t = u - q
            if 0 <= t < n:
                i = i0 + t
                r = i * m
                s = 0.0
                for k in range(m):
                    s += vals[r + k] * x[pad + i + off[k]]
                d = vals[r + c]
                if d != 0.0:
                    x[pad + i] += (b[i] - s) / d


@njit(**_JIT)
def _mc_line9(vals, s1, x, b, pad, i0, n, a):
    """:func:`_mc_line` for the full 2-D window (codes 9 .. 17, row stride ``s1``)."""
    for u in range(a, n + 2, 2):
        for q in range(2):
            t = u - q
            if 0 <= t < n:
                i = i0 + t
                r = i * 9
                j = pad + i
                s = 0.0
                for dy in range(-1, 2):
                    for dz in range(-1, 2):
                        s += vals[r + 3 * dy + dz + 4] * x[j + dy * s1 + dz]
                d = vals[r + 4]
                if d != 0.0:
                    x[j] += (b[i] - s) / d


@njit(**_JIT)
def _mc_line27(vals, s0, s1, x, b, pad, i0, n, a):
    """:func:`_mc_line` for the full 3-D window (all 27 codes, strides ``s0``, ``s1``)."""
    for u in range(a, n + 2, 2):
        for q in range(2):
            t = u - q
            if 0 <= t < n:
                i = i0 + t
                r = i * 27
                j = pad + i
                s = 0.0
                for dx in range(-1, 2):
                    for dy in range(-1, 2):
                        for dz in range(-1, 2):
                            s += vals[r + 9 * dx + 3 * dy + dz + 13] * x[j + dx * s0 + dy * s1 + dz]
                d = vals[r + 13]
                if d != 0.0:
                    x[j] += (b[i] - s) / d


@njit(**_JIT)
def _mc_slab(vals, off, m, c, var, x, b, pad, n1, n2, base, nmid, smid, nin, a):
    """The lines ``base + y smid`` (``y < nmid``) of one plane, parity ``a`` first, in the lagged order."""
    for u in range(a, nmid + 2, 2):
        for q in range(2):
            y = u - q
            if 0 <= y < nmid:
                i0 = base + y * smid
                if var == _V9:
                    _mc_line9(vals, n2, x, b, pad, i0, nin, a)
                elif var == _V27:
                    _mc_line27(vals, n1 * n2, n2, x, b, pad, i0, nin, a)
                else:
                    _mc_line(vals, off, m, c, x, b, pad, i0, nin, a)


@njit(cache=True, inline="always")
def _outer(n0, n1, n2):
    """The grid as (outer, middle, inner) axes with strides: planes of lines of rows (a 2-D grid: lines of rows)."""
    if n0 > 1:
        return n0, n1 * n2, n1, n2, n2
    return n1, n2, 1, 0, n2


@njit(**_PJIT)
def mc_sweep_par(vals, off, m, c, var, x, b, pad, n0, n1, n2, a):
    """One multicolour Gauss-Seidel sweep, forward (``a = 0``) or backward (``a = 1``), parallel over planes."""
    nout, sout, nmid, smid, nin = _outer(n0, n1, n2)
    for q in range(2):
        p = a if q == 0 else 1 - a
        for u in prange((nout - p + 1) // 2):
            _mc_slab(vals, off, m, c, var, x, b, pad, n1, n2, (p + 2 * u) * sout, nmid, smid, nin, a)


@njit(**_JIT)
def mc_sweep_seq(vals, off, m, c, var, x, b, pad, n0, n1, n2, a):
    """:func:`mc_sweep_par` on one thread (small levels, where starting threads costs more than it saves)."""
    nout, sout, nmid, smid, nin = _outer(n0, n1, n2)
    for q in range(2):
        p = a if q == 0 else 1 - a
        for u in range((nout - p + 1) // 2):
            _mc_slab(vals, off, m, c, var, x, b, pad, n1, n2, (p + 2 * u) * sout, nmid, smid, nin, a)


@njit(**_JIT)
def lex_sweep(vals, off, m, c, x, b, pad, a):
    """Lexicographic Gauss-Seidel, forward (``a = 0``) or backward (``a = 1``) over all rows: PyAMG's loop
    (the off-diagonal sum in storage order, then the division; a zero diagonal leaves the row unchanged)."""
    n = b.size
    for t in range(n):
        i = t if a == 0 else n - 1 - t
        r = i * m
        s = 0.0
        for k in range(c):
            s += vals[r + k] * x[pad + i + off[k]]
        for k in range(c + 1, m):
            s += vals[r + k] * x[pad + i + off[k]]
        d = vals[r + c]
        if d != 0.0:
            x[pad + i] = (b[i] - s) / d


@njit(**_JIT)
def lex_forward_from_zero(vals, off, m, c, x, b, pad):
    """:func:`lex_sweep` forward from ``x = 0``: only the codes below the diagonal (see :func:`forward_from_zero`)."""
    for i in range(b.size):
        r = i * m
        s = 0.0
        for k in range(c):
            s += vals[r + k] * x[pad + i + off[k]]
        d = vals[r + c]
        x[pad + i] = (b[i] - s) / d if d != 0.0 else 0.0


# ---- residual and grid transfers ------------------------------------------------------------------------------------

_CHUNK = 4096  # rows per parallel task of the row-wise loops (and per partial sum of the Krylov reductions)


@njit(**_JIT)
def stencil_residual_rows(vals, off, m, var, n1, n2, x, b, r, pad, lo, hi, sub=True):
    """``r = b - A x`` (``sub``; else ``r = A x``) on rows ``lo .. hi - 1``, the product summed in storage order
    (as :func:`matvec`)."""
    if var == _V9:
        for i in range(lo, hi):
            s = 0.0
            for dy in range(-1, 2):
                for dz in range(-1, 2):
                    s += vals[i * 9 + 3 * dy + dz + 4] * x[pad + i + dy * n2 + dz]
            r[i] = b[i] - s if sub else s
    elif var == _V27:
        s0 = n1 * n2
        for i in range(lo, hi):
            s = 0.0
            for dx in range(-1, 2):
                for dy in range(-1, 2):
                    for dz in range(-1, 2):
                        s += vals[i * 27 + 9 * dx + 3 * dy + dz + 13] * x[pad + i + dx * s0 + dy * n2 + dz]
            r[i] = b[i] - s if sub else s
    else:
        for i in range(lo, hi):
            s = 0.0
            q = i * m
            for k in range(m):
                s += vals[q + k] * x[pad + i + off[k]]
            r[i] = b[i] - s if sub else s


@njit(**_PJIT)
def stencil_residual_par(vals, off, m, var, n1, n2, x, b, r, pad):
    """:func:`stencil_residual_rows` on all rows, parallel over chunks of rows."""
    n = b.size
    for ch in prange((n + _CHUNK - 1) // _CHUNK):
        stencil_residual_rows(vals, off, m, var, n1, n2, x, b, r, pad, ch * _CHUNK, min(n, (ch + 1) * _CHUNK))


@njit(**_JIT)
def _restrict_line(r, f0, f1, f2, h0, h1, h2, bc, c1, c2, XY):
    """``bc = R r`` on coarse line ``XY``: the rows of ``R = P^T`` matrix-free, summed in CSR's column order."""
    X, Y = XY // c1, XY % c1
    fx0, fx1 = (2 * X - (X > 0), 2 * X + (2 * X + 1 < f0)) if h0 else (X, X)
    fy0, fy1 = (2 * Y - (Y > 0), 2 * Y + (2 * Y + 1 < f1)) if h1 else (Y, Y)
    for Z in range(c2):
        fz0, fz1 = (2 * Z - (Z > 0), 2 * Z + (2 * Z + 1 < f2)) if h2 else (Z, Z)
        s = 0.0
        for fx in range(fx0, fx1 + 1):
            wx = 0.5 if (h0 and fx != 2 * X) else 1.0
            for fy in range(fy0, fy1 + 1):
                wy = wx * (0.5 if (h1 and fy != 2 * Y) else 1.0)
                q = (fx * f1 + fy) * f2
                for fz in range(fz0, fz1 + 1):
                    w = wy * (0.5 if (h2 and fz != 2 * Z) else 1.0)
                    s += w * r[q + fz]
        bc[XY * c2 + Z] = s


@njit(**_PJIT)
def restrict_par(r, f0, f1, f2, h0, h1, h2, bc, c0, c1, c2):
    """``bc = P^T r``, parallel over coarse grid lines (equal to the CSR product with ``R = P.T``, bit for bit)."""
    for XY in prange(c0 * c1):
        _restrict_line(r, f0, f1, f2, h0, h1, h2, bc, c1, c2, XY)


@njit(**_JIT)
def restrict_seq(r, f0, f1, f2, h0, h1, h2, bc, c0, c1, c2):
    """:func:`restrict_par` on one thread."""
    for XY in range(c0 * c1):
        _restrict_line(r, f0, f1, f2, h0, h1, h2, bc, c1, c2, XY)


@njit(cache=True, inline="always")
def _parents(f, h):
    """First coarse parent, number of parents and their weight of fine coordinate ``f`` along one axis."""
    if not h:
        return f, 1, 1.0
    if f % 2 == 0:
        return f // 2, 1, 1.0
    return f // 2, 2, 0.5


@njit(**_JIT)
def _prolong_line(e, cpad, c1, c2, h0, h1, h2, x, fpad, f1, f2, xy):
    """``x += P e`` on fine line ``xy``: the rows of ``P`` matrix-free, summed as :func:`add_matvec` sums them."""
    X0, nx, wx = _parents(xy // f1, h0)
    Y0, ny, wy = _parents(xy % f1, h1)
    w = wx * wy
    for fz in range(f2):
        Z0, nz, wz = _parents(fz, h2)
        ww = w * wz
        s = 0.0
        for a in range(nx):
            for bb in range(ny):
                q = cpad + ((X0 + a) * c1 + Y0 + bb) * c2 + Z0
                for cc in range(nz):
                    s += ww * e[q + cc]
        x[fpad + xy * f2 + fz] += s


@njit(**_PJIT)
def prolong_add_par(e, cpad, c1, c2, h0, h1, h2, x, fpad, f0, f1, f2):
    """``x += P e`` (padded vectors), parallel over fine grid lines (equal to the CSR product, bit for bit)."""
    for xy in prange(f0 * f1):
        _prolong_line(e, cpad, c1, c2, h0, h1, h2, x, fpad, f1, f2, xy)


@njit(**_JIT)
def prolong_add_seq(e, cpad, c1, c2, h0, h1, h2, x, fpad, f0, f1, f2):
    """:func:`prolong_add_par` on one thread."""
    for xy in range(f0 * f1):
        _prolong_line(e, cpad, c1, c2, h0, h1, h2, x, fpad, f1, f2, xy)


# ---- the multicolour cycle's level steps, fused -----------------------------------------------------------------
#
# Down: relax the even outer elements (planes in 3-D, lines in 2-D); relax each odd one and at once compute its
# residual (its neighbours of the other parity are done) while its rows are in cache; then the residual of the even
# ones and, right after, the restriction of the coarse elements that need no other fine residual.  Up: prolongate the
# correction onto the even elements; add it onto each odd one and relax that at once; relax the even ones.  The same
# operations in the same order per row as the separate kernels (bit for bit), in three parallel loops instead of
# five, and the residual and the correction of half the rows without another pass over memory.


@njit(cache=True, inline="always")
def _outer_halved(n0, h0, h1):
    """Whether the outer axis (axis 0 in 3-D, 1 in 2-D) is halved."""
    return h0 if n0 > 1 else h1


@njit(**_JIT)
def _restrict_outer(r, f0, f1, f2, h0, h1, h2, bc, c0, c1, c2, U):
    """The restriction onto the coarse lines of coarse outer element ``U``."""
    if c0 > 1:
        for XY in range(U * c1, (U + 1) * c1):
            _restrict_line(r, f0, f1, f2, h0, h1, h2, bc, c1, c2, XY)
    else:
        _restrict_line(r, f0, f1, f2, h0, h1, h2, bc, c1, c2, U)


@njit(**_JIT)
def _down_odd(vals, off, m, c, var, x, b, r, pad, n0, n1, n2, h0, h1, h2, bc, c0, c1, c2, u, sout, nmid, smid, nin):
    _mc_slab(vals, off, m, c, var, x, b, pad, n1, n2, u * sout, nmid, smid, nin, 0)
    stencil_residual_rows(vals, off, m, var, n1, n2, x, b, r, pad, u * sout, (u + 1) * sout)
    if not _outer_halved(n0, h0, h1):
        _restrict_outer(r, n0, n1, n2, h0, h1, h2, bc, c0, c1, c2, u)


@njit(**_JIT)
def _down_even(vals, off, m, var, x, b, r, pad, n0, n1, n2, h0, h1, h2, bc, c0, c1, c2, u, sout):
    stencil_residual_rows(vals, off, m, var, n1, n2, x, b, r, pad, u * sout, (u + 1) * sout)
    _restrict_outer(r, n0, n1, n2, h0, h1, h2, bc, c0, c1, c2, u // 2 if _outer_halved(n0, h0, h1) else u)


@njit(**_PJIT)
def mc_down_par(vals, off, m, c, var, x, b, r, pad, n0, n1, n2, h0, h1, h2, bc, c0, c1, c2):
    """Pre-smooth ``A x = b`` from ``x = 0`` (multicolour, forward; ``x`` must be zero), ``r = b - A x`` and
    ``bc = R r``, parallel over planes."""
    nout, sout, nmid, smid, nin = _outer(n0, n1, n2)
    for u in prange((nout + 1) // 2):
        _mc_slab(vals, off, m, c, var, x, b, pad, n1, n2, 2 * u * sout, nmid, smid, nin, 0)
    for u in prange(nout // 2):
        _down_odd(vals, off, m, c, var, x, b, r, pad, n0, n1, n2, h0, h1, h2, bc, c0, c1, c2, 2 * u + 1, sout, nmid,
                  smid, nin)
    for u in prange((nout + 1) // 2):
        _down_even(vals, off, m, var, x, b, r, pad, n0, n1, n2, h0, h1, h2, bc, c0, c1, c2, 2 * u, sout)


@njit(**_JIT)
def mc_down_seq(vals, off, m, c, var, x, b, r, pad, n0, n1, n2, h0, h1, h2, bc, c0, c1, c2):
    """:func:`mc_down_par` on one thread."""
    nout, sout, nmid, smid, nin = _outer(n0, n1, n2)
    for u in range((nout + 1) // 2):
        _mc_slab(vals, off, m, c, var, x, b, pad, n1, n2, 2 * u * sout, nmid, smid, nin, 0)
    for u in range(nout // 2):
        _down_odd(vals, off, m, c, var, x, b, r, pad, n0, n1, n2, h0, h1, h2, bc, c0, c1, c2, 2 * u + 1, sout, nmid,
                  smid, nin)
    for u in range((nout + 1) // 2):
        _down_even(vals, off, m, var, x, b, r, pad, n0, n1, n2, h0, h1, h2, bc, c0, c1, c2, 2 * u, sout)


@njit(**_JIT)
def _prolong_outer(e, cpad, c1, c2, h0, h1, h2, x, fpad, f0, f1, f2, u):
    """The prolongation onto the fine lines of fine outer element ``u``."""
    if f0 > 1:
        for xy in range(u * f1, (u + 1) * f1):
            _prolong_line(e, cpad, c1, c2, h0, h1, h2, x, fpad, f1, f2, xy)
    else:
        _prolong_line(e, cpad, c1, c2, h0, h1, h2, x, fpad, f1, f2, u)


@njit(**_PJIT)
def mc_up_par(vals, off, m, c, var, x, b, pad, n0, n1, n2, h0, h1, h2, e, cpad, c1, c2):
    """``x += P e``, then post-smooth (multicolour, backward), parallel over planes."""
    nout, sout, nmid, smid, nin = _outer(n0, n1, n2)
    for u in prange((nout + 1) // 2):
        _prolong_outer(e, cpad, c1, c2, h0, h1, h2, x, pad, n0, n1, n2, 2 * u)
    for u in prange(nout // 2):
        _prolong_outer(e, cpad, c1, c2, h0, h1, h2, x, pad, n0, n1, n2, 2 * u + 1)
        _mc_slab(vals, off, m, c, var, x, b, pad, n1, n2, (2 * u + 1) * sout, nmid, smid, nin, 1)
    for u in prange((nout + 1) // 2):
        _mc_slab(vals, off, m, c, var, x, b, pad, n1, n2, 2 * u * sout, nmid, smid, nin, 1)


@njit(**_JIT)
def mc_up_seq(vals, off, m, c, var, x, b, pad, n0, n1, n2, h0, h1, h2, e, cpad, c1, c2):
    """:func:`mc_up_par` on one thread."""
    nout, sout, nmid, smid, nin = _outer(n0, n1, n2)
    for u in range((nout + 1) // 2):
        _prolong_outer(e, cpad, c1, c2, h0, h1, h2, x, pad, n0, n1, n2, 2 * u)
    for u in range(nout // 2):
        _prolong_outer(e, cpad, c1, c2, h0, h1, h2, x, pad, n0, n1, n2, 2 * u + 1)
        _mc_slab(vals, off, m, c, var, x, b, pad, n1, n2, (2 * u + 1) * sout, nmid, smid, nin, 1)
    for u in range((nout + 1) // 2):
        _mc_slab(vals, off, m, c, var, x, b, pad, n1, n2, 2 * u * sout, nmid, smid, nin, 1)


# ---- the stencil V-cycle ---------------------------------------------------------------------------------------------


@njit(**_JIT)
def _st_down(A, off, m, c, var, x, b, r, pad, n0, n1, n2, kind, par):
    """Pre-smooth from ``x = 0`` (which it writes), then ``r = b - A x``."""
    x[:] = 0.0
    if kind == 1:
        lex_forward_from_zero(A, off, m, c, x, b, pad)
    elif par:
        mc_sweep_par(A, off, m, c, var, x, b, pad, n0, n1, n2, 0)
    else:
        mc_sweep_seq(A, off, m, c, var, x, b, pad, n0, n1, n2, 0)
    if par:
        stencil_residual_par(A, off, m, var, n1, n2, x, b, r, pad)
    else:
        stencil_residual_rows(A, off, m, var, n1, n2, x, b, r, pad, 0, b.size)


@njit(**_JIT)
def _st_up(A, off, m, c, var, x, b, pad, n0, n1, n2, kind, par):
    """Post-smooth (backward)."""
    if kind == 1:
        lex_sweep(A, off, m, c, x, b, pad, 1)
    elif par:
        mc_sweep_par(A, off, m, c, var, x, b, pad, n0, n1, n2, 1)
    else:
        mc_sweep_seq(A, off, m, c, var, x, b, pad, n0, n1, n2, 1)


@njit(**_JIT)
def stencil_vcycle(b, out, vals, ints, table, lu_ints, lu_reals, lu_table, work, kind):
    """One V-cycle from the zero initial guess: ``out`` (padded with the finest level's ``pad``) = ``M b``.

    ``kind`` 0: multicolour Gauss-Seidel (parallel on the levels flagged in the table), 1: lexicographic (PyAMG's
    sweeps; with the same matrices the cycle of :func:`vcycle` bit for bit, but for the coarsest solve).
    ``work`` holds the vectors of the coarser levels (see :class:`StencilHierarchy`); it is overwritten.
    """
    T = table
    L = T.shape[0] - 1
    # down: x_k = 0, pre-smooth, restrict the residual
    for k in range(L):
        n, m, pad = T[k, _LN], T[k, _LM], T[k, _LPAD]
        A = vals[T[k, _LVST]:T[k, _LVST] + n * m]
        off = ints[T[k, _LOST]:T[k, _LOST] + m]
        par = T[k, _LPAR] != 0
        x = out if k == 0 else work[T[k, _LXST]:T[k, _LXST] + n + 2 * pad]
        bk = b if k == 0 else work[T[k, _LBST]:T[k, _LBST] + n]
        r = work[T[k, _LRST]:T[k, _LRST] + n]
        bc = work[T[k + 1, _LBST]:T[k + 1, _LBST] + T[k + 1, _LN]]
        if kind == 0:
            x[:] = 0.0
            args = (A, off, m, T[k, _LC], T[k, _LVAR], x, bk, r, pad, T[k, _LS0], T[k, _LS1], T[k, _LS2],
                    T[k, _LH0], T[k, _LH1], T[k, _LH2], bc, T[k + 1, _LS0], T[k + 1, _LS1], T[k + 1, _LS2])
            if par:
                mc_down_par(*args)
            else:
                mc_down_seq(*args)
            continue
        _st_down(A, off, m, T[k, _LC], T[k, _LVAR], x, bk, r, pad, T[k, _LS0], T[k, _LS1], T[k, _LS2], kind, par)
        args = (r, T[k, _LS0], T[k, _LS1], T[k, _LS2], T[k, _LH0], T[k, _LH1], T[k, _LH2], bc,
                T[k + 1, _LS0], T[k + 1, _LS1], T[k + 1, _LS2])
        if par:
            restrict_par(*args)
        else:
            restrict_seq(*args)
    # the coarsest level: the LU solve
    nc, pc = T[L, _LN], T[L, _LPAD]
    xc = out if L == 0 else work[T[L, _LXST]:T[L, _LXST] + nc + 2 * pc]
    bcs = b if L == 0 else work[T[L, _LBST]:T[L, _LBST] + nc]
    xc[:] = 0.0
    Lp, Li, Lx = _sparse(lu_ints, lu_reals, lu_table, 0)
    Up, Ui, Ux = _sparse(lu_ints, lu_reals, lu_table, 1)
    perm_r = lu_ints[lu_table[2, _PTR]:lu_table[2, _PTR] + nc]
    perm_c = lu_ints[lu_table[2, _IND]:lu_table[2, _IND] + nc]
    lu_solve(Lp, Li, Lx, Up, Ui, Ux, perm_r, perm_c, bcs, xc[pc:pc + nc], work[T[L, _LRST]:T[L, _LRST] + nc])
    # up: prolongate the correction, post-smooth
    for k in range(L - 1, -1, -1):
        n, m, pad = T[k, _LN], T[k, _LM], T[k, _LPAD]
        A = vals[T[k, _LVST]:T[k, _LVST] + n * m]
        off = ints[T[k, _LOST]:T[k, _LOST] + m]
        par = T[k, _LPAR] != 0
        x = out if k == 0 else work[T[k, _LXST]:T[k, _LXST] + n + 2 * pad]
        bk = b if k == 0 else work[T[k, _LBST]:T[k, _LBST] + n]
        e = work[T[k + 1, _LXST]:T[k + 1, _LXST] + T[k + 1, _LN] + 2 * T[k + 1, _LPAD]]
        if kind == 0:
            up = (A, off, m, T[k, _LC], T[k, _LVAR], x, bk, pad, T[k, _LS0], T[k, _LS1], T[k, _LS2],
                  T[k, _LH0], T[k, _LH1], T[k, _LH2], e, T[k + 1, _LPAD], T[k + 1, _LS1], T[k + 1, _LS2])
            if par:
                mc_up_par(*up)
            else:
                mc_up_seq(*up)
            continue
        args = (e, T[k + 1, _LPAD], T[k + 1, _LS1], T[k + 1, _LS2], T[k, _LH0], T[k, _LH1], T[k, _LH2], x, pad,
                T[k, _LS0], T[k, _LS1], T[k, _LS2])
        if par:
            prolong_add_par(*args)
        else:
            prolong_add_seq(*args)
        _st_up(A, off, m, T[k, _LC], T[k, _LVAR], x, bk, pad, T[k, _LS0], T[k, _LS1], T[k, _LS2], kind, par)


# ---- BiCGSTAB -------------------------------------------------------------------------------------------------------
#
# SciPy's ``bicgstab`` (scipy/sparse/linalg/_isolve/iterative.py) step by step, with the preconditioner the stencil
# V-cycle, in one compiled call.  Why: SciPy's loop makes a dozen passes over vectors per iteration (temporaries of
# ``omega * v`` and the like), each reduction a separate pass; here each vector operation is fused with the reductions
# that follow it (the product A p with <r~, A p>, the update of r with |r|, ...), parallel over chunks of rows.
# Elementwise operations round as NumPy's (no fused multiply-adds); the reductions sum each chunk of _CHUNK rows in
# four interleaved partial sums and the chunks in order -- another order than BLAS, so the iterates agree with
# SciPy's to rounding, and do not depend on the number of threads.
#
# The matrix ``op = (mode, indptr, indices, data, vals, off, m, var, n1, n2)`` is applied as CSR (``mode`` 0, SciPy's
# ``csr_matvec`` sums) or in the stencil format (``mode`` 1: the same sums, the zeros of absent neighbours adding
# nothing; no column indices to stream: 1.4x less memory traffic, which bounds the product on two threads).  The
# vectors it is applied to are padded (``x[pad + j]``).


@njit(cache=True, inline="always")
def _dot4(u, v, lo, hi):
    """Sum of ``u[i] v[i]`` over ``lo <= i < hi`` in four interleaved partial sums."""
    s0 = s1 = s2 = s3 = 0.0
    i = lo
    while i + 4 <= hi:
        s0 += u[i] * v[i]
        s1 += u[i + 1] * v[i + 1]
        s2 += u[i + 2] * v[i + 2]
        s3 += u[i + 3] * v[i + 3]
        i += 4
    while i < hi:
        s0 += u[i] * v[i]
        i += 1
    return (s0 + s1) + (s2 + s3)


@njit(**_JIT)
def _apply(op, x, pad, y, lo, hi):
    """``y = A x`` on rows ``lo .. hi - 1``, ``x`` padded by ``pad``."""
    mode, indptr, indices, data, vals, off, m, var, n1, n2 = op
    if mode == 0:
        for i in range(lo, hi):
            s = 0.0
            for jj in range(_u(indptr[i]), _u(indptr[i + 1])):  # unsigned: no wrap-around test (measured 2x)
                s += data[jj] * x[_u(pad + indices[jj])]
            y[i] = s
    else:
        stencil_residual_rows(vals, off, m, var, n1, n2, x, y, y, pad, lo, hi, False)
        if mode == 2:
            # the rows of another matrix: ``indices`` (sorted), their values ``data`` in the same layout
            r = np.searchsorted(indices, lo)
            while r < indices.size and indices[r] < hi:
                i = indices[r]
                s = 0.0
                q = r * m
                for k in range(m):
                    s += data[q + k] * x[pad + i + off[k]]
                y[i] = s
                r += 1


@njit(cache=True, inline="always")
def _k_matvec_dots(ch, op, x, pad, y, u, part):
    n = y.size
    lo, hi = ch * _CHUNK, min(n, (ch + 1) * _CHUNK)
    _apply(op, x, pad, y, lo, hi)
    part[ch, 0] = _dot4(y, u, lo, hi)
    part[ch, 1] = _dot4(y, y, lo, hi)


@njit(cache=True, inline="always")
def _k_residual_norm(ch, op, x, pad, b, r, part):
    n = r.size
    lo, hi = ch * _CHUNK, min(n, (ch + 1) * _CHUNK)
    _apply(op, x, pad, r, lo, hi)
    for i in range(lo, hi):
        r[i] = b[i] - r[i]
    part[ch, 0] = _dot4(r, r, lo, hi)


@njit(cache=True, inline="always")
def _k_axpy_norm(ch, alpha, v, r, part):
    n = r.size
    lo, hi = ch * _CHUNK, min(n, (ch + 1) * _CHUNK)
    for i in range(lo, hi):
        r[i] -= alpha * v[i]
    part[ch, 0] = _dot4(r, r, lo, hi)


@njit(cache=True, inline="always")
def _k_direction(ch, beta, omega, v, r, p):
    n = r.size
    for i in range(ch * _CHUNK, min(n, (ch + 1) * _CHUNK)):
        p[i] = (p[i] - omega * v[i]) * beta + r[i]


@njit(cache=True, inline="always")
def _k_update(ch, alpha, phat, omega, shat, pad, t, x, r, rt, part):
    n = r.size
    lo, hi = ch * _CHUNK, min(n, (ch + 1) * _CHUNK)
    for i in range(lo, hi):
        x[pad + i] += alpha * phat[pad + i]
        x[pad + i] += omega * shat[pad + i]
        r[i] -= omega * t[i]
    part[ch, 0] = _dot4(r, r, lo, hi)
    part[ch, 1] = _dot4(rt, r, lo, hi)


@njit(cache=True, inline="always")
def _k_add(ch, alpha, phat, pad, x):
    for i in range(ch * _CHUNK, min(phat.size - 2 * pad, (ch + 1) * _CHUNK)):
        x[pad + i] += alpha * phat[pad + i]


@njit(**_PJIT)
def _p_matvec_dots(op, x, pad, y, u, part):
    for ch in prange(part.shape[0]):
        _k_matvec_dots(ch, op, x, pad, y, u, part)


@njit(**_PJIT)
def _p_residual_norm(op, x, pad, b, r, part):
    for ch in prange(part.shape[0]):
        _k_residual_norm(ch, op, x, pad, b, r, part)


@njit(**_PJIT)
def _p_axpy_norm(alpha, v, r, part):
    for ch in prange(part.shape[0]):
        _k_axpy_norm(ch, alpha, v, r, part)


@njit(**_PJIT)
def _p_direction(beta, omega, v, r, p, nch):
    for ch in prange(nch):
        _k_direction(ch, beta, omega, v, r, p)


@njit(**_PJIT)
def _p_update(alpha, phat, omega, shat, pad, t, x, r, rt, part):
    for ch in prange(part.shape[0]):
        _k_update(ch, alpha, phat, omega, shat, pad, t, x, r, rt, part)


@njit(**_PJIT)
def _p_add(alpha, phat, pad, x, nch):
    for ch in prange(nch):
        _k_add(ch, alpha, phat, pad, x)


@njit(cache=True)
def _total(part, col):
    """The chunks' partial sums, in order."""
    s = 0.0
    for ch in range(part.shape[0]):
        s += part[ch, col]
    return s


@njit(**_JIT)
def _matvec_dots(op, x, pad, y, u, part, par):
    """``y = A x``; ``part[:, 0]``, ``part[:, 1]``: partial sums of ``<y, u>`` and ``<y, y>``."""
    if par:
        _p_matvec_dots(op, x, pad, y, u, part)
    else:
        for ch in range(part.shape[0]):
            _k_matvec_dots(ch, op, x, pad, y, u, part)


@njit(**_JIT)
def _residual_norm(op, x, pad, b, r, part, par):
    """``r = b - A x`` (SciPy's product); returns ``<r, r>``, summed as the Krylov reductions."""
    if par:
        _p_residual_norm(op, x, pad, b, r, part)
    else:
        for ch in range(part.shape[0]):
            _k_residual_norm(ch, op, x, pad, b, r, part)
    return _total(part, 0)


def krylov_workspace(n: int, pad: int, work: int) -> np.ndarray:
    """The vectors of :func:`krylov_bicgstab` for ``n`` unknowns (and the cycle's ``work``), in one NumPy array.

    Why from NumPy, and reused by :class:`StencilHierarchy`: first touching fresh memory costs page faults, 20-30
    ms per 75 MB here (2x a matrix-vector product at 1025^2), and NumPy asks for huge pages where numba's allocator
    does not.
    """
    return np.empty(3 * (n + 2 * pad) + 5 * n + work)


@njit(**_JIT)
def krylov_bicgstab(op, b, x0, rtol, maxiter, vals, ints, table, lu_ints, lu_reals, lu_table, kind, par, ws):
    """SciPy's ``bicgstab(A, b, x0=x0, rtol=rtol, atol=0, maxiter=maxiter, M=V-cycle)``; ``x0`` is overwritten with
    the solution, ``ws`` (:func:`krylov_workspace`) with the iteration's vectors.

    Returns ``(info, iterations, relres)``: SciPy's ``info`` (0 converged, ``maxiter`` not, -10 / -11 breakdowns
    of rho / omega), the number of completed iterations (the calls SciPy would make to a callback) and the true
    relative residual ``|b - A x| / |b|`` of the returned ``x``.
    """
    n = b.size
    nch = (n + _CHUNK - 1) // _CHUNK
    part = np.zeros((nch, 2))
    pad = table[0, _LPAD]
    np_ = n + 2 * pad
    x, phat, shat = ws[:np_], ws[np_:2 * np_], ws[2 * np_:3 * np_]
    q = 3 * np_
    r, rt, p, v, t = ws[q:q + n], ws[q + n:q + 2 * n], ws[q + 2 * n:q + 3 * n], ws[q + 3 * n:q + 4 * n], \
        ws[q + 4 * n:q + 5 * n]
    work = ws[q + 5 * n:]
    for ch in range(nch):
        part[ch, 0] = _dot4(b, b, ch * _CHUNK, min(n, (ch + 1) * _CHUNK))
    bnrm2 = np.sqrt(_total(part, 0))
    if bnrm2 == 0.0:
        x0[:] = 0.0
        return 0, 0, 0.0
    atol = rtol * bnrm2
    rhotol = np.finfo(np.float64).eps ** 2
    omegatol = rhotol
    x[:] = 0.0
    x[pad:pad + n] = x0
    if np.any(x0 != 0.0):
        rr = _residual_norm(op, x, pad, b, r, part, par)
    else:
        r[:] = b
        rr = _total(part, 0)  # the partial sums of <b, b> are still in part
    rn = np.sqrt(rr)
    rt[:] = r
    rho_r = rr  # <r~, r> with r~ = r
    phat[:pad] = phat[n + pad:] = shat[:pad] = shat[n + pad:] = 0.0  # the cycle writes the rest
    rho_prev = omega = alpha = 0.0
    info, count = maxiter, maxiter
    for iteration in range(maxiter):
        if rn < atol:
            info, count = 0, iteration
            break
        rho = rho_r
        if np.abs(rho) < rhotol:
            info, count = -10, iteration
            break
        if iteration > 0:
            if np.abs(omega) < omegatol:
                info, count = -11, iteration
                break
            beta = (rho / rho_prev) * (alpha / omega)
            if par:
                _p_direction(beta, omega, v, r, p, nch)
            else:
                for ch in range(nch):
                    _k_direction(ch, beta, omega, v, r, p)
        else:
            p[:] = r
        stencil_vcycle(p, phat, vals, ints, table, lu_ints, lu_reals, lu_table, work, kind)
        _matvec_dots(op, phat, pad, v, rt, part, par)
        rv = _total(part, 0)
        if rv == 0.0:
            info, count = -11, iteration
            break
        alpha = rho / rv
        if par:
            _p_axpy_norm(alpha, v, r, part)
        else:
            for ch in range(nch):
                _k_axpy_norm(ch, alpha, v, r, part)
        if np.sqrt(_total(part, 0)) < atol:  # s = r: SciPy's copy is never changed before its last use
            if par:
                _p_add(alpha, phat, pad, x, nch)
            else:
                for ch in range(nch):
                    _k_add(ch, alpha, phat, pad, x)
            info, count = 0, iteration
            break
        stencil_vcycle(r, shat, vals, ints, table, lu_ints, lu_reals, lu_table, work, kind)
        _matvec_dots(op, shat, pad, t, r, part, par)
        omega = _total(part, 0) / _total(part, 1)
        if par:
            _p_update(alpha, phat, omega, shat, pad, t, x, r, rt, part)
        else:
            for ch in range(nch):
                _k_update(ch, alpha, phat, omega, shat, pad, t, x, r, rt, part)
        rn = np.sqrt(_total(part, 0))
        rho_r = _total(part, 1)
        rho_prev = rho
    x0[:] = x[pad:pad + n]
    relres = np.sqrt(_residual_norm(op, x, pad, b, r, part, par)) / bnrm2
    return info, count, relres


# ---- set-up ----------------------------------------------------------------------------------------------------------

#: levels with fewer rows run their kernels on one thread: a parallel loop costs a few microseconds to start (and far
#: more on a machine whose other core is busy), more than the work it splits
PARALLEL_MIN_ROWS = 16384


def _shape3(shape) -> tuple[int, int, int]:
    s = tuple(int(v) for v in shape)
    return (1,) * (3 - len(s)) + s


def _codes_for(shape3) -> np.ndarray:
    """All codes whose displacement is zero along the axes of a single vertex (the full window of a coarse level)."""
    return _full_codes(tuple(int(s) > 1 for s in shape3))


@cache
def _full_codes(spans: tuple) -> np.ndarray:
    # cached, never written (not flagged read-only: numba compiles apart for read-only arguments, and these go to
    # the Galerkin kernels): its Python loops cost 90 us a call, 0.4 ms a set-up at 65^2
    disp = [(c // 9 - 1, (c // 3) % 3 - 1, c % 3 - 1) for c in range(27)]
    return np.array([c for c in range(27) if all(spans[a] or disp[c][a] == 0 for a in range(3))], dtype=np.int64)


def _offsets(codes, shape3) -> np.ndarray:
    s0, s1 = shape3[1] * shape3[2], shape3[2]
    return np.array([(c // 9 - 1) * s0 + ((c // 3) % 3 - 1) * s1 + c % 3 - 1 for c in codes], dtype=np.int64)


def _threads() -> int:
    import numba

    return numba.get_num_threads()


def _call(parallel: bool, kernel, *args):
    """``kernel(*args)`` on numba's threads, or on this one (``numba.set_num_threads`` is per calling thread).

    Why: a parallel loop over a small level costs more to start than it saves, and on a busy machine far more.
    """
    if parallel:
        return kernel(*args)
    import numba

    before = numba.get_num_threads()
    if before == 1:  # already (a small solve runs single-threaded): setting it costs ~8 us a call
        return kernel(*args)
    numba.set_num_threads(1)
    try:
        return kernel(*args)
    finally:
        numba.set_num_threads(before)


def _address(a: np.ndarray) -> int:
    return a.__array_interface__["data"][0]


def _hierarchy_layout(cells, sequence, codes):
    """Shapes, halved axes, codes, sizes, code counts, offsets and paddings of every level, and where each level's
    values and offsets start (``vst``, ``ost``): the layout of :class:`StencilHierarchy` for a finest ``codes``.

    Cached: every Newton step on a grid builds the hierarchy of the same layout, and its
    Python loops took 0.4-0.5 ms a build (measured at 32^2-128^2, 2026-12-13), a few per cent of a small solve."""
    return _layout(tuple(int(c) for c in cells), tuple((tuple(int(c) for c in coarse), tuple(int(a) for a in axes))
                                                      for coarse, axes in sequence),
                   tuple(int(c) for c in np.asarray(codes).ravel()))


@lru_cache(maxsize=64)
def _layout(cells, sequence, codes):
    shape = _shape3(c + 1 for c in cells)
    d = len(cells)
    shapes, halved, level_codes = [shape], [], [np.asarray(codes, dtype=np.int64)]
    for coarse, axes in sequence:
        h = np.zeros(3, dtype=np.int64)
        h[[3 - d + a for a in axes]] = 1
        halved.append(h)
        shapes.append(_shape3(c + 1 for c in coarse))
        level_codes.append(_codes_for(shapes[-1]))
    halved.append(np.zeros(3, dtype=np.int64))
    sizes = [int(np.prod(s)) for s in shapes]
    ms = [c.size for c in level_codes]
    offs = [_offsets(c, s) for c, s in zip(level_codes, shapes, strict=True)]
    pads = [int(np.abs(o).max()) for o in offs]
    vst = np.concatenate([[0], np.cumsum([s * m for s, m in zip(sizes, ms, strict=True)])])
    ost = np.concatenate([[0], np.cumsum(ms)])
    # shared by every hierarchy of this layout, never written; not flagged read-only, since numba compiles a kernel
    # apart for read-only arguments (the codes and halved axes go to the Galerkin kernels)
    return tuple(shapes), tuple(halved), tuple(level_codes), tuple(sizes), tuple(ms), tuple(offs), tuple(pads), vst, ost


def hierarchy_size(cells, sequence, codes) -> int:
    """The number of values of a :class:`StencilHierarchy` whose finest level has ``codes`` (all levels)."""
    return int(_hierarchy_layout(tuple(int(c) for c in cells), sequence, codes)[-2][-1])


class StencilMatrix:
    """A matrix on the vertex grid in the stencil format of :class:`StencilHierarchy`: row ``i``'s coefficient of
    code ``codes[a]`` at ``values[i m + a]`` (:func:`mkgrid._assembly.stencil_data` assembles it).

    ``buffer``, where given, is an array of a hierarchy's size whose start ``values`` is: a hierarchy built from
    the matrix then takes the buffer over (the matrix becomes its finest level; no copy).

    ``rows`` (sorted, int64) and ``row_values`` (``len(rows) * m``, the same layout) replace those rows of
    ``values``: a matrix that differs from another in a few rows and shares its values for the rest (the exact
    Newton matrix beside the monotone one, :meth:`mkgrid.solvers.problem.Problem.newton_stencils`).  It is applied
    (:meth:`StencilHierarchy.operator`), never made a hierarchy.
    """

    def __init__(self, values: np.ndarray, codes, n: int, buffer: np.ndarray | None = None, rows=None,
                 row_values=None):
        self.values = values
        self.codes = np.asarray(codes, dtype=np.int64)
        self.n = int(n)
        self.buffer = buffer
        if values.shape != (self.n * self.codes.size,):
            raise ValueError(f"{values.shape} values for {self.n} rows of {self.codes.size} codes")
        self.rows = None if rows is None else np.ascontiguousarray(rows, dtype=np.int64)
        self.row_values = None if rows is None else np.ascontiguousarray(row_values, dtype=np.float64)
        if rows is not None and self.row_values.shape != (self.rows.size * self.codes.size,):
            raise ValueError(f"{self.row_values.shape} values for {self.rows.size} rows of {self.codes.size} codes")

    @property
    def shape(self) -> tuple[int, int]:
        return self.n, self.n

    def shares(self, other: StencilMatrix | None) -> bool:
        """Whether both are the same values (the same memory)."""
        return other is not None and _address(self.values) == _address(other.values) and \
            self.values.size == other.values.size


class StencilHierarchy:
    r"""Geometric multigrid hierarchy in the stencil format, its V-cycle and BiCGSTAB, all compiled.

    Parameters
    ----------
    A : sparse matrix
        The finest matrix (CSR with ``int32`` or ``int64`` indices is read as it is), a stencil on the vertex grid
        of ``cells``: every entry couples neighbours at displacements in ``{-1, 0, 1}^d``.
    cells : tuple of int
        Cells per axis (``ij`` order, the last axis fastest).
    sequence : list of (coarse cells, halved axes)
        The coarsening, as :func:`mkgrid.linalg.coarsening_levels` gives it.
    smoother : {"multicolour", "lexicographic"}
        Multicolour Gauss-Seidel (parallel, the default of :class:`mkgrid.linalg.MultigridSolver`) or PyAMG's
        lexicographic sweeps (sequential; the cycle of :class:`CompiledVCycle` for the same matrices).
    parallel : bool, optional
        Run the levels of at least :data:`PARALLEL_MIN_ROWS` rows on all of numba's threads (default: where there is
        more than one).
    recycle : StencilHierarchy, optional
        The hierarchy of the same grid this one replaces: its memory is reused where nothing refers to it any more
        (first touching fresh memory costs 20-50 ms per 75 MB here; see :func:`krylov_workspace`).  It may not be
        applied afterwards.

    Raises
    ------
    ValueError
        Where ``A`` is no such stencil, an axis has two vertices (its offsets would be ambiguous), or the coarsest
        matrix has an empty column: :class:`mkgrid.linalg.MultigridSolver` then takes its PyAMG-built hierarchy.

    Notes
    -----
    The coarse matrices are the Galerkin products :math:`P^T A P` (:func:`galerkin`) of the same multilinear
    prolongations as :func:`mkgrid.linalg.prolongation`; the transfers are applied matrix-free, the coarsest level
    solved with SuperLU's factors as in :class:`CompiledVCycle`.  Set-up costs one pass over ``A`` to convert it and
    a few hundred flops per coarse row: 7x less than SciPy's two sparse products per level (measured at 257^2 and
    41^3, ``benchmarks/vcycle.py``).
    """

    def __init__(self, A, cells, sequence, smoother: str = "multicolour", parallel: bool | None = None,
                 recycle: StencilHierarchy | None = None):
        if smoother not in ("multicolour", "lexicographic"):
            raise ValueError(f"smoother must be 'multicolour' or 'lexicographic', got {smoother!r}")
        cells = tuple(int(c) for c in cells)
        shape = _shape3(c + 1 for c in cells)
        n = int(np.prod(shape))
        if any(s == 2 for s in shape):
            raise ValueError("an axis of two vertices: stencil offsets are ambiguous")
        par = (_threads() > 1) if parallel is None else bool(parallel)
        big = par and n >= PARALLEL_MIN_ROWS
        if isinstance(A, StencilMatrix):
            if A.n != n:
                raise ValueError(f"a stencil of {A.n} rows on a grid of {n} vertices")
            if A.rows is not None:
                raise ValueError("a stencil matrix with replaced rows is applied, not made a hierarchy")
            codes = np.asarray(A.codes, dtype=np.int64)
        else:
            A = _as_csr(A)
            if A.shape != (n, n):
                raise ValueError(f"a matrix of shape {A.shape} on a grid of {n} vertices")
            used = np.zeros(shape[0] * shape[1], dtype=np.int64)
            indptr, indices = np.ascontiguousarray(A.indptr), np.ascontiguousarray(A.indices)
            data = np.ascontiguousarray(A.data, dtype=np.float64)
            shape_a = np.array(shape, dtype=np.int64)
            pos = np.zeros(27, dtype=np.int64)
            if _call(big, csr_stencil_pass, indptr, indices, data, shape_a, pos, 1, data[:0], used, False):
                raise ValueError("the matrix couples vertices that are no grid neighbours")
            mask = int(np.bitwise_or.reduce(used))
            codes = np.array([c for c in range(27) if mask >> c & 1], dtype=np.int64)
        if _CENTRE not in codes:
            raise ValueError("the matrix has no diagonal")
        shapes, halved, level_codes, sizes, ms, offs, pads, vst, ost = _hierarchy_layout(cells, sequence, codes)
        vals, spares = None, []
        if isinstance(A, StencilMatrix):
            # the finest level is the matrix itself where it lies at the start of a buffer of the hierarchy's size
            # (assembled there: no copy); else it is copied in
            if A.buffer is not None and A.buffer.size == vst[-1] and A.values.size == vst[1] and \
                    _address(A.values) == _address(A.buffer):
                vals = A.buffer
            else:
                vals = np.empty(int(vst[-1]))
                vals[:vst[1]] = A.values
        else:
            if recycle is not None:  # the buffers of the hierarchy this one replaces, where nothing else uses them
                for buf in [recycle._vals] + recycle._buffers:
                    # referenced by the list, the loop variable, getrefcount's argument and recycle: by nothing else
                    if vals is None and buf is not None and buf.size == vst[-1] and sys.getrefcount(buf) <= 4:
                        vals = buf
                    elif buf is not None and buf is not recycle._vals:
                        spares.append(buf)
                if vals is not None and vals is recycle._vals:
                    recycle._vals = None  # that hierarchy cannot be applied any more (rather than with these values)
            if vals is None:
                vals = np.empty(int(vst[-1]))
            pos[codes] = np.arange(codes.size)
            _call(big, csr_stencil_pass, indptr, indices, data, shape_a, pos, ms[0], vals[:vst[1]], used, True)
        self.parallel = par
        self._source = weakref.ref(A)  # to recognise it in :meth:`operator` (a reference would keep it alive)
        self._ws = None  # the workspace of :meth:`bicgstab`, kept between solves (see :func:`krylov_workspace`)
        self._buffers = spares[-2:]
        self._vals, self._codes, self._offs, self._shapes = vals, level_codes, offs, shapes
        self._vst, self._ms, self._sizes, self._halved = vst, ms, sizes, halved
        L = len(sequence)
        table = np.zeros((L + 1, _LCOLS), dtype=np.int64)
        at = 0
        for k in range(L + 1):
            table[k, [_LN, _LM, _LPAD, _LVST, _LOST]] = sizes[k], ms[k], pads[k], vst[k], ost[k]
            table[k, _LC] = int(np.flatnonzero(level_codes[k] == _CENTRE)[0])
            table[k, _LS0:_LS2 + 1] = shapes[k]
            table[k, _LH0:_LH2 + 1] = halved[k]
            table[k, _LPAR] = par and sizes[k] >= PARALLEL_MIN_ROWS
            full = np.array_equal(level_codes[k], _codes_for(shapes[k]))
            table[k, _LVAR] = (_V9 if ms[k] == 9 else _V27 if ms[k] == 27 else _VGEN) if full else _VGEN
            if k > 0:  # the finest x is the caller's (padded) output, its b the caller's input
                table[k, _LXST], at = at, at + sizes[k] + 2 * pads[k]
                table[k, _LBST], at = at, at + sizes[k]
            table[k, _LRST], at = at, at + sizes[k]
        self._ints = np.concatenate(offs)
        self._work_size = int(table[-1, _LRST] + table[-1, _LN])
        self._table = table
        self._kind = 0 if smoother == "multicolour" else 1
        self.smoother = smoother
        self.rebuild_coarse()

    def rebuild_coarse(self) -> None:
        """The coarse levels (Galerkin products) and the coarsest LU from the finest level's values as they are now.

        Why separately: the multigrid solver writes each new matrix into the finest level (no second copy, no older
        generation kept); the coarse levels of an older matrix still precondition it, until they no longer do and
        this rebuilds them in place.
        """
        vst, par, sizes, shapes = self._vst, self.parallel, self._sizes, self._shapes
        for k in range(len(sizes) - 1):
            _call(par and sizes[k + 1] >= PARALLEL_MIN_ROWS, galerkin, self._vals[vst[k]:vst[k + 1]], self._ms[k],
                  self._codes[k], np.array(shapes[k], dtype=np.int64), self._halved[k],
                  np.array(shapes[k + 1], dtype=np.int64), self._vals[vst[k + 1]:vst[k + 2]])
        Ac = sp.csc_matrix(self.csr(len(sizes) - 1))
        if np.any(np.diff(Ac.indptr) == 0):
            raise ValueError("the coarsest matrix has an empty column")
        lu = spla.splu(Ac)
        Lf, Uf = lu.L.tocsc(), lu.U.tocsc()
        pack = _Packer()
        pack.add(Lf.indptr, Lf.indices, Lf.data)
        pack.add(Uf.indptr, Uf.indices, Uf.data)
        pack.add_permutations(lu.perm_r, lu.perm_c)
        self._lu_ints, self._lu_reals, self._lu_table = pack.arrays()

    @property
    def finest(self) -> StencilMatrix:
        """The finest level as a :class:`StencilMatrix` (a view: writing it changes this hierarchy's finest level)."""
        return StencilMatrix(self._vals[:self._vst[1]], self._codes[0], self._sizes[0], buffer=self._vals)

    def release(self) -> None:
        """Drop the values, work spaces and spare buffers (the hierarchy cannot be applied afterwards)."""
        self._vals = self._ws = None
        self._buffers = []
        self._lu_ints = self._lu_reals = None

    @property
    def levels(self) -> int:
        """Number of levels, the coarsest included."""
        return len(self._sizes)

    @property
    def pad(self) -> int:
        """Padding of the finest level's vectors that the cycle writes."""
        return int(self._table[0, _LPAD])

    def stencil(self, k: int = 0) -> tuple[np.ndarray, np.ndarray, tuple[int, int, int]]:
        """Level ``k``'s values (``rows x codes``), its codes and its grid shape (3-D, leading ones)."""
        return (self._vals[self._vst[k]:self._vst[k + 1]].reshape(self._sizes[k], self._ms[k]), self._codes[k],
                self._shapes[k])

    def csr(self, k: int) -> sp.csr_matrix:
        """Level ``k``'s matrix as CSR: the non-zero entries, columns sorted (SciPy's ``P.T @ A @ P`` keeps those)."""
        n, m = self._sizes[k], self._ms[k]
        vals = self._vals[self._vst[k]:self._vst[k + 1]]
        counts = np.empty(n, dtype=np.int64)
        par = self.parallel and n >= PARALLEL_MIN_ROWS
        _call(par, stencil_row_counts, vals, m, counts)
        indptr = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(counts, out=indptr[1:])
        nnz = int(indptr[-1])
        idx_type = np.int32 if max(n, nnz) < 2 ** 31 else np.int64
        indices, data = np.empty(nnz, dtype=np.int64), np.empty(nnz)
        _call(par, stencil_to_csr, vals, m, self._offs[k], indptr, indices, data)
        M = sp.csr_matrix((data, indices.astype(idx_type), indptr.astype(idx_type)), shape=(n, n))
        M.has_sorted_indices = True
        return M

    def work(self) -> np.ndarray:
        """A work array for :func:`stencil_vcycle` (one per concurrent cycle)."""
        return np.empty(self._work_size)

    def vcycle(self, b, out=None, work=None) -> np.ndarray:
        """``M b``: one V-cycle from zero; returns the finest level's padded vector (``[pad:pad + n]`` the result)."""
        b = np.ascontiguousarray(b, dtype=np.float64).reshape(-1)
        out = np.empty(b.size + 2 * self.pad) if out is None else out
        stencil_vcycle(b, out, self._vals, self._ints, self._table, self._lu_ints, self._lu_reals, self._lu_table,
                       self.work() if work is None else work, self._kind)
        return out

    def preconditioner(self) -> StencilVCycle:
        """The V-cycle as a :class:`~scipy.sparse.linalg.LinearOperator` (for SciPy's Krylov solvers)."""
        return StencilVCycle(self)

    def operator(self, A) -> tuple:
        """``A`` prepared for :meth:`bicgstab`: in the stencil format where it is a stencil with the finest level's
        codes (the finest level itself where ``A`` is the matrix the hierarchy was built from), else CSR.

        Why convert a new matrix (one pass, about 1.5 products): the Krylov iteration applies it twice per
        iteration, and the stencil format streams 1.4x fewer bytes (measured 2x faster on two threads at 1025^2,
        where the CSR product is bound by memory bandwidth).
        """
        n, m = self._sizes[0], self._ms[0]
        var = int(self._table[0, _LVAR])
        shape = self._shapes[0]
        if isinstance(A, StencilMatrix):  # already in the format: no conversion, no copy
            if A.n != n or not np.array_equal(A.codes, self._codes[0]):
                raise ValueError("a stencil matrix of another grid or stencil than the hierarchy's")
            empty = np.empty(0, dtype=np.int64)
            if A.rows is not None:
                return (2, empty, A.rows, A.row_values, A.values, self._offs[0], m, var, shape[1], shape[2])
            return (1, empty, empty, np.empty(0), A.values, self._offs[0], m, var, shape[1], shape[2])
        A = _as_csr(A)
        indptr, indices = np.ascontiguousarray(A.indptr), np.ascontiguousarray(A.indices)
        data = np.ascontiguousarray(A.data, dtype=np.float64)
        if self._source() is A:
            vals = self._vals[:self._vst[1]]
        else:
            pos = np.full(27, -1, dtype=np.int64)
            pos[self._codes[0]] = np.arange(m)
            vals = self._spare(n * m)
            used = np.zeros(shape[0] * shape[1], dtype=np.int64)
            if A.shape != (n, n) or _call(self.parallel and n >= PARALLEL_MIN_ROWS, csr_stencil_pass, indptr, indices,
                                           data, np.array(shape, dtype=np.int64), pos, m, vals, used, True):
                vals = None
        mode = 0 if vals is None else 1
        return (mode, indptr, indices, data, np.empty(0) if vals is None else vals, self._offs[0], m, var,
                shape[1], shape[2])

    def _spare(self, size: int) -> np.ndarray:
        """A buffer for :meth:`operator`'s values: one it handed out before that nothing refers to any more, else a
        new one (kept for later).  Why: first touching 75 MB of fresh memory costs 20-50 ms of page faults here,
        and every Newton step converts a new matrix."""
        for buf in self._buffers:
            # referenced only by the list, the loop variable and getrefcount's argument: no operator uses it
            if buf.size == size and sys.getrefcount(buf) <= 3:
                return buf
        buf = np.empty(size)
        self._buffers = self._buffers[-1:] + [buf]  # at most two: the current operator's and the one being made
        return buf

    def bicgstab(self, A, b, x0=None, rtol: float = 1e-10, maxiter: int = 200, parallel: bool | None = None):
        """SciPy's ``bicgstab(A, b, x0, rtol=rtol, atol=0, maxiter=maxiter, M=self.preconditioner())``, compiled.

        ``A``: a matrix on the finest grid (CSR with any index type; it need not be the one the hierarchy was
        built from), or :meth:`operator`'s preparation of one.  Returns ``(x, iterations, relres, info)``: ``info``
        as SciPy's, the completed iterations (SciPy's callback count) and :math:`|b - A x| / |b|`.  The vector
        operations run on all threads where the hierarchy is parallel and ``b`` has at least
        :data:`PARALLEL_MIN_ROWS` entries (``parallel`` overrides that).
        """
        op = A if isinstance(A, tuple) else self.operator(A)
        b = np.ascontiguousarray(b, dtype=np.float64).reshape(-1)
        if parallel is None:
            parallel = self.parallel and b.size >= PARALLEL_MIN_ROWS
        x = np.zeros(b.size) if x0 is None else np.array(x0, dtype=np.float64).reshape(-1)
        # the workspace is taken while in use (a solve from another thread at the same time allocates its own)
        ws, self._ws = self._ws, None
        if ws is None or ws.size != 3 * (b.size + 2 * self.pad) + 5 * b.size + self._work_size:
            ws = krylov_workspace(b.size, self.pad, self._work_size)
        try:
            info, count, relres = krylov_bicgstab(op, b, x, float(rtol), int(maxiter), self._vals, self._ints,
                                                  self._table, self._lu_ints, self._lu_reals, self._lu_table,
                                                  self._kind, bool(parallel), ws)
        finally:
            self._ws = ws
        return x, int(count), float(relres), int(info)


class StencilVCycle(spla.LinearOperator):
    """The V-cycle of a :class:`StencilHierarchy` as a preconditioner (new work vectors per application, so that
    one instance may be applied from several threads at once)."""

    def __init__(self, hierarchy: StencilHierarchy):
        self.hierarchy = hierarchy
        n = hierarchy._sizes[0]
        super().__init__(np.dtype(np.float64), (n, n))

    @property
    def levels(self) -> int:
        return self.hierarchy.levels

    def _matvec(self, b):
        h = self.hierarchy
        return h.vcycle(b)[h.pad:h.pad + self.shape[0]].copy()
