"""Following a moving density (issue 7): 50 frames of a moving bump at 64², cold solves against mkgrid.follow.

Run: ``python benchmarks/follow.py [--cpu]`` (prints JSON; ``--cpu``: every timing in CPU time of this process);
``benchmarks/run.py --full`` runs it in a subprocess and
renders the table in BENCHMARKS.md.  Both sides run in this one process, one after the other, after a warm-up
solve (start-up excluded from both).  Every warm frame is checked against its cold solve (max vertex difference).

Also measured here: the map as an object (``result.map`` / ``inverse_map`` on 10^6 points, issue 8).
"""

from __future__ import annotations

import json
import sys
import time
import warnings

import numpy as np

FRAMES = 50
N = 64


def bump(t: float):
    cx, cy = 0.3 + 0.4 * t, 0.5 + 0.2 * np.sin(2 * np.pi * t)
    return lambda x, y: 1 + 5 * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / 0.01)


def follow_case(frames: int = FRAMES, n: int = N) -> dict:
    import mkgrid

    densities = [bump(k / (frames - 1)) for k in range(frames)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mkgrid.solve(densities[0], n=n)  # start-up: imports, compiled kernels
        t0 = time.perf_counter()
        cold = [mkgrid.solve(d, n=n) for d in densities]
        t_cold = time.perf_counter() - t0
        t0 = time.perf_counter()
        warm = list(mkgrid.follow(densities, n=n))
        t_warm = time.perf_counter() - t0
    later = warm[1:]
    fine = float(np.mean([r.timings["fine_iterations"] for r in later]))
    outside = t_warm / frames - float(np.mean([r.timings["fine_iterations"] for r in warm]))
    return {
        "frames": frames, "n": n,
        "cold_s": t_cold, "follow_s": t_warm, "ratio": t_warm / t_cold,
        "cold_ms_per_frame": 1e3 * t_cold / frames, "follow_ms_per_frame": 1e3 * t_warm / frames,
        "fine_iterations_ms_per_frame": 1e3 * fine,
        "outside_fine_ms_per_frame": 1e3 * outside,
        "normalisation_ms_per_frame": 1e3 * float(np.mean([r.timings["normalisation"] for r in later])),
        "estimate_and_rest_ms_per_frame": 1e3 * float(np.mean([r.timings["wall_time"] - r.timings["fine_iterations"]
                                                               for r in later])),
        "cold_iterations": float(np.mean([r.iterations for r in cold])),
        "follow_iterations": float(np.mean([r.iterations for r in later])),
        "all_converged": all(r.converged for r in cold + warm),
        "max_vertex_difference": float(max(np.abs(a.vertices - b.vertices).max() for a, b in zip(cold, warm))),
    }


def map_case(points: int = 10**6, n: int = 128) -> dict:
    import mkgrid

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = mkgrid.solve(1, n=n)
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 1, (points, 2))
    r.map(x[:10])  # builds the interpolant
    t0 = time.perf_counter()
    y = r.map(x)
    t_map = time.perf_counter() - t0
    t0 = time.perf_counter()
    back = r.inverse_map(y)
    t_inv = time.perf_counter() - t0
    return {"points": points, "n": n, "map_s": t_map, "inverse_s": t_inv,
            "max_round_trip": float(np.abs(back - x).max())}


def main() -> None:
    if "--cpu" in sys.argv[1:]:  # CPU time of this process (a shared machine), as benchmarks/small_grids.py --cpu
        time.perf_counter = time.process_time
    out = {"follow": follow_case(), "map": map_case()}
    json.dump(out, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
