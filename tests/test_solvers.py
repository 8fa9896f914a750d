"""Solvers: convergence to exact maps, agreement of methods and fast paths, symmetry, validation."""

import json
import math
import time

import numpy as np
import pytest

import mkgrid
from mkgrid.errors import InputError
from mkgrid.examples import exact_map, example
from mkgrid.grid import Grid

TIMINGS = {}


def _max_error(result, em):
    g = Grid(result.n, result.dim)
    return float(np.abs(result.vertices - em.gradient(g.points)).max())


def _fitted_order(ns, errors):
    return -np.polyfit(np.log(ns), np.log(errors), 1)[0]


@pytest.fixture(scope="module")
def example1_newton():
    return mkgrid.solve(1, n=16, tol=1e-11)


def _boundary_exact(vertices):
    d = vertices.shape[-1]
    for k in range(d):
        lo = [slice(None)] * d
        hi = [slice(None)] * d
        lo[k], hi[k] = 0, -1
        if not (np.all(vertices[tuple(lo) + (k,)] == 0.0) and np.all(vertices[tuple(hi) + (k,)] == 1.0)):
            return False
    return True


# ---------------------------------------------------------------------------
# (a), (b) second-order convergence to the exact optimal maps
# ---------------------------------------------------------------------------

def _solve_exact(em, n):
    """Solve the exact-map case on ``n`` cells, check the grid is valid, return (result, max vertex error)."""
    t = time.perf_counter()
    r = mkgrid.solve(em.density, n=n)
    TIMINGS[(f"{em.dim}d", n)] = time.perf_counter() - t
    assert r.converged, r.message
    assert r.diagnostics.tangled_cells == 0
    assert _boundary_exact(r.vertices)
    return r, _max_error(r, em)


def test_exact_map_2d_second_order():
    em = exact_map(2)
    ns, errors = [], []
    for n in (16, 32, 64, 128):
        r, err = _solve_exact(em, n)
        ns.append(n)
        errors.append(err)
        if TIMINGS[("2d", n)] > 20:  # keep the suite fast on slow machines
            break
    print("2-D exact map: max vertex errors", dict(zip(ns, errors)), "order", _fitted_order(ns, errors))
    assert len(ns) >= 3
    assert _fitted_order(ns, errors) >= 1.8
    assert errors[ns.index(64)] < 2e-4
    # the map reproduces the potential as well: u - exact potential is constant to O(h^2)
    g = Grid(ns[-1], 2)
    diff = r.potential - em.potential(g.points)
    assert np.ptp(diff) < 10 * errors[-1]


def test_exact_map_3d_second_order():
    em = exact_map(3)
    ns, errors = (16, 32), []
    for n in ns:
        r, err = _solve_exact(em, n)
        errors.append(err)
    print("3-D exact map: max vertex errors", dict(zip(ns, errors)), "order", _fitted_order(ns, errors),
          "times", {k: round(v, 2) for k, v in TIMINGS.items() if k[0] == "3d"})
    assert _fitted_order(ns, errors) >= 1.8
    # Absolute bounds: 1.5x the max vertex errors measured with the default solve (default tol, the dual-cell
    # density of mkgrid.averaging) of this exact map: 1.646e-3 (N = 16), 3.713e-4 (N = 32).  With f sampled at
    # the moved vertex as in the thesis (average_density=False) they were 1.490e-3 and 3.713e-4.
    for n, err, ref in zip(ns, errors, (1.646e-3, 3.713e-4)):
        assert err < 1.5 * ref, (n, err, ref)


