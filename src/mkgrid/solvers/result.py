"""What a solve returns: the per-iteration record and the result object."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from functools import cached_property

import numpy as np

from ..controls import thesis_angles
from ..density import Density
from ..diagnostics import Diagnostics
from ..grid import Grid
from .estimate import ErrorEstimate
from .problem import State
from .status import Status

#: a result is under-resolved when its estimated vertex error exceeds this fraction of the cell size
UNDER_RESOLVED = 0.25
#: ... or when the moved cells' Gauss quadrature of the density is off by more than this fraction of its mass
#: (:func:`mkgrid.diagnostics.cell_mass_error`: at most 4e-4 on resolved grids, 2e-2 where a peak of 3 % of the
#: mass falls between the Gauss points)
MASS_UNRESOLVED = 1e-2

__all__ = ["IterationRecord", "GridResult", "Outcome", "UNDER_RESOLVED", "MASS_UNRESOLVED"]


@dataclass
class IterationRecord:
    r"""One iteration: residual :math:`\|\mathbf R\|` (RMS; for ``newton``/``policy`` of
    :math:`\mu-\kappa`), its maximum, :math:`\|\mathbf U^{(m+1)}-\mathbf U^{(m)}\|`,
    and solver-specific numbers (``chord``: the step from this iterate reused the last step's matrix,
    :func:`mkgrid.solvers.newton.iterate`)."""

    iteration: int
    residual: float
    residual_max: float
    step: float = float("nan")
    lam: float = float("nan")
    kappa: float = float("nan")
    step_length: float = float("nan")
    function_evaluations: int = 0
    grid_n: int = 0
    chord: bool = False


@dataclass
class GridResult:
    """Everything a solve produced.

    Attributes
    ----------
    grid : Grid
        The computational grid: box and cells per axis.
    vertices : ndarray, shape ``grid.shape + (d,)``
        The new grid :math:`x' = \\nabla_h u`, in physical coordinates.
    potential : ndarray, shape ``grid.shape``
        :math:`u = \\tfrac12|x|^2 + v`, with :math:`\\int v = 0`.
    controls : ndarray, shape ``(N+1,)*d + (d, d)``
        The optimal control matrices :math:`A` at the last iterate.
    converged, status, message
        Whether and why the solver stopped.
    history : list of IterationRecord
        Per iteration on the finest grid (coarse levels in ``coarse_history``).
    timings : dict
        Seconds spent in ``controls``, ``assembly``, ``setup`` and ``solve``
        (linear solves), ``normalisation`` (mass quadrature) and ``startup``
        (loading compiled kernels), neither part of ``wall_time`` (the solve).
    estimate : ErrorEstimate or None
        The a posteriori estimate of the maximum vertex error
        (:attr:`estimated_error`, :mod:`~mkgrid.solvers.estimate`); ``None``
        when the discrete system was not solved, where an axis has 2 cells
        (no coarser grid of at least 2), or when no coarser grid could be
        solved for it.
    continuation_steps : int
        Steps of continuation in the density taken on all levels together
        (0 where Newton's method converged from its initial guess).
    """

    grid: Grid
    method: str
    options: object
    density: Density
    vertices: np.ndarray
    potential: np.ndarray
    controls: np.ndarray
    value: np.ndarray
    kappa: float
    converged: bool
    status: str
    message: str
    iterations: int
    function_evaluations: int
    history: list
    coarse_history: list
    diagnostics: Diagnostics
    jacobian: np.ndarray
    target_jacobian: np.ndarray
    nonmonotone_points: int
    constrained_points: int
    mass_scale: float
    mass_error_estimate: float
    timings: dict
    linear_solver: str
    linear_iterations: int
    peak_memory_mib: float
    estimate: ErrorEstimate | None = None
    continuation_steps: int = 0
    quality: object = None
    #: :func:`~mkgrid.diagnostics.cell_mass_error` of a converged grid, else None
    cell_mass_error: float | None = None

    # -- the map and meshes ---------------------------------------------------

    @cached_property
    def grid_map(self):
        """The map :math:`x \\mapsto x' = \\nabla u(x)` between the vertices (:class:`mkgrid.mapping.GridMap`)."""
        from ..mapping import GridMap

        outside = self.diagnostics.outside_vertices
        if outside or not np.all(np.isfinite(self.vertices)):
            from ..errors import RefusedOutputError

            raise RefusedOutputError(f"this result ({self.status}) has {outside} vertices outside the box or not "
                                     f"finite: its grid defines no map of the box (a larger n or a smoother density "
                                     f"may help)")
        return GridMap(self.grid, self.vertices)

    def map(self, points) -> np.ndarray:
        """:math:`x' = \\nabla u(x)` at ``points`` (shape ``(..., d)``) anywhere in the box: the vertices at the
        vertices, C¹ between them (:class:`mkgrid.mapping.GridMap`)."""
        return self.grid_map(points)

    def inverse_map(self, points) -> np.ndarray:
        """The point ``x`` with ``map(x) = points`` (shape ``(..., d)``, in the box)."""
        return self.grid_map.inverse(points)

    def to_meshio(self, cells: str | None = None, diagonal: str = "shorter"):
        """The grid as a :class:`meshio.Mesh` (:func:`mkgrid.meshes.grid_mesh`).

        ``cells``: ``"quad"`` (2-D default) or ``"triangle"``, ``"hexahedron"``
        (3-D default) or ``"tetra"``.  Point data: ``density`` (:math:`\\rho'`
        at the moved vertices), ``potential`` and ``displacement``; cell data: ``jacobian``,
        ``target_jacobian`` and the cells' ``min_angle``; boundary sides tagged.
        """
        from ..meshes import grid_mesh

        cells = cells or ("quad" if self.dim == 2 else "hexahedron")
        rho = self.density(np.clip(self.vertices, self.grid.lower, self.grid.upper))
        cell_data = {"jacobian": self.jacobian, "target_jacobian": self.target_jacobian}
        if self.quality is not None:
            cell_data["min_angle"] = self.quality.cell_min_angle
        return grid_mesh(self.vertices, cells=cells, diagonal=diagonal,
                         point_data={"density": rho, "potential": self.potential,
                                     "displacement": self.vertices - self.grid.points}, cell_data=cell_data)

    def save_mesh(self, path, cells: str | None = None, diagonal: str = "shorter"):
        """Write :meth:`to_meshio` to ``path``, the format from its suffix (:func:`mkgrid.meshes.save_mesh`)."""
        from ..meshes import save_mesh

        return save_mesh(self.to_meshio(cells, diagonal), path)

    @property
    def estimated_error(self) -> float | None:
        """Estimated maximum vertex error :math:`\\max_i |x'_i - \nabla u(x_i)|` (:mod:`~mkgrid.solvers.estimate`)."""
        return None if self.estimate is None else self.estimate.error

    @property
    def n(self) -> int:
        """Cells along the most coarsely resolved axis (the ``n`` of a square grid)."""
        return min(self.grid.cells)

    @property
    def cells(self) -> tuple[int, ...]:
        return self.grid.cells

    @property
    def dim(self) -> int:
        return self.grid.dim

    @property
    def box(self) -> tuple:
        return self.grid.box

    @property
    def under_resolved(self) -> bool:
        """Whether the estimated vertex error exceeds :data:`UNDER_RESOLVED` of a cell: each coordinate's against
        the cell width along its axis (:meth:`~mkgrid.solvers.estimate.ErrorEstimate.in_cells`).

        Also true for a solved system without an estimate: no grid of about half the cells could be solved for
        it, so the density is not resolved there, or the grid has an axis of 2 cells, which cannot be halved (a
        result called converged is one whose error is known to be small: where it is not known, it is not
        claimed); and where the moved cells'
        Gauss quadrature of the density misses or adds more than :data:`MASS_UNRESOLVED` of its mass
        (:attr:`cell_mass_error`): a feature between the quadrature points, which the grid of half the cells
        behind the estimate does not see either (measured: a peak of 3 % of the mass, a seventh of a cell wide,
        at 16^2: estimate 2e-5, true vertex error 0.075, more than a cell; cell mass error -2.1e-2).
        """
        if self.cell_mass_error is not None and abs(self.cell_mass_error) > MASS_UNRESOLVED:
            return True
        if self.estimate is None:
            return Status(self.status) in (Status.CONVERGED, Status.TANGLED, Status.LEFT_BOX)
        return self.estimate.in_cells(self.grid.spacing) > UNDER_RESOLVED

    @property
    def exit_code(self) -> int:
        """The command line's exit status for this result (:data:`~mkgrid.solvers.status.EXIT_CODES`)."""
        return Status(self.status).exit_code

    @property
    def error(self) -> float:
        return self.diagnostics.error

    def thesis_controls(self):
        """The controls in the thesis's parametrisation (3.1)-(3.5)."""
        return thesis_angles(self.controls)

    def report(self) -> dict:
        """The JSON-serialisable summary written to ``report.json``."""
        d = self.diagnostics
        return {
            "n": self.n, "cells": list(self.cells), "box": [list(b) for b in self.box],
            "spacing": [float(h) for h in self.grid.spacing], "dim": self.dim, "method": self.method,
            "density": self.density.name,
            "converged": bool(self.converged), "status": str(self.status), "exit_code": self.exit_code,
            "message": self.message,
            "error": d.error, "displacement": d.displacement_root, "displacement_d": d.displacement,
            "min_jacobian": d.min_jacobian, "max_jacobian": d.max_jacobian,
            "max_jacobian_error": d.max_jacobian_error, "tangled_cells": d.tangled_cells,
            "min_corner_jacobian": d.min_corner_jacobian, "outside_vertices": d.outside_vertices,
            "iterations": self.iterations, "function_evaluations": self.function_evaluations,
            "wall_time_s": self.timings["wall_time"],
            "timings_s": {k: v for k, v in self.timings.items()},
            "nonmonotone_points": self.nonmonotone_points, "constrained_points": self.constrained_points,
            "kappa": self.kappa, "final_residual": self.history[-1].residual_max if self.history else None,
            "mass_scale": self.mass_scale, "mass_relative_error_estimate": self.mass_error_estimate,
            "linear_solver": self.linear_solver, "linear_iterations": self.linear_iterations,
            "peak_memory_mib": self.peak_memory_mib,
            **(self.estimate.as_dict() if self.estimate is not None else
               {"estimated_error": None, "estimate_coarse_n": None, "estimate_coarse_cells": None,
                "estimate_axis_errors": None}),
            "under_resolved": self.under_resolved, "cell_mass_error": self.cell_mass_error,
            "continuation_steps": self.continuation_steps,
            "quality": None if self.quality is None else self.quality.as_dict(),
            "options": {f.name: getattr(self.options, f.name) for f in fields(self.options)},
        }


# ---------------------------------------------------------------------------
# the iterations
# ---------------------------------------------------------------------------

@dataclass
class Outcome:
    state: State
    kappa: float
    converged: bool
    status: str
    message: str
    iterations: int
    fevals: int
    history: list = field(default_factory=list)
    continuation_steps: int = 0
