"""Operator assembly: the compiled kernel (mkgrid._assembly) against the path it replaces, side by side in one process.

For the first Newton matrix (identity map, ``drift=True``, hybrid drift, the
multigrid shift 1e-3) of Example 1 at 257^2 and 1025^2 vertices and of Example
4 at 41^3 and 81^3, the table gives the best of ``--repeats`` times (after a
warm-up) of

* old: ``operator_coefficients`` + ``StencilPattern.assemble`` on the previous
  pattern (int64 arrays from ``_kernels.build_pattern``) + the shift, what
  ``Problem.matrix`` did (``coef`` and ``assemble`` are its two parts);
* new: ``StencilPattern.operator`` on the compiled pattern (int32, shared);

the pattern build old (``_kernels.build_pattern``) and new
(``_assembly.structure``), the bytes per vertex of the pattern's arrays
(old: indptr, indices, gather, extra_slot, extra_src, diagonal; new: indptr,
indices, diagonal) and whether the two matrices are bitwise equal.

Run with ``python benchmarks/assembly.py`` (``--quick`` skips the two largest grids).
"""

from __future__ import annotations

import argparse
import datetime as dt
import time

import numba
import numpy as np

from mkgrid import _assembly, _kernels
from mkgrid.examples import example
from mkgrid.grid import Grid
from mkgrid.solvers.problem import Problem
from mkgrid.stencils import StencilPattern, offsets, operator_coefficients
from run import machine  # benchmarks/run.py: one description of the machine

CASES = [(1, 256), (1, 1024), (4, 40), (4, 80)]
SHIFT = 1e-3


def best(fn, repeats: int) -> float:
    """Best of ``repeats`` calls of ``fn()`` after one warm-up call."""
    fn()
    out = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out = min(out, time.perf_counter() - t)
    return out


def old_pattern(grid: Grid) -> StencilPattern:
    """The pattern as ``pattern(grid)`` built it before: one sequential compiled pass, int64 arrays."""
    indptr, indices, gather, extra_slot, extra_src, diagonal = _kernels.build_pattern(
        np.array(grid.cells, dtype=np.int64), np.array(offsets(grid.dim), dtype=np.int64))
    return StencilPattern(grid, indptr, indices, diagonal, folds=(gather, extra_slot, extra_src))


def case(number: int, n: int, repeats: int):
    ex = example(number)
    grid = Grid(n, ex.dim)
    prob = Problem(grid, ex.density.normalized())
    st = prob.evaluate(np.zeros(grid.shape))
    c, C = prob._linearisation(st)
    controls = prob._monotone_sum(st.field.controls, C)
    h = grid.spacing
    old, new = old_pattern(grid), prob.pattern

    def coef():
        return operator_coefficients(controls, h, c, scheme="hybrid")

    def old_path():
        K = old.assemble(coef())
        K.data[old.diagonal] += SHIFT
        return K

    def new_path():
        return new.operator(controls, h, c, scheme="hybrid", shift=SHIFT)

    w = coef()
    K_old, K_new = old_path(), new_path()
    bytes_old = sum(a.nbytes for a in (old.indptr, old.indices, old.gather, old.extra_slot, old.extra_src,
                                       old.diagonal)) / grid.size
    bytes_new = sum(a.nbytes for a in (new.indptr, new.indices, new.diagonal)) / grid.size
    cells, offs = grid.cells, offsets(grid.dim)
    return {
        "grid": "x".join(str(s) for s in grid.shape),
        "coef": best(coef, repeats),
        "assemble": best(lambda: old.assemble(w), repeats),
        "old": best(old_path, repeats),
        "new": best(new_path, repeats),
        "build_old": best(lambda: old_pattern(grid), repeats),
        "build_new": best(lambda: _assembly.structure(cells, offs), repeats),
        "bytes_old": bytes_old,
        "bytes_new": bytes_new,
        "equal": np.array_equal(K_old.indptr, K_new.indptr) and np.array_equal(K_old.indices, K_new.indices)
        and np.array_equal(K_old.data, K_new.data),
        "shared": np.shares_memory(K_new.indices, new.indices),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="skip 1025^2 and 81^3")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    print(f"# mkgrid operator assembly benchmark, {dt.datetime.now().isoformat(timespec='seconds')}")
    print(f"# {machine()}, numba threads {numba.get_num_threads()}")
    _kernels.warm_up()  # compile (or load from numba's cache) before anything is timed
    _assembly.warm_up()
    print(f"{'vertices':>12} {'coef':>8} {'assemble':>8} {'old':>8} {'new':>8} {'x':>5} {'build old':>9} "
          f"{'build new':>9} {'x':>5} {'B/v old':>7} {'B/v new':>7} {'equal':>5} {'shared':>6}")
    for number, n in CASES:
        if args.quick and n >= 80:
            continue
        r = case(number, n, args.repeats)
        print(f"{r['grid']:>12} {_ms(r['coef'])} {_ms(r['assemble'])} {_ms(r['old'])} {_ms(r['new'])} "
              f"{r['old'] / r['new']:>5.1f} {_ms(r['build_old'], 9)} {_ms(r['build_new'], 9)} "
              f"{r['build_old'] / r['build_new']:>5.1f} {r['bytes_old']:>7.0f} {r['bytes_new']:>7.0f} "
              f"{str(r['equal']):>5} {str(r['shared']):>6}", flush=True)
    print("# times in ms, best of", args.repeats, "after a warm-up; old = coef + assemble + shift (Problem.matrix",
          "before), new = StencilPattern.operator; B/v = bytes per vertex of the pattern's arrays;",
          "equal = the two matrices bitwise equal; shared = the new matrix shares the pattern's indices")


def _ms(t: float, width: int = 8) -> str:
    return f"{1e3 * t:>{width}.2f}"


if __name__ == "__main__":
    main()
