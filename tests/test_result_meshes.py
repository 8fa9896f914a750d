"""A result as a mesh: result.to_meshio / save_mesh, the CLI's --mesh, and shape quality in results and reports."""

import json
import warnings

import numpy as np
import pytest

import mkgrid
from mkgrid.cli import main
from mkgrid.errors import PoorQualityWarning
from mkgrid.meshes import BOUNDARY_TAGS, read_mesh


@pytest.fixture(scope="module")
def boxed():
    return mkgrid.solve("1 + 3*exp(-((x-1)**2 + (y-0.5)**2)/0.05)", n=(16, 8), box=((0, 2), (0, 1)))


@pytest.mark.parametrize("suffix", [".vtu", ".vtk", ".xdmf", ".msh"])
@pytest.mark.parametrize("cells", ["quad", "triangle"])
def test_every_format_round_trips_the_result(boxed, tmp_path, suffix, cells):
    path = boxed.save_mesh(tmp_path / f"grid{suffix}", cells=cells)
    mesh = read_mesh(path)
    assert np.allclose(mesh.points, boxed.vertices.reshape(-1, 2), atol=1e-12)
    volume = [b for b in mesh.cells if b.type == cells][0]
    assert len(volume.data) == 16 * 8 * (1 if cells == "quad" else 2)
    assert np.allclose(mesh.point_data["potential"], boxed.potential.reshape(-1))
    assert np.allclose(mesh.point_data["displacement"][:, :2], (boxed.vertices - boxed.grid.points).reshape(-1, 2))
    rho = boxed.density(boxed.vertices)
    assert np.allclose(mesh.point_data["density"], rho.reshape(-1))
    # boundary tags: every side has its facets, on that side of the box
    lines = [b for b in mesh.cells if b.type == "line"][0].data
    tags = mesh.cell_data["boundary"][[i for i, b in enumerate(mesh.cells) if b.type == "line"][0]]
    for side, coord, value in (("x_min", 0, 0.0), ("x_max", 0, 2.0), ("y_min", 1, 0.0), ("y_max", 1, 1.0)):
        facets = lines[tags == BOUNDARY_TAGS[side]]
        assert len(facets) == (8 if coord == 0 else 16)
        assert np.allclose(mesh.points[facets][..., coord], value, atol=1e-12)
    if suffix != ".msh":  # Gmsh 2.2 through meshio holds no cell fields of ours (docs: meshes)
        jac = mesh.cell_data["jacobian"][[i for i, b in enumerate(mesh.cells) if b.type == cells][0]]
        expected = boxed.jacobian.reshape(-1)
        assert np.allclose(jac, expected if cells == "quad" else np.repeat(expected, 2))


def test_msh_is_read_by_scikit_fem_with_named_boundaries(boxed, tmp_path):
    skfem = pytest.importorskip("skfem")
    path = boxed.save_mesh(tmp_path / "grid.msh", cells="triangle")
    m = skfem.MeshTri.load(str(path))
    assert m.p.shape[1] == 17 * 9
    assert set(m.boundaries) >= {"x_min", "x_max", "y_min", "y_max"}
    # the facets skfem calls x_max lie on x = 2
    assert np.allclose(m.p[0, m.facets[:, m.boundaries["x_max"]]], 2.0)
    # the triangles cover the box: total area 2
    basis = skfem.Basis(m, skfem.ElementTriP1())
    assert basis.dx.sum() == pytest.approx(2.0, rel=1e-12)


def test_3d_result_as_tetrahedra(tmp_path):
    r = mkgrid.solve("1 + x*y*z", n=4, dim=3)
    mesh = r.to_meshio("tetra")
    tets = [b for b in mesh.cells if b.type == "tetra"][0].data
    assert len(tets) == 6 * 64
    P = mesh.points[tets]
    vol = np.einsum("...i,...i->...", np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), P[:, 3] - P[:, 0]) / 6
    assert np.all(vol > 0) and vol.sum() == pytest.approx(1.0, rel=1e-12)
    assert read_mesh(r.save_mesh(tmp_path / "g.vtu")).points.shape == (125, 3)


def test_quality_in_the_result_and_report(boxed):
    q = boxed.quality
    assert q is not None and 0 < q.min_angle <= 90 <= q.max_angle < 180
    rep = boxed.report()["quality"]
    assert rep["min_angle"] == pytest.approx(q.min_angle) and rep["inverted_cells"] == 0
    # the identity grid: right angles, aspect 1 on square cells
    flat = mkgrid.solve("1", n=8)
    assert flat.quality.min_angle == pytest.approx(90.0) and flat.quality.max_aspect_ratio == pytest.approx(1.0)


