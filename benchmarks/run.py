"""Benchmark suite: every thesis run (Tables 4.1-4.6), both methods, side by side.

Run with ``make benchmark`` (or ``python benchmarks/run.py --write BENCHMARKS.md``).
Each solve runs in its own subprocess so that its peak resident memory is its own.
``--full`` adds the 80^3 runs and larger 2-D grids.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent

_CHILD = (
    "import json, sys, mkgrid; k, n, m = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]; "
    "opts = {'tol': 1e-10} if m == 'reference' else {}; "
    "r = mkgrid.solve(k, n=n, method='newton' if m == 'reference' else m, **opts); print(json.dumps(r.report()))"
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
    nproc = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return f"{nproc} cores (nproc), {cpu}, Python {platform.python_version()}"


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
        # the same grids solved to tol = 1e-10: the "converged" check of issue 4
        # (1e-12 is below what rounding allows at 1024^2: second differences divide by h^2)
        for k, n in ((1, 80), (1, 1024), (4, 80), (5, 80), (6, 80)):
            yield k, n, "reference"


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
        if args.full:
            header["extra"] = run_extra(args.timeout)
        args.json.write_text(json.dumps({"command": command, "header": header, "rows": rows}, indent=1))
    text = render(rows, command, header)
    plot_scaling(rows, HERE / "scaling.png")
    if args.write:
        args.write.write_text(text)
    else:
        print(text)


def run_extra(timeout: float) -> dict:
    """benchmarks/follow.py (following a moving density; the map on 10^6 points) in its own process."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(HERE.parent / "src") + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, str(HERE / "follow.py")], capture_output=True, text=True,
                         timeout=timeout, env=env)
    if out.returncode != 0:
        raise RuntimeError(f"benchmarks/follow.py: {out.stderr.strip().splitlines()[-1]}")
    extra = json.loads(out.stdout)
    cycle = subprocess.run([sys.executable, str(HERE / "vcycle.py")], capture_output=True, text=True,
                           timeout=timeout, env=env)
    if cycle.returncode != 0:
        raise RuntimeError(f"benchmarks/vcycle.py: {cycle.stderr.strip().splitlines()[-1]}")
    extra["vcycle"] = cycle.stdout
    extra["poisson"] = [run_poisson(n, dim, timeout) for n, dim in POISSON_SIZES]
    small = subprocess.run([sys.executable, str(HERE / "small_grids.py")], capture_output=True, text=True,
                           timeout=timeout, env=env)
    if small.returncode != 0:
        raise RuntimeError(f"benchmarks/small_grids.py: {small.stderr.strip().splitlines()[-1]}")
    extra["small"] = small.stdout
    extra["memory"] = _memory().measure(_memory().FULL_SIZES, timeout)  # issue 12: 64^3 ... 256^3, fresh processes
    with tempfile.TemporaryDirectory() as tmp:  # issue 11: the first run of a plain install, numba's cache empty
        first = subprocess.run([sys.executable, str(HERE / "first_run.py"), "--json", f"{tmp}/first.json"],
                               capture_output=True, text=True, timeout=4 * timeout, env=env)
        if first.returncode != 0:
            raise RuntimeError(f"benchmarks/first_run.py: {first.stderr.strip().splitlines()[-1]}")
        extra["first_run"] = json.loads(Path(f"{tmp}/first.json").read_text())
    return extra


