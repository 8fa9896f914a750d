r"""Compiled (numba) assembly of the stencil operator straight into CSR storage.

:func:`structure` builds the CSR sparsity of the reflected stencil of
:func:`mkgrid.stencils.offsets` (the structure the NumPy builder of
:func:`mkgrid.stencils.pattern` gives: columns sorted within each row, the
columns that even reflection folds together merged) and the position of each
row's diagonal entry, in parallel: one pass counts the entries of each grid
line along the last axis, a prefix sum over the lines places them, a second
pass fills them.  The index arrays are int32 whenever the number of rows and
of entries fit (SciPy's own choice), so a ``csr_matrix`` built on them shares
them instead of converting them.

:func:`operator_data` writes the CSR values of :math:`L_A` (+ drift, + shift,
the pinned diagonal doubled) from the controls, one row at a time, in
parallel: per row it computes the coefficients of
:func:`mkgrid.stencils.operator_coefficients` by the same floating-point
operations in the same order (no fused multiply-adds: numba compiles without
fast-math) and adds those that reflection folds into one column in the order
:meth:`mkgrid.stencils.StencilPattern.assemble` adds them (by offset), so the
two matrices agree bit for bit (up to the sign of zero entries).  No
per-offset temporary of the grid's size is formed.

Why tables: the column of offset :math:`o` at vertex :math:`i` is
:math:`i + \sum_k g_k(o_k) s_k` (strides :math:`s_k`) with
:math:`g_k(o) = o` where :math:`1 \le i_k \le N_k - 1`, :math:`|o|` where
:math:`i_k = 0` and :math:`-|o|` where :math:`i_k = N_k` (the even reflection;
any :math:`N_k \ge 1`).  So a row's layout relative to its own index -- the
sorted merged columns, where each offset lands, the diagonal -- depends only
on the face state of each coordinate (inside, low, high): :math:`3^d` layouts,
computed once per grid by :func:`_layout`.  Every row then costs a table
look-up, no reflection, sort or search.

Imported only when numba is installed.
"""

from __future__ import annotations

from functools import lru_cache
from itertools import product

import numpy as np
from numba import njit, prange

__all__ = ["INT32_MAX", "index_dtype", "structure", "fold_maps", "operator_data", "stencil_codes", "stencil_data",
           "warm_up"]

#: the largest row / entry count of int32 index arrays (SciPy's own limit)
INT32_MAX = int(np.iinfo(np.int32).max)


def index_dtype(n: int, nnz: int, limit: int = INT32_MAX) -> np.dtype:
    """int32 when ``n`` rows and ``nnz`` entries fit (``<= limit``), else int64: the dtype SciPy keeps as given."""
    return np.dtype(np.int32) if max(int(n), int(nnz)) <= limit else np.dtype(np.int64)


def _layout(cells, offs):
    """``cells, n, tables`` of the grid: the row layout of each face state (see the module docstring).

    A state is ``sum_k s_k 3**k`` with ``s_k`` 0 inside, 1 on the low, 2 on the
    high face of axis ``k``.  ``tables`` holds, per state: ``count`` (distinct
    columns), ``cols`` (them, sorted, relative to the row; padded),
    ``slot`` (where offset ``j`` lands), ``first`` (whether ``j`` is the first
    offset of its column), ``order`` (the offsets sorted by column, then
    offset), ``centre`` (the diagonal's position); and ``weights`` (``3**k``).
    Cached per grid and stencil (the tables cost about a millisecond in 3-D,
    more than a small grid's assembly); the arrays are read-only.
    """
    offs = np.asarray(offs)
    return _tables(tuple(int(c) for c in cells), offs.astype(np.int64).tobytes(), offs.shape)


def _reflected_offsets(offs: np.ndarray, d: int):
    """Each boundary state of a row (per axis: interior 0, lower face 1, upper face 2; ``state`` = the base-3
    number) with the stencil offsets reflected into the grid there: the offsets' component along a face's normal
    points inwards."""
    for faces in product(range(3), repeat=d):
        g = offs.copy()
        for k, f in enumerate(faces):
            if f:
                g[:, k] = np.abs(g[:, k]) * (1 if f == 1 else -1)
        yield sum(f * 3**k for k, f in enumerate(faces)), g


