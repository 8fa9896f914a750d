r"""Linear solvers behind one small protocol.

A linear solver turns a sparse matrix into a solve function::

    solve = solver.setup(matrix)
    x = solve(rhs, x0=None, rtol=1e-10)

and counts its work in ``solver.stats``.  Two ship:

* :class:`DirectSolver` -- sparse LU (SuperLU), the reference;
* :class:`MultigridSolver` -- BiCGSTAB preconditioned by one geometric
  V-cycle on the vertex grid (multilinear prolongation, Galerkin coarse
  operators :math:`P^T A P`, one forward Gauss-Seidel sweep before and one
  backward sweep after the coarse correction, sparse LU on the coarsest grid).
  Where numba is installed and the matrix is a stencil of the grid (every
  matrix of :mod:`mkgrid.stencils`), all of it runs compiled and on all cores
  (:class:`mkgrid._vcycle.StencilHierarchy`: compiled Galerkin products, a
  multicolour Gauss-Seidel cycle, SciPy's BiCGSTAB algorithm in one call;
  against PyAMG-built hierarchies and SciPy's BiCGSTAB around the compiled
  lexicographic cycle: 4-6x less set-up time and 1.6-3.2x faster solves to
  rtol 1e-8 from 1025^2 and 81^3 up, ``benchmarks/vcycle.py``); otherwise the
  compiled CSR cycle on SciPy's products (:class:`mkgrid._vcycle.CompiledVCycle`,
  PyAMG's arithmetic), or without numba PyAMG's cycle.  Each level halves the
  axes whose cell count is even (and stays at least ``coarsest``) and whose
  cells are not already twice as wide as the narrowest: semi-coarsening, so
  that unequal counts and flat cells coarsen towards square cells first.
  Without any such axis it falls back to PyAMG's classical AMG hierarchy.

All matrices here are M-matrices (monotone stencils plus a non-negative
diagonal shift), for which both converge robustly.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Protocol

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import InputError

__all__ = ["LinearSolver", "LinearSolverError", "DirectSolver", "MultigridSolver", "make_linear_solver",
           "prolongation", "coarsening_levels"]

log = logging.getLogger(__name__)

# numba's OpenMP threads sleep while they wait, unless the user chose otherwise.  Why: with GNU OpenMP's default
# (spin, then sleep), a parallel loop on a machine whose other cores are busy waits for a descheduled spinning
# thread; the multicolour cycle (some 20 parallel loops per application at 1025^2) then measured 5x slower than on
# one thread, with passive waiting as fast as on one thread, and on an idle machine within 5% of spinning
# (benchmarks/vcycle.py).  libgomp reads this once, when numba first starts its threads; set it before that.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


class LinearSolverError(ArithmeticError):
    """A linear solve failed: no useful solution (non-finite, or the residual not reduced)."""


@dataclass
class SolverStats:
    failures: int = 0
    setups: int = 0
    solves: int = 0
    iterations: int = 0
    setup_time: float = 0.0
    solve_time: float = 0.0


class LinearSolver(Protocol):
    """What the nonlinear solvers need from a linear solver."""

    name: str
    stats: SolverStats

    def setup(self, matrix: sp.spmatrix, preconditioner: sp.spmatrix | None = None) -> Callable[..., np.ndarray]:
        """Prepare solves with ``matrix``; an iterative solver builds its preconditioner from
        ``preconditioner`` where one is given (a nearby M-matrix), a direct one ignores it."""
        ...


#: :class:`DirectSolver` factors a matrix as a band (:mod:`mkgrid._bandlu`) where its band LU costs at most this
#: many multiply-adds (``n k_l k_u``): measured on Example 1's pinned Newton matrices, 0.06 ms against SuperLU's
#: 1.0 ms at 17^2 vertices, 0.53 against 4.5 ms at 33^2, 6.9 against 22 ms at 65^2; beyond that SuperLU (whose
#: fill grows more slowly) takes over
BAND_MAX_WORK = 5e7
#: a band factorisation is worth one Richardson iteration of a later Newton step
#: (:func:`mkgrid.solvers.newton._refine`) per this many multiply-adds of its own: none at 17^2 vertices (a
#: factorisation costs about as much as an iteration's products and solve there), 3 at 33^2; measured on
#: Examples 1-3 at 16^2-64^2 against 0, 2, 3, 4 and 8 iterations (the differences within 1 ms a solve)
BAND_REUSE_WORK = 4e5


@dataclass
class DirectSolver:
    """Sparse LU factorisation: a compiled band LU where the band is narrow (:data:`BAND_MAX_WORK`,
    :mod:`mkgrid._bandlu`, where numba is installed), else SuperLU (:func:`scipy.sparse.linalg.splu`).

    ``shape`` (optional): the vertex grid the matrices live on; a 2-D grid whose first axis is the shorter is
    numbered with that axis fastest for the band (half the bandwidth of a 4:1 grid's ``ij`` order).  The band LU
    does not pivot; where it refuses a pivot or its factors grow (:func:`mkgrid._bandlu.factor`), SuperLU
    factors the matrix (``band_fallbacks`` counts those).
    """

    name: str = "direct"
    stats: SolverStats = field(default_factory=SolverStats)
    shape: tuple | None = None
    band: bool | None = None
    band_fallbacks: int = 0
    _bands: tuple = field(default=(None, None, None), repr=False)

    def _band_plan(self, A):
        """``(order, (kl, ku))`` for the band LU of CSR ``A``, or ``None`` where it is not used; cached for the
        index array the Newton matrices of one grid share."""
        indices, order, bands = self._bands
        if indices is A.indices:
            return None if bands is None else (order, bands)
        from . import _bandlu

        order, bands = None, _bandlu.bandwidths(A)
        if self.shape is not None and len(self.shape) == 2 and self.shape[0] < self.shape[1] \
                and self.shape[0] * self.shape[1] == A.shape[0]:
            other = _bandlu.transposed_order(self.shape)
            other_bands = _bandlu.bandwidths(A, other)
            if sum(other_bands) < sum(bands):
                order, bands = other, other_bands
        n = A.shape[0]
        plan = (order, bands) if n * (bands[0] + 1) * (bands[1] + 1) <= BAND_MAX_WORK else None
        self._bands = (A.indices, order, None if plan is None else bands)
        return plan

    def _use_band(self) -> bool:
        if self.band is None:
            from ._optional import available

            self.band = available("numba")
        return self.band

    def setup(self, matrix, preconditioner=None):
        t = time.perf_counter()
        lu = None
        if self._use_band():
            A = matrix if sp.issparse(matrix) and matrix.format == "csr" else sp.csr_matrix(matrix)
            plan = self._band_plan(A) if A.shape[0] == A.shape[1] else None
            if plan is not None:
                from . import _bandlu

                lu = _bandlu.factor(A, *plan)
                if lu is None:
                    self.band_fallbacks += 1
                    log.info("band LU refused a pivot or grew (%d unknowns): SuperLU instead", A.shape[0])
        reuse = None
        if lu is None:
            try:
                lu = spla.splu(sp.csc_matrix(matrix), permc_spec="COLAMD")
            except RuntimeError as exc:  # SuperLU: "Factor is exactly singular" (a Newton matrix of a wild iterate)
                self.stats.failures += 1
                raise LinearSolverError(f"the LU factorisation failed ({exc})") from None
        else:
            reuse = int(lu.n * (lu.kl + 1) * (lu.ku + 1) // BAND_REUSE_WORK)
        self.stats.setups += 1
        self.stats.setup_time += time.perf_counter() - t

        def solve(rhs, x0=None, rtol=None):
            t0 = time.perf_counter()
            x = lu.solve(np.asarray(rhs, dtype=float))
            if not np.all(np.isfinite(x)):
                self.stats.failures += 1
                raise LinearSolverError("the LU solve gave non-finite values (a singular matrix)")
            self.stats.solves += 1
            self.stats.solve_time += time.perf_counter() - t0
            return x

        if reuse is not None:
            solve.reuse_iterations = reuse
        return solve


def _prolongation_1d(nc: int) -> sp.csr_matrix:
    """Linear interpolation from ``nc + 1`` coarse to ``2 nc + 1`` fine vertices."""
    nf = 2 * nc
    rows, cols, vals = [], [], []
    for i in range(nf + 1):
        if i % 2 == 0:
            rows.append(i), cols.append(i // 2), vals.append(1.0)
        else:
            rows += [i, i]
            cols += [i // 2, i // 2 + 1]
            vals += [0.5, 0.5]
    return sp.csr_matrix((vals, (rows, cols)), shape=(nf + 1, nc + 1))


@lru_cache(maxsize=32)
def prolongation(coarse, dim: int | None = None, axes=None) -> sp.csr_matrix:
    """Multilinear prolongation of vertex fields from ``coarse`` cells per axis, doubled along ``axes``.

    ``coarse`` is one count (with ``dim``: the same on every axis) or one per
    axis; ``axes`` (default all) are refined from ``nc`` to ``2 nc`` cells, the
    others kept (``ij`` order).
    """
    cells = (int(coarse),) * dim if np.ndim(coarse) == 0 else tuple(int(c) for c in coarse)
    axes = tuple(range(len(cells))) if axes is None else tuple(axes)
    P = None
    for k, nc in enumerate(cells):
        P1 = _prolongation_1d(nc) if k in axes else sp.identity(nc + 1, format="csr")
        P = P1 if P is None else sp.kron(P, P1, format="csr")
    return P


@lru_cache(maxsize=32)
def _restriction(coarse, axes) -> sp.csr_matrix:
    """``prolongation(coarse, axes=axes).T`` as CSR, cached with it (the transpose costs a pass over ``P``)."""
    return prolongation(coarse, axes=axes).T.tocsr()


def coarsening_levels(cells, spacing, coarsest: int = 4) -> list[tuple[tuple[int, ...], tuple[int, ...]]]:
    """The semi-coarsening sequence: per level, the coarse cell counts and the axes halved to reach them.

    An axis is halved while its count is even, the half stays at least
    ``coarsest``, and its cells are less than twice as wide as the narrowest.
    """
    cells = [int(c) for c in cells]
    h = [float(x) for x in spacing]
    out = []
    while True:
        hmin = min(h)
        axes = tuple(k for k, c in enumerate(cells)
                     if c % 2 == 0 and c // 2 >= coarsest and h[k] < 2 * hmin * (1 - 1e-12))
        if not axes:
            return out
        for k in axes:
            cells[k] //= 2
            h[k] *= 2
        out.append((tuple(cells), axes))


def _compiled_vcycle_available() -> bool:
    """Whether :class:`MultigridSolver` runs its V-cycle compiled: where numba is installed."""
    from ._optional import available

    return available("numba")


@dataclass
class MultigridSolver:
    """BiCGSTAB with a geometric multigrid V-cycle preconditioner.

    Parameters
    ----------
    cells : int or tuple of int
        Cells per axis of the vertex grid the matrices live on.
    dim : int
        2 or 3 (needed with a single ``cells``).
    spacing : tuple of float, optional
        Cell widths (default: square cells); they steer the semi-coarsening.
    coarsest : int
        Coarsen an axis while its number of cells is even and half of it at least this.
    maxiter : int
        Most Krylov iterations per solve.
    reuse : bool
        Keep the V-cycle of an earlier matrix while it still works (see :meth:`setup`).
    smoother : {"multicolour", "lexicographic", "pyamg"}
        The Gauss-Seidel ordering of the compiled cycle, or ``"pyamg"`` for PyAMG's cycle and SciPy's BiCGSTAB
        (the reference, and what runs without numba anyway).
    parallel : bool, optional
        Run the compiled kernels of the large levels on all of numba's threads (default: where there are several).

    Notes
    -----
    The first of these that applies builds the V-cycle:

    1. where numba is installed and ``A`` is a stencil of the grid (couplings of neighbours only, as every matrix
       of :mod:`mkgrid.stencils`), :class:`mkgrid._vcycle.StencilHierarchy`: compiled Galerkin products, the
       multicolour (parallel) or lexicographic Gauss-Seidel cycle and SciPy's BiCGSTAB algorithm, all compiled;
    2. where numba is installed, :class:`mkgrid._vcycle.CompiledVCycle` on SciPy's Galerkin products, with SciPy's
       BiCGSTAB: PyAMG's cycle, compiled;
    3. PyAMG's cycle (:meth:`_hierarchy`), with SciPy's BiCGSTAB.

    Why the multicolour default: its colour classes are independent, so its sweeps split over threads (1.9x
    faster cycles on two cores at 1025^2 and 81^3), and as a smoother it is stronger at tight tolerances: 5
    BiCGSTAB iterations to 1e-8 on the Newton matrices of ``benchmarks/vcycle.py`` where the lexicographic cycle
    needs 6 to 8 (at the loose tolerances of inexact Newton steps both need about as many).  On one thread a
    multicolour cycle costs as much as a lexicographic one in 2-D and 1.4x as much in 3-D (its rows are visited
    at stride two, and the lexicographic pre-smoothing from zero skips the upper couplings).
    """

    cells: object
    dim: int | None = None
    spacing: tuple | None = None
    coarsest: int = 4
    maxiter: int = 200
    reuse: bool = True
    smoother: str = "multicolour"
    parallel: bool | None = None
    name: str = "multigrid"
    stats: SolverStats = field(default_factory=SolverStats)
    _preconditioner: object = field(default=None, repr=False)
    _stencil: object = field(default=None, repr=False)
    _built_iterations: float = field(default=float("inf"), repr=False)
    _last_iterations: float = field(default=float("inf"), repr=False)

    def __post_init__(self):
        if self.smoother not in ("multicolour", "lexicographic", "pyamg"):
            raise ValueError(f"smoother must be 'multicolour', 'lexicographic' or 'pyamg', got {self.smoother!r}")

    @property
    def stencil_format(self) -> bool:
        """Whether :meth:`setup` takes matrices in the stencil format (:class:`mkgrid._vcycle.StencilMatrix`): where
        the compiled stencil hierarchy runs (numba, a geometric coarsening, the compiled smoother, no axis of two
        vertices)."""
        cells, sequence = self._grid()
        return bool(sequence) and self.smoother != "pyamg" and min(cells) >= 2 and _compiled_vcycle_available()

    def _grid(self):
        cells = (int(self.cells),) * self.dim if np.ndim(self.cells) == 0 else tuple(int(c) for c in self.cells)
        spacing = self.spacing if self.spacing is not None else (1.0,) * len(cells)
        return cells, coarsening_levels(cells, spacing, self.coarsest)

    def _galerkin_levels(self, A):
        """``[(A_k, P_k, R_k)]`` per level but the coarsest, and the coarsest matrix: SciPy's products ``R A P``.

        The reference (and the hierarchy of matrices that are no grid stencils); the compiled path builds the same
        matrices with :func:`mkgrid._vcycle.galerkin` (:class:`mkgrid._vcycle.StencilHierarchy`).
        """
        _, sequence = self._grid()
        levels = []
        Ak = sp.csr_matrix(A)
        for coarse, axes in sequence:
            P, R = prolongation(coarse, axes=axes), _restriction(coarse, axes)
            levels.append((Ak, P, R))
            Ak = (R @ Ak @ P).tocsr()
            Ak.sort_indices()
        return levels, Ak

    def _hierarchy(self, A):
        """PyAMG's hierarchy for ``A`` and whether it is the geometric one (else classical AMG)."""
        import pyamg
        from pyamg.multilevel import MultilevelSolver
        from pyamg.relaxation.smoothing import change_smoothers

        if not self._grid()[1]:
            return pyamg.ruge_stuben_solver(sp.csr_matrix(A), max_coarse=500), False
        matrices, coarse = self._galerkin_levels(A)
        levels = []
        for Ak, P, R in matrices:
            lvl = MultilevelSolver.Level()
            lvl.A, lvl.P, lvl.R = Ak, P, R
            levels.append(lvl)
        last = MultilevelSolver.Level()
        last.A = coarse
        levels.append(last)
        ml = MultilevelSolver(levels, coarse_solver="splu")
        # one forward sweep before, one backward sweep after: a symmetric cycle
        change_smoothers(ml, ("gauss_seidel", {"sweep": "forward"}), ("gauss_seidel", {"sweep": "backward"}))
        return ml, True

    def setup(self, matrix, preconditioner=None):
        """Prepare solves with ``matrix``; the V-cycle is built from ``preconditioner`` where one is given.

        The Krylov iteration runs on ``matrix`` (the exact Newton derivative, which need not be an M-matrix),
        the V-cycle's Gauss-Seidel sweeps need an M-matrix: the monotone one beside it.

        With ``reuse``, the V-cycle of an earlier matrix (same grid) is kept as
        the preconditioner while it still works: it is rebuilt once a solve
        needs more than twice the iterations, plus two, of the first solve
        after the last rebuild.  The Krylov iteration always uses the new matrix,
        so reuse changes the cost, never the answer.
        """
        t = time.perf_counter()
        if _is_stencil(matrix):
            # the compiled path's own format (mkgrid._vcycle.StencilMatrix): the preconditioner's matrix is, or is
            # about to become, the hierarchy's finest level (see stencil_buffer); nothing is converted or copied
            A = matrix
            B = A if preconditioner is None else preconditioner
        else:
            A = sp.csr_matrix(matrix)
            A.sort_indices()
            if preconditioner is None:
                B = A
            else:
                B = sp.csr_matrix(preconditioner)
                B.sort_indices()
        stale = self._last_iterations > 2 * self._built_iterations + 2
        if self._preconditioner is None or not self.reuse or stale or not self._holds(B):
            self._rebuild(B)
        fresh = [self._built_iterations == float("inf")]
        # the matrix as the compiled BiCGSTAB applies it (after a rebuild from it: the hierarchy's finest level)
        op = [self._stencil.operator(A) if self._stencil is not None else None]
        self.stats.setup_time += time.perf_counter() - t

        def solve(rhs, x0=None, rtol=1e-10):
            """BiCGSTAB to ``rtol``; a failed solve with a reused V-cycle is retried with a fresh one.

            Raises :class:`LinearSolverError` when the result is not finite or the
            residual is not even halved (a BiCGSTAB breakdown or stagnation);
            an iteration that stops short of ``rtol`` but below that is an
            inexact step, logged and returned.
            """
            t0 = time.perf_counter()
            b = np.asarray(rhs, dtype=float)
            x, count, relres, info = self._bicgstab(A, b, x0, rtol, op[0])
            if info != 0 and not fresh[0]:
                self._rebuild(B)
                fresh[0] = True
                op[0] = self._stencil.operator(A) if self._stencil is not None else None
                x, more, relres, info = self._bicgstab(A, b, x0, rtol, op[0])
                count += more
            if self._built_iterations == float("inf"):
                self._built_iterations = count
            self._last_iterations = count
            self.stats.solves += 1
            self.stats.iterations += count
            self.stats.solve_time += time.perf_counter() - t0
            if not relres <= 0.5:
                self.stats.failures += 1
                raise LinearSolverError(f"BiCGSTAB failed: relative residual {relres:.2g} after {count} iterations "
                                        f"(asked {rtol:.1e})")
            if info != 0:
                log.info("BiCGSTAB stopped at relative residual %.2g (asked %.1e) after %d iterations",
                         relres, rtol, count)
            return x

        return solve

    def _holds(self, B) -> bool:
        """Whether the current V-cycle may serve ``B``: any V-cycle for a CSR matrix (reuse), for a stencil matrix
        only the hierarchy whose finest level it is (written there by :meth:`stencil_buffer`'s caller)."""
        if not _is_stencil(B):
            return True
        return self._stencil is not None and self._stencil._vals is not None and B.shares(self._stencil.finest)

    def stencil_buffer(self, codes) -> np.ndarray:
        """Where to assemble the next preconditioning matrix in the stencil format (``codes`` its finest codes): an
        array of the hierarchy's size whose start takes the finest level's values.

        The current hierarchy's own values where it has that layout: the new matrix then replaces the old one's
        finest level in place (its coarse levels are kept while they precondition well, else rebuilt in place), so
        no two generations of the matrix or the hierarchy are ever held.  Else a new array.
        """
        cells, sequence = self._grid()
        from ._vcycle import hierarchy_size

        size = hierarchy_size(cells, sequence, codes)  # its layout is cached per grid (_vcycle._hierarchy_layout)
        h = self._stencil
        if h is not None and h._vals is not None and h._vals.size == size and np.array_equal(h._codes[0], codes):
            return h._vals
        self.release()  # the old hierarchy cannot be refreshed: drop it before the new one is assembled
        return np.empty(size)

    def release(self) -> None:
        """Drop the V-cycle and its memory (the next :meth:`setup` builds a new one); the statistics stay."""
        if self._stencil is not None:
            self._stencil.release()
        self._stencil = self._preconditioner = None
        self._built_iterations = self._last_iterations = float("inf")

    def _rebuild(self, A):
        """A fresh V-cycle for ``A``; which one is the class docstring's list, the first that applies.

        A stencil hierarchy reuses the memory of the one it replaces (first touching fresh memory costs page faults
        of the order of a cycle on the finest grid here); a stencil matrix that is the current hierarchy's finest
        level has its coarse levels rebuilt in place."""
        if _is_stencil(A) and self._stencil is not None and self._stencil._vals is not None and \
                A.shares(self._stencil.finest):
            self._stencil.rebuild_coarse()
            self._built_iterations = float("inf")
            self.stats.setups += 1
            return
        old, self._stencil, self._preconditioner = self._stencil, None, None
        cells, sequence = self._grid()
        if _is_stencil(A):  # only the stencil hierarchy reads this format (the caller checked it may be used)
            from ._vcycle import StencilHierarchy

            if old is not None:
                old.release()  # before the new hierarchy exists: never two of them
            self._stencil = StencilHierarchy(A, cells, sequence, smoother=self.smoother, parallel=self.parallel)
            self._preconditioner = self._stencil.preconditioner()
            self._built_iterations = float("inf")
            self.stats.setups += 1
            return
        if sequence and _compiled_vcycle_available() and self.smoother != "pyamg":
            from ._vcycle import StencilHierarchy

            try:
                self._stencil = StencilHierarchy(A, cells, sequence, smoother=self.smoother, parallel=self.parallel,
                                                 recycle=old)
                self._preconditioner = self._stencil.preconditioner()
            except ValueError as exc:  # no stencil of this grid (or an empty coarsest column): a CSR hierarchy
                log.debug("stencil hierarchy not used: %s", exc)
        if self._preconditioner is None and sequence and _compiled_vcycle_available() and self.smoother != "pyamg":
            from ._vcycle import CompiledVCycle

            try:
                self._preconditioner = CompiledVCycle(*self._galerkin_levels(A))
            except ValueError as exc:  # an empty column on the coarsest grid, which PyAMG's splu handles
                log.debug("compiled V-cycle not used: %s", exc)
        if self._preconditioner is None:
            self._preconditioner = self._hierarchy(A)[0].aspreconditioner(cycle="V")
        self._built_iterations = float("inf")
        self.stats.setups += 1

    def _bicgstab(self, A, b, x0, rtol, op=None):
        """``(x, iterations, relative residual, info)``: the compiled BiCGSTAB with the stencil cycle (``op``: ``A``
        prepared by :meth:`mkgrid._vcycle.StencilHierarchy.operator`), else SciPy's."""
        if self._stencil is not None:
            with np.errstate(all="ignore"):
                x, count, relres, info = self._stencil.bicgstab(A if op is None else op, b, x0, rtol, self.maxiter)
            if not (np.isfinite(relres) and np.all(np.isfinite(x))):
                relres = float("inf")
            return x, count, relres, info
        count = [0]

        def cb(_):
            count[0] += 1

        with np.errstate(all="ignore"):
            x, info = spla.bicgstab(A, b, x0=x0, rtol=rtol, atol=0.0, maxiter=self.maxiter, M=self._preconditioner,
                                 callback=cb)
            norm_b = float(np.linalg.norm(b))
            relres = float(np.linalg.norm(b - A @ x)) / norm_b if norm_b > 0 else 0.0
        if not np.all(np.isfinite(x)):
            relres = float("inf")
        return x, count[0], relres, info


def _is_stencil(matrix) -> bool:
    """Whether ``matrix`` is a :class:`mkgrid._vcycle.StencilMatrix` (without importing numba's module)."""
    return type(matrix).__name__ == "StencilMatrix" and hasattr(matrix, "codes")


LINEAR_SOLVERS = ("auto", "direct", "multigrid")


def preload() -> None:
    """Import PyAMG now (0.4 s here), so that start-up is not counted as solve time."""
    import pyamg  # noqa: F401
    from pyamg.relaxation import smoothing  # noqa: F401


def make_linear_solver(name: str, grid) -> LinearSolver:
    """Backend by name for the matrices of ``grid``: ``"direct"``, ``"multigrid"`` or ``"auto"``.

    ``"auto"`` takes multigrid where a geometric hierarchy exists (some axis
    with an even count whose half is at least 4; measured faster than LU from
    80^2 up, see ``BENCHMARKS.md``), otherwise LU in 2-D and multigrid with
    PyAMG's classical AMG hierarchy in 3-D.
    """
    if name == "auto":
        geometric = bool(coarsening_levels(grid.cells, grid.spacing))
        name = "multigrid" if (geometric or grid.dim == 3) else "direct"
    if name == "direct":
        return DirectSolver(shape=tuple(grid.shape))
    if name == "multigrid":
        return MultigridSolver(grid.cells, grid.dim, tuple(float(h) for h in grid.spacing))
    raise InputError(f"linear_solver must be one of {', '.join(LINEAR_SOLVERS)}, got {name!r}")
