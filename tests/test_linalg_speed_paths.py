"""The compiled fast paths of the multigrid solver against the straightforward ones.

:class:`mkgrid._vcycle.StencilHierarchy` (compiled Galerkin products, matrix-free transfers, the multicolour and
lexicographic cycles, the compiled BiCGSTAB) against SciPy's sparse products, SciPy's ``bicgstab``, PyAMG's cycle and
plain NumPy references, on the matrices of tests/test_vcycle.py (square and semi-coarsened grids, 2-D and 3-D,
Newton matrices with drift, which are not symmetric).
"""

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from mkgrid.linalg import DirectSolver, MultigridSolver, _restriction, coarsening_levels, prolongation

pytest.importorskip("numba")
import mkgrid._vcycle as V  # noqa: E402
from test_vcycle import CASES, _lu_callback  # noqa: E402


def _sequence(g):
    return coarsening_levels(g.cells, g.spacing)


@pytest.fixture(scope="module", params=list(CASES))
def case(request):
    g, K = CASES[request.param]()
    b = np.random.default_rng(3).normal(size=g.size)
    return g, K, V.StencilHierarchy(K, g.cells, _sequence(g)), b


def _with_indices(K, dtype):
    """``K`` with index arrays of ``dtype`` (the assembly gives int32 where it fits)."""
    return sp.csr_matrix((K.data, K.indices.astype(dtype), K.indptr.astype(dtype)), shape=K.shape)


# -- set-up: the stencil format and the Galerkin products -----------------------------------------------------------

def test_the_finest_level_is_the_matrix(case):
    g, K, H, _ = case
    K0 = K.copy()
    K0.eliminate_zeros()
    C = H.csr(0)
    assert np.array_equal(C.indptr, K0.indptr) and np.array_equal(C.indices, K0.indices)
    assert np.array_equal(C.data, K0.data)


def test_galerkin_products_equal_scipys(case):
    """Each coarse level is SciPy's ``P.T @ A @ P`` of the level above: the same CSR structure, values to rounding."""
    g, K, H, _ = case
    for k, (coarse, axes) in enumerate(_sequence(g)):
        A = H.csr(k)
        ref = (prolongation(coarse, axes=axes).T @ A @ prolongation(coarse, axes=axes)).tocsr()
        ref.sort_indices()
        C = H.csr(k + 1)
        assert np.array_equal(C.indptr, ref.indptr) and np.array_equal(C.indices, ref.indices)
        assert np.max(np.abs(C.data - ref.data)) <= 1e-14 * np.max(np.abs(ref.data))


def test_int32_and_int64_indices_give_the_same_hierarchy(case):
    g, K, H, b = case
    for dtype in (np.int32, np.int64):
        K2 = _with_indices(K, dtype)
        H2 = V.StencilHierarchy(K2, g.cells, _sequence(g))
        for k in range(H.levels):
            assert np.array_equal(H2.stencil(k)[0], H.stencil(k)[0])
        assert np.array_equal(H2.bicgstab(K2, b, rtol=1e-8)[0], H.bicgstab(K, b, rtol=1e-8)[0])


def test_matrices_that_are_no_grid_stencils_are_refused():
    g, K = CASES["2d-newton"]()
    n1 = g.shape[1]
    far = K.tolil()
    far[0, 2] = -1.0  # two vertices apart
    wrap = K.tolil()
    wrap[n1 - 1, n1] = -1.0  # the end of one grid line and the start of the next: an offset of one, no neighbours
    for M in (far.tocsr(), wrap.tocsr()):
        with pytest.raises(ValueError, match="no grid neighbours"):
            V.StencilHierarchy(M, g.cells, _sequence(g))
    # ... and the solver takes the compiled CSR cycle instead, with the same solution as LU
    M = wrap.tocsr() + 0.5 * sp.identity(g.size, format="csr")
    mg = MultigridSolver(g.cells, g.dim)
    b = np.ones(g.size)
    x = mg.setup(M)(b, rtol=1e-11)
    assert mg._stencil is None and isinstance(mg._preconditioner, V.CompiledVCycle)
    assert np.linalg.norm(x - DirectSolver().setup(M)(b)) <= 1e-8 * np.linalg.norm(x)


