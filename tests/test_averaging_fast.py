"""The small-grid fast paths of the dual-cell averaging against the straightforward code they replace."""

from __future__ import annotations

import numpy as np
import pytest

from mkgrid.averaging import FACE_STEEPNESS, DualCellAverage, _all_inside, extended_gradient
from mkgrid.density import Density
from mkgrid.grid import Grid

_evaluate = pytest.importorskip("mkgrid._evaluate")


# the density of tests/test_evaluate.py: a steep face layer, a peak and ripples (faces, screening, growth active)
from test_evaluate import _rough_density as _rough  # noqa: E402


@pytest.mark.parametrize("cells", [(2, 2), (2, 5), (7, 3), (16, 16), (33, 20)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_screen_rows_equals_screen_and_the_numpy_reference(cells, seed):
    g = Grid(cells)
    dens = _rough(2, seed)
    avg = DualCellAverage(g, dens)
    rng = np.random.default_rng(seed)
    rho = dens(g.points + 0.02 * rng.standard_normal(g.points.shape))
    rows, delta0 = _evaluate.screen_rows(rho, avg.delta0, avg.face_delta0, FACE_STEEPNESS, avg.screen)
    ref_rows, ref_delta0 = avg._screened_numpy(rho)
    two = _evaluate.screen(rho, avg.delta0, avg.face_delta0, FACE_STEEPNESS, avg.screen)
    assert rows.dtype == np.int64
    for want_rows, want_delta0 in ((ref_rows, ref_delta0), two):
        assert np.array_equal(rows, want_rows)
        assert np.array_equal(delta0, want_delta0)
    # nothing screened (a constant) and everything screened (a checkerboard)
    for field in (np.ones(g.shape), 1.0 + (np.indices(g.shape).sum(axis=0) % 2)):
        got = _evaluate.screen_rows(field, avg.delta0, avg.face_delta0, FACE_STEEPNESS, avg.screen)
        ref = avg._screened_numpy(field)
        assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1])


def test_screen_rows_falls_back_to_screen():
    rho = 1.0 + np.random.default_rng(3).random((4, 5, 6))
    args = (0.3, 0.05, FACE_STEEPNESS, 0.08)
    for field in (rho, rho[:, :, 0].T, rho[:1, :, 0]):  # 3-D, not contiguous, one vertex along an axis
        got, ref = _evaluate.screen_rows(field, *args), _evaluate.screen(field, *args)
        assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1])


def test_positive_equals_the_numpy_test():
    rng = np.random.default_rng(4)
    base = 1.0 + rng.random((9, 7))
    assert _evaluate.positive(base) is True
    for bad in (0.0, -1e-300, np.nan, np.inf, -np.inf):
        for where in ((0, 0), (4, 3), (8, 6)):
            x = base.copy()
            x[where] = bad
            assert _evaluate.positive(x) is bool(np.all(np.isfinite(x) & (x > 0))) is False
    assert _evaluate.positive(np.zeros(0)) is True  # as np.all of nothing


@pytest.mark.parametrize("cells", [(6, 6), (9, 4), (3, 3, 3)])
def test_gauss_points_box_test_equals_inside(cells):
    g = Grid(cells)
    d = g.dim
    rng = np.random.default_rng(5)
    v = 0.01 * rng.standard_normal(g.shape)
    vertices, diag, cp, cm = _evaluate.differences(v, g.coordinates, _evaluate.spacing_constants(g.spacing))
    table = DualCellAverage(g, _rough(d, 5))._table
    rows = np.arange(g.size, dtype=np.int64)
    points, hessians, _ = _evaluate.gauss_points(vertices, diag, cp, cm, rows, table, g.spacing)
    boxes = ((np.zeros(d), np.ones(d)), (np.full(d, 0.01), np.ones(d)), (np.full(d, -1.0), np.full(d, 2.0)))
    for lower, upper in boxes:
        p2, h2, inside = _evaluate.gauss_points(vertices, diag, cp, cm, rows, table, g.spacing, (lower, upper))
        assert np.array_equal(p2, points) and np.array_equal(h2, hessians)
        assert inside is _evaluate.inside(points, lower, upper)
        assert inside is bool(np.all((points >= lower) & (points <= upper)))
    none = _evaluate.gauss_points(vertices, diag, cp, cm, rows[:0], table, g.spacing, (np.zeros(d), np.ones(d)))
    assert none[2] is False  # as inside() of no points


def test_density_call_equals_evaluate_and_passes_read_only_views():
    seen = []

    def fn(x, y):
        seen.append((x.flags.writeable, y.flags.writeable))
        return np.exp(x) * (1 + y)

    dens = Density(fn, 2, scale=1.5)
    points = np.random.default_rng(6).random((5, 7, 2))
    a = dens(points)
    b = dens.evaluate(points[..., 0], points[..., 1])
    assert np.array_equal(a, b) and a.shape == (5, 7)
    assert seen == [(False, False)] * 2
    assert points.flags.writeable  # the caller's array is untouched


@pytest.mark.parametrize("exact", [False, True])
def test_extended_gradient_inside_hint_gives_the_same_values(exact):
    dens = _rough(2, 7)
    if exact:
        dens = Density(dens.function, 2, gradient=lambda p: np.stack([np.cos(p[..., 0]), p[..., 1]], axis=-1))
    points = 0.05 + 0.9 * np.random.default_rng(7).random((40, 2))
    assert _all_inside(points, np.zeros(2), np.ones(2))
    assert np.array_equal(extended_gradient(dens, points, 1e-3, inside=True), extended_gradient(dens, points, 1e-3))


def test_dual_inside_flag_and_the_linearisation():
    """DualCellDensity.inside says whether the vertices and Gauss points lie in the box; the drift with it equals the
    drift without it (the box test done again)."""
    from mkgrid.solvers.problem import Problem

    g = Grid((12, 12))
    dens = _rough(2, 8).normalized()
    p = Problem(g, dens, average=True)
    v = 0.002 * np.sin(3 * g.points[..., 0]) * np.sin(5 * g.points[..., 1])
    s = p.evaluate(v)
    assert s.dual.screened.size > 0
    expected = _all_inside(s.vertices, *p.averager._bounds) and _all_inside(s.dual.points, *p.averager._bounds)
    assert s.dual.inside is expected is True
    beta, (rows, C) = p._linearisation(s)
    s.dual.inside = False
    beta2, (rows2, C2) = p._linearisation(s)
    assert np.array_equal(beta, beta2) and np.array_equal(rows, rows2) and np.array_equal(C, C2)
