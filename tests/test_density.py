"""Densities: mass quadrature against closed forms, normalisation, validation."""

import math

import numpy as np
import pytest

import mkgrid
from mkgrid.density import Density, as_density, gauss_legendre_mass
from mkgrid.errors import InputError, MassQuadratureWarning
from mkgrid.examples import exact_map, example
from mkgrid.grid import Grid

ERF5 = math.erf(math.sqrt(5.0))


def test_mass_example_1_closed_form():
    exact = 0.05 * math.pi * ERF5**2 + 0.1
    r = Density(example(1).density.function, 2).mass()
    assert r.converged
    assert r.mass == pytest.approx(exact, rel=1e-10)


def test_mass_example_4_closed_form():
    exact = (0.05 * math.pi) ** 1.5 * ERF5**3 + 0.1
    r = Density(example(4).density.function, 3).mass()
    assert r.converged
    assert r.mass == pytest.approx(exact, rel=1e-10)


def test_quadrature_exact_on_polynomials_and_kinks():
    r = gauss_legendre_mass(lambda x, y: x**3 * y**5 + 1.0, 2)
    assert r.mass == pytest.approx(1 + 1 / 24, rel=1e-14)
    r = gauss_legendre_mass(lambda x, y, z: x * y**2 * z**3, 3)
    assert r.mass == pytest.approx(1 / 24, rel=1e-13)
    # |x - 0.3| + 1 integrates to 0.29 + 1: exact once a panel edge sits on the kink
    r = gauss_legendre_mass(lambda x, y: np.abs(x - 0.3) + 1 + 0 * y, 2, breakpoints=[(0.3,), ()])
    assert r.mass == pytest.approx(1.29, rel=1e-13)


def test_exact_map_density_has_unit_mass():
    em = exact_map(2)
    r = gauss_legendre_mass(em.density.evaluate, 2, rtol=1e-10)
    assert r.converged
    assert r.mass == pytest.approx(1.0, abs=1e-8)
    # the Newton inverse really inverts the map, and rho'(grad u(x)) det D^2u(x) = 1
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 1, size=(200, 2))
    y = em.gradient(x)
    assert np.allclose(em.inverse(y), x, atol=1e-12)
    assert np.allclose(em.density(y) * np.linalg.det(em.hessian(x)), 1.0, rtol=1e-10)
    # the map sends the square onto itself: normal components fixed on the faces
    t = np.linspace(0, 1, 11)
    for k in range(2):
        for side in (0.0, 1.0):
            pts = np.stack([t, t], axis=-1)
            pts[:, k] = side
            assert np.allclose(em.gradient(pts)[:, k], side, atol=1e-15)


def test_exact_map_derivatives_consistent():
    # gradient and Hessian against central differences of the potential / gradient
    rng = np.random.default_rng(1)
    for dim in (2, 3):
        em = exact_map(dim)
        x = rng.uniform(0.1, 0.9, size=(20, dim))
        eps = 1e-6
        for k in range(dim):
            e = np.zeros(dim)
            e[k] = eps
            g = (em.potential(x + e) - em.potential(x - e)) / (2 * eps)
            assert np.allclose(g, em.gradient(x)[:, k], atol=1e-7)
            Hk = (em.gradient(x + e) - em.gradient(x - e)) / (2 * eps)
            assert np.allclose(Hk, em.hessian(x)[:, :, k], atol=1e-6)


def test_normalized_has_unit_mass():
    dens = Density(lambda x, y: 2 + np.sin(3 * x) * y, 2, name="test")
    unit = dens.normalized()
    exact = 2 + (1 - math.cos(3)) / 3 * 0.5
    assert unit.scale == pytest.approx(1 / exact, rel=1e-12)
    assert unit.raw_mass.mass == pytest.approx(exact, rel=1e-12)
    assert unit.mass().mass == 1.0
    r = gauss_legendre_mass(unit.evaluate, 2)
    assert r.mass == pytest.approx(1.0, rel=1e-12)
    # normalising twice changes nothing
    assert unit.normalized().scale == pytest.approx(unit.scale, rel=1e-12)


