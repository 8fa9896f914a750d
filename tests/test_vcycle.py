"""The compiled V-cycle (mkgrid._vcycle) against PyAMG's preconditioner, and its use in MultigridSolver."""

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

import mkgrid
import mkgrid.linalg as linalg
from mkgrid.density import Density
from mkgrid.examples import example
from mkgrid.grid import Grid
from mkgrid.linalg import DirectSolver, MultigridSolver
from mkgrid.solvers.problem import Problem
from mkgrid.stencils import operator_coefficients, pattern

pytest.importorskip("numba")
from mkgrid._vcycle import CompiledVCycle, StencilVCycle, gauss_seidel, lu_solve  # noqa: E402


def _isotropic(cells, box):
    """The shifted isotropic operator of tests/test_boxes.py (square or unequal cells)."""
    g = Grid(cells, len(cells), box)
    d = g.dim
    A = np.broadcast_to(np.eye(d) / d, g.shape + (d, d))
    K = pattern(g).assemble(operator_coefficients(A, g.spacing)).tocsr()
    K = (K + 1e-2 * np.abs(K.diagonal()).max() * sp.identity(g.size)).tocsr()
    K.sort_indices()
    return g, K


def _newton(number, n, box=None):
    """A Newton matrix as the multigrid solver gets it (drift, shift 1e-3) at a perturbed identity map."""
    if box is None:
        ex = example(number)
        g = Grid(n, ex.dim)
        dens = ex.density.normalized()
    else:
        g = Grid(n, len(box), box)
        dens = Density(lambda x, y: 1 + np.exp(-((x - 1.2) ** 2 + (y - 0.6) ** 2) / 0.1), 2).on_box(g.box)
        dens = dens.normalized()
    prob = Problem(g, dens, average=True)
    u = g.to_unit(g.points)
    v = 0.002 * np.prod(np.cos(np.pi * (np.arange(g.dim) + 1) * u), axis=-1)
    st = prob.evaluate(v)
    K = prob.matrix(st, drift=True, shift=1e-3).tocsr()
    K.sort_indices()
    return g, K


CASES = {
    "2d-square": lambda: _isotropic((64, 64), ((0, 1), (0, 1))),
    "2d-flat-cells": lambda: _isotropic((64, 16), ((0, 1), (0, 1))),  # semi-coarsening along x first
    "2d-unequal-counts": lambda: _isotropic((32, 8), ((0, 4), (0, 1))),
    "3d-unequal": lambda: _isotropic((8, 16, 4), ((0, 1), (0, 2), (0, 1))),
    "2d-newton": lambda: _newton(1, 32),
    "2d-newton-box": lambda: _newton(None, (30 * 2, 20), ((0, 3), (0, 1))),  # unequal cells, Problem on a box
    "3d-newton": lambda: _newton(4, 8),
}


@pytest.fixture(scope="module", params=list(CASES))
def case(request):
    g, K = CASES[request.param]()
    mg = MultigridSolver(g.cells, g.dim, tuple(float(h) for h in g.spacing))
    ml, geometric = mg._hierarchy(K)
    assert geometric and len(ml.levels) >= 2
    b = np.random.default_rng(7).normal(size=g.size)
    return g, K, mg, ml, b


def _lu_callback(Ac):
    """A coarse solver for PyAMG that solves as the compiled cycle does (the same factors and loops)."""
    Ac = sp.csc_matrix(Ac)
    lu = spla.splu(Ac)
    L, U = lu.L.tocsc(), lu.U.tocsc()
    i64 = lambda a: np.ascontiguousarray(a, dtype=np.int64)  # noqa: E731

    def solve(_, b):
        b = np.ascontiguousarray(b, dtype=float).ravel()
        x = np.empty_like(b)
        lu_solve(i64(L.indptr), i64(L.indices), L.data, i64(U.indptr), i64(U.indices), U.data, i64(lu.perm_r),
                 i64(lu.perm_c), b, x, np.empty_like(b))
        return x

    return solve


