"""Tests of the command line, run in-process through mkgrid.cli.main."""

import contextlib
import dataclasses
import errno
import json
import os
import signal
import subprocess
import sys
import time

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
    assert seen == {"density": 1, "n": 80, "dim": 2, "box": None, "method": "newton"}
    assert (tmp_path / "mkgrid-out" / "grid.vtk").exists()
    assert all((tmp_path / "mkgrid-out" / p).exists() for p in PNGS)


def test_solve_tol_and_method_are_passed(capsys, tmp_path):
    code, _, err = _run(capsys, "solve", "--n", "8", "--method", "policy", "--tol", "1e-6", "--out", str(tmp_path),
                        "--no-plots", "--quiet")
    assert code == 0, err
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["method"] == "policy" and rep["options"]["tol"] == 1e-6


def test_no_convergence_exit_code_still_writes(capsys, tmp_path):
    code, out, err = _run(capsys, "solve", "--n", "12", "--maxiter", "1", "--tol", "1e-13", "--out", str(tmp_path),
                          "--no-plots")
    assert code == 4  # max_iterations
    assert "converged: NO" in out
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["converged"] is False and rep["status"] == "max_iterations" and rep["exit_code"] == 4
    assert err == f"mkgrid: warning: not converged, status max_iterations (exit 4): {rep['message']}\n"
    assert "no convergence in maxiter = 1 iterations" in rep["message"]
    assert (tmp_path / "grid.vtk").exists()


# the exit codes of the issue, written out here rather than read from mkgrid.EXIT_CODES
_EXIT = {"converged": 0, "max_iterations": 4, "stagnated": 5, "diverged": 6, "linear_solver_failed": 7,
         "line_search_failed": 8, "tangled": 9, "left_box": 10}


@pytest.mark.parametrize("status", sorted(_EXIT))
def test_exit_code_per_status(status, monkeypatch, capsys, tmp_path, result2):
    fake = dataclasses.replace(result2, status=mkgrid.Status(status), converged=status == "converged",
                               message=f"stopped: {status}")
    monkeypatch.setattr(mkgrid, "solve", lambda *a, **k: fake)
    code, out, err = _run(capsys, "solve", "--n", "12", "--out", str(tmp_path), "--no-plots", "--quiet")
    assert code == _EXIT[status]
    if status == "converged":
        assert err == ""
    else:
        assert err == f"mkgrid: warning: not converged, status {status} (exit {code}): stopped: {status}\n"
    assert json.loads((tmp_path / "report.json").read_text())["status"] == status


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
    assert err == "mkgrid: error: argument --n: --n must be N or NX,NY[,NZ] (whole numbers), got 'abc'\n"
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


@pytest.mark.parametrize("args, message", [
    (["--json", "{tmp}/nodir/x.json"], "--json '{tmp}/nodir/x.json': the folder '{tmp}/nodir' does not exist"),
    (["--markdown", "{tmp}"], "--markdown '{tmp}' is a folder"),
    (["--markdown", "{tmp}/t.txt", "--json", "{tmp}/t.txt"], "--markdown and --json name the same file"),
])
def test_reproduce_output_paths_are_checked_before_the_solves(capsys, tmp_path, monkeypatch, args, message):
    import mkgrid.reproduce

    def never(*a, **k):
        raise AssertionError("solved before the paths were checked")

    monkeypatch.setattr(mkgrid.reproduce, "reproduce", never)
    code, out, err = _run(capsys, "reproduce", "--example", "1", *[a.format(tmp=tmp_path) for a in args])
    assert code == 1 and out == "" and message.format(tmp=tmp_path) in err, err
    assert err.startswith("mkgrid: error: ") and err.count("\n") == 1 and list(tmp_path.iterdir()) == []


