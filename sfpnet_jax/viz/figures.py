"""Matplotlib figures of SFPNet's internals and predictions (headless: Agg canvas, no pyplot).

Every function takes plain arrays and returns a :class:`matplotlib.figure.Figure` whose pixel
size is exactly ``size = (width, height)`` (text scaled by ``dpi``), or with ``size=None`` the
layout's :func:`default_size` scaled by ``dpi / 100`` (the same picture at a higher
resolution); :func:`save_figure` writes it uncropped, so the PNG has that many pixels. Nothing here
knows about datasets, checkpoints or the command line. The numbers drawn come from
:mod:`sfpnet_jax.viz.analysis` (pure NumPy, re-exported here: kernel spread and radial profile,
gate names, view extent, perspective projection); the model-side analysis is :mod:`sfpnet_jax.viz`,
the CLI ``experiments/visualize.py``.

Figures:

* :func:`kernel_grid_figure`: channel-averaged focal kernel magnitudes as voxel cubes
  (rows = U-Net levels, columns = focal levels).
* :func:`gates_bev_figure` / :func:`gates_hist_figure`: SFPM gate weights per voxel.
* :func:`correlation_figure`: a per-point scalar (e.g. cosine similarity to a query voxel).
* :func:`predictions_figure`: ground truth | prediction | difference, bird's-eye and perspective.
* :func:`label_distribution_figure`: points per class of a split (log scale).
"""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from .analysis import (auto_extent, embed_dilated, gate_names, kernel_spread,  # noqa: F401  (re-exported)
                       perspective_project, radial_profile, uniform_spread)

IGNORE_RGB = (0.86, 0.86, 0.86)     # ignored / unlabelled points
CORRECT_RGB = (0.55, 0.55, 0.55)
WRONG_RGB = (0.85, 0.08, 0.08)
BG_COLOR = "#2b2b2b"                # dark panel background of the point views
GATE_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf")
GLOBAL_COLOR = "#d62728"


# --------------------------------------------------------------------------------------------
# Figure plumbing


def new_figure(size: tuple[int, int], dpi: int = 100):
    """A Figure of exactly ``size = (width_px, height_px)`` on an Agg canvas."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    w, h = int(size[0]), int(size[1])
    if w < 16 or h < 16:
        raise ValueError(f"figure size must be at least 16x16 pixels, got {size}")
    fig = Figure(figsize=(w / dpi, h / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def _size(size, default, dpi: int):
    """(pixel size, size in 100-dpi pixels for layout). ``size`` given: exact pixels; None: the
    layout's default at 100 dpi scaled by ``dpi / 100`` (same picture, higher resolution)."""
    if size is None:
        size = (int(round(default[0] * dpi / 100.0)), int(round(default[1] * dpi / 100.0)))
    size = (int(size[0]), int(size[1]))
    return size, (size[0] * 100.0 / dpi, size[1] * 100.0 / dpi)


def default_size(name: str, **layout) -> tuple[int, int]:
    """Default pixel size at 100 dpi of a figure (``name`` = function name) for a layout:
    kernel_grid_figure(rows, cols, profile=True), gates_bev_figure(gates),
    gates_hist_figure(gates, per_class=True), label_distribution_figure(bars)."""
    if name == "kernel_grid_figure":
        ncols = layout["cols"] + (1 if layout.get("profile", True) else 0)
        return (250 * ncols + 120, 240 * layout["rows"] + 90)
    if name == "gates_bev_figure":
        return (330 * (1 + layout["gates"]) + 40, 400)
    if name == "gates_hist_figure":
        return ((1150 if layout.get("per_class", True) else 450), 150 * layout["gates"] + 110)
    if name == "correlation_figure":
        return (1200, 600)
    if name == "predictions_figure":
        return (1500, 1000)
    if name == "label_distribution_figure":
        return (max(600, 55 * layout["bars"] + 160), 520)
    raise ValueError(f"unknown figure {name!r}")


def figure_size_px(fig) -> tuple[int, int]:
    """(width, height) in pixels that :func:`save_figure` writes."""
    w, h = fig.get_size_inches() * fig.dpi
    return int(round(w)), int(round(h))


def save_figure(fig, path: str | os.PathLike) -> str:
    """Write ``fig`` as PNG at its own dpi, uncropped (pixel size = :func:`figure_size_px`)."""
    path = os.fspath(path)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fig.savefig(path, dpi=fig.dpi, facecolor="white")
    return path


