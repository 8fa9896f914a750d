"""Densities from data (mkgrid.sources): exactness of the interpolant, floor, images, scattered samples, files."""

import warnings

import numpy as np
import pytest
from PIL import Image

import mkgrid
from mkgrid import sources
from mkgrid.density import Density, as_density
from mkgrid.errors import InputError, MassQuadratureWarning
from mkgrid.examples import exact_map
from mkgrid.sources import from_array, from_image, from_samples, load_array_file, load_density_file

RNG = np.random.default_rng(20261213)


def lattice(box, shape):
    axes = [np.linspace(lo, hi, m) for (lo, hi), m in zip(box, shape)]
    return np.meshgrid(*axes, indexing="ij")


def random_points(box, count, rng=RNG):
    lo = np.array([a for a, _ in box])
    hi = np.array([b for _, b in box])
    return lo + (hi - lo) * rng.random((count, len(box)))


# -- a polynomial of degree <= 3 per axis is reproduced exactly ---------------------------------------------

BOX2 = ((0.0, 2.0), (-1.0, 1.0))


def cubic2(x, y):
    return 6.0 + x - 0.5 * x**2 * y + 0.25 * x**3 * y**3 - 0.3 * y**3


def cubic2_gradient(x, y):
    return np.stack([1.0 - x * y + 0.75 * x**2 * y**3, -0.5 * x**2 + 0.75 * x**3 * y**2 - 0.9 * y**2], axis=-1)


# integral over [0, 2] x [-1, 1], term by term: the odd powers of y integrate to zero
CUBIC2_MASS = 6.0 * 2 * 2 + (2.0**2 / 2) * 2


def test_cubic_polynomial_reproduced_with_exact_mass_and_gradient():
    d = from_array(cubic2(*lattice(BOX2, (9, 6))), box=BOX2)
    assert d.raised_coefficients == 0
    assert d.box == BOX2
    assert d.mass().mass == pytest.approx(CUBIC2_MASS, rel=1e-12, abs=0)
    assert d.mass().evaluations == 0  # known mass: no quadrature
    p = random_points(BOX2, 2000)
    assert np.max(np.abs(d(p) - cubic2(p[:, 0], p[:, 1]))) < 1e-12
    assert np.max(np.abs(d.gradient(p) - cubic2_gradient(p[:, 0], p[:, 1]))) < 1e-11


def cubic3(x, y, z):
    return 8.0 + x * y * z + 0.5 * z**3 - x**2 * y + 0.2 * x**3


def test_cubic_polynomial_3d():
    box = ((0.0, 1.0), (0.0, 2.0), (-1.0, 1.0))
    d = from_array(cubic3(*lattice(box, (5, 7, 6))), box=box)
    assert d.dim == 3 and d.raised_coefficients == 0
    # integrals: 8*4 + 0 (odd z) + 0 (odd z) - (1/3)(2)(2) + 0.2 (1/4)(2)(2)
    assert d.mass().mass == pytest.approx(32.0 - 4.0 / 3.0 + 0.2, rel=1e-12, abs=0)
    p = random_points(box, 1000)
    x, y, z = p.T
    assert np.max(np.abs(d(p) - cubic3(x, y, z))) < 1e-12
    exact = np.stack([y * z - 2 * x * y + 0.6 * x**2, x * z - x**2, x * y + 1.5 * z**2], axis=-1)
    assert np.max(np.abs(d.gradient(p) - exact)) < 1e-11
    # broadcasting coordinate arrays, as the mass quadrature and the solver call it
    xs, ys, zs = np.linspace(0, 1, 4)[:, None, None], np.linspace(0, 2, 3)[None, :, None], np.zeros((1, 1, 2))
    assert d.evaluate(xs, ys, zs).shape == (4, 3, 2)


def test_low_sample_counts_use_lower_degrees():
    # 2 samples: linear, 3 samples: quadratic; both reproduce such polynomials exactly
    box = ((0.0, 1.0), (0.0, 1.0))

    def f(x, y):
        return 1.0 + x + 2.0 * y**2

    d = from_array(f(*lattice(box, (2, 3))))
    assert d.spline.degrees == (1, 2)
    p = random_points(box, 500)
    assert np.max(np.abs(d(p) - f(*p.T))) < 1e-13
    assert d.mass().mass == pytest.approx(1.0 + 0.5 + 2.0 / 3.0, rel=1e-13)


