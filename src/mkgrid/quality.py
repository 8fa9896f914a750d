r"""Shape quality of cells and elements: angles, aspect ratio, skewness, signed measure.

NumPy (structured grids' cells compiled by :mod:`mkgrid._cellkernels` where numba is installed, the NumPy
loops kept as the tested reference); no file formats (see :mod:`mkgrid.meshes` for those).  All angles
are in degrees.

Structured grids (:func:`grid_quality`)
---------------------------------------
A vertex array shaped ``(N_1+1, ..., N_d+1, d)`` (``indexing="ij"``, physical
coordinates) whose cells are quadrilaterals (2-D) or hexahedra (3-D).

* **Corner angles.**  At corner :math:`c \in \{0,1\}^d` of a cell the edges
  :math:`f_k` run to the :math:`d` neighbouring corners of the cell.  The
  *magnitude* of the angle between two edges :math:`f_a, f_b` is
  :math:`\operatorname{atan2}(|f_a \times f_b|, f_a\cdot f_b) \in [0, 180]`.
  The corner's orientation is the sign of its Jacobian determinant, the
  determinant of the edges oriented along :math:`+x_k`,
  :math:`e_k = (1-2c_k) f_k` (as in :func:`mkgrid.diagnostics.corner_jacobians`):
  where it is **negative** the angles at that corner are reported as
  :math:`360 - \theta`, i.e. **above 180**.  So

  - 2-D quads: the four interior angles; for a positively oriented convex
    quad each lies in :math:`(0, 180)`; a reflex corner of a non-convex quad or
    a corner of a folded (inverted) quad shows as an angle above 180 (it is the
    counter-clockwise angle from the next edge to the previous one).
  - 3-D hexahedra: the **face-corner angles** of its 6 faces, 4 per face, 24 in
    all (at each of the 8 corners the 3 angles between pairs of its edges);
    those at an inverted corner are reported above 180.

  A degenerate corner (determinant exactly 0) keeps its true angle (0 or
  180) but counts as inverted.
* ``cell_inverted``: some corner Jacobian determinant is :math:`\le 0` (the
  tangling test of :mod:`mkgrid.diagnostics`); ``inverted_cells`` counts them.
* **Aspect ratio**: longest over shortest edge of the cell (4 edges of a quad,
  12 of a hexahedron); 1 for squares and cubes, infinite for a zero edge.
* **Equiangle skewness**: :math:`\max\left(\frac{\theta_{max}-\theta_e}{180-\theta_e},
  \frac{\theta_e-\theta_{min}}{\theta_e}\right)` with :math:`\theta_e = 90`
  over the cell's corner angles: 0 for rectangles and boxes, 1 for a
  degenerate cell, above 1 where an angle exceeds 180 (an inverted or reflex
  corner).

Unstructured elements (:func:`element_quality`)
-----------------------------------------------
Elements as meshio gives them (VTK corner order).  Only the cells of the
highest dimension present are measured (a volume mesh's boundary triangles or
quads, lines and vertices are ignored).

* triangles: the 3 interior angles (each in [0, 180]; an inverted triangle is
  told by its measure); :math:`\theta_e = 60`;
* quads: the corner angles above (:math:`\theta_e = 90`);
* tetrahedra: the 6 **dihedral angles** (between the two faces at each edge,
  in [0, 180]); :math:`\theta_e = \arccos(1/3) \approx 70.53`, the regular
  tetrahedron's;
* hexahedra: the face-corner angles above (:math:`\theta_e = 90`).

Quads' and hexahedra's orientation (which corners count as inverted) is taken
relative to the majority orientation of the mesh (see below), so a mirrored
but valid mesh shows ordinary angles.

* **Signed measure**: area in 2-D (points may carry a constant third
  coordinate, e.g. a zero z column), volume in 3-D; positive for
  counter-clockwise triangles and quads and for tetrahedra and hexahedra whose
  corner order is right-handed (VTK's convention).  Quads and hexahedra are
  measured as bilinear/trilinear cells (exact, 2-point Gauss rule per axis).
* **Inverted**: for one mesh, an element whose measure is :math:`\le 0`
  relative to the *majority orientation* (the sign held by most elements;
  positive on a tie).  For a mesh that was moved, :func:`inverted_count`
  compares with the orientation each element had before.
* **Spread**: :func:`measure_spread`, :math:`\max(w\,m) / \min(w\,m)` over the
  elements for weights :math:`w` (e.g. the density :math:`\rho'` at the
  element centroids, for which an equidistributing mesh has spread 1); the
  measures are taken relative to the majority orientation.

Warnings
--------
:func:`warn_if_poor` issues a :class:`~mkgrid.errors.PoorQualityWarning` when
some angle is below :data:`SMALL_ANGLE` (5 degrees).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from itertools import product

import numpy as np

from ._optional import available
from .errors import InputError, PoorQualityWarning
from .grid import check_vertices

__all__ = ["CellQuality", "ElementQuality", "grid_quality", "element_quality", "inverted_count", "measure_spread",
           "signed_measures", "warn_if_poor", "SMALL_ANGLE", "ELEMENT_TYPES"]

#: angles below this many degrees make a cell "poor" (:func:`warn_if_poor`)
SMALL_ANGLE = 5.0
#: the element types :func:`element_quality` measures, with their dimension
ELEMENT_TYPES = {"triangle": 2, "quad": 2, "tetra": 3, "hexahedron": 3}
#: ideal angle of each element type for the equiangle skewness
_IDEAL = {"triangle": 60.0, "quad": 90.0, "tetra": math.degrees(math.acos(1.0 / 3.0)), "hexahedron": 90.0}
_NODES = {"triangle": 3, "quad": 4, "tetra": 4, "hexahedron": 8}
#: elements (cells) handled per batch, to bound memory on large meshes
_CHUNK = 1 << 16

# corner bits of the VTK order: quad (x, y), hexahedron (x, y, z)
_VTK_BITS = {
    2: ((0, 0), (1, 0), (1, 1), (0, 1)),
    3: ((0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)),
}


def _tables(d: int):
    """Neighbour corner (VTK index) along each axis and the sign ``1 - 2 c_k`` for every corner."""
    bits = _VTK_BITS[d]
    index = {b: i for i, b in enumerate(bits)}
    nb = np.array([[index[tuple(b[j] ^ (j == k) for j in range(d))] for k in range(d)] for b in bits])
    sg = np.array([[1 - 2 * b[k] for k in range(d)] for b in bits], dtype=float)
    return nb, sg


_NB = {d: _tables(d)[0] for d in (2, 3)}
_SG = {d: _tables(d)[1] for d in (2, 3)}
_PAIRS = {2: ((0, 1),), 3: ((0, 1), (1, 2), (2, 0))}


def _det(M: np.ndarray) -> np.ndarray:
    """Determinants of ``(..., d, d)`` matrices, d = 2 or 3, in closed form."""
    if M.shape[-1] == 2:
        return M[..., 0, 0] * M[..., 1, 1] - M[..., 0, 1] * M[..., 1, 0]
    return (M[..., 0, 0] * (M[..., 1, 1] * M[..., 2, 2] - M[..., 1, 2] * M[..., 2, 1])
            - M[..., 0, 1] * (M[..., 1, 0] * M[..., 2, 2] - M[..., 1, 2] * M[..., 2, 0])
            + M[..., 0, 2] * (M[..., 1, 0] * M[..., 2, 1] - M[..., 1, 1] * M[..., 2, 0]))


def _cross_norm(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``|u x v|`` for vectors along the last axis (2 or 3 components)."""
    if u.shape[-1] == 2:
        return np.abs(u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0])
    return np.linalg.norm(np.cross(u, v), axis=-1)


