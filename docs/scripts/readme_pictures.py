"""Write the README's pictures of an image-driven grid and of a moved unstructured mesh.

``python docs/scripts/readme_pictures.py [--out docs]`` writes

``image-grid.png``
    A synthetic grey picture (a disc, a ring and the letters "MK", dark on light, rendered by matplotlib into
    a 256 x 256 PNG under a temporary folder), read by ``mkgrid.Density.from_image(path, invert=True)`` so
    that the dark shapes attract the cells (floor 0.1 and smoothing 6 pixels), and the 64 x 64 grid
    ``mkgrid.solve`` makes of it, side by side.
``moved-mesh.png``
    A jittered Delaunay triangulation of the unit square (points on every side) moved by
    ``mkgrid.move.move_mesh(mesh, "1 + 10*exp(-((x-0.6)**2+(y-0.4)**2)/0.01)")``: before and after.

Both at 100 dpi, palette PNGs (well under 300 KB each).  The script prints what it solved.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import mkgrid  # noqa: E402
from mkgrid.move import move_mesh  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
PIXELS = 256
N = 64
#: from_image settings: contrast 10 (floor 0.1) and a 6-pixel Gaussian (the defaults 0.05 and 4 px: 32 Newton
#: iterations and a grid estimated to be 0.8 of a cell off, against 14 and 0.4 here)
FLOOR = 0.1
SMOOTH = 6.0
MOVE_DENSITY = "1 + 10*exp(-((x-0.6)**2+(y-0.4)**2)/0.01)"


def _save_png(fig, path: Path) -> Path:
    """Save at 100 dpi, then rewrite with a 256-colour palette (a third of the size)."""
    from PIL import Image

    fig.savefig(path, dpi=100)
    plt.close(fig)
    with Image.open(path) as image:
        small = image.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT)
    small.save(path, optimize=True)
    return path


def synthetic_image(path: Path) -> Path:
    """A 256 x 256 grey PNG: a dark disc, a grey ring and the dark letters "MK" on a light background."""
    size = PIXELS / 100.0
    fig = plt.figure(figsize=(size, size), dpi=100)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.axis("off")
    fig.patch.set_facecolor("white")
    ax.add_patch(plt.Circle((0.27, 0.70), 0.16, color="black"))
    ax.add_patch(plt.Circle((0.74, 0.70), 0.15, fill=False, lw=6, color="0.35"))
    ax.text(0.5, 0.26, "MK", ha="center", va="center", fontsize=64, fontweight="bold", color="black",
            family="DejaVu Sans")
    fig.savefig(path, dpi=100, facecolor="white")
    plt.close(fig)
    from PIL import Image

    with Image.open(path) as image:
        image.convert("L").save(path)
    return path


def _draw_grid(ax, V, lw=0.4):
    ax.plot(V[..., 0], V[..., 1], "k-", lw=lw)
    ax.plot(V[..., 0].T, V[..., 1].T, "k-", lw=lw)


def _square(ax):
    ax.set_aspect("equal")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xticks([0, 0.5, 1])
    ax.set_yticks([0, 0.5, 1])


def image_grid(out: Path) -> Path:
    from PIL import Image

    with tempfile.TemporaryDirectory() as tmp:
        path = synthetic_image(Path(tmp) / "shapes.png")
        with Image.open(path) as image:
            grey = np.asarray(image.convert("L"), dtype=float) / 255.0
        density = mkgrid.Density.from_image(path, invert=True, floor=FLOOR, smooth=SMOOTH)
        t0 = time.perf_counter()
        result = mkgrid.solve(density, n=N)
        seconds = time.perf_counter() - t0
    print(f"image-grid: {N}x{N}, {result.status}, {result.iterations} iterations, {seconds:.1f} s, "
          f"estimated vertex error {result.estimated_error:.2e} ({result.estimated_error * N:.2f} of a cell)")
    fig, axes = plt.subplots(1, 2, figsize=(10, 5.4), constrained_layout=True)
    axes[0].imshow(grey, cmap="gray", vmin=0, vmax=1, extent=(0, 1, 0, 1), origin="upper")
    axes[0].set_title(f"the image\nDensity.from_image(path, invert=True, floor={FLOOR:g}, smooth={SMOOTH:g})",
                      fontsize=10)
    axes[1].imshow(grey, cmap="gray", vmin=-1.5, vmax=1, extent=(0, 1, 0, 1), origin="upper", alpha=0.35)
    _draw_grid(axes[1], result.vertices, lw=0.3)
    axes[1].set_title(f"mkgrid.solve(density, n={N}): {result.status}\n(the image faintly beneath)", fontsize=10)
    for ax in axes:
        _square(ax)
    return _save_png(fig, out / "image-grid.png")


def jittered_mesh(m: int = 24, seed: int = 3):
    """A Delaunay triangulation of (m+1)^2 jittered lattice points of the unit square; side points slide along
    their side, corners stay."""
    import meshio
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 1.0, m + 1)
    X, Y = np.meshgrid(s, s, indexing="ij")
    P = np.stack([X.ravel(), Y.ravel()], axis=1)
    jitter = rng.uniform(-0.3, 0.3, P.shape) / m
    on_x = np.isclose(P[:, 0], 0.0) | np.isclose(P[:, 0], 1.0)
    on_y = np.isclose(P[:, 1], 0.0) | np.isclose(P[:, 1], 1.0)
    jitter[on_x, 0] = 0.0
    jitter[on_y, 1] = 0.0
    P = P + jitter
    tri = Delaunay(P)
    T = tri.simplices
    a, b, c = P[T[:, 0]], P[T[:, 1]], P[T[:, 2]]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    T = np.where(area[:, None] < 0, T[:, [0, 2, 1]], T)
    if not np.all(np.abs(area) > 1e-12) or abs(0.5 * np.abs(area).sum() - 1.0) > 1e-12:
        raise RuntimeError("the triangulation has flat triangles or does not cover the square")
    if len(np.unique(T)) != len(P):
        raise RuntimeError(f"the triangulation left {len(P) - len(np.unique(T))} points out")
    return meshio.Mesh(P, [("triangle", T)])


def moved_mesh(out: Path) -> Path:
    mesh = jittered_mesh()
    t0 = time.perf_counter()
    moved = move_mesh(mesh, MOVE_DENSITY)
    seconds = time.perf_counter() - t0
    T = mesh.cells[0].data
    print(f"moved-mesh: {len(mesh.points)} points, {len(T)} triangles, grid {moved.grid_result.n}^2 "
          f"{moved.grid_result.status}, {moved.inverted} inverted, {seconds:.1f} s")
    fig, axes = plt.subplots(1, 2, figsize=(10, 5.4), constrained_layout=True)
    for ax, m, title in ((axes[0], mesh, f"before: {len(T)} triangles"),
                         (axes[1], moved.mesh, f"after move_mesh: {moved.inverted} inverted")):
        ax.triplot(m.points[:, 0], m.points[:, 1], T, "k-", lw=0.5)
        ax.set_title(title, fontsize=10)
        _square(ax)
    theta = np.linspace(0, 2 * np.pi, 200)
    r = 0.1 * np.sqrt(np.log(10.0))  # where the bump is one tenth of its height above 1
    axes[1].plot(0.6 + r * np.cos(theta), 0.4 + r * np.sin(theta), "r-", lw=0.8, alpha=0.6)
    fig.suptitle(f"move_mesh(mesh, \"{MOVE_DENSITY}\")", fontsize=10)
    return _save_png(fig, out / "moved-mesh.png")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=str(ROOT / "docs"), help="folder for the pictures (default docs/)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for path in (image_grid(out), moved_mesh(out)):
        print(f"wrote {path} ({path.stat().st_size // 1024} KB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
