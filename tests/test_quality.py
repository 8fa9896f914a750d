"""Tests of mkgrid.quality: angles, aspect ratio, skewness, measures and inversion, with known answers."""

import json
import math
import warnings

import numpy as np
import pytest

from mkgrid import quality
from mkgrid.diagnostics import corner_jacobians
from mkgrid.errors import InputError, PoorQualityWarning
from mkgrid.grid import Grid
from mkgrid.quality import (
    SMALL_ANGLE,
    element_quality,
    grid_quality,
    inverted_count,
    measure_spread,
    signed_measures,
    warn_if_poor,
)


def _quads(n1, n2):
    """Connectivity of the quads of an (n1+1) x (n2+1) vertex grid, C-order points, VTK corners."""
    idx = np.arange((n1 + 1) * (n2 + 1)).reshape(n1 + 1, n2 + 1)
    return np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], axis=-1).reshape(-1, 4)


# -- structured grids -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dim", [2, 3])
def test_unit_grid_is_perfect(dim):
    q = grid_quality(Grid(4, dim).points)
    assert q.cell_min_angle.shape == (4,) * dim
    assert np.allclose(q.cell_min_angle, 90.0, atol=1e-12) and np.allclose(q.cell_max_angle, 90.0, atol=1e-12)
    assert q.min_angle == pytest.approx(90.0) and q.max_angle == pytest.approx(90.0)
    assert q.max_aspect_ratio == pytest.approx(1.0) and q.max_skewness == pytest.approx(0.0, abs=1e-12)
    assert q.inverted_cells == 0 and q.small_angle_cells == 0 and q.cells == 4**dim


def test_shear_2d_angles_by_hand():
    t = 0.5
    v = Grid(3).points.copy()
    v[..., 0] += t * v[..., 1]                       # x' = x + t y: cells are parallelograms
    theta = math.degrees(math.atan(1.0 / t))         # angle between (1, 0) and (t, 1)
    q = grid_quality(v)
    assert np.allclose(q.cell_min_angle, theta, atol=1e-12)
    assert np.allclose(q.cell_max_angle, 180.0 - theta, atol=1e-12)
    assert np.allclose(q.cell_aspect_ratio, math.sqrt(1 + t * t))
    assert np.allclose(q.cell_skewness, (90.0 - theta) / 90.0)
    assert q.inverted_cells == 0


def test_shear_3d_face_angles():
    t = 0.75
    v = Grid(2, 3).points.copy()
    v[..., 0] += t * v[..., 2]                       # faces in the x-z planes become parallelograms
    theta = math.degrees(math.atan(1.0 / t))
    q = grid_quality(v)
    assert np.allclose(q.cell_min_angle, theta) and np.allclose(q.cell_max_angle, 180.0 - theta)
    assert q.inverted_cells == 0


def test_single_quad_by_hand():
    # a (0,0), b (1,0), c (1,1), e (0,2): angles 90, 90, 135, 45; edges 1, 1, sqrt 2, 2
    v = np.array([[[0.0, 0.0], [0.0, 2.0]], [[1.0, 0.0], [1.0, 1.0]]])
    q = grid_quality(v)
    assert q.min_angle == pytest.approx(45.0) and q.max_angle == pytest.approx(135.0)
    assert q.max_aspect_ratio == pytest.approx(2.0) and q.max_skewness == pytest.approx(0.5)


@pytest.mark.parametrize("cells, box, aspect", [((2, 4), ((0, 3), (0, 1)), 6.0),
                                                 ((2, 2, 3), ((0, 1), (0, 4), (0, 3)), 4.0)])
def test_rectangle_aspect_ratio(cells, box, aspect):
    q = grid_quality(Grid(cells, box=box).points)
    assert np.allclose(q.cell_aspect_ratio, aspect)
    assert q.max_aspect_ratio == pytest.approx(aspect)
    assert q.min_angle == pytest.approx(90.0) and q.max_skewness == pytest.approx(0.0, abs=1e-12)


def test_folded_quad_is_inverted():
    v = Grid(4).points.copy()
    v[2, 2] = [0.8, 0.8]                            # past the far corners of two of its four cells
    q = grid_quality(v)
    tangled = ~(corner_jacobians(v).min(axis=0) > 0)
    assert np.array_equal(q.cell_inverted, tangled) and q.inverted_cells == int(tangled.sum()) > 0
    assert q.max_angle > 180.0 and q.max_skewness > 1.0
    assert np.all(q.cell_max_angle[q.cell_inverted] > 180.0)
    assert np.all(q.cell_max_angle[~q.cell_inverted] < 180.0)


