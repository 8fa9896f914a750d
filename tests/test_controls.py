"""Closed-form optimal controls against brute-force maximisation.

The brute force maximises the HJB objective ``-tr(AH) + d (det A f)^(1/d)``
(written out here, independently of :mod:`mkgrid.controls`) over the
parametrisation ``A = L L^T / |L|_F^2`` of the trace-one PSD matrices with
``L`` lower triangular, from several starting points, with SciPy.
"""

from itertools import product

import numpy as np
import pytest
from scipy.optimize import brentq, minimize

from mkgrid.controls import (
    controls_from_thesis_angles,
    hjb_objective,
    optimal_controls,
    optimal_value,
    thesis_angles,
)

PAIRS = {2: [(0, 1)], 3: [(0, 1), (0, 2), (1, 2)]}


def objective(A, H, f):
    d = H.shape[-1]
    det = max(np.linalg.det(A), 0.0)
    return -np.trace(A @ H) + d * (det * f) ** (1.0 / d)


def _A_of(x, d):
    L = np.zeros((d, d))
    L[np.tril_indices(d)] = x
    B = L @ L.T
    return B / np.trace(B)


def brute_force(H, f, signs=None, starts=5, seed=0):
    """Max of the objective over {A >= 0, tr A = 1, sign_kl * A_kl >= 0}."""
    d = H.shape[-1]
    rng = np.random.default_rng(seed)
    m = d * (d + 1) // 2
    cons = []
    if signs is not None:
        for s, (k, l) in zip(signs, PAIRS[d]):
            if s:
                cons.append({"type": "ineq", "fun": (lambda x, s=s, k=k, l=l: s * _A_of(x, d)[k, l])})

    def neg(x):
        if np.sum(x**2) < 1e-300:
            return 1e10
        return -objective(_A_of(x, d), H, f)

    best, best_x = -np.inf, None
    diag_idx = [i for i, (r, c) in enumerate(zip(*np.tril_indices(d))) if r == c]
    for s in range(starts):
        x0 = rng.normal(size=m) * (0.3 if s else 0.0)
        x0[diag_idx] += 1.0  # start near the (admissible) identity
        if cons:
            res = minimize(neg, x0, method="SLSQP", constraints=cons, options={"ftol": 1e-15, "maxiter": 300})
        else:
            res = minimize(neg, x0, method="BFGS", options={"gtol": 1e-10})
        A = _A_of(res.x, d)
        ok = all(s * A[k, l] >= -1e-12 for s, (k, l) in zip(signs or (), PAIRS[d]) if s)
        if ok and objective(A, H, f) > best:
            best, best_x = objective(A, H, f), res.x
    if not cons and best_x is not None:  # polish the best start
        res = minimize(neg, best_x, method="Nelder-Mead", options={"xatol": 1e-12, "fatol": 1e-15, "maxiter": 3000})
        best = max(best, -res.fun)
    return best


def random_symmetric(rng, d, scale=1.5):
    B = rng.normal(size=(d, d)) * scale
    return 0.5 * (B + B.T)


# ---------------------------------------------------------------------------
# the closed form over all of S_1^+
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("d", [2, 3])
def test_optimal_value_matches_brute_force(d):
    rng = np.random.default_rng(10 + d)
    n_indefinite = 0
    for case in range(8):
        H = random_symmetric(rng, d)
        if case == 0:
            H = -np.eye(d) * 0.7  # negative definite
        f = rng.uniform(0.1, 3.0)
        n_indefinite += np.linalg.eigvalsh(H).min() < 0 < np.linalg.eigvalsh(H).max()
        mu, A = optimal_value(H, f)
        mu = float(mu)
        bf = brute_force(H, f, seed=case)
        assert bf <= mu + 1e-9, (H, f, bf, mu)
        assert bf >= mu - 1e-6, (H, f, bf, mu)
        M = H + mu * np.eye(d)
        assert np.linalg.det(M) == pytest.approx(f, rel=1e-10)
        assert np.linalg.eigvalsh(M).min() > 0
        assert np.trace(A) == pytest.approx(1.0, abs=1e-12)
        assert np.allclose(A, A.T, atol=1e-14)
        assert np.linalg.eigvalsh(A).min() > 0
        assert objective(A, H, f) == pytest.approx(mu, abs=1e-10)
        assert float(hjb_objective(A, H, f)) == pytest.approx(objective(A, H, f), abs=1e-12)
        # the maximiser is the normalised inverse of M
        Minv = np.linalg.inv(M)
        assert np.allclose(A, Minv / np.trace(Minv), atol=1e-10)
    assert n_indefinite >= 3