def _rgb(palette: Sequence[Sequence[int]] | None, k: int) -> np.ndarray:
    """[k, 3] floats in 0..1 from a 0..255 palette (grey where missing)."""
    if not palette:
        return np.full((k, 3), 0.8, np.float32)
    p = np.asarray(palette, np.float32)[:k] / 255.0
    if p.shape[0] < k:
        p = np.concatenate([p, np.full((k - p.shape[0], 3), 0.8, np.float32)])
    return p


def _label_colors(labels: np.ndarray, palette_rgb: np.ndarray, ignore_label: int) -> np.ndarray:
    lab = np.asarray(labels)
    k = palette_rgb.shape[0]
    ok = (lab != ignore_label) & (lab >= 0) & (lab < k)
    out = np.empty((lab.shape[0], 3), np.float32)
    out[:] = IGNORE_RGB
    out[ok] = palette_rgb[lab[ok]]
    return out


def _bev_axes(ax, extent: float, center=(0.0, 0.0), dark: bool = True, labels: bool = True):
    cx, cy = center
    ax.set_xlim(cx - extent, cx + extent)
    ax.set_ylim(cy - extent, cy + extent)
    ax.set_aspect("equal")
    if dark:
        ax.set_facecolor(BG_COLOR)
    if labels:
        ax.set_xlabel("x [m]", fontsize=8)
        ax.set_ylabel("y [m]", fontsize=8)
    ax.tick_params(labelsize=7)


def _point_size(n: int, area_px: float, base: float = 1.0) -> float:
    """Scatter marker area (points^2) for ``n`` points in a panel of ``area_px`` pixels: about
    half the panel's area shared out, at least a dot of ~1.3 px, at most ~4 px across."""
    return float(np.clip(base * 0.5 * area_px / max(n, 1) / 1.93, 0.9, 9.0))


# --------------------------------------------------------------------------------------------
# Kernels


def _spaced_corners(n: int, fill: float = 0.78) -> np.ndarray:
    """Corner coordinates of a 2n-1 cell grid whose even cells are cubes of width ``fill``
    centred on 0..n-1 and whose odd cells are the gaps between them."""
    h = fill / 2.0
    c = np.empty(2 * n, np.float64)
    c[0::2] = np.arange(n) - h
    c[1::2] = np.arange(n) + h
    return c


def draw_kernel_cube(ax, cube: np.ndarray, dilation: Sequence[int] = (1, 1, 1), *,
                     vmin: float | None = None, vmax: float | None = None, cmap: str = "viridis",
                     alpha_min: float = 0.02, alpha_max: float = 0.9, alpha_gamma: float = 1.6) -> None:
    """Draw one kernel magnitude cube with ``ax.voxels`` on a 3D axes: one separated cube per
    tap (so inner taps stay visible), colour and opacity increasing with the magnitude from
    ``vmin`` (default: the cube's min) to ``vmax`` (default: its max)."""
    import matplotlib

    values, filled = embed_dilated(cube, dilation)
    vmin = float(np.min(cube)) if vmin is None else float(vmin)
    vmax = float(np.max(cube)) if vmax is None else float(vmax)
    span = vmax - vmin
    rel = np.clip((values - vmin) / span, 0.0, 1.0) if span > 0 else np.ones_like(values)
    n = values.shape
    # spaced grid: tap (i, j, k) -> cell (2i, 2j, 2k); odd cells are empty gaps
    big = tuple(2 * s - 1 for s in n)
    f2 = np.zeros(big, bool)
    f2[::2, ::2, ::2] = filled
    colors = np.zeros(big + (4,), np.float32)
    rgba = matplotlib.colormaps[cmap](rel)
    rgba[..., 3] = alpha_min + (alpha_max - alpha_min) * rel ** alpha_gamma
    colors[::2, ::2, ::2] = rgba
    x, y, z = np.meshgrid(*[_spaced_corners(s) for s in n], indexing="ij")
    ax.voxels(x, y, z, f2, facecolors=colors, edgecolor=(0, 0, 0, 0.06), linewidth=0.2, shade=False)
    ax.set_box_aspect(tuple(max(s, 1) for s in n))
    ax.set_xlim(-0.5, n[0] - 0.5)
    ax.set_ylim(-0.5, n[1] - 0.5)
    ax.set_zlim(-0.5, n[2] - 0.5)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_zticks([])
    ax.set_xlabel("x", fontsize=6, labelpad=-14)
    ax.set_ylabel("y", fontsize=6, labelpad=-14)
    ax.set_zlabel("z", fontsize=6, labelpad=-14)
    ax.view_init(elev=22, azim=-58)


