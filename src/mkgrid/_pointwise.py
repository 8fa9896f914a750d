r"""Pointwise work on large point sets: in cache-sized chunks, on a few threads.

A density is evaluated on millions of points at once (the Gauss points of the
dual-cell averaging, the shifted copies of the finite-difference gradient,
the mass quadrature).  NumPy runs such an expression one ufunc at a time over
the whole array, each pass streaming arrays far larger than the caches
through memory, and on one core.  :func:`map_chunks` splits the points into
ranges of :data:`CHUNK` and hands them to a small persistent thread pool
(NumPy's ufuncs release the GIL); the calling thread works on them too.

Notes
-----
Why chunks of :data:`CHUNK` points: the half-dozen temporaries of a density
such as thesis Example 6's spiral, 128 KiB each, stay in a core's 512 KiB L2
cache.  Measured (one thread, 2-core AMD EPYC): the spiral on 128 K points
10.7 ms in one call, 7.9 ms in chunks of 16 K, 8.0 ms of 32 K, 10.2 ms of
64 K; on 1 M points 84 ms against 65 ms; a Gaussian (two temporaries) gains
nothing and loses nothing.  On two idle cores the chunks take about half that
again (3.2 M points: 0.245 s in one call, 0.11 s).

Why :data:`THRESHOLD`: a hand-off to the pool costs about 25 us and asking
numba for its thread count 11 us; at 64 K points a cheap density (a Gaussian)
takes 0.7 ms, the spiral 5 ms.  Smaller calls, the common case of small grids,
never come here.

How many threads (:func:`threads`): as many as numba's parallel kernels of
the calling thread use, so that a solve that :func:`mkgrid._evaluate.single_threaded`
keeps on one thread (small grids, where a parallel region waits for a
descheduled worker on shared cores) stays on one here too; without numba the
CPU count.  Inside a pool task it is one: a function evaluated there that
itself evaluates a density runs it in its own thread, so that a task never
waits for the pool it runs on.
"""

from __future__ import annotations

import contextvars
import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ._optional import available

__all__ = ["CHUNK", "THRESHOLD", "map_chunks", "threads"]

#: points per chunk: a density's temporaries of this many float64 values (128 KiB each) stay in the L2 cache
CHUNK = 1 << 14

#: calls with fewer points are evaluated in one piece, on the calling thread (no chunks, no pool)
THRESHOLD = 1 << 16

_local = threading.local()  # .worker is True on the pool's threads
_lock = threading.Lock()
_pool: ThreadPoolExecutor | None = None
_pool_size = 0
_numba = None  # the numba module, imported on the first large call


def _forget_pool() -> None:
    # a forked child has the parent's pool object but none of its threads
    global _pool, _pool_size
    _pool, _pool_size = None, 0


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def threads() -> int:
    """Threads for pointwise work started on the calling thread.

    Returns
    -------
    int
        ``numba.get_num_threads()`` where numba is installed (one inside
        :func:`mkgrid._evaluate.single_threaded`), else the CPU count; one on
        the pool's own threads.
    """
    global _numba
    if getattr(_local, "worker", False):
        return 1
    if _numba is None:
        if not available("numba"):
            return max(1, os.cpu_count() or 1)
        import numba

        _numba = numba
    return max(1, int(_numba.get_num_threads()))


def _executor(workers: int) -> ThreadPoolExecutor:
    """The shared pool, with at least ``workers`` threads."""
    global _pool, _pool_size
    with _lock:
        if _pool is None or _pool_size < workers:
            old = _pool
            _pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="mkgrid-pointwise")
            _pool_size = workers
            if old is not None:
                old.shutdown(wait=False)
        return _pool


def map_chunks(task: Callable[[int, int], None], n: int, *, chunk: int = CHUNK, workers: int = 1) -> None:
    """Call ``task(start, stop)`` on consecutive ranges of at most ``chunk`` covering ``range(n)``.

    Parameters
    ----------
    task : callable
        Works on the items ``start:stop`` and keeps its results itself (in a
        preallocated array): the ranges are disjoint, so tasks may write to
        their own slices of one array concurrently.
    n : int
        Number of items.
    chunk : int
        Items per range.
    workers : int
        Threads to use, the calling thread among them; with one (or a single
        range) the ranges run in order on the calling thread.

    Raises
    ------
    Exception
        The exception of the first failing range (lowest ``start``), after
        every range in progress has ended; the other ranges are abandoned.

    Notes
    -----
    The ranges are handed out one at a time from a shared counter, so a
    thread descheduled on a busy machine holds up one range, not a share of
    them.  Every thread runs under a copy of the caller's context and with its
    floating-point error state (``np.errstate``: a context variable in NumPy 2,
    per thread before).
    """
    count = -(-n // chunk) if n > 0 else 0
    workers = min(int(workers), count)
    if workers <= 1:
        for start in range(0, n, chunk):
            task(start, min(start + chunk, n))
        return
    lock = threading.Lock()
    state = {"next": 0, "failed": False}
    errors: list[tuple[int, BaseException]] = []
    errstate = np.geterr()

    def work(in_pool: bool) -> None:
        if in_pool:
            _local.worker = True
        try:
            with np.errstate(**errstate):
                while True:
                    with lock:
                        if state["failed"] or state["next"] >= count:
                            return
                        i = state["next"]
                        state["next"] = i + 1
                    start = i * chunk
                    try:
                        task(start, min(start + chunk, n))
                    except BaseException as exc:  # re-raised on the calling thread
                        with lock:
                            errors.append((start, exc))
                            state["failed"] = True
                        return
        finally:
            if in_pool:
                _local.worker = False

    pool = _executor(workers - 1)
    futures = [pool.submit(contextvars.copy_context().run, work, True) for _ in range(workers - 1)]
    try:
        work(False)
    finally:
        # a task not yet started has nothing left to do; the others are waited for, as their ranges write into
        # the caller's arrays
        for f in futures:
            if not f.cancel():
                f.exception()
    if errors:
        raise min(errors, key=lambda e: e[0])[1]
