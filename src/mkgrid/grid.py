"""The computational grid: the one place where geometry lives.

A :class:`Grid` is a box :math:`[a_1,b_1]\\times\\dots\\times[a_d,b_d]`
(``d`` = 2 or 3) cut into ``cells[k]`` equal cells along axis ``k``, of width
``spacing[k] = (b_k - a_k) / cells[k]``.  No other module assumes the unit box
or a single spacing: they ask the grid.

Array conventions (kept everywhere in mkgrid)
---------------------------------------------
* ``indexing="ij"``: axis ``k`` of every vertex array is the ``k``-th
  coordinate.
* Scalar vertex fields are shaped ``grid.shape = (N_1+1, ..., N_d+1)``;
  vector vertex fields (positions, gradients) ``grid.shape + (d,)``; matrix
  fields (Hessians, controls) ``grid.shape + (d, d)``.
* Vertex ``(i_1, ..., i_d)`` sits at ``x_k = a_k + i_k h_k`` (physical
  coordinates).  Boundary vertices are unknowns too.

Assumptions
-----------
* A single ``n`` on a box means ``n`` cells along its shortest side and cells as
  close to square (cubic) as whole numbers allow: ``N_k = round(n L_k / L_min)``.
* The unit box is the default; a box is given as ``((a_1, b_1), ..., (a_d, b_d))``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import cached_property
from itertools import combinations

import numpy as np

from .errors import InputError

__all__ = ["Grid", "as_box", "as_dim", "axis_scales", "check_vertices", "reflect_into_box", "refine_cubic", "UNIT"]

#: the unit interval, the default extent of every axis
UNIT = (0.0, 1.0)


#: a single n on a box gives square cells along the shortest side: where the box's aspect ratio makes more than this
#: many along an axis, the box is named (n itself too large is the memory check's, mkgrid.resources)
MAX_CELLS_PER_AXIS = 10**7


def as_dim(dim) -> int:
    """``dim`` checked to be the integer 2 or 3 (a NumPy integer too; not 2.0 or True), as a Python int."""
    if isinstance(dim, bool) or not isinstance(dim, (int, np.integer)) or dim not in (2, 3):
        raise InputError(f"dim must be 2 or 3, got dim={dim!r}")
    return int(dim)


def as_box(box, dim: int | None = None, *, name: str = "box") -> tuple[tuple[float, float], ...]:
    """Validate a box ``((a_1, b_1), ..., (a_d, b_d))`` (``None``: the unit box of ``dim``)."""
    if box is None:
        if dim is None:
            raise InputError(f"{name}: give a box or a dimension")
        return (UNIT,) * dim
    try:
        pairs = tuple((float(lo), float(hi)) for lo, hi in box)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a sequence of (low, high) pairs, one per axis, got {box!r}") from None
    if len(pairs) not in (2, 3):
        raise InputError(f"{name} must have 2 or 3 (low, high) pairs, got {len(pairs)}")
    if dim is not None and len(pairs) != dim:
        raise InputError(f"{name} has {len(pairs)} axes but dim={dim}")
    for k, (lo, hi) in enumerate(pairs):
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise InputError(f"{name} axis {k} is ({lo!r}, {hi!r}): the bounds must be finite")
        if not hi > lo:
            raise InputError(f"{name} axis {k} is ({lo!r}, {hi!r}): the upper bound must exceed the lower")
    return pairs


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _is_int(n) -> bool:
    return isinstance(n, (int, np.integer)) and not isinstance(n, bool)


class Grid:
    """Uniform vertex grid on a box, ``cells[k]`` cells along axis ``k``.

    Parameters
    ----------
    n : int or sequence of int
        Cells per axis (each ``>= 2``).  A single ``n`` means ``n`` cells along
        the box's shortest side and (as nearly as possible) square cells.
    dim : int, optional
        2 or 3; taken from ``n`` or ``box`` when they say, else 2.
    box : sequence of (low, high), optional
        The physical box; the unit square or cube by default.
    """

    def __init__(self, n, dim: int | None = None, box=None):
        if dim is not None:
            dim = as_dim(dim)
        if isinstance(n, np.ndarray) and n.ndim == 0:  # a 0-d array is its number
            n = n.item()
        if _is_int(n):
            n_seq = None
        elif isinstance(n, Sequence) and not isinstance(n, str) or isinstance(n, np.ndarray):
            n_seq = list(n)
            if not all(_is_int(c) for c in n_seq):
                raise InputError(f"n must be an integer or one integer per axis, got {n!r}")
            if len(n_seq) not in (2, 3):
                raise InputError(f"n must give 2 or 3 cell counts, got {len(n_seq)}")
            if dim is not None and len(n_seq) != dim:
                raise InputError(f"n gives {len(n_seq)} cell counts but dim={dim}")
        else:
            raise InputError(f"n must be an integer number of cells (or one per axis), got {n!r}")
        if dim is None:
            dim = len(n_seq) if n_seq is not None else (len(box) if box is not None and hasattr(box, "__len__")
                                                         else 2)
        box = as_box(box, dim)
        if n_seq is None:
            if n < 2:
                raise InputError(f"n must be at least 2 cells per side, got n={n}")
            lengths = [hi - lo for lo, hi in box]
            shortest = min(lengths)
            ratio = max(lengths) / shortest
            if int(n) <= MAX_CELLS_PER_AXIS < int(n) * ratio:  # the box's shape, not n, makes the count
                # named as the box's shape, not as the memory of a 300-digit cell count
                k = int(np.argmax(lengths))
                names = ", ".join(f"N{'XYZ'[j]}" for j in range(len(box)))
                raise InputError(f"box {box} has sides in the ratio {ratio:.3g} : 1, so n={int(n)} square cells "
                                 f"along its shortest side make {int(n) * ratio:.3g} along axis {k}; give one "
                                 f"count per axis, n=({names}) (cells need not be square)")
            n_seq = [max(int(n), int(round(int(n) * L / shortest))) for L in lengths]
        for k, c in enumerate(n_seq):
            if c < 2:
                raise InputError(f"n must be at least 2 cells along every axis, got {c} along axis {k}")
        object.__setattr__(self, "cells", tuple(int(c) for c in n_seq))
        object.__setattr__(self, "box", box)

    def __setattr__(self, name, value):
        if name in ("cells", "box"):
            raise AttributeError("Grid is immutable")
        object.__setattr__(self, name, value)

    def __eq__(self, other):
        return isinstance(other, Grid) and self.cells == other.cells and self.box == other.box

    def __hash__(self):
        return hash((self.cells, self.box))

    def __repr__(self):
        if self.is_unit:
            return f"Grid({self.cells})"
        return f"Grid({self.cells}, box={self.box})"

    # -- geometry ----------------------------------------------------------

    @property
    def dim(self) -> int:
        return len(self.cells)

    @property
    def is_unit(self) -> bool:
        """Whether the box is the unit square or cube."""
        return all(b == UNIT for b in self.box)

    @property
    def is_uniform(self) -> bool:
        """Whether every axis has the same number of cells and the same length (square or cubic cells)."""
        return len(set(self.cells)) == 1 and len({hi - lo for lo, hi in self.box}) == 1

    @cached_property
    def lower(self) -> np.ndarray:
        """Lower corner of the box (read-only)."""
        return _frozen(np.array([lo for lo, _ in self.box]))

    @cached_property
    def upper(self) -> np.ndarray:
        """Upper corner of the box (read-only)."""
        return _frozen(np.array([hi for _, hi in self.box]))

    @cached_property
    def lengths(self) -> np.ndarray:
        """Side lengths :math:`L_k = b_k - a_k` (read-only)."""
        return _frozen(self.upper - self.lower)

    @property
    def volume(self) -> float:
        """Volume (area) of the box."""
        return float(np.prod(self.lengths))

    @cached_property
    def spacing(self) -> np.ndarray:
        """Cell widths :math:`h_k = L_k / N_k`, one per axis (read-only)."""
        return _frozen(self.lengths / np.array(self.cells))

    @cached_property
    def cell_size(self) -> float:
        """The largest cell width (the ``h`` of error bounds and of "a fraction of a cell")."""
        return float(np.max(self.spacing))

    @property
    def cell_volume(self) -> float:
        return float(np.prod(self.spacing))

    @property
    def shape(self) -> tuple[int, ...]:
        """Shape of a scalar vertex field, ``(N_1+1, ..., N_d+1)``."""
        return tuple(c + 1 for c in self.cells)

    @property
    def size(self) -> int:
        """Number of vertices."""
        return math.prod(self.shape)

    @property
    def pairs(self) -> tuple[tuple[int, int], ...]:
        """Coordinate pairs ``(k, l)``, ``k < l``, of the mixed derivatives."""
        return tuple(combinations(range(self.dim), 2))

    @cached_property
    def coordinates(self) -> tuple[np.ndarray, ...]:
        """The 1-D vertex coordinates along each axis (end points exact)."""
        out = []
        for (lo, hi), c in zip(self.box, self.cells):
            x = lo + (hi - lo) * np.arange(c + 1) / c
            x[-1] = hi
            out.append(x)
        return tuple(out)

    @cached_property
    def points(self) -> np.ndarray:
        """Vertex positions, shaped ``grid.shape + (d,)`` (read-only)."""
        return _frozen(np.stack(np.meshgrid(*self.coordinates, indexing="ij"), axis=-1))

    @cached_property
    def cell_centres(self) -> np.ndarray:
        """Cell-centre positions, shaped ``cells + (d,)`` (read-only)."""
        c = [0.5 * (x[1:] + x[:-1]) for x in self.coordinates]
        return _frozen(np.stack(np.meshgrid(*c, indexing="ij"), axis=-1))

    def boundary_normal_mask(self, k: int) -> np.ndarray:
        """Boolean vertex mask of the faces whose normal is axis ``k``."""
        idx = np.arange(self.cells[k] + 1)
        on = (idx == 0) | (idx == self.cells[k])
        shape = [1] * self.dim
        shape[k] = self.cells[k] + 1
        return np.broadcast_to(on.reshape(shape), self.shape)

    def quadratic(self) -> np.ndarray:
        r"""The identity potential :math:`\tfrac12|x|^2` at the vertices (read-only, computed once per grid)."""
        return self._quadratic

    @cached_property
    def _quadratic(self) -> np.ndarray:
        # cached: every result and every frame of mkgrid.follow reads it (0.1 ms at 65^2 vertices)
        return _frozen(0.5 * np.sum(self.points**2, axis=-1))

    def trapezoid_weights(self) -> np.ndarray:
        """Trapezoid-rule weights of the vertices, normalised to sum to one (a mean over the box; read-only,
        computed once per grid)."""
        return self._trapezoid

    @cached_property
    def _trapezoid(self) -> np.ndarray:
        w = None
        for c in self.cells:
            w1 = np.full(c + 1, 1.0 / c)
            w1[[0, -1]] *= 0.5
            w = w1 if w is None else np.multiply.outer(w, w1)
        return _frozen(w)

    def contains(self, points: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """Boolean mask of the points (shape ``(..., d)``) in the closed box, ``tol`` relative to each side."""
        p = np.asarray(points, dtype=float)
        slack = tol * self.lengths
        return np.all((p >= self.lower - slack) & (p <= self.upper + slack), axis=-1)

    def with_cells(self, cells) -> Grid:
        """The same box with other cell counts."""
        return Grid(tuple(int(c) for c in cells), self.dim, self.box)

    def coarsenable_axes(self, minimum: int = 16) -> tuple[int, ...]:
        """Axes whose cell count is even and at least ``minimum`` (halving them keeps the vertices nested)."""
        return tuple(k for k, c in enumerate(self.cells) if c % 2 == 0 and c >= minimum)

    def coarsened(self) -> Grid | None:
        """The next coarser grid of coarse-to-fine solves, or ``None`` when no axis can be halved.

        Every coarsenable axis (:meth:`coarsenable_axes`: even, at least 16
        cells) is halved; once an axis runs out the others go on alone
        (semi-coarsening: the stencils and controls handle unequal cells).
        """
        axes = self.coarsenable_axes()
        if not axes:
            return None
        return self.with_cells(tuple(c // 2 if k in axes else c for k, c in enumerate(self.cells)))

    # -- unit coordinates ---------------------------------------------------

    def to_unit(self, points: np.ndarray) -> np.ndarray:
        """Affine map of physical points onto the unit box (``(x - a) / L``)."""
        return (np.asarray(points, dtype=float) - self.lower) / self.lengths

    def from_unit(self, points: np.ndarray) -> np.ndarray:
        """Affine map of unit-box points onto the physical box."""
        return self.lower + np.asarray(points, dtype=float) * self.lengths


def check_vertices(vertices) -> np.ndarray:
    """A vertex array shaped ``(N1+1, N2+1, 2)`` or ``(N1+1, N2+1, N3+1, 3)``, finite, as floats; else an
    :class:`InputError` naming the shape or how many values are not finite."""
    v = np.asarray(vertices, dtype=float)
    if v.ndim not in (3, 4) or v.shape[-1] != v.ndim - 1:
        raise InputError(f"vertices must be shaped (N1+1, N2+1, 2) or (N1+1, N2+1, N3+1, 3), got shape {v.shape}")
    if min(v.shape[:-1]) < 2:
        raise InputError(f"vertices must have at least 2 vertices along every axis, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise InputError(f"vertices contain {int(np.sum(~np.isfinite(v)))} non-finite values")
    return v


def axis_scales(spacing) -> np.ndarray:
    r"""The scales :math:`s_k = h_k/\bar h` of cell widths :math:`h_k` (:math:`\bar h` their geometric mean,
    so :math:`\prod_k s_k = 1`); all ones for square cells.  A stencil is monotone on unequal cells exactly when
    :math:`S^{-1}AS^{-1}` is diagonally dominant (:mod:`mkgrid.stencils`)."""
    hs = np.asarray(spacing, dtype=float)
    return hs / np.exp(np.mean(np.log(hs)))


def reflect_into_box(points: np.ndarray, lower=None, upper=None) -> np.ndarray:
    """Fold points into the box ``[lower, upper]`` (default ``[0, 1]**d``) by even reflection across its faces
    (the extension the Neumann condition uses)."""
    if lower is not None:
        return lower + (upper - lower) * reflect_into_box((points - lower) / (upper - lower))
    x = np.mod(points, 2.0)
    return np.where(x > 1.0, 2.0 - x, x)


def refine_cubic(v: np.ndarray, odd_axes=(), axes=None) -> np.ndarray:
    """Interpolate a vertex field from ``n`` to ``2n`` cells along ``axes`` (default: every axis).

    Tensor-product 4-point cubic interpolation at the new midpoints (exact for
    cubics two or more cells away from the boundary; next to it the even
    reflection of the Neumann condition supplies the ghost value, or the odd
    one along ``odd_axes``, for a displacement component normal to those
    faces), so that second differences of the result are accurate: this is
    the initial guess of coarse-to-fine solves.
    """
    out = v
    for axis in range(v.ndim) if axes is None else axes:
        n = out.shape[axis]
        pad = [(0, 0)] * out.ndim
        pad[axis] = (1, 1)
        p = np.pad(out, pad, mode="reflect", reflect_type="odd" if axis in odd_axes else "even")
        taps = [np.take(p, np.arange(j, j + n - 1), axis=axis) for j in range(4)]
        mid = (-taps[0] + 9 * taps[1] + 9 * taps[2] - taps[3]) / 16.0
        shape = list(out.shape)
        shape[axis] = 2 * n - 1
        fine = np.empty(shape)
        sl = [slice(None)] * out.ndim
        sl[axis] = slice(0, None, 2)
        fine[tuple(sl)] = out
        sl[axis] = slice(1, None, 2)
        fine[tuple(sl)] = mid
        out = fine
    return out
