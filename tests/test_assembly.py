"""The compiled operator assembly (mkgrid._assembly, StencilPattern.operator) against the NumPy reference."""

import importlib.util
import zlib
from types import SimpleNamespace

import numpy as np
import pytest

from mkgrid import stencils
from mkgrid.density import Density
from mkgrid.grid import Grid
from mkgrid.solvers.problem import Problem
from mkgrid.stencils import apply_operator, offsets, operator_coefficients, pattern

pytestmark = pytest.mark.skipif(importlib.util.find_spec("numba") is None,
                                reason="numba is not installed (pip install numba)")

# cells per axis: square and unequal, with 1 and 2 cells on an axis (where reflection merges many columns)
CELLS = [(5, 3), (4, 6, 3), (1, 3), (2, 1), (1, 1), (2, 2), (7, 2), (1, 2, 1), (2, 2, 2), (3, 1, 4), (1, 1, 1)]


def _grid(cells):
    """What a StencilPattern needs of a grid, for any cell counts (Grid itself asks for at least 2 per axis)."""
    shape = tuple(c + 1 for c in cells)
    return SimpleNamespace(cells=tuple(cells), dim=len(cells), shape=shape, size=int(np.prod(shape)))


def _patterns(cells):
    g = _grid(cells)
    return g, stencils._build(g, "numba"), stencils._build(g, "numpy")


def _controls(rng, shape, d, dominant=False):
    """Random symmetric controls with a positive diagonal (diagonally dominant: monotone stencils, if asked)."""
    B = rng.normal(size=shape + (d, d))
    A = 0.5 * (B + np.swapaxes(B, -1, -2))
    diag = rng.uniform(0.2, 2.0, shape + (d,))
    if dominant:
        diag = diag + np.abs(A).sum(axis=-1)
    idx = np.arange(d)
    A[..., idx, idx] = diag
    return A


def _drift(rng, shape, d, h):
    # |c| / (2 h) comparable to the axis coefficients ~ 1 / h^2: both the central and the upwind rule are taken
    return rng.normal(size=shape + (d,)) * rng.choice([0.1, 3.0], size=shape + (d,)) / np.asarray(h)


def _reference(pat, A, h, drift, scheme, shift, pin):
    """Today's Problem.matrix: operator_coefficients + assemble, the shift on the diagonal, the pin doubled."""
    K = pat.assemble(operator_coefficients(A, h, drift, scheme))
    if shift:
        K.data[pat.diagonal] += shift
    if pin is not None:
        K.data[pat.diagonal[pin]] *= 2.0
    return K


def _assert_same(K, K0):
    assert np.array_equal(K.indptr, K0.indptr) and np.array_equal(K.indices, K0.indices)
    # rounding-level agreement per row (relative to the row's largest entry) ...
    scale = np.maximum.reduceat(np.abs(K0.data), K0.indptr[:-1])
    rows = np.repeat(np.arange(K0.shape[0]), np.diff(K0.indptr))
    assert np.all(np.abs(K.data - K0.data) <= 1e-14 * scale[rows])
    # ... and in fact bit for bit: the same operations in the same order
    assert np.array_equal(K.data, K0.data)


@pytest.mark.parametrize("cells", CELLS)
def test_structure_equals_numpy_builder(cells):
    d = len(cells)
    from mkgrid._assembly import fold_maps, structure

    ref = stencils._numpy_arrays(cells)
    indptr, indices, diagonal = structure(cells, offsets(d))
    assert indptr.dtype == indices.dtype == diagonal.dtype == np.int32
    for name, a, b in (("indptr", indptr, ref[0]), ("indices", indices, ref[1]), ("diagonal", diagonal, ref[5])):
        assert np.array_equal(a, b), name
    # the maps of assemble, built on demand from the structure
    for name, a, b in zip(("gather", "extra_slot", "extra_src"), fold_maps(cells, offsets(d), indptr), ref[2:5]):
        assert np.array_equal(a, b), name


@pytest.mark.parametrize("n,dim", [(4, 2), (3, 3)])
def test_structure_independently(n, dim):
    """Against the definition: per row the sorted set of reflected neighbours, the diagonal at the row itself."""
    g = Grid(n, dim)
    pat = pattern(g, "numba")

    def reflect(i):
        return abs(n - abs(n - i))

    for row, idx in enumerate(np.ndindex(g.shape)):
        cols = sorted({int(np.ravel_multi_index(tuple(reflect(i + o) for i, o in zip(idx, off)), g.shape))
                       for off in offsets(dim)})
        assert pat.indices[pat.indptr[row]:pat.indptr[row + 1]].tolist() == cols
        assert pat.indices[pat.diagonal[row]] == row


