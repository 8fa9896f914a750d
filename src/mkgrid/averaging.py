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
(bars: the same Gauss means).  On a face, :math:`\delta_0` falls with the
steepness of the density across the half cell, read from the vertex's own Gauss
values (:meth:`DualCellAverage._face_steepness`), so that the derivative through
:math:`\delta_0` stays within the stencil and is included: per Gauss point a
weight :math:`W_q` on :math:`\nabla\rho'(q)` (:meth:`DualCellAverage._blend_numpy`).
Gradients of ρ′ are central differences of the
reflected density with a quarter-cell step (a density's own ``gradient`` method
is used where it has one).

Cost
----
One evaluation calls the density twice (the vertices; every Gauss point of
every screened vertex at once) and one linearisation once (the vertices and
the Gauss points, each with its ``2d`` shifted copies for the differences),
whatever the grid: on small grids the calls, not the arithmetic, are the cost.
On large point sets a call is split into cache-sized chunks, evaluated on
numba's threads for a ``thread_safe`` density (:mod:`mkgrid._pointwise`).
Where numba is installed the screening, the Gauss points, the blend and the
linearisation run compiled (:mod:`mkgrid._evaluate`, the same arithmetic as
the NumPy code here, which stays the tested reference).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from itertools import product

import numpy as np

from . import _pointwise
from .grid import Grid, reflect_into_box
from .stencils import hessian, reflect_pad

try:  # compiled screening (mkgrid._evaluate) where numba is installed
    from . import _evaluate
except ImportError:  # pragma: no cover - numba is a dependency
    _evaluate = None

__all__ = ["DualCellAverage", "DualCellDensity", "central_hessian", "extended_density", "extended_gradient"]

_T = 0.5 / np.sqrt(3.0)  # two-point Gauss nodes on [-1/2, 1/2]
#: the step of the central differences of a density without its own gradient, in cells: small, so that the
#: Newton matrix is the derivative where the density varies within a cell (Example 6 next to its line: 7 Newton
#: steps at 40^3 with h/4, 5 with h/256 and the exact Jacobian of Problem.newton_matrices)
GRADIENT_STEP = 1.0 / 256

#: relative change of the density across a face's half cell at which delta0 is half-way to face_delta0
FACE_STEEPNESS = 0.05
#: a face steepness of at least this is the blend's steep limit: delta0 = face_delta0 (to 1e-100 relative) with no
#: derivative through it, whose products could overflow beyond it (a point value of 1e-200 beside Gauss values 1e-60)
STEEP_LIMIT = 1e100
#: ... and so is a mean of at least this many times the point value (the point value negligible beside it)
POINT_LIMIT = 1e200


def _bounds(density) -> tuple[np.ndarray, np.ndarray]:
    """The box of ``density`` (its ``box``, else the unit box) as lower and upper corners."""
    box = getattr(density, "box", None) or ((0.0, 1.0),) * density.dim
    return np.array([lo for lo, _ in box]), np.array([hi for _, hi in box])