def _memory():
    """benchmarks/memory.py as a module (this folder is no package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("memory_benchmark", HERE / "memory.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def small_grid_times(text: str) -> dict:
    """``{(example, n): best ms}`` from the table benchmarks/small_grids.py prints."""
    out = {}
    for line in text.splitlines():
        parts = line.split()
        if len(parts) >= 3 and not line.startswith("#") and parts[0].isdigit():
            out[int(parts[0]), int(parts[1])] = float(parts[2])
    return out


#: the sizes of issue 11's yardstick (cells per axis, dimension): the targets' grids
POISSON_SIZES = ((32, 2), (64, 2), (1024, 2), (80, 3), (128, 3))


def run_poisson(n: int, dim: int, timeout: float) -> dict:
    """benchmarks/poisson.py (PyAMG's Poisson solve and our linear-solve floor) for one size, in its own process."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(HERE.parent / "src") + os.pathsep + env.get("PYTHONPATH", "")
    repeats = "3" if (n + 1) ** dim < 300_000 else "1"
    out = subprocess.run([sys.executable, str(HERE / "poisson.py"), str(n), str(dim), "--repeats", repeats],
                         capture_output=True, text=True, timeout=timeout, env=env)
    if out.returncode != 0:
        raise RuntimeError(f"benchmarks/poisson.py {n} {dim}: {out.stderr.strip().splitlines()[-1]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def render_extra(extra: dict, by: dict | None = None, total: float | None = None) -> list:
    f, m = extra["follow"], extra["map"]
    return [
        "", "## Following a moving density (issue 7), `benchmarks/follow.py`", "",
        f"{f['frames']} frames of a moving Gaussian bump (contrast 6) at {f['n']}², in one process after a warm-up "
        f"solve: {f['frames']} cold `mkgrid.solve` calls against one `mkgrid.follow` over the same densities "
        f"(every frame with its error estimate).", "",
        "| cold ms/frame | follow ms/frame | ratio | target | fine-grid iterations ms/frame | outside them ms/frame "
        "| of which mass ms | iterations cold / follow | all converged | max vertex difference |",
        "|---|---|---|---|---|---|---|---|---|---|",
        f"| {f['cold_ms_per_frame']:.1f} | {f['follow_ms_per_frame']:.1f} | {f['ratio']:.2f} | ≤ 0.33 | "
        f"{f['fine_iterations_ms_per_frame']:.1f} | {f['outside_fine_ms_per_frame']:.1f} (target ≤ 5) | "
        f"{f['normalisation_ms_per_frame']:.1f} | {f['cold_iterations']:.2f} / {f['follow_iterations']:.2f} | "
        f"{f['all_converged']} | {f['max_vertex_difference']:.1e} |",
        "", "## The map as an object (issue 8)", "",
        f"`result.map` and `result.inverse_map` of Example 1 at {m['n']}² on {m['points']:,} random points: "
        f"{m['map_s']:.3f} s and {m['inverse_s']:.3f} s; max |inverse(map(x)) − x| = {m['max_round_trip']:.1e}.",
    ] + render_poisson(extra, by, total) + ([] if "vcycle" not in extra else [
        "", "## The compiled V-cycle against PyAMG's, `benchmarks/vcycle.py`", "",
        "Both built from the same PyAMG hierarchy, on the first Newton matrix of each case, side by side in one "
        "process.", "", "```", extra["vcycle"].rstrip(), "```"])


#: issue 11: (label, example, n, at most this many PyAMG Poisson solves of the same vertex count)
POISSON_TARGETS = [("Example 1, 1024²", 1, 1024, 0.5), ("Example 4, 80³", 4, 80, 0.5),
                   ("Example 4, 128³", 4, 128, 0.5), ("Example 6, 80³", 6, 80, 1.0)]


def render_poisson(extra: dict, by: dict | None = None, total: float | None = None) -> list:
    """Issue 11's table: whole solves in units of one PyAMG Poisson solve, and our own linear-solve floor."""
    if "poisson" not in extra:
        return []
    out = ["", "## Against one Poisson solve (issue 11), `benchmarks/poisson.py`", "",
           "*PyAMG s*: the 5-/7-point Poisson matrix of the same vertex count solved by PyAMG smoothed "
           "aggregation + CG to rtol 1e-8, set-up included (best of 3, or 1 above 3·10⁵ vertices). *floor s*: "
           "one of our own linear solves of that size, set-up included (the first Newton matrix of the identity "
           "map, same rtol and right-hand side): no whole solve can cost less.", "",
           "| vertices | PyAMG s (its) | floor s (its) | floor / PyAMG |", "|---|---|---|---|"]
    for p in extra["poisson"]:
        a, f = p["pyamg"], p["floor"]
        out.append(f"| {p['n'] + 1}^{p['dim']} | {a['seconds']:.3f} ({a['iterations']}) | "
                   f"{f['seconds']:.3f} ({f['iterations']}) | {f['seconds'] / a['seconds']:.2f} |")
    if "small" in extra:
        ms = small_grid_times(extra["small"])
        out += ["", "Small grids (`benchmarks/small_grids.py`, best of 20 `wall_time_s`, start-up excluded; issue 11: "
                "32² ≤ 5 ms, 64² ≤ 10 ms):", "", "```", extra["small"].rstrip(), "```", "",
                "| run | ms | target | met |", "|---|---|---|---|"]
        for k in (1, 2, 3):
            for n, limit in ((32, 5.0), (64, 10.0)):
                if (k, n) in ms:
                    out.append(f"| Example {k}, {n}² | {ms[k, n]:.1f} | ≤ {limit:.0f} | "
                               f"{'yes' if ms[k, n] <= limit else 'no'} |")
    if by:
        size = {(p["n"], p["dim"]): p for p in extra["poisson"]}
        out += ["", "| run | whole solve s | PyAMG Poisson s | ratio | target | floor s | solve / floor | met |",
                "|---|---|---|---|---|---|---|---|"]
        for label, k, n, limit in POISSON_TARGETS:
            r, p = by.get((k, n, "newton")), size.get((n, 2 if k <= 3 else 3))
            if r is None or p is None:
                continue
            ratio = r["wall_time_s"] / p["pyamg"]["seconds"]
            out.append(f"| {label} | {r['wall_time_s']:.3f} | {p['pyamg']['seconds']:.3f} | {ratio:.2f} | "
                       f"≤ {limit} | {p['floor']['seconds']:.3f} | {r['wall_time_s'] / p['floor']['seconds']:.1f} "
                       f"| {'yes' if ratio <= limit else 'no'} |")
        if total is not None:
            out += ["", f"All 24 thesis runs (Tables 4.1–4.6, default method): {total:.1f} s together "
                        f"(issue 11: ≤ 10 s; {'met' if total <= 10 else 'not met'})."]
    return out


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
    for row in (x for x in rows if x["method"] != "reference"):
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
    thesis_runs = [r["report"]["wall_time_s"] for r in rows if r["method"] == "newton" and r["thesis"] is not None]
    total = sum(thesis_runs)
    lines += ["", f"All thesis-table runs done with the default method (N = 80³ only with `--full`): "
              f"{total:.1f} s together.", ""]
    lines += targets(by, total)
    lines += ["", "## Converged? Default stopping rule against a solve to tol = 1e-10", "",
              "The default stops at max|μ − κ| ≤ 1e-5·min(1, (80/N)²) (docs/method.md). Issue 4 counts a run "
              "as converged when its Error equals the reference's to 3 significant digits.", "",
              "| example | n | Error (default) | Error (tol 1e-10) | relative difference | 3 digits |",
              "|---|---|---|---|---|---|"]
    for (k, n, m), ref in by.items():
        if m == "reference" and (k, n, "newton") in by:
            e, e_ref = by[(k, n, "newton")]["error"], ref["error"]
            same = f"{e:.3g}" == f"{e_ref:.3g}" or abs(e - e_ref) <= 5e-4 * abs(e_ref)
            lines.append(f"| {k} | {n} | {e:.6e} | {e_ref:.6e} | {abs(e - e_ref) / e_ref:.1e} | "
                         f"{'yes' if same else 'no'} |")
    if header.get("extra"):
        lines += render_extra(header["extra"], by, total if len(thesis_runs) == 24 else None)
        if header["extra"].get("memory"):
            lines += _memory().render(header["extra"]["memory"], "python benchmarks/memory.py --full")
    if (header.get("extra") or {}).get("first_run"):
        first = header["extra"]["first_run"]
        by_variant = {r["variant"]: r for r in first["rows"]}
        lines += ["", "## The first run after an install (issue 11), `benchmarks/first_run.py`", "",
                  "A fresh process's first `mkgrid.solve(1, n=16)` with numba's cache empty (fresh `NUMBA_CACHE_DIR`): "
                  "*parallel* compiles the cold kernel modules in child processes on all cores (`mkgrid._compile`, "
                  "as shipped), *sequential* with that switched off (one kernel after another in the process); *warm* "
                  "is a second process on the filled cache.", "",
                  "| parallel s | sequential s | sequential / parallel | warm s |", "|---|---|---|---|",
                  f"| {by_variant['parallel']['wall_s']:.1f} | {by_variant['sequential']['wall_s']:.1f} | "
                  f"{first['ratio']:.2f} | {by_variant['warm']['wall_s']:.1f} |"]
    # the distributed backend's scaling needs mpiexec and PETSc (make setup-mpi): measured by its own command,
    # benchmarks/mpi_scaling.py --write benchmarks/mpi_scaling.md, and carried over here as it was written
    mpi = HERE / "mpi_scaling.md"
    if mpi.exists():
        lines += ["", "## Distributed backend (issue 12): PETSc/MPI scaling", "", mpi.read_text().strip(), ""]
    lines += ["", "![time against vertices](benchmarks/scaling.png)", ""]
    for k, dim in ((1, 2), (4, 3)):
        pts = sorted(((n + 1) ** dim, r["wall_time_s"]) for (e, n, m), r in by.items() if e == k and m == "newton")
        if len(pts) >= 2:
            (x0, y0), (x1, y1) = pts[-2], pts[-1]
            slope = math.log(y1 / y0) / math.log(x1 / x0)
            lines.append(f"Cost growth, example {k} ({dim}-D), default method: time ∝ vertices^{slope:.2f} "
                         f"between its two largest runs ({x0} and {x1} vertices).  ")
    return "\n".join(lines)


TARGETS = [  # issue 4: (label, example, n, seconds, MiB)
    ("Example 1, 80²", 1, 80, 0.1, None),
    ("Example 1, 1024²", 1, 1024, 5.0, 2048),
    ("Example 4, 80³", 4, 80, 5.0, 2048),
    ("Example 4, 128³", 4, 128, 20.0, 6144),
]


def targets(by, total) -> list:
    out = ["## Targets (issue 4), default method", "",
           "| run | thesis | target | measured | peak MiB | met |", "|---|---|---|---|---|---|"]
    for label, k, n, sec, mib in TARGETS:
        r = by.get((k, n, "newton"))
        if r is None:
            out.append(f"| {label} | | ≤ {sec} s | not run (use --full) | | |")
            continue
        ok = r["wall_time_s"] <= sec and (mib is None or r["peak_memory_mib"] <= mib)
        thesis = {(1, 80): "124 s", (4, 80): "2.8·10⁵ s"}.get((k, n), "—")
        limit = f"≤ {sec} s" + (f", ≤ {mib / 1024:.0f} GiB" if mib else "")
        out.append(f"| {label} | {thesis} | {limit} | {r['wall_time_s']:.3f} s | {r['peak_memory_mib']:.0f} | "
                   f"{'yes' if ok else 'no'} |")
    out.append(f"| all 24 runs of Tables 4.1–4.6 | ≈ 10⁶ s | ≤ 60 s | {total:.1f} s | | "
               f"{'yes' if total <= 60 else 'no'} |")
    return out


def plot_scaling(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.8))
    styles = {("newton", 2): ("C0", "-", "o"), ("thesis", 2): ("C1", "--", "o"),
              ("newton", 3): ("C2", "-", "s"), ("thesis", 3): ("C3", "--", "s")}
    for (method, dim), (color, line, marker) in styles.items():
        main = 1 if dim == 2 else 4
        pts = sorted(((r["n"] + 1) ** dim, r["report"]["wall_time_s"]) for r in rows
                     if r["method"] == method and r["example"] == main)
        others = [((r["n"] + 1) ** dim, r["report"]["wall_time_s"]) for r in rows
                  if r["method"] == method and r["example"] != main and (r["example"] <= 3) == (dim == 2)]
        if pts:
            x, y = zip(*pts)
            ax.loglog(x, y, line, color=color, marker=marker, label=f"{dim}-D {method} (example {main})")
        if others:
            x, y = zip(*others)
            ax.loglog(x, y, linestyle="none", color=color, marker=marker, alpha=0.35, markersize=4)
    xs = [1e2, 1e6]
    ax.loglog(xs, [1e-3 * x / xs[0] for x in xs], ":", color="grey", label="slope 1 (linear cost)")
    ax.set_title("faint markers: the other thesis examples")
    ax.set_xlabel("vertices")
    ax.set_ylabel("solve wall time (s)")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
