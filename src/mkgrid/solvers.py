r"""Nonlinear solvers for the discrete HJB / Monge-Ampere system.

The unknown is :math:`v = u - \tfrac12|x|^2` at every vertex; the discrete
equation at a vertex is :math:`\mu_i(v) = \kappa`, where :math:`\mu_i` is the
discrete HJB value (3.14)/(3.32) (the residual :math:`\mathbf R` of (3.36)) and
:math:`\kappa` a scalar.

Why a scalar :math:`\kappa`
---------------------------
With the Neumann condition the matrix :math:`\mathbf A(\mathcal C)` of (3.38)
has the constants as null space (zero row sums) and, as the thesis observes,
the discrete right-hand side is not in its range: discrete mass balance does
not hold exactly.  The thesis's regularised iteration (3.39) then drifts by a
constant per step, :math:`(\lambda I + \mathbf A)\,c\mathbf 1 = \lambda c\mathbf 1`,
while its residual settles at the constant :math:`-\lambda c`; it stops when the
residual no longer changes.  What it reaches is therefore the solution of
:math:`\mu_i(v) = \kappa` for all :math:`i`, :math:`v` up to a constant -- as many
equations as unknowns, :math:`\kappa = O(h^2)` fixed by the discrete
compatibility.  The default solver computes exactly that pair directly.

Methods
-------
``"newton"`` (default)
    Policy iteration on the singular Neumann system with the null space
    handled by pinning: each step solves
    :math:`K\,\delta v - \delta\kappa\,\mathbf 1 = \kappa - \mu(v)` with
    :math:`\delta v_p = 0` at one vertex :math:`p`, using two solves with the
    non-singular M-matrix :math:`\hat K = K + s\,e_pe_p^T`:
    :math:`\delta v = y_1 + \delta\kappa\,y_2`, :math:`\hat K y_1 = \kappa-\mu`,
    :math:`\hat K y_2 = \mathbf 1`, :math:`\delta\kappa = -y_{1,p}/y_{2,p}`
    (direct solver); with multigrid, one solve with the shifted
    :math:`K + \varepsilon I` instead (see :func:`_null_space_step`).
    :math:`K = L_A - \beta\cdot\nabla_h` linearises also the lagged
    :math:`f = \rho/\rho'(\nabla u)`: by the envelope theorem
    :math:`\partial\mu/\partial H = -A` and
    :math:`\partial\mu/\partial(\nabla u) = -(\det A\,f)^{1/n}\nabla\log\rho'`,
    so :math:`\beta = (\det A\,f)^{1/n}\nabla\log\rho'(\nabla u)`, discretised
    by central differences where they keep :math:`K` an M-matrix and upwind
    elsewhere (normal components vanish on faces, where
    :math:`\partial_n v = 0`).  A backtracking line search on the
    RMS of :math:`\mu - \kappa` globalises the step; coarse-to-fine
    (nested) iteration provides the initial guess.
``"policy"``
    The same without the density linearisation and without nesting: plain
    policy iteration (Howard's algorithm) with lagged :math:`f`, i.e. (3.37)-(3.38)
    with the null space handled directly instead of through :math:`\lambda`.
``"thesis"``
    Algorithm 1 of the thesis: regularised policy iteration (3.39) with the
    adaptive :math:`\lambda` and its stopping rules.

Norms
-----
:math:`\|\cdot\|` is the root mean square over the vertices (a discrete
:math:`L^2` norm on the unit domain), for residuals and for
:math:`\mathbf U^{(m+1)}-\mathbf U^{(m)}` alike.
"""

from __future__ import annotations

import logging
import resource
import time
from dataclasses import dataclass, field, fields, replace

import numpy as np

from ._optional import available
from .controls import ControlField, optimal_controls, thesis_angles
from .density import Density, as_density
from .diagnostics import Diagnostics, diagnose
from .errors import InputError
from .grid import Grid, refine_cubic
from .linalg import LINEAR_SOLVERS, make_linear_solver, preload
from .stencils import gradient, monotone_violations, operator_coefficients, pattern, second_differences

