r"""Grid-quality diagnostics of Section 4.1.

All quantities are in physical units: on a box with cell widths
:math:`h_k`, :math:`h^d` below is the cell volume :math:`\prod_k h_k` and a
difference along axis :math:`b` is divided by :math:`h_b`; on the unit box
with :math:`N` cells per side they are the thesis's.  Functions given a bare
vertex array assume the unit box; pass ``spacing`` (or ``box``) otherwise.

* Global displacement (4.1): :math:`\mathbf d = \sum_{\text{vertices}}
  \|x' - x\|^2 h^d`, summed over all vertices, reported as
  :math:`\mathbf d^{1/n}`.
* Numerical Jacobian (4.2)/(4.3): per cell, :math:`\partial x'_a/\partial x_b`
  is the mean over the cell's :math:`2^{d-1}` edges along axis :math:`b` of the
  edge difference of :math:`x'_a`, divided by :math:`h_b`, and
  :math:`\mathbf J_{num}` is the determinant of that :math:`d\times d` matrix.
  In 2-D this is the four-point formula (4.2), equal to the area of the
  deformed quadrilateral over :math:`h^2`.  In 3-D the printed (4.3) repeats
  some factors (e.g. :math:`\frac{\Delta z'}{\Delta x}` twice in one term); the
  determinant of the :math:`3\times 3` difference matrix is meant and used.
* Target Jacobian (4.4): :math:`\mathbf J' = \rho(x)/\rho'(x')` at the cell
  centre, with :math:`x'` the mean of the cell's deformed vertices and
  :math:`\rho'` the unit-mass density.
* Tangling: a cell is tangled when the Jacobian determinant of any of its
  :math:`2^d` corners (the edge vectors from that corner, oriented along the
  axes) is not positive -- a quadrilateral or hexahedron is valid, and so
  are the triangles or tetrahedra it is split into, only if every corner is
  positively oriented.  The edge-mean :math:`\mathbf J_{num}` can stay
  positive on a bow-tie cell, so it is not used for this test.
* Vertices outside the box: any coordinate outside the box (by more than
  ``1e-12`` of its side).
* Equidistribution error (4.5): :math:`\left(\sum_{\text{cells}}
  |\mathbf J_{num} - \mathbf J'|^2 h^d\right)^{1/n}`, with its :math:`1/n`
  power as printed.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from itertools import product

import numpy as np

from ._optional import available
from .controls import _det  # closed-form 2x2 / 3x3 determinants: numpy's batched LU is 20x slower

__all__ = ["Diagnostics", "cell_mass_error", "cell_jacobian", "corner_jacobians", "cell_centres", "global_displacement",
           "equidistribution_error", "outside_vertices", "diagnose"]


def _edge_mean(vertices: np.ndarray, b: int) -> np.ndarray:
    """Mean over the cell's edges along axis ``b`` of the edge differences."""
    d = vertices.shape[-1]
    diff = np.diff(vertices, axis=b)
    for a in range(d):
        if a != b:
            sl0 = [slice(None)] * (d + 1)
            sl1 = [slice(None)] * (d + 1)
            sl0[a], sl1[a] = slice(None, -1), slice(1, None)
            diff = 0.5 * (diff[tuple(sl0)] + diff[tuple(sl1)])
    return diff


def _spacing(vertices: np.ndarray, spacing) -> np.ndarray:
    """Cell widths: given, or those of the unit box for the vertex array's shape."""
    d = vertices.shape[-1]
    if spacing is None:
        return 1.0 / (np.array(vertices.shape[:d]) - 1.0)
    return np.broadcast_to(np.asarray(spacing, dtype=float), (d,))


def cell_jacobian(vertices: np.ndarray, spacing=None) -> np.ndarray:
    r"""Numerical Jacobian determinant :math:`\mathbf J_{num}` of every cell, (4.2)/(4.3).

    Parameters
    ----------
    vertices : ndarray, shape ``(N+1,)*d + (d,)``
        Deformed vertex positions :math:`x'`.
    spacing : sequence of float, optional
        Cell widths of the reference grid (default: the unit box).

    Returns
    -------
    ndarray, shape ``(N,)*d``
    """
    d = vertices.shape[-1]
    h = _spacing(vertices, spacing)
    J = np.stack([_edge_mean(vertices, b) / h[b] for b in range(d)], axis=-1)  # [..., a, b]
    return _det(J)


