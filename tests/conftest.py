"""Shared fixtures: small solved grids, computed once per test session."""

import pytest

import mkgrid


@pytest.fixture(scope="session")
def result2():
    """Example 1 on 12 x 12 cells."""
    return mkgrid.solve(1, n=12)


@pytest.fixture(scope="session")
def result3():
    """Example 4 on 5 x 5 x 5 cells."""
    return mkgrid.solve(4, n=5)


@pytest.fixture(scope="session", autouse=True)
def _compiled_kernels():
    """Load the compiled kernels (on a fresh clone: compile them, minutes) once before any test, as a solve's
    start-up does, so that the first test to solve does not carry the compiler's minutes."""
    from mkgrid.solvers.driver import _startup

    _startup()
