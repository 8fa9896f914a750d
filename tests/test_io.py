"""Tests of mkgrid.io: npz archives, report.json and the VTK structured grid."""

import errno
import json
import math
import os
import re
from pathlib import Path

import meshio
import numpy as np
import pytest

from mkgrid import io
from mkgrid.diagnostics import cell_centres
from mkgrid.io import (
    OUTPUT_FILES,
    PICTURES,
    atomic_path,
    json_safe,
    load_npz,
    save_npz,
    save_report,
    save_vtk,
    vtk_order,
    write_outputs,
)


def _reject_nan(token):
    raise AssertionError(f"non-standard JSON constant {token}")


@pytest.mark.parametrize("which", ["result2", "result3"])
def test_npz_round_trip(which, request, tmp_path):
    r = request.getfixturevalue(which)
    path = save_npz(r, tmp_path / "grid")
    assert path.name == "grid.npz" and path.exists()
    data = load_npz(path)
    assert set(data) == {"vertices", "potential", "jacobian", "target_jacobian", "controls", "box", "cells"}
    assert data["cells"].tolist() == list(r.cells) and data["box"].tolist() == [[0.0, 1.0]] * r.dim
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
    assert lines[1].startswith("mkgrid 2-D grid, cells=12x12")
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


def _leftovers(folder):
    """Temporary files or folders of an unfinished write."""
    return [p.name for p in folder.iterdir() if p.name.startswith(".") or p.name.endswith(".tmp")]


def test_npz_and_report_carry_the_run_id(result2, tmp_path):
    save_npz(result2, tmp_path / "grid.npz", run_id="0123abcd")
    save_report(result2, tmp_path / "report.json", run_id="0123abcd")
    data = load_npz(tmp_path / "grid.npz")
    assert data["run_id"] == "0123abcd" and type(data["run_id"]) is str
    assert json.loads((tmp_path / "report.json").read_text())["run_id"] == "0123abcd"
    save_report(result2, tmp_path / "plain.json")
    assert "run_id" not in json.loads((tmp_path / "plain.json").read_text())


