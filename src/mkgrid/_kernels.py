r"""Compiled (numba) kernel of the 3-D exact discrete maximum over controls and stencils.

It computes what :func:`mkgrid.controls.optimal_controls` computes with NumPy
(the tested reference), one vertex at a time: the eight stencil combinations in
closed form, the weak-duality bound, and the faces only where the bound asks
for them.  Imported only when numba is installed.

Speed: :math:`\mu(H)` is 1-Lipschitz in :math:`H` (it is a maximum of
:math:`-\mathrm{tr}(AH) + \dots` over :math:`A \succeq 0` with unit trace), so
:math:`\mu(H') \le \mu(H) + \|H'-H\|_F`.  After the first combination (started
from the Gershgorin bound) every other root starts there: right of its root,
where Newton's iterates decrease monotonically, and typically one or two steps
away, since the combinations differ by :math:`O(h^2)` in their cross entries.
A face is searched only where the full combination with its free signs, an
upper bound of the face's maximum, beats the best so far (the others cannot
win: the same controls, fewer roots); the per-vertex functions are inlined into
the loop and their scratch arrays allocated once per chunk (measured, one
thread, Examples 4-6 at 40^3: 0.78-0.82 of the time before, bit-identical).
A face's controls are formed only where its value can win, and its start
skips the two powers of its fallback where ``upper`` is provably the smaller
(measured, one thread, Examples 4 and 6 at 80^3: the uncertified vertices --
9 and 4 % of them, mostly on the boundary, nearly all searching the faces --
in 0.61-0.65 of the time before, all vertices 0.83-0.90, bit-identical).  On the reflected faces a mirrored
axis halves the search and, where its two pairs' stencils both penalise the control, decouples it
(:func:`_mirror_axis`, :func:`_decoupled`); with the cheaper root solves (:func:`_upper_root`, Newton's stop),
measured, one thread, Example 4 at 80^3: the whole kernel in 0.75 of the time before, the values equal to
rounding (``docs/method.md``).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

_PAIRS = np.array([[0, 1], [0, 2], [1, 2]])


@njit(cache=True, inline="always")
def _det3(a, b, c, x, y, z):
    # symmetric [[a, x, y], [x, b, z], [y, z, c]]
    return a * (b * c - z * z) - x * (x * c - z * y) + y * (x * z - b * y)


@njit(cache=True, inline="always")
def _monotone_step(mu, p, dp):
    """One monotone Newton step from the right of the root: ``(mu - step, step)``, the step never negative."""
    step = p / dp if dp > 0 else 0.0
    if step < 0:
        step = 0.0
    return mu - step, step


@njit(cache=True, inline="always")
def _descend(mu, p, dp):
    """One monotone Newton step from the right of the root; returns (mu, converged)."""
    mu, step = _monotone_step(mu, p, dp)
    return mu, step <= 1e-15 * (1.0 + abs(mu))


@njit(cache=True, inline="always")
def _det_polynomial(a, b, c, x, y, z):
    r"""``(c2, c1, c0)``: :math:`\det(H + \mu I) = \mu^3 + c_2\mu^2 + c_1\mu + c_0` for the symmetric
    ``H = [[a, x, y], [x, b, z], [y, z, c]]``."""
    return a + b + c, a * b - x * x + a * c - y * y + b * c - z * z, _det3(a, b, c, x, y, z)


@njit(cache=True, inline="always")
def _det_step(mu, c2, c1, c0, f):
    r"""Newton's monotone step on :math:`\det(H + \mu I) - f` (:func:`_det_polynomial`'s coefficients):
    ``(mu, step, dp)``, ``dp`` the derivative where the step was taken."""
    p = ((mu + c2) * mu + c1) * mu + c0 - f
    dp = (3.0 * mu + 2.0 * c2) * mu + c1
    mu, step = _monotone_step(mu, p, dp)
    return mu, step, dp


@njit(cache=True)
def _newton3(a, b, c, x, y, z, f, mu):
    """Largest root of det(H + mu I) = f by monotone Newton from ``mu`` (right of the root)."""
    c2, c1, c0 = _det_polynomial(a, b, c, x, y, z)
    for _ in range(60):
        mu, step, dp = _det_step(mu, c2, c1, c0, f)
        # after a step s Newton leaves about K s^2 with K = p''/(2p') > 0 (quadratic convergence): stop once that
        # is a tenth of the step test's tolerance, one evaluation of p before the step test would
        tol = 1e-15 * (1.0 + abs(mu))
        if step <= tol or step * step * (3.0 * (mu + step) + c2) <= 0.1 * tol * dp:
            break
    return mu


@njit(cache=True)
def _upper_root(a, b, c, x, y, z, f, mu):
    """An upper bound of :func:`_newton3`'s root, close to it: the same monotone iteration, stopped once a step is
    below ``1e-6`` relative (the iterates never pass the root, and the next one would be ~1e-12 from it)."""
    c2, c1, c0 = _det_polynomial(a, b, c, x, y, z)
    for _ in range(60):
        mu, step, _ = _det_step(mu, c2, c1, c0, f)
        if step <= 1e-6 * (1.0 + abs(mu)):
            break
    return mu


@njit(cache=True, inline="always")
def _gershgorin_start(a, b, c, x, y, z, f13):
    return -min(a - abs(x) - abs(y), b - abs(x) - abs(z), c - abs(y) - abs(z)) + f13


@njit(cache=True)
def _inverse_into(a, b, c, x, y, z, out):
    """out = adj(M) / tr(adj(M)) for the symmetric M = [[a, x, y], [x, b, z], [y, z, c]]."""
    A00 = b * c - z * z
    A11 = a * c - y * y
    A22 = a * b - x * x
    r = 1.0 / (A00 + A11 + A22)
    out[0, 0] = A00 * r
    out[1, 1] = A11 * r
    out[2, 2] = A22 * r
    out[0, 1] = out[1, 0] = (y * z - x * c) * r
    out[0, 2] = out[2, 0] = (x * z - y * b) * r
    out[1, 2] = out[2, 1] = (x * y - a * z) * r


@njit(cache=True, inline="always")
def _admissible_full(a, b, c, x, y, z, s0, s1, s2, tol):
    """Sign test of A = adj(M)/tr(adj M) for M = H + mu I, without forming A (tr adj M > 0)."""
    t = (b * c - z * z) + (a * c - y * y) + (a * b - x * x)
    e = -tol * t
    return s0 * (y * z - x * c) >= e and s1 * (x * z - y * b) >= e and s2 * (x * y - a * z) >= e


@njit(cache=True, inline="always")
def _face_root(Hkk, Hll, Hmm, Hkm, Hlm, f, f13, upper):
    """Value of the face with pair (k, l) zero and the two others free (``m`` the third index).

    ``upper`` is any value at least the face's maximum (a restricted maximum
    is at most the unconstrained one), used as a start when it is the closer;
    ``f13`` is ``f ** (1 / 3)``.  Its controls, only where they are needed,
    come from :func:`_face_controls`.
    """
    lo_k = 0.5 * (Hkk + Hmm) - np.hypot(0.5 * (Hkk - Hmm), Hkm)
    lo_l = 0.5 * (Hll + Hmm) - np.hypot(0.5 * (Hll - Hmm), Hlm)
    lo = max(-lo_k, -lo_l)
    if upper < lo + 1.25 * f13:
        # 1.25 f^(1/3) < (2f)^(1/3) with a margin far above rounding, so the start below would be upper: the
        # same start (bit-identical iterates) without its two powers, the usual case (upper is the closer)
        mu = upper
    else:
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
    return mu


@njit(cache=True, inline="always")
def _face_controls(a, b, c, x, y, z, k, l, Hkm, Hlm, Hmm, mu, A):
    r"""Controls of the face (pair (k, l) zero, ``m`` the third index) at its value ``mu``: the inverse of
    :math:`H + \mu I` with the (k, l) entry replaced by the eliminated :math:`H_{km} H_{lm} / (H_{mm} + \mu)`."""
    e = Hkm * Hlm / (Hmm + mu)
    if k == 0 and l == 1:
        x = e
    elif k == 0:
        y = e
    else:
        z = e
    _inverse_into(a + mu, b + mu, c + mu, x, y, z, A)
    A[k, l] = 0.0
    A[l, k] = 0.0


@njit(cache=True, inline="always")
def _admissible(A, s0, s1, s2, tol):
    return s0 * A[0, 1] >= -tol and s1 * A[0, 2] >= -tol and s2 * A[1, 2] >= -tol


@njit(cache=True, inline="always")
def _store_hessian(H, a, b, c, x, y, z):
    H[0, 0], H[1, 1], H[2, 2] = a, b, c
    H[0, 1] = H[1, 0] = x
    H[0, 2] = H[2, 0] = y
    H[1, 2] = H[2, 1] = z


@njit(cache=True, inline="always")
def _match_stencil(A, s0, s1, s2):
    """The stencil used must match the control: tiny wrong-signed entries become zero."""
    if s0 * A[0, 1] < 0:
        A[0, 1] = A[1, 0] = 0.0
    if s1 * A[0, 2] < 0:
        A[0, 2] = A[2, 0] = 0.0
    if s2 * A[1, 2] < 0:
        A[1, 2] = A[2, 1] = 0.0


@njit(cache=True, inline="always")
def _certified(a, b, c, cp, cm, f, f13, tol, best_A, best_H):
    r"""Shortcut with a certificate; returns the value, or NaN when it does not apply.

    With :math:`\bar H` the mean of the two cross stencils and
    :math:`\Delta_{kl} = D^+_{kl} - D^-_{kl}`, every combination satisfies
    :math:`H^\tau = \bar H + \tfrac12\tau\Delta`, so for :math:`A` admissible
    for :math:`\sigma'`, :math:`\Phi(A, H^{\sigma'}) = \Phi(A,\bar H) -
    \sum|\alpha_{kl}|\Delta_{kl} \le \Phi(A, H^\tau)` whenever :math:`\tau`
    agrees with :math:`\sigma'` on the pairs with :math:`\Delta_{kl} < 0` (on
    the others :math:`-|\alpha|\Delta \le \pm\alpha\Delta`).  Hence the
    discrete maximum is at most :math:`\max_\tau \mu_\tau` over the
    combinations :math:`\tau` that flip a reference :math:`\sigma` on subsets of
    those pairs -- for any :math:`\sigma`.  If the best of them is admissible,
    it is the maximum.  :math:`\sigma` is predicted from the signs of the
    optimal control of :math:`\bar H`.
    """
    xm, ym, zm = 0.5 * (cp[0] + cm[0]), 0.5 * (cp[1] + cm[1]), 0.5 * (cp[2] + cm[2])
    # the mean's root only predicts the signs and bounds the others' starts: an upper bound close to it will do
    mum = _upper_root(a, b, c, xm, ym, zm, f, _gershgorin_start(a, b, c, xm, ym, zm, f13))
    r0 = 1 if ym * zm - xm * (c + mum) >= 0 else -1
    r1 = 1 if xm * zm - ym * (b + mum) >= 0 else -1
    r2 = 1 if xm * ym - (a + mum) * zm >= 0 else -1
    n0, n1, n2 = cp[0] < cm[0], cp[1] < cm[1], cp[2] < cm[2]
    top = -np.inf
    t0 = t1 = t2 = 0
    tmu = 0.0
    for mask in range(8):
        f0, f1, f2 = (mask & 1) != 0, (mask & 2) != 0, (mask & 4) != 0
        if (f0 and not n0) or (f1 and not n1) or (f2 and not n2):
            continue
        s0 = -r0 if f0 else r0
        s1 = -r1 if f1 else r1
        s2 = -r2 if f2 else r2
        x = cp[0] if s0 > 0 else cm[0]
        y = cp[1] if s1 > 0 else cm[1]
        z = cp[2] if s2 > 0 else cm[2]
        # 1-Lipschitz: mu(H) <= mu(Hbar) + ||H - Hbar||_F, a start right of the root
        start = mum + np.sqrt(2.0 * ((x - xm) ** 2 + (y - ym) ** 2 + (z - zm) ** 2))
        mu = _newton3(a, b, c, x, y, z, f, start)
        if mu > top:
            top, t0, t1, t2, tmu = mu, s0, s1, s2, mu
    x = cp[0] if t0 > 0 else cm[0]
    y = cp[1] if t1 > 0 else cm[1]
    z = cp[2] if t2 > 0 else cm[2]
    if not _admissible_full(a + tmu, b + tmu, c + tmu, x, y, z, t0, t1, t2, tol):
        return np.nan
    _inverse_into(a + tmu, b + tmu, c + tmu, x, y, z, best_A)
    _store_hessian(best_H, a, b, c, x, y, z)
    _match_stencil(best_A, t0, t1, t2)
    return top


@njit(cache=True, inline="always")
def _mirror_axis(cp, cm):
    r"""``(p, q)``, the pairs (indices of :math:`(0,1), (0,2), (1,2)`) of the first axis whose two pairs have
    opposite cross stencils, :math:`D^-_p = -D^+_p` and :math:`D^-_q = -D^+_q` exactly; ``(-1, -1)`` where no axis
    has.  The even reflection across a face normal to the axis makes them so, bit for bit (every operation of the
    two differences is the other's negated); a sum is zero exactly when one value is the other negated."""
    e0, e1, e2 = cp[0] + cm[0] == 0.0, cp[1] + cm[1] == 0.0, cp[2] + cm[2] == 0.0
    if e0 and e1:
        return 0, 1
    if e0 and e2:
        return 0, 2
    if e1 and e2:
        return 1, 2
    return -1, -1


@njit(cache=True)
def _decoupled(a, b, c, cp, cm, f, f13, tol, p, q, A, best_A, best_H):
    r"""The maximum where the mirrored axis decouples (:func:`_mirror_axis` gave ``p, q``); returns the value, or
    NaN where it does not apply.

    It applies where :math:`w_p = D^+_p > 0` and :math:`w_q > 0`.  Then every admissible :math:`A` pays
    :math:`-2\alpha_p D^{\sigma_p}_p = -2|\alpha_p| w_p \le 0`, and the :math:`A'` with
    :math:`\alpha_p = \alpha_q = 0` (block diagonal: still positive semi-definite, same trace) does at least as
    well on both counts: the linear terms vanish and :math:`\det A' = \alpha_{kk}\det A_{rest} \ge \det A`
    (Fischer's inequality).  So the maximum lies on the three faces with :math:`\alpha_p = \alpha_q = 0` (the
    third pair's sign +, -, 0), searched here in the face search's order: the same value without the eight
    combinations, their bounds and the other sixteen faces.
    """
    if not (cp[p] > 0.0 and cp[q] > 0.0):
        return np.nan
    r = 3 - p - q
    best = -np.inf
    sig = 0
    for s in (1, -1, 0):
        e = cp[r] if s > 0 else (cm[r] if s < 0 else 0.0)
        x = e if r == 0 else 0.0
        y = e if r == 1 else 0.0
        z = e if r == 2 else 0.0
        mu = _newton3(a, b, c, x, y, z, f, _gershgorin_start(a, b, c, x, y, z, f13))
        if not mu > best:
            continue
        _inverse_into(a + mu, b + mu, c + mu, x, y, z, A)
        entry = A[0, 1] if r == 0 else (A[0, 2] if r == 1 else A[1, 2])
        if s * entry >= -tol:
            best, sig = mu, s
            best_A[:, :] = A
            _store_hessian(best_H, a, b, c, x, y, z)
    _match_stencil(best_A, sig if r == 0 else 0, sig if r == 1 else 0, sig if r == 2 else 0)
    return best


@njit(cache=True, inline="always")
def _vertex(d, cp, cm, f, tol, combos, faces, A, best_A, best_H, mus, oks):
    r"""Exact discrete maximum at one vertex; returns (value, constrained).

    Where an axis is mirrored (:func:`_mirror_axis`: pairs ``p, q``), flipping the signs of both pairs maps each
    combination and face onto one of equal value: :math:`A \mapsto DAD` and :math:`H \mapsto DHD` with
    :math:`D` the reflection of that axis leave :math:`\mathrm{tr}(AH)` and :math:`\det A` as they are (and every
    root bit for bit: only squares and the product of the three cross entries enter).  Only one of each pair is
    searched, the first in the search's order, which wins an exact tie anyway.
    """
    a, b, c = 1.0 + d[0], 1.0 + d[1], 1.0 + d[2]
    f13 = f ** (1.0 / 3.0)
    p, q = _mirror_axis(cp, cm)
    if p >= 0:
        split = _decoupled(a, b, c, cp, cm, f, f13, tol, p, q, A, best_A, best_H)
        if split == split:
            return split, True
    quick = _certified(a, b, c, cp, cm, f, f13, tol, best_A, best_H)
    if quick == quick:
        return quick, False
    # the combination index has bit 4, 2, 1 for a minus sign on pair 0, 1, 2: the mirror flips pairs p and q
    mirror = 0 if p < 0 else (4 >> p) | (4 >> q)
    first = 4 >> p if p >= 0 else 0  # the mirrored combinations are those with this bit set (and come later)
    best = -np.inf
    top = -np.inf
    sig0 = sig1 = sig2 = 0
    x0 = y0 = z0 = 0.0
    mu0 = 0.0
    for qc in range(8):
        if qc & first:
            mus[qc] = mus[qc ^ mirror]
            oks[qc] = oks[qc ^ mirror]
            continue
        s0, s1, s2 = combos[qc, 0], combos[qc, 1], combos[qc, 2]
        x = cp[0] if s0 > 0 else cm[0]
        y = cp[1] if s1 > 0 else cm[1]
        z = cp[2] if s2 > 0 else cm[2]
        if qc == 0:
            start = _gershgorin_start(a, b, c, x, y, z, f13)
        else:
            start = mu0 + np.sqrt(2.0 * ((x - x0) ** 2 + (y - y0) ** 2 + (z - z0) ** 2))
        mu = _newton3(a, b, c, x, y, z, f, start)
        if qc == 0:
            x0, y0, z0, mu0 = x, y, z, mu
        ok = _admissible_full(a + mu, b + mu, c + mu, x, y, z, s0, s1, s2, tol)
        mus[qc] = mu
        oks[qc] = ok
        top = max(top, mu)
        if ok and mu > best:
            best = mu
            _inverse_into(a + mu, b + mu, c + mu, x, y, z, best_A)
            _store_hessian(best_H, a, b, c, x, y, z)
            sig0, sig1, sig2 = s0, s1, s2
    constrained = False
    if top > best:
        # weak-duality bound of each inadmissible combination that promises more
        suspect = False
        for qc in range(8):
            if qc & first or oks[qc] or not (mus[qc] > best + 1e-14 * (1.0 + abs(mus[qc]))):
                continue
            s0, s1, s2 = combos[qc, 0], combos[qc, 1], combos[qc, 2]
            x = cp[0] if s0 > 0 else cm[0]
            y = cp[1] if s1 > 0 else cm[1]
            z = cp[2] if s2 > 0 else cm[2]
            xn = 0.0 if s0 * x > 0 else x
            yn = 0.0 if s1 * y > 0 else y
            zn = 0.0 if s2 * z > 0 else z
            start = mus[qc] + np.sqrt(2.0 * ((x - xn) ** 2 + (y - yn) ** 2 + (z - zn) ** 2))
            bound = _newton3(a, b, c, xn, yn, zn, f, start)
            if bound > best + 1e-14 * (1.0 + abs(bound)):
                suspect = True
                break
        if suspect:
            for qf_ in range(faces.shape[0]):
                s0, s1, s2 = faces[qf_, 0], faces[qf_, 1], faces[qf_, 2]
                if p >= 0:
                    # a face mirrors onto another unless both its mirrored signs are zero: the one whose first
                    # non-zero mirrored sign is + (earlier in the order) stands for both
                    sp = s0 if p == 0 else (s1 if p == 1 else s2)
                    sq = s0 if q == 0 else (s1 if q == 1 else s2)
                    if sp < 0 or (sp == 0 and sq < 0):
                        continue
                x = cp[0] if s0 > 0 else (cm[0] if s0 < 0 else 0.0)
                y = cp[1] if s1 > 0 else (cm[1] if s1 < 0 else 0.0)
                z = cp[2] if s2 > 0 else (cm[2] if s2 < 0 else 0.0)
                nz = (s0 == 0) + (s1 == 0) + (s2 == 0)
                # the full combination with the same free signs bounds this face
                qf = (4 if s0 < 0 else 0) + (2 if s1 < 0 else 0) + (1 if s2 < 0 else 0)
                upper = mus[qf]
                if not upper > best:
                    continue  # the face's maximum is at most upper: it cannot win
                # the controls only where the value can win (most faces' cannot)
                if nz == 1:
                    if s0 == 0:
                        k, l, Hkk, Hll, Hmm, Hkm, Hlm = 0, 1, a, b, c, y, z
                    elif s1 == 0:
                        k, l, Hkk, Hll, Hmm, Hkm, Hlm = 0, 2, a, c, b, x, z
                    else:
                        k, l, Hkk, Hll, Hmm, Hkm, Hlm = 1, 2, b, c, a, x, y
                    mu = _face_root(Hkk, Hll, Hmm, Hkm, Hlm, f, f13, upper)
                    if mu > best:
                        _face_controls(a, b, c, x, y, z, k, l, Hkm, Hlm, Hmm, mu, A)
                else:
                    mu = _newton3(a, b, c, x, y, z, f, min(upper, _gershgorin_start(a, b, c, x, y, z, f13)))
                    if mu > best:
                        _inverse_into(a + mu, b + mu, c + mu, x, y, z, A)
                if mu > best and _admissible(A, s0, s1, s2, tol):
                    best = mu
                    best_A[:, :] = A
                    _store_hessian(best_H, a, b, c, x, y, z)
                    sig0, sig1, sig2 = s0, s1, s2
                    constrained = True
    _match_stencil(best_A, sig0, sig1, sig2)
    return best, constrained


@njit(cache=True, parallel=True)
def optimal_controls_3d(diag, cp, cm, f, sign_tol, combos, faces):
    """Value, controls, Hessian and face flag per vertex (inputs flattened to ``(n, 3)``, ``(n,)``)."""
    n = f.shape[0]
    value = np.empty(n)
    controls = np.zeros((n, 3, 3))
    hess = np.zeros((n, 3, 3))
    constrained = np.zeros(n, dtype=np.bool_)
    chunk = 4096
    for blk in prange((n + chunk - 1) // chunk):
        # scratch space once per chunk, not per vertex
        A = np.empty((3, 3))
        mus = np.empty(8)
        oks = np.empty(8, dtype=np.bool_)
        for i in range(blk * chunk, min(n, (blk + 1) * chunk)):
            value[i], constrained[i] = _vertex(diag[i], cp[i], cm[i], f[i], sign_tol, combos, faces, A,
                                               controls[i], hess[i], mus, oks)
    return value, controls, hess, constrained


@njit(cache=True)
def build_pattern(cells, offs):
    """One-pass CSR pattern of the reflected stencil (same output as the NumPy builder).

    ``cells`` holds the number of cells along each axis.  Returns ``indptr,
    indices, gather, extra_slot, extra_src, diagonal``; see
    :class:`mkgrid.stencils.StencilPattern`.
    """
    d = cells.shape[0]
    n_off = offs.shape[0]
    nv = 1
    for k in range(d):
        nv *= cells[k] + 1
    strides = np.empty(d, dtype=np.int64)
    stride = 1
    for k in range(d - 1, -1, -1):
        strides[k] = stride
        stride *= cells[k] + 1
    indptr = np.zeros(nv + 1, dtype=np.int64)
    indices = np.empty(nv * n_off, dtype=np.int64)
    gather = np.empty(nv * n_off, dtype=np.int64)
    extra_slot = np.empty(nv * n_off, dtype=np.int64)
    extra_src = np.empty(nv * n_off, dtype=np.int64)
    diagonal = np.empty(nv, dtype=np.int64)
    cols = np.empty(n_off, dtype=np.int64)
    order = np.empty(n_off, dtype=np.int64)
    coord = np.empty(d, dtype=np.int64)
    nnz = 0
    nextra = 0
    for row in range(nv):
        rem = row
        for k in range(d):
            coord[k] = rem // strides[k]
            rem -= coord[k] * strides[k]
        for j in range(n_off):
            c = 0
            for k in range(d):
                t = coord[k] + offs[j, k]
                if t < 0:
                    t = -t
                elif t > cells[k]:
                    t = 2 * cells[k] - t
                c += t * strides[k]
            cols[j] = c
            order[j] = j
        # insertion sort of the offsets by column, stable
        for a in range(1, n_off):
            key = order[a]
            b = a - 1
            while b >= 0 and cols[order[b]] > cols[key]:
                order[b + 1] = order[b]
                b -= 1
            order[b + 1] = key
        last = -1
        for a in range(n_off):
            j = order[a]
            if cols[j] != last:
                indices[nnz] = cols[j]
                gather[nnz] = j * nv + row
                if j == 0:
                    diagonal[row] = nnz
                nnz += 1
                last = cols[j]
            else:
                extra_slot[nextra] = nnz - 1
                extra_src[nextra] = j * nv + row
                if j == 0:
                    diagonal[row] = nnz - 1
                nextra += 1
        indptr[row + 1] = nnz
    return (indptr, indices[:nnz].copy(), gather[:nnz].copy(), extra_slot[:nextra].copy(),
            extra_src[:nextra].copy(), diagonal)


@njit(cache=True, inline="always")
def _vertex_2d(d0, d1, cplus, cminus, f, sign_tol, A, H):
    """The 2-D closed form at one vertex: writes the controls ``A`` and the Hessian ``H``, returns (value,
    constrained)."""
    a, c = 1.0 + d0, 1.0 + d1
    best = -np.inf
    bb = 0.0
    sg = 0
    for s in (1, -1):
        b = cplus if s > 0 else cminus
        mu = -0.5 * (a + c) + np.sqrt((0.5 * (a - c)) ** 2 + b * b + f)
        t = a + c + 2.0 * mu
        if s * (-b) >= -sign_tol * t and mu > best:
            best, bb, sg = mu, b, s
    constrained = sg == 0
    if constrained:
        bb = 0.0
        best = -0.5 * (a + c) + np.sqrt((0.5 * (a - c)) ** 2 + f)
    t = a + c + 2.0 * best
    a12 = -bb / t
    if sg * a12 < 0:
        a12 = 0.0
    A[0, 0] = (c + best) / t
    A[1, 1] = (a + best) / t
    A[0, 1] = A[1, 0] = a12
    H[0, 0], H[1, 1] = a, c
    H[0, 1] = H[1, 0] = bb
    return best, constrained


@njit(cache=True, parallel=True)
def optimal_controls_2d(diag, cp, cm, f, sign_tol):
    """2-D exact discrete maximum (closed forms), same output as the NumPy reference.

    An admissible stencil's unconstrained optimum dominates the diagonal face
    (which is admissible for both), so the face is used only where neither is.
    """
    n = f.shape[0]
    value = np.empty(n)
    controls = np.zeros((n, 2, 2))
    hess = np.zeros((n, 2, 2))
    constrained = np.zeros(n, dtype=np.bool_)
    for i in prange(n):
        value[i], constrained[i] = _vertex_2d(diag[i, 0], diag[i, 1], cp[i, 0], cm[i, 0], f[i], sign_tol,
                                              controls[i], hess[i])
    return value, controls, hess, constrained


def warm_up() -> None:
    """Load (or compile, the first time on a machine) every kernel on tiny inputs."""
    from itertools import product

    combos = np.array(list(product((1, -1), repeat=3)), dtype=np.int64)
    faces = np.array([sg for sg in product((1, -1, 0), repeat=3) if 0 in sg], dtype=np.int64)
    from .stencils import offsets

    offsets_2d = offsets(2)
    z3, z2, f = np.zeros((1, 3)), np.zeros((1, 2)), np.ones(1)
    optimal_controls_3d(z3, z3, z3, f, 1e-12, combos, faces)
    optimal_controls_2d(z2, np.zeros((1, 1)), np.zeros((1, 1)), f, 1e-12)
    build_pattern(np.array([2, 3], dtype=np.int64), np.array(offsets_2d, dtype=np.int64))
