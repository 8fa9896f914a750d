"""GridMap: the grid's map interpolated between the vertices, its Jacobian and its inverse.

Reference values come from closed-form maps (separable 1-D rearrangements and
:func:`mkgrid.examples.exact_map`) evaluated here, never from GridMap itself.
"""

import warnings

import numpy as np
import pytest

from mkgrid import mapping
from mkgrid.errors import ConvergenceWarning, InputError
from mkgrid.examples import exact_map
from mkgrid.grid import Grid
from mkgrid.mapping import FoldedMapWarning, GridMap

# ---------------------------------------------------------------------------
# closed-form maps of a box onto itself (faces onto faces)
# ---------------------------------------------------------------------------


def sine(c):
    """g(x) = x + c L/(2 pi) sin(2 pi (x - a)/L): monotone for |c| < 1, g(a) = a, g(b) = b."""
    def g(x, a, b):
        L = b - a
        return x + c * L / (2 * np.pi) * np.sin(2 * np.pi * (x - a) / L)

    def dg(x, a, b):
        return 1 + c * np.cos(2 * np.pi * (x - a) / (b - a))

    def ginv(y, a, b):
        x = y.copy()
        for _ in range(60):
            x = x - (g(x, a, b) - y) / dg(x, a, b)
        return x
    return g, dg, ginv


def expo(kappa):
    """g(x) = a + L (exp(kappa s) - 1)/(exp(kappa) - 1), s = (x - a)/L: compresses near a by kappa/(e^kappa - 1)."""
    def g(x, a, b):
        L = b - a
        return a + L * np.expm1(kappa * (x - a) / L) / np.expm1(kappa)

    def dg(x, a, b):
        return kappa * np.exp(kappa * (x - a) / (b - a)) / np.expm1(kappa)

    def ginv(y, a, b):
        L = b - a
        return a + L * np.log1p((y - a) / L * np.expm1(kappa)) / kappa
    return g, dg, ginv


def ramp(K):
    """The ramp of docs/hard-densities.md on the unit interval: x'(s) = (sqrt(1 + 2Ks(1 + K/2)) - 1)/K."""
    def g(x, a, b):
        return (np.sqrt(1 + 2 * K * x * (1 + K / 2)) - 1) / K

    def dg(x, a, b):
        return (1 + K / 2) / np.sqrt(1 + 2 * K * x * (1 + K / 2))

    def ginv(y, a, b):
        return ((K * y + 1) ** 2 - 1) / (2 * K * (1 + K / 2))
    return g, dg, ginv


class Separable:
    """x'_k = g_k(x_k) on a box."""

    def __init__(self, box, *factors):
        self.box, self.factors = box, factors

    def __call__(self, x):
        return np.stack([f[0](x[..., k], *self.box[k]) for k, f in enumerate(self.factors)], axis=-1)

    def inverse(self, y):
        return np.stack([f[2](y[..., k], *self.box[k]) for k, f in enumerate(self.factors)], axis=-1)


class Sheared:
    """A non-separable strong compression of the unit square:
    x'_0 = expo(8)(x_0), x'_1 = x_1 + 0.2 sin(pi x_1) sin(pi x_0) (det > 0 since 0.2 pi < 1)."""

    box = ((0.0, 1.0), (0.0, 1.0))

    def __call__(self, x):
        g = expo(8.0)[0]
        shear = 0.2 * np.sin(np.pi * x[..., 1]) * np.sin(np.pi * x[..., 0])
        return np.stack([g(x[..., 0], 0.0, 1.0), x[..., 1] + shear], axis=-1)


def layer(B, w):
    """A step of height B/(1+B) and width w at the middle of the unit interval: under-resolved when w << h."""
    def g(x, a, b):
        T = (np.tanh((x - 0.5) / w) + np.tanh(0.5 / w)) / (2 * np.tanh(0.5 / w))
        return (x + B * T) / (1 + B)
    return g, None, None


