"""The multigrid linear solver, old against new, side by side in one process.

For the first Newton matrix (identity map, ``drift=True``, the multigrid shift 1e-3) of Example 1 at 257^2 and
1025^2 vertices and of Example 4 at 41^3, 81^3 (and 129^3 with ``--full``):

* **old**: the hierarchy of SciPy's Galerkin products (``MultigridSolver._galerkin_levels``) packed into the
  compiled lexicographic cycle :class:`mkgrid._vcycle.CompiledVCycle` (equal to PyAMG's), SciPy's ``bicgstab``;
* **new**: :class:`mkgrid._vcycle.StencilHierarchy` -- compiled Galerkin products, the multicolour Gauss-Seidel
  cycle on all of numba's threads, the compiled BiCGSTAB (``MultigridSolver``'s default); also on one thread
  (``parallel=False``) and with the lexicographic smoother (the old cycle's arithmetic).

The table gives the set-up time, the time of one V-cycle, the BiCGSTAB iterations and the time of one solve to rtol
1e-8 (the Newton right-hand side ``mean(mu) - mu``, set-up excluded), each the best of ``--repeats``; the solve
speed-up is old against new.  Run with ``python benchmarks/vcycle.py`` (``--quick``: only 257^2 and 41^3).

Timings on a machine whose other cores are busy mean little for the parallel columns: a parallel loop then waits
for a descheduled thread (measured 10-50x slower); run it on an idle machine.
"""

from __future__ import annotations

import argparse
import datetime as dt
import time

import numpy as np
import scipy.sparse.linalg as spla

from mkgrid._vcycle import CompiledVCycle, StencilHierarchy, warm_up
from mkgrid.examples import example
from mkgrid.grid import Grid
from mkgrid.linalg import MultigridSolver
from mkgrid.solvers.problem import Problem
from run import machine  # benchmarks/run.py: one description of the machine

CASES = [(1, 256), (1, 1024), (4, 40), (4, 80)]
FULL = [(4, 128)]
RTOL = 1e-8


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
    """SciPy's BiCGSTAB to :data:`RTOL` with ``M``: ``(x, iterations, info)``."""
    count = [0]

    def cb(_):
        count[0] += 1

    x, info = spla.bicgstab(K, b, rtol=RTOL, atol=0.0, maxiter=500, M=M, callback=cb)
    return x, count[0], info


def newton_matrix(number: int, n: int):
    ex = example(number)
    grid = Grid(n, ex.dim)
    prob = Problem(grid, ex.density.normalized(), average=True)
    st = prob.evaluate(np.zeros(grid.shape))
    K = prob.matrix(st, drift=True, shift=1e-3).tocsr()
    K.sort_indices()
    b = -(st.value - st.value.mean()).ravel()
    return grid, K, b


