"""Writing and reading grid results: NumPy archives, JSON reports, VTK files.

Array conventions follow :mod:`mkgrid.grid` (``indexing="ij"``).  The VTK
writer converts to VTK's point order (x fastest) itself.

Every file is written under a temporary name in its folder and renamed into
place (:func:`os.replace`), so that no reader sees half a file.
:func:`write_outputs` writes a whole output folder: the data files, the
pictures, and ``report.json`` last, all with one run id.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import tempfile
import uuid
from contextlib import contextmanager, suppress
from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = ["save_npz", "load_npz", "save_report", "json_safe", "save_vtk", "vtk_order", "write_outputs",
           "remove_outputs", "atomic_path", "new_run_id", "DATA_FILES", "PICTURES", "REPORT", "OUTPUT_FILES",
           "TEMP_SUFFIX"]

log = logging.getLogger(__name__)

#: the data files of an output folder (:func:`write_outputs`)
DATA_FILES = ("grid.npz", "grid.vtk")
#: every picture :func:`mkgrid.plot.save_figures` may write (2-D: density, grid, history; 3-D: slices for grid)
PICTURES = ("density.png", "grid.png", "slices.png", "history.png")
#: the summary, written last: its presence means the folder's files are complete and of one run
REPORT = "report.json"
#: every name mkgrid writes into an output folder; nothing else there is ever removed
OUTPUT_FILES = DATA_FILES + PICTURES + (REPORT,)
#: how the temporary files and folders of an unfinished write end (they start with a dot)
TEMP_SUFFIX = ".tmp"


def new_run_id() -> str:
    """A fresh run id: 32 hexadecimal digits (:func:`uuid.uuid4`)."""
    return uuid.uuid4().hex


@contextmanager
def atomic_path(path):
    """Write a file under a temporary name next to ``path``, then rename it onto ``path``.

    Parameters
    ----------
    path : str or path-like
        The file to create or replace.

    Yields
    ------
    Path
        The temporary file to write (``.NAME.XXXXXXXXXXXX.tmp`` in the same
        folder, not yet created).  When the block ends normally it replaces
        ``path`` with :func:`os.replace`; when anything is raised (a full disk,
        an interrupt) it is removed and ``path`` is left as it was.
    """
    path = Path(path)
    # named before any work, as save_mesh names them (else: FileNotFoundError on the temporary name)
    if path.is_dir():
        raise InputError(f"cannot write {str(path)!r}: it is a folder, not a file")
    if not path.parent.is_dir():
        raise InputError(f"cannot write {str(path)!r}: the folder {str(path.parent)!r} does not exist")
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:12]}{TEMP_SUFFIX}")
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        if e.filename is not None and Path(e.filename) == tmp and e.errno is not None:
            # the user's file named, not the temporary one (a full disk, no permission)
            raise type(e)(e.errno, e.strerror, str(path)) from e
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def save_npz(result, path, *, run_id: str | None = None) -> Path:
    """Write the grid arrays of ``result`` to a compressed ``.npz`` archive.

    Parameters
    ----------
    result : GridResult
        A solve's result.
    path : str or path-like
        The file to write (``.npz`` is appended if it is missing).
    run_id : str, optional
        Stored as the array ``run_id`` (the same id as ``report.json``'s, to
        tell that the two belong together).

    Returns
    -------
    Path
        The file written.

    Notes
    -----
    The archive holds ``vertices`` (``(NX+1, NY+1[, NZ+1], d)``, physical
    coordinates), ``potential`` (``(NX+1, NY+1[, NZ+1])``), ``jacobian`` and
    ``target_jacobian`` (``(NX, NY[, NZ])``, per cell) and ``controls``
    (vertex shape ``+ (d, d)``), all in ``indexing="ij"``, the ``box``
    (``(d, 2)``: low and high per axis) and ``cells`` (``(d,)``), and
    ``run_id`` (a 0-d string array) when given.
    """
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    arrays = {name: np.asarray(getattr(result, name))
              for name in ("vertices", "potential", "jacobian", "target_jacobian", "controls")}
    arrays["box"] = np.array(result.grid.box, dtype=float)
    arrays["cells"] = np.array(result.grid.cells, dtype=np.int64)
    if run_id is not None:
        arrays["run_id"] = np.array(str(run_id))
    with atomic_path(path) as tmp, tmp.open("xb") as f:
        np.savez_compressed(f, **arrays)
    log.info("wrote %s", path)
    return path


def load_npz(path) -> dict:
    """Read an archive written by :func:`save_npz`.

    Parameters
    ----------
    path : str or path-like
        The ``.npz`` file.

    Returns
    -------
    dict of str to ndarray
        The stored arrays by name; ``run_id``, where stored, as a ``str``.
    """
    with np.load(Path(path)) as data:
        arrays = {k: data[k] for k in data.files}
    if "run_id" in arrays:
        arrays["run_id"] = str(arrays["run_id"])
    return arrays


def json_safe(obj):
    """Convert ``obj`` to plain JSON types: NumPy scalars and arrays to Python, NaN/inf to ``None``.

    Parameters
    ----------
    obj : object
        Nested dicts, lists, tuples, numbers, strings, NumPy values.

    Returns
    -------
    object
        The same structure with only ``dict``, ``list``, ``str``, ``int``,
        ``float`` (finite), ``bool`` and ``None``.
    """
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if obj is None or isinstance(obj, str):
        return obj
    return str(obj)


def save_report(result, path, *, run_id: str | None = None) -> Path:
    """Write ``result.report()`` as JSON (indent 2; NaN and infinities become ``null``).

    Parameters
    ----------
    result : GridResult
        A solve's result.
    path : str or path-like
        The file to write, conventionally ``report.json``.
    run_id : str, optional
        Added as ``"run_id"`` (the id of the ``grid.npz`` it describes).

    Returns
    -------
    Path
        The file written.
    """
    path = Path(path)
    report = result.report()
    if run_id is not None:
        report["run_id"] = str(run_id)
    text = json.dumps(json_safe(report), indent=2, allow_nan=False) + "\n"
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    log.info("wrote %s", path)
    return path


def vtk_order(field: np.ndarray, vector: bool = False) -> np.ndarray:
    """Flatten an ``indexing="ij"`` field into VTK order (first axis fastest).

    Parameters
    ----------
    field : ndarray
        Scalar field shaped ``(m,)*d``, or, with ``vector=True``, a vector
        field shaped ``(m,)*d + (c,)``.
    vector : bool
        Whether the last axis holds components.

    Returns
    -------
    ndarray
        Shape ``(m**d,)`` or ``(m**d, c)``.
    """
    field = np.asarray(field)
    if not vector:
        return field.T.ravel()
    d = field.ndim - 1
    return field.transpose(tuple(range(d - 1, -1, -1)) + (d,)).reshape(-1, field.shape[-1])


def _write_values(f, values: np.ndarray, binary: bool, per_line: int = 6) -> None:
    values = np.asarray(values, dtype=float).ravel()
    if binary:
        # legacy VTK binary data are big-endian
        f.write(values.astype(">f8").tobytes())
        f.write(b"\n")
        return
    for s in range(0, values.size, per_line):
        f.write((" ".join(f"{v:.17g}" for v in values[s:s + per_line]) + "\n").encode("ascii"))


def save_vtk(result, path, *, binary: bool = True) -> Path:
    """Write the deformed grid as a legacy VTK ``STRUCTURED_GRID`` file.

    Parameters
    ----------
    result : GridResult
        A solve's result.
    path : str or path-like
        The ``.vtk`` file to write.
    binary : bool
        Binary (default; big-endian doubles, about 3x smaller and far faster to
        write) or ASCII data.

    Returns
    -------
    Path
        The file written.

    Notes
    -----
    * Points are the new vertices :math:`x'` (physical coordinates), x index
      fastest as VTK requires; 2-D grids get :math:`z = 0` and
      ``DIMENSIONS NX+1 NY+1 1``.
    * ``POINT_DATA``: ``density``, :math:`\\rho'` (mean one over the box) at the new vertices.
    * ``CELL_DATA``: ``jacobian`` (:math:`J_{num}`, the cell volumes) and
      ``target_jacobian`` (:math:`J' = 1/\\rho'` at the cell centres).

    The file is written by hand: meshio has no structured-grid writer (it
    writes unstructured grids only), and ParaView keeps the structure (and
    its slicing/extract-subset filters) only for a ``STRUCTURED_GRID``.
    """
    path = Path(path)
    vertices = np.asarray(result.vertices, dtype=float)
    d = vertices.shape[-1]
    grid = result.grid
    points = vtk_order(vertices, vector=True)
    if d == 2:
        points = np.column_stack([points, np.zeros(len(points))])
    dims = tuple(grid.shape) + ((1,) if d == 2 else ())
    npts, ncells = points.shape[0], math.prod(grid.cells)
    rho = result.density(np.clip(vertices, grid.lower, grid.upper))
    cells = "x".join(str(c) for c in grid.cells)
    title = " ".join(f"mkgrid {d}-D grid, cells={cells}, method={result.method}, density={result.density.name}"
                     .split())
    with atomic_path(path) as tmp, tmp.open("xb") as f:
        def line(text):
            f.write((text + "\n").encode("ascii", "replace"))

        line("# vtk DataFile Version 3.0")
        line(title[:255])
        line("BINARY" if binary else "ASCII")
        line("DATASET STRUCTURED_GRID")
        line(f"DIMENSIONS {dims[0]} {dims[1]} {dims[2]}")
        line(f"POINTS {npts} double")
        if binary:
            _write_values(f, points, True)
        else:
            for p in points:
                line(f"{p[0]:.17g} {p[1]:.17g} {p[2]:.17g}")
        line(f"CELL_DATA {ncells}")
        for name, values in (("jacobian", result.jacobian), ("target_jacobian", result.target_jacobian)):
            line(f"SCALARS {name} double 1")
            line("LOOKUP_TABLE default")
            _write_values(f, vtk_order(values), binary)
        line(f"POINT_DATA {npts}")
        line("SCALARS density double 1")
        line("LOOKUP_TABLE default")
        _write_values(f, vtk_order(rho), binary)
    log.info("wrote %s", path)
    return path


def _remove(path: Path) -> None:
    """Remove the file (or link) ``path`` if there is one; folders are left alone."""
    if path.is_symlink() or path.is_file():
        path.unlink(missing_ok=True)


def remove_outputs(out) -> None:
    """Remove every file of mkgrid's names from folder ``out``, ignoring errors (cleaning up after a failure)."""
    out = Path(out)
    for name in OUTPUT_FILES:
        with suppress(OSError):
            _remove(out / name)