def test_step_without_breakpoint_converges_and_a_disc_does_not():
    """A step at x = 1/3 with no breakpoint declared: the adaptive quadrature halves only the boxes across it and
    reaches the exact mass 5/3 within its estimate; a disc's curved edge cannot be resolved by halving boxes
    within the evaluation budget, so its mass warns and says it did not converge (its value still near pi r^2)."""
    dens = Density(lambda x, y: np.where(x < 1 / 3, 1.0, 2.0) + 0 * y, 2, name="step")
    r = dens.mass()
    assert r.converged
    assert abs(r.mass - 5 / 3) / (5 / 3) <= max(r.relative_error_estimate, 1e-14)
    disc = Density(lambda x, y: 1.0 + ((x - 0.4) ** 2 + (y - 0.55) ** 2 < 0.09), 2, name="disc")
    with pytest.warns(MassQuadratureWarning, match="disc"):
        r = disc.mass()
    assert not r.converged
    assert r.mass == pytest.approx(1 + np.pi * 0.09, rel=1e-4)


def test_nonpositive_density_named_at_location():
    dens = Density(lambda x, y: np.where((np.abs(x - 0.25) < 1e-12) & (np.abs(y - 0.75) < 1e-12), -1.0, 1.0),
                   2, name="dip")
    with pytest.raises(InputError, match=r"'dip' is not positive at x=0\.25, y=0\.75"):
        dens.validate_on(Grid(4).points, " (a grid vertex)")
    with pytest.raises(InputError, match="grid vertex"):
        dens.validate_on(Grid(4).points, " (a grid vertex)")


def test_nonfinite_density_named():
    dens = Density(lambda x, y, z: np.where(z > 0.5, np.inf, 1.0) + 0 * x * y, 3, name="blowup")
    with pytest.raises(InputError, match=r"not finite at x=[0-9.e-]+, y=[0-9.e-]+, z=0\.5[0-9]*.*quadrature node"):
        dens.mass()
    dens = Density(lambda x, y: np.sqrt(x - 0.5) + 1, 2, name="nan")
    with pytest.raises(InputError, match="'nan' is not finite at x=0"):
        dens.validate_on(Grid(4).points)


def test_negative_density_refused_by_solve():
    with pytest.raises(InputError, match=r"not positive at x=.*y=.*square"):
        mkgrid.solve("x - 0.5", n=8)
    with pytest.raises(InputError, match="not positive"):
        mkgrid.solve(lambda x, y: np.where(x == 1.0, 0.0, 1.0 + 0 * y), n=8)


def test_as_density_errors_and_conversions():
    with pytest.raises(InputError, match="example 4 is 3-D but dim=2"):
        as_density(4, 2)
    with pytest.raises(InputError, match="unknown example 9"):
        as_density(9, 2)
    with pytest.raises(InputError, match="density must be"):
        as_density(3.5, 2)
    with pytest.raises(InputError, match="density must be callable"):
        Density(5, 2)
    with pytest.raises(InputError, match="dim must be 2 or 3"):
        Density(lambda x: x, 1)
    d = as_density("1 + x*y", 2)
    assert d(np.array([[0.5, 0.5]]))[0] == pytest.approx(1.25)
    d3 = as_density(lambda x, y, z: x + y + z + 1, 3)
    assert d3(np.array([0.1, 0.2, 0.3])) == pytest.approx(1.6)
    with pytest.raises(InputError, match="3-D but dim=2"):
        as_density(d3, 2)


@pytest.mark.parametrize("expr, message", [("1e-320", "mass is"), ("1e-310 + 0*x", "mass is"),
                                           ("1e308 * (1 + x)", "not finite")])
def test_mass_that_cannot_be_normalised_is_bad_input(expr, message):
    with pytest.raises(InputError, match=message):
        mkgrid.solve(expr, n=8)


def test_callables_get_read_only_arguments():
    """A callable that writes into its arguments must not move the grid: it gets read-only views."""
    def sneaky(x, y):
        x += 0.1
        return 1.0 + 0 * x

    with pytest.raises(InputError, match="read-only"):
        mkgrid.solve(sneaky, n=8)
    seen = []
    mkgrid.solve(lambda x, y: seen.append(x.flags.writeable) or 1.0 + 0 * x, n=8)
    assert seen and not any(seen)


def test_callable_errors_are_bad_input():
    with pytest.raises(InputError, match="ZeroDivisionError"):
        mkgrid.solve(lambda x, y: 1 / 0, n=8)
    with pytest.raises(InputError, match="broadcast"):
        mkgrid.solve(lambda x, y: np.ones(3), n=8)


