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


@pytest.mark.parametrize("cells, box, amplitude", [c for c in CASES if len(c[0]) == 2])
@pytest.mark.parametrize("orientation", [1.0, -1.0])
def test_serial_and_parallel_2d_quality_kernels_agree_with_the_reference(cells, box, amplitude, orientation):
    """Both 2-D kernels (serial below SERIAL_BELOW cells, parallel above) give the NumPy reference's angles to
    rounding and its inversion and aspect exactly (the same products and differences)."""
    from mkgrid import _cellkernels

    g, v = _perturbed(cells, box, amplitude, seed=11)
    ref = quality._box_kernel(quality._grid_corners(v, 0, cells[0]), orientation)
    for kernel in (_cellkernels._quality_serial_2d, _cellkernels._quality_parallel_2d):
        tmin, tmax, inverted, aspect = kernel(np.ascontiguousarray(v), orientation)
        np.testing.assert_allclose(tmin.ravel(), ref[0], rtol=0, atol=1e-10)
        np.testing.assert_allclose(tmax.ravel(), ref[1], rtol=0, atol=1e-10)
        np.testing.assert_array_equal(inverted.ravel(), ref[2])
        np.testing.assert_array_equal(aspect.ravel(), ref[3])


@pytest.mark.parametrize("cells, box, amplitude", [c for c in CASES if len(c[0]) == 2])
def test_one_pass_2d_diagnostics_equal_the_references(cells, box, amplitude):
    """Edge-mean Jacobian, smallest corner Jacobian and clipped centres in one pass: bit for bit the NumPy
    functions' values (the same operations in the same order); vertices pushed outside the box are clipped."""
    from mkgrid._cellkernels import diagnose_2d

    g, v = _perturbed(cells, box, amplitude, seed=5)
    v[0, 0] -= 0.3 * g.spacing  # outside the box: its cell's centre may be clipped
    J, corners, centres = diagnose_2d(np.ascontiguousarray(v), np.asarray(g.spacing), g.lower, g.upper)
    np.testing.assert_array_equal(J, diagnostics.cell_jacobian(v, g.spacing))
    np.testing.assert_array_equal(corners, diagnostics.corner_jacobians(v, g.spacing).min(axis=0))
    np.testing.assert_array_equal(centres, np.clip(diagnostics.cell_centres(v), g.lower, g.upper))


def test_counts_of_outside_vertices_and_nonmonotone_stencils():
    """The compiled counts against the NumPy definitions: vertices outside the box (or not finite), stencils
    that break (3.10)/(3.12) on square and on unequal cells."""
    from mkgrid._cellkernels import count_nonmonotone
    from mkgrid.grid import axis_scales
    from mkgrid.stencils import monotone_violations

    g = Grid((6, 4), 2, box=((0, 2), (0, 1)))
    v = g.points.copy()
    v[1, 1, 0] = np.nan        # not finite: counted
    v[2, 3] = (2.5, 0.5)       # outside along x: counted
    v[0, 0] = (-1e-13, 0.0)    # within the slack of 1e-12 of a side (2e-12 along x): inside
    v[0, 4] = (0.0, 1 + 2e-12)  # beyond the slack along y (1e-12): counted
    assert diagnostics.outside_vertices(v, box=g.box) == 3
    rng = np.random.default_rng(0)
    for d, spacing in ((2, (0.1, 0.1)), (2, (0.2, 0.05)), (3, (0.1, 0.1, 0.1)), (3, (0.1, 0.2, 0.05))):
        A = rng.uniform(-0.3, 1.0, (500, d, d))
        A = 0.5 * (A + np.swapaxes(A, -1, -2))
        s = axis_scales(spacing)
        scaled = not np.allclose(s, 1.0, rtol=0, atol=1e-15)
        got = count_nonmonotone(A, np.multiply.outer(s, s), scaled, 1e-10)
        want = int(monotone_violations(A, h=spacing).sum())
        assert got == want and 0 < want < 500


def test_2d_extreme_corners_are_chosen_as_atan2_orders_them():
    """The serial 2-D kernel picks a cell's extreme corners by comparing (dot, |cross|) pairs and takes atan2 of
    those two only: on cells with nearly equal, zero, 180-degree and reflex corners and zero-length edges it gives
    the reference's extremes of all four atan2 angles."""
    from mkgrid import _cellkernels

    rng = np.random.default_rng(12)
    cells = []
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])  # VTK order
    cells.append(square)
    cells.append(square + 1e-13 * rng.standard_normal((4, 2)))  # four corners within rounding of 90 degrees
    cells.append(np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [0.0, 1.0]]))  # a 180-degree corner
    cells.append(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 0.0]]))  # a zero-length edge
    cells.append(np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]))  # flat: corners of 0 and 180 degrees
    cells.append(np.array([[0.0, 0.0], [1.0, 0.0], [0.2, 0.2], [0.0, 1.0]]))  # a reflex (inverted) corner
    cells.append(np.array([[0.0, 0.0], [1.0, 1e-9], [2.0, 0.0], [1.0, 1.0]]))  # nearly 180 degrees
    cells.append(square[[1, 0, 3, 2]])  # mirrored: every corner inverted
    cells += [square + 0.45 * rng.uniform(-1, 1, (4, 2)) for _ in range(200)]
    for orientation in (1.0, -1.0):
        for P in cells:
            v = np.empty((2, 2, 2))
            v[0, 0], v[1, 0], v[1, 1], v[0, 1] = P  # corners (i, j) of the VTK order
            tmin, tmax, inverted, _ = _cellkernels._quality_serial_2d(v, orientation)
            ref = quality._box_kernel(P[None], orientation)
            assert tmin[0, 0] == pytest.approx(ref[0][0], abs=1e-9)
            assert tmax[0, 0] == pytest.approx(ref[1][0], abs=1e-9)
            assert bool(inverted[0, 0]) == bool(ref[2][0])
