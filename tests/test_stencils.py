"""Finite-difference stencils: exactness, consistency, M-matrix signs, assembly."""

import numpy as np
import pytest

from mkgrid.grid import Grid
from mkgrid.stencils import (
    apply_operator,
    gradient,
    monotone_violations,
    offsets,
    operator_coefficients,
    pattern,
    second_differences,
)


def reflect_index(i, n):
    """Even reflection of a vertex index across 0 and n."""
    if i < 0:
        return -i
    if i > n:
        return 2 * n - i
    return i


def ghost(v, idx):
    n = v.shape[0] - 1
    return v[tuple(reflect_index(i, n) for i in idx)]


def reference_differences(v, h):
    """Loop implementation of (3.8), (3.11), (3.13) with reflected ghosts."""
    d = v.ndim
    P = d * (d - 1) // 2
    diag = np.zeros(v.shape + (d,))
    cp = np.zeros(v.shape + (P,))
    cm = np.zeros(v.shape + (P,))
    eye = np.eye(d, dtype=int)
    for idx in np.ndindex(v.shape):
        x = np.array(idx)

        def g(off, x=x):
            return ghost(v, x + off)

        c = v[idx]
        for k in range(d):
            diag[idx + (k,)] = (g(eye[k]) - 2 * c + g(-eye[k])) / h**2
        p = 0
        for k in range(d):
            for l in range(k + 1, d):
                ek, el = eye[k], eye[l]
                axes = g(ek) + g(-ek) + g(el) + g(-el)
                # (3.11): [u(x+ek+el) + u(x-ek-el) + 2u - (axis neighbours)] / (2h^2)
                cp[idx + (p,)] = (2 * c + g(ek + el) + g(-ek - el) - axes) / (2 * h**2)
                # (3.13): -[u(x+ek-el) + u(x-ek+el) + 2u - (axis neighbours)] / (2h^2)
                cm[idx + (p,)] = -(2 * c + g(ek - el) + g(-ek + el) - axes) / (2 * h**2)
                p += 1
    return diag, cp, cm


def random_controls(rng, shape, d, dominant=None):
    B = rng.normal(size=shape + (d, d))
    A = B @ np.swapaxes(B, -1, -2)
    if dominant is not None:
        off = A.copy()
        idx = np.arange(d)
        off[..., idx, idx] = 0
        rows = np.abs(off).sum(-1)
        extra = rng.uniform(0.0, 1.0, size=shape + (d,))
        A = off.copy()
        A[..., idx, idx] = rows + np.where(dominant[..., None], extra, -0.5 - extra)
    return A / np.trace(A, axis1=-2, axis2=-1)[..., None, None]


