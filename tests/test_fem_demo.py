"""The finite-element demonstration (examples/poisson_layer.py): the adapted grid beats the uniform one, and the
manufactured solution is right."""

import importlib.util
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("skfem")

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "poisson_layer.py"


@pytest.fixture(scope="module")
def demo():
    spec = importlib.util.spec_from_file_location("poisson_layer", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("poisson_layer", module)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def outcome(demo):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return demo.run(64)


def test_source_is_minus_laplacian(demo):
    """f against a centred finite-difference Laplacian of u, at random points (independent of the FE code)."""
    rng = np.random.default_rng(7)
    x, y = rng.random((2, 4000))
    h = 1e-4
    u = demo.exact
    lap = (u(x + h, y) + u(x - h, y) + u(x, y + h) + u(x, y - h) - 4.0 * u(x, y)) / h ** 2
    f = demo.source(x, y)
    # truncation ~ h^2 a^4 / 12 ~ 5e-3, rounding ~ eps / h^2 ~ 2e-8 (relative to |f| up to ~4e3)
    assert np.max(np.abs(-lap - f)) < 1e-4 * np.max(np.abs(f))
    assert np.max(np.abs(f)) > 1e3  # the layer is in the data


def test_l2_error_quadrature(demo):
    """The error quadrature integrates a known function exactly enough and does not depend on its refinement."""
    p, t = demo.triangulate(demo.uniform_vertices(8))
    zero = np.zeros(len(p))
    # ||tanh(a phi)||^2 by a fine tensor Gauss rule on the unit square
    g, w = np.polynomial.legendre.leggauss(400)
    g, w = 0.5 * (g + 1.0), 0.5 * w
    X, Y = np.meshgrid(g, g, indexing="ij")
    reference = np.sqrt(np.sum(np.outer(w, w) * demo.exact(X, Y) ** 2))
    assert demo.l2_error(p, t, zero, split=8, order=19) == pytest.approx(reference, rel=1e-9)
    q, s = demo.triangulate(demo.uniform_vertices(64))
    uh = demo.solve_poisson(q, s)
    assert demo.l2_error(q, s, uh) == pytest.approx(demo.l2_error(q, s, uh, split=3, order=19), rel=1e-8)


def test_uniform_p1_converges_at_order_two(demo):
    """Manufactured solution: the uniform P1 error falls at order 2 (the same code, a milder layer a = 10, so that
    32..128 cells are in the asymptotic range; at a = 50 the error must still fall at every refinement)."""
    ns = (32, 64, 128)
    errors = demo.uniform_errors(ns, a=10.0)
    order = demo.fitted_order(ns, errors)
    assert abs(order - 2.0) < 0.1, (errors, order)
    sharp = demo.uniform_errors((16, 32, 64))
    assert sharp[0] > sharp[1] > sharp[2]
    assert 1.0 < demo.fitted_order((32, 64), sharp[1:]) < 2.2


def test_adapted_grid_beats_uniform(outcome):
    uniform, adapted = outcome["uniform"], outcome["adapted"]
    assert adapted["l2"] * 5.0 <= uniform["l2"], (uniform["l2"], adapted["l2"])
    assert outcome["ratio"] == pytest.approx(uniform["l2"] / adapted["l2"])
    step = outcome["steps"][0]
    assert step["status"] == "converged"


def test_adapted_mesh_is_valid(demo, outcome):
    uniform, adapted = outcome["uniform"], outcome["adapted"]
    assert adapted["points"].shape == uniform["points"].shape == (65 * 65, 2)
    assert adapted["triangles"].shape == uniform["triangles"].shape == (2 * 64 * 64, 3)
    areas = demo.signed_areas(adapted["points"], adapted["triangles"])
    assert np.all(areas > 0)
    assert np.sum(areas) == pytest.approx(1.0, rel=1e-12)
    # the grid did move: the smallest triangle is far below the uniform one (1 / 8192)
    assert areas.min() < 0.25 / (2 * 64 * 64)
    # boundary vertices stay on the boundary
    P = adapted["points"]
    on = (np.isclose(P, 0.0, atol=1e-12) | np.isclose(P, 1.0, atol=1e-12)).any(axis=1)
    assert on.sum() == 4 * 64


def test_missing_skfem_names_the_extra(demo, monkeypatch):
    monkeypatch.setitem(sys.modules, "skfem", None)  # import skfem now raises ImportError
    with pytest.raises(ImportError, match=r"mkgrid\[fem\]"):
        demo.run(8)
