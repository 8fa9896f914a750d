"""Moving a user's mesh: exact maps, faces kept, data kept, inverted elements refused, every bad input named."""

import json

import meshio
import numpy as np
import pytest
from scipy.integrate import quad
from scipy.optimize import brentq
from scipy.spatial import Delaunay

import mkgrid
from mkgrid.cli import main
from mkgrid.errors import InputError, RefusedOutputError
from mkgrid.meshes import read_mesh, save_mesh
from mkgrid.move import default_cells, move_mesh

AMP = 0.5


def _layer(y):
    return 1 + 20 * np.exp(-((y - 0.7) ** 2) / 0.01)


def _rearrangement(rho, lo, hi):
    """The exact 1-D optimal map of the uniform density on [lo, hi] onto rho (by quadrature and root finding)."""
    total = quad(rho, lo, hi, points=[0.7], limit=200)[0]

    def T(t):
        target = (t - lo) / (hi - lo) * total
        if target <= 0 or target >= total:
            return t
        return brentq(lambda s: quad(rho, lo, s, points=[0.7] if lo < 0.7 < s else None, limit=200)[0] - target,
                      lo, hi, xtol=1e-14)
    return np.vectorize(T)


def _unstructured(box=((0.0, 1.0), (0.0, 1.0)), m=9, seed=0):
    """A Delaunay triangulation of a jittered lattice with points on every side and the corners."""
    (x0, x1), (y0, y1) = box
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 1, m)
    X, Y = np.meshgrid(s, s, indexing="ij")
    jitter = rng.uniform(-0.3, 0.3, X.shape + (2,)) / (m - 1)
    jitter[0, :, 0] = jitter[-1, :, 0] = jitter[:, 0, 1] = jitter[:, -1, 1] = 0
    jitter[[0, -1], :, 1] = jitter[:, [0, -1], 0] = 0
    P = np.stack([X, Y], -1) + jitter
    P[..., 0] = x0 + (x1 - x0) * np.clip(P[..., 0], 0, 1)
    P[..., 1] = y0 + (y1 - y0) * np.clip(P[..., 1], 0, 1)
    P = P.reshape(-1, 2)
    return meshio.Mesh(np.column_stack([P, np.zeros(len(P))]), [("triangle", Delaunay(P).simplices)],
                       point_data={"f": P[:, 0] * P[:, 1]}, cell_data={"id": [np.arange(len(Delaunay(P).simplices))]})


def test_separable_density_moves_points_by_the_exact_1d_map():
    """rho'(x, y) = rho(y) has the map (x, T(y)), T the 1-D rearrangement: the moved points agree with it."""
    mesh = _unstructured()
    out = move_mesh(mesh, lambda x, y: 1 + AMP * np.cos(np.pi * y), n=64)
    assert out.grid_result.converged and out.inverted == 0 and not out.refused
    y = mesh.points[:, 1]
    T = _rearrangement(lambda s: 1 + AMP * np.cos(np.pi * s), 0.0, 1.0)(y)
    assert np.abs(out.mesh.points[:, 1] - T).max() < 2e-4
    assert np.abs(out.mesh.points[:, 0] - mesh.points[:, 0]).max() < 2e-4
    assert np.array_equal(out.mesh.points[:, 2], mesh.points[:, 2])  # the z column is kept


def test_points_on_sides_stay_on_them_and_corners_are_fixed():
    box = ((-1.0, 3.0), (0.0, 2.0))
    mesh = _unstructured(box)
    out = move_mesh(mesh, "1 + 5*exp(-((x-1)**2 + (y-1)**2)/0.2)")
    assert out.box == box
    P, Q = mesh.points, out.mesh.points
    for k, (lo, hi) in enumerate(box):
        assert np.all(Q[P[:, k] == lo, k] == lo) and np.all(Q[P[:, k] == hi, k] == hi)
    corners = np.isin(P[:, 0], [-1.0, 3.0]) & np.isin(P[:, 1], [0.0, 2.0])
    assert corners.sum() == 4 and np.array_equal(Q[corners], P[corners])
    # points actually moved inside
    assert np.abs(Q - P).max() > 0.05


