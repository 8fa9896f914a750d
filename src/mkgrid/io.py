"""Writing and reading grid results: NumPy archives, JSON reports, VTK files.

Array conventions follow :mod:`mkgrid.grid` (``indexing="ij"``).  The VTK
writer converts to VTK's point order (x fastest) itself.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np

__all__ = ["save_npz", "load_npz", "save_report", "json_safe", "save_vtk", "vtk_order"]

log = logging.getLogger(__name__)


def save_npz(result, path) -> Path:
    """Write the grid arrays of ``result`` to a compressed ``.npz`` archive.

    Parameters
    ----------
    result : GridResult
        A solve's result.
    path : str or path-like
        The file to write (NumPy appends ``.npz`` if it is missing).

    Returns
    -------
    Path
        The file written.

    Notes
    -----
    The archive holds ``vertices`` (``(N+1,)*d + (d,)``), ``potential``
    (``(N+1,)*d``), ``jacobian`` and ``target_jacobian`` (``(N,)*d``, per cell)
    and ``controls`` (``(N+1,)*d + (d, d)``), all in ``indexing="ij"``.
    """
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    np.savez_compressed(
        path,
        vertices=np.asarray(result.vertices),
        potential=np.asarray(result.potential),
        jacobian=np.asarray(result.jacobian),
        target_jacobian=np.asarray(result.target_jacobian),
        controls=np.asarray(result.controls),
    )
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
        The stored arrays by name.
    """
    with np.load(Path(path)) as data:
        return {k: data[k] for k in data.files}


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


def save_report(result, path) -> Path:
    """Write ``result.report()`` as JSON (indent 2; NaN and infinities become ``null``).

    Parameters
    ----------
    result : GridResult
        A solve's result.
    path : str or path-like
        The file to write, conventionally ``report.json``.

    Returns
    -------
    Path
        The file written.
    """
    path = Path(path)
    path.write_text(json.dumps(json_safe(result.report()), indent=2, allow_nan=False) + "\n")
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
    * Points are the new vertices :math:`x'`, x index fastest as VTK requires;
      2-D grids get :math:`z = 0` and ``DIMENSIONS N+1 N+1 1``.
    * ``POINT_DATA``: ``density``, :math:`\\rho'` (unit mass) at the new vertices.
    * ``CELL_DATA``: ``jacobian`` (:math:`J_{num}`, the cell volumes) and
      ``target_jacobian`` (:math:`J' = 1/\\rho'` at the cell centres).

    The file is written by hand: meshio has no structured-grid writer (it
    writes unstructured grids only), and ParaView keeps the structure (and
    its slicing/extract-subset filters) only for a ``STRUCTURED_GRID``.
    """
    path = Path(path)
    vertices = np.asarray(result.vertices, dtype=float)
    d = vertices.shape[-1]
    n = result.n
    points = vtk_order(vertices, vector=True)
    if d == 2:
        points = np.column_stack([points, np.zeros(len(points))])
    dims = (n + 1, n + 1, n + 1 if d == 3 else 1)
    npts, ncells = points.shape[0], n**d
    rho = result.density(np.clip(vertices, 0.0, 1.0))
    title = " ".join(f"mkgrid {d}-D grid, n={n}, method={result.method}, density={result.density.name}".split())
    with path.open("wb") as f:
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
