"""Tests of the command line, run in-process through mkgrid.cli.main."""

import json
import subprocess
import sys

import numpy as np
import pytest

import mkgrid
from mkgrid import cli
from mkgrid.io import load_npz

PNGS = ["density.png", "grid.png", "history.png"]


def _run(capsys, *argv):
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_solve_writes_all_files(capsys, tmp_path):
    out_dir = tmp_path / "out"
    code, out, err = _run(capsys, "solve", "--example", "1", "--n", "12", "--out", str(out_dir))
    assert code == 0, err
    assert err == ""
    for name in ["grid.npz", "report.json", "grid.vtk", *PNGS]:
        assert (out_dir / name).stat().st_size > 0, name
    ref = mkgrid.solve(1, n=12)
    rep = json.loads((out_dir / "report.json").read_text())
    assert rep["n"] == 12 and rep["converged"] is True and rep["error"] == pytest.approx(ref.diagnostics.error)
    data = load_npz(out_dir / "grid.npz")
    assert data["vertices"].shape == (13, 13, 2)
    np.testing.assert_allclose(data["vertices"], ref.vertices, atol=1e-12)
    assert (out_dir / "grid.vtk").read_bytes().split(b"\n")[4] == b"DIMENSIONS 13 13 1"
    assert "converged: yes" in out
    assert f"Error: {ref.diagnostics.error:.3e}" in out
    assert f"d^(1/2): {ref.diagnostics.displacement_root:.4f}" in out
    assert f"iterations: {ref.iterations}" in out and "wall time:" in out
    assert str(out_dir / "grid.vtk") in out


def test_solve_density_3d_no_plots_quiet(capsys, tmp_path):
    code, out, err = _run(capsys, "solve", "--density", "1 + x*y*z", "--dim", "3", "--n", "4",
                          "--out", str(tmp_path), "--no-plots", "--quiet")
    assert code == 0 and out == "" and err == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grid.npz", "grid.vtk", "report.json"]
    assert load_npz(tmp_path / "grid.npz")["vertices"].shape == (5, 5, 5, 3)
    assert (tmp_path / "grid.vtk").read_bytes().split(b"\n")[4] == b"DIMENSIONS 5 5 5"


def test_solve_defaults(monkeypatch, capsys, tmp_path):
    """No arguments: Example 1, n=80, ./mkgrid-out (the solve is stubbed to keep this fast)."""
    seen = {}
    real = mkgrid.solve

    def fake(density, **kw):
        seen.update(kw, density=density)
        return real(density, n=8, dim=kw["dim"], method=kw["method"])

    monkeypatch.setattr(mkgrid, "solve", fake)
    monkeypatch.chdir(tmp_path)
    code, out, _ = _run(capsys)
    assert code == 0
    assert seen == {"density": 1, "n": 80, "dim": 2, "method": "newton"}
    assert (tmp_path / "mkgrid-out" / "grid.vtk").exists()
    assert all((tmp_path / "mkgrid-out" / p).exists() for p in PNGS)


def test_solve_tol_and_method_are_passed(capsys, tmp_path):
    code, _, err = _run(capsys, "solve", "--n", "8", "--method", "policy", "--tol", "1e-6", "--out", str(tmp_path),
                        "--no-plots", "--quiet")
    assert code == 0, err
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["method"] == "policy" and rep["options"]["tol"] == 1e-6


def test_no_convergence_exit_2_still_writes(capsys, tmp_path):
    code, out, err = _run(capsys, "solve", "--n", "12", "--maxiter", "1", "--out", str(tmp_path), "--no-plots")
    assert code == 2
    assert "converged: NO" in out
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("mkgrid: warning: the solver did not converge: no convergence")
    assert json.loads((tmp_path / "report.json").read_text())["converged"] is False
    assert (tmp_path / "grid.vtk").exists()


@pytest.mark.parametrize("argv, message", [
    (["--density", "__import__('os')"],
     "density expression \"__import__('os')\": the call \"__import__('os')\" is not allowed"),
    (["--example", "9"], "unknown example 9: the examples are 1, 2, 3, 4, 5, 6"),
    (["--n", "1"], "n must be at least 2 cells per side, got n=1"),
    (["--method", "magic", "--n", "8"], "unknown method 'magic': choose one of newton, policy, thesis"),
    (["--example", "2", "--density", "x"], "--example and --density cannot be used together: give one density"),
    (["--example", "1", "--dim", "3", "--n", "4"], "example 1 is 2-D but dim=3; pass dim=2"),
    (["--tol", "-1", "--n", "8"], "option tol must be a number > 0, got -1.0"),
])
def test_bad_input_one_line(argv, message, capsys, tmp_path):
    code, out, err = _run(capsys, "solve", *argv, "--out", str(tmp_path / "o"))
    assert code == 1
    assert out == ""
    assert err == f"mkgrid: error: {message}\n"
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("expr, kind", [("x - 1", "not positive"), ("1/x", "not finite"),
                                        ("sqrt(x - 0.5)", "not finite")])
