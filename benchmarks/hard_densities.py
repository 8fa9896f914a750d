"""Hard densities: contrast 10^2-10^4, layers, steps, corner and boundary peaks -- status, accuracy, cost.

Each case runs in its own subprocess (with a time limit), so the same script can
time an older checkout for a before/after table::

    python benchmarks/hard_densities.py --markdown docs/hard-densities.md
    python benchmarks/hard_densities.py --src /path/to/old/checkout/src --json before.json

``--before FILE`` puts an earlier ``--json`` output beside the new numbers.  The
true error is known for the ramps ``1 + K x``, whose exact map is
``x'(s) = (sqrt(1 + 2 K s (1 + K/2)) - 1) / K``; elsewhere it is left blank.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

#: (label, expression, dim, n)
CASES = [
    ("ramp K=20", "1+20*x", 2, 32),
    ("ramp K=200", "1+200*x", 2, 32),
    ("ramp K=1000", "1+1000*x", 2, 64),
    ("ramp K=200, 3-D", "1+200*x", 3, 16),
    ("exponential", "exp(10*x)", 2, 64),
    ("x^8 + 0.001, 3-D", "0.001 + x**8", 3, 32),
    ("peak 1e2", "1+1e2*exp(-100*((x-.5)**2+(y-.5)**2))", 2, 64),
    ("peak 1e3", "1+1e3*exp(-100*((x-.5)**2+(y-.5)**2))", 2, 64),
    ("peak 1e4", "1+1e4*exp(-100*((x-.5)**2+(y-.5)**2))", 2, 64),
    ("narrow peak 1e3", "1+1e3*exp(-400*((x-.5)**2+(y-.5)**2))", 2, 64),
    ("two peaks 1e3", "1+1e3*exp(-200*((x-.3)**2+(y-.3)**2))+5e2*exp(-200*((x-.7)**2+(y-.6)**2))", 2, 64),
    ("boundary peak 1e3", "1+1e3*exp(-200*((x-.5)**2+y**2))", 2, 64),
    ("corner peak 1e2", "1+1e2*exp(-400*((x-1)**2+(y-1)**2))", 2, 64),
    ("corner peak 1e4", "1+1e4*exp(-400*((x-1)**2+(y-1)**2))", 2, 64),
    ("ring 1e2", "1+100*exp(-2000*(sqrt((x-.5)**2+(y-.5)**2)-.3)**2)", 2, 64),
    ("step 1e2 (smooth)", "1+99/(1+exp(-100*(x-.5)))", 2, 64),
    ("step 1e2 (jump)", "1+99*(x>0.5)", 2, 64),
    ("tanh layer", "1+100*(1-tanh(50*(y-0.5-0.2*sin(2*pi*x)))**2)", 2, 64),
    ("peak 1e3, 3-D", "1+1e3*exp(-100*((x-.5)**2+(y-.5)**2+(z-.5)**2))", 3, 32),
]

_CHILD = r"""
import json, sys, time, warnings
import numpy as np
import mkgrid
expr, dim, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
warnings.simplefilter("ignore")
t = time.perf_counter()
r = mkgrid.solve(expr, n=n, dim=dim)
wall = time.perf_counter() - t
V = r.vertices
out = {"status": str(r.status), "converged": bool(r.converged), "iterations": r.iterations,
       "min_jacobian": float(r.diagnostics.min_jacobian), "tangled": int(r.diagnostics.tangled_cells),
       "kappa": float(r.kappa), "wall_s": wall,
       "outside": int(np.sum(~np.all((V >= -1e-12) & (V <= 1 + 1e-12), axis=-1))),
       "estimated_error": getattr(r, "estimated_error", None), "message": r.message[:300]}
if expr.startswith("1+") and expr.endswith("*x"):
    K = float(expr[2:-2])
    s = np.linspace(0.0, 1.0, n + 1)
    exact = (np.sqrt(1 + 2 * K * s * (1 + K / 2)) - 1) / K
    out["true_error"] = float(np.abs(V[(slice(None),) + (0,) * (dim - 1) + (0,)] - exact).max())
print(json.dumps(out))
"""


def run_case(expr: str, dim: int, n: int, src: Path, timeout: float) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(src) + os.pathsep + env.get("PYTHONPATH", "")
    t = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, "-c", _CHILD, expr, str(dim), str(n)], capture_output=True,
                              text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return {"status": f"timeout ({timeout:.0f} s)", "wall_s": time.perf_counter() - t}
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["?"])[-1]
        return {"status": "exception", "message": last[:300], "wall_s": time.perf_counter() - t}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _fmt(value, spec):
    return "" if value is None else format(value, spec)


def to_markdown(rows: list, before: dict | None) -> str:
    head = "| case | N | status | it | min J | tangled | outside | est. error | true error | time s |"
    lines = [head, "|---" * 10 + "|"]
    if before:
        lines = ["| case | N | before: status | before: tangled | after: status | it | min J | tangled | outside "
                 "| est. error | true error | time s |", "|---" * 12 + "|"]
    for row in rows:
        r = row["result"]
        after = [r.get("status"), str(r.get("iterations", "")), _fmt(r.get("min_jacobian"), ".3g"),
                 str(r.get("tangled", "")), str(r.get("outside", "")), _fmt(r.get("estimated_error"), ".2e"),
                 _fmt(r.get("true_error"), ".2e"), _fmt(r.get("wall_s"), ".2f")]
        first = [row["label"], f"{row['n']}{'³' if row['dim'] == 3 else '²'}"]
        if before:
            b = before.get(row["label"], {})
            status = b.get("status", "")
            if b.get("converged") and b.get("tangled"):
                status += " (tangled)"
            first += [status, str(b.get("tangled", ""))]
        lines.append("| " + " | ".join(first + after) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--src", type=Path, default=HERE.parent / "src", help="the mkgrid source tree to run")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds per case")
    p.add_argument("--json", type=Path, help="write the rows as JSON")
    p.add_argument("--before", type=Path, help="JSON of an earlier run to show beside")
    p.add_argument("--markdown", type=Path, help="write the Markdown table")
    p.add_argument("--only", nargs="*", help="labels to run (default all)")
    args = p.parse_args(argv)
    rows = []
    for label, expr, dim, n in CASES:
        if args.only and label not in args.only:
            continue
        result = run_case(expr, dim, n, args.src, args.timeout)
        rows.append({"label": label, "expression": expr, "dim": dim, "n": n, "result": result})
        print(f"{label:22s} {n:4d} {dim}-D  {result.get('status')}  tangled={result.get('tangled')}  "
              f"est={result.get('estimated_error')}  true={result.get('true_error')}  {result.get('wall_s', 0):.1f} s",
              flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")
    before = None
    if args.before:
        before = {row["label"]: row["result"] for row in json.loads(args.before.read_text())}
    md = to_markdown(rows, before)
    if args.markdown:
        args.markdown.write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