class Layered:
    """Under-resolved layers with shear: x'_0 = layer(x_0), x'_1 = x_1 + 0.15 sin(pi x_1) sin(pi x_0)
    (det > 0 since 0.15 pi < 1), x'_2 = a milder layer (3-D)."""

    def __init__(self, dim):
        self.box = ((0.0, 1.0),) * dim

    def __call__(self, x):
        shear = 0.15 * np.sin(np.pi * x[..., 1]) * np.sin(np.pi * x[..., 0])
        out = [layer(20.0, 0.02)[0](x[..., 0], 0, 1), x[..., 1] + shear]
        if x.shape[-1] == 3:
            out.append(layer(5.0, 0.05)[0](x[..., 2], 0, 1))
        return np.stack(out, axis=-1)


class Exact:
    def __init__(self, dim):
        self.m = exact_map(dim)
        self.box = ((0.0, 1.0),) * dim

    def __call__(self, x):
        return self.m.gradient(x)


UNIT2 = ((0.0, 1.0), (0.0, 1.0))
BOX2 = ((0.0, 4.0), (0.0, 1.0))
BOX3 = ((0.0, 1.0), (-1.0, 1.0), (0.0, 2.0))

# name -> (exact map, grid of n)
CASES = {
    "sine, unit square": (Separable(UNIT2, sine(0.6), sine(-0.4)), lambda n: Grid(n, 2)),
    "sine x expo, [0,4]x[0,1], 4:1 cells": (Separable(BOX2, sine(0.5), expo(3.0)), lambda n: Grid((n, n), box=BOX2)),
    "3-D box": (Separable(BOX3, expo(2.0), sine(0.5), sine(-0.3)), lambda n: Grid((n, n, n), box=BOX3)),
    "exact map 2-D": (Exact(2), lambda n: Grid(n, 2)),
    "exact map 3-D": (Exact(3), lambda n: Grid(n, 3)),
}
SIZES = {
    "sine, unit square": (8, 16, 32, 64),
    "sine x expo, [0,4]x[0,1], 4:1 cells": (8, 16, 32, 64),
    "3-D box": (6, 12, 24),
    "exact map 2-D": (16, 32, 64, 128),
    "exact map 3-D": (12, 16, 24),   # 8 cells would see no displacement: sin(8 pi t) = 0 at every vertex
}


def make(name, n, **kw):
    f, grid = CASES[name]
    g = grid(n)
    return GridMap(g, f(g.points), **kw), f, g


def random_points(g, m, seed=0):
    return g.from_unit(np.random.default_rng(seed).random((m, g.dim)))


def on_faces(g, m, seed=1):
    """Random points on every face, and the corners."""
    rng = np.random.default_rng(seed)
    pts = []
    for k in range(g.dim):
        for side in (g.lower[k], g.upper[k]):
            p = g.from_unit(rng.random((m, g.dim)))
            p[:, k] = side
            pts.append(p)
    corners = np.array(np.meshgrid(*g.box, indexing="ij")).reshape(g.dim, -1).T
    return np.concatenate(pts), corners


# ---------------------------------------------------------------------------
# (1) accuracy: fourth order on exact maps
# ---------------------------------------------------------------------------

@pytest.mark.filterwarnings("error::mkgrid.mapping.FoldedMapWarning")
@pytest.mark.parametrize("name", list(CASES))
def test_fourth_order_on_exact_maps(name):
    errors, spacing = [], []
    for n in SIZES[name]:
        M, f, g = make(name, n)
        x = random_points(g, 20000 if g.dim == 2 else 8000)
        errors.append(np.max(np.abs(M(x) - f(x)) / g.lengths))
        spacing.append(g.cell_size)
    order = np.polyfit(np.log(spacing), np.log(errors), 1)[0]
    assert np.all(np.diff(errors) < 0), errors
    assert order >= 3.5, (order, errors)


@pytest.mark.parametrize("name,least", [("sine x expo, [0,4]x[0,1], 4:1 cells", 2.7), ("3-D box", 2.5),
                                        ("exact map 2-D", 1.9)])
def test_monotone_fallback_is_third_order_where_monotone(name, least):
    """The fallback's slopes are harmonic means of secants: third order on monotone data, second near the
    extrema of tangential components (the exact map)."""
    errors, spacing = [], []
    for n in SIZES[name]:
        M, f, g = make(name, n, method="monotone")
        x = random_points(g, 20000 if g.dim == 2 else 8000)
        errors.append(np.max(np.abs(M(x) - f(x)) / g.lengths))
        spacing.append(g.cell_size)
    assert np.polyfit(np.log(spacing), np.log(errors), 1)[0] >= least, errors


