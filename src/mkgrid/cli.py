"""Command line: ``mkgrid solve``, ``mkgrid move`` and ``mkgrid reproduce``.

Exit codes
----------
===  ==========================================================================
0    success: the solve converged (status ``converged``)
1    bad input, one line ``mkgrid: error: ...`` on stderr: a bad density,
     example, ``n`` or option, a grid too large for the memory
     (:func:`mkgrid.resources.check_memory`), an unusable ``--out``, or output
     files that could not be written (a full disk)
2    a command-line usage error
3    a refused output: ``mkgrid move`` would invert elements (nothing is
     written; ``--allow-inverted`` writes it anyway)
4    ``max_iterations``: the iteration limit was reached
5    ``stagnated``: the residual stopped decreasing
6    ``diverged``: the residual grew without bound or became NaN
7    ``linear_solver_failed``: a linear solve failed
8    ``line_search_failed``: no step decreased the residual
9    ``tangled``: converged, but some cell is inverted
10   ``left_box``: converged, but some vertex lies outside the box
130  interrupted by SIGINT (Ctrl-C)
143  terminated by SIGTERM
===  ==========================================================================

Codes 4-10 are :data:`mkgrid.EXIT_CODES`: the outputs are still written and
one stderr line gives the status and the solver's message.  Bad input and a
solve interrupted before it returns leave the output folder as it was; a
write that fails (1) or is interrupted (130, 143) leaves no temporary file, no
``report.json``, none of mkgrid's files (:func:`mkgrid.io.write_outputs`) and
none of the run's ``--mesh`` files.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys
import tempfile
import threading
import time
import warnings
from contextlib import contextmanager
from pathlib import Path

from .errors import InputError, RefusedOutputError

__all__ = ["main", "run", "build_parser"]

PROG = "mkgrid"

#: options whose value may start with "-": an expression (``--density -x+2``) or a box (``--box -1,1,0,1``)
_EXPRESSION_OPTIONS = ("--density", "--of", "--box")

#: --mesh cell types
MESH_CELLS = ("quad", "triangle", "hexahedron", "tetra")


def _cells_arg(text: str):
    """``--n``: one count (``80``) or one per axis (``256,64``)."""
    parts = [p.strip() for p in text.split(",")]
    try:
        values = [int(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--n must be N or NX,NY[,NZ] (whole numbers), got {text!r}") from None
    if len(values) == 1:
        return values[0]
    if len(values) not in (2, 3):
        raise argparse.ArgumentTypeError(f"--n must give 1, 2 or 3 cell counts, got {len(values)} in {text!r}")
    return tuple(values)


def _folder_arg(text: str) -> Path:
    """``--out``: a folder's name (an empty one would write into the current folder unasked)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("--out must name a folder, got an empty string")
    return Path(text)


