r"""The density seen by a vertex: its mean over the image of the vertex's dual cell.

The thesis samples :math:`f = \rho/\rho'(x'_i)` at the moved vertex.  That is a
one-point quadrature of the mass equation over the vertex's dual cell
:math:`D_i` (the box of half-cells around it):

.. math::

    \int_{\nabla u(D_i)} \rho'\,dx' = |D_i| \quad\Longleftrightarrow\quad
    \det D^2u \;\bar\rho_i = 1, \qquad
    \bar\rho_i = \frac{1}{|\nabla u(D_i)|}\int_{\nabla u(D_i)} \rho' .

Where ρ′ changes little over the image of a cell the two agree to
:math:`O(h^2)`; where it does not (contrast 10²–10⁴, layers thinner than the
image of a cell, densities that fall steeply towards a face), the point value
can be wrong by an O(1) factor and, summed over the grid, the discrete mass
balance fails by O(1): the compatibility constant κ of the singular Neumann
system becomes large, and since it enters as :math:`\det(H + \kappa I) = f` it
lets :math:`H` lose its positivity -- the grid folds although every equation is
met.  (Measured: ``1 + 200 x`` at N = 32 gave κ = 0.44 and 992 of 1024 cells
tangled with the point value; κ = -8·10⁻⁴ and no tangle with the mean.)

Here :math:`\bar\rho_i` is the mean of ρ′ over the parallelepiped
:math:`x'_i + \bar H_i\,\mathrm{diag}(h_k)\,\xi`, :math:`\xi \in [-\tfrac12,\tfrac12]^d`
(:math:`[0,\tfrac12]` or :math:`[-\tfrac12, 0]` along the normal of a face:
the dual cell of a boundary vertex is cut in half there), by the tensor
two-point Gauss rule, exact for cubic densities.  :math:`\bar H` is the
central-difference Hessian (the mean of the two cross stencils), so the
region does not depend on the stencil choice.  In one dimension the region is
exactly the image of the dual cell, the sum of the discrete equations
telescopes to the total mass, and κ vanishes up to the quadrature error.

Outside the box ρ′ is extended by even reflection across each face, the
extension that matches the reflected potential (a point that left the box is a
folded grid, seen as such by :mod:`mkgrid.diagnostics`).

Derivatives for the Newton step
-------------------------------
With :math:`q = x' + h\bar H\xi`,
:math:`\partial\bar\rho/\partial x' = \overline{\nabla\rho'}` and
:math:`\partial\bar\rho/\partial \bar H_{kl} = h_l\,\overline{\partial_k\rho'\,\xi_l}`
(bars: the same Gauss means).  Gradients of ρ′ are central differences of the
reflected density with a quarter-cell step (a density's own ``gradient`` method
is used where it has one).
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import product

import numpy as np

from .grid import Grid, reflect_into_box
from .stencils import hessian, reflect_pad

__all__ = ["DualCellAverage", "DualCellDensity", "central_hessian", "extended_density", "extended_gradient"]

_T = 0.5 / np.sqrt(3.0)  # two-point Gauss nodes on [-1/2, 1/2]
#: relative change of the density across a face's half cell at which delta0 is half-way to face_delta0
FACE_STEEPNESS = 0.05


def _bounds(density) -> tuple[np.ndarray, np.ndarray]:
    """The box of ``density`` (its ``box``, else the unit box) as lower and upper corners."""
    box = getattr(density, "box", None) or ((0.0, 1.0),) * density.dim
    return np.array([lo for lo, _ in box]), np.array([hi for _, hi in box])


def _all_inside(points: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> bool:
    """Whether every point lies in the closed box (then no reflection work is needed)."""
    if not points.size:
        return False
    lo, hi = points.min(), points.max()
    if lo >= lower.max() and hi <= upper.min():  # decides it for a cube (the unit box) in two passes
        return True
    # else one strided pass per axis: a reduction over all leading axes at once is 30x slower in NumPy
    return all(points[..., k].min() >= lower[k] and points[..., k].max() <= upper[k]
               for k in range(points.shape[-1]))


def extended_density(density, points: np.ndarray) -> np.ndarray:
    """ρ′ at ``points`` (shape ``(..., d)``), extended outside the density's box by even reflection."""
    lower, upper = _bounds(density)
    return density(points if _all_inside(points, lower, upper) else reflect_into_box(points, lower, upper))