@lru_cache(maxsize=16)
def _tables(cells, offs_bytes, offs_shape):
    cells = np.array(cells, dtype=np.int64)
    offs = np.frombuffer(offs_bytes, dtype=np.int64).reshape(offs_shape)
    d, n_off = cells.size, offs.shape[0]
    shape = cells + 1
    strides = np.ones(d, dtype=np.int64)
    for k in range(d - 2, -1, -1):
        strides[k] = strides[k + 1] * shape[k + 1]
    n_states = 3**d
    count = np.zeros(n_states, dtype=np.int64)
    cols = np.zeros((n_states, n_off), dtype=np.int64)
    slot = np.zeros((n_states, n_off), dtype=np.int64)
    first = np.zeros((n_states, n_off), dtype=np.bool_)
    order = np.zeros((n_states, n_off), dtype=np.int64)
    centre = np.zeros(n_states, dtype=np.int64)
    for state, g in _reflected_offsets(offs, d):
        rel = g @ strides
        uniq, first_j = np.unique(rel, return_index=True)
        count[state] = uniq.size
        cols[state, :uniq.size] = uniq
        slot[state] = np.searchsorted(uniq, rel)
        first[state, first_j] = True
        order[state] = np.argsort(rel, kind="stable")
        centre[state] = slot[state, 0]
    weights = 3 ** np.arange(d, dtype=np.int64)
    tables = (count, cols, slot, first, order, centre, weights)
    for a in (cells,) + tables:
        a.setflags(write=False)
    return cells, int(np.prod(shape)), tables


@njit(cache=True)
def _line_state(line, cells, weights):
    """Face state of the first ``d - 1`` coordinates of grid line ``line`` (along the last axis)."""
    d = cells.shape[0]
    rem = line
    state = 0
    for k in range(d - 2, -1, -1):
        m = cells[k] + 1
        c = rem % m
        rem //= m
        if c == 0:
            state += weights[k]
        elif c == cells[k]:
            state += 2 * weights[k]
    return state


@njit(cache=True, inline="always")
def _row_state(outer, i, m, last):
    """State of row ``i`` of a line of ``m`` rows (``last``: the last axis' weight)."""
    if i == 0:
        return outer + last
    if i == m - 1:
        return outer + 2 * last
    return outer


# ---------------------------------------------------------------------------------------------------------------
# structure


@njit(cache=True, parallel=True)
def _line_counts(cells, count, weights, counts):
    """Entries per line: the two end rows on the last axis' faces, the others inside it."""
    m = cells[cells.shape[0] - 1] + 1
    last = weights[cells.shape[0] - 1]
    for line in prange(counts.shape[0]):
        outer = _line_state(line, cells, weights)
        counts[line] = count[outer + last] + count[outer + 2 * last] + (m - 2) * count[outer]


@njit(cache=True)
def _line_starts(counts, starts):
    """Exclusive prefix sum: ``starts[line]`` the first entry of each line, ``starts[-1]`` the total."""
    s = 0
    for line in range(counts.shape[0]):
        starts[line] = s
        s += counts[line]
    starts[counts.shape[0]] = s


@njit(cache=True, parallel=True)
def _fill_structure(cells, count, cols, centre, weights, starts, indptr, indices, diagonal):
    """Second pass: row pointers, sorted merged columns and diagonal positions of every row."""
    m = cells[cells.shape[0] - 1] + 1
    last = weights[cells.shape[0] - 1]
    n_lines = starts.shape[0] - 1
    for line in prange(n_lines):
        outer = _line_state(line, cells, weights)
        ptr = starts[line]
        for i in range(m):
            row = line * m + i
            state = _row_state(outer, i, m, last)
            indptr[row] = ptr
            for a in range(count[state]):
                indices[ptr + a] = row + cols[state, a]
            diagonal[row] = ptr + centre[state]
            ptr += count[state]
    indptr[indptr.shape[0] - 1] = starts[n_lines]


def structure(cells, offs, limit: int = INT32_MAX):
    """``indptr, indices, diagonal`` of the reflected stencil ``offs`` on a grid of ``cells`` cells per axis.

    The index dtype is :func:`index_dtype` of the row and entry counts
    (``limit`` lowers the int32 threshold, for tests).  The values are those of
    the NumPy builder of :func:`mkgrid.stencils.pattern`.
    """
    cells, n, (count, cols, _, _, _, centre, weights) = _layout(cells, offs)
    n_lines = n // int(cells[-1] + 1)
    counts = np.empty(n_lines, dtype=np.int64)
    _line_counts(cells, count, weights, counts)
    starts = np.empty(n_lines + 1, dtype=np.int64)
    _line_starts(counts, starts)
    nnz = int(starts[-1])
    dt = index_dtype(n, nnz, limit)
    indptr = np.empty(n + 1, dtype=dt)
    indices = np.empty(nnz, dtype=dt)
    diagonal = np.empty(n, dtype=dt)
    _fill_structure(cells, count, cols, centre, weights, starts, indptr, indices, diagonal)
    return indptr, indices, diagonal


