"""The dual-cell density: exact means, the limiter between point value and mean, screening, derivatives."""

import numpy as np
import pytest

from mkgrid.averaging import GRADIENT_STEP, DualCellAverage, extended_density
from mkgrid.density import Density
from mkgrid.grid import Grid, reflect_into_box
from mkgrid.solvers.problem import Problem


def test_reflection_into_the_box():
    p = np.array([[-0.25, 0.5], [1.25, 0.5], [2.5, -1.75], [0.3, 0.7]])
    assert np.allclose(reflect_into_box(p), [[0.25, 0.5], [0.75, 0.5], [0.5, 0.25], [0.3, 0.7]])
    dens = Density(lambda x, y: 1 + x + 2 * y, 2)
    assert np.allclose(extended_density(dens, p), dens(reflect_into_box(p)))


def _identity_state(n, d=2):
    g = Grid(n, d)
    H = np.broadcast_to(np.eye(d), g.shape + (d, d)).copy()
    return g, g.points.copy(), H


def test_gauss_mean_is_exact_for_cubic_densities():
    """Without the limiter (delta0 -> 0) the value is the two-point Gauss mean: exact for cubics, half cells on
    faces."""
    g, V, H = _identity_state(8)
    h = g.spacing[0]
    dens = Density(lambda x, y: 2 + x**3 + x * y**2, 2)
    avg = DualCellAverage(g, dens, delta0=1e-12, face_delta0=1e-12, screen=0.0)
    got = avg(V, H).value
    # the exact mean over the dual cell [x - h/2, x + h/2] cut at the faces, by sympy-free antiderivatives
    def F(x0, x1, y0, y1):
        ix = lambda a, b, p: (b ** (p + 1) - a ** (p + 1)) / (p + 1)  # noqa: E731
        return 2 * (x1 - x0) * (y1 - y0) + ix(x0, x1, 3) * (y1 - y0) + ix(x0, x1, 1) * ix(y0, y1, 2)
    x = g.points
    x0, x1 = np.maximum(x[..., 0] - h / 2, 0), np.minimum(x[..., 0] + h / 2, 1)
    y0, y1 = np.maximum(x[..., 1] - h / 2, 0), np.minimum(x[..., 1] + h / 2, 1)
    exact = F(x0, x1, y0, y1) / ((x1 - x0) * (y1 - y0))
    assert np.abs(got - exact).max() < 1e-13


def test_limiter_keeps_the_point_value_where_the_density_is_resolved():
    g, V, H = _identity_state(32)
    dens = Density(lambda x, y: 1 + 0.5 * np.sin(np.pi * x) * np.cos(np.pi * y), 2)
    out = DualCellAverage(g, dens)(V, H)
    assert np.abs(out.value - dens(V)).max() < 1e-6 * np.abs(dens(V)).max()
    assert out.averaged == 0


def test_limiter_takes_the_mean_where_the_density_is_not_resolved():
    """A steep ramp on a face: the point value at x = 0 is far from the mean over the half cell, which takes over."""
    g, V, H = _identity_state(8)
    dens = Density(lambda x, y: 1 + 200 * x + 0 * y, 2)
    out = DualCellAverage(g, dens)(V, H)
    mean_half_cell = 1 + 200 * (g.spacing[0] / 4)  # the mean of a linear density over [0, h/2]
    assert out.value[0, 3] == pytest.approx(mean_half_cell, rel=1e-3)
    assert out.averaged > 0
    # inside the box the mean of a linear density is its value at the vertex
    assert np.allclose(out.value[2:-2, :], dens(V)[2:-2, :], rtol=1e-12)


@pytest.mark.parametrize("seed", [0, 1])
def test_screening_changes_nothing_that_matters(seed):
    """Skipping the Gauss mean where the second differences are small changes the values by < 1e-5 (relative)."""
    rng = np.random.default_rng(seed)
    cx, cy = rng.uniform(0.2, 0.8, 2)
    dens = Density(lambda x, y: 1 + 300 * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / 0.01), 2)
    g, V, H = _identity_state(24)
    full = DualCellAverage(g, dens, screen=0.0)(V, H).value
    screened = DualCellAverage(g, dens)(V, H).value
    assert np.abs(screened / full - 1).max() < 1e-5


