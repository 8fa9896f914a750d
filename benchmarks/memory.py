"""Peak memory of Example 4 (issue 12): resident-set peak per vertex and where the bytes are at the peak.

Each size runs in a fresh subprocess twice: once plain, for the resident-set peak (``ru_maxrss``, Python, NumPy,
SciPy and numba included), once under ``tracemalloc`` (which sees NumPy's and numba's arrays) to find the peak and
list the arrays alive just before it, grouped by where they were allocated.  ``--full`` adds 256^3.

    python benchmarks/memory.py [--full] [--json out.json]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import subprocess
import sys
from pathlib import Path

from run import machine  # benchmarks/run.py: one description of the machine

HERE = Path(__file__).resolve().parent

SIZES = (64, 96, 128)
FULL_SIZES = SIZES + (256,)

_PLAIN = (
    "import json, resource, sys, mkgrid; n = int(sys.argv[1]); r = mkgrid.solve(4, n=n); "
    "print(json.dumps({'status': r.status.value, 'iterations': r.iterations, 'linear_iterations': "
    "r.linear_iterations, 'wall_time_s': r.timings['wall_time'], "
    "'maxrss_kib': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))"
)

# tracemalloc: the traced total at every entry and exit of the evaluation, the assembly, the linear solve and
# a level; the snapshot at the event before the highest peak, grouped by the innermost mkgrid frames
_TRACED = r'''
import collections, functools, json, sys, tracemalloc
import mkgrid
from mkgrid import linalg
from mkgrid.solvers import driver, problem
n = int(sys.argv[1])
events, snaps = [], {}
def mark(label):
    cur, peak = tracemalloc.get_traced_memory()
    tracemalloc.reset_peak()
    events.append((label, cur, peak))
    if target is not None and len(events) - 1 == target:
        snaps["at"] = tracemalloc.take_snapshot()
def wrap(obj, name):
    f = getattr(obj, name)
    @functools.wraps(f)
    def g(*a, **k):
        mark("enter " + name)
        try:
            return f(*a, **k)
        finally:
            mark("exit " + name)
    setattr(obj, name, g)
for obj, name in ((problem.Problem, "evaluate"), (problem.Problem, "newton_stencils"),
                  (problem.Problem, "newton_matrices"), (linalg.MultigridSolver, "setup"),
                  (linalg.MultigridSolver, "_bicgstab"), (driver, "_solve_level"), (driver, "_estimate")):
    wrap(obj, name)
target = None
mkgrid.solve(4, n=8)  # load the kernels outside the trace
def run():
    events.clear()
    tracemalloc.start(12)
    mark("start")  # event 0: the interval of the highest peak always has a start to snapshot
    mkgrid.solve(4, n=n)
    tracemalloc.stop()
run()
# the interval with the highest peak ends at event i; the snapshot is taken at its start (event i - 1)
i = max(range(len(events)), key=lambda j: events[j][2])
peak, where = events[i][2], events[i][0]
target = i - 1
run()
def site(tb):
    frames = [f for f in tb if "mkgrid" in f.filename and "benchmarks" not in f.filename][-2:]
    return " <- ".join(f"{f.filename.split('mkgrid/')[-1]}:{f.lineno}" for f in reversed(frames)) or "other"
agg = collections.Counter()
for st in snaps["at"].filter_traces([tracemalloc.Filter(False, tracemalloc.__file__)]).statistics("traceback"):
    agg[site(st.traceback)] += st.size
print(json.dumps({"traced_peak": peak, "peak_interval": f"{events[i - 1][0]} .. {where}",
                  "alive_before": sum(agg.values()), "sites": agg.most_common(14)}))
'''


def child(code: str, n: int, timeout: float) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(HERE.parent / "src") + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", code, str(n)], capture_output=True, text=True, timeout=timeout,
                         env=env)
    if out.returncode != 0:
        raise RuntimeError(f"n={n}: {out.stderr.strip().splitlines()[-1] if out.stderr.strip() else out.returncode}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def measure(sizes, timeout: float, traced: bool = True) -> dict:
    rows = []
    for n in sizes:
        vertices = (n + 1) ** 3
        plain = child(_PLAIN, n, timeout)
        row = {"n": n, "vertices": vertices, **plain,
               "peak_bytes_per_vertex": plain["maxrss_kib"] * 1024 / vertices}
        if traced and n in (64, 128):  # tracemalloc's snapshots cost minutes (and memory at 256^3)
            row["traced"] = child(_TRACED, n, timeout)
        rows.append(row)
        print(f"n={n:4d} {row['status']} peak {plain['maxrss_kib'] / 1024:8.0f} MiB "
              f"{row['peak_bytes_per_vertex']:6.0f} B/vertex wall {plain['wall_time_s']:.2f} s", flush=True)
    return {"machine": machine(), "date": dt.date.today().isoformat(), "rows": rows}


def render(data: dict, command: str = "python benchmarks/memory.py") -> list:
    """The "Memory (issue 12)" section of BENCHMARKS.md."""
    out = ["", "## Memory (issue 12), `benchmarks/memory.py`", "",
           f"Command: `{command}` (`--full` adds 256³), {data['machine']}, {data['date']}. *Peak* is the "
           "resident-set peak of a fresh process solving Example 4 (Python, NumPy, SciPy, numba included); "
           "*traced* the peak of the arrays alone (tracemalloc). Issue 12: ≤ 700 B per vertex at 128³; 256³ "
           "within 12 GiB and at most 9× the 128³ time.", "",
           "| n | vertices | status | it (linear) | wall s | peak MiB | peak B/vertex | traced B/vertex |",
           "|---|---|---|---|---|---|---|---|"]
    for r in data["rows"]:
        traced = f"{r['traced']['traced_peak'] / r['vertices']:.0f}" if "traced" in r else "—"
        out.append(f"| {r['n']}³ | {r['vertices']} | {r['status']} | {r['iterations']} ({r['linear_iterations']}) | "
                   f"{r['wall_time_s']:.2f} | {r['maxrss_kib'] / 1024:.0f} | {r['peak_bytes_per_vertex']:.0f} | "
                   f"{traced} |")
    by = {r["n"]: r for r in data["rows"]}
    if 128 in by and 256 in by:
        ratio = by[256]["wall_time_s"] / by[128]["wall_time_s"]
        out += ["", f"256³ / 128³ wall time: {ratio:.1f} (8.1× the vertices; issue 12: ≤ 9)."]
    last = max((r for r in data["rows"] if "traced" in r), key=lambda r: r["n"], default=None)
    if last is not None:
        t = last["traced"]
        out += ["", f"Arrays alive at {last['n']}³ just before the traced peak (interval `{t['peak_interval']}`), "
                    "bytes per vertex by allocation site:", "", "| B/vertex | allocated at |", "|---|---|"]
        for where, size in t["sites"]:
            if size / last["vertices"] >= 1:
                out.append(f"| {size / last['vertices']:.1f} | `{where}` |")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--full", action="store_true", help="add 256^3 (about 9 GiB)")
    ap.add_argument("--timeout", type=float, default=3600.0)
    ap.add_argument("--json", type=Path, help="write the measurements here")
    args = ap.parse_args(argv)
    data = measure(FULL_SIZES if args.full else SIZES, args.timeout)
    if args.json:
        args.json.write_text(json.dumps(data, indent=1))
    command = " ".join(["python", "benchmarks/memory.py"] + (argv if argv is not None else sys.argv[1:]))
    print("\n".join(render(data, command)))


if __name__ == "__main__":
    main()
