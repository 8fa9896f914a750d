"""Monitor functions (mkgrid.monitors): definitions, automatic alpha, smoothing, inputs, errors."""

import logging
import math
import warnings

import numpy as np
import pytest

import mkgrid
from mkgrid import monitors
from mkgrid.errors import InputError, MassQuadratureWarning
from mkgrid.monitors import MONITORS, arc_length, curvature, gradient

LAYER = "tanh(20*(x - 0.5))"


def layer(x, y):
    return np.tanh(20 * (x - 0.5))


def gauss_mass(density, nodes=400):
    """Integral of a density that depends on x only, over the unit square: composite Gauss-Legendre in x."""
    t, w = np.polynomial.legendre.leggauss(8)
    edges = np.linspace(0.0, 1.0, nodes + 1)
    a, b = edges[:-1, None], edges[1:, None]
    x = (0.5 * (b - a) * t + 0.5 * (a + b)).ravel()
    wx = (0.5 * (b - a) * w).ravel()
    return float(np.sum(density.evaluate(x, np.full_like(x, 0.37)) * wx))


def test_registry():
    assert set(MONITORS) == {"arc-length", "gradient", "curvature"}
    assert MONITORS["arc-length"] is arc_length


@pytest.mark.parametrize("monitor", [arc_length, gradient])
def test_constant_gradient_gives_a_uniform_density_and_the_identity_map(monitor):
    d = monitor("x")
    p = np.random.default_rng(1).random((500, 2))
    values = d(p)
    assert np.ptp(values) < 1e-12 * values.mean()
    assert d.share == pytest.approx(0.5, abs=1e-12)
    result = mkgrid.solve(d, n=16)
    assert result.converged
    assert np.max(np.abs(result.vertices - mkgrid.Grid(16, 2).points)) < 1e-10


def test_constant_f_gives_m_one_with_a_note(caplog):
    with caplog.at_level(logging.WARNING, logger="mkgrid.monitors"):
        d = gradient("2.5 + 0*x")
        c = curvature("x + 2*y")  # linear: no curvature
    assert "uniform grid" in caplog.text and "||D^2 f||_F = 0" in caplog.text
    p = np.random.default_rng(2).random((100, 2))
    assert np.allclose(d(p), 1.0, rtol=1e-14, atol=0) and np.allclose(c(p), 1.0, rtol=1e-14, atol=0)
    assert d.share == 0.0


@pytest.mark.parametrize("monitor", [arc_length, gradient, curvature])
@pytest.mark.parametrize("smooth", [None, 0.0])
def test_layer_depends_on_x_only_and_alpha_meets_the_share(monitor, smooth):
    d = monitor(LAYER, smooth=smooth)
    X, Y = np.meshgrid(np.linspace(0, 1, 101), np.linspace(0, 1, 11), indexing="ij")
    values = d.evaluate(X, Y)
    assert np.max(np.ptp(values, axis=1)) < 1e-10 * values.max()
    assert values.max() > 3.0  # adapted: the layer is dense
    # share of the mass on the feature, from an independent quadrature of the returned density
    share = 1.0 - 1.0 / gauss_mass(d)
    assert share == pytest.approx(0.5, abs=1e-6)
    assert d.share == pytest.approx(0.5, abs=1e-9)


def test_share_parameter_and_gradient_alpha_closed_form():
    # M = 1 + alpha |f'|: alpha = s/(1-s) / integral |f'|, and integral |f'| = tanh(10) - tanh(-10)
    total = 2.0 * math.tanh(10.0)
    for share in (0.5, 0.2, 0.8):
        d = gradient(LAYER, share=share, smooth=0.0)
        assert d.alpha == pytest.approx(share / (1 - share) / total, rel=1e-4)
        assert 1.0 - 1.0 / gauss_mass(d) == pytest.approx(share, abs=1e-6)


def test_given_alpha_and_the_monitor_formulas():
    a = 0.3
    x = np.array([0.05, 0.2, 0.35, 0.45, 0.55, 0.65, 0.8, 0.95])  # not 0.5: |f''| has a kink there
    y = np.full_like(x, 0.5)
    fx = 20 / np.cosh(20 * (x - 0.5)) ** 2
    fxx = -800 * np.tanh(20 * (x - 0.5)) / np.cosh(20 * (x - 0.5)) ** 2
    for monitor, expected in ((arc_length, np.sqrt(1 + a * fx**2)), (gradient, 1 + a * np.abs(fx)),
                              (curvature, 1 + a * np.abs(fxx))):
        d = monitor(LAYER, alpha=a, smooth=0.0, samples=513)
        assert d.alpha == a
        assert np.allclose(d.evaluate(x, y), expected, rtol=2e-3), monitor.__name__
        assert d(np.array([0.5, 0.5])) >= d.floor


def test_smoothing_lowers_the_contrast():
    contrasts = []
    for smooth in (0.0, 2.0, 8.0):
        d = arc_length("tanh(50*(y - 0.5 - 0.2*sin(2*pi*x)))", alpha=0.2, smooth=smooth)
        values = d.spline.coefficients
        contrasts.append(values.max() / values.min())
    assert contrasts[0] > contrasts[1] > contrasts[2]
    assert monitors.default_smooth((257, 257)) == pytest.approx(monitors.SMOOTH * 256)


