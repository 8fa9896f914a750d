r"""A posteriori estimate of the maximum vertex error from the next coarser solution.

The coarse-to-fine solve leaves the solution on :math:`N/2` cells beside the one
on :math:`N` (where it does not -- a small or odd :math:`N`, Algorithm 1, a
start from a given potential -- it is solved for the estimate).  The coarse
map is interpolated at every fine reference vertex (tensor 4-point cubic
interpolation of each displacement component, one-sided next to the faces;
tensor cubic splines where :math:`N` is odd), and

.. math::

    \eta = \tfrac13 \max_i |x'_N(x_i) - I x'_{N/2}(x_i)| ,

the Richardson estimate of a second-order error.  Measured against exact maps
(``tests/test_estimate.py``) the ratio of :math:`\eta` to the true maximum
vertex error lies in [1.07, 1.83] for the smooth exact maps at N = 8 ... 128
(2-D and 3-D) and in [0.74, 1.48] for the ramps 1 + Kx (K = 1 ... 1000,
N = 16 ... 256), whose square-root boundary layer, thinner than a cell for
K >= 20, makes the error fall like :math:`h^{1/2}` only: there the
interpolation error of the coarse map adds to the difference and keeps the
estimate honest.  Comparing at the common
vertices only (ratios down to 0.36 on the ramps, whose largest error sits at
vertex 1) or fitting the observed order from a third level (ratios 9-12 on
the pre-asymptotic grids N = 8, 32 of the smooth maps, where the error does
not yet decrease monotonically) were tried and rejected
(``docs/scripts/hard_density_choices.py``).

This is an estimate, not a bound.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._optional import available
from ..grid import Grid

__all__ = ["ErrorEstimate", "estimate_error"]


@dataclass(frozen=True)
class ErrorEstimate:
    """Estimated maximum vertex error (physical units) and the cells per axis of the coarse grid it came from.

    ``axis_errors`` holds the estimate of each coordinate's error (``error`` is their largest, or, where a loose
    tolerance adds its iteration error, the largest discretisation error plus the largest iteration error): on
    cells of unequal widths the error is a fraction of the cell along its own axis (:meth:`in_cells`).
    """

    error: float
    coarse_cells: tuple
    axis_errors: tuple = ()

    @property
    def coarse_n(self) -> int:
        """Cells along the coarse grid's most coarsely resolved axis."""
        return min(self.coarse_cells)

    def in_cells(self, spacing) -> float:
        """The largest estimated error of a coordinate as a fraction of the cell width along its axis (without
        per-axis errors: ``error`` over the widest cell).  Why per axis: on 64 x 4 cells a layer across x with an
        error of half an x-cell was a 30th of the widest cell, and passed as resolved."""
        h = np.asarray(spacing, dtype=float)
        if len(self.axis_errors) == h.size:
            return float(np.max(np.asarray(self.axis_errors) / h))
        return self.error / float(np.max(h))

    def as_dict(self) -> dict:
        return {"estimated_error": self.error, "estimate_coarse_n": self.coarse_n,
                "estimate_coarse_cells": list(self.coarse_cells), "estimate_axis_errors": list(self.axis_errors)}


def _grid(shape_or_grid, d: int) -> Grid:
    """A grid given, or the unit-box grid of a vertex array's shape."""
    if isinstance(shape_or_grid, Grid):
        return shape_or_grid
    return Grid(tuple(int(c) - 1 for c in shape_or_grid[:d]), d)


def _refine_one_sided(w: np.ndarray, axes: int | None = None) -> np.ndarray:
    """4-point cubic interpolation to the midpoints, one-sided in the first and last interval (no reflection),
    along the first ``axes`` axes (default all); compiled where numba is installed
    (:func:`mkgrid._cellkernels.refine_one_sided`, equal bit for bit), this the reference."""
    axes = w.ndim if axes is None else axes
    if available("numba") and all(w.shape[k] >= 4 for k in range(axes)):
        from .._cellkernels import refine_one_sided

        return refine_one_sided(w, axes)
    return _refine_one_sided_numpy(w, axes)


