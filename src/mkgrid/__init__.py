"""mkgrid: adaptive grids by Monge-Kantorovich optimal transport.

Quick use::

    import mkgrid
    result = mkgrid.solve(1, n=80)          # thesis Example 1
    result.vertices                         # (81, 81, 2) new grid
    result.diagnostics.error                # equidistribution error (4.5)
"""

import logging

from .density import Density
from .errors import (
    ConvergenceWarning,
    DataWarning,
    FoldedMapWarning,
    InputError,
    MassQuadratureWarning,
    PoorQualityWarning,
    RefusedOutputError,
    UnderResolvedWarning,
)
from .examples import EXAMPLES, exact_map, example
from .grid import Grid
from .move import move_mesh
from .solvers import EXIT_CODES, METHODS, GridResult, NewtonOptions, Status, ThesisOptions, follow, solve

__version__ = "0.1.0"

# a library's loggers stay silent until the application configures logging (without a handler Python's last-resort
# handler would print every warning-level record to stderr); the CLI adds its own handler
logging.getLogger(__name__).addHandler(logging.NullHandler())

#: submodules loaded on first use (``mkgrid.monitors.arc_length`` after ``import mkgrid``)
_LAZY = ("monitors", "sources", "mapping", "meshes", "quality", "io", "plot")


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module 'mkgrid' has no attribute {name!r}")

__all__ = ["solve", "follow", "GridResult", "NewtonOptions", "ThesisOptions", "METHODS", "Status", "EXIT_CODES",
           "Density", "Grid", "example", "EXAMPLES", "exact_map", "InputError", "MassQuadratureWarning",
           "ConvergenceWarning", "UnderResolvedWarning", "PoorQualityWarning", "FoldedMapWarning",
           "DataWarning", "RefusedOutputError", "move_mesh", "monitors"]
