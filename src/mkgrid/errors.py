"""Exceptions and warnings raised by mkgrid."""

__all__ = ["InputError", "MassQuadratureWarning", "ConvergenceWarning"]


class InputError(ValueError):
    """Bad user input: the message names the parameter, the value and the place."""


class MassQuadratureWarning(UserWarning):
    """The density's mass could not be computed to the requested accuracy."""


class ConvergenceWarning(UserWarning):
    """A solver stopped before meeting its tolerance."""