def test_bad_density_one_line(expr, kind, capsys, tmp_path):
    code, out, err = _run(capsys, "solve", "--density", expr, "--n", "8", "--out", str(tmp_path / "o"))
    assert code == 1 and out == ""
    assert err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith(f"mkgrid: error: density {expr!r} is {kind} at x=")
    assert err.endswith("rho' must be finite and > 0 on the whole square\n")


def test_unparsable_expression(capsys, tmp_path):
    code, out, err = _run(capsys, "solve", "--density", "x +", "--out", str(tmp_path))
    assert code == 1 and out == ""
    assert err.startswith("mkgrid: error: density expression 'x +' does not parse") and err.count("\n") == 1


def test_usage_errors_return_2(capsys):
    code, out, err = _run(capsys, "solve", "--n", "abc")
    assert code == 2 and out == ""
    assert err == "mkgrid: error: argument --n: invalid int value: 'abc'\n"
    code, _, err = _run(capsys, "reproduce")
    assert code == 2 and err == "mkgrid: error: the following arguments are required: --example\n"
    code, _, err = _run(capsys, "frobnicate")
    assert code == 2 and "invalid choice: 'frobnicate'" in err and err.count("\n") == 1


def test_help_returns_0(capsys):
    code, out, _ = _run(capsys, "solve", "--help")
    assert code == 0 and "--density EXPR" in out and "--no-plots" in out


def test_reproduce_prints_thesis_beside_ours(capsys, tmp_path):
    md, js = tmp_path / "t.md", tmp_path / "t.json"
    code, out, err = _run(capsys, "reproduce", "--example", "1", "--n-values", "8", "80",
                          "--markdown", str(md), "--json", str(js))
    assert code == 0, err
    assert md.read_text() == out
    rows = json.loads(js.read_text())
    assert [r["n"] for r in rows] == [8, 80]
    assert rows[1]["thesis_error"] == 6.60e-3 and rows[0]["thesis_error"] is None
    line80 = next(ln for ln in out.splitlines() if ln.startswith("| 80 x 80 |"))
    cells = [c.strip() for c in line80.strip("|").split("|")]
    assert cells[1] == "6.60e-03" and cells[2] == f"{rows[1]['error']:.3e}"
    assert cells[3] == "0.0594" and cells[4] == f"{rows[1]['displacement_root']:.4f}"
    assert cells[5] == "123.9" and cells[7] == "28" and cells[9] == "33"
    assert cells[8] == str(rows[1]["iterations"])
    assert "Table 4.1" in out


def test_reproduce_bad_example(capsys):
    code, out, err = _run(capsys, "reproduce", "--example", "7")
    assert code == 1 and out == ""
    assert err == "mkgrid: error: unknown example 7: the examples are 1, 2, 3, 4, 5, 6\n"


def test_console_entry_point_exits_with_code(monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["mkgrid", "solve", "--example", "9"])
    with pytest.raises(SystemExit) as exc:
        cli.run()
    assert exc.value.code == 1
    assert capsys.readouterr().err == "mkgrid: error: unknown example 9: the examples are 1, 2, 3, 4, 5, 6\n"


def test_python_dash_m(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "mkgrid", "solve", "--n", "1"], capture_output=True, text=True,
                          cwd=tmp_path, timeout=120)
    assert proc.returncode == 1
    assert proc.stderr == "mkgrid: error: n must be at least 2 cells per side, got n=1\n"
    assert proc.stdout == ""


def test_verbose_logs_to_stderr_and_cleans_up(capsys, tmp_path):
    import logging

    logger = logging.getLogger("mkgrid")
    before = (list(logger.handlers), logger.level)
    code, _, err = _run(capsys, "solve", "--n", "8", "--no-plots", "--quiet", "-v", "--out", str(tmp_path))
    assert code == 0
    assert f"mkgrid: INFO: wrote {tmp_path / 'grid.vtk'}" in err
    assert (list(logger.handlers), logger.level) == before