def _refine_one_sided_numpy(w: np.ndarray, axes: int) -> np.ndarray:
    out = w
    for axis in range(axes):
        a = np.moveaxis(out, axis, 0)
        n = a.shape[0]
        mid = np.empty((n - 1,) + a.shape[1:])
        mid[1:-1] = (-a[:-3] + 9 * a[1:-2] + 9 * a[2:-1] - a[3:]) / 16.0
        mid[0] = (5 * a[0] + 15 * a[1] - 5 * a[2] + a[3]) / 16.0
        mid[-1] = (5 * a[-1] + 15 * a[-2] - 5 * a[-3] + a[-4]) / 16.0
        fine = np.empty((2 * n - 1,) + a.shape[1:])
        fine[0::2], fine[1::2] = a, mid
        out = np.moveaxis(fine, 0, axis)
    return out


def _axis(x: np.ndarray, k: int, d: int) -> np.ndarray:
    """The 1-D coordinates ``x`` of axis ``k`` shaped to broadcast over a ``d``-dimensional vertex field."""
    shape = [1] * d
    shape[k] = x.size
    return x.reshape(shape)


def interpolate_map(coarse: np.ndarray, n, coarse_grid: Grid | None = None) -> np.ndarray:
    """The coarse grid's vertices, as a map of the reference box, interpolated at the vertices of a finer grid.

    Parameters
    ----------
    coarse : ndarray, shape ``coarse_grid.shape + (d,)``
        Moved vertices of the coarse grid.
    n : int or Grid
        The target grid (an int: that many cells per side of the unit box).
    coarse_grid : Grid, optional
        The coarse grid (default: the unit box with the array's cell counts).

    Returns
    -------
    ndarray, shape ``fine.shape + (d,)``
    """
    d = coarse.shape[-1]
    cg = _grid(coarse.shape if coarse_grid is None else coarse_grid, d)
    fg = n if isinstance(n, Grid) else Grid(int(n), d, cg.box)
    if all(f == 2 * c and c >= 3 for f, c in zip(fg.cells, cg.cells)):
        # every component at once (the same arithmetic per component); the points from the 1-D coordinates
        displacement = np.array(coarse, dtype=float)
        for k in range(d):
            displacement[..., k] -= _axis(cg.coordinates[k], k, d)
        out = _refine_one_sided(displacement, axes=d)
        for k in range(d):
            out[..., k] += _axis(fg.coordinates[k], k, d)
        return out
    displacement = coarse - cg.points
    from scipy.interpolate import RegularGridInterpolator

    method = "cubic" if min(cg.cells) >= 3 else "linear"
    ref = np.clip(fg.points, cg.lower, cg.upper)
    out = [RegularGridInterpolator(cg.coordinates, displacement[..., k], method=method)(ref) for k in range(d)]
    return fg.points + np.stack(out, axis=-1)


def estimate_error(fine: np.ndarray, coarse: np.ndarray, fine_grid: Grid | None = None,
                   coarse_grid: Grid | None = None) -> ErrorEstimate:
    """Richardson estimate of the fine grid's maximum vertex error (module notes).

    Parameters
    ----------
    fine, coarse : ndarray
        Moved vertices on ``n`` and about ``n/2`` cells per axis.
    fine_grid, coarse_grid : Grid, optional
        Their grids (default: the unit box with the arrays' cell counts).

    Returns
    -------
    ErrorEstimate
    """
    d = fine.shape[-1]
    fg = _grid(fine.shape if fine_grid is None else fine_grid, d)
    cg = _grid(coarse.shape if coarse_grid is None else coarse_grid, d)
    per_axis = np.abs(fine - interpolate_map(coarse, fg, cg)).reshape(-1, d).max(axis=0) / 3.0
    return ErrorEstimate(float(per_axis.max()), cg.cells, tuple(float(e) for e in per_axis))