def test_interpolates_at_the_samples():
    box = ((0.0, 1.0), (0.0, 3.0))
    X, Y = lattice(box, (21, 40))
    values = np.exp(np.sin(3 * X) * np.cos(Y))
    d = from_array(values, box=box)
    assert d.raised_coefficients == 0
    assert np.max(np.abs(d.evaluate(X, Y) - values)) < 1e-13


def test_gradient_is_the_derivative_c1():
    # step-like data with raised coefficients: the gradient is still the exact derivative of the interpolant
    X, Y = lattice(((0, 1), (0, 1)), (17, 17))
    values = np.where((X - 0.4) ** 2 + (Y - 0.5) ** 2 < 0.1, 50.0, 1.0) + X
    d = from_array(values)
    assert d.raised_coefficients > 0
    p = random_points(((0.01, 0.99), (0.01, 0.99)), 500)
    h = 1e-6
    for k in range(2):
        e = np.zeros(2)
        e[k] = h
        fd = (d(p + e) - d(p - e)) / (2 * h)
        assert np.allclose(fd, d.gradient(p)[:, k], rtol=1e-5, atol=1e-5 * np.abs(values).max())
    # C^1 across lattice lines: the gradient from either side of x = 0.5 (a knot) agrees
    y = np.linspace(0.01, 0.99, 50)
    left = d.gradient(np.stack([np.full_like(y, 0.5 - 1e-10), y], axis=-1))
    right = d.gradient(np.stack([np.full_like(y, 0.5 + 1e-10), y], axis=-1))
    assert np.max(np.abs(left - right)) < 1e-6 * np.abs(left).max()


def dense_minimum(d, count=1001):
    X, Y = lattice(d.domain, (count, count))
    return float(d.evaluate(X, Y).min())


def test_floor_never_violated_step_with_raised_coefficients():
    X, Y = lattice(((0, 1), (0, 1)), (33, 33))
    values = np.where(X > 0.5, 100.0, 1.0)
    values[10, 20] = 1000.0  # a spike
    plain = sources.TensorSpline.interpolate(values, ((0, 1), (0, 1)))
    assert plain(np.stack(lattice(((0, 1), (0, 1)), (301, 301)), axis=-1)).min() < 0  # cubic undershoot
    d = from_array(values)
    assert d.raised_coefficients > 0
    assert d.floor == pytest.approx(0.95)  # default: at most 5 % below the least sample
    assert dense_minimum(d) >= d.floor
    e = from_array(values, floor=0.5)
    assert e.floor == 0.5 and dense_minimum(e) >= 0.5


def test_floor_clips_a_deep_hole_before_interpolating():
    # one sample far below the floor: clipped to the floor, the data lie in [0.5, 1], so the interpolant may ring
    # only by a fraction of that range; interpolating the raw -1000 would ring into a peak of several hundred
    values = np.ones((33, 33))
    values[16, 16] = -1000.0
    d = from_array(values, floor=0.5)
    X, Y = lattice(((0, 1), (0, 1)), (321, 321))
    rho = d.evaluate(X, Y)
    assert rho.min() >= 0.5 and rho.max() < 1.2
    # the hole stays a dip (the raised coefficients keep it above the floor), never a peak
    assert 0.5 <= d.evaluate(np.array(0.5), np.array(0.5)) < 0.99


def test_floor_above_every_sample_warns_of_a_constant_density():
    values = 1.0 + RNG.random((9, 9))
    with pytest.warns(mkgrid.DataWarning, match=r"floor=3 is at or above every sample.*constant 3"):
        d = from_array(values, floor=3.0)
    X, Y = lattice(((0, 1), (0, 1)), (41, 41))
    assert np.max(np.abs(d.evaluate(X, Y) - 3.0)) < 1e-13
    with warnings.catch_warnings():
        warnings.simplefilter("error", mkgrid.DataWarning)
        from_array(values, floor=1.5)  # below some samples: no warning