def _largest_root_by_bracketing(H, f):
    """The largest mu with prod(lambda_i(H) + mu) = f, by Brent's method on the eigenvalues of H.

    prod(lambda_i + mu) vanishes at mu = -lambda_min, increases to the right of it and is at least
    (lambda_min + mu)^d there, so the root lies in [-lambda_min, -lambda_min + f^(1/d)] (bracketed with
    twice that width, safe from rounding).
    """
    lam = np.linalg.eigvalsh(H)
    d = len(lam)
    lo = -lam[0]
    hi = lo + 2 * f ** (1.0 / d)
    return brentq(lambda mu: np.prod(lam + mu) - f, lo, hi, xtol=1e-15, rtol=4 * np.finfo(float).eps, maxiter=500)


@pytest.mark.parametrize("d", [2, 3])
def test_optimal_value_batched_equals_bracketed_root(d):
    """The batched root (closed form in 2-D, Newton in 3-D) against Brent's method, matrix by matrix."""
    rng = np.random.default_rng(3 + d)
    count = 200
    H = np.array([random_symmetric(rng, d, 2.0) for _ in range(count)])
    H[:4] = np.eye(d) * np.array([-1.0, 0.0, 0.5, -3.0])[:, None, None]  # repeated eigenvalues
    H[4] = np.diag(np.arange(d) * 1e-9)  # nearly repeated
    f = rng.uniform(0.01, 5.0, size=count)
    f[5] = 1e-8  # tiny f: the root hugs -lambda_min
    mu, A = optimal_value(H, f)
    expected = np.array([_largest_root_by_bracketing(H[i], f[i]) for i in range(count)])
    assert np.allclose(mu, expected, rtol=1e-11, atol=1e-11)
    M = H + mu[:, None, None] * np.eye(d)
    assert np.allclose(np.linalg.det(M), f, rtol=1e-9)
    # the maximiser is the normalised inverse of M (the AM-GM equality case)
    Minv = np.linalg.inv(M)
    assert np.allclose(A, Minv / np.trace(Minv, axis1=1, axis2=2)[:, None, None], atol=1e-9)


def test_optimal_value_3d_batched_root():
    rng = np.random.default_rng(4)
    H = np.array([random_symmetric(rng, 3, 2.0) for _ in range(300)])
    H[:5] = np.eye(3) * np.array([-1.0, 0.0, 0.5, 2.0, -3.0])[:, None, None]  # repeated eigenvalues
    f = rng.uniform(0.01, 5.0, size=300)
    mu, A = optimal_value(H, f)
    M = H + mu[:, None, None] * np.eye(3)
    assert np.allclose(np.linalg.det(M), f, rtol=1e-9)
    lam = np.linalg.eigvalsh(M)
    assert np.all(lam[:, 0] > 0)
    # largest root: mu = the root of prod(lambda_i(H) + mu) = f right of -lambda_min(H)
    ev = np.linalg.eigvalsh(H)
    assert np.all(mu > -ev[:, 0])
    assert np.allclose(np.trace(A, axis1=1, axis2=2), 1.0)


# ---------------------------------------------------------------------------
# the discrete maximum over stencils
# ---------------------------------------------------------------------------

def _hess(diag, cross, d):
    H = np.eye(d) + np.diag(diag)
    for p, (k, l) in enumerate(PAIRS[d]):
        H[k, l] = H[l, k] = cross[p]
    return H


