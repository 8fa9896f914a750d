"""Write the measured Tables 4.1-4.6 into docs/tables.md, and the readings sweep of docs/method.md.

``python docs/scripts/make_tables.py``
    The benchmark tables, from ``benchmarks/results.json`` (run ``make benchmark`` first); only the part
    between the ``tables`` markers of docs/tables.md is replaced.
``python docs/scripts/make_tables.py --preset [--pictures DIR] [--n3 10 20 40]``
    Runs Algorithm 1 with ``stopping="thesis"`` (``mkgrid.reproduce``) on every thesis example -- N = 10, 20,
    40, 80 in 2-D, 10 and 20 in 3-D unless ``--n3`` says otherwise -- and writes the tables between the
    ``thesis-preset`` markers; ``--pictures`` also writes each example's convergence history there.
``python docs/scripts/make_tables.py --readings [--cache FILE]``
    The sweep behind docs/method.md, "Algorithm 1 as the thesis ran it": records whole runs of Algorithm 1
    (no stopping test, every trial's norms; about 20 minutes on two cores, kept in ``--cache``), replays
    every reading's stopping tests on them and prints the Markdown table of the readings.
"""

import argparse
import itertools
import json
import math
import sys
from pathlib import Path

import numpy as np

from mkgrid.reproduce import TABLE_NUMBERS, THESIS_TABLES, reproduce, save_history_figure, to_markdown

ROOT = Path(__file__).resolve().parents[2]
START, END = "<!-- tables:start -->", "<!-- tables:end -->"
PRESET_START, PRESET_END = "<!-- thesis-preset:start -->", "<!-- thesis-preset:end -->"
FIELDS = ("error", "displacement_root", "cpu_time_s", "iterations", "function_evaluations")


def rows_for(results, example, method):
    out = []
    for row in results["rows"]:
        if row["example"] != example or row["method"] != method or row["n"] not in THESIS_TABLES[example]:
            continue
        r = row["report"]
        item = {"example": example, "table": TABLE_NUMBERS[example], "dim": r["dim"], "n": r["n"],
                "method": method, "converged": r["converged"], "status": r["status"], "error": r["error"],
                "displacement_root": r["displacement"], "cpu_time_s": r["wall_time_s"],
                "iterations": r["iterations"], "function_evaluations": r["function_evaluations"]}
        for name, value in zip(FIELDS, THESIS_TABLES[example][r["n"]]):
            item["thesis_" + name] = value
        out.append(item)
    return sorted(out, key=lambda x: x["n"])


def _replace_block(start, end, body):
    doc = ROOT / "docs" / "tables.md"
    text = doc.read_text()
    head, rest = text.split(start, 1)
    _, tail = rest.split(end, 1)
    doc.write_text(head + start + "\n\n" + body + "\n" + end + tail)


def benchmark_tables():
    results = json.loads((ROOT / "benchmarks" / "results.json").read_text())
    parts = [f"Measured by `{results['command']}` on {results['header']['machine']}, "
             f"{results['header']['date']}.\n"]
    for k in range(1, 7):
        for method in ("newton", "thesis"):
            rows = rows_for(results, k, method)
            if rows:
                parts.append(to_markdown(rows))
    _replace_block(START, END, "\n".join(parts))


# ---------------------------------------------------------------------------
# Algorithm 1 with the thesis preset
# ---------------------------------------------------------------------------

def preset_tables(n3=(10, 20), pictures=None):
    parts, within, total = [], 0, 0
    for k in range(1, 7):
        dim = 2 if k <= 3 else 3
        histories = {}
        rows = reproduce(k, n_values=(10, 20, 40, 80) if dim == 2 else tuple(n3), method="thesis",
                         stopping="thesis", histories=histories)
        parts.append(to_markdown(rows))
        for r in rows:
            total += 1
            within += abs(r["iterations"] / r["thesis_iterations"] - 1) <= 0.3
            print(f"example {k} N={r['n']}: iterations {r['iterations']} (thesis {r['thesis_iterations']}), "
                  f"fevals {r['function_evaluations']} ({r['thesis_function_evaluations']}), "
                  f"Error {r['error']:.3e} ({r['thesis_error']:.3e}), {r['status']}", flush=True)
        if pictures is not None:
            Path(pictures).mkdir(parents=True, exist_ok=True)
            save_history_figure(k, histories, Path(pictures) / f"thesis-history-example{k}.png",
                                stopping="thesis")
    head = (f"`mkgrid reproduce --example K --method thesis --stopping thesis` (3-D: N = "
            f"{', '.join(map(str, n3))}): iterations within ±30 % of the thesis's in {within} of {total} runs.\n")
    _replace_block(PRESET_START, PRESET_END, head + "\n" + "\n".join(parts))


# ---------------------------------------------------------------------------
# the readings sweep
# ---------------------------------------------------------------------------

