"""Every fast path against the straightforward reference it replaces."""

import importlib.util

import numpy as np
import pytest
import scipy.sparse.linalg as spla

import mkgrid
from mkgrid.controls import hjb_objective, optimal_controls
from mkgrid.grid import Grid
from mkgrid.linalg import DirectSolver, MultigridSolver
from mkgrid.stencils import apply_operator, operator_coefficients, pattern

# only the compiled kernels need numba; the other fast paths are tested without it
needs_numba = pytest.mark.skipif(importlib.util.find_spec("numba") is None,
                                 reason="numba is not installed (pip install numba)")


def _random_inputs(rng, n, d, spread):
    P = d * (d - 1) // 2
    diag = rng.normal(0, 0.3, (n, d))
    cp = rng.normal(0, 0.3, (n, P))
    # small differences between the two cross stencils, as on a grid, and
    # some exact ties (symmetry planes)
    cm = cp + rng.normal(0, spread, (n, P))
    cm[: n // 10] = cp[: n // 10]
    f = rng.uniform(0.2, 4.0, n)
    return diag, cp, cm, f


@needs_numba
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("spread", [0.01, 0.3])
def test_compiled_controls_equal_numpy_reference(dim, spread):
    rng = np.random.default_rng(10 * dim + int(spread * 100))
    diag, cp, cm, f = _random_inputs(rng, 20000, dim, spread)
    fast = optimal_controls(diag, cp, cm, f, kernels="numba")
    ref = optimal_controls(diag, cp, cm, f, kernels="numpy")
    assert np.max(np.abs(fast.value - ref.value)) < 1e-13
    assert np.array_equal(fast.constrained, ref.constrained)
    assert ref.constrained.any()  # the face search was exercised
    # where several maximisers tie, each path's control must attain the value
    # with its own Hessian
    for field in (fast, ref):
        assert np.max(np.abs(hjb_objective(field.controls, field.hessian, f) - field.value)) < 1e-12
    same = np.max(np.abs(fast.controls - ref.controls), axis=(-1, -2)) < 1e-12
    assert same.mean() > 0.99


@needs_numba
def test_compiled_controls_on_a_grid_field():
    res = mkgrid.solve(4, n=8, tol=1e-3)
    from mkgrid.stencils import second_differences

    g = res.grid
    v = res.potential - g.quadratic()
    diag, cp, cm = second_differences(v, g.spacing[0])
    f = 1.0 / res.density(np.clip(res.vertices, 0, 1))
    fast = optimal_controls(diag, cp, cm, f, kernels="numba")
    ref = optimal_controls(diag, cp, cm, f, kernels="numpy")
    assert np.max(np.abs(fast.value - ref.value)) < 1e-13
    assert np.max(np.abs(fast.source - ref.source)) < 1e-12


@needs_numba
@pytest.mark.parametrize("n,dim", [(2, 2), (3, 2), (7, 2), (2, 3), (3, 3), (6, 3)])
def test_compiled_pattern_equals_numpy_builder(n, dim):
    pattern.cache_clear()
    g = Grid(n, dim)
    a, b = pattern(g, "numba"), pattern(g, "numpy")
    for name in ("indptr", "indices", "gather", "extra_slot", "extra_src", "diagonal"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def _controls(rng, shape, d):
    """Random diagonally dominant controls (monotone stencils), trace one."""
    off = rng.uniform(-1, 1, shape + (d, d)) / (2 * d)
    off = 0.5 * (off + np.swapaxes(off, -1, -2))
    A = off * (1 - np.eye(d)) + np.eye(d) * (1.0 + rng.uniform(0, 0.5, shape + (d,)))[..., None]
    from mkgrid.stencils import monotone_violations

    A = A / np.trace(A, axis1=-2, axis2=-1)[..., None, None]
    assert not monotone_violations(A).any()
    return A


@pytest.mark.parametrize("dim", [2, 3])
def test_hybrid_drift_apply_equals_assemble_and_keeps_m_matrix_signs(dim):
    rng = np.random.default_rng(3)
    g = Grid(6, dim)
    A = _controls(rng, g.shape, dim)
    drift = rng.normal(0, 20.0, g.shape + (dim,))
    v = rng.normal(size=g.shape)
    coef = operator_coefficients(A, g.spacing[0], drift, scheme="hybrid")
    K = pattern(g).assemble(coef)
    assert np.allclose(K @ v.ravel(), apply_operator(A, v, g.spacing[0], drift, scheme="hybrid").ravel(), atol=1e-10)
    Kd = K.toarray()
    off = Kd - np.diag(np.diag(Kd))
    assert off.max() <= 1e-12  # off-diagonals non-positive
    assert np.allclose(Kd.sum(axis=1), 0.0, atol=1e-9)  # constants in the null space
    # where the central difference is admissible it is used: with a weak drift,
    # hybrid equals the exact central discretisation
    weak = drift * 1e-3
    c_h = operator_coefficients(A, g.spacing[0], weak, scheme="hybrid")
    c_0 = operator_coefficients(A, g.spacing[0])
    diff = c_h - c_0
    for k in range(dim):
        assert np.allclose(diff[..., 1 + 2 * k], weak[..., k] / (2 * g.spacing[0]))
        assert np.allclose(diff[..., 2 + 2 * k], -weak[..., k] / (2 * g.spacing[0]))
    assert np.allclose(diff[..., 0], 0.0)


def test_shifted_null_space_step_matches_exact_pinned_step():
    """The multigrid variant of the Newton step agrees with the exact bordered solve."""
    from mkgrid.solvers.newton import NewtonOptions, Problem, _null_space_step

    res = mkgrid.solve(1, n=16, tol=1e-3)
    g = res.grid
    prob = Problem(g, res.density)
    st = prob.evaluate(np.zeros(g.shape))
    rhs = -(st.value - st.value.mean()).ravel()
    opts = NewtonOptions()
    dv_exact, dk_exact, _ = _null_space_step(prob, st, opts, DirectSolver(), rhs, 1e-12, None)
    dv_mg, dk_mg, _ = _null_space_step(prob, st, opts, MultigridSolver(16, 2), rhs, 1e-12, None)
    # both solve K dv - dk 1 = rhs; they may differ by a constant in dv
    dv_exact = dv_exact - dv_exact.mean()
    scale = np.max(np.abs(dv_exact))
    assert np.max(np.abs(dv_mg - dv_exact)) < 2e-3 * scale
    assert abs(dk_mg - dk_exact) < 2e-3 * abs(dk_exact) + 1e-12


def test_reused_hierarchy_gives_the_same_solves():
    rng = np.random.default_rng(4)
    g = Grid(16, 3)
    A1 = _controls(rng, g.shape, 3)
    A2 = A1 + 0.01 * _controls(rng, g.shape, 3)
    A2 /= np.trace(A2, axis1=-2, axis2=-1)[..., None, None]
    mats = []
    for A in (A1, A2):
        K = pattern(g).assemble(operator_coefficients(A, g.spacing[0]))
        K.data[pattern(g).diagonal] += 1.0
        mats.append(K)
    b = rng.normal(size=g.size)
    mg = MultigridSolver(16, 3)
    x1 = mg.setup(mats[0])(b, rtol=1e-10)
    x2 = mg.setup(mats[1])(b, rtol=1e-10)
    assert mg.stats.setups == 1  # the second matrix reused the first hierarchy
    for K, x in zip(mats, (x1, x2)):
        assert np.linalg.norm(K @ x - b) <= 1e-9 * np.linalg.norm(b)
        assert np.allclose(x, spla.spsolve(K.tocsc(), b), atol=1e-8 * np.abs(x).max())


@pytest.mark.parametrize("example,n", [(1, 40), (3, 40), (4, 16)])
def test_default_tolerance_gives_three_significant_digits(example, n):
    """The documented stopping rule: Error equal to a tight solve's to 3 digits."""
    fast = mkgrid.solve(example, n=n)
    ref = mkgrid.solve(example, n=n, tol=1e-12, linear_solver="direct" if example < 4 else "multigrid")
    assert fast.converged and ref.converged
    assert abs(fast.error - ref.error) <= 5e-4 * ref.error
    assert np.max(np.abs(fast.vertices - ref.vertices)) < 1e-5
