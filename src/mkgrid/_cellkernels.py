r"""Compiled (numba) per-cell kernels of a structured grid: shape quality and corner Jacobians (and the cubic
refinement of a vertex field that the error estimate interpolates with).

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
    """Determinant of the edges at corner ``c`` oriented along +x_k (rows: axes, columns: coordinates).

    No array is allocated (an allocation here kept numba from inlining it: 4x the cost of the whole cell)."""
    if G.shape[2] == 2:
        a0, a1 = G[0, c, 0] * sg[c, 0], G[0, c, 1] * sg[c, 0]
        b0, b1 = G[1, c, 0] * sg[c, 1], G[1, c, 1] * sg[c, 1]
        return a0 * b1 - a1 * b0
    e00, e01, e02 = G[0, c, 0] * sg[c, 0], G[0, c, 1] * sg[c, 0], G[0, c, 2] * sg[c, 0]
    e10, e11, e12 = G[1, c, 0] * sg[c, 1], G[1, c, 1] * sg[c, 1], G[1, c, 2] * sg[c, 1]
    e20, e21, e22 = G[2, c, 0] * sg[c, 2], G[2, c, 1] * sg[c, 2], G[2, c, 2] * sg[c, 2]
    return (e00 * (e11 * e22 - e12 * e21) - e01 * (e10 * e22 - e12 * e20)
            + e02 * (e10 * e21 - e11 * e20))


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


#: below this many cells the 2-D kernels run serial (a parallel region's start costs more than it saves there,
#: and far more while another process holds a core; the same threshold as :data:`mkgrid._evaluate.SERIAL_BELOW`)
SERIAL_BELOW = 40_000


@njit(cache=True, inline="always")
def _before(dot_i, cross_i, dot_j, cross_j):
    """Whether ``atan2(cross_i, dot_i) < atan2(cross_j, dot_j)`` (``cross >= 0``), by the sign of the cross product
    of the pairs: no atan2, and as well conditioned at 0 and 180 degrees as anywhere (a cosine is not).  Where that
    product is zero, as atan2 decides: pairs on the axis are 0 or 180 degrees by the sign of ``dot`` (of a zero too:
    ``atan2(0, -0)`` is 180), parallel ones equal."""
    c = dot_i * cross_j - cross_i * dot_j
    if c != 0.0:
        return c > 0.0
    if cross_i == 0.0 and cross_j == 0.0:
        return math.copysign(1.0, dot_i) > 0.0 and math.copysign(1.0, dot_j) < 0.0
    if cross_i == 0.0:  # then dot_i is zero: 0 degrees (below j) or 180 (above)
        return math.copysign(1.0, dot_i) > 0.0
    if cross_j == 0.0:  # then dot_j is zero: 0 degrees (nothing below it) or 180 (i below it)
        return math.copysign(1.0, dot_j) < 0.0
    return False


@njit(cache=True, inline="always")
def _corner_2d(ax, ay, bx, by, s, orientation, dots, crosses, dets, c):
    """Corner ``c`` of a quad with edges ``a`` (along axis 0) and ``b`` (axis 1) from it, ``s = (1-2c_0)(1-2c_1)``:
    its determinant, ``|a x b|`` and ``a . b`` -- the references' arithmetic (``E_k = (1-2c_k) G_k`` flips signs
    exactly, so the determinant is ``s`` times the edges' cross product)."""
    cross = ax * by - ay * bx
    dets[c] = s * cross * orientation
    crosses[c] = abs(cross)
    dots[c] = ax * bx + ay * by


@njit(cache=True, inline="always")
def _below(dot_c, cross_c, det_c, dot_k, cross_k, det_k):
    """Whether corner ``c``'s reported angle is smaller than corner ``k``'s: theta at a positive corner, 360 - theta
    at an inverted one (so every positive corner lies below every inverted one)."""
    if (det_c < 0) != (det_k < 0):
        return det_k < 0
    if det_c < 0:
        return _before(dot_k, cross_k, dot_c, cross_c)
    return _before(dot_c, cross_c, dot_k, cross_k)