def _angle(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Unsigned angle in degrees, [0, 180], between vectors along the last axis."""
    return np.degrees(np.arctan2(_cross_norm(u, v), np.sum(u * v, axis=-1)))


def _skewness(theta_min, theta_max, ideal: float):
    return np.maximum((theta_max - ideal) / (180.0 - ideal), (ideal - theta_min) / ideal)


def _box_kernel(P: np.ndarray, orientation: float = 1.0):
    """Corner-angle extremes, inversion and aspect ratio of quads/hexahedra.

    Parameters
    ----------
    P : ndarray, shape ``(M, 2**d, d)``
        Corners in VTK order.
    orientation : float
        +1 or -1: the orientation counted as positive.

    Returns
    -------
    tmin, tmax : ndarray, shape ``(M,)``
        Smallest and largest corner (face-corner) angle, degrees; angles at
        corners of negative determinant are ``360 - theta``.
    inverted : ndarray of bool, shape ``(M,)``
        Some corner determinant (times ``orientation``) is not positive.
    aspect : ndarray, shape ``(M,)``
        Longest over shortest edge.
    """
    d = P.shape[-1]
    nb, sg = _NB[d], _SG[d]
    Q = np.ascontiguousarray(np.moveaxis(P, -1, 0))           # (coordinate, M, corner)
    G = [Q[:, :, nb[:, k]] - Q for k in range(d)]             # edge from each corner along axis k
    E = [G[k] * sg[:, k] for k in range(d)]                    # ... oriented along +x_k
    if d == 2:
        det = E[0][0] * E[1][1] - E[0][1] * E[1][0]
    else:
        det = (E[0][0] * (E[1][1] * E[2][2] - E[1][2] * E[2][1]) - E[0][1] * (E[1][0] * E[2][2] - E[1][2] * E[2][0])
               + E[0][2] * (E[1][0] * E[2][1] - E[1][1] * E[2][0]))
    det = det * orientation
    reflex = det < 0
    tmin = tmax = None
    for a, b in _PAIRS[d]:
        u, v = G[a], G[b]
        dot = np.sum(u * v, axis=0)
        if d == 2:
            cross = np.abs(u[0] * v[1] - u[1] * v[0])
        else:
            cross = np.sqrt((u[1] * v[2] - u[2] * v[1]) ** 2 + (u[2] * v[0] - u[0] * v[2]) ** 2
                            + (u[0] * v[1] - u[1] * v[0]) ** 2)
        theta = np.degrees(np.arctan2(cross, dot))
        theta = np.where(reflex, 360.0 - theta, theta)
        lo, hi = theta.min(axis=1), theta.max(axis=1)
        tmin = lo if tmin is None else np.minimum(tmin, lo)
        tmax = hi if tmax is None else np.maximum(tmax, hi)
    lower = np.array(_VTK_BITS[d]) == 0                       # (corner, k): each edge once, from its lower end
    edges = np.concatenate([np.sqrt(np.sum(G[k] ** 2, axis=0))[:, lower[:, k]] for k in range(d)], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        aspect = edges.max(axis=1) / edges.min(axis=1)
    return tmin, tmax, np.any(det <= 0, axis=1), aspect


def _gauss_measure(P: np.ndarray) -> np.ndarray:
    """Signed area/volume of bilinear quads / trilinear hexahedra (corners ``(M, 2**d, d)``, VTK order)."""
    d = P.shape[-1]
    bits = np.array(_VTK_BITS[d], dtype=float)              # (corner, k)
    g = 0.5 + np.array([-0.5, 0.5]) / math.sqrt(3.0)
    total = 0.0
    for xi in product(g, repeat=d):
        xi = np.array(xi)
        shape = np.where(bits == 1, xi, 1.0 - xi)            # (corner, k): 1-D shape factors
        cols = []
        for k in range(d):
            dN = np.prod(np.where(np.arange(d) == k, 2 * bits - 1, shape), axis=1)   # dN_c / d xi_k
            cols.append(np.einsum("c,mcj->mj", dN, P))
        total = total + _det(np.stack(cols, axis=-1))
    return total / 2**d




def _grid_corners(v: np.ndarray, i0: int, i1: int) -> np.ndarray:
    """Corners (VTK order) of the cells of rows ``i0:i1`` along axis 0, shaped ``(M, 2**d, d)``."""
    d = v.shape[-1]
    blocks = []
    for b in _VTK_BITS[d]:
        sl = (slice(i0 + b[0], i1 + b[0]),) + tuple(slice(b[k], v.shape[k] - 1 + b[k]) for k in range(1, d))
        blocks.append(v[sl].reshape(-1, d))
    return np.stack(blocks, axis=1)


@dataclass(frozen=True, eq=False)
class CellQuality:
    """Shape quality of a structured grid's cells (see the module docstring for the definitions).

    Attributes
    ----------
    cell_min_angle, cell_max_angle : ndarray, shape ``(N_1, ..., N_d)``
        Smallest and largest corner (2-D) or face-corner (3-D) angle of each
        cell, degrees; angles at inverted corners are above 180.
    cell_aspect_ratio : ndarray
        Longest over shortest edge.
    cell_skewness : ndarray
        Equiangle skewness (:math:`\\theta_e = 90`).
    cell_inverted : ndarray of bool
        Some corner Jacobian determinant is not positive.
    min_angle, max_angle, max_aspect_ratio, max_skewness : float
        Extremes over the grid.
    inverted_cells : int
        Number of inverted cells.
    small_angle_cells : int
        Number of cells with an angle below :data:`SMALL_ANGLE`.
    """

    cell_min_angle: np.ndarray
    cell_max_angle: np.ndarray
    cell_aspect_ratio: np.ndarray
    cell_skewness: np.ndarray
    cell_inverted: np.ndarray
    min_angle: float
    max_angle: float
    max_aspect_ratio: float
    max_skewness: float
    inverted_cells: int
    small_angle_cells: int

    @property
    def cells(self) -> int:
        """Number of cells."""
        return int(self.cell_min_angle.size)

    def as_dict(self) -> dict:
        """The summary as plain Python numbers (for ``report.json``)."""
        return {"min_angle": self.min_angle, "max_angle": self.max_angle, "max_aspect_ratio": self.max_aspect_ratio,
                "max_skewness": self.max_skewness, "inverted_cells": self.inverted_cells,
                "small_angle_cells": self.small_angle_cells,
                # the flag of the PoorQualityWarning, so that a report read alone does not make the grid look fine
                "poor": bool(self.min_angle < SMALL_ANGLE)}


def _grid_quality_numpy(v: np.ndarray):
    """``(tmin, tmax, inverted, aspect)`` per cell by :func:`_box_kernel`, in batches of rows (the reference)."""
    cells = tuple(s - 1 for s in v.shape[:-1])
    row = math.prod(cells[1:])
    step = max(1, _CHUNK // row)
    out = {k: [] for k in ("min", "max", "aspect", "inverted")}
    for i0 in range(0, cells[0], step):
        tmin, tmax, inverted, aspect = _box_kernel(_grid_corners(v, i0, min(i0 + step, cells[0])))
        out["min"].append(tmin)
        out["max"].append(tmax)
        out["aspect"].append(aspect)
        out["inverted"].append(inverted)
    tmin, tmax, aspect, inverted = (np.concatenate(out[k]).reshape(cells) for k in ("min", "max", "aspect", "inverted"))
    return tmin, tmax, inverted, aspect


def grid_quality(vertices) -> CellQuality:
    """Corner angles, aspect ratio, skewness and inversion of every cell of a structured grid.

    Parameters
    ----------
    vertices : array_like, shape ``(N_1+1, N_2+1, 2)`` or ``(N_1+1, N_2+1, N_3+1, 3)``
        Vertex positions, ``indexing="ij"`` (axis ``k`` is coordinate ``k``).

    Returns
    -------
    CellQuality

    Raises
    ------
    InputError
        For an array of another shape or with non-finite values.

    Notes
    -----
    Quads: the 4 corner angles; hexahedra: the 24 face-corner angles of the 6
    faces.  Angles at a corner whose Jacobian determinant is negative are
    reported as :math:`360 - \\theta` (above 180).  Cells are processed in
    batches, so memory stays bounded on large 3-D grids.
    """
    v = check_vertices(vertices)
    if available("numba"):
        from ._cellkernels import grid_quality_arrays

        tmin, tmax, inverted, aspect = grid_quality_arrays(v)
    else:
        tmin, tmax, inverted, aspect = _grid_quality_numpy(v)
    skew = _skewness(tmin, tmax, 90.0)
    return CellQuality(
        cell_min_angle=tmin, cell_max_angle=tmax, cell_aspect_ratio=aspect, cell_skewness=skew, cell_inverted=inverted,
        min_angle=float(tmin.min()), max_angle=float(tmax.max()), max_aspect_ratio=float(aspect.max()),
        max_skewness=float(skew.max()), inverted_cells=int(inverted.sum()),
        small_angle_cells=int(np.sum(tmin < SMALL_ANGLE)))


# -- unstructured elements ------------------------------------------------------------------------------------------


def _blocks(cells) -> list[tuple[str, np.ndarray]]:
    """``(type, connectivity)`` pairs from meshio CellBlocks, pairs or a ``{type: connectivity}`` dict."""
    if isinstance(cells, dict):
        items = list(cells.items())
    else:
        try:
            items = [(c.type, c.data) if hasattr(c, "type") and hasattr(c, "data") else tuple(c) for c in cells]
        except TypeError:
            raise InputError(f"cells must be a list of (cell_type, connectivity) pairs or meshio CellBlocks, "
                             f"got {type(cells).__name__}") from None
    out = []
    for item in items:
        if len(item) != 2 or not isinstance(item[0], str):
            raise InputError(f"cells must hold (cell_type, connectivity) pairs, got an item {item!r:.80}")
        out.append((item[0], item[1]))
    return out


def _measured(points, cells) -> tuple[np.ndarray, list[tuple[str, np.ndarray]], int]:
    """Validated points (in the elements' dimension) and the blocks of the highest dimension present."""
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] not in (2, 3):
        raise InputError(f"points must be shaped (n, 2) or (n, 3), got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise InputError(f"points contain {int(np.sum(~np.isfinite(p)))} non-finite values")
    blocks = [(t, c) for t, c in _blocks(cells) if t in ELEMENT_TYPES]
    if not blocks:
        raise InputError(f"cells hold no {', '.join(ELEMENT_TYPES)} cells")
    dim = max(ELEMENT_TYPES[t] for t, _ in blocks)
    if dim == 3 and p.shape[1] != 3:
        raise InputError(f"points must have 3 coordinates for {dim}-D cells, got shape {p.shape}")
    if dim == 2 and p.shape[1] == 3:
        if p.shape[0] and np.ptp(p[:, 2]) != 0:
            raise InputError("points: 2-D cells need points in a plane z = constant (the third coordinate varies)")
        p = p[:, :2]
    out = []
    for t, c in blocks:
        if ELEMENT_TYPES[t] != dim:
            continue
        c = np.asarray(c)
        if c.ndim != 2 or c.shape[1] != _NODES[t] or not np.issubdtype(c.dtype, np.integer):
            raise InputError(f"cells: {t} connectivity must be integers shaped (m, {_NODES[t]}), "
                             f"got {c.dtype} shape {c.shape}")
        if c.size and (c.min() < 0 or c.max() >= len(p)):
            raise InputError(f"cells: {t} connectivity refers to points outside 0..{len(p) - 1}")
        out.append((t, c))
    return p, out, dim


def _simplex_measure(P: np.ndarray) -> np.ndarray:
    """Signed area of triangles ``(M, 3, 2)`` / volume of tetrahedra ``(M, 4, 3)``."""
    d = P.shape[-1]
    E = np.swapaxes(P[:, 1:] - P[:, :1], -1, -2)
    return _det(E) / math.factorial(d)


def _measure(t: str, P: np.ndarray) -> np.ndarray:
    return _simplex_measure(P) if t in ("triangle", "tetra") else _gauss_measure(P)


def _triangle_angles(P: np.ndarray) -> np.ndarray:
    return np.stack([_angle(P[:, (i + 1) % 3] - P[:, i], P[:, (i + 2) % 3] - P[:, i]) for i in range(3)], axis=1)


def _tetra_dihedral(P: np.ndarray) -> np.ndarray:
    """The 6 dihedral angles of tetrahedra ``(M, 4, 3)``, degrees."""
    normals = []
    for k in range(4):
        i, j, l = (m for m in range(4) if m != k)
        n = np.cross(P[:, j] - P[:, i], P[:, l] - P[:, i])
        toward = np.sum(n * (P[:, k] - P[:, i]), axis=-1)
        normals.append(np.where((toward < 0)[:, None], -n, n))        # pointing into the tetrahedron
    return np.stack([180.0 - _angle(normals[k], normals[l]) for k in range(4) for l in range(k + 1, 4)], axis=1)


def _element_angles(t: str, P: np.ndarray, orientation: float) -> tuple[np.ndarray, np.ndarray]:
    """Smallest and largest angle of each element (see the module docstring for which angles)."""
    if t in ("quad", "hexahedron"):
        return _box_kernel(P, orientation)[:2]
    angles = _triangle_angles(P) if t == "triangle" else _tetra_dihedral(P)
    return angles.min(axis=1), angles.max(axis=1)


def _batches(conn: np.ndarray):
    for s in range(0, len(conn), _CHUNK):
        yield conn[s:s + _CHUNK]


def signed_measures(points, cells) -> np.ndarray:
    """Signed area (2-D) or volume (3-D) of every element of the highest dimension present.

    Parameters
    ----------
    points : array_like, shape ``(n, 2)`` or ``(n, 3)``
        Point coordinates (2-D elements: a third coordinate must be constant).
    cells : list of meshio CellBlock or of (cell_type, connectivity) pairs, or dict
        The elements; ``triangle``, ``quad``, ``tetra``, ``hexahedron`` are
        measured, other types ignored.

    Returns
    -------
    ndarray, shape ``(m,)``
        One value per measured element, the blocks in their order.
    """
    p, blocks, _ = _measured(points, cells)
    return np.concatenate([_measure(t, p[c]) for t, c in blocks for c in _batches(c)] or [np.empty(0)])


def _majority(measures: np.ndarray) -> float:
    """+1 or -1: the sign most elements have (+1 on a tie)."""
    return 1.0 if np.sum(measures > 0) >= np.sum(measures < 0) else -1.0


def measure_spread(measures, weights=None) -> float:
    """Spread :math:`\\max(w m)/\\min(w m)` of weighted measures (1 for perfect equidistribution).

    Parameters
    ----------
    measures : array_like
        Element (or cell) measures, e.g. volumes.
    weights : array_like, optional
        Weights of the same shape (e.g. the density :math:`\\rho'` at the
        element centroids); 1 by default.

    Returns
    -------
    float
        ``inf`` when some weighted measure is not positive, ``nan`` for no
        elements or non-finite values.
    """
    m = np.asarray(measures, dtype=float)
    if weights is None:
        wm = m.ravel()
    else:
        w = np.asarray(weights, dtype=float)
        if w.shape != m.shape and w.ndim != 0:
            raise InputError(f"weights must be shaped like the measures, {m.shape}, got shape {w.shape}")
        wm = (m * w).ravel()
    if wm.size == 0 or not np.all(np.isfinite(wm)):
        return math.nan
    lo = float(wm.min())
    return math.inf if lo <= 0 else float(wm.max()) / lo


@dataclass(frozen=True, eq=False)
class ElementQuality:
    """Shape quality of unstructured elements (see the module docstring for the definitions).

    Attributes
    ----------
    cell_types : tuple of str
        The measured element type of each block, in order.
    measure : ndarray, shape ``(m,)``
        Signed area (2-D) or volume (3-D) of every measured element.
    cell_min_angle, cell_max_angle, cell_skewness : ndarray, shape ``(m,)``
        Per element: triangles' interior angles, tetrahedra's dihedral angles,
        quads' corner and hexahedra's face-corner angles (degrees).
    cell_inverted : ndarray of bool, shape ``(m,)``
        Measure not positive relative to the majority orientation.
    orientation : float
        The majority orientation, +1 or -1.
    min_angle, max_angle, max_skewness : float
        Extremes over the elements.
    inverted_elements : int
        Number of inverted elements.
    small_angle_cells : int
        Number of elements with an angle below :data:`SMALL_ANGLE`.
    spread : float
        :func:`measure_spread` of the oriented measures and the weights.
    """

    cell_types: tuple
    measure: np.ndarray
    cell_min_angle: np.ndarray
    cell_max_angle: np.ndarray
    cell_skewness: np.ndarray
    cell_inverted: np.ndarray
    orientation: float
    min_angle: float
    max_angle: float
    max_skewness: float
    inverted_elements: int
    small_angle_cells: int
    spread: float

    @property
    def cells(self) -> int:
        """Number of measured elements."""
        return int(self.measure.size)

    def as_dict(self) -> dict:
        """The summary as plain Python numbers (for ``report.json``)."""
        m = self.measure * self.orientation
        return {"elements": self.cells, "cell_types": list(self.cell_types), "min_angle": self.min_angle,
                "max_angle": self.max_angle, "max_skewness": self.max_skewness,
                "inverted_elements": self.inverted_elements, "small_angle_cells": self.small_angle_cells,
                "poor": bool(self.min_angle < SMALL_ANGLE), "min_measure": float(m.min()),
                "max_measure": float(m.max()), "total_measure": float(m.sum()),
                "spread": self.spread}


def _centroids(p: np.ndarray, blocks) -> np.ndarray:
    return np.concatenate([p[c].mean(axis=1) for _, c in blocks])


def element_quality(points, cells, weights=None) -> ElementQuality:
    """Angles, signed measure, inversion and weighted-measure spread of unstructured elements.

    Parameters
    ----------
    points : array_like, shape ``(n, 2)`` or ``(n, 3)``
        Point coordinates; for 2-D elements a third coordinate must be
        constant (a zero z column is fine).
    cells : list of meshio CellBlock or of (cell_type, connectivity) pairs, or dict
        ``mesh.cells`` or ``mesh.cells_dict`` of a meshio mesh.  Only
        ``triangle``, ``quad``, ``tetra`` and ``hexahedron`` cells of the highest
        dimension present are measured; other cells are ignored.
    weights : array_like or callable, optional
        One weight per measured element, or a function of the element
        centroids (an ``(m, d)`` array) returning them, e.g. the density
        :math:`\\rho'`; the spread is that of weight times measure.

    Returns
    -------
    ElementQuality

    Raises
    ------
    InputError
        For malformed points or connectivity, no measurable cells, or weights
        of the wrong shape.
    """
    p, blocks, _ = _measured(points, cells)
    measures = [_measure(t, p[b]) for t, c in blocks for b in _batches(c)]
    measure = np.concatenate(measures) if measures else np.empty(0)
    if measure.size == 0:
        raise InputError("cells: the mesh has no elements to measure")
    s = _majority(measure)
    tmin, tmax, skew = [], [], []
    for t, c in blocks:
        for b in _batches(c):
            lo, hi = _element_angles(t, p[b], s)
            tmin.append(lo)
            tmax.append(hi)
            skew.append(_skewness(lo, hi, _IDEAL[t]))
    tmin, tmax, skew = (np.concatenate(a) for a in (tmin, tmax, skew))
    inverted = s * measure <= 0
    if callable(weights):
        weights = weights(_centroids(p, blocks))
    if weights is not None:
        weights = np.asarray(weights, dtype=float)
        if weights.shape != measure.shape:
            raise InputError(f"weights must give one value per element, shape {measure.shape}, "
                             f"got shape {weights.shape}")
    return ElementQuality(
        cell_types=tuple(t for t, _ in blocks), measure=measure, cell_min_angle=tmin, cell_max_angle=tmax,
        cell_skewness=skew, cell_inverted=inverted, orientation=s, min_angle=float(tmin.min()),
        max_angle=float(tmax.max()), max_skewness=float(skew.max()), inverted_elements=int(inverted.sum()),
        small_angle_cells=int(np.sum(tmin < SMALL_ANGLE)), spread=measure_spread(s * measure, weights))


def inverted_count(points_before, points_after, cells) -> int:
    """Number of elements whose signed measure changed sign when the points moved.

    Parameters
    ----------
    points_before, points_after : array_like, shape ``(n, 2)`` or ``(n, 3)``
        The same points before and after the move.
    cells : list of meshio CellBlock or of (cell_type, connectivity) pairs, or dict
        The elements (measured as in :func:`element_quality`).

    Returns
    -------
    int
        Elements whose measure after the move is not positive relative to
        the orientation they had before.  An element degenerate before (zero
        measure, or below 1e-12 of the median) is not counted: the move did
        not invert it (:func:`element_quality` reports it before and after).
    """
    before = signed_measures(points_before, cells)
    if np.shape(points_before) != np.shape(points_after):
        raise InputError(f"points_after must be shaped like points_before, {np.shape(points_before)}, "
                         f"got {np.shape(points_after)}")
    after = signed_measures(points_after, cells)
    size = np.abs(before)
    valid = size > 1e-12 * (float(np.median(size)) if size.size else 0.0)
    return int(np.sum((np.sign(before) * after <= 0) & valid))


def warn_if_poor(quality, *, stacklevel: int = 2) -> bool:
    """Issue a :class:`~mkgrid.errors.PoorQualityWarning` if some angle is below :data:`SMALL_ANGLE`.

    Parameters
    ----------
    quality : CellQuality or ElementQuality
        A quality summary.
    stacklevel : int
        Passed to :func:`warnings.warn` (2: the caller of this function).

    Returns
    -------
    bool
        Whether the warning was issued.
    """
    if not quality.min_angle < SMALL_ANGLE:
        return False
    warnings.warn(f"poor cell shapes: smallest angle {quality.min_angle:.3g} degrees; "
                  f"{quality.small_angle_cells} of {quality.cells} cells have an angle below {SMALL_ANGLE:g} degrees",
                  PoorQualityWarning, stacklevel=stacklevel)
    return True
