r"""PETSc objects of one nested level: the DMDAs, the Newton matrices, KSP BiCGSTAB + PCMG, gathers.

Axis order
----------
mkgrid's arrays are C-ordered with ``indexing="ij"`` (the last axis fastest);
a DMDA numbers its first dimension fastest.  The DMDAs here are created with
the axes reversed (DMDA ``x`` is mkgrid's last axis), so a rank's part of a
global vector, its ghosted local vector and the natural ordering are all plain
C-ordered mkgrid arrays of the owned block, the ghosted block and the grid.

Two DMDAs share one decomposition
---------------------------------
The potential's ghost exchange needs a box stencil of width
:data:`~mkgrid.distributed.decomposition.GHOST_WIDTH` = 3; the matrix and the
multigrid hierarchy need width 1 (a width-3 DMDA would preallocate
:math:`7^3` entries a row in 3-D and coarsen with that width).  The second DMDA
takes the first's ownership ranges, so their global vectors coincide.  Neither
has ghosts outside the box (``DM_BOUNDARY_NONE``): the sub-grid kernels reflect
at the box themselves (:mod:`~mkgrid.distributed.decomposition`), which is why
PETSc's own mirror boundary (which refuses box stencils and in 3-D is not this
reflection) is not needed.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from functools import cache

import numpy as np

from .._optional import require
from ..linalg import LinearSolverError, SolverStats
from .decomposition import GHOST_WIDTH, Block

__all__ = ["PETSc", "comm_world", "GridDM", "KrylovMultigrid", "mg_levels", "DEFAULT_OPTIONS", "OPTIONS_PREFIX"]


@cache
def PETSc():
    """The ``petsc4py.PETSc`` module, initialised once without reading mkgrid's command line (PETSc options come
    from the ``PETSC_OPTIONS`` environment variable)."""
    petsc4py = require("petsc4py")
    petsc4py.init([sys.argv[0] if sys.argv and sys.argv[0] else "mkgrid"])
    from petsc4py import PETSc as module

    return module


def comm_world():
    """``PETSC_COMM_WORLD`` as an mpi4py communicator."""
    require("mpi4py")
    return PETSc().COMM_WORLD.tompi4py()


#: options prefix of mkgrid's KSP: ``PETSC_OPTIONS="-mkgrid_ksp_monitor"`` and the like reach it
OPTIONS_PREFIX = "mkgrid_"

#: the linear solver, as PETSc options under :data:`OPTIONS_PREFIX` (each only where the user set none):
#: BiCGSTAB right-preconditioned, so that its tolerance is on the true residual as SciPy's and the serial solver's;
#: PCMG on the DMDA hierarchy with Galerkin coarse operators (the V-cycle of the serial multigrid), one SOR sweep
#: (processor-local symmetric Gauss-Seidel) per level and direction, LU on the coarsest grid on every rank
DEFAULT_OPTIONS = {
    "ksp_type": "bcgs",
    "ksp_pc_side": "right",
    "ksp_norm_type": "unpreconditioned",
    "pc_type": "mg",
    "pc_mg_galerkin": "both",
    "pc_mg_type": "multiplicative",
    "pc_mg_cycle_type": "v",
    "mg_levels_ksp_type": "richardson",
    "mg_levels_ksp_max_it": "1",
    "mg_levels_pc_type": "sor",
    "mg_coarse_pc_type": "redundant",
    "mg_coarse_redundant_pc_type": "lu",
}

#: coarsen while every axis keeps at least this many cells (the serial multigrid's ``coarsest``)
COARSEST_CELLS = 4


def mg_levels(cells, procs) -> int:
    """Levels of the DMDA hierarchy: halve every axis while each count is even, the half at least
    :data:`COARSEST_CELLS`, and each rank keeps two vertices of each coarse axis (a DMDA needs one)."""
    levels, c = 1, list(cells)
    while all(n % 2 == 0 and n // 2 >= COARSEST_CELLS and n // 2 + 1 >= 2 * p for n, p in zip(c, procs)):
        c = [n // 2 for n in c]
        levels += 1
    return levels


@cache
def _user_options() -> frozenset:
    """The options of :data:`DEFAULT_OPTIONS` (and ``pc_mg_levels``) that the user set, read before mkgrid sets any."""
    options = PETSc().Options()
    user = frozenset(k for k in (*DEFAULT_OPTIONS, "pc_mg_levels") if options.hasName(OPTIONS_PREFIX + k))
    if not options.hasName("options_left"):
        # mkgrid's defaults are set for every level whether it reads them or not (one level reads no mg_levels_
        # option): no warning about them at PetscFinalize, unless the user asks for one
        options.setValue("options_left", "no")
    return user


# values are written with Vec.setArray, never through a getArray view: a write to the view would not advance the
# vector's state, and PETSc would return a norm cached from its old values


def _index(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=PETSc().IntType)


class GridDM:
    """The DMDAs of one grid on a communicator, the rank's :class:`~mkgrid.distributed.decomposition.Block`, and
    the moves between owned arrays, ghosted arrays and gathered boxes.

    Parameters
    ----------
    grid : Grid
        The global grid.
    comm : PETSc.Comm, optional
        Default ``PETSC_COMM_WORLD``.
    """

    def __init__(self, grid, comm=None):
        P = PETSc()
        self.grid = grid
        self.comm = comm or P.COMM_WORLD
        d = grid.dim
        sizes = tuple(reversed(grid.shape))
        self.da = P.DMDA().create(dim=d, dof=1, sizes=sizes, stencil_type=P.DMDA.StencilType.BOX,
                                  stencil_width=GHOST_WIDTH, comm=self.comm)
        self.da1 = P.DMDA().create(dim=d, dof=1, sizes=sizes, proc_sizes=self.da.getProcSizes(),
                                   ownership_ranges=self.da.getOwnershipRanges(),
                                   stencil_type=P.DMDA.StencilType.BOX, stencil_width=1, comm=self.comm)
        ranges = list(reversed(self.da.getRanges()))
        self.block = Block(grid, tuple(a for a, _ in ranges), tuple(b for _, b in ranges), GHOST_WIDTH)
        ghost = list(reversed(self.da.getGhostRanges()))
        if tuple(a for a, _ in ghost) != self.block.glo or tuple(b for _, b in ghost) != self.block.ghi:
            raise RuntimeError(f"the DMDA's ghost box {ghost} is not the block's [{self.block.glo}, {self.block.ghi})")
        self.procs = tuple(reversed(self.da.getProcSizes()))
        self._global = self.da.createGlobalVec()
        self._local = self.da.createLocalVec()
        #: the PETSc (global) index of every vertex of the ghosted block, in its C order
        self.local_to_global = np.asarray(self.da.getLGMap().getIndices())
        self._ao = None

    @property
    def owned_size(self) -> int:
        return self.block.size

    def ghosted(self, owned: np.ndarray) -> np.ndarray:
        """The ghosted block's values (a new array) of the owned values ``owned`` of every rank (collective)."""
        self._global.setArray(owned.reshape(-1))
        self.da.globalToLocal(self._global, self._local, addv=PETSc().InsertMode.INSERT_VALUES)
        return self._local.getArray(readonly=True).reshape(self.block.sub.shape).copy()

    def global_vec(self, owned: np.ndarray | None = None):
        """A new global vector of the width-1 DMDA (same layout), holding ``owned`` where given."""
        vec = self.da1.createGlobalVec()
        if owned is not None:
            vec.setArray(owned.reshape(-1))
        return vec

    def gather_box(self, owned: np.ndarray, lo, hi) -> np.ndarray:
        """The global field (owned parts ``owned`` of every rank) on this rank's box ``[lo, hi)`` (collective; a
        rank that needs nothing passes an empty box)."""
        P = PETSc()
        shape = tuple(max(int(b) - int(a), 0) for a, b in zip(lo, hi))
        count = math.prod(shape)
        if count:
            axes = [np.arange(a, b) for a, b in zip(lo, hi)]
            natural = np.ravel_multi_index(np.meshgrid(*axes, indexing="ij"), self.grid.shape).reshape(-1)
        else:
            natural = np.zeros(0, dtype=np.int64)
        if self._ao is None:
            self._ao = self.da.getAO()
        index = self._ao.app2petsc(_index(natural))
        self._global.setArray(owned.reshape(-1))
        out = P.Vec().createSeq(count, comm=P.COMM_SELF)
        where = P.IS().createGeneral(_index(index), comm=P.COMM_SELF)
        scatter = P.Scatter().create(self._global, where, out, None)
        scatter.scatter(self._global, out, addv=P.InsertMode.INSERT_VALUES, mode=P.ScatterMode.FORWARD)
        values = out.getArray(readonly=True).reshape(shape).copy()
        for obj in (scatter, where, out):
            obj.destroy()
        return values

    def destroy(self) -> None:
        for obj in (self._global, self._local, self.da1, self.da):
            obj.destroy()