@njit(**_JIT)
def _quality_rows_2d(v, orientation, i0, i1, tmin, tmax, inverted, aspect):
    """Rows ``i0 .. i1 - 1`` of :func:`grid_quality_2d`, each cell's corners and edges in registers.

    A corner's angle is theta = atan2(|a x b|, a . b) of its two edges, reported as 360 - theta where its Jacobian
    determinant is negative (the references' rule).  The corners with the cell's extreme reported angles are found by
    comparing the pairs (:func:`_below`), and atan2 is taken of those two only instead of all four (measured at 64^2
    cells, 2 cores AMD EPYC, 2026-12-13: 0.42 -> 0.36 ms; the edge lengths' square roots are most of the rest)."""
    n1 = v.shape[1] - 1
    dots, crosses, dets = np.empty(4), np.empty(4), np.empty(4)
    for i in range(i0, i1):
        for j in range(n1):
            x0, y0 = v[i, j, 0], v[i, j, 1]
            x1, y1 = v[i + 1, j, 0], v[i + 1, j, 1]
            x2, y2 = v[i + 1, j + 1, 0], v[i + 1, j + 1, 1]
            x3, y3 = v[i, j + 1, 0], v[i, j + 1, 1]
            # VTK corners (0,0), (1,0), (1,1), (0,1): the edges to the neighbour along axis 0, then axis 1
            _corner_2d(x1 - x0, y1 - y0, x3 - x0, y3 - y0, 1.0, orientation, dots, crosses, dets, 0)
            _corner_2d(x0 - x1, y0 - y1, x2 - x1, y2 - y1, -1.0, orientation, dots, crosses, dets, 1)
            _corner_2d(x3 - x2, y3 - y2, x1 - x2, y1 - y2, 1.0, orientation, dots, crosses, dets, 2)
            _corner_2d(x2 - x3, y2 - y3, x0 - x3, y0 - y3, -1.0, orientation, dots, crosses, dets, 3)
            lo = hi = 0
            for c in range(1, 4):
                if _below(dots[c], crosses[c], dets[c], dots[lo], crosses[lo], dets[lo]):
                    lo = c
                if _below(dots[hi], crosses[hi], dets[hi], dots[c], crosses[c], dets[c]):
                    hi = c
            t_lo = math.atan2(crosses[lo], dots[lo]) * _DEG
            t_hi = t_lo if hi == lo else math.atan2(crosses[hi], dots[hi]) * _DEG
            tmin[i, j] = 360.0 - t_lo if dets[lo] < 0 else t_lo
            tmax[i, j] = 360.0 - t_hi if dets[hi] < 0 else t_hi
            inverted[i, j] = dets[0] <= 0 or dets[1] <= 0 or dets[2] <= 0 or dets[3] <= 0
            # the 4 edges from their lower ends: axis 0 from corners 0 and 3, axis 1 from corners 0 and 1
            e0 = math.sqrt((x1 - x0) ** 2 + (y1 - y0) ** 2)
            e1 = math.sqrt((x2 - x3) ** 2 + (y2 - y3) ** 2)
            e2 = math.sqrt((x3 - x0) ** 2 + (y3 - y0) ** 2)
            e3 = math.sqrt((x2 - x1) ** 2 + (y2 - y1) ** 2)
            aspect[i, j] = max(max(e0, e1), max(e2, e3)) / min(min(e0, e1), min(e2, e3))


@njit(**_JIT)
def _quality_serial_2d(v, orientation):
    n0, n1 = v.shape[0] - 1, v.shape[1] - 1
    tmin, tmax, aspect = np.empty((n0, n1)), np.empty((n0, n1)), np.empty((n0, n1))
    inverted = np.empty((n0, n1), dtype=np.bool_)
    _quality_rows_2d(v, orientation, 0, n0, tmin, tmax, inverted, aspect)
    return tmin, tmax, inverted, aspect


@njit(parallel=True, **_JIT)
def _quality_parallel_2d(v, orientation):
    n0, n1 = v.shape[0] - 1, v.shape[1] - 1
    tmin, tmax, aspect = np.empty((n0, n1)), np.empty((n0, n1)), np.empty((n0, n1))
    inverted = np.empty((n0, n1), dtype=np.bool_)
    for i in prange(n0):
        _quality_rows_2d(v, orientation, i, i + 1, tmin, tmax, inverted, aspect)
    return tmin, tmax, inverted, aspect


