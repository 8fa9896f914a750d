"""Newton / policy iteration on the singular Neumann system (methods ``newton`` and ``policy``)."""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from ..linalg import LinearSolverError
from .options import NewtonOptions
from .problem import NonFiniteIterate, Problem, State, rms
from .result import IterationRecord, Outcome
from .status import Status

__all__ = ["policy_iteration", "iterate", "SerialLevel", "NULL_SPACE_SHIFT", "null_space_shift", "MIN_STEP"]

log = logging.getLogger(__name__)


#: smallest step length the backtracking line search tries
MIN_STEP = 2.0**-10
#: stagnation: less than this relative decrease of the RMS residual over STAGNATION_WINDOW iterations
STAGNATION_DECREASE = 0.01
STAGNATION_WINDOW = 6
#: steps that do not decrease the residual (by at most this factor up) taken per level before the line search fails
NONMONOTONE_STEPS = 5
NONMONOTONE_GROWTH = 1.5
#: without a line search, a residual this many times the initial one counts as divergence
DIVERGENCE_GROWTH = 1e6
#: a chord step (the last step's matrix and its factors or V-cycle, nothing assembled) is taken where the residual
#: it is predicted to leave, ``r * (r / r_previous)``, is at most this fraction of tol (:func:`_chord_expected`)
CHORD_PREDICTED = 0.5


def policy_iteration(problem: Problem, opts: NewtonOptions, v0: np.ndarray, solver) -> Outcome:
    r"""Newton / policy iteration on the singular Neumann system (methods ``newton``, ``policy``).

    Each step solves :math:`K\,\delta v - \delta\kappa\,\mathbf 1 = \kappa - \mu`
    (:func:`_null_space_step`) and backtracks (Armijo on the RMS of
    :math:`\mu - \kappa`, step lengths :math:`1, \tfrac12, \dots, 2^{-10}`).
    The run ends with a :class:`~mkgrid.solvers.status.Status`: converged
    (max :math:`|\mu-\kappa|` at most ``tol``), line search failed (no step
    length reduces the residual, after up to :data:`NONMONOTONE_STEPS` steps
    that let it grow by at most :data:`NONMONOTONE_GROWTH`: the residual of a
    density that jumps is not differentiable), stagnated (the RMS residual fell by less than
    1 % over 6 iterations), linear solver failed, diverged (a non-finite
    iterate, or without line search a residual :math:`10^6` times the first),
    or the iteration limit.  The loop is :func:`iterate` on a :class:`SerialLevel`.
    """
    return iterate(SerialLevel(problem, solver), opts, v0)


class SerialLevel:
    """The level of :func:`iterate` in one process: ``problem`` evaluated and ``solver`` stepping on the whole
    grid, every global quantity NumPy's.  (:class:`mkgrid.distributed.solve.Level` is the same interface over MPI
    ranks, its reductions collective.)"""

    def __init__(self, problem: Problem, solver):
        self.problem, self.solver, self.grid = problem, solver, problem.grid
        self._carry = _Carry()

    def evaluate(self, v: np.ndarray) -> State:
        return self.problem.evaluate(v)

    @staticmethod
    def mean(x) -> float:
        return float(np.mean(x))

    @staticmethod
    def rms(x) -> float:
        return rms(x)

    @staticmethod
    def max_abs(x) -> float:
        return float(np.max(np.abs(x)))

    @staticmethod
    def finite(x) -> bool:
        return bool(np.all(np.isfinite(x)))

    def step(self, st: State, opts, rhs: np.ndarray, rtol: float):
        """``(dv, dk)`` of :func:`_null_space_step`; the factorisation it keeps goes to the next step."""
        dv, dk, self._carry = _null_space_step(self.problem, st, opts, self.solver, rhs, rtol, self._carry)
        return dv, dk

    def chord(self, st: State, opts, rhs: np.ndarray, rtol: float):
        """``(dv, dk)`` of :func:`_chord_step` with the last step's solve, or ``None`` where it kept none."""
        return _chord_step(self.problem, self.solver, rhs, rtol, self._carry)


