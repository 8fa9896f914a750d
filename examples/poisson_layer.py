r"""A Poisson problem with a sharp internal layer, solved with P1 finite elements on a uniform and an adapted grid.

The problem: :math:`-\Delta u = f` on the unit square, :math:`u = g` on its boundary, with the exact solution

.. math::

    u(x, y) = \tanh(a\,\varphi), \qquad \varphi = y - \tfrac12 - \tfrac15 \sin 2\pi x, \qquad a = 50,

a layer of width about :math:`1/a` along a sine curve.  With :math:`t = \tanh(a\varphi)` and
:math:`s = 1 - t^2`, :math:`\nabla u = a s \nabla\varphi` and
:math:`\Delta u = -2a^2 t s\,|\nabla\varphi|^2 + a s\,\Delta\varphi`, where
:math:`\nabla\varphi = (-\tfrac25\pi\cos 2\pi x, 1)` and :math:`\Delta\varphi = \tfrac45\pi^2 \sin 2\pi x`, so

.. math::

    f = -\Delta u = 2a^2\,t s\,\bigl(1 + \tfrac{4}{25}\pi^2\cos^2 2\pi x\bigr) - \tfrac45\pi^2 a s \sin 2\pi x.

The grid is adapted **only from the computed solution**: the uniform grid's P1 solution at its vertices (an
array of lattice samples) goes to :func:`mkgrid.monitors.arc_length`, whose density
:func:`mkgrid.solve` equidistributes on a grid of the same size.  With ``iterations > 1`` the P1 solution on
the adapted grid, at its (scattered) vertices, gives the next monitor.  The exact solution is used only for the
boundary data, the load and the error.

Run ``python examples/poisson_layer.py [--out docs/poisson-layer.png]``; :func:`run` returns the numbers.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import mkgrid
from mkgrid import monitors
from mkgrid._optional import require
from mkgrid.meshes import grid_mesh

#: the layer's steepness a (width about 1/a)
SHARPNESS = 50.0
#: the default picture
DEFAULT_OUT = Path(__file__).resolve().parent.parent / "docs" / "poisson-layer.png"
#: quadrature order of the load vector and the stiffness matrix (the load is sharp: f ~ 2a^2)
LOAD_ORDER = 10
#: the error's quadrature: each triangle cut into ERROR_SPLIT^2 pieces, a rule of order ERROR_ORDER on each
ERROR_SPLIT = 2
ERROR_ORDER = 10


# -- the manufactured solution --------------------------------------------------------------------------------------


def _phi(x, y):
    return y - 0.5 - 0.2 * np.sin(2.0 * np.pi * x)


def exact(x, y, a: float = SHARPNESS):
    """The exact solution u = tanh(a (y - 1/2 - sin(2 pi x)/5))."""
    return np.tanh(a * _phi(x, y))


def source(x, y, a: float = SHARPNESS):
    """f = -Laplace(u) of :func:`exact` (module notes)."""
    t = np.tanh(a * _phi(x, y))
    s = 1.0 - t * t
    grad2 = 1.0 + (0.4 * np.pi * np.cos(2.0 * np.pi * x)) ** 2
    lap_phi = 0.8 * np.pi ** 2 * np.sin(2.0 * np.pi * x)
    return 2.0 * a * a * t * s * grad2 - a * s * lap_phi


# -- meshes, the finite-element solve, the error ---------------------------------------------------------------------


def uniform_vertices(n: int) -> np.ndarray:
    """The uniform (n+1, n+1, 2) vertex grid of the unit square, indexing="ij"."""
    s = np.linspace(0.0, 1.0, n + 1)
    return np.stack(np.meshgrid(s, s, indexing="ij"), axis=-1)


def triangulate(vertices: np.ndarray):
    """Points (M, 2) and triangles (T, 3) of a vertex grid: each quad cut along its shorter diagonal
    (:func:`mkgrid.meshes.grid_mesh`, as ``GridResult.to_meshio(cells="triangle")``)."""
    mesh = grid_mesh(vertices, cells="triangle", boundary=False)
    return np.asarray(mesh.points, dtype=float), np.asarray(mesh.cells[0].data, dtype=np.int64)


def signed_areas(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Signed areas of the triangles (> 0: counter-clockwise)."""
    a, b, c = (points[triangles[:, k]] for k in range(3))
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))


def solve_poisson(points: np.ndarray, triangles: np.ndarray, a: float = SHARPNESS) -> np.ndarray:
    """The P1 solution of -Laplace(u) = f, u = exact on the boundary, at the mesh points."""
    skfem = require("skfem")
    from skfem.helpers import dot, grad

    mesh = skfem.MeshTri(points.T.copy(), triangles.T.copy())
    basis = skfem.Basis(mesh, skfem.ElementTriP1(), intorder=LOAD_ORDER)

    @skfem.BilinearForm
    def laplace(u, v, _):
        return dot(grad(u), grad(v))

    @skfem.LinearForm
    def load(v, w):
        return source(w.x[0], w.x[1], a) * v

    A = laplace.assemble(basis)
    b = load.assemble(basis)
    x = exact(points[:, 0], points[:, 1], a)  # the boundary values; the interior ones are solved for
    boundary = mesh.boundary_nodes()
    return skfem.solve(*skfem.condense(A, b, x=x, D=boundary))


