"""Property-based tests (hypothesis): random smooth densities give usable grids; symmetric densities, symmetric
grids."""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import mkgrid

_SETTINGS = dict(max_examples=12, deadline=None, derandomize=True,
                 suppress_health_check=[HealthCheck.too_slow])

bump = st.tuples(
    st.floats(0.0, 99.0),            # amplitude: contrast at most 100
    st.floats(0.1, 0.9), st.floats(0.1, 0.9),   # centre
    st.floats(0.005, 0.05),          # variance
)


def _gaussians(bumps):
    def density(x, y):
        out = 1.0 + 0.0 * x
        for a, cx, cy, s2 in bumps:
            out = out + a * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s2))
        return out
    return density


def _corners_positive(V):
    a, b, c, d = V[:-1, :-1], V[1:, :-1], V[1:, 1:], V[:-1, 1:]
    for p, q, s in ((a, b, d), (b, c, a), (c, d, b), (d, a, c)):
        e1, e2 = q - p, s - p
        if not np.all(e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0] > 0):
            return False
    return True


@settings(**_SETTINGS)
@given(st.lists(bump, min_size=1, max_size=3))
def test_sums_of_gaussians_converge_untangled_inside_the_box(bumps):
    r = mkgrid.solve(_gaussians(bumps), n=32)
    assert r.converged, r.message
    V = r.vertices
    assert np.all((V >= -1e-12) & (V <= 1 + 1e-12))
    assert _corners_positive(V)
    # every such grid has an estimate, and is flagged where it exceeds a quarter cell (contrast 100 near a face
    # can reach a cell at n = 32: bumps=[(47, 0.125, 0.5, 0.03125)] * 2 gives 1.004 cells, also before issue 8)
    assert r.estimated_error is not None and r.estimated_error >= 0
    assert r.under_resolved == (r.estimated_error > 0.25 / 32)


@settings(**_SETTINGS)
@given(st.lists(bump, min_size=1, max_size=2))
def test_mirror_symmetric_densities_give_mirror_symmetric_grids(bumps):
    g = _gaussians(bumps)
    r = mkgrid.solve(lambda x, y: g(x, y) + g(1 - x, y), n=16, tol=1e-11)
    assert r.converged, r.message
    V = r.vertices
    mirrored = V[::-1, :, :].copy()
    mirrored[..., 0] = 1 - mirrored[..., 0]
    assert np.abs(V - mirrored).max() < 1e-8


@settings(**_SETTINGS)
@given(st.lists(bump, min_size=1, max_size=2))
def test_diagonal_symmetric_densities_give_transposed_grids(bumps):
    g = _gaussians(bumps)
    r = mkgrid.solve(lambda x, y: g(x, y) + g(y, x), n=16, tol=1e-11)
    assert r.converged, r.message
    V = r.vertices
    transposed = np.swapaxes(V, 0, 1)[..., ::-1]
    assert np.abs(V - transposed).max() < 1e-8