# ---------------------------------------------------------------------------
# (c) methods and fast paths reach the same discrete solution
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("method", ["policy", "thesis"])
def test_methods_agree(example1_newton, method):
    # the thesis's Algorithm 1 samples f at the moved vertex; so does Newton with average_density=False
    ref = example1_newton if method == "policy" else mkgrid.solve(1, n=16, tol=1e-11, average_density=False)
    r = mkgrid.solve(1, n=16, method=method, tol=1e-11)
    assert r.converged, r.message
    assert np.abs(r.vertices - ref.vertices).max() < 1e-8
    assert r.diagnostics.error == pytest.approx(ref.diagnostics.error, abs=1e-8)
    assert r.kappa == pytest.approx(ref.kappa, abs=1e-8)
    # the thesis iteration's residual settles at a constant: kappa = O(h^2), not zero
    assert 0 < abs(ref.kappa) < 10 / 16**2


@pytest.mark.parametrize("options", [
    {"linear_solver": "multigrid"},
    {"linear_solver": "direct", "nested": False},
    {"linearize_density": False},
    {"line_search": False},
])
def test_fast_paths_agree(example1_newton, options):
    r = mkgrid.solve(1, n=16, tol=1e-11, **options)
    assert r.converged, r.message
    assert np.abs(r.vertices - example1_newton.vertices).max() < 1e-8


def _reflected_central_gradient(v, h):
    """Central differences of ``v`` with the even reflection v[-1] = v[1], v[N+1] = v[N-1] on every face."""
    d = v.ndim
    vp = np.pad(v, 1, mode="reflect")
    grads = []
    for k in range(d):
        ahead = [slice(1, -1)] * d
        behind = [slice(1, -1)] * d
        ahead[k], behind[k] = slice(2, None), slice(None, -2)
        grads.append((vp[tuple(ahead)] - vp[tuple(behind)]) / (2 * h))
    return np.stack(grads, axis=-1)


def _thesis_hjb_values_2d(u, controls, f, h):
    """The discrete HJB expression (3.14) with (3.8), (3.9), (3.11), (3.13), from the thesis's formulas.

    ``u`` carries the even reflection of ``v = u - |x|^2/2`` (the Neumann condition (2.7)): the ghost
    layer is ``|x|^2/2`` at the ghost point plus the reflected ``v``.
    """
    n = u.shape[0] - 1
    x = np.arange(-1, n + 2) * h
    q = 0.5 * (x[:, None] ** 2 + x[None, :] ** 2)
    v = u - q[1:-1, 1:-1]
    U = q + np.pad(v, 1, mode="reflect")

    def at(di, dj):
        return U[1 + di:n + 2 + di, 1 + dj:n + 2 + dj]

    uxx = (at(1, 0) - 2 * at(0, 0) + at(-1, 0)) / h**2
    uyy = (at(0, 1) - 2 * at(0, 0) + at(0, -1)) / h**2
    uxy1 = (2 * at(0, 0) + at(1, 1) + at(-1, -1) - at(1, 0) - at(-1, 0) - at(0, 1) - at(0, -1)) / (2 * h**2)
    uxy2 = (-2 * at(0, 0) - at(1, -1) - at(-1, 1) + at(1, 0) + at(-1, 0) + at(0, 1) + at(0, -1)) / (2 * h**2)
    a11, a22, a12 = controls[..., 0, 0], controls[..., 1, 1], controls[..., 0, 1]
    uxy = np.where(a12 >= 0, uxy1, uxy2)
    det = a11 * a22 - a12**2
    return -a11 * uxx - 2 * a12 * uxy - a22 * uyy + 2 * np.sqrt(np.maximum(det, 0.0) * f)


