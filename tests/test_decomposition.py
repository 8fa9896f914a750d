"""The blocks of the distributed backend, without MPI: each block's ghosted sub-grid, run through the serial
Problem, gives the whole grid's values and Newton-matrix rows on its owned vertices (the serial Problem on the
whole grid is the reference)."""

import numpy as np
import pytest

import mkgrid
from mkgrid.distributed.decomposition import GHOST_WIDTH, Block, blocks, split_axis, sub_grid
from mkgrid.grid import Grid
from mkgrid.solvers.problem import Problem

CASES = {
    "example1": (1, 24, None),
    "example4": (4, 10, None),
    # a narrow bump on an unequal box (64 x 16 cells): many screened vertices, cells of unequal count per axis
    "bump-box": ("1 + 10*exp(-((x-2)**2 + (y-0.5)**2)/0.02)", 16, ((0, 4), (0, 1))),
}


@pytest.fixture(scope="module", params=sorted(CASES))
def case(request):
    """A grid, its unit density and a potential near (not at) its solution: the screening of the dual-cell average
    is active there, as in the Newton iterations."""
    density, n, box = CASES[request.param]
    res = mkgrid.solve(density, n=n, box=box, tol=1e-8)
    grid = res.grid
    v = res.potential - grid.quadratic()
    x = grid.points
    v = v + 0.3 * grid.cell_size**2 * np.sin(7 * x[..., 0] + 1) * np.cos(5 * x[..., 1])
    problem = Problem(grid, res.density, average=True)
    state = problem.evaluate(v)
    K, M = problem.newton_matrices(state, shift=1e-3)
    return grid, res.density, v, state, K, M


def _splits(dim):
    return [(2,) * dim, (3,) + (1,) * (dim - 1), (1, 4) + (1,) * (dim - 2)]


def _worst(grid, density, v, state, K, width):
    """Largest difference of owned values and owned matrix rows between the blocks and the whole grid."""
    worst = 0.0
    for parts in _splits(grid.dim):
        for b in blocks(grid, parts, width):
            p = Problem(b.sub, density, average=True)
            s = p.evaluate(v[b.ghost_slices])
            worst = max(worst, float(np.abs(s.value[b.owned] - state.value[b.global_slices]).max()))
            k, _ = p.newton_matrices(s, shift=1e-3)
            entries, rows, cols = b.rows(k)
            g_rows, g_cols = b.natural_columns[rows], b.natural_columns[cols]
            worst = max(worst, float(np.abs(k.data[entries] - np.asarray(K[g_rows, g_cols]).ravel()).max()))
            # and the owned rows hold every stored entry of the whole grid's rows
            owned = np.unique(g_rows)
            assert K[owned].nnz == entries.size
    return worst


def test_owned_rows_equal_the_whole_grid(case):
    grid, density, v, state, K, _ = case
    assert state.dual.screened.size > 0  # the screening, the reason for the width, takes part
    assert _worst(grid, density, v, state, K, GHOST_WIDTH) == 0.0  # the same arithmetic: exactly equal


def test_a_narrower_ghost_layer_is_not_enough(case):
    """Width 1 breaks the density average's screening everywhere; width 2 where the screening grows into a block
    boundary (the bump): the measured reason for 3."""
    grid, density, v, state, K, _ = case
    assert _worst(grid, density, v, state, K, 1) > 1e-6
    if grid.dim == 2 and not grid.is_unit:
        assert _worst(grid, density, v, state, K, 2) > 1e-10


def test_sub_grid_keeps_global_coordinates_and_spacing():
    grid = Grid((7, 5), box=((0.1, 0.8), (-1.0, 2.3)))
    sub = sub_grid(grid, (2, 1), (6, 5))
    assert sub.cells == (3, 3)
    np.testing.assert_array_equal(sub.coordinates[0], grid.coordinates[0][2:6])
    np.testing.assert_array_equal(sub.spacing, grid.spacing)
    np.testing.assert_array_equal(sub.points, grid.points[2:6, 1:5])
    with pytest.raises(ValueError, match="at least 3 vertices"):
        sub_grid(grid, (0, 0), (2, 5))


def test_blocks_cover_the_grid_once():
    grid = Grid((10, 7, 5))
    count = np.zeros(grid.shape, dtype=int)
    for b in blocks(grid, (3, 2, 1)):
        count[b.global_slices] += 1
        assert all(g >= 0 and h <= n for g, h, n in zip(b.glo, b.ghi, grid.shape))
        assert b.sub.shape == tuple(h - g for g, h in zip(b.glo, b.ghi))
    assert np.all(count == 1)
    assert split_axis(11, 3) == [(0, 4), (4, 8), (8, 11)]
    with pytest.raises(ValueError, match="not inside"):
        Block(grid, (0, 0, 0), (12, 8, 6))
