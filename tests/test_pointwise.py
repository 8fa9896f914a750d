"""Chunked, threaded evaluation of densities on large point sets (mkgrid._pointwise) and the chunked
finite-difference gradient (mkgrid.averaging.extended_gradient)."""

import os
import threading
import time
import tracemalloc
import warnings

import numpy as np
import pytest

from mkgrid import _pointwise
from mkgrid.averaging import extended_gradient
from mkgrid.density import Density, as_density
from mkgrid.errors import InputError
from mkgrid.examples import _spiral, example
from mkgrid.sources import from_array

LARGE = 3 * _pointwise.THRESHOLD + 1234  # several chunks, the last one short


def _numba_threads() -> int:
    try:
        import numba
    except ImportError:  # pragma: no cover - numba is a dependency
        return os.cpu_count() or 1
    return numba.get_num_threads()


def _one_call(density: Density) -> Density:
    """The same density, evaluated in one call."""
    out = density._copy()
    out.thread_safe = False
    return out


class _Counting:
    """A pointwise function that counts its calls and records the threads it ran on."""

    def __init__(self, fn, pause: float = 0.0):
        self.fn, self.pause = fn, pause
        self.calls, self.sizes, self.threads = 0, [], set()
        self.lock = threading.Lock()

    def __call__(self, *coords):
        with self.lock:
            self.calls += 1
            self.sizes.append(coords[0].size)
            self.threads.add(threading.get_ident())
        if self.pause:
            time.sleep(self.pause)  # releases the GIL: another thread can take the next chunk
        return self.fn(*coords)


