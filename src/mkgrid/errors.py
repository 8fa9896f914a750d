"""Exceptions and warnings raised by mkgrid."""

__all__ = ["InputError", "MassQuadratureWarning", "ConvergenceWarning", "UnderResolvedWarning", "PoorQualityWarning",
           "RefusedOutputError", "FoldedMapWarning", "DataWarning"]


class InputError(ValueError):
    """Bad user input: the message names the parameter, the value and the place."""


class MassQuadratureWarning(UserWarning):
    """The density's mass could not be computed to the requested accuracy."""


class ConvergenceWarning(UserWarning):
    """A solver stopped before meeting its tolerance."""


class UnderResolvedWarning(UserWarning):
    """The estimated vertex error is large against the cell size: the density has features the grid does not resolve."""


class PoorQualityWarning(UserWarning):
    """The grid is valid (untangled, inside the box) but has cells of poor shape (an angle below 5 degrees)."""


class RefusedOutputError(Exception):
    """An output that would be wrong is refused (a moved mesh with inverted elements); the CLI exits with 3."""


class FoldedMapWarning(UserWarning):
    """The interpolated map is not one-to-one: its Jacobian determinant is not positive on the whole box."""


class DataWarning(UserWarning):
    """Data that give a density other than the one probably meant (a floor at or above every sample: a constant)."""