def test_inputs_agree():
    expression = "sin(2*pi*x)*cos(pi*y) + x*y"

    def f(x, y):
        return np.sin(2 * np.pi * x) * np.cos(np.pi * y) + x * y

    X, Y = np.meshgrid(np.linspace(0, 1, 65), np.linspace(0, 1, 65), indexing="ij")
    samples = f(X, Y)
    points = np.stack([X.ravel(), Y.ravel()], axis=-1)
    p = np.random.default_rng(3).random((300, 2))
    for monitor in (arc_length, gradient, curvature):
        made = [monitor(expression, samples=65), monitor(f, samples=65), monitor(samples),
                monitor((points, samples.ravel()), samples=65)]
        reference = made[0](p)
        for d in made[1:]:
            assert np.allclose(d(p), reference, rtol=1e-9), (monitor.__name__, d.name)
        assert made[1].name == f"{made[1].monitor} monitor of f"


def test_array_resampling_and_box():
    box = ((0.0, 2.0), (0.0, 1.0))
    X, Y = np.meshgrid(np.linspace(0, 2, 65), np.linspace(0, 1, 33), indexing="ij")
    d = gradient(np.tanh(10 * (X - 1.0)), box=box)
    assert d.box == box
    assert d.spline.coefficients.shape == (65, 33)
    e = gradient(np.tanh(10 * (X - 1.0)), box=box, samples=(129, 65))
    assert e.spline.coefficients.shape == (129, 65)
    f = gradient("tanh(10*(x - 1))", box=box, samples=33)
    assert f.spline.coefficients.shape == (65, 33)  # square lattice cells, 33 samples on the short side


def test_three_d():
    d = arc_length("tanh(10*(x - 0.5)) + 0*y*z", dim=3, samples=17)
    assert d.dim == 3
    X, Y, Z = np.meshgrid(np.linspace(0, 1, 9), np.linspace(0, 1, 5), np.linspace(0, 1, 5), indexing="ij")
    values = d.evaluate(X, Y, Z)
    assert np.max(np.ptp(values.reshape(9, -1), axis=1)) < 1e-10 * values.max()
    assert d.share == pytest.approx(0.5, abs=1e-9)


def test_solve_with_a_monitor_concentrates_cells_at_the_layer():
    d = arc_length(LAYER)
    with warnings.catch_warnings():
        warnings.simplefilter("error", MassQuadratureWarning)
        result = mkgrid.solve(d, n=16)
    assert result.converged
    x = result.vertices[:, 8, 0]
    widths = np.diff(x)
    assert widths[7] < 0.5 / 16 and widths[0] > 1.0 / 16  # small at x = 0.5, large away from it


# -- errors ------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kw, words", [
    ({"alpha": 0.0}, "alpha must be a finite number > 0"),
    ({"alpha": -1.0}, "alpha must be"),
    ({"alpha": float("nan")}, "alpha must be"),
    ({"alpha": float("inf")}, "alpha must be"),
    ({"alpha": "1"}, "alpha must be"),
    ({"alpha": True}, "alpha must be"),
    ({"share": 0.0}, "share must be a number strictly between 0 and 1"),
    ({"share": 1.0}, "share must be"),
    ({"share": float("nan")}, "share must be"),
    ({"smooth": -1.0}, "smooth must be a finite number >= 0"),
    ({"smooth": (1.0, 2.0, 3.0)}, "smooth must be one number or one per axis"),
    ({"samples": 2}, "samples must be an integer >= 3"),
    ({"samples": 10.5}, "samples must be"),
    ({"samples": 10**9}, r"samples \(1000000000, 1000000000\) is a lattice of 1e\+18 samples.*reduce samples"),
    ({"smooth": 1e6}, r"smooth = 1e\+06 sample cells is wider than the lattice \(256 cells"),
    ({"dim": 4}, "dim must be 2 or 3"),
    ({"box": ((0, 1), (1, 0))}, "upper bound"),
])
def test_bad_parameters(kw, words):
    with pytest.raises(InputError, match=words):
        gradient(LAYER, **kw)


def test_bad_f():
    cases = [
        (lambda: gradient("x +"), "does not parse"),
        (lambda: gradient("w"), "unknown name"),
        (lambda: gradient(lambda x, y: 1 / 0), "f '<lambda>' failed when evaluated .ZeroDivisionError"),
        (lambda: gradient(lambda x, y: np.log(x)), "not finite at x=0, y=0"),
        (lambda: gradient(lambda x, y: x + 1j * y), "returned complex values .*complex128"),
        (lambda: gradient(3), "f must be an expression string"),
        (lambda: gradient(np.array([[1.0, np.nan], [1.0, 1.0]])), "f has 1 NaN sample"),
        (lambda: gradient(np.ones(4)), "f must be a 2-D or 3-D array"),
        (lambda: gradient(np.ones((4, 4)), dim=3), "f is a 2-D array"),
        (lambda: gradient((np.random.default_rng(0).random((9, 2)), np.ones(8))), "values must be shaped"),
        (lambda: gradient((np.random.default_rng(0).random((9, 2)), np.ones(9)), dim=3), "points are 2-D"),
    ]
    for call, words in cases:
        with pytest.raises(InputError, match=words):
            call()
