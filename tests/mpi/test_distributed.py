"""The distributed backend against the serial one (the independent reference), on however many ranks
``mpiexec -n`` gives (``make test-mpi``: 1 and 2)."""

import json

import numpy as np
import pytest

import mkgrid
from mkgrid.cli import main
from mkgrid.distributed.solve import Level, RankResult, _refined
from mkgrid.errors import InputError
from mkgrid.grid import Grid, refine_cubic
from mkgrid.solvers.options import NewtonOptions
from mkgrid.solvers.problem import Problem, Timer

#: both solved to this tolerance (the issue's acceptance: the same grid to 1e-8)
TOL = 1e-10

CASES = {
    "example1-32": dict(density=1, n=32),
    "example4-16": dict(density=4, n=16),
    "bump-box-2d": dict(density="1 + 10*exp(-((x-2)**2 + (y-0.5)**2)/0.02)", n=16, box=((0, 4), (0, 1))),
    "example4-box-3d": dict(density=4, n=(16, 8, 12), box=((0, 1), (0, 0.5), (0, 0.75))),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_same_grid_as_serial(name, comm, agree):
    kwargs = CASES[name]
    res = mkgrid.solve(**kwargs, tol=TOL, backend="petsc")
    if comm.rank == 0:
        ref = mkgrid.solve(**kwargs, tol=TOL)
        diff = float(np.abs(res.vertices - ref.vertices).max())
        pot = float(np.abs(res.potential - ref.potential).max())
        est = abs(res.estimated_error - ref.estimated_error) if res.estimate is not None else float("inf")
        err = abs(res.diagnostics.error - ref.diagnostics.error)
        # the estimate comes from the level N/2, solved to ESTIMATE_TOL_FACTOR times its default tolerance (1e-4 at
        # N/2 = 8) whatever tol is: two linear solvers agree there only to that tolerance's effect
        ok = (res.converged and ref.converged and diff <= 1e-8 and pot <= 1e-8 and err <= 1e-8
              and est <= 1e-3 * ref.estimated_error
              and res.diagnostics.tangled_cells == ref.diagnostics.tangled_cells)
        what = (f"{name} on {comm.size} ranks: vertices {diff:.2e}, potential {pot:.2e}, estimate {est:.2e}, "
                f"error (4.5) {err:.2e}, status {res.status}")
        print(what)
        status = str(res.status)
    else:
        assert isinstance(res, RankResult)
        ok, what, status = True, "", None
    agree(ok, what)
    status = comm.bcast(status, root=0)
    agree(str(res.status) == status == "converged", f"status {res.status}")


def test_rank_results_hold_the_owned_blocks(comm, agree):
    res = mkgrid.solve(1, n=32, tol=1e-9, backend="petsc")
    parts = comm.gather((res.slices, res.vertices, res.potential) if comm.rank else None, root=0)
    ok = True
    if comm.rank == 0:
        for part in parts[1:]:
            slices, vertices, potential = part
            ok &= bool(np.allclose(vertices, res.vertices[slices], rtol=0, atol=1e-14))
            ok &= bool(np.allclose(potential, res.potential[slices], rtol=0, atol=1e-13))
    agree(ok, "the owned blocks of the other ranks are the gathered result's")


def _level(grid, density=None):
    from mkgrid.solvers.driver import _bind, _normalised

    density = (1 if grid.dim == 2 else 4) if density is None else density
    unit, _ = _normalised(_bind(density, grid))
    return Level(grid, unit, NewtonOptions(tol=1e-8), Timer(), _comm()), unit


def _comm():
    from mkgrid.distributed.petsc import comm_world

    return comm_world()


def _field(grid, seed=0):
    return np.random.default_rng(seed).standard_normal(grid.shape)


@pytest.mark.parametrize("cells", [(16, 16), (12, 10, 9)])
def test_owned_values_and_matrix_rows_equal_serial(cells, comm, agree):
    """The decomposition on PETSc's blocks: owned values and the assembled PETSc matrix (K x against the serial
    K x) equal the serial Problem's on the whole grid."""
    grid = Grid(cells)
    level, unit = _level(grid, 4 if grid.dim == 3 else 1)
    v = 0.02 * grid.cell_size**2 * _field(grid, 1)
    serial = Problem(grid, unit, average=True)
    st = serial.evaluate(v)
    K, _ = serial.newton_matrices(st, shift=1e-3)
    M = serial.matrix(st, drift=True, shift=1e-3)  # the monotone matrix, a different one from K
    b = level.block
    local = level.evaluate(np.ascontiguousarray(v[b.global_slices]))
    ok = np.array_equal(local.value, st.value[b.global_slices])
    k, _ = level.problem.newton_matrices(local.state, shift=1e-3)
    m = level.problem.matrix(local.state, drift=True, shift=1e-3)
    level.solver.set_matrices(k, m)
    x = _field(grid, 2)
    errs = []
    for mine, ref in ((level.solver.K, K), (level.solver.M, M)):  # both PETSc matrices (each its own COO)
        X, Y = level.dm.global_vec(np.ascontiguousarray(x[b.global_slices])), level.dm.global_vec()
        mine.mult(X, Y)
        Ax = (ref @ x.reshape(-1)).reshape(grid.shape)[b.global_slices]
        errs.append(float(np.abs(Y.getArray(readonly=True).reshape(b.shape) - Ax).max()) / float(np.abs(Ax).max()))
    agree(ok and max(errs) <= 1e-13, f"values equal {ok}, K x and M x differ by {errs}")
    level.destroy()


def test_reductions(comm, agree):
    grid = Grid((20, 13))
    level, _ = _level(grid)
    x = _field(grid, 3)
    own = x[level.block.global_slices]
    checks = [
        (level.sum(own), x.sum()), (level.mean(own), x.mean()), (level.max_abs(own), np.abs(x).max()),
        (level.rms(own), np.sqrt(np.mean(x * x))),
    ]
    agree(all(abs(a - b) <= 1e-12 * max(1.0, abs(b)) for a, b in checks), str(checks))
    agree(level.any(comm.rank == comm.size - 1) and not level.any(False))
    level.destroy()


def test_gather_box_and_refinement(comm, agree):
    coarse_grid, fine_grid = Grid((16, 8, 10)), Grid((32, 16, 10))
    coarse, _ = _level(coarse_grid)
    fine, _ = _level(fine_grid)
    v = _field(coarse_grid, 4)
    b = coarse.block
    lo, hi = (1, 0, 2), (9, 5, 11)
    box = coarse.dm.gather_box(np.ascontiguousarray(v[b.global_slices]), lo, hi)
    ok = np.array_equal(box, v[1:9, 0:5, 2:11])
    mine = _refined(coarse, np.ascontiguousarray(v[b.global_slices]), fine, (0, 1))
    ref = refine_cubic(v, axes=(0, 1))[fine.block.global_slices]
    err = float(np.abs(mine - ref).max())
    agree(ok and err <= 1e-14, f"box {ok}, refinement {err:.2e}")
    coarse.destroy()
    fine.destroy()


@pytest.mark.parametrize("kwargs", [{"method": "thesis"}, {"continuation": True}, {"linear_solver": "multigrid"}])
def test_unsupported_options_refused_on_every_rank(kwargs, agree):
    with pytest.raises(InputError, match="not supported with backend='petsc'"):
        mkgrid.solve(1, n=16, backend="petsc", **kwargs)
    agree(True)


def test_bad_density_fails_on_every_rank(agree):
    with pytest.raises(InputError):
        mkgrid.solve("1 + ", n=16, backend="petsc")
    agree(True)


def test_policy_method(comm, agree):
    res = mkgrid.solve(1, n=32, method="policy", tol=1e-9, backend="petsc")
    if comm.rank == 0:
        ref = mkgrid.solve(1, n=32, method="policy", tol=1e-9)
        diff = float(np.abs(res.vertices - ref.vertices).max())
        agree(res.converged and diff <= 1e-7, f"policy: {diff:.2e}")
    else:
        agree(True)


def test_cli_rank0_writes_every_rank_same_exit_code(comm, agree, tmp_path):
    out = comm.bcast(str(tmp_path / "out") if comm.rank == 0 else None, root=0)
    code = main(["solve", "--example", "1", "--n", "32", "--backend", "petsc", "--out", out, "--no-plots",
                 "--quiet"])
    codes = comm.allgather(code)
    ok = codes == [0] * comm.size
    if comm.rank == 0:
        report = json.loads((tmp_path / "out" / "report.json").read_text())
        ok &= report["status"] == "converged" and report["cells"] == [32, 32]
    agree(ok, f"exit codes {codes}")
    bad = main(["solve", "--example", "1", "--n", "16", "--backend", "petsc", "--method", "thesis", "--out", out,
                "--no-plots"])
    agree(comm.allgather(bad) == [1] * comm.size)