def extended_gradient(density, points: np.ndarray, step) -> np.ndarray:
    """∇ρ′ of the reflected extension: ∇ρ′ at the reflected point, its sign flipped per reflection.

    ∇ρ′ is the density's own ``gradient`` where it has one, else central
    differences with ``step`` (one per axis, or one number) inside the box,
    one-sided within ``step`` of a face (a difference across the face would
    see the kink of the extension).
    """
    lower, upper = _bounds(density)
    if _all_inside(points, lower, upper):
        inside, sign = points, 1.0
    else:
        inside = reflect_into_box(points, lower, upper)
        # the reflection across a face flips the normal derivative; points on the box (faces included) keep theirs
        in_box = (points >= lower) & (points <= upper)
        sign = np.where(in_box | (np.mod(np.floor((points - lower) / (upper - lower)), 2.0) == 0.0), 1.0, -1.0)
    if getattr(density, "has_gradient", False):
        return sign * density.gradient(inside)
    steps = np.broadcast_to(np.asarray(step, dtype=float), (points.shape[-1],))
    out = np.empty(points.shape)
    for k in range(points.shape[-1]):
        up, down = inside.copy(), inside.copy()
        up[..., k] = np.minimum(inside[..., k] + steps[k], upper[k])
        down[..., k] = np.maximum(inside[..., k] - steps[k], lower[k])
        out[..., k] = (density(up) - density(down)) / (up[..., k] - down[..., k])
    return sign * out


def central_hessian(diag: np.ndarray, cross_plus: np.ndarray, cross_minus: np.ndarray) -> np.ndarray:
    r""":math:`\bar H = I + D^2_h v` with the mean of the two cross stencils (the 9-/19-point central Hessian)."""
    return hessian(diag, 0.5 * (cross_plus + cross_minus))


def _limiter(delta: np.ndarray, delta0: float) -> tuple[np.ndarray, np.ndarray]:
    """g(delta) = delta^5 / (delta^4 + delta0^4) and its derivative."""
    d4, e4 = delta**4, delta0**4
    den = d4 + e4
    return delta * d4 / den, d4 * (d4 + 5 * e4) / (den * den)


def _offsets(H: np.ndarray, xi: list[np.ndarray], h) -> np.ndarray:
    """``H diag(h) xi`` for per-axis node values ``xi`` broadcastable against ``H[..., 0, 0]`` and widths ``h``."""
    out = 0.0
    for l, x in enumerate(xi):
        out = out + h[l] * H[..., :, l] * x[..., None]
    return out


@dataclass
class DualCellDensity:
    r"""The density of every vertex's dual cell, and what its derivatives need.

    Attributes
    ----------
    value : ndarray, shape ``grid.shape``
        :math:`\rho_i`.
    averaged : int
        Vertices where the mean dominates (:math:`|\delta| > \delta_0`): the
        density is not resolved by the grid there.
    screened, delta0, centre, mean, hessians : ndarray
        At the screened vertices (flat indices): their :math:`\delta_0`, point
        value, Gauss mean and central Hessian, kept for
        :meth:`DualCellAverage.derivatives`.
    """

    value: np.ndarray
    averaged: int
    screened: np.ndarray
    delta0: np.ndarray
    centre: np.ndarray
    mean: np.ndarray
    hessians: np.ndarray