def iterate(level, opts: NewtonOptions, v0: np.ndarray) -> Outcome:
    """The loop of :func:`policy_iteration` on ``level`` (:class:`SerialLevel`, or the distributed level): its
    ``evaluate(v)`` gives a state with ``v`` and ``value``, its reductions ``mean``, ``rms``, ``max_abs`` and
    ``finite`` the global quantities, its ``step(state, opts, rhs, rtol)`` the Newton step ``(dv, dk)``."""
    grid = level.grid
    st = level.evaluate(v0)
    kappa = level.mean(st.value)
    history = []
    fevals = nonmonotone = 0
    for it in range(opts.maxiter + 1):
        r = st.value - kappa
        res_max = level.max_abs(r)
        rec = IterationRecord(it, level.rms(r), res_max, kappa=kappa, grid_n=max(grid.cells),
                              function_evaluations=fevals)
        history.append(rec)
        log.debug("cells %s it=%d |mu-kappa|max=%.3e kappa=%.3e", grid.cells, it, res_max, kappa)

        def outcome(status, message, st=st, kappa=kappa, it=it, fevals=fevals):
            return Outcome(st, kappa, status is Status.CONVERGED, status, message, it, fevals, history)

        if res_max <= opts.tol:
            return outcome(Status.CONVERGED,
                           f"max |mu - kappa| = {res_max:.2e} <= tol = {opts.tol:.1e} after {it} iterations")
        if it == opts.maxiter:
            break
        earlier = history[-1 - STAGNATION_WINDOW].residual if it >= STAGNATION_WINDOW else float("inf")
        if rec.residual > (1 - STAGNATION_DECREASE) * earlier:
            return outcome(Status.STAGNATED,
                           f"the residual stopped decreasing: max |mu - kappa| = {res_max:.2e} > tol = "
                           f"{opts.tol:.1e} after {it} iterations")
        if not opts.line_search and rec.residual > DIVERGENCE_GROWTH * history[0].residual:
            return outcome(Status.DIVERGED, f"the residual grew to {rec.residual:.2e} at iteration {it}")
        rtol = _forcing(res_max, opts.tol)
        try:
            chord = _chord_expected(history, opts.tol) and \
                (pair := level.chord(st, opts, -r.reshape(-1), rtol)) is not None
            rec.chord = chord
            dv, dk = pair if chord else level.step(st, opts, -r.reshape(-1), rtol)
        except LinearSolverError as e:
            return outcome(Status.LINEAR_SOLVER_FAILED, f"iteration {it + 1}: {e}")
        if not (level.finite(dv) and np.isfinite(dk)):
            return outcome(Status.LINEAR_SOLVER_FAILED, f"iteration {it + 1}: the Newton step is not finite")
        dv = dv.reshape(st.v.shape)
        step, phi0 = 1.0, rec.residual
        best = (float("inf"), None, 0.0)
        # the line search needs only the current potential: the rest of the state (controls, vertices, density:
        # ~130 bytes per vertex in 3-D, at the solve's peak beside the trial's) is let go, and evaluated again
        # (the same values) only where the level ends here
        v_now, st, r, outcome, trial = st.v, None, None, None, None
        while True:
            try:
                trial = level.evaluate(v_now + step * dv)
                phi = level.rms(trial.value - (kappa + step * dk))
            except NonFiniteIterate:
                trial, phi = None, float("inf")
            fevals += 1
            if phi < best[0]:
                best = (phi, trial, step)
            if not opts.line_search or phi <= (1 - 1e-4 * step) * phi0 or step <= MIN_STEP:
                break
            step *= 0.5
        if opts.line_search and not phi <= (1 - 1e-4 * step) * phi0:
            # where the residual is not differentiable (a density that jumps) no step may decrease it; a few
            # steps that raise it by at most NONMONOTONE_GROWTH are taken before the level gives up
            if nonmonotone < NONMONOTONE_STEPS and best[0] <= NONMONOTONE_GROWTH * phi0:
                nonmonotone += 1
                phi, trial, step = best
                log.info("cells %s it=%d: no decrease, non-monotone step %.3g (residual x%.3f)", grid.cells, it, step,
                         phi / phi0)
            else:
                return Outcome(level.evaluate(v_now), kappa, False, Status.LINE_SEARCH_FAILED,
                               f"iteration {it + 1}: no step length down to {MIN_STEP:.1e} reduces the residual "
                               f"(max |mu - kappa| = {res_max:.2e} > tol = {opts.tol:.1e})", it, fevals, history)
        if trial is None or not np.isfinite(phi):
            return Outcome(level.evaluate(v_now), kappa, False, Status.DIVERGED,
                           f"iteration {it + 1}: the iterate is not finite", it, fevals, history)
        rec.step = level.rms(step * dv)
        rec.step_length = step
        rec.function_evaluations = fevals
        st, kappa = trial, kappa + step * dk
    return Outcome(st, kappa, False, Status.MAX_ITERATIONS,
                   f"no convergence in maxiter = {opts.maxiter} iterations: max |mu - kappa| = {res_max:.2e} "
                   f"> tol = {opts.tol:.1e}", opts.maxiter, fevals, history)