def _box_arg(text: str):
    """``--box X0,X1,Y0,Y1[,Z0,Z1]``."""
    try:
        values = [float(p) for p in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--box must be X0,X1,Y0,Y1[,Z0,Z1] (numbers), got {text!r}") from None
    if len(values) not in (4, 6):
        raise argparse.ArgumentTypeError(f"--box must give 4 or 6 numbers (low,high per axis), got {len(values)} "
                                         f"in {text!r}")
    return tuple(zip(values[0::2], values[1::2]))

_SIGNALS = ("SIGINT", "SIGTERM")


class _Interrupted(BaseException):
    """Raised by the CLI's signal handlers; a BaseException so that no ``except Exception`` swallows it."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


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
    sub = p.add_subparsers(dest="command", metavar="{solve,move,reproduce}", parser_class=_Parser)

    s = sub.add_parser("solve", parents=[common], help="generate a grid and write its files",
                       description="Generate the grid of a thesis example or of a density expression; "
                                   "with no arguments, Example 1 at n=80 into ./mkgrid-out.")
    s.add_argument("--example", type=int, metavar="K", help="thesis example 1-6 (default 1)")
    s.add_argument("--density", metavar="EXPR", help="density rho' as an expression in x, y (, z)")
    s.add_argument("--density-file", type=Path, metavar="FILE", help="density samples: .npy, .npz, .png, .jpg, "
                   ".tif (images: grey level, top-left pixel at the box's top-left corner)")
    s.add_argument("--key", metavar="NAME", help="with --density-file or --of: the array of an .npz file")
    s.add_argument("--floor", type=float, metavar="F", help="with --density-file: the smallest density value")
    s.add_argument("--smooth", type=float, metavar="S", help="Gaussian smoothing of sampled data, in sample cells")
    s.add_argument("--monitor", metavar="NAME", help="build the density as a monitor of --of: arc-length, "
                   "gradient or curvature")
    s.add_argument("--of", metavar="EXPR|FILE", help="with --monitor: the field f, an expression or a samples file")
    s.add_argument("--alpha", type=float, metavar="A", help="with --monitor: the weight alpha (default automatic)")
    s.add_argument("--dim", type=int, help="2 or 3 (default: the example's, the box's, --n's where it gives one "
                   "count per axis, or the data's dimension, else 2)")
    s.add_argument("--n", type=_cells_arg, default=80, metavar="N|NX,NY[,NZ]",
                   help="cells: N along the box's shortest side (square cells), or one count per axis (default 80)")
    s.add_argument("--box", type=_box_arg, metavar="X0,X1,Y0,Y1[,Z0,Z1]", help="the physical box (default the unit "
                   "square or cube, or the data's box)")
    s.add_argument("--mesh", type=Path, action="append", default=[], metavar="PATH",
                   help="also write the grid as a mesh file (.vtu, .vtk, .xdmf, .msh); repeatable")
    s.add_argument("--mesh-cells", choices=MESH_CELLS, metavar="TYPE",
                   help="cells of --mesh: quad (2-D default), triangle, hexahedron (3-D default) or tetra")
    s.add_argument("--method", default="newton", metavar="NAME", help="newton (default), policy or thesis")
    s.add_argument("--tol", type=float, metavar="X", help="solver tolerance")
    s.add_argument("--maxiter", type=int, metavar="M", help="most iterations")
    s.add_argument("--backend", default="serial", metavar="NAME",
                   help="serial (default) or petsc: the distributed solve, run under mpiexec -n P (rank 0 prints and "
                        "writes; needs pip install 'mkgrid[mpi]')")
    s.add_argument("--stopping", metavar="NAME", help="with --method thesis: tight (default) or thesis (the "
                   "norm and tolerance closest to the thesis's tables; docs/method.md)")
    s.add_argument("--out", type=_folder_arg, default=Path("mkgrid-out"), metavar="DIR",
                   help="output folder (default ./mkgrid-out)")
    s.add_argument("--no-plots", action="store_true", help="do not write the PNG pictures")
    s.add_argument("--quiet", action="store_true", help="print nothing on success")

    m = sub.add_parser("move", parents=[common], help="move the points of a mesh file through the map",
                       description="Solve for the map of a density on the mesh's box and move every point of the "
                                   "mesh through it (triangles, quads, tetrahedra, hexahedra; connectivity and "
                                   "data kept, points on a side stay on it).")
    m.add_argument("mesh", type=Path, metavar="MESH", help="the mesh file (.vtu, .vtk, .xdmf, .msh)")
    m.add_argument("--density", metavar="EXPR", help="density rho' as an expression in x, y (, z)")
    m.add_argument("--density-file", type=Path, metavar="FILE", help="density samples (.npy, .npz, images)")
    m.add_argument("--key", metavar="NAME", help="with --density-file: the array of an .npz file")
    m.add_argument("--floor", type=float, metavar="F", help="with --density-file: the smallest density value")
    m.add_argument("--smooth", type=float, metavar="S", help="with --density-file: Gaussian smoothing, sample cells")
    m.add_argument("--out", type=Path, required=True, metavar="OUT", help="the moved mesh file (format from suffix)")
    m.add_argument("--n", type=_cells_arg, metavar="N|NX,NY[,NZ]", help="cells of the computational grid "
                   "(default: from the mesh's number of points)")
    m.add_argument("--box", type=_box_arg, metavar="X0,X1,Y0,Y1[,Z0,Z1]",
                   help="the box (default: the mesh's bounding box)")
    m.add_argument("--allow-inverted", action="store_true", help="write the moved mesh even with inverted elements")
    m.add_argument("--report", type=Path, metavar="FILE", help="also write the quality report as JSON")
    m.add_argument("--quiet", action="store_true", help="print nothing on success")

    r = sub.add_parser("reproduce", parents=[common], help="run a thesis table (Tables 4.1-4.6)",
                       description="Solve a thesis example for several N; print thesis and our numbers "
                                   "side by side as Markdown.")
    r.add_argument("--example", type=int, required=True, metavar="K", help="thesis example 1-6")
    r.add_argument("--n-values", type=int, nargs="+", metavar="N",
                   help="cells per side (default 10 20 40 80 in 2-D, 10 20 40 in 3-D)")
    r.add_argument("--method", default="newton", metavar="NAME", help="newton (default), policy or thesis")
    r.add_argument("--stopping", metavar="NAME", help="with --method thesis: tight (default) or thesis")
    r.add_argument("--markdown", type=Path, metavar="FILE", help="also write the Markdown table here "
                   "(and the convergence histories beside it, FILE's name + -history.png)")
    r.add_argument("--json", type=Path, metavar="FILE", help="also write the rows as JSON here (and, without "
                   "--markdown, the convergence histories beside it, FILE's name + -history.png)")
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


def _field_of(text: str, args):
    """``--of``: a samples file where the text names an existing file, else an expression."""
    from .sources import ARRAY_SUFFIXES, IMAGE_SUFFIXES, load_array_file

    path = Path(text)
    if path.suffix and path.is_file():
        return load_array_file(path, key=args.key)
    if path.suffix.lower() in ARRAY_SUFFIXES + IMAGE_SUFFIXES:
        # a data file's name that names no file: a typo, not an expression (else: "attribute 'nope.npy'")
        what = "is a folder" if path.is_dir() else "does not exist"
        raise InputError(f"--of {text!r} {what}: give an existing {'/'.join(ARRAY_SUFFIXES + IMAGE_SUFFIXES)} file "
                         f"or an expression of x, y (z)")
    return text


def _density_of(args) -> tuple[object, str, int | None]:
    """The density, its label and the dimension (``None``: from the box or data) that ``mkgrid solve`` names."""
    from .examples import example

    given = [name for name, value in (("--example", args.example), ("--density", args.density),
                                      ("--density-file", args.density_file), ("--monitor", args.monitor))
             if value is not None]
    if len(given) > 1:
        raise InputError(f"{' and '.join(given)} cannot be used together: give one density")
    if args.of is not None and args.monitor is None:
        raise InputError("--of needs --monitor NAME (arc-length, gradient or curvature)")
    if args.alpha is not None and args.monitor is None:
        raise InputError("--alpha needs --monitor NAME")
    if args.monitor is None:
        for name, value in (("--floor", args.floor), ("--key", args.key), ("--smooth", args.smooth)):
            if value is not None and args.density_file is None:
                raise InputError(f"{name} needs --density-file FILE (or --monitor)")
    if args.density is not None:
        return args.density, f"density {args.density!r}", args.dim
    if args.density_file is not None:
        from .sources import load_density_file

        options = {k: v for k, v in (("key", args.key), ("floor", args.floor), ("smooth", args.smooth))
                   if v is not None}
        dens = load_density_file(args.density_file, box=args.box, **options)
        return dens, f"density file {str(args.density_file)!r}", args.dim
    if args.monitor is not None:
        from .monitors import MONITORS

        if args.monitor not in MONITORS:
            raise InputError(f"--monitor {args.monitor!r} is not a monitor: choose one of {', '.join(MONITORS)}")
        if args.of is None:
            raise InputError(f"--monitor {args.monitor} needs --of EXPR|FILE, the field it monitors")
        options = {k: v for k, v in (("alpha", args.alpha), ("smooth", args.smooth)) if v is not None}
        dens = MONITORS[args.monitor](_field_of(args.of, args), box=args.box, dim=args.dim, **options)
        return dens, f"{args.monitor} monitor of {args.of!r}", args.dim
    ex = example(1 if args.example is None else args.example)
    return ex.number, f"example {ex.number} ({ex.title})", args.dim if args.dim is not None else ex.dim


def _probe_writable(folder: Path) -> None:
    """Create and remove a temporary file in ``folder``; raises OSError if it cannot be written."""
    fd, name = tempfile.mkstemp(dir=folder, prefix=".mkgrid-probe-", suffix=".tmp")
    os.close(fd)
    os.unlink(name)


def _remove_created(folders: list[Path]) -> None:
    """Remove the folders :func:`_prepare_out` created (deepest first), as long as they are empty."""
    for folder in folders:
        try:
            folder.rmdir()
        except OSError:
            return


def _prepare_out(out: Path) -> list[Path]:
    """Check ``--out`` before any solve work: create it if missing and test-write a file in it.

    Returns
    -------
    list of Path
        The folders created, deepest first (removed again if the solve fails).
    """
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {str(out)!r} is a file, not a folder: name a folder for the output files")
    created = [p for p in (out, *out.parents) if not p.exists()]
    try:
        out.mkdir(parents=True, exist_ok=True)
        _probe_writable(out)
    except OSError as e:
        _remove_created(created)
        raise InputError(f"--out {str(out)!r} is not a writable folder: {e.strerror or e}") from None
    return created


def _write(result, out: Path, plots: bool) -> list:
    """:func:`mkgrid.io.write_outputs`, with OSError (a full disk) turned into a one-line InputError."""
    from . import io

    try:
        return io.write_outputs(result, out, plots=plots)
    except OSError as e:
        raise InputError(f"cannot write the output files in {str(out)!r}: {e.strerror or e}") from None


def _write_all(result, args) -> list:
    """The output folder (:func:`_write`), then every ``--mesh`` file, each written whole
    (:func:`mkgrid.meshes.save_mesh`).  If a mesh cannot be written (or the run is interrupted), the meshes this
    run wrote and the output folder's files of mkgrid's names are removed before the error propagates: no
    ``report.json`` is left that describes a run whose files are missing."""
    from . import io

    files = _write(result, args.out, plots=not args.no_plots)
    written = []
    try:
        for path in args.mesh:
            try:
                written.append(result.save_mesh(path, cells=args.mesh_cells))
            except OSError as e:
                raise InputError(f"cannot write --mesh {str(path)!r}: {e.strerror or e}") from None
    except BaseException:
        for path in written:
            with contextlib.suppress(OSError):
                Path(path).unlink(missing_ok=True)
        io.remove_outputs(args.out)
        raise
    return files + written


def _check_mesh_paths(paths: list[Path], out: Path | None = None) -> None:
    """Refuse unknown mesh suffixes, missing folders and a path of the run's own output files before any solve
    work."""
    from .io import OUTPUT_FILES
    from .meshes import check_mesh_path

    own = {(Path(out) / name).resolve() for name in OUTPUT_FILES} if out is not None else set()
    for path in paths:
        check_mesh_path(path)
        if Path(path).resolve() in own:
            raise InputError(f"--mesh {str(path)!r} is the run's own {Path(path).name} in --out; choose another "
                             f"name")


def _print_summary(result, label: str, files: list) -> None:
    d = result.diagnostics
    grid = result.grid
    cells = "x".join(str(c) for c in grid.cells)
    where = "" if grid.is_unit else " on " + " x ".join(f"[{lo:g}, {hi:g}]" for lo, hi in grid.box)
    print(f"{PROG}: {label}, {result.dim}-D, cells {cells}{where}, method {result.method}")
    print(f"  converged: {'yes' if result.converged else 'NO'} ({result.message})")
    print(f"  Error: {d.error:.3e}   d^(1/{result.dim}): {d.displacement_root:.4f}   "
          f"iterations: {result.iterations}   function evaluations: {result.function_evaluations}   "
          f"wall time: {result.timings['wall_time']:.3g} s")
    if result.estimated_error is not None:
        print(f"  estimated vertex error: {result.estimated_error:.2e} "
              f"({result.estimate.in_cells(grid.spacing):.2g} of a cell)   smallest corner Jacobian: "
              f"{d.min_corner_jacobian:.3g}   tangled cells: {d.tangled_cells}")
    if result.quality is not None:
        q = result.quality
        print(f"  cell angles: {q.min_angle:.1f} to {q.max_angle:.1f} degrees   largest aspect ratio: "
              f"{q.max_aspect_ratio:.3g}   largest skewness: {q.max_skewness:.3g}")
    print("  files: " + ", ".join(str(f) for f in files))


def _solve(args) -> int:
    from . import solve
    from .distributed import check_backend

    if args.mesh_cells is not None and not args.mesh:
        raise InputError(f"--mesh-cells {args.mesh_cells} applies to --mesh files: give --mesh PATH")
    if check_backend(args.backend) == "petsc":  # a bad value: one line, exit 1
        return _solve_distributed(args)
    density, label, dim = _density_of(args)
    options = {k: v for k, v in (("tol", args.tol), ("maxiter", args.maxiter), ("stopping", args.stopping))
               if v is not None}
    created = _prepare_out(args.out)
    try:
        if args.mesh:  # after --out exists: a mesh may go into it
            _check_mesh_paths(args.mesh, args.out)
        result = solve(density, n=args.n, dim=dim, box=args.box, method=args.method, **options)
        _check_signals()
        files = _write_all(result, args)
    except BaseException:
        _remove_created(created)  # those still empty
        raise
    if not args.quiet:
        _print_summary(result, label, files)
    if not result.converged:
        print(f"{PROG}: warning: not converged, status {result.status} (exit {result.exit_code}): "
              f"{' '.join(str(result.message).split())}", file=sys.stderr)
    return result.exit_code


def _solve_distributed(args) -> int:
    """``mkgrid solve --backend petsc`` on every rank: rank 0 checks ``--out``, prints and writes; every rank
    returns the same exit code (the verdicts of rank 0's checks and writes are broadcast, so that no rank waits
    in a collective another has left).  Errors print once, on rank 0."""
    from . import solve
    from .distributed import require_mpi

    require_mpi()
    from .distributed.petsc import comm_world

    comm = comm_world()
    root = comm.rank == 0
    try:  # the same on every rank: a bad density or option fails everywhere at once
        density, label, dim = _density_of(args)
    except InputError:
        if root:
            raise
        return 1
    options = {k: v for k, v in (("tol", args.tol), ("maxiter", args.maxiter), ("stopping", args.stopping))
               if v is not None}
    created, error = [], None
    if root:
        try:
            created = _prepare_out(args.out)
            if args.mesh:
                _check_mesh_paths(args.mesh, args.out)
        except InputError as e:
            error = str(e)
    error = comm.bcast(error, root=0)
    if error is not None:
        if root:
            raise InputError(error)
        return 1
    try:
        result = solve(density, n=args.n, dim=dim, box=args.box, method=args.method, backend="petsc", **options)
    except BaseException as e:
        if root:
            _remove_created(created)
            raise
        if isinstance(e, InputError):
            return 1
        raise
    code, error, files = None, None, []
    if root:
        try:
            _check_signals()
            files = _write_all(result, args)
            code = result.exit_code
        except InputError as e:
            _remove_created(created)
            error, code = str(e), 1
    code = comm.bcast(code, root=0)
    if not root:
        return code
    if error is not None:
        raise InputError(error)
    if not args.quiet:
        _print_summary(result, f"{label}, {comm.size} rank{'s' if comm.size > 1 else ''}", files)
    if not result.converged:
        print(f"{PROG}: warning: not converged, status {result.status} (exit {result.exit_code}): "
              f"{' '.join(str(result.message).split())}", file=sys.stderr)
    return code


def _move_density(args):
    if (args.density is None) == (args.density_file is None):
        raise InputError("mkgrid move needs one density: --density EXPR or --density-file FILE")
    for name, value in (("--floor", args.floor), ("--key", args.key), ("--smooth", args.smooth)):
        if value is not None and args.density_file is None:
            raise InputError(f"{name} needs --density-file FILE")
    if args.density is not None:
        return args.density, f"density {args.density!r}"
    from .sources import load_density_file

    options = {k: v for k, v in (("key", args.key), ("floor", args.floor), ("smooth", args.smooth)) if v is not None}
    return load_density_file(args.density_file, box=args.box, **options), f"density file {str(args.density_file)!r}"


def _move(args) -> int:
    import json

    from .io import json_safe
    from .meshes import check_mesh_path
    from .move import move_mesh

    density, label = _move_density(args)
    check_mesh_path(args.out, name="--out")
    if args.report is not None:
        _check_output_file(args.report, "--report")
    moved = move_mesh(args.mesh, density, n=args.n, box=args.box, allow_inverted=args.allow_inverted)
    _check_signals()
    g = moved.grid_result
    if moved.refused:
        raise RefusedOutputError(f"moving {str(args.mesh)!r} inverts {moved.inverted} of {moved.after.cells} "
                                 f"elements (smallest angle after {moved.after.min_angle:.3g} degrees); nothing "
                                 f"written: use a smoother density or --allow-inverted")
    moved.save(args.out)
    if args.report is not None:
        try:
            _write_text(args.report, json.dumps(json_safe(moved.report()), indent=2) + "\n", "--report")
        except BaseException:
            with contextlib.suppress(OSError):  # no moved mesh without its report
                args.out.unlink(missing_ok=True)
            raise
    if not args.quiet:
        b, a = moved.before, moved.after
        print(f"{PROG}: moved {str(args.mesh)!r} ({len(moved.mesh.points)} points, {a.cells} elements) by the map "
              f"of {label} on cells {'x'.join(str(c) for c in g.cells)}: {g.status}")
        print(f"  smallest angle: {b.min_angle:.3g} -> {a.min_angle:.3g} degrees   inverted: {moved.inverted}   "
              f"spread of rho'*volume: {b.spread:.3g} -> {a.spread:.3g}")
        print(f"  wrote {args.out}" + (f", {args.report}" if args.report is not None else ""))
    if not g.converged:
        print(f"{PROG}: warning: the map did not converge, status {g.status} (exit {g.exit_code}): "
              f"{' '.join(str(g.message).split())}", file=sys.stderr)
    return g.exit_code


def _check_output_file(path: Path, name: str) -> None:
    """Refuse an output file ``path`` (option ``name``) whose folder is missing or that is a folder, before any
    work."""
    if not path.parent.is_dir():
        raise InputError(f"{name} {str(path)!r}: the folder {str(path.parent)!r} does not exist")
    if path.is_dir():
        raise InputError(f"{name} {str(path)!r} is a folder: give a file name")


def _write_text(path: Path, text: str, name: str) -> None:
    """``text`` written whole to ``path``; a failure (a full disk) is a one-line error naming option ``name``."""
    from .io import atomic_path

    try:
        with atomic_path(path) as tmp:
            tmp.write_text(text)
    except OSError as e:
        raise InputError(f"cannot write {name} {str(path)!r}: {e.strerror or e}") from None


def _reproduce(args) -> int:
    from .reproduce import reproduce, save_history_figure, to_json, to_markdown

    kwargs = {} if args.n_values is None else {"n_values": tuple(args.n_values)}
    if args.stopping is not None:
        kwargs["stopping"] = args.stopping
    # the files' folders and names checked before the solves (minutes for the 3-D tables), not after
    paths = {name: Path(p) for name, p in (("--markdown", args.markdown), ("--json", args.json)) if p is not None}
    for name, path in paths.items():
        _check_output_file(path, name)
    if len(paths) == 2 and paths["--markdown"].resolve() == paths["--json"].resolve():
        raise InputError(f"--markdown and --json name the same file {str(args.json)!r}: give two names")
    histories = {}
    rows = reproduce(args.example, method=args.method, histories=histories, **kwargs)
    md = to_markdown(rows)
    if args.markdown is not None:
        _write_text(args.markdown, md, "--markdown")
    if args.json is not None:
        _write_text(args.json, to_json(rows), "--json")
    table = args.markdown if args.markdown is not None else args.json
    if table is not None:  # the convergence histories (as Figs 4.4-4.5) beside the table
        figure = table.with_name(table.stem + "-history.png")
        try:
            save_history_figure(args.example, histories, figure, method=args.method, stopping=args.stopping)
        except OSError as e:
            raise InputError(f"cannot write {str(figure)!r}: {e.strerror or e}") from None
    print(md, end="")
    return 0


def _join_expression_values(argv: list[str], option_strings) -> list[str]:
    """Rewrite ``--density VALUE`` as ``--density=VALUE`` when VALUE starts with "-" (``-x+2``; also ``--of`` and
    ``--box -1,1,0,1``).

    argparse would read such a value as an option; a value that is one of the
    parser's options (``--density --n 8``) is left alone for argparse to report.
    """
    out, i = [], 0
    while i < len(argv):
        token = argv[i]
        if token == "--":
            return out + argv[i:]
        nxt = argv[i + 1] if i + 1 < len(argv) else None
        if (token in _EXPRESSION_OPTIONS and nxt is not None and nxt.startswith("-")
                and nxt.split("=", 1)[0] not in option_strings):
            out.append(f"{token}={nxt}")
            i += 2
            continue
        out.append(token)
        i += 1
    return out


def _option_strings(parser: argparse.ArgumentParser) -> set[str]:
    """Every option string of ``parser`` and of its subcommands."""
    found = set()
    for action in parser._actions:
        found.update(action.option_strings)
        choices = getattr(action, "choices", None)
        for sub in (choices.values() if isinstance(choices, dict) else ()):
            if isinstance(sub, argparse.ArgumentParser):
                found |= _option_strings(sub)
    return found


def _parse(argv: list[str]):
    """Parse ``argv``: the namespace, or the exit code of a usage error, ``--help`` or ``--version``."""
    parser = build_parser()
    try:
        args = parser.parse_args(_join_expression_values(argv, _option_strings(parser)))
    except _UsageError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except SystemExit as e:  # --help, --version
        return int(e.code or 0) if not isinstance(e.code, str) else 2
    if args.command is None:
        parser.print_usage(sys.stderr)
        return 2
    return args


class _SignalGuard:
    """SIGINT and SIGTERM handlers that raise :class:`_Interrupted`, and the checks for one that got lost.

    The first signal raises; a repeat within :attr:`REARM_S` seconds is
    ignored, so that the cleanup the first one set off (removing temporary
    files, milliseconds) is not itself interrupted.  Python discards an
    exception raised where it cannot propagate (a ctypes callback, a
    ``__del__``: reported to :func:`sys.unraisablehook`, which
    :meth:`unraisable` silences) and Numba's compiled code can swallow one
    silently (a handler run inside its unpickling callback).  So a repeat
    after :attr:`REARM_S`, or after an unraisable report, raises again, and
    :meth:`check`, called when the solve returns and before any file is
    written, raises an interrupt that never reached :func:`main`: late
    rather than never.
    """

    REARM_S = 1.0

    def __init__(self):
        self.signum = None  # the signal raised, once one came
        self.raised_at = 0.0
        self.lost = False

    def handler(self, signum, frame):
        now = time.monotonic()
        if self.signum is None or self.lost or now - self.raised_at > self.REARM_S:
            self.signum, self.raised_at, self.lost = signum, now, False
            raise _Interrupted(signum)

    def unraisable(self, hookargs, previous=None):
        if isinstance(hookargs.exc_value, _Interrupted):
            self.lost = True
            return
        (previous or sys.__unraisablehook__)(hookargs)

    def check(self) -> None:
        if self.signum is not None:
            raise _Interrupted(self.signum)


_GUARD: _SignalGuard | None = None


def _check_signals() -> None:
    """Raise :class:`_Interrupted` for a signal whose exception was lost (:class:`_SignalGuard`)."""
    if _GUARD is not None:
        _GUARD.check()


@contextmanager
def _signals_raise():
    """While active, SIGINT and SIGTERM raise :class:`_Interrupted` (:class:`_SignalGuard`).

    The previous handlers and :func:`sys.unraisablehook` are restored
    afterwards.  A signal that is ignored (``nohup``, a background job of a
    script) stays ignored, and outside the main thread (where Python allows no
    handlers) nothing is installed.
    """
    global _GUARD
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    guard, hook = _SignalGuard(), sys.unraisablehook
    signums = [getattr(signal, name) for name in _SIGNALS
               if hasattr(signal, name) and signal.getsignal(getattr(signal, name)) is not signal.SIG_IGN]
    previous = {s: signal.signal(s, guard.handler) for s in signums}
    sys.unraisablehook = lambda args: guard.unraisable(args, hook)
    _GUARD = guard
    try:
        yield
    finally:
        _GUARD = None
        for s, h in previous.items():
            signal.signal(s, h)
        sys.unraisablehook = hook


def _run_command(args) -> int:
    """Run the parsed command with logging to stderr; bad input becomes one ``mkgrid: error:`` line and 1."""
    with _logging_to_stderr(args.verbose), warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            code = {"solve": _solve, "move": _move, "reproduce": _reproduce}[args.command](args)
        except InputError as e:
            print(f"{PROG}: error: {' '.join(str(e).split())}", file=sys.stderr)
            return 1
        except RefusedOutputError as e:
            print(f"{PROG}: refused: {' '.join(str(e).split())}", file=sys.stderr)
            return 3
    for w in caught:
        print(f"{PROG}: warning: {' '.join(str(w.message).split())}", file=sys.stderr)
    return code


def _interrupting_signal(exc: BaseException) -> int | None:
    """The signal behind ``exc``: :class:`_Interrupted` or ``KeyboardInterrupt``, itself or as its cause/context.

    Compiled code can wrap the exception a signal handler raised (Numba's
    dispatcher: ``SystemError: ... returned a result with an exception set``).
    """
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, _Interrupted):
            return exc.signum
        if isinstance(exc, KeyboardInterrupt):
            return int(signal.SIGINT)
        exc = exc.__cause__ or exc.__context__
    return None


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
        The exit code (the table in this module's docstring): 0 success,
        1 bad input, 2 a usage error, 4-10 a solve that did not converge
        (``result.exit_code``), 130/143 SIGINT/SIGTERM.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        with _signals_raise():
            args = _parse(argv or ["solve"])
            return args if isinstance(args, int) else _run_command(args)
    except BaseException as e:
        signum = _interrupting_signal(e)
        if signum is None:
            raise
        print(f"{PROG}: interrupted by {signal.Signals(signum).name}", file=sys.stderr)
        return 128 + signum


def run() -> None:
    """Console-script entry point: exit with :func:`main`'s code."""
    sys.exit(main())