def test_derivatives_of_the_dual_cell_density():
    """d rho / d x' and d rho / d H against central differences, on a steep ramp where the blend is active."""
    g = Grid(8, 2)
    dens = Density(lambda x, y: 1 + 60 * x + 5 * x * y + 0 * y, 2)
    avg = DualCellAverage(g, dens)
    rng = np.random.default_rng(1)
    V = g.points + 0.01 * rng.standard_normal(g.shape + (2,)) * (g.points * (1 - g.points))
    H = np.broadcast_to(np.eye(2), g.shape + (2, 2)) + 0.1 * np.array([[1.0, 0.3], [0.3, -0.5]])
    out = avg(V, H)
    gradient, rows = avg.derivatives(V, out)
    hessian_derivative = np.zeros(g.shape + (2, 2))
    hessian_derivative.reshape(-1, 2, 2)[out.screened] = rows
    assert np.abs(out.value / dens(V) - 1).max() > 0.05  # the mean is in use on the face x = 0
    eps = 1e-6
    for k in range(2):
        dV = np.zeros_like(V)
        dV[..., k] = eps
        fd = (avg(V + dV, H).value - avg(V - dV, H).value) / (2 * eps)
        # face vertices do not move along the normal (the extension has a kink there): tangential parts only
        moving = ~g.boundary_normal_mask(k)
        assert np.abs(gradient[..., k] - fd)[moving].max() < 1e-5 * np.abs(fd).max()
        for l in range(2):
            dH = np.zeros_like(H)
            dH[..., k, l] = eps
            fd = (avg(V, H + dH).value - avg(V, H - dH).value) / (2 * eps)
            assert np.abs(hessian_derivative[..., k, l] - fd).max() < 1e-5 * max(np.abs(fd).max(), 1.0)


@pytest.mark.parametrize("average", [True, False])
def test_newton_matrix_is_the_derivative_of_the_residual(average):
    """The assembled Jacobian against central differences of mu, away from the kinks of the stencil choice.

    Where a face of the admissible set is optimal (``constrained``) the residual is not differentiable; a mild
    density keeps the drift central everywhere (upwinding, where central differences would break the M-matrix
    signs, is the other deliberate difference).  The blend's own derivatives are tested above.
    """
    g = Grid(24, 2)
    dens = Density(lambda x, y: 1 + 2 * np.exp(-((x - 0.4) ** 2 + (y - 0.6) ** 2) / 0.02), 2).normalized()
    prob = Problem(g, dens, average=average)
    x = g.points
    v = 0.01 * np.cos(np.pi * x[..., 0]) * np.cos(2 * np.pi * x[..., 1])
    st = prob.evaluate(v)
    K = prob.matrix(st, drift=True)
    dv = np.cos(2 * np.pi * x[..., 0]) * np.cos(np.pi * x[..., 1])
    eps = 1e-6
    fd = (prob.evaluate(v + eps * dv).value - prob.evaluate(v - eps * dv).value) / (2 * eps)
    Kd = (K @ dv.ravel()).reshape(g.shape)
    kink = np.pad(st.field.constrained, 1)
    near = kink[2:, 1:-1] | kink[:-2, 1:-1] | kink[1:-1, 2:] | kink[1:-1, :-2] | kink[1:-1, 1:-1]
    assert near.sum() < 0.3 * near.size
    err = np.abs(Kd - fd)[~near] / np.abs(fd).max()
    # exact but for the quarter-cell differences of grad rho' (the drift); a few vertices sit where the stencil
    # choice switches
    assert np.quantile(err, 0.5) < 1e-4
    assert np.quantile(err, 0.98) < 1e-3
    assert err.max() < 5e-3


def _solved_state(result):
    """The averaged Problem of a solve's grid and density, the solve's ``v = u - |x|^2/2`` and its state."""
    prob = Problem(result.grid, result.density, average=True)
    v = result.potential - 0.5 * np.sum(result.grid.points**2, axis=-1)
    return prob, v, prob.evaluate(v)


