r"""Compiled (numba) kernels of one evaluation of the discrete system, serial, for the Newton iteration.

:func:`differences` computes in one pass what :func:`mkgrid.stencils.gradient`
and :func:`mkgrid.stencils.second_differences` compute with NumPy (the tested
references) -- the moved vertices :math:`x + \nabla_h v`, :math:`D_{kk}v` and
the two cross differences of every pair, with even reflection across the
faces -- in the same arithmetic order, so the results are equal to the last
bit.  :func:`controls` is :func:`mkgrid.controls.optimal_controls` (in 2-D
the closed form of :func:`mkgrid._kernels.optimal_controls_2d`, in 3-D its
per-vertex :func:`mkgrid._kernels._vertex`) plus the source term
:math:`d(\det A\,f)^{1/d}`.  :func:`screen`, :func:`gauss_points`,
:func:`blend` and :func:`drift` are the dual-cell averaging of
:mod:`mkgrid.averaging` and its linearisation, :func:`monotone_sum` the
monotone control correction of :class:`mkgrid.solvers.problem.Problem`, each
against its NumPy code there (``tests/test_evaluate.py``).  Every kernel is
one call per evaluation: on small grids the cost of a Newton step is the
number of Python-level operations, not the arithmetic.

Why serial: on small grids the work of a call is tens of microseconds, and a
parallel region's start and barrier cost more than that; on a machine whose
cores are shared (here: 2 cores, other processes running) a parallel region
waits for a descheduled worker thread for up to a scheduler time slice --
measured, 32² solves took 160-220 ms instead of 35 ms with the parallel
controls kernel while another process kept one core busy, and one thread was
faster at every size up to 128².  So grids of fewer than :data:`SERIAL_BELOW`
vertices (up to 198² cells in 2-D, 33³ in 3-D) use the serial kernels, and
:func:`single_threaded` runs the other parallel kernels (assembly) of their
solves on one thread.

Imported only when numba is installed.
"""

from __future__ import annotations

from contextlib import contextmanager
from itertools import product

import numba
import numpy as np
from numba import njit, prange

from ._kernels import _vertex, _vertex_2d

#: the sha256 of each kernel module whose functions are compiled into this module's kernels (``_kernels.py``'s
#: per-vertex maxima, inlined).  numba keys a module's cache on that module's own source alone: without this line,
#: which changes with ``_kernels.py``, an edit there alone would keep loading the old compiled code here (found
#: 2026-12-13 with numba 0.68).  ``tests/test_compile.py`` checks that it follows the file.
COMPILED_FROM = {"_kernels": "628ede98d3f8179fed8a0c4cd34c480fb11cc4da3fc94b66f21533ed17fda382"}

__all__ = ["differences", "controls", "screen", "monotone_sum", "gauss_points", "inside", "blend", "drift",
           "monotone_rows", "single_threaded", "SERIAL_BELOW", "warm_up"]

#: grids with fewer vertices than this run the serial kernels (Problem.evaluate) and their solves on one thread
SERIAL_BELOW = 40_000

_JIT = {"cache": True, "nogil": True}


@njit(**_JIT)
def _reflect(i, n):
    if i < 0:
        return -i
    if i > n:
        return 2 * n - i
    return i


@njit(**_JIT)
def _differences_2d(v, x0, x1, h2, g2, c2, vertices, diag, cp, cm):
    n0, n1 = v.shape[0] - 1, v.shape[1] - 1
    finite = True
    for i in range(n0 + 1):
        im, ip = _reflect(i - 1, n0), _reflect(i + 1, n0)
        for j in range(n1 + 1):
            jm, jp = _reflect(j - 1, n1), _reflect(j + 1, n1)
            c = v[i, j]
            if not np.isfinite(c):
                finite = False
            s0 = v[ip, j] + v[im, j]
            s1 = v[i, jp] + v[i, jm]
            vertices[i, j, 0] = x0[i] + (v[ip, j] - v[im, j]) / g2[0]
            vertices[i, j, 1] = x1[j] + (v[i, jp] - v[i, jm]) / g2[1]
            diag[i, j, 0] = (s0 - 2 * c) / h2[0]
            diag[i, j, 1] = (s1 - 2 * c) / h2[1]
            a = v[ip, jp] + v[im, jm]
            b = v[ip, jm] + v[im, jp]
            cp[i, j, 0] = (2 * c + a - s0 - s1) / c2[0]
            cm[i, j, 0] = (-2 * c - b + s0 + s1) / c2[0]
    return finite