def test_newton_result_is_consistent(example1_newton):
    r = example1_newton
    tol = 1e-11
    assert r.converged and r.status == "converged" and r.exit_code == 0
    assert r.options.tol == tol
    # -- the history: one record per fine-grid iterate, the last one the converged iterate
    h = r.history
    assert r.iterations == len(h) - 1 >= 1
    assert [rec.iteration for rec in h] == list(range(len(h)))
    assert {rec.grid_n for rec in h} == {16}
    # nested: the coarse level (8 cells; 8 is below 16, so no further level) ran to coarse_tol
    assert r.coarse_history and {rec.grid_n for rec in r.coarse_history} == {8}
    assert r.coarse_history[-1].residual_max <= r.options.coarse_tol < r.coarse_history[0].residual_max
    # the last record is the returned iterate: its residuals are those of value - kappa
    res = r.value - r.kappa
    assert h[-1].residual_max == pytest.approx(np.abs(res).max(), rel=1e-12)
    assert h[-1].residual == pytest.approx(np.sqrt(np.mean(res**2)), rel=1e-12)
    assert h[-1].kappa == r.kappa
    assert h[-1].residual_max <= tol < h[-2].residual_max  # it stopped at the first iterate below tol
    assert all(rec.residual <= rec.residual_max for rec in h)
    # the line search accepts only steps that decrease the RMS residual (Armijo, step_length > 1/64 here)
    assert all(1 / 64 < rec.step_length <= 1 for rec in h[:-1])
    assert all(b.residual < a.residual for a, b in zip(h, h[1:]))
    assert all(rec.step > 0 for rec in h[:-1]) and math.isnan(h[-1].step)
    # function evaluations: one per trial of a line search, counted cumulatively on the step records
    counts = [rec.function_evaluations for rec in h[:-1]]
    assert all(b > a for a, b in zip(counts, counts[1:]))
    assert r.function_evaluations == counts[-1] >= r.iterations
    # -- kappa is the (common) value of mu: the mean of value up to the tolerance
    assert abs(float(np.mean(r.value)) - r.kappa) <= tol
    assert np.abs(r.value - r.kappa).max() <= tol
    # kappa, fixed by the discrete compatibility, is O(h^2)
    assert abs(r.kappa) < 10 / 16**2
    g = r.grid
    # the controls are trace-one, symmetric, positive semi-definite; the scheme is monotone ((3.10)/(3.12))
    A = r.controls
    assert np.allclose(np.trace(A, axis1=-2, axis2=-1), 1.0, atol=1e-12)
    assert np.array_equal(A, np.swapaxes(A, -1, -2))
    assert np.linalg.eigvalsh(A).min() >= -1e-14
    violations = int(np.sum((A[..., 0, 0] < np.abs(A[..., 0, 1])) | (A[..., 1, 1] < np.abs(A[..., 0, 1]))))
    assert r.nonmonotone_points == violations == 0
    assert 0 <= r.constrained_points <= g.size
    # -- the potential: trapezoid mean of v zero, and its reflected central gradient is the grid
    v = r.potential - 0.5 * np.sum(g.points**2, axis=-1)
    w1 = np.full(r.n + 1, 1 / r.n)  # the trapezoid rule
    w1[[0, -1]] /= 2
    assert abs(np.sum(v * np.outer(w1, w1))) < 1e-14
    assert np.abs(g.points + _reflected_central_gradient(v, g.spacing[0]) - r.vertices).max() < 1e-14
    # -- the unit-mass scaling of Example 1 is the inverse of its closed-form mass
    mass = 0.05 * math.pi * math.erf(math.sqrt(5)) ** 2 + 0.1
    assert r.mass_scale == pytest.approx(1 / mass, rel=1e-9)
    # -- timings (GridResult docs): the parts controls/assembly/setup/solve are timed inside the solve, whose
    # wall_time they cannot exceed; normalisation and startup lie outside it
    t = r.timings
    assert set(t) == {"controls", "assembly", "setup", "solve", "normalisation", "startup", "wall_time"}
    assert all(math.isfinite(x) and x >= 0 for x in t.values())
    assert t["controls"] > 0 and t["solve"] > 0
    assert t["wall_time"] >= t["controls"] + t["assembly"] + t["setup"] + t["solve"]
    assert r.report()["wall_time_s"] == t["wall_time"]


