"""The compiled band LU of the small direct levels against dense and SuperLU solves of the same matrices."""

import warnings

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

import mkgrid
from mkgrid.grid import Grid
from mkgrid.linalg import DirectSolver
from mkgrid.solvers.newton import _Carry, _null_space_step
from mkgrid.solvers.options import NewtonOptions
from mkgrid.solvers.problem import Problem

pytest.importorskip("numba")
from mkgrid import _bandlu  # noqa: E402


def _pinned_newton_matrix(cells, box=None, density="1 + 4*exp(-((x-0.6)**2 + (y-0.4)**2)/0.05)"):
    """The pinned exact Newton matrix at a perturbed solution of a small grid, and its Problem and State."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = mkgrid.solve(density, n=cells, box=box, linear_solver="multigrid" if min(cells) >= 8 else "auto",
                         maxiter=3)
    g = r.grid
    prob = Problem(g, r.density, average=True)
    x = (g.points - g.lower) / (g.upper - g.lower)
    v = r.potential - g.quadratic() + 1e-3 * np.cos(np.pi * x[..., 0]) * np.cos(2 * np.pi * x[..., -1])
    st = prob.evaluate(v)
    K, _ = prob.newton_matrices(st, pin=True)
    return K, prob, st


def _dense_band(A, order=None):
    """Half-bandwidths counted from the dense matrix (renumbered by ``order``: order[old] = new)."""
    D = A.toarray()
    if order is not None:
        inverse = np.argsort(order)
        D = D[np.ix_(inverse, inverse)]
    i, j = np.nonzero(D)
    return int(np.max(i - j, initial=0)), int(np.max(j - i, initial=0))


# (a grid has at least 2 cells along every axis: 1-cell axes cannot occur)
CELLS = [(16, 16), (32, 32), (8, 24), (24, 8), (12, 10), (2, 9), (9, 2), (2, 2), (3, 5)]


@pytest.mark.parametrize("cells", CELLS)
def test_band_lu_solves_the_pinned_newton_matrices(cells):
    """Square, unequal and 2-cell axes: the solution of both right-hand sides of a Newton step agrees
    with a dense LU solve to rounding (relative 1e-11), in either numbering, and the bandwidths are the
    stencil's: N_last + 2 in the ij order, N_first + 2 with the first axis fastest."""
    box = ((0.0, 2.0), (0.0, 1.0)) if cells == (12, 10) else None  # unequal cells too
    K, prob, st = _pinned_newton_matrix(cells, box)
    n0, n1 = (c + 1 for c in prob.grid.cells)
    rng = np.random.default_rng(sum(cells))
    B = np.stack([rng.standard_normal(K.shape[0]), np.ones(K.shape[0])], axis=1)
    X_ref = np.linalg.solve(K.toarray(), B)
    for order in (None, _bandlu.transposed_order((n0, n1))):
        kl, ku = _bandlu.bandwidths(K, order)
        assert (kl, ku) == _dense_band(K, order)
        stride = n1 if order is None else n0
        assert max(kl, ku) <= stride + 1  # neighbours one row (of the numbering) away, one column either side
        lu = _bandlu.factor(K, order)
        assert lu is not None
        X = lu.solve(B)
        assert np.max(np.abs(X - X_ref)) <= 1e-11 * np.max(np.abs(X_ref))
        x1 = lu.solve(B[:, 0].copy())  # one right-hand side, shaped (n,)
        assert x1.shape == (K.shape[0],)
        np.testing.assert_allclose(x1, X[:, 0], rtol=0, atol=1e-13 * np.max(np.abs(X)))


