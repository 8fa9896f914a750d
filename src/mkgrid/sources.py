r"""Densities from data: arrays of samples, images, scattered samples and files.

Every source ends in :func:`from_array`: samples :math:`v_{i_1\dots i_d}` at the
vertices of a uniform lattice over a box become a tensor-product B-spline
:math:`s` that is :math:`C^1` (cubic: :math:`C^2`), never below a positive
floor, and whose gradient and integral are exact, so that a solve needs no mass
quadrature.  See ``docs/data-in.md`` for the choices and the measurements
behind them.

Conventions
-----------
* ``values[i, j]`` (``values[i, j, k]``) is the sample at
  :math:`x_i = a_1 + i\,(b_1 - a_1)/(m_1 - 1)`, :math:`y_j = \dots`: axis ``k``
  of the array is coordinate ``k`` (``indexing="ij"``, as everywhere in mkgrid),
  the first and last samples lie on the box's faces.
* Images are shown as they look: the top-left pixel lands at
  :math:`(x_{\min}, y_{\max})`, i.e. ``values[i, j] = pixel[H - 1 - j, i]``.
"""

from __future__ import annotations

import logging
import math
import numbers
import warnings
from pathlib import Path

import numpy as np

from .density import Density
from .errors import DataWarning, InputError
from .grid import as_box

__all__ = [
    "from_array",
    "from_image",
    "from_samples",
    "load_array_file",
    "load_density_file",
    "TensorSpline",
    "IMAGE_FLOOR",
    "IMAGE_SMOOTH",
    "ARRAY_SUFFIXES",
    "IMAGE_SUFFIXES",
    "UNDERSHOOT",
    "MAX_CONTRAST",
    "MAX_MAGNITUDE",
    "default_floor",
    "samples_resolution",
    "scattered_to_lattice",
    "smooth_lattice",
]

log = logging.getLogger(__name__)

#: default floor of :func:`from_image`, in grey levels scaled to [0, 1] (see docs/data-in.md)
IMAGE_FLOOR = 0.05
#: default Gaussian smoothing of :func:`from_image`, as a fraction of the image's longer side (see docs/data-in.md)
IMAGE_SMOOTH = 1.0 / 64.0
#: suffixes read by :func:`load_array_file` as NumPy arrays
ARRAY_SUFFIXES = (".npy", ".npz")
#: suffixes read by :func:`load_array_file` as images (Pillow)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff")

#: without ``floor=``, how far below the least sample the interpolant may go (a fraction of it)
UNDERSHOOT = 0.05
#: the largest ratio of the largest to the least sample (after the floor) that :func:`from_array` accepts: a grid
#: that equidistributed more would need cells 10^12 times larger than others (docs/data-in.md)
MAX_CONTRAST = 1e12
#: samples (after the floor) must lie within [1/MAX_MAGNITUDE, MAX_MAGNITUDE]: the interpolation's linear solves,
#: the mass and the normalisation stay far from overflow and underflow
MAX_MAGNITUDE = 1e200

_CHUNK = 1 << 16  # points per evaluation chunk (keeps the work arrays in cache)


# -- the interpolant ------------------------------------------------------------------------------------------


def _basis(t: np.ndarray, k: int, span: np.ndarray, x: np.ndarray) -> list[np.ndarray]:
    """The ``k + 1`` B-splines of degree ``k`` that are nonzero on knot interval ``span``, at ``x`` (Cox-de Boor).

    Returns the list ``[B_{span-k}(x), ..., B_{span}(x)]`` (The NURBS Book, algorithm A2.2, vectorised).
    """
    N = [np.ones_like(x)]
    left = [None] * (k + 1)
    right = [None] * (k + 1)
    for j in range(1, k + 1):
        left[j] = x - t[span + 1 - j]
        right[j] = t[span + j] - x
        saved = 0.0
        new = []
        for r in range(j):
            temp = N[r] / (right[r + 1] + left[j - r])
            new.append(saved + right[r + 1] * temp)
            saved = left[j - r] * temp
        new.append(saved)
        N = new
    return N


def _uniform_basis(k: int, u: np.ndarray) -> list[np.ndarray]:
    """The ``k + 1`` uniform B-splines of degree ``k`` nonzero on a knot interval, at local ``u`` in [0, 1]."""
    if k == 0:
        return [np.ones_like(u)]
    if k == 1:
        return [1.0 - u, u]
    if k == 2:
        u2 = u * u
        return [0.5 * (1.0 - u) ** 2, -u2 + u + 0.5, 0.5 * u2]
    v = 1.0 - u
    u2 = u * u
    u3 = u2 * u
    sixth = 1.0 / 6.0
    return [sixth * v * v * v, 0.5 * u3 - u2 + 2.0 / 3.0, -0.5 * u3 + 0.5 * u2 + 0.5 * u + sixth, sixth * u3]


