"""Grid-quality diagnostics of Section 4.1 on hand-computable cases."""

import numpy as np
import pytest

import mkgrid
from mkgrid.density import Density
from mkgrid.diagnostics import (
    cell_centres,
    cell_jacobian,
    cell_mass_error,
    diagnose,
    equidistribution_error,
    global_displacement,
)
from mkgrid.grid import Grid
from mkgrid.solvers.result import MASS_UNRESOLVED


@pytest.mark.parametrize("dim,n", [(2, 5), (3, 4)])
def test_cell_jacobian_exact_on_affine_maps(dim, n):
    rng = np.random.default_rng(dim)
    g = Grid(n, dim)
    M = np.eye(dim) + 0.4 * rng.normal(size=(dim, dim))
    b = rng.normal(size=dim)
    J = cell_jacobian(g.points @ M.T + b)
    assert J.shape == (n,) * dim
    assert np.allclose(J, np.linalg.det(M), rtol=1e-12)
    # orientation reversal gives a negative determinant
    R = np.eye(dim)
    R[0, 0] = -1
    assert np.allclose(cell_jacobian(g.points @ R.T), -1.0)


def shoelace(p):
    x, y = p[:, 0], p[:, 1]
    return 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)


def test_cell_jacobian_2d_is_quadrilateral_area():
    rng = np.random.default_rng(3)
    n = 6
    g = Grid(n, 2)
    X = g.points + 0.05 * rng.normal(size=g.points.shape)
    J = cell_jacobian(X)
    for i in range(n):
        for j in range(n):
            quad = np.array([X[i, j], X[i + 1, j], X[i + 1, j + 1], X[i, j + 1]])
            assert J[i, j] == pytest.approx(shoelace(quad) * n**2, rel=1e-12, abs=1e-12)


def test_cell_jacobian_3d_nonaffine_converges():
    # J_num of x' = x + eps (sin pi x, sin pi y, sin pi z)/pi is the midpoint value, to O(h^2)
    eps = 0.3
    errs = []
    for n in (8, 16, 32):
        g = Grid(n, 3)
        X = g.points + eps * np.sin(np.pi * g.points) / np.pi
        exact = np.prod(1 + eps * np.cos(np.pi * g.cell_centres), axis=-1)
        errs.append(np.abs(cell_jacobian(X) - exact).max())
    slopes = np.diff(np.log(errs)) / np.log(0.5)
    assert np.all(slopes > 1.9)


def test_global_displacement_hand_example():
    # n = 2: only the three vertices with x = 1/2 move, each by a/4
    a = 0.8
    g = Grid(2, 2)
    x = g.points
    X = x.copy()
    X[..., 0] += a * x[..., 0] * (1 - x[..., 0])
    assert global_displacement(X, x) == pytest.approx(3 * (a / 4) ** 2 * 0.25, rel=1e-14)
    assert global_displacement(x, x) == 0.0
    # a 3-D map moving every vertex by the same vector t (no translation-free part): |t|^2 (N+1)^3 h^3
    g3 = Grid(4, 3)
    t = np.array([0.1, -0.2, 0.05])
    assert global_displacement(g3.points + t, g3.points) == pytest.approx(t @ t * 5**3 / 4**3, rel=1e-13)


def test_equidistribution_error_hand_examples():
    J = np.array([[1.0, 2.0], [3.0, 4.0]])
    assert equidistribution_error(J, np.ones((2, 2))) == pytest.approx(np.sqrt(14 / 4), rel=1e-15)
    J3 = np.full((2, 2, 2), 3.0)
    assert equidistribution_error(J3, np.ones((2, 2, 2))) == pytest.approx(4 ** (1 / 3), rel=1e-14)
    assert equidistribution_error(J, J) == 0.0


def _tangled_by_triangles(X):
    """Cells with a non-positive corner triangle (p_c, next along x, next along y), counted by the shoelace rule."""
    n = X.shape[0] - 1
    count = 0
    for i in range(n):
        for j in range(n):
            quad = [X[i, j], X[i + 1, j], X[i + 1, j + 1], X[i, j + 1]]  # counter-clockwise in the reference
            bad = False
            for c in range(4):
                a, b, p = quad[c - 1], quad[c], quad[(c + 1) % 4]
                area = (p[0] - b[0]) * (a[1] - b[1]) - (p[1] - b[1]) * (a[0] - b[0])
                bad |= area <= 0
            count += bad
    return count


def test_bow_tie_cell_is_tangled_although_its_mean_jacobian_is_positive():
    ref = np.stack(np.meshgrid([0.0, 1.0], [0.0, 1.0], indexing="ij"), axis=-1)  # one unit cell
    X = ref.copy()
    X[1, 1] = (0.2, 0.3)  # the corner (1, 1) pulled inside: a non-convex (dart) quadrilateral
    d, J, _ = diagnose(X, ref, Density(lambda x, y: 1.0 + 0 * x, 2))
    assert J[0, 0] > 0
    assert d.tangled_cells == 1 == _tangled_by_triangles(X)
    X[1, 1] = (1.5, 1.2)
    assert diagnose(X, ref, Density(lambda x, y: 1.0 + 0 * x, 2))[0].outside_vertices == 1


