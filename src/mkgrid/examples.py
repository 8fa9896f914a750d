r"""The thesis's Examples 1-6 and the exact-solution test maps.

Example 2's formula is missing from the thesis text; we use
:math:`\rho' = 1/(2+\cos(8\pi|x-(\tfrac12,\tfrac12)|))`, the 2-D form of
Example 5 (the normalisation makes Example 5's factor 0.01 irrelevant).
The polar angle of Examples 3 and 6 is computed with ``arctan2``: the printed
:math:`\tan^{-1}((y-0.5)/(x-0.7))` differs from it by :math:`\pi` on half the
plane, which the squared cosine does not see, and ``arctan2`` is defined on the
line :math:`x = 0.7`, where grid vertices lie.  Example 6's angle ignores
:math:`z`, so its density jumps across the line :math:`x=0.7, y=0.5`; its mass
quadrature is graded towards that line.

Examples 1-5 carry their exact gradients (the Newton linearisation uses them
instead of finite differences; tested against central differences).  Example 3's
density is smooth although its formula uses ``arctan2``:
:math:`r\cos(\theta - 10r^2) = X\cos 10r^2 + Y\sin 10r^2`.  Example 6 keeps the
finite differences: its gradient is unbounded at the line where it jumps, and
the quarter-cell difference there is bounded by the jump over the step.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .density import Density
from .errors import InputError

__all__ = ["Example", "example", "EXAMPLES", "ExactMap", "exact_map"]


@dataclass(frozen=True)
class Example:
    """A built-in test case."""

    number: int
    dim: int
    title: str
    expression: str
    density: Density = field(repr=False)
    thesis_options: dict = field(default_factory=dict)


def _gauss(*c):
    return np.exp(-sum((ci - 0.5) ** 2 for ci in c) / 0.05) + 0.1


def _gauss_gradient(p):
    t = p - 0.5
    return np.exp(-np.sum(t**2, axis=-1) / 0.05)[..., None] * (-t / 0.025)


def _waves(*c):
    r = np.sqrt(sum((ci - 0.5) ** 2 for ci in c))
    return 1.0 / (2.0 + np.cos(8 * np.pi * r))


def _waves_gradient(p):
    # d/dx 1/(2 + cos(8 pi r)) = 8 pi sin(8 pi r) / (2 + cos(8 pi r))^2 * (x - 1/2) / r, and
    # sin(8 pi r) / r = 8 pi sinc(8 r): no division by r at the centre
    t = p - 0.5
    r = np.sqrt(np.sum(t**2, axis=-1))
    w = 8 * np.pi
    return ((w * w) * np.sinc(8 * r) / (2.0 + np.cos(w * r)) ** 2)[..., None] * t


def _waves3(x, y, z):
    return 0.01 * _waves(x, y, z)


def _waves3_gradient(p):
    return 0.01 * _waves_gradient(p)


def _spiral(x, y, z=None):
    X, Y = x - 0.7, y - 0.5
    r2 = X**2 + Y**2 + (0.0 if z is None else (z - 0.3) ** 2)
    theta = np.arctan2(Y, X)
    return 2.0 / ((5 * np.sqrt(r2) * np.cos(theta - 10 * r2)) ** 2 + 1) + 1


def _spiral_gradient(p):
    r"""The 2-D spiral's gradient.  With :math:`\phi = 10 r^2`,
    :math:`r\cos(\theta - \phi) = X\cos\phi + Y\sin\phi =: w` is smooth (the jump of ``arctan2`` across
    :math:`X < 0, Y = 0` is a multiple of :math:`2\pi`), and :math:`\rho' = 2/(25w^2 + 1) + 1`."""
    X, Y = p[..., 0] - 0.7, p[..., 1] - 0.5
    phi = 10 * (X**2 + Y**2)
    c, s = np.cos(phi), np.sin(phi)
    w = X * c + Y * s
    dw_dphi = Y * c - X * s
    outer = -100 * w / (25 * w**2 + 1) ** 2
    out = np.empty(p.shape)
    out[..., 0] = outer * (c + 20 * X * dw_dphi)
    out[..., 1] = outer * (s + 20 * Y * dw_dphi)
    return out


#: within this distance of its singular line the 3-D spiral's gradient (unbounded there, like 1/distance) is tapered
#: to zero (:func:`_spiral3_gradient`)
SPIRAL_LINE_TAPER = 1e-3


def _spiral3_gradient(p):
    r"""The 3-D spiral's gradient, tapered to zero at its singular line :math:`X = Y = 0`.

    Notes
    -----
    With :math:`X, Y, Z` the offsets from :math:`(0.7, 0.5, 0.3)`, :math:`\varrho = \sqrt{X^2 + Y^2}`,
    :math:`r^2 = \varrho^2 + Z^2`, :math:`\phi = 10 r^2`, :math:`c, s = \cos\phi, \sin\phi`:
    :math:`r\cos(\theta - \phi) = q\,a` with :math:`q = r/\varrho` and :math:`a = Xc + Ys`, and
    :math:`\rho' = 2/(25 w^2 + 1) + 1`, :math:`w = q a`, so that
    :math:`\nabla\rho' = -100\,w\,(25w^2 + 1)^{-2}\,(a\nabla q + q\nabla a)` with
    :math:`\nabla q = (-XZ^2, -YZ^2, Z\varrho^2)/(r\varrho^3)` and
    :math:`\nabla a = (c, s, 0) + 20\,(Yc - Xs)\,(X, Y, Z)`.
    Off the plane :math:`Z = 0` the density has no limit at the line (its value depends on the direction
    :math:`\theta`) and the gradient grows like :math:`r/\varrho`; it only steers the Newton step (the drift of
    the linearisation), not the discrete equation, so within :data:`SPIRAL_LINE_TAPER` of the line it is scaled
    by :math:`\varrho/\delta` and is zero on the line: bounded, as the quarter-cell differences it replaces were
    (measured at 80^3 on one thread: the same 5 Newton steps, the assembly 2.1x cheaper, vertices equal to 3e-10).
    """
    X, Y, Z = p[..., 0] - 0.7, p[..., 1] - 0.5, p[..., 2] - 0.3
    rho2 = X * X + Y * Y
    r2 = rho2 + Z * Z
    phi = 10 * r2
    c, s = np.cos(phi), np.sin(phi)
    a, b = X * c + Y * s, Y * c - X * s
    rho = np.sqrt(rho2)
    on_line = rho == 0.0
    safe = np.where(on_line, 1.0, rho)
    r = np.sqrt(r2)
    q = r / safe
    w = q * a
    fac = 1.0 / (np.where(on_line, 1.0, r) * safe**3)
    outer = -100 * w / (25 * w * w + 1) ** 2 * np.where(on_line, 0.0, np.minimum(1.0, rho / SPIRAL_LINE_TAPER))
    out = np.empty(p.shape)
    out[..., 0] = outer * (a * (-X * Z * Z * fac) + q * (c + 20 * X * b))
    out[..., 1] = outer * (a * (-Y * Z * Z * fac) + q * (s + 20 * Y * b))
    out[..., 2] = outer * (a * (Z * rho2 * fac) + q * (20 * Z * b))
    return out


_LAM = dict(lam=1e3, lam_amp=10.0, lam_damp=0.1, lam_max=1e6)


def _make():
    out = {}
    # exact gradients (the Newton linearisation's drift); Example 6's is tapered at its singular line x = 0.7,
    # y = 0.5, where it is unbounded (_spiral3_gradient)
    spec = [
        (1, 2, "Gaussian bump", "exp(-((x-0.5)**2 + (y-0.5)**2)/0.05) + 0.1", _gauss, 100.0, None, _gauss_gradient),
        (2, 2, "periodic rings", "1/(2 + cos(8*pi*sqrt((x-0.5)**2 + (y-0.5)**2)))", _waves, 100.0, None,
         _waves_gradient),
        (3, 2, "spiral", "2/((5*r*cos(theta - 10*r**2))**2 + 1) + 1, r, theta about (0.7, 0.5)", _spiral, 10.0, None,
         _spiral_gradient),
        (4, 3, "Gaussian bump", "exp(-((x-0.5)**2 + (y-0.5)**2 + (z-0.5)**2)/0.05) + 0.1", _gauss, 100.0, None,
         _gauss_gradient),
        (5, 3, "periodic shells", "0.01/(2 + cos(8*pi*sqrt((x-0.5)**2 + (y-0.5)**2 + (z-0.5)**2)))", _waves3,
         100.0, None, _waves3_gradient),
        (6, 3, "spiral", "2/((5*r*cos(theta - 10*r**2))**2 + 1) + 1, r about (0.7, 0.5, 0.3), theta in x-y",
         _spiral, 10.0, [(0.7,), (0.5,), ()], _spiral3_gradient),
    ]
    for number, dim, title, expr, fn, lam_min, bps, grad in spec:
        dens = Density(fn, dim, name=f"example {number}", breakpoints=bps, gradient=grad, thread_safe=True)
        out[number] = Example(number, dim, title, expr, dens, dict(_LAM, lam_min=lam_min))
    return out


EXAMPLES = _make()


def example(number: int) -> Example:
    """The thesis example ``number`` (1-3 in 2-D, 4-6 in 3-D)."""
    try:
        return EXAMPLES[number]
    except (KeyError, TypeError):
        raise InputError(f"unknown example {number!r}: the examples are {', '.join(map(str, EXAMPLES))}") from None


# ---------------------------------------------------------------------------
# exact solutions
# ---------------------------------------------------------------------------

def _q(t):
    c0 = 1 / (256 * np.pi**3) + 1 / (32 * np.pi)
    w = 8 * np.pi
    return (-t**2 / (8 * np.pi) + c0) * np.cos(w * t) + t * np.sin(w * t) / (32 * np.pi**2)


def _dq(t):
    # the cosine terms of q' cancel: q'(t) = (t^2 - 1/4) sin(8 pi t)
    return (t**2 - 0.25) * np.sin(8 * np.pi * t)


def _d2q(t):
    w = 8 * np.pi
    return 2 * t * np.sin(w * t) + w * (t**2 - 0.25) * np.cos(w * t)


class ExactMap:
    r"""Known optimal map :math:`\nabla u` and the density it equidistributes.

    2-D (Benamou-Froese-Oberman 2012): :math:`u = \tfrac12|x|^2 + 4q(t_1)q(t_2)`;
    3-D: :math:`u = \tfrac12|x|^2 + 300\,q(t_1)q(t_2)q(t_3)`, with
    :math:`t = x - \tfrac12` and
    :math:`q(t) = (-\tfrac{t^2}{8\pi} + \tfrac{1}{256\pi^3} + \tfrac{1}{32\pi})\cos 8\pi t
    + \tfrac{t\sin 8\pi t}{32\pi^2}`, whose derivative
    :math:`q'(t) = (t^2-\tfrac14)\sin 8\pi t` vanishes at :math:`t=\pm\tfrac12`
    (Neumann condition).  The density is :math:`\rho'(\nabla u(x)) = 1/\det D^2u(x)`,
    evaluated at a point :math:`y` by inverting :math:`\nabla u` with Newton's method;
    its mass is exactly 1.
    """

    def __init__(self, dim: int):
        self.dim = dim
        self.amplitude = 4.0 if dim == 2 else 300.0
        self.density = Density(self._density, dim, name=f"exact map ({dim}-D)", known_mass=1.0)

    def potential(self, x):
        t = np.asarray(x) - 0.5
        return 0.5 * np.sum(np.asarray(x) ** 2, axis=-1) + self.amplitude * np.prod(_q(t), axis=-1)

    def gradient(self, x):
        x = np.asarray(x, dtype=float)
        t = x - 0.5
        q, dq = _q(t), _dq(t)
        g = np.empty_like(x)
        for k in range(self.dim):
            g[..., k] = x[..., k] + self.amplitude * np.prod(np.where(np.arange(self.dim) == k, dq, q), axis=-1)
        return g

    def hessian(self, x):
        x = np.asarray(x, dtype=float)
        t = x - 0.5
        q, dq, d2q = _q(t), _dq(t), _d2q(t)
        d = self.dim
        H = np.zeros(x.shape + (d,))
        for k in range(d):
            for l in range(d):
                if k == l:
                    factors = np.where(np.arange(d) == k, d2q, q)
                else:
                    factors = np.where((np.arange(d) == k) | (np.arange(d) == l), dq, q)
                H[..., k, l] = (k == l) + self.amplitude * np.prod(factors, axis=-1)
        return H

    def inverse(self, y, tol=1e-14, maxiter=50):
        """Solve :math:`\\nabla u(x) = y` by Newton's method (start ``x = y``)."""
        y = np.asarray(y, dtype=float)
        x = y.copy()
        for _ in range(maxiter):
            r = self.gradient(x) - y
            if np.max(np.abs(r)) < tol:
                break
            x = x - np.linalg.solve(self.hessian(x), r[..., None])[..., 0]
        return x

    def _density(self, *coords):
        y = np.stack(np.broadcast_arrays(*coords), axis=-1)
        flat = y.reshape(-1, self.dim)
        out = np.empty(flat.shape[0])
        for s in range(0, flat.shape[0], 500_000):
            x = self.inverse(flat[s:s + 500_000])
            out[s:s + 500_000] = 1.0 / np.linalg.det(self.hessian(x))
        return out.reshape(y.shape[:-1])


def exact_map(dim: int) -> ExactMap:
    """The exact-solution test case in ``dim`` dimensions."""
    return ExactMap(dim)
