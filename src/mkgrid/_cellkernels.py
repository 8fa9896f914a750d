r"""Compiled (numba) per-cell kernels of a structured grid: shape quality and corner Jacobians.

They compute, one cell at a time and in parallel over the first axis, what
the NumPy references compute on whole arrays: :func:`mkgrid.quality._box_kernel`
on the cells' corners (:func:`mkgrid.quality.grid_quality`) and the minimum
over corners of :func:`mkgrid.diagnostics.corner_jacobians`.  Why: the NumPy
versions build ``(corner, coordinate, cell)`` temporaries and cost, at
:math:`80^3`, 1.4 s (quality) and 0.43 s (corners) after a 4.5 s solve; here
each cell's :math:`2^d` corners stay in registers.

The arithmetic is the references' (same products in the same order), so the
results agree to rounding (the tests assert :math:`10^{-12}` in angles and
relative :math:`10^{-13}` in determinants).  Imported only where numba is
installed.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

_JIT = {"cache": True, "error_model": "numpy"}

# VTK corner order as bit patterns (x, y[, z]) and, per corner, its neighbour along each axis and 1 - 2 c_k
_BITS2 = np.array([(0, 0), (1, 0), (1, 1), (0, 1)], dtype=np.int64)
_BITS3 = np.array([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)],
                  dtype=np.int64)


def _tables(bits):
    index = {tuple(b): i for i, b in enumerate(bits.tolist())}
    d = bits.shape[1]
    nb = np.array([[index[tuple(b[j] ^ (j == k) for j in range(d))] for k in range(d)] for b in bits.tolist()],
                  dtype=np.int64)
    sg = (1 - 2 * bits).astype(float)
    return nb, sg


_NB2, _SG2 = _tables(_BITS2)
_NB3, _SG3 = _tables(_BITS3)
_DEG = 180.0 / math.pi


@njit(**_JIT)
def _cell_edges(P, nb, G):
    """G[k, c, :] = P[nb[c, k]] - P[c]: the edge from every corner along every axis."""
    ncorner, d = P.shape
    for k in range(d):
        for c in range(ncorner):
            for j in range(d):
                G[k, c, j] = P[nb[c, k], j] - P[c, j]


@njit(**_JIT)
def _corner_det(G, sg, c):
    """Determinant of the edges at corner ``c`` oriented along +x_k (rows: axes, columns: coordinates)."""
    d = G.shape[2]
    if d == 2:
        a0, a1 = G[0, c, 0] * sg[c, 0], G[0, c, 1] * sg[c, 0]
        b0, b1 = G[1, c, 0] * sg[c, 1], G[1, c, 1] * sg[c, 1]
        return a0 * b1 - a1 * b0
    e = np.empty((3, 3))
    for k in range(3):
        for j in range(3):
            e[k, j] = G[k, c, j] * sg[c, k]
    return (e[0, 0] * (e[1, 1] * e[2, 2] - e[1, 2] * e[2, 1]) - e[0, 1] * (e[1, 0] * e[2, 2] - e[1, 2] * e[2, 0])
            + e[0, 2] * (e[1, 0] * e[2, 1] - e[1, 1] * e[2, 0]))


@njit(**_JIT)
def _load_corners_2d(v, i, j, P):
    for c in range(4):
        for m in range(2):
            P[c, m] = v[i + _BITS2[c, 0], j + _BITS2[c, 1], m]


@njit(**_JIT)
def _load_corners_3d(v, i, j, k, P):
    for c in range(8):
        for m in range(3):
            P[c, m] = v[i + _BITS3[c, 0], j + _BITS3[c, 1], k + _BITS3[c, 2], m]


@njit(**_JIT)
def _pair_angle(G, pairs, slot, ncorner):
    """atan2(|u x v|, u . v) in degrees for the edge pair and corner numbered ``slot``."""
    p, c = slot // ncorner, slot % ncorner
    a, b = pairs[p, 0], pairs[p, 1]
    d = G.shape[2]
    dot = 0.0
    for m in range(d):
        dot += G[a, c, m] * G[b, c, m]
    if d == 2:
        cross = abs(G[a, c, 0] * G[b, c, 1] - G[a, c, 1] * G[b, c, 0])
    else:
        x = G[a, c, 1] * G[b, c, 2] - G[a, c, 2] * G[b, c, 1]
        y = G[a, c, 2] * G[b, c, 0] - G[a, c, 0] * G[b, c, 2]
        z = G[a, c, 0] * G[b, c, 1] - G[a, c, 1] * G[b, c, 0]
        cross = math.sqrt(x * x + y * y + z * z)
    return math.atan2(cross, dot) * _DEG


@njit(**_JIT)
def _quality_of_cell(P, nb, sg, bits, pairs, orientation, G, det):
    """tmin, tmax, inverted, aspect of one cell with corners ``P`` (VTK order), as in ``quality._box_kernel``."""
    ncorner, d = P.shape
    _cell_edges(P, nb, G)
    inverted = False
    for c in range(ncorner):
        det[c] = _corner_det(G, sg, c) * orientation
        if det[c] <= 0:
            inverted = True
    # the angle falls as its cosine rises: find the extreme pairs by cosine (at an inverted corner the reported
    # 360 - theta rises with it), then take atan2 of those pairs only -- 2 or 4 atan2 per cell instead of 4 or 24
    lo_cos, hi_cos = np.inf, -np.inf          # extremes of cos over the positive corners ...
    lo_rcos, hi_rcos = np.inf, -np.inf        # ... and over the inverted ones
    lo, hi, rlo, rhi = -1, -1, -1, -1
    for p in range(pairs.shape[0]):
        a, b = pairs[p, 0], pairs[p, 1]
        for c in range(ncorner):
            dot = 0.0
            uu = 0.0
            vv = 0.0
            for m in range(d):
                dot += G[a, c, m] * G[b, c, m]
                uu += G[a, c, m] * G[a, c, m]
                vv += G[b, c, m] * G[b, c, m]
            uv = math.sqrt(uu * vv)
            cos = dot / uv if uv > 0 else 1.0
            slot = p * ncorner + c
            if det[c] < 0:
                if cos < lo_rcos:
                    lo_rcos, rlo = cos, slot
                if cos > hi_rcos:
                    hi_rcos, rhi = cos, slot
            else:
                if cos < lo_cos:
                    lo_cos, lo = cos, slot
                if cos > hi_cos:
                    hi_cos, hi = cos, slot
    tmin, tmax = np.inf, -np.inf
    if hi >= 0:
        tmin = _pair_angle(G, pairs, hi, ncorner)
        tmax = _pair_angle(G, pairs, lo, ncorner)
    if rhi >= 0:
        # inverted corners report 360 - theta (rising with the cosine), always above the positive corners' angles
        tmax = 360.0 - _pair_angle(G, pairs, rhi, ncorner)
        if hi < 0:
            tmin = 360.0 - _pair_angle(G, pairs, rlo, ncorner)
    emin, emax = np.inf, 0.0
    for k in range(d):
        for c in range(ncorner):
            if bits[c, k] == 0:
                s = 0.0
                for m in range(d):
                    s += G[k, c, m] * G[k, c, m]
                s = math.sqrt(s)
                emin = min(emin, s)
                emax = max(emax, s)
    return tmin, tmax, inverted, emax / emin


@njit(parallel=True, **_JIT)
def grid_quality_2d(v, orientation):
    n0, n1 = v.shape[0] - 1, v.shape[1] - 1
    tmin, tmax, aspect = np.empty((n0, n1)), np.empty((n0, n1)), np.empty((n0, n1))
    inverted = np.empty((n0, n1), dtype=np.bool_)
    pairs = np.array([[0, 1]], dtype=np.int64)
    for i in prange(n0):
        P, G, det = np.empty((4, 2)), np.empty((2, 4, 2)), np.empty(4)
        for j in range(n1):
            _load_corners_2d(v, i, j, P)
            tmin[i, j], tmax[i, j], inverted[i, j], aspect[i, j] = _quality_of_cell(
                P, _NB2, _SG2, _BITS2, pairs, orientation, G, det)
    return tmin, tmax, inverted, aspect


@njit(parallel=True, **_JIT)
def grid_quality_3d(v, orientation):
    n0, n1, n2 = v.shape[0] - 1, v.shape[1] - 1, v.shape[2] - 1
    tmin, tmax, aspect = np.empty((n0, n1, n2)), np.empty((n0, n1, n2)), np.empty((n0, n1, n2))
    inverted = np.empty((n0, n1, n2), dtype=np.bool_)
    pairs = np.array([[0, 1], [1, 2], [2, 0]], dtype=np.int64)
    for i in prange(n0):
        P, G, det = np.empty((8, 3)), np.empty((3, 8, 3)), np.empty(8)
        for j in range(n1):
            for k in range(n2):
                _load_corners_3d(v, i, j, k, P)
                tmin[i, j, k], tmax[i, j, k], inverted[i, j, k], aspect[i, j, k] = _quality_of_cell(
                    P, _NB3, _SG3, _BITS3, pairs, orientation, G, det)
    return tmin, tmax, inverted, aspect


@njit(parallel=True, **_JIT)
def min_corner_jacobian_2d(v, h):
    """Per cell, the smallest corner Jacobian determinant divided by the cell volume (``corner_jacobians``)."""
    n0, n1 = v.shape[0] - 1, v.shape[1] - 1
    out = np.empty((n0, n1))
    for i in prange(n0):
        P, G = np.empty((4, 2)), np.empty((2, 4, 2))
        for j in range(n1):
            _load_corners_2d(v, i, j, P)
            _scaled_edges(P, _NB2, h, G)
            best = np.inf
            for c in range(4):
                best = min(best, _corner_det(G, _SG2, c))
            out[i, j] = best
    return out


@njit(parallel=True, **_JIT)
def min_corner_jacobian_3d(v, h):
    n0, n1, n2 = v.shape[0] - 1, v.shape[1] - 1, v.shape[2] - 1
    out = np.empty((n0, n1, n2))
    for i in prange(n0):
        P, G = np.empty((8, 3)), np.empty((3, 8, 3))
        for j in range(n1):
            for k in range(n2):
                _load_corners_3d(v, i, j, k, P)
                _scaled_edges(P, _NB3, h, G)
                best = np.inf
                for c in range(8):
                    best = min(best, _corner_det(G, _SG3, c))
                out[i, j, k] = best
    return out


@njit(**_JIT)
def _scaled_edges(P, nb, h, G):
    """Edges along each axis k divided by h_k, as ``corner_jacobians`` forms them."""
    ncorner, d = P.shape
    for k in range(d):
        for c in range(ncorner):
            for j in range(d):
                G[k, c, j] = (P[nb[c, k], j] - P[c, j]) / h[k]


def grid_quality_arrays(v: np.ndarray, orientation: float = 1.0):
    """``(tmin, tmax, inverted, aspect)`` per cell of a vertex array ``(N_1+1, ..., N_d+1, d)``."""
    v = np.ascontiguousarray(v, dtype=float)
    return (grid_quality_2d if v.shape[-1] == 2 else grid_quality_3d)(v, float(orientation))


def min_corner_jacobian(v: np.ndarray, h) -> np.ndarray:
    """Per cell, the smallest of :func:`mkgrid.diagnostics.corner_jacobians` over its corners."""
    v = np.ascontiguousarray(v, dtype=float)
    h = np.ascontiguousarray(np.broadcast_to(np.asarray(h, dtype=float), (v.shape[-1],)))
    return (min_corner_jacobian_2d if v.shape[-1] == 2 else min_corner_jacobian_3d)(v, h)


def warm_up() -> None:
    """Load (or compile) every kernel on a one-cell grid."""
    for d in (2, 3):
        v = np.stack(np.meshgrid(*([np.array([0.0, 1.0])] * d), indexing="ij"), axis=-1)
        grid_quality_arrays(v)
        min_corner_jacobian(v, np.ones(d))