def test_vcycle_equals_pyamg_preconditioner(case):
    g, K, mg, ml, b = case
    M_py = ml.aspreconditioner(cycle="V")
    M_nb = CompiledVCycle.from_multilevel(ml)
    assert M_nb.shape == M_py.shape and M_nb.dtype == np.float64 and M_nb.levels == len(ml.levels)
    y_py, y_nb = M_py @ b, M_nb @ b
    assert np.linalg.norm(y_nb - y_py) / np.linalg.norm(y_py) < 1e-12
    # only the coarsest triangular solves sum in another order: with PyAMG solving the coarsest grid as the
    # compiled cycle does, every other step (sweeps, residual, R, P) rounds identically, bit for bit
    ml_same = type(ml)(ml.levels, coarse_solver="splu")
    ml_same.coarse_solver = _lu_callback(ml.levels[-1].A)
    assert np.array_equal(ml_same.aspreconditioner(cycle="V") @ b, y_nb)
    # reentrant: a second application (new work vectors) gives the same vector, and b is left alone
    b0 = b.copy()
    assert np.array_equal(M_nb.matvec(b), y_nb) and np.array_equal(b, b0)


def test_lu_solve_solves_the_coarsest_system(case):
    *_, ml, _ = case
    Ac = ml.levels[-1].A
    b = np.arange(Ac.shape[0], dtype=float) - 3.0
    x = _lu_callback(Ac)(Ac, b)
    # backward stable (the shifted Newton matrices are nearly singular: a small residual relative to |A| |x|)
    assert np.linalg.norm(Ac @ x - b) <= 1e-14 * spla.norm(Ac) * np.linalg.norm(x)
    x_superlu = spla.splu(sp.csc_matrix(Ac)).solve(b)
    assert np.linalg.norm(x - x_superlu) <= 1e-12 * np.linalg.norm(x_superlu)


def test_a_single_level_is_the_lu_solve():
    _, K = _isotropic((4, 4), ((0, 1), (0, 1)))
    b = np.linspace(-1.0, 2.0, K.shape[0])
    x = CompiledVCycle([], K) @ b
    assert np.linalg.norm(x - spla.splu(sp.csc_matrix(K)).solve(b)) < 1e-14 * np.linalg.norm(x)


def test_gauss_seidel_sweeps_match_pyamg():
    from pyamg.relaxation.relaxation import gauss_seidel as pyamg_gs

    _, K = _newton(1, 16)
    rng = np.random.default_rng(1)
    b, x0 = rng.normal(size=K.shape[0]), rng.normal(size=K.shape[0])
    ip, ind = K.indptr.astype(np.int64), K.indices.astype(np.int64)
    for sweep, args in (("forward", (0, K.shape[0], 1)), ("backward", (K.shape[0] - 1, -1, -1))):
        x_py, x_nb = x0.copy(), x0.copy()
        pyamg_gs(K, x_py, b, sweep=sweep)
        gauss_seidel(ip, ind, K.data, x_nb, b, *args)
        assert np.array_equal(x_py, x_nb)


def _solve(mg, K, b, compiled, monkeypatch):
    with monkeypatch.context() as m:
        m.setattr(linalg, "_compiled_vcycle_available", lambda: compiled)
        x = mg.setup(K)(b, rtol=1e-12)
    assert isinstance(mg._preconditioner, (CompiledVCycle, StencilVCycle)) == compiled
    return x


@pytest.mark.parametrize("smoother", ["lexicographic", "csr"])
def test_multigrid_solution_and_iterations(case, monkeypatch, smoother):
    """The compiled paths with PyAMG's (lexicographic) cycle against PyAMG's: the same solution and iterations.

    ``"lexicographic"``: the stencil hierarchy and the compiled BiCGSTAB; ``"csr"``: :class:`CompiledVCycle` and
    SciPy's BiCGSTAB (the path of matrices that are no grid stencils).
    """
    g, K, _, _, b = case
    spacing = tuple(float(h) for h in g.spacing)
    x_lu = DirectSolver().setup(K)(b)
    runs = {}
    for compiled in (True, False):
        mg = MultigridSolver(g.cells, g.dim, spacing, smoother="lexicographic")
        if smoother == "csr":
            monkeypatch.setattr(linalg.MultigridSolver, "_rebuild", _without_stencil)
        x = _solve(mg, K, b, compiled, monkeypatch)
        monkeypatch.undo()
        if compiled:
            assert isinstance(mg._preconditioner, CompiledVCycle if smoother == "csr" else StencilVCycle)
        assert np.linalg.norm(x - x_lu) / np.linalg.norm(x_lu) < 1e-9
        runs[compiled] = (x, mg.stats.iterations)
    assert runs[True][1] == runs[False][1]  # the same BiCGSTAB iteration count with either preconditioner
    # the two solutions agree as each agrees with LU: the preconditioners differ by rounding (~1e-16) on the
    # coarsest grid, which BiCGSTAB on the nearly singular Newton matrices (shift 1e-3) amplifies to ~1e-12
    assert np.linalg.norm(runs[True][0] - runs[False][0]) / np.linalg.norm(x_lu) < 1e-9


