"""The shortcuts of the 3-D controls kernel against its full search.

The reference below is the kernel's search as it was before its shortcuts
(every combination, the weak-duality bounds and every face the bounds allow;
``_path_face`` filling the face's controls for every face and computing its
fallback start in full); the helpers it calls are unchanged.  The kernel now
also stops at the three faces of a vertex whose reflected axis decouples and
searches one of each pair of mirrored combinations and faces
(:func:`mkgrid._kernels._vertex`).  Its value must be the reference's to
rounding, its face flag the same; its controls the reference's, or -- where two
stencils tie exactly (opposite cross stencils) -- another maximiser: admissible
for the stencils they select and of the same value.
"""

import importlib.util

import numpy as np
import pytest

pytestmark = pytest.mark.skipif(importlib.util.find_spec("numba") is None,
                                reason="numba is not installed (pip install numba)")

if importlib.util.find_spec("numba") is not None:
    from numba import njit

    from mkgrid._kernels import (
        _admissible,
        _admissible_full,
        _certified,
        _descend,
        _gershgorin_start,
        _inverse_into,
        _match_stencil,
        _newton3,
        _store_hessian,
    )

    @njit
    def _path_face_reference(H, k, l, f, A, upper, M):
        m = 3 - k - l
        Hkk, Hll, Hmm, Hkm, Hlm = H[k, k], H[l, l], H[m, m], H[k, m], H[l, m]
        lo_k = 0.5 * (Hkk + Hmm) - np.hypot(0.5 * (Hkk - Hmm), Hkm)
        lo_l = 0.5 * (Hll + Hmm) - np.hypot(0.5 * (Hll - Hmm), Hlm)
        lo = max(-lo_k, -lo_l)
        bb = Hmm + lo
        mu = min(upper, lo + max((2.0 * f * max(bb, 0.0)) ** 0.25, (2.0 * f) ** (1.0 / 3.0)))
        for _ in range(60):
            dk = (Hkk + mu) * (Hmm + mu) - Hkm * Hkm
            dl = (Hll + mu) * (Hmm + mu) - Hlm * Hlm
            q = dk * dl - f * (Hmm + mu)
            dq = (Hkk + Hmm + 2 * mu) * dl + dk * (Hll + Hmm + 2 * mu) - f
            mu, done = _descend(mu, p=q, dp=dq)
            if done:
                break
        for i in range(3):
            for j in range(3):
                M[i, j] = H[i, j]
            M[i, i] += mu
        M[k, l] = M[l, k] = Hkm * Hlm / (Hmm + mu)
        _inverse_into(M[0, 0], M[1, 1], M[2, 2], M[0, 1], M[0, 2], M[1, 2], A)
        A[k, l] = 0.0
        A[l, k] = 0.0
        return mu

    @njit
    def _vertex_reference(d, cp, cm, f, tol, combos, faces, A, H, best_A, best_H, mus, oks, M):
        a, b, c = 1.0 + d[0], 1.0 + d[1], 1.0 + d[2]
        f13 = f ** (1.0 / 3.0)
        quick = _certified(a, b, c, cp, cm, f, f13, tol, best_A, best_H)
        if quick == quick:
            return quick, False
        best = -np.inf
        top = -np.inf
        sig0 = sig1 = sig2 = 0
        x0 = y0 = z0 = 0.0
        mu0 = 0.0
        for q in range(8):
            s0, s1, s2 = combos[q, 0], combos[q, 1], combos[q, 2]
            x = cp[0] if s0 > 0 else cm[0]
            y = cp[1] if s1 > 0 else cm[1]
            z = cp[2] if s2 > 0 else cm[2]
            if q == 0:
                start = _gershgorin_start(a, b, c, x, y, z, f13)
            else:
                start = mu0 + np.sqrt(2.0 * ((x - x0) ** 2 + (y - y0) ** 2 + (z - z0) ** 2))
            mu = _newton3(a, b, c, x, y, z, f, start)
            if q == 0:
                x0, y0, z0, mu0 = x, y, z, mu
            ok = _admissible_full(a + mu, b + mu, c + mu, x, y, z, s0, s1, s2, tol)
            mus[q] = mu
            oks[q] = ok
            top = max(top, mu)
            if ok and mu > best:
                best = mu
                _inverse_into(a + mu, b + mu, c + mu, x, y, z, best_A)
                _store_hessian(best_H, a, b, c, x, y, z)
                sig0, sig1, sig2 = s0, s1, s2
        constrained = False
        if top > best:
            suspect = False
            for q in range(8):
                if oks[q] or not (mus[q] > best + 1e-14 * (1.0 + abs(mus[q]))):
                    continue
                s0, s1, s2 = combos[q, 0], combos[q, 1], combos[q, 2]
                x = cp[0] if s0 > 0 else cm[0]
                y = cp[1] if s1 > 0 else cm[1]
                z = cp[2] if s2 > 0 else cm[2]
                xn = 0.0 if s0 * x > 0 else x
                yn = 0.0 if s1 * y > 0 else y
                zn = 0.0 if s2 * z > 0 else z
                start = mus[q] + np.sqrt(2.0 * ((x - xn) ** 2 + (y - yn) ** 2 + (z - zn) ** 2))
                bound = _newton3(a, b, c, xn, yn, zn, f, start)
                if bound > best + 1e-14 * (1.0 + abs(bound)):
                    suspect = True
                    break
            if suspect:
                for q in range(faces.shape[0]):
                    s0, s1, s2 = faces[q, 0], faces[q, 1], faces[q, 2]
                    x = cp[0] if s0 > 0 else (cm[0] if s0 < 0 else 0.0)
                    y = cp[1] if s1 > 0 else (cm[1] if s1 < 0 else 0.0)
                    z = cp[2] if s2 > 0 else (cm[2] if s2 < 0 else 0.0)
                    nz = (s0 == 0) + (s1 == 0) + (s2 == 0)
                    qf = (4 if s0 < 0 else 0) + (2 if s1 < 0 else 0) + (1 if s2 < 0 else 0)
                    upper = mus[qf]
                    if not upper > best:
                        continue
                    if nz == 1:
                        H[0, 0], H[1, 1], H[2, 2] = a, b, c
                        H[0, 1] = H[1, 0] = x
                        H[0, 2] = H[2, 0] = y
                        H[1, 2] = H[2, 1] = z
                        k, l = (0, 1) if s0 == 0 else ((0, 2) if s1 == 0 else (1, 2))
                        mu = _path_face_reference(H, k, l, f, A, upper, M)
                    else:
                        mu = _newton3(a, b, c, x, y, z, f, min(upper, _gershgorin_start(a, b, c, x, y, z, f13)))
                        _inverse_into(a + mu, b + mu, c + mu, x, y, z, A)
                    if mu > best and _admissible(A, s0, s1, s2, tol):
                        best = mu
                        best_A[:, :] = A
                        _store_hessian(best_H, a, b, c, x, y, z)
                        sig0, sig1, sig2 = s0, s1, s2
                        constrained = True
        _match_stencil(best_A, sig0, sig1, sig2)
        return best, constrained

    @njit
    def _reference(diag, cp, cm, f, sign_tol, combos, faces):
        n = f.shape[0]
        value = np.empty(n)
        controls = np.zeros((n, 3, 3))
        hess = np.zeros((n, 3, 3))
        constrained = np.zeros(n, dtype=np.bool_)
        chunk = 4096
        for blk in range((n + chunk - 1) // chunk):
            A = np.empty((3, 3))
            H = np.empty((3, 3))
            mus = np.empty(8)
            oks = np.empty(8, dtype=np.bool_)
            M = np.empty((3, 3))
            for i in range(blk * chunk, min(n, (blk + 1) * chunk)):
                value[i], constrained[i] = _vertex_reference(diag[i], cp[i], cm[i], f[i], sign_tol, combos, faces,
                                                             A, H, controls[i], hess[i], mus, oks, M)
        return value, controls, hess, constrained


def _same_bits(a, b):
    return np.array_equal(a, b) and np.array_equal(np.signbit(a), np.signbit(b))


def _check(diag, cp, cm, f):
    """The kernel against the full search; returns the face flags and which vertices' controls differ."""
    from mkgrid import _evaluate, _kernels
    from mkgrid.controls import hjb_objective

    args = (diag, cp, cm, f, 1e-12, _evaluate._COMBOS, _evaluate._FACES)
    ref = _reference(*args)
    value, controls, hess, constrained = _kernels.optimal_controls_3d(*args)
    assert np.max(np.abs(value - ref[0]) / (1.0 + np.abs(ref[0]))) < 1e-14
    assert np.array_equal(constrained, ref[3])
    n = f.size
    differ = np.abs(controls - ref[1]).reshape(n, 9).max(axis=1) > 1e-12
    if differ.any():
        # an exact tie needs two opposite cross stencils (a stencil and its mirror of equal value) ...
        assert np.all(np.any(cp[differ] + cm[differ] == 0.0, axis=1))
        # ... and the other maximiser is one: unit trace, positive semi-definite, of the same value with the
        # stencils its signs select (the Hessian the kernel returns with it)
        A, H = controls[differ], hess[differ]
        assert np.allclose(np.trace(A, axis1=1, axis2=2), 1.0, atol=1e-12)
        assert np.linalg.eigvalsh(A).min() >= -1e-12
        assert np.max(np.abs(hjb_objective(A, H, f[differ]) - value[differ])) < 1e-11
        for p, (k, l) in enumerate(((0, 1), (0, 2), (1, 2))):
            a, h = A[:, k, l], H[:, k, l]
            assert np.array_equal(h[a > 0], cp[differ][a > 0, p]) and np.array_equal(h[a < 0], cm[differ][a < 0, p])
    # the solver's entry (serial and parallel), which inlines the same per-vertex function: equal to the last bit
    for parallel in (False, True):
        field = _evaluate.controls(diag, cp, cm, f, parallel=parallel)
        assert _same_bits(field.value, value) and _same_bits(field.controls, controls)
        assert _same_bits(field.hessian, hess) and np.array_equal(field.constrained, constrained)
    return constrained, differ


@pytest.mark.parametrize("example", [4, 5, 6])
def test_face_search_bit_identical_on_solve_inputs(example, monkeypatch):
    import mkgrid
    from mkgrid import _evaluate

    captured = []
    for name in ("_controls_3d", "_controls_3d_par"):
        kernel = getattr(_evaluate, name)

        def capture(diag, cp, cm, f, *rest, _kernel=kernel):
            captured.append((diag.copy(), cp.copy(), cm.copy(), f.copy()))
            return _kernel(diag, cp, cm, f, *rest)

        monkeypatch.setattr(_evaluate, name, capture)
    mkgrid.solve(example, n=16)
    monkeypatch.undo()
    fine = max(c[3].size for c in captured)
    inputs = [c for c in captured if c[3].size == fine]
    assert inputs
    for diag, cp, cm, f in (inputs[0], inputs[-1]):
        constrained, _ = _check(diag, cp, cm, f)
        assert constrained.any()  # the face search ran
        # the reflected faces' mirrored pairs, and among them those that decouple: both shortcuts ran
        mirrored = np.zeros(f.size, dtype=bool)
        decoupled = np.zeros(f.size, dtype=bool)
        for p, q in ((0, 1), (0, 2), (1, 2)):
            both = (cp[:, p] + cm[:, p] == 0.0) & (cp[:, q] + cm[:, q] == 0.0)
            mirrored |= both
            decoupled |= both & (cp[:, p] > 0) & (cp[:, q] > 0)
        assert (constrained & decoupled).any() and (constrained & mirrored & ~decoupled).any()


@pytest.mark.parametrize("scale", [1e-6, 1e-3, 0.1, 0.5, 2.0])
def test_face_search_bit_identical_on_random_inputs(scale):
    rng = np.random.default_rng(int(-np.log10(scale) * 10) + 7)
    n = 40000
    diag = rng.normal(0, scale, (n, 3))
    cp = rng.normal(0, scale, (n, 3))
    # coinciding cross stencils on some pairs (reflected boundary stencils), distinct on the others
    cm = cp + rng.normal(0, scale, (n, 3)) * rng.integers(0, 2, (n, 3))
    cm[: n // 4] = cp[: n // 4]
    f = rng.uniform(0.1, 3.0, n)
    f[:5] = 0.0
    _check(diag, cp, cm, f)


@pytest.mark.parametrize("scale", [1e-3, 0.1, 1.0])
def test_mirrored_vertices_against_the_full_search(scale):
    """Inputs shaped like reflected boundary vertices: an axis (or two, an edge) whose two pairs have opposite
    cross stencils, with both signs of w; the third pair free (so that the optimum is unique up to the mirror)."""
    rng = np.random.default_rng(int(scale * 1000) + 3)
    n = 30000
    diag = rng.normal(0, scale, (n, 3))
    cp = rng.normal(0, scale, (n, 3))
    cm = cp + rng.normal(0, scale, (n, 3))
    axis = rng.integers(0, 3, n)
    for k, (p, q) in enumerate(((0, 1), (0, 2), (1, 2))):
        on = axis == k
        cm[on, p], cm[on, q] = -cp[on, p], -cp[on, q]
    edge = rng.random(n) < 0.1  # two axes: every pair opposite
    cm[edge] = -cp[edge]
    f = rng.uniform(0.1, 3.0, n)
    constrained, differ = _check(diag, cp, cm, f)
    assert constrained.mean() > 0.2