def test_positivity_is_checked_finer_than_the_grid():
    """A dip below zero at an edge midpoint (x = 1/32, y = 0), between the vertices and cell centres of n = 16."""
    expr = "1 - 1.5*exp(-((x - 1/32)**2 + y**2)/1e-5)"
    g = Grid(16, 2)
    dens = as_density(expr, 2)
    dens.validate_on(g.points)
    dens.validate_on(g.cell_centres)
    with pytest.raises(InputError, match=r"not positive at x=0\.03125, y=0 \(a sample point\)"):
        mkgrid.solve(expr, n=16)


@pytest.mark.parametrize("number", [1, 2, 3, 4, 5])
def test_example_gradients_match_central_differences(number):
    """The exact gradients of the smooth examples (the Newton drift) against central differences of the density,
    inside and outside the box, at the centres of the bump, the rings and the spiral, and on the spiral's branch
    cut of arctan2 (x < 0.7, y = 0.5), where the density is smooth."""
    dens = example(number).density.normalized()
    assert dens.has_gradient
    d = dens.dim
    rng = np.random.default_rng(number)
    p = rng.uniform(-0.2, 1.2, (3000, d))
    p[0] = 0.5
    p[1, :2] = (0.7, 0.5)
    p[2:50, 0] = np.linspace(-0.2, 0.69, 48)
    p[2:50, 1] = 0.5
    eps = 1e-6
    fd = np.empty(p.shape)
    for k in range(d):
        e = np.zeros(d)
        e[k] = eps
        fd[:, k] = (dens(p + e) - dens(p - e)) / (2 * eps)
    g = dens.gradient(p)
    assert g.shape == p.shape
    assert np.max(np.abs(g - fd)) < 1e-7 * np.max(np.abs(fd))


def test_example_6_gradient_matches_differences_off_its_singular_line_and_is_tapered_on_it():
    """The 3-D spiral has no limit at the line x = 0.7, y = 0.5 (its angle ignores z), where its gradient grows like
    1/distance: away from the line the exact gradient equals central differences of the density; within
    SPIRAL_LINE_TAPER of it, the gradient is scaled by distance / taper (so bounded), and zero on it."""
    from mkgrid.examples import SPIRAL_LINE_TAPER, _spiral3_gradient

    dens = example(6).density
    assert dens.has_gradient
    rng = np.random.default_rng(6)
    p = rng.uniform(-0.2, 1.2, (4000, 3))
    p[:40, :2] = (0.7, 0.5) + rng.uniform(-0.05, 0.05, (40, 2))  # close to the line, outside the taper
    dist = np.hypot(p[:, 0] - 0.7, p[:, 1] - 0.5)
    p = p[dist > 20 * SPIRAL_LINE_TAPER]
    eps = 1e-7
    fd = np.stack([(dens(p + eps * e) - dens(p - eps * e)) / (2 * eps) for e in np.eye(3)], axis=-1)
    g = dens.gradient(p)
    assert np.max(np.abs(g - fd) / (1 + np.abs(fd))) < 1e-6
    # inside the taper: the exact gradient (from a point just outside, along the same ray) times distance / taper
    direction = np.array([0.6, 0.8, 0.0])
    centre = np.array([0.7, 0.5, 0.55])
    near = centre + 0.25 * SPIRAL_LINE_TAPER * direction
    fd_near = np.array([(dens(near + 1e-9 * e) - dens(near - 1e-9 * e)) / 2e-9 for e in np.eye(3)])
    assert np.allclose(_spiral3_gradient(near[None])[0], 0.25 * fd_near, rtol=1e-4, atol=1e-6 * np.abs(fd_near).max())
    assert np.all(_spiral3_gradient(centre[None]) == 0.0)
    ring = centre + SPIRAL_LINE_TAPER * np.stack([np.cos(t := np.linspace(0, 2 * np.pi, 50)), np.sin(t),
                                                  0 * t], axis=-1) * np.linspace(1e-6, 1, 50)[:, None]
    assert np.all(np.isfinite(_spiral3_gradient(ring)))
    assert np.max(np.abs(_spiral3_gradient(ring))) < 100 / SPIRAL_LINE_TAPER