def test_direct_solver_uses_the_band_and_the_shorter_numbering():
    """A 4:1 grid with the long last axis: the solver numbers the first axis fastest (half the bandwidth) and
    solves as SuperLU does; a step of the Newton iteration equals SuperLU's to rounding."""
    K, prob, st = _pinned_newton_matrix((8, 32))
    solver = DirectSolver(shape=prob.grid.shape)
    b = np.random.default_rng(1).standard_normal(K.shape[0])
    x = solver.setup(K)(b)
    x_ref = spla.splu(sp.csc_matrix(K)).solve(b)
    assert np.max(np.abs(x - x_ref)) <= 1e-11 * np.max(np.abs(x_ref))
    order, (kl, ku) = solver._band_plan(K)
    assert order is not None and max(kl, ku) <= 9 + 1 < 33
    assert solver.band_fallbacks == 0
    superlu = DirectSolver(band=False)
    rhs = -(st.value - st.value.mean()).ravel()
    dv, dk, _ = _null_space_step(prob, st, NewtonOptions(), solver, rhs, 1e-12, _Carry())
    dv_ref, dk_ref, _ = _null_space_step(prob, st, NewtonOptions(), superlu, rhs, 1e-12, _Carry())
    assert np.max(np.abs(dv - dv_ref)) <= 1e-10 * np.max(np.abs(dv_ref))
    assert dk == pytest.approx(dk_ref, rel=1e-9, abs=1e-12)


def test_a_tiny_pivot_is_refused_and_superlu_takes_over():
    """Elimination without pivoting meets a zero pivot in [[0, 1], [1, 0]]-like blocks: the band LU refuses,
    the solver counts a fallback and SuperLU (partial pivoting) gives the exact solution."""
    A = sp.csr_matrix(np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 2.0], [0.0, 2.0, 5.0]]))
    assert _bandlu.factor(A) is None
    # a pivot far below its row's scale (1e-12 of it) is refused too, growth of the factors likewise
    A2 = sp.csr_matrix(np.array([[1e-12, 1.0], [1.0, 1.0]]))
    assert _bandlu.factor(A2) is None
    solver = DirectSolver()
    b = np.array([1.0, 2.0, 3.0])
    x = solver.setup(A)(b)
    assert solver.band_fallbacks == 1
    # exact solution: x1 = 1 (row 0); x0 + 2 x2 = 2 and 2 + 5 x2 = 3 give x2 = 0.2, x0 = 1.6
    np.testing.assert_allclose(x, [1.6, 1.0, 0.2], rtol=1e-14)


def test_band_limit_hands_large_matrices_to_superlu(monkeypatch):
    from mkgrid import linalg

    K, prob, _ = _pinned_newton_matrix((16, 16))
    monkeypatch.setattr(linalg, "BAND_MAX_WORK", 1e3)
    solver = DirectSolver(shape=prob.grid.shape)
    assert solver._band_plan(K) is None
    b = np.ones(K.shape[0])
    solve = solver.setup(K)
    assert not hasattr(solve, "reuse_iterations")  # SuperLU's factors: the default reuse limit
    np.testing.assert_allclose(K @ solve(b), b, rtol=0, atol=1e-10)


def test_reuse_limit_follows_the_band_work():
    """A 17^2 band factorisation is not worth a Richardson iteration, a 33^2 one three (BAND_REUSE_WORK)."""
    small, _, _ = _pinned_newton_matrix((16, 16))
    large, _, _ = _pinned_newton_matrix((32, 32))
    assert DirectSolver().setup(small).reuse_iterations == 0
    # 1089 * 35 * 35 / 4e5 = 3.3
    assert DirectSolver().setup(large).reuse_iterations == 3


def test_small_solves_use_lu_on_their_levels():
    """Under "auto", 2-D levels up to 33^2 vertices are direct; the grids equal those of multigrid levels to the
    tolerance (3 significant digits of the estimate)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        direct = mkgrid.solve(1, n=32)
        ref = mkgrid.solve(1, n=32, tol=1e-10, linear_solver="multigrid")
    assert direct.linear_solver == "direct"
    assert direct.converged
    assert np.abs(direct.vertices - ref.vertices).max() < 1e-3 * direct.estimate.error
    assert Grid(32, 2).size == 33**2
