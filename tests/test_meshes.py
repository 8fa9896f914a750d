"""Tests of mkgrid.meshes: structured grids as meshio meshes, splits, boundary tags, mesh files."""

import math
from collections import Counter
from itertools import product

import meshio
import numpy as np
import pytest

from mkgrid import meshes
from mkgrid.errors import InputError
from mkgrid.grid import Grid
from mkgrid.meshes import BOUNDARY_TAGS, SIDES, grid_mesh, read_mesh, save_mesh
from mkgrid.quality import element_quality, signed_measures

BOX2 = ((0.0, 2.0), (-1.0, 0.5))
BOX3 = ((0.0, 2.0), (-1.0, 0.5), (1.0, 2.0))
TYPES = [(2, "quad"), (2, "triangle"), (3, "hexahedron"), (3, "tetra")]
SUFFIXES = [".vtu", ".vtk", ".xdmf", ".msh"]


def _grid(dim, cells=None):
    return Grid(cells or ((4, 3) if dim == 2 else (3, 2, 2)), box=BOX2 if dim == 2 else BOX3)


def _deformed(grid, amp=0.03):
    """A smooth deformation fixing every boundary vertex (so the box is tiled exactly)."""
    u = grid.to_unit(grid.points)
    d = grid.dim
    v = grid.points.copy()
    for k in range(d):
        bump = np.sin(2 * np.pi * u[..., k])
        for j in range(d):
            if j != k:
                bump = bump * np.sin(np.pi * u[..., j])
        v[..., k] += amp * grid.lengths[k] * bump
    return v


def _on_side(points, grid, name):
    k, upper = divmod(SIDES.index(name), 2)
    value = grid.box[k][upper]
    return np.allclose(points[..., k], value, atol=1e-14)


# -- building -----------------------------------------------------------------------------------------------------


def test_numbering_2d_quads():
    grid = _grid(2)
    v = _deformed(grid)
    m = grid_mesh(v)
    assert np.array_equal(m.points, v.reshape(-1, 2))
    quads = m.cells[0].data
    idx = np.arange(grid.size).reshape(grid.shape)
    for i, j in product(range(grid.cells[0]), range(grid.cells[1])):
        c = np.ravel_multi_index((i, j), grid.cells)
        assert list(quads[c]) == [idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]]


def test_numbering_3d_hexahedra():
    grid = _grid(3)
    m = grid_mesh(grid.points)
    idx = np.arange(grid.size).reshape(grid.shape)
    i, j, k = 1, 0, 1
    c = np.ravel_multi_index((i, j, k), grid.cells)
    bits = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)]
    assert list(m.cells[0].data[c]) == [idx[i + a, j + b, k + e] for a, b, e in bits]


@pytest.mark.parametrize("dim, cells", TYPES)
def test_volume_cells_positive_and_tile_the_box(dim, cells):
    grid = _grid(dim)
    m = grid_mesh(_deformed(grid), cells=cells)
    assert [b.type for b in m.cells] == [cells, meshes._FACET[cells]]
    q = element_quality(m.points, m.cells)
    per_cell = {"quad": 1, "triangle": 2, "hexahedron": 1, "tetra": 6}[cells]
    assert q.cells == per_cell * math.prod(grid.cells) and q.cell_types == (cells,)
    assert np.all(q.measure > 0) and q.inverted_elements == 0
    assert q.measure.sum() == pytest.approx(grid.volume, rel=1e-12)


@pytest.mark.parametrize("diagonal", ["shorter", "fixed", "alternate"])
def test_triangle_split_area(diagonal):
    grid = _grid(2, (5, 4))
    m = grid_mesh(_deformed(grid, 0.05), cells="triangle", diagonal=diagonal)
    area = signed_measures(m.points, m.cells)
    assert area.size == 2 * 20 and np.all(area > 0)
    assert area.sum() == pytest.approx(grid.volume, rel=1e-12)