def test_reproduce_failed_write_names_the_users_file(capsys, tmp_path, monkeypatch):
    import mkgrid.io

    @contextlib.contextmanager
    def full(path):
        raise OSError(28, "No space left on device")
        yield

    monkeypatch.setattr(mkgrid.io, "atomic_path", full)
    target = tmp_path / "t.json"
    code, out, err = _run(capsys, "reproduce", "--example", "1", "--n-values", "8", "--json", str(target))
    assert code == 1 and err == f"mkgrid: error: cannot write --json {str(target)!r}: No space left on device\n"


def test_mesh_cells_without_mesh_is_named(capsys, tmp_path):
    code, out, err = _run(capsys, "solve", "--density", "1 + x", "--n", "8", "--mesh-cells", "triangle",
                          "--out", str(tmp_path / "o"))
    assert code == 1 and "--mesh-cells triangle applies to --mesh files" in err and not (tmp_path / "o").exists()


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


@pytest.mark.parametrize("argv", [["--density", "-x+2"], ["--density=-x+2"], ["--n", "8", "--density", "-x+2"],
                                  ["--density", "-(x*y) + 2", "--dim", "3"]])
def test_density_starting_with_minus(argv, capsys, tmp_path):
    code, out, err = _run(capsys, "solve", *argv, "--n", "6", "--out", str(tmp_path), "--no-plots")
    assert code == 0, err
    expr = argv[argv.index("--density") + 1] if "--density" in argv else argv[0].split("=", 1)[1]
    assert f"density {expr!r}" in out
    assert json.loads((tmp_path / "report.json").read_text())["density"] == expr


def test_box_starting_with_minus(capsys, tmp_path):
    """--box -1,1,0,1 as written (argparse alone reads it as an option: 'expected one argument')."""
    code, out, err = _run(capsys, "solve", "--density", "2+x", "--box", "-1,1,0,1", "--n", "8", "--out",
                          str(tmp_path), "--no-plots")
    assert code == 0, err
    assert json.loads((tmp_path / "report.json").read_text())["box"] == [[-1.0, 1.0], [0.0, 1.0]]


def test_density_missing_value_is_still_a_usage_error(capsys):
    code, out, err = _run(capsys, "solve", "--density", "--n", "8")
    assert code == 2 and out == ""
    assert err == "mkgrid: error: argument --density: expected one argument\n"


def test_too_large_grid_refused_at_once(capsys, monkeypatch, tmp_path):
    monkeypatch.setenv("MKGRID_MEMORY_LIMIT", "8G")
    t0 = time.perf_counter()
    code, out, err = _run(capsys, "solve", "--n", "600", "--dim", "3", "--density", "1", "--out", str(tmp_path / "o"))
    elapsed = time.perf_counter() - t0
    assert code == 1 and out == "" and err.count("\n") == 1
    assert err.startswith("mkgrid: error: n=600 in 3-D needs about ")
    assert "GiB of memory; 8.0 GiB are allowed by MKGRID_MEMORY_LIMIT: use n <= " in err
    assert elapsed < 1.0
    assert not (tmp_path / "o").exists()


def test_too_large_grid_refused_by_python_dash_m(tmp_path):
    env = {**os.environ, "MKGRID_MEMORY_LIMIT": "8G"}
    proc = subprocess.run([sys.executable, "-m", "mkgrid", "solve", "--n", "600", "--dim", "3"], capture_output=True,
                          text=True, cwd=tmp_path, timeout=120, env=env)
    assert proc.returncode == 1 and proc.stdout == ""
    assert proc.stderr.startswith("mkgrid: error: n=600 in 3-D needs about ") and proc.stderr.count("\n") == 1
    assert list(tmp_path.iterdir()) == []


def _forbid_solve(monkeypatch):
    def solve(*a, **k):
        raise AssertionError("the solve must not start")

    monkeypatch.setattr(mkgrid, "solve", solve)


