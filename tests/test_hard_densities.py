"""Hard densities: steep ramps, exponentials, high-contrast peaks -- converged on a usable grid, or honestly not."""

import contextlib
import warnings

import numpy as np
import pytest

import mkgrid
from mkgrid.errors import UnderResolvedWarning
from mkgrid.grid import Grid


def ramp_exact(s, K):
    """The exact 1-D map of the unit-mass density (1 + K x) / (1 + K/2): x'(s) = (sqrt(1 + 2 K s (1 + K/2)) - 1) / K."""
    return (np.sqrt(1 + 2 * K * s * (1 + K / 2)) - 1) / K


def _ramp_error(r, K):
    s = np.linspace(0.0, 1.0, r.n + 1)
    line = r.vertices[(slice(None),) + (0,) * (r.dim - 1) + (0,)]
    return float(np.abs(line - ramp_exact(s, K)).max())


def _usable(r):
    """The properties that 'converged' promises, checked from the vertices directly."""
    V = r.vertices
    assert np.all(np.isfinite(V))
    assert np.all((V >= -1e-12) & (V <= 1 + 1e-12))
    # every quadrilateral corner positively oriented (shoelace, independent of mkgrid.diagnostics)
    if r.dim == 2:
        a, b, c, d = V[:-1, :-1], V[1:, :-1], V[1:, 1:], V[:-1, 1:]
        for p, q, s in ((a, b, d), (b, c, a), (c, d, b), (d, a, c)):
            e1, e2 = q - p, s - p
            assert np.all(e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0] > 0)


def _fitted_order(ns, errors):
    return -np.polyfit(np.log(ns), np.log(errors), 1)[0]


@pytest.mark.parametrize("K, ns, order", [(1.0, (16, 32, 64), 1.9), (2.0, (32, 64, 128), 1.8)])
def test_resolved_ramps_converge_at_second_order(K, ns, order):
    errors = []
    for n in ns:
        r = mkgrid.solve(f"1+{K}*x", n=n)
        assert r.converged, r.message
        _usable(r)
        errors.append(_ramp_error(r, K))
    assert _fitted_order(ns, errors) > order, errors


@pytest.mark.parametrize("K", [20.0, 200.0, 1000.0])
def test_steep_ramps_are_untangled_and_converge(K):
    """The boundary layer of width 1 / (2K(1 + K/2)) is far below the cell size: the error falls like h^(1/2)."""
    ns, errors = (16, 32, 64), []
    for n in ns:
        with pytest.warns(UnderResolvedWarning) if K >= 200 and n >= 32 else contextlib.nullcontext():
            r = mkgrid.solve(f"1+{K}*x", n=n)
        assert r.converged, r.message
        _usable(r)
        errors.append(_ramp_error(r, K))
        # the discrete mass balance holds: kappa is small, not the O(1) that let the grid fold
        assert abs(r.kappa) < 2e-3
    assert errors[0] > errors[1] > errors[2]
    assert _fitted_order(ns, errors) > 0.4, errors
    assert errors[-1] < 0.3 / ns[-1]  # under a third of a cell


def test_issue_ramp_1_plus_200x_at_32():
    """Reported: 992 of 1024 cells tangled, x'(1/32) = 1.088 (exact 0.173), 'converged'."""
    r = mkgrid.solve("1+200*x", n=32)
    assert r.converged and r.status == "converged" and r.exit_code == 0
    _usable(r)
    assert abs(r.vertices[1, 0, 0] - ramp_exact(1 / 32, 200)) < 0.01


def test_issue_ramp_1_plus_20x_at_32_is_accurate():
    """Reported: x'(1/32) = 0.203, exact 0.142."""
    r = mkgrid.solve("1+20*x", n=32)
    assert r.converged
    assert abs(r.vertices[1, 0, 0] - ramp_exact(1 / 32, 20)) < 0.01


