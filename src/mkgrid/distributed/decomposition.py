r"""Blocks of a vertex grid with a ghost layer, each a :class:`~mkgrid.grid.Grid` of its own (no MPI, no PETSc).

A rank owns a box of vertices ``[lo, hi)`` (per axis) of the global grid.  With
a ghost layer of :data:`GHOST_WIDTH` vertices, clipped at the box (nothing lies
outside it), the ghosted block is again a uniform grid on a sub-box with the
same spacing, and the serial :class:`~mkgrid.solvers.problem.Problem` runs on it
unchanged: where the block reaches the box its edge *is* the box's face and the
kernels reflect there as on the whole grid; at an edge inside the box the rows
of the ghost layer are wrong (reflected where the true grid goes on), but no
owned row reads them.

Why a width of 3, per owned vertex :math:`i` (``tests/test_decomposition.py``
checks the width, and that 2 is not enough):

* the second differences and the moved vertex :math:`x'_i` read :math:`v`
  within distance 1 (the box stencil);
* the screening of the dual-cell average (:meth:`~mkgrid.averaging.DualCellAverage._screened`)
  marks a vertex from the second differences of :math:`\rho'(x'_j)` over its
  axis neighbours :math:`j` and then grows the mark by one vertex: the mark of
  :math:`i` reads :math:`\rho'(x'_j)` within distance 2, so :math:`v` within 3;
* the Newton matrix's row :math:`i` holds the controls, drift and control
  correction of :math:`i` only, on columns within distance 1.

The sub-grid keeps the global grid's coordinates and spacing bit for bit
(:func:`sub_grid`), so the kernels do the same arithmetic on every owned row as
on the whole grid: the owned rows agree exactly, not only to rounding.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..grid import Grid

__all__ = ["GHOST_WIDTH", "Block", "sub_grid", "split_axis", "blocks"]

#: the ghost layer of a block, in vertices (module notes)
GHOST_WIDTH = 3


def sub_grid(grid: Grid, lo, hi) -> Grid:
    """The vertices ``[lo, hi)`` of ``grid`` (per axis, at least 3 along each) as a grid of their own.

    Its box runs from the first to the last of those vertices, and it carries
    the global grid's 1-D coordinates and spacing exactly (a sub-box's
    ``(b - a) / N`` would differ from the global spacing in the last bits).
    """
    lo, hi = tuple(int(i) for i in lo), tuple(int(i) for i in hi)
    if any(b - a < 3 for a, b in zip(lo, hi)):
        raise ValueError(f"a sub-grid needs at least 3 vertices along every axis, got [{lo}, {hi})")
    coords = tuple(np.array(x[a:b]) for x, a, b in zip(grid.coordinates, lo, hi))
    sub = Grid(tuple(b - a - 1 for a, b in zip(lo, hi)), grid.dim,
               tuple((float(x[0]), float(x[-1])) for x in coords))
    # the cached properties the kernels read, pinned to the global values (Grid caches them in its __dict__)
    sub.__dict__["coordinates"] = coords
    sub.__dict__["spacing"] = grid.spacing
    return sub


@dataclass(frozen=True)
class Block:
    """The owned vertices ``[lo, hi)`` of ``grid`` and their ghost layer of ``width`` vertices.

    Attributes (all per axis, in global vertex indices unless said otherwise)
    -------------------------------------------------------------------------
    glo, ghi : the ghosted block ``[glo, ghi)``, clipped at the box.
    sub : the ghosted block as a :class:`~mkgrid.grid.Grid` (:func:`sub_grid`).
    owned : slices of the owned vertices in arrays of the ghosted block.
    global_slices : slices of the owned vertices in global arrays.
    """

    grid: Grid
    lo: tuple
    hi: tuple
    width: int = GHOST_WIDTH

    def __post_init__(self):
        if any(not 0 <= a < b <= n for a, b, n in zip(self.lo, self.hi, self.grid.shape)):
            raise ValueError(f"the owned block [{self.lo}, {self.hi}) is not inside the grid's {self.grid.shape}")

    @cached_property
    def glo(self) -> tuple:
        return tuple(max(a - self.width, 0) for a in self.lo)

    @cached_property
    def ghi(self) -> tuple:
        return tuple(min(b + self.width, n) for b, n in zip(self.hi, self.grid.shape))

    @cached_property
    def sub(self) -> Grid:
        return sub_grid(self.grid, self.glo, self.ghi)

    @property
    def shape(self) -> tuple:
        """Shape of the owned block."""
        return tuple(b - a for a, b in zip(self.lo, self.hi))

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    @cached_property
    def owned(self) -> tuple:
        return tuple(slice(a - g, b - g) for a, b, g in zip(self.lo, self.hi, self.glo))

    @cached_property
    def global_slices(self) -> tuple:
        return tuple(slice(a, b) for a, b in zip(self.lo, self.hi))

    @cached_property
    def ghost_slices(self) -> tuple:
        """Slices of the ghosted block in global arrays."""
        return tuple(slice(a, b) for a, b in zip(self.glo, self.ghi))

    @cached_property
    def owned_rows(self) -> np.ndarray:
        """Flat indices (C order) in the ghosted block of the owned vertices, in C order of the owned block."""
        idx = np.arange(self.sub.size).reshape(self.sub.shape)
        return np.ascontiguousarray(idx[self.owned].reshape(-1))

    @cached_property
    def natural_columns(self) -> np.ndarray:
        """Flat global (natural, C order) index of every vertex of the ghosted block, in its C order."""
        axes = [np.arange(a, b) for a, b in zip(self.glo, self.ghi)]
        return np.ravel_multi_index(np.meshgrid(*axes, indexing="ij"), self.grid.shape).reshape(-1)

    def rows(self, matrix) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The owned rows of a CSR ``matrix`` of the ghosted block: ``(entries, rows, columns)``.

        ``entries`` index ``matrix.data`` (one per stored value of an owned row, in
        CSR order), ``rows`` and ``columns`` are the ghosted block's flat indices
        of each (local; a caller maps them to its global numbering).
        """
        indptr = np.asarray(matrix.indptr)
        r = self.owned_rows
        counts = indptr[r + 1] - indptr[r]
        starts = np.repeat(indptr[r], counts)
        within = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        entries = starts + within
        return entries, np.repeat(r, counts), np.asarray(matrix.indices)[entries]


def split_axis(n: int, parts: int) -> list[tuple[int, int]]:
    """``n`` vertices in ``parts`` contiguous ranges as equal as whole numbers allow (PETSc's default split:
    the first ``n % parts`` ranges one longer)."""
    base, extra = divmod(n, parts)
    out, start = [], 0
    for p in range(parts):
        size = base + (1 if p < extra else 0)
        out.append((start, start + size))
        start += size
    return out


def blocks(grid: Grid, parts, width: int = GHOST_WIDTH) -> list[Block]:
    """The blocks of a tensor split of ``grid`` into ``parts[k]`` ranges along axis ``k`` (C order of the parts)."""
    ranges = [split_axis(n, p) for n, p in zip(grid.shape, parts)]
    out = []
    for combo in np.ndindex(*parts):
        lo = tuple(ranges[k][c][0] for k, c in enumerate(combo))
        hi = tuple(ranges[k][c][1] for k, c in enumerate(combo))
        out.append(Block(grid, lo, hi, width))
    return out
