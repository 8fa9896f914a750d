"""The discrete HJB system on one grid: evaluation at a potential and its assembled Jacobian."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..averaging import GRADIENT_STEP, DualCellAverage, _all_inside, _bounds, extended_density, extended_gradient
from ..controls import ControlField, optimal_controls
from ..density import Density
from ..grid import Grid, axis_scales, reflect_into_box
from ..stencils import gradient, monotone_violations, pattern, second_differences

try:  # the compiled, serial evaluation (mkgrid._evaluate) where numba is installed
    from .. import _evaluate
except ImportError:  # pragma: no cover - numba is a dependency
    _evaluate = None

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


@dataclass(frozen=True)
class _GridConstants:
    """What a :class:`Problem` needs of its grid beyond the grid itself, computed once per grid (cells and box)."""

    pin: int
    coordinates: tuple
    normal_masks: list
    normal: np.ndarray
    scale2: np.ndarray
    scaled: bool
    constants: tuple | None


@lru_cache(maxsize=16)
def _grid_constants(grid: Grid) -> _GridConstants:
    s = axis_scales(grid.spacing)  # the scaling of monotone_violations on unequal cells
    return _GridConstants(
        pin=int(np.ravel_multi_index(tuple(c // 2 for c in grid.cells), grid.shape)),
        coordinates=tuple(np.array(x) for x in grid.coordinates),
        normal_masks=[np.asarray(grid.boundary_normal_mask(k)) for k in range(grid.dim)],
        normal=np.stack([grid.boundary_normal_mask(k).reshape(-1) for k in range(grid.dim)], axis=-1),
        scale2=np.multiply.outer(s, s), scaled=not np.allclose(s, 1.0, rtol=0, atol=1e-15),
        constants=None if _evaluate is None else _evaluate.spacing_constants(grid.spacing))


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
        self.timer = timer or Timer()
        self.averager = DualCellAverage(grid, density) if average else None
        c = _grid_constants(grid)
        self.pin, self._coordinates, self._normal_masks, self._normal, self._scale2, self._scaled = (
            c.pin, c.coordinates, c.normal_masks, c.normal, c.scale2, c.scaled)
        # the compiled evaluation's denominators, and whether its controls run serial (small grids)
        self._constants = c.constants
        self._serial = _evaluate is not None and grid.size < _evaluate.SERIAL_BELOW
        #: the CSR matrix :meth:`newton_matrix` writes its values into, one per Problem (its arrays reused)
        self._exact = None

    @property
    def pattern(self):
        """The CSR :class:`~mkgrid.stencils.StencilPattern` of the grid (cached per grid), built on first use: the
        compiled multigrid path assembles in the stencil format and never needs it (84 bytes per vertex in 3-D)."""
        return pattern(self.grid)

    def evaluate(self, v: np.ndarray) -> State:
        r"""The discrete HJB value :math:`\mu` and the optimal controls at potential ``v``."""
        t = time.perf_counter()
        vertices, diag, cp, cm = self._differences(v)
        dual = None
        if self.averager is not None:
            dual = self.averager(vertices, (diag, cp, cm))
            rho = dual.value
        else:
            rho = extended_density(self.density, vertices)
        # one compiled pass where numba is installed: NumPy's test is three passes and two temporaries
        ok = _evaluate.positive(rho) if _evaluate is not None and rho.flags.c_contiguous and rho.dtype == np.float64 \
            else np.all(np.isfinite(rho) & (rho > 0))
        if not ok:
            self._not_positive(rho, vertices, dual)
        f = 1.0 / rho
        try:
            if _evaluate is not None:
                # the field's Hessian is not kept (nothing reads it: 72 bytes per vertex and evaluation in 3-D)
                field = _evaluate.controls(diag, cp, cm, f, hessian=False, parallel=not self._serial)
            else:
                field = optimal_controls(diag, cp, cm, f)
        except ZeroDivisionError:
            # second differences of 1e90 beside a density of 1e-200 (a step of a wildly ill-conditioned Newton
            # matrix): the iterate's fault, and the line search shortens the step (a traceback before 2026-12-14)
            raise NonFiniteIterate("the optimal controls of the iterate could not be formed (a division by zero: "
                                   f"second differences up to {float(np.max(np.abs(diag))):.3g})") from None
        self.timer.controls += time.perf_counter() - t
        return State(v, vertices, field, rho, dual)

    def _not_positive(self, rho: np.ndarray, vertices: np.ndarray, dual) -> None:
        """Raise for a density at the moved vertices that is not finite and positive: whose fault it is.

        Where the density itself, at the vertices reflected into the box, is finite and positive, the dual-cell
        mean of the iterate failed (its Gauss points lie where the iterate's Hessian sends them: a diverging Newton
        step leaves vertices 10^8 box lengths away, and means of values 10^40 apart that cancel): the iterate is
        taken to be at fault, and :class:`NonFiniteIterate` lets the line search shorten the step (measured,
        ``exp(-r^2/0.005)`` at 32^2 and ``exp(100 x)``: an InputError "not positive ... value 0.0" before, a
        converged grid and a ``stagnated`` status now).  A density that is not positive only at a Gauss point,
        between the points of the lattice checked at the start, then ends with a solver status rather than an
        error.  Else the density is not positive at a vertex's point of its box: an
        :class:`~mkgrid.errors.InputError` names that point (in the box).
        """
        lower, upper = _bounds(self.density)
        points = vertices if _all_inside(vertices, lower, upper) else reflect_into_box(vertices, lower, upper)
        point = rho
        if dual is not None and dual.screened.size:
            point = rho.copy()
            point.reshape(-1)[dual.screened] = dual.centre  # the point values the mean was blended with
        with np.errstate(invalid="ignore"):
            bad = ~(np.isfinite(point) & (point > 0))
        if not bad.any():
            raise NonFiniteIterate("the dual-cell density of the iterate is not positive (its moved vertices "
                                   f"reach {float(np.max(np.abs(vertices))):.3g}): the step diverged")
        self.density.check_values(point, points, " (near a moved vertex)")

    def _differences(self, v: np.ndarray):
        """Moved vertices and the second differences of ``v`` (:func:`~mkgrid.stencils.gradient`,
        :func:`~mkgrid.stencils.second_differences`; compiled in one pass where numba is installed)."""
        if self._constants is None:
            if not np.all(np.isfinite(v)):
                raise NonFiniteIterate("the potential has non-finite values")
            h = self.grid.spacing
            return (self.grid.points + gradient(v, h), *second_differences(v, h))
        out = _evaluate.differences(np.require(v, float, ("C", "W")), self._coordinates, self._constants)
        if out is None:
            raise NonFiniteIterate("the potential has non-finite values")
        return out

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
        with np.errstate(over="ignore"):  # a density of 1e-300 at a vertex: the step is then not finite, and said so
            weight = state.field.source / grid.dim / state.rho
        if self.averager is not None and self.averager.compiled:
            beta, c = self.averager.drift(state.vertices, state.dual, weight, self._normal)
            return beta.reshape(grid.shape + (grid.dim,)), (state.dual.screened, c)
        if self.averager is not None:
            grad, dH = self.averager.derivatives(state.vertices, state.dual)
            rows = state.dual.screened
            C = (rows, weight.reshape(-1)[rows, None, None] * 0.5 * (dH + np.swapaxes(dH, -1, -2)))
        else:
            grad = extended_gradient(self.density, state.vertices, grid.spacing * GRADIENT_STEP)
            C = None
        beta = weight[..., None] * grad
        for k, mask in enumerate(self._normal_masks):
            beta[..., k][mask] = 0.0
        return -beta, C

    def _monotone_sum(self, A: np.ndarray, C) -> np.ndarray:
        """``A + t C`` with the largest ``t`` in (1, 1/2, 1/4, 0) that keeps the stencil monotone at each vertex.

        ``C`` is ``None`` or ``(rows, values)``: flat vertex indices and the correction there.
        """
        if C is None or C[0].size == 0:
            return A
        where, c = C
        if self._constants is not None:
            return _evaluate.monotone_sum(A, where, c, self._scale2, self._scaled)
        return self._monotone_sum_numpy(A, C)

    def _monotone_sum_numpy(self, A: np.ndarray, C) -> np.ndarray:
        """:meth:`_monotone_sum` with NumPy: the reference of the compiled :func:`mkgrid._evaluate.monotone_sum`."""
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
        """Assembled :math:`L_A` (+ the density linearisation) + ``shift`` I; ``pin`` doubles the pinned diagonal.

        The monotone matrix (an M-matrix): the hybrid drift and the control correction scaled back where they
        would break the stencil's monotonicity.  :meth:`newton_matrices` gives the exact derivative beside it.
        """
        t = time.perf_counter()
        c, C = self._linearisation(state) if drift else (None, None)
        K = self._monotone_matrix(state, c, C, shift, pin)
        self.timer.assembly += time.perf_counter() - t
        return K

    def _monotone_matrix(self, state: State, c, C, shift: float, pin: bool):
        """The M-matrix of :meth:`matrix` from the drift ``c`` and correction ``C`` of :meth:`_linearisation`."""
        # one compiled pass into the CSR values where numba is installed (the index arrays shared with the
        # pattern, read-only), else operator_coefficients + StencilPattern.assemble: the same matrix
        return self.pattern.operator(self._monotone_sum(state.field.controls, C), self.grid.spacing, c,
                                     scheme="hybrid", shift=shift, pin=self.pin if pin else None)

    def newton_matrices(self, state: State, *, shift: float = 0.0, pin: bool = False):
        r"""The exact derivative of the residual, and the monotone matrix to precondition it with.

        Returns ``(K, M)``: :math:`K = L_A + C : \bar D^2_h - \beta\cdot\nabla_h` with the control correction
        :math:`C` in full on the central second differences :math:`\bar D^2_h` (the residual depends on
        :math:`\bar H` through the density alone, and :math:`\bar H`'s cross differences are the mean of the two
        selected ones: applied with the stencils that :math:`A + C`'s signs select, as before 2026-12-13, the
        columns of :math:`K` at Example 6's screened vertices were 2-10 % off, and Newton converged linearly
        there) and the drift by central differences (the residual's :math:`\nabla_h u` is central), and
        :math:`M` the M-matrix of :meth:`matrix` (hybrid drift, :math:`C` scaled back to keep the stencil
        monotone), or ``None`` where the two coincide.  Why: where the drift is strong or the correction
        large (a density varying within a cell, Example 6's line), :math:`M` is only an approximation of the
        derivative and Newton converges linearly (measured: 7 steps at 40³ with rate ~0.17, the slow residual
        on 5 vertices next to the line); with :math:`K` 5.  The multigrid V-cycle needs :math:`M`'s signs, the
        Krylov iteration does not.
        """
        t = time.perf_counter()
        c, C = self._linearisation(state)
        M = self._monotone_matrix(state, c, C, shift, pin)
        K = self.pattern.operator(state.field.controls, self.grid.spacing, c, scheme="central", shift=shift,
                                  pin=self.pin if pin else None, central=_central(C))
        self.timer.assembly += time.perf_counter() - t
        return K, (None if np.array_equal(K.data, M.data) else M)

    def newton_matrix(self, state: State, *, pin: bool = False):
        r"""The exact derivative :math:`K` of :meth:`newton_matrices` alone (no shift), without the monotone matrix.

        For the direct solver, which factors :math:`K` as it is and never reads :math:`M`.  Why apart: the
        monotone matrix and the comparison of the two were about a third of a Newton step's assembly on small
        grids, and the CSR object's construction (SciPy's checks) another sixth.  With numba the values are
        written into one CSR matrix per Problem, its values overwritten by the next call: the matrix returned
        is valid until then (the direct solver copies what it factors; nothing else keeps it).  The values
        are those of :meth:`newton_matrices`'s :math:`K` (tested).
        """
        t = time.perf_counter()
        c, C = self._linearisation(state)
        # the compiled path overwrites the values of the last call's matrix (the NumPy path makes a new one)
        K = self._exact = self.pattern.operator(state.field.controls, self.grid.spacing, c, scheme="central",
                                                pin=self.pin if pin else None, out=self._exact, central=_central(C))
        self.timer.assembly += time.perf_counter() - t
        return K

    def newton_stencils(self, state: State, buffer, *, shift: float = 0.0):
        r""":meth:`newton_matrices` in the stencil format of the compiled multigrid (no CSR values, no pattern).

        ``buffer`` is a function of the stencil's codes that gives the array to assemble the monotone matrix into
        (:meth:`mkgrid.linalg.MultigridSolver.stencil_buffer`: the start of the hierarchy's own values).  Returns
        ``(K, M)`` as :class:`mkgrid._vcycle.StencilMatrix`, ``M`` ``None`` where the two coincide; the values are
        those of :meth:`newton_matrices` converted (tested).  Memory: the control correction enters at its rows
        only (no copy of the controls), and :math:`K` is compared with :math:`M` before it is stored: it holds only
        the rows where they differ (3-5 % of the rows for Examples 5 and 6 at 80^3, none for Example 4) and shares
        :math:`M`'s values for the rest, so one array of values is about all a Newton step assembles.
        """
        from .. import _assembly
        from .._vcycle import StencilMatrix
        from ..stencils import offsets

        t = time.perf_counter()
        grid, d = self.grid, self.grid.dim
        c, C = self._linearisation(state)
        controls = state.field.controls.reshape(-1, d, d)
        rows = m_rows = k_rows = None
        if C is not None and C[0].size:
            rows, k_rows = C
            m_rows = _evaluate.monotone_rows(controls, rows, k_rows, self._scale2, self._scaled)
        offs = offsets(d)
        codes = _assembly.stencil_codes(d, offs)
        buf = buffer(codes)
        values = buf[:grid.size * codes.size]
        _, upwinded = _assembly.stencil_data(grid.cells, offs, controls, grid.spacing, c, "hybrid", shift, None, rows,
                                             m_rows, out=values)
        M = StencilMatrix(values, codes, grid.size, buffer=buf)
        K, differ = None, 0
        # without a control correction and where the drift is central on every row, K is M bit for bit: the
        # comparison pass is spared (measured at 80^3, Example 4: 19 ms a Newton step)
        if upwinded or rows is not None:
            flags = np.zeros(grid.size, dtype=np.uint8)
            _, differ = _assembly.stencil_data(grid.cells, offs, controls, grid.spacing, c, "central", shift, None,
                                               rows, k_rows, out=values, compare=True, central=True, flags=flags)
        if differ:
            # K is M but at the rows where they differ (the screened vertices, and where the drift is upwind)
            where = np.flatnonzero(flags)
            del flags
            K = StencilMatrix(values, codes, grid.size, rows=where,
                              row_values=_assembly.stencil_data(grid.cells, offs, controls, grid.spacing, c, "central",
                                                                shift, None, rows, k_rows, central=True,
                                                                select=where)[0])
        self.timer.assembly += time.perf_counter() - t
        return (M, None) if K is None else (K, M)


def _central(C):
    """The control correction ``(rows, C)`` of :meth:`Problem._linearisation` as the assembly's ``central``
    argument (``None`` where it has no rows)."""
    return None if C is None or not C[0].size else C


def rms(x) -> float:
    x = np.asarray(x)
    return math.sqrt(float(np.square(x).sum()) / x.size)  # np.mean's sum, without its overhead