def _save_pictures(result, out: Path) -> list[Path]:
    """:func:`~mkgrid.plot.save_figures` into a temporary folder in ``out``, then each picture renamed into ``out``."""
    from .plot import save_figures

    tmp = Path(tempfile.mkdtemp(dir=out, prefix=".mkgrid-pictures-", suffix=TEMP_SUFFIX))
    try:
        paths = []
        for written in save_figures(result, tmp):
            os.replace(written, out / written.name)
            paths.append(out / written.name)
            log.info("wrote %s", out / written.name)
        return paths
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def write_outputs(result, out, *, plots: bool = True, run_id: str | None = None) -> list[Path]:
    """Write a solve's output folder: ``grid.npz``, ``grid.vtk``, the pictures, then ``report.json``.

    Parameters
    ----------
    result : GridResult
        A solve's result.
    out : str or path-like
        An existing, writable folder.
    plots : bool
        Whether to write the PNG pictures (:data:`PICTURES`).
    run_id : str, optional
        The id stored in ``grid.npz`` and ``report.json`` (default: a new
        :func:`new_run_id`).

    Returns
    -------
    list of Path
        The files written, ``report.json`` last.

    Notes
    -----
    An earlier run's ``report.json`` is removed first and its other files are
    replaced; those of mkgrid's names (:data:`OUTPUT_FILES`) that this run
    does not write (the pictures, after ``plots=False``) are removed before
    ``report.json`` is written.  Each file is renamed into place complete
    (:func:`atomic_path`).  If anything fails or is interrupted, the
    temporary files and every file of mkgrid's names are removed before the
    exception propagates, so the folder never holds a mixture of two runs, or
    data without their report.  Files of other names are never touched.
    """
    out = Path(out)
    run_id = new_run_id() if run_id is None else str(run_id)
    _remove(out / REPORT)
    try:
        files = [save_npz(result, out / "grid.npz", run_id=run_id), save_vtk(result, out / "grid.vtk")]
        if plots:
            files += _save_pictures(result, out)
        for name in set(OUTPUT_FILES) - {p.name for p in files}:
            _remove(out / name)
        files.append(save_report(result, out / REPORT, run_id=run_id))
    except BaseException:
        remove_outputs(out)
        raise
    return files
