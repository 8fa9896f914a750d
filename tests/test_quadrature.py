"""The adaptive mass quadrature (mkgrid.density.gauss_legendre_mass) against exact masses."""

import math

import numpy as np
import pytest
from scipy import integrate

from mkgrid import density as density_module
from mkgrid.density import Density, gauss_legendre_mass
from mkgrid.errors import InputError, MassQuadratureWarning


def _relerr(value, exact):
    return abs(value / exact - 1.0)


def test_polynomial_is_exact_after_the_first_split():
    """Degree 19 per axis is exact for 10 Gauss points: the first split changes nothing and ends it."""
    r = gauss_legendre_mass(lambda x, y: x**19 * y**7 + 1.0, 2)
    assert r.converged and r.evaluations == 40**2 + 80**2
    assert r.mass == pytest.approx(1 + 1 / 160, rel=1e-14)
    assert r.relative_error_estimate < 1e-13


def test_product_of_1d_functions_on_a_non_unit_box():
    box = ((-1.0, 2.0), (0.5, 3.0))
    r = gauss_legendre_mass(lambda x, y: np.exp(x) * (2 + np.sin(3 * y)), 2, box=box)
    exact = (math.e**2 - math.exp(-1)) * (2 * 2.5 + (math.cos(1.5) - math.cos(9.0)) / 3)
    assert r.converged
    assert _relerr(r.mass, exact) <= max(r.relative_error_estimate, 1e-15) and r.relative_error_estimate < 1e-8


def test_step_on_a_breakpoint_is_exact():
    r = gauss_legendre_mass(lambda x, y, z: np.where(x > 0.3, 2.0, 1.0) + 0 * y * z, 3,
                            breakpoints=[(0.3,), (), ()])
    assert r.converged and r.mass == pytest.approx(1.7, rel=1e-14)
    assert r.evaluations == 9 * 80 * 10**3  # the breakpoint cuts a panel: 5 x 4 x 4 boxes, then their halves


def test_step_off_the_breakpoints_refines_along_its_normal_only():
    """A jump at x = 1/3 that no breakpoint declares: halved in x only, the estimate above the true error."""
    r = gauss_legendre_mass(lambda x, y: np.where(x < 1 / 3, 1.0, 2.0) + 0 * y, 2)
    assert r.converged
    assert _relerr(r.mass, 5 / 3) <= r.relative_error_estimate < 1e-8
    assert r.evaluations < 100_000


def _cos2theta_mass(box, centre):
    """Mass of cos(2 theta) about ``centre`` over a 2-D box: the y integral in closed form
    (2 X atan(Y / X) - Y), the x integral by quad."""
    (a1, b1), (a2, b2) = box
    cx, cy = centre
    lo, hi = a2 - cy, b2 - cy

    def inner(X):
        if X == 0:
            return -(hi - lo)
        return 2 * X * (math.atan(hi / X) - math.atan(lo / X)) - (hi - lo)

    value, _ = integrate.quad(inner, a1 - cx, b1 - cx, points=[0.0], epsabs=1e-15, epsrel=1e-14, limit=200)
    return value


def _cos2theta(cx, cy):
    def f(x, y, z=None):
        X, Y = x - cx, y - cy
        r2 = X * X + Y * Y
        c = np.where(r2 > 0, (X * X - Y * Y) / np.where(r2 > 0, r2, 1.0), 1.0)
        return 2.0 + c + (0.0 if z is None else 0 * z)
    return f


@pytest.mark.parametrize("breakpoints", [[(0.6,), (0.45,)], None])
def test_point_singular_2d(breakpoints):
    """2 + cos(2 theta) about (0.6, 0.45): bounded, its value depends on the direction at the point."""
    exact = 2.0 + _cos2theta_mass(((0, 1), (0, 1)), (0.6, 0.45))
    r = gauss_legendre_mass(_cos2theta(0.6, 0.45), 2, breakpoints=breakpoints)
    assert r.converged
    assert _relerr(r.mass, exact) <= r.relative_error_estimate < 1e-8
    assert r.evaluations < 400_000  # uniform doubling stopped unconverged after 8.7 M