#: the comparison norms of step 8 whose runs are recorded ("c": without the constant part); the 2-norm
#: compares as the RMS norm does (a fixed factor), so its strict runs are the RMS ones
STRICT = {"rms": ("rms", False), "max": ("max", False), "rmsc": ("rms", True), "maxc": ("max", True)}
#: runs whose step 8 needs a decrease by more than tol ("sufficient decrease", not the printed test)
MARGIN = [(norm, centre, t) for norm in ("2", "rms", "max") for centre in (False, True)
          for t in (1e-3, 1e-4, 1e-5, 1e-6)]
CASES = [(k, n) for k in (1, 2, 3) for n in (10, 20, 40, 80)] + [(k, n) for k in (4, 5, 6) for n in (10, 20)]
TOLS = (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8)
_IDX = {("rms", False): 0, ("max", False): 1, ("rms", True): 2, ("max", True): 3}


def _norms(x):
    c = x - x.mean()
    return [float(np.sqrt(np.mean(x**2))), float(np.abs(x).max()), float(np.sqrt(np.mean(c**2))),
            float(np.abs(c).max())]


class _Done(Exception):
    pass


def record(example, n, norm, centre, margin=None, maxiter=300):
    """A whole run of Algorithm 1 without stopping tests, with the norms of every iterate, step and trial."""
    from dataclasses import dataclass

    from mkgrid.diagnostics import diagnose
    from mkgrid.examples import example as get_example
    from mkgrid.grid import Grid
    from mkgrid.linalg import make_linear_solver
    from mkgrid.solvers.options import ThesisOptions
    from mkgrid.solvers.problem import Problem
    from mkgrid.solvers.thesis import Reading, thesis_algorithm

    @dataclass(frozen=True)
    class Recording(Reading):
        decrease: float = 0.0

        def margin(self):
            return self.decrease

    ex = get_example(example)
    grid = Grid(n, ex.dim)
    dens = ex.density.normalized()
    problem = Problem(grid, dens)
    reading = Recording(norm, centre, "rms", False, 0.0, decrease=0.0 if margin is None else margin)
    events, caps = [], [0]

    def observe(event, **d):
        if event == "iterate":
            R = d["state"].value
            err = diagnose(d["state"].vertices, grid.points, dens)[0].error
            dR = _norms(R - d["previous"]) if d["previous"] is not None else None
            events.append(["it", d["m"], _norms(R), dR, err])
            # done when every reading has stopped (tol >= 1e-8 in any norm), or, with a margin, stuck at lam_max
            if (margin is not None and caps[0] >= 3) or (dR is not None and dR[0] * math.sqrt(R.size) <= 1e-9):
                raise _Done
        elif event == "trial":
            events.append(["tr", d["m"], d["lam"], _norms(d["step"])])
        else:
            events.append(["ev", d["m"], d["lam"], d["decision"], _norms(d["value"])])
            caps[0] = caps[0] + 1 if d["decision"] == "cap" else 0

    opts = ThesisOptions(**ex.thesis_options, maxiter=maxiter)
    try:
        end = thesis_algorithm(problem, opts, np.zeros(grid.shape), make_linear_solver("auto", n, ex.dim),
                               reading=reading, observer=observe).status.value
    except _Done:
        end = "recorded"
    return {"example": example, "n": n, "nv": int(grid.size), "events": events, "end": end}


def _pick(values, norm, centre, nv):
    if norm == "2":
        return values[_IDX[("rms", centre)]] * math.sqrt(nv)
    return values[_IDX[(norm, centre)]]


def replay(rec, norm, centre_r, step_norm, centre_u, tol):
    """Steps 5 and 7 of a reading on a recorded run: (iterations, function evaluations, Error, rule) or None."""
    nv, fevals, err, dR, m = rec["nv"], 0, None, math.inf, 0
    for ev in rec["events"]:
        if ev[0] == "it":
            m, err = ev[1], ev[4]
            if _pick(ev[2], norm, centre_r, nv) < tol:
                return m, fevals, err, "5"
            dR = _pick(ev[3], norm, centre_r, nv) if ev[3] is not None else math.inf
        elif ev[0] == "tr":
            if dR <= tol:
                return m, fevals, err, "7R"
            if _pick(ev[3], step_norm, centre_u, nv) <= tol:
                return m, fevals, err, "7U"
        else:
            fevals += 1
    return None


def _key(*parts):
    return "/".join(map(str, parts))


