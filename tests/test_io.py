"""Tests of mkgrid.io: npz archives, report.json and the VTK structured grid."""

import json
import math

import meshio
import numpy as np
import pytest

from mkgrid.diagnostics import cell_centres
from mkgrid.io import json_safe, load_npz, save_npz, save_report, save_vtk, vtk_order


def _reject_nan(token):
    raise AssertionError(f"non-standard JSON constant {token}")


@pytest.mark.parametrize("which", ["result2", "result3"])
def test_npz_round_trip(which, request, tmp_path):
    r = request.getfixturevalue(which)
    path = save_npz(r, tmp_path / "grid")
    assert path.name == "grid.npz" and path.exists()
    data = load_npz(path)
    assert set(data) == {"vertices", "potential", "jacobian", "target_jacobian", "controls"}
    m, d = r.n + 1, r.dim
    assert data["vertices"].shape == (m,) * d + (d,)
    assert data["potential"].shape == (m,) * d
    assert data["jacobian"].shape == (r.n,) * d
    assert data["controls"].shape == (m,) * d + (d, d)
    for name in data:
        np.testing.assert_array_equal(data[name], getattr(r, name))


def test_report_json_matches_result(result2, tmp_path):
    path = save_report(result2, tmp_path / "report.json")
    text = path.read_text()
    assert text.startswith("{\n  \"")  # indent 2
    rep = json.loads(text, parse_constant=_reject_nan)
    for key in ("n", "dim", "method", "converged", "status", "message", "error", "displacement", "min_jacobian",
                "iterations", "function_evaluations", "wall_time_s", "timings_s", "nonmonotone_points", "kappa",
                "mass_scale", "peak_memory_mib", "options"):
        assert key in rep, key
    assert rep["n"] == 12 and rep["dim"] == 2 and rep["method"] == "newton"
    assert rep["converged"] is result2.converged
    assert rep["error"] == result2.diagnostics.error
    assert rep["displacement"] == result2.diagnostics.displacement_root
    assert rep["min_jacobian"] == result2.diagnostics.min_jacobian
    assert rep["iterations"] == result2.iterations
    assert rep["function_evaluations"] == result2.function_evaluations
    assert rep["kappa"] == result2.kappa
    assert rep["mass_scale"] == result2.mass_scale
    assert rep["options"]["tol"] == result2.options.tol
    assert rep == json_safe(result2.report())


def test_json_safe_converts_numpy_and_nonfinite():
    out = json_safe({"a": np.float64(1.5), "b": np.int32(3), "c": np.bool_(True), "d": float("nan"),
                     "e": [np.inf, -np.inf, 2], "f": np.arange(3), 4: (None, "s"), "g": object})
    assert out == {"a": 1.5, "b": 3, "c": True, "d": None, "e": [None, None, 2], "f": [0, 1, 2],
                   "4": [None, "s"], "g": str(object)}
    assert type(out["a"]) is float and type(out["b"]) is int and type(out["c"]) is bool
    json.dumps(out, allow_nan=False)


def test_vtk_order_is_x_fastest():
    a = np.arange(24).reshape(2, 3, 4)  # a[i, j, k]
    flat = vtk_order(a)
    assert flat[1] == a[1, 0, 0] and flat[2] == a[0, 1, 0] and flat[6] == a[0, 0, 1]
    v = np.stack(np.meshgrid(np.arange(3), np.arange(3), indexing="ij"), axis=-1)
    np.testing.assert_array_equal(vtk_order(v, vector=True)[:4], [[0, 0], [1, 0], [2, 0], [0, 1]])


def _header(path):
    lines = path.read_text().splitlines()
    return lines, [ln for ln in lines if ln and ln.split()[0].isupper()]