def test_quadrature_levels_from_four_panels_and_their_cached_nodes():
    """2-D starts at 4 panels of 10 Gauss points per axis: a smooth density ends after 40^2 + 80^2 evaluations
    with the 8-panel value (its error far below the estimate), one that needs finer panels goes on refining; the
    cached nodes of the first two rounds are read-only."""
    from mkgrid import density as density_module

    r = gauss_legendre_mass(lambda x, y: np.exp(x + 2 * y), 2)
    exact = (np.e - 1) * (np.e**2 - 1) / 2
    assert r.converged and r.evaluations == 40**2 + 80**2
    assert r.mass == pytest.approx(exact, rel=1e-14)
    narrow = gauss_legendre_mass(lambda x, y: 1 + np.exp(-((x - 0.3) ** 2 + (y - 0.6) ** 2) / 1e-4), 2)
    # the exact mass (the Gaussian lies well inside the square): 1 + pi * 1e-4
    assert narrow.converged and narrow.mass == pytest.approx(1 + np.pi * 1e-4, rel=1e-9)
    assert narrow.evaluations > 40**2 + 80**2
    (_, _, coords), (_, _, c_coords), _ = density_module._first_split(4, ((), ()), ((0.0, 1.0), (0.0, 1.0)), 10)
    assert coords[0].shape[0] == 16 and c_coords[0].shape[0] == 64  # boxes: 4^2, then their halves, 8^2
    assert all(not a.flags.writeable for a in (*coords, *c_coords))


@pytest.mark.parametrize("bad, kind", [(np.nan, "not finite"), (np.inf, "not finite"), (-np.inf, "not finite"),
                                       (0.0, "not positive"), (-1.0, "not positive")])
def test_one_bad_quadrature_node_is_found(bad, kind):
    """The values' quick test (minimum and maximum) passes to the full one wherever a node is bad."""
    dens = Density(lambda x, y: np.where((x > 0.49) & (x < 0.5) & (y > 0.49) & (y < 0.5), bad, 1.0), 2, name="hole")
    with pytest.raises(InputError, match=f"'hole' is {kind} at x=0.49.*quadrature node"):
        dens.mass()


def test_complex_values_are_refused_not_truncated():
    # NumPy's float conversion would drop the imaginary part with a ComplexWarning only
    d = Density(lambda x, y: 1 + x + 5j * y, 2)
    with pytest.raises(InputError, match=r"density '<lambda>' returned complex values \(dtype complex128\)"):
        d.evaluate(np.linspace(0, 1, 5), np.linspace(0, 1, 5))
    with pytest.raises(InputError, match="returned complex values"):
        mkgrid.solve(lambda x, y: 1 + x + 5j * y, n=8)
    real = Density(lambda x, y: (1 + x + 0j).real, 2)  # a real part taken by the caller is fine
    assert real.evaluate(np.array(0.5), np.array(0.0)) == 1.5


@pytest.mark.parametrize("gradient, message", [
    (lambda p: 1 / 0, r"gradient of density 'bump' failed on points shaped \(\d+, 2\): ZeroDivisionError"),
    (lambda p: np.ones(3), r"gradient of density 'bump' must return an array shaped like its points \(\d+, 2\), "
                           r"got \(3,\)"),
    (lambda p: np.full(p.shape, np.nan), r"gradient of density 'bump' is not finite at x=0, y=0 \(\d+ bad points\)"),
])
def test_a_bad_user_gradient_is_named(gradient, message):
    """A user's exact gradient is checked as the density is (before: a raw ZeroDivisionError, a numba TypingError,
    or linear_solver_failed)."""
    dens = Density(lambda x, y: 1 + x * y, 2, name="bump", gradient=gradient)
    with pytest.raises(InputError, match=message):
        mkgrid.solve(dens, n=8)


def test_a_good_user_gradient_is_used_as_given():
    exact = Density(lambda x, y: 1 + x * y, 2, gradient=lambda p: np.stack([p[..., 1], p[..., 0]], axis=-1))
    p = np.array([[0.25, 0.5], [1.0, 0.0]])
    assert np.array_equal(exact.gradient(p), [[0.5, 0.25], [0.0, 1.0]])
    assert mkgrid.solve(exact, n=8).converged


