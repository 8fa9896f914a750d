r"""Pictures of densities, grids and convergence histories (matplotlib).

Every plotting function draws into the axes it is given (``ax=``, or
``axes=`` for several panels) or, when none is given, into a new
``pyplot`` figure, and returns the axes.  Importing this module selects no
backend; :func:`save_figures` draws on bare :class:`matplotlib.figure.Figure`
objects with the Agg canvas, so it works headless and leaves ``pyplot``'s
state alone.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

__all__ = ["plot_density", "plot_density_surface", "plot_grid", "plot_history", "plot_convergence", "plot_slice",
           "slice_index", "thesis_slices", "save_figures", "save_convergence_figure"]

log = logging.getLogger(__name__)

_NAMES = ("x'", "y'", "z'")

# Slice planes of the thesis's 3-D pictures, as (axis, value) pairs:
# Fig 4.16 (Example 4), Figs 4.18-4.19 (Example 5), Figs 4.21-4.23 (Example 6).
_THESIS_SLICES = {
    4: [(2, v) for v in (0.5, 0.125, 0.031)],
    5: [(2, v) for v in (0.5, 0.25, 0.125, 0.0625, 0.025, 0.0125)],
    6: [(a, v) for a in (2, 1, 0) for v in (0.525, 0.25, 0.125)],
}
_DEFAULT_SLICES = [(2, v) for v in (0.5, 0.25, 0.125)]


def _new_axes(ax, projection=None):
    if ax is not None:
        return ax
    import matplotlib.pyplot as plt

    fig = plt.figure()
    return fig.add_subplot(projection=projection)


def _new_panels(axes, count, **kw):
    if axes is not None:
        axes = list(np.ravel(axes))
        if len(axes) < count:
            raise ValueError(f"need {count} axes, got {len(axes)}")
        return axes
    import matplotlib.pyplot as plt

    _, axes = plt.subplots(1, count, figsize=(5 * count, 4), **kw)
    return list(np.ravel(axes))


def _as_density(density, dim):
    from .density import Density, as_density

    if isinstance(density, Density):
        return density
    return as_density(density, dim)


def _box(dens):
    """The density's box (its own, else the unit box)."""
    return dens.domain


def _middle(box, axis, value):
    """``value``, or where it is ``None`` the middle of ``box`` along ``axis`` (3-D; unused in 2-D)."""
    if value is not None or len(box) < 3:
        return value
    lo, hi = box[axis]
    return 0.5 * (lo + hi)


def _plane_points(dim, resolution, axis, value, box=None):
    box = box or ((0.0, 1.0),) * dim
    others = (0, 1) if dim == 2 else tuple(k for k in range(3) if k != axis)
    (p0, p1), (q0, q1) = box[others[0]], box[others[1]]
    t = (np.arange(resolution) + 0.5) / resolution
    P, Q = np.meshgrid(p0 + (p1 - p0) * t, q0 + (q1 - q0) * t, indexing="xy")  # rows: second in-plane coordinate
    if dim == 2:
        return np.stack([P, Q], axis=-1), (0, 1)
    pts = np.empty(P.shape + (3,))
    pts[..., others[0]] = P
    pts[..., others[1]] = Q
    pts[..., axis] = value
    return pts, others


def plot_density(density, dim=2, ax=None, resolution=200, *, z=None, axis=2, cmap="viridis", colorbar=True):
    r"""Image of :math:`\rho'` on its box (as the left of Fig 4.3, on the unit square).

    Parameters
    ----------
    density : Density, int or str
        A :class:`~mkgrid.density.Density` (its own ``dim`` is used), an
        example number or an expression (see :func:`mkgrid.density.as_density`);
        plotted as given, not normalised.
    dim : int
        2 or 3, for example numbers and expressions.
    ax : matplotlib.axes.Axes, optional
        Where to draw; a new figure if omitted.
    resolution : int
        Samples per side (at cell centres of a ``resolution``-square raster).
    z : float, optional
        3-D only: the plane :math:`x'_{axis} = z` to show; default the middle of the box along ``axis``.
    axis : int
        3-D only: the axis normal to the plane (2 for :math:`z'`).
    cmap : str
        Colour map.
    colorbar : bool
        Whether to add a colour bar.

    Returns
    -------
    matplotlib.axes.Axes
    """
    dens = _as_density(density, dim)
    ax = _new_axes(ax)
    box = _box(dens)
    z = _middle(box, axis, z)
    pts, (p, q) = _plane_points(dens.dim, resolution, axis, z, box)
    vals = dens(pts)
    extent = (*box[p], *box[q])
    im = ax.imshow(vals, origin="lower", extent=extent, cmap=cmap, interpolation="nearest")
    ax.set_xlabel(_NAMES[p])
    ax.set_ylabel(_NAMES[q])
    title = "ρ'" if dens.dim == 2 else f"ρ' on {_NAMES[axis]} = {z:g}"
    ax.set_title(title)
    if colorbar:
        ax.figure.colorbar(im, ax=ax, shrink=0.8)
    return ax