def test_floor_never_violated_without_raised_coefficients():
    X, Y = lattice(((0, 1), (0, 1)), (33, 33))
    values = 2.0 + np.sin(2 * np.pi * X) * np.sin(2 * np.pi * Y)
    d = from_array(values, floor=0.5)
    assert d.raised_coefficients == 0
    assert dense_minimum(d) >= 0.5
    assert np.max(np.abs(d.evaluate(X, Y) - values)) < 1e-13


def test_floor_clips_non_positive_samples():
    X, Y = lattice(((0, 1), (0, 1)), (20, 20))
    values = np.sin(6 * X) * np.cos(5 * Y)  # signed data
    d = from_array(values, floor=0.1)
    assert dense_minimum(d, 401) >= 0.1


def test_fourth_order_convergence_of_values_and_mass():
    def f(x, y):
        return 1.5 + np.sin(2 * np.pi * x) * np.sin(2 * np.pi * y)  # interior minima: the default floor keeps order 4

    p = random_points(((0, 1), (0, 1)), 4000)
    counts = np.array([33, 65, 129, 257])
    errors, mass_errors = [], []
    for m in counts:
        d = from_array(f(*lattice(((0, 1), (0, 1)), (m, m))))
        errors.append(np.max(np.abs(d(p) - f(*p.T))))
        mass_errors.append(abs(d.mass().mass - 1.5))
    order = np.polyfit(np.log(1.0 / (counts - 1)), np.log(errors), 1)[0]
    assert 3.6 < order < 4.6, errors
    assert mass_errors[-1] < 1e-7


def test_smooth_is_gaussian_with_mirror_boundaries():
    X, Y = lattice(((0, 1), (0, 1)), (40, 30))
    values = 1.0 + X**2  # even about x = 0: mirror smoothing keeps the normal derivative zero there
    d = from_array(values, smooth=2.0)
    flat = from_array(values)
    assert abs(d.gradient(np.array([[0.0, 0.5]]))[0, 0]) < 1e-12
    noisy = 1.0 + 0.1 * RNG.random((40, 30))
    assert np.ptp(from_array(noisy, smooth=3.0).evaluate(X, Y)) < 0.5 * np.ptp(noisy)
    assert from_array(values, smooth=0).mass().mass == flat.mass().mass
    d2 = from_array(values, smooth=(1.0, 0.0))  # per axis
    assert np.allclose(d2.evaluate(X, Y)[:, 0], d2.evaluate(X, Y)[:, -1])


def test_points_outside_are_clamped():
    values = 1.0 + np.add.outer(np.arange(5.0), np.arange(4.0) ** 2)
    d = from_array(values)
    inside = np.array([[0.0, 0.3], [1.0, 0.7], [0.2, 1.0]])
    outside = np.array([[-0.5, 0.3], [1.5, 0.7], [0.2, 3.0]])
    assert np.array_equal(d(outside), d(inside))
    g = d.gradient(outside)
    assert g[0, 0] == 0 and g[1, 0] == 0 and g[2, 1] == 0  # the clamped extension is flat along the normal
    assert g[0, 1] == d.gradient(inside)[0, 1]


def test_density_api_delegates_and_as_density():
    values = 1.0 + RNG.random((6, 7))
    a = Density.from_array(values, name="mine")
    assert a.name == "mine"
    b = as_density(values, 2)
    p = random_points(((0, 1), (0, 1)), 100)
    assert np.array_equal(a(p), b(p))


def test_solve_of_samples_matches_the_formula():
    em = exact_map(2)
    values = em.density.evaluate(*lattice(((0, 1), (0, 1)), (129, 129)))
    d = Density.from_array(values)
    with warnings.catch_warnings():
        warnings.simplefilter("error", MassQuadratureWarning)
        sampled = mkgrid.solve(d, n=16)
    formula = mkgrid.solve(em.density, n=16)
    assert sampled.converged and formula.converged
    assert d.mass().evaluations == 0
    # the interpolation error of the density (~2e-4 relative here) moves the vertices by far less than a cell
    assert np.max(np.abs(sampled.vertices - formula.vertices)) < 1e-4
    assert np.array_equal(mkgrid.solve(values, n=16).vertices, sampled.vertices)


