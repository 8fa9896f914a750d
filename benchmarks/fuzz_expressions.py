"""Fuzz the density-expression compiler: ``python benchmarks/fuzz_expressions.py [--count N] [--seed S]``.

Generates ``--count`` hostile expressions from the grammar in ``tests/expression_grammar.py`` (shared with
``tests/test_expression_fuzz.py``), checks each in 2-D and 3-D and prints how many were accepted (and evaluated
cleanly on the sample grids), refused with an ``InputError``, or broke the contract (any other exception, a modified
input, a bad result, a multi-line message).  Exits 1 if any broke it.
"""

from __future__ import annotations

import argparse
import collections
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from expression_grammar import OUTCOMES, check_expression, hostile_expressions  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=10_000, help="number of expressions (default 10000)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--show", type=int, default=10, help="how many contract violations to print (default 10)")
    args = parser.parse_args(argv)

    start = time.perf_counter()
    texts = hostile_expressions(args.count, args.seed)
    counts = collections.Counter()
    failures = []
    for text in texts:
        for dim, outcome in check_expression(text).items():
            counts[outcome if outcome in OUTCOMES else "other"] += 1
            if outcome not in OUTCOMES:
                failures.append(f"{dim}-D {text[:100]!r}: {outcome}")
    elapsed = time.perf_counter() - start

    checks = sum(counts.values())
    print(f"{args.count} expressions (seed {args.seed}), {checks} checks (2-D and 3-D) in {elapsed:.1f} s")
    for label in (*OUTCOMES, "other"):
        print(f"  {label:<24} {counts[label]:>7}  ({100 * counts[label] / max(checks, 1):.1f} %)")
    lengths = sorted(len(t) for t in texts)
    print(f"  expression length: median {lengths[len(lengths) // 2]}, max {lengths[-1]} characters")
    for line in failures[: args.show]:
        print("  FAIL", line)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
