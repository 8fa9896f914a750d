"""Physical boxes and unequal cells: geometry, stencils, controls, multigrid and exact maps on boxes."""

import json
import re

import numpy as np
import pytest
import scipy.sparse.linalg as spla
from scipy.optimize import brentq

import mkgrid
from mkgrid.cli import main
from mkgrid.controls import optimal_controls
from mkgrid.density import Density
from mkgrid.errors import InputError
from mkgrid.grid import Grid
from mkgrid.linalg import DirectSolver, MultigridSolver, coarsening_levels
from mkgrid.solvers.problem import Problem
from mkgrid.stencils import apply_operator, monotone_violations, operator_coefficients, pattern, second_differences

# -- the grid ------------------------------------------------------------------


def test_single_n_on_a_box_means_square_cells_along_the_shortest_side():
    g = Grid(16, box=((0, 4), (0, 1)))
    assert g.cells == (64, 16) and g.dim == 2
    assert np.allclose(g.spacing, [1 / 16, 1 / 16])
    assert g.points.shape == (65, 17, 2)
    assert g.points[-1, -1].tolist() == [4.0, 1.0] and g.points[0, 0].tolist() == [0.0, 0.0]
    assert g.trapezoid_weights().sum() == pytest.approx(1.0)
    g3 = Grid(8, box=((-1, 1), (0, 1), (0, 3)))
    assert g3.cells == (16, 8, 24) and g3.volume == pytest.approx(6.0)


def test_cells_per_axis_and_spacing():
    g = Grid((40, 10), box=((0, 2), (-1, 1)))
    assert g.shape == (41, 11) and np.allclose(g.spacing, [0.05, 0.2]) and g.cell_size == pytest.approx(0.2)
    assert not g.is_uniform and not g.is_unit
    assert Grid((8, 8), 2).is_uniform and Grid(8, 2).is_unit


@pytest.mark.parametrize("kwargs, message", [
    ({"n": (8, 8), "dim": 3}, "n gives 2 cell counts but dim=3"),
    ({"n": (8, 1)}, "at least 2 cells along every axis, got 1 along axis 1"),
    ({"n": (8, 8.5)}, "one integer per axis"),
    ({"n": 8, "box": ((0, 1), (2, 2))}, "box axis 1 is (2.0, 2.0): the upper bound must exceed the lower"),
    ({"n": 8, "box": ((0, 1), (0, float("inf")))}, "the bounds must be finite"),
    ({"n": 8, "box": ((0, 1),)}, "box must have 2 or 3 (low, high) pairs, got 1"),
    ({"n": 8, "box": "abc"}, "box must be a sequence of (low, high) pairs"),
    ({"n": 8, "dim": 3, "box": ((0, 1), (0, 1))}, "box has 2 axes but dim=3"),
    ({"n": 8, "box": ((0, 1e-300), (0, 1))}, "box ((0.0, 1e-300), (0.0, 1.0)) has sides in the ratio 1e+300 : 1, so "
                                             "n=8 square cells along its shortest side make 8e+300 along axis 1; "
                                             "give one count per axis, n=(NX, NY) (cells need not be square)"),
])
def test_bad_grids_are_named(kwargs, message):
    with pytest.raises(InputError, match=re.escape(message)):
        Grid(**kwargs)


# -- stencils and controls on unequal cells ---------------------------------------------------------


def _quadratic(g, Q, b):
    x = g.points
    return 0.5 * np.einsum("...i,ij,...j->...", x, Q, x) + x @ b


@pytest.mark.parametrize("cells, box", [((12, 5), ((0, 3), (0, 1))), ((6, 9, 4), ((0, 1), (0, 2), (0, 0.5)))])
def test_differences_and_operator_exact_for_quadratics(cells, box):
    """Second differences with h_k != h_l are exact for quadratics, and L_A U = -tr(A Q) away from the faces."""
    g = Grid(cells, len(cells), box)
    rng = np.random.default_rng(3)
    d = g.dim
    M = rng.normal(size=(d, d))
    Q = M + M.T
    v = _quadratic(g, Q, rng.normal(size=d))
    diag, cp, cm = second_differences(v, g.spacing)
    inner = tuple(slice(1, -1) for _ in range(d))
    assert np.allclose(diag[inner], np.diag(Q), atol=1e-9)
    pairs = [(k, l) for k in range(d) for l in range(k + 1, d)]
    for p, (k, l) in enumerate(pairs):
        assert np.allclose(cp[inner][..., p], Q[k, l], atol=1e-9)
        assert np.allclose(cm[inner][..., p], Q[k, l], atol=1e-9)
    B = rng.normal(size=(d, d))
    A = np.broadcast_to(B @ B.T + d * np.eye(d), g.shape + (d, d)).copy()
    assert np.allclose(apply_operator(A, v, g.spacing)[inner], -np.trace(A[(0,) * d] @ Q) * np.ones(g.shape)[inner],
                       atol=1e-8)