_rebuild = MultigridSolver._rebuild


def _without_stencil(self, A):
    """``MultigridSolver._rebuild`` as for a matrix that is no grid stencil."""
    import mkgrid._vcycle as V

    real = V.StencilHierarchy

    def refuse(*args, **kwargs):
        raise ValueError("no stencil (test)")

    V.StencilHierarchy = refuse
    try:
        _rebuild(self, A)
    finally:
        V.StencilHierarchy = real


def test_bicgstab_is_bitwise_the_same_with_the_same_coarse_solve(case):
    """With PyAMG solving the coarsest grid as the compiled cycle does, the whole Krylov solve is identical."""
    _, K, _, ml, b = case
    ml_same = type(ml)(ml.levels, coarse_solver="splu")
    ml_same.coarse_solver = _lu_callback(ml.levels[-1].A)
    out = []
    for M in (CompiledVCycle.from_multilevel(ml), ml_same.aspreconditioner(cycle="V")):
        out.append(spla.bicgstab(K, b, rtol=1e-12, atol=0.0, maxiter=200, M=M))
    assert out[0][1] == out[1][1] == 0 and np.array_equal(out[0][0], out[1][0])


def test_classical_amg_fallback_stays_with_pyamg():
    g, K = _isotropic((9, 9), ((0, 1), (0, 1)))  # odd counts: no geometric level, PyAMG's classical AMG
    mg = MultigridSolver(g.cells, g.dim)
    b = np.ones(g.size)
    x = mg.setup(K)(b, rtol=1e-12)
    assert not isinstance(mg._preconditioner, CompiledVCycle)
    assert np.linalg.norm(K @ x - b) < 1e-10 * np.linalg.norm(b)


def test_default_uses_the_compiled_cycle():
    g, K = _isotropic((16, 16), ((0, 1), (0, 1)))
    mg = MultigridSolver(g.cells, g.dim)
    mg.setup(K)
    assert isinstance(mg._preconditioner, StencilVCycle) == linalg._compiled_vcycle_available()
    assert mg._preconditioner.hierarchy.smoother == "multicolour"


@pytest.mark.parametrize("smoother, tol", [("lexicographic", 1e-12), ("multicolour", 1e-6)])
def test_solve_gives_the_same_vertices_with_either_preconditioner(monkeypatch, smoother, tol):
    """Whole solves: the compiled path with PyAMG's cycle gives PyAMG's vertices to rounding; the multicolour
    cycle (other inexact Newton steps) the same vertices to the solve's accuracy.

    For the comparison to rounding every Newton step builds its own V-cycle (``reuse=False``): a reused
    hierarchy is updated in place on the compiled path (its finest level replaced, issue 12) but kept whole on
    the CSR path, so with reuse the two precondition with different operators (measured 2.9e-9 apart)."""
    used = []

    def spy(self, A):
        _rebuild(self, A)
        used.append(isinstance(self._preconditioner, StencilVCycle))

    monkeypatch.setattr(MultigridSolver, "_rebuild", spy)
    post_init = MultigridSolver.__post_init__

    def choose(self):
        post_init(self)
        self.smoother = smoother
        self.reuse = smoother != "lexicographic"

    monkeypatch.setattr(MultigridSolver, "__post_init__", choose)
    # multigrid named: under "auto" grids up to 33^2 vertices are solved by the band LU
    compiled = mkgrid.solve(1, n=32, linear_solver="multigrid")
    assert used and all(used)
    used.clear()
    with monkeypatch.context() as m:
        m.setattr(linalg, "_compiled_vcycle_available", lambda: False)
        plain = mkgrid.solve(1, n=32, linear_solver="multigrid")
    assert used and not any(used)
    assert compiled.report()["linear_solver"] == "multigrid"
    assert np.max(np.abs(compiled.vertices - plain.vertices)) < tol