# ---------------------------------------------------------------------------
# (2) the vertices, (3) faces, corners and the box
# ---------------------------------------------------------------------------

METHODS = ["spline", "monotone"]


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name,n", [("exact map 2-D", 16), ("sine x expo, [0,4]x[0,1], 4:1 cells", 8),
                                    ("exact map 3-D", 10)])
def test_equal_at_vertices(name, n, method):
    M, f, g = make(name, n, method=method)
    assert M.method == method
    V = f(g.points)
    assert np.max(np.abs(M(g.points) - V) / g.lengths) <= 1e-14
    np.testing.assert_array_equal(M.vertices, V)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name,n", [("exact map 2-D", 16), ("sine x expo, [0,4]x[0,1], 4:1 cells", 8),
                                    ("exact map 3-D", 10), ("3-D box", 6)])
def test_faces_stay_on_faces_and_images_in_the_box(name, n, method):
    M, f, g = make(name, n, method=method)
    faces, corners = on_faces(g, 2000)
    img = M(faces)
    for k in range(g.dim):
        for side in (g.lower[k], g.upper[k]):
            on = faces[:, k] == side
            assert on.any() and np.all(img[on, k] == side)
    np.testing.assert_array_equal(M(corners), corners)
    x = random_points(g, 100_000 if g.dim == 2 else 30_000)
    assert np.all(g.contains(M(x))) and np.all(g.contains(img))
    # the images of faces are close to the exact ones too (the map slides along the face)
    assert np.max(np.abs(img - f(faces)) / g.lengths) < 1e-2


def test_shapes_are_kept():
    M, f, g = make("exact map 2-D", 16)
    x = random_points(g, 60).reshape(3, 4, 5, 2)
    assert M(x).shape == (3, 4, 5, 2)
    assert M.jacobian(x).shape == (3, 4, 5, 2, 2)
    assert M.inverse(M(x)).shape == (3, 4, 5, 2)
    assert M(x[0, 0, 0]).shape == (2,)
    np.testing.assert_allclose(M(x[0, 0, 0]), M(x)[0, 0, 0], rtol=0, atol=1e-15)


# ---------------------------------------------------------------------------
# (4) the Jacobian
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name,n", [("exact map 2-D", 16), ("sine x expo, [0,4]x[0,1], 4:1 cells", 8),
                                    ("exact map 3-D", 10)])
def test_jacobian_matches_finite_differences(name, n, method):
    M, f, g = make(name, n, method=method)
    d = g.dim
    rng = np.random.default_rng(5)
    x = g.from_unit(0.01 + 0.98 * rng.random((500, d)))
    J = M.jacobian(x)
    for l in range(d):
        e = np.zeros(d)
        e[l] = 1e-6 * g.lengths[l]
        fd = (M(x + e) - M(x - e)) / (2 * e[l])
        np.testing.assert_allclose(J[..., l], fd, rtol=0, atol=1e-6 * np.max(np.abs(J)))
    # and it approximates the exact Jacobian (one order less than the map)
    if name == "exact map 2-D":
        H = exact_map(2).hessian(x)
        assert np.max(np.abs(J - H)) < (0.1 if method == "spline" else 0.3)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name,n", [("exact map 2-D", 8 * 2), ("exact map 3-D", 10)])
def test_map_and_jacobian_are_continuous_across_cell_faces(name, n, method):
    """C^1: value and Jacobian on both sides of every interior grid plane agree."""
    M, f, g = make(name, n, method=method)
    rng = np.random.default_rng(8)
    for k in range(g.dim):
        x = g.from_unit(rng.random((400, g.dim)))
        x[:, k] = g.coordinates[k][rng.integers(1, g.cells[k], 400)]
        e = np.zeros(g.dim)
        e[k] = 1e-10 * g.lengths[k]
        assert np.max(np.abs(M(x + e) - M(x - e))) < 1e-8
        assert np.max(np.abs(M.jacobian(x + e) - M.jacobian(x - e))) < 1e-6