# -- the cycle's kernels ---------------------------------------------------------------------------------------------

def test_transfers_equal_the_csr_products_bit_for_bit(case):
    g, K, H, b = case
    T = H._table
    for k, (coarse, axes) in enumerate(_sequence(g)):
        f, c = T[k, V._LS0:V._LS2 + 1], T[k + 1, V._LS0:V._LS2 + 1]
        h = T[k, V._LH0:V._LH2 + 1]
        nf, nc, pc = H._sizes[k], H._sizes[k + 1], int(T[k + 1, V._LPAD])
        rng = np.random.default_rng(k)
        r, e = rng.normal(size=nf), rng.normal(size=nc)
        for par in (False, True):
            bc = np.empty(nc)
            (V.restrict_par if par else V.restrict_seq)(r, *f, *h, bc, *c)
            assert np.array_equal(bc, _restriction(coarse, axes) @ r)
            x0 = rng.normal(size=nf)
            pf = int(T[k, V._LPAD])
            x, ep = np.zeros(nf + 2 * pf), np.zeros(nc + 2 * pc)
            x[pf:pf + nf], ep[pc:pc + nc] = x0, e
            (V.prolong_add_par if par else V.prolong_add_seq)(ep, pc, c[1], c[2], *h, x, pf, *f)
            expected = x0.copy()
            expected += prolongation(coarse, axes=axes) @ e
            assert np.array_equal(x[pf:pf + nf], expected)


def _colour_sweep(A, x, b, shape, backward):
    """Reference multicolour Gauss-Seidel: whole colour classes at once (independent rows), NumPy products."""
    coords = np.indices(shape).reshape(len(shape), -1)
    colour = np.zeros(A.shape[0], dtype=int)
    for a in range(len(shape)):
        colour = 2 * colour + coords[a] % 2
    d = A.diagonal()
    for c in (range(2 ** len(shape) - 1, -1, -1) if backward else range(2 ** len(shape))):
        rows = np.flatnonzero((colour == c) & (d != 0))
        x[rows] += (b[rows] - (A @ x)[rows]) / d[rows]
    return x


@pytest.mark.parametrize("level", [0, 1])
def test_multicolour_sweeps_are_colour_by_colour_gauss_seidel(case, level):
    g, K, H, _ = case
    if level >= H.levels - 1:
        pytest.skip("a single smoothed level")
    vals, codes, shape = H.stencil(level)
    A = H.csr(level)
    T = H._table
    n, m, c, pad, var = H._sizes[level], vals.shape[1], int(T[level, V._LC]), int(T[level, V._LPAD]), \
        int(T[level, V._LVAR])
    rng = np.random.default_rng(5)
    b, x0 = rng.normal(size=n), rng.normal(size=n)
    for a in (0, 1):
        ref = _colour_sweep(A, x0.copy(), b, tuple(s for s in shape if s > 1) if shape[0] == 1 else shape, a == 1)
        for sweep in (V.mc_sweep_seq, V.mc_sweep_par):
            x = np.zeros(n + 2 * pad)
            x[pad:pad + n] = x0
            sweep(vals.reshape(-1), H._offs[level], m, c, var, x, b, pad, *shape, a)
            assert np.max(np.abs(x[pad:pad + n] - ref)) <= 1e-13 * np.max(np.abs(ref))