# -- errors ------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("values, words", [
    (np.array([[1.0, np.nan, 2.0], [np.nan, 1.0, 1.0]]), ["values", "2 NaN samples", "(0, 1)"]),
    (np.array([[1.0, 2.0], [np.inf, -np.inf]]), ["values", "2 infinite samples", "(1, 0)"]),
    (np.array([[1.0, 0.0], [-1.0, 2.0], [3.0, 1.0]]), ["values", "2 samples <= 0", "(0, 1)", "floor"]),
    (np.ones(5), ["values", "2-D or 3-D", "1-D"]),
    (np.ones((2, 2, 2, 2)), ["values", "4-D"]),
    (np.ones((4, 1)), ["values", "at least 2 samples", "axis 1"]),
    (np.array([["a", "b"], ["c", "d"]]), ["values", "real numbers", "dtype"]),
    (np.ones((3, 3), dtype=complex), ["values", "real numbers", "complex"]),
    (np.ones((3, 3), dtype=bool), ["values", "real numbers", "bool"]),
    ([[1.0, 2.0], [3.0]], ["values", "real numbers"]),
    (np.ma.masked_array(np.ones((3, 3)), mask=np.eye(3, dtype=bool)), ["values", "masked array", "3 masked samples",
                                                                        "filled"]),
    (np.where(np.arange(16).reshape(4, 4) < 8, 1e-300, 1e300), ["values", "[1e-300, 1e+300]", "index (0, 0)",
                                                                 "(2, 0)", "rescale"]),
    (np.full((3, 3), np.finfo(float).max), ["values", "magnitudes outside", "rescale"]),
    (np.full((3, 3), 5e-324), ["values", "magnitudes outside"]),
    (np.where(np.eye(3) > 0, 1e13, 1.0), ["values", "contrast of 1e+13", "index (0, 0)", "(0, 1)", "floor="]),
])
def test_bad_samples(values, words):
    with pytest.raises(InputError) as info:
        from_array(values)
    message = str(info.value)
    assert "\n" not in message
    for w in words:
        assert w in message, message


def test_contrast_and_magnitude_limits_are_inclusive():
    # exactly at the limits the samples are accepted (and the normalised density is finite and positive)
    ok = np.where(np.eye(4) > 0, sources.MAX_CONTRAST, 1.0)
    assert from_array(ok).floor > 0
    assert from_array(np.full((3, 3), sources.MAX_MAGNITUDE)).normalized().evaluate(np.array(0.3), np.array(0.6)) \
        == pytest.approx(1.0)
    # a floor turns the zeros of a 0/1 mask into an admissible contrast, and a too small one is named
    mask = np.where(np.arange(16).reshape(4, 4) % 3 == 0, 1.0, 0.0)
    assert from_array(mask, floor=1e-3).floor == 1e-3
    with pytest.raises(InputError, match=r"contrast of 1e\+200"):
        from_array(mask, floor=1e-200)


@pytest.mark.parametrize("floor", [0, -1.0, float("nan"), float("inf"), "1", True])
def test_bad_floor(floor):
    with pytest.raises(InputError, match="floor must be a finite number > 0"):
        from_array(np.ones((3, 3)), floor=floor)


@pytest.mark.parametrize("smooth", [-1.0, float("nan"), float("inf"), (1.0, 2.0, 3.0), "2"])
def test_bad_smooth(smooth):
    with pytest.raises(InputError, match="smooth must be"):
        from_array(np.ones((3, 3)), smooth=smooth)


@pytest.mark.parametrize("smooth", [1e12, 1e300, (1.0, 40.0)])
def test_smooth_wider_than_the_lattice_is_refused(smooth):
    with pytest.raises(InputError) as info:
        from_array(1.0 + RNG.random((33, 21)), smooth=smooth)
    message = str(info.value)
    assert "wider than the lattice" in message and "32 cells" in message and "at most 32" in message
    from_array(1.0 + RNG.random((33, 21)), smooth=32.0)  # the widest accepted


