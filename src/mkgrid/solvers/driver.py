"""The public entry point :func:`solve`: validation, nesting, timing and the result."""

from __future__ import annotations

import contextlib
import functools
import logging
import resource
import time
import warnings
from dataclasses import replace

import numpy as np

from .._optional import available
from ..density import Density, as_density, sample_ndim
from ..diagnostics import cell_mass_error, diagnose
from ..errors import InputError, UnderResolvedWarning
from ..grid import Grid, as_box, refine_cubic
from ..linalg import make_linear_solver, preload
from ..stencils import monotone_violations
from .continuation import continuation
from .estimate import estimate_error
from .newton import policy_iteration
from .options import NewtonOptions, default_tol, make_options
from .problem import Problem, Timer
from .result import MASS_UNRESOLVED, UNDER_RESOLVED, GridResult
from .status import Status
from .thesis import thesis_algorithm

__all__ = ["solve"]

log = logging.getLogger(__name__)


def _solve_level(grid: Grid, density: Density, opts, v0: np.ndarray, timer: Timer, solver=None):
    """Newton from ``v0`` on one grid; where it fails, continuation in the density from the identity.

    ``solver`` (a linear solver for ``grid``) is reused when given: its
    multigrid hierarchy survives from one call to the next.
    """
    problem = Problem(grid, density, timer, average=opts.average_density)
    solver = solver if solver is not None else linear_solver(opts.linear_solver, grid)
    out = policy_iteration(problem, opts, v0, solver)
    if out.converged or out.status is Status.MAX_ITERATIONS or not opts.continuation:
        return out, solver
    log.info("cells %s: %s from the initial guess (%s); continuing in the density", grid.cells, out.status,
             out.message)
    first = f"{out.status} from the initial guess"
    cont, path = continuation(grid, density, opts, solver, timer)
    cont.continuation_steps = len(path)
    cont.message = f"{cont.message}; Newton alone: {first}"
    cont.history = out.history + cont.history
    return cont, solver


#: under ``linear_solver="auto"``, 2-D grids of at most this many vertices are solved by LU (its factorisation
#: reused between Newton steps, :func:`~mkgrid.solvers.newton._null_space_step`), compiled as a band
#: (:mod:`mkgrid._bandlu`).  Measured on Example 1's pinned Newton matrices (CPU time, one thread): 17^2 vertices
#: take 0.06 ms to factor (SuperLU 1.0) and 0.02 ms a solve of both right-hand sides; 33^2 0.53 ms (SuperLU 4.5)
#: and 0.09 ms, against a V-cycle's 0.11 ms set-up and 0.56 ms for BiCGSTAB to 1e-3 a step; 65^2 6.9 ms, where
#: multigrid's 2.3 ms a step wins.  Whole solves (Examples 1-3, side by side): 32^2 17.4-25.0 -> 13.5-21.0 ms
DIRECT_MAX_VERTICES = 33**2
#: ... and this many where numba is missing (SuperLU: its factorisation costs 4.5 ms at 33^2)
DIRECT_MAX_VERTICES_SUPERLU = 17**2


def linear_solver(name: str, grid: Grid):
    """The linear solver of a level: :func:`~mkgrid.linalg.make_linear_solver`, but LU on small 2-D grids
    under ``"auto"`` (:data:`DIRECT_MAX_VERTICES`)."""
    limit = DIRECT_MAX_VERTICES if available("numba") else DIRECT_MAX_VERTICES_SUPERLU
    if name == "auto" and grid.dim == 2 and grid.size <= limit:
        name = "direct"
    return make_linear_solver(name, grid)


#: the level N/2 that gives the error estimate is solved to this multiple of its default tolerance: measured,
#: the estimate is unchanged to 3 digits against the default tolerance (BFO map, N = 32, 128), at 100x it moves 7 %
ESTIMATE_TOL_FACTOR = 10.0


def _estimate_tol(grid: Grid) -> float:
    return ESTIMATE_TOL_FACTOR * default_tol(max(grid.cells))


#: in 2-D the levels below N/2 are kept only while they have at least this many cells per axis: on small
#: grids a level's cost is its fixed cost per Newton step, and starting N/2 (solved for the error estimate
#: anyway) from fewer levels costs fewer steps altogether (measured, Examples 1-3: 32^2 20-28 ms with the levels
#: 16, 32 against 22-36 ms with 8, 16, 32; 64^2 24-31 ms with 32, 64 against 36-49 ms with 8 ... 64)
NESTED_MIN_CELLS = 32


