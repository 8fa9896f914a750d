"""Algorithm 1 of the thesis: regularised policy iteration with adaptive lambda (method ``thesis``)."""

from __future__ import annotations

import time

import numpy as np

from .options import ThesisOptions
from .problem import Problem, rms
from .result import IterationRecord, Outcome
from .status import Status

__all__ = ["thesis_algorithm"]


def thesis_algorithm(problem: Problem, opts: ThesisOptions, v0: np.ndarray, backend) -> Outcome:
    r"""Algorithm 1: policy iteration regularised by an adaptive :math:`\lambda`, (3.39).

    Each trial step solves :math:`(\lambda I + \mathbf A^{(m)})(\mathbf U^{(m+1)} -
    \mathbf U^{(m)}) = -\mathbf R^{(m)}`, which is (3.39).  A trial whose residual
    norm does not decrease is rejected and repeated from :math:`\mathbf U^{(m)}`
    with :math:`\lambda \leftarrow \min(\lambda\lambda_{amp}, \lambda_{max})`; at
    :math:`\lambda_{max}` the trial is accepted.  After an accepted decrease
    :math:`\lambda \leftarrow \max(\lambda\lambda_{damp}, \lambda_{min})`.  The
    run stops (steps 5 and 7) when :math:`\|\mathbf R\| <` tol, or when
    :math:`\|\mathbf R^{(m+1)}-\mathbf R^{(m)}\|` or
    :math:`\|\mathbf U^{(m+1)}-\mathbf U^{(m)}\|` is at most tol.  Every trial
    (linear solve and re-evaluation) is one function evaluation.
    """
    st = problem.evaluate(v0)
    lam = opts.lam
    history = []
    fevals = 0
    for it in range(opts.maxiter + 1):
        R = st.value
        nR = rms(R)
        rec = IterationRecord(it, nR, float(np.max(np.abs(R))), lam=lam, kappa=float(np.mean(R)),
                              grid_n=problem.grid.n)
        history.append(rec)
        if nR < opts.tol:
            return Outcome(st, float(np.mean(R)), True, Status.CONVERGED,
                            f"||R|| = {nR:.2e} < tol after {it} iterations", it, fevals, history)
        if it == opts.maxiter:
            break
        K = problem.matrix(st)
        while True:
            K_lam = K.copy()
            K_lam.data[problem.pattern.diagonal] += lam
            t = time.perf_counter()
            solve = backend.setup(K_lam)
            problem.timer.setup += time.perf_counter() - t
            t = time.perf_counter()
            dv = solve(-R.ravel(), rtol=1e-10).reshape(problem.grid.shape)
            problem.timer.solve += time.perf_counter() - t
            trial = problem.evaluate(st.v + dv)
            fevals += 1
            nR_new = rms(trial.value)
            step = rms(dv)
            rec.step, rec.function_evaluations = step, fevals
            dR = rms(trial.value - R)
            if dR <= opts.tol or step <= opts.tol:
                rule = "||R(m+1) - R(m)||" if dR <= opts.tol else "||U(m+1) - U(m)||"
                final = IterationRecord(it + 1, nR_new, float(np.max(np.abs(trial.value))), lam=lam,
                                        kappa=float(np.mean(trial.value)), grid_n=problem.grid.n)
                history.append(final)
                spread = float(np.ptp(trial.value))
                return Outcome(trial, float(np.mean(trial.value)), True, Status.CONVERGED,
                                f"{rule} <= tol = {opts.tol:.1e} after {it + 1} iterations (residual spread "
                                f"max R - min R = {spread:.2e})", it + 1, fevals, history)
            if nR_new < nR:
                lam = max(lam * opts.lam_damp, opts.lam_min)
                break
            if lam >= opts.lam_max:
                break
            lam = min(lam * opts.lam_amp, opts.lam_max)
        st = trial
        if not np.all(np.isfinite(st.value)):
            return Outcome(st, float("nan"), False, Status.DIVERGED, f"non-finite residual at iteration {it + 1}",
                            it + 1, fevals, history)
    return Outcome(st, float(np.mean(st.value)), False, Status.MAX_ITERATIONS,
                    f"no convergence in maxiter = {opts.maxiter} iterations (||R|| = {nR:.2e})",
                    opts.maxiter, fevals, history)