def test_small_angles_warn_but_keep_the_status():
    """A thin diagonal layer squeezes cells into rhombi: valid (untangled) but with angles below 5 degrees."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = mkgrid.solve("1 + 1000*exp(-(x-y)**2/0.002)", n=32)
    assert r.diagnostics.tangled_cells == 0 and r.quality.min_angle < 5.0
    poor = [w for w in caught if issubclass(w.category, PoorQualityWarning)]
    assert len(poor) == 1 and f"{r.quality.min_angle:.2g}" in str(poor[0].message)
    assert r.report()["quality"]["poor"] is True and r.status == "converged"
    assert mkgrid.solve("1 + x", n=8).report()["quality"]["poor"] is False


def test_cli_mesh_file_inside_a_new_out_folder(tmp_path, capsys):
    out = tmp_path / "new"
    code = main(["solve", "--density", "1 + x", "--n", "8", "--out", str(out), "--no-plots", "--quiet",
                 "--mesh", str(out / "grid.vtu")])
    assert code == 0 and read_mesh(out / "grid.vtu").points.shape == (81, 2)


def test_cli_mesh_files(tmp_path, capsys):
    out = tmp_path / "o"
    code = main(["solve", "--density", "1 + x", "--n", "8", "--out", str(out), "--no-plots",
                 "--mesh", str(tmp_path / "a.vtu"), "--mesh", str(tmp_path / "b.msh"), "--mesh-cells", "triangle"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "a.vtu" in printed and "b.msh" in printed and "cell angles:" in printed
    for name in ("a.vtu", "b.msh"):
        mesh = read_mesh(tmp_path / name)
        assert any(b.type == "triangle" for b in mesh.cells)
    report = json.loads((out / "report.json").read_text())
    assert report["quality"]["inverted_cells"] == 0


def test_cli_failed_mesh_write_leaves_no_report_and_no_files(tmp_path, capsys, monkeypatch):
    # the second --mesh fails (a full disk) after the output folder and the first mesh were written: every file of
    # the run goes, and other files in the folder stay
    out = tmp_path / "o"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    real = mkgrid.GridResult.save_mesh
    calls = []

    def save_mesh(self, path, **kw):
        calls.append(path)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        return real(self, path, **kw)

    monkeypatch.setattr(mkgrid.GridResult, "save_mesh", save_mesh)
    code = main(["solve", "--density", "1 + x", "--n", "8", "--out", str(out), "--no-plots",
                 "--mesh", str(tmp_path / "a.vtu"), "--mesh", str(out / "b.vtu")])
    err = capsys.readouterr().err
    assert code == 1 and err.count("\n") == 1
    assert "cannot write --mesh" in err and "b.vtu" in err and "No space left on device" in err
    assert len(calls) == 2
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    assert not (tmp_path / "a.vtu").exists()


@pytest.mark.parametrize("name, message", [("grid.stl", "unknown mesh file suffix '.stl'"),
                                           ("missing/grid.vtu", "does not exist"),
                                           ("o/grid.vtk", "is the run's own grid.vtk in --out")])
def test_cli_bad_mesh_paths_are_refused_before_solving(tmp_path, capsys, name, message):
    out = tmp_path / "o"
    code = main(["solve", "--density", "1 + x", "--n", "8", "--out", str(out), "--mesh", str(tmp_path / name)])
    err = capsys.readouterr().err
    assert code == 1 and message in err and err.count("\n") == 1
    assert not out.exists()


def test_a_grid_that_left_the_box_defines_no_map(boxed):
    from dataclasses import replace

    v = boxed.vertices.copy()
    v[3, 3, 1] = 1.5  # a vertex outside [0, 2] x [0, 1]
    bad = replace(boxed, vertices=v, status=mkgrid.Status.LEFT_BOX,
                  diagnostics=replace(boxed.diagnostics, outside_vertices=1))
    from mkgrid.errors import RefusedOutputError

    for call in (bad.map, bad.inverse_map):  # refused, as mkgrid move refuses such a result
        with pytest.raises(RefusedOutputError, match=r"this result \(left_box\) has 1 vertices outside the box"):
            call(np.array([[0.5, 0.5]]))
    assert np.allclose(boxed.map(boxed.grid.points), boxed.vertices, atol=1e-12)
