"""Why a solve stopped: its status, in the style of PETSc's SNES converged/diverged reasons.

A result is :attr:`Status.CONVERGED` only when the grid is usable: the
residual met the tolerance, no cell is tangled, every vertex lies in the box and
nothing is NaN.  Every other outcome has its own status, and the command line
its own exit code (:data:`EXIT_CODES`), so that scripts can tell them apart.
"""

from __future__ import annotations

from enum import Enum

__all__ = ["Status", "EXIT_CODES", "exit_code"]


class Status(str, Enum):
    """The outcome of a solve; compares equal to its string value (``Status.CONVERGED == "converged"``)."""

    #: residual at most tol, grid untangled, inside the box, finite
    CONVERGED = "converged"
    #: the iteration limit was reached while the residual still decreased
    MAX_ITERATIONS = "max_iterations"
    #: the residual stopped decreasing (no progress over several iterations)
    STAGNATED = "stagnated"
    #: the residual grew without bound or became NaN
    DIVERGED = "diverged"
    #: a linear solve failed (did not converge, or produced non-finite values)
    LINEAR_SOLVER_FAILED = "linear_solver_failed"
    #: backtracking found no step that decreases the residual
    LINE_SEARCH_FAILED = "line_search_failed"
    #: the residual met the tolerance but some cell is tangled (inverted)
    TANGLED = "tangled"
    #: the residual met the tolerance but some vertex lies outside the box
    LEFT_BOX = "left_box"

    def __str__(self) -> str:
        return self.value

    @property
    def exit_code(self) -> int:
        """The command line's exit status for this outcome (:data:`EXIT_CODES`)."""
        return EXIT_CODES[self]


#: exit status of ``mkgrid solve`` per outcome; 1 is bad input, 2 a usage error,
#: 3 is kept for refused outputs, 130/143 for SIGINT/SIGTERM
EXIT_CODES = {
    Status.CONVERGED: 0,
    Status.MAX_ITERATIONS: 4,
    Status.STAGNATED: 5,
    Status.DIVERGED: 6,
    Status.LINEAR_SOLVER_FAILED: 7,
    Status.LINE_SEARCH_FAILED: 8,
    Status.TANGLED: 9,
    Status.LEFT_BOX: 10,
}


def exit_code(status) -> int:
    """Exit status of ``status`` (a :class:`Status` or its string value)."""
    return EXIT_CODES[Status(status)]