def test_value_is_the_thesis_discrete_hjb_expression():
    """``value`` is (3.14) at the returned potential and controls, with the thesis's f = rho / rho'(x'_i).

    Computed here from the printed stencils (3.8), (3.9), (3.11), (3.13), not with :mod:`mkgrid.stencils`;
    the identity holds at every iterate, so a few iterations of Algorithm 1 (whose f is the point value of
    the thesis) suffice.
    """
    for maxiter in (1, 4):
        r = mkgrid.solve(1, n=16, method="thesis", maxiter=maxiter)
        f = 1.0 / r.density(r.vertices)  # rho = 1 on the unit square
        mu = _thesis_hjb_values_2d(r.potential, r.controls, f, r.grid.spacing[0])
        assert np.abs(mu - r.value).max() < 1e-9 * np.abs(r.value).max()
        # the thesis's residual R = mu; its mean is the reported kappa
        assert r.kappa == pytest.approx(float(np.mean(r.value)), rel=1e-12)
        assert r.history[-1].residual == pytest.approx(float(np.sqrt(np.mean(r.value**2))), rel=1e-12)


def test_timings_fit_inside_the_call():
    """wall_time, normalisation and startup are disjoint parts of the call, measured from outside."""
    t0 = time.perf_counter()
    r = mkgrid.solve(1, n=8)
    elapsed = time.perf_counter() - t0
    t = r.timings
    assert t["wall_time"] + t["normalisation"] + t["startup"] <= elapsed
    assert t["wall_time"] >= t["controls"] + t["assembly"] + t["setup"] + t["solve"]


# ---------------------------------------------------------------------------
# (d) symmetry, (e) no tangling, (h) boundary
# ---------------------------------------------------------------------------

def test_symmetric_density_gives_symmetric_grid():
    r = mkgrid.solve("exp(-((x-0.5)**2)/0.02)*(1+y) + 0.2", n=16, tol=1e-11)
    assert r.converged
    V = r.vertices
    # x -> 1 - x maps the grid onto itself (this swaps the two cross stencils)
    assert np.abs(V[::-1, :, 0] - (1 - V[..., 0])).max() < 1e-10
    assert np.abs(V[::-1, :, 1] - V[..., 1]).max() < 1e-10
    # the density is not symmetric in y, and the grid is visibly not either
    assert np.abs(V[:, ::-1, 1] - (1 - V[..., 1])).max() > 1e-3


def test_example1_diagonal_symmetry(example1_newton):
    V = example1_newton.vertices
    assert np.abs(np.swapaxes(V, 0, 1)[..., ::-1] - V).max() < 1e-10
    assert np.abs(V[::-1, ::-1] - (1 - V)).max() < 1e-10


@pytest.mark.parametrize("number", [1, 2, 3])
def test_no_tangling_examples(number):
    r = mkgrid.solve(number, n=20)
    assert r.converged, r.message
    assert r.diagnostics.min_jacobian > 0
    assert r.diagnostics.tangled_cells == 0
    assert _boundary_exact(r.vertices)
    # the grid really adapts: the Jacobian varies like the target
    assert np.corrcoef(r.jacobian.ravel(), r.target_jacobian.ravel())[0, 1] > 0.9


# ---------------------------------------------------------------------------
# (f) a z-independent 3-D density gives the 2-D grid in every z-slice
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("average", [False, True])
def test_3d_z_independent_density_matches_2d(average):
    fn = example(1).density.function
    diffs, kappas = [], []
    for n in (8, 16):
        r2 = mkgrid.solve(lambda x, y: fn(x, y), n=n, tol=1e-11, average_density=average)
        r3 = mkgrid.solve(lambda x, y, z: fn(x, y) + 0 * z, n=n, dim=3, tol=1e-11, average_density=average)
        assert r2.converged and r3.converged
        g3 = Grid(n, 3)
        # z stays put to the solve's own tolerance (a residual of 1e-11 moves vertices by about 1e-12)
        assert np.abs(r3.vertices[..., 2] - g3.points[..., 2]).max() < 1e-11
        # every z-slice is the same ...
        assert np.abs(r3.vertices[..., :2] - r3.vertices[:, :, :1, :2]).max() < 1e-10
        # ... and equal to the 2-D grid up to the compatibility constant kappa,
        # which enters det(H + kappa I) = f differently in 2-D and 3-D
        diffs.append(np.abs(r3.vertices[:, :, 0, :2] - r2.vertices).max())
        kappas.append(abs(r2.kappa))
    print("2-D/3-D slice differences", dict(zip((8, 16), diffs)), "kappa", kappas)
    # the difference is proportional to kappa (the mechanism), and vanishes with it
    ratios = np.array(diffs) / np.array(kappas)
    assert abs(ratios[1] / ratios[0] - 1) < 0.25
    assert diffs[1] < diffs[0]
    if not average:
        assert diffs[1] < diffs[0] / 3  # the point scheme is in its O(h^2) range already at n = 8


