r"""The distributed solve: Newton on each rank's block, global quantities as MPI reductions, rank 0 gathers.

The iteration is the serial loop itself, :func:`mkgrid.solvers.newton.iterate`, on
a :class:`Level` (the interface of :class:`~mkgrid.solvers.newton.SerialLevel`) with the
multigrid null-space step (:func:`mkgrid.solvers.newton._null_space_step`:
:math:`K_\varepsilon y = \kappa - \mu` with the shift :math:`\varepsilon I`,
:math:`\delta v = y - \bar y`, :math:`\delta\kappa = -\varepsilon\bar y`), step
for step and with the same constants; what differs is where things are:

* every rank evaluates the serial :class:`~mkgrid.solvers.problem.Problem` on
  its ghosted block (:mod:`~mkgrid.distributed.decomposition`) after a ghost
  exchange, and keeps its owned rows;
* :math:`\kappa`, the RMS and maximum residuals (stopping test, line search,
  stagnation), :math:`\bar y` and the step norms are reductions over all ranks;
* the linear solve is PETSc's (:class:`~mkgrid.distributed.petsc.KrylovMultigrid`);
* the nested levels pass the cubic refinement of the coarse solution by
  gathering, on each rank, the coarse vertices its fine block needs
  (:func:`_refined`), never the whole field;
* at the end rank 0 gathers the potential, vertices, values and controls and
  builds the same :class:`~mkgrid.solvers.result.GridResult` as the serial
  driver (diagnostics, quality, the error estimate from the level N/2); the
  other ranks get a :class:`RankResult` with the same status.

An error on one rank (a non-finite iterate, a density that fails its checks at
a moved vertex) is raised on every rank (:meth:`Level.evaluate`), so no rank is
left waiting in a collective.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..controls import ControlField
from ..errors import InputError
from ..grid import Grid
from ..linalg import LinearSolverError
from ..solvers.newton import iterate, null_space_shift
from ..solvers.problem import NonFiniteIterate, Problem, State, Timer
from ..solvers.result import Outcome
from ..solvers.status import Status

__all__ = ["RankResult", "Level", "check_supported", "distributed_solve"]

log = logging.getLogger(__name__)


@dataclass
class RankResult:
    """What :func:`mkgrid.solve` returns with ``backend="petsc"`` on a rank other than 0.

    Rank 0 gets the whole :class:`~mkgrid.solvers.result.GridResult`; every
    rank gets the same ``status``, ``converged``, ``message`` and
    ``exit_code``.  ``vertices`` and ``potential`` are this rank's owned
    block of the finest grid, at ``slices`` of the global arrays.
    """

    rank: int
    size: int
    status: Status
    converged: bool
    message: str
    iterations: int
    kappa: float
    slices: tuple
    vertices: np.ndarray
    potential: np.ndarray
    timings: dict = field(default_factory=dict)

    @property
    def exit_code(self) -> int:
        return Status(self.status).exit_code


@dataclass
class LocalState:
    """A rank's part of an evaluation: its owned potential, and the serial state on its ghosted block."""

    v: np.ndarray
    state: State
    value: np.ndarray


