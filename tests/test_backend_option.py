"""``solve(backend=...)`` and ``mkgrid solve --backend``: the validation that needs no PETSc (the distributed
solve itself is tested under mpiexec, tests/mpi)."""

import pytest

import mkgrid
from mkgrid import distributed
from mkgrid.cli import main
from mkgrid.errors import InputError


@pytest.mark.parametrize("value", ["mpi", "PETSC", "", None, 2])
def test_bad_backend_is_refused_naming_parameter_and_value(value):
    with pytest.raises(InputError, match=r"backend must be one of 'serial', 'petsc', got " + repr(value)):
        mkgrid.solve(1, n=8, backend=value)


def test_serial_is_the_default_and_the_same(result2):
    res = mkgrid.solve(1, n=12, backend="serial")
    assert res.converged and (res.vertices == result2.vertices).all()


def _without_mpi(monkeypatch):
    monkeypatch.setattr(distributed, "available", lambda module: module not in distributed.MODULES)


def test_missing_petsc_names_the_extra(monkeypatch):
    _without_mpi(monkeypatch)
    with pytest.raises(distributed.BackendUnavailableError) as info:
        mkgrid.solve(1, n=8, backend="petsc")
    message = str(info.value)
    assert "pip install 'mkgrid[mpi]'" in message and "make setup-mpi" in message and "petsc4py" in message
    # an ImportError for Python code, bad input (exit 1, one line) for the command line
    assert isinstance(info.value, ImportError) and isinstance(info.value, InputError)


def test_cli_missing_petsc_is_one_line_exit_1(monkeypatch, tmp_path, capsys):
    _without_mpi(monkeypatch)
    code = main(["solve", "--n", "8", "--backend", "petsc", "--out", str(tmp_path / "out"), "--no-plots"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1 and "mkgrid[mpi]" in err[0]
    assert not (tmp_path / "out").exists()


def test_cli_bad_backend_is_one_line_exit_1(tmp_path, capsys):
    code = main(["solve", "--n", "8", "--backend", "gpu", "--out", str(tmp_path / "out"), "--no-plots"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1 and "backend must be one of" in err[0] and "'gpu'" in err[0]


@pytest.mark.parametrize("kwargs, words", [
    ({"method": "thesis"}, "method='thesis' is not supported with backend='petsc'"),
    ({"continuation": True}, "continuation=True is not supported with backend='petsc'"),
    ({"linear_solver": "direct"}, "linear_solver='direct' is not supported with backend='petsc'"),
])
def test_unsupported_options_are_refused_before_any_work(monkeypatch, kwargs, words):
    """Refused whether or not PETSc is installed (checked first), never run serially instead."""
    _without_mpi(monkeypatch)
    with pytest.raises(InputError, match=words.replace("(", r"\(").replace(")", r"\)")) as info:
        mkgrid.solve(1, n=8, backend="petsc", **kwargs)
    assert not isinstance(info.value, distributed.BackendUnavailableError)


def test_follow_has_no_backend():
    with pytest.raises(InputError, match="unknown option backend"):
        next(iter(mkgrid.follow([1, 1], n=8, backend="petsc")))
