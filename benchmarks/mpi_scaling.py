"""Strong and weak scaling of the distributed backend (``backend="petsc"``) on 1 and 2 ranks, Example 4 in 3-D.

Run (after ``make setup-mpi``)::

    .venv/bin/python benchmarks/mpi_scaling.py --write benchmarks/mpi_scaling.md

The driver starts one ``mpiexec -n P`` per configuration, each running this file
with ``--one``: a warm-up solve (start-up: compiled kernels, PETSc), then the
timed solve; rank 0 prints one JSON line.  Strong scaling: the same grid on 1 and 2
ranks; weak scaling: about the same vertices per rank (48³ on 1 rank, 60³ on 2:
1.95x the vertices).  The serial backend on one process (one numba thread, and
all of them) is the baseline.  Every rank runs one numba thread (the ranks are
the parallelism).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from datetime import date
from pathlib import Path

HERE = Path(__file__).resolve()
ROOT = HERE.parents[1]


def _one(args) -> None:
    """One configuration, inside mpiexec (or plain, for the serial backend)."""
    import mkgrid

    if args.backend == "petsc":
        from mkgrid.distributed.petsc import comm_world

        comm = comm_world()
        rank, size = comm.rank, comm.size
    else:
        comm, rank, size = None, 0, 1
    mkgrid.solve(args.example, n=16, backend=args.backend)  # warm-up: kernels loaded, PETSc initialised
    best = None
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        res = mkgrid.solve(args.example, n=args.n, backend=args.backend)
        total = time.perf_counter() - t0
        if best is None or total < best[0]:
            best = (total, res)
    if args.backend == "petsc":
        parts = _parts_petsc(res, comm, args.example)
    else:
        parts = _parts_serial(best[1])
    if rank != 0:
        return
    total, res = best
    t = res.timings
    newton_all = len(res.history) - 1 + sum(1 for r in res.coarse_history if r.iteration > 0)
    row = {
        "backend": args.backend, "ranks": size,
        "threads": "1" if args.backend == "petsc" else os.environ.get("NUMBA_NUM_THREADS", str(os.cpu_count())),
        "n": args.n, "vertices": res.grid.size, "status": str(res.status),
        "solve_s": total, "wall_s": t["wall_time"], "setup_s": t["setup"], "linear_solve_s": t["solve"],
        "controls_s": t["controls"], "assembly_s": t["assembly"], "gather_s": t.get("gather", 0.0),
        "newton_finest": res.iterations, "newton_all_levels": newton_all,
        "linear_iterations": res.linear_iterations, "peak_memory_mib_rank0": res.peak_memory_mib,
        "estimated_error": res.estimated_error,
    }
    row["per_newton_s"] = row["wall_s"] / max(newton_all, 1)
    row.update(parts)
    print("RESULT " + json.dumps(row), flush=True)


#: the micro-benchmark's linear solves: to this relative residual, repeated this many times (the best counts)
RTOL, REPEATS = 1e-8, 3


def _best(f, repeats=REPEATS):
    out, best = None, float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = f()
        best = min(best, time.perf_counter() - t0)
    return best, out


def _parts_serial(res) -> dict:
    """One Newton step's parts on the finest grid at the solution, serial: evaluation, assembly, V-cycle set-up,
    BiCGSTAB to RTOL (time per iteration)."""
    import numpy as np

    from mkgrid.linalg import MultigridSolver
    from mkgrid.solvers.newton import NULL_SPACE_SHIFT
    from mkgrid.solvers.problem import Problem

    grid = res.grid
    problem = Problem(grid, res.density, average=True)
    v = res.potential - grid.quadratic()
    t_eval, st = _best(lambda: problem.evaluate(v))
    t_asm, (K, M) = _best(lambda: problem.newton_matrices(st, shift=NULL_SPACE_SHIFT))
    rhs = np.random.default_rng(0).standard_normal(grid.size)
    solver = MultigridSolver(grid.cells, grid.dim, tuple(grid.spacing), reuse=False)
    t_setup, solve = _best(lambda: solver.setup(K, preconditioner=M))
    before = solver.stats.iterations
    t_solve, _ = _best(lambda: solve(rhs, rtol=RTOL))
    its = (solver.stats.iterations - before) / REPEATS
    return {"step_evaluate_s": t_eval, "step_assembly_s": t_asm, "step_setup_s": t_setup, "step_solve_s": t_solve,
            "step_iterations": its, "ms_per_iteration": 1e3 * t_solve / its}


def _parts_petsc(res, comm, example: int) -> dict:
    """:func:`_parts_serial` with the distributed Level (slowest rank's times: a global solve waits for it)."""
    import numpy as np
    from mpi4py import MPI

    from mkgrid.distributed.solve import Level
    from mkgrid.grid import Grid
    from mkgrid.solvers.driver import _bind, _normalised
    from mkgrid.solvers.newton import NULL_SPACE_SHIFT
    from mkgrid.solvers.options import NewtonOptions
    from mkgrid.solvers.problem import Timer

    grid = comm.bcast(res.grid if comm.rank == 0 else None, root=0)
    grid = Grid(grid.cells, grid.dim, grid.box)
    unit, _ = _normalised(_bind(example, grid))
    level = Level(grid, unit, NewtonOptions(), Timer(), comm)
    b = level.block
    if comm.rank == 0:
        v = np.ascontiguousarray((res.potential - grid.quadratic())[b.global_slices])
    else:
        v = res.potential - 0.5 * sum(np.meshgrid(*[x[s] ** 2 for x, s in zip(grid.coordinates, b.global_slices)],
                                                  indexing="ij"))

    def slowest(t):
        return comm.allreduce(t, op=MPI.MAX)

    comm.Barrier()
    t_eval, st = _best(lambda: level.evaluate(v))
    t_asm, (K, M) = _best(lambda: level.problem.newton_matrices(st.state, shift=NULL_SPACE_SHIFT))
    rhs = np.random.default_rng(comm.rank).standard_normal(b.size)
    solver = level.solver
    solver.reuse = False
    comm.Barrier()
    t_set, _ = _best(lambda: solver.set_matrices(K, M))
    t0 = solver.stats.setup_time
    before = solver.stats.iterations
    t_total, _ = _best(lambda: solver.solve(rhs, RTOL))
    its = (solver.stats.iterations - before) / REPEATS
    t_setup = (solver.stats.setup_time - t0) / REPEATS
    t_solve = t_total - t_setup
    level.destroy()
    out = {"step_evaluate_s": slowest(t_eval), "step_assembly_s": slowest(t_asm + t_set),
           "step_setup_s": slowest(t_setup), "step_solve_s": slowest(t_solve), "step_iterations": its}
    out["ms_per_iteration"] = 1e3 * out["step_solve_s"] / its
    return out


def _mpiexec() -> list[str]:
    exe = shutil.which("mpiexec") or "mpiexec"
    return [exe, "--oversubscribe", "-n"]


def _launch(backend: str, ranks: int, n: int, example: int, repeat: int, threads: str | None = None) -> dict:
    # waiting ranks yield their core (Open MPI polls by default): on cores shared with other work, measured 2.3x
    # faster at 48^3 on 2 ranks; on dedicated cluster cores polling is the better default
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
    env.setdefault("OMPI_MCA_mpi_yield_when_idle", "1")
    if threads is not None:
        env["NUMBA_NUM_THREADS"] = threads
    cmd = [sys.executable, str(HERE), "--one", "--backend", backend, "--n", str(n), "--example", str(example),
           "--repeat", str(repeat)]
    if backend == "petsc":
        cmd = [*_mpiexec(), str(ranks), *cmd]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=ROOT)
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")]
    if out.returncode or not lines:
        raise SystemExit(f"{' '.join(cmd)} failed ({out.returncode}):\n{out.stdout[-2000:]}\n{out.stderr[-4000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _table(rows: list[dict], strong_n: int) -> str:
    head = ("| run | backend | ranks × threads | grid | wall s | Newton steps (finest / all) | set-up s (all) | "
            "one step: evaluate s | assembly s | V-cycle set-up s | BiCGSTAB its to 1e-8 | ms / it |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        kind = ("strong" if r["n"] == strong_n else "weak") if r["backend"] == "petsc" else "baseline"
        lines.append(
            f"| {kind} | {r['backend']} | {r['ranks']} × {r['threads']} | {r['n']}³ ({r['vertices']:,} v) | "
            f"{r['wall_s']:.2f} | {r['newton_finest']} / {r['newton_all_levels']} | {r['setup_s']:.2f} | "
            f"{r['step_evaluate_s']:.3f} | {r['step_assembly_s']:.3f} | {r['step_setup_s']:.3f} | "
            f"{r['step_iterations']:.0f} | {r['ms_per_iteration']:.1f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--backend", default="petsc")
    p.add_argument("--n", type=int, default=64)
    p.add_argument("--example", type=int, default=4)
    p.add_argument("--repeat", type=int, default=2)
    p.add_argument("--strong", type=int, default=64, help="n of the strong-scaling grid (default 64)")
    p.add_argument("--weak", default="48,60", help="n on 1 and on 2 ranks (default 48,60)")
    p.add_argument("--write", type=Path, help="write the Markdown table (and its header) here")
    args = p.parse_args(argv)
    if args.one:
        _one(args)
        return 0
    weak = tuple(int(x) for x in args.weak.split(","))
    load = os.getloadavg()[0]
    rows = [_launch("serial", 1, args.strong, args.example, args.repeat, threads="1"),
            _launch("serial", 1, args.strong, args.example, args.repeat)]
    for ranks in (1, 2):
        rows.append(_launch("petsc", ranks, args.strong, args.example, args.repeat))
    for ranks, n in zip((1, 2), weak):
        if n != args.strong:
            rows.append(_launch("petsc", ranks, n, args.example, args.repeat))
    text = (f"Command: `.venv/bin/python benchmarks/mpi_scaling.py` ({date.today().isoformat()}; `nproc` = "
            f"{os.cpu_count()}, {_cpu_model()}; Example 4, default tolerance, best of {args.repeat}; every rank one "
            f"numba thread; OMPI_MCA_mpi_yield_when_idle={os.environ.get('OMPI_MCA_mpi_yield_when_idle', '1')}; load "
            f"average before the runs {load:.2f})\n\n" + _table(rows, args.strong) + "\n")
    print(text)
    if args.write:
        args.write.write_text(text)
        args.write.with_suffix(".json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