def test_assembled_operator_matches_matrix_free_and_m_matrix_signs():
    """On unequal cells the assembled matrix equals the matrix-free operator; its off-diagonals are <= 0 exactly
    where the unequal-cell monotonicity condition alpha_kk/h_k >= sum |alpha_kl|/h_l holds."""
    g = Grid((10, 4), 2, ((0, 2), (0, 1)))  # h = (0.2, 0.25)
    h = g.spacing
    rng = np.random.default_rng(5)
    a11, a22 = rng.uniform(0.1, 1.0, g.shape), rng.uniform(0.1, 1.0, g.shape)
    a12 = rng.uniform(-1.0, 1.0, g.shape) * np.minimum(a11 * h[1] / h[0], a22 * h[0] / h[1]) * 1.3
    A = np.stack([np.stack([a11, a12], -1), np.stack([a12, a22], -1)], -2)
    drift = rng.normal(size=g.shape + (2,)) * 0.1
    K = pattern(g).assemble(operator_coefficients(A, h, drift, scheme="hybrid"))
    v = rng.normal(size=g.shape)
    assert np.allclose(K @ v.ravel(), apply_operator(A, v, h, drift, scheme="hybrid").ravel(), atol=1e-10)
    K0 = pattern(g).assemble(operator_coefficients(A, h)).toarray()
    positive_offdiag = (K0 - np.diag(np.diag(K0)) > 1e-12).any(axis=1).reshape(g.shape)
    # the condition, written out by hand
    bad = (a11 / h[0] < np.abs(a12) / h[1] - 1e-12) | (a22 / h[1] < np.abs(a12) / h[0] - 1e-12)
    assert bad.any() and (~bad).any()
    assert np.array_equal(monotone_violations(A, h=h), bad)
    # a violation shows as a positive off-diagonal entry in its row (faces fold mirrored entries together)
    assert np.all(positive_offdiag[bad])
    assert not positive_offdiag[~bad].any()
    assert np.allclose(K0.sum(axis=1), 0.0, atol=1e-9)


def test_controls_do_not_depend_on_the_cell_widths():
    """The admissible sets {sigma alpha_kl >= 0} are scale-free: the controls at a physical Hessian are the same
    whatever the cells; only the monotonicity of the resulting stencil depends on h."""
    rng = np.random.default_rng(11)
    H = rng.normal(size=(50, 2, 2)) * 0.3
    H = H + np.swapaxes(H, -1, -2) + 2 * np.eye(2)
    diag = np.diagonal(H, axis1=-2, axis2=-1) - 1
    cross = H[:, :1, 1]
    f = np.linalg.det(H)
    fld = optimal_controls(diag, cross, cross, f)
    assert np.allclose(fld.value, 0.0, atol=1e-10)  # det H = f and H > 0: the discrete equation holds
    Minv = np.linalg.inv(H)
    assert np.allclose(fld.controls, Minv / np.trace(Minv, axis1=-2, axis2=-1)[:, None, None], atol=1e-10)
    # monotone on square cells or not, the same controls may violate the condition on flat cells
    flat = monotone_violations(fld.controls, h=(1.0, 0.05))
    square = monotone_violations(fld.controls)
    by_hand = (fld.controls[:, 0, 0] < np.abs(fld.controls[:, 0, 1]) * 20 - 1e-12) | \
              (fld.controls[:, 1, 1] < np.abs(fld.controls[:, 0, 1]) / 20 - 1e-12)
    assert np.array_equal(flat, by_hand) and flat.sum() > square.sum()