@njit(**_JIT)
def diagnose_2d(v, h, lower, upper):
    """One pass over the cells of a 2-D grid: ``(J, corners, centres)`` -- per cell the edge-mean Jacobian
    determinant (:func:`mkgrid.diagnostics.cell_jacobian`), the smallest corner Jacobian
    (:func:`mkgrid.diagnostics.corner_jacobians`) and the mean of its vertices clipped to the box
    (:func:`mkgrid.diagnostics.cell_centres`) -- with the references' arithmetic."""
    n0, n1 = v.shape[0] - 1, v.shape[1] - 1
    J, corners = np.empty((n0, n1)), np.empty((n0, n1))
    centres = np.empty((n0, n1, 2))
    h0, h1 = h[0], h[1]
    for i in range(n0):
        for j in range(n1):
            x0, y0 = v[i, j, 0], v[i, j, 1]
            x1, y1 = v[i + 1, j, 0], v[i + 1, j, 1]
            x2, y2 = v[i + 1, j + 1, 0], v[i + 1, j + 1, 1]
            x3, y3 = v[i, j + 1, 0], v[i, j + 1, 1]
            # _edge_mean: the difference along b, then the mean over the other axis; J[a, b] = mean_b[a] / h_b
            j00 = 0.5 * ((x1 - x0) + (x2 - x3)) / h0
            j10 = 0.5 * ((y1 - y0) + (y2 - y3)) / h0
            j01 = 0.5 * ((x3 - x0) + (x2 - x1)) / h1
            j11 = 0.5 * ((y3 - y0) + (y2 - y1)) / h1
            J[i, j] = j00 * j11 - j01 * j10
            # corner_jacobians: at corner c the edges e_k = (1 - 2c_k)(x'_{c+e_k} - x'_c) / h_k, det [e_0 e_1]
            best = _det2((x1 - x0) / h0, (y1 - y0) / h0, (x3 - x0) / h1, (y3 - y0) / h1)
            best = min(best, _det2((x2 - x3) / h0, (y2 - y3) / h0, -((x0 - x3) / h1), -((y0 - y3) / h1)))
            best = min(best, _det2(-((x0 - x1) / h0), -((y0 - y1) / h0), (x2 - x1) / h1, (y2 - y1) / h1))
            best = min(best, _det2(-((x3 - x2) / h0), -((y3 - y2) / h0), -((x1 - x2) / h1), -((y1 - y2) / h1)))
            corners[i, j] = best
            # cell_centres sums the corners in product order (0,0), (0,1), (1,0), (1,1)
            cx = (((x0 + x3) + x1) + x2) / 4.0
            cy = (((y0 + y3) + y1) + y2) / 4.0
            centres[i, j, 0] = min(max(cx, lower[0]), upper[0])
            centres[i, j, 1] = min(max(cy, lower[1]), upper[1])
    return J, corners, centres


@njit(**_JIT)
def _det2(a0, a1, b0, b1):
    """det of the matrix with columns ``a``, ``b`` as :func:`mkgrid.controls._det` forms it (rows: coordinates)."""
    return a0 * b1 - b0 * a1


@njit(**_JIT)
def count_outside(points, low, high):
    """How many rows of ``points`` (``(n, d)``) have a coordinate outside ``[low, high]`` or not finite, as
    :func:`mkgrid.diagnostics.outside_vertices` counts them."""
    count = 0
    for i in range(points.shape[0]):
        for k in range(points.shape[1]):
            x = points[i, k]
            if not (x >= low[k] and x <= high[k]):
                count += 1
                break
    return count


@njit(**_JIT)
def count_nonmonotone(controls, scale2, scaled, rtol):
    """How many of the ``(n, d, d)`` controls select a stencil that is not monotone: as
    ``mkgrid.stencils.monotone_violations(controls, rtol, h).sum()`` counts them, ``scale2`` the outer product of
    the axis scales that it divides by where ``scaled`` (unequal cells)."""
    n, d = controls.shape[0], controls.shape[1]
    count = 0
    for i in range(n):
        for k in range(d):
            diag = controls[i, k, k] / scale2[k, k] if scaled else controls[i, k, k]
            total = 0.0
            for m in range(d):
                a = controls[i, k, m] / scale2[k, m] if scaled else controls[i, k, m]
                total += abs(a)
            if diag < (total - abs(diag)) - rtol:
                count += 1
                break
    return count


