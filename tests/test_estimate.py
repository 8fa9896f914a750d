"""The a posteriori vertex-error estimate: within a factor 3 of the true error on every exact map we know."""

import numpy as np
import pytest

import mkgrid
from mkgrid.examples import exact_map
from mkgrid.grid import Grid
from mkgrid.solvers.estimate import estimate_error, interpolate_map


def _ramp_exact(s, K):
    return (np.sqrt(1 + 2 * K * s * (1 + K / 2)) - 1) / K


def _check(r, true):
    assert r.converged, r.message
    assert r.estimated_error is not None
    ratio = r.estimated_error / true
    assert 1 / 3 <= ratio <= 3, (r.n, r.estimated_error, true)
    report = r.report()
    assert report["estimated_error"] == pytest.approx(r.estimated_error)
    assert report["estimate_coarse_n"] in (r.n // 2, r.n // 2 + 1)
    return ratio


@pytest.mark.parametrize("n", [8, 16, 31, 32, 64])
def test_estimate_bounds_the_2d_exact_map_error(n):
    em = exact_map(2)
    r = mkgrid.solve(em.density, n=n)
    _check(r, np.abs(r.vertices - em.gradient(Grid(n, 2).points)).max())


@pytest.mark.parametrize("n", [8, 16])
def test_estimate_bounds_the_3d_exact_map_error(n):
    em = exact_map(3)
    r = mkgrid.solve(em.density, n=n)
    _check(r, np.abs(r.vertices - em.gradient(Grid(n, 3).points)).max())


@pytest.mark.parametrize("K", [1.0, 20.0, 200.0, 1000.0])
@pytest.mark.parametrize("n", [16, 32, 64])
def test_estimate_bounds_the_ramp_error(K, n):
    r = mkgrid.solve(f"1+{K}*x", n=n)
    s = np.linspace(0.0, 1.0, n + 1)
    _check(r, np.abs(r.vertices[:, 0, 0] - _ramp_exact(s, K)).max())
    # the warning threshold: a quarter of a cell
    assert r.under_resolved == (r.estimated_error > 0.25 / n)


def test_estimate_for_the_thesis_method_and_a_given_start():
    """Algorithm 1 and a resumed solve leave no coarse level: it is solved for the estimate."""
    r = mkgrid.solve(1, n=16, method="thesis")
    assert r.estimated_error is not None and r.estimate.coarse_n == 8
    again = mkgrid.solve(1, n=16, initial_potential=r.potential, average_density=False)
    assert again.estimated_error == pytest.approx(r.estimated_error, rel=1e-3)


def test_no_estimate_without_a_solved_system():
    r = mkgrid.solve(1, n=16, maxiter=1, tol=1e-13)
    assert not r.converged and r.estimated_error is None
    assert r.report()["estimated_error"] is None
    assert not r.under_resolved


def test_interpolated_map_is_exact_for_cubic_displacements():
    """The coarse map is interpolated by cubics: a cubic displacement is reproduced at every fine vertex."""
    m, d = 8, 2
    ref = Grid(m, d).points
    def disp(p):
        return np.stack([0.1 * p[..., 0] * (1 - p[..., 0]) * p[..., 1] ** 2,
                         0.05 * p[..., 1] ** 3 - 0.02 * p[..., 0] * p[..., 1]], axis=-1)
    coarse = ref + disp(ref)
    for n in (16, 13):  # doubling (4-point cubic) and not (splines)
        fine_ref = Grid(n, d).points
        got = interpolate_map(coarse, n)
        tol = 1e-13 if n == 16 else 2e-3
        assert np.abs(got - (fine_ref + disp(fine_ref))).max() < tol
    # identical maps give a zero estimate
    assert estimate_error(Grid(16, d).points, ref).error == pytest.approx(0.0, abs=1e-15)


def test_compiled_cubic_refinement_equals_the_numpy_reference():
    """``_refine_one_sided`` (compiled where numba is installed) against its NumPy reference, bit for bit, 2-D and
    3-D vector fields and fewer axes than dimensions; both reproduce a cubic exactly (4-point cubic interpolation,
    one-sided at the ends, is exact for cubics)."""
    pytest.importorskip("numba")
    from mkgrid.solvers.estimate import _refine_one_sided, _refine_one_sided_numpy

    rng = np.random.default_rng(8)
    for shape, axes in (((5, 7, 2), 2), ((4, 6, 5, 3), 3), ((9, 4, 3), 1), ((4, 4, 2), 2)):
        w = rng.standard_normal(shape)
        got = _refine_one_sided(w, axes)
        assert np.array_equal(got, _refine_one_sided_numpy(w, axes))
        assert got.shape == tuple(2 * s - 1 if k < axes else s for k, s in enumerate(shape))
    x = np.linspace(0.0, 1.0, 6)
    fine = np.linspace(0.0, 1.0, 11)
    cubic = lambda t: 2 * t**3 - t**2 + 0.5 * t - 3  # noqa: E731
    w = cubic(x)[:, None] * np.ones((1, 5))
    np.testing.assert_allclose(_refine_one_sided(w, 1)[:, 2], cubic(fine), rtol=0, atol=1e-14)


def test_under_resolved_measures_each_coordinate_against_its_own_cell_width():
    """A layer across x on 64 x 4 cells: an error of half an x-cell is a 30th of the widest cell (the y-cell), and
    passed as resolved before 2026-12-14; the per-axis estimate sees it on every aspect ratio.  The x-map does not
    depend on the cells in y, so all the estimates agree."""
    import warnings

    import mkgrid
    from mkgrid.errors import UnderResolvedWarning

    e = "1+100*exp(-((x-0.5)**2)/0.001)"
    results = {}
    for n in [(64, 64), (64, 8), (64, 4)]:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            results[n] = r = mkgrid.solve(e, n=n)
        assert r.converged and r.under_resolved, n
        x_err, y_err = r.estimate.axis_errors
        assert x_err == r.estimate.error and y_err < 1e-5 * x_err
        assert r.estimate.in_cells(r.grid.spacing) == pytest.approx(x_err * 64)
        assert any(issubclass(w.category, UnderResolvedWarning) and f"{x_err * 64:.2g} of a cell" in str(w.message)
                   for w in caught)
    assert results[(64, 8)].estimate.error == pytest.approx(results[(64, 64)].estimate.error, rel=1e-3)


def test_a_grid_with_an_axis_of_two_cells_has_no_estimate_and_says_so():
    import warnings

    import mkgrid
    from mkgrid.errors import UnderResolvedWarning

    with pytest.warns(UnderResolvedWarning, match=r"^an axis of 2 cells cannot be halved for the error estimate"):
        r = mkgrid.solve("1+x", n=(16, 2))
    assert r.converged and r.estimate is None and r.under_resolved
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnderResolvedWarning)
        assert not mkgrid.solve("1+x", n=(16, 4)).under_resolved