class Level:
    """One grid on the communicator: the rank's block, its Problem on the ghosted sub-grid, PETSc's solver."""

    def __init__(self, grid: Grid, density, opts, timer: Timer, comm):
        from .petsc import GridDM, KrylovMultigrid

        self.grid, self.comm, self.opts = grid, comm, opts
        self.dm = GridDM(grid)
        self.block = self.dm.block
        self.problem = Problem(self.block.sub, density, timer, average=opts.average_density)
        self.solver = KrylovMultigrid(self.dm, self.problem.pattern)
        self.timer = timer
        #: whether the last step's solve took the monotone matrix (``None``: no step yet), for :meth:`chord`
        self._last_monotone = None

    # -- reductions ------------------------------------------------------------

    def sum(self, x) -> float:
        from mpi4py import MPI

        return float(self.comm.allreduce(float(np.sum(x)), op=MPI.SUM))

    def mean(self, x) -> float:
        return self.sum(x) / self.grid.size

    def rms(self, x) -> float:
        x = np.asarray(x)
        return math.sqrt(self.sum(np.square(x)) / self.grid.size)

    def max_abs(self, x) -> float:
        from mpi4py import MPI

        local = float(np.max(np.abs(x))) if np.size(x) else 0.0
        if not np.isfinite(local):
            local = float("inf")
        return float(self.comm.allreduce(local, op=MPI.MAX))

    def any(self, flag: bool) -> bool:
        from mpi4py import MPI

        return bool(self.comm.allreduce(bool(flag), op=MPI.LOR))

    # -- evaluation ------------------------------------------------------------

    def evaluate(self, v: np.ndarray) -> LocalState:
        """The HJB value at the owned potential ``v`` (owned block): collective; an error on any rank is raised on
        every rank (the lowest rank's)."""
        t = time.perf_counter()
        ghosted = self.dm.ghosted(v)
        self.timer.controls += time.perf_counter() - t  # the ghost exchange, counted with the evaluation
        error, st = None, None
        try:
            st = self.problem.evaluate(ghosted)
        except NonFiniteIterate as e:
            error = ("nonfinite", str(e))
        except InputError as e:
            error = ("input", str(e))
        errors = self.comm.allgather(error)
        first = next((e for e in errors if e is not None), None)
        if first is not None:
            kind, message = first
            raise NonFiniteIterate(message) if kind == "nonfinite" else InputError(message)
        return LocalState(v, st, st.value[self.block.owned])

    def owned(self, a: np.ndarray) -> np.ndarray:
        """The owned block of a ghosted-block field (a copy)."""
        return np.ascontiguousarray(a[self.block.owned])

    def finite(self, x) -> bool:
        return self.max_abs(x) < float("inf")

    def chord(self, st: LocalState, opts, rhs: np.ndarray, rtol: float):
        """A chord step (:func:`mkgrid.solvers.newton._chord_step`): the last step's matrices, still set in the
        solver, on the new right-hand side; ``None`` before the first step or where the solve fails (on every rank:
        PETSc's convergence test is collective)."""
        if self._last_monotone is None:
            return None
        t = time.perf_counter()
        try:
            y = self.solver.solve(rhs, rtol, monotone=self._last_monotone)
        except LinearSolverError as e:
            log.info("cells %s: the chord step failed (%s); a Newton step instead", self.grid.cells, e)
            return None
        finally:
            self.problem.timer.solve += time.perf_counter() - t
        mean = self.mean(y)
        return y - mean, -null_space_shift(self.grid) * mean

    def step(self, st: LocalState, opts, rhs: np.ndarray, rtol: float):
        """The null-space step of the multigrid path of :func:`mkgrid.solvers.newton._null_space_step`, distributed."""
        problem = self.problem
        self._last_monotone = None
        if opts.linearize_density:
            K, M = problem.newton_matrices(st.state, shift=null_space_shift(self.grid))
        else:
            K, M = problem.matrix(st.state, shift=null_space_shift(self.grid)), None
        # one rank's exact matrix may equal its monotone one and another's not: the V-cycle's matrix is M wherever any
        # rank has one (K's values on the ranks where they coincide)
        separate = self.any(M is not None)
        t = time.perf_counter()
        self.solver.set_matrices(K, M if separate else None)
        problem.timer.assembly += time.perf_counter() - t
        t = time.perf_counter()
        setup0 = self.solver.stats.setup_time
        monotone = False
        try:
            y = self.solver.solve(rhs, rtol)
        except LinearSolverError as e:
            if not separate:
                raise
            log.info("cells %s: the exact Newton matrix failed (%s); the monotone one instead", self.grid.cells, e)
            monotone = True
            y = self.solver.solve(rhs, rtol, monotone=True)
        self._last_monotone = monotone
        setup = self.solver.stats.setup_time - setup0
        problem.timer.setup += setup
        problem.timer.solve += time.perf_counter() - t - setup
        mean = self.mean(y)
        return y - mean, -null_space_shift(self.grid) * mean

    def destroy(self) -> None:
        self.solver.destroy()
        self.dm.destroy()


