"""The compiled per-cell kernels against their NumPy references (angles, aspect, inversion, corner Jacobians)."""

import numpy as np
import pytest

from mkgrid import diagnostics, quality
from mkgrid.grid import Grid

pytest.importorskip("numba")
from mkgrid._cellkernels import grid_quality_arrays, min_corner_jacobian  # noqa: E402


def _perturbed(cells, box, amplitude, seed):
    """A grid on ``box`` with random vertex displacements of ``amplitude`` cells (large ones fold cells)."""
    g = Grid(cells, len(cells), box=box)
    rng = np.random.default_rng(seed)
    return g, g.points + amplitude * rng.uniform(-1, 1, g.points.shape) * g.spacing


CASES = [((6, 4), ((0, 2), (0, 1)), 0.2), ((6, 4), ((0, 2), (0, 1)), 0.9),
         ((3, 5, 4), ((0, 1), (0, 3), (-1, 1)), 0.2), ((3, 5, 4), ((0, 1), (0, 3), (-1, 1)), 0.9)]


@pytest.mark.parametrize("cells, box, amplitude", CASES)
@pytest.mark.parametrize("orientation", [1.0, -1.0])
def test_quality_kernel_equals_the_numpy_reference(cells, box, amplitude, orientation):
    g, v = _perturbed(cells, box, amplitude, seed=len(cells) + int(10 * amplitude))
    ref = quality._box_kernel(quality._grid_corners(v, 0, cells[0]), orientation)
    got = grid_quality_arrays(v, orientation)
    for a, b in zip(got[:2], ref[:2]):
        np.testing.assert_allclose(a.ravel(), b, rtol=0, atol=1e-10)
    np.testing.assert_array_equal(got[2].ravel(), ref[2])
    np.testing.assert_allclose(got[3].ravel(), ref[3], rtol=1e-13)
    if amplitude > 0.5 and orientation > 0:  # large displacements fold some cells: inversion tested both ways
        assert 0 < got[2].sum() < got[2].size


@pytest.mark.parametrize("cells, box, amplitude", CASES)
def test_corner_kernel_equals_the_numpy_reference(cells, box, amplitude):
    g, v = _perturbed(cells, box, amplitude, seed=7)
    ref = diagnostics.corner_jacobians(v, g.spacing).min(axis=0)
    np.testing.assert_allclose(min_corner_jacobian(v, g.spacing), ref, rtol=1e-12, atol=1e-14)


def test_known_cells():
    """A unit square: 90 degrees, aspect 1, corner Jacobian 1; an affine shear by 45 degrees: 45 and 135."""
    v = np.stack(np.meshgrid([0.0, 1.0], [0.0, 1.0], indexing="ij"), axis=-1)
    tmin, tmax, inverted, aspect = grid_quality_arrays(v)
    assert (tmin[0, 0], tmax[0, 0], bool(inverted[0, 0]), aspect[0, 0]) == pytest.approx((90.0, 90.0, False, 1.0))
    assert min_corner_jacobian(v, (1.0, 1.0))[0, 0] == pytest.approx(1.0)
    sheared = v.copy()
    sheared[..., 0] += v[..., 1]
    tmin, tmax, _, aspect = grid_quality_arrays(sheared)
    assert (tmin[0, 0], tmax[0, 0], aspect[0, 0]) == pytest.approx((45.0, 135.0, np.sqrt(2.0)))
    # mirrored: every corner inverted, angles reported above 180
    mirrored = v[::-1]
    tmin, _, inverted, _ = grid_quality_arrays(mirrored)
    assert inverted[0, 0] and tmin[0, 0] == pytest.approx(270.0)
    assert min_corner_jacobian(mirrored, (1.0, 1.0))[0, 0] == pytest.approx(-1.0)


def test_grid_quality_and_diagnose_use_the_same_numbers_on_either_path(monkeypatch):
    g, v = _perturbed((8, 8), ((0, 1), (0, 1)), 0.9, seed=3)
    fast = quality.grid_quality(v)
    monkeypatch.setattr(quality, "available", lambda name: False)
    slow = quality.grid_quality(v)
    assert fast.as_dict() == pytest.approx(slow.as_dict(), rel=1e-12)
    np.testing.assert_array_equal(fast.cell_inverted, slow.cell_inverted)
    density = lambda x: np.ones(x.shape[:-1])  # noqa: E731
    d_fast = diagnostics.diagnose(v, g.points, density, g)[0]
    monkeypatch.setattr(diagnostics, "available", lambda name: False)
    d_slow = diagnostics.diagnose(v, g.points, density, g)[0]
    assert d_fast.as_dict() == pytest.approx(d_slow.as_dict(), rel=1e-12)
    assert d_fast.tangled_cells > 0
