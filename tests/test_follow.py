"""mkgrid.follow: one result per density, warm-started, equal to cold solves up to the tolerance."""

import warnings

import numpy as np
import pytest

import mkgrid
from mkgrid.errors import InputError


def _bump(t):
    cx, cy = 0.35 + 0.3 * t, 0.5 + 0.1 * np.sin(2 * np.pi * t)
    return lambda x, y: 1 + 4 * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / 0.02)


@pytest.fixture(scope="module")
def moving():
    frames = [_bump(k / 19) for k in range(20)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cold = [mkgrid.solve(f, n=32, tol=1e-9) for f in frames]
        warm = list(mkgrid.follow(frames, n=32, tol=1e-9))
    return cold, warm


def test_one_converged_result_per_frame_equal_to_cold_solves(moving):
    cold, warm = moving
    assert len(warm) == len(cold) == 20
    for c, w in zip(cold, warm):
        assert w.converged and w.status == "converged"
        # both met the residual tolerance 1e-9: the grids agree far below the discretisation error
        assert np.abs(c.vertices - w.vertices).max() < 1e-5
        assert w.estimated_error == pytest.approx(c.estimated_error, rel=0.05)
        assert w.timings["fine_iterations"] <= w.timings["wall_time"]


def test_extrapolated_warm_starts_need_no_more_fine_iterations(moving):
    """From the extrapolated guess the fine grid needs no more Newton iterations than a cold solve from its
    coarse-to-fine start (which also solves every coarser level) or than from the last frame alone, and it
    starts closer: its first fine-grid residual is smaller than the last frame's (measured at 20 frames: 3.0
    iterations each with the exact Newton matrix; 3.0, 3.0 and 4.0 with the monotone one)."""
    cold, warm = moving
    frames = [_bump(k / 19) for k in range(20)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        last = list(mkgrid.follow(frames, n=32, tol=1e-9, extrapolate=False))
    mean = {name: np.mean([r.iterations for r in runs[2:]]) for name, runs in
            (("cold", cold), ("warm", warm), ("last", last))}
    assert mean["warm"] <= mean["cold"] and mean["warm"] <= mean["last"], mean
    start = {name: np.mean([[h for h in r.history if h.grid_n == 32][0].residual for r in runs[2:]])
             for name, runs in (("warm", warm), ("last", last))}
    # both guesses carry the two-grid correction (below), which removes most of what the extrapolation removes
    assert start["warm"] < start["last"], start
    # a frame that repeats the previous density starts at the solution
    same = list(mkgrid.follow([_bump(0.3)] * 3, n=16, tol=1e-9))
    assert same[2].iterations <= 1 and np.abs(same[2].vertices - same[0].vertices).max() < 1e-8


def test_two_grid_correction_starts_the_fine_grid_closer(moving, monkeypatch):
    """The estimate's grid is solved first and the interpolated change it made to its guess corrects the fine
    guess: the first fine residual falls to at most half of the plain extrapolation's (measured at 20 frames,
    32^2, tol 1e-9: 0.24 of it, 2.6 fine iterations a frame against 3.0) and no more fine iterations are
    needed; the grids are those of the cold solves."""
    import importlib

    follow_module = importlib.import_module("mkgrid.solvers.follow")
    cold, warm = moving
    frames = [_bump(k / 19) for k in range(20)]
    monkeypatch.setattr(follow_module, "_corrected", lambda guess, coarse_guess, coarse_solution, axes: guess)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = list(mkgrid.follow(frames, n=32, tol=1e-9))
    start = {name: np.mean([[h for h in r.history if h.grid_n == 32][0].residual for r in runs[2:]])
             for name, runs in (("corrected", warm), ("plain", plain))}
    assert start["corrected"] < 0.5 * start["plain"], start
    assert np.mean([r.iterations for r in warm[2:]]) <= np.mean([r.iterations for r in plain[2:]])
    for c, w in zip(cold, warm):
        assert np.abs(c.vertices - w.vertices).max() < 1e-5


def test_corrected_guess_is_the_interpolated_coarse_change():
    """_corrected adds the cubic interpolation of (coarse solution - coarse guess): exact for a cubic change."""
    import importlib

    from mkgrid.grid import Grid

    follow_module = importlib.import_module("mkgrid.solvers.follow")
    fine, coarse = Grid(8, 2), Grid(4, 2)
    change = lambda p: (p[..., 0] - 0.5) ** 3 + 0.5 * p[..., 1] ** 2  # noqa: E731
    guess = np.zeros(fine.shape)
    out = follow_module._corrected(guess, np.zeros(coarse.shape), change(coarse.points), (0, 1))
    # interior midpoints two or more cells from the boundary: exact for cubics
    np.testing.assert_allclose(out[2:-2, 2:-2], change(fine.points)[2:-2, 2:-2], rtol=0, atol=1e-14)
    np.testing.assert_array_equal(out[::2, ::2], change(coarse.points))


def test_follow_is_lazy_and_accepts_any_density_kind():
    seen = []

    def frames():
        for k, f in enumerate(["1 + x", lambda x, y: 1 + x, mkgrid.Density(lambda x, y: 1 + x, 2)]):
            seen.append(k)
            yield f

    it = mkgrid.follow(frames(), n=16)
    first = next(it)
    assert seen == [0] and first.converged
    rest = list(it)
    assert seen == [0, 1, 2] and all(r.converged for r in rest)
    for r in rest:  # the same density three ways: the same grid
        assert np.abs(r.vertices - first.vertices).max() < 1e-5


def test_empty_input_yields_nothing():
    assert list(mkgrid.follow([], n=16)) == []


def test_bad_frames_and_options_are_named():
    with pytest.raises(InputError, match="follow supports method 'newton' or 'policy'"):
        list(mkgrid.follow(["1 + x"], n=8, method="thesis"))
    with pytest.raises(InputError, match=r"frame 1: .*not positive"):
        list(mkgrid.follow(["1 + x", "x - 0.5"], n=8))
    with pytest.raises(InputError, match=r"frame 1: .*3-D but dim=2"):
        list(mkgrid.follow(["1 + x", mkgrid.Density(lambda x, y, z: 1 + x, 3)], n=8))
    with pytest.raises(InputError, match="unknown option"):
        list(mkgrid.follow(["1 + x"], n=8, bogus=1))


def test_arguments_are_checked_when_follow_is_called():
    # a generator would check nothing before its first frame: these fail at the call, before any iteration
    cases = [
        (lambda: mkgrid.follow([], n=-5), "n must be at least 2"),
        (lambda: mkgrid.follow(["1 + x"], n=(16,)), r"n must be one integer or one per axis .*n=\(16,\)"),
        (lambda: mkgrid.follow([], n=8, bogus=1), "unknown option bogus"),
        (lambda: mkgrid.follow("1 + x", n=8), "densities must be an iterable .*got one expression string"),
        (lambda: mkgrid.follow(5, n=8), "densities must be an iterable .*got 5"),
        (lambda: mkgrid.follow(mkgrid.Density(lambda x, y: 1 + x, 2), n=8), "densities must be an iterable"),
        (lambda: mkgrid.follow([], n=8, extrapolate="yes"), "extrapolate must be True or False"),
    ]
    for call, words in cases:
        with pytest.raises(InputError, match=words):
            call()


def test_poor_quality_warnings_point_at_the_callers_line():
    # the thin diagonal layer of tests/test_result_meshes.py: angles below 5 degrees
    expr = "1 + 1000*exp(-(x-y)**2/0.002)"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        list(mkgrid.follow([expr], n=32))
        mkgrid.solve(expr, n=32)
    poor = [w for w in caught if issubclass(w.category, mkgrid.PoorQualityWarning)]
    assert len(poor) == 2 and all(w.filename == __file__ for w in poor), [w.filename for w in poor]
