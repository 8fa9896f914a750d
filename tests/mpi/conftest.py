"""The MPI tests: run by ``make test-mpi`` (under ``mpiexec -n 1`` and ``-n 2``, with ``MKGRID_MPI_TESTS=1``),
never collected by the default ``make test``; skipped where petsc4py or mpi4py is missing.

Every rank runs every test; the checks compare on rank 0 and broadcast the verdict, so that all ranks pass or
fail together (a rank that failed alone would leave the others waiting in a collective)."""

import os
from pathlib import Path

import pytest

if not os.environ.get("MKGRID_MPI_TESTS"):
    collect_ignore_glob = ["test_*.py"]


def pytest_configure(config):
    """One temporary folder per rank: the ranks of one run would otherwise share, and clean, pytest's."""
    rank = os.environ.get("OMPI_COMM_WORLD_RANK") or os.environ.get("PMI_RANK")
    if rank is not None and config.option.basetemp is None:
        import tempfile

        config.option.basetemp = tempfile.mkdtemp(prefix=f"mkgrid-mpi-rank{rank}-")


def pytest_collection_modifyitems(config, items):
    """Skip this folder's tests where petsc4py or mpi4py is missing -- only this folder's: the hook sees every
    collected item, and marking them all once skipped the whole default suite on a machine without PETSc."""
    from mkgrid._optional import available

    if not (available("petsc4py") and available("mpi4py")):
        skip = pytest.mark.skip(reason="petsc4py and mpi4py are needed: make setup-mpi")
        here = Path(__file__).resolve().parent
        for item in items:
            if here in Path(str(item.path)).resolve().parents:
                item.add_marker(skip)


@pytest.fixture(scope="session")
def comm():
    from mkgrid.distributed.petsc import comm_world

    return comm_world()


@pytest.fixture(scope="session")
def agree(comm):
    """``agree(ok, what)``: assert on every rank that ``ok`` holds on every rank."""

    def check(ok, what=""):
        verdicts = comm.allgather((bool(ok), what))
        bad = [(r, w) for r, (o, w) in enumerate(verdicts) if not o]
        assert not bad, f"failed on ranks {bad}"

    return check
