"""Compiled V-cycle (:mod:`mkgrid._vcycle`) against PyAMG's ``aspreconditioner``, side by side in one process.

For the first Newton matrix (identity map, ``drift=True``, the multigrid shift
1e-3) of Example 1 at 65^2, 257^2, 1025^2 vertices and of Example 4 at 41^3,
81^3, both preconditioners are built from the same PyAMG hierarchy; the table
gives the best time of one V-cycle, of one BiCGSTAB solve to rtol 1e-8 (the
Newton right-hand side ``mean(mu) - mu``), the iteration counts and the largest
difference between the two V-cycles' results.

Run with ``python benchmarks/vcycle.py`` (``--quick`` skips the two largest grids).
"""

from __future__ import annotations

import argparse
import datetime as dt
import time

import numpy as np
import scipy.sparse.linalg as spla

from mkgrid._vcycle import CompiledVCycle, warm_up
from mkgrid.examples import example
from mkgrid.grid import Grid
from mkgrid.linalg import MultigridSolver
from mkgrid.solvers.problem import Problem
from run import machine  # benchmarks/run.py: one description of the machine

CASES = [(1, 64), (1, 256), (1, 1024), (4, 40), (4, 80)]


def best(fn, repeats: int, budget: float = 0.2) -> float:
    """Best over ``repeats`` batches of the mean time of ``fn()``; a batch runs for about ``budget`` seconds."""
    t = time.perf_counter()
    fn()
    once = time.perf_counter() - t
    inner = max(1, int(budget / max(once, 1e-9)))
    out = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(inner):
            fn()
        out = min(out, (time.perf_counter() - t) / inner)
    return out


def bicgstab(K, b, M):
    count = [0]

    def cb(_):
        count[0] += 1

    x, info = spla.bicgstab(K, b, rtol=1e-8, atol=0.0, maxiter=500, M=M, callback=cb)
    return x, count[0], info


def case(number: int, n: int, repeats: int):
    ex = example(number)
    grid = Grid(n, ex.dim)
    prob = Problem(grid, ex.density.normalized(), average=True)
    st = prob.evaluate(np.zeros(grid.shape))
    K = prob.matrix(st, drift=True, shift=1e-3).tocsr()
    K.sort_indices()
    b = -(st.value - st.value.mean()).ravel()
    mg = MultigridSolver(grid.cells, grid.dim, tuple(float(h) for h in grid.spacing))
    ml, _ = mg._hierarchy(K)
    t_hier = best(lambda: mg._hierarchy(K), min(repeats, 3), budget=0.0)
    M_nb = CompiledVCycle.from_multilevel(ml)
    t_pack = best(lambda: CompiledVCycle.from_multilevel(ml), min(repeats, 3), budget=0.0)
    M_py = ml.aspreconditioner(cycle="V")
    diff = float(np.max(np.abs(M_nb @ b - M_py @ b)) / np.max(np.abs(M_py @ b)))
    row = {"grid": "x".join(str(s) for s in grid.shape), "levels": len(ml.levels), "hierarchy": t_hier,
           "pack": t_pack, "diff": diff}
    for name, M in (("pyamg", M_py), ("numba", M_nb)):
        row[f"cycle_{name}"] = best(lambda M=M: M.matvec(b), repeats)
        x, its, info = bicgstab(K, b, M)
        row[f"its_{name}"] = its
        row[f"res_{name}"] = float(np.linalg.norm(b - K @ x) / np.linalg.norm(b))
        row[f"solve_{name}"] = best(lambda M=M: bicgstab(K, b, M), repeats, budget=0.0)
    row["matvec"] = best(lambda: K @ b, repeats)
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="skip 1025^2 and 81^3")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    print(f"# mkgrid V-cycle benchmark, {dt.datetime.now().isoformat(timespec='seconds')}")
    print(f"# {machine()}")
    warm_up()  # compile (or load from numba's cache) before anything is timed
    head = (f"{'vertices':>12} {'lev':>3} {'matvec':>9} {'cycle PyAMG':>11} {'cycle numba':>11} {'x':>6} "
            f"{'solve PyAMG':>11} {'solve numba':>11} {'x':>5} {'its':>7} {'V diff':>8} {'hier.':>7} {'pack':>7}")
    print(head)
    for number, n in CASES:
        if args.quick and n >= 80:
            continue
        r = case(number, n, args.repeats)
        print(f"{r['grid']:>12} {r['levels']:>3} {_ms(r['matvec'])} {_ms(r['cycle_pyamg'], 11)} "
              f"{_ms(r['cycle_numba'], 11)} {r['cycle_pyamg'] / r['cycle_numba']:>6.1f} "
              f"{_ms(r['solve_pyamg'], 11)} {_ms(r['solve_numba'], 11)} {r['solve_pyamg'] / r['solve_numba']:>5.1f} "
              f"{r['its_pyamg']:>3}/{r['its_numba']:<3} {r['diff']:>8.1e} {_ms(r['hierarchy'], 7)} "
              f"{_ms(r['pack'], 7)}", flush=True)
    print("# times in ms, best of", args.repeats, "; its = BiCGSTAB iterations (PyAMG/numba) to rtol 1e-8;",
          "V diff = max|M_numba b - M_pyamg b| / max|M_pyamg b|; hier. = PyAMG hierarchy build (best of 3),",
          "pack = the compiled cycle's set-up from it (best of 3)")


def _ms(t: float, width: int = 9) -> str:
    return f"{1e3 * t:>{width}.3f}"


if __name__ == "__main__":
    main()