def corner_jacobians(vertices: np.ndarray, spacing=None) -> np.ndarray:
    r"""Jacobian determinants at the :math:`2^d` corners of every cell.

    At corner :math:`c \in \{0,1\}^d` of a cell the edge vectors to the
    :math:`d` neighbouring corners, each oriented along :math:`+x_k`
    (:math:`e_k = (1-2c_k)(x'_{c \oplus e_k} - x'_c)`), form a matrix whose
    determinant, divided by the cell volume, is positive for a positively
    oriented corner (1 for the identity map).

    Parameters
    ----------
    vertices : ndarray, shape ``(N+1,)*d + (d,)``

    Returns
    -------
    ndarray, shape ``(2**d,) + (N,)*d``
    """
    d = vertices.shape[-1]
    h = _spacing(vertices, spacing)
    out = []
    for corner in product((0, 1), repeat=d):
        base = tuple(slice(c, vertices.shape[k] - 1 + c) for k, c in enumerate(corner))
        p0 = vertices[base]
        edges = []
        for k in range(d):
            other = list(corner)
            other[k] = 1 - other[k]
            sl = tuple(slice(c, vertices.shape[j] - 1 + c) for j, c in enumerate(other))
            edges.append((1 - 2 * corner[k]) * (vertices[sl] - p0) / h[k])
        out.append(_det(np.stack(edges, axis=-1)))
    return np.stack(out)


def _min_corner_jacobian(vertices: np.ndarray, spacing=None) -> np.ndarray:
    """Per cell, the smallest of its :func:`corner_jacobians` (compiled where numba is installed)."""
    if available("numba"):
        from ._cellkernels import min_corner_jacobian

        return min_corner_jacobian(vertices, _spacing(vertices, spacing))
    return corner_jacobians(vertices, spacing).min(axis=0)


def outside_vertices(vertices: np.ndarray, tol: float = 1e-12, box=None) -> int:
    """Number of vertices with a coordinate outside the box (default ``[0, 1]^d``; by more than ``tol`` of a side)
    or not finite."""
    d = vertices.shape[-1]
    box = box or ((0.0, 1.0),) * d
    lo = np.array([a for a, _ in box], dtype=float)
    hi = np.array([b for _, b in box], dtype=float)
    slack = tol * (hi - lo)
    if available("numba"):
        from ._cellkernels import count_outside

        return int(count_outside(np.ascontiguousarray(vertices, dtype=float).reshape(-1, d), lo - slack, hi + slack))
    inside = np.all((vertices >= lo - slack) & (vertices <= hi + slack), axis=-1)
    return int(np.sum(~inside))


def cell_centres(vertices: np.ndarray) -> np.ndarray:
    """Mean of the :math:`2^d` deformed vertices of every cell."""
    d = vertices.shape[-1]
    acc = 0.0
    for corner in product((0, 1), repeat=d):
        sl = tuple(slice(c, vertices.shape[k] - 1 + c) for k, c in enumerate(corner))
        acc = acc + vertices[sl]
    return acc / 2**d


def global_displacement(vertices: np.ndarray, reference: np.ndarray, spacing=None) -> float:
    r"""Global displacement (4.1), :math:`\sum \|x'-x\|^2 h^d` over all vertices (:math:`h^d` the cell volume)."""
    return float(np.sum((vertices - reference) ** 2) * np.prod(_spacing(vertices, spacing)))


#: cells per slab of :func:`cell_mass_error` (its Gauss points and Jacobians stay a few MB)
_MASS_SLAB = 1 << 16