def _diagonals(mesh):
    """Per quad, whether its two triangles share the diagonal a-c (vertex (i,j) to (i+1,j+1))."""
    tri = mesh.cells[0].data.reshape(-1, 2, 3)
    return np.array([len(set(t[0]) & set(t[1])) == 2 and t[0][0] == t[1][0] for t in tri])


@pytest.mark.parametrize("t, expect_ac", [(0.5, False), (-0.5, True)])
def test_shorter_diagonal_on_sheared_grid(t, expect_ac):
    v = Grid(3).points.copy()
    v[..., 0] += t * v[..., 1]                   # x' = x + t y: |a c|^2 = (1 + t)^2 + 1 against (1 - t)^2 + 1 (h = 1)
    m = grid_mesh(v, cells="triangle")
    assert np.all(_diagonals(m) == expect_ac)
    q = grid_mesh(v, cells="quad").cells[0].data[0]
    a, b, c, e = q
    expected = [[a, b, c], [a, c, e]] if expect_ac else [[a, b, e], [b, c, e]]
    assert m.cells[0].data[:2].tolist() == expected
    assert np.all(_diagonals(grid_mesh(v, cells="triangle", diagonal="fixed")))


def test_shorter_diagonal_avoids_inverted_triangles():
    # a (0,0), b (3,-1), c (2.5,0), e (3,1): reflex at c; b-e (length 2) is shorter than a-c (2.5) but cuts outside
    v = np.array([[[0.0, 0.0], [3.0, 1.0]], [[3.0, -1.0], [2.5, 0.0]]])
    m = grid_mesh(v, cells="triangle")
    assert _diagonals(m).tolist() == [True]
    assert np.all(signed_measures(m.points, m.cells) > 0)


def test_alternate_diagonals():
    m = grid_mesh(Grid(4).points, cells="triangle", diagonal="alternate")
    ij = np.indices((4, 4)).sum(axis=0).ravel()
    assert np.array_equal(_diagonals(m), ij % 2 == 0)


def test_kuhn_split_is_conforming():
    grid = _grid(3, (3, 2, 2))
    m = grid_mesh(_deformed(grid), cells="tetra")
    tets = m.cells[0].data
    faces = Counter(tuple(sorted(t[list(f)])) for t in tets for f in ((1, 2, 3), (0, 2, 3), (0, 1, 3), (0, 1, 2)))
    assert set(faces.values()) == {1, 2}
    outer = {f for f, n in faces.items() if n == 1}
    boundary = {tuple(sorted(f)) for f in m.cells[1].data}
    assert outer == boundary and len(boundary) == len(m.cells[1].data)
    nb = 2 * 2 * (3 * 2 + 3 * 2 + 2 * 2)         # two triangles per boundary face
    assert len(boundary) == nb
    vol = signed_measures(m.points, m.cells)
    assert np.all(vol > 0) and vol.sum() == pytest.approx(grid.volume, rel=1e-12)


@pytest.mark.parametrize("dim, cells", TYPES)
def test_boundary_tags_sides_and_orientation(dim, cells):
    grid = _grid(dim)
    m = grid_mesh(_deformed(grid), cells=cells)
    facets = m.cells[1].data
    tags = m.cell_data["boundary"][1]
    assert np.array_equal(m.cell_data["boundary"][0], np.zeros(len(m.cells[0].data)))
    assert np.all(m.cell_data["gmsh:physical"][0] == 2 * dim + 1)
    assert np.array_equal(m.cell_data["gmsh:physical"][1], tags)
    assert np.array_equal(m.cell_data["gmsh:geometrical"][1], tags)
    assert tags.dtype == np.int32 and list(np.unique(tags)) == list(range(1, 2 * dim + 1))
    assert np.all(np.diff(tags) >= 0)                 # sides in tag order
    assert {k: list(v) for k, v in m.field_data.items()} == (
        {name: [BOUNDARY_TAGS[name], dim - 1] for name in SIDES[:2 * dim]} | {"domain": [2 * dim + 1, dim]})
    split = 2 if cells == "tetra" else 1
    for name in SIDES[:2 * dim]:
        k, upper = divmod(SIDES.index(name), 2)
        mine = facets[tags == BOUNDARY_TAGS[name]]
        assert len(mine) == split * math.prod(c for j, c in enumerate(grid.cells) if j != k)
        p = m.points[mine]
        assert _on_side(p, grid, name)
        outward = np.eye(dim)[k] * (1 if upper else -1)
        if dim == 2:
            t = p[:, 1] - p[:, 0]
            normal = np.column_stack([t[:, 1], -t[:, 0]])
        else:
            normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        assert np.all(normal @ outward > 0)