def kernel_grid_figure(
    cubes: Sequence[Sequence[np.ndarray | None]],
    row_labels: Sequence[str],
    col_labels: Sequence[str] | None = None,
    dilations: Sequence[Sequence[Sequence[int]]] | None = None,
    *,
    title: str | None = None,
    normalize: str = "cell",
    profile: bool = True,
    cmap: str = "viridis",
    size: tuple[int, int] | None = None,
    dpi: int = 100,
):
    """Grid of focal kernel magnitude cubes: ``cubes[row][col]`` is a ``(k0, k1, k2)`` array of
    channel-averaged ``|W|`` (rows: U-Net levels, columns: focal levels; None leaves a cell
    empty). Each cell's title gives the kernel size and its magnitude-weighted RMS tap distance
    relative to a uniform kernel's ("spread": > 1 = weight towards the rim, longer range).
    ``profile`` adds a last column with each row's radial profiles (mean |W| per ring of taps,
    relative to the kernel's mean, against the ring's distance in voxels of the level).

    normalize: colour / opacity scale from min to max of each kernel ('cell', default: shows
      the shape), of each row ('row') or of all kernels ('all': shows which kernels carry
      more weight).
    """
    rows = len(cubes)
    cols = max((len(r) for r in cubes), default=0)
    if rows == 0 or cols == 0:
        raise ValueError("kernel_grid_figure: no kernels")
    if normalize not in ("cell", "row", "all"):
        raise ValueError(f"normalize must be 'cell', 'row' or 'all', got {normalize!r}")
    ncols = cols + (1 if profile else 0)
    size, ref = _size(size, default_size("kernel_grid_figure", rows=rows, cols=cols, profile=profile), dpi)
    fig = new_figure(size, dpi)
    top = 1.0 - 62.0 / ref[1]
    wr = [1.0] * cols + ([0.9] if profile else []) + [0.05]
    gs = fig.add_gridspec(rows, ncols + 1, width_ratios=wr, left=0.06, right=0.95, bottom=0.04,
                          top=top, wspace=0.12, hspace=0.32)
    present = [c for r in cubes for c in r if c is not None]
    all_lo, all_hi = min(float(np.min(c)) for c in present), max(float(np.max(c)) for c in present)
    for i, row in enumerate(cubes):
        rc = [c for c in row if c is not None]
        row_lo = min((float(np.min(c)) for c in rc), default=0.0)
        row_hi = max((float(np.max(c)) for c in rc), default=1.0)
        pax = fig.add_subplot(gs[i, cols]) if profile else None
        for j in range(cols):
            cube = row[j] if j < len(row) else None
            ax = fig.add_subplot(gs[i, j], projection="3d")
            if cube is None:
                ax.set_axis_off()
                continue
            dil = (1, 1, 1) if dilations is None else tuple(dilations[i][j])
            lo, hi = {"cell": (None, None), "row": (row_lo, row_hi), "all": (all_lo, all_hi)}[normalize]
            draw_kernel_cube(ax, cube, dil, vmin=lo, vmax=hi, cmap=cmap)
            spread = kernel_spread(cube, dil)
            uni = uniform_spread(cube.shape, dil)
            ks = "x".join(str(s) for s in cube.shape)
            ds = "" if dil == (1, 1, 1) else " d" + "x".join(str(d) for d in dil)
            head = (col_labels[j] + "\n") if (col_labels and i == 0) else ""
            ax.set_title(f"{head}k{ks}{ds}  spread {spread / uni if uni else 0:.2f}\n"
                         f"|W| {float(np.min(cube)):.2g}..{float(np.max(cube)):.2g}", fontsize=7, pad=-2)
            if j == 0:
                ax.text2D(-0.1, 0.5, row_labels[i], transform=ax.transAxes, rotation=90,
                          va="center", ha="center", fontsize=9)
            if pax is not None:
                r, p = radial_profile(cube, dil)
                label = col_labels[j] if col_labels else f"k{ks}"
                pax.plot(r, p, marker="o", markersize=3, lw=1.2, color=GATE_COLORS[j % len(GATE_COLORS)],
                         label=label)
        if pax is not None:
            pax.axhline(1.0, color="k", lw=0.6, ls=":")
            pax.tick_params(labelsize=6)
            pax.set_xlabel("ring distance [voxels]", fontsize=6, labelpad=1)
            pax.set_ylabel("mean |W| / kernel mean", fontsize=6, labelpad=1)
            pax.legend(fontsize=5, loc="best", framealpha=0.6)
            if i == 0:
                pax.set_title("radial profile", fontsize=8)
    import matplotlib
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    cax = fig.add_subplot(gs[:, ncols])
    sm = ScalarMappable(norm=Normalize(0, 1), cmap=matplotlib.colormaps[cmap])
    cb = fig.colorbar(sm, cax=cax)
    cb.set_label({"cell": "kernel", "row": "level", "all": "all kernels"}[normalize]
                 + ": (|W| - min) / (max - min)   (colour and opacity)", fontsize=7)
    cb.ax.tick_params(labelsize=6)
    fig.suptitle(title or "focal kernels: channel-averaged |W|", fontsize=10, y=1.0 - 6.0 / ref[1],
                 va="top")
    return fig