def test_connectivity_and_data_are_kept():
    mesh = _unstructured()
    out = move_mesh(mesh, "1 + x")
    assert np.array_equal(out.mesh.cells[0].data, mesh.cells[0].data)
    assert np.array_equal(out.mesh.point_data["f"], mesh.point_data["f"])
    assert np.array_equal(out.mesh.cell_data["id"][0], mesh.cell_data["id"][0])
    rep = out.report()
    assert rep["before"]["elements"] == rep["after"]["elements"] == len(mesh.cells[0].data)
    assert rep["inverted"] == 0 and rep["before"]["total_measure"] == pytest.approx(1.0)
    assert rep["after"]["total_measure"] == pytest.approx(1.0, abs=1e-9)
    # equidistribution: the spread of rho'*volume falls (the mesh was uniform, rho' is not)
    assert rep["after"]["spread"] < rep["before"]["spread"]


def _sliver_mesh():
    """A valid triangulation of the square whose sliver (4, 5, 6) crosses the layer at y = 0.7."""
    pts = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.0, 0.4], [1.0, 0.95], [0.5, 0.685]], float)
    tri = np.array([[4, 5, 6], [0, 1, 5], [0, 5, 4], [4, 6, 3], [6, 5, 2], [6, 2, 3]])
    return meshio.Mesh(pts, [("triangle", tri)])


def test_an_inverted_element_is_refused():
    """The exact 1-D map inverts the sliver: T(0.685) < (T(0.4) + T(0.95)) / 2 (computed here by quadrature), while
    the sliver is positive before (0.685 > (0.4 + 0.95) / 2)."""
    from mkgrid.quality import signed_measures

    assert np.all(signed_measures(_sliver_mesh().points, _sliver_mesh().cells) > 0)
    T = _rearrangement(_layer, 0.0, 1.0)
    assert T(0.685) < 0.5 * (T(0.4) + T(0.95)) - 0.01
    out = move_mesh(_sliver_mesh(), lambda x, y: _layer(y), n=64)
    assert out.inverted == 1 and out.refused and out.status == "refused"
    with pytest.raises(RefusedOutputError, match="1 inverted element"):
        out.save("never-written.vtu")
    allowed = move_mesh(_sliver_mesh(), lambda x, y: _layer(y), n=64, allow_inverted=True)
    assert not allowed.refused


def test_a_solved_result_can_move_a_mesh_inside_its_box():
    r = mkgrid.solve("1 + x", n=16, box=((0, 2), (0, 1)))
    mesh = _unstructured(((0.5, 1.5), (0.0, 1.0)))
    out = move_mesh(mesh, r)
    # the points go through the result's map (the snap to the sides y = 0, 1 changes them by rounding only)
    assert np.allclose(out.mesh.points[:, :2], r.map(mesh.points[:, :2]), rtol=0, atol=1e-12)
    assert np.abs(out.mesh.points[:, 0] - mesh.points[:, 0]).max() > 0.01
    with pytest.raises(InputError, match="not inside the result's box"):
        move_mesh(_unstructured(((0.0, 3.0), (0.0, 1.0))), r, box=((0.0, 3.0), (0.0, 1.0)))
    with pytest.raises(InputError, match="n and solve options apply when a density is given"):
        move_mesh(mesh, r, n=8)


def test_default_cells_follow_the_mesh_size():
    assert default_cells(np.zeros((10_000, 2)), ((0, 1), (0, 1))) == 100
    assert default_cells(np.zeros((10, 2)), ((0, 1), (0, 1))) == 16  # clipped
    assert default_cells(np.zeros((40_000, 2)), ((0, 4), (0, 1))) == 100  # 100 per unit length
    assert default_cells(np.zeros((10**9, 3)), ((0, 1),) * 3) == 64