@dataclass
class KrylovMultigrid:
    """BiCGSTAB with PCMG on a level's DMDA hierarchy, on matrices assembled once per pattern.

    :meth:`set_matrices` writes the owned rows of the sub-grid's CSR matrices
    into two PETSc AIJ matrices (the Krylov operator and the M-matrix the
    V-cycle is built from), preallocated once by COO from the sub-grid's fixed
    stencil pattern; :meth:`solve` runs the KSP.  Its statistics are a
    :class:`~mkgrid.linalg.SolverStats`, as the serial solvers'.
    """

    dm: GridDM
    pattern: object
    maxiter: int = 200
    reuse: bool = True
    name: str = "petsc-bcgs-mg"
    stats: SolverStats = field(default_factory=SolverStats)
    _built_iterations: float = field(default=float("inf"), repr=False)
    _last_iterations: float = field(default=float("inf"), repr=False)

    def __post_init__(self):
        P = PETSc()
        dm, block = self.dm, self.dm.block
        entries, rows, cols = block.rows(self.pattern.csr(np.zeros(self.pattern.nnz)))
        self._entries = entries
        n, N = block.size, dm.grid.size
        g_rows, g_cols = _index(dm.local_to_global[rows]), _index(dm.local_to_global[cols])
        self.K, self.M = (self._matrix(P, n, N, g_rows, g_cols) for _ in range(2))
        self.levels = mg_levels(dm.grid.cells, dm.procs)
        self.ksp = P.KSP().create(dm.comm)
        self.ksp.setOptionsPrefix(OPTIONS_PREFIX)
        options, user = P.Options(), _user_options()
        for key, value in {**DEFAULT_OPTIONS, "pc_mg_levels": str(self.levels)}.items():
            if key not in user:  # each level sets its own number of levels over the last one's
                options.setValue(OPTIONS_PREFIX + key, value)
        self.ksp.setDM(dm.da1)
        self.ksp.setDMActive(P.KSP.DMActive.ALL, False)  # the DM gives the hierarchy; the operators are ours
        self.ksp.setFromOptions()
        self._b, self._x = dm.global_vec(), dm.global_vec()
        self._r = dm.global_vec()

    def _matrix(self, P, n, N, rows, cols):
        A = P.Mat().create(comm=self.dm.comm)
        A.setSizes(((n, N), (n, N)))
        A.setType(P.Mat.Type.AIJ)
        A.setPreallocationCOO(rows.copy(), cols.copy())  # PETSc may rewrite the index arrays it is given
        return A

    def set_matrices(self, K, M=None) -> None:
        """Write the owned rows of the sub-grid matrices ``K`` (the operator) and ``M`` (the V-cycle's, default
        ``K``), CSR on the sub-grid's pattern, into the PETSc matrices."""
        t = time.perf_counter()
        self.K.setValuesCOO(K.data[self._entries])
        self.M.setValuesCOO((K if M is None else M).data[self._entries])
        self.stats.setup_time += time.perf_counter() - t

    def solve(self, rhs: np.ndarray, rtol: float, *, monotone: bool = False) -> np.ndarray:
        """``K x = rhs`` (owned parts; ``monotone``: ``M x = rhs``) to the relative residual ``rtol``.

        The V-cycle of an earlier matrix is kept while it works, as the serial
        :class:`~mkgrid.linalg.MultigridSolver` does: it is rebuilt (PCMG's
        Galerkin products of the new M) once a solve needs more than twice the
        iterations, plus two, of the first solve after the last rebuild, and a
        solve that fails with a kept one is retried with a fresh one.  The Krylov
        iteration always runs on the new matrix, so this changes the cost, never
        the answer.  Raises :class:`~mkgrid.linalg.LinearSolverError` where the
        result is not finite or the residual not even halved (the serial
        solver's rule); a solve stopping short of ``rtol`` but below that is an
        inexact step.  Every rank takes the same branches (the counts and
        norms are global).
        """
        A = self.M if monotone else self.K
        self.ksp.setOperators(A, self.M)
        self.ksp.setTolerances(rtol=rtol, atol=0.0, max_it=self.maxiter)
        self._b.setArray(rhs.reshape(-1))
        stale = self._last_iterations > 2 * self._built_iterations + 2
        fresh = not self.reuse or stale or self._built_iterations == float("inf")
        x, count, relres = self._solve(A, rebuild=fresh)
        if fresh:
            self._built_iterations = count
        elif not relres <= 0.5:
            x, more, relres = self._solve(A, rebuild=True)
            count += more
            self._built_iterations = more
        self._last_iterations = count
        if not relres <= 0.5:
            self.stats.failures += 1
            raise LinearSolverError(f"PETSc BiCGSTAB failed: relative residual {relres:.2g} after {count} "
                                    f"iterations (asked {self.ksp.getTolerances()[0]:.1e}; reason "
                                    f"{self.ksp.getConvergedReason()})")
        return x

    def _solve(self, A, rebuild: bool):
        """One KSP solve from zero; ``rebuild``: PCMG set up afresh from the current matrices first."""
        t = time.perf_counter()
        self.ksp.getPC().setReusePreconditioner(not rebuild)
        self._x.set(0.0)
        if rebuild:
            self.ksp.setUp()  # the Galerkin hierarchy of the new matrices
            self.stats.setups += 1
        t_solve = time.perf_counter()
        self.stats.setup_time += t_solve - t
        self.ksp.solve(self._b, self._x)
        count = self.ksp.getIterationNumber()
        A.mult(self._x, self._r)
        self._r.aypx(-1.0, self._b)
        norm_b = self._b.norm()
        relres = self._r.norm() / norm_b if norm_b > 0 else 0.0
        if not np.isfinite(relres):
            relres = float("inf")
        self.stats.solves += 1
        self.stats.iterations += count
        self.stats.solve_time += time.perf_counter() - t_solve
        return self._x.getArray(readonly=True).copy(), count, relres

    def destroy(self) -> None:
        for obj in (self.ksp, self.K, self.M, self._b, self._x, self._r):
            obj.destroy()