@njit(**_JIT)
def _differences_3d(v, x0, x1, x2, h2, g2, c2, vertices, diag, cp, cm):
    n0, n1, n2 = v.shape[0] - 1, v.shape[1] - 1, v.shape[2] - 1
    finite = True
    for i in range(n0 + 1):
        im, ip = _reflect(i - 1, n0), _reflect(i + 1, n0)
        for j in range(n1 + 1):
            jm, jp = _reflect(j - 1, n1), _reflect(j + 1, n1)
            for k in range(n2 + 1):
                km, kp = _reflect(k - 1, n2), _reflect(k + 1, n2)
                c = v[i, j, k]
                if not np.isfinite(c):
                    finite = False
                s0 = v[ip, j, k] + v[im, j, k]
                s1 = v[i, jp, k] + v[i, jm, k]
                s2 = v[i, j, kp] + v[i, j, km]
                vertices[i, j, k, 0] = x0[i] + (v[ip, j, k] - v[im, j, k]) / g2[0]
                vertices[i, j, k, 1] = x1[j] + (v[i, jp, k] - v[i, jm, k]) / g2[1]
                vertices[i, j, k, 2] = x2[k] + (v[i, j, kp] - v[i, j, km]) / g2[2]
                diag[i, j, k, 0] = (s0 - 2 * c) / h2[0]
                diag[i, j, k, 1] = (s1 - 2 * c) / h2[1]
                diag[i, j, k, 2] = (s2 - 2 * c) / h2[2]
                # pairs (0, 1), (0, 2), (1, 2)
                a = v[ip, jp, k] + v[im, jm, k]
                b = v[ip, jm, k] + v[im, jp, k]
                cp[i, j, k, 0] = (2 * c + a - s0 - s1) / c2[0]
                cm[i, j, k, 0] = (-2 * c - b + s0 + s1) / c2[0]
                a = v[ip, j, kp] + v[im, j, km]
                b = v[ip, j, km] + v[im, j, kp]
                cp[i, j, k, 1] = (2 * c + a - s0 - s2) / c2[1]
                cm[i, j, k, 1] = (-2 * c - b + s0 + s2) / c2[1]
                a = v[i, jp, kp] + v[i, jm, km]
                b = v[i, jp, km] + v[i, jm, kp]
                cp[i, j, k, 2] = (2 * c + a - s1 - s2) / c2[2]
                cm[i, j, k, 2] = (-2 * c - b + s1 + s2) / c2[2]
    return finite