@pytest.mark.parametrize("case", ["bump-2d", "bump-3d"])
def test_newton_matrix_columns_are_the_derivative_at_screened_vertices(case):
    """Column by column (a unit change of the potential at one vertex), where the control correction is largest.

    The residual depends on the central Hessian through the density's mean, so the correction enters the exact
    derivative on the central second differences (the mean of the two cross stencils), not on the stencils the
    controls select: with the latter the columns were 2-10 % off here.  Central differences of the residual are
    the reference; rows at a kink of the control choice (``constrained``) are left out.
    """
    import mkgrid

    if case == "bump-2d":
        r = mkgrid.solve("1 + 20*exp(-((x-0.5)**2 + (y-0.45)**2)/0.004)", n=16)
    else:
        r = mkgrid.solve("1 + 20*exp(-((x-0.5)**2 + (y-0.45)**2 + (z-0.55)**2)/0.01)", n=12, dim=3)
    g = r.grid
    prob, v, st = _solved_state(r)
    K = prob.newton_matrix(st).copy()
    rows, C = prob._linearisation(st)[1]
    off = np.abs(C[:, np.triu_indices(g.dim, 1)[0], np.triu_indices(g.dim, 1)[1]]).max(axis=-1)
    excluded = st.field.constrained
    # a column reaches the rows of its 3^d neighbourhood: only those clear of excluded rows are checked
    near = np.pad(excluded, 1)
    for k in range(g.dim):
        near = near | np.roll(near, 1, axis=k) | np.roll(near, -1, axis=k)
    clear = ~near[(slice(1, -1),) * g.dim].reshape(-1)
    candidates = [j for j in rows[np.argsort(off)[::-1]] if clear[j]][:6]
    assert len(candidates) >= 3
    eps = 1e-7
    for j in candidates:
        dv = np.zeros(g.size)
        dv[j] = 1.0
        dv = dv.reshape(g.shape)
        fd = ((prob.evaluate(v + eps * dv).value - prob.evaluate(v - eps * dv).value) / (2 * eps)).reshape(-1)
        Kd = K @ dv.reshape(-1)
        assert np.abs(Kd - fd).max() < 1e-5 * np.abs(fd).max(), j


@pytest.mark.parametrize("case", ["example-3", "example-2", "ramp-3d"])
def test_newton_matrix_is_the_derivative_on_the_faces(case):
    """On a face where the density changes steeply the blend's delta0 falls with the steepness; the residual's
    dependence through it is in the Newton matrix.  Central differences of the residual along smooth directions,
    face rows included (before 2026-12-14 the steepness was read from the inner neighbour's moved vertex, outside
    the stencil: these errors were 3e-2 and Example 3 at 32^2 converged linearly, rate 0.06).  Example 2 is
    symmetric about the diagonal: at its corners the two faces are equally steep, where the largest of the two
    would have a kink (4e-2 at the corner); the sum of both has none."""
    import mkgrid

    if case == "example-3":
        r = mkgrid.solve(3, n=32)
    elif case == "example-2":
        r = mkgrid.solve(2, n=32)
    else:
        r = mkgrid.solve("1 + 8*x + 2*y*z", n=8, dim=3)
    g = r.grid
    prob, v, st = _solved_state(r)
    assert st.dual.delta0.min() < 0.9 * prob.averager.delta0  # a steep face: its delta0 is in use
    K = prob.newton_matrix(st).copy()
    x = g.points
    eps = 1e-5
    for w in (np.sin(3 * x[..., 0]) * np.cos(2 * x[..., 1]), np.cos(np.pi * x[..., 0]) + x[..., 1] ** 3):
        w = 1e-3 * w
        fd = (prob.evaluate(v + eps * w).value - prob.evaluate(v - eps * w).value) / (2 * eps)
        Kd = (K @ w.reshape(-1)).reshape(g.shape)
        faces = ~np.all([(i > 0) & (i < n) for i, n in zip(np.indices(g.shape), g.cells)], axis=0)
        assert np.abs(Kd - fd)[faces].max() < 1e-4 * np.abs(fd).max()
        # inside, the kinks of the control choice are left (Example 2 has vertices next to them: 1.3e-4)
        assert np.linalg.norm(Kd - fd) < 3e-4 * np.linalg.norm(fd)