@pytest.mark.parametrize("dim,n", [(2, 5), (3, 3)])
def test_second_differences_match_loop_reference(dim, n):
    rng = np.random.default_rng(1)
    v = rng.normal(size=(n + 1,) * dim)
    h = 1.0 / n
    got = second_differences(v, h)
    ref = reference_differences(v, h)
    for a, b in zip(got, ref):
        assert a.shape == b.shape
        assert np.allclose(a, b, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("dim", [2, 3])
def test_quadratics_exact_in_interior(dim):
    rng = np.random.default_rng(2)
    n = 6
    g = Grid(n, dim)
    B = rng.normal(size=(dim, dim))
    Q = B + B.T
    b = rng.normal(size=dim)
    x = g.points
    v = 0.5 * np.einsum("...i,ij,...j->...", x, Q, x) + x @ b + 0.3
    diag, cp, cm = second_differences(v, g.spacing[0])
    inner = (slice(1, -1),) * dim
    for k in range(dim):
        assert np.allclose(diag[inner + (k,)], Q[k, k], atol=1e-9)
    for p, (k, l) in enumerate(g.pairs):
        assert np.allclose(cp[inner + (p,)], Q[k, l], atol=1e-9)
        assert np.allclose(cm[inner + (p,)], Q[k, l], atol=1e-9)
    # the interior gradient of a quadratic is exact too
    assert np.allclose(gradient(v, g.spacing[0])[inner], (x @ Q + b)[inner], atol=1e-10)


@pytest.mark.parametrize("dim", [2, 3])
def test_hessian_of_u_is_identity_plus_reflected_differences(dim):
    # differentiating u = |x|^2/2 + v with exact ghost values of the quadratic
    # part and reflected ghosts of v gives I + D^2 v at every vertex
    rng = np.random.default_rng(3)
    n = 4
    h = 1.0 / n
    v = rng.normal(size=(n + 1,) * dim)
    diag, cp, cm = second_differences(v, h)
    eye = np.eye(dim, dtype=int)
    for idx in np.ndindex(v.shape):
        x = np.array(idx)

        def u(off, x=x):
            y = (x + off) * h
            return 0.5 * y @ y + ghost(v, x + off)

        c = u(0 * eye[0])
        for k in range(dim):
            duk = (u(eye[k]) - 2 * c + u(-eye[k])) / h**2
            assert duk == pytest.approx(1 + diag[idx + (k,)], abs=1e-8)
        p = 0
        for k in range(dim):
            for l in range(k + 1, dim):
                ek, el = eye[k], eye[l]
                axes = u(ek) + u(-ek) + u(el) + u(-el)
                plus = (2 * c + u(ek + el) + u(-ek - el) - axes) / (2 * h**2)
                minus = -(2 * c + u(ek - el) + u(-ek + el) - axes) / (2 * h**2)
                assert plus == pytest.approx(cp[idx + (p,)], abs=1e-8)
                assert minus == pytest.approx(cm[idx + (p,)], abs=1e-8)
                p += 1


def _cos_field(g):
    x = g.points
    c, s = np.cos(np.pi * x), np.sin(np.pi * x)
    d = g.dim
    v = np.prod(c, axis=-1)
    H = np.empty(x.shape[:-1] + (d, d))
    grad = np.empty(x.shape)
    for k in range(d):
        others = np.prod(np.delete(c, k, axis=-1), axis=-1)
        grad[..., k] = -np.pi * s[..., k] * others
        for l in range(d):
            if k == l:
                H[..., k, k] = -np.pi**2 * v
            else:
                rest = np.prod(np.delete(c, [k, l], axis=-1), axis=-1) if d > 2 else 1.0
                H[..., k, l] = np.pi**2 * s[..., k] * s[..., l] * rest
    return v, grad, H


@pytest.mark.parametrize("dim,ns", [(2, (8, 16, 32, 64)), (3, (6, 12, 24))])
def test_second_order_consistency_with_neumann_field(dim, ns):
    errors = {"diag": [], "plus": [], "minus": [], "grad": []}
    for n in ns:
        g = Grid(n, dim)
        v, grad, H = _cos_field(g)
        diag, cp, cm = second_differences(v, g.spacing[0])
        errors["diag"].append(max(np.abs(diag[..., k] - H[..., k, k]).max() for k in range(dim)))
        errors["plus"].append(max(np.abs(cp[..., p] - H[..., k, l]).max() for p, (k, l) in enumerate(g.pairs)))
        errors["minus"].append(max(np.abs(cm[..., p] - H[..., k, l]).max() for p, (k, l) in enumerate(g.pairs)))
        errors["grad"].append(np.abs(gradient(v, g.spacing[0]) - grad).max())
    hs = 1.0 / np.array(ns)
    for name, e in errors.items():
        slope = np.polyfit(np.log(hs), np.log(e), 1)[0]
        assert 1.9 < slope < 2.2, (name, e, slope)


@pytest.mark.parametrize("dim", [2, 3])
def test_gradient_zero_normal_component_on_faces(dim):
    rng = np.random.default_rng(4)
    g = Grid(5, dim)
    v = rng.normal(size=g.shape)
    G = gradient(v, g.spacing[0])
    for k in range(dim):
        sl0 = [slice(None)] * dim
        sl0[k] = 0
        sl1 = list(sl0)
        sl1[k] = -1
        assert np.all(G[tuple(sl0) + (k,)] == 0.0)
        assert np.all(G[tuple(sl1) + (k,)] == 0.0)
        # tangential components on the face are not forced to vanish
        assert np.any(G[tuple(sl0) + ((k + 1) % dim,)] != 0.0)


def dense_reference(coef, n, dim):
    """Dense matrix: each offset coefficient added into its reflected column."""
    shape = (n + 1,) * dim
    N = (n + 1) ** dim
    M = np.zeros((N, N))
    for idx in np.ndindex(shape):
        row = np.ravel_multi_index(idx, shape)
        for j, off in enumerate(offsets(dim)):
            col = np.ravel_multi_index(tuple(reflect_index(i + o, n) for i, o in zip(idx, off)), shape)
            M[row, col] += coef[idx + (j,)]
    return M


@pytest.mark.parametrize("dim,n", [(2, 6), (3, 4)])
@pytest.mark.parametrize("with_drift", [False, True])
def test_apply_assemble_and_dense_reference_agree(dim, n, with_drift):
    rng = np.random.default_rng(5 + dim + 2 * with_drift)
    g = Grid(n, dim)
    A = random_controls(rng, g.shape, dim)
    drift = rng.normal(size=g.shape + (dim,)) if with_drift else None
    v = rng.normal(size=g.shape)
    coef = operator_coefficients(A, g.spacing[0], drift)
    K = pattern(g).assemble(coef)
    Kv = K @ v.ravel()
    assert np.allclose(Kv, apply_operator(A, v, g.spacing[0], drift).ravel(), rtol=1e-12, atol=1e-9)
    assert np.allclose(K.toarray(), dense_reference(coef, n, dim), atol=1e-10)


@pytest.mark.parametrize("dim,n", [(2, 6), (3, 4)])
def test_operator_matches_definition(dim, n):
    # L_A v = -sum_k a_kk D_kk v - 2 sum_{k<l} a_kl D^{sign a_kl}_kl v
    rng = np.random.default_rng(6)
    g = Grid(n, dim)
    A = random_controls(rng, g.shape, dim)
    v = rng.normal(size=g.shape)
    diag, cp, cm = reference_differences(v, g.spacing[0])
    expected = np.zeros(g.shape)
    for k in range(dim):
        expected -= A[..., k, k] * diag[..., k]
    for p, (k, l) in enumerate(g.pairs):
        a = A[..., k, l]
        expected -= 2 * a * np.where(a >= 0, cp[..., p], cm[..., p])
    assert np.allclose(apply_operator(A, v, g.spacing[0]), expected, rtol=1e-11, atol=1e-8)
    # drift term: upwind c . grad v
    c = rng.normal(size=g.shape + (dim,))
    up = np.zeros(g.shape)
    for idx in np.ndindex(g.shape):
        x = np.array(idx)
        for k in range(dim):
            e = np.eye(dim, dtype=int)[k]
            ck = c[idx + (k,)]
            if ck > 0:
                up[idx] += ck * (v[idx] - ghost(v, x - e)) * n
            else:
                up[idx] += ck * (ghost(v, x + e) - v[idx]) * n
    h = g.spacing[0]
    assert np.allclose(apply_operator(A, v, h, c) - apply_operator(A, v, h), up, rtol=1e-11, atol=1e-8)


@pytest.mark.parametrize("dim,n", [(2, 6), (3, 4)])
@pytest.mark.parametrize("with_drift", [False, True])
def test_m_matrix_for_diagonally_dominant_controls(dim, n, with_drift):
    rng = np.random.default_rng(7 + dim)
    g = Grid(n, dim)
    A = random_controls(rng, g.shape, dim, dominant=np.ones(g.shape, dtype=bool))
    assert not monotone_violations(A).any()
    drift = rng.normal(size=g.shape + (dim,)) * 3 if with_drift else None
    K = pattern(g).assemble(operator_coefficients(A, g.spacing[0], drift)).toarray()
    scale = n**2
    diagK = np.diag(K)
    off = K - np.diag(diagK)
    assert np.all(diagK > 0)
    assert np.all(off <= 1e-12 * scale)
    assert np.allclose(K.sum(axis=1), 0.0, atol=1e-10 * scale)
    # corner rows are part of it: check the (0,...,0) and (n,...,n) rows explicitly
    for corner in (0, g.size - 1):
        assert K[corner, corner] > 0
        assert np.all(np.delete(K[corner], corner) <= 1e-12 * scale)
        assert abs(K[corner].sum()) < 1e-10 * scale


@pytest.mark.parametrize("dim", [2, 3])
def test_monotone_violations_flags_exactly_the_non_monotone_rows(dim):
    rng = np.random.default_rng(8 + dim)
    g = Grid(6 if dim == 2 else 4, dim)
    dominant = rng.uniform(size=g.shape) < 0.5
    A = np.where(dominant[..., None, None], random_controls(rng, g.shape, dim, dominant=dominant),
                 random_controls(rng, g.shape, dim))
    flags = monotone_violations(A)
    assert flags.any() and not flags[dominant].any()
    # ground truth: a row of L_A is monotone iff all its off-diagonal entries are <= 0
    K = pattern(g).assemble(operator_coefficients(A, g.spacing[0])).toarray()
    positive = (K - np.diag(np.diag(K)) > 1e-9 * g.cells[0]**2).any(axis=1)
    assert np.array_equal(flags.ravel(), positive)
    # hand cases in 2-D: [[1, 1], [1, 1]]/2 sits exactly on the bound, [[.2, .3], [.3, .8]] (PSD) violates it
    if dim == 2:
        assert not monotone_violations(np.array([[0.5, 0.5], [0.5, 0.5]]))
        assert not monotone_violations(np.array([[0.5, -0.5], [-0.5, 0.5]]))
        assert monotone_violations(np.array([[0.2, 0.3], [0.3, 0.8]]))
        assert monotone_violations(np.array([[0.2, -0.3], [-0.3, 0.8]]))
    else:
        # row 0 dominant, row 1: 0.3 < 0.2 + 0.15
        assert monotone_violations(np.array([[0.4, 0.2, 0.1], [0.2, 0.3, 0.15], [0.1, 0.15, 0.3]]))
        assert not monotone_violations(np.array([[0.4, 0.2, 0.1], [0.2, 0.35, 0.15], [0.1, 0.15, 0.25]]))


@pytest.mark.parametrize("dim,n", [(2, 4), (3, 3)])
def test_pattern_nnz_and_corner_merging(dim, n):
    g = Grid(n, dim)
    pat = pattern(g)
    shape = g.shape
    expected_nnz = 0
    for idx in np.ndindex(shape):
        cols = {tuple(reflect_index(i + o, n) for i, o in zip(idx, off)) for off in offsets(dim)}
        expected_nnz += len(cols)
    assert pat.nnz == expected_nnz
    # interior rows have all offsets distinct
    assert len(offsets(dim)) == (9 if dim == 2 else 19)
    ones = np.ones(shape + (len(offsets(dim)),))
    K = pat.assemble(ones)
    K.sum_duplicates()
    assert K.nnz == expected_nnz
    row = K.getrow(0).toarray().ravel()
    if dim == 2:
        # corner (0,0): (1,0) and (0,1) get both axis offsets, (1,1) all four diagonal ones
        assert row[np.ravel_multi_index((0, 0), shape)] == 1
        assert row[np.ravel_multi_index((1, 0), shape)] == 2
        assert row[np.ravel_multi_index((0, 1), shape)] == 2
        assert row[np.ravel_multi_index((1, 1), shape)] == 4
        assert np.count_nonzero(row) == 4
    else:
        assert row[0] == 1
        assert row[np.ravel_multi_index((1, 0, 0), shape)] == 2
        # each of the 3 face diagonals (1,1,0),... collects the 4 offsets of its pair
        assert row[np.ravel_multi_index((1, 1, 0), shape)] == 4
        assert np.count_nonzero(row) == 7
    assert np.allclose(K.sum(axis=1), len(offsets(dim)))
    # the diagonal slot of each row points at the centre coefficient
    coef = np.zeros_like(ones)
    coef[..., 0] = np.arange(g.size).reshape(shape) + 1.0
    K0 = pat.assemble(coef)
    assert np.array_equal(K0.diagonal(), np.arange(g.size) + 1.0)
    assert np.array_equal(K0.data[pat.diagonal], np.arange(g.size) + 1.0)


@pytest.mark.parametrize("shape", [(2, 2), (5, 7), (4, 6, 5), (2, 3, 2)])
def test_reflect_pad_equals_numpy_pad(shape):
    """The hand-written ghost layer is NumPy's even reflection (edges and corners included)."""
    from mkgrid.stencils import reflect_pad

    v = np.random.default_rng(1).normal(size=shape)
    assert np.array_equal(reflect_pad(v), np.pad(v, 1, mode="reflect"))