def spacing_constants(h) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The denominators of the differences, computed as :mod:`mkgrid.stencils` computes them:
    ``h_k**2``, ``2 h_k`` and ``2 h_k h_l`` (pairs ``k < l``)."""
    hs = np.asarray(h, dtype=float)
    d = hs.size
    h2 = np.array([hs[k] ** 2 for k in range(d)])
    g2 = np.array([2 * hs[k] for k in range(d)])
    c2 = np.array([2 * hs[k] * hs[l] for k in range(d) for l in range(k + 1, d)])
    return h2, g2, c2


def differences(v: np.ndarray, coordinates, constants):
    """Moved vertices, ``diag``, ``cross_plus``, ``cross_minus`` of a potential ``v`` (C-contiguous floats),
    or ``None`` where ``v`` is not finite.

    ``coordinates`` are the grid's 1-D vertex coordinates, ``constants`` the
    result of :func:`spacing_constants` for its spacing.
    """
    d = v.ndim
    P = d * (d - 1) // 2
    vertices = np.empty(v.shape + (d,))
    diag = np.empty(v.shape + (d,))
    cp = np.empty(v.shape + (P,))
    cm = np.empty(v.shape + (P,))
    if d == 2:
        ok = _differences_2d(v, coordinates[0], coordinates[1], *constants, vertices, diag, cp, cm)
    else:
        ok = _differences_3d(v, coordinates[0], coordinates[1], coordinates[2], *constants, vertices, diag, cp, cm)
    return (vertices, diag, cp, cm) if ok else None


@njit(**_JIT, inline="always")
def _controls_2d_rows(diag, cp, cm, f, sign_tol, value, controls, hess, constrained, source, lo, hi, keep):
    # the closed form of _kernels.optimal_controls_2d, one vertex after the other, and the source term
    H = np.zeros((2, 2))
    for i in range(lo, hi):
        Hi = hess[i] if keep else H
        value[i], constrained[i] = _vertex_2d(diag[i, 0], diag[i, 1], cp[i, 0], cm[i, 0], f[i], sign_tol,
                                              controls[i], Hi)
        a11, a22, a12 = controls[i, 0, 0], controls[i, 1, 1], controls[i, 0, 1]
        det = (a11 * a22 - a12 * a12) * f[i]
        source[i] = 2 * np.sqrt(det if det > 0.0 else 0.0)


@njit(**_JIT, inline="always")
def _controls_3d_rows(diag, cp, cm, f, sign_tol, combos, faces, value, controls, hess, constrained, source, lo, hi,
                      keep):
    A = np.empty((3, 3))
    mus = np.empty(8)
    oks = np.empty(8, dtype=np.bool_)
    Hs = np.empty((3, 3))
    for i in range(lo, hi):
        controls[i, :, :] = 0.0
        Hi = hess[i] if keep else Hs
        Hi[:, :] = 0.0
        value[i], constrained[i] = _vertex(diag[i], cp[i], cm[i], f[i], sign_tol, combos, faces, A,
                                           controls[i], Hi, mus, oks)
        M = controls[i]
        det = (M[0, 0] * (M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1])
               - M[0, 1] * (M[1, 0] * M[2, 2] - M[1, 2] * M[2, 0])
               + M[0, 2] * (M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0])) * f[i]
        source[i] = 3 * (det if det > 0.0 else 0.0) ** (1.0 / 3.0)


@njit(**_JIT)
def _controls_2d(diag, cp, cm, f, sign_tol, value, controls, hess, constrained, source, keep):
    _controls_2d_rows(diag, cp, cm, f, sign_tol, value, controls, hess, constrained, source, 0, f.shape[0], keep)


@njit(**_JIT)
def _controls_3d(diag, cp, cm, f, sign_tol, combos, faces, value, controls, hess, constrained, source, keep):
    _controls_3d_rows(diag, cp, cm, f, sign_tol, combos, faces, value, controls, hess, constrained, source, 0,
                      f.shape[0], keep)


#: vertices per task of the parallel controls (the chunk of :func:`mkgrid._kernels.optimal_controls_3d`)
_CONTROLS_CHUNK = 4096


@njit(**_JIT, parallel=True)
def _controls_2d_par(diag, cp, cm, f, sign_tol, value, controls, hess, constrained, source, keep):
    n = f.shape[0]
    for blk in prange((n + _CONTROLS_CHUNK - 1) // _CONTROLS_CHUNK):
        _controls_2d_rows(diag, cp, cm, f, sign_tol, value, controls, hess, constrained, source,
                          blk * _CONTROLS_CHUNK, min(n, (blk + 1) * _CONTROLS_CHUNK), keep)


@njit(**_JIT, parallel=True)
def _controls_3d_par(diag, cp, cm, f, sign_tol, combos, faces, value, controls, hess, constrained, source, keep):
    n = f.shape[0]
    for blk in prange((n + _CONTROLS_CHUNK - 1) // _CONTROLS_CHUNK):
        _controls_3d_rows(diag, cp, cm, f, sign_tol, combos, faces, value, controls, hess, constrained, source,
                          blk * _CONTROLS_CHUNK, min(n, (blk + 1) * _CONTROLS_CHUNK), keep)


_COMBOS = np.array(list(product((1, -1), repeat=3)), dtype=np.int64)
_FACES = np.array([sg for sg in product((1, -1, 0), repeat=3) if 0 in sg], dtype=np.int64)


def controls(diag: np.ndarray, cp: np.ndarray, cm: np.ndarray, f: np.ndarray, sign_tol: float = 1e-12, *,
             hessian: bool = True, parallel: bool = False):
    """:func:`mkgrid.controls.optimal_controls` (a :class:`~mkgrid.controls.ControlField`), one vertex at a time.

    ``hessian=False`` leaves the field's ``hessian`` ``None`` (nothing in a solve reads it; in 3-D it would hold 72
    bytes per vertex, per evaluation); ``parallel`` splits the vertices over numba's threads in chunks (each vertex
    is independent: the same values as serial).
    """
    from .controls import ControlField

    shape = f.shape
    d = diag.shape[-1]
    n = f.size
    args = [np.ascontiguousarray(a.reshape(n, a.shape[-1])) for a in (diag, cp, cm)]
    args.append(np.ascontiguousarray(f.reshape(n), dtype=float))
    value, source = np.empty(n), np.empty(n)
    A = np.empty((n, d, d))
    H = np.empty((n, d, d)) if hessian else np.empty((1, d, d))
    constrained = np.empty(n, dtype=np.bool_)
    if d == 2:
        (_controls_2d_par if parallel else _controls_2d)(*args, float(sign_tol), value, A, H, constrained, source,
                                                         hessian)
    else:
        (_controls_3d_par if parallel else _controls_3d)(*args, float(sign_tol), _COMBOS, _FACES, value, A, H,
                                                         constrained, source, hessian)
    return ControlField(value.reshape(shape), A.reshape(shape + (d, d)), H.reshape(shape + (d, d)) if hessian else None,
                        source.reshape(shape), constrained.reshape(shape))


@njit(**_JIT)
def _screen(rho, second_weight, face_weight, delta0_in, delta0_face, steepness2, screen, delta0, mask):
    """``delta0`` and the screened mask of :meth:`mkgrid.averaging.DualCellAverage._screened` (3-D arrays: a
    2-D field is passed with a last axis of length 1)."""
    n0, n1, n2 = rho.shape[0] - 1, rho.shape[1] - 1, rho.shape[2] - 1
    dims = (n0, n1, n2)
    for i in range(n0 + 1):
        for j in range(n1 + 1):
            for k in range(n2 + 1):
                r = rho[i, j, k]
                second = 0.0
                normal = 0.0
                for ax in range(3):
                    n = dims[ax]
                    if n == 0:  # the padding axis of a 2-D field
                        continue
                    p = (i, j, k)[ax]
                    up = _reflect(p + 1, n)
                    dn = _reflect(p - 1, n)
                    if ax == 0:
                        ru, rd = rho[up, j, k], rho[dn, j, k]
                    elif ax == 1:
                        ru, rd = rho[i, up, k], rho[i, dn, k]
                    else:
                        ru, rd = rho[i, j, up], rho[i, j, dn]
                    s = abs(ru + rd - 2 * r) / second_weight
                    if s > second:
                        second = s
                    # on a face normal to ax: the inner neighbour is ru at p = 0 and rd at p = n
                    if p == 0:
                        s = abs(ru - r) / face_weight
                        if s > normal:
                            normal = s
                    if p == n:
                        s = abs(rd - r) / face_weight
                        if s > normal:
                            normal = s
                q = normal / r
                steep = q * q
                # an overflowing steepness (a density of 1e-200 beside 1e-4) is the steep limit, not NaN
                d0 = delta0_in - (delta0_in - delta0_face) * (steep / (steep + steepness2) if steep < 1e300 else 1.0)
                delta0[i, j, k] = d0
                mask[i, j, k] = max(second, normal) > screen * d0 * r


@njit(**_JIT)
def _grow(mask, out):
    """``out`` = ``mask`` or'ed with its axis neighbours (edge padding); returns the number set."""
    n0, n1, n2 = mask.shape[0] - 1, mask.shape[1] - 1, mask.shape[2] - 1
    count = 0
    for i in range(n0 + 1):
        for j in range(n1 + 1):
            for k in range(n2 + 1):
                m = (mask[i, j, k] or mask[max(i - 1, 0), j, k] or mask[min(i + 1, n0), j, k]
                     or mask[i, max(j - 1, 0), k] or mask[i, min(j + 1, n1), k]
                     or mask[i, j, max(k - 1, 0)] or mask[i, j, min(k + 1, n2)])
                out[i, j, k] = m
                count += m
    return count


