r"""The distributed backend: ``mkgrid.solve(..., backend="petsc")`` under ``mpiexec -n P`` (``docs/scaling.md``).

One DMDA per nested level splits the vertices into blocks, one per rank; each
rank runs the serial, compiled kernels on its block with a ghost layer
(:mod:`~mkgrid.distributed.decomposition`), every global quantity is an MPI
reduction, the Newton step's linear system is solved by PETSc's BiCGSTAB with
PCMG on the DMDA hierarchy (:mod:`~mkgrid.distributed.petsc`), and rank 0
gathers the result (:mod:`~mkgrid.distributed.solve`).

PETSc and MPI are optional: ``pip install 'mkgrid[mpi]'`` (``petsc4py``,
``mpi4py``; from a source checkout ``make setup-mpi``).  Only
:mod:`~mkgrid.distributed.decomposition` works without them.
"""

from __future__ import annotations

from .._optional import available
from ..errors import InputError

__all__ = ["BACKENDS", "BackendUnavailableError", "check_backend", "require_mpi", "distributed_solve", "rank"]

#: the values of ``solve(backend=...)``
BACKENDS = ("serial", "petsc")

#: the modules the ``petsc`` backend needs, all from the ``mpi`` extra
MODULES = ("mpi4py", "petsc4py")


class BackendUnavailableError(InputError, ImportError):
    """``backend="petsc"`` without petsc4py or mpi4py installed: bad input for the CLI (exit 1, one line) and an
    ImportError for Python code."""


def check_backend(backend) -> str:
    """Validate a ``backend`` value (one line naming the parameter and the value)."""
    if not isinstance(backend, str) or backend not in BACKENDS:
        raise InputError(f"backend must be one of {', '.join(map(repr, BACKENDS))}, got {backend!r}")
    return backend


def require_mpi() -> None:
    """Raise :class:`BackendUnavailableError`, naming the extra to install, unless petsc4py and mpi4py import."""
    missing = [m for m in MODULES if not available(m)]
    if missing:
        raise BackendUnavailableError(
            f"backend='petsc' needs {' and '.join(missing)}, which {'is' if len(missing) == 1 else 'are'} not "
            f"installed: pip install 'mkgrid[mpi]' (in a source checkout: make setup-mpi)")


def rank() -> int:
    """This process's rank on ``PETSC_COMM_WORLD`` (0 without MPI installed)."""
    if not all(available(m) for m in MODULES):
        return 0
    from .petsc import comm_world

    return comm_world().rank


def distributed_solve(density=1, *, method: str = "newton", **kwargs):
    """:func:`mkgrid.distributed.solve.distributed_solve`, after refusing what it does not support
    (:func:`~mkgrid.distributed.solve.check_supported`, which needs no PETSc) and :func:`require_mpi`."""
    from .solve import check_supported
    from .solve import distributed_solve as run

    check_supported(method, {k: v for k, v in kwargs.items() if k not in ("n", "dim", "box", "initial_potential")})
    require_mpi()
    return run(density, method=method, **kwargs)
