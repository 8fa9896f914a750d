r"""Grids that follow a changing density: one solve per frame, each warm-started from the last.

:func:`follow` takes an iterable of densities (anything :func:`~mkgrid.solve`
accepts: expressions, callables, arrays, :class:`~mkgrid.density.Density`
objects) and yields one :class:`~mkgrid.solvers.result.GridResult` per
density, in order, lazily (a generator: frame ``k + 1`` is not read before
frame ``k``'s result is taken).

What is reused from frame to frame
----------------------------------
Everything that does not depend on the density: the grid, the validated
options, the stencil pattern (cached per grid), the start-up (PyAMG import,
compiled kernels: once), and the linear solvers of the fine grid and of the
grid of half the cells that gives the error estimate, whose multigrid
V-cycles are kept while they still precondition well (rebuilt when a solve
needs more than twice the iterations of the first after the last rebuild,
:class:`~mkgrid.linalg.MultigridSolver`).

The initial guess
-----------------
Frame 0 is solved as :func:`~mkgrid.solve` would (coarse to fine from the
identity).  From frame 1 on, the grid of half the cells (the error
estimate's) is solved first, from the linear extrapolation
:math:`c_k = 2c_{k-1} - c_{k-2}` of its last two solutions (frame 1: the last
one; :math:`v = u - \tfrac12|x|^2`), and the fine grid then starts from its
own extrapolation :math:`2v_{k-1} - v_{k-2}` plus the cubic interpolation of
the change the coarse solve made to its guess, :math:`I(c_k^* - c_k)`: a
two-grid correction, which removes the smooth part of the extrapolation's
error (measured on frame 4 of the moving bump of ``benchmarks/follow.py`` at 64²: the
vertex error of the guess 3.4e-4 -> 8e-6, the first residual 4.8e-2 ->
1.4e-2, after one Newton step 1.9e-3 -> 1.6e-4; 11 of 49 frames then
converge in one fine step instead of none).  If Newton's method fails from
it, the plain extrapolation and then the last solution are tried, and if
those fail too the frame is solved cold, as frame 0.  A frame whose final
status is not ``converged`` is yielded as it is (its ``status`` says why);
the next frame does not start from it but from the last converged frames.
The small levels are solved with the band LU of :mod:`mkgrid._bandlu`
(:func:`~mkgrid.solvers.driver.linear_solver`), as in :func:`~mkgrid.solve`.

The frames' masses are computed each time (the density changes); a
:class:`~mkgrid.density.Density` built from samples carries its exact mass,
so no quadrature runs for it.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from dataclasses import replace

import numpy as np

from ..density import Density, _short
from ..errors import InputError
from ..grid import Grid, refine_cubic
from .driver import (
    _bind,
    _dimension,
    _estimate_tol,
    _nested_solve,
    _normalised,
    _result,
    _setup,
    _solve_level,
    _startup,
    _threads,
    _with_iteration_error,
    linear_solver,
)
from .estimate import estimate_error
from .options import make_options
from .problem import Timer
from .result import GridResult

__all__ = ["follow"]


def _guess(previous: list[np.ndarray], extrapolate: bool) -> list[np.ndarray]:
    """Initial guesses in the order they are tried: the extrapolation of the last two, then the last."""
    if not previous:
        return []
    if extrapolate and len(previous) >= 2:
        return [2.0 * previous[-1] - previous[-2], previous[-1]]
    return [previous[-1]]


def _corrected(guess: np.ndarray, coarse_guess: np.ndarray, coarse_solution: np.ndarray, axes) -> np.ndarray:
    r"""The two-grid correction of a fine guess: ``guess`` plus the cubic interpolation of what the coarse
    solve changed in its own guess (made the same way), :math:`v + I(c^* - c)`."""
    return guess + refine_cubic(coarse_solution - coarse_guess, axes=axes)


def follow(densities: Iterable, *, n=80, dim: int | None = None, box=None, method: str = "newton",
           extrapolate: bool = True, **options) -> Iterator[GridResult]:
    r"""Solve for each density in turn, each solve warm-started from the previous ones (module notes).

    Parameters
    ----------
    densities : iterable
        The frames: anything :func:`~mkgrid.solve` accepts as ``density``, all
        of one dimension and (for sampled data) on one box.
    n, dim, box
        As for :func:`~mkgrid.solve`, fixed for all frames.
    method : {"newton", "policy"}
        Algorithm 1 (``"thesis"``) has no warm start and is refused.
    extrapolate : bool
        Start frame ``k`` from :math:`2v_{k-1} - v_{k-2}` (default) rather than
        from :math:`v_{k-1}`.
    **options
        Options of the method (:class:`~mkgrid.solvers.options.NewtonOptions`).

    Yields
    ------
    GridResult
        One per density.  ``timings["fine_iterations"]`` is the time of the
        Newton iterations on the fine grid, ``timings["wall_time"]`` the whole
        frame (estimate included), ``timings["normalisation"]`` the mass.

    Raises
    ------
    InputError
        For a bad density (naming the frame), ``method="thesis"``, or a frame
        of another dimension or box than the first.
    """
    if method not in ("newton", "policy"):
        raise InputError(f"follow supports method 'newton' or 'policy', got {method!r} (Algorithm 1 has no warm "
                         f"start)")
    if isinstance(densities, (str, bytes, Density)) or not isinstance(densities, Iterable):
        what = "one expression string" if isinstance(densities, (str, bytes)) else _short(densities)
        raise InputError(f"densities must be an iterable of densities, one per frame, got {what}; for one "
                         f"density use solve, or pass a list")
    if not isinstance(extrapolate, (bool, np.bool_)):
        raise InputError(f"extrapolate must be True or False, got {extrapolate!r}")
    # the arguments checked now, not at the first frame (a generator runs nothing before it is iterated): the
    # dimension the first frame may still decide only changes the memory check, which runs with the first frame
    Grid(n, _dimension(None, n, box) if dim is None else dim, box)
    make_options(method, options)
    return _frames(iter(densities), n=n, dim=dim, box=box, method=method, extrapolate=bool(extrapolate),
                   options=options)


def _frames(frames: Iterator, *, n, dim, box, method: str, extrapolate: bool, options: dict) -> Iterator[GridResult]:
    """The generator of :func:`follow`, its arguments checked."""
    try:
        first = next(frames)
    except StopIteration:
        return
    grid, opts = _setup(first, n, dim, box, method, options)
    t_start = _startup()
    fine_solver = linear_solver(opts.linear_solver, grid)
    cells = tuple(c // 2 for c in grid.cells)
    coarse = grid.with_cells(cells) if min(cells) >= 2 else None
    coarse_opts = replace(opts, tol=_estimate_tol(coarse)) if coarse is not None else None
    coarse_solver = linear_solver(opts.linear_solver, coarse) if coarse is not None else None
    # the fine grid refines the coarse one along these axes (all: the two-grid correction applies)
    halved = None
    if coarse is not None and all(f == 2 * c for f, c in zip(grid.cells, cells)):
        halved = tuple(range(grid.dim))
    fine_previous: list[tuple[int, np.ndarray]] = []  # (frame, potential) of the last converged frames
    coarse_previous: list[tuple[int, np.ndarray]] = []

    def frames_with_first():
        yield first
        yield from frames

    for index, density in enumerate(frames_with_first()):
        try:
            dens = _bind(density, grid)
        except InputError as exc:
            raise InputError(f"frame {index}: {exc}") from None
        unit, t_norm = _normalised(dens)
        # numba's parallel kernels on one thread for small grids, as in solve (not across the yield)
        with _threads(grid):
            timer = Timer()
            coarse_history: list = []
            t0 = time.perf_counter()
            # the estimate's grid first, from its own warm start: its change then corrects the fine guess
            coarse_out, used = None, None
            coarse_guesses = _guess([c for _, c in coarse_previous], extrapolate) if fine_previous else []
            for j, guess in enumerate(coarse_guesses):
                coarse_out, _ = _solve_level(coarse, unit, coarse_opts, guess, timer, solver=coarse_solver)
                if coarse_out.converged:
                    used = j
                    break
            fine_guesses = _guess([v for _, v in fine_previous], extrapolate)
            if used is not None and halved is not None and \
                    [k for k, _ in coarse_previous] == [k for k, _ in fine_previous]:
                # both grids' guesses made alike from the same frames: first the fine one plus the interpolated
                # change the coarse solve made to its guess, then the plain ones
                fine_guesses.insert(0, _corrected(fine_guesses[used], coarse_guesses[used], coarse_out.state.v,
                                                  halved))
            out, solver, levels, t_fine = None, fine_solver, [], 0.0
            for guess in fine_guesses:
                t1 = time.perf_counter()
                out, _ = _solve_level(grid, unit, opts, guess, timer, solver=fine_solver)
                t_fine += time.perf_counter() - t1
                levels = [(grid, out)]
                if out.converged:
                    break
            if out is None or not out.converged:
                t1 = time.perf_counter()
                out, solver, levels = _nested_solve(grid, unit, opts, timer, coarse_history)
                t_fine += time.perf_counter() - t1
            estimate = None
            if out.converged and coarse is not None:
                solved = {g.cells: o for g, o in levels if o.converged}
                if cells in solved:  # a cold solve's own level N/2
                    coarse_out = solved[cells]
                if coarse_out is None or not coarse_out.converged:
                    coarse_out, _, _ = _nested_solve(coarse, unit, coarse_opts, timer, [])
                if coarse_out.converged:
                    estimate = estimate_error(out.state.vertices, coarse_out.state.vertices, grid, coarse)
            estimate = _with_iteration_error(estimate, grid, unit, opts, out, timer)
            wall = time.perf_counter() - t0
            timings = {"normalisation": t_norm, "startup": t_start if index == 0 else 0.0, "wall_time": wall,
                       "fine_iterations": t_fine}
            result = _result(grid, method, opts, unit, out, solver, coarse_history, estimate, timer, timings,
                             continuation_steps=sum(o.continuation_steps for _, o in levels), stacklevel=3)
        if result.converged:
            fine_previous = (fine_previous + [(index, out.state.v)])[-2:]
        if coarse_out is not None and coarse_out.converged:
            coarse_previous = (coarse_previous + [(index, coarse_out.state.v)])[-2:]
        elif out.converged:  # the estimate's grid failed (else it was not reached): no warm start for it
            coarse_previous = []
        yield result
