"""Solvers: convergence to exact maps, agreement of methods and fast paths, symmetry, validation."""

import math
import time

import numpy as np
import pytest

import mkgrid
from mkgrid.errors import InputError
from mkgrid.examples import exact_map, example
from mkgrid.grid import Grid

TIMINGS = {}


def _max_error(result, em):
    g = Grid(result.n, result.dim)
    return float(np.abs(result.vertices - em.gradient(g.points)).max())


def _fitted_order(ns, errors):
    return -np.polyfit(np.log(ns), np.log(errors), 1)[0]


@pytest.fixture(scope="module")
def example1_newton():
    return mkgrid.solve(1, n=16, tol=1e-11)


def _boundary_exact(vertices):
    d = vertices.shape[-1]
    for k in range(d):
        lo = [slice(None)] * d
        hi = [slice(None)] * d
        lo[k], hi[k] = 0, -1
        if not (np.all(vertices[tuple(lo) + (k,)] == 0.0) and np.all(vertices[tuple(hi) + (k,)] == 1.0)):
            return False
    return True


# ---------------------------------------------------------------------------
# (a), (b) second-order convergence to the exact optimal maps
# ---------------------------------------------------------------------------

def _solve_exact(em, n):
    """Solve the exact-map case on ``n`` cells, check the grid is valid, return (result, max vertex error)."""
    t = time.perf_counter()
    r = mkgrid.solve(em.density, n=n)
    TIMINGS[(f"{em.dim}d", n)] = time.perf_counter() - t
    assert r.converged, r.message
    assert r.diagnostics.tangled_cells == 0
    assert _boundary_exact(r.vertices)
    return r, _max_error(r, em)


def test_exact_map_2d_second_order():
    em = exact_map(2)
    ns, errors = [], []
    for n in (16, 32, 64, 128):
        r, err = _solve_exact(em, n)
        ns.append(n)
        errors.append(err)
        if TIMINGS[("2d", n)] > 20:  # keep the suite fast on slow machines
            break
    print("2-D exact map: max vertex errors", dict(zip(ns, errors)), "order", _fitted_order(ns, errors))
    assert len(ns) >= 3
    assert _fitted_order(ns, errors) >= 1.8
    assert errors[ns.index(64)] < 2e-4
    # the map reproduces the potential as well: u - exact potential is constant to O(h^2)
    g = Grid(ns[-1], 2)
    diff = r.potential - em.potential(g.points)
    assert np.ptp(diff) < 10 * errors[-1]


def test_exact_map_3d_second_order():
    em = exact_map(3)
    ns, errors = (16, 32), []
    for n in ns:
        r, err = _solve_exact(em, n)
        errors.append(err)
    print("3-D exact map: max vertex errors", dict(zip(ns, errors)), "order", _fitted_order(ns, errors),
          "times", {k: round(v, 2) for k, v in TIMINGS.items() if k[0] == "3d"})
    assert _fitted_order(ns, errors) >= 1.8


# ---------------------------------------------------------------------------
# (c) methods and fast paths reach the same discrete solution
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("method", ["policy", "thesis"])
def test_methods_agree(example1_newton, method):
    ref = example1_newton
    r = mkgrid.solve(1, n=16, method=method, tol=1e-11)
    assert r.converged, r.message
    assert np.abs(r.vertices - ref.vertices).max() < 1e-8
    assert r.diagnostics.error == pytest.approx(ref.diagnostics.error, abs=1e-8)
    assert r.kappa == pytest.approx(ref.kappa, abs=1e-8)
    # the thesis iteration's residual settles at a constant: kappa = O(h^2), not zero
    assert 0 < abs(ref.kappa) < 10 / 16**2


@pytest.mark.parametrize("options", [
    {"linear_solver": "multigrid"},
    {"linear_solver": "direct", "nested": False},
    {"linearize_density": False},
    {"line_search": False},
])
def test_fast_paths_agree(example1_newton, options):
    r = mkgrid.solve(1, n=16, tol=1e-11, **options)
    assert r.converged, r.message
    assert np.abs(r.vertices - example1_newton.vertices).max() < 1e-8


def test_newton_result_is_consistent(example1_newton):
    r = example1_newton
    assert r.history[-1].residual_max <= 1e-11
    assert np.abs(r.value - r.kappa).max() <= 1e-11
    # the potential has zero trapezoid mean of v and its discrete gradient is the grid
    g = r.grid
    v = r.potential - g.quadratic()
    assert abs(np.sum(v * g.trapezoid_weights())) < 1e-14
    from mkgrid.stencils import gradient

    assert np.allclose(g.points + gradient(v, g.h), r.vertices, atol=1e-14)
    # the unit-mass scaling of Example 1 is the inverse of its closed-form mass
    mass = 0.05 * math.pi * math.erf(math.sqrt(5)) ** 2 + 0.1
    assert r.mass_scale == pytest.approx(1 / mass, rel=1e-9)
    assert r.nonmonotone_points >= 0 and r.constrained_points >= 0


# ---------------------------------------------------------------------------
# (d) symmetry, (e) no tangling, (h) boundary
# ---------------------------------------------------------------------------

def test_symmetric_density_gives_symmetric_grid():
    r = mkgrid.solve("exp(-((x-0.5)**2)/0.02)*(1+y) + 0.2", n=16, tol=1e-11)
    assert r.converged
    V = r.vertices
    # x -> 1 - x maps the grid onto itself (this swaps the two cross stencils)
    assert np.abs(V[::-1, :, 0] - (1 - V[..., 0])).max() < 1e-10
    assert np.abs(V[::-1, :, 1] - V[..., 1]).max() < 1e-10
    # the density is not symmetric in y, and the grid is visibly not either
    assert np.abs(V[:, ::-1, 1] - (1 - V[..., 1])).max() > 1e-3