def test_inverted_hex_corner():
    v = Grid(2, 3).points.copy()
    v[1, 1, 1] = [0.9, 0.9, 0.9]
    q = grid_quality(v)
    assert q.cell_inverted[1, 1, 1] and not q.cell_inverted[0, 0, 0]
    assert q.cell_max_angle[1, 1, 1] > 180.0


def test_squashed_cells_warn():
    # a thin middle row (height 0.02); vertex (1, 1) slid 0.3 along it: two slivers of angle atan(0.02 / 0.3)
    x, y = np.array([0, 1 / 3, 2 / 3, 1]), np.array([0, 0.49, 0.51, 1])
    v = np.stack(np.meshgrid(x, y, indexing="ij"), axis=-1)
    v[1, 1, 0] += 0.3
    q = grid_quality(v)
    sliver = math.degrees(math.atan(0.02 / 0.3))
    assert q.min_angle == pytest.approx(sliver) and q.max_angle == pytest.approx(180 - sliver)
    assert q.min_angle < SMALL_ANGLE and q.inverted_cells == 0 and q.small_angle_cells == 2
    assert np.allclose(q.cell_min_angle[:2, 1], sliver)
    with pytest.warns(PoorQualityWarning) as record:
        assert warn_if_poor(q) is True
    assert record[0].filename == __file__           # stacklevel=2: the caller of warn_if_poor
    message = str(record[0].message)
    assert "\n" not in message
    assert f"{q.min_angle:.3g} degrees" in message
    assert f"{q.small_angle_cells} of {q.cells} cells" in message


def test_good_grid_does_not_warn():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert warn_if_poor(grid_quality(Grid(3).points)) is False


def test_as_dict_is_plain_json():
    d = grid_quality(Grid(3).points).as_dict()
    assert set(d) == {"min_angle", "max_angle", "max_aspect_ratio", "max_skewness", "inverted_cells",
                      "small_angle_cells", "poor"}
    assert all(type(x) in (float, int, bool) for x in d.values()) and d["poor"] is False
    json.dumps(d, allow_nan=False)


def test_batches_give_the_same_answer(monkeypatch):
    rng = np.random.default_rng(1)
    v = Grid((5, 4, 3), box=((0, 2), (0, 1), (0, 1))).points
    v = v + 0.02 * rng.standard_normal(v.shape)
    whole = grid_quality(v)
    monkeypatch.setattr(quality, "_CHUNK", 7)
    parts = grid_quality(v)
    for name in ("cell_min_angle", "cell_max_angle", "cell_aspect_ratio", "cell_skewness", "cell_inverted"):
        assert np.array_equal(getattr(whole, name), getattr(parts, name))


@pytest.mark.parametrize("shape, match", [((3, 3), "vertices must be shaped"),
                                          ((3, 3, 3), "vertices must be shaped"),
                                          ((1, 3, 2), "at least 2 vertices"),
                                          ((3, 3, 3, 2), "vertices must be shaped")])
def test_grid_quality_rejects_bad_shapes(shape, match):
    with pytest.raises(InputError, match=match):
        grid_quality(np.zeros(shape))


def test_grid_quality_rejects_nan():
    v = Grid(2).points.copy()
    v[1, 1, 0] = np.nan
    with pytest.raises(InputError, match="1 non-finite"):
        grid_quality(v)


# -- unstructured elements ------------------------------------------------------------------------------------------


def test_regular_tetrahedron_dihedral():
    P = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=float)
    q = element_quality(P, [("tetra", np.array([[0, 1, 2, 3]]))])
    assert q.min_angle == pytest.approx(math.degrees(math.acos(1 / 3))) == pytest.approx(q.max_angle)
    assert q.max_skewness == pytest.approx(0.0, abs=1e-12)
    assert q.measure[0] == pytest.approx(-8 / 3) and q.orientation == -1.0 and q.inverted_elements == 0


