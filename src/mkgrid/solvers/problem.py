"""The discrete HJB system on one grid: evaluation at a potential and its assembled Jacobian."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..controls import ControlField, optimal_controls
from ..density import Density
from ..grid import Grid
from ..stencils import gradient, operator_coefficients, pattern, second_differences

__all__ = ["State", "Timer", "Problem", "rms"]


@dataclass
class State:
    """The discrete HJB system evaluated at a potential."""

    v: np.ndarray
    vertices: np.ndarray
    field: ControlField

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
    """Grid, unit-mass density and the fixed stencil pattern."""

    def __init__(self, grid: Grid, density: Density, timer: Timer | None = None):
        self.grid = grid
        self.density = density
        self.pattern = pattern(grid)
        self.timer = timer or Timer()
        self.pin = int(np.ravel_multi_index((grid.n // 2,) * grid.dim, grid.shape))

    def evaluate(self, v: np.ndarray) -> State:
        t = time.perf_counter()
        h = self.grid.h
        vertices = self.grid.points + gradient(v, h)
        rho = self.density(np.clip(vertices, 0.0, 1.0))
        if not np.all(np.isfinite(rho) & (rho > 0)):
            self.density.check_values(rho, np.clip(vertices, 0.0, 1.0), " (a moved vertex)")
        f = 1.0 / rho
        diag, cp, cm = second_differences(v, h)
        field = optimal_controls(diag, cp, cm, f)
        self.timer.controls += time.perf_counter() - t
        return State(v, vertices, field)

    def matrix(self, state: State, *, drift: bool = False, shift: float = 0.0, pin: bool = False):
        """Assembled :math:`L_A` (+ the density linearisation) + ``shift`` I; ``pin`` doubles the pinned diagonal."""
        t = time.perf_counter()
        c = None
        if drift:
            # a quarter-cell central difference: accurate for smooth densities
            # and bounded by ~jump/h where the density jumps (Example 6)
            beta = (state.field.source / self.grid.dim)[..., None] * self.density.log_gradient(
                np.clip(state.vertices, 0.0, 1.0), step=self.grid.h / 4)
            for k in range(self.grid.dim):
                beta[..., k] = np.where(self.grid.boundary_normal_mask(k), 0.0, beta[..., k])
            c = -beta
        coef = operator_coefficients(state.field.controls, self.grid.h, c, scheme="hybrid")
        K = self.pattern.assemble(coef)
        if shift:
            K.data[self.pattern.diagonal] += shift
        if pin:
            K.data[self.pattern.diagonal[self.pin]] *= 2.0
        self.timer.assembly += time.perf_counter() - t
        return K


def rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x))))