# ---------------------------------------------------------------------------
# (g) options and non-convergence
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs,match", [
    ({"foo": 1}, r"unknown option foo for method 'newton'"),
    ({"tol": -1e-3}, r"option tol must be a number > 0, got -0\.001"),
    ({"tol": float("nan")}, r"option tol"),
    ({"maxiter": 0}, r"option maxiter must be an integer > 0"),
    ({"maxiter": 2.5}, r"option maxiter must be an integer"),
    ({"nested": "yes"}, r"option nested must be True or False"),
    ({"linear_solver": "cg"}, r"option linear_solver must be one of auto, direct, multigrid, got 'cg'"),
    ({"method": "simplex"}, r"unknown method 'simplex'"),
    ({"method": "thesis", "lam": 10.0}, r"option lam=10\.0 must lie in \[lam_min, lam_max\]"),
    ({"method": "thesis", "lam": 1e7}, r"option lam=.* must lie in \[lam_min, lam_max\]"),
    ({"method": "thesis", "lam_min": 1e7}, r"lam_min=.* must not exceed lam_max"),
    ({"method": "thesis", "lam_amp": 1.0}, r"option lam_amp must be > 1"),
    ({"method": "thesis", "lam_damp": 1.0}, r"option lam_damp must lie in \(0, 1\)"),
    ({"method": "thesis", "linearize_density": True}, r"unknown option linearize_density for method 'thesis'"),
    ({"n": 1}, r"n must be at least 2"),
    ({"n": 8.0}, r"n must be an integer"),
    ({"dim": 4}, r"dim must be 2 or 3"),
    ({"dim": 2.0}, r"dim must be 2 or 3, got dim=2\.0"),
    ({"method": "thesis", "lam_amp": "10"}, r"option lam_amp must be a number > 0, got '10'"),
    ({"method": "thesis", "lam_amp": float("inf")}, r"option lam_amp must be a number > 0, got inf"),
    ({"method": "thesis", "lam_damp": None}, r"option lam_damp must be a number > 0, got None"),
    ({"method": ["newton"]}, r"unknown method \['newton'\]"),
    ({"method": "thesis", "stopping": ["tight"]}, r"option stopping must be one of tight, thesis, got \['tight'\]"),
    ({"linear_solver": ["direct"]}, r"option linear_solver must be one of auto, direct, multigrid"),
    ({"box": "0,1,0,1"}, r"box must be a sequence of \(low, high\) pairs, one per axis, got '0,1,0,1'"),
    ({"box": (0, 1, 0, 1)}, r"box must be a sequence of \(low, high\) pairs"),
    ({"box": ((0, 1),)}, r"box must have 2 or 3 \(low, high\) pairs, got 1"),
])
def test_option_validation(kwargs, match):
    kwargs = {"n": 8, **kwargs}
    with pytest.raises(InputError, match=match):
        mkgrid.solve(1, **kwargs)


def test_numpy_typed_options_are_accepted_and_reported_as_plain_json():
    r = mkgrid.solve("1+x*y", n=np.array(8), dim=np.int64(2), tol=np.float32(1e-6), maxiter=np.int64(20),
                     nested=np.bool_(True))
    assert r.converged and r.grid.cells == (8, 8)
    report = json.loads(json.dumps(r.report()))  # no custom encoder
    assert report["options"]["maxiter"] == 20 and report["options"]["nested"] is True
    assert type(r.options.tol) is float and r.options.tol == pytest.approx(1e-6)
    t = mkgrid.solve("1+x*y", n=8, method="thesis", lam=np.float32(1e3), maxiter=np.int64(400))
    assert json.dumps(t.report())


