"""The command line's data inputs: --density-file (arrays, npz keys, images), --monitor/--of/--alpha."""

import json

import numpy as np
import pytest
from PIL import Image

import mkgrid
from mkgrid.cli import main


def _solve(capsys, tmp_path, *args):
    out = tmp_path / "o"
    code = main(["solve", *args, "--out", str(out), "--no-plots"])
    captured = capsys.readouterr()
    report = json.loads((out / "report.json").read_text()) if (out / "report.json").exists() else None
    return code, captured.out, captured.err, report, out


def test_density_file_npy_gives_the_formula_grid(tmp_path, capsys):
    """Samples of 1 + x on a 33^2 lattice: the cubic spline reproduces the linear density exactly, so the grid is
    that of the formula."""
    s = np.linspace(0, 1, 33)
    X, _ = np.meshgrid(s, s, indexing="ij")
    np.save(tmp_path / "rho.npy", 1 + X)
    code, printed, err, report, out = _solve(capsys, tmp_path, "--density-file", str(tmp_path / "rho.npy"), "--n", "16")
    assert code == 0, err
    assert "density file" in printed and "MassQuadratureWarning" not in err
    with np.load(out / "grid.npz") as data:
        from_file = data["vertices"]
    formula = mkgrid.solve("1 + x", n=16).vertices
    assert np.abs(from_file - formula).max() < 1e-6


def test_density_file_npz_key_and_box(tmp_path, capsys):
    np.savez(tmp_path / "d.npz", a=np.ones((9, 5)), b=np.full((9, 5), 2.0))
    code, _, err, _, _ = _solve(capsys, tmp_path, "--density-file", str(tmp_path / "d.npz"), "--n", "8")
    assert code == 1 and "key" in err and err.count("\n") == 1
    code, _, err, report, _ = _solve(capsys, tmp_path, "--density-file", str(tmp_path / "d.npz"), "--key", "b",
                                     "--box", "0,2,0,1", "--n", "8")
    assert code == 0, err
    assert report["cells"] == [16, 8] and report["box"] == [[0.0, 2.0], [0.0, 1.0]]


def test_density_file_image(tmp_path, capsys):
    """A bright square in the image's top-left quarter pulls cells to the box's top-left corner."""
    img = np.zeros((64, 64), dtype=np.uint8)
    img[:32, :32] = 255
    Image.fromarray(img).save(tmp_path / "pic.png")
    code, _, err, _, out = _solve(capsys, tmp_path, "--density-file", str(tmp_path / "pic.png"), "--n", "16")
    assert code in (0, 4, 5), err
    with np.load(out / "grid.npz") as data:
        v = data["vertices"]
    centre = v[8, 8]  # the middle vertex moves towards the bright quarter (x < 0.5, y > 0.5)
    assert centre[0] < 0.5 and centre[1] > 0.5


def test_monitor_of_an_expression(tmp_path, capsys):
    code, printed, err, report, out = _solve(capsys, tmp_path, "--monitor", "arc-length", "--of",
                                             "tanh(20*(x-0.5))", "--n", "16")
    assert code == 0, err
    assert "arc-length monitor" in printed
    with np.load(out / "grid.npz") as data:
        v = data["vertices"]
    # a layer at x = 0.5: the vertex columns crowd there, the grid stays a product (x' depends on x only)
    xs = v[:, 0, 0]
    assert np.diff(xs)[7:9].max() < 0.5 * np.diff(xs)[[0, -1]].min()
    assert np.abs(v[..., 0] - v[:, :1, 0]).max() < 1e-6


def test_monitor_of_a_file_with_alpha(tmp_path, capsys):
    s = np.linspace(0, 1, 65)
    X, Y = np.meshgrid(s, s, indexing="ij")
    np.save(tmp_path / "f.npy", np.tanh(20 * (Y - 0.5)))
    code, _, err, report, _ = _solve(capsys, tmp_path, "--monitor", "gradient", "--of", str(tmp_path / "f.npy"),
                                     "--alpha", "0.5", "--n", "16")
    assert code == 0, err
    assert "gradient" in report["density"]


@pytest.mark.parametrize("args, message", [
    (["--of", "x"], "--of needs --monitor"),
    (["--alpha", "1"], "--alpha needs --monitor"),
    (["--monitor", "bogus", "--of", "x"], "not a monitor: choose one of arc-length, gradient, curvature"),
    (["--monitor", "gradient"], "needs --of EXPR|FILE"),
    (["--density", "1", "--monitor", "gradient", "--of", "x"], "--density and --monitor cannot be used together"),
    (["--floor", "0.1"], "--floor needs --density-file"),
    (["--density-file", "missing.npy"], "missing.npy"),
    (["--density-file", "notes.txt"], "notes.txt"),
    (["--monitor", "gradient", "--of", "x", "--alpha", "-1"], "alpha"),
    (["--monitor", "gradient", "--of", "nope.npy"], "--of 'nope.npy' does not exist: give an existing .npy/"),
    (["--monitor", "gradient", "--of", "folder.png"], "--of 'folder.png' is a folder"),
])
def test_data_input_errors(tmp_path, capsys, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "notes.txt").write_text("hello")
    (tmp_path / "folder.png").mkdir()
    code, _, err, report, out = _solve(capsys, tmp_path, *args, "--n", "8")
    assert code == 1 and message in err and err.count("\n") == 1, err
    assert report is None and not out.exists()
