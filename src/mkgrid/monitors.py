r"""Monitor functions: densities that put grid cells where a function :math:`f` varies.

Given :math:`f` (an expression, a callable, lattice samples or scattered
samples), each monitor returns a :class:`~mkgrid.density.Density`
:math:`\rho' = M` to pass to :func:`mkgrid.solve`:

====================  ==============================================================
``arc_length``        :math:`M = \sqrt{1 + \alpha\,|\nabla f|^2}` (the graph's area element)
``gradient``          :math:`M = 1 + \alpha\,|\nabla f|`
``curvature``         :math:`M = 1 + \alpha\,\|D^2 f\|_F`
====================  ==============================================================

Pipeline (the same for every kind of input, so that they agree):

1. :math:`f` at the vertices of a uniform lattice of the box: the array's
   own, or :data:`SAMPLES` per axis (257 in 2-D, 65 in 3-D) for formulas and
   scattered samples;
2. :math:`\nabla f` and :math:`D^2 f` at the lattice vertices, exactly for the
   cubic B-spline interpolant of those samples (:class:`~mkgrid.sources.TensorSpline`);
3. :math:`M` at the vertices, smoothed by a Gaussian of :math:`\sigma` lattice
   cells (default :func:`default_smooth`: 1/64 of the box's longer side);
4. :func:`~mkgrid.sources.from_array` of the smoothed samples: a positive
   :math:`C^2` density with exact gradient and mass.

Automatic :math:`\alpha` (``alpha=None``): the one for which a share
:math:`s` (default one half) of the mass, hence of the cells, goes to the
feature, :math:`\int(M - 1) / \int M = s`, with the integrals those of the
returned density, solved by a scalar root finder (Brent's method in
:math:`\log\alpha`).  For :math:`M = 1 + \alpha g` this is
:math:`\alpha = \frac{s}{1-s}\,|\Omega| / \int g`; at :math:`s = 1/2`,
:math:`\alpha^{-1}` is the mean of :math:`|\nabla f|` (Beckett & Mackenzie).
A constant :math:`f` (zero :math:`g`) gives :math:`M \equiv 1`, with a logged note.
"""

from __future__ import annotations

import logging
import math
import numbers

import numpy as np

from .density import Density, real_values
from .errors import InputError
from .grid import as_box, as_dim
from .sources import (
    TensorSpline,
    _check_lattice_memory,
    _check_smooth,
    _check_smooth_width,
    _lattice_array,
    from_array,
    scattered_to_lattice,
    smooth_lattice,
)

__all__ = ["arc_length", "gradient", "curvature", "MONITORS", "SAMPLES", "SHARE", "SMOOTH", "default_smooth"]

log = logging.getLogger(__name__)

#: lattice samples per axis (along the box's shortest side) for a formula or scattered samples
SAMPLES = {2: 257, 3: 65}
#: default share of the mass (of the cells) that goes to the feature when alpha is automatic
SHARE = 0.5
#: default smoothing sigma as a fraction of the box's longer side (see docs/data-in.md)
SMOOTH = 1.0 / 64.0


def default_smooth(shape) -> float:
    """The default smoothing of a monitor on a lattice of ``shape``, in lattice cells: :data:`SMOOTH` of the longer
    side (4 cells at 257 samples)."""
    return SMOOTH * (max(shape) - 1)


# -- validation ---------------------------------------------------------------------------------------------------