def case(number: int, n: int, repeats: int) -> dict:
    grid, K, b = newton_matrix(number, n)
    mg = MultigridSolver(grid.cells, grid.dim, tuple(float(h) for h in grid.spacing))
    cells, sequence = mg._grid()
    relres = lambda x: float(np.linalg.norm(b - K @ x) / np.linalg.norm(b))  # noqa: E731
    row = {"grid": "x".join(str(s) for s in grid.shape), "nnz": K.nnz}

    # old: SciPy's products, the compiled lexicographic CSR cycle, SciPy's BiCGSTAB
    M_old = CompiledVCycle(*mg._galerkin_levels(K))
    row["setup_old"] = best(lambda: CompiledVCycle(*mg._galerkin_levels(K)), min(repeats, 3), budget=0.0)
    row["levels"] = M_old.levels
    row["cycle_old"] = best(lambda: M_old.matvec(b), repeats)
    x, row["its_old"], _ = bicgstab(K, b, M_old)
    row["res_old"] = relres(x)
    row["solve_old"] = best(lambda: bicgstab(K, b, M_old), repeats, budget=0.0)

    # new: the stencil hierarchy, its multicolour cycle (parallel, then on one thread), the compiled BiCGSTAB
    variants = {"new": {}, "seq": {"parallel": False}, "lex": {"smoother": "lexicographic"}}
    for name, kw in variants.items():
        H = StencilHierarchy(K, cells, sequence, **kw)
        row[f"setup_{name}"] = best(lambda kw=kw: StencilHierarchy(K, cells, sequence, **kw), min(repeats, 3),
                                    budget=0.0)
        out, work = np.empty(b.size + 2 * H.pad), H.work()
        row[f"cycle_{name}"] = best(lambda H=H, out=out, work=work: H.vcycle(b, out, work), repeats)
        x, row[f"its_{name}"], _, _ = H.bicgstab(K, b, rtol=RTOL, maxiter=500)
        row[f"res_{name}"] = relres(x)
        row[f"solve_{name}"] = best(lambda H=H: H.bicgstab(K, b, rtol=RTOL, maxiter=500), repeats, budget=0.0)
        if name == "lex":  # the old cycle's arithmetic on the compiled Galerkin products: equal to rounding
            y_old, y_new = M_old @ b, H.preconditioner() @ b
            row["diff"] = float(np.max(np.abs(y_new - y_old)) / np.max(np.abs(y_old)))
    row["matvec"] = best(lambda: K @ b, repeats)
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only 257^2 and 41^3")
    ap.add_argument("--full", action="store_true", help="also 129^3")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    import numba

    print(f"# mkgrid linear solver benchmark, {dt.datetime.now().isoformat(timespec='seconds')}")
    warm_up()  # compile (or load from numba's cache) before anything is timed
    print(f"# {machine()}; numba: {numba.get_num_threads()} threads, {numba.threading_layer()} layer")
    cases = [c for c in CASES + (FULL if args.full else []) if not (args.quick and c[1] in (80, 1024))]
    print(f"{'vertices':>11} {'lev':>3} | {'set-up ms':^20} | {'V-cycle ms':^29} | {'its to 1e-8':^11} | "
          f"{'solve ms':^29} | {'x':>4}")
    print(f"{'':>11} {'':>3} | {'old':>6} {'new':>6} {'x':>6} | {'old':>6} {'lex':>6} {'1 thr':>6} {'new':>7} | "
          f"{'old':>3} {'lex':>3} {'new':>3} | {'old':>7} {'lex':>6} {'1 thr':>6} {'new':>6} | {'':>4}")
    for number, n in cases:
        r = case(number, n, args.repeats)
        print(f"{r['grid']:>11} {r['levels']:>3} | {_ms(r['setup_old'], 6)} {_ms(r['setup_new'], 6)} "
              f"{r['setup_old'] / r['setup_new']:>6.1f} | {_ms(r['cycle_old'], 6)} {_ms(r['cycle_lex'], 6)} "
              f"{_ms(r['cycle_seq'], 6)} {_ms(r['cycle_new'], 7)} | {r['its_old']:>3} {r['its_lex']:>3} "
              f"{r['its_new']:>3} | {_ms(r['solve_old'], 7)} {_ms(r['solve_lex'], 6)} {_ms(r['solve_seq'], 6)} "
              f"{_ms(r['solve_new'], 6)} | {r['solve_old'] / r['solve_new']:>4.1f}", flush=True)
        print(f"{'':>15}   matvec {_ms(r['matvec'], 1)} ms; relres old {r['res_old']:.1e} lex {r['res_lex']:.1e} "
              f"new {r['res_new']:.1e}; max|M_lex b - M_old b| / max|M_old b| = {r['diff']:.1e}", flush=True)
    print("# best of", args.repeats, "(set-up: of 3); old = SciPy's Galerkin products + the compiled CSR cycle + "
          "SciPy's bicgstab; new = compiled Galerkin products + the multicolour cycle (all threads) + the compiled "
          "bicgstab; lex = new with the lexicographic smoother; 1 thr = new on one thread; x = old / new")


def _ms(t: float, width: int = 9) -> str:
    return f"{1e3 * t:>{width}.{1 if 1e3 * t >= 100 else 2}f}"


if __name__ == "__main__":
    main()
