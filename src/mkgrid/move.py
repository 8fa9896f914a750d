r"""Move any user's mesh through the optimal-transport map.

:func:`move_mesh` takes a triangle, quad, tetrahedron or hexahedron mesh (a
:class:`meshio.Mesh` or any file :func:`mkgrid.meshes.read_mesh` reads), solves
for the map of a density on the mesh's box (or takes a solved
:class:`~mkgrid.solvers.result.GridResult`) and moves every point through
:math:`x \mapsto x' = \nabla u(x)` (:class:`mkgrid.mapping.GridMap`).
Connectivity, point data, cell data, field data and sets are kept.

Choices (also in the README)
----------------------------
* **The box** defaults to the mesh's bounding box.  Every point must lie in
  the box (to ``1e-12`` of its side).
* **Faces stay faces.**  A point on a side of the box (to ``1e-12`` of the
  side's length) keeps that coordinate exactly: it slides along the side, as
  the grid's boundary vertices do; a corner keeps every coordinate, so it is
  fixed.  (The map itself keeps faces on faces; the snap removes rounding.)
* **The computational grid's size** defaults from the mesh: as many cells per
  unit length as the mesh has points, :math:`n = \lceil (M/|\Omega|)^{1/d}
  L_{\min}\rceil` along the shortest side (``M`` points), rounded up to a
  multiple of 4 and clipped to [16, 256] in 2-D, [8, 64] in 3-D.
* **Inverted elements** (whose signed area or volume changed sign,
  :func:`mkgrid.quality.inverted_count`) make the result ``refused``: its
  :meth:`MoveResult.save` raises :class:`~mkgrid.errors.RefusedOutputError`
  (the CLI exits with status 3 and writes nothing) unless ``allow_inverted``.
* **2-D meshes** may carry a third, constant coordinate (meshio pads with
  z = 0); it is kept.  Cells of a lower dimension than the mesh's elements
  (the boundary faces of a 3-D mesh, lines and vertices of a 2-D one: Gmsh's
  physical groups, mkgrid's own boundary tags) are moved with their points and
  kept; the quality and inversion checks measure the elements.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError, RefusedOutputError
from .grid import as_box

__all__ = ["MoveResult", "move_mesh", "default_cells"]

log = logging.getLogger(__name__)

_DIM = {"triangle": 2, "quad": 2, "tetra": 3, "hexahedron": 3}
#: a point this close to a side (relative to the side's length) is on it
ON_SIDE = 1e-12


@dataclass
class MoveResult:
    """A moved mesh and what the move did to its elements.

    Attributes
    ----------
    mesh : meshio.Mesh
        The moved mesh (same connectivity and data).
    original : meshio.Mesh
        The mesh as given.
    grid_result : GridResult
        The solve whose map moved it.
    box : tuple of (low, high)
    before, after : mkgrid.quality.ElementQuality
        Element quality before and after, weighted by :math:`\\rho'` at the
        element centroids (``spread``: max/min of :math:`\\rho'\\cdot` volume).
    inverted : int
        Elements whose orientation flipped.
    allow_inverted : bool
    """

    mesh: object
    original: object
    grid_result: object
    box: tuple
    before: object
    after: object
    inverted: int
    allow_inverted: bool = False

    @property
    def refused(self) -> bool:
        """Whether the moved mesh must not be written: it has inverted elements and they were not allowed."""
        return self.inverted > 0 and not self.allow_inverted

    @property
    def status(self) -> str:
        return "refused" if self.refused else str(self.grid_result.status)

    def report(self) -> dict:
        """JSON-serialisable summary: the box, the grid, element quality before and after."""
        g = self.grid_result
        return {"points": int(len(self.mesh.points)), "box": [list(b) for b in self.box],
                "grid_cells": list(g.cells), "grid_status": str(g.status), "grid_message": g.message,
                "estimated_error": g.estimated_error, "inverted": self.inverted, "refused": self.refused,
                "before": self.before.as_dict(), "after": self.after.as_dict()}

    def save(self, path) -> Path:
        """Write the moved mesh (:func:`mkgrid.meshes.save_mesh`); refused with inverted elements."""
        from .meshes import save_mesh

        if self.refused:
            raise RefusedOutputError(f"the moved mesh has {self.inverted} inverted element"
                                     f"{'s' if self.inverted != 1 else ''}; nothing written (allow them with "
                                     f"allow_inverted=True / --allow-inverted)")
        return save_mesh(self.mesh, path)


def _dimension(mesh) -> int:
    dims = {_DIM[b.type] for b in mesh.cells if b.type in _DIM}
    if not dims:
        kinds = sorted({b.type for b in mesh.cells}) or ["none"]
        raise InputError(f"mesh has no triangle, quad, tetra or hexahedron cells to move (cells: {', '.join(kinds)})")
    # a 3-D mesh's triangles and quads are its boundary faces (Gmsh's physical surfaces, mkgrid's own boundary
    # tags): moved with the points and kept, as lines and vertices are in 2-D; the elements are the 3-D cells
    return max(dims)


def default_cells(points: np.ndarray, box) -> int:
    """The grid's cells along the shortest side for a mesh of ``points`` on ``box`` (module notes)."""
    d = len(box)
    lengths = np.array([hi - lo for lo, hi in box])
    n = math.ceil((len(points) / float(np.prod(lengths))) ** (1.0 / d) * float(lengths.min()))
    n = 4 * math.ceil(n / 4)
    return int(np.clip(n, 16, 256) if d == 2 else np.clip(n, 8, 64))