def grid_quality_arrays(v: np.ndarray, orientation: float = 1.0):
    """``(tmin, tmax, inverted, aspect)`` per cell of a vertex array ``(N_1+1, ..., N_d+1, d)``."""
    v = np.ascontiguousarray(v, dtype=float)
    if v.shape[-1] == 2:
        cells = (v.shape[0] - 1) * (v.shape[1] - 1)
        return (_quality_serial_2d if cells < SERIAL_BELOW else _quality_parallel_2d)(v, float(orientation))
    return grid_quality_3d(v, float(orientation))


def min_corner_jacobian(v: np.ndarray, h) -> np.ndarray:
    """Per cell, the smallest of :func:`mkgrid.diagnostics.corner_jacobians` over its corners."""
    v = np.ascontiguousarray(v, dtype=float)
    h = np.ascontiguousarray(np.broadcast_to(np.asarray(h, dtype=float), (v.shape[-1],)))
    return (min_corner_jacobian_2d if v.shape[-1] == 2 else min_corner_jacobian_3d)(v, h)


@njit(**_JIT)
def _refine_middle(a, out):
    """``out[p, :, q]``: ``a[p, :, q]`` (``n >= 4`` values) at the even positions and its 4-point cubic midpoints,
    one-sided in the first and last interval, at the odd ones -- :func:`mkgrid.solvers.estimate._refine_one_sided`
    along one axis, its expressions in its order (bit for bit)."""
    P, n, Q = a.shape
    for p in range(P):
        for i in range(n):
            for q in range(Q):
                out[p, 2 * i, q] = a[p, i, q]
        for q in range(Q):
            out[p, 1, q] = (5 * a[p, 0, q] + 15 * a[p, 1, q] - 5 * a[p, 2, q] + a[p, 3, q]) / 16.0
            out[p, 2 * n - 3, q] = (5 * a[p, n - 1, q] + 15 * a[p, n - 2, q] - 5 * a[p, n - 3, q]
                                    + a[p, n - 4, q]) / 16.0
        for i in range(1, n - 2):
            for q in range(Q):
                out[p, 2 * i + 1, q] = (-a[p, i - 1, q] + 9 * a[p, i, q] + 9 * a[p, i + 1, q] - a[p, i + 2, q]) / 16.0


def refine_one_sided(w: np.ndarray, axes: int) -> np.ndarray:
    """The compiled :func:`mkgrid.solvers.estimate._refine_one_sided` along the first ``axes`` axes (each of at least
    4 values): one pass per axis on a ``(before, n, after)`` view, no moved-axis copies (a 33^2 map refined to 65^2:
    212 -> 31 us; the whole error estimate at 64^2 0.36 -> 0.10 ms; 2 cores AMD EPYC, 2026-12-13)."""
    out = np.ascontiguousarray(w, dtype=np.float64)
    for axis in range(axes):
        shape = out.shape
        before, n, after = math.prod(shape[:axis]), shape[axis], math.prod(shape[axis + 1:])
        fine = np.empty(shape[:axis] + (2 * n - 1,) + shape[axis + 1:])
        _refine_middle(out.reshape(before, n, after), fine.reshape(before, 2 * n - 1, after))
        out = fine
    return out


@njit(**_JIT)
def _gauss_cells_2d(v, g, points, det):
    """The 4 Gauss points of every cell of slab ``v`` (``(m + 1, n + 1, 2)``) under its bilinear map, and the map's
    Jacobian determinant there: ``points[q, i, j]``, ``det[q, i, j]`` (q = 2 a + b for the nodes ``g[a], g[b]``)."""
    for i in range(v.shape[0] - 1):
        for j in range(v.shape[1] - 1):
            for a in range(2):
                s = g[a]
                for b in range(2):
                    t = g[b]
                    q = 2 * a + b
                    for k in range(2):
                        c00, c10, c01, c11 = v[i, j, k], v[i + 1, j, k], v[i, j + 1, k], v[i + 1, j + 1, k]
                        points[q, i, j, k] = (1 - s) * (1 - t) * c00 + s * (1 - t) * c10 + (1 - s) * t * c01 \
                            + s * t * c11
                    xs = (1 - t) * (v[i + 1, j, 0] - v[i, j, 0]) + t * (v[i + 1, j + 1, 0] - v[i, j + 1, 0])
                    ys = (1 - t) * (v[i + 1, j, 1] - v[i, j, 1]) + t * (v[i + 1, j + 1, 1] - v[i, j + 1, 1])
                    xt = (1 - s) * (v[i, j + 1, 0] - v[i, j, 0]) + s * (v[i + 1, j + 1, 0] - v[i + 1, j, 0])
                    yt = (1 - s) * (v[i, j + 1, 1] - v[i, j, 1]) + s * (v[i + 1, j + 1, 1] - v[i + 1, j, 1])
                    det[q, i, j] = xs * yt - ys * xt