def _positive(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (math.isfinite(value) and value > 0):
        raise InputError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


def _check_share(share) -> float:
    ok = not isinstance(share, bool) and isinstance(share, numbers.Real) and math.isfinite(share) and 0 < share < 1
    if not ok:
        raise InputError(f"share must be a number strictly between 0 and 1 (the share of the cells that goes to the "
                         f"feature), got {share!r}")
    return float(share)


def _lattice_shape(samples, box) -> tuple[int, ...]:
    """Samples per axis: ``samples`` (one, or one per axis) along the shortest side, square lattice cells."""
    d = len(box)
    lengths = [hi - lo for lo, hi in box]
    if samples is None:
        samples = SAMPLES[d]
    items = samples if isinstance(samples, (list, tuple, np.ndarray)) else [samples]
    ok = len(items) in (1, d) and all(isinstance(m, numbers.Integral) and not isinstance(m, bool) and m >= 3
                                      for m in items)
    if not ok:
        raise InputError(f"samples must be an integer >= 3 (lattice samples per axis) or one per axis, got {samples!r}")
    if len(items) == d:
        shape = tuple(int(m) for m in items)
    else:
        m = int(items[0])
        shortest = min(lengths)
        shape = tuple(int(round((m - 1) * L / shortest)) + 1 for L in lengths)
    _check_lattice_memory(shape, name="samples")
    return shape


def _lattice(box, shape) -> list[np.ndarray]:
    axes = []
    for (lo, hi), m in zip(box, shape):
        x = lo + (hi - lo) * np.arange(m) / (m - 1)
        x[-1] = hi
        axes.append(x)
    return np.meshgrid(*axes, indexing="ij")


def _formula_samples(fn, label: str, box, shape) -> np.ndarray:
    coords = _lattice(box, shape)
    views = []
    for c in coords:
        c.setflags(write=False)
        views.append(c)
    try:
        with np.errstate(all="ignore"):
            values = real_values(fn(*views), f"f {label!r}")
        values = np.broadcast_to(values, coords[0].shape).astype(float)
    except InputError:
        raise
    except Exception as exc:  # a user's callable: its failure is bad input, in one line
        message = " ".join(str(exc).split())[:160]
        raise InputError(f"f {label!r} failed when evaluated ({type(exc).__name__}: {message}); it is called with "
                         f"read-only arrays x, y[, z] and must return real values of their broadcast shape") from None
    bad = ~np.isfinite(values)
    if bad.any():
        i = np.unravel_index(int(np.argmax(bad)), values.shape)
        where = ", ".join(f"{n}={float(c[i]):.6g}" for n, c in zip("xyz", coords))
        raise InputError(f"f {label!r} is not finite at {where} ({int(bad.sum())} of {bad.size} lattice samples)")
    return values


def _samples_of(f, *, samples, box, dim) -> tuple[np.ndarray, tuple, str]:
    """``f`` sampled at the vertices of a uniform lattice: the values, the box and a label."""
    from .expression import compile_expression

    if dim is not None:
        dim = as_dim(dim)
    if isinstance(f, tuple) and len(f) == 2:
        points = np.asarray(f[0])
        if dim is not None and points.ndim == 2 and points.shape[1] != dim:
            raise InputError(f"points are {points.shape[1]}-D (shape {points.shape}) but dim={dim}")
        values, box = scattered_to_lattice(f[0], f[1], box=box, resolution=samples)
        return values, box, f"{points.shape[0]} scattered samples"
    if isinstance(f, np.ndarray):
        values = _lattice_array(f, name="f")
        if dim is not None and values.ndim != dim:
            raise InputError(f"f is a {values.ndim}-D array (shape {values.shape}) but dim={dim}")
        box = as_box(box, values.ndim)
        label = f"samples {'x'.join(str(m) for m in values.shape)}"
        if samples is not None:  # resample the array's interpolant on the requested lattice
            shape = _lattice_shape(samples, box)
            values = TensorSpline.interpolate(values, box).evaluate(*_lattice(box, shape))
        return values, box, label
    if isinstance(f, str) or callable(f):
        if dim is None:
            dim = len(box) if box is not None and hasattr(box, "__len__") else 2
        box = as_box(box, dim)
        if isinstance(f, str):
            fn, label = compile_expression(f, dim), f
        else:
            fn, label = f, getattr(f, "__name__", "f")
        return _formula_samples(fn, label, box, _lattice_shape(samples, box)), box, label
    raise InputError(f"f must be an expression string, a callable f(x, y[, z]), an array of lattice samples or a "
                     f"(points, values) pair, got {type(f).__name__}")


# -- the monitor ----------------------------------------------------------------------------------------------


def _quadrature_weights(shape, box, sigma) -> np.ndarray:
    r"""Weights ``W`` with ``sum(W * M) = integral of from_array(smooth(M))`` (when no coefficient is raised).

    Per axis: the spline interpolant's quadrature weights
    :math:`q = A^{-T} w` (:math:`A` the collocation matrix, :math:`w` the
    integrals of the B-splines), through the transposed 1-D Gaussian filter.
    """
    from scipy.interpolate import make_interp_spline
    from scipy.ndimage import gaussian_filter1d

    W = None
    for (lo, hi), m, s in zip(box, shape, sigma):
        x = lo + (hi - lo) * np.arange(m) / (m - 1)
        x[-1] = hi
        k = min(3, m - 1)
        spl = make_interp_spline(x, np.eye(m), k=k)  # coefficients of the interpolants of the unit vectors
        w = (spl.t[k + 1:k + 1 + m] - spl.t[:m]) / (k + 1)
        q = spl.c.T @ w
        if s > 0:
            G = gaussian_filter1d(np.eye(m), s, axis=0, mode="mirror")  # column j: the filtered unit vector j
            q = G.T @ q
        W = q if W is None else np.multiply.outer(W, q)
    return W


_FORMS = {
    # name: (M(alpha, g), what g is)
    "arc-length": (lambda a, g: np.sqrt(1.0 + a * g), "|grad f|^2"),
    "gradient": (lambda a, g: 1.0 + a * g, "|grad f|"),
    "curvature": (lambda a, g: 1.0 + a * g, "||D^2 f||_F"),
}


def _feature(kind: str, spline: TensorSpline, coords) -> np.ndarray:
    """The lattice field ``g`` of the monitor ``kind``: |grad f|^2, |grad f| or ||D^2 f||_F."""
    points = np.stack(coords, axis=-1)
    if kind == "curvature":
        H = spline.hessian(points)
        return np.sqrt(np.sum(H * H, axis=(-2, -1)))
    G = spline.gradient(points)
    g2 = np.sum(G * G, axis=-1)
    return g2 if kind == "arc-length" else np.sqrt(g2)


def _solve_alpha(form, g: np.ndarray, W: np.ndarray, target: float) -> float:
    r"""The :math:`\alpha` with :math:`\sum W\,M(\alpha, g) = ` ``target``: Brent's method in :math:`\log\alpha`."""
    from scipy.optimize import brentq

    def excess(log_alpha: float) -> float:
        return float(np.sum(W * form(math.exp(log_alpha), g))) / target - 1.0

    gw = float(np.sum(W * g))
    volume = float(np.sum(W))
    start = math.log((target - volume) / gw)  # exact for M = 1 + alpha g
    lo = hi = start
    for _ in range(400):
        if excess(lo) < 0:
            break
        lo -= 1.0
    for _ in range(400):
        if excess(hi) > 0:
            break
        hi += 1.0
    return math.exp(brentq(excess, lo, hi, xtol=1e-13, rtol=1e-13, maxiter=200))


def _noise(kind: str, values: np.ndarray, box) -> float:
    """The rounding level of ``g`` for samples ``values``: below it, ``f`` is constant."""
    spacing = min((hi - lo) / (m - 1) for (lo, hi), m in zip(box, values.shape))
    first = 1e3 * np.finfo(float).eps * max(float(np.max(np.abs(values))), np.finfo(float).tiny) / spacing
    return {"arc-length": first * first, "gradient": first, "curvature": first / spacing}[kind]


def _build(form, alpha: float, g: np.ndarray, sigma, box, name: str) -> Density:
    return from_array(smooth_lattice(form(alpha, g), sigma), box=box, name=name)


def _monitor(kind, f, *, alpha, smooth, share, samples, box, dim) -> Density:
    alpha = None if alpha is None else _positive(alpha, "alpha")
    share = _check_share(share)
    values, box, label = _samples_of(f, samples=samples, box=box, dim=dim)
    shape = values.shape
    sigma = _check_smooth(default_smooth(shape) if smooth is None else smooth, values.ndim)
    _check_smooth_width(sigma, shape)
    form, what = _FORMS[kind]
    name = f"{kind} monitor of {label}"
    volume = float(np.prod([hi - lo for lo, hi in box]))
    g = _feature(kind, TensorSpline.interpolate(values, box), _lattice(box, shape))
    if not float(np.max(g)) > _noise(kind, values, box):
        log.warning("%s: %s = 0 on the box (to rounding), so M = 1: a uniform grid", name, what)
        out = from_array(np.ones(shape), box=box, name=name)
        out.alpha, out.share, out.monitor, out.smooth = alpha, 0.0, kind, sigma
        return out
    automatic = alpha is None
    if automatic:
        target = volume / (1.0 - share)
        alpha = _solve_alpha(form, g, _quadrature_weights(shape, box, sigma), target)
    density = _build(form, alpha, g, sigma, box, name)
    if automatic and abs(density.mass().mass / target - 1.0) > 1e-10:
        # raised coefficients made the mass nonlinear in the samples: solve again on the exact densities
        from scipy.optimize import brentq

        def excess(log_alpha: float) -> float:
            return _build(form, math.exp(log_alpha), g, sigma, box, name).mass().mass / target - 1.0

        lo = hi = math.log(alpha)
        while excess(lo) > 0:
            lo -= 0.25
        while excess(hi) < 0:
            hi += 0.25
        alpha = math.exp(brentq(excess, lo, hi, xtol=1e-13, rtol=1e-13, maxiter=200))
        density = _build(form, alpha, g, sigma, box, name)
    achieved = 1.0 - volume / density.mass().mass
    if automatic:
        log.info("%s: automatic alpha = %.6g puts a share %.6g of the mass on the feature", name, alpha, achieved)
    density.alpha, density.share, density.monitor, density.smooth = alpha, achieved, kind, sigma
    return density


_PARAMETERS = """
    Parameters
    ----------
    f : str, callable, ndarray or (points, values)
        An expression in ``x, y[, z]`` (:mod:`mkgrid.expression`), a
        vectorised callable ``f(x, y[, z])``, an array of samples at the
        vertices of a uniform lattice over ``box`` (as
        :func:`~mkgrid.sources.from_array`), or scattered samples
        ``(points (M, d), values (M,))`` (as :func:`~mkgrid.sources.from_samples`).
    alpha : float, optional
        Strength, finite and > 0.  Default: automatic, so that a share
        ``share`` of the mass (of the cells) goes to the feature.
    smooth : float or sequence of float, optional
        Gaussian sigma, in lattice cells, applied to the monitor samples
        (``mode="mirror"``); default :func:`default_smooth` (1/64 of the
        box's longer side: 4 cells at 257 samples); 0 turns it off.
    share : float
        Strictly between 0 and 1 (default 0.5); used when ``alpha`` is None.
    samples : int or sequence of int, optional
        Lattice samples per axis (>= 3) for a formula or scattered samples
        (default 257 in 2-D, 65 in 3-D, along the box's shortest side with
        square lattice cells); for an array, resample its interpolant.
    box : sequence of (low, high), optional
        Default: the unit box (formulas, arrays), the points' bounding box
        (scattered samples).
    dim : int, optional
        2 or 3 for a formula (default: the box's, else 2); checked against
        an array's or the points' dimension.

    Returns
    -------
    Density
        :func:`~mkgrid.sources.from_array` of the smoothed monitor samples,
        with the attributes ``alpha``, ``share`` (achieved), ``monitor`` and
        ``smooth`` (sigma per axis, lattice cells).

    Raises
    ------
    InputError
        One line: a bad ``f`` (unparsable expression, failing callable,
        non-finite values, bad samples), ``alpha`` not finite and > 0,
        ``share`` not in (0, 1), negative ``smooth``, bad ``samples``,
        ``box`` or ``dim``.
"""


def arc_length(f, *, alpha=None, smooth=None, share: float = SHARE, samples=None, box=None, dim=None) -> Density:
    return _monitor("arc-length", f, alpha=alpha, smooth=smooth, share=share, samples=samples, box=box, dim=dim)


def gradient(f, *, alpha=None, smooth=None, share: float = SHARE, samples=None, box=None, dim=None) -> Density:
    return _monitor("gradient", f, alpha=alpha, smooth=smooth, share=share, samples=samples, box=box, dim=dim)


def curvature(f, *, alpha=None, smooth=None, share: float = SHARE, samples=None, box=None, dim=None) -> Density:
    return _monitor("curvature", f, alpha=alpha, smooth=smooth, share=share, samples=samples, box=box, dim=dim)


arc_length.__doc__ = r"""The arc-length monitor :math:`M = \sqrt{1 + \alpha\,|\nabla f|^2}`.
""" + _PARAMETERS + r"""
    Notes
    -----
    :math:`M` is the area element of the graph of :math:`\sqrt\alpha\,f`:
    equidistributing it spreads the cells evenly along the graph.  With
    ``alpha=None``, :math:`\alpha` solves :math:`\int(M-1)/\int M = s`
    (Brent's method; no closed form).
"""

gradient.__doc__ = r"""The gradient monitor :math:`M = 1 + \alpha\,|\nabla f|`.
""" + _PARAMETERS + r"""
    Notes
    -----
    With ``alpha=None``,
    :math:`\alpha = \frac{s}{1-s}\,|\Omega| / \int_\Omega |\nabla f|`
    (found by the same root finder); :math:`s = 1/2` gives Beckett and
    Mackenzie's :math:`\alpha^{-1} = \overline{|\nabla f|}`, the mean over the box.
"""

curvature.__doc__ = r"""The curvature monitor :math:`M = 1 + \alpha\,\|D^2 f\|_F`.
""" + _PARAMETERS + r"""
    Notes
    -----
    :math:`\|D^2 f\|_F = (\sum_{k,l} (\partial_k\partial_l f)^2)^{1/2}`, the
    Frobenius norm of the Hessian, of the cubic interpolant of the samples.
    With ``alpha=None``,
    :math:`\alpha = \frac{s}{1-s}\,|\Omega| / \int_\Omega \|D^2 f\|_F`.
"""

#: the monitors by the names the command line uses (``mkgrid solve --monitor NAME --of EXPR|FILE``)
MONITORS = {"arc-length": arc_length, "gradient": gradient, "curvature": curvature}