def test_a_loose_tol_has_its_iteration_error_in_the_estimate():
    """tol = 1 stops at the interpolated solution of the grid of half the cells: the estimate, which compares the
    two, saw none of that (0 before 2026-12-14, reported converged and resolved for a grid 0.007 off); it now adds
    the vertex move of one more Newton step, and the grid of half the cells keeps its own tolerance."""
    expr = "1+5*exp(-50*((x-0.3)**2+(y-0.6)**2))"
    tight = mkgrid.solve(expr, n=16, tol=1e-11)
    for tol in (1.0, 1e-2):
        r = mkgrid.solve(expr, n=16, tol=tol)
        off = np.abs(r.vertices - tight.vertices).max()
        assert r.converged and r.estimate.error >= max(off, tight.estimate.error)
    loose = mkgrid.solve(expr, n=16, tol=1.0)
    assert loose.iterations == 0 and np.abs(loose.vertices - tight.vertices).max() > 5e-3


@pytest.mark.parametrize("method", ["newton", "policy", "thesis"])
def test_maxiter_reports_non_convergence(method):
    r = mkgrid.solve(1, n=16, method=method, maxiter=1)
    assert r.converged is False
    assert r.status == "max_iterations"
    assert "maxiter = 1" in r.message
    assert r.iterations == 1


def test_boundary_vertices_stay_on_boundary_3d():
    r = mkgrid.solve(4, n=8)
    assert r.converged
    assert _boundary_exact(r.vertices)
    assert r.diagnostics.tangled_cells == 0


def test_resume_from_a_saved_potential(tmp_path):
    """A saved potential restarts the solver where it stopped; wrong shapes are refused."""
    from mkgrid.io import load_npz, save_npz

    full = mkgrid.solve(1, n=16, tol=1e-10)
    first = mkgrid.solve(1, n=16, tol=1e-10, maxiter=1, nested=False)
    assert not first.converged
    path = save_npz(first, tmp_path / "grid.npz")
    resumed = mkgrid.solve(1, n=16, tol=1e-10, initial_potential=load_npz(path)["potential"])
    assert resumed.converged
    np.testing.assert_allclose(resumed.vertices, full.vertices, atol=1e-9)
    again = mkgrid.solve(1, n=16, tol=1e-10, initial_potential=full.potential)
    assert again.converged and again.iterations <= 1
    with pytest.raises(mkgrid.InputError, match=r"initial_potential has shape \(9, 9\), expected \(17, 17\)"):
        mkgrid.solve(1, n=16, initial_potential=np.zeros((9, 9)))
    with pytest.raises(mkgrid.InputError, match="initial_potential contains non-finite values"):
        mkgrid.solve(1, n=16, initial_potential=np.full((17, 17), np.nan))


# ---------------------------------------------------------------------------
# small grids: the levels of a nested solve, LU with its factorisation reused
# ---------------------------------------------------------------------------

def test_levels_of_a_nested_solve():
    """2-D: N/2 and the levels below it with at least 32 cells; 3-D: every level down to fewer than 16 cells."""
    from mkgrid.solvers.driver import _levels

    def cells(n, dim):
        return [g.cells[0] for g in _levels(Grid(n, dim))]

    assert cells(8, 2) == [8]
    assert cells(16, 2) == [8, 16]
    assert cells(32, 2) == [16, 32]
    assert cells(64, 2) == [32, 64]
    assert cells(256, 2) == [32, 64, 128, 256]
    assert cells(40, 2) == [20, 40]
    assert cells(32, 3) == [8, 16, 32]