def _chord_expected(history: list, tol: float) -> bool:
    r"""Whether the step from the last iterate of ``history`` reuses the step before's matrix (a chord step).

    Where Newton converges quadratically, the chord step contracts the residual about as much as the last Newton
    step did: from :math:`r` it leaves about :math:`r\,(r / r_{previous})`.  It is taken where that is at most
    :data:`CHORD_PREDICTED` times ``tol`` (the step expected to be the last), never twice in a row, and never
    after a step shorter than 1: it spares the assembly of the Newton matrix and the set-up of its solver (measured
    2026-12-13, 2 cores AMD EPYC, Example 6 at 80^3: the fourth fine step took the residual from 1.3e-5 to 9.8e-8
    against tol = 1e-5 as a chord step, the assembly of the solve 0.65 -> 0.53 s).  Where it falls short the
    next step is a Newton step again.
    """
    if len(history) < 2 or history[-2].chord or not history[-2].step_length == 1.0:
        return False
    r, previous = history[-1].residual_max, history[-2].residual_max
    return r * (r / previous) <= CHORD_PREDICTED * tol


def _forcing(res_max: float, tol: float) -> float:
    r"""The relative tolerance of a Newton step's linear solve: Eisenstat-Walker-type forcing, loose far from the
    solution, never tighter than what the stopping test needs.

    :math:`\eta = \min(\eta_{max}, \max(\eta_0, 0.1\,tol/r))` (:data:`FORCING_MAX`) with :math:`\eta_0 = r`
    while :math:`r^2 \ge tol` and :math:`\eta_0 = r^2` once :math:`r^2 < tol`.  Why: far from the solution the
    step's residual falls by its nonlinear part (about 0.03 on Example 4's first fine step at 80^3), far more than
    a linear solve to :math:`r`
    leaves, so :math:`r^2` over-solved it; the step expected to be the last (quadratic convergence gives about
    :math:`r^2 < tol`) must not be held above tol by its linear error (with :math:`r` throughout, Example 1 at 80^2
    took a third fine step, its second ending at 1.01e-5 against tol = 1e-5).  Measured 2026-12-13 (2 cores AMD
    EPYC, best of 3 side by side in one process, two runs): the same Newton steps on Examples 1, 3-6 from 32^2 to
    512^2 and at 80^3; :math:`r^2 \to r`: Example 4 at 80^3 1.73 -> 1.61 s, Example 1 at 512^2 0.41 -> 0.36 s;
    :math:`r \to` this rule: Example 4 at 80^3 1.53 -> 1.46 s, Example 1 at 80^2 0.027 -> 0.023 s.  The cap
    :math:`\eta_{max}` only binds on first steps (r > 0.01, from an interpolated coarse solution); see
    :data:`FORCING_MAX`."""
    return min(FORCING_MAX, max(res_max if res_max * res_max >= tol else res_max * res_max, 0.1 * tol / res_max,
                                1e-10))