def test_bad_meshes_are_named(tmp_path):
    tri = np.array([[0, 1, 2]])
    with pytest.raises(InputError, match="no triangle, quad, tetra or hexahedron cells .*line"):
        move_mesh(meshio.Mesh(np.eye(3), [("line", np.array([[0, 1]]))]), "1")
    with pytest.raises(InputError, match=r"\d+ mesh points outside the box .* the first #\d+ at"):
        move_mesh(_unstructured(), "1", box=((0.0, 0.9), (0.0, 1.0)))
    bent = _unstructured()
    bent.points[0, 2] = 0.1
    with pytest.raises(InputError, match="do not lie in one plane"):
        move_mesh(bent, "1")
    with pytest.raises(InputError, match="is flat along axis 1"):
        move_mesh(meshio.Mesh(np.array([[0, 0], [1, 0], [2, 0]], float), [("triangle", tri)]), "1")
    broken = tmp_path / "broken.vtu"
    broken.write_text("not a mesh")
    with pytest.raises(InputError, match="broken.vtu"):
        move_mesh(broken, "1")


def test_cli_move(tmp_path, capsys):
    src = save_mesh(_unstructured(), tmp_path / "in.vtu")
    out = tmp_path / "out.msh"
    code = main(["move", str(src), "--density", "1 + 5*exp(-((x-0.5)**2 + (y-0.5)**2)/0.05)", "--out", str(out),
                 "--report", str(tmp_path / "r.json")])
    printed = capsys.readouterr().out
    assert code == 0 and "inverted: 0" in printed
    moved = read_mesh(out)
    assert moved.points.shape == (81, 2)
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["grid_status"] == "converged" and report["after"]["min_angle"] > 0


def test_cli_move_refuses_inverting_and_writes_nothing(tmp_path, capsys):
    src = save_mesh(_sliver_mesh(), tmp_path / "sliver.vtu")
    out = tmp_path / "moved.vtu"
    code = main(["move", str(src), "--density", "1 + 20*exp(-(y-0.7)**2/0.01)", "--out", str(out), "--n", "64"])
    err = capsys.readouterr().err
    assert code == 3 and "inverts 1 of 6 elements" in err and "nothing written" in err
    assert not out.exists() and list(tmp_path.iterdir()) == [src]
    code = main(["move", str(src), "--density", "1 + 20*exp(-(y-0.7)**2/0.01)", "--out", str(out), "--n", "64",
                 "--allow-inverted", "--quiet"])
    assert code == 0 and out.exists()


@pytest.mark.parametrize("args, message", [
    (["--out", "{tmp}/o.stl", "--density", "1"], "unknown mesh file suffix '.stl'"),
    (["--out", "{tmp}/o.vtu"], "needs one density"),
    (["--out", "{tmp}/missing/o.vtu", "--density", "1"], "does not exist"),
    (["--out", "{tmp}/o.vtu", "--density", "1", "--floor", "0.1"], "--floor needs --density-file"),
])
def test_cli_move_bad_input(tmp_path, capsys, args, message):
    src = save_mesh(_unstructured(), tmp_path / "in.vtu")
    code = main(["move", str(src), *[a.format(tmp=tmp_path) for a in args]])
    err = capsys.readouterr().err
    assert code == 1 and message in err and err.count("\n") == 1
    assert list(tmp_path.iterdir()) == [src]


def test_cli_move_unreadable_mesh(tmp_path, capsys):
    code = main(["move", str(tmp_path / "nope.vtu"), "--density", "1", "--out", str(tmp_path / "o.vtu")])
    err = capsys.readouterr().err
    assert code == 1 and "nope.vtu" in err and err.count("\n") == 1


def test_a_solve_whose_grid_left_the_box_moves_nothing(tmp_path, capsys):
    # a corner peak at 8^2: the solve ends unconverged (stagnated or tangled) with vertices outside the box, so
    # there is no map to move by
    density = "1 + 1e3*exp(-((x-0.01)**2+(y-0.01)**2)/0.0001)"
    with pytest.raises(RefusedOutputError, match=r"the solve ended (stagnated|tangled) \(exit \d\) with \d+ vertices "
                                                 r"outside"):
        move_mesh(_unstructured(), density, n=8)
    src = save_mesh(_unstructured(), tmp_path / "in.vtu")
    code = main(["move", str(src), "--density", density, "--n", "8", "--out", str(tmp_path / "o.vtu")])
    err = capsys.readouterr().err
    assert code == 3 and "defines no map of the box" in err and err.count("\n") == 1
    assert list(tmp_path.iterdir()) == [src]


