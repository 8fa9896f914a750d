r"""Optimal controls of the discrete HJB equation in closed form.

The pointwise problem (3.37) is, for a symmetric discrete Hessian :math:`H` and
:math:`f > 0`,

.. math::

    V(H, f) = \max_{A \succeq 0,\ \mathrm{tr} A = 1}
              \; -\mathrm{tr}(AH) + n\,(\det A\, f)^{1/n} .

Closed form
-----------
Let :math:`\mu` be the largest root of :math:`\det(H + \mu I) = f`, so that
:math:`M = H + \mu I \succ 0`.  For any admissible :math:`A`,
:math:`-\mathrm{tr}(AH) = \mu - \mathrm{tr}(AM)` and, by the AM-GM inequality
applied to the eigenvalues of :math:`M^{1/2} A M^{1/2}`,
:math:`\mathrm{tr}(AM) \ge n(\det A \det M)^{1/n} = n(\det A\, f)^{1/n}`, with
equality iff :math:`A \propto M^{-1}`.  Hence :math:`V = \mu`, attained at
:math:`A = M^{-1}/\mathrm{tr}(M^{-1})`.  The discrete HJB equation
:math:`V = 0` is therefore :math:`\det H = f` with :math:`H \succ 0`.

Stencil choice
--------------
The cross differences of the Hessian depend on the stencil chosen for each
pair :math:`k<l`, which must match the sign of :math:`\alpha_{kl}`
((3.10)/(3.12) in 2-D, the eight combinations of Theorem 3.1 in 3-D).  The
exact discrete maximum is the maximum over combinations :math:`\sigma` of the
maximum over the admissible set :math:`\{\sigma_{kl}\alpha_{kl} \ge 0\}`.  For
each combination the objective is concave, so its constrained maximiser is the
unconstrained maximiser of one *face* (some :math:`\alpha_{kl}` set to zero)
that happens to be admissible.  We evaluate every combination's unconstrained
optimum; where the best of them is not admissible we also evaluate the faces:

* all cross controls zero: :math:`A` diagonal, :math:`\mu` solves
  :math:`\prod_k (H_{kk}+\mu) = f`;
* one free pair :math:`(k,l)` (3-D): block-diagonal :math:`M`;
* one zero pair :math:`(k,l)` with :math:`m` the third index (3-D):
  :math:`M_{kl} = H_{km}H_{lm}/(H_{mm}+\mu)`, which makes
  :math:`(M^{-1})_{kl} = 0` and
  :math:`\det M = \det M_{\{k,m\}}\det M_{\{l,m\}} / M_{mm}`.

Every root is found by Newton's method on a polynomial that is convex and
increasing to the right of the wanted root, started to its right, so the
iterates decrease monotonically onto it.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import product

import numpy as np

from ._optional import available, require
from .stencils import hessian

__all__ = [
    "optimal_value",
    "ControlField",
    "optimal_controls",
    "hjb_objective",
    "thesis_angles",
    "controls_from_thesis_angles",
]

_NEWTON_MAXITER = 60


# ---------------------------------------------------------------------------
# small symmetric matrices, batched
# ---------------------------------------------------------------------------

def _det(M):
    d = M.shape[-1]
    if d == 2:
        return M[..., 0, 0] * M[..., 1, 1] - M[..., 0, 1] * M[..., 1, 0]
    if d == 3:
        return (
            M[..., 0, 0] * (M[..., 1, 1] * M[..., 2, 2] - M[..., 1, 2] * M[..., 2, 1])
            - M[..., 0, 1] * (M[..., 1, 0] * M[..., 2, 2] - M[..., 1, 2] * M[..., 2, 0])
            + M[..., 0, 2] * (M[..., 1, 0] * M[..., 2, 1] - M[..., 1, 1] * M[..., 2, 0])
        )
    return np.linalg.det(M)


def _adjugate_sym(M):
    """Adjugate of symmetric 2x2/3x3 matrices (``inv = adj / det``)."""
    d = M.shape[-1]
    out = np.empty_like(M)
    if d == 2:
        out[..., 0, 0] = M[..., 1, 1]
        out[..., 1, 1] = M[..., 0, 0]
        out[..., 0, 1] = out[..., 1, 0] = -M[..., 0, 1]
        return out
    if d == 3:
        a, b, c = M[..., 0, 0], M[..., 1, 1], M[..., 2, 2]
        x, y, z = M[..., 0, 1], M[..., 0, 2], M[..., 1, 2]
        out[..., 0, 0] = b * c - z * z
        out[..., 1, 1] = a * c - y * y
        out[..., 2, 2] = a * b - x * x
        out[..., 0, 1] = out[..., 1, 0] = y * z - x * c
        out[..., 0, 2] = out[..., 2, 0] = x * z - y * b
        out[..., 1, 2] = out[..., 2, 1] = x * y - a * z
        return out
    return np.linalg.inv(M) * _det(M)[..., None, None]


def _char_coefficients(H):
    """Coefficients ``c`` with ``det(H + mu I) = mu^d + c[d-1] mu^(d-1) + ... + c[0]``."""
    d = H.shape[-1]
    tr = H[..., 0, 0] + H[..., 1, 1] + (H[..., 2, 2] if d == 3 else 0.0)
    if d == 2:
        return [_det(H), tr]
    minors = (
        H[..., 0, 0] * H[..., 1, 1] - H[..., 0, 1] ** 2
        + H[..., 0, 0] * H[..., 2, 2] - H[..., 0, 2] ** 2
        + H[..., 1, 1] * H[..., 2, 2] - H[..., 1, 2] ** 2
    )
    return [_det(H), minors, tr]


def _gershgorin_min(H):
    diag = np.diagonal(H, axis1=-2, axis2=-1)
    rad = np.abs(H).sum(axis=-1) - np.abs(diag)
    return np.min(diag - rad, axis=-1)


def _newton_from_right(poly, mu0):
    """Monotone Newton iteration for the largest root of a convex increasing ``poly``."""
    mu = mu0.copy()
    active = np.ones(mu.shape, dtype=bool)
    for _ in range(_NEWTON_MAXITER):
        p, dp = poly(mu)
        step = np.where(active, p / np.where(dp > 0, dp, 1.0), 0.0)
        step = np.maximum(step, 0.0)  # from the right the steps only decrease mu
        mu = mu - step
        active = step > 1e-15 * (1.0 + np.abs(mu))
        if not active.any():
            break
    return mu


def _char_poly(H, f):
    coeffs = _char_coefficients(H)

    def poly(mu):
        p = np.ones_like(mu)
        dp = np.zeros_like(mu)
        for c in reversed(coeffs):
            dp = dp * mu + p
            p = p * mu + c
        return p - f, dp

    return poly


def _largest_root(H, f):
    r"""Largest root :math:`\mu` of :math:`\det(H + \mu I) = f`, batched (``f`` shaped like ``H.shape[:-2]``).

    The root is at most :math:`-\lambda_{min}(H) + f^{1/d}` (take the bound
    :math:`-\mathrm{tr}(AH) \le -\lambda_{min}` and AM-GM,
    :math:`d(\det A)^{1/d} \le \mathrm{tr} A = 1`); with the Gershgorin lower
    bound of :math:`\lambda_{min}` this gives a start that is guaranteed to lie
    right of the root.
    """
    d = H.shape[-1]
    if d == 2:
        a, b, c = H[..., 0, 0], H[..., 0, 1], H[..., 1, 1]
        return -0.5 * (a + c) + np.sqrt((0.5 * (a - c)) ** 2 + b * b + f)
    return _newton_from_right(_char_poly(H, f), -_gershgorin_min(H) + f ** (1.0 / d))


def optimal_value(H, f):
    r"""Closed-form maximum of (3.37) over all of :math:`S_1^+`.

    Parameters
    ----------
    H : ndarray, shape ``(..., d, d)``
        Symmetric matrices (possibly indefinite).
    f : ndarray or float, broadcastable to ``H.shape[:-2]``
        Positive right-hand sides.

    Returns
    -------
    mu : ndarray
        The maximum value :math:`V(H, f) = \mu`.
    A : ndarray, shape ``(..., d, d)``
        The maximiser :math:`(H+\mu I)^{-1}/\mathrm{tr}((H+\mu I)^{-1})`.
    """
    H = np.asarray(H, dtype=float)
    f = np.broadcast_to(np.asarray(f, dtype=float), H.shape[:-2]).copy()
    mu = _largest_root(H, f)
    d = H.shape[-1]
    A = _normalised_inverse(H + mu[..., None, None] * np.eye(d))
    return mu, A


def _normalised_inverse(M):
    adj = _adjugate_sym(M)
    tr = sum(adj[..., k, k] for k in range(M.shape[-1]))
    return adj / tr[..., None, None]


def hjb_objective(A, H, f):
    r"""The HJB expression :math:`-\mathrm{tr}(AH) + n(\det A\, f)^{1/n}` (for brute-force checks)."""
    d = H.shape[-1]
    detA = np.maximum(_det(A), 0.0)
    return -np.einsum("...ij,...ij->...", A, H) + d * (detA * f) ** (1.0 / d)


# ---------------------------------------------------------------------------
# faces of the admissible sets (3-D)
# ---------------------------------------------------------------------------

def _block_face(H, f, free):
    """Face with only the pairs in ``free`` non-zero where they form cliques (or none)."""
    d = H.shape[-1]
    Hp = np.zeros_like(H)
    idx = np.arange(d)
    Hp[..., idx, idx] = H[..., idx, idx]
    for k, l in free:
        Hp[..., k, l] = Hp[..., l, k] = H[..., k, l]
    return optimal_value(Hp, f)


def _path_face(H, f, zero):
    """3-D face with pair ``zero = (k, l)`` zero and the two other pairs free."""
    k, l = zero
    m = 3 - k - l
    Hkk, Hll, Hmm = H[..., k, k], H[..., l, l], H[..., m, m]
    Hkm, Hlm = H[..., k, m], H[..., l, m]

    def lo2(a, c, b):
        return 0.5 * (a + c) - np.hypot(0.5 * (a - c), b)

    lo = np.maximum(-lo2(Hkk, Hmm, Hkm), -lo2(Hll, Hmm, Hlm))
    b = Hmm + lo
    t = np.maximum((2 * f * np.maximum(b, 0.0)) ** 0.25, (2 * f) ** (1.0 / 3.0))

    def quartic(mu):
        dk = (Hkk + mu) * (Hmm + mu) - Hkm**2
        dl = (Hll + mu) * (Hmm + mu) - Hlm**2
        ddk = (Hkk + mu) + (Hmm + mu)
        ddl = (Hll + mu) + (Hmm + mu)
        return dk * dl - f * (Hmm + mu), ddk * dl + dk * ddl - f

    mu = _newton_from_right(quartic, lo + t)
    M = H + mu[..., None, None] * np.eye(3)
    M[..., k, l] = M[..., l, k] = Hkm * Hlm / (Hmm + mu)
    A = _normalised_inverse(M)
    A[..., k, l] = A[..., l, k] = 0.0
    return mu, A


# ---------------------------------------------------------------------------
# the discrete maximum over stencils
# ---------------------------------------------------------------------------

@dataclass
class ControlField:
    r"""Optimal controls at every vertex.

    Attributes
    ----------
    value : ndarray
        The discrete HJB value :math:`\mu` at each vertex (the residual
        :math:`\mathbf{R} = \mathbf{A}\mathbf{U} - \mathbf{F}` of (3.36)).
    controls : ndarray, shape ``value.shape + (d, d)``
        The maximising control matrices :math:`A`.
    hessian : ndarray, shape ``value.shape + (d, d)``
        The discrete Hessian built with the selected stencils.
    source : ndarray
        :math:`n(\det A\, f)^{1/n}`, the control-dependent part of
        :math:`\mathbf{F}`.
    constrained : ndarray of bool
        Vertices where the maximum lies on a face of an admissible set (some
        :math:`\alpha_{kl}` forced to zero), because no stencil combination
        admits an unconstrained optimum that is the maximum.
    """

    value: np.ndarray
    controls: np.ndarray
    hessian: np.ndarray
    source: np.ndarray
    constrained: np.ndarray


def optimal_controls(diag, cross_plus, cross_minus, f, *, sign_tol: float = 1e-12,
                     kernels: str = "auto") -> ControlField:
    r"""Exact discrete maximum of (3.14)/(3.32) over controls and stencils.

    The differences are those of the physical grid (on unequal cells, each
    divided by its :math:`h_kh_l`); the admissible sets
    :math:`\{\sigma_{kl}\alpha_{kl} \ge 0\}` do not depend on the cell
    widths, so neither do these closed forms (``docs/method.md``).

    Parameters
    ----------
    diag : ndarray, shape ``S + (d,)``
        Second differences :math:`D_{kk}v`.
    cross_plus, cross_minus : ndarray, shape ``S + (P,)``
        Cross differences with stencil (3.11) (admissible for
        :math:`\alpha_{kl}\ge0`) and (3.13) (for :math:`\alpha_{kl}\le0`).
    f : ndarray, shape ``S``
        Right-hand side :math:`f = \rho/\rho'(\nabla u) > 0`.
    sign_tol : float
        Slack of the sign test: an optimum with :math:`\sigma\alpha_{kl}`
        above ``-sign_tol`` counts as admissible and the offending entry is
        set to zero, so the stencil used always matches the control.
    kernels : {"auto", "numpy", "numba"}
        ``"numba"`` runs the compiled per-vertex kernels of
        :mod:`mkgrid._kernels` (same maximum; tested against this NumPy
        reference); ``"auto"`` uses them when numba is installed.

    Returns
    -------
    ControlField
    """
    if kernels not in ("auto", "numpy", "numba"):
        raise ValueError(f"kernels must be 'auto', 'numpy' or 'numba', got {kernels!r}")
    if kernels == "numba" or (kernels == "auto" and available("numba")):
        return _optimal_controls_numba(diag, cross_plus, cross_minus, f, sign_tol)

    f = np.asarray(f, dtype=float)
    shape = f.shape
    d = diag.shape[-1]
    pairs = [(k, l) for k in range(d) for l in range(k + 1, d)]
    P = len(pairs)

    def candidates(dg, cp, cm, fs, patterns):
        for signs in patterns:
            zeros = np.zeros_like(cp[..., 0])
            cross = np.stack(
                [cp[..., p] if s > 0 else (cm[..., p] if s < 0 else zeros) for p, s in enumerate(signs)],
                axis=-1,
            )
            H = hessian(dg, cross)
            zero = [pairs[p] for p, s in enumerate(signs) if s == 0]
            if d == 3 and len(zero) == 1:
                mu, A = _path_face(H, fs, zero[0])
            else:
                mu, A = _block_face(H, fs, [pairs[p] for p, s in enumerate(signs) if s != 0])
            ok = np.ones(fs.shape, dtype=bool)
            for p, (k, l) in enumerate(pairs):
                ok &= signs[p] * A[..., k, l] >= -sign_tol
            yield signs, mu, A, H, ok

    def select(dg, cp, cm, fs, patterns):
        best = np.full(fs.shape, -np.inf)
        top = np.full(fs.shape, -np.inf)
        best_A = np.zeros(fs.shape + (d, d))
        best_H = np.zeros(fs.shape + (d, d))
        sigma = np.zeros(fs.shape + (P,), dtype=np.int8)
        for signs, mu, A, H, ok in candidates(dg, cp, cm, fs, patterns):
            top = np.maximum(top, mu)
            take = ok & (mu > best)
            best = np.where(take, mu, best)
            best_A[take] = A[take]
            best_H[take] = H[take]
            sigma[take] = signs
        return best, top, best_A, best_H, sigma

    full = list(product((1, -1), repeat=P))
    best, top, best_A, best_H, sigma = select(diag, cross_plus, cross_minus, f, full)
    # Where an inadmissible combination s promised more (mu_s > best), bound its
    # constrained maximum by weak duality: for multipliers nu_kl >= 0 on
    # sigma_kl alpha_kl >= 0, V_s <= mu(H^s - N) with N_kl = nu_kl sigma_kl / 2;
    # nu_kl = 2 sigma_kl H_kl zeroes every entry with sigma_kl H_kl > 0.
    # Only where that bound still exceeds the best admissible value are the
    # faces searched.
    suspect = np.zeros(shape, dtype=bool)
    if P and np.any(top > best):
        for signs in full:
            cross = np.stack([cross_plus[..., p] if sg > 0 else cross_minus[..., p] for p, sg in enumerate(signs)],
                             axis=-1)
            cand = top > best
            if not np.any(cand):
                break
            sub = np.nonzero(cand)
            H = hessian(diag[sub], cross[sub])
            mu, A = optimal_value(H, f[sub])
            ok = np.ones(mu.shape, dtype=bool)
            for p, (k, l) in enumerate(pairs):
                ok &= signs[p] * A[..., k, l] >= -sign_tol
            promising = ~ok & (mu > best[sub] + 1e-14 * (1.0 + np.abs(mu)))
            if not np.any(promising):
                continue
            Hn = H[promising]
            for p, (k, l) in enumerate(pairs):
                cut = signs[p] * Hn[..., k, l] > 0
                Hn[..., k, l] = Hn[..., l, k] = np.where(cut, 0.0, Hn[..., k, l])
            bound, _ = optimal_value(Hn, f[sub][promising])
            idx = tuple(i[promising] for i in sub)
            suspect[idx] |= bound > best[idx] + 1e-14 * (1.0 + np.abs(bound))
    constrained = np.zeros(shape, dtype=bool)
    if np.any(suspect):
        sub = np.nonzero(suspect)
        faces = [sg for sg in product((1, -1, 0), repeat=P) if 0 in sg]
        fb, _, fA, fH, fsig = select(diag[sub], cross_plus[sub], cross_minus[sub], f[sub], faces)
        better = fb > best[sub]
        idx = tuple(i[better] for i in sub)
        best[idx], best_A[idx], best_H[idx], sigma[idx] = fb[better], fA[better], fH[better], fsig[better]
        constrained[idx] = True
    for p, (k, l) in enumerate(pairs):
        wrong = sigma[..., p] * best_A[..., k, l] < 0
        best_A[..., k, l] = best_A[..., l, k] = np.where(wrong, 0.0, best_A[..., k, l])
    source = d * np.maximum(_det(best_A) * f, 0.0) ** (1.0 / d)
    return ControlField(best, best_A, best_H, source, constrained)


def _optimal_controls_numba(diag, cross_plus, cross_minus, f, sign_tol):
    require("numba")
    from . import _kernels

    shape = np.shape(f)
    d = diag.shape[-1]
    args = [np.ascontiguousarray(x.reshape(-1, x.shape[-1])) for x in (diag, cross_plus, cross_minus)]
    args.append(np.ascontiguousarray(np.reshape(f, -1), dtype=float))
    if d == 2:
        value, A, H, constrained = _kernels.optimal_controls_2d(*args, float(sign_tol))
    else:
        combos = np.array(list(product((1, -1), repeat=3)), dtype=np.int64)
        faces = np.array([sg for sg in product((1, -1, 0), repeat=3) if 0 in sg], dtype=np.int64)
        value, A, H, constrained = _kernels.optimal_controls_3d(*args, float(sign_tol), combos, faces)
    A = A.reshape(shape + (d, d))
    source = d * np.maximum(_det(A) * f, 0.0) ** (1.0 / d)
    return ControlField(value.reshape(shape), A, H.reshape(shape + (d, d)), source, constrained.reshape(shape))


# ---------------------------------------------------------------------------
# the thesis's parametrisations (3.1)-(3.5)
# ---------------------------------------------------------------------------

def thesis_angles(A):
    r"""Controls of the thesis's parametrisation, from control matrices.

    2-D: returns ``(a, theta)`` with :math:`\alpha_{11}, \alpha_{22},
    \alpha_{12}` as printed in (3.3).  3-D: returns ``(a1, a2, theta, phi,
    psi)`` with :math:`A = P^T D P` as in (3.4)-(3.5), :math:`P` the rotation
    :math:`R_z(\psi)R_y(\varphi)R_x(\theta)` (the printed third row of
    :math:`P` repeats an entry: it is :math:`(-\sin\varphi,
    \cos\varphi\sin\theta, \cos\varphi\cos\theta)`).

    Notes
    -----
    In 2-D the printed :math:`\alpha_{12} = \tfrac12(1-2a)\sin2\theta` is
    :math:`P(-\theta)^T D P(-\theta)` rather than :math:`P(\theta)^T D
    P(\theta)` of (3.1); we follow (3.3), which defines the scheme.
    """
    A = np.asarray(A, dtype=float)
    d = A.shape[-1]
    if d == 2:
        a11, a22, a12 = A[..., 0, 0], A[..., 1, 1], A[..., 0, 1]
        # alpha22 - alpha11 = (1-2a) cos 2theta, 2 alpha12 = (1-2a) sin 2theta
        r = np.hypot(a22 - a11, 2 * a12)
        theta = 0.5 * np.arctan2(2 * a12, a22 - a11)
        a = 0.5 * (1.0 - r)
        return a, theta
    w, Q = np.linalg.eigh(A)  # A = Q diag(w) Q^T, so P = Q^T
    Pm = np.swapaxes(Q, -1, -2).copy()
    flip = np.linalg.det(Pm) < 0
    Pm[flip, 2, :] *= -1.0
    phi = np.arctan2(-Pm[..., 2, 0], np.hypot(Pm[..., 0, 0], Pm[..., 1, 0]))
    theta = np.arctan2(Pm[..., 2, 1], Pm[..., 2, 2])
    psi = np.arctan2(Pm[..., 1, 0], Pm[..., 0, 0])
    return w[..., 0], w[..., 1], theta, phi, psi


def controls_from_thesis_angles(*params):
    r"""Control matrices from the thesis's controls: ``(a, theta)`` or ``(a1, a2, theta, phi, psi)``.

    2-D uses the coefficient formulas of (3.3); 3-D uses :math:`P^T D P` of
    (3.4)-(3.5).
    """
    if len(params) == 2:
        a, theta = (np.asarray(p, dtype=float) for p in params)
        c2, s2 = np.cos(2 * theta), np.sin(2 * theta)
        A = np.empty(np.broadcast(a, theta).shape + (2, 2))
        A[..., 0, 0] = 0.5 * (1 - (1 - 2 * a) * c2)
        A[..., 1, 1] = 0.5 * (1 + (1 - 2 * a) * c2)
        A[..., 0, 1] = A[..., 1, 0] = 0.5 * (1 - 2 * a) * s2
        return A
    if len(params) != 5:
        raise ValueError("expected (a, theta) in 2-D or (a1, a2, theta, phi, psi) in 3-D")
    a1, a2, th, ph, ps = np.broadcast_arrays(*(np.asarray(p, dtype=float) for p in params))
    ct, st, cp, sp_, cs, ss = np.cos(th), np.sin(th), np.cos(ph), np.sin(ph), np.cos(ps), np.sin(ps)
    Pm = np.empty(a1.shape + (3, 3))
    Pm[..., 0, 0] = cs * cp
    Pm[..., 0, 1] = -ss * ct + cs * sp_ * st
    Pm[..., 0, 2] = ss * st + cs * sp_ * ct
    Pm[..., 1, 0] = ss * cp
    Pm[..., 1, 1] = cs * ct + ss * sp_ * st
    Pm[..., 1, 2] = -cs * st + ss * sp_ * ct
    Pm[..., 2, 0] = -sp_
    Pm[..., 2, 1] = cp * st
    Pm[..., 2, 2] = cp * ct
    D = np.stack([a1, a2, 1 - a1 - a2], axis=-1)
    return np.einsum("...ki,...k,...kj->...ij", Pm, D, Pm)