def test_vtk_2d_header_and_meshio(result2, tmp_path):
    r, n, m = result2, 12, 13
    path = save_vtk(r, tmp_path / "grid.vtk", binary=False)
    lines, keys = _header(path)
    assert lines[0] == "# vtk DataFile Version 3.0"
    assert lines[1].startswith("mkgrid 2-D grid, n=12")
    assert lines[2] == "ASCII"
    assert lines[3] == "DATASET STRUCTURED_GRID"
    assert lines[4] == "DIMENSIONS 13 13 1"
    assert lines[5] == f"POINTS {m * m} double"
    assert f"CELL_DATA {n * n}" in keys and f"POINT_DATA {m * m}" in keys
    for name in ("jacobian", "target_jacobian", "density"):
        assert f"SCALARS {name} double 1" in keys
    assert keys.count("LOOKUP_TABLE default") == 3

    mesh = meshio.read(path)
    assert mesh.points.shape == (m * m, 3)
    np.testing.assert_array_equal(mesh.points[:, 2], 0.0)
    pts = mesh.points[:, :2].reshape(m, m, 2)  # [j, i]: x index fastest
    np.testing.assert_allclose(pts.transpose(1, 0, 2), r.vertices, rtol=0, atol=1e-15)
    assert [c.type for c in mesh.cells] == ["quad"] and len(mesh.cells[0].data) == n * n
    # meshio's cell c, in VTK order, is cell (i, j) = (c % n, c // n): same geometry as ours
    cent = mesh.points[mesh.cells[0].data].mean(axis=1)[:, :2].reshape(n, n, 2).transpose(1, 0, 2)
    np.testing.assert_allclose(cent, cell_centres(r.vertices), atol=1e-14)
    jac = mesh.cell_data["jacobian"][0].ravel().reshape(n, n).T
    np.testing.assert_allclose(jac, r.jacobian, rtol=1e-15)
    tgt = mesh.cell_data["target_jacobian"][0].ravel().reshape(n, n).T
    np.testing.assert_allclose(tgt, r.target_jacobian, rtol=1e-15)
    rho = mesh.point_data["density"].ravel().reshape(m, m).T
    np.testing.assert_allclose(rho, r.density(r.vertices), rtol=1e-15)


def test_vtk_3d_points_and_cells(result3, tmp_path):
    r, n, m = result3, 5, 6
    path = save_vtk(r, tmp_path / "grid3.vtk", binary=False)
    lines, keys = _header(path)
    assert lines[3] == "DATASET STRUCTURED_GRID"
    assert lines[4] == "DIMENSIONS 6 6 6"
    assert lines[5] == f"POINTS {m**3} double"
    assert f"CELL_DATA {n**3}" in keys
    mesh = meshio.read(path)
    pts = mesh.points.reshape(m, m, m, 3).transpose(2, 1, 0, 3)  # [k, j, i] -> [i, j, k]
    np.testing.assert_allclose(pts, r.vertices, rtol=0, atol=1e-15)
    assert [c.type for c in mesh.cells] == ["hexahedron"] and len(mesh.cells[0].data) == n**3
    cent = mesh.points[mesh.cells[0].data].mean(axis=1).reshape(n, n, n, 3).transpose(2, 1, 0, 3)
    np.testing.assert_allclose(cent, cell_centres(r.vertices), atol=1e-14)
    jac = mesh.cell_data["jacobian"][0].ravel().reshape(n, n, n).transpose(2, 1, 0)
    np.testing.assert_allclose(jac, r.jacobian, rtol=1e-15)
    assert np.all(np.isfinite(mesh.point_data["density"])) and math.isclose(
        float(mesh.point_data["density"].ravel()[0]), float(r.density(r.vertices[0, 0, 0])), rel_tol=1e-15)


@pytest.mark.parametrize("which", ["result2", "result3"])
def test_vtk_binary_equals_ascii(which, request, tmp_path):
    """The default binary file carries exactly the data of the ASCII one."""
    r = request.getfixturevalue(which)
    binary = save_vtk(r, tmp_path / "b.vtk")
    ascii_ = save_vtk(r, tmp_path / "a.vtk", binary=False)
    head = binary.read_bytes()[:200].split(b"\n")
    assert head[2] == b"BINARY" and head[3] == b"DATASET STRUCTURED_GRID"
    assert binary.stat().st_size < ascii_.stat().st_size
    mb, ma = meshio.read(binary), meshio.read(ascii_)
    np.testing.assert_array_equal(mb.points, ma.points)
    for name in ("jacobian", "target_jacobian"):
        np.testing.assert_array_equal(mb.cell_data[name][0], ma.cell_data[name][0])
    np.testing.assert_array_equal(mb.point_data["density"], ma.point_data["density"])
    d = r.dim
    pts = mb.points.reshape((r.n + 1,) * d + (3,)).transpose(tuple(range(d - 1, -1, -1)) + (d,))
    np.testing.assert_allclose(pts[..., :d], r.vertices, rtol=0, atol=0)