# --------------------------------------------------------------------------------------------
# Gates


def _gate_palette(names: Sequence[str]) -> list[str]:
    out, j = [], 0
    for n in names:
        if n.startswith("global"):
            out.append(GLOBAL_COLOR)
        else:
            out.append(GATE_COLORS[j % len(GATE_COLORS)])
            j += 1
    return out


def gates_bev_figure(
    xy: np.ndarray,
    point_rows: np.ndarray,
    voxel_gates: np.ndarray,
    names: Sequence[str],
    *,
    extent: float | None = None,
    title: str | None = None,
    size: tuple[int, int] | None = None,
    dpi: int = 100,
    max_points: int = 200_000,
):
    """Bird's-eye views of SFPM gates at one U-Net level.

    xy: [P, 2] point positions; point_rows: [P] each point's voxel row at that level (< 0:
    no voxel, not drawn); voxel_gates: [N, G] gate weights per voxel (G = focal levels +
    global). Panel 1: each point coloured by its voxel's dominant gate (argmax over G; the
    legend gives the share of voxels); then one panel per gate with its value (shared scale).
    """
    xy = np.asarray(xy, np.float32)
    rows = np.asarray(point_rows)
    g = np.asarray(voxel_gates, np.float32)
    num_g = g.shape[1]
    if len(names) != num_g:
        raise ValueError(f"{num_g} gates but {len(names)} names")
    keep = rows >= 0
    xy, rows = xy[keep], rows[keep]
    if xy.shape[0] > max_points:
        sel = np.random.default_rng(0).choice(xy.shape[0], max_points, replace=False)
        xy, rows = xy[sel], rows[sel]
    panels = 1 + num_g
    size, ref = _size(size, default_size("gates_bev_figure", gates=num_g), dpi)
    fig = new_figure(size, dpi)
    extent = extent or auto_extent(xy)
    dom = g.argmax(1)
    colors = np.array([_hex_rgb(c) for c in _gate_palette(names)], np.float32)
    gs = fig.add_gridspec(2, panels, height_ratios=[1.0, 0.05], left=0.04, right=0.99,
                          bottom=0.1, top=0.86, wspace=0.22, hspace=0.25)
    panel_px = (ref[0] / panels) ** 2 * 0.6
    s = _point_size(xy.shape[0], panel_px)
    ax = fig.add_subplot(gs[0, 0])
    _bev_axes(ax, extent)
    ax.scatter(xy[:, 0], xy[:, 1], c=colors[dom[rows]], s=s, marker="o", linewidths=0, rasterized=True)
    ax.plot([0], [0], marker="^", color="white", markersize=4)
    ax.set_title("dominant gate (argmax)", fontsize=8)
    from matplotlib.lines import Line2D

    share = np.bincount(dom, minlength=num_g) / max(dom.size, 1)
    handles = [Line2D([], [], marker="s", linestyle="", color=colors[k],
                      label=f"{names[k]}: {100 * share[k]:.0f}% of voxels") for k in range(num_g)]
    ax.legend(handles=handles, loc="upper right", fontsize=6, framealpha=0.75, handletextpad=0.2,
              borderpad=0.3, labelspacing=0.25)
    lo, hi = np.percentile(g, [1, 99]) if g.size else (0.0, 1.0)
    if hi <= lo:
        hi = lo + 1e-6
    sc = None
    for k in range(num_g):
        ax = fig.add_subplot(gs[0, 1 + k])
        _bev_axes(ax, extent, labels=False)
        v = g[rows, k]
        order = np.argsort(v, kind="stable")
        sc = ax.scatter(xy[order, 0], xy[order, 1], c=v[order], s=s, marker="o", linewidths=0,
                        cmap="magma", vmin=lo, vmax=hi, rasterized=True)
        ax.set_title(f"gate: {names[k]}", fontsize=8)
    cax = fig.add_subplot(gs[1, 1:])
    cb = fig.colorbar(sc, cax=cax, orientation="horizontal") if num_g else None
    if cb is not None:
        cb.set_label("gate value (1st-99th percentile)", fontsize=7)
        cb.ax.tick_params(labelsize=6)
    fig.suptitle(title or "SFPM gates", fontsize=10)
    return fig