__all__ = ["NewtonOptions", "ThesisOptions", "IterationRecord", "GridResult", "METHODS", "solve",
           "policy_iteration", "thesis_algorithm", "Problem"]

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------
# options
# ---------------------------------------------------------------------------

def _check_positive(name, value, *, integer=False):
    number = (int, np.integer) if integer else (int, float, np.floating, np.integer)
    if isinstance(value, bool) or not isinstance(value, number) or not np.isfinite(value) or value <= 0:
        kind = "an integer" if integer else "a number"
        raise InputError(f"option {name} must be {kind} > 0, got {value!r}")


@dataclass(frozen=True, kw_only=True)
class NewtonOptions:
    """Options of the ``"newton"`` and ``"policy"`` methods.

    Parameters
    ----------
    tol : float, optional
        Stop when :math:`\\max_i|\\mu_i - \\kappa|` is at most ``tol``.  The
        default, :math:`10^{-5}\\min(1, (80/N)^2)`, follows the discretisation
        error (a residual perturbs :math:`J_{num}` by about its size, and
        :math:`|J_{num}-J'| \\approx 100h^2` pointwise): it reproduces the
        equidistribution error of a tightly solved reference to three
        significant digits (``BENCHMARKS.md``, ``docs/method.md``).
    coarse_tol : float
        Tolerance of the coarse levels of a nested solve (they only provide
        the initial guess, whose error is dominated by the coarse grid's
        discretisation error).
    maxiter : int
        Most iterations on the finest grid.
    linearize_density : bool
        Include the :math:`\\nabla u`-dependence of :math:`f` in the Jacobian.
    nested : bool
        Coarse-to-fine: start from the cubic interpolation of the solution on
        the grid with half the cells (recursively, while ``n`` is even and
        at least 16).
    line_search : bool
        Backtrack on the RMS residual.
    linear_solver : str
        ``"auto"``, ``"direct"`` or ``"multigrid"``.
    """

    tol: float | None = None
    coarse_tol: float = 1e-3
    maxiter: int = 50
    linearize_density: bool = True
    nested: bool = True
    line_search: bool = True
    linear_solver: str = "auto"

    def __post_init__(self):
        if self.tol is not None:
            _check_positive("tol", self.tol)
        _check_positive("coarse_tol", self.coarse_tol)
        _check_positive("maxiter", self.maxiter, integer=True)
        for name in ("linearize_density", "nested", "line_search"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise InputError(f"option {name} must be True or False, got {getattr(self, name)!r}")
        if self.linear_solver not in LINEAR_SOLVERS:
            raise InputError(f"option linear_solver must be one of {', '.join(LINEAR_SOLVERS)}, "
                             f"got {self.linear_solver!r}")


@dataclass(frozen=True, kw_only=True)
class ThesisOptions:
    r"""Options of Algorithm 1 (``"thesis"``); defaults from Tables 4.1-4.6.

    Parameters
    ----------
    lam, lam_amp, lam_damp, lam_max, lam_min : float
        Initial regulariser :math:`\lambda` and its amplification, damping,
        maximum and minimum.
    tol : float
        The tolerance of steps 5 and 7 (RMS norms).
    maxiter : int
        Most accepted iterations.
    linear_solver : str
        ``"auto"``, ``"direct"`` or ``"multigrid"``.
    """

    lam: float = 1e3
    lam_amp: float = 10.0
    lam_damp: float = 0.1
    lam_max: float = 1e6
    lam_min: float = 100.0
    tol: float = 1e-8
    maxiter: int = 500
    linear_solver: str = "auto"

    def __post_init__(self):
        for name in ("lam", "lam_max", "lam_min", "tol"):
            _check_positive(name, getattr(self, name))
        _check_positive("maxiter", self.maxiter, integer=True)
        if not self.lam_amp > 1:
            raise InputError(f"option lam_amp must be > 1, got {self.lam_amp!r}")
        if not 0 < self.lam_damp < 1:
            raise InputError(f"option lam_damp must lie in (0, 1), got {self.lam_damp!r}")
        if not self.lam_min <= self.lam_max:
            raise InputError(f"option lam_min={self.lam_min!r} must not exceed lam_max={self.lam_max!r}")
        if not self.lam_min <= self.lam <= self.lam_max:
            raise InputError(f"option lam={self.lam!r} must lie in [lam_min, lam_max] = "
                             f"[{self.lam_min}, {self.lam_max}]")
        if self.linear_solver not in LINEAR_SOLVERS:
            raise InputError(f"option linear_solver must be one of {', '.join(LINEAR_SOLVERS)}, "
                             f"got {self.linear_solver!r}")


METHODS = {"newton": NewtonOptions, "policy": NewtonOptions, "thesis": ThesisOptions}
_METHOD_DEFAULTS = {"newton": {}, "policy": {"linearize_density": False, "nested": False}, "thesis": {}}


def default_tol(n: int) -> float:
    """Default Newton/policy tolerance on ``n`` cells per side: ``1e-5 * min(1, (80/n)**2)``."""
    return 1e-5 * min(1.0, (80.0 / n) ** 2)


def make_options(method: str, options: dict, n: int | None = None):
    """Validated options object of ``method`` from keyword arguments (``n`` resolves the default tol)."""
    if method not in METHODS:
        raise InputError(f"unknown method {method!r}: choose one of {', '.join(METHODS)}")
    cls = METHODS[method]
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(options) - names)
    if unknown:
        raise InputError(f"unknown option{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} for method "
                         f"{method!r}; valid: {', '.join(sorted(names))}")
    opts = cls(**{**_METHOD_DEFAULTS[method], **options})
    if isinstance(opts, NewtonOptions) and opts.tol is None:
        opts = replace(opts, tol=default_tol(n) if n is not None else 1e-5)
    return opts