class DualCellAverage:
    r"""The density of each vertex's dual cell: point value where resolved, mean where not.

    :math:`\rho_i = \rho'(x'_i) + g(\delta)\,\bar\rho` with :math:`\bar\rho` the
    two-point Gauss mean over the image of the dual cell,
    :math:`\delta = 1 - \rho'(x'_i)/\bar\rho` and
    :math:`g(\delta) = \delta^3/(\delta^2 + \delta_0^2)`: the thesis's point value
    up to :math:`O(\delta^3)` where the two agree (a resolved density), the
    mean where they do not, smooth in between.

    Why not the mean everywhere: it makes the discrete mass balance exact (in
    one dimension the gradients at the cell edges come out exact, κ = 0), but
    the vertices, central differences of the potential, then carry the error
    :math:`h^2 x_{sss}/8` of averaging two edges, which the point scheme's own
    error cancels: on ``1 + x`` the point value gives a 4x smaller vertex error
    and a 9x smaller equidistribution error (4.5) (measured, N = 32 ... 128).

    The Gauss mean costs :math:`2^d` density evaluations, so it is computed
    only where it can matter: where the second differences of
    :math:`\rho'(x'_i)` across neighbouring vertices (the leading term of
    :math:`\bar\rho - \rho'(x'_i)` inside the box) or, on a face, a quarter of
    the difference to the inner neighbour (the leading term of the mean over
    the half cell) reach ``screen`` times :math:`\delta_0`, and at their
    neighbours.  Elsewhere :math:`|g| \lesssim \text{screen}^5\delta_0 < 10^{-6}`, so
    the set can change between iterations without disturbing the residual at
    the solver's tolerance.

    Parameters
    ----------
    grid : Grid
    density : Density
        The unit-mass density ρ′.
    delta0, face_delta0 : float
        Relative disagreement of the point value and the mean at which the
        mean takes half the weight: ``delta0`` inside the box, falling towards
        ``face_delta0`` on a face across which the density changes steeply
        (:data:`FACE_STEEPNESS`).  There the point value is first-order wrong
        (the boundary layer of a steep ramp), so the mean takes over earlier.
        The blend depends only on how the density varies, not on which vertex
        lies on a face, so a density independent of z gives the 2-D grid in
        every z-slice.
    screen : float
        Fraction of ``delta0`` below which the Gauss mean is not computed.
    """

    def __init__(self, grid: Grid, density, delta0: float = 0.3, face_delta0: float = 0.05, screen: float = 0.08):
        self.grid = grid
        self.density = density
        self.delta0 = delta0
        self.face_delta0 = face_delta0
        self.screen = screen
        self._gauss = []
        for n in grid.cells:
            gauss = np.tile([-_T, _T], (n + 1, 1))
            gauss[0] = 0.25 + 0.5 * np.array([-_T, _T])
            gauss[-1] = -0.25 + 0.5 * np.array([-_T, _T])
            self._gauss.append(gauss)

    def _screened(self, rho: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat indices of the vertices where the Gauss mean is computed, and their delta0."""
        d = rho.ndim
        pad = reflect_pad(rho)
        second = np.zeros(rho.shape)
        normal = np.zeros(rho.shape)
        for k in range(d):
            up = [slice(1, -1)] * d
            down = [slice(1, -1)] * d
            up[k], down[k] = slice(2, None), slice(0, -2)
            second = np.maximum(second, np.abs(pad[tuple(up)] + pad[tuple(down)] - 2 * rho) / 24)
            # on the faces normal to k the mean is over the half cell: a first-order shift
            face = np.moveaxis(normal, k, 0)
            face[0] = np.maximum(face[0], np.abs(np.take(rho, 1, axis=k) - np.take(rho, 0, axis=k)) / 4)
            face[-1] = np.maximum(face[-1], np.abs(np.take(rho, -2, axis=k) - np.take(rho, -1, axis=k)) / 4)
        # delta0 falls towards face_delta0 where the density changes steeply across a face
        steep = (normal / rho) ** 2
        delta0 = self.delta0 - (self.delta0 - self.face_delta0) * steep / (steep + FACE_STEEPNESS**2)
        mask = np.maximum(second, normal) > self.screen * delta0 * rho
        if mask.any():
            grown = np.pad(mask, 1, mode="edge")
            for k in range(d):
                up = [slice(1, -1)] * d
                down = [slice(1, -1)] * d
                up[k], down[k] = slice(2, None), slice(0, -2)
                mask = mask | grown[tuple(up)] | grown[tuple(down)]
        flat = np.flatnonzero(mask)
        return flat, delta0.reshape(-1)[flat]

    def _nodes(self, idx):
        """Per Gauss point, the node coordinates ``xi`` (one array per axis) of the vertices ``idx``."""
        for q in product(range(2), repeat=self.grid.dim):
            yield [self._gauss[k][idx[k], q[k]] for k in range(self.grid.dim)]

    def __call__(self, vertices: np.ndarray, H) -> DualCellDensity:
        r"""The density of every vertex's dual cell at moved vertices ``vertices``.

        ``H`` is the central Hessian :math:`\bar H` (shape ``grid.shape + (d, d)``)
        or the second differences ``(diag, cross_plus, cross_minus)`` it is made
        from; then it is formed only at the vertices that need it.
        """
        grid, h, d = self.grid, self.grid.spacing, self.grid.dim
        rho = extended_density(self.density, vertices)
        screened, delta0 = self._screened(rho)
        empty = np.zeros(0)
        if screened.size == 0:
            return DualCellDensity(rho, 0, screened, empty, empty, empty, np.zeros((0, d, d)))
        idx = np.unravel_index(screened, grid.shape)
        V = vertices.reshape(-1, d)[screened]
        if isinstance(H, tuple):
            diag, cp, cm = (a.reshape(-1, a.shape[-1])[screened] for a in H)
            HS = central_hessian(diag, cp, cm)
        else:
            HS = H.reshape(-1, d, d)[screened]
        mean = 0.0
        for xi in self._nodes(idx):
            mean = mean + extended_density(self.density, V + _offsets(HS, xi, h))
        mean = mean / 2**d
        centre = rho.reshape(-1)[screened]
        delta = 1.0 - centre / mean
        rho.reshape(-1)[screened] = centre + _limiter(delta, delta0)[0] * mean
        return DualCellDensity(rho, int(np.sum(np.abs(delta) > delta0)), screened, delta0, centre, mean, HS)

    def derivatives(self, vertices: np.ndarray, dual: DualCellDensity) -> tuple[np.ndarray, np.ndarray]:
        r""":math:`\partial\rho_i/\partial x'_i` (shape ``grid.shape + (d,)``) and
        :math:`\partial\rho_i/\partial\bar H` (not symmetrised) of ``dual``.

        The second is zero but at the screened vertices and returned for those
        only, shaped ``(len(dual.screened), d, d)`` in their order.

        :math:`\partial\rho_i = (1 - g')\,\partial\rho' + (g + g'\rho'/\bar\rho)\,\partial\bar\rho`;
        the mean's own derivatives (2d evaluations per Gauss point) only where
        its weight exceeds 1e-4.
        """
        grid, h, d = self.grid, self.grid.spacing, self.grid.dim
        grad = extended_gradient(self.density, vertices, h / 4)
        dH = np.zeros((dual.screened.size, d, d))
        if dual.screened.size == 0:
            return grad, dH
        delta = 1.0 - dual.centre / dual.mean
        g_of, dg = _limiter(delta, dual.delta0)
        a_c, a_m = 1.0 - dg, g_of + dg * dual.centre / dual.mean
        flat_g = grad.reshape(-1, d)
        flat_g[dual.screened] *= a_c[:, None]
        use = np.flatnonzero(np.abs(a_m) > 1e-4)
        if use.size:
            sub = tuple(i[use] for i in np.unravel_index(dual.screened, grid.shape))
            V = vertices.reshape(-1, d)[dual.screened[use]]
            g_mean, dH_mean = 0.0, 0.0
            for xi in self._nodes(sub):
                g = extended_gradient(self.density, V + _offsets(dual.hessians[use], xi, h), h / 4)
                g_mean = g_mean + g
                dH_mean = dH_mean + g[:, :, None] * (h * np.stack(xi, axis=-1))[:, None, :]
            flat_g[dual.screened[use]] += a_m[use, None] * g_mean / 2**d
            dH[use] = a_m[use, None, None] * dH_mean / 2**d
        return grad, dH
