"""The numbers behind docs/method.md's sections on boxes and on following a density.

Run: ``python docs/scripts/boxes_and_follow.py`` (a minute on 2 cores).  Prints

1. the maximum vertex error of a separable density on [0,4]x[0,1] with cells 0.125 x 0.0625 (and halved twice)
   against its exact product map, with the a posteriori estimate;
2. the mean Jacobian asymmetry |J12 - J21| / |J| of a round bump on [0,4]x[0,1] at n = 16, 32, 64;
3. for the moving bump of benchmarks/follow.py at 64^2, frame 3 started from frame 2 (last) or from the linear
   extrapolation of frames 1 and 2: the error of the initial potential and its residual max |mu - kappa|.
"""

import sys
import warnings
from pathlib import Path

import numpy as np
from scipy.optimize import brentq

import mkgrid
from mkgrid.diagnostics import _edge_mean
from mkgrid.solvers.problem import Problem

AMP = 0.6


def _rearrangement(t):
    out = np.empty_like(t)
    for i, x in np.ndenumerate(t):
        out[i] = x if x <= 0 or x >= 1 else brentq(lambda s, x=x: s + AMP / np.pi * np.sin(np.pi * s) - x, 0, 1)
    return out


def product_maps():
    box = ((0.0, 4.0), (0.0, 1.0))

    def rho(x, y):
        return (1 + AMP * np.cos(np.pi * x / 4)) * (1 + AMP * np.cos(np.pi * y))

    print("cells      max vertex error   estimate")
    for m in (16, 32, 64):
        r = mkgrid.solve(rho, n=(2 * m, m), box=box)
        u = r.grid.to_unit(r.grid.points)
        exact = r.grid.from_unit(np.stack([_rearrangement(u[..., 0]), _rearrangement(u[..., 1])], -1))
        print(f"{2 * m:4d}x{m:<4d}  {np.abs(r.vertices - exact).max():.2e}           {r.estimated_error:.2e}")


def isotropy():
    print("n    mean |J12 - J21| / |J|")
    for n in (16, 32, 64):
        r = mkgrid.solve("1+10*exp(-((x-2)**2+(y-0.5)**2)/0.02)", n=n, box=((0, 4), (0, 1)))
        J = np.stack([_edge_mean(r.vertices, b) / r.grid.spacing[b] for b in range(2)], axis=-1)
        print(f"{n:<4d} {np.mean(np.abs(J[..., 0, 1] - J[..., 1, 0]) / np.abs(np.linalg.det(J))):.2e}")


def extrapolation():
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
    from follow import bump

    frames = [bump(k / 49) for k in range(4)]
    rs = [mkgrid.solve(f, n=64, tol=1e-10) for f in frames]
    g = rs[0].grid
    vs = [r.potential - g.quadratic() for r in rs]
    problem = Problem(g, rs[3].density, average=True)
    print("start       max |v0 - v*| (mean removed)   max |mu - kappa|")
    for name, v in (("last", vs[2]), ("linear", 2 * vs[2] - vs[1])):
        e = v - vs[3]
        mu = problem.evaluate(v).value
        print(f"{name:<10}  {np.abs(e - e.mean()).max():.1e}                        {np.abs(mu - mu.mean()).max():.2f}")


if __name__ == "__main__":
    warnings.simplefilter("ignore")
    product_maps()
    isotropy()
    extrapolation()