@njit(**_JIT)
def _gauss_cells_3d(v, g, points, det):
    """:func:`_gauss_cells_2d` for a slab of hexahedra under their trilinear maps (8 points, q = 4 a + 2 b + c)."""
    w = np.empty(8)
    dw = np.empty((3, 8))
    for i in range(v.shape[0] - 1):
        for j in range(v.shape[1] - 1):
            for l in range(v.shape[2] - 1):
                for a in range(2):
                    for b in range(2):
                        for c in range(2):
                            xi = (g[a], g[b], g[c])
                            q = 4 * a + 2 * b + c
                            for o in range(8):
                                f = ((o >> 2) & 1, (o >> 1) & 1, o & 1)
                                p = 1.0
                                for k in range(3):
                                    p *= xi[k] if f[k] else 1.0 - xi[k]
                                w[o] = p
                                for k in range(3):
                                    p = 1.0 if f[k] else -1.0
                                    for m in range(3):
                                        if m != k:
                                            p *= xi[m] if f[m] else 1.0 - xi[m]
                                    dw[k, o] = p
                            J = np.zeros((3, 3))
                            for k in range(3):
                                x = 0.0
                                for o in range(8):
                                    x += w[o] * v[i + ((o >> 2) & 1), j + ((o >> 1) & 1), l + (o & 1), k]
                                points[q, i, j, l, k] = x
                                for m in range(3):
                                    y = 0.0
                                    for o in range(8):
                                        y += dw[m, o] * v[i + ((o >> 2) & 1), j + ((o >> 1) & 1), l + (o & 1), k]
                                    J[k, m] = y
                            det[q, i, j, l] = J[0, 0] * (J[1, 1] * J[2, 2] - J[1, 2] * J[2, 1]) \
                                - J[0, 1] * (J[1, 0] * J[2, 2] - J[1, 2] * J[2, 0]) \
                                + J[0, 2] * (J[1, 0] * J[2, 1] - J[1, 1] * J[2, 0])


def gauss_cells(v: np.ndarray, nodes) -> tuple[np.ndarray, np.ndarray]:
    """The compiled Gauss points and Jacobian determinants of :func:`mkgrid.diagnostics.cell_mass_error` for a slab
    of cells ``v`` (vertices ``(m + 1, ..., d)``) and the two 1-D nodes ``nodes``: ``(points, det)`` shaped
    ``(2^d, m, ..., d)`` and ``(2^d, m, ...)``, the points in the order of ``itertools.product(nodes, repeat=d)``."""
    v = np.ascontiguousarray(v, dtype=np.float64)
    d = v.shape[-1]
    cells = tuple(m - 1 for m in v.shape[:-1])
    points, det = np.empty((2**d,) + cells + (d,)), np.empty((2**d,) + cells)
    (_gauss_cells_2d if d == 2 else _gauss_cells_3d)(v, np.asarray(nodes, dtype=np.float64), points, det)
    return points, det


def warm_up() -> None:
    """Load (or compile) every kernel on a one-cell grid."""
    for d in (2, 3):
        v = np.stack(np.meshgrid(*([np.array([0.0, 1.0])] * d), indexing="ij"), axis=-1)
        grid_quality_arrays(v)
        min_corner_jacobian(v, np.ones(d))
    v = np.ascontiguousarray(v[..., :2][:, :, 0])  # a one-cell 2-D grid
    _quality_parallel_2d(v, 1.0)
    diagnose_2d(v, np.ones(2), np.zeros(2), np.ones(2))
    count_outside(v.reshape(-1, 2), np.zeros(2), np.ones(2))
    for d in (2, 3):
        count_nonmonotone(np.broadcast_to(np.eye(d), (2, d, d)).copy(), np.ones((d, d)), True, 1e-10)
    refine_one_sided(np.zeros((4, 4, 2)), 2)
    for d in (2, 3):
        gauss_cells(np.stack(np.meshgrid(*([np.array([0.0, 1.0])] * d), indexing="ij"), axis=-1), (0.25, 0.75))