#: the loosest relative tolerance of a Newton step's linear solve (:func:`_forcing`).  Measured 2026-12-13 (2 cores
#: AMD EPYC, best of 2 in one process, after the central control correction): 1e-2 -> 3e-2 gave Example 4 at 80^3
#: 5 -> 4 linear iterations, 1.60 -> 1.45 s; Example 6 at 80^3 4 -> 3 fine steps, 2.78 -> 2.44 s; Examples 1-6 at
#: 32^2 ... 1024^2, 40^3 and 128^3 the same Newton steps and times to noise, but Example 2 at 64^2, 2 -> 3 fine steps
#: (15 -> 16 ms); 5e-2 and 1e-1 gave the same steps as 3e-2 on these.  The hard-density suite keeps its statuses.
FORCING_MAX = 3e-2


#: shift of the multigrid variant of the null-space step on the unit box, relative to the operator (the smallest
#: non-zero eigenvalue of L_A is about pi^2/d ~ 3 there); on a box it is scaled with that eigenvalue
#: (:func:`null_space_shift`)
NULL_SPACE_SHIFT = 1e-3


def null_space_shift(grid) -> float:
    r"""The shift :math:`\varepsilon` of the null-space step on ``grid``: :data:`NULL_SPACE_SHIFT` over the square
    of the box's longest side.

    Why scaled: the smallest non-zero eigenvalue of :math:`L_A` is about :math:`\pi^2/(d L^2)` on a box of
    longest side :math:`L`, and the step is exact up to :math:`\varepsilon/\lambda_1`.  An absolute shift (as
    before 2026-12-14) made that ratio :math:`3\cdot10^{-4} L^2`: on a box 1000 wide the step was mostly the shift's
    error, and Newton ended ``max_iterations`` where the unit box converged in 3 steps.
    """
    longest = float(np.max(grid.lengths))
    return NULL_SPACE_SHIFT / (longest * longest)


#: a factorisation from an earlier Newton step on the same grid is reused as the preconditioner of at most this
#: many Richardson iterations (each one product with the new matrix and one solve with the old factors) ...
REUSE_ITERATIONS = 8
#: ... while each reduces the residual by at least this factor and the iterations still needed at the observed
#: rate stay within that limit; else the new matrix is factored
REUSE_CONTRACTION = 0.5


@dataclass
class _Carry:
    """What one Newton step hands the next on the same grid: the last factorisation (direct solver), or the last
    multigrid solve (its V-cycle and Krylov operator) for a chord step (:func:`_chord_step`).  In the stencil
    format that holds nothing beyond the hierarchy but the exact matrix's differing rows; on the CSR path (no numba,
    or PyAMG's smoother) the two CSR matrices stay through the line search, so that every path takes the same
    steps."""

    solve: object = None
    #: the last step's matrix (direct solver; with numba the Problem's one CSR matrix, valid until the next step),
    #: and whether ``solve`` is its own factorisation (else one of a step before, which _refine iterated with)
    matrix: object = None
    factored: bool = False
    krylov: object = None


def _refine(K, solve, B: np.ndarray, rtol: float):
    """Richardson iteration on ``K X = B`` preconditioned by an earlier factorisation ``solve``; ``None``
    where it does not reach ``rtol`` (relative, per column) within :data:`REUSE_ITERATIONS` iterations (or the
    fewer its ``reuse_iterations`` allows, :class:`~mkgrid.linalg.DirectSolver`) each
    contracting by :data:`REUSE_CONTRACTION`, or where the iterations still needed at the observed rate
    would pass that limit.  Decided by counts, never by the clock: the same input gives the same grid
    whatever the machine's load (a time budget here made two identical solves differ by 4e-8)."""
    # a factorisation cheap against its solves (a small band LU) says how many iterations it is worth
    limit = min(REUSE_ITERATIONS, getattr(solve, "reuse_iterations", REUSE_ITERATIONS))
    if limit <= 0:
        return None
    norm_b = np.sqrt(np.sum(B * B, axis=0))
    norm_b[norm_b == 0] = 1.0
    X = solve(B)
    previous = 1.0  # the first residual, (I - K M^-1) B, is the rate itself
    for k in range(limit):
        R = B - K @ X
        rel = float(np.max(np.sqrt(np.sum(R * R, axis=0)) / norm_b))
        if rel <= rtol:
            return X
        rate = rel / previous
        if not rate <= REUSE_CONTRACTION:
            return None
        needed = math.ceil(math.log(rtol / rel) / math.log(rate))
        if k + 1 + needed > limit:
            return None
        previous = rel
        X += solve(R)
    return None