def test_exponential_is_untangled():
    """Reported: exp(10 x) at 64^2 had 4032 of 4096 cells tangled, exit 0."""
    r = mkgrid.solve("exp(10*x)", n=64)
    assert r.converged, r.message
    _usable(r)
    # a function of x alone: every y-line is the same, y' = y (up to the linear solves' tolerance: the y part of
    # every Newton step is zero only to BiCGSTAB's forcing tolerance, measured 5e-8, far below a cell, 1.6e-2)
    assert np.abs(r.vertices[..., 1] - Grid(64, 2).points[..., 1]).max() < 1e-6


def test_steep_power_in_3d_stays_in_the_box():
    """Reported: 0.001 + x**8 in 3-D at 32^3 put every x-plane outside the box, exit 0."""
    r = mkgrid.solve("0.001 + x**8", n=16, dim=3)
    assert r.converged, r.message
    assert r.diagnostics.outside_vertices == 0 and r.diagnostics.tangled_cells == 0
    x = r.vertices[:, 0, 0, 0]
    assert np.all(np.diff(x) > 0)


@pytest.mark.parametrize("expr, n", [
    ("1+1e3*exp(-100*((x-.5)**2+(y-.5)**2))", 32),
    ("1+1e3*exp(-50*((x-.3)**2+(y-.3)**2))+5e2*exp(-50*((x-.7)**2+(y-.6)**2))", 32),
    ("1+1e2*exp(-400*((x-1)**2+(y-1)**2))", 32),
])
def test_gaussians_of_contrast_1e3_are_untangled_and_inside(expr, n):
    r = mkgrid.solve(expr, n=n)
    assert r.converged, r.message
    _usable(r)
    assert r.estimated_error is not None


def test_continuation_rescues_newton():
    """Newton alone fails on a contrast-1e5 peak (from the identity it stagnates or its line search fails);
    following the density succeeds.  (Since the Newton matrix's control correction is central, 2026-12-13, Newton
    alone converges on the contrast-1e4 peak this test took before.)"""
    expr = "1+1e5*exp(-100*((x-.5)**2+(y-.5)**2))"
    alone = mkgrid.solve(expr, n=32, continuation=False)
    assert not alone.converged and alone.status != "converged"
    assert alone.exit_code == mkgrid.EXIT_CODES[mkgrid.Status(alone.status)] > 0
    r = mkgrid.solve(expr, n=32)
    assert r.converged, r.message
    assert alone.continuation_steps == 0 < r.continuation_steps
    assert r.report()["continuation_steps"] == r.continuation_steps


def test_sharp_corner_peak_fails_honestly():
    """Contrast 1e4 in a corner, narrower than the grid: the narrow stencil cannot stay monotone; no false success."""
    r = mkgrid.solve("1+1e4*exp(-400*((x-1)**2+(y-1)**2))", n=32)
    assert not r.converged
    assert r.exit_code != 0
    d = r.diagnostics
    if r.status == "tangled":
        assert d.tangled_cells > 0
    elif r.status == "left_box":
        assert d.outside_vertices > 0 and d.tangled_cells == 0
    report = r.report()
    assert report["converged"] is False and report["status"] == str(r.status)


@pytest.mark.parametrize("method", ["newton", "thesis"])
def test_a_failing_linear_solver_is_a_status_not_a_traceback(monkeypatch, method):
    """Every method turns a linear-solver breakdown into linear_solver_failed (exit 7)."""
    from mkgrid import linalg

    def broken(self, matrix):
        raise linalg.LinearSolverError("BiCGSTAB failed: relative residual 3 after 200 iterations (asked 1.0e-02)")

    monkeypatch.setattr(linalg.MultigridSolver, "setup", broken)
    monkeypatch.setattr(linalg.DirectSolver, "setup", broken)
    r = mkgrid.solve(1, n=16, method=method, continuation=False) if method == "newton" else \
        mkgrid.solve(1, n=16, method=method)
    assert r.status == "linear_solver_failed" and r.exit_code == 7 and not r.converged
    assert "BiCGSTAB failed" in r.message