class _Axis:
    """One axis of a tensor-product B-spline: knots, degree, and a fast look-up of a coordinate's knot span.

    The breakpoints of a spline built on a sample lattice lie on that lattice:
    a coordinate's lattice cell (one multiplication) gives its span by table
    look-up, and on spans whose knots are equally spaced the B-splines are
    the closed-form uniform ones.  Other knot vectors use ``searchsorted`` and
    Cox-de Boor throughout.
    """

    def __init__(self, t: np.ndarray, k: int, n: int, lo: float, hi: float):
        self.t, self.k, self.n, self.lo, self.hi = t, k, n, lo, hi
        inner = np.unique(t[k:n + 1])
        self.inner = inner
        h = float(np.min(np.diff(inner)))
        cells = int(round((hi - lo) / h)) if (hi - lo) / h < 1 << 22 else 0
        position = (inner - lo) / (hi - lo) * cells
        self.lattice = cells > 0 and bool(np.all(np.abs(position - np.round(position)) < 1e-9))
        if self.lattice:
            lattice = lo + (hi - lo) * np.arange(cells + 1) / cells
            self.cells = cells
            self.scale = cells / (hi - lo)
            mid = 0.5 * (lattice[:-1] + lattice[1:])
            self.lut = np.clip(np.searchsorted(t, mid, side="right") - 1, k, n - 1)
            # a span is uniform when the knots its B-splines use, t[s-k+1 .. s+k], are one lattice cell apart
            width = (hi - lo) / cells
            offsets = np.arange(1 - k, k + 1) if k else np.arange(2)
            used = t[self.lut[:, None] + offsets]
            uniform = np.all(np.abs(np.diff(used, axis=1) - width) <= 1e-9 * width, axis=1)
            uniform &= np.abs(t[self.lut] - lattice[:-1]) <= 1e-9 * (hi - lo)
            self.uniform = uniform
            self.all_uniform = bool(uniform.all())
        else:
            self.lut = np.clip(np.searchsorted(t, inner[:-1], side="right") - 1, k, n - 1)

    def basis(self, x: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """Spans and B-spline values at ``x`` (inside ``[lo, hi]``)."""
        if not self.lattice:
            cell = np.searchsorted(self.inner, x, side="right") - 1
            np.clip(cell, 0, self.inner.size - 2, out=cell)
            span = self.lut[cell]
            return span, _basis(self.t, self.k, span, x)
        s = (x - self.lo) * self.scale
        cell = s.astype(np.intp)
        np.clip(cell, 0, self.cells - 1, out=cell)
        span = self.lut[cell]
        u = s - cell
        values = _uniform_basis(self.k, u)
        if not self.all_uniform:
            odd = ~self.uniform[cell]
            if odd.any():
                general = _basis(self.t, self.k, span[odd], x[odd])
                for v, g in zip(values, general):
                    v[odd] = g
        return span, values


class _Evaluator:
    """Values of one tensor-product B-spline (knots, degrees, coefficients) at coordinates inside its box."""

    def __init__(self, knots, degrees, coefficients, box):
        self.knots = tuple(np.asarray(t, dtype=float) for t in knots)
        self.degrees = tuple(int(k) for k in degrees)
        self.coefficients = np.ascontiguousarray(coefficients, dtype=float)
        self.flat = self.coefficients.ravel()
        self.strides = tuple(int(np.prod(self.coefficients.shape[a + 1:])) for a in range(len(self.degrees)))
        self.axes = [_Axis(t, k, n, lo, hi)
                     for t, k, n, (lo, hi) in zip(self.knots, self.degrees, self.coefficients.shape, box)]

    def __call__(self, coords: list[np.ndarray]) -> np.ndarray:
        """Values at 1-D coordinate arrays (one per axis, equal lengths), already inside the box."""
        size = coords[0].size
        if size <= _CHUNK:
            return self._chunk(coords)
        out = np.empty(size)
        for s in range(0, size, _CHUNK):
            out[s:s + _CHUNK] = self._chunk([c[s:s + _CHUNK] for c in coords])
        return out

    def _chunk(self, coords: list[np.ndarray]) -> np.ndarray:
        base = 0
        bases = []
        for a, axis in enumerate(self.axes):
            span, values = axis.basis(coords[a])
            bases.append(values)
            base = base + (span - axis.k) * self.strides[a]
        out = self._contract(base, bases, 0)
        return np.broadcast_to(out, coords[0].shape).copy() if np.ndim(out) == 0 else out

    def _contract(self, base, bases, axis):
        """``sum_a B_axis[a] * (contraction of the remaining axes at base + a * stride)``."""
        total = None
        stride = self.strides[axis]
        last = axis == len(bases) - 1
        for a, b in enumerate(bases[axis]):
            idx = base + a * stride if a else base
            term = np.take(self.flat, idx) if last else self._contract(idx, bases, axis + 1)
            term *= b
            if total is None:
                total = term
            else:
                total += term
        return total


class TensorSpline:
    r"""A tensor-product B-spline on a box, clamped outside it.

    Parameters
    ----------
    knots : sequence of ndarray
        One knot vector per axis (clamped: the first and last knots repeated
        ``degree + 1`` times, at the box's faces).
    degrees : sequence of int
        Polynomial degree per axis.
    coefficients : ndarray
        B-spline coefficients, one axis per coordinate.
    box : sequence of (low, high)
        The box the knots span.

    Notes
    -----
    The value is :math:`s(x) = \sum_{j} c_j \prod_k B_{j_k,p_k}(x_k)`.  Its
    integral over the box is exact:
    :math:`\int B_{j,p} = (t_{j+p+1} - t_j)/(p+1)` per axis.  Derivatives
    are the splines of degree :math:`p - 1` with coefficients
    :math:`p\,(c_{j+1} - c_j)/(t_{j+p+1} - t_{j+1})` (built on first use).
    Points outside the box are clamped onto it; the gradient of this clamped
    extension has zero components along the axes where a point lies outside.
    """

    def __init__(self, knots, degrees, coefficients, box):
        self.box = as_box(box, len(degrees))
        self.dim = len(self.box)
        self._value = _Evaluator(knots, degrees, coefficients, self.box)
        self._derivatives: dict[tuple[int, ...], _Evaluator | None] = {(0,) * self.dim: self._value}

    # -- construction -------------------------------------------------------------------------------------------

    @classmethod
    def interpolate(cls, values: np.ndarray, box) -> TensorSpline:
        """The not-a-knot B-spline interpolant of degree ``min(3, m_k - 1)`` per axis of lattice ``values``."""
        from scipy.interpolate import make_interp_spline

        box = as_box(box, values.ndim)
        c = np.asarray(values, dtype=float)
        knots, degrees = [], []
        for axis, (lo, hi) in enumerate(box):
            m = c.shape[axis]
            x = lo + (hi - lo) * np.arange(m) / (m - 1)
            x[-1] = hi
            k = min(3, m - 1)
            spl = make_interp_spline(x, c, k=k, axis=axis)
            c = np.moveaxis(spl.c, 0, axis)
            knots.append(spl.t)
            degrees.append(k)
        return cls(knots, degrees, c, box)

    # -- properties ---------------------------------------------------------------------------------------------

    @property
    def knots(self) -> tuple[np.ndarray, ...]:
        return self._value.knots

    @property
    def degrees(self) -> tuple[int, ...]:
        return self._value.degrees

    @property
    def coefficients(self) -> np.ndarray:
        return self._value.coefficients

    def integral_weights(self) -> list[np.ndarray]:
        r"""Per axis, :math:`\int B_{j,p}` over the axis: ``(t[j+p+1] - t[j]) / (p+1)``."""
        out = []
        for t, k, n in zip(self.knots, self.degrees, self.coefficients.shape):
            out.append((t[k + 1:k + 1 + n] - t[:n]) / (k + 1))
        return out

    def integral(self) -> float:
        """The exact integral over the box."""
        total = self.coefficients
        for w in reversed(self.integral_weights()):
            total = total @ w
        return float(total)

    # -- evaluation ---------------------------------------------------------------------------------------------

    def _coords(self, coords) -> tuple[list[np.ndarray], tuple[int, ...], list[np.ndarray | None]]:
        """Flattened coordinate arrays clamped into the box, their shape, and per axis where they were outside."""
        if len(coords) != self.dim:
            raise InputError(f"a {self.dim}-D density from samples was evaluated with {len(coords)} coordinate "
                             f"arrays; it needs {self.dim} ({', '.join('xyz'[:self.dim])})")
        arrays = np.broadcast_arrays(*[np.asarray(c, dtype=float) for c in coords])
        shape = arrays[0].shape
        flat, outside = [], []
        for c, (lo, hi) in zip(arrays, self.box):
            c = c.ravel()
            if c.size and (c.min() < lo or c.max() > hi):
                outside.append((c < lo) | (c > hi))
                c = np.clip(c, lo, hi)
            else:
                outside.append(None)
            flat.append(c)
        return flat, shape, outside

    def _derivative(self, order: tuple[int, ...]) -> _Evaluator | None:
        """The evaluator of the partial derivative ``order`` (``None`` where it vanishes identically)."""
        if order not in self._derivatives:
            knots, degrees = list(self.knots), list(self.degrees)
            c = self.coefficients
            zero = False
            for axis, times in enumerate(order):
                for _ in range(times):
                    k, t = degrees[axis], knots[axis]
                    if k == 0:
                        zero = True
                        break
                    n = c.shape[axis]
                    shape = [1] * c.ndim
                    shape[axis] = n - 1
                    c = np.diff(c, axis=axis) / ((t[k + 1:k + n] - t[1:n]) / k).reshape(shape)
                    knots[axis] = t[1:-1]
                    degrees[axis] = k - 1
            self._derivatives[order] = None if zero else _Evaluator(knots, degrees, c, self.box)
        return self._derivatives[order]

    def _evaluate(self, flat, shape, outside, order) -> np.ndarray:
        ev = self._derivative(order)
        if ev is None:
            return np.zeros(shape)
        vals = ev(flat)
        for axis, o in enumerate(order):
            if o and outside[axis] is not None:
                vals[outside[axis]] = 0.0
        return vals.reshape(shape)

    def evaluate(self, *coords) -> np.ndarray:
        """Values at coordinate arrays ``x, y[, z]`` (broadcast together; clamped into the box)."""
        flat, shape, outside = self._coords(coords)
        return self._evaluate(flat, shape, outside, (0,) * self.dim)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Values at points shaped ``(..., d)`` (clamped into the box)."""
        points = np.asarray(points, dtype=float)
        return self.evaluate(*(points[..., a] for a in range(self.dim)))

    def derivative(self, points: np.ndarray, order) -> np.ndarray:
        """The partial derivative ``order`` (one integer per axis) at points shaped ``(..., d)``."""
        points = np.asarray(points, dtype=float)
        flat, shape, outside = self._coords([points[..., a] for a in range(self.dim)])
        return self._evaluate(flat, shape, outside, tuple(int(o) for o in order))

    def gradient(self, points: np.ndarray) -> np.ndarray:
        """The exact gradient at points shaped ``(..., d)``, shaped ``(..., d)``."""
        points = np.asarray(points, dtype=float)
        flat, shape, outside = self._coords([points[..., a] for a in range(self.dim)])
        out = np.empty(shape + (self.dim,))
        for a in range(self.dim):
            order = [0] * self.dim
            order[a] = 1
            out[..., a] = self._evaluate(flat, shape, outside, tuple(order))
        return out

    def hessian(self, points: np.ndarray) -> np.ndarray:
        """The exact Hessian at points shaped ``(..., d)``, shaped ``(..., d, d)``."""
        points = np.asarray(points, dtype=float)
        flat, shape, outside = self._coords([points[..., a] for a in range(self.dim)])
        out = np.empty(shape + (self.dim, self.dim))
        for a in range(self.dim):
            for b in range(a, self.dim):
                order = [0] * self.dim
                order[a] += 1
                order[b] += 1
                out[..., a, b] = self._evaluate(flat, shape, outside, tuple(order))
                out[..., b, a] = out[..., a, b]
        return out


# -- validation -----------------------------------------------------------------------------------------------


def _index(flat_index: int, shape) -> tuple[int, ...]:
    return tuple(int(i) for i in np.unravel_index(int(flat_index), shape))


def _count(n: int, what: str) -> str:
    return f"{n} {what}{'s' if n != 1 else ''}"


def _real_array(values, name: str) -> np.ndarray:
    """``values`` as a float array, or an :class:`InputError` for a non-numeric or masked one."""
    if isinstance(values, np.ma.MaskedArray) and np.ma.is_masked(values):
        count = int(np.ma.count_masked(values))
        raise InputError(f"{name} is a masked array with {_count(count, 'masked sample')}; a density needs every "
                         f"sample: fill them first (e.g. {name}.filled(...))")
    try:
        arr = np.asarray(values)
    except Exception as exc:  # ragged lists and other things NumPy refuses
        raise InputError(f"{name} must be an array of real numbers ({type(exc).__name__}: "
                         f"{' '.join(str(exc).split())[:120]})") from None
    if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise InputError(f"{name} must hold real numbers, got dtype {arr.dtype}")
    return arr.astype(float, copy=False)


def _check_finite(arr: np.ndarray, name: str, what: str = "sample") -> None:
    for test, label in ((np.isnan, "NaN"), (np.isinf, "infinite")):
        bad = test(arr)
        if bad.any():
            first = _index(np.argmax(bad), arr.shape)
            raise InputError(f"{name} has {_count(int(bad.sum()), label + ' ' + what)} (first at index {first}); "
                             f"replace them before building a density")


def _check_floor(floor) -> float | None:
    if floor is None:
        return None
    if isinstance(floor, bool) or not isinstance(floor, numbers.Real) or not (math.isfinite(floor) and floor > 0):
        raise InputError(f"floor must be a finite number > 0, got {floor!r}")
    return float(floor)


def _check_smooth(smooth, dim: int, name: str = "smooth") -> tuple[float, ...]:
    """A Gaussian sigma per axis (a number or one per axis), each finite and >= 0."""
    items = list(smooth) if isinstance(smooth, (list, tuple, np.ndarray)) and np.ndim(smooth) == 1 else [smooth]
    if len(items) not in (1, dim):
        raise InputError(f"{name} must be one number or one per axis ({dim}), got {smooth!r}")
    out = []
    for s in items:
        if isinstance(s, bool) or not isinstance(s, numbers.Real) or not (math.isfinite(s) and s >= 0):
            raise InputError(f"{name} must be a finite number >= 0 (a Gaussian sigma in sample cells), "
                             f"got {smooth!r}")
        out.append(float(s))
    return tuple(out) * (dim if len(out) == 1 else 1)


def _lattice_array(values, name: str = "values") -> np.ndarray:
    """Validated samples of a 2-D or 3-D lattice: real, finite, at least 2 per axis (positivity is not checked)."""
    arr = _real_array(values, name)
    if arr.ndim not in (2, 3):
        raise InputError(f"{name} must be a 2-D or 3-D array of samples, got {arr.ndim}-D with shape {arr.shape}")
    for axis, m in enumerate(arr.shape):
        if m < 2:
            raise InputError(f"{name} needs at least 2 samples along every axis, got {m} along axis {axis} "
                             f"(shape {arr.shape})")
    _check_finite(arr, name)
    return arr


def _check_smooth_width(sigma: tuple[float, ...], shape, name: str = "smooth") -> None:
    """Refuse a Gaussian wider than the lattice: beyond its longest axis the smoothed data are nearly constant,
    and SciPy's kernel of radius 4 sigma would be built (memory and time without bound)."""
    widest = max(shape) - 1
    for s in sigma:
        if s > widest:
            raise InputError(f"{name} = {s:g} sample cells is wider than the lattice ({widest} cells along its "
                             f"longest axis, shape {tuple(shape)}); smoothing beyond that leaves a nearly constant "
                             f"density: give at most {widest}")


def _check_range(arr: np.ndarray, name: str = "values") -> None:
    """Refuse positive samples whose magnitude or contrast the solve cannot represent (:data:`MAX_MAGNITUDE`,
    :data:`MAX_CONTRAST`), naming the extreme samples."""
    i_top, i_low = int(np.argmax(arr)), int(np.argmin(arr))
    top, low = float(arr.flat[i_top]), float(arr.flat[i_low])
    where_top, where_low = _index(i_top, arr.shape), _index(i_low, arr.shape)
    if top > MAX_MAGNITUDE or low < 1.0 / MAX_MAGNITUDE:
        raise InputError(f"{name} range over [{low:.3g}, {top:.3g}] (least at index {where_low}, largest at "
                         f"{where_top}); magnitudes outside [{1 / MAX_MAGNITUDE:.0e}, {MAX_MAGNITUDE:.0e}] are not "
                         f"supported: rescale the samples (a solve scales the density to mean one anyway)")
    if top > MAX_CONTRAST * low:
        raise InputError(f"{name} have a contrast of {top / low:.3g} (largest {top:.3g} at index {where_top}, least "
                         f"{low:.3g} at {where_low}); at most {MAX_CONTRAST:.0e} is supported: give a floor, e.g. "
                         f"floor={top * 1e-6:.3g} for a contrast of 1e6")


def smooth_lattice(values: np.ndarray, sigma) -> np.ndarray:
    """Gaussian smoothing of lattice samples, ``sigma`` in sample cells, even reflection about the faces' samples.

    ``mode="mirror"`` reflects about the boundary samples (``d c b | a b c d``),
    the even extension that the solver's Neumann condition uses: the
    smoothed data keep a zero normal derivative where the data had one.
    """
    from scipy.ndimage import gaussian_filter

    sigma = tuple(sigma) if np.ndim(sigma) else (float(sigma),) * values.ndim
    if not any(sigma):
        return values
    return gaussian_filter(values, sigma=sigma, mode="mirror")


def default_floor(values: np.ndarray, coefficients: np.ndarray) -> float:
    """The floor of :func:`from_array` without ``floor=``: ``max(min(c), (1 - UNDERSHOOT) * min(values))``.

    Where the interpolant's least coefficient is within :data:`UNDERSHOOT` of
    the least sample (resolved, smooth data) no coefficient is raised and the
    spline interpolates everywhere; where it undershoots more (jumps, spikes)
    the coefficients are raised to 95 % of the least sample.
    """
    return max(float(coefficients.min()), (1.0 - UNDERSHOOT) * float(values.min()))


def _positive_spline(values: np.ndarray, box, floor: float | None) -> tuple[TensorSpline, float, int, float]:
    """The interpolant of ``values`` with its B-spline coefficients raised to ``floor`` (default
    :func:`default_floor`).

    Returns the spline, the floor, the number of raised coefficients and the largest raise.
    """
    spline = TensorSpline.interpolate(values, box)
    c = spline.coefficients
    if floor is None:
        floor = default_floor(values, c)
    low = c < floor
    raised = int(low.sum())
    most = float(np.max(floor - c[low])) if raised else 0.0
    if raised:
        spline = TensorSpline(spline.knots, spline.degrees, np.maximum(c, floor), spline.box)
    return spline, floor, raised, most


# -- public sources -------------------------------------------------------------------------------------------


def from_array(values, *, box=None, floor=None, smooth: float = 0.0, name: str | None = None) -> Density:
    r"""A density from samples at the vertices of a uniform lattice over a box.

    Parameters
    ----------
    values : array_like, shape ``(m_1, m_2[, m_3])``
        ``values[i, j(, k)]`` is the density at the lattice vertex
        :math:`(a_1 + i\,h_1, a_2 + j\,h_2, \dots)`,
        :math:`h_k = (b_k - a_k)/(m_k - 1)`; any :math:`m_k \ge 2`,
        independent of a solve's ``n``.  2-D or 3-D.
    box : sequence of (low, high), optional
        The box the lattice spans (default: the unit square or cube).
    floor : float, optional
        The least value of the density, > 0.  Samples may then be anything
        finite: those below the floor are clipped to it before smoothing and
        interpolation.  Default
        (:func:`default_floor`): every sample must be > 0, and the floor is
        the least B-spline coefficient of the interpolant when that is within
        :data:`UNDERSHOOT` (5 %) of the least sample (then nothing is
        raised), else 95 % of the least sample.
    smooth : float or sequence of float
        Gaussian :math:`\sigma` in sample cells, per axis or one for all
        (``scipy.ndimage.gaussian_filter``, ``mode="mirror"``); 0 (default)
        leaves the samples as they are.
    name : str, optional
        Label of the density.

    Returns
    -------
    Density
        Bound to ``box``, with its exact ``gradient`` and exact mass
        (``known_mass``): a solve runs no mass quadrature.

    Raises
    ------
    InputError
        One line naming the parameter and the problem: samples that are NaN,
        infinite, non-numeric, not 2-D or 3-D, fewer than 2 along an axis, or
        (without ``floor``) not positive, masked, of a magnitude outside
        [1e-200, 1e200] or a contrast (largest over least, after the floor)
        above :data:`MAX_CONTRAST` = 1e12; a floor that is not finite and
        positive; a negative or non-finite ``smooth``, or one wider than the
        lattice; a bad ``box``.

    Warns
    -----
    DataWarning
        Where ``floor`` is at or above every sample: the density is then the
        constant ``floor``.

    Notes
    -----
    The interpolant is the tensor product of not-a-knot B-splines of degree
    :math:`p_k = \min(3, m_k - 1)` on the sample lattice,
    :math:`s(x) = \sum_j c_j \prod_k B_{j_k}(x_k)`.  Coefficients with
    :math:`c_j < \text{floor}` are raised to the floor.  B-splines are
    non-negative and sum to one, so

    .. math:: s(x) \ge \min_j c_j \ge \text{floor} \quad\text{on the box.}

    Where no coefficient was raised :math:`s` interpolates the samples
    (fourth-order accurate for smooth data, :math:`C^2` for cubics); the
    default floor raises none for resolved smooth data, and otherwise keeps
    :math:`s \ge 0.95 \min v`.  The
    mass is :math:`\int s = \sum_j c_j \prod_k \int B_{j_k}` exactly, the
    gradient that of the spline.  Points outside the box are clamped onto it.
    """
    arr = _lattice_array(values)
    dim = arr.ndim
    floor = _check_floor(floor)
    sigma = _check_smooth(smooth, dim)
    box = as_box(box, dim)
    _check_smooth_width(sigma, arr.shape)
    if floor is None:
        bad = arr <= 0
        if bad.any():
            first = _index(np.argmax(bad), arr.shape)
            raise InputError(f"values has {_count(int(bad.sum()), 'sample')} <= 0 (first at index {first}: "
                             f"{float(arr[first])!r}); a density must be positive: give floor=... to clip them")
    else:
        if float(arr.max()) <= floor:
            warnings.warn(f"floor={floor:g} is at or above every sample (the largest is {float(arr.max()):.6g}): "
                          f"the density is the constant {floor:g} and the grid stays uniform; give a floor below "
                          f"the data", DataWarning, stacklevel=2)
        # clipped before smoothing and interpolation: a sample far below the floor would otherwise ring through
        # the spline into a spurious peak next to it (raising coefficients afterwards only bounds it from below)
        arr = np.maximum(arr, floor)
    _check_range(arr)
    arr = smooth_lattice(arr, sigma)
    spline, floor, raised, most = _positive_spline(arr, box, floor)
    if raised:
        log.debug("from_array: %d of %d B-spline coefficients raised to the floor %.6g (by at most %.3g)",
                  raised, spline.coefficients.size, floor, most)
    mass = spline.integral()
    if name is not None and not isinstance(name, str):
        raise InputError(f"name must be a string, got {name!r}")
    label = name or f"samples {'x'.join(str(m) for m in arr.shape)}"

    def function(*coords):
        # the convex-hull bound holds exactly; the maximum only removes rounding below the floor
        return np.maximum(spline.evaluate(*coords), floor)

    function.__name__ = label
    # the spline's values are NumPy gathers and ufuncs on arrays built at construction (pointwise: clamping
    # changes no point inside the box), safe on several threads
    density = Density(function, dim, name=label, known_mass=mass, box=box, gradient=spline.gradient,
                      thread_safe=True)
    density.spline = spline
    density.floor = floor
    density.raised_coefficients = raised
    return density


def _grey_levels(image) -> np.ndarray:
    """Grey levels in [0, 1] of a Pillow image, rows top to bottom (8- and 16-bit, grey, palette or colour)."""
    mode = image.mode
    if mode.startswith("I;16"):
        return np.asarray(image, dtype=float) / 65535.0
    if mode in ("I", "F"):
        arr = np.asarray(image, dtype=float)
        finite = np.isfinite(arr)  # NaN or infinite pixels stay so, for _read_image to name them
        top = float(np.max(np.abs(arr[finite]))) if finite.any() else 0.0
        # the full scale of the bit depth the values fit, as for 8- and 16-bit modes (the same levels give the same
        # density whatever the container); beyond it, or for floats above 1, the image's own maximum
        if mode == "I" and top <= 65535.0:
            top = 255.0 if top <= 255.0 else 65535.0  # 8- or 16-bit levels that Pillow opened as 32-bit integers
        elif mode == "F" and top <= 1.0:
            top = 1.0  # grey levels already in [0, 1]
        return arr / top if top > 0 else arr
    if mode in ("1", "L"):
        return np.asarray(image.convert("L"), dtype=float) / 255.0
    if mode == "LA":
        return np.asarray(image, dtype=float)[..., 0] / 255.0
    rgb = np.asarray(image.convert("RGB"), dtype=float) / 255.0
    return rgb @ np.array([0.299, 0.587, 0.114])  # ITU-R BT.601 luma, as Pillow's convert("L")


def _read_image(path: Path) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            frames = getattr(image, "n_frames", 1)
            if frames > 1:
                raise InputError(f"image file {str(path)!r} has {frames} frames; a density image has one "
                                 f"(save a 3-D volume as .npy or .npz)")
            image.load()
            grey = _grey_levels(image)
    except InputError:
        raise
    except (OSError, UnidentifiedImageError, ValueError, SyntaxError) as exc:
        raise InputError(f"image file {str(path)!r} could not be read ({type(exc).__name__}: "
                         f"{' '.join(str(exc).split())[:160]})") from None
    if grey.ndim != 2 or min(grey.shape) < 2:
        raise InputError(f"image file {str(path)!r} is {grey.shape} pixels; it needs at least 2 x 2")
    bad = ~np.isfinite(grey)
    if bad.any():
        row, col = _index(np.argmax(bad), grey.shape)
        raise InputError(f"image file {str(path)!r} has {_count(int(bad.sum()), 'non-finite pixel')} (NaN or "
                         f"infinite; the first at row {row}, column {col} from the top left)")
    # rows run top to bottom: the top-left pixel goes to (x_min, y_max)
    return np.ascontiguousarray(grey[::-1, :].T)


def image_smooth(shape, smooth) -> float:
    """The smoothing sigma in pixels of :func:`from_image`'s ``smooth`` (``None``: :data:`IMAGE_SMOOTH`)."""
    if smooth is None:
        return IMAGE_SMOOTH * max(shape)
    return smooth


def from_image(path, *, invert: bool = False, floor=IMAGE_FLOOR, smooth=None, box=None) -> Density:
    r"""A 2-D density from the grey levels of a PNG, JPEG or TIFF image: cells go to bright regions.

    Parameters
    ----------
    path : str or path-like
        The image (read by Pillow): grey, palette or colour (converted to
        luma, ITU-R BT.601), 8- or 16-bit; an alpha channel is ignored.
    invert : bool
        Use :math:`1 - g` instead of the grey level :math:`g`: cells go to
        dark regions.
    floor : float or None
        The least density, in grey levels scaled to [0, 1] (8-bit: /255,
        16-bit: /65535); default :data:`IMAGE_FLOOR` = 0.05, so black is
        20 times less dense than white.  ``None``: every pixel must be > 0.
    smooth : float or None
        Gaussian :math:`\sigma` in pixels; default (``None``)
        :data:`IMAGE_SMOOTH` = 1/64 of the longer side (4 pixels at 256, 16
        at 1024): the same picture gives the same density at any
        resolution.
    box : sequence of (low, high), optional
        Default: the unit square, whatever the image's aspect ratio.

    Returns
    -------
    Density
        :func:`from_array` of ``values[i, j] = g(pixel[H - 1 - j, i])``: the
        image as it looks, its top-left pixel at :math:`(x_{\min}, y_{\max})`,
        pixel centres at the lattice vertices.
    """
    if not isinstance(invert, (bool, np.bool_)):
        raise InputError(f"invert must be True or False, got {invert!r}")
    path = Path(path)
    grey = _read_image(path)
    if invert:
        grey = 1.0 - grey
    if floor is None:
        bad = grey[:, ::-1].T <= 0  # as the image is read: values[i, j] = pixel[H - 1 - j, i]
        if bad.any():
            row, col = _index(np.argmax(bad), bad.shape)
            raise InputError(f"image file {str(path)!r} has {_count(int(bad.sum()), 'pixel')} of grey level 0"
                             f"{' after invert' if invert else ''} (the first at row {row}, column {col} from the "
                             f"top left) and floor=None: give a floor > 0")
    sigma = image_smooth(grey.shape, smooth)
    try:
        return from_array(grey, box=box, floor=floor, smooth=sigma, name=path.name)
    except InputError as exc:
        raise InputError(f"image file {str(path)!r}: {exc}") from None


def _check_points(points, values, box, name="points"):
    """Validated scattered samples: points ``(M, d)``, values ``(M,)`` and the box (default: bounding box)."""
    pts = _real_array(points, name)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise InputError(f"{name} must be shaped (M, 2) or (M, 3), got shape {pts.shape}")
    M, d = pts.shape
    vals = _real_array(values, "values")
    if vals.shape != (M,):
        raise InputError(f"values must be shaped ({M},), one per point, got shape {vals.shape}")
    for arr, label in ((pts, name), (vals, "values")):
        bad = ~np.isfinite(arr)
        if bad.any():
            rows = bad.any(axis=-1) if arr.ndim > 1 else bad
            first = int(np.argmax(rows))
            what = "row" if arr.ndim > 1 else "value"
            raise InputError(f"{label} has {_count(int(rows.sum()), 'non-finite ' + what)} (first at row {first})")
    if M < d + 1:
        raise InputError(f"{name} has {M} point{'s' if M != 1 else ''}; scattered data in {d}-D need at least {d + 1}")
    if box is None:
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        flat = np.flatnonzero(~(hi > lo))
        if flat.size:
            raise InputError(f"{name} all have the same coordinate {int(flat[0])} ({float(lo[flat[0]])!r}): "
                             f"they span no {d}-D box")
        box = tuple((float(a), float(b)) for a, b in zip(lo, hi))
    else:
        box = as_box(box, d)
        lower = np.array([a for a, _ in box])
        upper = np.array([b for _, b in box])
        slack = 1e-12 * (upper - lower)
        out = np.any((pts < lower - slack) | (pts > upper + slack), axis=1)
        if out.any():
            first = int(np.argmax(out))
            where = ", ".join(f"{float(c):.6g}" for c in pts[first])
            raise InputError(f"{name} has {_count(int(out.sum()), 'point')} outside the box {box} "
                             f"(first: row {first} at ({where}))")
    return pts, vals, box


def samples_resolution(M: int, box) -> tuple[int, ...]:
    """The default lattice of :func:`from_samples`: about half the mean point spacing, per axis.

    :math:`h = \\tfrac12(|\\Omega|/M)^{1/d}` and :math:`m_k = \\lceil L_k/h\\rceil + 1`, kept within
    17..1025 samples per axis in 2-D and 9..129 in 3-D.
    """
    d = len(box)
    lengths = np.array([b - a for a, b in box])
    h = 0.5 * (float(np.prod(lengths)) / M) ** (1.0 / d)
    lo, hi = (17, 1025) if d == 2 else (9, 129)
    return tuple(int(np.clip(math.ceil(L / h) + 1, lo, hi)) for L in lengths)


def _resolution(resolution, box) -> tuple[int, ...]:
    d = len(box)
    items = resolution if isinstance(resolution, (list, tuple, np.ndarray)) else [resolution]
    ok = len(items) in (1, d) and all(isinstance(r, numbers.Integral) and not isinstance(r, bool) and r >= 2
                                      for r in items)
    if not ok:
        raise InputError(f"resolution must be an integer >= 2 (samples per axis) or one per axis, got {resolution!r}")
    return tuple(int(r) for r in items) * (d if len(items) == 1 else 1)


def _check_lattice_memory(shape: tuple[int, ...], name: str = "resolution") -> None:
    """Refuse a resampling lattice that does not fit in memory (:func:`mkgrid.resources.memory_budget`): its
    coordinates, their stack and the interpolated values take about ``2d + 4`` floats per sample."""
    from .resources import format_bytes, memory_budget

    samples = math.prod(shape)
    need = samples * 8 * (2 * len(shape) + 4)
    budget, source = memory_budget()
    if budget is not None and need > budget:
        raise InputError(f"{name} {tuple(shape)} is a lattice of {samples:.3g} samples, which needs about "
                         f"{format_bytes(need)}; {format_bytes(budget)} {source}: reduce {name}")


def scattered_to_lattice(points, values, *, box=None, resolution=None) -> tuple[np.ndarray, tuple]:
    """Scattered samples resampled on a uniform lattice of ``box``: linear (Delaunay) inside the convex hull,
    the nearest sample's value outside it.

    Returns the lattice values and the box.  The values may have any sign.
    """
    from scipy.interpolate import LinearNDInterpolator, NearestNDInterpolator
    from scipy.spatial import QhullError

    pts, vals, box = _check_points(points, values, box)
    M, d = pts.shape
    shape = samples_resolution(M, box) if resolution is None else _resolution(resolution, box)
    _check_lattice_memory(shape)
    axes = [np.linspace(a, b, m) for (a, b), m in zip(box, shape)]
    lattice = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, d)
    try:
        linear = LinearNDInterpolator(pts, vals)
    except QhullError:
        raise InputError(f"points are degenerate: all {M} lie on one {'line' if d == 2 else 'plane'}, "
                         f"so they cover no {'area' if d == 2 else 'volume'} of the {d}-D box") from None
    out = linear(lattice)
    hole = np.isnan(out)
    if hole.any():
        out[hole] = NearestNDInterpolator(pts, vals)(lattice[hole])
    return out.reshape(shape), box