def _null_space_step(problem: Problem, st: State, opts, solver, rhs, rtol, carry=None):
    r"""Solve :math:`K\,\delta v - \delta\kappa\,\mathbf 1 = \kappa - \mu` for :math:`(\delta v, \delta\kappa)`.

    Returns ``dv, dk`` and what the next step on the same grid takes as ``carry``.

    With the density linearised, :math:`K` is the exact derivative of the residual
    (:meth:`~mkgrid.solvers.problem.Problem.newton_matrices`): factored as it is by the direct solver; the
    multigrid solver's V-cycle is built from the monotone matrix beside it, the Krylov iteration runs on
    :math:`K`, and where that fails the monotone matrix gives the step.

    Direct solver: by pinning (two solves with one factorisation, both right-hand sides at once).  The
    factorisation of an earlier step is kept: the next step first tries it as the preconditioner of a few
    Richardson iterations to the forcing tolerance ``rtol`` (:func:`_refine`), and factors its own matrix
    only where they do not converge fast.
    Multigrid solver: with the shifted :math:`K_\varepsilon = K + \varepsilon I`,
    whose near-null vector is exactly :math:`\mathbf 1` (represented on every
    grid level, unlike the pinned matrix's, so the V-cycle keeps its speed):
    :math:`K_\varepsilon y = \kappa - \mu`, :math:`\delta v = y - \bar y\mathbf 1`,
    :math:`\delta\kappa = -\varepsilon\bar y`, which satisfies the equation up to
    :math:`\varepsilon(y - \bar y\mathbf 1)`, a relative error of about
    :math:`\varepsilon/\lambda_1 \approx 3\cdot10^{-4}` (an inexact Newton step).
    """
    carry = carry if isinstance(carry, _Carry) else _Carry()
    # the last multigrid solve's matrix lies in the hierarchy the new one is assembled into: it goes first
    carry.krylov = None
    exact = solver.name == "direct"
    shift = 0.0 if exact else null_space_shift(problem.grid)
    if not exact and opts.linearize_density and problem._constants is not None and \
            getattr(solver, "stencil_format", False):
        y1, carry.krylov = _stencil_step(problem, st, solver, rhs, rtol, shift)
        return _shifted_step(y1, shift) + (carry,)
    if opts.linearize_density and exact:
        K = problem.newton_matrix(st, pin=True)  # the direct solver never reads the monotone matrix
    elif opts.linearize_density:
        K, M = problem.newton_matrices(st, shift=shift)
    else:
        K, M = problem.matrix(st, pin=exact, shift=shift), None
    if exact:
        B = np.empty((rhs.size, 2))
        B[:, 0], B[:, 1] = rhs, 1.0
        t = time.perf_counter()
        Y = _refine(K, carry.solve, B, rtol) if carry.solve is not None else None
        problem.timer.solve += time.perf_counter() - t
        carry.matrix, carry.factored = K, Y is None
        if Y is None:
            t = time.perf_counter()
            carry.solve = solver.setup(K)
            problem.timer.setup += time.perf_counter() - t
            t = time.perf_counter()
            Y = carry.solve(B)
            problem.timer.solve += time.perf_counter() - t
        return _pinned_step(problem, Y) + (carry,)
    y1, carry.krylov = _krylov_step(problem, solver, K, M, rhs, rtol)
    return _shifted_step(y1, shift) + (carry,)


def _shifted_step(y1: np.ndarray, shift: float):
    """``(dv, dk)`` from the multigrid solver's solution ``y1`` of the system shifted by ``shift`` (its mean
    removed)."""
    mean = float(np.mean(y1))
    return y1 - mean, -shift * mean