def test_line_singular_3d_is_not_refined_along_the_line():
    """2 + cos(2 theta) about the line x = 0.6, y = 0.45 of the box (0, 1) x (0, 1) x (0, 2): refined in x and
    y only, so far fewer evaluations than one uniform level of the old scheme's last (32^3 panels, 33 M)."""
    box = ((0.0, 1.0), (0.0, 1.0), (0.0, 2.0))
    exact = 2 * (2.0 + _cos2theta_mass(box[:2], (0.6, 0.45)))
    calls = []

    def f(x, y, z):
        calls.append((x, z))
        return _cos2theta(0.6, 0.45)(x, y, z)

    r = gauss_legendre_mass(f, 3, breakpoints=[(0.6,), (0.45,), ()], box=box)
    assert r.converged
    assert _relerr(r.mass, exact) <= r.relative_error_estimate < 1e-8
    assert r.evaluations < 2_000_000
    # distinct Gauss points: z at most one halving past the first split's 8 panels, x refined much further
    x = np.unique(np.round(np.concatenate([np.ravel(c[0]) for c in calls]), 12))
    z = np.unique(np.round(np.concatenate([np.ravel(c[1]) for c in calls]), 12))
    assert z.size <= 16 * 10 < x.size


def test_ball_indicator_estimate_is_honest_within_the_budget():
    """1 + indicator of a disc: its mass is 1 + pi r^2; a curve of jumps cannot meet 1e-8 within a small
    budget, and the estimate still bounds the error."""
    exact = 1 + math.pi * 0.3**2
    r = gauss_legendre_mass(lambda x, y: 1.0 + (((x - 0.5) ** 2 + (y - 0.45) ** 2) < 0.09), 2,
                            max_evaluations=300_000)
    assert not r.converged and r.evaluations <= 300_000
    assert _relerr(r.mass, exact) <= r.relative_error_estimate
    assert r.relative_error_estimate < 1e-3


def test_budget_exhausted_warns_from_density_mass(monkeypatch):
    monkeypatch.setitem(density_module.MAX_EVALUATIONS, 2, 50_000)
    dens = Density(lambda x, y: 1.0 + (((x - 0.5) ** 2 + (y - 0.45) ** 2) < 0.09), 2, name="disc")
    with pytest.warns(MassQuadratureWarning, match="disc"):
        r = dens.mass()
    assert not r.converged and r.evaluations <= 50_000
    assert _relerr(r.mass, 1 + math.pi * 0.09) <= r.relative_error_estimate


@pytest.mark.parametrize("bad, kind", [(np.nan, "not finite"), (0.0, "not positive"), (-2.0, "not positive")])
def test_bad_value_in_a_refined_box_is_named(bad, kind):
    """A bad value that only the refinement reaches (near a jump that forces halving) names its node."""
    def f(x, y):
        out = np.where(x < 1 / 3, 1.0, 2.0) + 0 * y
        return np.where((np.abs(x - 1 / 3) < 1e-3) & (y > 0.9), bad, out)

    where = r"at x=0\.33[0-9]*, y=0\.9[0-9]* \(a quadrature node\)"
    with pytest.raises(InputError, match=rf"'odd' is {kind} {where}: value {bad!r}"):
        Density(f, 2, name="odd").mass()


def test_mass_is_cached_across_copies_on_one_box():
    calls = []

    def f(x, y):
        calls.append(x.size)
        return 1 + x * y

    dens = Density(f, 2)
    box = ((0.0, 2.0), (0.0, 1.0))
    first = dens.on_box(box).mass()
    n = len(calls)
    second = dens.on_box(box).mass()
    assert len(calls) == n and second is first
    assert first.mass == pytest.approx(2 + 1.0, rel=1e-14)
    dens.on_box(((0.0, 1.0), (0.0, 1.0))).mass()  # another box: computed
    assert len(calls) > n
