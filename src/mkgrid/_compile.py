"""The first run on a machine: numba compiles mkgrid's kernels, on all cores at once.

numba compiles one kernel at a time, on one core, and writes each to its cache (``__pycache__`` beside the
module, or ``NUMBA_CACHE_DIR``); a later process loads it in milliseconds.  On a fresh install every kernel
module is cold and its compilation takes minutes (measured 2026-12-13 on 2 cores, AMD EPYC, fresh
``NUMBA_CACHE_DIR``, a loaded machine: ``_vcycle`` 141 s, ``_assembly`` 90 s, ``_evaluate`` 76 s,
``_kernels`` 41 s, ``_cellkernels`` 14 s, ``_bandlu`` 3 s, then the warm-up solves 20 s; idle, one module at a
time, later that day: ``_assembly`` 83 s, ``_evaluate`` 81 s, ``_kernels`` 50 s, of which the 3-D controls kernel's
face shortcuts cost 15 and 14 s).  The modules are
independent, so :func:`compile_cold` compiles the cold ones in separate processes, as many at once as there
are cores, longest first; the calling process then loads them from the cache.  Nothing here changes what is
compiled, only where: a child that fails leaves its kernels to the in-process warm-up, which compiles them as
before.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

log = logging.getLogger(__name__)

__all__ = ["KERNEL_MODULES", "cold_modules", "compile_cold", "cores"]

#: the compiled-kernel modules, by measured compile time (longest first: the order the children start in)
KERNEL_MODULES = ("_vcycle", "_assembly", "_evaluate", "_kernels", "_cellkernels", "_bandlu")


def cores() -> int:
    """The cores this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _dispatchers(module) -> list:
    from numba.core.registry import CPUDispatcher

    return [f for f in vars(module).values() if isinstance(f, CPUDispatcher) and f._cache is not None
            and hasattr(f._cache, "_cache_file")]


def _is_cold(module) -> bool | None:
    """Whether a module's kernels were never compiled into a cache this process can use: ``True`` where none of
    its cached kernels has an index for the current source (a module has kernels that only some paths call, so
    one missing index says nothing), ``None`` where that cannot be told (another numba, a cache that cannot be
    written: then nothing is compiled apart)."""
    try:
        kernels = _dispatchers(module)
        if not kernels:
            return None
        path = Path(kernels[0]._cache._cache_path)
        path.mkdir(parents=True, exist_ok=True)
        if not os.access(path, os.W_OK):
            return None
        # the index is keyed by the source file's stamp: an edited module reads as cold, as numba treats it
        return not any(f._cache._cache_file._load_index() for f in kernels)
    except Exception as exc:  # numba's internals differ: no parallel compile, the warm-up compiles as ever
        log.debug("cannot tell whether %s is compiled: %s", getattr(module, "__name__", module), exc)
        return None


def cold_modules(names=KERNEL_MODULES) -> list[str]:
    """The kernel modules (names in ``mkgrid``) whose kernels must be compiled before they can be loaded."""
    import importlib

    return [name for name in names if _is_cold(importlib.import_module(f"{__package__}.{name}"))]


def compile_cold(names=KERNEL_MODULES, workers: int | None = None) -> list[str]:
    """Compile the cold kernel modules among ``names`` in child processes, ``workers`` at a time (default: the
    cores), each running its module's ``warm_up()``; returns the modules compiled.

    One cold module, or one core, needs no child: then nothing is done here (the in-process warm-up compiles
    it, at the same cost).  A child that fails is logged; its kernels are compiled in-process afterwards.
    """
    cold = cold_modules(names)
    workers = cores() if workers is None else int(workers)
    if len(cold) < 2 or workers < 2:
        return []
    log.warning("compiling mkgrid's kernels for this machine: the first run after an install or an upgrade, "
                "%d modules on %d cores, a few minutes; later runs load them from numba's cache",
                len(cold), min(workers, len(cold)))
    env = dict(os.environ)
    # the children import this very package, wherever it was imported from
    root = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    pending, running, done = list(cold), [], []
    t0 = time.perf_counter()
    while pending or running:
        while pending and len(running) < workers:
            name = pending.pop(0)
            code = f"import {__package__}.{name} as m; m.warm_up()"
            # stderr to a file, not a pipe: a child's many warnings would fill a pipe nobody reads until it ends
            err = tempfile.TemporaryFile()
            running.append((name, err, subprocess.Popen([sys.executable, "-c", code], env=env,
                                                        stdout=subprocess.DEVNULL, stderr=err)))
        for job in list(running):
            name, err, proc = job
            if proc.poll() is None:
                continue
            running.remove(job)
            err.seek(0)
            lines = err.read().decode(errors="replace").strip().splitlines()
            err.close()
            if proc.returncode == 0:
                done.append(name)
                log.info("compiled %s in a child process (%.0f s since the start)", name, time.perf_counter() - t0)
            else:
                log.warning("compiling %s in a child process failed (%s); it is compiled in this process instead",
                            name, lines[-1] if lines else f"exit code {proc.returncode}")
        time.sleep(0.05)
    return done
