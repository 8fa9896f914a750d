"""Options of the nonlinear solvers, validated on construction."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from ..errors import InputError
from ..linalg import LINEAR_SOLVERS

__all__ = ["NewtonOptions", "ThesisOptions", "METHODS", "default_tol", "make_options"]


def _check_positive(name, value, *, integer=False):
    number = (int, np.integer) if integer else (int, float, np.floating, np.integer)
    # NumPy scalars as Python numbers (a float32 compared with 1e300 overflows); an int too large for a float
    # (maxiter=10**400) is refused here, not by float()'s OverflowError
    plain = value.item() if isinstance(value, np.generic) else value
    if isinstance(value, bool) or not isinstance(value, number) or not (-1e300 < plain < 1e300) or \
            not math.isfinite(float(plain)) or plain <= 0:
        kind = "an integer" if integer else "a number"
        raise InputError(f"option {name} must be {kind} > 0, got {value!r}")


def _check_choice(name, value, choices) -> None:
    """``value`` one of the strings ``choices`` (a list or a number is refused by name, not by a hashing error)."""
    if not isinstance(value, str) or value not in choices:
        raise InputError(f"option {name} must be one of {', '.join(choices)}, got {value!r}")


def _plain(options) -> None:
    """The validated option values of a frozen dataclass as plain Python numbers and bools (NumPy scalars are
    accepted, but the result's report and its options must encode as JSON without a custom encoder)."""
    for f in fields(options):
        value = getattr(options, f.name)
        if isinstance(value, np.bool_):
            object.__setattr__(options, f.name, bool(value))
        elif isinstance(value, np.integer):
            object.__setattr__(options, f.name, int(value))
        elif isinstance(value, np.floating):
            object.__setattr__(options, f.name, float(value))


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
        at least 16; in 2-D only down to 32 cells below the grid with half
        the cells, which starts from the identity on smaller grids).
    line_search : bool
        Backtrack on the RMS residual.
    linear_solver : str
        ``"auto"``, ``"direct"`` or ``"multigrid"``.
    average_density : bool
        Use the mean of :math:`\rho'` over the image of each vertex's dual
        cell in :math:`f` (default) instead of its value at the vertex (the
        thesis's scheme); see :mod:`mkgrid.averaging`.  The mean keeps the
        discrete mass balance where the density is not resolved by the grid.
    continuation : bool
        Where Newton's method fails from its initial guess on a level, follow
        the density from uniform to :math:`\rho'` instead
        (:mod:`mkgrid.solvers.continuation`).
    """

    tol: float | None = None
    coarse_tol: float = 1e-3
    maxiter: int = 50
    linearize_density: bool = True
    nested: bool = True
    line_search: bool = True
    linear_solver: str = "auto"
    average_density: bool = True
    continuation: bool = True

    def __post_init__(self):
        if self.tol is not None:
            _check_positive("tol", self.tol)
        _check_positive("coarse_tol", self.coarse_tol)
        _check_positive("maxiter", self.maxiter, integer=True)
        for name in ("linearize_density", "nested", "line_search", "average_density", "continuation"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise InputError(f"option {name} must be True or False, got {getattr(self, name)!r}")
        _check_choice("linear_solver", self.linear_solver, LINEAR_SOLVERS)
        _plain(self)


@dataclass(frozen=True, kw_only=True)
class ThesisOptions:
    r"""Options of Algorithm 1 (``"thesis"``); defaults from Tables 4.1-4.6.

    Parameters
    ----------
    lam, lam_amp, lam_damp, lam_max, lam_min : float
        Initial regulariser :math:`\lambda` and its amplification, damping,
        maximum and minimum.
        The defaults are those of Tables 4.1, 4.2, 4.4 and 4.5; Tables 4.3
        and 4.6 (Examples 3 and 6) use ``lam_min = 10``, which
        :func:`~mkgrid.solve`, ``mkgrid solve`` and ``mkgrid reproduce`` take
        from the example (``Example.thesis_options``) when it is named.
    stopping : str
        How the thesis's unstated norm and tolerance are read
        (:data:`~mkgrid.solvers.thesis.STOPPING`): ``"tight"`` (default; RMS
        norms of :math:`\mathbf R` and :math:`\Delta\mathbf U`, tol
        :math:`10^{-8}`: runs to the discrete solution) or ``"thesis"`` (the
        reading closest to the iteration counts of Tables 4.1-4.6; see
        ``docs/method.md``, "Algorithm 1 as the thesis ran it").
    tol : float, optional
        The tolerance of steps 5 and 7; default the preset's.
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
    stopping: str = "tight"
    tol: float | None = None
    maxiter: int = 500
    linear_solver: str = "auto"

    def __post_init__(self):
        from .thesis import STOPPING

        _check_choice("stopping", self.stopping, tuple(STOPPING))
        if self.tol is None:
            object.__setattr__(self, "tol", STOPPING[self.stopping].tol)
        for name in ("lam", "lam_max", "lam_min", "tol", "lam_amp", "lam_damp"):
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
        _check_choice("linear_solver", self.linear_solver, LINEAR_SOLVERS)
        _plain(self)

    def reading(self):
        """The :class:`~mkgrid.solvers.thesis.Reading` of ``stopping``, with this ``tol``."""
        from .thesis import STOPPING

        return replace(STOPPING[self.stopping], tol=self.tol)


METHODS = {"newton": NewtonOptions, "policy": NewtonOptions, "thesis": ThesisOptions}
_METHOD_DEFAULTS = {"newton": {}, "policy": {"linearize_density": False, "nested": False}, "thesis": {}}


def default_tol(n: int) -> float:
    """Default Newton/policy tolerance on ``n`` cells per side: ``1e-5 * min(1, (80/n)**2)``."""
    return 1e-5 * min(1.0, (80.0 / n) ** 2)


def make_options(method: str, options: dict, n: int | None = None):
    """Validated options object of ``method`` from keyword arguments (``n`` resolves the default tol)."""
    if not isinstance(method, str) or method not in METHODS:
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