# ---------------------------------------------------------------------------
# the discrete problem
# ---------------------------------------------------------------------------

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


def _rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


# ---------------------------------------------------------------------------
# results
# ---------------------------------------------------------------------------

@dataclass
class IterationRecord:
    r"""One iteration: residual :math:`\|\mathbf R\|` (RMS; for ``newton``/``policy`` of
    :math:`\mu-\kappa`), its maximum, :math:`\|\mathbf U^{(m+1)}-\mathbf U^{(m)}\|`,
    and solver-specific numbers."""

    iteration: int
    residual: float
    residual_max: float
    step: float = float("nan")
    lam: float = float("nan")
    kappa: float = float("nan")
    step_length: float = float("nan")
    function_evaluations: int = 0
    grid_n: int = 0


@dataclass
class GridResult:
    """Everything a solve produced.

    Attributes
    ----------
    vertices : ndarray, shape ``(N+1,)*d + (d,)``
        The new grid :math:`x' = \\nabla_h u`.
    potential : ndarray, shape ``(N+1,)*d``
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
    """

    n: int
    dim: int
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

    @property
    def grid(self) -> Grid:
        return Grid(self.n, self.dim)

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
            "n": self.n, "dim": self.dim, "method": self.method, "density": self.density.name,
            "converged": bool(self.converged), "status": self.status, "message": self.message,
            "error": d.error, "displacement": d.displacement_root, "displacement_d": d.displacement,
            "min_jacobian": d.min_jacobian, "max_jacobian": d.max_jacobian,
            "max_jacobian_error": d.max_jacobian_error, "tangled_cells": d.tangled_cells,
            "iterations": self.iterations, "function_evaluations": self.function_evaluations,
            "wall_time_s": self.timings["wall_time"],
            "timings_s": {k: v for k, v in self.timings.items()},
            "nonmonotone_points": self.nonmonotone_points, "constrained_points": self.constrained_points,
            "kappa": self.kappa, "final_residual": self.history[-1].residual_max if self.history else None,
            "mass_scale": self.mass_scale, "mass_relative_error_estimate": self.mass_error_estimate,
            "linear_solver": self.linear_solver, "linear_iterations": self.linear_iterations,
            "peak_memory_mib": self.peak_memory_mib,
            "options": {f.name: getattr(self.options, f.name) for f in fields(self.options)},
        }