def cell_mass_error(vertices: np.ndarray, density, volume: float, *, compiled: bool | None = None) -> float:
    r"""Relative error of the moved cells' tensor Gauss quadrature of ``density``: a test of resolution.

    Parameters
    ----------
    vertices : ndarray, shape ``(N_1+1, ..., N_d+1, d)``
        An untangled grid that tiles its box (boundary vertices on the faces).
    density : callable
        :math:`\rho'` at points ``(..., d)`` (a :class:`~mkgrid.density.Density`).
    volume : float
        :math:`\int_\Omega \rho'`, the exact mass (the box's volume for the unit-mean density a solve uses).
    compiled : bool, optional
        Gauss points and Jacobians by :func:`mkgrid._cellkernels.gauss_cells` (default where numba is
        installed), else NumPy (the reference; the same values to rounding).

    Returns
    -------
    float
        :math:`\bigl(\sum_c \sum_g w_g\,\rho'(x_c(\xi_g))\,\det Dx_c(\xi_g) - V\bigr) / V` with the multilinear
        map :math:`x_c` of each cell and the :math:`2^d` Gauss points :math:`\xi_g` of the reference cube.

    Notes
    -----
    The cells tile the box, so the exact sum is :math:`V` and the result is the quadrature's error alone:
    fourth order where the cells resolve :math:`\rho'` (measured 2026-12-14 on converged grids: 3e-5 to 4e-4 for
    Examples 1-3 and a contrast-100 corner peak at 16^2, 1e-6 to 1e-4 at 32^2 and 64^2), but of the size of the
    mass a feature holds where it falls between the Gauss points (a peak of 3 % of the mass, a seventh of a cell
    wide: -2.1e-2 at 16^2, where the estimate from the grid of half the cells, which misses it too, said 2e-5).
    """
    d = vertices.shape[-1]
    g = (0.5 - 0.5 / math.sqrt(3.0), 0.5 + 0.5 / math.sqrt(3.0))
    subsets = list(product(range(2), repeat=d))  # S as indicator tuples; also the corners o
    gauss = list(product(g, repeat=d))
    cells = vertices.shape[0] - 1
    per = max(1, _MASS_SLAB // max(1, math.prod(m - 1 for m in vertices.shape[1:-1])))
    total = 0.0
    if compiled is None:
        compiled = available("numba")
    if compiled:
        from . import _cellkernels
    for s0 in range(0, cells, per):
        s1 = min(cells, s0 + per)
        if compiled:
            points, det = _cellkernels.gauss_cells(vertices[s0:s1 + 1], g)
            total += float(np.sum(np.asarray(density(points)) * det)) / 2**d
            continue
        C = {o: vertices[(slice(s0 + o[0], s1 + o[0]),) + tuple(slice(o[k], vertices.shape[k] - 1 + o[k])
                                                                 for k in range(1, d))] for o in subsets}
        # the multilinear map x(xi) = sum_S c_S prod_{k in S} xi_k, c_S = sum_{T <= S} (-1)^{|S - T|} C_T
        coef = {S: sum((-1) ** (sum(S) - sum(T)) * C[T] for T in subsets if all(t <= u for t, u in zip(T, S)))
                for S in subsets}
        points = np.empty((len(gauss),) + C[subsets[0]].shape)
        det = np.empty(points.shape[:-1])
        for q, xi in enumerate(gauss):
            points[q] = sum(math.prod(xi[k] for k in range(d) if S[k]) * coef[S] for S in subsets)
            cols = [sum(math.prod(xi[j] for j in range(d) if S[j] and j != k) * coef[S] for S in subsets if S[k])
                    for k in range(d)]
            if d == 2:
                det[q] = cols[0][..., 0] * cols[1][..., 1] - cols[0][..., 1] * cols[1][..., 0]
            else:
                det[q] = np.einsum("...i,...i->...", cols[0], np.cross(cols[1], cols[2]))
        # one call of the density for all Gauss points of the slab
        total += float(np.sum(np.asarray(density(points)) * det)) / 2**d
    return (total - volume) / volume


def equidistribution_error(jacobian: np.ndarray, target: np.ndarray, spacing=None) -> float:
    r"""Equidistribution error (4.5), :math:`(\sum |J_{num}-J'|^2 h^d)^{1/n}` (:math:`h^d` the cell volume)."""
    d = jacobian.ndim
    h = 1.0 / np.array(jacobian.shape, dtype=float) if spacing is None else np.asarray(spacing, dtype=float)
    with np.errstate(over="ignore"):  # a failed solve's wild grid: the error is then inf, and reported so
        return float((np.sum((jacobian - target) ** 2) * np.prod(np.broadcast_to(h, (d,)))) ** (1.0 / d))


@dataclass(frozen=True)
class Diagnostics:
    """Diagnostics of one generated grid."""

    error: float
    displacement: float
    displacement_root: float
    min_jacobian: float
    max_jacobian: float
    max_jacobian_error: float
    tangled_cells: int
    min_corner_jacobian: float
    outside_vertices: int

    def as_dict(self) -> dict:
        return asdict(self)


def diagnose(vertices: np.ndarray, reference: np.ndarray, density,
             grid=None) -> tuple[Diagnostics, np.ndarray, np.ndarray]:
    """All diagnostics of a grid for a mean-one ``density`` on ``grid`` (default: the unit box).

    Returns
    -------
    diagnostics : Diagnostics
    jacobian : ndarray, shape ``(N,)*d``
        :math:`\\mathbf J_{num}` per cell.
    target : ndarray, shape ``(N,)*d``
        :math:`\\mathbf J'` per cell.
    """
    d = vertices.shape[-1]
    spacing = None if grid is None else grid.spacing
    box = None if grid is None else grid.box
    lo, hi = (0.0, 1.0) if grid is None else (grid.lower, grid.upper)
    if d == 2 and available("numba"):  # the cells' three quantities in one compiled pass, the same arithmetic
        from ._cellkernels import diagnose_2d

        J, corners, centres = diagnose_2d(np.ascontiguousarray(vertices, dtype=float), _spacing(vertices, spacing),
                                          np.broadcast_to(np.asarray(lo, dtype=float), (2,)),
                                          np.broadcast_to(np.asarray(hi, dtype=float), (2,)))
    else:
        J = cell_jacobian(vertices, spacing)
        corners = _min_corner_jacobian(vertices, spacing)
        centres = np.clip(cell_centres(vertices), lo, hi)
    target = 1.0 / density(centres)
    disp = global_displacement(vertices, reference, spacing)
    diag = Diagnostics(
        error=equidistribution_error(J, target, spacing),
        displacement=disp,
        displacement_root=disp ** (1.0 / d),
        min_jacobian=float(J.min()),
        max_jacobian=float(J.max()),
        max_jacobian_error=float(np.max(np.abs(J - target))),
        tangled_cells=int(np.sum(~(corners > 0))),
        min_corner_jacobian=float(corners.min()),
        outside_vertices=outside_vertices(vertices, box=box),
    )
    return diag, J, target