def from_samples(points, values, *, box=None, floor=None, smooth: float = 0.0, resolution=None) -> Density:
    r"""A density from values at scattered points (e.g. a finite-element solution at its nodes).

    Parameters
    ----------
    points : array_like, shape ``(M, d)``
        The sample points, ``d`` = 2 or 3, at least ``d + 1`` of them, not all
        on one line (plane).
    values : array_like, shape ``(M,)``
        The density at the points: > 0 unless ``floor`` is given.
    box : sequence of (low, high), optional
        Where the density is defined; default the points' bounding box.
        Every point must lie in it.
    floor, smooth
        As for :func:`from_array` (``smooth`` in lattice cells).
    resolution : int or sequence of int, optional
        Samples per axis of the intermediate lattice; default
        :func:`samples_resolution`: half the mean point spacing.

    Returns
    -------
    Density
        Defined and positive on the whole box.

    Notes
    -----
    The samples are interpolated linearly on their Delaunay triangulation
    (``scipy.interpolate.LinearNDInterpolator``) inside the convex hull and
    take the nearest sample's value outside it, on a uniform lattice; then
    :func:`from_array`.  Both steps keep positive data positive.
    """
    pts, vals, box = _check_points(points, values, box)
    if floor is None:
        bad = vals <= 0
        if bad.any():
            first = int(np.argmax(bad))
            raise InputError(f"values has {_count(int(bad.sum()), 'sample')} <= 0 (first at row {first}: "
                             f"{float(vals[first])!r}); a density must be positive: give floor=... to clip them")
    lattice, box = scattered_to_lattice(pts, vals, box=box, resolution=resolution)
    return from_array(lattice, box=box, floor=floor, smooth=smooth, name=f"{pts.shape[0]} scattered samples")


