r"""Continuation in the density: the globalisation used where Newton's method fails from its initial guess.

For a unit-mass :math:`\rho'` the blend :math:`\rho_t = (1 - t) + t\rho'` has
unit mass for every :math:`t \in [0, 1]` (no quadrature is needed), its
contrast grows smoothly from 1, and :math:`v = 0` solves the problem at
:math:`t = 0` exactly.  The path is followed with an adaptive step: a step that
converges in at most :data:`EASY_ITERATIONS` Newton iterations doubles the next
one, a step that fails is halved and retried from the last solution, with
the solutions of the last two steps extrapolated linearly as the initial
guess.  Intermediate steps are solved to ``coarse_tol`` (they only provide the
next guess), the last one, :math:`t = 1`, to ``tol``.  The path is abandoned,
with the status of the failed step, once the step falls below
:data:`MIN_STEP`.
"""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np

from ..errors import InputError
from .newton import policy_iteration
from .problem import Problem
from .result import Outcome
from .status import Status

__all__ = ["BlendedDensity", "continuation", "MIN_STEP", "EASY_ITERATIONS"]

log = logging.getLogger(__name__)

#: smallest continuation step in t before the path is abandoned
MIN_STEP = 1.0 / 256
#: a step solved in at most this many Newton iterations doubles the next step
EASY_ITERATIONS = 4


class BlendedDensity:
    r""":math:`\rho_t = (1 - t) + t\rho'` for a unit-mass density :math:`\rho'` (the same interface as it)."""

    def __init__(self, density, t: float):
        if not 0.0 <= t <= 1.0:
            raise InputError(f"the continuation parameter t must lie in [0, 1], got {t!r}")
        self.base = density
        self.t = float(t)
        self.dim = density.dim
        self.name = f"{density.name} (blend t={t:.3g})"
        self.box = getattr(density, "box", None)
        self.has_gradient = getattr(density, "has_gradient", False)
        # pointwise as its base is (mkgrid._pointwise): the finite-difference gradient's chunks may run threaded
        self.thread_safe = getattr(density, "thread_safe", False)

    def gradient(self, points: np.ndarray) -> np.ndarray:
        return self.t * self.base.gradient(points)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        return (1.0 - self.t) + self.t * self.base(points)

    def check_values(self, values, points, where: str = "") -> None:
        self.base.check_values(self.base(points), points, where)


def continuation(grid, density, opts, solver, timer, *, start_step: float = 0.25) -> tuple[Outcome, list]:
    """Follow :math:`\\rho_t` from :math:`t = 0` to 1 on ``grid`` (module notes).

    Returns
    -------
    outcome : Outcome
        The last solve: at :math:`t = 1` if the path was completed, else the
        failed step's, with the parameter reached in its message.
    path : list of (t, Outcome)
        Every accepted step.
    """
    loose = replace(opts, tol=max(opts.tol, opts.coarse_tol))
    t, dt = 0.0, start_step
    v, v_prev, t_prev = np.zeros(grid.shape), None, None
    path, fevals, iterations = [], 0, 0
    while True:
        t_next = min(1.0, t + dt)
        guess = v if v_prev is None else v + (v - v_prev) * (t_next - t) / (t - t_prev)
        step_opts = opts if t_next == 1.0 else loose
        problem = Problem(grid, BlendedDensity(density, t_next), timer, average=opts.average_density)
        out = policy_iteration(problem, step_opts, guess, solver)
        fevals += out.fevals
        iterations += out.iterations
        log.info("continuation cells %s t=%.4g: %s after %d iterations", grid.cells, t_next, out.status, out.iterations)
        if out.converged:
            path.append((t_next, out))
            if t_next == 1.0:
                out.fevals, out.iterations = fevals, iterations
                out.message = f"{out.message} (continuation in the density, {len(path)} steps)"
                return out, path
            v_prev, t_prev, v, t = v, t, out.state.v, t_next
            if out.iterations <= EASY_ITERATIONS:
                dt *= 2.0
            continue
        dt *= 0.5
        if dt < MIN_STEP:
            status = Status(out.status)
            out.message = (f"continuation in the density stalled at t = {t:.4g} (step {dt:.1e}): {out.message}")
            out.status, out.converged = status, False
            return out, path