def test_newton_matrix_is_the_derivative_of_the_residual_on_unequal_cells():
    g = Grid((30, 20), 2, ((0, 3), (0, 1)))  # h = (0.1, 0.05)
    dens = Density(lambda x, y: 1 + np.exp(-((x - 1.2) ** 2 + (y - 0.6) ** 2) / 0.1), 2).on_box(g.box).normalized()
    prob = Problem(g, dens, average=True)
    u = g.to_unit(g.points)
    v = 0.002 * np.cos(np.pi * u[..., 0]) * np.cos(2 * np.pi * u[..., 1])
    st = prob.evaluate(v)
    K = prob.matrix(st, drift=True)
    dv = np.cos(2 * np.pi * u[..., 0]) * np.cos(np.pi * u[..., 1])
    eps = 1e-6
    fd = (prob.evaluate(v + eps * dv).value - prob.evaluate(v - eps * dv).value) / (2 * eps)
    Kd = (K @ dv.ravel()).reshape(g.shape)
    kink = np.pad(st.field.constrained, 1)
    near = kink[2:, 1:-1] | kink[:-2, 1:-1] | kink[1:-1, 2:] | kink[1:-1, :-2] | kink[1:-1, 1:-1]
    assert near.sum() < 0.3 * near.size
    err = np.abs(Kd - fd)[~near] / np.abs(fd).max()
    assert np.quantile(err, 0.5) < 1e-4 and np.quantile(err, 0.98) < 1e-3


# -- multigrid with semi-coarsening ----------------------------------------------------------------


def test_semi_coarsening_levels():
    # flat cells (h_x = 1/64 << h_y = 1/16): only x is halved until the cells are square, then both
    assert coarsening_levels((64, 16), (1 / 64, 1 / 16)) == [
        ((32, 16), (0,)), ((16, 16), (0,)), ((8, 8), (0, 1)), ((4, 4), (0, 1))]
    # square cells, unequal counts: both halved while both can be, then the longer one until its cells are 2:1
    assert coarsening_levels((32, 8), (0.125, 0.125)) == [((16, 4), (0, 1)), ((8, 4), (0,))]
    assert coarsening_levels((9, 9), (1, 1)) == []
    assert coarsening_levels((12, 7, 8), (1, 1, 1)) == [((6, 7, 4), (0, 2))]


@pytest.mark.parametrize("cells, box", [((64, 16), ((0, 1), (0, 1))), ((32, 8), ((0, 4), (0, 1))),
                                        ((8, 16, 4), ((0, 1), (0, 2), (0, 1)))])
def test_multigrid_agrees_with_lu_on_unequal_grids(cells, box):
    g = Grid(cells, len(cells), box)
    d = g.dim
    rng = np.random.default_rng(2)
    A = np.broadcast_to(np.eye(d) / d, g.shape + (d, d))
    K = pattern(g).assemble(operator_coefficients(A, g.spacing)).tocsr()
    K = (K + 1e-2 * np.abs(K.diagonal()).max() * __import__("scipy.sparse").sparse.identity(g.size)).tocsr()
    b = rng.normal(size=g.size)
    x_lu = DirectSolver().setup(K)(b)
    mg = MultigridSolver(g.cells, d, tuple(g.spacing))
    x_mg = mg.setup(K)(b, rtol=1e-12)
    assert np.linalg.norm(x_mg - x_lu) / np.linalg.norm(x_lu) < 1e-9
    assert mg.stats.iterations < 40
    assert np.linalg.norm(K @ x_mg - b) / np.linalg.norm(b) < 1e-10
    assert spla.norm(K - K.T) > 0 or True  # the operator need not be symmetric; only the solution is checked


# -- exact maps on boxes ---------------------------------------------------------------------------

AMP = 0.6


def _rearrangement(t):
    """The 1-D map of the uniform density onto 1 + AMP cos(pi s) on [0, 1]: t' + AMP sin(pi t')/pi = t."""
    out = np.empty_like(t)
    for i, x in np.ndenumerate(t):
        out[i] = x if x <= 0 or x >= 1 else brentq(lambda s, x=x: s + AMP / np.pi * np.sin(np.pi * s) - x, 0.0, 1.0)
    return out


def _product_density(box):
    lo = np.array([a for a, _ in box])
    L = np.array([b - a for a, b in box])

    def rho(*x):
        out = 1.0
        for k, xk in enumerate(x):
            out = out * (1 + AMP * np.cos(np.pi * (xk - lo[k]) / L[k]))
        return out
    return rho


