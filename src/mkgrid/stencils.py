r"""Monotone finite-difference stencils on the reflected vertex grid.

The potential is split as :math:`u = \tfrac12|x|^2 + v`.  The Neumann condition
(2.7), :math:`(\nabla u - x)\cdot n = 0`, is :math:`\partial_n v = 0`; it is
imposed by reflecting :math:`v` evenly across every face (ghost value
:math:`v_{-1} = v_1`, :math:`v_{N+1} = v_{N-1}` along each axis, applied to each
coordinate of a ghost index separately, so corners and edges are reflected
too).  Because the quadratic part is differentiated exactly by every stencil
used here, the discrete Hessian is :math:`H = I + D^2_h v`.

Reflection only adds coefficients of equal sign into mirrored columns, so a
stencil that is monotone in the interior stays monotone at faces, edges and
corners: the assembled matrix keeps non-positive off-diagonal entries and zero
row sums.

Every operator is available matrix-free (:func:`apply_operator`) and
assembled (:class:`StencilPattern`); tests check that the two agree.

Notes
-----
For a control matrix :math:`A = (\alpha_{kl})` the linear operator of the
policy (3.14)/(3.32) is

.. math::

    L_A U = -\sum_k \alpha_{kk} D_{kk} U
            - 2 \sum_{k<l} \alpha_{kl} D^{(\sigma_{kl})}_{kl} U ,

with the 7-point cross stencil (3.11)/(3.18) (:math:`\sigma = +1`, along
:math:`e_k + e_l`) where :math:`\alpha_{kl} \ge 0` and (3.13)/(3.19)
(:math:`\sigma=-1`, along :math:`e_k - e_l`) where :math:`\alpha_{kl} < 0`.
On cells of widths :math:`h_k` (one per axis) the differences are

.. math::

    D_{kk}U = \frac{U_{+e_k} - 2U + U_{-e_k}}{h_k^2},\qquad
    D^{(+)}_{kl}U = \frac{2U + U_{e_k+e_l} + U_{-e_k-e_l}
                   - \Sigma_k U - \Sigma_l U}{2h_kh_l},\qquad
    D^{(-)}_{kl}U = \frac{\Sigma_k U + \Sigma_l U - 2U
                   - U_{e_k-e_l} - U_{-e_k+e_l}}{2h_kh_l},

with :math:`\Sigma_k U = U_{+e_k} + U_{-e_k}` (the 7-point stencils
(3.11)/(3.13) with :math:`h^2 \to h_kh_l`; both are exact for quadratics),

and the coefficients of :math:`L_A` are

* centre: :math:`2\sum_k \alpha_{kk}/h_k^2 - 2\sum_{k<l}|\alpha_{kl}|/(h_kh_l)`,
* :math:`\pm e_k`: :math:`-\alpha_{kk}/h_k^2 + \sum_{l\ne k} |\alpha_{kl}|/(h_kh_l)`,
* :math:`\pm(e_k + e_l)`: :math:`-\max(\alpha_{kl}, 0)/(h_kh_l)`,
* :math:`\pm(e_k - e_l)`: :math:`-\max(-\alpha_{kl}, 0)/(h_kh_l)`.

They are monotone exactly when
:math:`\alpha_{kk}/h_k \ge \sum_{l \ne k}|\alpha_{kl}|/h_l` for every
:math:`k`, i.e. when the scaled control :math:`S^{-1}AS^{-1}`,
:math:`S = \mathrm{diag}(h_k/\bar h)`, is diagonally dominant (square
cells: conditions (3.10), (3.12) and (3.24)-(3.31), whose printed
coefficient lists contain sign typos; see ``docs/method.md``).  Any
reference :math:`\bar h` gives the same condition; mkgrid takes the
geometric mean.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache, cached_property, lru_cache

import numpy as np
import scipy.sparse as sp

from ._optional import available, require
from .grid import Grid, axis_scales

__all__ = [
    "offsets",
    "reflect_pad",
    "second_differences",
    "gradient",
    "hessian",
    "operator_coefficients",
    "apply_operator",
    "StencilPattern",
    "pattern",
    "monotone_violations",
    "as_spacing",
]


@cache
def offsets(dim: int) -> np.ndarray:
    """Stencil offsets: centre, ``+-e_k``, then per pair ``+-(e_k+e_l)``, ``+-(e_k-e_l)``.

    9 points in 2-D, 19 in 3-D.
    """
    eye = np.eye(dim, dtype=int)
    offs = [np.zeros(dim, dtype=int)]
    for k in range(dim):
        offs += [eye[k], -eye[k]]
    for k in range(dim):
        for l in range(k + 1, dim):
            offs += [eye[k] + eye[l], -(eye[k] + eye[l]), eye[k] - eye[l], -(eye[k] - eye[l])]
    out = np.array(offs)
    out.setflags(write=False)
    return out


def _axis_slot(k: int, sign: int) -> int:
    return 1 + 2 * k + (0 if sign > 0 else 1)


def _pair_slot(dim: int, p: int, which: int) -> int:
    """Slot of pair ``p``: which = 0: +(e_k+e_l), 1: -(e_k+e_l), 2: +(e_k-e_l), 3: -(e_k-e_l)."""
    return 1 + 2 * dim + 4 * p + which


def reflect_pad(v: np.ndarray) -> np.ndarray:
    """Pad a vertex field by one ghost layer, reflected evenly across each face."""
    # by hand: np.pad's generic machinery costs ~0.1 ms a call, more than the copy on small grids
    d = v.ndim
    out = np.empty(tuple(n + 2 for n in v.shape), dtype=v.dtype)
    out[(slice(1, -1),) * d] = v
    for k in range(d):
        inner = [slice(None)] * d
        for ghost, mirror in ((0, 2), (-1, -3)):
            dst, src = list(inner), list(inner)
            dst[k], src[k] = ghost, mirror
            out[tuple(dst)] = out[tuple(src)]
    return out


def _shifted(vp: np.ndarray, off) -> np.ndarray:
    """View of the padded field ``vp`` shifted by ``off`` (original shape)."""
    idx = tuple(slice(1 + o, vp.shape[k] - 1 + o) for k, o in enumerate(off))
    return vp[idx]


def as_spacing(h, dim: int) -> np.ndarray:
    """Per-axis spacing from a number (square cells) or a sequence (one width per axis)."""
    if isinstance(h, np.ndarray) and h.shape == (dim,) and h.dtype == float:
        return h
    return np.broadcast_to(np.asarray(h, dtype=float), (dim,))


def second_differences(v: np.ndarray, h):
    r"""Second differences of a vertex field with even reflection.

    ``h`` is the grid spacing: one number (square cells) or one per axis.

    Returns
    -------
    diag : ndarray, shape ``v.shape + (d,)``
        :math:`D_{kk} v`, (3.8)-(3.9), (3.15)-(3.17).
    cross_plus, cross_minus : ndarray, shape ``v.shape + (P,)``
        The cross differences (3.11)/(3.18), (3.20), (3.22) (along
        :math:`e_k+e_l`) and (3.13)/(3.19), (3.21), (3.23) (along
        :math:`e_k-e_l`) for the pairs ``k < l``.
    """
    d = v.ndim
    hs = as_spacing(h, d)
    vp = reflect_pad(v)
    eye = np.eye(d, dtype=int)
    c = v
    axis_sum = [_shifted(vp, eye[k]) + _shifted(vp, -eye[k]) for k in range(d)]
    diag = np.stack([(s - 2 * c) / hs[k] ** 2 for k, s in enumerate(axis_sum)], axis=-1)
    plus, minus = [], []
    for k in range(d):
        for l in range(k + 1, d):
            a = _shifted(vp, eye[k] + eye[l]) + _shifted(vp, -eye[k] - eye[l])
            b = _shifted(vp, eye[k] - eye[l]) + _shifted(vp, -eye[k] + eye[l])
            plus.append((2 * c + a - axis_sum[k] - axis_sum[l]) / (2 * hs[k] * hs[l]))
            minus.append((-2 * c - b + axis_sum[k] + axis_sum[l]) / (2 * hs[k] * hs[l]))
    return diag, np.stack(plus, axis=-1), np.stack(minus, axis=-1)


def hessian(diag: np.ndarray, cross: np.ndarray) -> np.ndarray:
    r"""Assemble :math:`H = I + D^2_h v` from diagonal and chosen cross differences."""
    d = diag.shape[-1]
    H = np.empty(diag.shape[:-1] + (d, d))
    p = 0
    for k in range(d):
        H[..., k, k] = 1.0 + diag[..., k]
        for l in range(k + 1, d):
            H[..., k, l] = H[..., l, k] = cross[..., p]
            p += 1
    return H


def gradient(v: np.ndarray, h) -> np.ndarray:
    """Central-difference gradient with even reflection (zero normal part on faces); ``h`` one or per axis."""
    d = v.ndim
    hs = as_spacing(h, d)
    vp = reflect_pad(v)
    eye = np.eye(d, dtype=int)
    return np.stack([(_shifted(vp, eye[k]) - _shifted(vp, -eye[k])) / (2 * hs[k]) for k in range(d)], axis=-1)


def operator_coefficients(controls: np.ndarray, h, drift: np.ndarray | None = None,
                          scheme: str = "upwind", central=None) -> np.ndarray:
    r"""Coefficients of :math:`L_A` (and an optional upwind drift) per stencil offset.

    Parameters
    ----------
    controls : ndarray, shape ``grid.shape + (d, d)``
        Symmetric control matrices :math:`A`.
    h : float or sequence of float
        Grid spacing: one number (square cells) or one width per axis.
    drift : ndarray, shape ``grid.shape + (d,)``, optional
        Coefficients :math:`c` of a first-order term :math:`c\cdot\nabla w`,
        discretised upwind (backward where :math:`c_k>0`, forward where
        :math:`c_k<0`) so that the M-matrix signs are kept.
    scheme : {"upwind", "hybrid", "central"}
        ``"hybrid"`` uses central differences for the drift wherever they keep
        the off-diagonal signs (cell Peclet condition), upwind elsewhere.
        Central differences are the exact derivative of the residual, whose
        :math:`\nabla_h u` is central, so Newton steps built with them converge
        faster; upwind alone is only :math:`O(h)`-accurate.  ``"central"``
        uses them everywhere: the exact Jacobian, no longer an M-matrix where
        the drift is strong (the Newton step's operator, preconditioned by the
        hybrid one).
    central : tuple ``(rows, C)``, optional
        Flat vertex indices (sorted) and symmetric matrices ``(len(rows), d, d)`` added there as
        :math:`C : \bar D^2_h`, with :math:`\bar D^2_h` the central second differences (each cross difference
        the mean of the two selected ones, :func:`~mkgrid.averaging.central_hessian`), whatever the signs of
        :math:`C`: the derivative of a residual through :math:`\bar H` (the Newton matrix's control
        correction, :meth:`~mkgrid.solvers.problem.Problem.newton_matrices`).  Added after the drift.

    Returns
    -------
    ndarray, shape ``grid.shape + (n_offsets,)``
        Coefficient of each offset of :func:`offsets` (a view of offset-major
        storage, so that each offset's coefficients are contiguous).
    """
    d = controls.shape[-1]
    P = d * (d - 1) // 2
    hs = as_spacing(h, d)
    storage = np.zeros((1 + 2 * d + 4 * P,) + controls.shape[:-2])
    coef = np.moveaxis(storage, 0, -1)
    # contiguous copies of the entries: the (..., d, d) layout is strided
    entry = {(k, l): np.ascontiguousarray(controls[..., k, l]) for k in range(d) for l in range(k, d)}
    # absum[k] = sum_l |alpha_kl| / (h_k h_l): what the axis neighbours give back to the cross stencils
    absum = [np.zeros(controls.shape[:-2]) for _ in range(d)]
    centre = np.zeros(controls.shape[:-2])
    p = 0
    for k in range(d):
        for l in range(k + 1, d):
            a = entry[k, l]
            inv = 1.0 / (hs[k] * hs[l])
            ap, am = np.maximum(a, 0.0) * inv, np.maximum(-a, 0.0) * inv
            storage[_pair_slot(d, p, 0)] = storage[_pair_slot(d, p, 1)] = -ap
            storage[_pair_slot(d, p, 2)] = storage[_pair_slot(d, p, 3)] = -am
            mag = ap + am
            absum[k] += mag
            absum[l] += mag
            centre -= 2 * mag
            p += 1
    for k in range(d):
        diag_k = entry[k, k] / hs[k] ** 2
        axis = absum[k] - diag_k
        storage[_axis_slot(k, +1)] = axis
        storage[_axis_slot(k, -1)] = axis
        centre += 2 * diag_k
    storage[0] = centre
    if drift is not None:
        if scheme not in ("upwind", "hybrid", "central"):
            raise ValueError(f"scheme must be 'upwind', 'hybrid' or 'central', got {scheme!r}")
        for k in range(d):
            c = np.ascontiguousarray(drift[..., k])
            plus, minus = storage[_axis_slot(k, +1)], storage[_axis_slot(k, -1)]
            half = np.abs(c) / (2 * hs[k])
            if scheme == "hybrid":
                centred = (plus + half <= 0) & (minus + half <= 0)
            elif scheme == "central":
                centred = np.ones(c.shape, dtype=bool)
            else:
                centred = np.zeros(c.shape, dtype=bool)
            storage[0] += np.where(centred, 0.0, 2 * half)
            plus += np.where(centred, c / (2 * hs[k]), np.minimum(c, 0.0) / hs[k])
            minus += np.where(centred, -c / (2 * hs[k]), -np.maximum(c, 0.0) / hs[k])
    if central is not None and len(central[0]):
        _add_central(storage.reshape(storage.shape[0], -1), central, hs)
    return coef


def _add_central(storage: np.ndarray, central, hs) -> None:
    r"""Add ``central = (rows, C)`` to the offset-major coefficients ``storage`` ``(n_offsets, n)`` as
    :math:`C : \bar D^2_h` (:func:`operator_coefficients`), in the order of the compiled assembly
    (:func:`mkgrid._assembly.operator_data`): the diagonal entries axis by axis, then the pairs."""
    rows, C = central
    d = C.shape[-1]
    for k in range(d):
        t = C[:, k, k] / hs[k] ** 2
        storage[0, rows] += 2.0 * t
        storage[_axis_slot(k, +1), rows] -= t
        storage[_axis_slot(k, -1), rows] -= t
    p = 0
    for k in range(d):
        for l in range(k + 1, d):
            # 2 C_kl times the mean of the two cross differences: the four corners, nothing on the axes
            q = 0.5 * C[:, k, l] * (1.0 / (hs[k] * hs[l]))
            for which, sign in ((0, -1.0), (1, -1.0), (2, 1.0), (3, 1.0)):
                storage[_pair_slot(d, p, which), rows] += sign * q
            p += 1


def apply_operator(controls: np.ndarray, v: np.ndarray, h, drift: np.ndarray | None = None,
                   scheme: str = "upwind") -> np.ndarray:
    """Matrix-free :math:`L_A v` (plus the drift term), reflected at faces."""
    coef = np.moveaxis(operator_coefficients(controls, h, drift, scheme), -1, 0)
    vp = reflect_pad(v)
    out = np.zeros_like(v, dtype=float)
    for j, off in enumerate(offsets(v.ndim)):
        out += coef[j] * _shifted(vp, off)
    return out


def monotone_violations(controls: np.ndarray, rtol: float = 1e-10, h=None) -> np.ndarray:
    r"""Vertices where the selected stencil is not monotone.

    A vertex violates (3.10)/(3.12) (2-D) or every one of (3.24)-(3.31) (3-D)
    exactly when :math:`\alpha_{kk}/h_k < \sum_{l\ne k}|\alpha_{kl}|/h_l` for some
    :math:`k` (the sign conditions hold by construction of the stencil choice);
    ``h`` (one width per axis) defaults to square cells.
    """
    if h is not None:
        s = axis_scales(as_spacing(h, controls.shape[-1]))
        if not np.allclose(s, 1.0, rtol=0, atol=1e-15):
            controls = controls / np.multiply.outer(s, s)
    diag = np.diagonal(controls, axis1=-2, axis2=-1)
    off = np.abs(controls).sum(axis=-1) - np.abs(diag)
    return np.any(diag < off - rtol, axis=-1)


@dataclass(frozen=True)
class StencilPattern:
    """Fixed CSR sparsity of the reflected stencil on one grid.

    The pattern (with reflected columns merged, columns sorted within each
    row) is built once per grid.  :meth:`operator` assembles :math:`L_A`
    directly into CSR values (compiled, where numba is installed);
    :meth:`assemble`, the reference, gathers each CSR entry's first
    contribution from per-offset coefficients and adds the few further ones
    that reflection folds into the same column (faces, edges, corners).

    ``indptr``, ``indices`` and ``diagonal`` (the position of each row's
    diagonal entry) are int32 on the compiled path wherever they fit, so that
    the matrices built on them share them; the maps of :meth:`assemble`
    (``gather``, ``extra_slot``, ``extra_src``, int64) are built there only
    when first used.
    """

    grid: Grid
    indptr: np.ndarray
    indices: np.ndarray
    diagonal: np.ndarray
    #: ``(gather, extra_slot, extra_src)`` when built with the structure (NumPy builder), else built on demand
    folds: tuple | None = field(default=None, repr=False)

    @property
    def nnz(self) -> int:
        return self.indices.size

    @cached_property
    def _maps(self) -> tuple:
        if self.folds is not None:
            return self.folds
        from ._assembly import fold_maps

        maps = fold_maps(self.grid.cells, offsets(self.grid.dim), self.indptr)
        for a in maps:
            a.setflags(write=False)
        return maps

    @property
    def gather(self) -> np.ndarray:
        """Offset-major flat index (``offset * n + vertex``) of each CSR entry's first contribution."""
        return self._maps[0]

    @property
    def extra_slot(self) -> np.ndarray:
        """CSR entry of each further contribution that reflection folds into an entry."""
        return self._maps[1]

    @property
    def extra_src(self) -> np.ndarray:
        """Offset-major flat index of each further contribution."""
        return self._maps[2]

    def assemble(self, coefficients: np.ndarray) -> sp.csr_matrix:
        """CSR matrix from per-offset coefficients shaped ``grid.shape + (n_offsets,)``."""
        w = np.moveaxis(coefficients, -1, 0).reshape(-1)
        data = w[self.gather]
        if self.extra_slot.size:
            np.add.at(data, self.extra_slot, w[self.extra_src])
        n = self.grid.size
        return sp.csr_matrix((data, self.indices, self.indptr), shape=(n, n))

    def operator(self, controls: np.ndarray, h, drift: np.ndarray | None = None, scheme: str = "upwind",
                 shift: float = 0.0, pin: int | None = None, kernels: str = "auto",
                 out: sp.csr_matrix | None = None, central=None) -> sp.csr_matrix:
        r"""Assembled :math:`L_A` (+ the drift term) + ``shift`` I, the diagonal of row ``pin`` doubled.

        Parameters as :func:`operator_coefficients` (``controls`` shaped
        ``grid.shape + (d, d)`` or ``(n, d, d)``, ``drift`` likewise); ``pin``
        is a flat row index or ``None``.  ``kernels="numba"`` (or ``"auto"``
        with numba installed) writes the CSR values in one compiled, parallel
        pass, with the same rounding as the ``"numpy"`` reference
        (:func:`operator_coefficients` + :meth:`assemble`, then the shift and
        the pin), tested to agree.  The compiled matrix shares ``indptr`` and
        ``indices`` with the pattern (read-only; no copy).  ``out``: a matrix
        this method returned on the compiled path, whose values are overwritten
        and which is returned (no allocation, no SciPy construction); ignored by
        the NumPy path.  ``central``: ``(rows, C)`` of :func:`operator_coefficients`, or ``None``.
        """
        if kernels not in ("auto", "numpy", "numba"):
            raise ValueError(f"kernels must be 'auto', 'numpy' or 'numba', got {kernels!r}")
        n, d = self.grid.size, self.grid.dim
        if kernels == "numpy" or (kernels == "auto" and not available("numba")):
            K = self.assemble(operator_coefficients(controls, h, drift, scheme, central))
            if shift:
                K.data[self.diagonal] += shift
            if pin is not None:
                K.data[self.diagonal[pin]] *= 2.0
            return K
        require("numba")
        from ._assembly import operator_data

        data = operator_data(self.grid.cells, offsets(d), self.indptr, self.diagonal,
                             controls.reshape(n, d, d), as_spacing(h, d),
                             None if drift is None else drift.reshape(n, d), scheme, shift, pin,
                             out=None if out is None else out.data, central=central)
        return self.csr(data) if out is None else out

    def csr(self, data: np.ndarray) -> sp.csr_matrix:
        """The CSR matrix of values ``data`` (one per entry) on this pattern, sharing its index arrays where
        their dtype is SciPy's choice (always on the compiled path), flagged sorted and duplicate-free."""
        n = self.grid.size
        K = sp.csr_matrix((data, self.indices, self.indptr), shape=(n, n), copy=False)
        K.has_canonical_format = True
        return K


@lru_cache(maxsize=8)
def pattern(grid: Grid, kernels: str = "auto") -> StencilPattern:
    """The (cached) :class:`StencilPattern` of ``grid``.

    ``kernels="numba"`` (or ``"auto"`` with numba installed) builds it in two
    compiled, parallel passes (int32 indices wherever they fit); ``"numpy"``
    is the vectorised reference (int64), tested to agree.
    """
    if kernels not in ("auto", "numpy", "numba"):
        raise ValueError(f"kernels must be 'auto', 'numpy' or 'numba', got {kernels!r}")
    return _build(grid, kernels)


def _build(grid, kernels: str) -> StencilPattern:
    """Uncached :func:`pattern`; ``grid`` needs only ``cells``, ``dim`` and ``size``."""
    if kernels == "numba" or (kernels == "auto" and available("numba")):
        require("numba")
        from ._assembly import structure

        arrays = structure(grid.cells, offsets(grid.dim))
        for a in arrays:
            a.setflags(write=False)
        return StencilPattern(grid, *arrays)
    indptr, indices, gather, extra_slot, extra_src, diagonal = _numpy_arrays(grid.cells)
    return StencilPattern(grid, indptr, indices, diagonal, folds=(gather, extra_slot, extra_src))


def _numpy_arrays(cells) -> tuple:
    """The NumPy builder: ``indptr, indices, gather, extra_slot, extra_src, diagonal`` (int64, read-only)."""
    d, cells = len(cells), tuple(int(c) for c in cells)
    offs = offsets(d)
    n_off = len(offs)
    shape = tuple(c + 1 for c in cells)
    nv = int(np.prod(shape))
    # reflected 1-D index of i + o for o in (-1, 0, 1) along each axis; column = sum of strided parts
    refl = []
    for N in cells:
        i = np.arange(N + 1)
        refl.append({o: np.abs(N - np.abs(N - (i + o))) for o in (-1, 0, 1)})
    strides = [int(np.prod([c + 1 for c in cells[k + 1:]])) for k in range(d)]
    cols = np.empty((n_off,) + shape, dtype=np.int64)
    for j, off in enumerate(offs):
        col = 0
        for k in range(d):
            bshape = [1] * d
            bshape[k] = cells[k] + 1
            col = col + (refl[k][int(off[k])] * strides[k]).reshape(bshape)
        cols[j] = col
    cols = cols.reshape(n_off, nv).T
    # interior rows share one column order (offsets sorted by linear index);
    # only rows touching the boundary, where reflection reorders, are sorted
    order = np.empty_like(cols)
    order[:] = np.argsort(offs @ np.array(strides), kind="stable")
    idx = np.indices(shape).reshape(d, -1)
    on_boundary = np.any((idx == 0) | (idx == np.array(cells)[:, None]), axis=0)
    order[on_boundary] = np.argsort(cols[on_boundary], axis=1, kind="stable")
    sc = np.take_along_axis(cols, order, axis=1)
    new = np.ones_like(sc, dtype=bool)
    new[:, 1:] = sc[:, 1:] != sc[:, :-1]
    pos = np.cumsum(new, axis=1, dtype=np.int32) - 1
    indptr = np.zeros(nv + 1, dtype=np.int64)
    np.cumsum(pos[:, -1] + 1, out=indptr[1:])
    indices = sc[new]
    # offset-major flat index of each sorted entry: offset * nv + vertex
    src = order * nv + np.arange(nv)[:, None]
    gather = src[new]
    extra = ~new
    extra_slot = (indptr[:-1, None] + pos)[extra] if extra.any() else np.zeros(0, dtype=np.int64)
    extra_src = src[extra]
    centre = np.argmax(order == 0, axis=1)
    diagonal = indptr[:-1] + pos[np.arange(nv), centre]
    for a in (indptr, indices, gather, extra_slot, extra_src, diagonal):
        a.setflags(write=False)
    return indptr, indices, gather, extra_slot, extra_src, diagonal
