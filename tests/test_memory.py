"""Issue 12: what a solve keeps alive, and its peak of arrays per vertex.

No timings here.  The properties: a finished level of a nested solve lets go of its linear solver's hierarchy and
of its state (but the potential and vertices the error estimate and ``follow`` read); a multigrid re-setup never
holds two hierarchies; the matrices of the compiled multigrid path are those of the CSR path, converted; and the
arrays traced at the peak of a 32^3 solve stay below a bound that the code before issue 12 exceeded.
"""

from __future__ import annotations

import gc
import tracemalloc
import weakref

import numpy as np
import pytest

import mkgrid
from mkgrid.grid import Grid
from mkgrid.linalg import MultigridSolver, coarsening_levels
from mkgrid.solvers import driver
from mkgrid.solvers.newton import policy_iteration
from mkgrid.solvers.options import NewtonOptions
from mkgrid.solvers.problem import Problem, Timer

pytest.importorskip("numba")


def _unit(grid, example=4):
    """The unit-mass density of a thesis example on ``grid``, as :func:`mkgrid.solve` prepares it."""
    return driver._normalised(driver._bind(example, grid))[0]


def test_finished_levels_release_their_hierarchy_and_state(monkeypatch):
    """While a level is solved, no coarser level's hierarchy or controls exist any more (weak references)."""
    seen, violations = [], []
    original = driver._solve_level

    def spy(grid, density, opts, v0, timer, solver=None):
        gc.collect()
        # the solver objects themselves may linger (released: a name and statistics); what they held may not
        violations.extend(name for name, ref in seen if ref() is not None and not name.startswith("solver"))
        out, solver = original(grid, density, opts, v0, timer, solver)
        seen.append((f"hierarchy of {grid.cells}", weakref.ref(solver._stencil) if solver._stencil else lambda: None))
        seen.append((f"solver of {grid.cells}", weakref.ref(solver)))
        if out.state.field is not None:
            seen.append((f"controls of {grid.cells}", weakref.ref(out.state.field)))
        return out, solver

    monkeypatch.setattr(driver, "_solve_level", spy)
    result = mkgrid.solve(4, n=32)
    assert result.converged
    assert len(seen) >= 6  # the levels 8, 16, 32 (at least)
    # only the finest level's controls may survive (the result holds its controls); no solver, no hierarchy
    assert violations == []
    gc.collect()
    alive = [name for name, ref in seen if ref() is not None]
    assert all(name.startswith("controls of (32") for name in alive), alive


def _step_matrices(n=16):
    grid = Grid(n, 3)
    unit = _unit(grid)
    problem = Problem(grid, unit, Timer(), average=True)
    return grid, problem


def test_a_multigrid_rebuild_drops_the_previous_hierarchy():
    """A re-setup (CSR) and a rebuild (stencil format) leave one hierarchy, never two."""
    grid, problem = _step_matrices()
    st = problem.evaluate(np.zeros(grid.shape))
    K, M = problem.newton_matrices(st, shift=1e-3)
    solver = MultigridSolver(grid.cells, grid.dim, tuple(grid.spacing), reuse=False)
    solver.setup(K, preconditioner=M)
    first = weakref.ref(solver._stencil)
    solver.setup(K, preconditioner=M)
    gc.collect()
    assert first() is None and solver._stencil is not None
    # the stencil format: the next matrix is written into the current hierarchy's own values
    buffer = solver.stencil_buffer
    Ks, Ms = problem.newton_stencils(st, buffer, shift=1e-3)
    solver.setup(Ks, preconditioner=Ms)
    hierarchy = weakref.ref(solver._stencil)
    values = solver._stencil._vals
    Ks2, Ms2 = problem.newton_stencils(st, buffer, shift=1e-3)
    assert (Ms2 if Ms2 is not None else Ks2).buffer is values  # in place: no second generation
    solver.setup(Ks2, preconditioner=Ms2)
    gc.collect()
    assert hierarchy() is solver._stencil  # coarse levels rebuilt in place (reuse=False), the same object
    solver.release()
    gc.collect()
    assert hierarchy() is None


@pytest.mark.parametrize("example", [4, 6])
def test_stencil_matrices_are_the_csr_matrices_converted(example):
    """The compiled path's K and M (stencil format) equal the CSR Newton matrices converted by the hierarchy."""
    from mkgrid import _vcycle

    grid = Grid(12, 3)
    unit = _unit(grid, example)
    problem = Problem(grid, unit, Timer(), average=True)
    rng = np.random.default_rng(3)
    v = 0.02 * rng.standard_normal(grid.shape) * np.prod([np.sin(np.pi * x) for x in np.meshgrid(
        *grid.coordinates, indexing="ij")], axis=0)
    st = problem.evaluate(v)
    K, M = problem.newton_matrices(st, shift=1e-3)
    Ks, Ms = problem.newton_stencils(st, lambda codes: np.empty(
        _vcycle.hierarchy_size(grid.cells, coarsening_levels(grid.cells, grid.spacing), codes)), shift=1e-3)
    assert (M is None) == (Ms is None)
    seq = coarsening_levels(grid.cells, grid.spacing)
    for csr, stencil in ((K, Ks), (M, Ms)):
        if csr is None:
            continue
        ref = _vcycle.StencilHierarchy(csr, grid.cells, seq).stencil(0)[0].reshape(-1)
        values = stencil.values
        if stencil.rows is not None:  # K: M's values but at the rows where the two differ
            assert stencil is Ks and stencil.values is Ms.values and 0 < stencil.rows.size < grid.size
            values = values.copy()
            values.reshape(grid.size, -1)[stencil.rows] = stencil.row_values.reshape(stencil.rows.size, -1)
        assert np.array_equal(values, ref)


def test_stencil_path_gives_the_csr_paths_grid(monkeypatch):
    """Without V-cycle reuse (which the stencil path refreshes in place) both paths take the same Newton steps."""
    grid, problem = _step_matrices(16)
    opts = NewtonOptions(tol=1e-9)

    def run():
        return policy_iteration(problem, opts, np.zeros(grid.shape),
                                MultigridSolver(grid.cells, grid.dim, tuple(grid.spacing), reuse=False))

    fast = run()
    monkeypatch.setattr(MultigridSolver, "stencil_format", property(lambda self: False))
    slow = run()
    assert fast.converged and slow.converged and fast.iterations == slow.iterations
    assert np.max(np.abs(fast.state.v - slow.state.v)) <= 1e-12


#: the arrays traced at the peak of Example 4 at 32^3, per vertex.  Measured before issue 12: 1393 bytes (among them
#: the dual cells' node table, 192, kept per grid; two control fields with their Hessians, 2 x 153; the CSR Newton
#: matrix, its stencil copy in the hierarchy and a converted copy for the Krylov iteration, 3 x 152; the pattern,
#: 84); after: 684 (520 at 64^3, where the coarse levels weigh less).  The bound: the new value and 25 %.
TRACED_PEAK_PER_VERTEX = 850


def test_traced_peak_per_vertex_of_a_32_cubed_solve():
    mkgrid.solve(4, n=8)  # kernels and caches loaded outside the trace
    tracemalloc.start()
    try:
        result = mkgrid.solve(4, n=32)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert result.converged
    assert peak / 33**3 < TRACED_PEAK_PER_VERTEX