def test_point_and_cell_data():
    grid = _grid(3)
    v = grid.points
    cell_id = np.arange(math.prod(grid.cells)).reshape(grid.cells)
    m = grid_mesh(v, cells="tetra", point_data={"x": v[..., 0], "v": v},
                  cell_data={"id": cell_id, "vec": np.stack([cell_id, -cell_id], axis=-1)})
    assert np.array_equal(m.point_data["x"], v[..., 0].ravel()) and m.point_data["v"].shape == (grid.size, 3)
    ids = m.cell_data["id"]
    assert np.array_equal(ids[0], np.arange(len(m.cells[0].data)) // 6)
    assert m.cell_data["vec"][0].shape == (len(m.cells[0].data), 2)
    hexes = grid_mesh(v).cells[0].data
    for facet, owner in zip(m.cells[1].data, ids[1]):
        assert set(facet) <= set(hexes[owner])      # a boundary facet carries the value of the cell it bounds


def test_without_boundary():
    m = grid_mesh(Grid(3).points, boundary=False, cell_data={"c": np.ones((3, 3))})
    assert [b.type for b in m.cells] == ["quad"]
    assert {k: list(v) for k, v in m.field_data.items()} == {"domain": [5, 2]}
    assert len(m.cell_data["c"]) == 1 and np.array_equal(m.cell_data["boundary"][0], np.zeros(9))


@pytest.mark.parametrize("kwargs, match", [
    ({"cells": "hexagon"}, r"cells must be one of 'quad', 'triangle' for a 2-D grid, got cells='hexagon'"),
    ({"cells": "tetra"}, r"cells must be one of 'quad', 'triangle' for a 2-D grid, got cells='tetra'"),
    ({"diagonal": "longer"}, r"diagonal must be one of 'shorter', 'fixed', 'alternate', got diagonal='longer'"),
    ({"point_data": {"p": np.zeros((3, 3))}}, r"point_data\['p'\] must be a numeric array shaped \(4, 4\)"),
    ({"cell_data": {"c": np.zeros((4, 4))}}, r"cell_data\['c'\] must be a numeric array shaped \(3, 3\)"),
    ({"cell_data": {"boundary": np.zeros((3, 3))}}, "cell_data name 'boundary' is reserved"),
    ({"point_data": [1, 2]}, "point_data must be a dict"),
])
def test_grid_mesh_errors(kwargs, match):
    with pytest.raises(InputError, match=match):
        grid_mesh(Grid(3).points, **kwargs)


@pytest.mark.parametrize("shape, match", [((4, 4), r"vertices must be shaped .* got shape \(4, 4\)"),
                                          ((4, 4, 3), r"got shape \(4, 4, 3\)"),
                                          ((1, 4, 2), "at least 2 vertices along every axis")])
def test_grid_mesh_rejects_bad_vertices(shape, match):
    with pytest.raises(InputError, match=match):
        grid_mesh(np.zeros(shape))


def test_3d_rejects_2d_cell_names():
    with pytest.raises(InputError, match=r"'hexahedron', 'tetra' for a 3-D grid, got cells='quad'"):
        grid_mesh(Grid(2, 3).points, cells="quad")


# -- files --------------------------------------------------------------------------------------------------------


def _mesh_with_data(dim, cells):
    grid = _grid(dim)
    v = _deformed(grid)
    return grid_mesh(v, cells=cells, point_data={"speed": np.sin(v[..., 0]), "disp": v - grid.points},
                     cell_data={"area": np.cos(grid.cell_centres[..., 1]),
                                "tag": np.arange(math.prod(grid.cells), dtype=np.int32).reshape(grid.cells)})


def _assert_same(read, mesh, suffix):
    assert read.points.shape == mesh.points.shape and np.array_equal(read.points, mesh.points)
    assert [(b.type, b.data.tolist()) for b in read.cells] == [(b.type, b.data.tolist()) for b in mesh.cells]
    assert set(read.point_data) == set(mesh.point_data)
    for name, a in mesh.point_data.items():
        assert read.point_data[name].shape == a.shape and np.array_equal(read.point_data[name], a)
    kept = set(mesh.cell_data) if suffix != ".msh" else {"boundary", "gmsh:physical", "gmsh:geometrical"}
    assert set(read.cell_data) == kept
    for name in kept:
        for got, want in zip(read.cell_data[name], mesh.cell_data[name], strict=True):
            assert got.shape == want.shape and np.array_equal(got, want)
    assert read.cell_data["boundary"][1].dtype == np.int32
    if suffix == ".msh":
        assert {k: list(v) for k, v in read.field_data.items()} == {k: list(v) for k, v in mesh.field_data.items()}


@pytest.mark.parametrize("suffix", SUFFIXES)
@pytest.mark.parametrize("dim, cells", TYPES)
def test_round_trip(dim, cells, suffix, tmp_path):
    mesh = _mesh_with_data(dim, cells)
    points = mesh.points.copy()
    path = save_mesh(mesh, tmp_path / f"grid{suffix}")
    assert path == tmp_path / f"grid{suffix}" and path.is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"grid{suffix}"]     # no side files, no temporaries
    assert np.array_equal(mesh.points, points) and mesh.points.shape[1] == dim  # the mesh is not modified
    _assert_same(read_mesh(path), mesh, suffix)
    if suffix != ".xdmf":                           # plain meshio reads the file too (XDMF: meshio needs h5py)
        raw = meshio.read(path, file_format=meshes.FORMATS[suffix])
        assert raw.points.shape == (len(points), 3) and np.array_equal(raw.points[:, :dim], points)