def test_diagnose_identity_and_tangled():
    g = Grid(4, 2)
    unit = Density(lambda x, y: 1.0 + 0 * x, 2)
    diag, J, target = diagnose(g.points, g.points, unit)
    assert diag.error == 0.0 and diag.displacement == 0.0 and diag.tangled_cells == 0
    assert diag.min_jacobian == pytest.approx(1.0) and diag.max_jacobian == pytest.approx(1.0)
    # a non-uniform density: the target Jacobian is 1/rho' at the cell centres
    dens = Density(lambda x, y: 0.5 + x, 2)
    _, _, target = diagnose(g.points, g.points, dens)
    assert np.allclose(target, 1 / (0.5 + g.cell_centres[..., 0]))
    # swapping two interior vertices folds the cells around them
    X = g.points.copy()
    X[1, 1], X[2, 2] = g.points[2, 2].copy(), g.points[1, 1].copy()
    d2, J2, _ = diagnose(X, g.points, unit)
    assert d2.tangled_cells == _tangled_by_triangles(X) > 0
    assert d2.tangled_cells >= int(np.sum(J2 <= 0))
    assert d2.min_jacobian < 0 and d2.min_corner_jacobian < 0
    assert d2.outside_vertices == 0
    assert d2.displacement == pytest.approx(2 * 2 * (0.25**2) * (1 / 16))
    assert d2.displacement_root == pytest.approx(np.sqrt(d2.displacement))


def test_cell_centres_mean_of_corners():
    g = Grid(3, 3)
    assert np.allclose(cell_centres(g.points), g.cell_centres)


# -- cell_mass_error -------------------------------------------------------------------------------------------


def _sheared(n, dim):
    """A grid of the unit box moved by an affine map of itself and a smooth interior bulge (faces kept)."""
    g = Grid(n, dim)
    V = g.points.copy()
    bump = np.prod(np.sin(np.pi * V), axis=-1)[..., None]
    return V + 0.04 * bump * np.arange(1, dim + 1) / dim


@pytest.mark.parametrize("dim", [2, 3])
def test_cell_mass_error_exact_for_cubic_densities_on_affine_cells(dim):
    # 2-point Gauss per axis integrates cubics exactly on the reference cell; on the identity grid the map is
    # affine, so a cubic density's integral is exact: int_0^1 (1 + x^3 + y^2 (+ z)) = 1 + 1/4 + 1/3 (+ 1/2)
    V = Grid(6, dim).points

    def rho(p):
        return 1.0 + p[..., 0] ** 3 + p[..., 1] ** 2 + (p[..., 2] if dim == 3 else 0.0)

    exact = 1.0 + 0.25 + 1.0 / 3.0 + (0.5 if dim == 3 else 0.0)
    for compiled in (False, True):
        assert abs(cell_mass_error(V, rho, exact, compiled=compiled)) < 1e-14


@pytest.mark.parametrize("dim", [2, 3])
def test_cell_mass_error_compiled_equals_numpy_and_converges_at_fourth_order(dim):
    def rho(p):
        return 1.0 + 0.5 * np.cos(3 * p[..., 0]) * np.exp(p[..., 1])

    # the moved cells tile the unit box: the exact sum is the density's integral over it
    exact = 1.0 + 0.5 * (np.sin(3.0) / 3.0) * (np.e - 1.0)
    ns = [4, 8, 16] if dim == 3 else [8, 16, 32, 64]
    errors = []
    for n in ns:
        V = _sheared(n, dim)
        a = cell_mass_error(V, rho, exact, compiled=False)
        b = cell_mass_error(V, rho, exact, compiled=True)
        assert abs(a - b) < 1e-13
        errors.append(abs(a))
    order = -np.polyfit(np.log(ns), np.log(errors), 1)[0]
    assert 3.6 < order < 4.4, (errors, order)


def test_a_peak_between_the_quadrature_points_is_under_resolved():
    # 3 % of the mass in a peak a seventh of a cell wide at 16^2: the grid of half the cells misses it too, so
    # the estimate is tiny; the cells' quadrature misses the peak's mass, and the result says under-resolved
    expr = "1 + 1e2*exp(-((x-0.513)**2 + (y-0.471)**2)/1e-4)"
    words = r"quadrature of the density is off by 0\.021 .*cannot see them"
    with pytest.warns(mkgrid.UnderResolvedWarning, match=words):
        r = mkgrid.solve(expr, n=16)
    assert r.converged and r.estimated_error < 1e-3 * r.grid.cell_size
    assert r.cell_mass_error < -MASS_UNRESOLVED and r.under_resolved
    assert r.report()["cell_mass_error"] == r.cell_mass_error and r.report()["under_resolved"] is True
    # resolved: the same peak at 64^2 (its quadrature error far below the threshold)
    fine = mkgrid.solve(expr, n=64)
    assert abs(fine.cell_mass_error) < 1e-3