def test_out_is_a_file(capsys, monkeypatch, tmp_path):
    _forbid_solve(monkeypatch)
    (tmp_path / "f").write_text("mine")
    code, out, err = _run(capsys, "solve", "--n", "8", "--out", str(tmp_path / "f"))
    assert code == 1 and out == ""
    assert err == f"mkgrid: error: --out {str(tmp_path / 'f')!r} is a file, not a folder: name a folder for the " \
                  "output files\n"
    assert (tmp_path / "f").read_text() == "mine"


def test_out_below_a_file(capsys, monkeypatch, tmp_path):
    _forbid_solve(monkeypatch)
    (tmp_path / "f").write_text("mine")
    code, _, err = _run(capsys, "solve", "--out", str(tmp_path / "f" / "sub"))
    assert code == 1 and err.startswith(f"mkgrid: error: --out {str(tmp_path / 'f' / 'sub')!r} is not a writable "
                                        "folder: ") and err.count("\n") == 1


def test_out_not_writable_probe(capsys, monkeypatch, tmp_path):
    _forbid_solve(monkeypatch)

    def mkstemp(*a, **k):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(cli.tempfile, "mkstemp", mkstemp)
    code, out, err = _run(capsys, "solve", "--out", str(tmp_path / "a" / "b"))
    assert code == 1 and out == ""
    assert err == f"mkgrid: error: --out {str(tmp_path / 'a' / 'b')!r} is not a writable folder: Permission denied\n"
    assert list(tmp_path.iterdir()) == []  # the folders it created are gone again


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root may write anywhere")
def test_out_read_only_folder(capsys, monkeypatch, tmp_path):
    _forbid_solve(monkeypatch)
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        code, _, err = _run(capsys, "solve", "--out", str(ro))
    finally:
        ro.chmod(0o700)
    assert code == 1 and err == f"mkgrid: error: --out {str(ro)!r} is not a writable folder: Permission denied\n"


def test_out_created_with_parents_and_probe_removed(capsys, tmp_path):
    out = tmp_path / "a" / "b" / "c"
    code, _, err = _run(capsys, "solve", "--n", "8", "--out", str(out), "--no-plots", "--quiet")
    assert code == 0, err
    assert sorted(os.listdir(out)) == ["grid.npz", "grid.vtk", "report.json"]


def test_bad_input_removes_only_folders_it_created(capsys, tmp_path):
    (tmp_path / "a").mkdir()
    code, _, _ = _run(capsys, "solve", "--n", "1", "--out", str(tmp_path / "a" / "b" / "c"))
    assert code == 1 and list(tmp_path.iterdir()) == [tmp_path / "a"] and list((tmp_path / "a").iterdir()) == []


def test_rerun_replaces_earlier_outputs(capsys, tmp_path):
    code, _, _ = _run(capsys, "solve", "--n", "8", "--out", str(tmp_path), "--quiet")
    assert code == 0 and all((tmp_path / p).exists() for p in PNGS)
    first = json.loads((tmp_path / "report.json").read_text())["run_id"]
    (tmp_path / "notes.txt").write_text("mine")
    (tmp_path / "other.png").write_text("mine")
    code, _, _ = _run(capsys, "solve", "--n", "6", "--out", str(tmp_path), "--quiet", "--no-plots")
    assert code == 0
    assert sorted(os.listdir(tmp_path)) == ["grid.npz", "grid.vtk", "notes.txt", "other.png", "report.json"]
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["n"] == 6 and rep["run_id"] != first and load_npz(tmp_path / "grid.npz")["run_id"] == rep["run_id"]


