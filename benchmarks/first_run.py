"""The first run on a machine: a process's first solve with numba's cache empty (a fresh install).

Each variant runs in a fresh process with a fresh ``NUMBA_CACHE_DIR``: *parallel* as shipped (the cold kernel
modules compiled in child processes on all cores, :mod:`mkgrid._compile`), *sequential* with that step
switched off (every kernel compiled in the process, one after another, as before), and then *warm*, a second
process on the parallel variant's cache.  The time is the process's wall time to the end of
``mkgrid.solve(1, n=16)`` (import, compile, solve).

Run with ``python benchmarks/first_run.py`` (about 10 minutes on 2 cores; ``--json FILE`` keeps the numbers).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from run import machine  # benchmarks/run.py: one description of the machine

HERE = Path(__file__).resolve().parent

_CHILD = """
import sys, time, warnings
warnings.simplefilter("ignore")
import mkgrid, mkgrid._compile
if sys.argv[1] == "sequential":
    mkgrid._compile.compile_cold = lambda *a, **k: []
r = mkgrid.solve(1, n=16)
print(r.status, r.timings["startup"])
"""


def first_solve(variant: str, cache: str) -> dict:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache)
    env["PYTHONPATH"] = str(HERE.parent / "src") + os.pathsep + env.get("PYTHONPATH", "")
    t = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", _CHILD, variant], env=env, capture_output=True, text=True,
                         timeout=3600)
    wall = time.perf_counter() - t
    if out.returncode:
        raise RuntimeError(f"{variant}: {out.stderr.strip().splitlines()[-1]}")
    status, startup = out.stdout.split()
    return {"variant": variant, "wall_s": wall, "startup_s": float(startup), "status": status}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write the measurements here")
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for variant in ("parallel", "sequential"):
            rows.append(first_solve(variant, str(Path(tmp) / variant)))
            print(f"{variant:10s} first process {rows[-1]['wall_s']:7.1f} s (start-up {rows[-1]['startup_s']:.1f} s)",
                  flush=True)
        warm = first_solve("parallel", str(Path(tmp) / "parallel"))
        warm["variant"] = "warm"
        rows.append(warm)
        print(f"warm       second process {warm['wall_s']:5.1f} s (start-up {warm['startup_s']:.2f} s)")
    ratio = rows[1]["wall_s"] / rows[0]["wall_s"]
    print(f"sequential / parallel: {ratio:.2f}")
    out = {"machine": machine(), "date": dt.date.today().isoformat(), "rows": rows, "ratio": ratio}
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