@pytest.mark.parametrize("cells", CELLS)
@pytest.mark.parametrize("scheme", ["upwind", "hybrid", "central"])
@pytest.mark.parametrize("with_drift", [False, True])
def test_compiled_matrix_equals_numpy_reference(cells, scheme, with_drift):
    rng = np.random.default_rng(zlib.crc32(repr((cells, scheme, with_drift)).encode()))
    g, fast, ref = _patterns(cells)
    d = g.dim
    A = _controls(rng, g.shape, d)
    for h in (0.25, rng.uniform(0.3, 2.0, d)):  # square and unequal cells
        drift = _drift(rng, g.shape, d, h) if with_drift else None
        for shift, pin in ((0.0, None), (0.37, None), (0.0, g.size // 2), (1e-3, 0)):
            K = fast.operator(A, h, drift, scheme=scheme, shift=shift, pin=pin)
            _assert_same(K, _reference(ref, A, h, drift, scheme, shift, pin))
    # the NumPy kernels of operator() is that reference too
    K = fast.operator(A, h, drift, scheme=scheme, shift=0.5, pin=1, kernels="numpy")
    _assert_same(K, _reference(ref, A, h, drift, scheme, 0.5, 1))


@pytest.mark.parametrize("dim,n", [(2, 40), (3, 12)])
def test_compiled_matrix_on_real_grids_takes_both_drift_rules(dim, n):
    """Unequal cells on a box; the hybrid drift is central at some vertices and upwind at others."""
    rng = np.random.default_rng(dim)
    box = ((0.0, 1.0), (0.0, 2.5), (0.0, 0.7))[:dim]
    g = Grid(n, dim, box)
    h = g.spacing
    A = _controls(rng, g.shape, dim)
    drift = _drift(rng, g.shape, dim, h)
    K = pattern(g).operator(A, h, drift, scheme="hybrid", shift=1e-3, pin=5)
    _assert_same(K, _reference(pattern(g, "numpy"), A, h, drift, "hybrid", 1e-3, 5))
    up = pattern(g).operator(A, h, drift, scheme="upwind")
    hy = pattern(g).operator(A, h, drift, scheme="hybrid")
    same_row = np.array([np.array_equal(up.data[a:b], hy.data[a:b]) for a, b in zip(hy.indptr[:-1], hy.indptr[1:])])
    assert same_row.any() and not same_row.all()


@pytest.mark.parametrize("cells", [(5, 3), (1, 3), (4, 6, 3), (2, 1, 2)])
@pytest.mark.parametrize("with_drift", [False, True])
def test_row_sums_vanish_and_signs(cells, with_drift):
    """Independent of the reference: zero row sums (constants are in the kernel, with or without drift), the
    pinned row sums to its diagonal, M-matrix signs for diagonally dominant scaled controls."""
    rng = np.random.default_rng(len(cells) + 10 * with_drift)
    g, fast, _ = _patterns(cells)
    d = g.dim
    h = rng.uniform(0.5, 1.5, d)
    A = _controls(rng, g.shape, d, dominant=True) * np.multiply.outer(h, h)  # dominance of S^-1 A S^-1
    drift = _drift(rng, g.shape, d, h) if with_drift else None
    K = fast.operator(A, h, drift, scheme="hybrid")
    scale = np.abs(K).max(axis=1).toarray().ravel()
    assert np.all(np.abs(K @ np.ones(g.size)) <= 1e-12 * scale)
    Kd = K.toarray()
    assert np.all(np.diag(Kd) > 0)
    assert np.all(Kd - np.diag(np.diag(Kd)) <= 1e-12 * scale[:, None])
    pin = g.size - 1
    Kp = fast.operator(A, h, drift, scheme="hybrid", pin=pin)
    assert Kp[pin, pin] == 2 * K[pin, pin]
    assert np.isclose((Kp @ np.ones(g.size))[pin], K[pin, pin], rtol=1e-12, atol=0)


@pytest.mark.parametrize("dim", [2, 3])
def test_compiled_matrix_applies_the_matrix_free_operator(dim):
    rng = np.random.default_rng(7 + dim)
    g = Grid((6, 5) if dim == 2 else (4, 3, 5), dim)
    A = _controls(rng, g.shape, dim)
    drift = _drift(rng, g.shape, dim, g.spacing)
    v = rng.normal(size=g.shape)
    K = pattern(g).operator(A, g.spacing, drift, scheme="hybrid")
    ref = apply_operator(A, v, g.spacing, drift, scheme="hybrid")
    assert np.allclose((K @ v.ravel()).reshape(g.shape), ref, rtol=0, atol=1e-12 * np.abs(ref).max())


@pytest.mark.parametrize("dim", [2, 3])
def test_matrix_shares_the_pattern_index_arrays(dim):
    g = Grid(6, dim)
    pat = pattern(g)
    rng = np.random.default_rng(dim)
    A = _controls(rng, g.shape, dim)
    K = pat.operator(A, g.spacing, shift=1.0)
    for a, b in ((K.indices, pat.indices), (K.indptr, pat.indptr)):
        assert a.dtype == np.int32
        assert np.shares_memory(a, b) and a.ctypes.data == b.ctypes.data and a.size == b.size
        assert not a.flags.writeable  # shared, so read-only: nobody can corrupt the cached pattern
    assert K.has_sorted_indices and K.has_canonical_format
    # the controls flattened to (n, d, d) give the same matrix
    K2 = pat.operator(A.reshape(-1, dim, dim), g.spacing, shift=1.0)
    assert np.array_equal(K.data, K2.data)
    # the compiled pattern keeps no maps of assemble until assemble asks for them
    assert "_maps" not in pat.__dict__
    per_vertex = sum(a.nbytes for a in (pat.indptr, pat.indices, pat.diagonal)) / g.size
    assert per_vertex < (1 + 1 + len(offsets(dim))) * 4 + 1
    old = stencils._numpy_arrays(g.cells)
    assert sum(a.nbytes for a in old) / g.size > 3 * per_vertex


def test_index_dtype_selection():
    from mkgrid._assembly import INT32_MAX, index_dtype

    assert INT32_MAX == 2**31 - 1
    assert index_dtype(10, 10, limit=10) == np.int32
    assert index_dtype(11, 10, limit=10) == np.int64  # rows
    assert index_dtype(10, 11, limit=10) == np.int64  # entries
    assert index_dtype(2**31 - 1, 2**31 - 1) == np.int32
    assert index_dtype(1000, 2**31) == np.int64


@pytest.mark.parametrize("cells", [(4, 3), (2, 3, 2)])
def test_int64_fallback(cells):
    """With the int32 limit forced below the entry count the structure is int64, with the same values."""
    from mkgrid._assembly import operator_data, structure

    d = len(cells)
    small = structure(cells, offsets(d))
    nnz = int(small[0][-1])
    assert small[1].dtype == np.int32
    assert structure(cells, offsets(d), limit=nnz)[1].dtype == np.int32
    big = structure(cells, offsets(d), limit=nnz - 1)
    for a, b in zip(big, small):
        assert a.dtype == np.int64 and np.array_equal(a, b)
    g = _grid(cells)
    A = _controls(np.random.default_rng(1), (g.size,), d)
    h = np.array([0.5, 1.5, 1.0][:d])
    data = operator_data(cells, offsets(d), big[0], big[2], A, h, None, "upwind", 0.25, 3)
    assert np.array_equal(data, operator_data(cells, offsets(d), small[0], small[2], A, h, None, "upwind", 0.25, 3))


def test_problem_matrix_is_todays_matrix():
    g = Grid((12, 8), 2, ((0, 1.5), (0, 1)))
    dens = Density(lambda x, y: 1 + np.exp(-((x - 0.9) ** 2 + (y - 0.4) ** 2) / 0.05), 2).on_box(g.box).normalized()
    x = g.to_unit(g.points)
    v = 0.003 * np.cos(np.pi * x[..., 0]) * np.cos(2 * np.pi * x[..., 1])
    for average in (False, True):
        prob = Problem(g, dens, average=average)
        st = prob.evaluate(v)
        for drift, shift, pin in ((False, 0.0, False), (True, 1e-3, False), (True, 0.0, True)):
            K = prob.matrix(st, drift=drift, shift=shift, pin=pin)
            c, controls = None, st.field.controls
            if drift:
                c, C = prob._linearisation(st)
                controls = prob._monotone_sum(controls, C)
            ref = _reference(pattern(g, "numpy"), controls, g.spacing, c, "hybrid", shift, prob.pin if pin else None)
            _assert_same(K, ref)


def test_errors():
    g = Grid(3, 2)
    A = _controls(np.random.default_rng(0), g.shape, 2)
    with pytest.raises(ValueError, match="kernels"):
        pattern(g).operator(A, g.spacing, kernels="fortran")
    for kernels in ("numba", "numpy"):
        with pytest.raises(ValueError, match="scheme"):
            pattern(g).operator(A, g.spacing, np.zeros(g.shape + (2,)), scheme="centred", kernels=kernels)
    with pytest.raises(ValueError, match="pin"):
        pattern(g).operator(A, g.spacing, pin=g.size)
    with pytest.raises(ValueError):
        pattern(g).operator(A[:-1], g.spacing)


def _central_correction(rng, g, count):
    """Random symmetric corrections at ``count`` sorted random rows (faces and corners among them)."""
    rows = np.sort(rng.choice(g.size, size=count, replace=False))
    B = rng.normal(size=(count, g.dim, g.dim))
    return rows, 0.5 * (B + np.swapaxes(B, -1, -2))


@pytest.mark.parametrize("cells", CELLS)
def test_central_correction_compiled_equals_numpy_reference(cells):
    rng = np.random.default_rng(zlib.crc32(repr(("central", cells)).encode()))
    g, fast, ref = _patterns(cells)
    d = g.dim
    A = _controls(rng, g.shape, d)
    central = _central_correction(rng, g, max(1, g.size // 3))
    for h in (0.25, rng.uniform(0.3, 2.0, d)):
        drift = _drift(rng, g.shape, d, h)
        K = fast.operator(A, h, drift, scheme="central", shift=1e-3, pin=0, central=central)
        K0 = ref.assemble(operator_coefficients(A, h, drift, "central", central))
        K0.data[ref.diagonal] += 1e-3
        K0.data[ref.diagonal[0]] *= 2.0
        _assert_same(K, K0)
        _assert_same(fast.operator(A, h, drift, scheme="central", shift=1e-3, pin=0, central=central,
                                   kernels="numpy"), K0)


@pytest.mark.parametrize("dim", [2, 3])
def test_central_correction_is_c_on_the_central_hessian(dim):
    """Independent of the assembly: the correction's part of the matrix applied to v is -sum C_kl Hbar_kl(v) at its
    rows (the matrices' sign: L_A = -A : D^2_h, a positive diagonal), Hbar the central Hessian (the mean of the two
    cross differences) of averaging.central_hessian."""
    from mkgrid.averaging import central_hessian
    from mkgrid.stencils import second_differences

    rng = np.random.default_rng(20 + dim)
    g = Grid((7, 6) if dim == 2 else (5, 4, 6), dim, ((0, 1), (0, 1.7), (0, 0.8))[:dim])
    A = _controls(rng, g.shape, dim)
    rows, C = _central_correction(rng, g, g.size // 4)
    v = rng.normal(size=g.shape)
    plain = pattern(g).operator(A, g.spacing)
    with_c = pattern(g).operator(A, g.spacing, central=(rows, C))
    H = central_hessian(*second_differences(v, g.spacing)).reshape(-1, dim, dim) - np.eye(dim)
    expected = np.zeros(g.size)
    expected[rows] = -np.einsum("rkl,rkl->r", C, H[rows])
    got = with_c @ v.ravel() - plain @ v.ravel()
    assert np.allclose(got, expected, rtol=0, atol=1e-11 * np.abs(expected).max())


@pytest.mark.parametrize("dim", [2, 3])
def test_stencil_rows_and_replaced_rows_are_the_full_stencil(dim):
    """stencil_data's ``select`` gives the full assembly's rows; a StencilMatrix with those rows replacing another's
    is applied by the hierarchy as the full matrix (CSR product)."""
    from mkgrid import _assembly, _vcycle
    from mkgrid.linalg import coarsening_levels

    rng = np.random.default_rng(30 + dim)
    g = Grid((8, 9) if dim == 2 else (6, 5, 7), dim)
    A = _controls(rng, g.shape, dim, dominant=True)
    drift = _drift(rng, g.shape, dim, g.spacing)
    rows, C = _central_correction(rng, g, g.size // 5)
    offs = offsets(dim)
    full, _ = _assembly.stencil_data(g.cells, offs, A, g.spacing, drift, "central", 1e-3, None, rows, C,
                                     central=True)
    monotone, _ = _assembly.stencil_data(g.cells, offs, A, g.spacing, drift, "hybrid", 1e-3)
    flags = np.zeros(g.size, dtype=np.uint8)
    _, differ = _assembly.stencil_data(g.cells, offs, A, g.spacing, drift, "central", 1e-3, None, rows, C,
                                       out=monotone.copy(), compare=True, central=True, flags=flags)
    where = np.flatnonzero(flags)
    assert differ == where.size > 0
    m = _assembly.stencil_codes(dim, offs).size
    assert np.array_equal(full.reshape(g.size, m)[flags == 0], monotone.reshape(g.size, m)[flags == 0])
    picked, _ = _assembly.stencil_data(g.cells, offs, A, g.spacing, drift, "central", 1e-3, None, rows, C,
                                       central=True, select=where)
    assert np.array_equal(picked.reshape(where.size, m), full.reshape(g.size, m)[where])
    codes = _assembly.stencil_codes(dim, offs)
    M = _vcycle.StencilMatrix(monotone, codes, g.size)
    K = _vcycle.StencilMatrix(monotone, codes, g.size, rows=where, row_values=picked)
    hierarchy = _vcycle.StencilHierarchy(M, g.cells, coarsening_levels(g.cells, g.spacing))
    K_csr = pattern(g).operator(A, g.spacing, drift, scheme="central", shift=1e-3, central=(rows, C))
    b = rng.normal(size=g.size)
    x, _, relres, info = hierarchy.bicgstab(K, b, rtol=1e-10)
    assert info == 0 and np.linalg.norm(b - K_csr @ x) <= 1e-9 * np.linalg.norm(b)
    with pytest.raises(ValueError, match="replaced rows"):
        _vcycle.StencilHierarchy(K, g.cells, coarsening_levels(g.cells, g.spacing))
    with pytest.raises(ValueError, match="values for"):
        _vcycle.StencilMatrix(monotone, codes, g.size, rows=where, row_values=picked[:-1])


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("strength", [0.0, 1e-3, 1.0, 30.0])
def test_hybrid_reports_its_upwinded_rows(dim, strength):
    """stencil_data's count under "hybrid" is the number of rows whose drift was upwinded: every row that differs
    from the "central" values is one of them (the Newton step skips the comparison where none is), and the rows
    it counts are those with a drift where the central one would break the off-diagonal signs."""
    from mkgrid import _assembly

    rng = np.random.default_rng(60 + dim + int(strength))
    g = Grid((8, 9) if dim == 2 else (6, 5, 7), dim)
    A = _controls(rng, g.shape, dim, dominant=True)
    drift = strength * rng.normal(size=g.shape + (dim,))
    offs = offsets(dim)
    hybrid, upwinded = _assembly.stencil_data(g.cells, offs, A, g.spacing, drift, "hybrid", 1e-3)
    flags = np.zeros(g.size, dtype=np.uint8)
    _, differ = _assembly.stencil_data(g.cells, offs, A, g.spacing, drift, "central", 1e-3, out=hybrid.copy(),
                                       compare=True, flags=flags)
    assert differ <= upwinded
    if upwinded == 0:
        assert differ == 0
    # independently: the central stencil breaks a sign where |drift_k| / 2h_k exceeds the axis's off-diagonal
    # magnitude left after the cross terms, -(sum_l |A_kl| / h_k h_l - A_kk / h_k^2) (the hybrid rule)
    h = np.asarray(g.spacing)
    C = A.reshape(-1, dim, dim)
    off = np.abs(C) / np.multiply.outer(h, h)
    margin = np.einsum("ikk->ik", C) / h**2 - (off.sum(axis=2) - np.einsum("ikk->ik", off))
    breaks = (np.abs(drift.reshape(-1, dim)) / (2 * h) > margin) & (drift.reshape(-1, dim) != 0)
    assert upwinded == int(breaks.any(axis=1).sum())
    if strength == 0.0:
        assert upwinded == 0
    if strength == 30.0:
        assert 0 < upwinded and differ > 0