@pytest.mark.parametrize("box, words", [
    (((0, 1),), "2 or 3"), (((0, 1), (1, 0)), "upper bound"), (((0, 1), (0, float("inf"))), "finite"),
    (((0, 1), (0, 1), (0, 1)), "3 axes"), ("square", "pairs"),
])
def test_bad_box(box, words):
    with pytest.raises(InputError, match=words):
        from_array(np.ones((3, 3)), box=box)


# -- images ------------------------------------------------------------------------------------------------------


def write(path, array, mode=None):
    Image.fromarray(array, mode=mode).save(path) if mode else Image.fromarray(array).save(path)
    return path


def test_image_orientation(tmp_path):
    H, W = 30, 40
    pixels = np.full((H, W), 20, dtype=np.uint8)
    pixels[:6, :6] = 255  # a bright block at the top-left of the picture
    path = write(tmp_path / "corner.png", pixels)
    grey = load_array_file(path)
    assert grey.shape == (W, H)
    i, j = 3, 7
    assert grey[i, j] == pixels[H - 1 - j, i] / 255.0
    for smooth in (0.0, None):
        d = from_image(path, smooth=smooth)
        top_left, others = d(np.array([0.02, 0.98])), d(np.array([[0.98, 0.02], [0.02, 0.02], [0.98, 0.98]]))
        assert top_left > 5 * others.max()
    d = from_image(path, invert=True, smooth=0.0)
    assert d(np.array([0.02, 0.98])) < 0.1 * d(np.array([0.5, 0.5]))


def test_image_defaults(tmp_path):
    pixels = np.zeros((64, 32), dtype=np.uint8)  # black: the floor applies
    pixels[10:20, 5:9] = 200
    path = write(tmp_path / "a.png", pixels)
    d = from_image(path)
    assert d.floor == sources.IMAGE_FLOOR
    assert d.box == ((0.0, 1.0), (0.0, 1.0))  # the unit square, whatever the aspect ratio
    assert dense_minimum(d, 301) >= sources.IMAGE_FLOOR
    assert load_density_file(path).floor == sources.IMAGE_FLOOR
    with pytest.raises(InputError, match=r"a.png.* pixels of grey level 0 .*floor=None"):
        from_image(path, floor=None)
    box = ((0.0, 2.0), (0.0, 4.0))
    assert from_image(path, box=box).box == box


def test_colour_16_bit_and_tiff(tmp_path):
    rgb = np.zeros((4, 6, 3), dtype=np.uint8)
    rgb[:, :2, 0] = 255  # red | green | blue columns
    rgb[:, 2:4, 1] = 255
    rgb[:, 4:, 2] = 255
    grey = load_array_file(write(tmp_path / "rgb.png", rgb))
    assert np.allclose(grey[:2], 0.299) and np.allclose(grey[2:4], 0.587) and np.allclose(grey[4:], 0.114)
    rgba = np.concatenate([rgb, np.full((4, 6, 1), 7, dtype=np.uint8)], axis=-1)
    assert np.allclose(load_array_file(write(tmp_path / "rgba.png", rgba)), grey)
    deep = np.array([[0, 40000, 65535], [1000, 2, 30000]], dtype=np.uint16)
    for suffix in (".png", ".tif"):
        g16 = load_array_file(write(tmp_path / f"deep{suffix}", deep))
        assert g16.shape == (3, 2)
        assert g16[1, 1] == pytest.approx(40000 / 65535, rel=1e-12)  # top row is y = 1
        assert g16[2, 0] == pytest.approx(30000 / 65535, rel=1e-12)
    bilevel = np.zeros((4, 5), dtype=np.uint8)
    bilevel[0, :] = 255
    Image.fromarray(bilevel).convert("1").save(tmp_path / "bits.png")
    bits = load_array_file(tmp_path / "bits.png")
    assert np.array_equal(bits[:, -1], np.ones(5)) and bits[:, :-1].max() == 0  # the top row is y = 1
    floats = np.array([[0.5, 2.0], [1.0, 0.25]], dtype=np.float32)
    Image.fromarray(floats).save(tmp_path / "float.tif")
    assert np.allclose(load_array_file(tmp_path / "float.tif"), floats[::-1].T / 2.0)  # scaled by the maximum
    unit = np.array([[0.5, 0.75], [1.0, 0.25]], dtype=np.float32)
    Image.fromarray(unit).save(tmp_path / "unit.tif")
    assert np.allclose(load_array_file(tmp_path / "unit.tif"), unit[::-1].T)  # already grey levels in [0, 1]
    levels = np.array([[20, 200], [100, 0]], dtype=np.int32)  # below full scale: not divided by its maximum
    for name, data, scale in (("i8.tif", levels, 255.0), ("i16.tif", levels * 200, 65535.0)):
        Image.fromarray(data, mode="I").save(tmp_path / name)
        # as 8- and 16-bit files are: the full scale of the bit depth, not the image's maximum
        assert np.allclose(load_array_file(tmp_path / name), data[::-1].T / scale)
    jpeg = load_array_file(write(tmp_path / "grey.jpg", np.full((16, 16), 128, dtype=np.uint8)))
    assert np.allclose(jpeg, 128 / 255, atol=0.02)
    assert from_image(tmp_path / "rgb.png").dim == 2