def test_corner_tetrahedron_dihedrals():
    # 0, e1, e2, e3: right angles along the three edges at the origin, arccos(1/sqrt 3) along the others
    P = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    q = element_quality(P, [("tetra", np.array([[0, 1, 2, 3]]))])
    assert q.max_angle == pytest.approx(90.0)
    assert q.min_angle == pytest.approx(math.degrees(math.acos(1 / math.sqrt(3))))
    assert q.measure[0] == pytest.approx(1 / 6)


def test_triangle_angles_and_zero_z_column():
    P = np.array([[0, 0], [1, 0], [0.5, math.sqrt(3) / 2], [1.5, math.sqrt(3) / 2]])
    tri = [("triangle", np.array([[0, 1, 2], [1, 3, 2]]))]
    q = element_quality(P, tri)
    assert q.min_angle == pytest.approx(60.0) and q.max_angle == pytest.approx(60.0)
    assert np.allclose(q.measure, math.sqrt(3) / 4)
    q3 = element_quality(np.column_stack([P, np.zeros(4)]), tri)
    assert np.array_equal(q3.measure, q.measure)
    with pytest.raises(InputError, match="plane z = constant"):
        element_quality(np.column_stack([P, np.arange(4.0)]), tri)


def test_quads_match_grid_quality_and_ignore_lines():
    rng = np.random.default_rng(2)
    v = Grid((4, 3), box=((0, 2), (0, 1))).points
    v = v + 0.03 * rng.standard_normal(v.shape)
    g = grid_quality(v)
    cells = [("line", np.array([[0, 1]])), ("quad", _quads(4, 3)), ("vertex", np.array([[0]]))]
    e = element_quality(v.reshape(-1, 2), cells)
    assert e.cells == 12 and e.cell_types == ("quad",)
    assert np.allclose(e.cell_min_angle, g.cell_min_angle.ravel())
    assert np.allclose(e.cell_max_angle, g.cell_max_angle.ravel())
    assert np.allclose(e.cell_skewness, g.cell_skewness.ravel())


def test_bilinear_and_trilinear_measures_tile_the_box():
    rng = np.random.default_rng(3)
    for cells, box in (((4, 3), ((0, 2), (0, 1))), ((3, 2, 2), ((0, 1), (0, 2), (-1, 1)))):
        grid = Grid(cells, box=box)
        v = grid.points.copy()
        inner = tuple(slice(1, -1) for _ in cells)
        v[inner] += 0.05 * rng.standard_normal(v[inner].shape)
        d = len(cells)
        if d == 2:
            conn = [("quad", _quads(*cells))]
        else:
            from mkgrid.meshes import grid_mesh

            conn = grid_mesh(v, boundary=False).cells
        m = signed_measures(v.reshape(-1, d), conn)
        assert np.all(m > 0) and m.sum() == pytest.approx(grid.volume, rel=1e-12)


def test_affine_hexahedron_volume():
    A = np.array([[2.0, 0.3, 0.0], [0.0, 1.0, 0.2], [0.1, 0.0, 0.5]])
    cube = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
    q = element_quality(cube @ A.T, {"hexahedron": np.arange(8)[None]})
    assert q.measure[0] == pytest.approx(np.linalg.det(A))


def test_one_flipped_element_in_one_mesh():
    v = Grid(3).points.reshape(-1, 2)
    quads = _quads(3, 3)
    quads[4] = quads[4][::-1]                       # clockwise
    q = element_quality(v, [("quad", quads)])
    assert q.orientation == 1.0 and q.inverted_elements == 1 and q.cell_inverted[4]
    assert q.cell_max_angle[4] > 180 and q.max_angle > 180
    assert q.spread == math.inf


def test_mirrored_mesh_keeps_ordinary_angles():
    v = Grid(3).points.reshape(-1, 2) * np.array([-1.0, 1.0])
    q = element_quality(v, [("quad", _quads(3, 3))])
    assert q.orientation == -1.0 and q.inverted_elements == 0
    assert q.min_angle == pytest.approx(90.0) and q.max_angle == pytest.approx(90.0)
    assert np.all(q.measure < 0) and q.spread == pytest.approx(1.0)