def test_reused_factorisation_gives_the_newton_step():
    """A Newton step preconditioned by the previous step's LU factors solves its own system to the forcing
    tolerance; where that iteration does not contract, the new matrix is factored."""
    from mkgrid.linalg import DirectSolver
    from mkgrid.solvers.newton import NewtonOptions, Problem, _Carry, _null_space_step

    r = mkgrid.solve(1, n=16)
    g, dens = r.grid, r.density
    prob = Problem(g, dens, average=True)
    opts = NewtonOptions()
    # two iterates near the solution, as in the last Newton steps of a level
    v = r.potential - g.quadratic()
    x = g.points
    st0 = prob.evaluate(v + 2e-4 * np.cos(np.pi * x[..., 0]) * np.cos(2 * np.pi * x[..., 1]))
    rhs0 = -(st0.value - st0.value.mean()).ravel()
    # SuperLU's factors (a 17^2 band LU is cheaper to redo than to iterate with: it offers no reuse, below)
    solver = DirectSolver(band=False)
    _, _, carry = _null_space_step(prob, st0, opts, solver, rhs0, 1e-10, _Carry())
    assert solver.stats.setups == 1
    st1 = prob.evaluate(v)
    rhs1 = -(st1.value - st1.value.mean()).ravel()
    assert carry.solve is not None  # the factorisation is handed on
    for rtol in (1e-3, 1e-8):
        reused, fresh = DirectSolver(), DirectSolver()
        c = _Carry(solve=carry.solve)
        dv, dk, _ = _null_space_step(prob, st1, opts, reused, rhs1, rtol, c)
        dv_ref, dk_ref, _ = _null_space_step(prob, st1, opts, fresh, rhs1, rtol, _Carry())
        assert reused.stats.setups == 0 and fresh.stats.setups == 1
        # both solve K dv - dk 1 = rhs (pinned): compare up to a constant in dv
        scale = np.max(np.abs(dv_ref - dv_ref.mean()))
        assert np.max(np.abs((dv - dv.mean()) - (dv_ref - dv_ref.mean()))) < 30 * rtol * scale
        assert abs(dk - dk_ref) < 30 * rtol * (abs(dk_ref) + scale)
    # where the iterations needed at the observed rate pass the limit (one iteration allowed here), or a
    # factorisation of an unrelated matrix does not contract, the step factors its own
    from mkgrid.solvers import newton

    solver = DirectSolver()
    limit, newton.REUSE_ITERATIONS = newton.REUSE_ITERATIONS, 1
    try:
        _null_space_step(prob, st1, opts, solver, rhs1, 1e-8, _Carry(solve=carry.solve))
    finally:
        newton.REUSE_ITERATIONS = limit
    assert solver.stats.setups == 1
    other = Problem(g, dens, average=True).matrix(st0, drift=False, pin=True)
    unrelated = _Carry(solve=DirectSolver(band=False).setup(2.0 * other + 0.5 * other.T))
    solver = DirectSolver()
    _null_space_step(prob, st1, opts, solver, rhs1, 1e-10, unrelated)
    assert solver.stats.setups == 1
    # the band LU of this 17^2 grid allows no Richardson iteration: the next step factors its own matrix
    band = DirectSolver()
    _, _, carry = _null_space_step(prob, st0, opts, band, rhs0, 1e-10, _Carry())
    assert carry.solve.reuse_iterations == 0
    _null_space_step(prob, st1, opts, band, rhs1, 1e-3, carry)
    assert band.stats.setups == 2 and band.stats.solves == 2


@pytest.mark.parametrize("number", [1, 2, 3])
@pytest.mark.parametrize("n", [16, 32, 64])
def test_small_grids_give_the_tight_answer(number, n):
    """The fast paths of small grids (fewer levels, LU with reused factors, compiled kernels, exact gradients) stop
    at the default tolerance with the vertices of a solve to 1e-10 to three digits of the estimated error."""
    fast = mkgrid.solve(number, n=n)
    ref = mkgrid.solve(number, n=n, tol=1e-10)
    assert fast.converged and ref.converged
    assert np.max(np.abs(fast.vertices - ref.vertices)) < 1e-3 * fast.estimate.error
    assert abs(fast.estimate.error - ref.estimate.error) < 1e-3 * ref.estimate.error
    assert fast.linear_solver == ("direct" if n <= 32 else "multigrid")  # up to 33^2 vertices: the band LU