def test_full_disk_one_line_exit_1_nothing_left(capsys, monkeypatch, tmp_path):
    from mkgrid import io

    (tmp_path / "report.json").write_text("{}")  # an earlier run's
    (tmp_path / "notes.txt").write_text("mine")
    calls = []
    real = io._write_values

    def write_values(*a, **k):
        calls.append(1)
        if len(calls) >= 3:  # the disk is full from the third block of values on
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(*a, **k)

    monkeypatch.setattr(io, "_write_values", write_values)
    code, out, err = _run(capsys, "solve", "--n", "8", "--out", str(tmp_path))
    assert code == 1 and out == ""
    assert err == f"mkgrid: error: cannot write the output files in {str(tmp_path)!r}: No space left on device\n"
    assert os.listdir(tmp_path) == ["notes.txt"]
    code, _, err = _run(capsys, "solve", "--n", "8", "--out", str(tmp_path / "new"), "--no-plots")
    assert code == 1 and "No space left on device" in err and not (tmp_path / "new").exists()


def _send_during(monkeypatch, target, name, signum):
    """Make ``target.name`` send ``signum`` to this process and then go on (as a real signal would arrive)."""
    real = getattr(target, name)

    def wrapped(*a, **k):
        os.kill(os.getpid(), signum)
        time.sleep(1)  # the handler raises before this ends
        return real(*a, **k)

    monkeypatch.setattr(target, name, wrapped)


@pytest.mark.parametrize("signame, code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_signal_during_solve_in_process(signame, code, capsys, monkeypatch, tmp_path):
    signum = getattr(signal, signame)
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    _send_during(monkeypatch, mkgrid, "solve", signum)
    got, out, err = _run(capsys, "solve", "--n", "8", "--out", str(tmp_path / "o"))
    assert got == code and out == "" and err == f"mkgrid: interrupted by {signame}\n"
    assert not (tmp_path / "o").exists()
    assert {s: signal.getsignal(s) for s in before} == before


def test_signal_while_writing_leaves_no_partial_file(capsys, monkeypatch, tmp_path):
    from mkgrid import io

    _run(capsys, "solve", "--n", "8", "--out", str(tmp_path), "--no-plots", "--quiet")  # an earlier run
    (tmp_path / "notes.txt").write_text("mine")
    _send_during(monkeypatch, io, "_write_values", signal.SIGINT)
    code, _, err = _run(capsys, "solve", "--n", "8", "--out", str(tmp_path), "--no-plots")
    assert code == 130 and err == "mkgrid: interrupted by SIGINT\n"
    assert os.listdir(tmp_path) == ["notes.txt"]


def test_signal_lost_in_a_callback_still_ends_the_run(capsys, monkeypatch, tmp_path, result2):
    """A signal whose exception Python discards (here in a __del__) ends the run when the solve returns."""

    class Swallower:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(10**6):  # the handler runs and raises in here; Python reports it as unraisable
                pass

    def solve(*a, **k):
        Swallower()
        return result2

    monkeypatch.setattr(mkgrid, "solve", solve)
    code, out, err = _run(capsys, "solve", "--n", "12", "--out", str(tmp_path / "o"), "--no-plots")
    assert code == 143 and out == "" and err == "mkgrid: interrupted by SIGTERM\n"
    assert not (tmp_path / "o").exists()


def _kill_swallowed(signum):
    try:
        os.kill(os.getpid(), signum)
        time.sleep(1)
    except BaseException:  # as Numba's compiled code may, when a handler runs inside its callbacks
        pass


def test_signal_swallowed_silently_still_ends_the_run(capsys, monkeypatch, tmp_path, result2):
    def solve(*a, **k):
        _kill_swallowed(signal.SIGINT)
        return result2

    monkeypatch.setattr(mkgrid, "solve", solve)
    code, out, err = _run(capsys, "solve", "--n", "12", "--out", str(tmp_path / "o"))
    assert code == 130 and out == "" and err == "mkgrid: interrupted by SIGINT\n"
    assert not (tmp_path / "o").exists()


def test_signal_wrapped_by_compiled_code(capsys, monkeypatch, tmp_path):
    """Numba's dispatcher turns the handler's exception into a SystemError caused by it."""

    def solve(*a, **k):
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1)
        except BaseException as e:
            raise SystemError("CPUDispatcher(<function f>) returned a result with an exception set") from e

    monkeypatch.setattr(mkgrid, "solve", solve)
    code, _, err = _run(capsys, "solve", "--n", "12", "--out", str(tmp_path / "o"))
    assert code == 143 and err == "mkgrid: interrupted by SIGTERM\n"