def move_mesh(mesh, density_or_result, *, n=None, box=None, allow_inverted: bool = False,
              **solve_options) -> MoveResult:
    """Move the points of ``mesh`` through the optimal-transport map of a density (module notes).

    Parameters
    ----------
    mesh : meshio.Mesh, str or path-like
        The mesh, or a file :func:`mkgrid.meshes.read_mesh` reads.
    density_or_result : density or GridResult
        Anything :func:`mkgrid.solve` accepts, solved on the box; or a solved
        result whose box contains the mesh.
    n : int or sequence of int, optional
        Cells of the computational grid (default: :func:`default_cells`).
    box : sequence of (low, high), optional
        The box (default: the mesh's bounding box).
    allow_inverted : bool
        Keep a moved mesh with inverted elements writable.
    **solve_options
        Passed to :func:`mkgrid.solve`.

    Returns
    -------
    MoveResult

    Raises
    ------
    InputError
        For an unreadable mesh, one without elements to move or of mixed
        dimension, points outside the box, or a bad density.
    """
    import meshio

    from .meshes import read_mesh
    from .quality import element_quality, inverted_count
    from .solvers.result import GridResult

    if not isinstance(mesh, meshio.Mesh):
        mesh = read_mesh(mesh)
    d = _dimension(mesh)
    P = np.asarray(mesh.points, dtype=float)
    if P.size == 0:
        raise InputError(f"mesh has no points (points shaped {P.shape}): nothing to move")
    if P.ndim != 2 or P.shape[1] < d or not np.all(np.isfinite(P)):
        raise InputError(f"mesh points must be finite and shaped (M, {d}) or (M, 3), got shape {P.shape}")
    if d == 2 and P.shape[1] == 3 and np.ptp(P[:, 2]) > 0:
        raise InputError("mesh has 2-D elements but its points do not lie in one plane z = const")
    x = P[:, :d]
    if box is None:
        box = tuple(zip(x.min(axis=0).tolist(), x.max(axis=0).tolist()))
        for k, (lo, hi) in enumerate(box):
            if not hi > lo:
                raise InputError(f"mesh is flat along axis {k} (all points at {lo!r}): it has no box to move in")
    box = as_box(box, d)
    lo = np.array([a for a, _ in box])
    hi = np.array([b for _, b in box])
    slack = ON_SIDE * (hi - lo)
    outside = np.any((x < lo - slack) | (x > hi + slack), axis=1)
    if outside.any():
        i = int(np.argmax(outside))
        raise InputError(f"{int(outside.sum())} mesh point{'s' if outside.sum() > 1 else ''} outside the box {box}, "
                         f"the first #{i} at {tuple(round(float(c), 6) for c in x[i])}")
    if isinstance(density_or_result, GridResult):
        result = density_or_result
        if result.dim != d:
            raise InputError(f"the result is {result.dim}-D but the mesh is {d}-D")
        if np.any(lo < result.grid.lower - slack) or np.any(hi > result.grid.upper + slack):
            raise InputError(f"the mesh's box {box} is not inside the result's box {result.box}")
        if n is not None or solve_options:
            raise InputError("n and solve options apply when a density is given, not a solved result")
    else:
        from . import solve

        result = solve(density_or_result, n=default_cells(x, box) if n is None else n, dim=d, box=box,
                       **solve_options)
    outside = result.diagnostics.outside_vertices
    if outside or not np.all(np.isfinite(result.vertices)):
        # no map of the box to move the points with: refused, like a move that inverts elements
        raise RefusedOutputError(f"the solve ended {result.status} (exit {result.exit_code}) with {outside} vertices "
                                 f"outside the box: its grid defines no map of the box, nothing was moved (a larger "
                                 f"n or a smoother density may help)")
    x = np.clip(x, result.grid.lower, result.grid.upper)
    moved = result.map(x)
    for k in range(d):  # points on a side stay exactly on it (corners: on every side they touch)
        for bound in (result.grid.lower[k], result.grid.upper[k]):
            on = np.abs(x[:, k] - bound) <= ON_SIDE * result.grid.lengths[k]
            moved[on, k] = bound
    new_points = P.copy()
    new_points[:, :d] = moved
    density = result.density
    before = element_quality(P, mesh.cells, weights=density)
    after = element_quality(new_points, mesh.cells, weights=density)
    inverted = inverted_count(P, new_points, mesh.cells)
    moved_mesh = meshio.Mesh(new_points, mesh.cells, point_data=dict(mesh.point_data),
                             cell_data={k: list(v) for k, v in mesh.cell_data.items()},
                             field_data=dict(mesh.field_data), point_sets=dict(mesh.point_sets),
                             cell_sets=dict(mesh.cell_sets))
    out = MoveResult(moved_mesh, mesh, result, box, before, after, inverted, allow_inverted)
    if inverted:
        log.warning("%d of %d elements inverted by the move", inverted, after.cells)
    return out
