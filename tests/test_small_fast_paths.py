"""The small-grid fast paths of issue 11 against the straightforward paths they replace."""

from __future__ import annotations

import numpy as np
import pytest

import mkgrid
from mkgrid.grid import Grid
from mkgrid.solvers.problem import Problem

pytest.importorskip("numba")


def _step(x, y):
    return 1.0 + (x > 0.55)


def _problem(density, cells):
    """A Problem on a 2-D grid (an example number, or the jump of _step) and a potential that is not the identity."""
    from mkgrid.density import Density

    grid = Grid(cells, 2)
    if density == "step":  # a jump: screened vertices, the control correction C, K unlike M
        density = Density(_step, 2, known_mass=1.45)
    unit = mkgrid.solvers.driver._bind(density, grid).normalized()
    problem = Problem(grid, unit, average=True)
    v = 0.02 * np.sin(3 * grid.points[..., 0]) * np.cos(2 * grid.points[..., 1])
    return problem, v


@pytest.mark.parametrize("density, cells", [(1, (16, 16)), (3, (12, 20)), ("step", (16, 16))])
def test_newton_matrix_is_newton_matrices_k(density, cells):
    """newton_matrix (the direct solver's K alone, written into one CSR per Problem) equals K of newton_matrices,
    call after call (its values overwritten in place)."""
    problem, v = _problem(density, cells)
    corrected = False
    for scale in (0.0, 1.0, -0.5):
        state = problem.evaluate(scale * v)
        K_ref, _ = problem.newton_matrices(state, pin=True)
        C = problem._linearisation(state)[1]
        corrected |= C is not None and C[0].size > 0
        K = problem.newton_matrix(state, pin=True)
        assert K.shape == K_ref.shape
        np.testing.assert_array_equal(K.indptr, K_ref.indptr)
        np.testing.assert_array_equal(K.indices, K_ref.indices)
        np.testing.assert_array_equal(K.data, K_ref.data)
    assert corrected or density != "step"  # the jump: the control correction's rows exercised
    assert problem.newton_matrix(state) is K  # one matrix per Problem: its values reused
    K_free, _ = problem.newton_matrices(state)
    np.testing.assert_array_equal(problem.newton_matrix(state).data, K_free.data)


def test_operator_data_out():
    """operator_data writes into ``out`` exactly what it returns without it, and refuses a wrong buffer."""
    from mkgrid._assembly import operator_data
    from mkgrid.stencils import offsets, pattern

    problem, v = _problem(2, (10, 14))
    grid, state = problem.grid, problem.evaluate(v)
    p, n, d = pattern(grid), grid.size, 2
    c, _ = problem._linearisation(state)
    args = (grid.cells, offsets(d), p.indptr, p.diagonal, state.field.controls.reshape(n, d, d), grid.spacing,
            c.reshape(n, d), "central", 0.5, 7)
    ref = operator_data(*args)
    out = np.full(ref.shape, np.nan)
    assert operator_data(*args, out=out) is out
    np.testing.assert_array_equal(out, ref)
    with pytest.raises(ValueError):
        operator_data(*args, out=np.empty(ref.size + 1))


def test_hierarchy_size_cached():
    """The hierarchy size MultigridSolver.stencil_buffer asks at every Newton step comes from the cached layout,
    equal to the layout computed afresh, and a second call is a cache hit."""
    from mkgrid import _vcycle
    from mkgrid._assembly import stencil_codes
    from mkgrid.linalg import coarsening_levels
    from mkgrid.stencils import offsets

    for cells in ((64, 64), (16, 32), (8, 8, 8)):
        d = len(cells)
        codes = stencil_codes(d, offsets(d))
        seq = coarsening_levels(cells, tuple(1.0 / c for c in cells))
        key = (cells, tuple((tuple(c), tuple(a)) for c, a in seq), tuple(int(c) for c in codes))
        fresh = _vcycle._layout.__wrapped__(*key)
        assert _vcycle.hierarchy_size(cells, seq, codes) == int(fresh[-2][-1])
        hits = _vcycle._layout.cache_info().hits
        assert _vcycle.hierarchy_size(cells, seq, codes) == int(fresh[-2][-1])
        assert _vcycle._layout.cache_info().hits == hits + 1


@pytest.mark.parametrize("number, n", [(1, 32), (2, 16), (3, 24)])
def test_direct_solve_unchanged_by_fast_paths(number, n):
    """A whole solve on the band LU path (the fast paths) equals a solve to tol=1e-10 to three digits of the
    estimated error."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fast = mkgrid.solve(number, n=n)
        tight = mkgrid.solve(number, n=n, tol=1e-10)
    assert fast.converged and fast.linear_solver == "direct"
    assert np.abs(fast.vertices - tight.vertices).max() < 1e-3 * fast.estimate.error