def screen(rho: np.ndarray, delta0: float, face_delta0: float, steepness: float, fraction: float):
    """Flat indices of the screened vertices and their delta0: what
    :meth:`mkgrid.averaging.DualCellAverage._screened` computes with NumPy (the reference), by the same
    floating-point operations."""
    r = rho if rho.ndim == 3 else rho[..., None]
    r = np.ascontiguousarray(r, dtype=float)
    d0 = np.empty(r.shape)
    mask = np.empty(r.shape, dtype=np.bool_)
    _screen(r, 24.0, 4.0, float(delta0), float(face_delta0), float(steepness**2), float(fraction), d0, mask)
    if mask.any():
        grown = np.empty_like(mask)
        _grow(mask, grown)
        mask = grown
    flat = np.flatnonzero(mask)
    return flat, d0.reshape(-1)[flat]


@njit(**_JIT)
def _monotone_sum(A, where, c, scale2, scaled, rtol, out, dest):
    d = A.shape[-1]
    trial = np.empty((d, d))
    for r in range(where.size):
        row = where[r]
        for t in (1.0, 0.5, 0.25):
            ok = True
            for k in range(d):
                for l in range(d):
                    trial[k, l] = A[row, k, l] + t * c[r, k, l]
                if not trial[k, k] > 0:
                    ok = False
            if ok:
                for k in range(d):
                    diag = trial[k, k] / scale2[k, k] if scaled else trial[k, k]
                    off = 0.0
                    for l in range(d):
                        e = abs(trial[k, l] / scale2[k, l] if scaled else trial[k, l])
                        off = e if l == 0 else off + e
                    off -= abs(diag)
                    if diag < off - rtol:
                        ok = False
            if ok:
                for k in range(d):
                    for l in range(d):
                        out[dest[r], k, l] = trial[k, l]
                break


def monotone_sum(A: np.ndarray, where: np.ndarray, c: np.ndarray, scale2: np.ndarray, scaled: bool,
                 rtol: float = 1e-10) -> np.ndarray:
    """:meth:`mkgrid.solvers.problem.Problem._monotone_sum` (the NumPy reference) in one compiled pass:
    ``A + t C`` at the rows ``where`` with the largest ``t`` in (1, 1/2, 1/4) that keeps the stencil monotone
    (:func:`mkgrid.stencils.monotone_violations` of the controls scaled by ``scale2``, where ``scaled``) and the
    diagonal positive, else ``A``."""
    d = A.shape[-1]
    flat = np.ascontiguousarray(A.reshape(-1, d, d))
    out = flat.copy()
    where = np.ascontiguousarray(where, dtype=np.int64)
    _monotone_sum(flat, where, np.ascontiguousarray(c, dtype=float), np.ascontiguousarray(scale2, dtype=float),
                  bool(scaled), float(rtol), out, where)
    return out.reshape(A.shape)


