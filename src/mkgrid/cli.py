"""Command line: ``mkgrid solve`` and ``mkgrid reproduce``.

Exit codes: 0 success, 1 bad input (one line ``mkgrid: error: ...`` on
stderr), 2 the solver did not converge (outputs are still written) or a
command-line usage error.
"""

from __future__ import annotations

import argparse
import logging
import sys
import warnings
from contextlib import contextmanager
from pathlib import Path

from .errors import InputError

__all__ = ["main", "run", "build_parser"]

PROG = "mkgrid"


class _UsageError(Exception):
    """An argparse usage error, raised instead of exiting."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise _UsageError(message)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``mkgrid`` command.

    Returns
    -------
    argparse.ArgumentParser
    """
    from . import __version__

    common = _Parser(add_help=False)
    common.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    p = _Parser(prog=PROG, description="Adaptive grids by Monge-Kantorovich optimal transport (Gu 2017).")
    p.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = p.add_subparsers(dest="command", metavar="{solve,reproduce}", parser_class=_Parser)

    s = sub.add_parser("solve", parents=[common], help="generate a grid and write its files",
                       description="Generate the grid of a thesis example or of a density expression; "
                                   "with no arguments, Example 1 at n=80 into ./mkgrid-out.")
    s.add_argument("--example", type=int, metavar="K", help="thesis example 1-6 (default 1)")
    s.add_argument("--density", metavar="EXPR", help="density rho' as an expression in x, y (, z)")
    s.add_argument("--dim", type=int, help="2 or 3 (default: the example's dimension, else 2)")
    s.add_argument("--n", type=int, default=80, metavar="N", help="cells per side (default 80)")
    s.add_argument("--method", default="newton", metavar="NAME", help="newton (default), policy or thesis")
    s.add_argument("--tol", type=float, metavar="X", help="solver tolerance")
    s.add_argument("--maxiter", type=int, metavar="M", help="most iterations")
    s.add_argument("--out", type=Path, default=Path("mkgrid-out"), metavar="DIR",
                   help="output folder (default ./mkgrid-out)")
    s.add_argument("--no-plots", action="store_true", help="do not write the PNG pictures")
    s.add_argument("--quiet", action="store_true", help="print nothing on success")

    r = sub.add_parser("reproduce", parents=[common], help="run a thesis table (Tables 4.1-4.6)",
                       description="Solve a thesis example for several N; print thesis and our numbers "
                                   "side by side as Markdown.")
    r.add_argument("--example", type=int, required=True, metavar="K", help="thesis example 1-6")
    r.add_argument("--n-values", type=int, nargs="+", metavar="N",
                   help="cells per side (default 10 20 40 80 in 2-D, 10 20 40 in 3-D)")
    r.add_argument("--method", default="newton", metavar="NAME", help="newton (default), policy or thesis")
    r.add_argument("--markdown", type=Path, metavar="FILE", help="also write the Markdown table here")
    r.add_argument("--json", type=Path, metavar="FILE", help="also write the rows as JSON here")
    return p


@contextmanager
def _logging_to_stderr(verbose: bool):
    logger = logging.getLogger("mkgrid")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(f"{PROG}: %(levelname)s: %(message)s"))
    # without --verbose, only errors: the CLI reports non-convergence itself
    handler.setLevel(logging.INFO if verbose else logging.ERROR)
    old_level = logger.level
    if verbose:
        logger.setLevel(logging.INFO)
    logger.addHandler(handler)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.setLevel(old_level)


def _solve(args) -> int:
    from . import io, solve
    from .examples import example

    if args.example is not None and args.density is not None:
        raise InputError("--example and --density cannot be used together: give one density")
    if args.density is not None:
        density, label = args.density, f"density {args.density!r}"
        dim = args.dim if args.dim is not None else 2
    else:
        k = 1 if args.example is None else args.example
        ex = example(k)
        density, label = ex.number, f"example {ex.number} ({ex.title})"
        dim = args.dim if args.dim is not None else ex.dim
    options = {k: v for k, v in (("tol", args.tol), ("maxiter", args.maxiter)) if v is not None}
    result = solve(density, n=args.n, dim=dim, method=args.method, **options)

    out = args.out
    try:
        out.mkdir(parents=True, exist_ok=True)
        files = [io.save_npz(result, out / "grid.npz"), io.save_report(result, out / "report.json"),
                 io.save_vtk(result, out / "grid.vtk")]
        if not args.no_plots:
            from .plot import save_figures

            files += save_figures(result, out)
    except OSError as e:
        raise InputError(f"cannot write the output files in {str(out)!r}: {e.strerror or e}") from None

    d = result.diagnostics
    if not args.quiet:
        print(f"{PROG}: {label}, {result.dim}-D, n={result.n}, method {result.method}")
        print(f"  converged: {'yes' if result.converged else 'NO'} ({result.message})")
        print(f"  Error: {d.error:.3e}   d^(1/{result.dim}): {d.displacement_root:.4f}   "
              f"iterations: {result.iterations}   function evaluations: {result.function_evaluations}   "
              f"wall time: {result.timings['wall_time']:.3g} s")
        print("  files: " + ", ".join(str(f) for f in files))
    if not result.converged:
        print(f"{PROG}: warning: the solver did not converge: {result.message}", file=sys.stderr)
        return 2
    return 0


def _reproduce(args) -> int:
    from .reproduce import reproduce, to_json, to_markdown

    kwargs = {} if args.n_values is None else {"n_values": tuple(args.n_values)}
    rows = reproduce(args.example, method=args.method, **kwargs)
    md = to_markdown(rows)
    try:
        if args.markdown is not None:
            args.markdown.write_text(md)
        if args.json is not None:
            args.json.write_text(to_json(rows))
    except OSError as e:
        raise InputError(f"cannot write {e.filename!r}: {e.strerror or e}") from None
    print(md, end="")
    return 0


def main(argv=None) -> int:
    """Run the ``mkgrid`` command line.

    Parameters
    ----------
    argv : list of str, optional
        The arguments (default ``sys.argv[1:]``).  No arguments at all run
        ``mkgrid solve`` (Example 1, n=80, into ``./mkgrid-out``).

    Returns
    -------
    int
        Exit code: 0 success, 1 bad input, 2 no convergence or usage error.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv:
        argv = ["solve"]
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except _UsageError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except SystemExit as e:  # --help, --version
        return int(e.code or 0) if not isinstance(e.code, str) else 2
    if args.command is None:
        parser.print_usage(sys.stderr)
        return 2
    with _logging_to_stderr(args.verbose), warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            code = _solve(args) if args.command == "solve" else _reproduce(args)
        except InputError as e:
            print(f"{PROG}: error: {' '.join(str(e).split())}", file=sys.stderr)
            return 1
    for w in caught:
        print(f"{PROG}: warning: {' '.join(str(w.message).split())}", file=sys.stderr)
    return code


def run() -> None:
    """Console-script entry point: exit with :func:`main`'s code."""
    sys.exit(main())