def _hex_rgb(h: str) -> tuple[float, float, float]:
    h = h.lstrip("#")
    return tuple(int(h[i:i + 2], 16) / 255.0 for i in (0, 2, 4))


def gates_hist_figure(
    voxel_gates: np.ndarray,
    voxel_labels: np.ndarray | None,
    names: Sequence[str],
    class_names: Sequence[str] = (),
    palette: Sequence[Sequence[int]] | None = None,
    *,
    ignore_label: int = 255,
    bins: int = 40,
    min_voxels: int = 20,
    title: str | None = None,
    size: tuple[int, int] | None = None,
    dpi: int = 100,
):
    """Distributions of each gate over the voxels of one level: per gate (rows) the histogram
    over all voxels and per class (density, step lines in the class colour), and a heat map of
    the mean gate per class (classes with at least ``min_voxels`` voxels).

    voxel_gates: [N, G]; voxel_labels: [N] majority class per voxel (ignore_label: none), or
    None (the per-class panels are left out).
    """
    g = np.asarray(voxel_gates, np.float32)
    n, num_g = g.shape
    if len(names) != num_g:
        raise ValueError(f"{num_g} gates but {len(names)} names")
    per_class = voxel_labels is not None and len(class_names) > 0
    cols = 3 if per_class else 1
    size, ref = _size(size, default_size("gates_hist_figure", gates=num_g, per_class=per_class), dpi)
    fig = new_figure(size, dpi)
    gcols = _gate_palette(names)
    wr = [1.0, 1.0, 0.9] if per_class else [1.0]
    gs = fig.add_gridspec(num_g, cols, width_ratios=wr, left=0.07, right=0.97 if not per_class else 0.93,
                          bottom=0.1, top=1.0 - 60.0 / ref[1], wspace=0.3, hspace=0.45)
    present: list[int] = []
    if per_class:
        lab = np.asarray(voxel_labels)
        k = len(class_names)
        ok = (lab != ignore_label) & (lab >= 0) & (lab < k)
        cnt = np.bincount(lab[ok], minlength=k)
        present = [c for c in range(k) if cnt[c] >= min_voxels]
        rgb = _rgb(palette, k)
    for r in range(num_g):
        v = g[:, r]
        lo, hi = (np.percentile(v, [0.5, 99.5]) if v.size else (0.0, 1.0))
        if hi <= lo:
            lo, hi = lo - 0.5, hi + 0.5
        edges = np.linspace(lo, hi, bins + 1)
        ax = fig.add_subplot(gs[r, 0])
        ax.hist(np.clip(v, lo, hi), bins=edges, color=gcols[r], alpha=0.85)
        ax.set_ylabel(names[r], fontsize=8)
        ax.tick_params(labelsize=6)
        ax.axvline(float(np.mean(v)) if v.size else 0.0, color="k", lw=0.8, ls="--")
        if r == 0:
            ax.set_title(f"all voxels ({n})", fontsize=8)
        if per_class:
            ax2 = fig.add_subplot(gs[r, 1])
            for c in present:
                vc = np.clip(v[lab == c], lo, hi)
                ax2.hist(vc, bins=edges, density=True, histtype="step", color=rgb[c], lw=1.1,
                         label=class_names[c])
            ax2.tick_params(labelsize=6)
            if r == 0:
                ax2.set_title("per class (density)", fontsize=8)
                if present:
                    ax2.legend(fontsize=5, ncol=2, loc="upper right", framealpha=0.6)
    if per_class:
        ax3 = fig.add_subplot(gs[:, 2])
        if present:
            means = np.array([[g[lab == c, r].mean() for r in range(num_g)] for c in present])
            im = ax3.imshow(means, aspect="auto", cmap="viridis")
            ax3.set_yticks(range(len(present)))
            ax3.set_yticklabels([f"{class_names[c]} ({cnt[c]})" for c in present], fontsize=6)
            ax3.set_xticks(range(num_g))
            ax3.set_xticklabels(names, fontsize=6, rotation=30, ha="right")
            for i in range(means.shape[0]):
                for j in range(num_g):
                    ax3.text(j, i, f"{means[i, j]:.2f}", ha="center", va="center", fontsize=5,
                             color="w" if means[i, j] < means.mean() else "k")
            cb = fig.colorbar(im, ax=ax3, fraction=0.08, pad=0.02)
            cb.ax.tick_params(labelsize=6)
        else:
            ax3.text(0.5, 0.5, "no class with enough voxels", ha="center", va="center", fontsize=8)
            ax3.set_axis_off()
        ax3.set_title("mean gate per class", fontsize=8)
    fig.suptitle(title or "SFPM gate distributions", fontsize=10)
    return fig