def test_chord_is_expected_only_where_quadratic_convergence_predicts_the_last_step():
    """r (r / r_previous) <= CHORD_PREDICTED tol, after a full Newton step of length 1, never twice in a row."""
    from mkgrid.solvers.newton import CHORD_PREDICTED, _chord_expected
    from mkgrid.solvers.result import IterationRecord

    def history(*pairs):
        return [IterationRecord(i, r, r, step_length=length, chord=chord) for i, (r, length, chord) in enumerate(pairs)]

    tol = 1e-5
    assert not _chord_expected(history((1.3e-5, float("nan"), False)), tol)  # no step taken on this level yet
    # Example 6 at 80^3: 2.8e-3 -> 1.3e-5 predicts 6e-8
    assert _chord_expected(history((2.8e-3, 1.0, False), (1.3e-5, float("nan"), False)), tol)
    # the bound itself: predicted exactly CHORD_PREDICTED tol
    r = 2e-5
    assert _chord_expected(history((r * r / (CHORD_PREDICTED * tol), 1.0, False), (r, float("nan"), False)), tol)
    assert not _chord_expected(history((0.99 * r * r / (CHORD_PREDICTED * tol), 1.0, False), (r, float("nan"), False)),
                               tol)
    # linear convergence (a contraction of 0.6) predicts no last step
    assert not _chord_expected(history((2e-5, 1.0, False), (1.2e-5, float("nan"), False)), tol)
    # after a damped step, or after a chord step, a Newton step
    assert not _chord_expected(history((2.8e-3, 0.5, False), (1.3e-5, float("nan"), False)), tol)
    assert not _chord_expected(history((2.8e-3, 1.0, True), (1.3e-5, float("nan"), False)), tol)


@pytest.mark.parametrize("number, n, solver", [(1, 16, "direct"), (3, 24, "direct"), (2, 40, "multigrid"),
                                               (3, 40, "multigrid")])
def test_chord_steps_end_at_the_tight_answer(number, n, solver):
    """Where the last step of a level reuses the step before's matrix (its LU factors, or its V-cycle and Krylov
    operator), the solve still stops at tol with the vertices of a solve to 1e-10 (three digits of the estimate)."""
    fast = mkgrid.solve(number, n=n, linear_solver=solver)
    chords = [rec for rec in fast.history if rec.chord]
    assert chords, [(rec.residual_max, rec.step_length) for rec in fast.history]
    assert fast.converged and fast.history[-1].residual_max <= fast.options.tol
    ref = mkgrid.solve(number, n=n, tol=1e-10)
    assert np.max(np.abs(fast.vertices - ref.vertices)) < 1e-3 * fast.estimate.error


def test_a_chord_step_that_falls_short_is_followed_by_a_newton_step(monkeypatch):
    """With the rule made permissive a chord step is taken as soon as there is a last matrix, and one Newton step
    follows each: the solve converges to the same grid."""
    from mkgrid.solvers import newton

    ref = mkgrid.solve(3, n=40, tol=1e-8)
    monkeypatch.setattr(newton, "CHORD_PREDICTED", 1e12)
    r = mkgrid.solve(3, n=40, tol=1e-8)
    flags = [rec.chord for rec in r.history[:-1]]
    assert flags[0] is False and all(flags[1::2]) and not any(flags[2::2])  # Newton, chord, Newton, chord, ...
    assert r.converged and r.history[-1].residual_max <= 1e-8
    assert np.max(np.abs(r.vertices - ref.vertices)) < 1e-3 * ref.estimate.error


def test_initial_potential_that_is_no_array_is_named():
    with pytest.raises(InputError, match=r"initial_potential must be an array of real numbers shaped \(9, 9\)"):
        mkgrid.solve("1 + x", n=8, initial_potential="x")