def _pinned_step(problem: Problem, Y: np.ndarray):
    """``(dv, dk)`` from the direct solver's two solutions ``Y`` of the pinned system."""
    y1, y2 = Y[:, 0], Y[:, 1]
    dk = -y1[problem.pin] / y2[problem.pin]
    return y1 + dk * y2, dk


def _chord_step(problem: Problem, solver, rhs, rtol, carry):
    r"""The null-space step of :func:`_null_space_step` with the last step's matrix on the new right-hand side (a
    chord step): the direct solver's last matrix and factors (:func:`_refine`), or the multigrid solve the stencil
    path kept (its Krylov operator and V-cycle); nothing is assembled or set up.  ``None`` where the last step kept
    neither, or where the reused iteration fails or converges slowly (a Newton step is taken instead)."""
    if not isinstance(carry, _Carry):
        return None
    if solver.name == "direct":
        if carry.solve is None or carry.matrix is None:
            return None
        B = np.empty((rhs.size, 2))
        B[:, 0], B[:, 1] = rhs, 1.0
        t = time.perf_counter()
        # the last matrix's own factors solve it; factors of a step before are iterated with on it (_refine)
        Y = carry.solve(B) if carry.factored else _refine(carry.matrix, carry.solve, B, rtol)
        problem.timer.solve += time.perf_counter() - t
        return None if Y is None else _pinned_step(problem, Y)
    if carry.krylov is None:
        return None
    t = time.perf_counter()
    try:
        y1 = carry.krylov(rhs, rtol=rtol)
    except LinearSolverError as e:
        log.info("cells %s: the chord step failed (%s); a Newton step instead", problem.grid.cells, e)
        return None
    finally:
        problem.timer.solve += time.perf_counter() - t
    return _shifted_step(y1, null_space_shift(problem.grid))


def _krylov_step(problem: Problem, solver, K, M, rhs, rtol):
    """Solve ``K y = rhs`` to ``rtol`` with the V-cycle built from ``M`` (``None``: from ``K``); where the Krylov
    iteration on ``K`` fails, the monotone ``M`` gives the step.  Set-up and solve are timed on ``problem.timer``.
    Returns ``y`` and the solve that gave it (``solve(rhs, rtol=...)``, its matrices with it)."""
    t = time.perf_counter()
    solve = solver.setup(K, preconditioner=M)
    problem.timer.setup += time.perf_counter() - t
    t = time.perf_counter()
    try:
        y = solve(rhs, rtol=rtol)
    except LinearSolverError as e:
        if M is None:
            raise
        # the exact derivative is no M-matrix where the drift is strong: the monotone matrix still gives a step
        log.info("cells %s: the exact Newton matrix failed (%s); the monotone one instead", problem.grid.cells, e)
        del solve, K  # the exact matrix's values go before the monotone one's V-cycle is built
        solve = solver.setup(M)
        y = solve(rhs, rtol=rtol)
    problem.timer.solve += time.perf_counter() - t
    return y, solve


def _stencil_step(problem: Problem, st: State, solver, rhs, rtol, shift: float):
    r"""The multigrid null-space step of :func:`_null_space_step` with the matrices in the stencil format.

    The monotone matrix is assembled into the hierarchy's finest level (:meth:`Problem.newton_stencils`,
    :meth:`~mkgrid.linalg.MultigridSolver.stencil_buffer`), the exact one beside it only where it differs; the
    Krylov iteration applies them as they are.  Why: one array of values per matrix, no CSR copy, no pattern, no
    older generation (measured at 128^3, Example 4: 1.45 kB per vertex at the peak before, see docs/method.md).
    Returns ``y`` (the solution of :math:`K_\varepsilon y = \kappa - \mu`, mean not yet removed) and the solve
    that gave it.
    """
    # no reference to the matrices here: where K fails, _krylov_step lets its values go
    return _krylov_step(problem, solver, *problem.newton_stencils(st, solver.stencil_buffer, shift=shift), rhs, rtol)