def monotone_rows(A: np.ndarray, where: np.ndarray, c: np.ndarray, scale2: np.ndarray, scaled: bool,
                  rtol: float = 1e-10) -> np.ndarray:
    """:func:`monotone_sum` at the rows ``where`` only, shaped ``(len(where), d, d)``: ``monotone_sum(A, ...)``
    equals ``A`` with these rows put in.  Why: the rest of ``A`` is unchanged, and a whole copy would cost 72
    bytes per vertex in 3-D for the few rows that change."""
    d = A.shape[-1]
    flat = np.ascontiguousarray(A.reshape(-1, d, d))
    where = np.ascontiguousarray(where, dtype=np.int64)
    out = flat[where]
    _monotone_sum(flat, where, np.ascontiguousarray(c, dtype=float), np.ascontiguousarray(scale2, dtype=float),
                  bool(scaled), float(rtol), out, np.arange(where.size, dtype=np.int64))
    return out


@njit(**_JIT, inline="always")
def _unravel(shape, i, idx):
    """The grid index of flat vertex ``i`` into ``idx`` (``d`` entries, the last axis fastest): node ``l`` of Gauss
    point ``q`` (``product(range(2), repeat=d)`` order) is then ``table[l, idx[l], (q >> (d - 1 - l)) & 1]``, the
    per-axis node table ``(d, max cells + 1, 2)`` of :func:`mkgrid.averaging._node_tables`.  Why not a table per
    vertex: it would hold ``2**d * d`` floats per vertex (192 bytes in 3-D) for the few screened vertices that read
    it.  Why the index once per vertex: the integer divisions of unravelling it at each of the ``2**d * d`` nodes
    were most of a kernel's time (measured at 32^2, 160 screened vertices: :func:`_gauss_points` 93 -> 13 us)."""
    for k in range(shape.size - 1, -1, -1):
        idx[k] = i % shape[k]
        i //= shape[k]


@njit(**_JIT)
def _gauss_points(vertices, diag, cp, cm, rows, table, shape, h, lower, upper, points, hessians):
    """Writes the points and Hessians; returns whether every point lies in the closed box ``[lower, upper]`` (what
    :func:`inside` would say of them, for none True: the caller tests for none itself)."""
    d = vertices.shape[1]
    idx = np.empty(d, dtype=np.int64)
    inside = True
    for r in range(rows.size):
        i = rows[r]
        _unravel(shape, i, idx)
        # the central Hessian: I + the second differences with the mean of the two cross stencils
        p = 0
        for k in range(d):
            hessians[r, k, k] = 1.0 + diag[i, k]
            for l in range(k + 1, d):
                hessians[r, k, l] = hessians[r, l, k] = 0.5 * (cp[i, p] + cm[i, p])
                p += 1
        for q in range(2**d):
            for k in range(d):
                off = h[0] * hessians[r, k, 0] * table[0, idx[0], (q >> (d - 1)) & 1]
                for l in range(1, d):
                    off = off + h[l] * hessians[r, k, l] * table[l, idx[l], (q >> (d - 1 - l)) & 1]
                x = vertices[i, k] + off
                points[q, r, k] = x
                if not (x >= lower[k] and x <= upper[k]):  # NaN is outside
                    inside = False
    return inside


#: the box of :func:`gauss_points` without ``bounds``: every finite point is inside
_NO_BOX = (np.full(3, -np.inf), np.full(3, np.inf))


def gauss_points(vertices: np.ndarray, diag: np.ndarray, cp: np.ndarray, cm: np.ndarray, rows: np.ndarray,
                 table: np.ndarray, h, bounds=None):
    """The Gauss points of the dual cells of the vertices ``rows`` (flat indices), shaped ``(2**d, m, d)``, and
    their central Hessians ``(m, d, d)``: what :func:`mkgrid.averaging.central_hessian` and the offsets of
    :class:`mkgrid.averaging.DualCellAverage` compute with NumPy, by the same operations.

    ``vertices`` is shaped ``grid.shape + (d,)``; ``table`` holds per axis the two nodes of every index along it,
    ``(d, max cells + 1, 2)`` (:func:`mkgrid.averaging._node_tables`).  The third value: whether every point lies
    in the closed box ``bounds`` (its lower and upper corners, float arrays; default unbounded, so: whether every
    point is finite) and at least one point is there (:func:`inside` of the points), found while the points are
    written (no second pass, no call).
    """
    d = vertices.shape[-1]
    shape = np.array(vertices.shape[:-1], dtype=np.int64)
    flat = [np.ascontiguousarray(a.reshape(-1, a.shape[-1])) for a in (vertices, diag, cp, cm)]
    points = np.empty((2**d, rows.size, d))
    hessians = np.empty((rows.size, d, d))
    lower, upper = _NO_BOX if bounds is None else bounds
    inside = _gauss_points(*flat, np.ascontiguousarray(rows, dtype=np.int64), table, shape,
                           np.asarray(h, dtype=float), lower, upper, points, hessians)
    return points, hessians, bool(inside) and rows.size > 0