# -- files ----------------------------------------------------------------------------------------------------


def _suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in ARRAY_SUFFIXES + IMAGE_SUFFIXES:
        raise InputError(f"density file {str(path)!r}: unknown suffix {path.suffix!r} "
                         f"(use {', '.join(ARRAY_SUFFIXES + IMAGE_SUFFIXES)})")
    return suffix


def load_array_file(path, *, key: str | None = None) -> np.ndarray:
    """The array in a ``.npy`` or ``.npz`` file, or the grey levels of an image, as a float lattice.

    Parameters
    ----------
    path : str or path-like
        ``.npy``; ``.npz`` (its one array, or ``key``); ``.png``, ``.jpg``,
        ``.jpeg``, ``.tif``, ``.tiff`` (grey levels in [0, 1], oriented as
        :func:`from_image`: ``values[i, j] = pixel[H - 1 - j, i]``).
    key : str, optional
        The array's name in a ``.npz`` file holding several.

    Raises
    ------
    InputError
        One line naming the file: unknown suffix, unreadable file, an ``.npz``
        holding several arrays and no ``key`` (the message lists them), a
        missing ``key``, a ``key`` for a file that is not ``.npz``.
    """
    path = Path(path)
    suffix = _suffix(path)
    if key is not None and suffix != ".npz":
        raise InputError(f"density file {str(path)!r}: key={key!r} applies to .npz files only")
    if suffix in IMAGE_SUFFIXES:
        return _read_image(path)
    try:
        if suffix == ".npy":
            return np.load(path, allow_pickle=False)
        with np.load(path, allow_pickle=False) as archive:
            names = list(archive.files)
            if key is None:
                if len(names) != 1:
                    held = ", ".join(names) if names else "nothing"
                    raise InputError(f"density file {str(path)!r} holds {len(names)} arrays ({held}); "
                                     f"choose one with key=NAME")
                key = names[0]
            elif key not in names:
                raise InputError(f"density file {str(path)!r} has no array {key!r} (it holds "
                                 f"{', '.join(names) if names else 'nothing'})")
            return archive[key]
    except InputError:
        raise
    except Exception as exc:  # OSError, a corrupt file (ValueError, zipfile.BadZipFile, EOFError), pickles
        raise InputError(f"density file {str(path)!r} could not be read ({type(exc).__name__}: "
                         f"{' '.join(str(exc).split())[:160]})") from None


def load_density_file(path, *, key: str | None = None, floor=None, smooth=None, box=None) -> Density:
    """A density from a file: :func:`from_array` of a ``.npy``/``.npz`` array (2-D or 3-D), :func:`from_image`
    of an image.

    ``floor`` and ``smooth`` default (``None``) to those of :func:`from_array`
    (the least sample, no smoothing) for arrays and to :data:`IMAGE_FLOOR` and
    :data:`IMAGE_SMOOTH` for images.  Errors are one-line :class:`InputError`
    messages naming the file.
    """
    path = Path(path)
    suffix = _suffix(path)
    if suffix in IMAGE_SUFFIXES:
        if key is not None:
            raise InputError(f"density file {str(path)!r}: key={key!r} applies to .npz files only")
        return from_image(path, floor=IMAGE_FLOOR if floor is None else floor, smooth=smooth, box=box)
    values = load_array_file(path, key=key)
    try:
        return from_array(values, box=box, floor=floor, smooth=0.0 if smooth is None else smooth,
                          name=path.name if key is None else f"{path.name}[{key}]")
    except InputError as exc:
        raise InputError(f"density file {str(path)!r}: {exc}") from None