# ---------------------------------------------------------------------------
# the iterations
# ---------------------------------------------------------------------------

@dataclass
class _Outcome:
    state: State
    kappa: float
    converged: bool
    status: str
    message: str
    iterations: int
    fevals: int
    history: list = field(default_factory=list)


def policy_iteration(problem: Problem, opts: NewtonOptions, v0: np.ndarray, backend) -> _Outcome:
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
        rec = IterationRecord(it, _rms(r), res_max, kappa=kappa, grid_n=grid.n)
        history.append(rec)
        log.debug("n=%d it=%d |mu-kappa|max=%.3e kappa=%.3e", grid.n, it, res_max, kappa)
        if res_max <= opts.tol:
            return _Outcome(st, kappa, True, "converged",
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
            phi = _rms(trial.value - k_trial)
            if not opts.line_search or phi <= (1 - 1e-4 * step) * phi0 or step <= 1 / 64:
                break
            step *= 0.5
        rec.step = _rms(step * dv)
        rec.step_length = step
        rec.function_evaluations = fevals
        st, kappa = trial, k_trial
        if not np.all(np.isfinite(st.value)):
            return _Outcome(st, kappa, False, "diverged", f"non-finite residual at iteration {it + 1}",
                            it + 1, fevals, history)
    return _Outcome(st, kappa, False, "max_iterations",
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


def thesis_algorithm(problem: Problem, opts: ThesisOptions, v0: np.ndarray, backend) -> _Outcome:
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
        nR = _rms(R)
        rec = IterationRecord(it, nR, float(np.max(np.abs(R))), lam=lam, kappa=float(np.mean(R)),
                              grid_n=problem.grid.n)
        history.append(rec)
        if nR < opts.tol:
            return _Outcome(st, float(np.mean(R)), True, "converged",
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
            nR_new = _rms(trial.value)
            step = _rms(dv)
            rec.step, rec.function_evaluations = step, fevals
            dR = _rms(trial.value - R)
            if dR <= opts.tol or step <= opts.tol:
                rule = "||R(m+1) - R(m)||" if dR <= opts.tol else "||U(m+1) - U(m)||"
                final = IterationRecord(it + 1, nR_new, float(np.max(np.abs(trial.value))), lam=lam,
                                        kappa=float(np.mean(trial.value)), grid_n=problem.grid.n)
                history.append(final)
                spread = float(np.ptp(trial.value))
                return _Outcome(trial, float(np.mean(trial.value)), True, "converged",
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
            return _Outcome(st, float("nan"), False, "diverged", f"non-finite residual at iteration {it + 1}",
                            it + 1, fevals, history)
    return _Outcome(st, float(np.mean(st.value)), False, "max_iterations",
                    f"no convergence in maxiter = {opts.maxiter} iterations (||R|| = {nR:.2e})",
                    opts.maxiter, fevals, history)


def _run(grid: Grid, density: Density, method: str, opts, timer: Timer, coarse_history: list, level: int = 0,
         v0: np.ndarray | None = None):
    problem = Problem(grid, density, timer)
    backend = make_linear_solver(opts.linear_solver, grid.n, grid.dim)
    if method == "thesis":
        return thesis_algorithm(problem, opts, np.zeros(grid.shape) if v0 is None else v0, backend), backend
    if v0 is not None:
        return policy_iteration(problem, opts, v0, backend), backend
    v0 = np.zeros(grid.shape)
    if opts.nested:
        coarse = grid.coarsened()
        if coarse is not None:
            out, _ = _run(coarse, density, method, opts, timer, coarse_history, level + 1)
            coarse_history.extend(out.history)
            v0 = refine_cubic(out.state.v)
    if level:
        opts = replace(opts, tol=max(opts.tol, opts.coarse_tol))
    return policy_iteration(problem, opts, v0, backend), backend


def _peak_memory_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def solve(density=1, *, n: int = 80, dim: int | None = None, method: str = "newton",
          initial_potential: np.ndarray | None = None, **options) -> GridResult:
    r"""Generate the optimal-transport grid that equidistributes ``density``.

    Solves :math:`\det D^2u\;\rho'(\nabla u) = 1` (2.5) with
    :math:`(\nabla u - x)\cdot n = 0` (2.7) on :math:`[0,1]^d` in its HJB form
    (2.12), discretised by (3.8)-(3.32).

    Parameters
    ----------
    density : int, str, callable or Density
        A thesis example number (1-6), an expression in ``x, y[, z]`` (see
        :mod:`mkgrid.expression`), a vectorised callable ``rho'(x, y[, z])``,
        or a :class:`~mkgrid.density.Density`.  It is scaled to unit mass.
    n : int
        Cells per side (``n >= 2``).
    dim : int, optional
        2 or 3; defaults to the example's dimension, else 2.
    method : str
        ``"newton"`` (default), ``"policy"`` or ``"thesis"``.
    initial_potential : ndarray, shape ``(n+1,)*dim``, optional
        Start from this potential :math:`u` (for instance ``potential`` of a
        saved ``grid.npz``, to resume or to follow a slowly changing density)
        instead of :math:`\tfrac12|x|^2` and the coarse-to-fine start.
    **options
        Keyword options of the method (:class:`NewtonOptions`,
        :class:`ThesisOptions`).

    Returns
    -------
    GridResult
    """
    if dim is None:
        if isinstance(density, (int, np.integer)) and not isinstance(density, bool):
            from .examples import example

            dim = example(int(density)).dim
        elif isinstance(density, Density):
            dim = density.dim
        else:
            dim = 2
    grid = Grid(n, dim)
    opts = make_options(method, options, grid.n)
    v0 = None
    if initial_potential is not None:
        u0 = np.asarray(initial_potential, dtype=float)
        if u0.shape != grid.shape:
            raise InputError(f"initial_potential has shape {u0.shape}, expected {grid.shape} for n={grid.n}, "
                             f"dim={grid.dim}")
        if not np.all(np.isfinite(u0)):
            raise InputError("initial_potential contains non-finite values")
        v0 = u0 - grid.quadratic()
    dens = as_density(density, dim)
    dens.validate_on(grid.points, " (a grid vertex)")
    dens.validate_on(grid.cell_centres, " (a cell centre)")
    t0 = time.perf_counter()
    # start-up, not solve: import PyAMG and load the compiled kernels before the clock starts
    preload()
    if available("numba"):
        from ._kernels import warm_up

        warm_up()
    t_start = time.perf_counter() - t0
    t0 = time.perf_counter()
    unit = dens.normalized()
    t_norm = time.perf_counter() - t0
    timer = Timer()
    coarse_history: list = []
    t0 = time.perf_counter()
    out, backend = _run(grid, unit, method, opts, timer, coarse_history, v0=v0)
    wall = time.perf_counter() - t0
    st = out.state
    v = st.v - float(np.sum(st.v * grid.trapezoid_weights()))
    diagnostics, J, target = diagnose(st.vertices, grid.points, unit)
    if not out.converged:
        log.warning("%s", out.message)
    timings = {"controls": timer.controls, "assembly": timer.assembly, "setup": timer.setup,
               "solve": timer.solve, "normalisation": t_norm, "startup": t_start, "wall_time": wall}
    return GridResult(
        n=grid.n, dim=dim, method=method, options=opts, density=unit,
        vertices=st.vertices, potential=grid.quadratic() + v, controls=st.field.controls, value=st.value,
        kappa=out.kappa, converged=out.converged, status=out.status, message=out.message,
        iterations=out.iterations, function_evaluations=out.fevals, history=out.history,
        coarse_history=coarse_history, diagnostics=diagnostics, jacobian=J, target_jacobian=target,
        nonmonotone_points=int(monotone_violations(st.field.controls).sum()),
        constrained_points=int(st.field.constrained.sum()),
        mass_scale=unit.scale, mass_error_estimate=unit.mass().relative_error_estimate,
        timings=timings, linear_solver=backend.name, linear_iterations=backend.stats.iterations,
        peak_memory_mib=_peak_memory_mib(),
    )