def plot_density_surface(density, ax=None, resolution=60, *, dim=2, z=None, axis=2, cmap="viridis"):
    r"""Mesh plot of :math:`\rho'` over its box (as the right of Fig 4.3).

    Parameters
    ----------
    density : Density, int or str
        As for :func:`plot_density`.
    ax : mpl_toolkits.mplot3d.axes3d.Axes3D, optional
        A 3-D axes to draw in; a new figure if omitted.
    resolution : int
        Samples per side.
    dim : int
        2 or 3, for example numbers and expressions.
    z, axis : float, int
        3-D densities only: the plane :math:`x'_{axis} = z` shown (default ``z``: the middle of the box).
    cmap : str
        Colour map.

    Returns
    -------
    mpl_toolkits.mplot3d.axes3d.Axes3D
    """
    dens = _as_density(density, dim)
    ax = _new_axes(ax, projection="3d")
    box = _box(dens)
    z = _middle(box, axis, z)
    _, (p, q) = _plane_points(dens.dim, 2, axis, z, box)
    P, Q = np.meshgrid(np.linspace(*box[p], resolution), np.linspace(*box[q], resolution), indexing="xy")
    pts = np.zeros(P.shape + (dens.dim,))
    pts[..., p], pts[..., q] = P, Q
    if dens.dim == 3:
        pts[..., axis] = z
    ax.plot_surface(P, Q, dens(pts), cmap=cmap, rstride=1, cstride=1, linewidth=0.1, edgecolor="k", alpha=0.9)
    ax.set_xlabel(_NAMES[p])
    ax.set_ylabel(_NAMES[q])
    ax.set_zlabel("ρ'")
    return ax


def plot_grid(vertices, ax=None, *, color="k", linewidth=0.5, title=None):
    """Draw the lines of a deformed 2-D grid (as Fig 4.6).

    Parameters
    ----------
    vertices : ndarray, shape ``(M, M, 2)``
        Vertex positions, ``indexing="ij"``; both families of grid lines
        (constant first index, constant second index) are drawn.
    ax : matplotlib.axes.Axes, optional
        Where to draw; a new figure if omitted.
    color : str
        Line colour.
    linewidth : float
        Line width.
    title : str, optional
        Axes title.

    Returns
    -------
    matplotlib.axes.Axes
        With equal aspect and the limits of the vertices (the box).
    """
    from matplotlib.collections import LineCollection

    v = np.asarray(vertices, dtype=float)
    if v.ndim != 3 or v.shape[-1] != 2:
        raise ValueError(f"plot_grid needs vertices shaped (MX, MY, 2), got {v.shape}")
    ax = _new_axes(ax)
    lines = [v[i, :, :] for i in range(v.shape[0])] + [v[:, j, :] for j in range(v.shape[1])]
    ax.add_collection(LineCollection(lines, colors=color, linewidths=linewidth))
    finite = v[np.all(np.isfinite(v), axis=-1)]
    if finite.size:
        ax.set_xlim(float(finite[:, 0].min()), float(finite[:, 0].max()))
        ax.set_ylim(float(finite[:, 1].min()), float(finite[:, 1].max()))
    ax.set_aspect("equal")
    if title:
        ax.set_title(title)
    return ax