def test_keyboard_interrupt_is_sigint(capsys, monkeypatch, tmp_path):
    def solve(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(mkgrid, "solve", solve)
    code, _, err = _run(capsys, "solve", "--n", "12", "--out", str(tmp_path / "o"))
    assert code == 130 and err == "mkgrid: interrupted by SIGINT\n"


def test_other_errors_are_not_taken_for_interrupts(monkeypatch, tmp_path):
    def solve(*a, **k):
        raise RuntimeError("a bug")

    monkeypatch.setattr(mkgrid, "solve", solve)
    with pytest.raises(RuntimeError, match="a bug"):
        cli.main(["solve", "--out", str(tmp_path / "o")])
    assert not (tmp_path / "o").exists()


def test_signal_guard_ignores_quick_repeats(monkeypatch):
    guard = cli._SignalGuard()
    with pytest.raises(cli._Interrupted):
        guard.handler(signal.SIGINT, None)
    guard.handler(signal.SIGINT, None)  # during the cleanup the first one set off: ignored
    monkeypatch.setattr(guard, "REARM_S", 0.0)
    time.sleep(0.01)
    with pytest.raises(cli._Interrupted):  # the first was swallowed somewhere: raise again
        guard.handler(signal.SIGTERM, None)
    assert guard.signum == signal.SIGTERM


def test_signal_handlers_not_installed_over_ignored(monkeypatch, capsys, tmp_path):
    seen = {}

    def solve(*a, **k):
        seen["int"] = signal.getsignal(signal.SIGINT)
        raise mkgrid.InputError("stop here")

    monkeypatch.setattr(mkgrid, "solve", solve)
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        code, _, _ = _run(capsys, "solve", "--out", str(tmp_path / "o"))
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, old)
    assert code == 1 and seen["int"] is signal.SIG_IGN


def _default_signals():
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
@pytest.mark.parametrize("signame, code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_signal_subprocess(signame, code, tmp_path):
    """A real ``python -m mkgrid solve`` interrupted about 1.5 s into its run."""
    out = tmp_path / "new" / "out"
    proc = subprocess.Popen([sys.executable, "-m", "mkgrid", "solve", "--n", "1024", "--out", str(out), "--no-plots"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_default_signals)
    try:
        deadline = time.monotonic() + 60
        while not out.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)  # the folder appears once main runs, with its handlers installed
        time.sleep(1.5)
        proc.send_signal(getattr(signal, signame))
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == code, stderr
    assert stderr == f"mkgrid: interrupted by {signame}\n" and stdout == ""
    left = os.listdir(out) if out.exists() else []
    assert "report.json" not in left and not [n for n in left if n.startswith(".") or n.endswith(".tmp")], left


def test_the_library_is_silent_without_logging_configured():
    # a solve that stops unconverged logs a warning-level record; with no handler configured by the application
    # nothing may reach stderr (Python's last-resort handler would print it), while the CLI still reports it
    code = ("import warnings, mkgrid\n"
            "warnings.simplefilter('ignore')\n"
            "r = mkgrid.solve('1 + 50*x', n=8, maxiter=1)\n"
            "assert not r.converged, r.status\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == "" and proc.stdout == ""


def test_an_empty_out_is_a_usage_error(capsys, tmp_path, monkeypatch):
    """--out "" would write every output into the current folder unasked."""
    monkeypatch.chdir(tmp_path)
    code, out, err = _run(capsys, "solve", "--out", "", "--n", "8")
    assert code == 2 and "--out must name a folder, got an empty string" in err and list(tmp_path.iterdir()) == []
