r"""Densities :math:`\rho'` on the unit square or cube.

A :class:`Density` wraps a vectorised function of the coordinates.  Before a
solve it is scaled to unit mass (:meth:`Density.normalized`): the computational
density is :math:`\rho = 1` on :math:`[0,1]^d`, and mass balance (2.2) needs
:math:`\int \rho' = 1`.  The mass is computed by composite tensor
Gauss-Legendre quadrature, doubling the number of panels until two successive
values agree to ``rtol`` (default ``1e-8``).  That last difference is the
error estimate of the coarser value; the finer one is kept, so the relative
error is below ``1e-8``.  Panels are graded geometrically towards declared
``breakpoints`` where the density is not smooth.  A density whose mass is known
analytically (``known_mass``) skips the quadrature.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from .errors import InputError, MassQuadratureWarning

__all__ = ["Density", "MassResult", "as_density", "gauss_legendre_mass"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MassResult:
    """Outcome of the mass quadrature."""

    mass: float
    relative_error_estimate: float
    evaluations: int
    converged: bool


def _panel_edges(panels: int, breakpoints: Sequence[float], grading: float = 0.2, layers: int = 10) -> np.ndarray:
    edges = set(np.linspace(0.0, 1.0, panels + 1).tolist())
    width = 1.0 / panels
    for b in breakpoints:
        edges.add(float(b))
        for j in range(1, layers + 1):
            for e in (b - width * grading**j, b + width * grading**j):
                if 0.0 < e < 1.0:
                    edges.add(e)
    return np.array(sorted(edges))


def _nodes(edges: np.ndarray, order: int):
    t, w = np.polynomial.legendre.leggauss(order)
    a, b = edges[:-1, None], edges[1:, None]
    x = (0.5 * (b - a) * t + 0.5 * (a + b)).ravel()
    wx = (0.5 * (b - a) * w).ravel()
    return x, wx


def _tensor_integral(fn, nodes, weights, check):
    """Integrate ``fn`` over the tensor grid, in slabs along the first axis."""
    d = len(nodes)
    total = 0.0
    step = max(1, int(2e6 // max(1, np.prod([len(n) for n in nodes[1:]]))))
    for s in range(0, len(nodes[0]), step):
        coords = [nodes[0][s:s + step]] + list(nodes[1:])
        mesh = np.meshgrid(*coords, indexing="ij")
        vals = np.broadcast_to(fn(*mesh), mesh[0].shape)
        check(vals, mesh)
        w = weights[0][s:s + step]
        for k in range(1, d):
            w = np.multiply.outer(w, weights[k])
        total += float(np.sum(vals * w))
    return total


def gauss_legendre_mass(fn, dim, *, breakpoints=None, rtol=1e-8, order=10, start_panels=None,
                        max_level=None, check=None) -> MassResult:
    r"""Mass :math:`\int_{[0,1]^d}\rho'` by composite Gauss-Legendre quadrature.

    The panel count doubles until successive values agree to ``rtol``; the
    last difference is reported as the error estimate.
    """
    breakpoints = breakpoints or [()] * dim
    panels = start_panels or (8 if dim == 2 else 4)
    max_level = max_level if max_level is not None else (5 if dim == 2 else 3)
    check = check or (lambda vals, mesh: None)
    previous, evaluations = None, 0
    for level in range(max_level + 1):
        grids = [_nodes(_panel_edges(panels, breakpoints[k]), order) for k in range(dim)]
        nodes = [g[0] for g in grids]
        weights = [g[1] for g in grids]
        value = _tensor_integral(fn, nodes, weights, check)
        evaluations += int(np.prod([len(n) for n in nodes]))
        if not (np.isfinite(value) and value > np.finfo(float).tiny):
            raise InputError(f"the density's mass is {value!r}: it must be a positive normal number (a density "
                             f"below about 1e-300, or overflowing, cannot be scaled to unit mass)")
        if previous is not None:
            err = abs(value - previous) / abs(value)
            log.debug("mass quadrature level %d: %.15g (change %.2e)", level, value, err)
            if err < rtol:
                return MassResult(value, err, evaluations, True)
        previous = value
        panels *= 2
    return MassResult(value, err, evaluations, False)


class Density:
    r"""A positive density :math:`\rho'(x')` on :math:`[0,1]^d`.

    Parameters
    ----------
    function : callable
        ``function(x, y)`` or ``function(x, y, z)``, vectorised over NumPy
        arrays (it is called with broadcastable arrays).
    dim : int
        2 or 3.
    name : str, optional
        Label used in reports and pictures.
    breakpoints : sequence of sequences of float, optional
        Per axis, coordinates where the density is not smooth; the mass
        quadrature grades its panels towards them.
    scale : float
        Constant factor applied to ``function`` (set by :meth:`normalized`).
    known_mass : float, optional
        The exact mass of ``function`` (unscaled), when known analytically.
    """

    def __init__(self, function: Callable, dim: int, *, name: str | None = None,
                 breakpoints=None, scale: float = 1.0, mass_rtol: float = 1e-8,
                 known_mass: float | None = None):
        if not callable(function):
            raise InputError(f"density must be callable, an expression string or an example number, got {function!r}")
        if dim not in (2, 3):
            raise InputError(f"dim must be 2 or 3, got dim={dim!r}")
        self.function = function
        self.dim = dim
        self.name = name or getattr(function, "__name__", "density")
        self.breakpoints = tuple(tuple(b) for b in (breakpoints or [()] * dim))
        self.scale = float(scale)
        self.mass_rtol = mass_rtol
        self._mass: MassResult | None = None
        if known_mass is not None:
            self._mass = MassResult(float(known_mass) * self.scale, 0.0, 0, True)
        self.raw_mass: MassResult | None = None

    def __repr__(self):
        return f"Density({self.name!r}, dim={self.dim}, scale={self.scale:.6g})"

    def evaluate(self, *coords) -> np.ndarray:
        """Values at coordinate arrays ``x, y[, z]`` (broadcast together).

        The function receives read-only views: the arrays are often views of
        the solver's own vertex positions, and a callable that writes into its
        arguments would move the grid.  Anything it raises is reported as an
        :class:`InputError` naming the density.
        """
        views = []
        for c in coords:
            view = np.asarray(c, dtype=float).view()
            view.setflags(write=False)
            views.append(view)
        try:
            with np.errstate(all="ignore"):
                vals = np.asarray(self.function(*views), dtype=float)
            return self.scale * np.broadcast_to(vals, np.broadcast_shapes(*(np.shape(c) for c in coords)))
        except InputError:
            raise
        except Exception as exc:  # a user's callable: its failure is bad input, named in one line
            message = " ".join(str(exc).split())[:200]
            raise InputError(f"density {self.name!r} failed when evaluated ({type(exc).__name__}: {message}); "
                             f"it is called with read-only arrays x, y[, z] and must return values of their "
                             f"broadcast shape") from None

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Values at points shaped ``(..., d)``."""
        points = np.asarray(points, dtype=float)
        return self.evaluate(*(points[..., k] for k in range(self.dim)))

    # -- validation and normalisation ------------------------------------

    def check_values(self, values: np.ndarray, points: np.ndarray | Sequence[np.ndarray], where: str = "") -> None:
        """Raise :class:`InputError` naming the first non-finite or non-positive value."""
        bad = ~np.isfinite(values) | (values <= 0)
        if not np.any(bad):
            return
        i = np.unravel_index(np.argmax(bad), values.shape)
        if isinstance(points, np.ndarray):
            xyz = points[i]
        else:
            xyz = [np.broadcast_to(p, values.shape)[i] for p in points]
        loc = ", ".join(f"{n}={float(c):.6g}" for n, c in zip("xyz", xyz))
        kind = "not finite" if not np.isfinite(values[i]) else "not positive"
        count = int(bad.sum())
        raise InputError(
            f"density {self.name!r} is {kind} at {loc}{where}: value {float(values[i])!r} "
            f"({count} bad sample{'s' if count > 1 else ''}); rho' must be finite and > 0 on the whole "
            f"{'square' if self.dim == 2 else 'cube'}"
        )

    def validate_on(self, points: np.ndarray, where: str = "") -> np.ndarray:
        """Evaluate at ``points`` (shape ``(..., d)``) and check the values."""
        vals = self(points)
        self.check_values(vals, points, where)
        return vals

    def validate_lattice(self, cells: int, where: str = " (a sample point)", chunk: int = 2_000_000) -> None:
        """Check the density on the lattice of ``2 * cells`` intervals per axis, in slabs of about ``chunk`` points.

        For a grid of ``cells`` cells per side this samples every vertex, cell
        centre and edge and face midpoint: a sample finer than the grid.
        """
        x = np.linspace(0.0, 1.0, 2 * cells + 1)
        rest = x.size ** (self.dim - 1)
        step = max(1, chunk // rest)
        for s in range(0, x.size, step):
            mesh = np.meshgrid(x[s:s + step], *([x] * (self.dim - 1)), indexing="ij")
            self.check_values(self.evaluate(*mesh), mesh, where)

    def mass(self) -> MassResult:
        """Mass of the (scaled) density, cached; every quadrature node is checked."""
        if self._mass is None:
            def check(vals, mesh):
                self.check_values(vals, mesh, " (a quadrature node)")

            r = gauss_legendre_mass(lambda *c: self.evaluate(*c), self.dim, breakpoints=list(self.breakpoints),
                                    rtol=self.mass_rtol, check=check)
            if not r.converged:
                warnings.warn(
                    f"the mass of density {self.name!r} reached relative accuracy {r.relative_error_estimate:.1e} "
                    f"only (asked {self.mass_rtol:.0e}); the normalisation carries that error",
                    MassQuadratureWarning, stacklevel=3,
                )
            self._mass = r
        return self._mass

    def normalized(self) -> Density:
        """A copy scaled to unit mass (the scale factor is its ``scale``)."""
        m = self.mass()
        out = Density(self.function, self.dim, name=self.name, breakpoints=self.breakpoints,
                      scale=self.scale / m.mass, mass_rtol=self.mass_rtol)
        out._mass = MassResult(1.0, m.relative_error_estimate, m.evaluations, m.converged)
        out.raw_mass = m
        return out


def as_density(density, dim: int) -> Density:
    """Turn an example number, an expression string, a callable or a :class:`Density` into a :class:`Density`."""
    from .examples import example
    from .expression import compile_expression

    if isinstance(density, Density):
        if density.dim != dim:
            raise InputError(f"density {density.name!r} is {density.dim}-D but dim={dim}")
        return density
    if isinstance(density, (int, np.integer)) and not isinstance(density, bool):
        ex = example(int(density))
        if ex.dim != dim:
            raise InputError(f"example {density} is {ex.dim}-D but dim={dim}; pass dim={ex.dim}")
        return ex.density
    if isinstance(density, str):
        return Density(compile_expression(density, dim), dim, name=density)
    if callable(density):
        return Density(density, dim)
    raise InputError(
        f"density must be an example number, an expression string or a callable rho'(x, y[, z]), got {density!r}"
    )