@pytest.mark.parametrize("method", METHODS)
def test_jacobian_on_faces_keeps_them(method):
    M, f, g = make("exact map 3-D", 10, method=method)
    faces, _ = on_faces(g, 300)
    J = M.jacobian(faces)
    for k in range(3):
        on = (faces[:, k] == 0) | (faces[:, k] == 1)
        others = [l for l in range(3) if l != k]
        assert np.all(J[on][:, k, others] == 0)


# ---------------------------------------------------------------------------
# (5) the inverse
# ---------------------------------------------------------------------------

INVERSE_CASES = [
    ("exact 2-D", Exact(2), Grid(32, 2), 100_000),
    ("under-resolved layer + shear 2-D", Layered(2), Grid(16, 2), 100_000),
    ("under-resolved layers + shear 3-D", Layered(3), Grid(10, 3), 20_000),
    ("sine x expo box", Separable(BOX2, sine(0.5), expo(3.0)), Grid((16, 16), box=BOX2), 100_000),
    ("steep exponential (det 2.7e-3) + shear", Sheared(), Grid(32, 2), 100_000),
    ("ramp K=1000 (expansion 500)", Separable(UNIT2, ramp(1000.0), sine(0.3)), Grid(64, 2), 100_000),
    ("exponential kappa=20 (det 4e-8)", Separable(UNIT2, expo(20.0), sine(0.0)), Grid(32, 2), 50_000),
    ("exact 3-D", Exact(3), Grid(10, 3), 20_000),
    ("3-D box", Separable(BOX3, expo(6.0), sine(0.5), sine(-0.3)), Grid((8, 8, 8), box=BOX3), 20_000),
]


