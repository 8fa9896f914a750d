"""The discrete HJB system on one grid: evaluation at a potential and its assembled Jacobian."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..averaging import DualCellAverage, extended_density, extended_gradient
from ..controls import ControlField, optimal_controls
from ..density import Density
from ..grid import Grid
from ..stencils import gradient, monotone_violations, operator_coefficients, pattern, second_differences

__all__ = ["State", "Timer", "Problem", "NonFiniteIterate", "rms"]


class NonFiniteIterate(ArithmeticError):
    """The iterate (potential or moved vertices) is not finite: a solver failure, never bad input."""


@dataclass
class State:
    """The discrete HJB system evaluated at a potential."""

    v: np.ndarray
    vertices: np.ndarray
    field: ControlField
    rho: np.ndarray
    dual: object = None

    @property
    def value(self) -> np.ndarray:
        return self.field.value


@dataclass
class Timer:
    controls: float = 0.0
    assembly: float = 0.0
    setup: float = 0.0
    solve: float = 0.0


class Problem:
    r"""Grid, unit-mass density and the fixed stencil pattern.

    Parameters
    ----------
    grid : Grid
    density : Density
        The unit-mass density :math:`\rho'`.
    timer : Timer, optional
    average : bool
        Evaluate :math:`f = 1/\bar\rho` with the mean of :math:`\rho'` over the
        image of each vertex's dual cell (:mod:`mkgrid.averaging`) instead of
        the point value :math:`1/\rho'(x'_i)` of the thesis.
    """

    def __init__(self, grid: Grid, density: Density, timer: Timer | None = None, *, average: bool = False):
        self.grid = grid
        self.density = density
        self.pattern = pattern(grid)
        self.timer = timer or Timer()
        self.pin = int(np.ravel_multi_index(tuple(c // 2 for c in grid.cells), grid.shape))
        self.averager = DualCellAverage(grid, density) if average else None

    def evaluate(self, v: np.ndarray) -> State:
        r"""The discrete HJB value :math:`\mu` and the optimal controls at potential ``v``."""
        t = time.perf_counter()
        h = self.grid.spacing
        if not np.all(np.isfinite(v)):
            raise NonFiniteIterate("the potential has non-finite values")
        vertices = self.grid.points + gradient(v, h)
        diag, cp, cm = second_differences(v, h)
        dual = None
        if self.averager is not None:
            dual = self.averager(vertices, (diag, cp, cm))
            rho = dual.value
        else:
            rho = extended_density(self.density, vertices)
        if not np.all(np.isfinite(rho) & (rho > 0)):
            self.density.check_values(rho, vertices, " (near a moved vertex)")
        field = optimal_controls(diag, cp, cm, 1.0 / rho)
        self.timer.controls += time.perf_counter() - t
        return State(v, vertices, field, rho, dual)

    def _linearisation(self, state: State):
        r"""Drift :math:`-\beta` and control correction :math:`C`: the dependence of :math:`\bar\rho` on
        :math:`\nabla u` and :math:`\bar H`.

        :math:`\partial\mu/\partial\bar\rho = -s/\bar\rho` with
        :math:`s = (\det A f)^{1/d}`, so
        :math:`\beta = (s/\bar\rho)\,\partial\bar\rho/\partial x'` and
        :math:`C = (s/\bar\rho)\,\partial\bar\rho/\partial\bar H` (symmetrised), returned
        as ``(rows, C at those rows)``: it vanishes wherever the point value is used.
        """
        grid = self.grid
        weight = state.field.source / grid.dim / state.rho
        if self.averager is not None:
            grad, dH = self.averager.derivatives(state.vertices, state.dual)
            rows = state.dual.screened
            C = (rows, weight.reshape(-1)[rows, None, None] * 0.5 * (dH + np.swapaxes(dH, -1, -2)))
        else:
            # a quarter-cell central difference: accurate for smooth densities
            # and bounded by ~jump/h where the density jumps (Example 6)
            grad = extended_gradient(self.density, state.vertices, grid.spacing / 4)
            C = None
        beta = weight[..., None] * grad
        for k in range(grid.dim):
            beta[..., k] = np.where(grid.boundary_normal_mask(k), 0.0, beta[..., k])
        return -beta, C

    def _monotone_sum(self, A: np.ndarray, C) -> np.ndarray:
        """``A + t C`` with the largest ``t`` in (1, 1/2, 1/4, 0) that keeps the stencil monotone at each vertex.

        ``C`` is ``None`` or ``(rows, values)``: flat vertex indices and the correction there.
        """
        if C is None or C[0].size == 0:
            return A
        where, c = C
        d = A.shape[-1]
        out = A.copy()
        a = A.reshape(-1, d, d)[where]
        todo = np.ones(where.size, dtype=bool)
        flat = out.reshape(-1, d, d)
        for t in (1.0, 0.5, 0.25):
            trial = a + t * c
            positive = np.all(np.diagonal(trial, axis1=-2, axis2=-1) > 0, axis=-1)
            ok = todo & ~monotone_violations(trial, h=self.grid.spacing) & positive
            flat[where[ok]] = trial[ok]
            todo &= ~ok
        return out

    def matrix(self, state: State, *, drift: bool = False, shift: float = 0.0, pin: bool = False):
        """Assembled :math:`L_A` (+ the density linearisation) + ``shift`` I; ``pin`` doubles the pinned diagonal."""
        t = time.perf_counter()
        c, controls = None, state.field.controls
        if drift:
            c, C = self._linearisation(state)
            controls = self._monotone_sum(controls, C)
        coef = operator_coefficients(controls, self.grid.spacing, c, scheme="hybrid")
        K = self.pattern.assemble(coef)
        if shift:
            K.data[self.pattern.diagonal] += shift
        if pin:
            K.data[self.pattern.diagonal[self.pin]] *= 2.0
        self.timer.assembly += time.perf_counter() - t
        return K


def rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x))))
