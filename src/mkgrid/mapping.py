r"""The grid as a map of the box onto itself: :class:`GridMap`.

A solved grid gives the new vertices :math:`x'_i = \nabla u(x_i)` only at the
vertices :math:`x_i`.  :class:`GridMap` extends them to every point of the box
by tensor-product piecewise-cubic interpolation of the displacement
:math:`x' - x`, with its exact Jacobian and its inverse.

Design (see ``docs/map.md``)
----------------------------
* ``"spline"``: each component of the displacement :math:`\delta = x' - x` is
  interpolated by the tensor product of 1-D interpolating cubic splines on the
  (uniform per axis) vertex coordinates, with the *not-a-knot* end condition on
  every axis: :math:`C^2` on the closed box, fourth-order accurate for smooth maps.
* ``"monotone"``: the tensor-product cubic Hermite interpolant whose nodal
  derivatives are the Fritsch-Butland (PCHIP) slopes of the vertex positions,
  axis after axis: :math:`C^1`, local, third order on monotone data, and each
  coordinate monotone along its own grid lines, so it does not overshoot where
  the cell size jumps.
* ``"auto"`` (default) takes the spline unless it overshoots (its slopes leave
  the Fritsch-Carlson box on some grid line) or folds on the sample below, and
  then the monotone interpolant.
* Faces stay on faces: on a face :math:`x_k = a_k` a tensor-product
  interpolant reduces to the (d-1)-D interpolant of the face data, and the
  normal displacement is zero there.  The rounding of this identity is removed
  (the normal coordinate of the image of a point on a face is set to the face),
  so corners are fixed exactly.
* The reflected ghost values of the Neumann condition (odd normal component,
  even tangential ones) were the other candidate for the spline: they force
  :math:`\partial_n^2 \delta_n = 0` on the faces, which optimal maps do not
  satisfy, and measured second order only on :func:`mkgrid.examples.exact_map`.
* At construction :math:`\det \nabla x'` is evaluated on a sample of every cell
  (2-D: a quarter of a cell apart, 3-D: half a cell, vertices included); if it is
  not positive everywhere on the sample a :class:`FoldedMapWarning` is issued
  and :attr:`GridMap.folded` is set.  Images are always clipped into the box.

The inverse solves :math:`x'(x) = y` by damped Newton iterations with the
exact Jacobian, from the interpolant (same method) of the inverse solved at
the vertex positions (large queries) or from the nearest moved vertex (small
queries and retries).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy.linalg import lu_factor, lu_solve

from .errors import ConvergenceWarning, FoldedMapWarning, InputError
from .grid import Grid

__all__ = ["GridMap", "FoldedMapWarning"]

#: points farther outside the box than this (relative to each side) are refused; nearer ones are clipped in
POINT_TOLERANCE = 1e-12
#: vertices farther outside the box, or boundary vertices farther off their faces, are refused
VERTEX_TOLERANCE = 1e-9
#: the inverse is accepted where :math:`\max_k |x'_k(x) - y_k| / L_k` is at most this
INVERSE_TOLERANCE = 1e-10

_STOP = 1e-13       # Newton stops where the relative residual is below this ...
_STEP = 1e-15       # ... and the next Newton step too (relative to the box)
_LAST_STEP = 1e-8   # or where the residual is accepted and the next step is below this: that step is the last
_MAXITER = 60       # Newton iterations (accepted or halved steps) per start
_MIN_DAMPING = 2.0**-20
_SAMPLES = 4_000_000  # at most this many points in the fold check
_CHUNK = {2: 32768, 3: 8192}  # points evaluated (and inverted) at once


# ---------------------------------------------------------------------------
# 1-D uniform cubic B-splines
# ---------------------------------------------------------------------------

def _weights(t: np.ndarray) -> np.ndarray:
    """Uniform cubic B-spline weights of coefficients ``i-1 .. i+2`` at ``t`` in cell ``i``, shaped ``(m, 4)``."""
    w = np.empty(t.shape + (4,))
    s = 1.0 - t
    t2 = t * t
    t3 = t2 * t
    w[:, 0] = s * s * s / 6.0
    w[:, 3] = t3 / 6.0
    w[:, 1] = 2.0 / 3.0 - t2 + 0.5 * t3
    w[:, 2] = 1.0 - w[:, 0] - w[:, 1] - w[:, 3]
    return w


def _dweights(t: np.ndarray, h: float) -> np.ndarray:
    """Derivatives of :func:`_weights` along the axis (``d/dx = (1/h) d/dt``)."""
    w = np.empty(t.shape + (4,))
    s = 1.0 - t
    t2 = t * t
    w[:, 0] = -0.5 / h * s * s
    w[:, 3] = 0.5 / h * t2
    w[:, 1] = (1.5 * t2 - 2.0 * t) / h
    w[:, 2] = -(w[:, 0] + w[:, 1] + w[:, 3])
    return w


def _hermite(t: np.ndarray) -> np.ndarray:
    """Cubic Hermite basis at ``t`` in a cell: value and (h-scaled) slope at its left, then at its right node."""
    w = np.empty(t.shape + (4,))
    t2 = t * t
    t3 = t2 * t
    w[:, 2] = 3 * t2 - 2 * t3
    w[:, 0] = 1.0 - w[:, 2]
    w[:, 1] = t3 - 2 * t2 + t
    w[:, 3] = t3 - t2
    return w


def _dhermite(t: np.ndarray, h: float) -> np.ndarray:
    """Derivatives of :func:`_hermite` along the axis."""
    w = np.empty(t.shape + (4,))
    t2 = t * t
    w[:, 2] = (6 * t - 6 * t2) / h
    w[:, 0] = -w[:, 2]
    w[:, 1] = (3 * t2 - 4 * t + 1) / h
    w[:, 3] = (3 * t2 - 2 * t) / h
    return w


def pchip_slopes(f: np.ndarray, axis: int, h: float) -> np.ndarray:
    """Monotone (Fritsch-Butland) slopes of vertex data along ``axis`` (uniform spacing ``h``).

    The harmonic mean of the two neighbouring secants where they have the same
    sign, else zero; at the ends the one-sided three-point slope, limited as in
    :class:`scipy.interpolate.PchipInterpolator`.
    """
    f = np.moveaxis(np.asarray(f, dtype=float), axis, 0)
    D = np.diff(f, axis=0) / h
    out = np.zeros_like(f)
    a, b = D[:-1], D[1:]
    same = a * b > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        out[1:-1] = np.where(same, 2 * a * b / (a + b), 0.0)
    for end, (d0, d1) in ((0, (D[0], D[1])), (-1, (D[-1], D[-2]))):
        e = 0.5 * (3 * d0 - d1)
        e = np.where(np.sign(e) != np.sign(d0), 0.0, e)
        e = np.where((np.sign(d0) != np.sign(d1)) & (np.abs(e) > 3 * np.abs(d0)), 3 * d0, e)
        out[end] = e
    return np.moveaxis(out, 0, axis)


def monotone_data(grid: Grid, vertices: np.ndarray) -> np.ndarray:
    """Node data of the monotone tensor-product cubic Hermite interpolant of the displacement.

    Entry ``[2 i_1 + a_1, ..., 2 i_d + a_d, c]`` holds
    :math:`h^\\alpha \\partial^\\alpha (x'_c - x_c)` at vertex ``i``, with the
    derivatives :math:`\\partial^\\alpha` of the positions taken by
    :func:`pchip_slopes` axis after axis.
    """
    from itertools import product

    d, h = grid.dim, grid.spacing
    E = np.empty(tuple(2 * s for s in grid.shape) + (d,))
    for alpha in product((0, 1), repeat=d):
        D = vertices
        for k in range(d):
            if alpha[k]:
                D = pchip_slopes(D, k, h[k]) * h[k]
        if sum(alpha) == 0:
            D = D - grid.points
        elif sum(alpha) == 1:
            c = alpha.index(1)
            D = D.copy()
            D[..., c] -= h[c]
        E[tuple(slice(a, None, 2) for a in alpha)] = D
    return E


class _Scheme:
    """A tensor-product piecewise cubic: node data with 4 entries per cell and axis, and its 1-D basis."""

    def __init__(self, name: str, data: np.ndarray, stride: int, weights, dweights):
        d = data.ndim - 1
        self.name, self.data, self.stride, self.weights, self.dweights = name, data, stride, weights, dweights
        window = sliding_window_view(data, (4,) * d, axis=tuple(range(d)))
        self.window = window[(slice(None, None, stride),) * d] if stride > 1 else window


def _interpolation_matrix(N: int) -> np.ndarray:
    """The not-a-knot interpolation system on ``N`` cells (a banded matrix, stored dense).

    Unknowns are the B-spline coefficients :math:`c_{-1}, \\dots, c_{N+1}`; rows
    are the left end condition, interpolation at the ``N + 1`` vertices, and the
    right end condition.
    """
    n = N + 3
    A = np.zeros((n, n))
    for j in range(N + 1):
        A[j + 1, j:j + 3] = (1 / 6, 4 / 6, 1 / 6)
    if N >= 3:
        # not-a-knot: the third derivative is continuous at x_1 and x_{N-1} (a fourth difference vanishes)
        A[0, 0:5] = (1, -4, 6, -4, 1)
        A[n - 1, n - 5:n] = (1, -4, 6, -4, 1)
    else:
        # two cells: zero third derivative on both, i.e. the parabola through the three vertices
        A[0, 0:4] = (-1, 3, -3, 1)
        A[n - 1, n - 4:n] = (-1, 3, -3, 1)
    return A


def spline_coefficients(values: np.ndarray, ndim: int) -> np.ndarray:
    """B-spline coefficients of the not-a-knot tensor-product cubic interpolant of vertex ``values``.

    ``values`` has ``ndim`` vertex axes first (``N_k + 1`` points each) and any
    trailing axes; the result has ``N_k + 3`` coefficients along each vertex axis.
    """
    C = np.asarray(values, dtype=float)
    for k in range(ndim):
        N = C.shape[k] - 1
        X = np.moveaxis(C, k, 0)
        rhs = np.zeros((N + 3,) + X.shape[1:])
        rhs[1:-1] = X
        # dense LU: LAPACK's banded solver is far slower here with many right-hand sides
        sol = lu_solve(lu_factor(_interpolation_matrix(N)), rhs.reshape(N + 3, -1)).reshape(rhs.shape)
        C = np.moveaxis(sol, 0, k)
    return np.ascontiguousarray(C)


def _contract(G: np.ndarray, w: list, dw: list | None):
    """Contract the gathered blocks ``G`` (``(m, p, ..., p, c)``, C-contiguous) with per-axis weights ``(m, p)``.

    Returns ``{None: value, k: derivative along axis k}``, each shaped ``(m, c)``
    (derivatives only when ``dw`` is given).  Contracting the leading axis first
    keeps einsum's inner loop on contiguous memory.
    """
    parts = [(None, G)]
    for k in range(len(w)):
        new = []
        for dk, A in parts:
            new.append((dk, np.einsum("ma...,ma->m...", A, w[k])))
            if dw is not None and dk is None:
                new.append((k, np.einsum("ma...,ma->m...", A, dw[k])))
        parts = new
    return dict(parts)


def _small_solve(J: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Solve ``J s = F`` for stacks of 2x2 or 3x3 matrices by Cramer's rule (non-finite steps become ``F``)."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if J.shape[-1] == 2:
            a, b, c, e = J[:, 0, 0], J[:, 0, 1], J[:, 1, 0], J[:, 1, 1]
            det = a * e - b * c
            s = np.stack([e * F[:, 0] - b * F[:, 1], a * F[:, 1] - c * F[:, 0]], axis=-1) / det[:, None]
        else:
            adj = np.empty_like(J)
            for i in range(3):
                for j in range(3):
                    r = [q for q in range(3) if q != j]
                    c = [q for q in range(3) if q != i]
                    minor = J[:, r[0], c[0]] * J[:, r[1], c[1]] - J[:, r[0], c[1]] * J[:, r[1], c[0]]
                    adj[:, i, j] = minor if (i + j) % 2 == 0 else -minor
            det = np.einsum("mj,mj->m", J[:, 0, :], adj[:, :, 0])
            s = np.einsum("mij,mj->mi", adj, F) / det[:, None]
    bad = ~np.all(np.isfinite(s), axis=-1)
    s[bad] = F[bad]
    return s


def _first(mask: np.ndarray) -> tuple[int, ...]:
    return tuple(int(i) for i in np.unravel_index(int(np.flatnonzero(mask.ravel())[0]), mask.shape))


def _fmt(p) -> str:
    return "(" + ", ".join(f"{float(v):.6g}" for v in p) + ")"


class GridMap:
    r"""The grid's map :math:`x \mapsto x'` of the box onto itself, interpolated between the vertices.

    Parameters
    ----------
    grid : Grid
        The computational grid.
    vertices : ndarray
        The new vertex positions, shaped ``grid.shape + (d,)`` (``indexing="ij"``),
        in physical coordinates, inside the box, with every boundary vertex on its
        face(s) (corners fixed).  Deviations up to ``VERTEX_TOLERANCE`` times the
        side length (rounding) are snapped onto the box.
    method : {"auto", "spline", "monotone"}, optional
        The interpolant (see Notes); ``"auto"`` (default) is the spline unless it
        overshoots or folds, then the monotone one.
    check : bool, optional
        Sample :math:`\det\nabla x'` on every cell and warn if the interpolant
        folds (default).  ``False`` skips the check and the choice of ``"auto"``
        (which is then the spline; :attr:`min_jacobian` is ``None``).

    Attributes
    ----------
    grid : Grid
    vertices : ndarray
        The (snapped, read-only) vertices.
    method : str
        The interpolant in use, ``"spline"`` or ``"monotone"``.
    min_jacobian : float or None
        The least :math:`\det\nabla x'` found on the fold-check sample.
    folded : bool
        Whether that least determinant is not positive.

    Raises
    ------
    InputError
        ``vertices`` of the wrong shape, not finite, outside the box or with a
        boundary vertex off its face.

    Warns
    -----
    FoldedMapWarning
        The interpolant is not one-to-one on the sample (the grid is too
        distorted for its resolution).

    Notes
    -----
    With :math:`\delta_i = x'_i - x_i` at the vertices, cell widths
    :math:`h_k = L_k / N_k` and :math:`s_k = (x_k - a_k)/h_k`, the spline is

    .. math::

        x'(x) = x + \sum_{j} c_j \prod_{k=1}^{d} B(s_k - j_k),

    with :math:`B` the uniform cubic B-spline and the coefficients
    :math:`c_j` (:math:`j_k = -1, \dots, N_k + 1`) fixed per axis by
    interpolation at the vertices and the not-a-knot conditions (continuous third
    derivative at :math:`x_{k,1}` and :math:`x_{k,N_k-1}`): :math:`C^2`, exact for
    tensor cubics, error :math:`O(h^4)` for smooth maps.  The monotone interpolant
    is, on the cell with lower corner :math:`i` and local coordinates :math:`t`,

    .. math::

        x'(x) = x + \sum_{e \in \{0,1\}^d} \sum_{\alpha \in \{0,1\}^d}
        h^\alpha \partial^\alpha \delta(x_{i+e}) \prod_k H_{e_k \alpha_k}(t_k),

    with the cubic Hermite basis :math:`H_{00} = 1 - 3t^2 + 2t^3`,
    :math:`H_{01} = t - 2t^2 + t^3`, :math:`H_{10} = 3t^2 - 2t^3`,
    :math:`H_{11} = t^3 - t^2` and the derivatives :math:`\partial^\alpha` of the
    positions taken by :func:`pchip_slopes` along each axis of :math:`\alpha` in turn:
    :math:`C^1`, error :math:`O(h^3)` on monotone data, :math:`O(h^2)` near extrema.
    On a face :math:`x_k = a_k` both reduce to the interpolant of the face data,
    whose normal displacement is zero, so faces map into themselves.

    If :math:`\det\nabla x' > 0` on the closed box, faces mapping into their own
    planes make :math:`x'` a diffeomorphism of the box onto itself (the
    determinant cannot vanish on a face, so each edge and face is mapped onto
    itself monotonically, and the degree of :math:`x'` is one inside the box and
    zero outside).  The construction checks the determinant on a sample only:
    a fold narrower than the sample spacing can be missed.
    """

    def __init__(self, grid: Grid, vertices, *, method: str = "auto", check: bool = True):
        if not isinstance(grid, Grid):
            raise InputError(f"grid must be a mkgrid.Grid, got {type(grid).__name__}")
        if method not in ("auto", "spline", "monotone"):
            raise InputError(f"method must be 'auto', 'spline' or 'monotone', got {method!r}")
        d = grid.dim
        try:
            V = np.array(vertices, dtype=float)
        except (TypeError, ValueError):
            raise InputError(f"vertices must be a numeric array shaped {grid.shape + (d,)}") from None
        if V.shape != grid.shape + (d,):
            raise InputError(f"vertices must be shaped grid.shape + (d,) = {grid.shape + (d,)}, got {V.shape}")
        bad = ~np.all(np.isfinite(V), axis=-1)
        if bad.any():
            i = _first(bad)
            raise InputError(f"vertices: {int(bad.sum())} are not finite; the first is vertex {i}, {_fmt(V[i])}")
        lo, hi, L = grid.lower, grid.upper, grid.lengths
        out = ~grid.contains(V, VERTEX_TOLERANCE)
        if out.any():
            i = _first(out)
            raise InputError(f"vertices: {int(out.sum())} are outside the box {grid.box} (a folded grid has no map); "
                             f"the first is vertex {i} at {_fmt(V[i])}")
        V = np.clip(V, lo, hi)
        P = grid.points
        for k in range(d):
            face = grid.boundary_normal_mask(k)
            off = face & (np.abs(V[..., k] - P[..., k]) > VERTEX_TOLERANCE * L[k])
            if off.any():
                i = _first(off)
                raise InputError(f"vertices: {int(off.sum())} boundary vertices are off their faces normal to axis "
                                 f"{k} (they may only slide along them); the first is vertex {i} at {_fmt(V[i])}")
            V[..., k] = np.where(face, P[..., k], V[..., k])
        V.setflags(write=False)
        self.grid = grid
        self.vertices = V
        delta = V - P
        self._identity = not delta.any()
        self._cells = np.array(grid.cells)
        self._table = None
        self._tree = None
        self.min_jacobian = None
        self.folded = False
        if method in ("auto", "spline"):
            self._scheme = _Scheme("spline", spline_coefficients(delta, d), 1, _weights, _dweights)
        else:
            self._scheme = self._monotone()
        if self._identity:
            self.min_jacobian = 1.0
        elif check:
            worst, bad, total, first = self._fold_check()
            if method == "auto" and (bad or self._overshoots()):
                spline = self._scheme, (worst, bad, total, first)
                self._scheme = self._monotone()
                worst, bad, total, first = self._fold_check()
                if bad > spline[1][1]:
                    self._scheme, (worst, bad, total, first) = spline
            self.min_jacobian = worst
            self.folded = bad > 0
            if self.folded:
                warnings.warn(f"the interpolated grid map folds: det of its Jacobian is <= 0 at {bad} of {total} "
                              f"sample points (least {worst:.3g}, the first at {_fmt(first)}, {self.method} "
                              f"interpolation); the grid is too distorted for its resolution (use a larger n): the "
                              f"map is not one-to-one there and its inverse may fail", FoldedMapWarning, stacklevel=2)

    def _overshoots(self) -> bool:
        """Whether the spline leaves the Fritsch-Carlson box on some grid line.

        Along every grid line of axis ``k``, the spline's slopes :math:`d_i` of
        :math:`x'_k` at the vertices are compared with the secants
        :math:`\\Delta_i` of the vertices: :math:`0 \\le d_i/\\Delta_i,\\ d_{i+1}/\\Delta_i \\le 3`
        (and :math:`\\Delta_i > 0`) makes each cubic piece monotone.  Outside, the
        spline rings between the vertices: a fold the sampled determinant can miss.
        """
        d, h, C = self.dim, self.grid.spacing, self._scheme.data
        for k in range(d):
            D = C[..., k]
            for j in range(d):
                A = np.moveaxis(D, j, 0)
                A = (A[2:] - A[:-2]) / (2 * h[j]) if j == k else (A[:-2] + 4 * A[1:-1] + A[2:]) / 6
                D = np.moveaxis(A, 0, j)
            D = np.moveaxis(D + 1.0, k, 0)
            S = np.diff(np.moveaxis(self.vertices[..., k], k, 0), axis=0) / h[k]
            if np.any(S <= 0):
                return True
            a, b = D[:-1] / S, D[1:] / S
            top = 3.0 * (1 + 1e-9)
            if np.any((a < 0) | (a > top) | (b < 0) | (b > top)):
                return True
        return False

    def _monotone(self) -> _Scheme:
        return _Scheme("monotone", monotone_data(self.grid, self.vertices), 2, _hermite, _dhermite)

    def __repr__(self):
        return f"GridMap({self.grid!r}, method={self.method!r})"

    @property
    def method(self) -> str:
        """The interpolation in use: ``"spline"`` or ``"monotone"``."""
        return self._scheme.name

    @property
    def dim(self) -> int:
        return self.grid.dim

    # -- input checks -------------------------------------------------------

    def _points(self, points, name: str) -> tuple[np.ndarray, tuple[int, ...]]:
        """Validate points shaped ``(..., d)``; return them flattened to ``(m, d)`` and clipped into the box."""
        d = self.dim
        if np.iscomplexobj(points):  # NumPy would drop the imaginary part with only a ComplexWarning
            raise InputError(f"{name} must be real, got complex values")
        try:
            p = np.asarray(points, dtype=float)
        except (TypeError, ValueError):
            raise InputError(f"{name} must be a numeric array shaped (..., {d})") from None
        if p.ndim == 0 or p.shape[-1] != d:
            raise InputError(f"{name} must be shaped (..., {d}) for this {d}-D map, got shape {p.shape}")
        lead = p.shape[:-1]
        bad = ~np.all(np.isfinite(p), axis=-1)
        if bad.any():
            i = _first(bad)
            raise InputError(f"{name}: {int(bad.sum())} are not finite; the first is {_fmt(p[i])} at index {i}")
        out = ~self.grid.contains(p, POINT_TOLERANCE)
        if out.any():
            i = _first(out)
            raise InputError(f"{name}: {int(out.sum())} of {out.size} are outside the box {self.grid.box}; "
                             f"the first is {_fmt(p[i])} at index {i}")
        return np.clip(p.reshape(-1, d), self.grid.lower, self.grid.upper), lead

    # -- evaluation ----------------------------------------------------------

    def _evaluate(self, p: np.ndarray, jac: bool):
        """Images (and Jacobians) of points ``p`` shaped ``(m, d)``, already in the box."""
        d, m = self.dim, p.shape[0]
        lo, hi, h = self.grid.lower, self.grid.upper, self.grid.spacing
        val = np.empty_like(p)
        J = np.empty((m, d, d)) if jac else None
        if self._identity:
            val[:] = p
            if jac:
                J[:] = np.eye(d)
            return val, J
        chunk, sc = _CHUNK[d], self._scheme
        for s in range(0, m, chunk):
            q = p[s:s + chunk]
            u = (q - lo) / h
            i = np.minimum(u.astype(np.intp), self._cells - 1)
            t = u - i
            G = np.moveaxis(sc.window[tuple(i.T)], 1, -1)
            w = [sc.weights(t[:, k]) for k in range(d)]
            dw = [sc.dweights(t[:, k], h[k]) for k in range(d)] if jac else None
            parts = _contract(G, w, dw)
            val[s:s + chunk] = q + parts[None]
            if jac:
                for k in range(d):
                    J[s:s + chunk, :, k] = parts[k]
        if jac:
            J += np.eye(d)
        for k in range(d):
            on = (p[:, k] == lo[k]) | (p[:, k] == hi[k])
            if on.any():
                val[on, k] = p[on, k]
                if jac:
                    row = J[on, k, :]
                    row[:, np.arange(d) != k] = 0.0
                    J[on, k, :] = row
        np.clip(val, lo, hi, out=val)
        return val, J

    def __call__(self, points) -> np.ndarray:
        r"""The image :math:`x'(x)` of points ``x`` shaped ``(..., d)`` in the box.

        Parameters
        ----------
        points : array_like
            Points shaped ``(..., d)``; within ``POINT_TOLERANCE`` times each side
            of the box (nearer ones are clipped in).

        Returns
        -------
        ndarray
            The images, shaped like ``points``, in the box; equal to the vertices
            at the vertices (to rounding), on the same face for points on a face.

        Raises
        ------
        InputError
            Wrong last dimension, non-finite points or points outside the box.

        Notes
        -----
        :math:`x'(x) = x + \sum_j c_j \prod_k B(s_k - j_k)` (see the class).
        """
        p, lead = self._points(points, "points")
        return self._evaluate(p, jac=False)[0].reshape(lead + (self.dim,))

    def jacobian(self, points) -> np.ndarray:
        r"""The exact derivative :math:`\partial x'_k / \partial x_l` of the interpolant, shaped ``(..., d, d)``.

        Notes
        -----
        :math:`\partial_l x'_k = \delta_{kl} + \sum_j c_{j,k}\, B'(s_l - j_l)/h_l \prod_{m \ne l} B(s_m - j_m)`.
        On a face normal to axis ``k`` the entries :math:`\partial_l x'_k`, ``l != k``,
        are exactly zero.
        """
        p, lead = self._points(points, "points")
        return self._evaluate(p, jac=True)[1].reshape(lead + (self.dim, self.dim))

    # -- fold check ----------------------------------------------------------

    def _sample(self, A: np.ndarray, k: int, cells: int, r: int, deriv: bool, end: bool) -> np.ndarray:
        """Evaluate node data ``A`` along axis ``k`` at ``r`` points per cell (of ``cells``), plus the end vertex."""
        sc = self._scheme
        st = sc.stride
        A = np.moveaxis(A, k, 0)
        out = np.empty((r * cells + end,) + A.shape[1:])
        for j in range(r + end):
            t = np.array([min(j / r, 1.0)])
            w = (sc.dweights(t, self.grid.spacing[k]) if deriv else sc.weights(t))[0]
            if j < r:
                o, first = out[j:r * cells:r], 0
            else:
                o, first = out[r * cells:], st * (cells - 1)
            n = o.shape[0]
            np.multiply(w[0], A[first:first + st * n:st], out=o)
            for a in range(1, 4):
                o += w[a] * A[first + a:first + a + st * n:st]
        return np.moveaxis(out, 0, k)

    def _fold_check(self):
        """Sample :math:`\\det\\nabla x'` on every cell: ``(least, how many <= 0, samples, first such point)``."""
        d, cells = self.dim, self.grid.cells
        st = self._scheme.stride
        r = 4 if d == 2 else 2
        while r > 1 and math.prod(r * c + 1 for c in cells) > _SAMPLES:
            r -= 1
        per_cell = r * math.prod(r * c + 1 for c in cells[1:])
        slab = max(1, (1 << 18) // per_cell)
        worst, bad, total, first = np.inf, 0, 0, None
        for c0 in range(0, cells[0], slab):
            n0 = min(slab, cells[0] - c0)
            end = c0 + n0 == cells[0]
            A = self._scheme.data[st * c0:st * (c0 + n0) + 4 - st]
            A0 = [self._sample(A, 0, n0, r, False, end), self._sample(A, 0, n0, r, True, end)]
            cols = []
            for l in range(d):
                B = A0[l == 0]
                for k in range(1, d):
                    B = self._sample(B, k, cells[k], r, k == l, True)
                cols.append(B)
            # J[c][l] = d x'_c / d x_l
            J = [[cols[l][..., c] + (c == l) for l in range(d)] for c in range(d)]
            if d == 2:
                det = J[0][0] * J[1][1] - J[0][1] * J[1][0]
            else:
                det = (J[0][0] * (J[1][1] * J[2][2] - J[1][2] * J[2][1])
                       - J[0][1] * (J[1][0] * J[2][2] - J[1][2] * J[2][0])
                       + J[0][2] * (J[1][0] * J[2][1] - J[1][1] * J[2][0]))
            total += det.size
            worst = min(worst, float(det.min()))
            nonpos = det <= 0
            if nonpos.any():
                bad += int(nonpos.sum())
                if first is None:
                    i = _first(nonpos)
                    first = self.grid.lower + self.grid.spacing * (np.array(i) + np.eye(d)[0] * c0 * r) / r
        return worst, bad, total, first

    # -- inverse ---------------------------------------------------------------

    def _residual(self, F: np.ndarray) -> np.ndarray:
        """:math:`\\max_k |F_k| / L_k` per point."""
        L = self.grid.lengths
        r = np.abs(F[:, 0]) / L[0]
        for k in range(1, self.dim):
            np.maximum(r, np.abs(F[:, k]) / L[k], out=r)
        return r

    def _newton(self, y: np.ndarray, x: np.ndarray, fixed: np.ndarray):
        """Damped Newton iterations for ``x'(x) = y`` from ``x``; returns ``(x, relative residual)``."""
        lo, hi = self.grid.lower, self.grid.upper
        m = y.shape[0]
        pinned = fixed.any()
        x = np.clip(x, lo, hi)
        if pinned:
            x = np.where(fixed, y, x)
        val, J = self._evaluate(x, jac=True)
        F = val - y
        res = self._residual(F)
        lam = np.ones(m)
        act = np.arange(m)
        for _ in range(_MAXITER):
            ix = slice(None) if act.size == m else act
            Ja, Fa = J[ix], F[ix]
            if pinned:
                # coordinates on a face: the equation becomes s_k = 0
                fa = fixed[ix]
                Ja, Fa = Ja.copy(), np.where(fa, 0.0, Fa)
                r_, c_ = np.nonzero(fa)
                Ja[r_, c_, :] = 0.0
                Ja[r_, c_, c_] = 1.0
            step = _small_solve(Ja, Fa)
            size = self._residual(step)
            # converged: at rounding level, or accepted and with a last (undamped) step so small that the
            # residual after it is O(|D^2 x'| |step|^2): take that step without evaluating again
            last = (size <= _LAST_STEP) & (res[ix] <= INVERSE_TOLERANCE) & (lam[ix] == 1.0)
            go = ((size > _STEP) | (res[ix] > _STOP)) & ~last
            if last.any():
                k = act[last]
                xl = np.clip(x[k] - step[last], lo, hi)
                x[k] = np.where(fixed[k], y[k], xl) if pinned else xl
            if not go.all():
                act, step = act[go], step[go]
                if pinned:
                    fa = fa[go]
                ix = act
            if act.size == 0:
                break
            step *= lam[ix, None]
            xn = np.clip(x[ix] - step, lo, hi)
            if pinned:
                xn = np.where(fa, y[ix], xn)
            vn, Jn = self._evaluate(xn, jac=True)
            Fn = vn - y[ix]
            rn = self._residual(Fn)
            good = rn <= res[ix]
            if good.all():
                x[ix], J[ix], F[ix], res[ix] = xn, Jn, Fn, rn
                lam[ix] = np.minimum(1.0, 2.0 * lam[ix])
            else:
                g = act[good]
                x[g], J[g], F[g], res[g] = xn[good], Jn[good], Fn[good], rn[good]
                lam[g] = np.minimum(1.0, 2.0 * lam[g])
                lam[act[~good]] *= 0.5
                act = act[lam[act] >= _MIN_DAMPING]
        return x, res

    def _nearest_vertices(self, y: np.ndarray, k: int) -> np.ndarray:
        """Reference positions of the ``k`` moved vertices nearest to each ``y``, shaped ``(m, k, d)``."""
        from scipy.spatial import cKDTree

        if self._tree is None:
            self._tree = cKDTree(self.vertices.reshape(-1, self.dim))
        k = min(k, self.grid.size)
        _, idx = self._tree.query(y, k=k)
        return self.grid.points.reshape(-1, self.dim)[np.asarray(idx).reshape(y.shape[0], k)]

    def _solve(self, y: np.ndarray, x0: np.ndarray | None, retries: int):
        """Newton from ``x0`` (or the nearest moved vertex), then from further moved vertices where it failed."""
        lo, hi = self.grid.lower, self.grid.upper
        fixed = (y == lo) | (y == hi)
        first = 0
        if x0 is None:
            x0, first = self._nearest_vertices(y, 1)[:, 0], 1
        x, res = self._newton(y, x0, fixed)
        todo = np.flatnonzero(res > INVERSE_TOLERANCE)
        if todo.size:
            cands = self._nearest_vertices(y[todo], retries)
            for c in range(first, cands.shape[1]):
                if todo.size == 0:
                    break
                xc, rc = self._newton(y[todo], cands[:, c], fixed[todo])
                better = rc < res[todo]
                x[todo[better]], res[todo[better]] = xc[better], rc[better]
                keep = res[todo] > INVERSE_TOLERANCE
                todo, cands = todo[keep], cands[keep]
        return x, res

    def _table_guess(self, y: np.ndarray) -> np.ndarray:
        """The interpolant (same method) of the inverse solved at the vertex positions (built on first use)."""
        if self._table is None:
            g = self.grid
            X, _ = self._solve(g.points.reshape(-1, g.dim), None, 2**g.dim + 1)
            self._table = GridMap(g, X.reshape(g.shape + (g.dim,)), method=self.method, check=False)
        return self._table._evaluate(y, jac=False)[0]

    def inverse(self, points, *, full_output: bool = False):
        r"""The preimage :math:`x` with :math:`x'(x) = y` of points ``y`` shaped ``(..., d)`` in the box.

        Parameters
        ----------
        points : array_like
            Points ``y`` shaped ``(..., d)`` in the box (within ``POINT_TOLERANCE``).
        full_output : bool, optional
            Also return the boolean mask of the points where Newton converged.

        Returns
        -------
        x : ndarray
            The preimages, shaped like ``points``, in the box; a point on a face
            has its preimage on that face, a corner is its own preimage.
        converged : ndarray of bool
            Only with ``full_output``: where :math:`\max_k |x'_k(x) - y_k|/L_k` is at
            most ``INVERSE_TOLERANCE`` (1e-10).

        Raises
        ------
        InputError
            Wrong last dimension, non-finite points or points outside the box.

        Warns
        -----
        ConvergenceWarning
            Some points did not reach ``INVERSE_TOLERANCE``; their entries are the
            best iterate found (flagged in ``converged``).

        Notes
        -----
        Newton's method on :math:`F(x) = x'(x) - y` with the exact Jacobian,
        :math:`x \leftarrow \Pi(x - \lambda\, \nabla x'(x)^{-1} F(x))`, with
        :math:`\Pi` the projection onto the box, coordinates of ``y`` lying on a face
        kept on it, and :math:`\lambda` halved while :math:`r = \max_k |F_k|/L_k`
        increases (doubled again, up to 1, after each accepted step).  A point is
        done when :math:`r \le` ``INVERSE_TOLERANCE`` and the next full step is below
        :math:`10^{-8}` of the box (that step is taken without a further evaluation:
        the residual after it is :math:`O(|D^2x'|\,|s|^2)`), or at rounding level
        (:math:`r \le 10^{-13}`, step :math:`\le 10^{-15}`).  The start is the
        interpolant (a :class:`GridMap`, same method) of the inverse solved once at the
        vertex positions, for queries larger than the grid, else the nearest moved vertex;
        points that fail are restarted from the next nearest moved vertices (up to
        :math:`2^d + 1`).
        """
        y, lead = self._points(points, "points")
        d = self.dim
        if self._identity:
            x, ok = y.copy(), np.ones(y.shape[0], dtype=bool)
        else:
            x, res = np.empty_like(y), np.empty(y.shape[0])
            table = y.shape[0] > self.grid.size
            chunk = _CHUNK[d]
            for s in range(0, y.shape[0], chunk):
                yc = y[s:s + chunk]
                x[s:s + chunk], res[s:s + chunk] = self._solve(yc, self._table_guess(yc) if table else None, 2**d + 1)
            ok = res <= INVERSE_TOLERANCE
            if not ok.all():
                i = int(np.flatnonzero(~ok)[0])
                warnings.warn(f"inverse map: Newton's method reached |map(x) - y| <= {INVERSE_TOLERANCE:g} (relative "
                              f"to the box) at all but {int((~ok).sum())} of {ok.size} points (the first y = "
                              f"{_fmt(y[i])}, residual {res[i]:.2g}); those entries are the best iterate",
                              ConvergenceWarning, stacklevel=2)
        x = x.reshape(lead + (d,))
        return (x, ok.reshape(lead)) if full_output else x

    inverse_map = inverse
