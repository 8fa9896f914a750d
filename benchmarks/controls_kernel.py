"""The 3-D controls kernel by kind of vertex: one thread, ns per vertex, on the inputs of a solve.

The inputs are the differences and ``f`` of a converged solve (Example 4 at 80^3 by default).  The vertices
are split as the kernel's shortcuts see them (:mod:`mkgrid._kernels`): *decoupled* (a mirrored axis whose two
stencils both penalise the control), *mirrored* (the other vertices with a mirrored axis that search the
faces), *faces* (the rest that search the faces) and *certified*.  Each kind is timed on its own, and all
vertices together, best of 5, through the solver's entry ``mkgrid._evaluate.controls`` (one thread, or
``--threads`` with its parallel kernel).  ``--compare PATH`` times the ``mkgrid`` package in ``PATH`` (e.g. a
``git worktree`` of an older commit's ``src``) on the same inputs and checks that its values agree.

Run: ``python benchmarks/controls_kernel.py [--example 4] [--n 80] [--threads 1] [--compare PATH]``.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings

import numba
import numpy as np

import mkgrid
from mkgrid.solvers.problem import Problem
from run import machine  # benchmarks/run.py: one description of the machine
from small_grids import load_copy


def inputs(example: int, n: int):
    """``(diag, cp, cm, f)`` flattened to ``(n, 3)`` / ``(n,)``, and the face flags, of a converged solve."""
    from mkgrid import _evaluate

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = mkgrid.solve(example, n=n)
    g = r.grid
    p = Problem(g, r.density, average=True)
    vertices, diag, cp, cm = p._differences(np.ascontiguousarray(r.potential - g.quadratic()))
    f = 1.0 / p.averager(vertices, (diag, cp, cm)).value
    constrained = _evaluate.controls(diag, cp, cm, f, hessian=False).constrained.reshape(-1)
    return tuple(np.ascontiguousarray(a.reshape(f.size, -1).squeeze()) for a in (diag, cp, cm, f)), constrained


def kinds(cp: np.ndarray, cm: np.ndarray, constrained: np.ndarray) -> dict:
    mirrored = np.zeros(cp.shape[0], dtype=bool)
    decoupled = np.zeros(cp.shape[0], dtype=bool)
    for p, q in ((0, 1), (0, 2), (1, 2)):
        both = (cp[:, p] + cm[:, p] == 0.0) & (cp[:, q] + cm[:, q] == 0.0)
        decoupled |= both & ~mirrored & (cp[:, p] > 0) & (cp[:, q] > 0)
        mirrored |= both
    return {"decoupled": decoupled, "mirrored": mirrored & ~decoupled & constrained,
            "faces": ~mirrored & constrained, "certified": ~constrained & ~decoupled}


def ns_per_vertex(evaluate, args, parallel: bool, repeats: int = 5) -> float:
    evaluate.controls(*args, hessian=False, parallel=parallel)
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        evaluate.controls(*args, hessian=False, parallel=parallel)
        best = min(best, time.perf_counter() - t)
    return 1e9 * best / args[3].size


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--example", type=int, default=4)
    ap.add_argument("--n", type=int, default=80)
    ap.add_argument("--compare", metavar="PATH", help="also time the mkgrid package in PATH")
    ap.add_argument("--threads", type=int, default=1, help="numba threads (the solver's parallel entry above 1)")
    args = ap.parse_args(argv)
    from mkgrid import _evaluate

    packages = {"this": _evaluate}
    if args.compare:
        load_copy(args.compare)
        packages["compare"] = sys.modules["mkgrid_compare._evaluate"]
    (diag, cp, cm, f), constrained = inputs(args.example, args.n)
    numba.set_num_threads(args.threads)
    parallel = args.threads > 1
    print(f"# controls kernel by kind of vertex, Example {args.example} at {args.n}^3, {args.threads} thread(s); "
          f"{machine()}")
    if args.compare:
        a = packages["this"].controls(diag, cp, cm, f, hessian=False).value
        b = packages["compare"].controls(diag, cp, cm, f, hessian=False).value
        print(f"# max relative value difference to {args.compare}: {np.max(np.abs(a - b) / (1 + np.abs(b))):.1e}")
    print(f"{'kind':>10} {'vertices':>9}" + "".join(f" {label + ' ns':>11}" for label in packages))
    groups = {**kinds(cp, cm, constrained), "all": np.ones(f.size, dtype=bool)}
    for name, mask in groups.items():
        if not mask.any():
            continue
        sub = tuple(np.ascontiguousarray(x[mask]) for x in (diag, cp, cm, f))
        print(f"{name:>10} {int(mask.sum()):>9}" + "".join(f" {ns_per_vertex(e, sub, parallel):>11.0f}"
                                                           for e in packages.values()))


if __name__ == "__main__":
    main()