def test_example_density_chunked_is_bit_identical():
    dens = example(6).density.on_box(((0.0, 1.0),) * 3)._copy(scale=0.7)  # a copy, scaled: the flag is kept
    assert dens.thread_safe
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.1, 1.1, size=(2, LARGE // 2, 3))  # (..., d): strided columns, several leading axes
    whole = _one_call(dens)(points)
    chunked = dens(points)
    assert chunked.shape == points.shape[:-1]
    assert np.array_equal(chunked, whole)
    # the same function, counted: it was called in chunks
    counting = _Counting(_spiral)
    counted = Density(counting, 3, scale=dens.scale, thread_safe=True)
    assert np.array_equal(counted(points), whole)
    assert counting.calls == -(-points[..., 0].size // _pointwise.CHUNK)
    assert max(counting.sizes) == _pointwise.CHUNK


def test_expression_density_chunked_is_bit_identical():
    dens = as_density("exp(-((x-0.5)**2 + (y-0.3)**2)/0.01) + 0.1 + sin(7*x*y)**2 + (x > 0.5)", 2)
    assert dens.thread_safe
    rng = np.random.default_rng(1)
    x, y = rng.random((2, 500, LARGE // 500 + 1))  # N-d coordinate arrays, evaluated through evaluate(x, y)
    assert np.array_equal(dens.evaluate(x, y), _one_call(dens).evaluate(x, y))
    # a constant expression returns one number for each chunk
    one = as_density("2", 2)
    assert np.array_equal(one.evaluate(x, y), _one_call(one).evaluate(x, y))


def test_sampled_density_chunked_is_bit_identical():
    rng = np.random.default_rng(2)
    dens = from_array(1.0 + rng.random((9, 11, 7)), box=((0.0, 2.0), (-1.0, 1.0), (0.0, 1.0)))
    assert dens.thread_safe
    points = rng.uniform(-0.2, 2.2, size=(LARGE, 3))  # outside the box too: clamped
    assert np.array_equal(dens(points), _one_call(dens)(points))
    # its exact gradient (the spline's), reflected outside the box
    assert np.array_equal(extended_gradient(dens, points, 1e-3), extended_gradient(_one_call(dens), points, 1e-3))


def test_not_thread_safe_callable_is_called_once():
    counting = _Counting(lambda x, y, z: 1.0 + x * y + z)
    dens = Density(counting, 3)
    assert not dens.thread_safe
    points = np.random.default_rng(3).random((LARGE, 3))
    dens(points)
    assert counting.calls == 1 and counting.sizes == [LARGE]
    dens.normalized()(points)  # the flag and the single call survive the copies
    assert counting.calls > 2 and counting.sizes[-1] == LARGE


def test_small_calls_are_one_call_even_when_thread_safe():
    counting = _Counting(lambda x, y: 1.0 + x * y)
    dens = Density(counting, 2, thread_safe=True)
    dens(np.random.default_rng(4).random((_pointwise.THRESHOLD - 1, 2)))
    assert counting.calls == 1


@pytest.mark.skipif(min(os.cpu_count() or 1, _numba_threads()) < 2, reason="one core: no threads to use")
def test_threads_are_used_for_thread_safe_density():
    counting = _Counting(lambda x, y: 1.0 + x / (y - y), pause=0.002)
    dens = Density(counting, 2, thread_safe=True)
    x = np.random.default_rng(5).random((2, 16 * _pointwise.CHUNK))
    with warnings.catch_warnings():
        # process-wide: a worker thread without the caller's np.errstate would warn of the division by zero
        warnings.simplefilter("error")
        values = dens.evaluate(x[0], x[1])
    with np.errstate(all="ignore"):
        assert np.array_equal(values, 1.0 + x[0] / (x[1] - x[1]), equal_nan=True)
    assert len(counting.threads) >= 2
    assert counting.calls == 16


def test_single_threaded_solves_keep_one_thread():
    from mkgrid._evaluate import single_threaded

    counting = _Counting(lambda x, y: 1.0 + x * y, pause=0.002)
    dens = Density(counting, 2, thread_safe=True)
    x = np.random.default_rng(6).random((8 * _pointwise.CHUNK, 2))
    with single_threaded(0):
        dens(x)
    assert counting.threads == {threading.get_ident()}
    assert counting.calls == 8  # still in cache-sized chunks


def test_failing_chunk_is_one_line_input_error():
    def fn(x, y):
        if x.max() > 0.999:
            raise ValueError("no good\n   at all")
        return 1.0 + x * y

    points = np.random.default_rng(7).random((LARGE, 2))
    points[-1, 0] = 1.0  # only the last chunk fails
    messages = []
    for safe in (False, True):
        with pytest.raises(InputError) as info:
            Density(fn, 2, name="bad", thread_safe=safe)(points)
        messages.append(str(info.value))
        assert info.value.__cause__ is None and info.value.__suppress_context__
    assert messages[0] == messages[1]
    assert "\n" not in messages[1]
    assert messages[1].startswith("density 'bad' failed when evaluated (ValueError: no good at all)")


def test_input_error_of_a_chunk_passes_unchanged():
    def fn(x, y):
        raise InputError("my own message")

    with pytest.raises(InputError, match="^my own message$"):
        Density(fn, 2, thread_safe=True)(np.zeros((LARGE, 2)))


def test_chunks_get_read_only_coordinates():
    def fn(x, y):
        x[0] = 5.0
        return 1.0 + y

    points = np.random.default_rng(8).random((LARGE, 2))
    before = points.copy()
    with pytest.raises(InputError, match="assignment destination is read-only"):
        Density(fn, 2, thread_safe=True)(points)
    assert np.array_equal(points, before)


# -- the finite-difference gradient ----------------------------------------------------------------------------


def _reference_gradient(density: Density, points: np.ndarray, step) -> np.ndarray:
    """The documented extended gradient, written out: reflect into the box, central differences inside it,
    one-sided within ``step`` of a face, the sign flipped per reflection."""
    lo = np.array([a for a, _ in density.domain])
    hi = np.array([b for _, b in density.domain])
    d = points.shape[-1]
    steps = np.broadcast_to(np.asarray(step, dtype=float), (d,))
    t = (points - lo) / (hi - lo)
    m = np.mod(t, 2.0)
    in_box = (points >= lo) & (points <= hi)
    # points all in the box are taken as they are (the reflection of a point inside may round it)
    inside = points if in_box.all() else lo + (hi - lo) * np.where(m > 1.0, 2.0 - m, m)
    sign = np.where(in_box | (np.mod(np.floor(t), 2.0) == 0.0), 1.0, -1.0)
    one_call = _one_call(density)
    out = np.empty(points.shape)
    for k in range(d):
        up, down = inside.copy(), inside.copy()
        up[..., k] = np.minimum(inside[..., k] + steps[k], hi[k])
        down[..., k] = np.maximum(inside[..., k] - steps[k], lo[k])
        out[..., k] = (one_call(up) - one_call(down)) / (up[..., k] - down[..., k])
    return sign * out


@pytest.mark.parametrize("safe", [True, False])
def test_extended_gradient_matches_reference(safe):
    dens = Density(_spiral, 3, box=((0.0, 2.0), (-1.0, 1.0), (0.0, 0.5)), thread_safe=safe)
    assert not dens.has_gradient
    rng = np.random.default_rng(9)
    lo, hi = np.array([0.0, -1.0, 0.0]), np.array([2.0, 1.0, 0.5])
    points = lo + (hi - lo) * rng.uniform(-0.3, 1.3, size=(LARGE // 3, 3))
    points[:50] = np.clip(points[:50], lo, hi)  # on the faces
    step = np.array([1e-3, 2e-3, 5e-4])
    assert np.array_equal(extended_gradient(dens, points, step), _reference_gradient(dens, points, step))
    inner = np.clip(points, lo, hi)  # all inside: no reflection
    assert np.array_equal(extended_gradient(dens, inner, 1e-3), _reference_gradient(dens, inner, 1e-3))


def test_extended_gradient_grid_shaped_2d():
    dens = example(3).density
    dens = Density(dens.function, 2, thread_safe=True)  # without its exact gradient
    n = 300
    axis = np.linspace(-0.05, 1.05, n)
    points = np.stack(np.meshgrid(axis, axis, indexing="ij"), axis=-1)
    got = extended_gradient(dens, points, 1.0 / 1024)
    assert got.shape == points.shape
    assert np.array_equal(got, _reference_gradient(dens, points, 1.0 / 1024))


@pytest.mark.parametrize("number", [5, 6])
def test_exact_gradient_chunked_is_bit_identical(number):
    dens = example(number).density
    assert dens.has_gradient and dens.thread_safe
    rng = np.random.default_rng(11)
    calls = []

    def gradient(p):
        calls.append(p.shape)
        return dens._gradient(p)

    counted = Density(dens.function, 3, gradient=gradient, thread_safe=True)
    for points in (rng.random((LARGE, 3)), rng.uniform(-0.5, 1.5, size=(LARGE, 3))):  # reflected too
        whole = extended_gradient(_one_call(dens), points, 1e-3)
        assert np.array_equal(extended_gradient(dens, points, 1e-3), whole)
        calls.clear()
        assert np.array_equal(extended_gradient(counted, points, 1e-3), whole)
        assert len(calls) == -(-LARGE // _pointwise.CHUNK)


@pytest.mark.parametrize("safe", [True, False])
def test_extended_gradient_memory_is_bounded(safe):
    dens = Density(_spiral, 3, thread_safe=safe)
    n = 1_000_000
    points = np.random.default_rng(10).random((n, 3))
    tracemalloc.start()
    try:
        grad = extended_gradient(dens, points, 1e-4)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert grad.shape == (n, 3)
    # the result is 24 bytes per point; all 2d shifted copies at once were 144 (and their values 48 more)
    assert peak < 40 * n, f"peak {peak / n:.1f} bytes per point"