def plot_history(history, axes=None, *, label=None):
    r"""Convergence history: :math:`\log_{10}\|\mathbf R\|` and :math:`\log_{10}\|\mathbf U^{(m+1)}-\mathbf U^{(m)}\|`.

    As Figs 4.4-4.5: one panel each, against the iteration number.  The
    norms are RMS norms over the vertices (see :mod:`mkgrid.solvers`).

    Parameters
    ----------
    history : list of IterationRecord or GridResult
        The records (a result's ``history`` is taken when a result is given).
    axes : sequence of two matplotlib.axes.Axes, optional
        Where to draw; a new figure with two panels if omitted.
    label : str, optional
        Legend label of the curves (to overlay several runs).

    Returns
    -------
    list of matplotlib.axes.Axes
        The residual panel and the step panel.
    """
    history = getattr(history, "history", history)
    axes = _new_panels(axes, 2)
    it = np.array([r.iteration for r in history], dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        res = np.log10(np.array([r.residual for r in history], dtype=float))
        step = np.log10(np.array([r.step for r in history], dtype=float))
    ok = np.isfinite(step)
    axes[0].plot(it, res, "o-", ms=3, label=label)
    axes[0].set_ylabel(r"$\log_{10}\|\mathbf{R}^{(m)}\|$")
    axes[1].plot(it[ok], step[ok], "o-", ms=3, label=label)
    axes[1].set_ylabel(r"$\log_{10}\|\mathbf{U}^{(m+1)}-\mathbf{U}^{(m)}\|$")
    for a in axes[:2]:
        a.set_xlabel("iteration m")
        a.grid(True, alpha=0.3)
        if label is not None:
            a.legend()
    return axes[:2]


def plot_convergence(history, axes=None, *, label=None):
    r"""Algorithm 1's history: the step, the residual and :math:`\lambda` per iteration.

    In the style of Figs 4.4-4.5 (and 4.8-4.9, 4.12-4.13): three panels
    against the iteration number :math:`m`, in :math:`\log_{10}`, one curve
    per call (overlay several grids with ``label``).  Record :math:`m` holds
    the RMS norm of :math:`\mathbf R^{(m)}`, and the step and :math:`\lambda`
    of the last trial solved from :math:`\mathbf U^{(m)}`: the accepted one,
    or for the returned iterate the one that met the tolerance.  Iterations
    with rejected trials (:math:`\lambda` amplified, more than one function
    evaluation) are marked with an open square on the :math:`\lambda` panel;
    the three stages of the thesis -- initialisation (:math:`\lambda` falling
    to :math:`\lambda_{min}`), stabilisation and termination (:math:`\lambda`
    amplified until the step is small) -- show there.

    Parameters
    ----------
    history : list of IterationRecord or GridResult
        The records (a result's ``history`` is taken when a result is given).
    axes : sequence of three matplotlib.axes.Axes, optional
        Where to draw; a new figure with three panels if omitted.
    label : str, optional
        Legend label of the curves.

    Returns
    -------
    list of matplotlib.axes.Axes
        The step, residual and :math:`\lambda` panels.
    """
    history = getattr(history, "history", history)
    axes = _new_panels(axes, 3)
    it = np.array([r.iteration for r in history], dtype=float)
    fevals = np.array([r.function_evaluations for r in history], dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        step = np.log10(np.array([r.step for r in history], dtype=float))
        res = np.log10(np.array([r.residual for r in history], dtype=float))
        lam = np.log10(np.array([r.lam for r in history], dtype=float))
    ok = np.isfinite(step)
    line = axes[0].plot(it[ok], step[ok], "o-", ms=3, label=label)[0]
    axes[1].plot(it, res, "o-", ms=3, label=label, color=line.get_color())
    ok = np.isfinite(lam)
    axes[2].step(it[ok], lam[ok], "-", where="post", label=label, color=line.get_color())
    rejected = ok & (np.diff(fevals, prepend=0.0) > 1)
    axes[2].plot(it[rejected], lam[rejected], "s", mfc="none", color=line.get_color())
    axes[0].set_ylabel(r"$\log_{10}\|\mathbf{U}^{(m+1)}-\mathbf{U}^{(m)}\|$")
    axes[1].set_ylabel(r"$\log_{10}\|\mathbf{R}^{(m)}\|$")
    axes[2].set_ylabel(r"$\log_{10}\lambda$")
    for a in axes[:3]:
        a.set_xlabel("iteration m")
        a.grid(True, alpha=0.3)
        if label is not None:
            a.legend()
    return axes[:3]


def save_convergence_figure(histories, path, *, title=None, dpi=110):
    """Write :func:`plot_convergence` of several runs, overlaid, as one PNG.

    Histories without :math:`\\lambda` (methods ``newton``, ``policy``) get
    :func:`plot_history`'s two panels instead.

    Parameters
    ----------
    histories : dict
        Curve label (for instance ``"N = 20"``) to a history or result.
    path : str or path-like
        The PNG file.
    title : str, optional
        The figure's title.
    dpi : int
        Resolution.

    Returns
    -------
    Path
    """
    from matplotlib.figure import Figure

    runs = {label: getattr(h, "history", h) for label, h in histories.items()}
    with_lam = any(np.isfinite(r.lam) for h in runs.values() for r in h)
    fig = Figure(figsize=(15, 4.2) if with_lam else (10, 4), layout="constrained")
    axes = [fig.add_subplot(1, 3 if with_lam else 2, k) for k in ((1, 2, 3) if with_lam else (1, 2))]
    for label, history in runs.items():
        # Algorithm 1 (lambda recorded): step, residual, lambda; else plot_history's two panels
        (plot_convergence if with_lam else plot_history)(history, axes=axes, label=str(label))
    if title:
        fig.suptitle(title)
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    log.info("wrote %s", path)
    return path


def slice_index(vertices, axis=2, value=0.5) -> int:
    """The computational plane along ``axis`` whose new coordinate ``x'_axis`` is closest to ``value`` on average.

    Parameters
    ----------
    vertices : ndarray, shape ``(M, M, M, 3)``
        The new grid, ``indexing="ij"``.
    axis : int
        0, 1 or 2.
    value : float
        The target coordinate.

    Returns
    -------
    int
        The index ``k`` minimising ``|mean(vertices.take(k, axis)[..., axis]) - value|``.
    """
    v = np.asarray(vertices)
    means = np.moveaxis(v[..., axis], axis, 0).reshape(v.shape[axis], -1).mean(axis=1)
    return int(np.argmin(np.abs(means - value)))


def plot_slice(result, axis=2, value=None, axes=None, *, resolution=200):
    r"""A 3-D grid on a plane: the density there and the grid "slice" (as Figs 4.16-4.23).

    Left panel: :math:`\rho'` on the plane :math:`x'_{axis} = value`.  Right
    panel: the grid slice.  The deformed grid has no vertices on an exact
    plane, so the slice is a computational one: the index ``k`` along
    ``axis`` whose deformed coordinates :math:`x'_{axis}` are closest to
    ``value`` on average (:func:`slice_index`).  The surface of vertices with
    that index is drawn projected onto the two other coordinates (its
    :math:`x'_{axis}` is dropped); the title gives the mean :math:`x'_{axis}`
    of that surface.

    Parameters
    ----------
    result : GridResult
        A 3-D result.
    axis : int
        Axis normal to the plane (2: :math:`z'`).
    value : float, optional
        The plane's coordinate; default the middle of the box along ``axis`` (before 2026-12-14: 0.5, outside a
        box such as ``[1, 2.5]``).
    axes : sequence of two matplotlib.axes.Axes, optional
        Where to draw; a new figure with two panels if omitted.
    resolution : int
        Samples per side of the density image.

    Returns
    -------
    list of matplotlib.axes.Axes
        The density panel and the grid panel.
    """
    if result.dim != 3:
        raise ValueError(f"plot_slice needs a 3-D result, got dim={result.dim}")
    axes = _new_panels(axes, 2)
    value = _middle(result.grid.box, axis, value)
    plot_density(result.density, ax=axes[0], resolution=resolution, z=value, axis=axis)
    k = slice_index(result.vertices, axis, value)
    surface = np.take(result.vertices, k, axis=axis)
    others = [a for a in range(3) if a != axis]
    mean = float(surface[..., axis].mean())
    plot_grid(surface[..., others], ax=axes[1],
              title=f"grid plane {k} ({_NAMES[axis]} ≈ {mean:.3g}), cells {_cells(result)}")
    axes[1].set_xlabel(_NAMES[others[0]])
    axes[1].set_ylabel(_NAMES[others[1]])
    return axes[:2]


def _cells(result) -> str:
    return " x ".join(str(c) for c in result.grid.cells)


def thesis_slices(result) -> list[tuple[int, float]]:
    """The (axis, value) slice planes of the thesis's pictures for ``result``'s example, else z' = 0.5, 0.25, 0.125
    (as fractions of the box's side along that axis)."""
    m = re.fullmatch(r"example (\d+)", str(result.density.name))
    planes = _THESIS_SLICES[int(m.group(1))] if m and int(m.group(1)) in _THESIS_SLICES else _DEFAULT_SLICES
    lo, L = result.grid.lower, result.grid.lengths
    return [(a, float(lo[a] + v * L[a])) for a, v in planes]


def save_figures(result, outdir, *, dpi=110, slices=None) -> list[Path]:
    """Write the standard pictures of a result as PNG files.

    Parameters
    ----------
    result : GridResult
        A solve's result.
    outdir : str or path-like
        Folder (created if missing).
    dpi : int
        Resolution of the PNGs.
    slices : list of (int, float), optional
        3-D only: the ``(axis, value)`` planes of ``slices.png``; by default
        the thesis's planes for Examples 4-6 (:func:`thesis_slices`).

    Returns
    -------
    list of Path
        ``density.png``, then ``grid.png`` (2-D) or ``slices.png`` (3-D), then
        ``history.png``.

    Notes
    -----
    The figures are bare :class:`matplotlib.figure.Figure` objects rendered by
    the Agg canvas: no ``pyplot`` window or backend switch is involved.
    """
    from matplotlib.figure import Figure

    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []

    def save(fig, name):
        path = out / name
        fig.savefig(path, dpi=dpi)
        paths.append(path)
        log.info("wrote %s", path)

    if result.dim == 2:
        fig = Figure(figsize=(11, 4.5), layout="constrained")
        plot_density(result.density, ax=fig.add_subplot(1, 2, 1))
        plot_density_surface(result.density, ax=fig.add_subplot(1, 2, 2, projection="3d"))
        save(fig, "density.png")
        fig = Figure(figsize=(6, 6), layout="constrained")
        plot_grid(result.vertices, ax=fig.add_subplot(), title=f"new grid, {_cells(result)} cells")
        save(fig, "grid.png")
    else:
        fig = Figure(figsize=(6, 5), layout="constrained")
        plot_density(result.density, ax=fig.add_subplot())
        save(fig, "density.png")
        planes = slices if slices is not None else thesis_slices(result)
        axes_order = list(dict.fromkeys(a for a, _ in planes))
        rows = max(sum(1 for a, _ in planes if a == ax_) for ax_ in axes_order)
        cols = 2 * len(axes_order)
        fig = Figure(figsize=(4.2 * cols, 3.6 * rows), layout="constrained")
        grid = fig.add_gridspec(rows, cols)
        for c, ax_ in enumerate(axes_order):
            for r, (_, value) in enumerate(p for p in planes if p[0] == ax_):
                plot_slice(result, ax_, value,
                           axes=[fig.add_subplot(grid[r, 2 * c]), fig.add_subplot(grid[r, 2 * c + 1])],
                           resolution=120)
        save(fig, "slices.png")
    if result.method == "thesis":  # with lambda, as Figs 4.4-4.5
        fig = Figure(figsize=(15, 4.2), layout="constrained")
        plot_convergence(result.history, axes=[fig.add_subplot(1, 3, k) for k in (1, 2, 3)])
    else:
        fig = Figure(figsize=(10, 4), layout="constrained")
        plot_history(result.history, axes=[fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)])
    fig.suptitle(f"{result.method}, cells {_cells(result)}: convergence")
    save(fig, "history.png")
    return paths
