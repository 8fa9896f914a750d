r"""Densities :math:`\rho'` on a box (the unit square or cube by default).

A :class:`Density` wraps a vectorised function of the coordinates.  Before a
solve it is scaled to mean one over the solve's box (:meth:`Density.normalized`):
the computational density is :math:`\rho = 1` on the box :math:`\Omega`, and
mass balance (2.2) needs :math:`\int_\Omega \rho' = |\Omega|`.  The mass is
computed by composite tensor Gauss-Legendre quadrature, doubling the number of
panels until two successive values agree to ``rtol`` (default ``1e-8``).  That
last difference is the error estimate of the coarser value; the finer one is
kept, so the relative error is below ``1e-8``.  Panels are graded
geometrically towards declared ``breakpoints`` where the density is not
smooth.  A density whose mass is known (``known_mass``: analytically, or
exactly for an interpolant of samples) skips the quadrature.

A density has a ``box``: the box it is defined on (samples, images) or
``None`` for a formula, defined wherever it is evaluated; :meth:`Density.on_box`
binds it to the box of a solve.  A density may carry its exact ``gradient``
(the Newton linearisation uses it instead of finite differences).
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .errors import InputError, MassQuadratureWarning
from .grid import as_box

__all__ = ["Density", "MassResult", "as_density", "gauss_legendre_mass"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MassResult:
    """Outcome of the mass quadrature."""

    mass: float
    relative_error_estimate: float
    evaluations: int
    converged: bool


def _panel_edges(panels: int, breakpoints: Sequence[float], grading: float = 0.2, layers: int = 10,
                 interval=(0.0, 1.0)) -> np.ndarray:
    lo, hi = interval
    edges = set(np.linspace(lo, hi, panels + 1).tolist())
    width = (hi - lo) / panels
    for b in breakpoints:
        if lo < b < hi:
            edges.add(float(b))
        for j in range(1, layers + 1):
            for e in (b - width * grading**j, b + width * grading**j):
                if lo < e < hi:
                    edges.add(e)
    return np.array(sorted(edges))


@lru_cache(maxsize=8)
def _gauss_legendre(order: int) -> tuple[np.ndarray, np.ndarray]:
    t, w = np.polynomial.legendre.leggauss(order)
    t.setflags(write=False)
    w.setflags(write=False)
    return t, w


def _nodes(edges: np.ndarray, order: int):
    t, w = _gauss_legendre(order)
    a, b = edges[:-1, None], edges[1:, None]
    x = (0.5 * (b - a) * t + 0.5 * (a + b)).ravel()
    wx = (0.5 * (b - a) * w).ravel()
    return x, wx


#: a level's tensor mesh and weights are kept (read-only, :func:`_level`) up to this many nodes: the mass of every
#: frame of :func:`mkgrid.follow` and of each solve evaluates the same levels
_CACHED_NODES = 200_000


@lru_cache(maxsize=32)
def _level(panels: int, breakpoints: tuple, box: tuple, order: int):
    """The nodes and weights of one level: ``(nodes, weights, mesh, W)``, per axis and, for a tensor grid of at
    most :data:`_CACHED_NODES` nodes, its mesh and weight tensor (else ``None``), all read-only."""
    grids = [_nodes(_panel_edges(panels, breakpoints[k], interval=box[k]), order) for k in range(len(box))]
    nodes = [g[0] for g in grids]
    weights = [g[1] for g in grids]
    mesh = W = None
    if np.prod([len(x) for x in nodes]) <= _CACHED_NODES:
        mesh = list(np.meshgrid(*nodes, indexing="ij"))
        W = weights[0]
        for k in range(1, len(nodes)):
            W = np.multiply.outer(W, weights[k])
    for a in [*nodes, *weights, *(mesh or ()), *(() if W is None else (W,))]:
        a.setflags(write=False)
    return nodes, weights, mesh, W


def _checked_sum(fn, mesh, w, check) -> float:
    """``sum(fn(*mesh) * w)``, the values checked by ``check``."""
    vals = np.broadcast_to(fn(*mesh), mesh[0].shape)
    check(vals, mesh)
    return float(np.sum(vals * w))


def _tensor_integral(fn, nodes, weights, check, mesh=None, W=None):
    """Integrate ``fn`` over the tensor grid (with ``mesh`` and ``W`` given: in one piece), else in slabs along
    the first axis."""
    if mesh is not None:
        return _checked_sum(fn, mesh, W, check)
    d = len(nodes)
    total = 0.0
    step = max(1, int(2e6 // max(1, np.prod([len(n) for n in nodes[1:]]))))
    for s in range(0, len(nodes[0]), step):
        coords = [nodes[0][s:s + step]] + list(nodes[1:])
        mesh = np.meshgrid(*coords, indexing="ij")
        w = weights[0][s:s + step]
        for k in range(1, d):
            w = np.multiply.outer(w, weights[k])
        total += _checked_sum(fn, mesh, w, check)
    return total


#: panels per axis of the first level: in 2-D 4 (40^2 nodes), whose comparison with 8 panels (80^2) ends the
#: quadrature for smooth densities (Examples 1, the moving bump of benchmarks/follow.py: agreeing to 1e-12,
#: 8000 evaluations in all instead of 32,000 from 8 panels, 0.7 against 1.5 ms); a density that needs more
#: panels costs one level of 1600 nodes more (5 % or less); 3-D 4 (40^3)
START_PANELS = {2: 4, 3: 4}


def gauss_legendre_mass(fn, dim, *, breakpoints=None, rtol=1e-8, order=10, start_panels=None,
                        max_level=None, check=None, box=None) -> MassResult:
    r"""Mass :math:`\int_{\Omega}\rho'` over the box (default :math:`[0,1]^d`) by composite Gauss-Legendre quadrature.

    The panel count doubles (from :data:`START_PANELS`) until successive values agree to ``rtol``; the last
    difference is reported as the error estimate and the finer value kept.
    """
    breakpoints = tuple(tuple(float(b) for b in bp) for bp in (breakpoints or [()] * dim))
    box = tuple(tuple(float(x) for x in side) for side in as_box(box, dim))
    panels = start_panels or START_PANELS.get(dim, 4)
    max_level = max_level if max_level is not None else (6 if dim == 2 else 3)
    check = check or (lambda vals, mesh: None)
    previous, evaluations = None, 0
    for level in range(max_level + 1):
        nodes, weights, mesh, W = _level(panels, breakpoints, box, order)
        value = _tensor_integral(fn, nodes, weights, check, mesh, W)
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
    r"""A positive density :math:`\rho'(x')` on a box.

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
        The exact mass of ``function`` (unscaled) over ``box``, when known
        analytically (or exactly, for an interpolant).
    box : sequence of (low, high), optional
        Where the density is defined (samples, images); ``None`` for a
        formula defined wherever it is evaluated.
    gradient : callable, optional
        ``gradient(points)`` for points shaped ``(..., d)``: the exact
        :math:`\nabla\rho'` of ``function`` (unscaled), shaped ``(..., d)``.
    """

    def __init__(self, function: Callable, dim: int, *, name: str | None = None,
                 breakpoints=None, scale: float = 1.0, mass_rtol: float = 1e-8,
                 known_mass: float | None = None, box=None, gradient: Callable | None = None):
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
        self.box = None if box is None else as_box(box, dim, name="density box")
        if gradient is not None and not callable(gradient):
            raise InputError(f"gradient must be callable, got {gradient!r}")
        self._gradient = gradient
        self._known_mass = None if known_mass is None else float(known_mass)
        self._mass: MassResult | None = None
        if known_mass is not None:
            self._mass = MassResult(float(known_mass) * self.scale, 0.0, 0, True)
        self.raw_mass: MassResult | None = None

    def __repr__(self):
        box = "" if self.box is None else f", box={self.box}"
        return f"Density({self.name!r}, dim={self.dim}, scale={self.scale:.6g}{box})"

    @property
    def domain(self) -> tuple[tuple[float, float], ...]:
        """The box the mass is taken over: ``box``, or the unit box for an unbound formula."""
        return self.box if self.box is not None else as_box(None, self.dim)

    def _copy(self, *, scale=None, box=None, known_mass=None) -> Density:
        out = Density(self.function, self.dim, name=self.name, breakpoints=self.breakpoints,
                      scale=self.scale if scale is None else scale, mass_rtol=self.mass_rtol,
                      box=self.box if box is None else box, gradient=self._gradient, known_mass=known_mass)
        return out

    def on_box(self, box) -> Density:
        """This density on ``box``: itself where it is defined there, a bound copy of a formula.

        A density defined on another box (sampled data) cannot be moved: that is an
        :class:`InputError` naming both boxes.
        """
        box = as_box(box, self.dim)
        if self.box is not None:
            if not np.allclose(np.array(self.box), np.array(box), rtol=1e-12, atol=1e-12):
                raise InputError(f"density {self.name!r} is defined on the box {self.box} but the solve's box is "
                                 f"{box}; pass box={self.box} (or resample the data onto the solve's box)")
            return self
        known = self._known_mass if box == self.domain else None
        return self._copy(box=box, known_mass=known)

    @property
    def has_gradient(self) -> bool:
        return self._gradient is not None

    def gradient(self, points: np.ndarray) -> np.ndarray:
        r""":math:`\nabla\rho'` at points shaped ``(..., d)`` (only for densities built with a ``gradient``)."""
        if self._gradient is None:
            raise AttributeError(f"density {self.name!r} has no exact gradient")
        points = np.asarray(points, dtype=float)
        return self.scale * np.asarray(self._gradient(points), dtype=float)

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
        shape = views[0].shape if views else ()
        if any(v.shape != shape for v in views):
            shape = None
        try:
            with np.errstate(all="ignore"):
                vals = np.asarray(self.function(*views), dtype=float)
            if shape is not None and vals.shape == shape:  # the common case, without broadcasting's overhead
                return self.scale * vals
            if shape is None:
                shape = np.broadcast_shapes(*(v.shape for v in views))
            return self.scale * np.broadcast_to(vals, shape)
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

    # -- data sources (mkgrid.sources) ------------------------------------

    @staticmethod
    def from_array(values, *, box=None, floor=None, smooth: float = 0.0, name: str | None = None) -> Density:
        """A density from samples at the vertices of a uniform grid over ``box`` (:func:`mkgrid.sources.from_array`)."""
        from .sources import from_array

        return from_array(values, box=box, floor=floor, smooth=smooth, name=name)

    @staticmethod
    def from_image(path, **options) -> Density:
        """A 2-D density from a PNG, JPEG or TIFF image (:func:`mkgrid.sources.from_image`)."""
        from .sources import from_image

        return from_image(path, **options)

    @staticmethod
    def from_samples(points, values, **options) -> Density:
        """A density from values at scattered points (:func:`mkgrid.sources.from_samples`)."""
        from .sources import from_samples

        return from_samples(points, values, **options)

    # -- validation and normalisation ------------------------------------

    def check_values(self, values: np.ndarray, points: np.ndarray | Sequence[np.ndarray], where: str = "") -> None:
        """Raise :class:`InputError` naming the first non-finite or non-positive value."""
        values = np.asarray(values)
        if values.size and values.min() > 0 and values.max() < np.inf:  # NaN fails both: the full test below
            return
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
            f"{'square' if self.dim == 2 else 'cube'}" + ("" if self.box is None or self.box == as_box(None, self.dim)
                                                           else f" {self.box}")
        )

    def validate_on(self, points: np.ndarray, where: str = "") -> np.ndarray:
        """Evaluate at ``points`` (shape ``(..., d)``) and check the values."""
        vals = self(points)
        self.check_values(vals, points, where)
        return vals

    def validate_lattice(self, cells, where: str = " (a sample point)", chunk: int = 2_000_000) -> None:
        """Check the density on the lattice of ``2 * cells`` intervals per axis of its box, in slabs of about
        ``chunk`` points.

        For a grid of ``cells`` cells per axis (an int or one per axis) this
        samples every vertex, cell centre and edge and face midpoint: a sample
        finer than the grid.
        """
        cells = [int(cells)] * self.dim if np.ndim(cells) == 0 else [int(c) for c in cells]
        axes = [np.linspace(lo, hi, 2 * c + 1) for (lo, hi), c in zip(self.domain, cells)]
        rest = int(np.prod([a.size for a in axes[1:]]))
        step = max(1, chunk // rest)
        for s in range(0, axes[0].size, step):
            mesh = np.meshgrid(axes[0][s:s + step], *axes[1:], indexing="ij")
            self.check_values(self.evaluate(*mesh), mesh, where)

    def mass(self) -> MassResult:
        """Mass of the (scaled) density, cached; every quadrature node is checked."""
        if self._mass is None:
            def check(vals, mesh):
                self.check_values(vals, mesh, " (a quadrature node)")

            r = gauss_legendre_mass(lambda *c: self.evaluate(*c), self.dim, breakpoints=list(self.breakpoints),
                                    rtol=self.mass_rtol, check=check, box=self.domain)
            if not r.converged:
                warnings.warn(
                    f"the mass of density {self.name!r} reached relative accuracy {r.relative_error_estimate:.1e} "
                    f"only (asked {self.mass_rtol:.0e}); the normalisation carries that error",
                    MassQuadratureWarning, stacklevel=3,
                )
            self._mass = r
        return self._mass

    def normalized(self) -> Density:
        """A copy scaled to mean one over its box (unit mass on the unit box; the factor is its ``scale``)."""
        m = self.mass()
        volume = float(np.prod([hi - lo for lo, hi in self.domain]))
        out = self._copy(scale=self.scale * volume / m.mass)
        out._mass = MassResult(volume, m.relative_error_estimate, m.evaluations, m.converged)
        out.raw_mass = m
        return out


def as_density(density, dim: int, box=None) -> Density:
    """Turn an example number, an expression string, a callable, an array of samples or a :class:`Density` into a
    :class:`Density` on ``box`` (default: the density's own box, else the unit box)."""
    out = _as_density(density, dim)
    if box is None:
        return out if out.box is not None else out.on_box(as_box(None, dim))
    return out.on_box(box)


def _as_density(density, dim: int) -> Density:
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
    if isinstance(density, np.ndarray):
        from .sources import from_array

        return from_array(density)
    if callable(density):
        return Density(density, dim)
    raise InputError(
        f"density must be an example number, an expression string or a callable rho'(x, y[, z]), got {density!r}"
    )