@pytest.mark.parametrize("points, message", [
    (np.array([0.1, 0.2, 0.3]), r"points must be shaped \(\.\.\., 2\), got \(3,\)"),
    (np.ones((5, 3)), r"points must be shaped \(\.\.\., 2\), got \(5, 3\)"),
    (np.ones((5, 1)), r"points must be shaped \(\.\.\., 2\), got \(5, 1\)"),
    ("abc", r"points must be an array of numbers shaped \(\.\.\., 2\)"),
])
def test_density_called_on_points_of_the_wrong_dimension_is_named(points, message):
    """Before: a third coordinate was silently ignored, a missing one an IndexError."""
    with pytest.raises(InputError, match=message):
        Density(lambda x, y: 1 + x * y, 2)(points)


@pytest.mark.parametrize("kwargs, message", [
    ({"known_mass": 0}, "density known_mass must be a finite number > 0, got 0"),
    ({"known_mass": float("inf")}, "density known_mass must be a finite number > 0, got inf"),
    ({"known_mass": -1}, "density known_mass must be a finite number > 0, got -1"),
    ({"known_mass": 10**400}, "density known_mass must be a finite number > 0, got 1000"),
    ({"scale": "x"}, "density scale must be a finite number > 0, got 'x'"),
    ({"mass_rtol": -1}, "density mass_rtol must be a finite number > 0, got -1"),
    ({"breakpoints": [0.5]}, "density breakpoints must be one sequence of numbers per axis (2), got [0.5]"),
    ({"breakpoints": [[0.5], [0.2], [0.1]]}, "density breakpoints must be 2 sequences (one per axis) of finite"),
    ({"breakpoints": [[float("nan")], []]}, "density breakpoints must be 2 sequences"),
    ({"thread_safe": "no"}, "density thread_safe must be True or False, got 'no'"),
    ({"name": 5}, "density name must be a string, got 5"),
    ({"mass_rtol": None}, "density mass_rtol must be a finite number > 0, got None"),
])
def test_density_arguments_are_checked(kwargs, message):
    """Before: ZeroDivisionError for known_mass=0 or inf, a positive function blamed for known_mass=-1,
    thread_safe='no' taken as True, breakpoints raising TypeError or accepted for the wrong number of axes."""
    import re

    with pytest.raises(InputError, match=re.escape(message)):
        Density(lambda x, y: 1 + x * y, 2, **kwargs)


def test_sampled_density_name_must_be_a_string():
    with pytest.raises(InputError, match="name must be a string, got 5"):
        Density.from_array(np.ones((5, 5)), name=5)


@pytest.mark.parametrize("function, message", [
    (lambda x, y: np.full(np.broadcast(x, y).shape, "1"), r"returned text, not numbers \(dtype <U1\)"),
    (lambda x, y: np.ma.masked_less(1 + x + 0 * y, 1.2), r"returned a masked array; fill the masked values"),
])
def test_a_density_returning_text_or_a_masked_array_is_named(function, message):
    """Before: the text "1" was read as the number 1, and the mask was dropped."""
    with pytest.raises(InputError, match=message):
        mkgrid.solve(function, n=8)


def test_complex_potentials_and_map_points_are_refused():
    """NumPy drops the imaginary part with only a ComplexWarning (complex density values were refused already)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = mkgrid.solve("1+x", n=8)
    with pytest.raises(InputError, match=r"initial_potential must be real, got complex values \(dtype complex128\)"):
        mkgrid.solve("1+x", n=8, initial_potential=np.zeros((9, 9)) + 0j)
    for call in (r.map, r.inverse_map):
        with pytest.raises(InputError, match="points must be real, got complex values"):
            call([0.5 + 0j, 0.5])


def test_legal_density_arguments_of_other_types_are_accepted():
    """An empty breakpoints sequence means none, a 0-d array is its number (both worked before the checks)."""
    f = lambda x, y: 1 + x * y  # noqa: E731
    assert Density(f, 2, breakpoints=[]).breakpoints == ((), ())
    assert Density(f, 2, breakpoints=()).breakpoints == ((), ())
    assert Density(f, 2, scale=np.array(2.0)).scale == 2.0
    assert Density(f, 2, known_mass=np.float32(1.25), mass_rtol=np.float64(1e-6)).mass_rtol == 1e-6