def test_atomic_path_replaces_only_on_success(tmp_path):
    target = tmp_path / "f.txt"
    target.write_text("old")
    with pytest.raises(OSError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise OSError(errno.ENOSPC, "No space left on device")
    assert target.read_text() == "old" and _leftovers(tmp_path) == []
    with atomic_path(target) as tmp:
        assert tmp.parent == tmp_path and tmp.name.startswith(".f.txt.") and tmp.name.endswith(".tmp")
        tmp.write_text("new")
        assert target.read_text() == "old"
    assert target.read_text() == "new" and sorted(os.listdir(tmp_path)) == ["f.txt"]


def test_atomic_files_have_ordinary_permissions(result2, tmp_path):
    umask = os.umask(0o022)
    os.umask(umask)
    for path in (save_npz(result2, tmp_path / "grid.npz"), save_vtk(result2, tmp_path / "grid.vtk")):
        assert path.stat().st_mode & 0o777 == 0o666 & ~umask


def test_full_disk_in_vtk_leaves_no_file(result2, tmp_path, monkeypatch):
    calls = []
    real = io._write_values

    def failing(f, values, binary, *a):
        calls.append(1)
        if len(calls) == 2:  # after the points, in the cell data
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(f, values, binary, *a)

    monkeypatch.setattr(io, "_write_values", failing)
    with pytest.raises(OSError, match="No space left"):
        save_vtk(result2, tmp_path / "grid.vtk")
    assert os.listdir(tmp_path) == []


@pytest.fixture
def fake_pictures(monkeypatch):
    """Replace save_figures by one writing three small files, the second partly before failing if asked."""
    import mkgrid.plot

    state = {"fail": None}

    def save_figures(result, outdir):
        paths = []
        for name in ("density.png", "grid.png", "history.png"):
            path = Path(outdir) / name
            path.write_bytes(b"\x89PNG half" if name == "grid.png" and state["fail"] else b"\x89PNG")
            if name == "grid.png" and state["fail"]:
                raise state["fail"]
            paths.append(path)
        return paths

    monkeypatch.setattr(mkgrid.plot, "save_figures", save_figures)
    return state


def test_write_outputs_report_last_and_one_run_id(result2, tmp_path, monkeypatch, fake_pictures):
    order = []
    real = os.replace

    def recording(src, dst):
        order.append((os.path.basename(dst), (tmp_path / "report.json").exists()))
        return real(src, dst)

    (tmp_path / "report.json").write_text("{}")  # an earlier run's
    monkeypatch.setattr(io.os, "replace", recording)
    files = write_outputs(result2, tmp_path)
    names = [name for name, _ in order]
    assert names[-1] == "report.json" and names.count("report.json") == 1
    assert not any(existed for _, existed in order)  # the old report went first
    assert [p.name for p in files] == names and set(names) == {"grid.npz", "grid.vtk", "report.json", *PICTURES} - {
        "slices.png"}
    run_id = json.loads((tmp_path / "report.json").read_text())["run_id"]
    assert re.fullmatch(r"[0-9a-f]{32}", run_id) and load_npz(tmp_path / "grid.npz")["run_id"] == run_id
    assert _leftovers(tmp_path) == []


def test_write_outputs_removes_stale_outputs_only(result2, tmp_path, fake_pictures):
    write_outputs(result2, tmp_path)
    first = json.loads((tmp_path / "report.json").read_text())["run_id"]
    for name in ("notes.txt", "mine.png", "grid.npz.bak"):
        (tmp_path / name).write_text("user")
    (tmp_path / "slices.png").write_text("stale 3-D picture")
    write_outputs(result2, tmp_path, plots=False)
    assert sorted(os.listdir(tmp_path)) == ["grid.npz", "grid.npz.bak", "grid.vtk", "mine.png", "notes.txt",
                                            "report.json"]
    second = json.loads((tmp_path / "report.json").read_text())["run_id"]
    assert second != first and load_npz(tmp_path / "grid.npz")["run_id"] == second


@pytest.mark.parametrize("which", ["result2", "result3"])
def test_pictures_list_names_every_picture(which, request, tmp_path):
    from mkgrid.plot import save_figures

    names = {p.name for p in save_figures(request.getfixturevalue(which), tmp_path)}
    assert names <= set(PICTURES) and set(PICTURES) <= set(OUTPUT_FILES)


@pytest.mark.parametrize("where", ["npz", "vtk", "picture", "report"])
def test_write_outputs_failure_leaves_no_outputs(where, result2, tmp_path, monkeypatch, fake_pictures):
    write_outputs(result2, tmp_path)  # an earlier, complete run
    (tmp_path / "notes.txt").write_text("user")
    enospc = OSError(errno.ENOSPC, "No space left on device")
    if where == "npz":
        monkeypatch.setattr(io.np, "savez_compressed", lambda f, **kw: (f.write(b"PK half"), _raise(enospc)))
    elif where == "vtk":
        monkeypatch.setattr(io, "_write_values", lambda *a, **k: _raise(enospc))
    elif where == "picture":
        fake_pictures["fail"] = enospc
    else:
        monkeypatch.setattr(io.json, "dumps", lambda *a, **k: _raise(enospc))
    with pytest.raises(OSError, match="No space left"):
        write_outputs(result2, tmp_path)
    assert os.listdir(tmp_path) == ["notes.txt"]


def _raise(exc):
    raise exc


def test_writers_name_the_users_file_not_the_temporary_one(result2, tmp_path):
    """A missing folder or a folder given as the file is named before any work (as save_mesh does); an OS error
    during the write names the user's path (before: FileNotFoundError on '.x.npz.<hex>.tmp')."""
    from mkgrid.errors import InputError

    with pytest.raises(InputError, match=r"cannot write '.*nope/x\.npz': the folder '.*nope' does not exist"):
        io.save_npz(result2, tmp_path / "nope" / "x.npz")
    (tmp_path / "d.vtk").mkdir()
    with pytest.raises(InputError, match=r"cannot write '.*d\.vtk': it is a folder, not a file"):
        io.save_vtk(result2, tmp_path / "d.vtk")
    target = tmp_path / "full.npz"
    with pytest.raises(OSError) as info:
        with io.atomic_path(target) as tmp:
            raise OSError(errno.ENOSPC, "No space left on device", str(tmp))
    assert info.value.filename == str(target) and info.value.errno == errno.ENOSPC
    assert list(tmp_path.iterdir()) == [tmp_path / "d.vtk"]