def test_example1_diagonal_symmetry(example1_newton):
    V = example1_newton.vertices
    assert np.abs(np.swapaxes(V, 0, 1)[..., ::-1] - V).max() < 1e-10
    assert np.abs(V[::-1, ::-1] - (1 - V)).max() < 1e-10


@pytest.mark.parametrize("number", [1, 2, 3])
def test_no_tangling_examples(number):
    r = mkgrid.solve(number, n=20)
    assert r.converged, r.message
    assert r.diagnostics.min_jacobian > 0
    assert r.diagnostics.tangled_cells == 0
    assert _boundary_exact(r.vertices)
    # the grid really adapts: the Jacobian varies like the target
    assert np.corrcoef(r.jacobian.ravel(), r.target_jacobian.ravel())[0, 1] > 0.9


# ---------------------------------------------------------------------------
# (f) a z-independent 3-D density gives the 2-D grid in every z-slice
# ---------------------------------------------------------------------------

def test_3d_z_independent_density_matches_2d():
    fn = example(1).density.function
    diffs = []
    for n in (8, 16):
        r2 = mkgrid.solve(lambda x, y: fn(x, y), n=n, tol=1e-11)
        r3 = mkgrid.solve(lambda x, y, z: fn(x, y) + 0 * z, n=n, dim=3, tol=1e-11)
        assert r2.converged and r3.converged
        g3 = Grid(n, 3)
        assert np.abs(r3.vertices[..., 2] - g3.points[..., 2]).max() < 1e-12
        # every z-slice is the same ...
        assert np.abs(r3.vertices[..., :2] - r3.vertices[:, :, :1, :2]).max() < 1e-10
        # ... and equal to the 2-D grid up to the O(h^2) compatibility constant kappa,
        # which enters det(H + kappa I) = f differently in 2-D and 3-D
        diffs.append(np.abs(r3.vertices[:, :, 0, :2] - r2.vertices).max())
    print("2-D/3-D slice differences", dict(zip((8, 16), diffs)))
    assert diffs[1] < diffs[0] / 3
    assert diffs[1] < 5e-4


# ---------------------------------------------------------------------------
# (g) options and non-convergence
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs,match", [
    ({"foo": 1}, r"unknown option foo for method 'newton'"),
    ({"tol": -1e-3}, r"option tol must be a number > 0, got -0\.001"),
    ({"tol": float("nan")}, r"option tol"),
    ({"maxiter": 0}, r"option maxiter must be an integer > 0"),
    ({"maxiter": 2.5}, r"option maxiter must be an integer"),
    ({"nested": "yes"}, r"option nested must be True or False"),
    ({"linear_solver": "cg"}, r"option linear_solver must be one of auto, direct, multigrid, got 'cg'"),
    ({"method": "simplex"}, r"unknown method 'simplex'"),
    ({"method": "thesis", "lam": 10.0}, r"option lam=10\.0 must lie in \[lam_min, lam_max\]"),
    ({"method": "thesis", "lam": 1e7}, r"option lam=.* must lie in \[lam_min, lam_max\]"),
    ({"method": "thesis", "lam_min": 1e7}, r"lam_min=.* must not exceed lam_max"),
    ({"method": "thesis", "lam_amp": 1.0}, r"option lam_amp must be > 1"),
    ({"method": "thesis", "lam_damp": 1.0}, r"option lam_damp must lie in \(0, 1\)"),
    ({"method": "thesis", "linearize_density": True}, r"unknown option linearize_density for method 'thesis'"),
    ({"n": 1}, r"n must be at least 2"),
    ({"n": 8.0}, r"n must be an integer"),
    ({"dim": 4}, r"dim must be 2 or 3"),
])
def test_option_validation(kwargs, match):
    kwargs = {"n": 8, **kwargs}
    with pytest.raises(InputError, match=match):
        mkgrid.solve(1, **kwargs)


@pytest.mark.parametrize("method", ["newton", "policy", "thesis"])
def test_maxiter_reports_non_convergence(method):
    r = mkgrid.solve(1, n=16, method=method, maxiter=1)
    assert r.converged is False
    assert r.status == "max_iterations"
    assert "maxiter = 1" in r.message
    assert r.iterations == 1


def test_boundary_vertices_stay_on_boundary_3d():
    r = mkgrid.solve(4, n=8)
    assert r.converged
    assert _boundary_exact(r.vertices)
    assert r.diagnostics.tangled_cells == 0


def test_resume_from_a_saved_potential(tmp_path):
    """A saved potential restarts the solver where it stopped; wrong shapes are refused."""
    from mkgrid.io import load_npz, save_npz

    full = mkgrid.solve(1, n=16, tol=1e-10)
    first = mkgrid.solve(1, n=16, tol=1e-10, maxiter=1, nested=False)
    assert not first.converged
    path = save_npz(first, tmp_path / "grid.npz")
    resumed = mkgrid.solve(1, n=16, tol=1e-10, initial_potential=load_npz(path)["potential"])
    assert resumed.converged
    np.testing.assert_allclose(resumed.vertices, full.vertices, atol=1e-9)
    again = mkgrid.solve(1, n=16, tol=1e-10, initial_potential=full.potential)
    assert again.converged and again.iterations <= 1
    with pytest.raises(mkgrid.InputError, match=r"initial_potential has shape \(9, 9\), expected \(17, 17\)"):
        mkgrid.solve(1, n=16, initial_potential=np.zeros((9, 9)))
    with pytest.raises(mkgrid.InputError, match="initial_potential contains non-finite values"):
        mkgrid.solve(1, n=16, initial_potential=np.full((17, 17), np.nan))