def _check_field(fld, diag, cp, cm, f, d):
    """The returned controls are admissible for the returned stencils and attain the value."""
    A, H = fld.controls, fld.hessian
    assert np.trace(A) == pytest.approx(1.0, abs=1e-12)
    assert np.linalg.eigvalsh(A).min() >= -1e-14
    assert np.allclose(np.diag(H), 1 + diag, atol=1e-14)
    for p, (k, l) in enumerate(PAIRS[d]):
        if A[k, l] > 1e-12:
            assert H[k, l] == pytest.approx(cp[p], abs=1e-14)
        elif A[k, l] < -1e-12:
            assert H[k, l] == pytest.approx(cm[p], abs=1e-14)
    assert objective(A, H, f) == pytest.approx(float(fld.value), abs=1e-10)
    assert float(fld.source) == pytest.approx(d * (max(np.linalg.det(A), 0) * f) ** (1 / d), abs=1e-10)


def _unconstrained_admissible(diag, cp, cm, f, d, signs):
    H = _hess(diag, [cp[p] if s > 0 else cm[p] for p, s in enumerate(signs)], d)
    w, Q = np.linalg.eigh(H)
    # mu: largest root of prod(w + mu) = f, by bisection (independent of the code)
    lo, hi = -w[0], -w[0] + f ** (1 / d) + 10
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if np.prod(w + mid) < f else (lo, mid)
    Minv = np.linalg.inv(H + hi * np.eye(d))
    A = Minv / np.trace(Minv)
    return all(s * A[k, l] >= 0 for s, (k, l) in zip(signs, PAIRS[d])), hi


def test_discrete_max_2d_vs_brute_force():
    rng = np.random.default_rng(21)
    kinds = {"neither": 0, "some": 0}
    for case in range(16):
        diag = rng.uniform(-2.0, 2.0, size=2)
        cp, cm = rng.uniform(-1.5, 1.5, size=1), rng.uniform(-1.5, 1.5, size=1)
        if case % 2 == 0:  # force the case where neither unconstrained optimum is admissible
            cp, cm = np.abs(cp), -np.abs(cm)
        f = rng.uniform(0.1, 3.0)
        fld = optimal_controls(diag[None], cp[None], cm[None], np.array([f]))
        fld1 = type(fld)(*(np.asarray(a)[0] for a in (fld.value, fld.controls, fld.hessian, fld.source,
                                                        fld.constrained)))
        bf = max(brute_force(_hess(diag, cp, 2), f, signs=(1,), seed=case),
                 brute_force(_hess(diag, cm, 2), f, signs=(-1,), seed=case))
        value = float(fld1.value)
        assert bf <= value + 1e-9, (case, bf, value)
        assert bf >= value - 1e-6, (case, bf, value)
        _check_field(fld1, diag, cp, cm, f, 2)
        adm = [_unconstrained_admissible(diag, cp, cm, f, 2, s) for s in ((1,), (-1,))]
        if not any(a for a, _ in adm):
            kinds["neither"] += 1
            assert bool(fld1.constrained)
            assert abs(fld1.controls[0, 1]) < 1e-12  # the optimum lies on the face alpha_12 = 0
        else:
            kinds["some"] += 1
            best_adm = max(m for a, m in adm if a)
            assert value == pytest.approx(best_adm, abs=1e-9)
    assert kinds["neither"] >= 8 and kinds["some"] >= 2


def test_discrete_max_3d_vs_brute_force():
    rng = np.random.default_rng(33)
    n_partly_inadmissible = 0
    for case in range(6):
        diag = rng.uniform(-1.5, 1.5, size=3)
        cp, cm = rng.uniform(-1.0, 1.0, size=3), rng.uniform(-1.0, 1.0, size=3)
        if case < 4:  # pairs whose two stencils both contradict their unconstrained sign
            cp, cm = np.abs(cp), -np.abs(cm)
        f = rng.uniform(0.2, 3.0)
        fld = optimal_controls(diag[None], cp[None], cm[None], np.array([f]))
        value = float(fld.value[0])
        bf = -np.inf
        n_ok = 0
        for signs in product((1, -1), repeat=3):
            H = _hess(diag, [cp[p] if s > 0 else cm[p] for p, s in enumerate(signs)], 3)
            bf = max(bf, brute_force(H, f, signs=signs, starts=3, seed=case))
            n_ok += _unconstrained_admissible(diag, cp, cm, f, 3, signs)[0]
        n_partly_inadmissible += n_ok < 8
        assert bf <= value + 1e-9, (case, bf, value)
        assert bf >= value - 1e-6, (case, bf, value)
        one = type(fld)(*(np.asarray(a)[0] for a in (fld.value, fld.controls, fld.hessian, fld.source,
                                                      fld.constrained)))
        _check_field(one, diag, cp, cm, f, 3)
        if n_ok == 0:
            assert bool(one.constrained)
    assert n_partly_inadmissible >= 4