def _sub_rule(split: int, order: int):
    """Barycentric points (Q, 3) and weights (Q,) (summing to 1) of a composite rule on a triangle: ``split^2``
    similar pieces, skfem's rule of ``order`` on each."""
    skfem = require("skfem")
    # on the reference triangle (0,0), (1,0), (0,1): weights sum to 1/2
    X, W = skfem.quadrature.get_quadrature_tri(order)
    corners = []
    for i in range(split):
        for j in range(split - i):
            corners.append(((i, j), (i + 1, j), (i, j + 1)))            # upright pieces
            if i + j < split - 1:
                corners.append(((i + 1, j), (i + 1, j + 1), (i, j + 1)))  # inverted pieces
    pts, wts = [], []
    for p0, p1, p2 in corners:
        P0, P1, P2 = (np.array(p, float) / split for p in (p0, p1, p2))
        ref = P0[:, None] + np.outer(P1 - P0, X[0]) + np.outer(P2 - P0, X[1])   # (2, q) in the reference triangle
        pts.append(np.stack([1.0 - ref[0] - ref[1], ref[0], ref[1]], axis=1))
        wts.append(2.0 * W / split ** 2)
    return np.concatenate(pts), np.concatenate(wts)


def l2_error(points: np.ndarray, triangles: np.ndarray, uh: np.ndarray, a: float = SHARPNESS, *,
             split: int = ERROR_SPLIT, order: int = ERROR_ORDER) -> float:
    """The L2 norm of exact - uh (uh piecewise linear on the triangles), by a composite rule on each triangle."""
    lam, w = _sub_rule(split, order)
    P = points[triangles]                                    # (T, 3, 2)
    X = np.einsum("qk,tkd->tqd", lam, P)                     # (T, Q, 2)
    U = uh[triangles] @ lam.T                                # (T, Q)
    E = exact(X[..., 0], X[..., 1], a) - U
    area = np.abs(signed_areas(points, triangles))
    return float(np.sqrt(np.sum(area * (E * E @ w))))


# -- the demonstration -------------------------------------------------------------------------------------------------


MONITOR_KINDS = {"arc-length": monitors.arc_length, "gradient": monitors.gradient, "curvature": monitors.curvature}


def run(n: int = 64, *, a: float = SHARPNESS, iterations: int = 1, monitor: str = "arc-length",
        share: float = monitors.SHARE, smooth=None) -> dict:
    """Solve on the uniform n x n grid and on ``iterations`` successively adapted grids of the same size.

    Returns a dict: ``n``, ``a``, ``monitor``, ``share``, ``smooth``; ``uniform`` and ``adapted`` (the last
    adapted grid) each with ``points``, ``triangles``, ``uh``, ``l2``; ``ratio`` (uniform L2 / adapted L2);
    ``steps``: one dict per adaptation (``l2``, the monitor's ``alpha`` and achieved ``share``, the solve's
    ``status``, ``iterations``, ``estimated_error`` and ``under_resolved``, the least triangle area ``min_area``,
    ``seconds``) with the solve's ``result``; ``seconds`` in all.
    """
    require("skfem")
    start = time.perf_counter()
    make_monitor = MONITOR_KINDS[monitor]
    points, triangles = triangulate(uniform_vertices(n))
    uh = solve_poisson(points, triangles, a)
    uniform = {"points": points, "triangles": triangles, "uh": uh, "l2": l2_error(points, triangles, uh, a)}
    # the first monitor: the uniform solution at the uniform vertices, an (n+1, n+1) lattice array
    samples = uh.reshape(n + 1, n + 1)
    steps = []
    for _ in range(iterations):
        t0 = time.perf_counter()
        density = make_monitor(samples, share=share, smooth=smooth)
        result = mkgrid.solve(density, n=n)
        points, triangles = triangulate(result.vertices)
        uh = solve_poisson(points, triangles, a)
        steps.append({"l2": l2_error(points, triangles, uh, a), "alpha": density.alpha, "share": density.share,
                      "status": str(result.status), "iterations": result.iterations,
                      "min_area": float(signed_areas(points, triangles).min()),
                      "estimated_error": result.estimated_error, "under_resolved": result.under_resolved,
                      "seconds": time.perf_counter() - t0, "result": result})
        samples = (points, uh)  # the next monitor: the adapted solution at its vertices (scattered samples)
    adapted = {"points": points, "triangles": triangles, "uh": uh, "l2": steps[-1]["l2"]}
    return {"n": n, "a": a, "monitor": monitor, "share": share, "smooth": smooth, "uniform": uniform,
            "adapted": adapted, "ratio": uniform["l2"] / adapted["l2"], "steps": steps,
            "seconds": time.perf_counter() - start}