# ---------------------------------------------------------------------------------------------------------------
# the maps of StencilPattern.assemble (built on demand only)


@njit(cache=True, parallel=True)
def _fill_folds(cells, cols, slot, order, weights, indptr, gather, extra_slot, extra_src):
    n_off = slot.shape[1]
    m = cells[cells.shape[0] - 1] + 1
    last = weights[cells.shape[0] - 1]
    n = indptr.shape[0] - 1
    for line in prange(n // m):
        outer = _line_state(line, cells, weights)
        for i in range(m):
            row = line * m + i
            state = _row_state(outer, i, m, last)
            ptr = np.int64(indptr[row])
            # the rows before this one fold n_off - (their entries) offsets each
            ex = row * n_off - ptr
            prev = -1
            for a in range(n_off):
                j = order[state, a]
                s = slot[state, j]
                if s != prev:
                    gather[ptr + s] = j * n + row
                    prev = s
                else:
                    extra_slot[ex] = ptr + s
                    extra_src[ex] = j * n + row
                    ex += 1


def fold_maps(cells, offs, indptr):
    """``gather, extra_slot, extra_src`` of :class:`mkgrid.stencils.StencilPattern` from the row pointers.

    The values of the NumPy builder: per CSR entry the offset-major flat index
    (``offset * n + row``) of its first contribution; the further
    contributions (entry, source) in row, column, offset order.
    """
    cells, n, (_, cols, slot, _, order, _, weights) = _layout(cells, offs)
    nnz = int(indptr[-1])
    gather = np.empty(nnz, dtype=np.int64)
    n_extra = n * slot.shape[1] - nnz
    extra_slot = np.empty(n_extra, dtype=np.int64)
    extra_src = np.empty(n_extra, dtype=np.int64)
    _fill_folds(cells, cols, slot, order, weights, indptr, gather, extra_slot, extra_src)
    return gather, extra_slot, extra_src


# ---------------------------------------------------------------------------------------------------------------
# values
#
# The coefficients of one vertex are computed in scalars (unrolled for d = 2 and d = 3: small arrays would live in
# memory) by the operations of mkgrid.stencils.operator_coefficients, in its order.  _put2 / _put3 store offset j's
# coefficient at out[base + rank[j]]: straight into the row's CSR values for a row inside the grid (all offsets
# distinct), into a scratch array (rank = identity) for a row on a face, whose offsets are then merged.


@njit(cache=True, inline="always")
def _pair(a, inv):
    """``ap, am, mag`` of one pair: ``np.maximum(+-a, 0.0) * inv`` (NaN propagates) and their sum."""
    ap = (0.0 if a <= 0.0 else a) * inv
    am = (0.0 if a >= 0.0 else -a) * inv
    return ap, am, ap + am


@njit(cache=True, inline="always")
def _drift(ck, plus, minus, centre, mode, two_h, h):
    """The drift rule on one axis (``mode`` 0 upwind, 1 hybrid, 2 central): new ``plus, minus, centre``, and 1
    where it upwinded a drift (else 0: a zero drift gives the central values either way)."""
    half = abs(ck) / two_h
    # hybrid: central where it keeps the off-diagonal signs, upwind elsewhere
    if mode == 2 or (mode == 1 and plus + half <= 0 and minus + half <= 0):
        return plus + ck / two_h, minus + -ck / two_h, centre + 0.0, 0
    upwinded = 0 if ck == 0.0 else 1
    return plus + (0.0 if ck >= 0.0 else ck) / h, minus + -(0.0 if ck <= 0.0 else ck) / h, centre + 2.0 * half, upwinded


@njit(cache=True, inline="always")
def _central_axis(t, centre, plus, minus):
    """A central correction's diagonal entry ``t = C_kk / h_k^2`` on axis k (stencils._add_central's order)."""
    return centre + 2.0 * t, plus - t, minus - t


@njit(cache=True, inline="always")
def _central_pair(c, inv, corner_plus, corner_minus):
    """A central correction's pair entry ``c = C_kl``: 2 c times the mean of the two cross differences, on the
    corners along e_k + e_l (``corner_plus``) and e_k - e_l (``corner_minus``) only."""
    q = 0.5 * c * inv
    return corner_plus + -q, corner_minus + q


@njit(cache=True, inline="always")
def _put2(out, base, rank, C, crow, D, row, has_drift, mode, inv_pair, hk2, two_h, hs, X, xrow):
    ap, am, mag = _pair(C[crow, 0, 1], inv_pair[0])
    absum0 = 0.0 + mag
    absum1 = 0.0 + mag
    centre = 0.0 - 2.0 * mag
    diag0 = C[crow, 0, 0] / hk2[0]
    p0 = m0 = absum0 - diag0
    centre += 2.0 * diag0
    diag1 = C[crow, 1, 1] / hk2[1]
    p1 = m1 = absum1 - diag1
    centre += 2.0 * diag1
    up = 0
    if has_drift:
        p0, m0, centre, u0 = _drift(D[row, 0], p0, m0, centre, mode, two_h[0], hs[0])
        p1, m1, centre, u1 = _drift(D[row, 1], p1, m1, centre, mode, two_h[1], hs[1])
        up = u0 + u1
    cp, cm = -ap, -am
    if xrow >= 0:
        centre, p0, m0 = _central_axis(X[xrow, 0, 0] / hk2[0], centre, p0, m0)
        centre, p1, m1 = _central_axis(X[xrow, 1, 1] / hk2[1], centre, p1, m1)
        cp, cm = _central_pair(X[xrow, 0, 1], inv_pair[0], cp, cm)
    out[base + rank[0]] = centre
    out[base + rank[1]] = p0
    out[base + rank[2]] = m0
    out[base + rank[3]] = p1
    out[base + rank[4]] = m1
    out[base + rank[5]] = cp
    out[base + rank[6]] = cp
    out[base + rank[7]] = cm
    out[base + rank[8]] = cm
    return up


@njit(cache=True, inline="always")
def _put3(out, base, rank, C, crow, D, row, has_drift, mode, inv_pair, hk2, two_h, hs, X, xrow):
    ap01, am01, mag01 = _pair(C[crow, 0, 1], inv_pair[0])
    ap02, am02, mag02 = _pair(C[crow, 0, 2], inv_pair[1])
    ap12, am12, mag12 = _pair(C[crow, 1, 2], inv_pair[2])
    # absum[k] += mag, centre -= 2 * mag, pair by pair
    absum0 = (0.0 + mag01) + mag02
    absum1 = (0.0 + mag01) + mag12
    absum2 = (0.0 + mag02) + mag12
    centre = ((0.0 - 2.0 * mag01) - 2.0 * mag02) - 2.0 * mag12
    diag0 = C[crow, 0, 0] / hk2[0]
    p0 = m0 = absum0 - diag0
    centre += 2.0 * diag0
    diag1 = C[crow, 1, 1] / hk2[1]
    p1 = m1 = absum1 - diag1
    centre += 2.0 * diag1
    diag2 = C[crow, 2, 2] / hk2[2]
    p2 = m2 = absum2 - diag2
    centre += 2.0 * diag2
    up = 0
    if has_drift:
        p0, m0, centre, u0 = _drift(D[row, 0], p0, m0, centre, mode, two_h[0], hs[0])
        p1, m1, centre, u1 = _drift(D[row, 1], p1, m1, centre, mode, two_h[1], hs[1])
        p2, m2, centre, u2 = _drift(D[row, 2], p2, m2, centre, mode, two_h[2], hs[2])
        up = u0 + u1 + u2
    cp01, cm01, cp02, cm02, cp12, cm12 = -ap01, -am01, -ap02, -am02, -ap12, -am12
    if xrow >= 0:
        centre, p0, m0 = _central_axis(X[xrow, 0, 0] / hk2[0], centre, p0, m0)
        centre, p1, m1 = _central_axis(X[xrow, 1, 1] / hk2[1], centre, p1, m1)
        centre, p2, m2 = _central_axis(X[xrow, 2, 2] / hk2[2], centre, p2, m2)
        cp01, cm01 = _central_pair(X[xrow, 0, 1], inv_pair[0], cp01, cm01)
        cp02, cm02 = _central_pair(X[xrow, 0, 2], inv_pair[1], cp02, cm02)
        cp12, cm12 = _central_pair(X[xrow, 1, 2], inv_pair[2], cp12, cm12)
    out[base + rank[0]] = centre
    out[base + rank[1]] = p0
    out[base + rank[2]] = m0
    out[base + rank[3]] = p1
    out[base + rank[4]] = m1
    out[base + rank[5]] = p2
    out[base + rank[6]] = m2
    out[base + rank[7]] = cp01
    out[base + rank[8]] = cp01
    out[base + rank[9]] = cm01
    out[base + rank[10]] = cm01
    out[base + rank[11]] = cp02
    out[base + rank[12]] = cp02
    out[base + rank[13]] = cm02
    out[base + rank[14]] = cm02
    out[base + rank[15]] = cp12
    out[base + rank[16]] = cp12
    out[base + rank[17]] = cm12
    out[base + rank[18]] = cm12
    return up


@njit(cache=True, inline="always")
def _put(out, base, rank, C, crow, D, row, has_drift, mode, inv_pair, hk2, two_h, hs, X, xrow):
    """Offset j's coefficient at vertex ``row`` (controls ``C[crow]``, drift ``D[row]``, the central correction
    ``X[xrow]`` where ``xrow >= 0``) into ``out[base + rank[j]]``; returns on how many axes the drift upwinded."""
    if C.shape[1] == 2:
        return _put2(out, base, rank, C, crow, D, row, has_drift, mode, inv_pair, hk2, two_h, hs, X, xrow)
    return _put3(out, base, rank, C, crow, D, row, has_drift, mode, inv_pair, hk2, two_h, hs, X, xrow)


@njit(cache=True, parallel=True)
def _fill_data(cells, slot, first, weights, indptr, diagonal, controls, drift, has_drift, mode, inv_pair, hk2,
               two_h, hs, shift, pin, rows, corrections, data):
    n_off = slot.shape[1]
    m = cells[cells.shape[0] - 1] + 1
    last = weights[cells.shape[0] - 1]
    n = indptr.shape[0] - 1
    inside = slot[0]
    for line in prange(n // m):
        coef = np.empty(n_off)
        iota = np.arange(n_off)
        outer = _line_state(line, cells, weights)
        r = np.searchsorted(rows, line * m)
        for i in range(m):
            row = line * m + i
            state = _row_state(outer, i, m, last)
            ptr = np.int64(indptr[row])
            # the central correction of the row, ``corrections[xrow]``, where ``rows`` (sorted) has it
            xrow = -1
            if r < rows.shape[0] and rows[r] == row:
                xrow = r
                r += 1
            if state == 0:
                _put(data, ptr, inside, controls, row, drift, row, has_drift, mode, inv_pair, hk2, two_h, hs,
                     corrections, xrow)
            else:
                # on a face: each offset into its merged column in offset order, the first by assignment (the
                # order of StencilPattern.assemble: the gather, then np.add.at)
                _put(coef, 0, iota, controls, row, drift, row, has_drift, mode, inv_pair, hk2, two_h, hs,
                     corrections, xrow)
                for j in range(n_off):
                    if first[state, j]:
                        data[ptr + slot[state, j]] = coef[j]
                    else:
                        data[ptr + slot[state, j]] += coef[j]
            if shift != 0.0:
                data[diagonal[row]] += shift
            if row == pin:
                data[diagonal[row]] *= 2.0


#: the drift discretisations, in the order of the compiled kernels' ``mode``
_SCHEMES = ("upwind", "hybrid", "central")


def operator_data(cells, offs, indptr, diagonal, controls, hs, drift=None, scheme="upwind", shift=0.0, pin=None,
                  out=None, central=None):
    """CSR values of :math:`L_A` (+ drift) + ``shift`` on the diagonal, the diagonal of row ``pin`` doubled.

    ``controls`` is ``(n, d, d)``, ``drift`` ``(n, d)`` or ``None``, ``hs`` the
    per-axis spacing (float array); ``indptr`` and ``diagonal`` those of
    :func:`structure`.  ``scheme`` is read only with a drift (as
    :func:`~mkgrid.stencils.operator_coefficients` does).  ``out``: a float
    array of ``indptr[-1]`` values to write them into (every entry is written),
    else a new one.  ``central``: ``(rows, C)``, a correction applied with the
    central second differences at the sorted flat ``rows``
    (:func:`~mkgrid.stencils.operator_coefficients`), or ``None``.
    """
    cells, n, (_, _, slot, first, _, _, weights) = _layout(cells, offs)
    d = cells.size
    if d not in (2, 3):
        raise ValueError(f"the compiled assembly is for 2-D and 3-D grids, got {d} axes")
    if controls.shape != (n, d, d):
        raise ValueError(f"controls must have shape {(n, d, d)}, got {controls.shape}")
    controls = np.ascontiguousarray(controls, dtype=np.float64)
    if drift is not None:
        if scheme not in _SCHEMES:
            raise ValueError(f"scheme must be one of {', '.join(map(repr, _SCHEMES))}, got {scheme!r}")
        if drift.shape != (n, d):
            raise ValueError(f"drift must have shape {(n, d)}, got {drift.shape}")
        drift = np.ascontiguousarray(drift, dtype=np.float64)
    else:
        drift = np.zeros((1, d))
    # the spacing's constants as operator_coefficients forms them (NumPy scalar arithmetic)
    inv_pair = np.array([1.0 / (hs[k] * hs[l]) for k in range(d) for l in range(k + 1, d)], dtype=np.float64)
    hk2 = np.array([hs[k] ** 2 for k in range(d)], dtype=np.float64)
    two_h = np.array([2 * hs[k] for k in range(d)], dtype=np.float64)
    hs = np.array([hs[k] for k in range(d)], dtype=np.float64)
    pin = -1 if pin is None else int(pin)
    if not -1 <= pin < n:
        raise ValueError(f"pin must be a row index in [0, {n}), got {pin}")
    if out is not None and (out.shape != (int(indptr[-1]),) or out.dtype != np.float64 or not out.flags.c_contiguous):
        raise ValueError(f"out must be a contiguous float array of {int(indptr[-1])} values")
    rows, corrections = _row_arrays(central, d)
    data = np.empty(int(indptr[-1])) if out is None else out
    _fill_data(cells, slot, first, weights, indptr, diagonal, controls, drift, drift.shape[0] == n,
               _SCHEMES.index(scheme) if drift.shape[0] == n else 0, inv_pair, hk2, two_h, hs, float(shift), pin,
               rows, corrections, data)
    return data


def _row_arrays(pair, d: int):
    """``(rows, matrices)`` given for a few rows (a central correction, or controls that replace a row's) as the
    kernels take them: sorted int64 rows and ``(m, d, d)`` floats, both contiguous; empty for ``None``."""
    if pair is None:
        return np.zeros(0, dtype=np.int64), np.zeros((0, d, d))
    rows = np.ascontiguousarray(pair[0], dtype=np.int64)
    return rows, np.ascontiguousarray(pair[1], dtype=np.float64).reshape(rows.size, d, d)


# ---------------------------------------------------------------------------------------------------------------
# values in the stencil format of mkgrid._vcycle.StencilHierarchy
#
# Row i holds the coefficient of each displacement code (9 dx + 3 dy + dz + 13 on the grid embedded in 3-D, leading
# axes of one vertex) at vals[i m + position of the code]: the layout StencilHierarchy converts a CSR matrix into.
# Assembling into it directly spares the CSR values (and the pattern's index arrays): one array per matrix, which
# is the multigrid hierarchy's finest level and the Krylov operator at once.


def stencil_codes(d: int, offs) -> np.ndarray:
    """The sorted codes of the stencil ``offs`` on a ``d``-dimensional grid (the codes of its finest level)."""
    offs = np.asarray(offs, dtype=np.int64)
    full = np.zeros((offs.shape[0], 3), dtype=np.int64)
    full[:, 3 - d:] = offs
    return np.unique(9 * full[:, 0] + 3 * full[:, 1] + full[:, 2] + 13)


@lru_cache(maxsize=16)
def _stencil_tables(d, offs_bytes, offs_shape):
    """Per face state (as :func:`_tables`) and offset: the position of its reflected displacement's code among
    :func:`stencil_codes`, and whether it is the first offset of that position; and the centre's position."""
    offs = np.frombuffer(offs_bytes, dtype=np.int64).reshape(offs_shape)
    codes = stencil_codes(d, offs)
    n_states, n_off = 3**d, offs.shape[0]
    cpos = np.zeros((n_states, n_off), dtype=np.int64)
    first = np.zeros((n_states, n_off), dtype=np.bool_)
    for state, g in _reflected_offsets(offs, d):
        full = np.zeros((n_off, 3), dtype=np.int64)
        full[:, 3 - d:] = g
        pos = np.searchsorted(codes, 9 * full[:, 0] + 3 * full[:, 1] + full[:, 2] + 13)
        cpos[state] = pos
        _, first_j = np.unique(pos, return_index=True)
        first[state, first_j] = True
    centre = int(np.searchsorted(codes, 13))
    for a in (codes, cpos, first):
        a.setflags(write=False)
    return codes, cpos, first, centre


@njit(cache=True, inline="always")
def _stencil_row(row, outer, i, mlen, last, r, cpos, first, m, centre, controls, rows, row_controls, central,
                 drift, has_drift, mode, inv_pair, hk2, two_h, hs, shift, pin, coef, iota, vals):
    """Row ``row``'s values into ``vals`` (``m``); returns the position in ``rows`` after it (``r`` the first
    position not before it) and on how many axes the row's drift upwinded."""
    n_off = cpos.shape[1]
    state = _row_state(outer, i, mlen, last)
    # the controls of the row: its own, or the ones given for the rows ``rows`` (sorted), or its own with those
    # added as the central correction; one call of the inlined _put (each call is a copy of it to compile)
    C, crow, xrow = controls, row, -1
    if r < rows.shape[0] and rows[r] == row:
        if central:
            xrow = r
        else:
            C, crow = row_controls, r
        r += 1
    up = _put(coef, 0, iota, C, crow, drift, row, has_drift, mode, inv_pair, hk2, two_h, hs, row_controls, xrow)
    if state == 0:
        for j in range(n_off):
            vals[cpos[0, j]] = coef[j]
    else:  # folded into merged columns in offset order, as operator_data does; the others are zero
        for a in range(m):
            vals[a] = 0.0
        for j in range(n_off):
            if first[state, j]:
                vals[cpos[state, j]] = coef[j]
            else:
                vals[cpos[state, j]] += coef[j]
    if shift != 0.0:
        vals[centre] += shift
    if row == pin:
        vals[centre] *= 2.0
    return r, up


@njit(cache=True, parallel=True)
def _fill_stencil(cells, cpos, first, weights, m, centre, controls, rows, row_controls, central, drift, has_drift,
                  mode, inv_pair, hk2, two_h, hs, shift, pin, out, compare, flags):
    n_off = cpos.shape[1]
    mlen = cells[cells.shape[0] - 1] + 1
    last = weights[cells.shape[0] - 1]
    n = out.shape[0] // m
    n_lines = n // mlen
    differ = np.zeros(n_lines, dtype=np.int64)
    for line in prange(n_lines):
        coef = np.empty(n_off)
        vals = np.empty(m)
        iota = np.arange(n_off)
        outer = _line_state(line, cells, weights)
        r = np.searchsorted(rows, line * mlen)
        count = 0
        for i in range(mlen):
            row = line * mlen + i
            r, up = _stencil_row(row, outer, i, mlen, last, r, cpos, first, m, centre, controls, rows, row_controls,
                                 central, drift, has_drift, mode, inv_pair, hk2, two_h, hs, shift, pin, coef, iota,
                                 vals)
            base = row * m
            if compare:
                for a in range(m):
                    if out[base + a] != vals[a]:
                        count += 1
                        if flags.size:
                            flags[row] = 1
                        break
            else:
                count += up > 0
                for a in range(m):
                    out[base + a] = vals[a]
        differ[line] = count
    return differ.sum()


@njit(cache=True, parallel=True)
def _fill_stencil_rows(cells, cpos, first, weights, m, centre, controls, rows, row_controls, central, drift,
                       has_drift, mode, inv_pair, hk2, two_h, hs, shift, pin, select, out):
    """:func:`_fill_stencil`'s values of the rows ``select`` (sorted) only, row ``select[s]`` at ``out[s m:]``."""
    n_off = cpos.shape[1]
    mlen = cells[cells.shape[0] - 1] + 1
    last = weights[cells.shape[0] - 1]
    for s in prange(select.size):
        coef = np.empty(n_off)
        vals = np.empty(m)
        iota = np.arange(n_off)
        row = select[s]
        line = row // mlen
        outer = _line_state(line, cells, weights)
        r = np.searchsorted(rows, row)
        _stencil_row(row, outer, row - line * mlen, mlen, last, r, cpos, first, m, centre, controls, rows,
                     row_controls, central, drift, has_drift, mode, inv_pair, hk2, two_h, hs, shift, pin, coef, iota,
                     vals)
        for a in range(m):
            out[s * m + a] = vals[a]


def stencil_data(cells, offs, controls, hs, drift=None, scheme="upwind", shift=0.0, pin=None, rows=None,
                 row_controls=None, out=None, compare=False, central=False, flags=None, select=None):
    """The values of :func:`operator_data`'s matrix in the stencil format: ``(n * m,)``, row ``i``'s coefficient
    of code ``stencil_codes(d, offs)[a]`` at ``i m + a`` (zero where the row has no such neighbour).

    Equal to ``StencilHierarchy``'s conversion of :func:`operator_data`'s CSR matrix (up to the sign of zero
    entries).  ``rows`` (sorted flat indices) and ``row_controls`` (``(len(rows), d, d)``) replace the controls of
    those rows (a correction at a few rows without a copy of all the controls); with ``central`` they are added
    to them as :func:`operator_data`'s central correction instead.  With ``compare``, ``flags`` (uint8, one per
    row, zeros) gets a one at each row that differs.  ``select`` (sorted flat rows): the values of those rows only,
    ``(len(select) * m,)``, returned with ``differ`` 0 (``out`` and ``compare`` not read).  ``out`` receives the
    values
    (default a new array); with ``compare`` nothing is written and the rows whose values differ from ``out``'s are
    counted.

    Returns
    -------
    out : ndarray
    differ : int
        With ``compare``, the number of rows that differ from ``out``; else the number of rows whose drift took
        the upwind branch on some axis (every row with a drift under ``"upwind"``, none under ``"central"``):
        where it is zero, the ``"hybrid"`` values are the ``"central"`` ones, bit for bit.
    """
    cells_a, n, (_, _, _, _, _, _, weights) = _layout(cells, offs)
    d = cells_a.size
    offs = np.asarray(offs, dtype=np.int64)
    codes, cpos, first, centre = _stencil_tables(d, offs.tobytes(), offs.shape)
    m = codes.size
    if d not in (2, 3):
        raise ValueError(f"the compiled assembly is for 2-D and 3-D grids, got {d} axes")
    controls = np.ascontiguousarray(controls.reshape(n, d, d), dtype=np.float64)
    if drift is not None:
        if scheme not in _SCHEMES:
            raise ValueError(f"scheme must be one of {', '.join(map(repr, _SCHEMES))}, got {scheme!r}")
        drift = np.ascontiguousarray(drift.reshape(n, d), dtype=np.float64)
    else:
        drift = np.zeros((1, d))
    rows, row_controls = _row_arrays(None if rows is None else (rows, row_controls), d)
    inv_pair = np.array([1.0 / (hs[k] * hs[l]) for k in range(d) for l in range(k + 1, d)], dtype=np.float64)
    hk2 = np.array([hs[k] ** 2 for k in range(d)], dtype=np.float64)
    two_h = np.array([2 * hs[k] for k in range(d)], dtype=np.float64)
    hs = np.array([hs[k] for k in range(d)], dtype=np.float64)
    pin = -1 if pin is None else int(pin)
    has_drift, mode = drift.shape[0] == n, _SCHEMES.index(scheme) if drift.shape[0] == n else 0
    if select is not None:
        select = np.ascontiguousarray(select, dtype=np.int64)
        values = np.empty(select.size * m)
        _fill_stencil_rows(cells_a, cpos, first, weights, m, centre, controls, rows, row_controls, bool(central), drift,
                           has_drift, mode, inv_pair, hk2, two_h, hs, float(shift), pin, select, values)
        return values, 0
    if out is None:
        if compare:
            raise ValueError("compare needs the values to compare with (out)")
        out = np.empty(n * m)
    if out.shape != (n * m,) or out.dtype != np.float64:
        raise ValueError(f"out must be a float64 array of {n * m} values")
    if flags is None:
        flags = np.zeros(0, dtype=np.uint8)
    elif flags.shape != (n,) or flags.dtype != np.uint8:
        raise ValueError(f"flags must be a uint8 array of {n} values")
    differ = _fill_stencil(cells_a, cpos, first, weights, m, centre, controls, rows, row_controls, bool(central),
                           drift, has_drift, mode, inv_pair, hk2, two_h, hs, float(shift), pin, out, bool(compare),
                           flags)
    return out, int(differ)


def warm_up() -> None:
    """Load (or compile, the first time on a machine) the kernels on tiny inputs (read-only int32 structure)."""
    from .stencils import offsets

    for d in (2, 3):
        cells = np.full(d, 2, dtype=np.int64)
        indptr, indices, diagonal = structure(cells, offsets(d))
        for a in (indptr, indices, diagonal):
            a.setflags(write=False)
        n = indptr.size - 1
        A = np.broadcast_to(np.eye(d), (n, d, d))
        for drift in (None, np.zeros((n, d))):
            operator_data(cells, offsets(d), indptr, diagonal, A, np.ones(d), drift, "hybrid", 1.0, 0,
                          central=(np.arange(1), A[:1]))
            out, _ = stencil_data(cells, offsets(d), A, np.ones(d), drift, "hybrid", 1.0, 0, np.arange(1), A[:1])
            stencil_data(cells, offsets(d), A, np.ones(d), drift, "central", 1.0, 0, np.arange(1), A[:1], out=out,
                         compare=True, central=True, flags=np.zeros(n, dtype=np.uint8))
            stencil_data(cells, offsets(d), A, np.ones(d), drift, "central", 1.0, 0, np.arange(1), A[:1],
                         central=True, select=np.arange(2))