@pytest.mark.parametrize("positive", [True, False])
def test_discrete_max_3d_at_reflected_vertices_vs_brute_force(positive):
    """Vertices on a face normal to an axis k: the two pairs with k have opposite stencils (D- = -D+), as even
    reflection makes them.  With both D+ > 0 the maximum has those two controls zero (the normal axis decouples:
    the kernel's shortcut); with other signs it is searched over one of each mirrored pair.  Either way the value
    is the brute force's over all sign combinations, and the controls attain it."""
    rng = np.random.default_rng(41 if positive else 43)
    for case in range(6):
        k = case % 3
        p, q = [(0, 1), (0, 2), (1, 2)][k]
        diag = rng.uniform(-0.6, 0.6, size=3)
        cp = rng.uniform(-0.5, 0.5, size=3)
        cm = rng.uniform(-0.5, 0.5, size=3)
        if positive:
            cp[p], cp[q] = abs(cp[p]) + 0.05, abs(cp[q]) + 0.05
        else:
            cp[p], cp[q] = -abs(cp[p]) - 0.05, (1 if case % 2 else -1) * (abs(cp[q]) + 0.05)
        cm[p], cm[q] = -cp[p], -cp[q]
        f = rng.uniform(0.3, 2.0)
        fld = optimal_controls(diag[None], cp[None], cm[None], np.array([f]))
        value = float(fld.value[0])
        bf = max(brute_force(_hess(diag, [cp[t] if s > 0 else cm[t] for t, s in enumerate(signs)], 3), f,
                             signs=signs, starts=3, seed=case) for signs in product((1, -1), repeat=3))
        assert bf <= value + 1e-9, (case, bf, value)
        assert bf >= value - 1e-6, (case, bf, value)
        one = type(fld)(*(np.asarray(a)[0] for a in (fld.value, fld.controls, fld.hessian, fld.source,
                                                      fld.constrained)))
        _check_field(one, diag, cp, cm, f, 3)
        (i, j), (r, s) = PAIRS[3][p], PAIRS[3][q]
        if positive:
            assert one.controls[i, j] == 0.0 and one.controls[r, s] == 0.0 and bool(one.constrained)
        else:
            assert abs(one.controls[i, j]) > 1e-6  # a reward for the control: not on the decoupled face
        # the NumPy reference (its own search over all combinations and faces) gives the same maximum
        ref = optimal_controls(diag[None], cp[None], cm[None], np.array([f]), kernels="numpy")
        assert float(ref.value[0]) == pytest.approx(value, rel=1e-13, abs=1e-13)


def test_discrete_max_batched_equals_pointwise():
    rng = np.random.default_rng(5)
    S = (4, 5)
    diag = rng.uniform(-1, 1, size=S + (3,))
    cp = rng.uniform(-1, 1, size=S + (3,))
    cm = rng.uniform(-1, 1, size=S + (3,))
    f = rng.uniform(0.5, 2, size=S)
    fld = optimal_controls(diag, cp, cm, f)
    for i in np.ndindex(S):
        one = optimal_controls(diag[i][None], cp[i][None], cm[i][None], f[i][None])
        assert fld.value[i] == pytest.approx(one.value[0], abs=1e-13)
        assert np.allclose(fld.controls[i], one.controls[0], atol=1e-13)


