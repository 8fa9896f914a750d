"""Newton / policy iteration on the singular Neumann system (methods ``newton`` and ``policy``)."""

from __future__ import annotations

import logging
import time

import numpy as np

from .options import NewtonOptions
from .problem import Problem, State, rms
from .result import IterationRecord, Outcome
from .status import Status

__all__ = ["policy_iteration", "NULL_SPACE_SHIFT"]

log = logging.getLogger(__name__)


def policy_iteration(problem: Problem, opts: NewtonOptions, v0: np.ndarray, backend) -> Outcome:
    """Newton / policy iteration on the singular Neumann system (methods ``newton``, ``policy``)."""
    grid = problem.grid
    st = problem.evaluate(v0)
    kappa = float(np.mean(st.value))
    history = []
    fevals = 0
    y2 = None
    for it in range(opts.maxiter + 1):
        r = st.value - kappa
        res_max = float(np.max(np.abs(r)))
        rec = IterationRecord(it, rms(r), res_max, kappa=kappa, grid_n=grid.n)
        history.append(rec)
        log.debug("n=%d it=%d |mu-kappa|max=%.3e kappa=%.3e", grid.n, it, res_max, kappa)
        if res_max <= opts.tol:
            return Outcome(st, kappa, True, Status.CONVERGED,
                            f"max |mu - kappa| = {res_max:.2e} <= tol = {opts.tol:.1e} after {it} iterations",
                            it, fevals, history)
        if it == opts.maxiter:
            break
        # Eisenstat-Walker-type forcing: loose far from the solution, never
        # tighter than what the stopping test needs
        rtol = min(1e-2, max(res_max**2, 0.1 * opts.tol / res_max, 1e-10))
        dv, dk, y2 = _null_space_step(problem, st, opts, backend, -r.ravel(), rtol, y2)
        dv = dv.reshape(grid.shape)
        step, phi0 = 1.0, rec.residual
        while True:
            trial = problem.evaluate(st.v + step * dv)
            fevals += 1
            k_trial = kappa + step * dk
            phi = rms(trial.value - k_trial)
            if not opts.line_search or phi <= (1 - 1e-4 * step) * phi0 or step <= 1 / 64:
                break
            step *= 0.5
        rec.step = rms(step * dv)
        rec.step_length = step
        rec.function_evaluations = fevals
        st, kappa = trial, k_trial
        if not np.all(np.isfinite(st.value)):
            return Outcome(st, kappa, False, Status.DIVERGED, f"non-finite residual at iteration {it + 1}",
                            it + 1, fevals, history)
    return Outcome(st, kappa, False, Status.MAX_ITERATIONS,
                    f"no convergence in maxiter = {opts.maxiter} iterations: max |mu - kappa| = {res_max:.2e} "
                    f"> tol = {opts.tol:.1e}", opts.maxiter, fevals, history)


#: shift of the multigrid variant of the null-space step (operator scale: the
#: smallest non-zero eigenvalue of L_A is about pi^2/d ~ 3)
NULL_SPACE_SHIFT = 1e-3


def _null_space_step(problem: Problem, st: State, opts, backend, rhs, rtol, y2):
    r"""Solve :math:`K\,\delta v - \delta\kappa\,\mathbf 1 = \kappa - \mu` for :math:`(\delta v, \delta\kappa)`.

    Direct backend: exactly, by pinning (two solves with one factorisation).
    Multigrid backend: with the shifted :math:`K_\varepsilon = K + \varepsilon I`,
    whose near-null vector is exactly :math:`\mathbf 1` (represented on every
    grid level, unlike the pinned matrix's, so the V-cycle keeps its speed):
    :math:`K_\varepsilon y = \kappa - \mu`, :math:`\delta v = y - \bar y\mathbf 1`,
    :math:`\delta\kappa = -\varepsilon\bar y`, which satisfies the equation up to
    :math:`\varepsilon(y - \bar y\mathbf 1)`, a relative error of about
    :math:`\varepsilon/\lambda_1 \approx 3\cdot10^{-4}` (an inexact Newton step).
    """
    exact = backend.name == "direct"
    K = problem.matrix(st, drift=opts.linearize_density, pin=exact, shift=0.0 if exact else NULL_SPACE_SHIFT)
    t = time.perf_counter()
    solve = backend.setup(K)
    problem.timer.setup += time.perf_counter() - t
    t = time.perf_counter()
    y1 = solve(rhs, rtol=rtol)
    if exact:
        y2 = solve(np.ones_like(rhs), x0=y2, rtol=rtol)
    problem.timer.solve += time.perf_counter() - t
    if exact:
        dk = -y1[problem.pin] / y2[problem.pin]
        return y1 + dk * y2, dk, y2
    mean = float(np.mean(y1))
    return y1 - mean, -NULL_SPACE_SHIFT * mean, None