# --------------------------------------------------------------------------------------------
# Correlation


def correlation_figure(
    xy: np.ndarray,
    values: np.ndarray,
    query_xy: Sequence[float],
    *,
    query_size: float | None = None,
    extent: float | None = None,
    zoom: float | None = None,
    vmin: float = -1.0,
    vmax: float = 1.0,
    cmap: str = "RdBu_r",
    label: str = "cosine similarity",
    title: str | None = None,
    size: tuple[int, int] | None = None,
    dpi: int = 100,
    max_points: int = 200_000,
):
    """Bird's-eye views of a per-point scalar (e.g. the cosine similarity between the query
    voxel's SFPM modulator and each point's ancestor voxel's), whole scene and zoomed around the
    query, which is marked (star; ``query_size`` metres: its voxel outlined).

    xy: [P, 2]; values: [P] (NaN: not drawn).
    """
    xy = np.asarray(xy, np.float32)
    v = np.asarray(values, np.float32)
    keep = np.isfinite(v)
    xy, v = xy[keep], v[keep]
    if xy.shape[0] > max_points:
        sel = np.random.default_rng(0).choice(xy.shape[0], max_points, replace=False)
        xy, v = xy[sel], v[sel]
    size, ref = _size(size, default_size("correlation_figure"), dpi)
    fig = new_figure(size, dpi)
    extent = extent or auto_extent(xy)
    zoom = zoom or max(extent / 5.0, 4.0 * (query_size or 1.0))
    qx, qy = float(query_xy[0]), float(query_xy[1])
    gs = fig.add_gridspec(1, 3, width_ratios=[1.0, 1.0, 0.04], left=0.06, right=0.93, bottom=0.09,
                          top=0.88, wspace=0.18)
    order = np.argsort(v, kind="stable")        # most similar drawn last (on top)
    panel_px = (ref[0] / 2) ** 2 * 0.7
    from matplotlib.patches import Rectangle

    sc = None
    for i, (ext, center, name) in enumerate([(extent, (0.0, 0.0), "scene"),
                                              (zoom, (qx, qy), f"zoom (±{zoom:.0f} m)")]):
        ax = fig.add_subplot(gs[0, i])
        _bev_axes(ax, ext, center=center)
        if i == 0:
            n_vis = xy.shape[0]
        else:
            inside = (np.abs(xy[:, 0] - qx) < ext) & (np.abs(xy[:, 1] - qy) < ext)
            n_vis = int(inside.sum())
        s = _point_size(n_vis, panel_px, base=1.0 if i == 0 else 1.5)
        sc = ax.scatter(xy[order, 0], xy[order, 1], c=v[order], s=s, marker="o", linewidths=0,
                        cmap=cmap, vmin=vmin, vmax=vmax, rasterized=True)
        ax.plot([qx], [qy], marker="*", markersize=14 if i else 11, markerfacecolor="yellow",
                markeredgecolor="black", markeredgewidth=0.8, linestyle="")
        if query_size and i == 1:
            ax.add_patch(Rectangle((qx - query_size / 2, qy - query_size / 2), query_size, query_size,
                                   fill=False, edgecolor="yellow", lw=1.0))
        if i == 0:
            ax.plot([0], [0], marker="^", color="white", markersize=4)
            ax.add_patch(Rectangle((qx - zoom, qy - zoom), 2 * zoom, 2 * zoom, fill=False,
                                   edgecolor="white", lw=0.6, ls="--"))
        ax.set_title(name, fontsize=8)
    cax = fig.add_subplot(gs[0, 2])
    cb = fig.colorbar(sc, cax=cax)
    cb.set_label(label, fontsize=8)
    cb.ax.tick_params(labelsize=6)
    fig.suptitle(title or label, fontsize=10)
    return fig