def test_an_element_degenerate_before_is_not_counted_as_inverted_by_the_move():
    mesh = _unstructured()
    P = mesh.points.copy()
    tri = mesh.cells[0].data.copy()
    a, b = tri[0, 0], tri[0, 1]
    # a zero-area triangle: three collinear points already in the input (one new point between two others)
    P = np.vstack([P, 0.5 * (P[a] + P[b])])
    tri = np.vstack([tri, [a, b, len(P) - 1]])
    degenerate = meshio.Mesh(P, [("triangle", tri)])
    moved = move_mesh(degenerate, "1 + 5*exp(-((x-0.5)**2 + (y-0.5)**2)/0.05)", n=16)
    measure = np.abs(moved.before.measure)
    assert measure[-1] < 1e-12 * np.median(measure)  # degenerate before (to rounding)
    assert moved.inverted == 0 and not moved.refused


def test_cli_move_report_folder_is_refused_before_any_work(tmp_path, capsys):
    src = save_mesh(_unstructured(), tmp_path / "in.vtu")
    (tmp_path / "rep").mkdir()
    code = main(["move", str(src), "--density", "1", "--out", str(tmp_path / "o.vtu"), "--report",
                 str(tmp_path / "rep")])
    err = capsys.readouterr().err
    assert code == 1 and "--report" in err and "is a folder" in err and err.count("\n") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.vtu", "rep"]


def test_a_mesh_with_no_points_is_named():
    with pytest.raises(InputError, match="mesh has no points"):
        move_mesh(meshio.Mesh(np.zeros((0, 2)), [("triangle", np.zeros((0, 3), dtype=int))]), "1", n=8)


@pytest.mark.parametrize("cells", ["tetra", "hexahedron"])
def test_a_3d_mesh_with_its_boundary_faces_is_moved(tmp_path, cells):
    """mkgrid's own 3-D mesh output carries its boundary faces (triangles or quads) beside the tetrahedra or
    hexahedra, as Gmsh's meshes do: they are moved with the points and kept, the elements checked (before
    2026-12-14 every such mesh was refused as mixing 2-D and 3-D elements)."""
    from mkgrid.cli import main as cli

    src = tmp_path / "cube.msh"
    assert cli(["solve", "--example", "4", "--n", "4", "--no-plots", "--mesh-cells", cells, "--mesh", str(src),
                "--out", str(tmp_path / "o")]) == 0
    mesh = meshio.read(src)
    faces = {"tetra": "triangle", "hexahedron": "quad"}[cells]
    assert {b.type for b in mesh.cells} >= {cells, faces}
    moved = move_mesh(mesh, "1 + 3*x*y*z", n=8)
    assert moved.inverted == 0 and not moved.refused
    assert [b.type for b in moved.mesh.cells] == [b.type for b in mesh.cells]
    n_elements = sum(len(b.data) for b in mesh.cells if b.type == cells)
    assert moved.after.cells == n_elements  # the faces are not measured as elements
    # a boundary face's points stay on their face of the cube (its own constant coordinate)
    face = next(b.data for b in moved.mesh.cells if b.type == faces)
    P, Q = mesh.points[face], moved.mesh.points[face]
    on = np.isclose(P, 0.0, atol=1e-12) | np.isclose(P, 1.0, atol=1e-12)
    assert np.all(Q[on] == P[on]) and np.abs(Q - P).max() > 1e-3
    assert cli(["move", str(src), "--density", "1 + 3*x*y*z", "--n", "8", "--out", str(tmp_path / "m.vtu")]) == 0


def test_cli_move_of_a_folder_says_so(tmp_path, capsys):
    (tmp_path / "dir.vtu").mkdir()
    code = main(["move", str(tmp_path / "dir.vtu"), "--density", "1", "--out", str(tmp_path / "o.vtu")])
    err = capsys.readouterr().err
    assert code == 1 and "dir.vtu': a folder, not a mesh file" in err and err.count("\n") == 1
