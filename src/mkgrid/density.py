r"""Densities :math:`\rho'` on a box (the unit square or cube by default).

A :class:`Density` wraps a vectorised function of the coordinates.  Before a
solve it is scaled to mean one over the solve's box (:meth:`Density.normalized`):
the computational density is :math:`\rho = 1` on the box :math:`\Omega`, and
mass balance (2.2) needs :math:`\int_\Omega \rho' = |\Omega|`.  The mass is
computed by locally adaptive tensor Gauss-Legendre cubature
(:func:`gauss_legendre_mass`): the box is cut into 4 panels per axis and at the
declared ``breakpoints`` (planes where the density may jump or kink); each box
carries a rule of 10 points per axis.  Each round halves, in one batch of
evaluations, the boxes of largest error estimate, along the axes where the
Legendre coefficients of the box's values show unresolved variation (a density
singular along a line parallel to z is halved in x and y only).  The change
between a box's value and its children's sum estimates the error; the
children's values are kept, so the estimate is of the coarser value, scaled
by how much the children's highest coefficients contracted.  It ends when the
estimates sum to ``rtol`` (default ``1e-8``) times the mass, or, unconverged,
after a budget of evaluations.  A smooth density ends after the first split
(Example 1: 40² + 80² = 8000 evaluations); a density with a line or surface of
non-smoothness refines only near it.  A density whose mass is known
(``known_mass``: analytically, or exactly for an interpolant of samples) skips
the quadrature.

A density has a ``box``: the box it is defined on (samples, images) or
``None`` for a formula, defined wherever it is evaluated; :meth:`Density.on_box`
binds it to the box of a solve.  A density may carry its exact ``gradient``
(the Newton linearisation uses it instead of finite differences).
"""

from __future__ import annotations

import logging
import math
import numbers
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from . import _pointwise
from .errors import InputError, MassQuadratureWarning
from .grid import as_box, as_dim