# --------------------------------------------------------------------------------------------
# Predictions


def _draw_points_3d(ax, xyz: np.ndarray, colors: np.ndarray, view: dict, panel_px: float) -> None:
    uv, depth, vis = perspective_project(xyz, **view)
    uv, depth, col = uv[vis], depth[vis], colors[vis]
    order = np.argsort(-depth, kind="stable")           # far first (painter's order)
    dist = view.get("distance", 40.0)
    s = _point_size(uv.shape[0], panel_px) * np.clip((dist / np.maximum(depth, 1e-3)) ** 2, 0.3, 4.0)
    ax.scatter(uv[order, 0], uv[order, 1], c=col[order], s=s[order], marker="o", linewidths=0,
               rasterized=True)
    ax.set_xlim(-1, 1)
    ax.set_ylim(-1, 1)
    ax.set_aspect("equal")
    ax.set_facecolor(BG_COLOR)
    ax.set_xticks([])
    ax.set_yticks([])


def predictions_figure(
    xyz: np.ndarray,
    labels: np.ndarray | None,
    pred: np.ndarray,
    class_names: Sequence[str],
    palette: Sequence[Sequence[int]] | None = None,
    *,
    ignore_label: int = 255,
    extent: float | None = None,
    view: dict | None = None,
    title: str | None = None,
    size: tuple[int, int] | None = None,
    dpi: int = 100,
    max_points: int = 200_000,
):
    """Ground truth | prediction | difference (correct grey, wrong red, ignored light), as a
    bird's-eye view (top row) and a perspective view (bottom row), with a class legend.

    xyz: [P, 3]; labels: [P] (ignore_label: unlabelled) or None; pred: [P] predicted class
    (ignore_label or < 0: no prediction, e.g. a point dropped by the voxelizer).
    """
    xyz = np.asarray(xyz, np.float32)
    pred = np.asarray(pred)
    k = len(class_names)
    lab = np.full(pred.shape, ignore_label, np.int64) if labels is None else np.asarray(labels)
    if xyz.shape[0] > max_points:
        sel = np.random.default_rng(0).choice(xyz.shape[0], max_points, replace=False)
        xyz, lab, pred = xyz[sel], lab[sel], pred[sel]
    rgb = _rgb(palette, k)
    pred_ok = (pred >= 0) & (pred < k) & (pred != ignore_label)
    lab_ok = (lab >= 0) & (lab < k) & (lab != ignore_label)
    gt_c = _label_colors(lab, rgb, ignore_label)
    pr_c = _label_colors(np.where(pred_ok, pred, ignore_label), rgb, ignore_label)
    scored = lab_ok & pred_ok
    wrong = scored & (pred != lab)
    diff_c = np.empty_like(gt_c)
    diff_c[:] = IGNORE_RGB
    diff_c[scored] = CORRECT_RGB
    diff_c[wrong] = WRONG_RGB
    acc = 1.0 - wrong.sum() / max(scored.sum(), 1)

    size, ref = _size(size, default_size("predictions_figure"), dpi)
    fig = new_figure(size, dpi)
    extent = extent or auto_extent(xyz[:, :2])
    view = dict(view or {})
    view.setdefault("distance", 0.9 * extent)
    gs = fig.add_gridspec(2, 4, width_ratios=[1, 1, 1, 0.42], left=0.04, right=0.995, bottom=0.03,
                          top=0.9, wspace=0.12, hspace=0.12)
    panel_px = (ref[0] / 3.4) ** 2 * 0.8
    names = ["ground truth" if labels is not None else "ground truth (none)", "prediction",
             f"difference (accuracy {100 * acc:.1f}%)" if labels is not None else "difference (no labels)"]
    for j, col in enumerate([gt_c, pr_c, diff_c]):
        ax = fig.add_subplot(gs[0, j])
        _bev_axes(ax, extent, labels=(j == 0))
        order = np.argsort(np.all(col == np.asarray(IGNORE_RGB, np.float32), axis=1) * -1, kind="stable")
        ax.scatter(xyz[order, 0], xyz[order, 1], c=col[order], s=_point_size(xyz.shape[0], panel_px),
                   marker="o", linewidths=0, rasterized=True)
        ax.plot([0], [0], marker="^", color="white", markersize=4)
        ax.set_title(names[j], fontsize=9)
        ax3 = fig.add_subplot(gs[1, j])
        _draw_points_3d(ax3, xyz, col, view, panel_px)
        if j == 0:
            ax3.set_ylabel("perspective", fontsize=8)
    from matplotlib.lines import Line2D

    lax = fig.add_subplot(gs[:, 3])
    lax.set_axis_off()
    n_gt = np.bincount(lab[lab_ok], minlength=k)
    n_pr = np.bincount(pred[pred_ok], minlength=k)
    handles = [Line2D([], [], marker="s", linestyle="", color=rgb[c], markersize=7,
                      label=f"{class_names[c]}  {n_gt[c]} / {n_pr[c]}")
               for c in range(k) if n_gt[c] or n_pr[c]]
    handles += [Line2D([], [], marker="s", linestyle="", color=IGNORE_RGB, markersize=7, label="ignore / none"),
                Line2D([], [], marker="s", linestyle="", color=CORRECT_RGB, markersize=7, label="correct"),
                Line2D([], [], marker="s", linestyle="", color=WRONG_RGB, markersize=7, label="wrong")]
    lax.legend(handles=handles, loc="center left", fontsize=7, frameon=False,
               title="class  points gt / pred", title_fontsize=7)
    fig.suptitle(title or "predictions", fontsize=11)
    return fig