def uniform_errors(ns=(16, 32, 64), a: float = SHARPNESS) -> list[float]:
    """The L2 errors of the uniform-grid P1 solutions (for the manufactured-solution convergence check)."""
    out = []
    for m in ns:
        p, t = triangulate(uniform_vertices(m))
        out.append(l2_error(p, t, solve_poisson(p, t, a), a))
    return out


def fitted_order(ns, errors) -> float:
    """The least-squares slope of -log(error) against log(n)."""
    return float(-np.polyfit(np.log(np.asarray(ns, float)), np.log(np.asarray(errors, float)), 1)[0])


def _cell_errors(points, triangles, uh, a):
    """The L2 error of each triangle divided by its area's square root (an RMS error per triangle)."""
    lam, w = _sub_rule(2, 6)
    X = np.einsum("qk,tkd->tqd", lam, points[triangles])
    E = exact(X[..., 0], X[..., 1], a) - uh[triangles] @ lam.T
    return np.sqrt(E * E @ w)


def plot(out: dict, path) -> Path:
    """The adapted grid and the error per triangle, uniform beside adapted."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    a = out["a"]
    uni, ada = out["uniform"], out["adapted"]
    eu = _cell_errors(uni["points"], uni["triangles"], uni["uh"], a)
    ea = _cell_errors(ada["points"], ada["triangles"], ada["uh"], a)
    top = max(eu.max(), ea.max())
    norm = LogNorm(vmin=top * 1e-4, vmax=top)
    fig, axes = plt.subplots(1, 3, figsize=(12.6, 4.3), constrained_layout=True)
    V = out["steps"][-1]["result"].vertices
    ax = axes[0]
    ax.plot(V[..., 0], V[..., 1], "k-", lw=0.35)
    ax.plot(V[..., 0].T, V[..., 1].T, "k-", lw=0.35)
    s = np.linspace(0, 1, 400)
    ax.plot(s, 0.5 + 0.2 * np.sin(2 * np.pi * s), "r-", lw=0.8, alpha=0.7)
    ax.set_title(f"adapted grid {out['n']}×{out['n']} (from the uniform P1 solution)", fontsize=9)
    for ax, data, e, label in ((axes[1], uni, eu, "uniform"), (axes[2], ada, ea, "adapted")):
        im = ax.tripcolor(data["points"][:, 0], data["points"][:, 1], data["triangles"],
                          facecolors=np.maximum(e, top * 1e-4), norm=norm, cmap="magma_r",
                          edgecolors="none", antialiased=False)
        ax.set_title(f"{label}: |u − u_h| (RMS per triangle), L2 = {data['l2']:.2e}", fontsize=9)
    fig.colorbar(im, ax=axes[1:], shrink=0.85)
    for ax in axes:
        ax.set_aspect("equal")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.set_xticks([0, 0.5, 1])
        ax.set_yticks([0, 0.5, 1])
    fig.suptitle(f"−Δu = f, u = tanh({a:g}(y − 0.5 − 0.2 sin 2πx)), P1: L2 error {uni['l2']:.2e} uniform, "
                 f"{ada['l2']:.2e} adapted (×{out['ratio']:.1f} smaller)", fontsize=11)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    _palette(path)
    return path


def _palette(path) -> None:
    """Rewrite a PNG with a 256-colour palette (a third of the size, no visible change)."""
    from PIL import Image

    with Image.open(path) as image:
        small = image.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT)
    small.save(path, optimize=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=64, help="cells per side (default 64)")
    parser.add_argument("--iterations", type=int, default=1, help="adaptations (default 1)")
    parser.add_argument("--monitor", choices=sorted(MONITOR_KINDS), default="arc-length")
    parser.add_argument("--share", type=float, default=monitors.SHARE)
    parser.add_argument("--smooth", type=float, default=None, help="monitor smoothing, lattice cells")
    parser.add_argument("--out", default=str(DEFAULT_OUT), help=f"the picture (default {DEFAULT_OUT})")
    parser.add_argument("--no-plot", action="store_true")
    args = parser.parse_args(argv)
    out = run(args.n, iterations=args.iterations, monitor=args.monitor, share=args.share, smooth=args.smooth)
    print(f"n = {out['n']}, a = {out['a']:g}, monitor {out['monitor']}, share {out['share']:g}")
    print(f"uniform grid     L2 error {out['uniform']['l2']:.4e}")
    for k, step in enumerate(out["steps"], 1):
        print(f"adapted grid {k}   L2 error {step['l2']:.4e}  (alpha {step['alpha']:.4g}, {step['status']}, "
              f"{step['iterations']} Newton iterations, min triangle area {step['min_area']:.2e}, "
              f"{step['seconds']:.1f} s)")
    print(f"ratio uniform / adapted: {out['ratio']:.2f}   ({out['seconds']:.1f} s in all)")
    if not args.no_plot:
        print(f"wrote {plot(out, args.out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
