"""The computational grid: N cells per side of the unit square or cube.

Array conventions (kept everywhere in mkgrid)
---------------------------------------------
* ``indexing="ij"``: axis ``k`` of every vertex array is the ``k``-th
  coordinate.
* Scalar vertex fields are shaped ``(N+1,)*d``; vector vertex fields
  (positions, gradients) are shaped ``(N+1,)*d + (d,)``; matrix fields
  (Hessians, controls) ``(N+1,)*d + (d, d)``.
* Vertex ``(i_1, ..., i_d)`` sits at ``x = h * (i_1, ..., i_d)``, ``h = 1/N``.
  Boundary vertices are unknowns too.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from itertools import combinations

import numpy as np

from .errors import InputError

__all__ = ["Grid", "reflect_into_box", "refine_cubic"]


@dataclass(frozen=True)
class Grid:
    """Uniform vertex grid of ``n`` cells per side on ``[0, 1]**dim``.

    Parameters
    ----------
    n : int
        Number of cells per side (``n >= 2``).
    dim : int
        Space dimension, 2 or 3.
    """

    n: int
    dim: int = 2

    def __post_init__(self):
        if isinstance(self.n, bool) or not isinstance(self.n, (int, np.integer)):
            raise InputError(f"n must be an integer number of cells, got {self.n!r}")
        if self.n < 2:
            raise InputError(f"n must be at least 2 cells per side, got n={self.n}")
        if self.dim not in (2, 3):
            raise InputError(f"dim must be 2 or 3, got dim={self.dim!r}")
        object.__setattr__(self, "n", int(self.n))

    @property
    def h(self) -> float:
        """Grid spacing ``1/N``."""
        return 1.0 / self.n

    @property
    def shape(self) -> tuple[int, ...]:
        """Shape of a scalar vertex field, ``(N+1,)*d``."""
        return (self.n + 1,) * self.dim

    @property
    def size(self) -> int:
        """Number of vertices ``(N+1)**d``."""
        return (self.n + 1) ** self.dim

    @property
    def pairs(self) -> tuple[tuple[int, int], ...]:
        """Coordinate pairs ``(k, l)``, ``k < l``, of the mixed derivatives."""
        return tuple(combinations(range(self.dim), 2))

    @cached_property
    def coordinates(self) -> tuple[np.ndarray, ...]:
        """The 1-D vertex coordinates along each axis."""
        x = np.linspace(0.0, 1.0, self.n + 1)
        return (x,) * self.dim

    @cached_property
    def points(self) -> np.ndarray:
        """Vertex positions, shaped ``(N+1,)*d + (d,)``."""
        return np.stack(np.meshgrid(*self.coordinates, indexing="ij"), axis=-1)

    @cached_property
    def cell_centres(self) -> np.ndarray:
        """Cell-centre positions, shaped ``(N,)*d + (d,)``."""
        c = (np.arange(self.n) + 0.5) * self.h
        return np.stack(np.meshgrid(*((c,) * self.dim), indexing="ij"), axis=-1)

    def boundary_normal_mask(self, k: int) -> np.ndarray:
        """Boolean vertex mask of the faces whose normal is axis ``k``."""
        idx = np.arange(self.n + 1)
        on = (idx == 0) | (idx == self.n)
        shape = [1] * self.dim
        shape[k] = self.n + 1
        return np.broadcast_to(on.reshape(shape), self.shape)

    def quadratic(self) -> np.ndarray:
        r"""The identity potential :math:`\tfrac12|x|^2` at the vertices."""
        return 0.5 * np.sum(self.points**2, axis=-1)

    def trapezoid_weights(self) -> np.ndarray:
        """Trapezoid-rule weights of the vertices (they sum to one)."""
        w1 = np.full(self.n + 1, self.h)
        w1[[0, -1]] *= 0.5
        w = w1
        for _ in range(self.dim - 1):
            w = np.multiply.outer(w, w1)
        return w

    def coarsened(self) -> Grid | None:
        """The grid with half as many cells, or ``None`` if ``n`` is odd or below 16 (coarse-to-fine stops there)."""
        if self.n % 2 or self.n < 16:
            return None
        return Grid(self.n // 2, self.dim)


def reflect_into_box(points: np.ndarray) -> np.ndarray:
    """Fold points into ``[0, 1]**d`` by even reflection across the faces (the extension the Neumann condition uses)."""
    x = np.mod(points, 2.0)
    return np.where(x > 1.0, 2.0 - x, x)


def refine_cubic(v: np.ndarray, odd_axes=()) -> np.ndarray:
    """Interpolate a vertex field from ``n`` to ``2n`` cells per side.

    Tensor-product 4-point cubic interpolation at the new midpoints (exact for
    cubics two or more cells away from the boundary; next to it the even
    reflection of the Neumann condition supplies the ghost value, or the odd
    one along ``odd_axes``, for a displacement component normal to those
    faces), so that second differences of the result are accurate: this is
    the initial guess of coarse-to-fine solves.
    """
    out = v
    for axis in range(v.ndim):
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