def test_a_pure_gaussian_converges_where_its_iterate_diverged_once():
    """exp(-r^2/0.005) (contrast 5e21 over the square): a first Newton step sends vertices 1e5 box lengths away,
    where the dual-cell mean cancels to 0; that was reported as a non-positive density (an InputError, exit 1).
    The trial step is the solver's, so the line search shortens it, and the grid converges."""
    r = mkgrid.solve("exp(-((x-.5)**2+(y-.5)**2)/0.005)", n=32)
    assert r.converged, r.message
    _usable(r)
    # the mass within r < 0.1 is 1 - exp(-2) = 86 % of the Gaussian's: most cells shrink onto the centre
    radius = np.hypot(r.vertices[..., 0] - 0.5, r.vertices[..., 1] - 0.5)
    assert np.mean(radius < 0.1) > 0.5


@pytest.mark.parametrize("expr", ["exp(50*x)", "exp(100*x)", "exp(700*x)", "1e-200+exp(-x/0.002)"])
def test_steep_exponentials_end_with_a_status_not_an_error(expr):
    """Finite, positive densities whose solves break down (a wild iterate, a singular LU factor): a status, an
    exit code and a finite report, never an InputError or a SciPy traceback."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # NumPy's overflow warnings must not leak either
        warnings.simplefilter("ignore", UnderResolvedWarning)
        r = mkgrid.solve(expr, n=16)
    assert r.status != "converged" or (r.diagnostics.tangled_cells == 0 and r.diagnostics.outside_vertices == 0)
    if not r.converged:
        assert r.exit_code == mkgrid.EXIT_CODES[mkgrid.Status(r.status)] > 0 and r.message
        assert r.cell_mass_error is None  # an unsolved grid's quadrature would say nothing of resolution


def test_a_density_that_is_not_positive_inside_the_box_is_still_named():
    """The other side of the same check: where the density itself is not positive at a (reflected) vertex, it is
    bad input, and the point named lies in the box."""
    from mkgrid.errors import InputError
    from mkgrid.solvers.problem import NonFiniteIterate, Problem

    grid = Grid(8, 2)
    dens = mkgrid.Density(lambda x, y: np.where(x > 0.9, -1.0, 1.0), 2).on_box(grid.box)
    prob = Problem(grid, dens, average=False)
    vertices = grid.points.copy()
    vertices[2, 3] = (2.95, 0.4)  # reflects to (0.95, 0.4): where the density is -1
    rho = np.ones(grid.shape)
    rho[2, 3] = -1.0
    with pytest.raises(InputError, match=r"not positive at x=0\.95, y=0\.4 .*value -1\.0"):
        prob._not_positive(rho, vertices, None)
    vertices[2, 3] = (0.25, 0.4)  # the point value is fine: the dual-cell mean failed, the iterate is at fault

    class Dual:
        screened = np.array([2 * 9 + 3])
        centre = np.array([1.0])

    with pytest.raises(NonFiniteIterate, match="dual-cell density of the iterate is not positive"):
        prob._not_positive(rho, vertices, Dual())


def test_a_tangled_message_also_counts_the_vertices_outside():
    r = mkgrid.solve("1+1e4*exp(-((x-1)**2+(y-1)**2)/0.005)", n=32)
    assert r.status == "tangled"
    outside = r.diagnostics.outside_vertices
    assert outside > 0 and f"and {outside} vertices lie outside the box" in r.message


@pytest.mark.parametrize("expr", ["1e-200+x**2", "1e-300+x*y", "1e-300+x"])
def test_a_density_of_1e_minus_300_beside_order_one_ends_in_a_status(expr):
    """A point value of 1e-300 beside Gauss values of 1e-4 on a face: the steepness (their ratio squared) overflows.
    It is the steep limit (face_delta0), not NaN: the screening still screens the vertex and the blend stays finite
    (before 2026-12-14: NonFiniteIterate escaped from the first evaluation as a traceback)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        warnings.simplefilter("ignore", UnderResolvedWarning)
        r = mkgrid.solve(expr, n=16)
    assert r.status in {s.value for s in mkgrid.Status}
    assert r.converged and r.diagnostics.tangled_cells == 0 and r.diagnostics.outside_vertices == 0
    if expr == "1e-300+x":  # the exact map x' = sqrt(s): the estimate covers the true error
        true = np.abs(r.vertices[..., 0] - np.sqrt(r.grid.points[..., 0])).max()
        assert true <= r.estimate.error <= 3 * true