@pytest.mark.filterwarnings("error::mkgrid.mapping.FoldedMapWarning")
@pytest.mark.parametrize("method", ["auto", "monotone"])
@pytest.mark.parametrize("name,f,g,m", INVERSE_CASES, ids=[c[0] for c in INVERSE_CASES])
def test_inverse_is_consistent_both_ways(name, f, g, m, method):
    M = GridMap(g, f(g.points), method=method)
    faces, corners = on_faces(g, 500)
    y = np.concatenate([random_points(g, m, seed=3), faces, corners])
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        x, ok = M.inverse(y, full_output=True)
        assert ok.all()
        assert np.all(g.contains(x))
        assert np.max(np.abs(M(x) - y) / g.lengths) <= 1e-8
        xs = np.concatenate([random_points(g, m, seed=4), faces, corners])
        assert np.max(np.abs(M.inverse(M(xs)) - xs) / g.lengths) <= 1e-8
        # small queries take the other start (nearest moved vertex)
        few = y[:: max(1, y.shape[0] // 50)][:50]
        assert few.shape[0] < g.size
        np.testing.assert_allclose(M.inverse(few), x[:: max(1, y.shape[0] // 50)][:50], rtol=0,
                                   atol=1e-8 * g.cell_size)
    # faces onto faces, corners fixed, exactly
    xf = M.inverse(faces)
    for k in range(g.dim):
        for side in (g.lower[k], g.upper[k]):
            on = faces[:, k] == side
            assert np.all(xf[on, k] == side)
    np.testing.assert_array_equal(M.inverse(corners), corners)
    # the separable inverses are known: the map's inverse approximates them
    if hasattr(f, "inverse") and method == "auto":
        assert np.max(np.abs(M(f.inverse(y[:2000])) - y[:2000]) / g.lengths) < 0.05


def test_inverse_flags_unconverged_points(monkeypatch):
    M, f, g = make("exact map 2-D", 16)
    y = random_points(g, 200, seed=7)
    monkeypatch.setattr(mapping, "INVERSE_TOLERANCE", -1.0)   # nothing can meet it
    with pytest.warns(ConvergenceWarning, match=r"at all but 200 of 200 points \(the first y = \("):
        x, ok = M.inverse(y, full_output=True)
    assert not ok.any()
    # the entries are still the best iterates
    assert np.max(np.abs(M(x) - y)) < 1e-12


# ---------------------------------------------------------------------------
# (6) the identity
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("method", ["auto", "monotone"])
@pytest.mark.parametrize("g", [Grid(8, 2), Grid((4, 6), box=BOX2), Grid(4, 3, box=BOX3)], ids=repr)
def test_identity_grid_gives_the_identity(g, method):
    M = GridMap(g, g.points, method=method)
    assert M.min_jacobian == 1.0 and not M.folded
    faces, corners = on_faces(g, 50)
    for y in (random_points(g, 10 * g.size), random_points(g, 5), faces, corners):
        np.testing.assert_array_equal(M(y), y)
        np.testing.assert_array_equal(M.inverse(y), y)
        np.testing.assert_array_equal(M.inverse_map(y), y)
        np.testing.assert_array_equal(M.jacobian(y), np.broadcast_to(np.eye(g.dim), y.shape + (g.dim,)))


# ---------------------------------------------------------------------------
# folds are detected
# ---------------------------------------------------------------------------

def test_overshooting_spline_falls_back_to_monotone():
    # an untangled grid (cell Jacobians >= 0.08) whose columns jump from 0.03 to 0.5 to 0.97:
    # the spline overshoots and its derivative is negative near x = 0
    g = Grid(8, 2)
    V = g.points.copy()
    V[..., 0] = np.array([0, 0.01, 0.02, 0.03, 0.5, 0.97, 0.98, 0.99, 1.0])[:, None]
    with pytest.warns(FoldedMapWarning, match=r"det of its Jacobian is <= 0 at \d+ of 1089 sample points .* spline "
                                              r"interpolation"):
        S = GridMap(g, V, method="spline")
    assert S.folded and S.min_jacobian < 0 and S.method == "spline"
    assert np.all(g.contains(S(random_points(g, 10000))))   # still clipped into the box
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        M = GridMap(g, V)
    assert M.method == "monotone" and not M.folded
    # along x the monotone cubic's least slope on [0.03, 0.5] is positive; det = dx'/dx here
    assert 0 < M.min_jacobian <= 0.08 + 1e-12
    np.testing.assert_allclose(M(g.points), V, rtol=0, atol=1e-15)
    x = random_points(g, 20000)
    assert np.all(np.diff(M(np.stack([np.linspace(0, 1, 5001), np.full(5001, 0.3)], -1))[:, 0]) > 0)
    assert np.max(np.abs(M.inverse(M(x)) - x)) <= 1e-12
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        U = GridMap(g, V, check=False)
    assert U.min_jacobian is None and not U.folded and U.method == "spline"


@pytest.mark.parametrize("f,g", [(Layered(2), Grid(16, 2)), (Layered(3), Grid(10, 3))], ids=["2-D", "3-D"])
def test_under_resolved_layer_is_mapped_one_to_one(f, g):
    V = f(g.points)
    with pytest.warns(FoldedMapWarning):
        assert GridMap(g, V, method="spline").min_jacobian < 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        M = GridMap(g, V)
    assert M.method == "monotone" and M.min_jacobian > 0
    x = random_points(g, 20000)
    assert np.all(np.linalg.det(M.jacobian(x)) > 0)
    # x'_0 rises monotonically through the layer, which is under-resolved: away from it the map is accurate
    line = np.full((2001, g.dim), 0.3)
    line[:, 0] = np.linspace(0, 1, 2001)
    assert np.all(np.diff(M(line)[:, 0]) > 0)
    away = np.all(np.abs(x[:, ::2] - 0.5) > 2 * g.cell_size, axis=-1)   # the layers are across axes 0 and 2
    assert np.max(np.abs(M(x[away]) - f(x[away]))) < 1e-2


def test_tangled_grid_in_the_box_warns():
    g = Grid(6, 2)
    V = g.points.copy()
    V[2, 3], V[3, 3] = V[3, 3].copy(), V[2, 3].copy()   # two interior vertices swapped
    with pytest.warns(FoldedMapWarning, match=r"the interpolated grid map folds"):
        M = GridMap(g, V)
    assert M.folded and M.min_jacobian < 0


def test_solver_grid_is_accepted(result2):
    M = GridMap(result2.grid, result2.vertices)
    assert not M.folded
    np.testing.assert_allclose(M(result2.grid.points), result2.vertices, rtol=0, atol=1e-14)
    y = random_points(result2.grid, 2000)
    assert np.max(np.abs(M(M.inverse(y)) - y)) <= 1e-12


# ---------------------------------------------------------------------------
# (7) errors
# ---------------------------------------------------------------------------

def test_bad_vertices_are_refused():
    g = Grid(4, 2)
    P = g.points
    with pytest.raises(InputError, match=r"^grid must be a mkgrid.Grid, got tuple$"):
        GridMap((4, 4), P)
    with pytest.raises(InputError, match=r"^vertices must be shaped grid.shape \+ \(d,\) = \(5, 5, 2\), got \(5, 5\)$"):
        GridMap(g, P[..., 0])
    with pytest.raises(InputError, match=r"^vertices must be shaped .* got \(5, 5, 3\)$"):
        GridMap(g, np.zeros((5, 5, 3)))
    with pytest.raises(InputError, match=r"^vertices must be a numeric array shaped \(5, 5, 2\)$"):
        GridMap(g, "abc")
    with pytest.raises(InputError, match=r"^method must be 'auto', 'spline' or 'monotone', got 'cubic'$"):
        GridMap(g, P, method="cubic")
    V = P.copy()
    V[2, 3, 1] = np.nan
    V[3, 1, 0] = np.inf
    with pytest.raises(InputError, match=r"^vertices: 2 are not finite; the first is vertex \(2, 3\), \(0.5, nan\)$"):
        GridMap(g, V)
    V = P.copy()
    V[1, 2] = (1.5, 0.5)
    with pytest.raises(InputError, match=r"^vertices: 1 are outside the box .*; the first is vertex \(1, 2\) at "
                                         r"\(1.5, 0.5\)$"):
        GridMap(g, V)
    V = P.copy()
    V[0, 2, 0] = 0.1  # a left-face vertex moved inwards
    with pytest.raises(InputError, match=r"^vertices: 1 boundary vertices are off their faces normal to axis 0 .*"
                                         r"the first is vertex \(0, 2\) at \(0.1, 0.5\)$"):
        GridMap(g, V)
    # rounding off the faces and the box is snapped
    V = P.copy()
    V[0, 2, 0] = -1e-12
    V[4, 4] = (1 + 1e-12, 1 - 1e-13)
    M = GridMap(g, V)
    assert M.vertices[0, 2, 0] == 0.0 and tuple(M.vertices[4, 4]) == (1.0, 1.0)
    assert not M.vertices.flags.writeable


def test_bad_points_are_refused():
    M, f, g = make("sine x expo, [0,4]x[0,1], 4:1 cells", 8)
    for method in (M, M.jacobian, M.inverse):
        with pytest.raises(InputError, match=r"^points must be shaped \(\.\.\., 2\) for this 2-D map, got shape "
                                             r"\(10, 3\)$"):
            method(np.zeros((10, 3)))
        with pytest.raises(InputError, match=r"got shape \(\)$"):
            method(1.0)
        p = np.full((4, 3, 2), 0.5)
        p[1, 2] = (4.5, 0.5)
        p[3, 0] = (-1.0, 2.0)
        with pytest.raises(InputError, match=r"^points: 2 of 12 are outside the box \(\(0.0, 4.0\), \(0.0, 1.0\)\); "
                                             r"the first is \(4.5, 0.5\) at index \(1, 2\)$"):
            method(p)
        p = np.full((5, 2), 0.5)
        p[3, 1] = np.nan
        with pytest.raises(InputError, match=r"^points: 1 are not finite; the first is \(0.5, nan\) at index \(3,\)$"):
            method(p)
        with pytest.raises(InputError, match=r"^points must be a numeric array shaped \(\.\.\., 2\)$"):
            method([["a", "b"]])
    # within rounding of the box: clipped in
    p = np.array([[4 + 1e-13, -1e-13]])
    np.testing.assert_array_equal(M(p), [[4.0, 0.0]])
    np.testing.assert_array_equal(M.inverse(p), [[4.0, 0.0]])
