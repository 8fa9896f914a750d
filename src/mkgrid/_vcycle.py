r"""Compiled (numba) multigrid V-cycle with the arithmetic of PyAMG's preconditioner.

:class:`CompiledVCycle` applies, in one compiled call, what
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
(measured 0.77 ms per cycle at :math:`65^2` vertices).  Here the whole cycle
is one call into compiled code: 0.21 ms there, what its arithmetic costs (a
Gauss-Seidel sweep is bound by the latency of its chain of dependent additions
and divisions, 60 us at :math:`65^2`, as long as PyAMG's own sweep), plus a
few microseconds of dispatch.  See ``benchmarks/vcycle.py``.

Equality: the sweeps, the residual and the products with :math:`P` and
:math:`R` are the loops of PyAMG's ``amg_core.gauss_seidel`` and SciPy's
``csr_matvec`` in the same order (no fused multiply-adds: numba compiles
without fast-math), so they round identically.  Only the coarsest solve differs:
the same factors :math:`P_r A P_c = L U`, applied by plain column-oriented
triangular solves instead of SuperLU's supernodal ones, which sum in another
order (differences of a few units in the last place on the coarsest grid,
carried up to the finest as relative differences of order :math:`10^{-15}`).

Imported only when numba is installed.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numba import njit

__all__ = ["CompiledVCycle"]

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
    """Load (or compile, the first time on a machine) the V-cycle kernels on a tiny problem, once per process
    (it builds a small PyAMG hierarchy: 1.5 ms that need not repeat at every solve's start-up)."""
    from .grid import Grid
    from .linalg import MultigridSolver
    from .stencils import operator_coefficients, pattern

    g = Grid(8, 2)
    A = np.broadcast_to(np.eye(2) / 2, g.shape + (2, 2))
    K = pattern(g).assemble(operator_coefficients(A, g.spacing)) + 1e-3 * sp.identity(g.size, format="csr")
    ml, _ = MultigridSolver(g.cells, 2)._hierarchy(K)
    CompiledVCycle.from_multilevel(ml).matvec(np.ones(g.size))
