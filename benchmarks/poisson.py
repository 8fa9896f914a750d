"""The yardstick of issue 11: one Poisson solve with the field's standard tool, and our own linear-solve floor.

For a vertex grid of ``(N+1)^d`` vertices (``python benchmarks/poisson.py N d``):

* **PyAMG**: the standard 5-/7-point Poisson matrix (``pyamg.gallery.poisson``,
  Dirichlet) solved by smoothed aggregation (``smoothed_aggregation_solver``
  with its defaults) accelerated by CG to a relative residual of 1e-8, set-up
  included: what a user of the field would reach for first;
* **floor**: one of our own linear solves of the same size, set-up included:
  ``mkgrid.linalg.make_linear_solver("auto", grid)`` on the matrix of the
  first Newton step of the identity map for a unit density (``L_A`` with
  :math:`A = I/d`, the 9-/19-point pattern of every Newton matrix, plus the
  null-space shift of :mod:`mkgrid.solvers.newton`) to rtol 1e-8.  A whole
  nonlinear solve makes at least one such solve on the finest grid, so this is
  the distance to the floor.

Both get the same right-hand side (a fixed random vector, mean removed) and
are timed best of ``--repeats`` after one warm-up in this process.  Prints one
JSON line.  ``benchmarks/run.py --full`` runs it in a subprocess per size.
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import numpy as np


def _best(fn, repeats: int) -> tuple[float, object]:
    fn()
    out, value = float("inf"), None
    for _ in range(repeats):
        t = time.perf_counter()
        value = fn()
        out = min(out, time.perf_counter() - t)
    return out, value


def pyamg_poisson(n: int, dim: int, b: np.ndarray, repeats: int) -> dict:
    import pyamg

    A = pyamg.gallery.poisson((n + 1,) * dim, format="csr")

    def run():
        ml = pyamg.smoothed_aggregation_solver(A)
        residuals = []
        x = ml.solve(b, tol=1e-8, accel="cg", maxiter=500, residuals=residuals)
        return len(residuals) - 1, float(np.linalg.norm(b - A @ x) / np.linalg.norm(b))

    seconds, (its, relres) = _best(run, repeats)
    return {"seconds": seconds, "iterations": its, "relres": relres}


def floor_solve(n: int, dim: int, b: np.ndarray, repeats: int) -> dict:
    from mkgrid.grid import Grid
    from mkgrid.linalg import make_linear_solver
    from mkgrid.solvers.newton import NULL_SPACE_SHIFT
    from mkgrid.stencils import operator_coefficients, pattern

    grid = Grid(n, dim)
    controls = np.broadcast_to(np.eye(dim) / dim, grid.shape + (dim, dim))
    K = pattern(grid).assemble(operator_coefficients(controls, grid.spacing))
    K.data[pattern(grid).diagonal] += NULL_SPACE_SHIFT

    def run():
        solver = make_linear_solver("auto", grid)
        x = solver.setup(K)(b, rtol=1e-8)
        return solver.stats.iterations, float(np.linalg.norm(b - K @ x) / np.linalg.norm(b)), solver.name

    seconds, (its, relres, name) = _best(run, repeats)
    return {"seconds": seconds, "iterations": its, "relres": relres, "solver": name}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("n", type=int, help="cells per axis")
    ap.add_argument("dim", type=int, choices=(2, 3))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-floor", action="store_true")
    args = ap.parse_args(argv)
    b = np.random.default_rng(0).standard_normal((args.n + 1) ** args.dim)
    b -= b.mean()
    out = {"n": args.n, "dim": args.dim, "vertices": b.size,
           "pyamg": pyamg_poisson(args.n, args.dim, b, args.repeats)}
    if not args.skip_floor:
        out["floor"] = floor_solve(args.n, args.dim, b, args.repeats)
    out["peak_memory_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(out))


if __name__ == "__main__":
    main()
