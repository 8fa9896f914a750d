"""Tests of mkgrid.plot (Agg backend)."""

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

import mkgrid  # noqa: E402
from mkgrid import plot  # noqa: E402
from mkgrid.grid import Grid  # noqa: E402

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def test_plot_density_image(result2):
    fig, ax = plt.subplots()
    out = plot.plot_density(result2.density, ax=ax, resolution=20)
    assert out is ax
    img = ax.get_images()[0]
    assert img.get_extent() == [0, 1, 0, 1]
    t = (np.arange(20) + 0.5) / 20
    # row = y index, column = x index (origin lower)
    np.testing.assert_allclose(img.get_array()[3, 7], result2.density(np.array([t[7], t[3]])))
    new = plot.plot_density(1, resolution=10, colorbar=False)  # example number, new figure
    assert new is not ax and len(new.get_images()) == 1


def test_plot_density_3d_plane():
    ax = plot.plot_density("1 + x + 2*y + 4*z", dim=3, resolution=4, z=0.25, axis=0, colorbar=False)
    vals = ax.get_images()[0].get_array()
    t = (np.arange(4) + 0.5) / 4
    # axis=0: plane x' = 0.25, image columns y', rows z'
    assert vals[1, 2] == pytest.approx(1 + 0.25 + 2 * t[2] + 4 * t[1])
    assert ax.get_xlabel() == "y'" and ax.get_ylabel() == "z'"


def test_plot_density_surface(result2):
    fig = plt.figure()
    ax = fig.add_subplot(projection="3d")
    assert plot.plot_density_surface(result2.density, ax=ax, resolution=8) is ax
    assert len(ax.collections) == 1
    assert plot.plot_density_surface(2, resolution=8).name == "3d"


def test_plot_grid(result2):
    fig, ax = plt.subplots()
    assert plot.plot_grid(result2.vertices, ax=ax) is ax
    lc = [c for c in ax.collections if isinstance(c, LineCollection)][0]
    segs = lc.get_segments()
    m = result2.n + 1  # vertex lines per direction
    assert len(segs) == 2 * m
    np.testing.assert_allclose(segs[3], result2.vertices[3, :, :])
    np.testing.assert_allclose(segs[m + 4], result2.vertices[:, 4, :])
    assert ax.get_xlim() == (0.0, 1.0) and ax.get_ylim() == (0.0, 1.0)
    assert ax.get_aspect() == 1.0
    with pytest.raises(ValueError, match="shaped"):
        plot.plot_grid(np.zeros((3, 3, 3, 3)), ax=ax)


def test_plot_history(result2):
    fig, axes = plt.subplots(1, 2)
    out = plot.plot_history(result2.history, axes=axes)
    assert list(out) == list(axes)
    res = [r.residual for r in result2.history]
    np.testing.assert_allclose(axes[0].lines[0].get_ydata(), np.log10(res))
    steps = [r.step for r in result2.history if np.isfinite(r.step)]
    np.testing.assert_allclose(axes[1].lines[0].get_ydata(), np.log10(steps))
    assert len(plot.plot_history(result2)) == 2  # a result, new figure


def test_slice_index():
    v = Grid(4, 3).points
    assert plot.slice_index(v, 2, 0.5) == 2
    assert plot.slice_index(v, 0, 0.3) == 1
    v = v.copy()
    v[:, :, 1, 2] = 0.45  # plane 1 moved next to 0.5 on average
    assert plot.slice_index(v, 2, 0.46) == 1


def test_plot_slice(result3):
    fig, axes = plt.subplots(1, 2)
    out = plot.plot_slice(result3, axis=1, value=0.2, axes=axes, resolution=10)
    assert list(out) == list(axes)
    k = plot.slice_index(result3.vertices, 1, 0.2)
    seg = axes[1].collections[0].get_segments()[0]
    np.testing.assert_allclose(seg, result3.vertices[0, k, :, :][:, [0, 2]])
    assert axes[1].get_xlabel() == "x'" and axes[1].get_ylabel() == "z'"
    with pytest.raises(ValueError, match="3-D"):
        plot.plot_slice(mkgrid.solve(1, n=4))


def test_thesis_slices(result3):
    assert plot.thesis_slices(result3) == [(2, 0.5), (2, 0.125), (2, 0.031)]
    unit = mkgrid.Grid(4, 3)
    fake = type("R", (), {"density": mkgrid.example(6).density, "grid": unit})()
    assert plot.thesis_slices(fake)[:4] == [(2, 0.525), (2, 0.25), (2, 0.125), (1, 0.525)]
    assert len(plot.thesis_slices(fake)) == 9
    other = type("R", (), {"density": mkgrid.Density(lambda x, y, z: 1 + x, 3, name="mine"), "grid": unit})()
    assert plot.thesis_slices(other) == [(2, 0.5), (2, 0.25), (2, 0.125)]
    # on a box the planes are the same fractions of its sides
    boxed = type("R", (), {"density": other.density, "grid": mkgrid.Grid(4, 3, ((0, 1), (0, 1), (-1, 3)))})()
    assert plot.thesis_slices(boxed) == [(2, 1.0), (2, 0.0), (2, -0.5)]


def _is_png(path):
    data = path.read_bytes()
    return len(data) > 1000 and data.startswith(PNG)


def test_save_figures_2d(result2, tmp_path):
    paths = plot.save_figures(result2, tmp_path / "figs", dpi=40)
    assert [p.name for p in paths] == ["density.png", "grid.png", "history.png"]
    assert all(_is_png(p) for p in paths)
    assert plt.get_fignums() == []  # no pyplot figures left behind


def test_save_figures_3d(result3, tmp_path):
    paths = plot.save_figures(result3, tmp_path, dpi=40, slices=[(2, 0.5), (0, 0.25)])
    assert [p.name for p in paths] == ["density.png", "slices.png", "history.png"]
    assert all(_is_png(p) for p in paths)


def test_default_slice_of_a_3d_box_lies_in_the_box():
    """On the box [0,2] x [0,1] x [1,2.5] the default plane is z' = 1.75, the box's middle: the density panel and
    the grid panel show the same plane (before: z' = 0.5, outside the box, the formula extrapolated)."""
    r = mkgrid.solve("1 + x*y*z", n=4, dim=3, box=((0, 2), (0, 1), (1, 2.5)))
    left, right = plot.plot_slice(r)
    assert left.get_title() == "ρ' on z' = 1.75"
    mean = float(r.vertices[:, :, plot.slice_index(r.vertices, 2, 1.75), 2].mean())
    assert f"z' ≈ {mean:.3g}" in right.get_title() and 1.0 <= mean <= 2.5
    assert plot.plot_density(r.density).get_title() == "ρ' on z' = 1.75"
    plt.close("all")