def _refined(coarse: Level, v: np.ndarray, fine: Level, axes) -> np.ndarray:
    """The fine level's owned block of :func:`~mkgrid.grid.refine_cubic` of the coarse owned potentials ``v``.

    Each rank gathers the coarse vertices its fine block needs, with a margin of
    two coarse vertices (the 4-point interpolation reads one on either side of
    a midpoint), refines them and keeps its block: inside the box the margin
    makes the result that of the whole field; at the box the gathered box ends
    at its face and the even reflection there is the whole field's.
    """
    from ..grid import refine_cubic

    lo, hi, cshape = fine.block.lo, fine.block.hi, coarse.grid.shape
    clo, chi = [], []
    for k, (a, b) in enumerate(zip(lo, hi)):
        if k in axes:
            clo.append(max(a // 2 - 2, 0))
            chi.append(min((b - 1) // 2 + 3, cshape[k]))
        else:
            clo.append(a)
            chi.append(b)
    part = coarse.dm.gather_box(v, clo, chi)
    refined = refine_cubic(part, axes=tuple(axes))
    start = [2 * c if k in axes else c for k, c in enumerate(clo)]
    return np.ascontiguousarray(refined[tuple(slice(a - s, b - s) for a, b, s in zip(lo, hi, start))])


def _threads():
    """One numba thread per rank: the ranks are the parallelism (``mpiexec -n`` cores)."""
    from .._optional import available

    if not available("numba"):
        return contextlib.nullcontext()
    from .._evaluate import single_threaded

    return single_threaded(0)


def _nested(grid: Grid, density, opts, timer: Timer, comm, coarse_history: list, v0=None):
    """:func:`mkgrid.solvers.driver._nested_solve` on the communicator: ``(outcome, level, levels)``, ``levels``
    the ``(level, outcome)`` of every grid, coarsest first (the caller destroys their PETSc objects; the level
    N/2 gives the error estimate)."""
    from ..solvers.driver import _estimate_tol, _levels

    grids = _levels(grid) if v0 is None and opts.nested else [grid]
    levels: list = []
    for i, g in enumerate(grids):
        below = len(grids) - 1 - i
        tol = opts.tol if below == 0 else max(opts.tol, _estimate_tol(g) if below == 1 else opts.coarse_tol)
        level = Level(g, density, opts, timer, comm)
        if levels and levels[-1][1].converged:
            coarse, previous = levels[-1]
            halved = tuple(k for k, (c, f) in enumerate(zip(coarse.grid.cells, g.cells)) if f != c)
            start = _refined(coarse, previous.state.v, level, halved)
        elif v0 is not None:
            start = np.ascontiguousarray(v0[level.block.global_slices])
        else:  # the coarsest level, or one after a level that failed: the identity
            start = np.zeros(level.block.shape)
        out = iterate(level, replace(opts, tol=tol), start)
        levels.append((level, out))
        if below:
            coarse_history.extend(out.history)
    return out, levels[-1][0], levels


def _gather(level: Level, fields: dict) -> dict | None:
    """The global arrays of owned blocks on rank 0 (``None`` elsewhere): ``fields`` maps names to owned arrays
    shaped ``block.shape + trailing``."""
    parts = level.comm.gather((level.block.global_slices, fields), root=0)
    if level.comm.rank != 0:
        return None
    out = {}
    for name, a in fields.items():
        full = np.empty(level.grid.shape + a.shape[level.grid.dim:], dtype=a.dtype)
        for slices, f in parts:
            full[slices] = f[name]
        out[name] = full
    return out


def _global_outcome(level: Level, out: Outcome) -> Outcome | None:
    """``out`` with its state gathered on rank 0 (a serial :class:`~mkgrid.solvers.problem.State`); ``None``
    elsewhere."""
    s = out.state.state
    owned = level.owned
    fields = {"v": out.state.v, "vertices": owned(s.vertices), "value": out.state.value,
              "controls": owned(s.field.controls), "constrained": owned(s.field.constrained)}
    full = _gather(level, fields)
    if full is None:
        return None
    field_ = ControlField(full["value"], full["controls"], None, None, full["constrained"])
    state = State(full["v"], full["vertices"], field_, None)
    return replace(out, state=state)


def _vertices_on_root(level: Level, out: Outcome):
    full = _gather(level, {"vertices": level.owned(out.state.state.vertices)})
    return None if full is None else full["vertices"]


def _owned_potential(level: Level, v: np.ndarray) -> np.ndarray:
    r"""The owned block of the result's potential: :math:`\tfrac12|x|^2 + v - \int v` (the serial result's, with
    the trapezoid mean of :math:`v` a reduction), without forming any global array."""
    grid, slices = level.grid, level.block.global_slices
    weights = quadratic = None
    for k, (x, c, s) in enumerate(zip(grid.coordinates, grid.cells, slices)):
        w1 = np.full(c + 1, 1.0 / c)
        w1[[0, -1]] *= 0.5
        shape = [1] * grid.dim
        shape[k] = s.stop - s.start
        w1, q1 = w1[s].reshape(shape), 0.5 * x[s].reshape(shape) ** 2
        weights = w1 if weights is None else weights * w1
        quadratic = q1 if quadratic is None else quadratic + q1
    return quadratic + v - level.sum(v * weights)


def _estimate(grid: Grid, density, opts, timer: Timer, comm, levels: list, finest):
    """:func:`mkgrid.solvers.driver._estimate` on the communicator (the result on rank 0, ``None`` elsewhere)."""
    from ..solvers.driver import _estimate_tol
    from ..solvers.estimate import estimate_error

    solved = {lvl.grid.cells: (lvl, out) for lvl, out in levels if out.converged}
    for extra in (0, 1):
        cells = tuple(c // 2 + extra for c in grid.cells)
        if min(cells) < 2 or any(m >= c for m, c in zip(cells, grid.cells)):
            continue
        coarse = grid.with_cells(cells)
        if cells not in solved:
            out, lvl, more = _nested(coarse, density, replace(opts, tol=_estimate_tol(coarse)), timer, comm, [])
            for other, _ in more[:-1]:
                other.destroy()
            if not out.converged:
                lvl.destroy()
                continue
            levels.append((lvl, out))
            solved[cells] = (lvl, out)
        lvl, out = solved[cells]
        coarse_vertices = _vertices_on_root(lvl, out)
        return None if coarse_vertices is None else estimate_error(finest, coarse_vertices, grid, coarse)
    return None


@dataclass
class _SolverSummary:
    """What :func:`mkgrid.solvers.driver._result` reads of a linear solver: its name and iteration count."""

    name: str
    stats: object


def check_supported(method: str, options: dict) -> None:
    """Refuse what the distributed backend does not do, before any work (one line naming parameter and value)."""
    if method == "thesis":
        raise InputError("method='thesis' is not supported with backend='petsc' (Algorithm 1 runs serially): use "
                         "method='newton' or 'policy', or backend='serial'")
    if options.get("continuation"):
        raise InputError("continuation=True is not supported with backend='petsc': a level that fails from its "
                         "initial guess fails (use backend='serial' for continuation in the density)")
    solver = options.get("linear_solver", "auto")
    if solver != "auto":
        raise InputError(f"linear_solver={solver!r} is not supported with backend='petsc': its linear solver is "
                         f"PETSc's BiCGSTAB with PCMG (set PETSc options under -{_prefix()} instead)")


def _prefix() -> str:
    from .petsc import OPTIONS_PREFIX

    return OPTIONS_PREFIX


def distributed_solve(density=1, *, n=80, dim=None, box=None, method: str = "newton", initial_potential=None,
                      **options):
    """:func:`mkgrid.solve` with ``backend="petsc"``: the same arguments, run collectively on ``PETSC_COMM_WORLD``.

    Returns the :class:`~mkgrid.solvers.result.GridResult` on rank 0 and a
    :class:`RankResult` on the other ranks (module notes).  Continuation in the
    density is off (a level that fails from its initial guess fails);
    ``method="thesis"``, ``continuation=True`` and a ``linear_solver`` other
    than ``"auto"`` are refused.
    """
    from ..solvers import driver
    from .petsc import comm_world

    check_supported(method, options)
    options = {**options, "continuation": False}
    comm = comm_world()
    grid, opts = driver._setup(density, n, dim, box, method, options)
    v0 = driver._initial_guess(grid, initial_potential)
    dens = driver._bind(density, grid)
    t_start = driver._startup()
    unit, t_norm = driver._normalised(dens)
    timer = Timer()
    coarse_history: list = []
    comm.Barrier()  # the solve's clock starts together on every rank
    t0 = time.perf_counter()
    levels: list = []
    try:
        with _threads():
            out, finest, levels = _nested(grid, unit, opts, timer, comm, coarse_history, v0)
            t_gather = time.perf_counter()
            whole = _global_outcome(finest, out)
            t_gather = time.perf_counter() - t_gather
            estimate = None
            if out.converged:
                estimate = _estimate(grid, unit, opts, timer, comm, levels,
                                     None if whole is None else whole.state.vertices)
        wall = time.perf_counter() - t0
        iterations = finest.solver.stats.iterations  # the finest level's, as the serial result's (every rank's)
        timings = {"normalisation": t_norm, "startup": t_start, "wall_time": wall, "gather": t_gather}
        result = None
        if comm.rank == 0:
            from ..linalg import SolverStats

            summary = _SolverSummary(finest.solver.name, SolverStats(iterations=iterations))
            result = driver._result(grid, method, opts, unit, whole, summary, coarse_history, estimate, timer,
                                    timings, continuation_steps=0, stacklevel=4)
            verdict = (str(result.status), result.message)
        else:
            verdict = None
        status, message = comm.bcast(verdict, root=0)
        potential = _owned_potential(finest, out.state.v)  # collective: on every rank
        if comm.rank == 0:
            return result
        return RankResult(comm.rank, comm.size, Status(status), Status(status) is Status.CONVERGED, message,
                          out.iterations, out.kappa, finest.block.global_slices, finest.owned(out.state.state.vertices),
                          potential, timings)
    finally:
        for lvl, _ in levels:
            lvl.destroy()