def test_inverted_count_after_a_move():
    from mkgrid.meshes import grid_mesh

    v = Grid(3).points
    mesh = grid_mesh(v, cells="triangle", diagonal="fixed")
    before = mesh.points
    after = before.copy()
    assert inverted_count(before, after, mesh.cells) == 0
    # vertex (1, 1) pushed past the edge (2,1)-(2,2): of its six triangles only (1,1)-(2,1)-(2,2) flips
    k = np.ravel_multi_index((1, 1), v.shape[:-1])
    after[k] = [0.75, 0.5]
    flipped = signed_measures(after, mesh.cells) <= 0
    assert int(flipped.sum()) == 1 and flipped[2 * np.ravel_multi_index((1, 1), (3, 3))]
    assert inverted_count(before, after, mesh.cells) == 1
    assert element_quality(after, mesh.cells).inverted_elements == 1
    # a reference that was all clockwise: the same move flips the same elements
    mirror = np.array([-1.0, 1.0])
    assert inverted_count(before * mirror, after * mirror, mesh.cells) == 1


def test_inverted_count_one_tetrahedron():
    P = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], dtype=float)
    cells = [("tetra", np.array([[0, 1, 2, 3], [1, 2, 3, 4]]))]
    moved = P.copy()
    moved[4] = [0.1, 0.1, 0.1]                      # through the face 1-2-3
    assert inverted_count(P, moved, cells) == 1
    with pytest.raises(InputError, match="points_after must be shaped like points_before"):
        inverted_count(P, moved[:4], cells)


def test_measure_spread():
    assert measure_spread([1.0, 2.0, 4.0]) == pytest.approx(4.0)
    assert measure_spread([1.0, 2.0, 4.0], [4.0, 2.0, 1.0]) == pytest.approx(1.0)
    assert measure_spread([1.0, -1.0]) == math.inf
    assert math.isnan(measure_spread([]))
    with pytest.raises(InputError, match=r"weights must be shaped like the measures, \(3,\), got shape \(2,\)"):
        measure_spread([1.0, 2.0, 4.0], [1.0, 2.0])


def test_weights_callable_equidistribution():
    grid = Grid(4)
    v = grid.points.copy()
    v[..., 0] = v[..., 0] ** 2                       # cells of width 2 x h: rho' = 1 / (2 x) equidistributes
    q = element_quality(v.reshape(-1, 2), [("quad", _quads(4, 4))])
    assert q.spread > 3
    areas = q.measure
    w = 1.0 / areas
    assert element_quality(v.reshape(-1, 2), [("quad", _quads(4, 4))], weights=w).spread == pytest.approx(1.0)
    seen = {}

    def density(x):
        seen["shape"] = x.shape
        return np.ones(len(x))

    assert element_quality(v.reshape(-1, 2), [("quad", _quads(4, 4))], weights=density).spread == q.spread
    assert seen["shape"] == (16, 2)
    with pytest.raises(InputError, match=r"weights must give one value per element, shape \(16,\)"):
        element_quality(v.reshape(-1, 2), [("quad", _quads(4, 4))], weights=np.ones(3))


def test_element_as_dict_and_warning():
    P = np.array([[0, 0], [1, 0], [0.5, 0.02]])
    q = element_quality(P, [("triangle", np.array([[0, 1, 2]]))])
    d = q.as_dict()
    json.dumps(d, allow_nan=False)
    assert d["elements"] == 1 and d["cell_types"] == ["triangle"] and d["inverted_elements"] == 0
    assert d["total_measure"] == pytest.approx(0.01)
    with pytest.warns(PoorQualityWarning, match=r"1 of 1 cells have an angle below 5 degrees"):
        warn_if_poor(q)


@pytest.mark.parametrize("points, cells, match", [
    (np.zeros((3, 2)), [("line", np.array([[0, 1]]))], "cells hold no triangle, quad, tetra, hexahedron cells"),
    (np.zeros((3, 2)), [("triangle", np.array([[0, 1, 5]]))], r"refers to points outside 0\.\.2"),
    (np.zeros((3, 2)), [("triangle", np.array([[0, 1]]))], r"integers shaped \(m, 3\)"),
    (np.zeros((4, 2)), [("tetra", np.array([[0, 1, 2, 3]]))], "3 coordinates for 3-D cells"),
    (np.zeros((3, 4)), [("triangle", np.array([[0, 1, 2]]))], r"points must be shaped \(n, 2\) or \(n, 3\)"),
    (np.zeros((3, 2)), 5, "cells must be a list"),
    (np.zeros((3, 2)), [("triangle", np.zeros((0, 3), dtype=int))], "no elements to measure"),
])
def test_element_quality_errors(points, cells, match):
    with pytest.raises(InputError, match=match):
        element_quality(points, cells)