@pytest.mark.parametrize("dim, cells, cls", [(2, "quad", "MeshQuad"), (2, "triangle", "MeshTri"),
                                             (3, "hexahedron", "MeshHex"), (3, "tetra", "MeshTet")])
def test_scikit_fem_reads_msh(dim, cells, cls, tmp_path):
    skfem = pytest.importorskip("skfem")
    grid = _grid(dim)
    mesh = grid_mesh(_deformed(grid), cells=cells)
    path = save_mesh(mesh, tmp_path / "grid.msh")
    fem = getattr(skfem, cls).load(str(path))
    assert fem.t.shape == mesh.cells[0].data.T.shape
    assert np.allclose(fem.p.T, mesh.points)
    assert set(fem.boundaries) == set(SIDES[:2 * dim])
    assert set(fem.subdomains) == {"domain"} and len(fem.subdomains["domain"]) == len(mesh.cells[0].data)
    tags = mesh.cell_data["boundary"][1]
    for name in SIDES[:2 * dim]:
        facets = fem.boundaries[name]
        assert len(facets) == np.sum(tags == BOUNDARY_TAGS[name])
        assert _on_side(fem.p.T[fem.facets[:, facets].ravel()], grid, name)
    assert sum(len(f) for f in fem.boundaries.values()) == len(fem.boundary_facets())


def test_2d_points_are_padded_in_files(tmp_path):
    mesh = grid_mesh(Grid(2).points, point_data={"v": Grid(2).points})
    path = save_mesh(mesh, tmp_path / "g.vtu")
    raw = meshio.vtu.read(str(path))
    assert raw.points.shape == (9, 3) and np.all(raw.points[:, 2] == 0)
    assert raw.point_data["v"].shape == (9, 3)
    back = read_mesh(path)
    assert back.points.shape == (9, 2) and back.point_data["v"].shape == (9, 2)