def test_fused_level_steps_equal_the_separate_kernels(case):
    """The multicolour cycle's fused steps (relax + residual + restriction; prolongation + relax) are the separate
    kernels' operations, bit for bit."""
    g, K, H, b = case
    T = H._table
    for k in range(H.levels - 1):
        vals, _, shape = H.stencil(k)
        A, off, m = vals.reshape(-1), H._offs[k], vals.shape[1]
        c, var, pad, n = int(T[k, V._LC]), int(T[k, V._LVAR]), int(T[k, V._LPAD]), H._sizes[k]
        f, h, cs = tuple(shape), tuple(T[k, V._LH0:V._LH2 + 1]), tuple(T[k + 1, V._LS0:V._LS2 + 1])
        nc, pc = H._sizes[k + 1], int(T[k + 1, V._LPAD])
        rng = np.random.default_rng(k)
        bk, e0, x0 = rng.normal(size=n), rng.normal(size=nc), rng.normal(size=n)
        # down, separately
        x1, r1, bc1 = np.zeros(n + 2 * pad), np.empty(n), np.empty(nc)
        V.mc_sweep_seq(A, off, m, c, var, x1, bk, pad, *f, 0)
        V.stencil_residual_rows(A, off, m, var, f[1], f[2], x1, bk, r1, pad, 0, n)
        V.restrict_seq(r1, *f, *h, bc1, *cs)
        # up, separately
        e = np.zeros(nc + 2 * pc)
        e[pc:pc + nc] = e0
        y1 = np.zeros(n + 2 * pad)
        y1[pad:pad + n] = x0
        V.prolong_add_seq(e, pc, cs[1], cs[2], *h, y1, pad, *f)
        V.mc_sweep_seq(A, off, m, c, var, y1, bk, pad, *f, 1)
        for down, up in ((V.mc_down_seq, V.mc_up_seq), (V.mc_down_par, V.mc_up_par)):
            x2, r2, bc2 = np.zeros(n + 2 * pad), np.empty(n), np.empty(nc)
            down(A, off, m, c, var, x2, bk, r2, pad, *f, *h, bc2, *cs)
            assert np.array_equal(x1, x2) and np.array_equal(r1, r2) and np.array_equal(bc1, bc2)
            y2 = np.zeros(n + 2 * pad)
            y2[pad:pad + n] = x0
            up(A, off, m, c, var, y2, bk, pad, *f, *h, e, pc, cs[1], cs[2])
            assert np.array_equal(y1, y2)


def test_lexicographic_cycle_is_pyamgs_bit_for_bit(case):
    """With the same matrices and PyAMG solving the coarsest grid as the compiled cycles do, every step rounds alike."""
    from pyamg.multilevel import MultilevelSolver
    from pyamg.relaxation.smoothing import change_smoothers

    g, K, _, b = case
    H = V.StencilHierarchy(K, g.cells, _sequence(g), smoother="lexicographic")
    levels = []
    for k, (coarse, axes) in enumerate(_sequence(g)):
        lvl = MultilevelSolver.Level()
        lvl.A, lvl.P, lvl.R = (K if k == 0 else H.csr(k)), prolongation(coarse, axes=axes), _restriction(coarse, axes)
        levels.append(lvl)
    last = MultilevelSolver.Level()
    last.A = H.csr(H.levels - 1)
    ml = MultilevelSolver(levels + [last], coarse_solver="splu")
    change_smoothers(ml, ("gauss_seidel", {"sweep": "forward"}), ("gauss_seidel", {"sweep": "backward"}))
    ml.coarse_solver = _lu_callback(last.A)
    y = H.vcycle(b)[H.pad:H.pad + b.size]
    assert np.array_equal(ml.aspreconditioner(cycle="V") @ b, y)
    assert np.array_equal(V.CompiledVCycle.from_multilevel(ml) @ b, y)


def test_the_cycle_does_not_depend_on_threads(case):
    g, K, H, b = case
    seq = V.StencilHierarchy(K, g.cells, _sequence(g), parallel=False)
    par = V.StencilHierarchy(K, g.cells, _sequence(g), parallel=True)
    assert np.array_equal(seq.vcycle(b), par.vcycle(b))
    assert np.array_equal(seq.bicgstab(K, b, rtol=1e-9)[0], par.bicgstab(K, b, rtol=1e-9)[0])
    # reentrant: a second application gives the same vector and leaves b alone
    b0 = b.copy()
    assert np.array_equal(par.preconditioner() @ b, par.preconditioner() @ b) and np.array_equal(b, b0)


# -- BiCGSTAB --------------------------------------------------------------------------------------------------------

def _scipy(K, b, M, **kw):
    count = [0]

    def cb(_):
        count[0] += 1

    x, info = spla.bicgstab(K, b, atol=0.0, M=M, callback=cb, **kw)
    return x, count[0], info