def _all_inside(points: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> bool:
    """Whether every point lies in the closed box (then no reflection work is needed)."""
    if not points.size:
        return False
    if _evaluate is not None and points.dtype == np.float64 and points.flags.c_contiguous:
        return _evaluate.inside(points, lower, upper)
    lo, hi = points.min(), points.max()
    if lo >= lower.max() and hi <= upper.min():  # decides it for a cube (the unit box) in two passes
        return True
    # else one strided pass per axis: a reduction over all leading axes at once is 30x slower in NumPy
    return all(points[..., k].min() >= lower[k] and points[..., k].max() <= upper[k]
               for k in range(points.shape[-1]))


def extended_density(density, points: np.ndarray, bounds=None, *, inside: bool | None = None) -> np.ndarray:
    """ρ′ at ``points`` (shape ``(..., d)``), extended outside the density's box by even reflection.

    ``bounds`` are the box's lower and upper corners, where the caller has them (default: the density's box);
    ``inside``, where the caller knows whether every point lies in the box (default: tested here).
    """
    lower, upper = _bounds(density) if bounds is None else bounds
    if inside is None:
        inside = _all_inside(points, lower, upper)
    return density(points if inside else reflect_into_box(points, lower, upper))


#: shifted points per chunk of :func:`extended_gradient` (``2d`` per point): one cache-sized call of the
#: density, below its own chunking threshold
GRADIENT_CHUNK = _pointwise.CHUNK


def extended_gradient(density, points: np.ndarray, step, bounds=None, *, inside: bool = False) -> np.ndarray:
    """∇ρ′ of the reflected extension: ∇ρ′ at the reflected point, its sign flipped per reflection.

    ∇ρ′ is the density's own ``gradient`` where it has one, else central
    differences with ``step`` (one per axis, or one number) inside the box,
    one-sided within ``step`` of a face (a difference across the face would
    see the kink of the extension).  ``bounds`` as for :func:`extended_density`;
    ``inside=True`` where the caller knows that every point lies in the box
    (then the box test is skipped: the same values).

    Without the density's own gradient the points are taken in chunks of
    :data:`GRADIENT_CHUNK` ``/ 2d``: each chunk's ``2d`` shifted copies are evaluated
    in one call of the density, the chunks on several threads where the
    density is ``thread_safe`` (:func:`mkgrid._pointwise.map_chunks`).  The
    values are those of one call on all the points, to the last bit, for a
    pointwise density; the work memory is that of a chunk, not the
    ``2d * d`` floats per point of all the shifted copies (2.4 GB at 256³).
    The exact gradient of a ``thread_safe`` density is evaluated in chunks
    too, on :data:`mkgrid._pointwise.THRESHOLD` points or more.
    """
    lower, upper = _bounds(density) if bounds is None else bounds
    d = points.shape[-1]
    safe = getattr(density, "thread_safe", False)
    reflect = not (inside or _all_inside(points, lower, upper))
    if getattr(density, "has_gradient", False):
        if points.size < d * _pointwise.THRESHOLD or not safe:
            return _exact_gradient(density, points, lower, upper, reflect)
        flat = points.reshape(-1, d)
        out = np.empty(flat.shape)

        def exact(start: int, stop: int) -> None:
            out[start:stop] = _exact_gradient(density, flat[start:stop], lower, upper, reflect)

        _pointwise.map_chunks(exact, flat.shape[0], workers=_pointwise.threads())
        return out.reshape(points.shape)
    steps = np.broadcast_to(np.asarray(step, dtype=float), (d,))
    flat = points.reshape(-1, d)
    out = np.empty(flat.shape)

    def differences(start: int, stop: int) -> None:
        part = flat[start:stop]
        base = reflect_into_box(part, lower, upper) if reflect else part
        # shifted[0, k] = base moved up along axis k (not past the face), shifted[1, k] down
        shifted = np.empty((2, d) + base.shape)
        shifted[...] = base
        for k in range(d):
            shifted[0, k, :, k] = np.minimum(base[:, k] + steps[k], upper[k])
            shifted[1, k, :, k] = np.maximum(base[:, k] - steps[k], lower[k])
        values = density(shifted)
        res = out[start:stop]
        for k in range(d):
            res[:, k] = (values[0, k] - values[1, k]) / (shifted[0, k, :, k] - shifted[1, k, :, k])
        if reflect:
            res *= _reflection_sign(part, lower, upper)

    n, size = flat.shape[0], max(1, GRADIENT_CHUNK // (2 * d))
    # numba's thread count costs 11 us to ask: only where there are chunks to share
    workers = _pointwise.threads() if n > size and safe else 1
    _pointwise.map_chunks(differences, n, chunk=size, workers=workers)
    return out.reshape(points.shape)


def _exact_gradient(density, points: np.ndarray, lower: np.ndarray, upper: np.ndarray, reflect: bool) -> np.ndarray:
    """The density's own gradient at ``points`` (a new array), at their reflections into the box with the signs
    flipped per reflection where ``reflect``: one piece of :func:`extended_gradient`, whole or per chunk."""
    if reflect:
        return _reflection_sign(points, lower, upper) * density.gradient(reflect_into_box(points, lower, upper))
    return 1.0 * density.gradient(points)


def _reflection_sign(points: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Per point and axis -1 where the reflection into the box flips the derivative along the axis, else 1."""
    # points on the box (faces included) keep their sign
    in_box = (points >= lower) & (points <= upper)
    return np.where(in_box | (np.mod(np.floor((points - lower) / (upper - lower)), 2.0) == 0.0), 1.0, -1.0)


def central_hessian(diag: np.ndarray, cross_plus: np.ndarray, cross_minus: np.ndarray) -> np.ndarray:
    r""":math:`\bar H = I + D^2_h v` with the mean of the two cross stencils (the 9-/19-point central Hessian)."""
    return hessian(diag, 0.5 * (cross_plus + cross_minus))


def _limiter(delta: np.ndarray, delta0: float) -> tuple[np.ndarray, np.ndarray]:
    """g(delta) = delta^5 / (delta^4 + delta0^4) and its derivative."""
    d4, e4 = delta**4, delta0**4
    den = d4 + e4
    return delta * d4 / den, d4 * (d4 + 5 * e4) / (den * den)


def _offsets(H: np.ndarray, xi: np.ndarray, h) -> np.ndarray:
    """``H diag(h) xi`` per Gauss point: ``H`` shaped ``(m, d, d)``, node values ``xi`` ``(q, m, d)``, widths ``h``;
    shaped ``(q, m, d)``."""
    out = 0.0
    for l in range(xi.shape[-1]):
        out = out + h[l] * H[None, :, :, l] * xi[:, :, l, None]
    return out


def _used(W: np.ndarray) -> np.ndarray:
    """The screened rows whose Gauss points' weights ``W`` (``(2**d, m)``) reach 1e-4 over the :math:`2^d` points
    (their gradients are evaluated): below, their share of the derivative is dropped."""
    return np.flatnonzero(np.max(np.abs(W), axis=0) * W.shape[0] > 1e-4)


def _gauss_sum(values: np.ndarray):
    """The sum over the Gauss points (the first axis), in their order."""
    out = values[0]
    for q in range(1, values.shape[0]):
        out = out + values[q]
    return out


@lru_cache(maxsize=16)
def _node_tables(grid: Grid) -> tuple[list, np.ndarray]:
    """Per axis the two Gauss nodes of every vertex's dual cell (half cells on the faces), as a list and packed
    ``(d, max cells + 1, 2)`` for the compiled kernels: once per grid.

    Why per axis, not per vertex: the nodes of a vertex are those of its indices along each axis, and a table per
    vertex and Gauss point would hold 192 bytes per vertex in 3-D (cached per grid, every level of a nested
    solve) for the few screened vertices that read it (:meth:`DualCellAverage._nodes` forms theirs)."""
    gauss = []
    for n in grid.cells:
        g = np.tile([-_T, _T], (n + 1, 1))
        g[0] = 0.25 + 0.5 * np.array([-_T, _T])
        g[-1] = -0.25 + 0.5 * np.array([-_T, _T])
        g.setflags(write=False)
        gauss.append(g)
    table = np.zeros((grid.dim, max(grid.cells) + 1, 2))
    for k, g in enumerate(gauss):
        table[k, :g.shape[0]] = g
    table.setflags(write=False)
    return gauss, table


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
    #: the Gauss points of the screened vertices, ``(2**d, len(screened), d)`` (reused by the derivatives)
    points: np.ndarray | None = None
    #: the weights ``(a_c, W)`` of the derivatives at the screened vertices: that of the point value, and per Gauss
    #: point ``(2**d, len(screened))`` (:meth:`DualCellAverage._blend_numpy`)
    weights: tuple | None = None
    #: whether the moved vertices and the Gauss points all lie in the density's box, where known (then the
    #: linearisation evaluates the gradient there without a box test of its own); False where not known
    inside: bool = False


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
        self._gauss, self._table = _node_tables(grid)
        self._bounds = _bounds(density)
        #: whether the compiled kernels (:mod:`mkgrid._evaluate`) are used; else the NumPy reference
        self.compiled = _evaluate is not None

    def _screened(self, rho: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat indices of the vertices where the Gauss mean is computed, and their delta0 (compiled where numba
        is installed: :func:`mkgrid._evaluate.screen_rows`, the same arithmetic as :meth:`_screened_numpy`)."""
        if self.compiled:
            return _evaluate.screen_rows(rho, self.delta0, self.face_delta0, FACE_STEEPNESS, self.screen)
        return self._screened_numpy(rho)

    def _screened_numpy(self, rho: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_screened` with NumPy: the reference."""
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
        with np.errstate(over="ignore", invalid="ignore"):  # an overflowing steepness is the steep limit
            delta0 = self.delta0 - (self.delta0 - self.face_delta0) * np.where(
                steep < 1e300, steep / (steep + FACE_STEEPNESS**2), 1.0)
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

    def _nodes(self, flat: np.ndarray) -> np.ndarray:
        """The node coordinates ``xi`` of the vertices with flat indices ``flat``, shaped ``(2**d, m, d)``
        (Gauss points in the order of ``product(range(2), repeat=d)``)."""
        d = self.grid.dim
        idx = np.unravel_index(np.asarray(flat, dtype=np.int64), self.grid.shape)
        out = np.empty((2**d, np.size(flat), d))
        for j, q in enumerate(product(range(2), repeat=d)):
            for k in range(d):
                out[j, :, k] = self._gauss[k][idx[k], q[k]]
        return out

    def __call__(self, vertices: np.ndarray, H) -> DualCellDensity:
        r"""The density of every vertex's dual cell at moved vertices ``vertices``.

        ``H`` is the central Hessian :math:`\bar H` (shape ``grid.shape + (d, d)``)
        or the second differences ``(diag, cross_plus, cross_minus)`` it is made
        from; then it is formed only at the vertices that need it.
        """
        h, d = self.grid.spacing, self.grid.dim
        # the box test once: its answer also spares the linearisation's (DualCellDensity.inside)
        inside = _all_inside(vertices, *self._bounds)
        rho = extended_density(self.density, vertices, self._bounds, inside=inside)
        # the screening's delta0 (from the inner neighbour's point value on a face) only decides where the mean is
        # computed; the blend's own is the vertex's (_face_steepness)
        screened, _ = self._screened(rho)
        empty = np.zeros(0)
        if screened.size == 0:
            return DualCellDensity(rho, 0, screened, empty, empty, empty, np.zeros((0, d, d)), np.zeros((2**d, 0, d)),
                                   (empty, np.zeros((2**d, 0))), inside)
        gauss_inside = None  # unknown: tested with the evaluation
        if isinstance(H, tuple) and self.compiled:
            # the Gauss points' box test in the kernel that writes them
            points, HS, gauss_inside = _evaluate.gauss_points(vertices, *H, screened, self._table, h, self._bounds)
        else:
            V = vertices.reshape(-1, d)[screened]
            if isinstance(H, tuple):
                diag, cp, cm = (a.reshape(-1, a.shape[-1])[screened] for a in H)
                HS = central_hessian(diag, cp, cm)
            else:
                HS = H.reshape(-1, d, d)[screened]
            points = V + _offsets(HS, self._nodes(screened), h)
        # every Gauss point of every screened vertex in one call of the density
        values = extended_density(self.density, points, self._bounds, inside=gauss_inside)
        if self.compiled:
            averaged, centre, mean, delta0, weights = _evaluate.blend(
                rho, screened, values, self.delta0, self.face_delta0, FACE_STEEPNESS, (STEEP_LIMIT, POINT_LIMIT))
            return DualCellDensity(rho, averaged, screened, delta0, centre, mean, HS, points, weights,
                                   inside and bool(gauss_inside))
        averaged, centre, mean, delta0, weights = self._blend_numpy(rho, screened, values)
        return DualCellDensity(rho, averaged, screened, delta0, centre, mean, HS, points, weights)

    def _face_steepness(self, screened: np.ndarray, centre: np.ndarray, values: np.ndarray):
        r"""The face steepness :math:`s = (N/\rho'(x'_i))^2` of the screened vertices from their own Gauss values
        ``values`` (``(2**d, m)``), and its derivative with respect to them (``(2**d, m)``); zero off the faces.

        :math:`N^2 = \tfrac34\sum_k D_k^2`, :math:`D_k` the mean of the Gauss values on the inner side of the half
        cell across face axis :math:`k` minus the mean on the face side, summed over the vertex's face axes (one,
        or two or three on an edge or corner: a sum, not the largest, which has a kink where two are equal, as
        at the corners of a density symmetric about the diagonal): for a density linear along the normal, a
        quarter of its change over the moved cell, as the screening's estimate from the inner neighbour's point
        value.  Why from the vertex's own Gauss points: the residual
        then depends on the potential only through :math:`x'_i` and :math:`\bar H_i`, whose derivatives the
        Newton matrix holds; through the neighbour's moved vertex it reached the potential two vertices in along
        the normal, outside the stencil, and Newton converged linearly (Example 3 at 32^2: rate 0.06, 5 fine
        steps; 4 with this, quadratic at the end).  The limitation: a layer at the face thinner than the distance
        to the nearest Gauss node (a tenth of the moved cell) reads as flat (``1 + 0.3 exp(-x/0.001)`` at 16^2:
        vertex error 3.6e-3, 3.3e-4 with the neighbour's estimate; either way a sub-cell layer).  The point value
        against the half cell's mean would see it but not its direction: it broke the z-independence of the 2-D
        grids (tried and dropped, docs/method.md).
        """
        d = self.grid.dim
        idx = np.unravel_index(screened, self.grid.shape)
        sign = 2.0 * np.array(list(product(range(2), repeat=d)), dtype=float) - 1.0  # (2**d, d): +1 on bit 1
        steep = np.zeros(screened.size)
        dsteep = np.zeros(values.shape)
        for k in range(d):
            face = (idx[k] == 0) | (idx[k] == self.grid.cells[k])
            D = np.where(face, (sign[:, k] @ values) / 2 ** (d - 1) / centre, 0.0)  # relative: centre**2 underflows
            steep = steep + 0.75 * D * D
            # times c: d steep / d value_q is this over c, and the blend multiplies by the mean (mean / c kept apart)
            dsteep = dsteep + sign[:, k, None] * (1.5 * D / 2 ** (d - 1))
        return steep, dsteep

    def _blend_numpy(self, rho: np.ndarray, screened: np.ndarray, values: np.ndarray):
        r"""The blend at the screened vertices, in place in ``rho``, with NumPy: the reference of the compiled
        :func:`mkgrid._evaluate.blend`.  Returns ``averaged, centre, mean, delta0, (a_c, W)``: the derivative of
        :math:`\rho_i` is ``a_c`` times that of the point value plus ``W[q]`` times that of Gauss value ``q``."""
        d = self.grid.dim
        mean = _gauss_sum(values) / 2**d
        centre = rho.reshape(-1)[screened]
        # a point value or a mean that is not positive (values that underflow, a diverging iterate's Gauss points):
        # rho 0 there, which Problem.evaluate reports (and whose fault it decides), as the compiled blend
        bad = ~((centre > 0) & (mean > 0) & (mean < np.inf))
        c, m, v = (np.where(bad, 1.0, centre), np.where(bad, 1.0, mean), np.where(bad, 1.0, values)) if bad.any() \
            else (centre, mean, values)
        with np.errstate(over="ignore", invalid="ignore"):
            steep, dsteep = self._face_steepness(screened, c, v)
        s2 = FACE_STEEPNESS**2
        spread = self.delta0 - self.face_delta0
        # the steep limit (STEEP_LIMIT, POINT_LIMIT): face_delta0, no derivative through it
        with np.errstate(over="ignore"):
            mc = m / c
        limit = ~((steep < STEEP_LIMIT) & (mc < POINT_LIMIT))
        steep, dsteep, mc = np.where(limit, 0.0, steep), np.where(limit, 0.0, dsteep), np.where(limit, 0.0, mc)
        delta0 = np.where(limit, self.face_delta0, self.delta0 - spread * steep / (steep + s2))
        delta = 1.0 - c / m
        g, dg = _limiter(delta, delta0)
        d4, e4 = delta**4, delta0**4
        den = d4 + e4
        # dg/d delta0 times d delta0 / d steepness: the face's steepness term; with the mean over the point value
        # in forms that stay finite below the limit
        K = (-4.0 * delta0**3 * delta * d4 / (den * den)) * (-spread * s2 / ((steep + s2) * (steep + s2)))
        K[limit] = 0.0
        value = c + g * m
        a_c = 1.0 - dg - 2.0 * K * steep * mc
        W = (g + dg * c / m) / 2**d + K * mc * dsteep
        value[bad], a_c[bad], W[:, bad] = 0.0, 0.0, 0.0
        rho.reshape(-1)[screened] = value
        averaged = int(np.sum(~bad & (np.abs(delta) > delta0)))
        return averaged, centre, mean, delta0, (a_c, W)

    def drift(self, vertices: np.ndarray, dual: DualCellDensity, weight: np.ndarray, normal: np.ndarray):
        r"""The Newton linearisation in one compiled pass (:func:`mkgrid._evaluate.drift`, the arithmetic of
        :meth:`derivatives` and :meth:`mkgrid.solvers.problem.Problem._linearisation`): the drift
        :math:`-w\,\partial\rho_i/\partial x'_i` (zero along the normal on the faces, ``normal`` the per-axis face
        flags of the vertices, ``(n, d)``) and :math:`w\,\mathrm{sym}(\partial\rho_i/\partial\bar H)` at the
        screened vertices, for the weight ``w`` per vertex."""
        h, d = self.grid.spacing, self.grid.dim
        use = _used(dual.weights[1])
        points = vertices.reshape(-1, d)
        if use.size:
            points = np.concatenate([points, dual.points[:, use].reshape(-1, d)])
        grad = extended_gradient(self.density, points, h * GRADIENT_STEP, self._bounds, inside=dual.inside)
        return _evaluate.drift(grad, weight, dual.screened, dual.weights, use, self._table, h, normal)

    def derivatives(self, vertices: np.ndarray, dual: DualCellDensity) -> tuple[np.ndarray, np.ndarray]:
        r""":math:`\partial\rho_i/\partial x'_i` (shape ``grid.shape + (d,)``) and
        :math:`\partial\rho_i/\partial\bar H` (not symmetrised) of ``dual``, with NumPy: the reference of
        :meth:`drift`.

        The second is zero but at the screened vertices and returned for those
        only, shaped ``(len(dual.screened), d, d)`` in their order.

        :math:`\partial\rho_i = a_c\,\partial\rho'(x'_i) + \sum_q W_q\,\partial\rho'(q)` with the weights
        ``(a_c, W)`` of the blend (:meth:`_blend_numpy`: the limiter's through the mean, and on a face its
        steepness's through :math:`\delta_0`); the Gauss points' derivatives (2d evaluations each) only where a
        weight exceeds 1e-4 over the :math:`2^d` points.
        """
        grid, h, d = self.grid, self.grid.spacing, self.grid.dim
        dH = np.zeros((dual.screened.size, d, d))
        if dual.screened.size == 0:
            return extended_gradient(self.density, vertices, h * GRADIENT_STEP, self._bounds), dH
        a_c, W = dual.weights
        use = _used(W)
        if not use.size:
            grad = extended_gradient(self.density, vertices, h * GRADIENT_STEP, self._bounds)
            grad.reshape(-1, d)[dual.screened] *= a_c[:, None]
            return grad, dH
        # the vertices and the Gauss points of the mean in one evaluation of the gradient
        xi = self._nodes(dual.screened[use])
        gauss = dual.points[:, use]
        both = extended_gradient(self.density, np.concatenate([vertices.reshape(-1, d), gauss.reshape(-1, d)]),
                                 h * GRADIENT_STEP, self._bounds)
        nv = grid.size
        grad = both[:nv].reshape(vertices.shape)
        g = both[nv:].reshape(xi.shape) * W[:, use, None]
        flat_g = grad.reshape(-1, d)
        flat_g[dual.screened] *= a_c[:, None]
        flat_g[dual.screened[use]] += _gauss_sum(g)
        dH[use] = _gauss_sum(g[:, :, :, None] * (h * xi)[:, :, None, :])
        return grad, dH
