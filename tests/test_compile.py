"""The first run's parallel compilation (mkgrid._compile): cold modules found, compiled apart, then loaded."""

import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("numba")

from mkgrid import _compile  # noqa: E402

SRC = str(Path(_compile.__file__).resolve().parent.parent)


def _child(code: str, cache: Path) -> str:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache), PYTHONPATH=SRC)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_cold_modules_are_compiled_in_children_and_then_warm(tmp_path):
    """A fresh cache: both modules are cold; compiled in two children, both are warm for a new process, whose
    load then takes a fraction of the compile."""
    cache = tmp_path / "cache"
    code = ("import time; from mkgrid import _compile as c; names = ['_bandlu', '_cellkernels']; "
            "print(c.cold_modules(names)); t = time.perf_counter(); print(c.compile_cold(names, workers=2)); "
            "print(c.cold_modules(names)); print(time.perf_counter() - t)")
    before, done, after, seconds = _child(code, cache).splitlines()[-4:]
    assert before == "['_bandlu', '_cellkernels']"
    assert sorted(eval(done)) == ["_bandlu", "_cellkernels"]
    assert after == "[]"
    assert any(cache.rglob("*.nbi")) and any(cache.rglob("*.nbc"))
    load = ("import time; t = time.perf_counter(); from mkgrid import _bandlu, _cellkernels; "
            "_bandlu.warm_up(); _cellkernels.warm_up(); print(time.perf_counter() - t)")
    assert float(_child(load, cache)) < 0.5 * float(seconds)


def test_nothing_is_done_on_one_core_or_for_one_cold_module(monkeypatch):
    monkeypatch.setattr(_compile, "cold_modules", lambda names=None: ["_bandlu", "_kernels"])
    started = []
    monkeypatch.setattr(_compile.subprocess, "Popen", lambda *a, **k: started.append(a))
    assert _compile.compile_cold(workers=1) == []
    monkeypatch.setattr(_compile, "cold_modules", lambda names=None: ["_bandlu"])
    assert _compile.compile_cold(workers=4) == []
    assert started == []


def test_a_failing_child_is_logged_and_left_to_the_process(monkeypatch, tmp_path, caplog):
    """A child that fails (here: a module that does not exist) is named in a warning with its error; the others'
    results stand."""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(_compile, "cold_modules", lambda names=None: ["_bandlu", "_no_such_module"])
    with caplog.at_level(logging.INFO, logger="mkgrid._compile"):
        done = _compile.compile_cold(workers=2)
    assert done == ["_bandlu"]
    failed = [r.getMessage() for r in caplog.records if "failed" in r.getMessage()]
    assert len(failed) == 1 and "_no_such_module" in failed[0] and "ModuleNotFoundError" in failed[0]
    assert any("compiling mkgrid's kernels" in r.getMessage() for r in caplog.records)


def test_an_unwritable_or_unknown_cache_is_not_called_cold(monkeypatch):
    """Where numba's cache cannot be written, compiling apart would be wasted: the module is not called cold."""
    from mkgrid import _bandlu

    monkeypatch.setattr(_compile.os, "access", lambda path, mode: False)
    assert _compile._is_cold(_bandlu) is None
    assert _compile._is_cold(logging) is None  # no kernels at all


def test_kernel_modules_record_the_kernel_sources_compiled_into_them():
    """numba keys each module's cache on the module's own source, but a kernel that calls or inlines another
    module's kernels holds their compiled code: such a module records those modules' sha256 (COMPILED_FROM), so
    that its source, and with it its cache, changes whenever theirs does."""
    import ast
    import hashlib
    import importlib

    root = Path(_compile.__file__).resolve().parent
    for name in _compile.KERNEL_MODULES:
        tree = ast.parse((root / f"{name}.py").read_text())
        imported = {node.module for node in ast.walk(tree)
                    if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module in _compile.KERNEL_MODULES}
        recorded = getattr(importlib.import_module(f"mkgrid.{name}"), "COMPILED_FROM", {})
        assert set(recorded) == imported, name
        for dep, digest in recorded.items():
            actual = hashlib.sha256((root / f"{dep}.py").read_bytes().replace(b"\r\n", b"\n")).hexdigest()
            assert digest == actual, (f"mkgrid/{name}.py compiles {dep}'s kernels: set COMPILED_FROM[{dep!r}] = "
                                      f"{actual!r}")