@pytest.mark.parametrize("smoother", ["multicolour", "lexicographic"])
def test_bicgstab_follows_scipys(case, smoother):
    """The same iterations as SciPy's ``bicgstab`` with the same preconditioner: counts, exits, iterates to rounding."""
    g, K, _, b = case
    H = V.StencilHierarchy(K, g.cells, _sequence(g), smoother=smoother)
    M = H.preconditioner()
    x0 = np.random.default_rng(9).normal(size=b.size) * 1e-3
    for kw in ({"rtol": 1e-10, "maxiter": 200}, {"rtol": 1e-10, "maxiter": 200, "x0": x0},
               {"rtol": 1e-14, "maxiter": 2}):
        x_ref, count_ref, info_ref = _scipy(K, b, M, **kw)
        x, count, relres, info = H.bicgstab(K, b, kw.get("x0"), kw["rtol"], kw["maxiter"])
        assert (count, info) == (count_ref, info_ref)
        assert relres == pytest.approx(np.linalg.norm(b - K @ x) / np.linalg.norm(b), rel=1e-6)
        if info == 0:  # both converged: their difference is within the tolerance (the matrices are nearly singular)
            assert relres <= 10 * kw["rtol"]
            assert np.linalg.norm(K @ (x - x_ref)) <= 20 * kw["rtol"] * np.linalg.norm(b)
        else:  # two iterations: the same iterate but for rounding
            assert np.linalg.norm(x - x_ref) <= 1e-10 * np.linalg.norm(x_ref)


def test_bicgstab_exits_as_scipys():
    g, K = CASES["2d-newton"]()
    H = V.StencilHierarchy(K, g.cells, _sequence(g))
    M = H.preconditioner()
    # b = 0: x = 0 at once
    x, count, relres, info = H.bicgstab(K, np.zeros(g.size), np.ones(g.size))
    assert (count, info, relres) == (0, 0, 0.0) and not x.any()
    # a right-hand side so small that <r~, r> is below SciPy's breakdown tolerance eps^2: rho breakdown, -10
    tiny = np.full(g.size, 1e-20)
    _, count_ref, info_ref = _scipy(K, tiny, M, rtol=1e-8)
    assert info_ref == -10 and H.bicgstab(K, tiny, rtol=1e-8)[1:4:2] == (count_ref, -10)
    # an exact preconditioner (one level, the LU solve): done after half an iteration, no completed iteration
    exact = V.StencilHierarchy(K, g.cells, [])
    x_ref, count_ref, info_ref = _scipy(K, np.ones(g.size), exact.preconditioner(), rtol=1e-8)
    x, count, _, info = exact.bicgstab(K, np.ones(g.size), rtol=1e-8)
    assert (count, info) == (count_ref, info_ref) == (0, 0)
    assert np.linalg.norm(x - x_ref) <= 1e-12 * np.linalg.norm(x_ref)


def test_bicgstab_takes_another_matrix_than_the_hierarchys():
    """Reuse: the Krylov iteration applies the matrix it is given, with a V-cycle built for an earlier one."""
    g, K = CASES["2d-newton"]()
    H = V.StencilHierarchy(K, g.cells, _sequence(g))
    K2 = (K + 0.05 * sp.diags(np.linspace(0, 1, g.size))).tocsr()
    b = np.ones(g.size)
    x, _, relres, info = H.bicgstab(K2, b, rtol=1e-10)
    assert info == 0 and np.linalg.norm(K2 @ x - b) <= 2e-10 * np.linalg.norm(b)


# -- MultigridSolver -------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("smoother", ["multicolour", "lexicographic", "pyamg"])
def test_multigrid_solver_paths_agree_with_lu(case, smoother):
    g, K, _, b = case
    mg = MultigridSolver(g.cells, g.dim, tuple(float(h) for h in g.spacing), smoother=smoother)
    x = mg.setup(K)(b, rtol=1e-12)
    assert (mg._stencil is not None) == (smoother != "pyamg")
    x_lu = DirectSolver().setup(K)(b)
    assert np.linalg.norm(x - x_lu) <= 1e-9 * np.linalg.norm(x_lu)


def test_a_failed_solve_is_an_error():
    g, K = CASES["2d-newton"]()
    b = np.ones(g.size)
    b[7] = np.nan
    with pytest.raises(Exception, match="BiCGSTAB failed"):
        MultigridSolver(g.cells, g.dim).setup(K)(b)


