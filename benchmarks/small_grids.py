"""Small grids: best-of-20 wall time of ``mkgrid.solve`` for Examples 1-3 at 16², 32², 64², 128².

The time is the solve's own ``report()["wall_time_s"]`` (the nested Newton
solve and its error estimate; start-up, normalisation and the result's
diagnostics excluded).  Each run is also checked against a solve to
``tol=1e-10``: ``vertex diff / est.`` is the largest vertex difference as a
fraction of the reported error estimate (the answer is "the same" while it
stays well below 1e-3, three significant digits of the reported error).

``--compare PATH`` times a second copy of the package (``PATH`` holds its
``mkgrid`` folder, e.g. a ``git worktree`` of the original tree at
``/tmp/small-old/src``) in the same process, the two interleaved run by run,
so that both see the same load on a shared machine.

``--cpu`` times CPU time instead (``time.perf_counter`` replaced by
``time.process_time`` for the whole run, so the solve's own timings are CPU
seconds of this process): on a machine shared with other work, with
``NUMBA_NUM_THREADS=1``, the numbers then do not move with the load.

Run with ``python benchmarks/small_grids.py`` (``--repeats``, ``--sizes`` and
``--examples`` narrow it).
"""

from __future__ import annotations

import argparse
import datetime as dt
import importlib.util
import sys
import warnings
from pathlib import Path

import numpy as np

import mkgrid
from run import machine  # benchmarks/run.py: one description of the machine

SIZES = (16, 32, 64, 128)


def load_copy(path: str, name: str = "mkgrid_compare"):
    """The ``mkgrid`` package found in folder ``path``, imported under another name beside this one."""
    root = Path(path) / "mkgrid"
    spec = importlib.util.spec_from_file_location(name, root / "__init__.py", submodule_search_locations=[str(root)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def wall(package, number: int, n: int) -> tuple[float, object]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = package.solve(number, n=n)
    return r.report()["wall_time_s"], r


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--sizes", type=int, nargs="*", default=list(SIZES))
    ap.add_argument("--examples", type=int, nargs="*", default=[1, 2, 3])
    ap.add_argument("--compare", metavar="PATH", help="also time the mkgrid package in PATH, interleaved")
    ap.add_argument("--cpu", action="store_true", help="CPU time of this process instead of wall-clock time")
    args = ap.parse_args(argv)
    if args.cpu:
        import time

        time.perf_counter = time.process_time  # every timing of the solves (both packages) in CPU seconds
    packages = {"this": mkgrid}
    if args.compare:
        packages["compare"] = load_copy(args.compare)
    print(f"# mkgrid small-grid benchmark, {dt.datetime.now().isoformat(timespec='seconds')}")
    print(f"# {machine()}")
    for label, package in packages.items():
        print(f"# {label}: {Path(package.__file__).parent}")
    cols = "".join(f" {label + ' ms':>11} {'steps':>5} {'vertex diff / est.':>18}" for label in packages)
    print(f"{'example':>7} {'n':>5}{cols}" + (f" {'speed-up':>8}" if args.compare else ""))
    for number in args.examples:
        for n in args.sizes:
            for package in packages.values():  # compile / load caches before anything is timed
                wall(package, number, n)
            best = {label: float("inf") for label in packages}
            last = {}
            for _ in range(args.repeats):
                for label, package in packages.items():
                    t, last[label] = wall(package, number, n)
                    best[label] = min(best[label], t)
            row = f"{number:>7} {n:>5}"
            for label, package in packages.items():
                r = last[label]
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    ref = package.solve(number, n=n, tol=1e-10)
                diff = float(np.max(np.abs(r.vertices - ref.vertices)))
                est = r.estimate.error if r.estimate is not None else float("nan")
                steps = r.iterations + sum(1 for rec in r.coarse_history if rec.iteration > 0)
                row += f" {1e3 * best[label]:>11.2f} {steps:>5} {diff / est:>18.1e}"
            if args.compare:
                row += f" {best['compare'] / best['this']:>8.1f}"
            print(row, flush=True)
    clock = " (CPU time)" if args.cpu else ""
    print(f"# wall_time_s{clock}, best of {args.repeats} (ms); steps = Newton steps on all levels of the nested solve;",
          "vertex diff / est. = max |vertices - vertices(tol=1e-10)| / estimated error")


if __name__ == "__main__":
    main()