def test_discrete_max_reduces_to_closed_form_when_stencils_agree():
    # if both cross differences coincide, the stencil choice does not matter
    rng = np.random.default_rng(6)
    diag = rng.uniform(-1, 1, size=(50, 3))
    c = rng.uniform(-1, 1, size=(50, 3))
    f = rng.uniform(0.5, 2, size=50)
    fld = optimal_controls(diag, c, c, f)
    H = np.array([_hess(diag[i], c[i], 3) for i in range(50)])
    mu, _ = optimal_value(H, f)
    assert np.allclose(fld.value, mu, atol=1e-12)
    assert not fld.constrained.any()


# ---------------------------------------------------------------------------
# the thesis's parametrisation
# ---------------------------------------------------------------------------

def _random_S1(rng, d, count):
    B = rng.normal(size=(count, d, d))
    A = B @ np.swapaxes(B, 1, 2)
    return A / np.trace(A, axis1=1, axis2=2)[:, None, None]


def _P2(theta):
    """P(theta) of (3.2)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, s], [-s, c]])


def test_thesis_alpha_formulas_2d():
    """The 2-D controls from (3.1)-(3.2) by matrix products, independently of the alpha formulas.

    The printed alpha_ij of (3.3), which define the scheme, are P(-theta)^T D(a) P(-theta): (3.1) with
    theta -> -theta (alpha_11, alpha_22 unchanged, alpha_12 of opposite sign).
    """
    rng = np.random.default_rng(7)
    a = rng.uniform(0, 1, 100)
    th = rng.uniform(-np.pi, np.pi, 100)
    A = controls_from_thesis_angles(a, th)
    for i in range(100):
        D = np.diag([a[i], 1 - a[i]])
        expected = _P2(-th[i]).T @ D @ _P2(-th[i])
        assert np.allclose(A[i], expected, atol=1e-14)
        as_31 = _P2(th[i]).T @ D @ _P2(th[i])  # (3.1) literally
        assert np.allclose(np.diag(A[i]), np.diag(as_31), atol=1e-14)
        assert A[i, 0, 1] == pytest.approx(-as_31[0, 1], abs=1e-14)
    # symmetric, trace one, eigenvalues a and 1 - a, so 2 sqrt(a(1-a) f) = 2 (det A f)^(1/2)
    assert np.array_equal(A[:, 1, 0], A[:, 0, 1])
    assert np.allclose(np.trace(A, axis1=1, axis2=2), 1)
    assert np.allclose(np.linalg.det(A), a * (1 - a), atol=1e-14)
    assert np.allclose(np.sort(np.linalg.eigvalsh(A), axis=1), np.sort(np.stack([a, 1 - a], 1), axis=1))
    # theta = 0: D itself; theta = pi/4: equal diagonal, alpha_12 = (1 - 2a)/2
    assert np.allclose(controls_from_thesis_angles(a, 0 * a), np.stack([np.diag([x, 1 - x]) for x in a]))
    A45 = controls_from_thesis_angles(a, np.full(100, np.pi / 4))
    assert np.allclose(A45[:, 0, 0], 0.5) and np.allclose(A45[:, 0, 1], 0.5 * (1 - 2 * a))


def test_thesis_round_trip_2d():
    rng = np.random.default_rng(8)
    A = _random_S1(rng, 2, 200)
    A[0] = np.eye(2) / 2  # isotropic: theta arbitrary
    A[1] = np.diag([1.0, 0.0])
    a, th = thesis_angles(A)
    assert np.all((a >= -1e-15) & (a <= 1 + 1e-15))
    assert np.allclose(controls_from_thesis_angles(a, th), A, atol=1e-13)
    assert np.allclose(np.minimum(a, 1 - a), np.linalg.eigvalsh(A)[:, 0], atol=1e-13)


def _rotation(axis, angle):
    """The elementary rotation about coordinate axis ``axis`` (0 = x, 1 = y, 2 = z)."""
    c, s = np.cos(angle), np.sin(angle)
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(3)
    R[i, i] = R[j, j] = c
    R[i, j], R[j, i] = (-s, s) if axis != 1 else (s, -s)
    return R


def _P_thesis(th, ph, ps):
    """P of (3.4)-(3.5) as the rotation R_z(psi) R_y(phi) R_x(theta) (yaw, pitch, roll).

    Its first two rows are those printed in (3.5); the printed third row repeats an entry, the
    product's is (-sin phi, cos phi sin theta, cos phi cos theta).
    """
    return _rotation(2, ps) @ _rotation(1, ph) @ _rotation(0, th)


def test_thesis_alpha_formulas_3d():
    rng = np.random.default_rng(9)
    assert np.allclose(_rotation(2, np.pi / 2) @ [1.0, 0, 0], [0, 1.0, 0])  # right-handed
    assert np.allclose(_rotation(1, np.pi / 2) @ [0, 0, 1.0], [1.0, 0, 0])
    assert np.allclose(_rotation(0, np.pi / 2) @ [0, 1.0, 0], [0, 0, 1.0])
    for _ in range(30):
        a1 = rng.uniform(0, 1)
        a2 = rng.uniform(0, 1 - a1)
        a3 = 1 - a1 - a2
        th, ph, ps = rng.uniform(-np.pi, np.pi, 3)
        A = controls_from_thesis_angles(a1, a2, th, ph, ps)
        P = _P_thesis(th, ph, ps)
        assert np.allclose(P @ P.T, np.eye(3), atol=1e-14) and np.linalg.det(P) == pytest.approx(1.0)
        assert np.allclose(A, P.T @ np.diag([a1, a2, a3]) @ P, atol=1e-14)
        # the rows of P are eigenvectors of A with eigenvalues a1, a2, 1 - a1 - a2
        for row, a in zip(P, (a1, a2, a3)):
            assert np.allclose(A @ row, a * row, atol=1e-14)
        # alpha_11, alpha_22, alpha_33, alpha_13, alpha_23 as printed below (3.6) in the thesis
        ct, st, cp, sp, cs, ss = np.cos(th), np.sin(th), np.cos(ph), np.sin(ph), np.cos(ps), np.sin(ps)
        a11 = cs**2 * cp**2 * a1 + ss**2 * cp**2 * a2 + sp**2 * a3
        a22 = ((-ss * ct + cs * sp * st) ** 2 * a1 + (cs * ct + ss * sp * st) ** 2 * a2 + cp**2 * st**2 * a3)
        a33 = (ss * st + cs * sp * ct) ** 2 * a1 + (-cs * st + ss * sp * ct) ** 2 * a2 + cp**2 * ct**2 * a3
        a13 = (cs * cp * (ss * st + cs * sp * ct) * a1 + ss * cp * (-cs * st + ss * sp * ct) * a2
               - sp * cp * ct * a3)
        a23 = ((-ss * ct + cs * sp * st) * (ss * st + cs * sp * ct) * a1
               + (cs * ct + ss * sp * st) * (-cs * st + ss * sp * ct) * a2 + cp**2 * st * ct * a3)
        # the printed alpha_12 has sin(psi) cos(theta) in its second term where P^T D P has sin(psi) cos(phi)
        a12 = (cs * cp * (-ss * ct + cs * sp * st) * a1 + ss * cp * (cs * ct + ss * sp * st) * a2
               - sp * cp * st * a3)
        for (k, l), printed in {(0, 0): a11, (1, 1): a22, (2, 2): a33, (0, 2): a13, (1, 2): a23,
                                (0, 1): a12}.items():
            assert A[k, l] == pytest.approx(printed, abs=1e-14), (k, l)
        assert np.linalg.det(A) == pytest.approx(a1 * a2 * a3, abs=1e-14)


def test_thesis_round_trip_3d():
    rng = np.random.default_rng(10)
    A = _random_S1(rng, 3, 200)
    A[0] = np.eye(3) / 3
    A[1] = np.diag([0.5, 0.5, 0.0])
    a1, a2, th, ph, ps = thesis_angles(A)
    assert np.all(a1 >= -1e-14) and np.all(a2 >= -1e-14) and np.all(1 - a1 - a2 >= -1e-14)
    assert np.allclose(controls_from_thesis_angles(a1, a2, th, ph, ps), A, atol=1e-12)


def test_controls_from_angles_rejects_wrong_arity():
    with pytest.raises(ValueError, match="expected"):
        controls_from_thesis_angles(0.1, 0.2, 0.3)