def test_unknown_smoother_is_refused():
    with pytest.raises(ValueError, match="smoother"):
        MultigridSolver(16, 2, smoother="jacobi")


def test_the_krylov_products_agree_in_either_format(case):
    """The stencil-format product sums as SciPy's CSR product (the zeros of absent neighbours add nothing): the
    whole solve is the same bit for bit with either, and a matrix that is no stencil runs as CSR."""
    g, K, H, b = case
    op = H.operator(K)
    assert op[0] == 1 and np.shares_memory(op[4], H._vals)  # the finest level itself, no copy
    csr = (0,) + op[1:]
    assert np.array_equal(H.bicgstab(op, b, rtol=1e-9)[0], H.bicgstab(csr, b, rtol=1e-9)[0])
    K2 = (K + 0.01 * sp.identity(g.size, format="csr")).tocsr()  # another matrix: converted, not the finest level
    op2 = H.operator(K2)
    assert op2[0] == 1 and not np.shares_memory(op2[4], H._vals)
    assert np.array_equal(H.bicgstab(op2, b, rtol=1e-9)[0], H.bicgstab((0,) + op2[1:], b, rtol=1e-9)[0])
    far = K.tolil()
    far[0, g.size - 1] = -1e-3
    assert H.operator(far.tocsr())[0] == 0


def test_recycled_memory_is_never_shared_with_what_is_still_in_use():
    g, K = CASES["2d-newton"]()
    seq = _sequence(g)
    b = np.ones(g.size)
    K2 = (K + 0.01 * sp.identity(g.size, format="csr")).tocsr()
    H1 = V.StencilHierarchy(K, g.cells, seq)
    op = H1.operator(K)  # a view of H1's finest level: H1's memory stays H1's
    H2 = V.StencilHierarchy(K2, g.cells, seq, recycle=H1)
    assert H1._vals is not None and not np.shares_memory(H2._vals, H1._vals)
    x_ref = V.StencilHierarchy(K, g.cells, seq).bicgstab(K, b, rtol=1e-10)[0]
    assert np.array_equal(H1.bicgstab(op, b, rtol=1e-10)[0], x_ref)
    del op
    H3 = V.StencilHierarchy(K, g.cells, seq, recycle=H1)  # now nothing else uses H1's memory: taken over
    assert H1._vals is None and np.array_equal(H3.bicgstab(K, b, rtol=1e-10)[0], x_ref)
    # operator buffers: reused once the operator that had one is gone, never while it lives
    op_a = H3.operator(K2)
    op_b = H3.operator(K2)
    assert not np.shares_memory(op_a[4], op_b[4])
    ident = id(op_a[4])  # (the pool keeps that array alive: the same id is the same buffer)
    del op_a
    op_c = H3.operator(K2)
    assert id(op_c[4]) == ident and not np.shares_memory(op_c[4], op_b[4])
    assert np.array_equal(H3.bicgstab(op_c, b, rtol=1e-10)[0], H3.bicgstab(op_b, b, rtol=1e-10)[0])


def test_multigrid_solver_reuse_and_rebuild_give_lus_solutions():
    """Reuse (the V-cycle of an earlier matrix, a converted Krylov matrix) and rebuilds (recycled memory) change
    the cost, never the answer."""
    g, K = CASES["2d-newton"]()
    rng = np.random.default_rng(0)
    mg = MultigridSolver(g.cells, g.dim)
    mats = [(K + s * sp.diags(rng.uniform(0, 1, g.size))).tocsr() for s in (0.0, 0.02, 0.04)]
    for M in mats + mats[::-1]:
        b = rng.normal(size=g.size)
        x = mg.setup(M)(b, rtol=1e-11)
        assert np.linalg.norm(x - DirectSolver().setup(M)(b)) <= 1e-8 * np.linalg.norm(x)
    mg._last_iterations = 10 ** 6  # stale: the next set-up rebuilds, recycling the hierarchy's memory
    x = mg.setup(mats[1])(np.ones(g.size), rtol=1e-11)
    assert mg.stats.setups == 2
    assert np.linalg.norm(x - DirectSolver().setup(mats[1])(np.ones(g.size))) <= 1e-8 * np.linalg.norm(x)
