r"""Grid-quality diagnostics of Section 4.1.

* Global displacement (4.1): :math:`\mathbf d = \sum_{\text{vertices}}
  \|x' - x\|^2 h^d`, summed over all :math:`(N+1)^d` vertices, reported as
  :math:`\mathbf d^{1/n}`.
* Numerical Jacobian (4.2)/(4.3): per cell, :math:`\partial x'_a/\partial x_b`
  is the mean over the cell's :math:`2^{d-1}` edges along axis :math:`b` of the
  edge difference of :math:`x'_a`, divided by :math:`h`, and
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
* Vertices outside the box: any coordinate below 0 or above 1 (by more than
  ``1e-12``).
* Equidistribution error (4.5): :math:`\left(\sum_{\text{cells}}
  |\mathbf J_{num} - \mathbf J'|^2 h^d\right)^{1/n}`, with its :math:`1/n`
  power as printed.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from itertools import product

import numpy as np

from .controls import _det  # closed-form 2x2 / 3x3 determinants: numpy's batched LU is 20x slower

__all__ = ["Diagnostics", "cell_jacobian", "corner_jacobians", "cell_centres", "global_displacement",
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


def cell_jacobian(vertices: np.ndarray) -> np.ndarray:
    r"""Numerical Jacobian determinant :math:`\mathbf J_{num}` of every cell, (4.2)/(4.3).

    Parameters
    ----------
    vertices : ndarray, shape ``(N+1,)*d + (d,)``
        Deformed vertex positions :math:`x'`.

    Returns
    -------
    ndarray, shape ``(N,)*d``
    """
    d = vertices.shape[-1]
    n = vertices.shape[0] - 1
    J = np.stack([_edge_mean(vertices, b) * n for b in range(d)], axis=-1)  # [..., a, b]
    return _det(J)


def corner_jacobians(vertices: np.ndarray) -> np.ndarray:
    r"""Jacobian determinants at the :math:`2^d` corners of every cell.

    At corner :math:`c \in \{0,1\}^d` of a cell the edge vectors to the
    :math:`d` neighbouring corners, each oriented along :math:`+x_k`
    (:math:`e_k = (1-2c_k)(x'_{c \oplus e_k} - x'_c)`), form a matrix whose
    determinant, divided by :math:`h^d`, is positive for a positively
    oriented corner (1 for the identity map).

    Parameters
    ----------
    vertices : ndarray, shape ``(N+1,)*d + (d,)``

    Returns
    -------
    ndarray, shape ``(2**d,) + (N,)*d``
    """
    d = vertices.shape[-1]
    n = vertices.shape[0] - 1
    out = []
    for corner in product((0, 1), repeat=d):
        base = tuple(slice(c, vertices.shape[k] - 1 + c) for k, c in enumerate(corner))
        p0 = vertices[base]
        edges = []
        for k in range(d):
            other = list(corner)
            other[k] = 1 - other[k]
            sl = tuple(slice(c, vertices.shape[j] - 1 + c) for j, c in enumerate(other))
            edges.append((1 - 2 * corner[k]) * (vertices[sl] - p0) * n)
        out.append(_det(np.stack(edges, axis=-1)))
    return np.stack(out)


def outside_vertices(vertices: np.ndarray, tol: float = 1e-12) -> int:
    """Number of vertices with a coordinate outside ``[0, 1]`` (by more than ``tol``) or not finite."""
    inside = np.all((vertices >= -tol) & (vertices <= 1.0 + tol), axis=-1)
    return int(np.sum(~inside))


def cell_centres(vertices: np.ndarray) -> np.ndarray:
    """Mean of the :math:`2^d` deformed vertices of every cell."""
    d = vertices.shape[-1]
    acc = 0.0
    for corner in product((0, 1), repeat=d):
        sl = tuple(slice(c, vertices.shape[k] - 1 + c) for k, c in enumerate(corner))
        acc = acc + vertices[sl]
    return acc / 2**d


def global_displacement(vertices: np.ndarray, reference: np.ndarray) -> float:
    r"""Global displacement (4.1), :math:`\sum \|x'-x\|^2 h^d` over all vertices."""
    d = vertices.shape[-1]
    h = 1.0 / (vertices.shape[0] - 1)
    return float(np.sum((vertices - reference) ** 2) * h**d)


def equidistribution_error(jacobian: np.ndarray, target: np.ndarray) -> float:
    r"""Equidistribution error (4.5), :math:`(\sum |J_{num}-J'|^2 h^d)^{1/n}`."""
    d = jacobian.ndim
    h = 1.0 / jacobian.shape[0]
    return float((np.sum((jacobian - target) ** 2) * h**d) ** (1.0 / d))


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


def diagnose(vertices: np.ndarray, reference: np.ndarray, density) -> tuple[Diagnostics, np.ndarray, np.ndarray]:
    """All diagnostics of a grid for a unit-mass ``density``.

    Returns
    -------
    diagnostics : Diagnostics
    jacobian : ndarray, shape ``(N,)*d``
        :math:`\\mathbf J_{num}` per cell.
    target : ndarray, shape ``(N,)*d``
        :math:`\\mathbf J'` per cell.
    """
    d = vertices.shape[-1]
    J = cell_jacobian(vertices)
    corners = corner_jacobians(vertices).min(axis=0)
    centres = np.clip(cell_centres(vertices), 0.0, 1.0)
    target = 1.0 / density(centres)
    disp = global_displacement(vertices, reference)
    diag = Diagnostics(
        error=equidistribution_error(J, target),
        displacement=disp,
        displacement_root=disp ** (1.0 / d),
        min_jacobian=float(J.min()),
        max_jacobian=float(J.max()),
        max_jacobian_error=float(np.max(np.abs(J - target))),
        tangled_cells=int(np.sum(~(corners > 0))),
        min_corner_jacobian=float(corners.min()),
        outside_vertices=outside_vertices(vertices),
    )
    return diag, J, target