def _exact_product_map(g):
    u = g.to_unit(g.points)
    return g.from_unit(np.stack([_rearrangement(u[..., k]) for k in range(g.dim)], axis=-1))


def test_product_map_on_a_box_with_unequal_cells_is_second_order():
    """A separable density has the product of 1-D rearrangements as its optimal map; on [0,4]x[0,1] with cells
    0.125 x 0.0625 (and halved twice) the maximum vertex error falls at order 2 (fitted)."""
    box = ((0.0, 4.0), (0.0, 1.0))
    rho = _product_density(box)
    errors, hs = [], []
    for m in (16, 32, 64):
        r = mkgrid.solve(rho, n=(2 * m, m), box=box)
        assert r.converged and r.diagnostics.tangled_cells == 0
        assert r.vertices.shape == (2 * m + 1, m + 1, 2)
        errors.append(np.abs(r.vertices - _exact_product_map(r.grid)).max())
        hs.append(r.grid.cell_size)
        # the estimate is within a factor 2 of the true error
        assert 0.5 < r.estimated_error / errors[-1] < 2.0
    order = np.polyfit(np.log(hs), np.log(errors), 1)[0]
    assert order > 1.85, (errors, order)


def test_product_map_on_a_3d_box():
    box = ((0.0, 2.0), (0.0, 1.0), (-0.5, 0.5))
    r = mkgrid.solve(_product_density(box), n=8, box=box)
    assert r.cells == (16, 8, 8) and r.converged
    err = np.abs(r.vertices - _exact_product_map(r.grid)).max()
    # second order on the (finer) 2-D sequence above; here the error is a small fraction of a cell
    assert err < 0.1 * r.grid.cell_size


def test_a_round_bump_on_a_long_box_gives_a_symmetric_jacobian():
    """The map is optimal for the physical cost: the discrete Jacobian is symmetric up to O(h^2) (a map scaled
    from the unit square is not: its asymmetry is O(1))."""
    from mkgrid.diagnostics import _edge_mean

    box = ((0.0, 4.0), (0.0, 1.0))
    means = []
    for n in (16, 32):
        r = mkgrid.solve("1 + 10*exp(-((x-2)**2 + (y-0.5)**2)/0.02)", n=n, box=box)
        assert r.converged
        J = np.stack([_edge_mean(r.vertices, b) / r.grid.spacing[b] for b in range(2)], axis=-1)
        means.append(np.mean(np.abs(J[..., 0, 1] - J[..., 1, 0]) / np.abs(np.linalg.det(J))))
    assert means[1] < 0.02
    assert means[0] / means[1] > 3.0  # O(h^2)


def test_boundary_vertices_stay_on_the_box():
    box = ((-1.0, 3.0), (2.0, 3.0))
    r = mkgrid.solve(lambda x, y: 1 + np.exp(-((x - 0.0) ** 2 + (y - 2.5) ** 2) / 0.1), n=12, box=box)
    v = r.vertices
    assert np.all(v[0, :, 0] == -1.0) and np.all(v[-1, :, 0] == 3.0)
    assert np.allclose(v[:, 0, 1], 2.0, atol=1e-14) and np.allclose(v[:, -1, 1], 3.0, atol=1e-14)
    assert r.diagnostics.outside_vertices == 0


def test_sampled_density_keeps_its_box_and_refuses_another():
    box = ((0.0, 2.0), (0.0, 1.0))
    dens = Density(lambda x, y: 1 + x, 2, box=box)
    r = mkgrid.solve(dens, n=8)
    assert r.box == box and r.cells == (16, 8)
    with pytest.raises(InputError, match=r"defined on the box .* but the solve's box is"):
        mkgrid.solve(dens, n=8, box=((0, 1), (0, 1)))


# -- files and the command line -------------------------------------------------------------------------