def _levels(grid: Grid) -> list[Grid]:
    """The grids of a nested solve, coarsest first: every :meth:`~mkgrid.grid.Grid.coarsened` level in 3-D; in
    2-D the next coarser one (N/2) and those below it with at least :data:`NESTED_MIN_CELLS` cells per axis."""
    grids = [grid]
    while (coarser := grids[-1].coarsened()) is not None:
        if grid.dim == 2 and len(grids) >= 2 and min(coarser.cells) < NESTED_MIN_CELLS:
            break
        grids.append(coarser)
    return grids[::-1]


def _nested_solve(grid: Grid, density: Density, opts, timer: Timer, coarse_history: list, v0=None):
    """Coarse-to-fine Newton: every level starts from the cubic interpolation of the next coarser solution.

    The levels are those of :func:`_levels`.  The level below the finest is
    solved to :data:`ESTIMATE_TOL_FACTOR` times the default tolerance of its
    size (it gives the error estimate, :func:`_estimate`), the others to
    ``coarse_tol``.  A level that fails gives the next one no guess (it
    starts from the identity).

    Returns
    -------
    outcome, solver, levels : the finest level's outcome and linear solver, and
    ``(grid, outcome)`` for every level, coarsest first.
    """
    grids = _levels(grid) if v0 is None and opts.nested else [grid]
    levels = []
    v = np.zeros(grids[0].shape) if v0 is None else v0
    for i, g in enumerate(grids):
        below = len(grids) - 1 - i
        # the level N/2 to its own tolerance whatever the finest's: it gives the error estimate (with the finest's
        # tol = 1 both levels stopped at the identity, and the estimate was 0 for a grid a third of a cell off)
        tol = opts.tol if below == 0 else (_estimate_tol(g) if below == 1 else max(opts.tol, opts.coarse_tol))
        v, (out, solver) = None, _solve_level(g, density, replace(opts, tol=tol), v, timer)
        # a finished level keeps only what the error estimate and follow read (v and the vertices), and its linear
        # solver lets go of its hierarchy: no level's data outlives it (issue 12; docs/method.md, "Memory")
        _release(solver)
        levels.append((g, out))
        if below:
            coarse_history.extend(out.history)
            out.state = replace(out.state, field=None, rho=None, dual=None)
            halved = tuple(k for k, (c, f) in enumerate(zip(g.cells, grids[i + 1].cells)) if f != c)
            v = refine_cubic(out.state.v, axes=halved) if out.converged else np.zeros(grids[i + 1].shape)
    return out, solver, levels


def _release(solver) -> None:
    """Let ``solver`` drop its preconditioner's memory (a multigrid hierarchy); its name and statistics stay."""
    release = getattr(solver, "release", None)
    if release is not None:
        release()


def _run(grid: Grid, density: Density, method: str, opts, timer: Timer, coarse_history: list,
         v0: np.ndarray | None = None):
    if method == "thesis":
        # Algorithm 1 keeps the thesis's point value of the density
        problem = Problem(grid, density, timer, average=False)
        solver = make_linear_solver(opts.linear_solver, grid)
        return thesis_algorithm(problem, opts, np.zeros(grid.shape) if v0 is None else v0, solver), solver, []
    return _nested_solve(grid, density, opts, timer, coarse_history, v0)


