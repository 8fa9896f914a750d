r"""Algorithm 1 of the thesis: regularised policy iteration with adaptive lambda (method ``thesis``).

The thesis leaves three things unstated: the norm :math:`\|\cdot\|`, the
tolerance, and how the inconsistent Neumann system shows in the residual.  A
:class:`Reading` fixes them; :data:`STOPPING` holds the two presets of
:class:`~mkgrid.solvers.options.ThesisOptions`'s ``stopping``: ``"tight"``
(the default: RMS norms, tol :math:`10^{-8}`, runs to the discrete solution)
and ``"thesis"`` (the reading that comes closest to the iteration counts,
function evaluations and Errors of Tables 4.1-4.6; ``docs/method.md``,
"Algorithm 1 as the thesis ran it").
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..linalg import LinearSolverError
from .options import ThesisOptions
from .problem import NonFiniteIterate, Problem, rms
from .result import IterationRecord, Outcome
from .status import Status

__all__ = ["thesis_algorithm", "Reading", "STOPPING", "NORMS"]

#: the norms a reading may use: root mean square, Euclidean (2-norm) and maximum over the vertices
NORMS = {
    "rms": rms,
    "2": lambda x: float(np.sqrt(np.sum(np.square(x)))),
    "max": lambda x: float(np.max(np.abs(x))),
}


@dataclass(frozen=True)
class Reading:
    r"""One reading of Algorithm 1's unstated norm and tolerance.

    Parameters
    ----------
    norm : str
        Norm of :math:`\mathbf R` in steps 5, 7 and 8 (:data:`NORMS`).
    centre_residual : bool
        Measure :math:`\mathbf R - \bar R\mathbf 1` (without its constant
        part, which settles at :math:`\kappa \ne 0` on the inconsistent
        system) instead of :math:`\mathbf R`.
    step_norm : str
        Norm of :math:`\mathbf U^{(m+1)}-\mathbf U^{(m)}` in step 7.
    centre_step : bool
        Measure the step without its mean (the constant drift
        :math:`-\kappa/\lambda` per step of (3.39) on the inconsistent system).
    tol : float
        The tolerance of steps 5 and 7.
    sufficient_decrease : bool
        Step 8's "\|R\| keeps decreasing" read at the tolerance: a trial is
        accepted only if its residual norm is below :math:`\|\mathbf R^{(m)}\|
        -` tol (by default: below :math:`\|\mathbf R^{(m)}\|`, as printed).
    """

    norm: str = "rms"
    centre_residual: bool = False
    step_norm: str = "rms"
    centre_step: bool = False
    tol: float = 1e-8
    sufficient_decrease: bool = False

    def __post_init__(self):
        for name in ("norm", "step_norm"):
            if getattr(self, name) not in NORMS:
                raise ValueError(f"{name} must be one of {', '.join(NORMS)}, got {getattr(self, name)!r}")

    def margin(self) -> float:
        r"""How much a trial must decrease :math:`\|\mathbf R\|` to be accepted (step 8)."""
        return self.tol if self.sufficient_decrease else 0.0

    def residual(self, R: np.ndarray) -> float:
        """:math:`\\|\\mathbf R\\|` in this reading."""
        return NORMS[self.norm](R - np.mean(R) if self.centre_residual else R)

    def step(self, dU: np.ndarray) -> float:
        """:math:`\\|\\mathbf U^{(m+1)}-\\mathbf U^{(m)}\\|` in this reading."""
        return NORMS[self.step_norm](dU - np.mean(dU) if self.centre_step else dU)


#: the presets of ``ThesisOptions.stopping``: ``"tight"`` runs to the discrete solution; ``"thesis"`` is
#: the reading whose iterations, function evaluations and Errors come closest to Tables 4.1-4.6 (of those
#: tried, docs/method.md): R and U without their constant parts, the step in the maximum norm, tol 1e-5
STOPPING = {
    "tight": Reading("rms", False, "rms", False, 1e-8),
    "thesis": Reading("rms", True, "max", True, 1e-5),
}


def thesis_algorithm(problem: Problem, opts: ThesisOptions, v0: np.ndarray, solver, *,
                     reading: Reading | None = None, observer=None) -> Outcome:
    r"""Algorithm 1: policy iteration regularised by an adaptive :math:`\lambda`, (3.39).

    Step by step, at iteration :math:`m` with the accepted iterate
    :math:`\mathbf U^{(m)}` and its residual :math:`\mathbf R^{(m)}` (steps 3-4):

    5. return :math:`\mathbf U^{(m)}` if :math:`\|\mathbf R^{(m)}\| <` tol;
    6. solve :math:`(\lambda I + \mathbf A^{(m)})(\mathbf U^{(m+1)} -
       \mathbf U^{(m)}) = -\mathbf R^{(m)}`, which is (3.39);
    7. return :math:`\mathbf U^{(m)}` (step 11) if
       :math:`\|\mathbf R^{(m)}-\mathbf R^{(m-1)}\| \le` tol (two accepted
       iterates; not at :math:`m = 0`) or
       :math:`\|\mathbf U^{(m+1)}-\mathbf U^{(m)}\| \le` tol;
    8. evaluate the trial :math:`\mathbf U^{(m+1)}` (one function
       evaluation); if its residual norm is below :math:`\|\mathbf R^{(m)}\|`,
       accept it and set :math:`\lambda \leftarrow \lambda\lambda_{damp}` unless
       :math:`\lambda = \lambda_{min}`, i.e.
       :math:`\lambda \leftarrow \max(\lambda\lambda_{damp}, \lambda_{min})`:
       the printed rule wherever :math:`\lambda` lies on the grid
       :math:`\lambda_{min}\lambda_{amp}^k` (the tables' parameters), and never
       below the minimum §3.4 specifies (a literal ``lam == lam_min`` test
       misses it through rounding, :math:`0.1\cdot 0.1 \ne 0.01`, and damps on);
    9. else, as §3.4's text says, reject it: :math:`\lambda \leftarrow
       \min(\lambda\lambda_{amp}, \lambda_{max})` and back to step 6 from
       :math:`\mathbf U^{(m)}`; the amplification is bounded by
       :math:`\lambda_{max}` (§3.4), where the trial is accepted.

    *Iterations* count accepted steps (the index :math:`m` of the returned
    iterate), *function evaluations* the evaluated trials.

    Parameters
    ----------
    problem, opts, v0, solver
        The discrete system, the options, the start :math:`v = u - \tfrac12|x|^2`
        and the linear solver.
    reading : Reading, optional
        Norms and tolerance; default ``STOPPING[opts.stopping]`` with
        ``opts.tol`` when given.
    observer : callable, optional
        Called as ``observer(event, **data)`` at every ``"iterate"``
        (``m, state, previous``: the residual array of :math:`\mathbf U^{(m-1)}`
        or ``None``, ``fevals``), ``"trial"`` (``m, step``: the array
        :math:`\mathbf U^{(m+1)}-\mathbf U^{(m)}`, ``lam``) and ``"evaluated"``
        (``m, value``: the trial's residual array, ``lam``, ``decision``:
        ``"accept"``, ``"reject"`` or ``"cap"``, accepted at
        :math:`\lambda_{max}`).  Used by ``docs/scripts/make_tables.py`` to
        record whole runs.
    """
    if reading is None:
        reading = opts.reading()
    tol, margin = reading.tol, reading.margin()
    grid = problem.grid
    # the thesis's lambda and step tolerance are the unit box's: on a box of longest side L the problem is the unit
    # box's with the potential scaled by L^2 (K by 1/L^2), so lambda acts as lambda / L^2 and the step is measured
    # over L^2 (before 2026-12-14, absolute: a box 1000 wide stopped at the identity after 1 iteration, converged)
    scale = float(np.max(grid.lengths)) ** 2
    st = problem.evaluate(v0)
    lam = float(opts.lam)
    history: list[IterationRecord] = []
    fevals = 0
    R_prev = None
    for m in range(opts.maxiter + 1):
        R = st.value  # steps 3-4
        nR = reading.residual(R)
        rec = IterationRecord(m, rms(R), float(np.max(np.abs(R))), lam=lam, kappa=float(np.mean(R)),
                              function_evaluations=fevals, grid_n=max(grid.cells))
        history.append(rec)
        if observer is not None:
            observer("iterate", m=m, state=st, previous=R_prev, fevals=fevals)
        if nR < tol:  # step 5
            return _done(st, Status.CONVERGED, f"||R|| = {nR:.2e} < tol = {tol:.1e} after {m} iterations",
                         m, fevals, history)
        if m == opts.maxiter:
            break
        dR = reading.residual(R - R_prev) if R_prev is not None else np.inf
        K = problem.matrix(st)
        while True:
            try:
                dv = _regularised_step(problem, solver, K, R, lam / scale)  # step 6
            except LinearSolverError as e:
                return _done(st, Status.LINEAR_SOLVER_FAILED, f"iteration {m}: {e} (lambda = {lam:.0e})",
                             m, fevals, history)
            rec.step, rec.lam = rms(dv), lam
            if observer is not None:
                observer("trial", m=m, step=dv, lam=lam)
            if not np.all(np.isfinite(dv)):
                return _done(st, Status.LINEAR_SOLVER_FAILED, f"non-finite step at iteration {m} "
                             f"(lambda = {lam:.0e})", m, fevals, history)
            step = reading.step(dv / scale)
            if dR <= tol or step <= tol:  # step 7, returning U(m) (step 11)
                rule = (f"||R(m) - R(m-1)|| = {dR:.2e}" if dR <= tol else f"||U(m+1) - U(m)|| = {step:.2e}")
                return _done(st, Status.CONVERGED, f"{rule} <= tol = {tol:.1e} after {m} iterations "
                             f"(||R|| = {nR:.2e}, mean R = {np.mean(R):.2e})", m, fevals, history)
            try:
                trial = problem.evaluate(st.v + dv)
            except NonFiniteIterate:
                trial = None
            fevals += 1
            rec.function_evaluations = fevals
            if trial is None or not np.all(np.isfinite(trial.value)):
                return _done(st, Status.DIVERGED, f"non-finite residual at iteration {m + 1}", m, fevals, history)
            if reading.residual(trial.value) < nR - margin:
                decision = "accept"
            else:
                decision = "cap" if lam >= opts.lam_max else "reject"
            if observer is not None:
                observer("evaluated", m=m, value=trial.value, lam=lam, decision=decision)
            if decision == "accept":  # step 8: damp unless lambda = lambda_min, never below it
                lam_next = max(lam * opts.lam_damp, opts.lam_min)
                break
            if decision == "cap":
                lam_next = lam
                break
            lam = min(lam * opts.lam_amp, opts.lam_max)  # step 9: back to step 6
        R_prev, st, lam = R, trial, lam_next
    return _done(st, Status.MAX_ITERATIONS, f"no convergence in maxiter = {opts.maxiter} iterations "
                 f"(||R|| = {reading.residual(st.value):.2e}, tol = {tol:.1e})", opts.maxiter, fevals, history)


def _regularised_step(problem: Problem, solver, K, R: np.ndarray, lam: float) -> np.ndarray:
    K_lam = K.copy()
    K_lam.data[problem.pattern.diagonal] += lam
    t = time.perf_counter()
    solve = solver.setup(K_lam)
    problem.timer.setup += time.perf_counter() - t
    t = time.perf_counter()
    dv = solve(-R.ravel(), rtol=1e-10).reshape(problem.grid.shape)
    problem.timer.solve += time.perf_counter() - t
    return dv


def _done(st, status: Status, message: str, m: int, fevals: int, history: list) -> Outcome:
    return Outcome(st, float(np.mean(st.value)), status is Status.CONVERGED, status, message, m, fevals, history)