@njit(**_JIT)
def _inside(points, lower, upper):
    for i in range(points.shape[0]):
        for k in range(points.shape[1]):
            x = points[i, k]
            if not (x >= lower[k] and x <= upper[k]):  # NaN is outside
                return False
    return points.shape[0] > 0


def inside(points: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> bool:
    """Whether every point (C-contiguous floats shaped ``(..., d)``) lies in the closed box; False for none."""
    return bool(_inside(points.reshape(-1, points.shape[-1]), lower, upper))


@njit(**_JIT)
def _blend(rho, screened, values, shape, delta0_in, delta0_face, steepness2, steep_limit_at, point_limit_at, centre,
           mean, delta0, a_c, W):
    q = values.shape[0]
    d = shape.size
    half = q // 2
    spread = delta0_in - delta0_face
    idx = np.empty(d, dtype=np.int64)
    Dk = np.empty(d)
    averaged = 0
    for r in range(screened.size):
        s = values[0, r]
        for j in range(1, q):
            s = s + values[j, r]
        mu = s / q
        c = rho[screened[r]]
        if not (c > 0.0 and mu > 0.0 and mu < np.inf):
            # a point value or a mean that is not positive (a density of 1e-300 whose values underflow, a diverging
            # iterate's Gauss points): rho 0, which Problem.evaluate reports (and whose fault it decides)
            rho[screened[r]] = 0.0
            centre[r], mean[r], delta0[r], a_c[r] = c, mu, delta0_in, 0.0
            for j in range(q):
                W[j, r] = 0.0
            continue
        # the face steepness from the vertex's own Gauss values (averaging.DualCellAverage._face_steepness)
        _unravel(shape, screened[r], idx)
        steep = 0.0
        for k in range(d):
            Dk[k] = 0.0
            if idx[k] != 0 and idx[k] != shape[k] - 1:
                continue
            D = 0.0
            for j in range(q):
                if (j >> (d - 1 - k)) & 1:
                    D = D + values[j, r]
                else:
                    D = D - values[j, r]
            D = D / half / c  # relative to the point value first: c * c underflows for a density of 1e-170
            Dk[k] = D
            steep = steep + 0.75 * D * D
        # the steep limit (averaging.STEEP_LIMIT, POINT_LIMIT): delta0 = face_delta0, no derivative through it
        mc = mu / c
        steep_limit = not (steep < steep_limit_at and mc < point_limit_at)
        if steep_limit:
            steep = 0.0
        e = delta0_face if steep_limit else delta0_in - spread * steep / (steep + steepness2)
        delta = 1.0 - c / mu
        # the limiter g = delta^5 / (delta^4 + delta0^4), its derivatives in delta and delta0
        d4 = delta**4.0
        e4 = e**4.0
        den = d4 + e4
        g = delta * d4 / den
        dg = d4 * (d4 + 5 * e4) / (den * den)
        # d g / d steep through delta0, and the mean over the point value: the steepness's products in forms that
        # stay finite below the limit (D_k and mean / c are then at most about 1e50)
        K = 0.0 if steep_limit else (-4.0 * e**3.0 * delta * d4 / (den * den)) * (
            -spread * steepness2 / ((steep + steepness2) * (steep + steepness2)))
        if steep_limit:
            mc = 0.0
        rho[screened[r]] = c + g * mu
        centre[r] = c
        mean[r] = mu
        delta0[r] = e
        a_c[r] = 1.0 - dg - 2.0 * K * steep * mc
        w = (g + dg * c / mu) / q
        for j in range(q):
            ds = 0.0
            if not steep_limit:
                for k in range(d):
                    ds = ds + (Dk[k] if (j >> (d - 1 - k)) & 1 else -Dk[k])
            W[j, r] = w + K * mc * (1.5 * ds / half)
        if abs(delta) > e:
            averaged += 1
    return averaged


def blend(rho: np.ndarray, screened: np.ndarray, values: np.ndarray, delta0: float, face_delta0: float,
          steepness: float, limits: tuple[float, float]):
    """The blend of :class:`mkgrid.averaging.DualCellAverage` at the screened vertices, in place in ``rho``
    (C-contiguous, shaped as the grid): the Gauss mean of ``values`` (``(2**d, m)``, the density at the Gauss
    points), the point value, on a face the steepness from the Gauss values and its ``delta0``, the limiter, and the
    weights ``(a_c, W)`` of the derivatives; ``limits`` are the steepness and the mean over the point value at which
    the steep limit is taken (:data:`mkgrid.averaging.STEEP_LIMIT`, :data:`mkgrid.averaging.POINT_LIMIT`).

    Returns ``averaged, centre, mean, delta0, (a_c, W)``, by the operations of the NumPy reference
    (:meth:`mkgrid.averaging.DualCellAverage._blend_numpy`).
    """
    m = screened.size
    values = np.ascontiguousarray(values)
    centre, mean, d0, a_c, W = np.empty(m), np.empty(m), np.empty(m), np.empty(m), np.empty(values.shape)
    shape = np.array(rho.shape, dtype=np.int64)
    averaged = _blend(rho.reshape(-1), screened, values, shape, float(delta0), float(face_delta0),
                      float(steepness**2), float(limits[0]), float(limits[1]), centre, mean, d0, a_c, W)
    return int(averaged), centre, mean, d0, (a_c, W)


@njit(**_JIT)
def _drift(grad, weight, screened, a_c, W, use, table, shape, h, normal, beta, C):
    n, d = weight.shape[0], grad.shape[1]
    q = 2**d
    mu = use.size
    for i in range(n):
        for k in range(d):
            beta[i, k] = grad[i, k]
    for r in range(screened.size):
        i = screened[r]
        for k in range(d):
            beta[i, k] = beta[i, k] * a_c[r]
    dH = np.zeros((d, d))
    idx = np.empty(d, dtype=np.int64)
    for u in range(mu):
        r = use[u]
        i = screened[r]
        _unravel(shape, i, idx)
        for k in range(d):
            g_sum = grad[n + u, k] * W[0, r]
            for j in range(1, q):
                g_sum = g_sum + grad[n + j * mu + u, k] * W[j, r]
            beta[i, k] = beta[i, k] + g_sum
            for l in range(d):
                s = grad[n + u, k] * W[0, r] * (h[l] * table[l, idx[l], 0])
                for j in range(1, q):
                    s = s + grad[n + j * mu + u, k] * W[j, r] * (h[l] * table[l, idx[l], (j >> (d - 1 - l)) & 1])
                dH[k, l] = s
        w = weight[i] * 0.5
        for k in range(d):
            for l in range(d):
                C[r, k, l] = w * (dH[k, l] + dH[l, k])
    for i in range(n):
        for k in range(d):
            b = weight[i] * beta[i, k]
            beta[i, k] = 0.0 if normal[i, k] else -b


def drift(grad: np.ndarray, weight: np.ndarray, screened: np.ndarray, weights, use: np.ndarray,
          table: np.ndarray, h, normal: np.ndarray):
    r"""The linearisation of :meth:`mkgrid.solvers.problem.Problem._linearisation` from the gradients of the
    density: the drift :math:`-\beta` (``(n, d)``, zero along the normal on the faces) and the control correction
    :math:`C` at the screened vertices (``(m, d, d)``), by the operations of the NumPy reference.

    ``grad`` holds :math:`\nabla\rho'` at the ``n`` vertices and then at the Gauss points of the screened rows
    ``use`` (``(2**d, len(use))``, Gauss point major); ``weights`` are ``(a_c, W)`` of :func:`blend`,
    ``weight`` :math:`s/(d\bar\rho)` per vertex (shaped as the grid), ``normal`` the per-axis face flags of the
    vertices, ``table`` the per-axis nodes of :func:`gauss_points`.
    """
    n = weight.size
    shape = np.array(weight.shape, dtype=np.int64)
    d = grad.shape[-1]
    beta = np.empty((n, d))
    C = np.zeros((screened.size, d, d))
    a_c, W = weights
    _drift(np.ascontiguousarray(grad), np.ascontiguousarray(weight.reshape(-1)), screened, a_c,
           np.ascontiguousarray(W), np.ascontiguousarray(use, dtype=np.int64), table, shape,
           np.asarray(h, dtype=float), normal, beta, C)
    return beta, C


@njit(**_JIT)
def _screen_rows_2d(rho, second_weight, face_weight, delta0_in, delta0_face, steepness2, screen):
    """:func:`_screen`, :func:`_grow` and the gather of :func:`screen` for a 2-D field in one call: the flat indices
    of the screened vertices and their delta0, by the floating-point operations of :func:`_screen` (the axes in its
    order, the same comparisons)."""
    n0, n1 = rho.shape[0] - 1, rho.shape[1] - 1
    d0 = np.empty(rho.shape)
    mask = np.empty(rho.shape, dtype=np.bool_)
    for i in range(n0 + 1):
        up0, dn0 = _reflect(i + 1, n0), _reflect(i - 1, n0)
        for j in range(n1 + 1):
            r = rho[i, j]
            second = 0.0
            normal = 0.0
            ru, rd = rho[up0, j], rho[dn0, j]
            s = abs(ru + rd - 2 * r) / second_weight
            if s > second:
                second = s
            if i == 0:
                s = abs(ru - r) / face_weight
                if s > normal:
                    normal = s
            if i == n0:
                s = abs(rd - r) / face_weight
                if s > normal:
                    normal = s
            ru, rd = rho[i, _reflect(j + 1, n1)], rho[i, _reflect(j - 1, n1)]
            s = abs(ru + rd - 2 * r) / second_weight
            if s > second:
                second = s
            if j == 0:
                s = abs(ru - r) / face_weight
                if s > normal:
                    normal = s
            if j == n1:
                s = abs(rd - r) / face_weight
                if s > normal:
                    normal = s
            q = normal / r
            steep = q * q
            d = delta0_in - (delta0_in - delta0_face) * (steep / (steep + steepness2) if steep < 1e300 else 1.0)
            d0[i, j] = d
            mask[i, j] = max(second, normal) > screen * d * r
    # the neighbour growth of _grow (edge padding), counted first so that the outputs are allocated once
    grown = np.empty(rho.shape, dtype=np.bool_)
    count = 0
    for i in range(n0 + 1):
        for j in range(n1 + 1):
            m = (mask[i, j] or mask[max(i - 1, 0), j] or mask[min(i + 1, n0), j]
                 or mask[i, max(j - 1, 0)] or mask[i, min(j + 1, n1)])
            grown[i, j] = m
            count += m
    rows = np.empty(count, dtype=np.int64)
    delta0 = np.empty(count)
    c = 0
    for i in range(n0 + 1):
        for j in range(n1 + 1):
            if grown[i, j]:
                rows[c] = i * (n1 + 1) + j
                delta0[c] = d0[i, j]
                c += 1
    return rows, delta0


def screen_rows(rho: np.ndarray, delta0: float, face_delta0: float, steepness: float, fraction: float):
    """:func:`screen` (flat indices of the screened vertices and their delta0, equal to the last bit), in one
    compiled call for a C-contiguous 2-D field of at least two vertices per axis, else by :func:`screen`.

    Why: on small grids the Python around :func:`screen`'s two kernels (the padding axis, the allocations, the
    growth test, the gather) cost more than their arithmetic (measured at 32^2: 37 us, of which 14 us the
    kernel)."""
    if rho.ndim != 2 or min(rho.shape) < 2 or rho.dtype != np.float64 or not rho.flags.c_contiguous:
        return screen(rho, delta0, face_delta0, steepness, fraction)
    return _screen_rows_2d(rho, 24.0, 4.0, float(delta0), float(face_delta0), float(steepness**2), float(fraction))


@njit(**_JIT)
def _positive(values):
    for i in range(values.size):
        x = values[i]
        if not (x > 0 and x < np.inf):  # NaN fails
            return False
    return True


def positive(values: np.ndarray) -> bool:
    """Whether every value (a C-contiguous float array) is finite and positive: ``np.all(np.isfinite(values) &
    (values > 0))`` in one pass, without its temporaries."""
    return bool(_positive(values.reshape(-1)))


@contextmanager
def single_threaded(vertices: int):
    """Run numba's parallel kernels (controls, assembly) on one thread inside, on grids of fewer than
    :data:`SERIAL_BELOW` vertices: there a parallel region costs more than it saves, and far more on shared cores."""
    if vertices >= SERIAL_BELOW:
        yield
        return
    before = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        yield
    finally:
        numba.set_num_threads(before)


def warm_up() -> None:
    """Load (or compile, the first time on a machine) every kernel on tiny inputs."""
    for d in (2, 3):
        v = np.zeros((3,) * d)
        coords = [np.linspace(0.0, 1.0, 3)] * d
        _, diag, cp, cm = differences(v, coords, spacing_constants(np.full(d, 0.5)))
        field = controls(diag, cp, cm, np.ones(v.shape))
        jump = np.ones(v.shape)
        jump.flat[0] = 1e3  # a screened vertex: the neighbour growth (_grow) runs too
        for rho in (np.ones(v.shape), jump):
            screen(rho, 0.3, 0.05, 0.05, 0.08)
            screen_rows(rho, 0.3, 0.05, 0.05, 0.08)
        positive(jump)
        A = field.controls.reshape(-1, d, d)
        monotone_sum(A, np.arange(2), A[:2], np.ones((d, d)), True)
        monotone_rows(A, np.arange(2), A[:2], np.ones((d, d)), True)
        inside(np.zeros((2, d)), np.zeros(d), np.ones(d))
        rows = np.arange(2)
        averaged, centre, mean, delta0, weights = blend(np.ones(v.shape), rows, np.ones((2**d, 2)), 0.3, 0.05, 0.05,
                                                        (1e100, 1e200))
        frozen = np.full(d, 0.5)
        frozen.flags.writeable = False  # Grid.spacing is read-only: numba compiles that variant apart
        for h in (np.full(d, 0.5), frozen):
            drift(np.zeros((v.size + 2**d, d)), np.ones(v.shape), rows, weights, rows[:1], np.zeros((d, 3, 2)), h,
                  np.zeros((v.size, d), dtype=np.bool_))
            gauss_points(v[..., None] + np.zeros(d), diag, cp, cm, np.arange(2), np.zeros((d, 3, 2)), h,
                         (np.zeros(d), np.ones(d)))
        for parallel in (False, True):
            controls(diag, cp, cm, np.ones(v.shape), hessian=False, parallel=parallel)