__all__ = ["Density", "MassResult", "as_density", "gauss_legendre_mass"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MassResult:
    """Outcome of the mass quadrature."""

    mass: float
    relative_error_estimate: float
    evaluations: int
    converged: bool


def _panel_edges(panels: int, breakpoints: Sequence[float], interval=(0.0, 1.0)) -> np.ndarray:
    """The edges of ``panels`` equal panels of ``interval``, with the ``breakpoints`` inside it added."""
    lo, hi = interval
    edges = set(np.linspace(lo, hi, panels + 1).tolist())
    edges.update(float(b) for b in breakpoints if lo < b < hi)
    return np.array(sorted(edges))


@lru_cache(maxsize=8)
def _gauss_legendre(order: int) -> tuple[np.ndarray, np.ndarray]:
    t, w = np.polynomial.legendre.leggauss(order)
    t.setflags(write=False)
    w.setflags(write=False)
    return t, w


@lru_cache(maxsize=8)
def _rule(order: int, dim: int):
    """The tensor Gauss-Legendre rule of ``order`` points per axis on :math:`[0, 1]^d`, read-only:
    ``(nodes, weights, tail, others)``.

    ``nodes`` is ``(d, order**d)`` (the tensor index in C order), ``weights`` ``(order**d,)``; ``tail`` maps the
    values along one axis, ``(order,)``, to the Legendre coefficients of degrees ``order - 2`` and ``order - 1`` of
    their interpolant; ``others`` ``(order**(d-1),)`` are the weights of the remaining axes (a mean).
    """
    t, w = _gauss_legendre(order)
    t01, w01 = 0.5 * (t + 1.0), 0.5 * w
    nodes = np.stack([m.ravel() for m in np.meshgrid(*[t01] * dim, indexing="ij")])
    weights = np.ones(1)
    for _ in range(dim):
        weights = np.multiply.outer(weights, w01).ravel()
    degrees = np.arange(order - 2, order)
    # the discrete Legendre transform c_n = (n + 1/2) sum_j w_j P_n(t_j) f(t_j): exact for degree < order
    tail = w[:, None] * np.polynomial.legendre.legvander(t, order - 1)[:, degrees] * (degrees + 0.5)
    out = (nodes, weights, tail, weights[:order ** (dim - 1)] / w01[0])
    for a in out:
        a.setflags(write=False)
    return out


def _nodes(lo: np.ndarray, width: np.ndarray, order: int) -> list[np.ndarray]:
    """The coordinates ``(n, order**d)`` per axis of the Gauss points of the boxes ``lo + width * [0, 1]^d``."""
    nodes = _rule(order, lo.shape[1])[0]
    return [lo[:, k, None] + width[:, k, None] * nodes[k] for k in range(lo.shape[1])]


def _indicators(vals: np.ndarray, order: int, dim: int) -> np.ndarray:
    """Per box and axis ``(n, d)``: the mean over the other axes of the two highest Legendre coefficients' sizes
    along the axis, for the boxes' values ``vals`` ``(n, order**d)`` at their Gauss points."""
    _, _, tail, others = _rule(order, dim)
    n = vals.shape[0]
    out = np.empty((n, dim))
    for k in range(dim):
        # (n * order**k, order, order**(d-1-k)): axis k in the middle, contracted without a transposed copy
        C = np.abs(np.matmul(tail.T, vals.reshape(n * order**k, order, -1)))
        out[:, k] = (C[:, 0] + C[:, 1]).reshape(n, -1) @ others
    return out


#: points per call of the density in the mass quadrature: one call per round over all the boxes it refines, in
#: pieces of this size to bound the memory (a few arrays of 12 MB)
_CHUNK = 1_500_000


def _integrate_boxes(fn, lo: np.ndarray, width: np.ndarray, order: int, check, coords=None, lazy=False):
    """The integrals ``(n,)`` over the boxes ``lo + width * [0, 1]^d`` and their indicators ``(n, d)`` times the
    volume (:func:`_indicators`), every value checked by ``check`` (``coords``: the boxes' :func:`_nodes`, given
    when they fit one chunk); ``lazy``: the indicators as a function computing them from the kept values."""
    n, dim = lo.shape
    weights = _rule(order, dim)[1]
    vol = np.prod(width, axis=1)
    integrals, indicators, kept = np.empty(n), np.empty((n, dim)), []
    step = max(1, _CHUNK // weights.size)
    for s in range(0, n, step):
        part = slice(s, min(n, s + step))
        if coords is None or n > step:
            coords = _nodes(lo[part], width[part], order)
        vals = fn(*coords)
        if vals.shape != coords[0].shape:
            vals = np.broadcast_to(vals, coords[0].shape)
        check(vals, coords)
        integrals[part] = (vals @ weights) * vol[part]
        if lazy:
            kept.append(vals)
        else:
            indicators[part] = _indicators(vals, order, dim) * vol[part, None]
    if lazy:
        return integrals, lambda: _indicators(np.concatenate(kept), order, dim) * vol[:, None]
    return integrals, indicators


@lru_cache(maxsize=32)
def _partition(panels: int, breakpoints: tuple, box: tuple):
    """The initial boxes ``(lo, width)`` ``(n, d)`` of the mass quadrature, and per axis the width below which a
    box is not halved (its halves would not differ in floating point), read-only: every frame of
    :func:`mkgrid.follow` and every solve on one box starts from the same."""
    edges = [_panel_edges(panels, breakpoints[k], box[k]) for k in range(len(box))]
    lo = np.stack([m.ravel() for m in np.meshgrid(*[e[:-1] for e in edges], indexing="ij")], axis=1)
    width = np.stack([m.ravel() for m in np.meshgrid(*[np.diff(e) for e in edges], indexing="ij")], axis=1)
    shortest = 64 * np.finfo(float).eps * np.array([max(abs(a), abs(b)) for a, b in box])
    for a in (lo, width, shortest):
        a.setflags(write=False)
    return lo, width, shortest


@lru_cache(maxsize=32)
def _first_split(panels: int, breakpoints: tuple, box: tuple, order: int):
    """The initial boxes and their halves along every axis, each as ``(lo, width, coords)``, and the halves'
    ``parent``, read-only; ``coords`` (:func:`_nodes`) only where the halves have at most :data:`_CACHED_NODES`
    nodes, else ``None``."""
    lo, width, _ = _partition(panels, breakpoints, box)
    c_lo, c_width, parent = _children(lo, width, np.ones(lo.shape, dtype=bool))
    small = c_lo.shape[0] * order ** lo.shape[1] <= _CACHED_NODES
    coords = _nodes(lo, width, order) if small else None
    c_coords = _nodes(c_lo, c_width, order) if small else None
    for a in (c_lo, c_width, parent, *(coords or ()), *(c_coords or ())):
        a.setflags(write=False)
    return (lo, width, coords), (c_lo, c_width, c_coords), parent


#: the nodes of the first two rounds are kept (:func:`_first_split`) up to this many: every frame of
#: :func:`mkgrid.follow` and every solve evaluates the same
_CACHED_NODES = 200_000


def _children(lo: np.ndarray, width: np.ndarray, axes: np.ndarray):
    """The halves of the boxes ``lo, width`` ``(n, d)`` along their ``axes`` (``(n, d)`` bool), ``2**axes.sum()``
    per box: ``(lo, width, parent)``, ``parent`` the index of each child's box."""
    dim = lo.shape[1]
    corners = (np.arange(2**dim)[:, None] >> np.arange(dim)) & 1  # (2^d, d): upper half along the axes set
    parent, corner = np.nonzero(~np.any(corners[None] & ~axes[:, None], axis=2))
    half = np.where(axes, 0.5 * width, width)[parent]
    return lo[parent] + corners[corner] * half, half, parent


#: masses kept per density (and its copies on boxes): one per box it was solved on
_MASS_CACHE_SIZE = 8

#: panels per axis of the initial partition (cut at the breakpoints): 4, 40 Gauss points per axis.  Example 1 ends
#: after the first split (6400 evaluations, 1600 less than the two uniform levels of 4 and 8 panels before)
START_PANELS = {2: 4, 3: 4}

#: evaluations after which the quadrature stops unconverged (the uniform levels it replaces stopped after about
#: 9 M in 2-D, 37 M in 3-D)
MAX_EVALUATIONS = {2: 8_000_000, 3: 16_000_000}

#: a box is halved along the axes whose indicator is at least this share of its largest: a line singularity
#: along z is refined in x and y only
SPLIT_SHARE = 0.3

#: each round halves the boxes of largest error estimate until the others' estimates sum to at most this share
#: of the tolerance
KEEP_SHARE = 0.5

#: the children's error estimate is their family's change times the contraction of their indicators, at least
#: this share of it
MIN_CONTRACTION = 0.01


def gauss_legendre_mass(fn, dim, *, breakpoints=None, rtol=1e-8, order=10, start_panels=None,
                        max_evaluations=None, check=None, box=None) -> MassResult:
    r"""Mass :math:`\int_{\Omega}\rho'` over the box (default :math:`[0,1]^d`) by adaptive tensor Gauss-Legendre
    cubature.

    Parameters
    ----------
    fn : callable
        ``fn(x, y[, z])`` on coordinate arrays of one shape, vectorised.
    dim : int
        2 or 3.
    breakpoints : sequence of sequences of float, optional
        Per axis, coordinates where the density may jump or kink: the initial boxes are cut there.
    rtol : float
        The relative error asked: the boxes' error estimates sum to at most ``rtol`` times the mass.
    order : int
        Gauss points per axis and box.
    start_panels : int, optional
        Panels per axis of the initial partition (default :data:`START_PANELS`).
    max_evaluations : int, optional
        The budget of evaluations (default :data:`MAX_EVALUATIONS`); past it the result is not converged.
    check : callable, optional
        ``check(values, coordinates)``, called with every batch of values (it raises on a bad one).
    box : sequence of (low, high), optional
        The box (default the unit box).

    Returns
    -------
    MassResult
        The mass, the relative error estimate, the evaluations, and whether the estimate met ``rtol``.

    Notes
    -----
    The initial boxes, ``start_panels`` equal panels per axis cut at the ``breakpoints``, carry a tensor
    Gauss-Legendre rule of ``order`` points per axis.  Per box and axis an indicator measures the two highest
    Legendre coefficients along that axis of the interpolant of the box's values (no extra evaluations).  Each
    round halves the boxes of largest error estimate (an initial box's is unknown) along the axes whose indicator
    is at least :data:`SPLIT_SHARE` of the box's largest, and evaluates all their children in batches of
    :data:`_CHUNK` points.  The change ``|Q_box - sum Q_children|`` estimates the error of the box's value, the
    children's values are kept: that change, scaled up by the share of the indicators on the axes not halved,
    times the contraction of the indicators from box to children (between :data:`MIN_CONTRACTION` and one: for an
    analytic density the error falls as its square, at a jump, kink or direction-dependent line it stays near one),
    is the children's estimate, shared in proportion to their indicators.  It ends when the estimates sum to
    ``rtol`` times the mass, or unconverged past ``max_evaluations`` (or when no box can be halved in floating
    point).
    """
    breakpoints = tuple(tuple(float(b) for b in bp) for bp in (breakpoints or [()] * dim))
    box = tuple(tuple(float(x) for x in side) for side in as_box(box, dim))
    panels = start_panels or START_PANELS.get(dim, 4)
    budget = max_evaluations if max_evaluations is not None else MAX_EVALUATIONS.get(dim, 16_000_000)
    check = check or (lambda vals, coords: None)
    per_box = order**dim
    _, _, shortest = _partition(panels, breakpoints, box)
    (lo, width, coords), (c_lo, c_width, c_coords), parent = _first_split(panels, breakpoints, box, order)
    # the first round halves every initial box along every axis: for a smooth density its change meets the
    # tolerance at once, and the fast path below skips the bookkeeping of the boxes
    value, ind = _integrate_boxes(fn, lo, width, order, check, coords, lazy=True)
    c_value, c_ind = _integrate_boxes(fn, c_lo, c_width, order, check, c_coords, lazy=True)
    evaluations = (value.size + c_value.size) * per_box
    change = np.abs(value - np.bincount(parent, weights=c_value, minlength=value.size))
    total, estimate = float(np.sum(c_value)), float(np.sum(change))
    if np.isfinite(total) and total > np.finfo(float).tiny and estimate <= rtol * total:
        return MassResult(total, estimate / total, evaluations, True)
    ind, c_ind = ind(), c_ind()
    err = np.zeros(0)
    chosen, axes, rounds = np.arange(value.size), np.ones(lo.shape, dtype=bool), 1
    while True:
        # the round's families: the chosen boxes, now replaced by their children
        m = chosen.size
        p_tail = ind[chosen].sum(axis=1)
        halved = np.sum(ind[chosen], axis=1, where=axes)
        change = np.abs(value[chosen] - np.bincount(parent, weights=c_value, minlength=m))
        # the change shows the error along the halved axes: add the share of the others by their indicators
        change *= np.where(halved > 0, p_tail / np.where(halved > 0, halved, 1.0), 1.0)
        c_tail = c_ind.sum(axis=1)
        family = np.bincount(parent, weights=c_tail, minlength=m)
        contraction = np.clip(family / np.where(p_tail > 0, p_tail, 1.0), MIN_CONTRACTION, 1.0)
        share = np.where(family[parent] > 0, c_tail / np.where(family > 0, family, 1.0)[parent],
                         1.0 / np.bincount(parent, minlength=m)[parent])
        keep = np.ones(value.size, dtype=bool)
        keep[chosen] = False
        if err.size == 0:
            err = np.zeros(value.size)
        lo, width = np.concatenate([lo[keep], c_lo]), np.concatenate([width[keep], c_width])
        value, ind = np.concatenate([value[keep], c_value]), np.concatenate([ind[keep], c_ind])
        err = np.concatenate([err[keep], (change * contraction)[parent] * share])

        total = float(np.sum(value))
        if not (np.isfinite(total) and total > np.finfo(float).tiny):
            raise InputError(f"the density's mass is {total!r}: it must be a positive normal number (a density "
                             f"below about 1e-300, or overflowing, cannot be scaled to unit mass)")
        estimate, tol = float(np.sum(err)), rtol * total
        log.debug("mass quadrature round %d: %.15g (estimate %.2e, %d boxes, %d evaluations)", rounds, total,
                  estimate, value.size, evaluations)
        if estimate <= tol:
            return MassResult(total, estimate / total, evaluations, True)
        by_error = np.argsort(-err, kind="stable")
        rest = np.cumsum(err[by_error][::-1])[::-1]  # rest[i]: the estimates of by_error[i:]
        chosen = by_error[:max(1, int(np.searchsorted(-rest, -KEEP_SHARE * tol)))]
        axes = ind[chosen] >= SPLIT_SHARE * ind[chosen].max(axis=1, keepdims=True)
        axes &= width[chosen] > shortest
        some = axes.any(axis=1)
        chosen, axes = chosen[some], axes[some]
        cost = per_box << axes.sum(axis=1)
        within = np.cumsum(cost) <= budget - evaluations
        chosen, axes = chosen[within], axes[within]
        if chosen.size == 0:
            return MassResult(total, estimate / total, evaluations, False)
        c_lo, c_width, parent = _children(lo[chosen], width[chosen], axes)
        c_value, c_ind = _integrate_boxes(fn, c_lo, c_width, order, check)
        evaluations += int(cost[within].sum())
        rounds += 1

def _positive_number(value) -> bool:
    """Whether ``value`` is a real number (not a bool; a 0-d array of one too), finite and > 0."""
    if isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "iuf":
        value = value.item()
    if not isinstance(value, numbers.Real) or isinstance(value, (bool, np.bool_)):
        return False
    try:
        number = float(value)
    except OverflowError:  # an int beyond a float (10**400): not a finite number
        return False
    return math.isfinite(number) and number > 0


def _breakpoints(breakpoints, dim: int) -> tuple:
    """Per axis a tuple of finite coordinates where the density is not smooth (``None``: none), checked."""
    if breakpoints is None or (hasattr(breakpoints, "__len__") and len(breakpoints) == 0):
        return ((),) * dim  # none (an empty sequence, as before these checks)
    try:
        axes = [tuple(float(b) for b in axis) for axis in breakpoints]
    except (TypeError, ValueError):
        raise InputError(f"density breakpoints must be one sequence of numbers per axis ({dim}), got "
                         f"{_short(breakpoints)}") from None
    if len(axes) != dim or not all(math.isfinite(b) for axis in axes for b in axis):
        raise InputError(f"density breakpoints must be {dim} sequences (one per axis) of finite numbers, got "
                         f"{_short(breakpoints)}")
    return tuple(axes)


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
    thread_safe : bool
        Whether ``function`` (and ``gradient``) is pointwise and may run on
        several threads at once: its value at a point depends on that point's
        coordinates only (not on the other points, nor on the shape or number
        of the arrays it is given), and it keeps no state that concurrent calls
        could disturb.  Then a large call (:data:`mkgrid._pointwise.THRESHOLD`
        points or more, coordinates of one shape) is split into chunks of 1-D
        arrays evaluated on numba's number of threads, with the same values to
        the last bit as one call.  Default ``False``: an arbitrary callable is called once per
        evaluation, on the calling thread.  ``True`` for the thesis examples,
        expression strings and densities from samples; leave it ``False`` for a
        function that runs numba's parallel kernels (those must not be entered
        from several threads at once) or that is not pointwise (e.g. an
        iteration with one stopping test for all its points).
    """

    def __init__(self, function: Callable, dim: int, *, name: str | None = None,
                 breakpoints=None, scale: float = 1.0, mass_rtol: float = 1e-8,
                 known_mass: float | None = None, box=None, gradient: Callable | None = None,
                 thread_safe: bool = False):
        if not callable(function):
            raise InputError(f"density must be callable, an expression string or an example number, got {function!r}")
        dim = as_dim(dim)
        if name is not None and not isinstance(name, str):
            raise InputError(f"density name must be a string, got {name!r}")
        for label, value in (("scale", scale), ("mass_rtol", mass_rtol), ("known_mass", known_mass)):
            if (value is not None or label != "known_mass") and not _positive_number(value):
                raise InputError(f"density {label} must be a finite number > 0, got {value!r}")
        if not isinstance(thread_safe, (bool, np.bool_)):
            raise InputError(f"density thread_safe must be True or False, got {thread_safe!r}")
        self.function = function
        self.dim = dim
        self.name = name or getattr(function, "__name__", "density")
        self.breakpoints = _breakpoints(breakpoints, dim)
        self.scale = float(scale)
        self.mass_rtol = float(mass_rtol)
        self.box = None if box is None else as_box(box, dim, name="density box")
        if gradient is not None and not callable(gradient):
            raise InputError(f"gradient must be callable, got {gradient!r}")
        self._gradient = gradient
        self.thread_safe = bool(thread_safe)
        self._known_mass = None if known_mass is None else float(known_mass)
        self._mass: MassResult | None = None
        # computed masses by (box, scale, rtol, breakpoints), shared with the copies of on_box (Density.mass)
        self._mass_cache: dict = {}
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
                      box=self.box if box is None else box, gradient=self._gradient, known_mass=known_mass,
                      thread_safe=self.thread_safe)
        out._mass_cache = self._mass_cache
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
        # the user's gradient is checked as the density is: what it raises, its shape and its finiteness, named
        try:
            out = np.asarray(self._gradient(points), dtype=float)
        except Exception as e:  # the user's callable: its failure is bad input, named
            raise InputError(f"gradient of density {self.name!r} failed on points shaped {points.shape}: "
                             f"{type(e).__name__}: {e}") from e
        if out.shape != points.shape:
            raise InputError(f"gradient of density {self.name!r} must return an array shaped like its points "
                             f"{points.shape}, got {out.shape}")
        if not np.all(np.isfinite(out)):
            bad = ~np.isfinite(out).all(axis=-1)
            i = np.unravel_index(np.argmax(bad), bad.shape)
            loc = ", ".join(f"{n}={float(c):.6g}" for n, c in zip("xyz", points[i]))
            raise InputError(f"gradient of density {self.name!r} is not finite at {loc} ({int(bad.sum())} bad "
                             f"point{'s' if bad.sum() > 1 else ''})")
        return self.scale * out

    def evaluate(self, *coords) -> np.ndarray:
        """Values at coordinate arrays ``x, y[, z]`` (broadcast together).

        The function receives read-only views: the arrays are often views of
        the solver's own vertex positions, and a callable that writes into its
        arguments would move the grid.  Anything it raises is reported as an
        :class:`InputError` naming the density.

        A ``thread_safe`` density given :data:`mkgrid._pointwise.THRESHOLD`
        points or more (coordinates of one shape) is evaluated in chunks of
        1-D arrays, on several threads where numba's thread count allows
        (:func:`mkgrid._pointwise.map_chunks`).
        """
        views = []
        for c in coords:
            view = np.asarray(c, dtype=float).view()
            view.setflags(write=False)
            views.append(view)
        return self._evaluate_views(views)

    def _evaluate_views(self, views: list[np.ndarray]) -> np.ndarray:
        """:meth:`evaluate` at read-only float coordinate arrays ``views`` (made so by the caller)."""
        shape = views[0].shape if views else ()
        if any(v.shape != shape for v in views):
            shape = None
        try:
            with np.errstate(all="ignore"):
                # the size first: a small call, the common case, pays one comparison
                if views and views[0].size >= _pointwise.THRESHOLD and self.thread_safe and shape is not None:
                    return self._chunked(views)
                vals = real_values(self.function(*views), f"density {self.name!r}")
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

    def _chunked(self, views: list[np.ndarray]) -> np.ndarray:
        """:meth:`evaluate` of a ``thread_safe`` density at read-only coordinate arrays of one shape, in chunks.

        Each chunk's values are scaled into their slice of the result while in cache; ``scale * vals`` is the
        same multiplication as one call's, so the values agree to the last bit for a pointwise function.
        """
        shape = views[0].shape
        # flat views where the strides allow (the columns of points (..., d), meshes): no copy of the coordinates
        flat = [v.reshape(-1) for v in views]
        for f in flat:
            f.setflags(write=False)  # a copy (strides that do not flatten) is as read-only as the view
        out = np.empty(flat[0].size)
        function, scale = self.function, self.scale

        def task(start: int, stop: int) -> None:
            vals = real_values(function(*(f[start:stop] for f in flat)), f"density {self.name!r}")
            np.multiply(scale, vals, out=out[start:stop])

        _pointwise.map_chunks(task, out.size, workers=_pointwise.threads())
        return out.reshape(shape)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Values at points shaped ``(..., d)``."""
        # one read-only view, whose columns are read-only views themselves: :meth:`evaluate`'s three calls per
        # coordinate once (a small grid's solve calls its density some 25 times)
        try:
            view = np.asarray(points, dtype=float).view()
        except (TypeError, ValueError):
            raise InputError(f"density {self.name!r}: points must be an array of numbers shaped (..., {self.dim}), "
                             f"got {_short(points)}") from None
        if view.ndim == 0 or view.shape[-1] != self.dim:
            raise InputError(f"density {self.name!r}: points must be shaped (..., {self.dim}), got {view.shape}")
        view.setflags(write=False)
        return self._evaluate_views([view[..., k] for k in range(self.dim)])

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
        """Mass of the (scaled) density over its :attr:`domain` (:func:`gauss_legendre_mass`), cached.

        Every quadrature node is checked (:meth:`check_values`); an unconverged quadrature warns
        (:class:`~mkgrid.errors.MassQuadratureWarning`) once per density object.

        Notes
        -----
        The cache is shared by the copies that :meth:`on_box` binds (each solve binds a formula to its box):
        the second solve of one density on one box reuses the first one's quadrature.  It is keyed by the box,
        ``scale``, ``mass_rtol`` and ``breakpoints``, and holds the function it was computed for.
        """
        if self._mass is None:
            key = (self.domain, self.scale, self.mass_rtol, self.breakpoints)
            cached = self._mass_cache.get(key)
            if cached is not None and cached[0] is self.function:
                r = cached[1]
            else:
                def check(vals, coords):
                    self.check_values(vals, coords, " (a quadrature node)")

                r = gauss_legendre_mass(lambda *c: self.evaluate(*c), self.dim, breakpoints=list(self.breakpoints),
                                        rtol=self.mass_rtol, check=check, box=self.domain)
                self._mass_cache[key] = (self.function, r)
                while len(self._mass_cache) > _MASS_CACHE_SIZE:
                    del self._mass_cache[next(iter(self._mass_cache))]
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
    ndim = sample_ndim(density)
    if ndim is not None:
        # samples span the box they are given for: the solve's (default the unit box), as ``--box`` does on the
        # command line
        from .sources import from_array

        if ndim in (2, 3) and ndim != dim:
            raise InputError(f"density is a {ndim}-D array of samples (shape {np.shape(density)}) but dim={dim}; "
                             f"pass dim={ndim} or leave dim out")
        return from_array(density, box=box if box is not None else as_box(None, dim))
    out = _as_density(density, dim)
    if box is None:
        return out if out.box is not None else out.on_box(as_box(None, dim))
    return out.on_box(box)


def sample_ndim(density) -> int | None:
    """The number of axes of ``density`` given as samples (an array or nested lists), else ``None``; ``-1`` for
    ragged lists, which :func:`~mkgrid.sources.from_array` refuses with its own message."""
    if not isinstance(density, (np.ndarray, list, tuple)):
        return None
    try:
        return int(np.ndim(density))
    except ValueError:
        return -1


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
        # the compiled program is NumPy ufuncs on a stack of its own: pointwise, and safe on several threads
        return Density(compile_expression(density, dim), dim, name=density, thread_safe=True)
    if callable(density):
        return Density(density, dim)
    raise InputError(
        f"density must be an example number, an expression string, a callable rho'(x, y[, z]), an array of samples "
        f"or a Density, got {_short(density)}"
    )


def real_values(values, label: str) -> np.ndarray:
    """A user function's values as floats; complex values are refused, naming ``label`` (NumPy would drop the
    imaginary part with only a ComplexWarning)."""
    if isinstance(values, np.ma.MaskedArray):  # np.asarray would drop the mask (from_array refuses them too)
        raise InputError(f"{label} returned a masked array; fill the masked values (values.filled(...)) first")
    out = np.asarray(values)
    if np.iscomplexobj(out):
        raise InputError(f"{label} returned complex values (dtype {out.dtype}); it must be real: pass its real part "
                         f"or modulus")
    if out.dtype.kind in "USV":  # NumPy would read the text "1" as the number
        raise InputError(f"{label} returned text, not numbers (dtype {out.dtype})")
    return np.asarray(out, dtype=float)


def _short(value) -> str:
    """``repr(value)`` cut to one short line for a message."""
    text = " ".join(repr(value).split())
    return text if len(text) <= 80 else text[:77] + "..."