def _unbatched_mean(avg, vertices, HS, screened):
    """The Gauss mean one Gauss point (one density call) at a time: the loop the batched evaluation replaced."""
    from itertools import product

    g, h, d = avg.grid, avg.grid.spacing, avg.grid.dim
    idx = np.unravel_index(screened, g.shape)
    V = vertices.reshape(-1, d)[screened]
    mean = 0.0
    for q in product(range(2), repeat=d):
        off = 0.0
        for l in range(d):
            off = off + h[l] * HS[..., :, l] * avg._gauss[l][idx[l], q[l]][..., None]
        mean = mean + extended_density(avg.density, V + off)
    return mean / 2**d


def _unbatched_gradient(density, points, step):
    """Central / one-sided differences one axis (two density calls) at a time, inside the unit box."""
    out = np.empty(points.shape)
    for k in range(points.shape[-1]):
        up, down = points.copy(), points.copy()
        up[..., k] = np.minimum(points[..., k] + step, 1.0)
        down[..., k] = np.maximum(points[..., k] - step, 0.0)
        out[..., k] = (density(up) - density(down)) / (up[..., k] - down[..., k])
    return out


class _Counting:
    """A density that counts the calls of its function."""

    def __init__(self, dim):
        self.calls = 0
        c = (0.4, 0.55, 0.5)[:dim]

        def fn(*x):
            self.calls += 1
            return 1 + 60 * x[0] + 200 * np.exp(-sum((xi - ci) ** 2 for xi, ci in zip(x, c)) / 0.01)

        self.density = Density(fn, dim)


@pytest.mark.parametrize("dim", [2, 3])
def test_batched_density_evaluation_equals_the_unbatched(dim):
    """All Gauss points in one call of the density, the finite differences of the gradient in one call: the same
    values as one call per Gauss point and per axis, and 2 + 1 calls per evaluation and linearisation."""
    from mkgrid.averaging import extended_gradient
    from mkgrid.stencils import second_differences

    g = Grid(10 if dim == 2 else 6, dim)
    counting = _Counting(dim)
    dens = counting.density
    avg = DualCellAverage(g, dens)
    rng = np.random.default_rng(dim)
    v = 2e-3 * rng.standard_normal(g.shape)
    from mkgrid.stencils import gradient

    V = g.points + gradient(v, g.spacing)
    H = second_differences(v, g.spacing)
    counting.calls = 0
    out = avg(V, H)
    assert counting.calls == 2
    assert 0 < out.screened.size < g.size
    assert np.array_equal(out.mean, _unbatched_mean(avg, V, out.hessians, out.screened))
    # the finite differences: inside the box, next to its faces and outside (reflected)
    pts = np.concatenate([V.reshape(-1, dim), rng.uniform(-0.3, 1.3, (50, dim))])
    counting.calls = 0
    batched = extended_gradient(dens, pts, 0.01)
    assert counting.calls == 1
    from mkgrid.grid import reflect_into_box

    inside = reflect_into_box(pts)
    sign = np.where((pts >= 0) & (pts <= 1) | (np.mod(np.floor(pts), 2.0) == 0.0), 1.0, -1.0)
    assert np.array_equal(batched, sign * _unbatched_gradient(dens, inside, 0.01))
    # the derivatives: the vertices' and the Gauss points' gradients in one call
    counting.calls = 0
    grad, dH = avg.derivatives(V, out)
    assert counting.calls == 1
    a_c, W = out.weights
    ref = extended_gradient(dens, V, g.spacing * GRADIENT_STEP).reshape(-1, dim)
    ref[out.screened] *= a_c[:, None]
    use = np.max(np.abs(W), axis=0) * 2**dim > 1e-4
    assert use.any()
    gauss = out.points[:, use]
    per_point = [W[q, use, None] * extended_gradient(dens, gauss[q], g.spacing * GRADIENT_STEP)
                 for q in range(gauss.shape[0])]
    ref[out.screened[use]] += sum(per_point[1:], per_point[0])
    assert np.max(np.abs(grad.reshape(-1, dim) - ref)) <= 1e-12 * np.max(np.abs(ref))
    assert np.abs(dH[use]).max() > 0 and np.all(dH[~use] == 0)