def label_distribution_figure(
    counts: np.ndarray,
    class_names: Sequence[str],
    palette: Sequence[Sequence[int]] | None = None,
    *,
    ignore_count: int | None = None,
    title: str | None = None,
    size: tuple[int, int] | None = None,
    dpi: int = 100,
):
    """Bar chart of points per class (log scale), bars in the class colours, counts and shares
    written above the bars; ``ignore_count`` adds a grey 'ignore' bar."""
    counts = np.asarray(counts, np.int64)
    k = len(class_names)
    if counts.shape != (k,):
        raise ValueError(f"counts must have shape ({k},), got {counts.shape}")
    names = list(class_names)
    colors = list(_rgb(palette, k))
    vals = list(counts)
    if ignore_count is not None:
        names.append("ignore")
        colors.append(np.asarray(IGNORE_RGB))
        vals.append(int(ignore_count))
    vals = np.asarray(vals, np.int64)
    size, ref = _size(size, default_size("label_distribution_figure", bars=len(names)), dpi)
    fig = new_figure(size, dpi)
    ax = fig.add_axes([0.09, 0.25, 0.89, 0.63])
    x = np.arange(len(names))
    ax.bar(x, np.maximum(vals, 0), color=colors, edgecolor="black", linewidth=0.4)
    ax.set_yscale("log")
    top = max(int(vals.max()) if vals.size else 1, 1)
    ax.set_ylim(0.8, top * 8.0)
    total = max(int(counts.sum()), 1)
    for i, v in enumerate(vals):
        share = f"\n{100 * v / total:.2g}%" if (i < k and v) else ""
        ax.text(i, max(v, 1) * 1.15, f"{v:,}{share}" if v else "0", ha="center", va="bottom", fontsize=6)
    ax.set_xticks(x)
    ax.set_xticklabels(names, rotation=45, ha="right", fontsize=7)
    ax.set_ylabel("points", fontsize=8)
    ax.tick_params(axis="y", labelsize=7)
    ax.grid(axis="y", which="major", alpha=0.3)
    ax.set_title(title or "label distribution", fontsize=10)
    return fig


__all__ = [
    "correlation_figure",
    "default_size",
    "draw_kernel_cube",
    "figure_size_px",
    "gates_bev_figure",
    "gates_hist_figure",
    "kernel_grid_figure",
    "label_distribution_figure",
    "new_figure",
    "predictions_figure",
    "save_figure",
]