def _estimate(grid: Grid, density: Density, opts, timer: Timer, levels: list, finest: np.ndarray):
    """The error estimate from the level N/2 (:mod:`~mkgrid.solvers.estimate`), solved for it if the solve left none.

    Every axis is halved (``N_k // 2``); where that grid's solve fails (a
    problem too coarse for it), or an axis would have fewer than 2 cells,
    ``N_k // 2 + 1`` is tried; ``None`` if neither converges or exists (an
    axis of 2 cells: the smallest coarser grid has 2 cells per axis).
    """
    solved = {g.cells: out for g, out in levels if out.converged}
    # for Algorithm 1, the same (point-value) discretisation solved by Newton
    newton = opts if isinstance(opts, NewtonOptions) else NewtonOptions(average_density=False,
                                                                        linear_solver=opts.linear_solver)
    for extra in (0, 1):
        cells = tuple(c // 2 + extra for c in grid.cells)
        if min(cells) < 2 or any(m >= c for m, c in zip(cells, grid.cells)):
            continue
        coarse = grid.with_cells(cells)
        if cells not in solved:
            out, _, _ = _nested_solve(coarse, density, replace(newton, tol=_estimate_tol(coarse)), timer, [])
            if not out.converged:
                continue
            solved[cells] = out
        return estimate_error(finest, solved[cells].state.vertices, grid, coarse)
    return None


#: a Newton/policy solve to a tol above this multiple of the default tolerance has its iteration error estimated too
#: (:func:`_with_iteration_error`); below it, the iteration error is far under the discretisation error
LOOSE_TOL_FACTOR = 10.0


def _with_iteration_error(estimate, grid: Grid, density: Density, opts, out, timer: Timer):
    r"""``estimate`` with the iteration error of a solve stopped at a loose ``tol`` added: the largest vertex move of
    one more Newton step.

    Why: the estimate compares the grid with the solution on N/2 cells, so it sees the discretisation error only.
    At the default tolerance the iteration error is far smaller; at a tol the user chose loose it is not (``tol=1``
    at 16^2 stopped at the interpolated coarse solution, whose estimate was 0 for a grid a third of a cell off).
    The step is taken only above :data:`LOOSE_TOL_FACTOR` times the default tolerance: one assembly and linear
    solve, where the user asked for a cheap solve.
    """
    if estimate is None or not isinstance(opts, NewtonOptions) or \
            opts.tol <= LOOSE_TOL_FACTOR * default_tol(max(grid.cells)):
        return estimate
    from ..stencils import gradient
    from .newton import SerialLevel

    problem = Problem(grid, density, timer, average=opts.average_density)
    level = SerialLevel(problem, linear_solver(opts.linear_solver, grid))
    # the finest level's last state, evaluated by the solve (a level below the finest keeps only v)
    st = out.state if out.state.field is not None else problem.evaluate(out.state.v)
    try:
        dv, _ = level.step(st, opts, (out.kappa - st.value).reshape(-1), 1e-6)
    except ArithmeticError as exc:  # a linear solver failure, a non-finite iterate: the estimate is then not known
        log.info("the iteration error of tol=%g could not be estimated (%s)", opts.tol, exc)
        return None
    if not np.all(np.isfinite(dv)):
        return None
    moved = np.abs(gradient(dv.reshape(grid.shape), grid.spacing)).reshape(-1, grid.dim).max(axis=0)
    if not np.all(np.isfinite(moved)):
        return None
    axes = tuple(float(e + m) for e, m in zip(estimate.axis_errors, moved)) if estimate.axis_errors else ()
    return replace(estimate, error=estimate.error + float(moved.max()), axis_errors=axes)


def _usable(out, st, diagnostics) -> tuple[Status, str]:
    """The final status: an iteration that met its tolerance converged only if the grid is usable."""
    status = Status(out.status)
    if status is not Status.CONVERGED:
        return status, out.message
    if not (np.all(np.isfinite(st.vertices)) and np.all(np.isfinite(st.value))):
        return Status.DIVERGED, f"{out.message}, but the grid has non-finite vertices"
    if diagnostics.tangled_cells:
        outside = diagnostics.outside_vertices
        also = f" and {outside} vertices lie outside the box" if outside else ""
        return Status.TANGLED, (f"{out.message}, but {diagnostics.tangled_cells} cells are tangled (smallest corner "
                                f"Jacobian {diagnostics.min_corner_jacobian:.3g}){also}: the grid is not usable; a "
                                f"smoother density or a larger n may help")
    if diagnostics.outside_vertices:
        return Status.LEFT_BOX, f"{out.message}, but {diagnostics.outside_vertices} vertices lie outside the box"
    return status, out.message


def _peak_memory_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _dimension(density, n, box) -> int:
    """The dimension a solve's arguments imply: the box's, ``n``'s, the example's or density's, else 2."""
    if box is not None:
        # validated here, so that a flat or string box is named as the box, not as a dimension of its length
        return len(as_box(box))
    if isinstance(n, np.ndarray) and n.ndim == 0:
        n = n.item()
    if not isinstance(n, (int, np.integer)) and hasattr(n, "__len__"):
        if len(n) not in (2, 3):
            raise InputError(f"n must be one integer or one per axis (2 or 3 of them), got n={n!r}")
        return len(n)
    if isinstance(density, (int, np.integer)) and not isinstance(density, bool):
        from ..examples import example

        return example(int(density)).dim
    if isinstance(density, Density):
        return density.dim
    ndim = sample_ndim(density)
    return ndim if ndim in (2, 3) else 2


def solve(density=1, *, n=80, dim: int | None = None, box=None, method: str = "newton",
          initial_potential: np.ndarray | None = None, backend: str = "serial", **options) -> GridResult:
    r"""Generate the optimal-transport grid that equidistributes ``density``.

    Solves :math:`\det D^2u\;\rho'(\nabla u) = 1` (2.5) with
    :math:`(\nabla u - x)\cdot n = 0` (2.7) on a box in its HJB form (2.12),
    discretised by (3.8)-(3.32) with the spacing of each axis (the map is
    optimal for the physical cost :math:`|x - x'|^2`).

    Parameters
    ----------
    density : int, str, callable, ndarray or Density
        A thesis example number (1-6), an expression in ``x, y[, z]`` (see
        :mod:`mkgrid.expression`), a vectorised callable ``rho'(x, y[, z])``,
        samples at the vertices of a uniform grid over the box
        (:func:`mkgrid.sources.from_array`), or a
        :class:`~mkgrid.density.Density`.  It is scaled to mean one over the box.
    n : int or sequence of int
        Cells per axis (each ``>= 2``); a single ``n`` means ``n`` cells along
        the box's shortest side and square cells.
    dim : int, optional
        2 or 3; defaults to the box's, ``n``'s, the example's or the density's
        dimension, else 2.
    box : sequence of (low, high), optional
        The physical box, e.g. ``((0, 4), (0, 1))``; default the density's own
        box (sampled data), else the unit square or cube.
    method : str
        ``"newton"`` (default), ``"policy"`` or ``"thesis"``.
    initial_potential : ndarray, shape ``(n+1,)*dim``, optional
        Start from this potential :math:`u` (for instance ``potential`` of a
        saved ``grid.npz``, to resume or to follow a slowly changing density)
        instead of :math:`\tfrac12|x|^2` and the coarse-to-fine start.
    **options
        Keyword options of the method (:class:`NewtonOptions`,
        :class:`ThesisOptions`).  With ``method="thesis"`` and an example
        number, the example's :math:`\lambda` parameters
        (``Example.thesis_options``) are the defaults.
    backend : str
        ``"serial"`` (default) or ``"petsc"``: the distributed solve on
        PETSc and MPI, run under ``mpiexec -n P`` (:mod:`mkgrid.distributed`,
        ``docs/scaling.md``; needs ``pip install 'mkgrid[mpi]'``); rank 0
        gets the GridResult, the other ranks a
        :class:`~mkgrid.distributed.solve.RankResult` with the same status.

    Returns
    -------
    GridResult
    """
    from ..distributed import check_backend

    if check_backend(backend) == "petsc":
        from ..distributed import distributed_solve

        return distributed_solve(density, n=n, dim=dim, box=box, method=method,
                                 initial_potential=initial_potential, **options)
    grid, opts = _setup(density, n, dim, box, method, options)
    v0 = _initial_guess(grid, initial_potential)
    dens = _bind(density, grid)
    t_start = _startup()
    unit, t_norm = _normalised(dens)
    timer = Timer()
    coarse_history: list = []
    t0 = time.perf_counter()
    with _threads(grid):
        out, solver, levels = _run(grid, unit, method, opts, timer, coarse_history, v0=v0)
        # an estimate of the discretisation error only means something for a solved discrete system
        estimate = _estimate(grid, unit, opts, timer, levels, out.state.vertices) if out.converged else None
        estimate = _with_iteration_error(estimate, grid, unit, opts, out, timer)
    wall = time.perf_counter() - t0
    timings = {"normalisation": t_norm, "startup": t_start, "wall_time": wall}
    return _result(grid, method, opts, unit, out, solver, coarse_history, estimate, timer, timings,
                   continuation_steps=sum(o.continuation_steps for _, o in levels), stacklevel=3)


def _initial_guess(grid: Grid, initial_potential) -> np.ndarray | None:
    """The start :math:`v_0 = u_0 - \tfrac12|x|^2` from a given potential :math:`u_0` (checked), else ``None``."""
    if initial_potential is None:
        return None
    if np.iscomplexobj(initial_potential):  # NumPy would drop the imaginary part with only a ComplexWarning
        raise InputError(f"initial_potential must be real, got complex values (dtype "
                         f"{np.asarray(initial_potential).dtype})")
    try:
        u0 = np.asarray(initial_potential, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"initial_potential must be an array of real numbers shaped {grid.shape} "
                         f"({type(exc).__name__}: {' '.join(str(exc).split())[:100]})") from None
    if u0.shape != grid.shape:
        raise InputError(f"initial_potential has shape {u0.shape}, expected {grid.shape} for cells "
                         f"{grid.cells}, dim={grid.dim}")
    if not np.all(np.isfinite(u0)):
        raise InputError("initial_potential contains non-finite values")
    return u0 - grid.quadratic()


def _setup(density, n, dim, box, method, options) -> tuple[Grid, object]:
    """The grid (memory checked before anything is allocated) and the validated options of a solve."""
    if dim is None:
        dim = _dimension(density, n, box)
    if box is None and isinstance(density, Density) and density.box is not None:
        box = density.box
    grid = Grid(n, dim, box)
    from ..resources import check_memory  # before anything is allocated (Grid is lazy)

    check_memory(grid.cells, grid.dim)
    if method == "thesis" and isinstance(density, (int, np.integer)) and not isinstance(density, bool):
        from ..examples import example  # the example's lambda parameters (Tables 4.1-4.6) unless overridden

        options = {**example(int(density)).thesis_options, **options}
    return grid, make_options(method, options, max(grid.cells))


def _bind(density, grid: Grid) -> Density:
    """The density on the grid's box, checked on a lattice finer than the grid."""
    dens = as_density(density, grid.dim, grid.box)
    # a sample finer than the grid: vertices, cell centres, edge and face midpoints
    dens.validate_lattice(grid.cells)
    return dens


def _normalised(dens: Density) -> tuple[Density, float]:
    """The density scaled to mean one over its box, and the seconds the mass took."""
    t0 = time.perf_counter()
    unit = dens.normalized()
    return unit, time.perf_counter() - t0


def _threads(grid: Grid):
    """One thread for numba's parallel kernels on small grids (:func:`mkgrid._evaluate.single_threaded`)."""
    if not available("numba"):
        return contextlib.nullcontext()
    from .._evaluate import single_threaded

    return single_threaded(grid.size)


def _startup() -> float:
    """Import PyAMG and load the compiled kernels (start-up, not solve time); the seconds it took.

    Each module's kernels are loaded once per process (compiled once per machine, numba's cache)."""
    t0 = time.perf_counter()
    preload()
    if available("numba") and not _WARMING:
        _warm_up_kernels()
    return time.perf_counter() - t0


#: set while :func:`_warm_up_solves` runs its solves (whose own start-up must not warm up again)
_WARMING = False


@functools.cache
def _warm_up_kernels() -> None:
    from .. import _assembly, _bandlu, _cellkernels, _compile, _evaluate, _kernels, _vcycle

    # the first run on a machine: the cold modules are compiled in child processes on all cores, then loaded here
    _compile.compile_cold()
    for module in (_kernels, _vcycle, _evaluate, _assembly, _cellkernels, _bandlu):
        module.warm_up()
    _warm_up_solves()


def _warm_up_solves() -> None:
    """Tiny solves through the real paths, so that no kernel is loaded inside a timed solve.

    Why: numba compiles a kernel apart for every combination of argument types and flags, and the solves pass
    read-only arrays (the grid's spacing, cached per-grid tables, the pattern's int32 indices) that the modules'
    own warm-ups on made-up inputs did not all foresee (measured: six kernels were still loaded inside the first
    timed solve of a process, 0.10 s instead of 0.019 s for Example 1 at 40^2).  The densities: a smooth bump
    and a jump (the screened averaging and an exact Newton matrix unlike the monotone one), 2-D on the band LU
    and on multigrid, 3-D on multigrid.
    """
    global _WARMING

    def bump(*x):
        return 1.0 + 4.0 * np.exp(-sum((c - 0.4) ** 2 for c in x) / 0.05)

    def step(*x):
        return 1.0 + (x[0] > 0.55)

    runs = [(2, 8, "auto"), (2, 8, "multigrid"), (3, 4, "auto")]
    package_log = logging.getLogger("mkgrid")
    level, _WARMING = package_log.level, True
    package_log.setLevel(logging.CRITICAL)  # their statuses are nobody's business
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for d, n, linear in runs:
                # the jump's mass is known (1 + 0.45): no adaptive quadrature of a discontinuity
                for density in (bump, Density(step, d, known_mass=1.45)):
                    t = time.perf_counter()
                    solve(density, n=n, dim=d, linear_solver=linear)
                    log.debug("warm-up solve %s %d^%d %s: %.3f s", linear, n, d, density, time.perf_counter() - t)
    finally:
        _WARMING = False
        package_log.setLevel(level)


def _result(grid: Grid, method: str, opts, unit: Density, out, solver, coarse_history: list, estimate, timer: Timer,
            timings: dict, *, continuation_steps: int, stacklevel: int = 2) -> GridResult:
    """The result object of a finished solve: diagnostics, the final status, timings and the warnings."""
    st = out.state
    v = st.v - float(np.sum(st.v * grid.trapezoid_weights()))
    diagnostics, J, target = diagnose(st.vertices, grid.points, unit, grid)
    status, message = _usable(out, st, diagnostics)
    if status is not Status.CONVERGED:
        log.warning("%s: %s", status.value, message)
    quality = _quality(st.vertices)
    mass_error = None
    if status is Status.CONVERGED:
        # a solved, usable grid: its cells tile the box, so their quadrature of the unit-mean density should give
        # its volume (an unsolved grid does not equidistribute the density: its quadrature would say nothing)
        mass_error = cell_mass_error(st.vertices, unit, grid.volume)
    timings = {"controls": timer.controls, "assembly": timer.assembly, "setup": timer.setup,
               "solve": timer.solve, **timings}
    result = GridResult(
        grid=grid, method=method, options=opts, density=unit,
        vertices=st.vertices, potential=grid.quadratic() + v, controls=st.field.controls, value=st.value,
        kappa=out.kappa, converged=status is Status.CONVERGED, status=status, message=message,
        iterations=out.iterations, function_evaluations=out.fevals, history=out.history,
        coarse_history=coarse_history, diagnostics=diagnostics, jacobian=J, target_jacobian=target,
        nonmonotone_points=_nonmonotone_points(st.field.controls, grid),
        constrained_points=int(st.field.constrained.sum()),
        mass_scale=unit.scale, mass_error_estimate=unit.mass().relative_error_estimate,
        timings=timings, linear_solver=solver.name, linear_iterations=solver.stats.iterations,
        peak_memory_mib=_peak_memory_mib(), estimate=estimate, continuation_steps=continuation_steps,
        quality=quality, cell_mass_error=mass_error,
    )
    if result.under_resolved:
        cells = None if estimate is None else estimate.in_cells(grid.spacing)
        by_estimate = cells is not None and cells > UNDER_RESOLVED
        if mass_error is not None and abs(mass_error) > MASS_UNRESOLVED:
            what = (f"the cells' Gauss quadrature of the density is off by {abs(mass_error):.2g} of its mass (features "
                    f"narrower than the cells)")
            if by_estimate:
                what += (f", and the estimated vertex error {estimate.error:.2g} is "
                         f"{cells:.2g} of a cell")
            elif estimate is not None:
                what += (f"; the estimated vertex error, {estimate.error:.2g}, cannot see them (the grid of half the "
                         f"cells misses them too)")
        elif estimate is not None:
            what = f"the estimated vertex error {estimate.error:.2g} is {cells:.2g} of a cell"
        elif min(grid.cells) < 3:
            what = (f"an axis of {min(grid.cells)} cells cannot be halved for the error estimate, so the grid's "
                    f"error is not known (flagged under-resolved)")
        else:
            what = (f"no grid of about half the cells {tuple(c // 2 for c in grid.cells)} could be solved for an "
                    f"error estimate")
        lead = "the grid does not resolve the density: " if estimate is not None or min(grid.cells) >= 3 else ""
        warnings.warn(f"{lead}{what}; use a larger n or smooth the density", UnderResolvedWarning,
                      stacklevel=stacklevel)
    if quality is not None and not diagnostics.tangled_cells:  # a tangled grid has its own status
        from ..quality import warn_if_poor

        warn_if_poor(quality, stacklevel=stacklevel + 1)  # one frame deeper than the warning above
    return result


def _nonmonotone_points(controls: np.ndarray, grid: Grid) -> int:
    """How many vertices' selected stencils are not monotone (:func:`~mkgrid.stencils.monotone_violations`;
    compiled, one pass, where numba is installed)."""
    if not available("numba"):
        return int(monotone_violations(controls, h=grid.spacing).sum())
    from .._cellkernels import count_nonmonotone
    from .problem import _grid_constants  # the axis scales of monotone_violations, cached per grid

    c = _grid_constants(grid)
    d = grid.dim
    return int(count_nonmonotone(np.ascontiguousarray(controls, dtype=float).reshape(-1, d, d), c.scale2,
                                 c.scaled, 1e-10))


def _quality(vertices: np.ndarray):
    """Shape quality of the cells (:func:`mkgrid.quality.grid_quality`); ``None`` for a non-finite grid."""
    if not np.all(np.isfinite(vertices)):
        return None
    from ..quality import grid_quality

    return grid_quality(vertices)