def readings_sweep(cache):
    store = json.loads(Path(cache).read_text()) if Path(cache).exists() else {}
    jobs = [(_key(k, n, cmp), (k, n, *STRICT[cmp])) for k, n in CASES for cmp in STRICT]
    jobs += [(_key(k, n, norm, int(centre), t), (k, n, norm, centre, t)) for k, n in CASES
             for norm, centre, t in MARGIN]
    for key, args in jobs:
        if key not in store:
            store[key] = record(*args)
            print(f"recorded {key}: {store[key]['end']}, {len(store[key]['events'])} events", file=sys.stderr,
                  flush=True)
            Path(cache).write_text(json.dumps(store))
    results = []
    for norm, cr, snorm, cu in itertools.product(("2", "rms", "max"), (False, True), ("2", "rms", "max"),
                                                 (False, True)):
        cmp = ("rms" if norm in ("2", "rms") else "max") + ("c" if cr else "")
        for tol in TOLS:
            rows = [replay(store[_key(k, n, cmp)], norm, cr, snorm, cu, tol) for k, n in CASES]
            results.append(((norm, cr, snorm, cu, tol, False), rows))
            if any(norm == a and cr == b and tol == c for a, b, c in MARGIN):
                rows = [replay(store[_key(k, n, norm, int(cr), tol)], norm, cr, snorm, cu, tol) for k, n in CASES]
                results.append(((norm, cr, snorm, cu, tol, True), rows))
    return results


def _score(rows):
    """Mean |ln(ours/thesis)| of iterations, function evaluations and Error (inf if a run never stopped),
    the number of runs with iterations within 30 % of the thesis's, and of runs with fevals > iterations."""
    th = [THESIS_TABLES[k][n] for k, n in CASES]
    done = [(r, t) for r, t in zip(rows, th) if r is not None]
    within = sum(abs(r[0] / t[3] - 1) <= 0.3 for r, t in done)
    more = sum(r[1] > r[0] for r, _ in done)
    if len(done) < len(rows):
        return math.inf, math.inf, math.inf, within, more
    ln = lambda a, b: abs(math.log(max(a, 1) / b))  # noqa: E731
    its = np.mean([ln(r[0], t[3]) for r, t in done])
    fe = np.mean([ln(r[1], t[4]) for r, t in done])
    err = np.mean([abs(math.log(r[2] / t[0])) for r, t in done])
    return its, fe, err, within, more


def readings_table(results, top=12):
    def name(rd):
        norm, cr, snorm, cu, tol, margin = rd
        r = f"{'2' if norm == '2' else norm}(R{' − R̄' if cr else ''})"
        u = f"{snorm}(ΔU{' − mean' if cu else ''})"
        return f"{r}, {u}, {tol:.0e}" + (", decrease > tol" if margin else "")

    scored = [(rd, rows, _score(rows)) for rd, rows in results]
    scored.sort(key=lambda s: (s[2][0] + s[2][1] + s[2][2], -s[2][3]))
    seen, chosen = set(), []
    for rd, rows, sc in scored:
        key = tuple((r[0], r[1]) if r else None for r in rows)
        if key not in seen:
            seen.add(key)
            chosen.append((rd, rows, sc))
    tight = next(s for s in scored if s[0] == ("rms", False, "rms", False, 1e-8, False))
    picks = chosen[:top]
    for family in (lambda rd: rd[5], lambda rd: not rd[3], lambda rd: rd[2] == "rms" and not rd[1]):
        extra = next((s for s in chosen if family(s[0])), None)  # the best of some families, if not shown
        if extra is not None and extra not in picks:
            picks.append(extra)
    if tight not in picks:
        picks.append(tight)
    groups = [("Ex 1", [0, 1, 2, 3]), ("Ex 2", [4, 5, 6, 7]), ("Ex 3", [8, 9, 10, 11]), ("Ex 4", [12, 13]),
              ("Ex 5", [14, 15]), ("Ex 6", [16, 17])]
    th = [THESIS_TABLES[k][n] for k, n in CASES]
    head = ["reading: ‖R‖, ‖ΔU‖, tol", "its ±30 %", "mean \\|ln(ours/thesis)\\| its / fevals / Error",
            "fevals > its"] + [g for g, _ in groups]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines.append("| **thesis** | | | 18 | " + " | ".join(
        " ".join(f"{th[i][3]}/{th[i][4]}" for i in idx) for _, idx in groups) + " |")
    for rd, rows, (its, fe, err, within, more) in picks:
        score = f"{its:.2f} / {fe:.2f} / {err:.2f}" if math.isfinite(its) else "– (a run did not stop)"
        cells = [name(rd), f"{within}/18", score, str(more)]
        cells += [" ".join(f"{rows[i][0]}/{rows[i][1]}" if rows[i] else "–" for i in idx) for _, idx in groups]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", action="store_true", help="run and write the stopping='thesis' tables")
    p.add_argument("--pictures", help="with --preset: folder for the convergence-history pictures")
    p.add_argument("--n3", type=int, nargs="+", default=[10, 20], help="with --preset: N of the 3-D runs")
    p.add_argument("--readings", action="store_true", help="the readings sweep (prints its Markdown table)")
    p.add_argument("--cache", default="readings-cache.json", help="with --readings: the recorded runs")
    args = p.parse_args()
    if args.readings:
        print(readings_table(readings_sweep(args.cache)), end="")
    elif args.preset:
        preset_tables(tuple(args.n3), args.pictures)
    else:
        benchmark_tables()


if __name__ == "__main__":
    main()
