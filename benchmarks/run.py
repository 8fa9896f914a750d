"""Benchmark suite: every thesis run (Tables 4.1-4.6), both methods, side by side.

Run with ``make benchmark`` (or ``python benchmarks/run.py --write BENCHMARKS.md``).
Each solve runs in its own subprocess so that its peak resident memory is its own.
``--full`` adds the 80^3 runs and larger 2-D grids.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent

_CHILD = (
    "import json, sys, mkgrid; k, n, m = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]; "
    "r = mkgrid.solve(k, n=n, method=m); print(json.dumps(r.report()))"
)


def run_case(example: int, n: int, method: str, timeout: float) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(HERE.parent / "src") + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", _CHILD, str(example), str(n), method],
                         capture_output=True, text=True, timeout=timeout, env=env)
    if out.returncode != 0:
        raise RuntimeError(f"example {example} n={n} {method}: {out.stderr.strip().splitlines()[-1]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()} cores (nproc), {cpu}, Python {platform.python_version()}"


def cases(full: bool):
    for k in (1, 2, 3):
        for n in (10, 20, 40, 80):
            yield k, n, "newton"
            yield k, n, "thesis"
    for k in (4, 5, 6):
        for n in (10, 20, 40) + ((80,) if full else ()):
            yield k, n, "newton"
        for n in (10, 20):
            yield k, n, "thesis"
    if full:
        for n in (256, 512, 1024):
            yield 1, n, "newton"
        yield 4, 128, "newton"


def main(argv=None):
    from mkgrid.reproduce import THESIS_TABLES

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--write", type=Path, help="write the Markdown report here")
    ap.add_argument("--full", action="store_true", help="add 80^3 and large 2-D runs")
    ap.add_argument("--timeout", type=float, default=3600.0)
    ap.add_argument("--json", type=Path, default=HERE / "results.json", help="all rows, for re-rendering")
    ap.add_argument("--render-only", action="store_true", help="re-render from --json without running")
    args = ap.parse_args(argv)
    command = " ".join(["python", "benchmarks/run.py"] + (argv if argv is not None else sys.argv[1:]))
    if args.render_only:
        saved = json.loads(args.json.read_text())
        rows, command, header = saved["rows"], saved["command"], saved["header"]
    else:
        rows = []
        header = {"machine": machine(), "date": dt.date.today().isoformat()}
        for k, n, method in cases(args.full):
            r = run_case(k, n, method, args.timeout)
            thesis = THESIS_TABLES.get(k, {}).get(n)
            rows.append(dict(example=k, n=n, method=method, report=r, thesis=thesis))
            print(f"example {k} n={n:5d} {method:7s} {r['wall_time_s']:9.3f} s  it={r['iterations']:3d} "
                  f"err={r['error']:.3e} conv={r['converged']}", flush=True)
        args.json.write_text(json.dumps({"command": command, "header": header, "rows": rows}, indent=1))
    text = render(rows, command, header)
    plot_scaling(rows, HERE / "scaling.png")
    if args.write:
        args.write.write_text(text)
    else:
        print(text)


def render(rows, command, header) -> str:
    lines = [
        "# Benchmarks",
        "",
        f"Command: `{command}` (`make benchmark` runs it with `--full`)  ",
        f"Machine: {header['machine']}  ",
        f"Date: {header['date']}",
        "",
        "Times are the solve's wall time (`wall_time_s` of `report.json`: the iteration, without start-up, "
        "mass quadrature, files and pictures). *Thesis s* is the Matlab time the thesis reports on its own "
        "machine (Xeon E5-2630 v2); its ratio to ours is indicative only. The side-by-side ratio measured "
        "here is *thesis-method s / newton s*, both on this machine in this run. Peak memory is the "
        "resident-set peak of the process that ran the solve (including Python and library start-up).",
        "",
        "| example | n | method | s | thesis s | speed-up (indicative) | it | fevals | Error | thesis Error | "
        "d^(1/n) | peak MiB | controls s | assembly s | setup s | solve s | converged |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        r, th = row["report"], row["thesis"]
        t = r["timings_s"]
        speedup = f"{th[2] / r['wall_time_s']:.0f}×" if th else "—"
        lines.append(
            f"| {row['example']} | {row['n']} | {row['method']} | {r['wall_time_s']:.3f} | "
            f"{th[2] if th else '—'} | {speedup} | "
            f"{r['iterations']} | {r['function_evaluations']} | {r['error']:.3e} | "
            f"{f'{th[0]:.3e}' if th else '—'} | {r['displacement']:.4f} | {r['peak_memory_mib']:.0f} | "
            f"{t['controls']:.3f} | {t['assembly']:.3f} | {t['setup']:.3f} | {t['solve']:.3f} | {r['converged']} |"
        )
    lines += ["", "## Side by side: thesis method / default method (same machine, same run)", "",
              "| example | n | thesis-method s | newton s | ratio |", "|---|---|---|---|---|"]
    by = {(r["example"], r["n"], r["method"]): r["report"] for r in rows}
    for (k, n, m), r in by.items():
        if m == "thesis" and (k, n, "newton") in by:
            a, b = r["wall_time_s"], by[(k, n, "newton")]["wall_time_s"]
            lines.append(f"| {k} | {n} | {a:.3f} | {b:.3f} | {a / b:.1f} |")
    total = sum(r["report"]["wall_time_s"] for r in rows
                if r["method"] == "newton" and r["thesis"] is not None)
    lines += ["", f"All thesis-table runs done with the default method (N = 80³ only with `--full`): "
              f"{total:.1f} s together.", "", "![time against vertices](benchmarks/scaling.png)", ""]
    return "\n".join(lines)


def plot_scaling(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5))
    for dim, marker in ((2, "o"), (3, "s")):
        for method, style in (("newton", "-"), ("thesis", "--")):
            pts = sorted(((r["n"] + 1) ** dim, r["report"]["wall_time_s"]) for r in rows
                         if r["method"] == method and (r["example"] <= 3) == (dim == 2))
            if pts:
                x, y = zip(*pts)
                ax.loglog(x, y, style, marker=marker, label=f"{dim}-D {method}", alpha=0.8)
    xs = [1e2, 1e6]
    ax.loglog(xs, [1e-4 * x / xs[0] * 10 for x in xs], ":", color="grey", label="slope 1")
    ax.set_xlabel("vertices")
    ax.set_ylabel("solve wall time (s)")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