def test_bad_images(tmp_path):
    fake = tmp_path / "fake.png"
    fake.write_text("not an image")
    with pytest.raises(InputError, match="fake.png.*could not be read"):
        from_image(fake)
    with pytest.raises(InputError, match="could not be read"):
        from_image(tmp_path / "missing.png")
    frames = [Image.fromarray(np.full((4, 4), v, dtype=np.uint8)) for v in (10, 20)]
    frames[0].save(tmp_path / "stack.tif", save_all=True, append_images=frames[1:])
    with pytest.raises(InputError, match="2 frames"):
        from_image(tmp_path / "stack.tif")
    write(tmp_path / "thin.png", np.full((1, 5), 9, dtype=np.uint8))
    with pytest.raises(InputError, match="at least 2 x 2"):
        load_array_file(tmp_path / "thin.png")


def test_image_errors_name_the_file_and_the_pixel_as_it_is_read(tmp_path):
    # pixel (row 1, column 2) counted from the top left, whatever the lattice's orientation
    grey = np.full((4, 5), 0.5, dtype=np.float32)
    grey[1, 2] = np.inf
    grey[3, 0] = np.nan
    Image.fromarray(grey, mode="F").save(tmp_path / "bad.tif")
    with pytest.raises(InputError) as info:
        from_image(tmp_path / "bad.tif")
    message = str(info.value)
    assert "bad.tif" in message and "2 non-finite pixels" in message and "row 1, column 2" in message
    dark = np.full((4, 5), 200, dtype=np.uint8)
    dark[2, 3] = dark[3, 1] = 0
    write(tmp_path / "dark.png", dark)
    with pytest.raises(InputError) as info:
        from_image(tmp_path / "dark.png", floor=None)
    message = str(info.value)
    assert "dark.png" in message and "2 pixels of grey level 0" in message and "row 2, column 3" in message
    write(tmp_path / "white.png", np.full((4, 5), 255, dtype=np.uint8))
    with pytest.raises(InputError, match=r"white.png.*20 pixels of grey level 0 after invert.*row 0, column 0"):
        from_image(tmp_path / "white.png", floor=None, invert=True)
    for flag in ("no", 1):  # "no" is truthy: it would have inverted the image
        with pytest.raises(InputError, match=f"invert must be True or False, got {flag!r}"):
            from_image(tmp_path / "white.png", invert=flag)
    with pytest.raises(InputError, match=r"^image file .*dark.png.*: smooth = 100 sample cells is wider"):
        from_image(tmp_path / "dark.png", smooth=100)


# -- scattered samples -------------------------------------------------------------------------------------------