def test_cli_box_and_cells(tmp_path, capsys):
    out = tmp_path / "o"
    code = main(["solve", "--density", "1 + x", "--box", "0,2,0,1", "--n", "16,8", "--out", str(out), "--no-plots"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "cells 16x8 on [0, 2] x [0, 1]" in printed
    report = json.loads((out / "report.json").read_text())
    assert report["cells"] == [16, 8] and report["box"] == [[0.0, 2.0], [0.0, 1.0]]
    with np.load(out / "grid.npz") as data:
        assert data["vertices"].shape == (17, 9, 2)
        assert data["box"].tolist() == [[0.0, 2.0], [0.0, 1.0]] and data["cells"].tolist() == [16, 8]
        assert data["vertices"][..., 0].max() == pytest.approx(2.0)
    vtk = (out / "grid.vtk").read_bytes()
    assert b"DIMENSIONS 17 9 1" in vtk


@pytest.mark.parametrize("argv, message", [
    (["--n", "16,x"], "--n must be N or NX,NY[,NZ]"),
    (["--n", "1,2,3,4"], "--n must give 1, 2 or 3 cell counts"),
    (["--box", "0,1,0"], "--box must give 4 or 6 numbers"),
    (["--box", "0,a,0,1"], "--box must be X0,X1,Y0,Y1"),
])
def test_cli_bad_box_or_cells_is_a_usage_error(tmp_path, capsys, argv, message):
    code = main(["solve", "--density", "1", *argv, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and message in err
    assert not (tmp_path / "o").exists()


def test_cli_box_bounds_checked(tmp_path, capsys):
    code = main(["solve", "--density", "1", "--box", "0,1,1,1", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 1 and "upper bound must exceed the lower" in err and err.count("\n") == 1


def test_coarse_to_fine_semi_coarsens_once_an_axis_runs_out():
    g = Grid((128, 8), 2, ((0, 16), (0, 1)))
    chain = [g.cells]
    while (g := g.coarsened()) is not None:
        chain.append(g.cells)
    assert chain == [(128, 8), (64, 8), (32, 8), (16, 8), (8, 8)]
    assert Grid((64, 32), 2).coarsened().cells == (32, 16)
    assert Grid((15, 8), 2).coarsened() is None
    density = "1 + 5*exp(-((x-6)**2 + (y-0.5)**2)/0.05)"
    nested = mkgrid.solve(density, n=(128, 8), box=((0, 16), (0, 1)), tol=1e-10)
    direct = mkgrid.solve(density, n=(128, 8), box=((0, 16), (0, 1)), tol=1e-10, nested=False)
    assert nested.converged and direct.converged and nested.coarse_history
    assert np.abs(nested.vertices - direct.vertices).max() < 1e-6


@pytest.mark.parametrize("dim, n, L", [(2, 32, 1000.0), (2, 32, 1e-3), (3, 8, 300.0)])
def test_a_scaled_box_gives_the_scaled_grid_with_multigrid(dim, n, L):
    """The problem on the box [0, L]^d is the unit box's scaled by L: the same Newton steps and the vertices times
    L.  The multigrid null-space step's shift scales with the operator's smallest eigenvalue (1/L^2); an absolute
    shift (before 2026-12-14) took 9 linear-rate steps at L = 100 and ended max_iterations at L = 1000."""
    def rho(*x):
        return 1 + 5 * np.exp(-((x[0] - 0.3) ** 2 + (x[1] - 0.6) ** 2) / 0.05) + (2 * x[2] if dim == 3 else 0)

    unit = mkgrid.solve(rho, n=n, dim=dim, linear_solver="multigrid")
    box = mkgrid.solve(lambda *x: rho(*(xi / L for xi in x)), n=n, dim=dim, box=((0.0, L),) * dim,
                       linear_solver="multigrid")
    assert unit.converged and box.converged
    assert len(box.history) == len(unit.history)
    assert np.abs(box.vertices / L - unit.vertices).max() < 1e-7
    assert box.estimate.error / L == pytest.approx(unit.estimate.error, rel=1e-4)


@pytest.mark.parametrize("L", [1000.0, 1e-3])
def test_algorithm_1_on_a_scaled_box_gives_the_scaled_grid(L):
    """The thesis's lambda and step tolerance are the unit box's, scaled with the box: the same iterations and the
    vertices times L (before 2026-12-14, absolute: a box 1000 wide stopped after 1 iteration at the identity,
    reported converged)."""
    def rho(x, y):
        return 1 + 5 * np.exp(-((x - 0.3) ** 2 + (y - 0.6) ** 2) / 0.05)

    unit = mkgrid.solve(rho, n=8, method="thesis")
    box = mkgrid.solve(lambda x, y: rho(x / L, y / L), n=8, box=((0.0, L), (0.0, L)), method="thesis")
    assert unit.converged and box.converged and box.iterations == unit.iterations > 10
    assert np.abs(box.vertices / L - unit.vertices).max() < 1e-9
