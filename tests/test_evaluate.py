"""The compiled, serial kernels of one evaluation (mkgrid._evaluate) against the NumPy references they replace."""

import importlib.util

import numpy as np
import pytest

from mkgrid.averaging import FACE_STEEPNESS, POINT_LIMIT, STEEP_LIMIT, DualCellAverage, central_hessian
from mkgrid.controls import optimal_controls
from mkgrid.density import Density
from mkgrid.grid import Grid
from mkgrid.solvers.problem import Problem
from mkgrid.stencils import gradient, second_differences

pytestmark = pytest.mark.skipif(importlib.util.find_spec("numba") is None,
                                reason="numba is not installed (pip install numba)")

# 2-D and 3-D, square and unequal cells, unit and other boxes
GRIDS = [
    ((12, 12), None),
    ((9, 14), ((0.0, 3.0), (-1.0, 0.5))),
    ((6, 6, 6), None),
    ((5, 8, 4), ((0.0, 2.0), (0.0, 1.0), (1.0, 1.5))),
]


def _grid(cells, box):
    return Grid(cells, len(cells), box)


def _potential(g: Grid, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = g.to_unit(g.points)
    smooth = 0.02 * np.prod(np.cos(np.pi * x), axis=-1)
    return smooth + 1e-3 * rng.standard_normal(g.shape)


@pytest.mark.parametrize("cells,box", GRIDS)
def test_differences_equal_the_numpy_stencils(cells, box):
    from mkgrid import _evaluate

    g = _grid(cells, box)
    v = _potential(g, 0)
    vertices, diag, cp, cm = _evaluate.differences(v, g.coordinates, _evaluate.spacing_constants(g.spacing))
    ref_diag, ref_cp, ref_cm = second_differences(v, g.spacing)
    # the same operations in the same order: equal to the last bit
    assert np.array_equal(vertices, g.points + gradient(v, g.spacing))
    assert np.array_equal(diag, ref_diag)
    assert np.array_equal(cp, ref_cp)
    assert np.array_equal(cm, ref_cm)


def test_differences_flag_a_non_finite_potential():
    from mkgrid import _evaluate

    g = Grid(8, 2)
    v = np.zeros(g.shape)
    v[3, 5] = np.nan
    assert _evaluate.differences(v, g.coordinates, _evaluate.spacing_constants(g.spacing)) is None


@pytest.mark.parametrize("dim", [2, 3])
def test_serial_controls_equal_the_numpy_reference(dim):
    from mkgrid import _evaluate

    rng = np.random.default_rng(dim)
    n, P = 4000, dim * (dim - 1) // 2
    diag = rng.normal(0, 0.3, (n, dim))
    cp = rng.normal(0, 0.3, (n, P))
    cm = cp + rng.normal(0, 0.1, (n, P))
    cm[: n // 10] = cp[: n // 10]
    f = rng.uniform(0.2, 4.0, n)
    fast = _evaluate.controls(diag, cp, cm, f)
    ref = optimal_controls(diag, cp, cm, f, kernels="numpy")
    compiled = optimal_controls(diag, cp, cm, f, kernels="numba")
    assert ref.constrained.any()
    assert np.max(np.abs(fast.value - ref.value)) < 1e-13
    assert np.array_equal(fast.constrained, ref.constrained)
    assert np.max(np.abs(fast.source - ref.source)) < 1e-13
    # the parallel kernel it shares its arithmetic with: equal to the last bit
    assert np.array_equal(fast.value, compiled.value)
    assert np.array_equal(fast.controls, compiled.controls)
    assert np.array_equal(fast.hessian, compiled.hessian)
    assert np.max(np.abs(fast.source - compiled.source)) <= 4e-16 * np.max(np.abs(compiled.source))


def _rough_density(dim, seed):
    """A density with a steep face layer, a peak and ripples: faces, screening and its growth all active."""
    rng = np.random.default_rng(seed)
    c = rng.uniform(0.3, 0.7, dim)

    def fn(*x):
        r2 = sum((xi - ci) ** 2 for xi, ci in zip(x, c))
        return 1 + 40 * x[0] + 300 * np.exp(-r2 / 0.01) + 0.3 * np.sin(9 * x[-1])

    return Density(fn, dim)


@pytest.mark.parametrize("cells,box", GRIDS)
def test_screening_equals_the_numpy_reference(cells, box):
    from mkgrid import _evaluate

    g = _grid(cells, box)
    dens = _rough_density(g.dim, 1)
    avg = DualCellAverage(g, dens)
    rho = dens(g.points + 0.01 * np.sin(7 * g.points))
    flat, delta0 = avg._screened_numpy(rho)
    fast_flat, fast_delta0 = _evaluate.screen(rho, avg.delta0, avg.face_delta0, FACE_STEEPNESS, avg.screen)
    assert 0 < flat.size < g.size  # some vertices screened, not all
    assert np.array_equal(fast_flat, flat)
    assert np.array_equal(fast_delta0, delta0)
    assert np.array_equal(avg._screened(rho)[0], flat)


@pytest.mark.parametrize("cells,box", GRIDS)
def test_gauss_points_equal_the_numpy_offsets(cells, box):
    from mkgrid import _evaluate
    from mkgrid.averaging import _offsets

    g = _grid(cells, box)
    v = _potential(g, 2)
    vertices, diag, cp, cm = _evaluate.differences(v, g.coordinates, _evaluate.spacing_constants(g.spacing))
    avg = DualCellAverage(g, _rough_density(g.dim, 2))
    rows = np.arange(0, g.size, 3)
    xi = avg._nodes(rows)
    points, hessians, _ = _evaluate.gauss_points(vertices, diag, cp, cm, rows, avg._table, g.spacing)
    flat = [a.reshape(-1, a.shape[-1])[rows] for a in (diag, cp, cm)]
    ref_h = central_hessian(*flat)
    assert np.array_equal(hessians, ref_h)
    assert np.array_equal(points, vertices.reshape(-1, g.dim)[rows] + _offsets(ref_h, xi, g.spacing))


@pytest.mark.parametrize("cells,box", GRIDS)
def test_monotone_sum_equals_the_numpy_reference(cells, box):
    from mkgrid import _evaluate

    g = _grid(cells, box)
    prob = Problem(g, _rough_density(g.dim, 3).normalized(), average=True)
    st = prob.evaluate(_potential(g, 3))
    A = st.field.controls
    rng = np.random.default_rng(3)
    d = g.dim
    where = np.sort(rng.choice(g.size, g.size // 2, replace=False))
    c = rng.normal(0, 0.3, (where.size, d, d))
    c = 0.5 * (c + np.swapaxes(c, -1, -2))
    ref = prob._monotone_sum_numpy(A, (where, c))
    fast = _evaluate.monotone_sum(A, where, c, prob._scale2, prob._scaled)
    changed = np.any(ref != A, axis=(-1, -2))
    assert 0 < changed.sum() < where.size  # some corrections taken in full or in part, some refused
    assert np.array_equal(fast, ref)
    assert np.array_equal(prob._monotone_sum(A, (where, c)), ref)


def test_inside_equals_the_numpy_test():
    from mkgrid import _evaluate

    rng = np.random.default_rng(5)
    lower, upper = np.array([0.0, -1.0]), np.array([2.0, 1.0])
    for _ in range(50):
        p = rng.uniform(-0.02, 1.0, (30, 2)) * [2.0, 1.0]
        if rng.random() < 0.3:
            p[rng.integers(30)] = np.nan
        expected = bool(np.all((p >= lower) & (p <= upper)))
        assert _evaluate.inside(p, lower, upper) is expected
    assert _evaluate.inside(np.zeros((0, 2)), lower, upper) is False


@pytest.mark.parametrize("cells,box", GRIDS)
def test_compiled_problem_equals_the_numpy_problem(cells, box):
    """Problem.evaluate and the Newton matrix with every compiled kernel against the NumPy paths."""
    g = _grid(cells, box)
    dens = _rough_density(g.dim, 4).normalized()
    fast = Problem(g, dens, average=True)
    ref = Problem(g, dens, average=True)
    ref._constants, ref._serial = None, False  # the NumPy stencils, the reference controls
    ref.averager.compiled = False
    v = _potential(g, 4)
    a, b = fast.evaluate(v), ref.evaluate(v)
    assert np.array_equal(a.vertices, b.vertices)
    assert np.max(np.abs(a.value - b.value)) <= 1e-13 * np.max(np.abs(b.value))
    assert np.max(np.abs(a.rho - b.rho)) <= 1e-13 * np.max(b.rho)
    Ka, Kb = fast.matrix(a, drift=True, pin=True), ref.matrix(b, drift=True, pin=True)
    assert np.max(np.abs((Ka - Kb).toarray())) <= 1e-12 * np.max(np.abs(Kb.data))


def test_single_threaded_restores_the_thread_count():
    import numba

    from mkgrid import _evaluate

    before = numba.get_num_threads()
    with _evaluate.single_threaded(100):
        assert numba.get_num_threads() == 1
    assert numba.get_num_threads() == before
    with _evaluate.single_threaded(_evaluate.SERIAL_BELOW):
        assert numba.get_num_threads() == before


@pytest.mark.parametrize("cells,box", GRIDS)
def test_blend_and_drift_equal_the_numpy_averaging(cells, box):
    """The dual-cell density and its linearisation, compiled, against the NumPy DualCellAverage and
    Problem._linearisation."""
    g = _grid(cells, box)
    dens = _rough_density(g.dim, 6).normalized()
    fast = Problem(g, dens, average=True)
    ref = Problem(g, dens, average=True)
    ref.averager.compiled = False
    v = _potential(g, 6)
    a, b = fast.evaluate(v), ref.evaluate(v)
    assert 0 < a.dual.screened.size < g.size and a.dual.averaged > 0
    assert np.array_equal(a.dual.screened, b.dual.screened)
    assert a.dual.averaged == b.dual.averaged
    for name in ("centre", "mean", "hessians", "points"):
        assert np.array_equal(getattr(a.dual, name), getattr(b.dual, name)), name
    assert np.max(np.abs(a.dual.value - b.dual.value)) <= 1e-14 * np.max(b.dual.value)
    # the blend's delta0 (steep faces: below the interior's) and weights, each computed by its own code
    assert np.max(np.abs(a.dual.delta0 - b.dual.delta0)) <= 1e-14
    assert a.dual.delta0.min() < 0.9 * fast.averager.delta0
    for x, y in zip(a.dual.weights, b.dual.weights):
        assert x.shape == y.shape and np.max(np.abs(x - y)) <= 1e-12 * np.max(np.abs(y))
    # the same state into both linearisations: the compiled drift against the NumPy derivatives
    beta, (rows, C) = fast._linearisation(a)
    ref_beta, (ref_rows, ref_C) = ref._linearisation(a)
    assert np.array_equal(rows, ref_rows)
    assert np.max(np.abs(beta - ref_beta)) <= 1e-13 * np.max(np.abs(ref_beta))
    assert np.max(np.abs(C - ref_C)) <= 1e-13 * max(np.max(np.abs(ref_C)), 1e-300)
    assert np.abs(ref_C).max() > 0


def test_blend_of_values_that_underflow_or_vanish_gives_zero_not_an_exception():
    """A point value of 1e-170 (its square underflows), a subnormal one, and a Gauss mean of 0 (a diverging
    iterate's points): no warning or ZeroDivisionError, compiled and with NumPy alike; the first two blend as any
    other, the zero mean gives rho = 0 with zero weights, and Problem.evaluate then decides whose fault it is
    (tests/test_hard_densities.py)."""
    import warnings

    from mkgrid import _evaluate

    g = Grid(4, 2)
    avg = DualCellAverage(g, Density(lambda x, y: 1 + x, 2))
    rho = np.ones(g.shape)
    rows = np.array([0, 1, 2, 3, 12])  # corner, face, face, face, interior
    rho.reshape(-1)[rows] = [1e-170, 5e-320, 1.0, 1e-300, 1.0]
    values = np.ones((4, rows.size))
    values[:, 0] = [1e-170, 2e-170, 1e-170, 2e-170]  # a steep corner of tiny values
    values[:, 2] = 0.0  # a mean of 0
    values[:, 3] = [1e-4, 2e-4, 1e-4, 2e-4]  # 1e-300 beside 1e-4: the steepness overflows, its limit is taken
    values[:, 4] = [0.9, 1.1, 0.95, 1.2]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        a_rho, b_rho = rho.copy(), rho.copy()
        a = _evaluate.blend(a_rho, rows, values, 0.3, 0.05, FACE_STEEPNESS, (STEEP_LIMIT, POINT_LIMIT))
        b = avg._blend_numpy(b_rho, rows, values)
    assert np.all(np.isfinite(a_rho)) and np.array_equal(a_rho == 0, b_rho == 0)
    assert list(np.flatnonzero(a_rho.reshape(-1) == 0)) == [2]  # the zero mean
    assert 1e-170 < a_rho.reshape(-1)[0] < 2e-170  # the tiny steep corner: between its point value and its mean
    assert 0.9 < a_rho.reshape(-1)[1] < 1.0  # a subnormal point value beside a mean of 1: the mean takes over
    assert a[3][0] < 0.3  # the tiny corner still reads as steep: relative, not absolute
    assert a[3][3] == b[3][3] == 0.05 and 1e-4 < a_rho.reshape(-1)[3] < 2e-4  # the steep limit: face_delta0
    for x, y in zip(a[4], b[4]):
        assert np.all(np.isfinite(x)) and np.allclose(x, y, rtol=1e-12, atol=0)
        assert np.all(x[..., 2] == 0)
    assert np.allclose(a_rho, b_rho, rtol=1e-13, atol=0)