def test_samples_reproduce_a_linear_function():
    box = ((0.0, 2.0), (0.0, 1.0))
    corners = np.array([[0, 0], [2, 0], [0, 1], [2, 1]], dtype=float)
    points = np.vstack([corners, random_points(box, 200)])

    def f(x, y):
        return 1.0 + x + 3.0 * y

    d = from_samples(points, f(*points.T))
    assert d.box == box  # the bounding box
    p = random_points(box, 1000)
    assert np.max(np.abs(d(p) - f(*p.T))) < 1e-12
    assert d.mass().mass == pytest.approx(2.0 + 2.0 + 3.0, rel=1e-12)  # 2 + (x: 2) + (3y: 3)


def test_samples_positive_on_the_whole_box():
    points = 0.25 + 0.5 * RNG.random((60, 2))  # the hull covers the middle only
    values = np.exp(2 * points[:, 0]) + 0.1 * points[:, 1]
    d = from_samples(points, values, box=((0, 1), (0, 1)), resolution=41)
    assert d.spline.coefficients.shape == (41, 41)
    assert dense_minimum(d, 201) >= 0.95 * values.min()
    # the corner takes the nearest sample's value (a lattice vertex: interpolated exactly when nothing was raised)
    if d.raised_coefficients == 0:
        nearest = values[np.argmin(np.sum(points**2, axis=1))]
        assert d(np.array([0.0, 0.0])) == pytest.approx(nearest, rel=1e-12)


def test_samples_3d_and_default_resolution():
    points = RNG.random((400, 3))
    values = 1.0 + points[:, 0]
    d = Density.from_samples(points, values, box=((0, 1),) * 3)
    assert d.dim == 3
    assert d.spline.coefficients.shape == sources.samples_resolution(400, ((0, 1),) * 3)
    assert sources.samples_resolution(10**4, ((0, 1), (0, 1))) == (201, 201)


@pytest.mark.parametrize("points, values, kw, words", [
    (np.ones((5, 4)), np.ones(5), {}, ["points", "(M, 2) or (M, 3)"]),
    (RNG.random((5, 2)), np.ones(4), {}, ["values", "(5,)"]),
    (np.array([[0, 0], [1, np.nan], [0, 1], [1, 1]]), np.ones(4), {}, ["points", "1 non-finite row", "row 1"]),
    (RNG.random((4, 2)), np.array([1, 2, np.inf, 1.0]), {}, ["values", "non-finite value", "row 2"]),
    (RNG.random((2, 2)), np.ones(2), {}, ["points", "at least 3"]),
    (RNG.random((3, 3)), np.ones(3), {}, ["at least 4"]),
    (np.array([[0, 0], [1, 1], [2, 2], [3, 3.0]]), np.ones(4), {}, ["degenerate", "line"]),
    (np.array([[0, 0], [0, 1], [0, 2], [0, 3.0]]), np.ones(4), {}, ["same coordinate 0"]),
    (np.array([[0, 0], [1, 0], [0, 1.5], [1, 1.0]]), np.ones(4), {"box": ((0, 1), (0, 1))},
     ["1 point outside the box", "row 2"]),
    (np.array([[0, 0], [1, 0], [0, 1], [1, 1.0]]), np.array([1, 0, 1, 1.0]), {}, ["values", "<= 0", "row 1"]),
    (np.array([[0, 0], [1, 0], [0, 1], [1, 1.0]]), np.ones(4), {"resolution": 1}, ["resolution"]),
    (np.array([[0, 0], [1, 0], [0, 1], [1, 1.0]]), np.ones(4), {"resolution": 10**6},
     ["resolution (1000000, 1000000)", "1e+12 samples", "TiB", "reduce resolution"]),
    (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0], [0.5, 0.2, 0]]), np.ones(5),
     {"box": ((0, 1), (0, 1), (0, 1))}, ["degenerate", "plane", "no volume"]),
])
def test_bad_samples_scattered(points, values, kw, words):
    with pytest.raises(InputError) as info:
        from_samples(points, values, **kw)
    for w in words:
        assert w in str(info.value), str(info.value)


# -- files -------------------------------------------------------------------------------------------------------