def test_zero_third_coordinate_of_3d_cells_is_kept(tmp_path):
    v = Grid(2, 3).points.copy()
    v[..., 2] = 0.0                                 # flat (degenerate) hexahedra: still a 3-D mesh
    path = save_mesh(grid_mesh(v), tmp_path / "g.vtu")
    assert read_mesh(path).points.shape == (27, 3)


def test_file_format_overrides_suffix(tmp_path):
    mesh = grid_mesh(Grid(2).points)
    path = save_mesh(mesh, tmp_path / "mesh.dat", file_format="vtu")
    assert np.array_equal(meshio.vtu.read(str(path)).points[:, :2], mesh.points)
    with pytest.raises(InputError, match=r"file_format must be one of gmsh, vtk, vtu, xdmf, got file_format='stl'"):
        save_mesh(mesh, tmp_path / "mesh.vtu", file_format="stl")


def test_save_errors(tmp_path):
    mesh = grid_mesh(Grid(2).points)
    with pytest.raises(InputError, match=r"unknown mesh file suffix '\.stl'; supported: \.vtu, \.vtk, \.xdmf, \.xmf, "
                                         r"\.msh"):
        save_mesh(mesh, tmp_path / "mesh.stl")
    with pytest.raises(InputError, match="the folder .*missing.* does not exist"):
        save_mesh(mesh, tmp_path / "missing" / "mesh.vtu")
    (tmp_path / "d.vtu").mkdir()
    with pytest.raises(InputError, match="is a folder, not a file"):
        save_mesh(mesh, tmp_path / "d.vtu")
    with pytest.raises(InputError, match="mesh must be a meshio.Mesh, got dict"):
        save_mesh({}, tmp_path / "mesh.vtu")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.vtu"]


def test_failing_writer_leaves_nothing(tmp_path, monkeypatch):
    mesh = grid_mesh(Grid(2).points)
    old = tmp_path / "mesh.vtu"
    old.write_text("old contents")

    def broken(path, *args, **kwargs):
        with open(path, "w") as f:
            f.write("half a file")
        raise OSError("disk full")

    monkeypatch.setattr(meshio, "write", broken)
    monkeypatch.setattr(meshes, "_XmlXdmfWriter", broken)
    with pytest.raises(OSError, match="disk full"):
        save_mesh(mesh, old)
    for suffix in (".msh", ".xdmf", ".vtk"):
        with pytest.raises(OSError, match="disk full"):
            save_mesh(mesh, tmp_path / f"new{suffix}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mesh.vtu"] and old.read_text() == "old contents"


def test_unwritable_data_is_an_input_error(tmp_path):
    # Gmsh holds 1, 3 or 9 components per field
    mesh = grid_mesh(Grid(2).points, point_data={"four": np.zeros((3, 3, 4))})
    with pytest.raises(InputError, match=r"mesh: cannot be written as gmsh .*1, 3, or 9 components"):
        save_mesh(mesh, tmp_path / "m.msh")
    assert list(tmp_path.iterdir()) == []


def test_read_errors(tmp_path):
    with pytest.raises(InputError, match=r"path '.*nothing\.vtu': no such file"):
        read_mesh(tmp_path / "nothing.vtu")
    (tmp_path / "mesh.stl").write_text("solid")
    with pytest.raises(InputError, match=r"unknown mesh file suffix '\.stl'; supported: \.vtu"):
        read_mesh(tmp_path / "mesh.stl")


@pytest.mark.parametrize("suffix", SUFFIXES)
@pytest.mark.parametrize("content", [b"garbage\n", b"", b"truncated"])
def test_unreadable_files(suffix, content, tmp_path):
    path = tmp_path / f"bad{suffix}"
    if content == b"truncated":
        good = save_mesh(grid_mesh(Grid(3).points, point_data={"p": np.ones((4, 4))}), tmp_path / f"good{suffix}")
        content = good.read_bytes()[:200]
    path.write_bytes(content)
    with pytest.raises(InputError, match=rf"path '.*bad\{suffix}': not a readable {meshes.FORMATS[suffix]} file") as e:
        read_mesh(path)
    assert "\n" not in str(e.value)
