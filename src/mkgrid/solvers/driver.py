"""The public entry point :func:`solve`: validation, nesting, timing and the result."""

from __future__ import annotations

import logging
import resource
import time
from dataclasses import replace

import numpy as np

from .._optional import available
from ..density import Density, as_density
from ..diagnostics import diagnose
from ..errors import InputError
from ..grid import Grid, refine_cubic
from ..linalg import make_linear_solver, preload
from ..stencils import monotone_violations
from .newton import policy_iteration
from .options import make_options
from .problem import Problem, Timer
from .result import GridResult
from .status import Status
from .thesis import thesis_algorithm

__all__ = ["solve"]

log = logging.getLogger(__name__)


def _run(grid: Grid, density: Density, method: str, opts, timer: Timer, coarse_history: list, level: int = 0,
         v0: np.ndarray | None = None):
    problem = Problem(grid, density, timer)
    backend = make_linear_solver(opts.linear_solver, grid.n, grid.dim)
    if method == "thesis":
        return thesis_algorithm(problem, opts, np.zeros(grid.shape) if v0 is None else v0, backend), backend
    if v0 is not None:
        return policy_iteration(problem, opts, v0, backend), backend
    v0 = np.zeros(grid.shape)
    if opts.nested:
        coarse = grid.coarsened()
        if coarse is not None:
            out, _ = _run(coarse, density, method, opts, timer, coarse_history, level + 1)
            coarse_history.extend(out.history)
            v0 = refine_cubic(out.state.v)
    if level:
        opts = replace(opts, tol=max(opts.tol, opts.coarse_tol))
    return policy_iteration(problem, opts, v0, backend), backend


def _usable(out, st, diagnostics) -> tuple[Status, str]:
    """The final status: an iteration that met its tolerance converged only if the grid is usable."""
    status = Status(out.status)
    if status is not Status.CONVERGED:
        return status, out.message
    if not (np.all(np.isfinite(st.vertices)) and np.all(np.isfinite(st.value))):
        return Status.DIVERGED, f"{out.message}, but the grid has non-finite vertices"
    if diagnostics.tangled_cells:
        return Status.TANGLED, (f"{out.message}, but {diagnostics.tangled_cells} cells are tangled (smallest corner "
                                f"Jacobian {diagnostics.min_corner_jacobian:.3g}): the grid is not usable")
    if diagnostics.outside_vertices:
        return Status.LEFT_BOX, f"{out.message}, but {diagnostics.outside_vertices} vertices lie outside the box"
    return status, out.message


def _peak_memory_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def solve(density=1, *, n: int = 80, dim: int | None = None, method: str = "newton",
          initial_potential: np.ndarray | None = None, **options) -> GridResult:
    r"""Generate the optimal-transport grid that equidistributes ``density``.

    Solves :math:`\det D^2u\;\rho'(\nabla u) = 1` (2.5) with
    :math:`(\nabla u - x)\cdot n = 0` (2.7) on :math:`[0,1]^d` in its HJB form
    (2.12), discretised by (3.8)-(3.32).

    Parameters
    ----------
    density : int, str, callable or Density
        A thesis example number (1-6), an expression in ``x, y[, z]`` (see
        :mod:`mkgrid.expression`), a vectorised callable ``rho'(x, y[, z])``,
        or a :class:`~mkgrid.density.Density`.  It is scaled to unit mass.
    n : int
        Cells per side (``n >= 2``).
    dim : int, optional
        2 or 3; defaults to the example's dimension, else 2.
    method : str
        ``"newton"`` (default), ``"policy"`` or ``"thesis"``.
    initial_potential : ndarray, shape ``(n+1,)*dim``, optional
        Start from this potential :math:`u` (for instance ``potential`` of a
        saved ``grid.npz``, to resume or to follow a slowly changing density)
        instead of :math:`\tfrac12|x|^2` and the coarse-to-fine start.
    **options
        Keyword options of the method (:class:`NewtonOptions`,
        :class:`ThesisOptions`).

    Returns
    -------
    GridResult
    """
    if dim is None:
        if isinstance(density, (int, np.integer)) and not isinstance(density, bool):
            from ..examples import example

            dim = example(int(density)).dim
        elif isinstance(density, Density):
            dim = density.dim
        else:
            dim = 2
    grid = Grid(n, dim)
    opts = make_options(method, options, grid.n)
    v0 = None
    if initial_potential is not None:
        u0 = np.asarray(initial_potential, dtype=float)
        if u0.shape != grid.shape:
            raise InputError(f"initial_potential has shape {u0.shape}, expected {grid.shape} for n={grid.n}, "
                             f"dim={grid.dim}")
        if not np.all(np.isfinite(u0)):
            raise InputError("initial_potential contains non-finite values")
        v0 = u0 - grid.quadratic()
    dens = as_density(density, dim)
    dens.validate_on(grid.points, " (a grid vertex)")
    dens.validate_on(grid.cell_centres, " (a cell centre)")
    t0 = time.perf_counter()
    # start-up, not solve: import PyAMG and load the compiled kernels before the clock starts
    preload()
    if available("numba"):
        from .._kernels import warm_up

        warm_up()
    t_start = time.perf_counter() - t0
    t0 = time.perf_counter()
    unit = dens.normalized()
    t_norm = time.perf_counter() - t0
    timer = Timer()
    coarse_history: list = []
    t0 = time.perf_counter()
    out, backend = _run(grid, unit, method, opts, timer, coarse_history, v0=v0)
    wall = time.perf_counter() - t0
    st = out.state
    v = st.v - float(np.sum(st.v * grid.trapezoid_weights()))
    diagnostics, J, target = diagnose(st.vertices, grid.points, unit)
    status, message = _usable(out, st, diagnostics)
    if status is not Status.CONVERGED:
        log.warning("%s: %s", status.value, message)
    timings = {"controls": timer.controls, "assembly": timer.assembly, "setup": timer.setup,
               "solve": timer.solve, "normalisation": t_norm, "startup": t_start, "wall_time": wall}
    return GridResult(
        n=grid.n, dim=dim, method=method, options=opts, density=unit,
        vertices=st.vertices, potential=grid.quadratic() + v, controls=st.field.controls, value=st.value,
        kappa=out.kappa, converged=status is Status.CONVERGED, status=status, message=message,
        iterations=out.iterations, function_evaluations=out.fevals, history=out.history,
        coarse_history=coarse_history, diagnostics=diagnostics, jacobian=J, target_jacobian=target,
        nonmonotone_points=int(monotone_violations(st.field.controls).sum()),
        constrained_points=int(st.field.constrained.sum()),
        mass_scale=unit.scale, mass_error_estimate=unit.mass().relative_error_estimate,
        timings=timings, linear_solver=backend.name, linear_iterations=backend.stats.iterations,
        peak_memory_mib=_peak_memory_mib(),
    )