def test_files(tmp_path):
    volume = 1.0 + RNG.random((5, 6, 7))
    np.save(tmp_path / "v.npy", volume)
    d = load_density_file(tmp_path / "v.npy")
    assert d.dim == 3 and d.name == "v.npy"
    np.savez(tmp_path / "one.npz", rho=volume[:, :, 0])
    assert load_density_file(str(tmp_path / "one.npz")).dim == 2
    np.savez(tmp_path / "two.npz", a=volume[:, :, 0], b=volume)
    assert load_density_file(tmp_path / "two.npz", key="b").dim == 3
    assert np.array_equal(load_array_file(tmp_path / "two.npz", key="a"), volume[:, :, 0])
    box = ((0, 2), (0, 1))
    assert load_density_file(tmp_path / "one.npz", box=box, floor=0.5, smooth=1.0).box == box


def test_file_errors(tmp_path):
    np.savez(tmp_path / "two.npz", a=np.ones((3, 3)), b=np.ones((3, 3)))
    np.savez(tmp_path / "empty.npz")
    np.save(tmp_path / "x.npy", np.ones((3, 3)))
    (tmp_path / "bad.npy").write_bytes(b"garbage")
    np.save(tmp_path / "nan.npy", np.array([[1.0, np.nan], [1.0, 1.0]]))
    np.save(tmp_path / "objects.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    cases = [
        (tmp_path / "rho.txt", {}, ["rho.txt", "unknown suffix '.txt'", ".npy"]),
        (tmp_path / "two.npz", {}, ["two.npz", "2 arrays (a, b)", "key=NAME"]),
        (tmp_path / "two.npz", {"key": "c"}, ["two.npz", "no array 'c'", "a, b"]),
        (tmp_path / "empty.npz", {}, ["empty.npz", "0 arrays"]),
        (tmp_path / "x.npy", {"key": "a"}, ["x.npy", ".npz files only"]),
        (tmp_path / "bad.npy", {}, ["bad.npy", "could not be read"]),
        (tmp_path / "objects.npy", {}, ["objects.npy", "could not be read"]),
        (tmp_path / "missing.npy", {}, ["missing.npy", "could not be read"]),
        (tmp_path / "nan.npy", {}, ["nan.npy", "1 NaN sample", "(0, 1)"]),
    ]
    for path, kw, words in cases:
        with pytest.raises(InputError) as info:
            load_density_file(path, **kw)
        message = str(info.value)
        assert "\n" not in message
        for w in words:
            assert w in message, message


# -- arrays given to solve -----------------------------------------------------------------------------------------


def test_solve_spans_array_samples_over_the_solve_box():
    # the linear density 1 + x' on the box [0, 4] x [0, 1], sampled there: its exact 1-D map along x is
    # x' = -1 + sqrt(1 + (x / 4) * 24) (the mass fraction to the left is equidistributed), whatever y
    box = ((0.0, 4.0), (0.0, 1.0))
    X, _ = lattice(box, (41, 11))
    r = mkgrid.solve(1.0 + X, n=(16, 4), box=box)
    assert r.converged and r.grid.box == box
    x = np.linspace(0.0, 4.0, 17)
    exact = -1.0 + np.sqrt(1.0 + 24.0 * x / 4.0)
    assert np.max(np.abs(r.vertices[..., 0] - exact[:, None])) < 0.02
    as_list = mkgrid.solve((1.0 + X).tolist(), n=(16, 4), box=box)  # nested lists are samples too
    assert np.array_equal(as_list.vertices, r.vertices)


@pytest.mark.parametrize("density, kw, words", [
    (np.ones((5, 5, 5)), {"dim": 2}, ["3-D array of samples", "(5, 5, 5)", "dim=2", "pass dim=3"]),
    (np.ones((5, 5)), {"dim": 3}, ["2-D array of samples", "dim=3"]),
    ({"rho": 1}, {}, ["an array of samples", "a Density", "{'rho': 1}"]),
    ([[1.0, 2.0], [3.0]], {}, ["values must be an array of real numbers"]),  # ragged lists
])
def test_solve_names_a_density_of_the_wrong_kind_or_dimension(density, kw, words):
    with pytest.raises(InputError) as info:
        mkgrid.solve(density, n=4, **kw)
    for w in words:
        assert w in str(info.value), str(info.value)
