"""Offscreen images and plots (matplotlib Agg): plain functions taking arrays and a path."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from taichi_sph.files import atomic_path  # noqa: E402


def save_figure(fig, path: str | Path, dpi: int = 120) -> Path:
    """Save a figure atomically and close it."""
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=dpi, format=path.suffix.lstrip(".") or "png")
    finally:
        plt.close(fig)
    return path


def plain(text: str) -> str:
    """A user's words (a file name) for a title, shown as written: a ``$`` is not read as mathtext, and a byte
    that is not UTF-8 (a surrogate of os.fsdecode) is shown as U+FFFD, which the font can draw."""
    return text.encode("utf-8", "surrogateescape").decode("utf-8", "replace").replace("$", r"\$")


RASTER_NODES = 200_000   # moving nodes above which a panel is an image of pixels (docs/conventions.md §6)
RASTER_PIXELS = 480      # that image's pixels along its longer side, at most ...
RASTER_NEIGHBOURS = 1.5  # ... halved until a pixel that holds a node has this many such pixels of its 8 around it,
#                          on average (a 3D lattice's projection is columns dx apart: 100^3 nodes leave 96 % of
#                          480^2 pixels empty, none beside another; a curve or a thin band has two or more)


def _pixels(x: np.ndarray, shape: tuple[int, int], extent) -> np.ndarray:
    """The flat index (row y, column x) of the pixel of each point (x, y) on ``shape`` pixels over ``extent``."""
    nx, ny = shape
    ix = np.clip(((x[:, 0] - extent[0]) / (extent[1] - extent[0]) * nx).astype(np.int64), 0, nx - 1)
    iy = np.clip(((x[:, 1] - extent[2]) / (extent[3] - extent[2]) * ny).astype(np.int64), 0, ny - 1)
    return iy * nx + ix


def pixel_extremes(x: np.ndarray, values: np.ndarray, shape: tuple[int, int], extent) -> np.ndarray:
    """An image (rows y, columns x) of the points (x, y) binned on ``shape`` pixels over ``extent`` (x0, x1, y0,
    y1): in each pixel the value of largest magnitude among its points (the max for |grad*1|; either sign kept
    for a signed error), NaN where no point falls."""
    nx, ny = shape
    pixel = _pixels(x, shape, extent)
    order = np.lexsort((np.abs(values), pixel))          # by pixel, the largest magnitude last
    last = np.r_[pixel[order][1:] != pixel[order][:-1], True]
    img = np.full(nx * ny, np.nan)
    img[pixel[order][last]] = values[order][last]
    return img.reshape(ny, nx)


def pixel_means(x: np.ndarray, values: np.ndarray, shape: tuple[int, int], extent) -> np.ndarray:
    """As :func:`pixel_extremes`, but each pixel holds the mean of its points' values (a material colour such as
    the initial y of an advection frame, where an extreme would favour one end of the colour map)."""
    nx, ny = shape
    pixel = _pixels(x, shape, extent)
    count = np.bincount(pixel, minlength=nx * ny)
    total = np.bincount(pixel, weights=values, minlength=nx * ny)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / count, np.nan).reshape(ny, nx)


MAX_ASPECT = 8.0   # a cloud's picture wider (or taller) than this is drawn this wide, its short axis stretched
RING = np.array([[1.0, 1.0, 1.0], [1.0, 0.0, 1.0], [1.0, 1.0, 1.0]])   # a pixel's 8 neighbours


def fill_holes(img: np.ndarray, least: int = 5) -> np.ndarray:
    """``img`` with each empty (NaN) pixel that has at least ``least`` of its 8 neighbours filled set to their mean:
    the pixels that no node of a dense cloud happens to fall in, while the outside of the cloud (at most 3 filled
    neighbours along a straight edge) stays empty."""
    from scipy.ndimage import convolve

    filled = ~np.isnan(img)
    total = convolve(np.where(filled, img, 0.0), RING, mode="constant")
    near = np.rint(convolve(filled.astype(float), RING, mode="constant"))
    hole = ~filled & (near >= least)
    out = img.copy()
    out[hole] = total[hole] / near[hole]
    return out


def raster_shape(x: np.ndarray, extent, longest: int = RASTER_PIXELS) -> tuple[int, int]:
    """Pixels (nx, ny) of the image of the points x over ``extent``: ``longest`` along the longer side, halved
    until a pixel that holds a point has RASTER_NEIGHBOURS such pixels among its 8 neighbours, on average."""
    from scipy.ndimage import convolve

    span = np.array([extent[1] - extent[0], extent[3] - extent[2]])
    while True:
        nx, ny = (int(v) for v in np.maximum(1, np.round(longest * span / span.max())))
        held = np.zeros(nx * ny, bool)
        held[_pixels(x, (nx, ny), extent)] = True
        held = held.reshape(ny, nx)
        beside = convolve(held.astype(float), RING, mode="constant")[held]
        if longest <= 16 or beside.mean() >= RASTER_NEIGHBOURS:
            return nx, ny
        longest //= 2


def stretch_of(x: np.ndarray) -> tuple[int, float]:
    """(axis, factor): the short axis of the points' (x, y) extent and how much a picture stretches it so that the
    picture is at most MAX_ASPECT times wider than tall (or taller than wide); factor 1: drawn to scale."""
    span = np.ptp(np.asarray(x)[:, :2], axis=0) if len(x) else np.ones(2)
    short = int(np.argmin(span))
    ratio = span[1 - short] / span[short] if span[short] > 0 else np.inf
    return short, (float(ratio / MAX_ASPECT) if ratio > MAX_ASPECT else 1.0)


def _raster(ax, x: np.ndarray, values: np.ndarray | None, cmap, vmin, vmax, reduce=pixel_extremes,
            stretch: tuple[int, float] = (1, 1.0)):
    """``reduce`` (:func:`pixel_extremes` or :func:`pixel_means`) of the moving nodes drawn as an image: a scatter
    of that many points overdraws its pixels anyway, and Agg draws it slowly (docs/conventions.md §6); of
    :func:`raster_shape`'s pixels, counted on the picture as drawn (``stretch``: :func:`stretch_of`)."""
    lo, hi = x[:, :2].min(axis=0), x[:, :2].max(axis=0)
    span = np.maximum(hi - lo, 1e-300)
    extent = (lo[0], lo[0] + span[0], lo[1], lo[1] + span[1])
    axis, factor = stretch
    scale = np.where(np.arange(2) == axis, factor, 1.0)   # the pixels of the picture as drawn: its short axis stretched
    nx, ny = raster_shape(x[:, :2] * scale, (lo[0] * scale[0], (lo[0] + span[0]) * scale[0],
                                             lo[1] * scale[1], (lo[1] + span[1]) * scale[1]))
    if values is None:
        img = np.where(np.isnan(reduce(x, np.ones(len(x)), (nx, ny), extent)), np.nan, 0.0)
        cmap, vmin, vmax = matplotlib.colors.ListedColormap(["tab:blue"]), 0.0, 1.0
    else:
        img = reduce(x, np.asarray(values, float), (nx, ny), extent)
    return ax.imshow(img, origin="lower", extent=extent, cmap=cmap, vmin=vmin, vmax=vmax, interpolation="nearest",
                     aspect="equal" if factor == 1.0 else "auto")


def draw_cloud(ax, fig, x: np.ndarray, fixed: np.ndarray, values: np.ndarray | None, title: str = "",
               label: str = "", cmap: str = "viridis", vmin: float | None = None, vmax: float | None = None,
               size: float | None = None) -> None:
    """Scatter the moving nodes coloured by ``values`` (one per node) and the fixed nodes as grey crosses; above
    RASTER_NODES moving nodes an image of :func:`pixel_extremes` instead of the scatter.

    3D clouds are drawn as their (x, y) projection, the fixed nodes only outside the moving nodes' (x, y) extent:
    the layers below and above them project onto the whole picture.
    """
    x = np.asarray(x)
    fixed = np.asarray(fixed, bool)
    moving = ~fixed
    s = size if size is not None else max(0.5, min(30.0, 12000.0 / max(len(x), 1)))
    shown = fixed
    if x.shape[1] == 3 and moving.any():
        lo, hi = x[moving, :2].min(axis=0), x[moving, :2].max(axis=0)
        shown = fixed & ((x[:, :2] < lo) | (x[:, :2] > hi)).any(axis=1)
    ax.scatter(x[shown, 0], x[shown, 1], s=s * 0.8, c="0.6", marker="x", linewidths=0.6)
    stretch = stretch_of(x[moving] if moving.any() else x)
    if np.count_nonzero(moving) > RASTER_NODES:
        im = _raster(ax, x[moving], None if values is None else np.asarray(values)[moving], cmap, vmin, vmax,
                     stretch=stretch)
        if values is not None:
            fig.colorbar(im, ax=ax, label=label, shrink=0.8)
    elif values is None:
        ax.scatter(x[moving, 0], x[moving, 1], s=s, c="tab:blue")
    else:
        sc = ax.scatter(x[moving, 0], x[moving, 1], s=s, c=np.asarray(values)[moving], cmap=cmap, vmin=vmin, vmax=vmax)
        fig.colorbar(sc, ax=ax, label=label, shrink=0.8)
    labels = ["x", "y"]
    axis, factor = stretch
    if factor > 1.0:   # a thin cloud drawn to scale is a line, its short axis's ticks printed over each other
        ax.set_aspect("auto")
        ax.set_box_aspect(1.0 / MAX_ASPECT if axis == 1 else MAX_ASPECT)
        labels[axis] += f" (stretched {factor:.3g}x)"
    else:
        ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)
    ax.set_xlabel(labels[0])
    ax.set_ylabel(labels[1])


def plot_cloud_panels(x: np.ndarray, fixed: np.ndarray, panels: list[tuple[str, np.ndarray, str]],
                      path: str | Path, suptitle: str = "") -> Path:
    """Several colourings of one cloud side by side: panels = [(title, values, colour-bar label), ...]."""
    k = len(panels)
    fig, axes = plt.subplots(1, k, figsize=(5.2 * k, 4.8), squeeze=False)
    for ax, (title, values, label) in zip(axes[0], panels):
        draw_cloud(ax, fig, x, fixed, values, title, label=label)
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def _axes(ax, xlabel: str, ylabel: str, title: str, logx: bool = True, logy: bool = True) -> None:
    """Scales, labels, title and grid of a line plot."""
    for (lo, hi), log, set_lim in ((ax.dataLim.intervalx, logx, ax.set_xlim), (ax.dataLim.intervaly, logy, ax.set_ylim)):
        if np.isfinite(lo) and lo == hi:   # one point (a study of one run): a range around it, not a singular one
            set_lim(*((lo / 2, lo * 2) if log and lo > 0 else (lo - 0.5, lo + 0.5)))
    ax.set_xscale("log" if logx else "linear")
    ax.set_yscale("log" if logy else "linear")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)


def plot_lines(series: dict[str, tuple[np.ndarray, np.ndarray]], path: str | Path, xlabel: str, ylabel: str,
               title: str = "", logx: bool = False, logy: bool = False, markers: bool = False) -> Path:
    """One curve per entry of ``series`` {label: (x, y)}."""
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for label, (xs, ys) in series.items():
        ax.plot(xs, ys, marker="o" if markers else None, ms=3, label=label)
    _axes(ax, xlabel, ylabel, title, logx, logy)
    if len(series) > 1:
        ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)


# ------------------------------------------------------------------------------ advection (paper figures 10-20)


def _draw_frame(ax, x: np.ndarray, fixed: np.ndarray, colour: np.ndarray, s: float, limits) -> None:
    """Moving nodes coloured by ``colour`` in [0, 1] (jet), fixed nodes as black squares, box limits, equal axes;
    above RASTER_NODES moving nodes an image of their :func:`pixel_means` (:func:`fill_holes`) instead of their
    scatter."""
    moving = ~fixed
    ax.scatter(x[fixed, 0], x[fixed, 1], s=s * 0.7, c="black", marker="s", linewidths=0)   # above an image (its zorder)
    if np.count_nonzero(moving) > RASTER_NODES:
        _raster(ax, x[moving], np.asarray(colour)[moving], "jet", 0.0, 1.0,
                reduce=lambda *a: fill_holes(pixel_means(*a)))
    else:
        ax.scatter(x[moving, 0], x[moving, 1], s=s, c=np.asarray(colour)[moving], cmap="jet", vmin=0.0, vmax=1.0,
                   linewidths=0)
    if limits is not None:
        ax.set_xlim(limits[0][0], limits[1][0])
        ax.set_ylim(limits[0][1], limits[1][1])
    ax.set_aspect("equal")


def _frame_figure(x: np.ndarray, fixed: np.ndarray, colour: np.ndarray, title: str, limits, px: int):
    """A figure of one advection frame: moving nodes coloured by ``colour`` (initial y), fixed nodes black."""
    x, fixed = np.asarray(x), np.asarray(fixed, bool)
    inches = px / 100.0
    fig = plt.figure(figsize=(inches, inches), dpi=100)
    ax = fig.add_axes([0.02, 0.02, 0.96, 0.90])
    _draw_frame(ax, x, fixed, colour, max(0.3, min(20.0, 0.18 * px * px / max(len(x), 1) / 4.0)), limits)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=8)
    return fig


def advect_frame(x: np.ndarray, fixed: np.ndarray, colour: np.ndarray, path: str | Path | None = None,
                 title: str = "", limits=None, px: int = 480):
    """One frame (figures 10-14): nodes coloured by their initial y in [0, 1], fixed nodes black squares.

    Writes a PNG when ``path`` is given (returns the path), else returns the RGB image (px, px, 3) uint8.
    3D clouds are drawn as their (x, y) projection.
    """
    fig = _frame_figure(x, fixed, colour, title, limits, px)
    if path is not None:
        return save_figure(fig, path, dpi=100)
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return img


def write_gif(frames: list[np.ndarray], path: str | Path, fps: float = 12.0) -> Path:
    """An animated GIF (looping) of RGB frames at ``fps`` frames a second, written atomically with imageio's pillow
    plugin (its ``duration`` is in milliseconds; a GIF stores hundredths of a second)."""
    import imageio.v3 as iio

    path = Path(path)
    with atomic_path(path) as tmp:
        iio.imwrite(tmp, list(frames), plugin="pillow", extension=".gif", duration=1000.0 / fps, loop=0)
    return path


def plot_stokes_series(series: dict[str, np.ndarray], path: str | Path, title: str = "",
                       reverse_at: float | None = None, logy: bool = False) -> Path:
    """Mean (left) and max (right, log scale) Stokes default against time (figures 15-17).

    series {label: [[t, mean, max, ...], ...]}; ``logy`` puts the means on a log scale too.
    """
    fig, (ax_mean, ax_max) = plt.subplots(1, 2, figsize=(11.0, 4.2))
    for k, (label, data) in enumerate(series.items()):
        d = np.asarray(data, float)
        ax_mean.plot(d[:, 0], d[:, 1], color=f"C{k % 10}", label=label)
        ax_max.plot(d[:, 0], np.maximum(d[:, 2], 1e-300), color=f"C{k % 10}", lw=0.9, label=label)
    for ax, what in ((ax_mean, "mean"), (ax_max, "max")):
        if reverse_at is not None:
            ax.axvline(reverse_at, color="0.5", lw=0.8, ls=":")
        ax.set_xlabel("t")
        ax.set_ylabel(f"{what} |grad* 1| over moving nodes")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    ax_max.set_yscale("log")
    maxima = np.concatenate([np.asarray(d, float)[:, 2] for d in series.values()]) if series else np.ones(1)
    if np.any(maxima > 0):
        ax_max.set_ylim(bottom=1e-2 * float(np.median(maxima[maxima > 0])))   # t = 0 on a lattice is ~1e-13
    if logy:
        ax_mean.set_yscale("log")
        medians = [float(np.median(np.asarray(d, float)[:, 1])) for d in series.values() if len(d)]
        if medians and min(medians) > 0:
            ax_mean.set_ylim(bottom=0.3 * min(medians))   # the lattice's ~1e-13 at t = 0 would squash the plot
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_loglog_families(families: dict[str, tuple[np.ndarray, np.ndarray]], path: str | Path, xlabel: str,
                         ylabel: str, title: str = "", fits: dict[str, tuple[float, float]] | None = None
                         ) -> Path | None:
    """Log-log curves, one per family {label: (x, y)}, with optional fitted lines {label: (exponent, log c)}
    (figures 18-20: averaged Stokes default against h per gamma, or against gamma per N); points a log axis cannot
    show are left out, and with none left no figure is drawn (None)."""
    shown = {}
    for label, (xs, ys) in families.items():
        xs, ys = np.asarray(xs, float), np.asarray(ys, float)
        keep = np.isfinite(xs) & np.isfinite(ys) & (xs > 0) & (ys > 0)
        if keep.any():
            shown[label] = (xs[keep], ys[keep])
    if not shown:
        return None
    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    for k, (label, (xs, ys)) in enumerate(shown.items()):
        order = np.argsort(xs)
        ax.plot(xs[order], ys[order], "o-", color=f"C{k % 10}", ms=4, label=label)
        if fits and label in fits:
            a, c = fits[label]
            ax.plot(xs[order], np.exp(c) * xs[order] ** a, ":", color=f"C{k % 10}", lw=1)
    _axes(ax, xlabel, ylabel, title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


def advect_strip(panels: list[tuple[str, np.ndarray]], fixed: np.ndarray, colour: np.ndarray, path: str | Path,
                 limits=None, suptitle: str = "") -> Path:
    """Clouds side by side (figures 10-14): panels [(title, x (N, d))], each coloured by ``colour`` (initial y)."""
    fixed = np.asarray(fixed, bool)
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4.4), squeeze=False)
    for ax, (title, x) in zip(axes[0], panels):
        _draw_frame(ax, np.asarray(x), fixed, colour, max(0.3, min(20.0, 9000.0 / len(x))), limits)
        ax.set_title(title, fontsize=9)
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


# ------------------------------------------------------------------------------ diffusion (paper figures 5-9)


def plot_solution_error(x: np.ndarray, fixed: np.ndarray, u: np.ndarray, error: np.ndarray, path: str | Path,
                        title: str = "") -> Path:
    """Figures 5-6: the computed solution and the signed error u - u* side by side (error on a symmetric scale)."""
    fig, axes = plt.subplots(1, 2, figsize=(10.8, 4.8))
    draw_cloud(axes[0], fig, x, fixed, u, "solution u", label="u")
    e = np.asarray(error, float)[~np.asarray(fixed, bool)]
    lim = float(np.max(np.abs(e))) if e.size and np.max(np.abs(e)) > 0 else 1.0
    draw_cloud(axes[1], fig, x, fixed, error, "signed error u - u*", label="u - u*", cmap="RdBu_r", vmin=-lim, vmax=lim)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_convergence(curves: dict[str, tuple[np.ndarray, np.ndarray]], path: str | Path, xlabel: str, ylabel: str,
                     title: str = "", orders: dict[str, float] | None = None, slopes: tuple[float, ...] = (1.0, 2.0),
                     styles: dict[str, str] | None = None) -> Path:
    """Log-log error curves {label: (x, y)} (figures 7-9: error against dx per Stokes threshold; work-precision),
    the fitted order in each label, and reference slopes drawn from the lower left corner."""
    fig, ax = plt.subplots(figsize=(8.4 if len(curves) > 4 else 6.8, 4.8))
    xs_all, ys_all = [], []
    for k, (label, (xs, ys)) in enumerate(curves.items()):
        xs, ys = np.asarray(xs, float), np.asarray(ys, float)
        keep = np.isfinite(xs) & np.isfinite(ys) & (xs > 0) & (ys > 0)
        xs, ys = xs[keep], ys[keep]
        if not len(xs):
            continue
        order = np.argsort(xs)
        text = label if not orders or orders.get(label) is None else f"{label} (order {orders[label]:.2f})"
        style = (styles or {}).get(label, "o-")
        ax.plot(xs[order], ys[order], style, color=f"C{k % 10}", ms=4, lw=1.2, label=text)
        xs_all += list(xs)
        ys_all += list(ys)
    if xs_all and slopes:
        x0, x1 = min(xs_all), max(xs_all)
        y0 = min(ys_all)
        for p, ls in zip(slopes, (":", "--", "-.")):
            if x1 > x0:
                ax.plot([x0, x1], [y0, y0 * (x1 / x0) ** p], ls, color="0.4", lw=0.8, label=f"slope {p:g}")
    _axes(ax, xlabel, ylabel, title)
    if len(curves) > 4:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    else:
        ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_work_precision(series: dict[tuple, tuple[np.ndarray, np.ndarray]], path: str | Path,
                        thresholds: list | None = None, title: str = "error against run time (relax + assemble + "
                        "solve)") -> Path:
    """Work-precision plot: series {(laplacian, gradient, threshold): (seconds, error)}, one panel per gradient
    (shared axes), colour by threshold, filled markers and solid lines for the weak Laplacian, open squares and
    dashed lines for Fatehi-Manzari."""
    from matplotlib.lines import Line2D

    thresholds = thresholds if thresholds is not None else sorted({k[2] for k in series}, key=str)
    colour = {t: plt.cm.viridis(k / max(1, len(thresholds) - 1)) for k, t in enumerate(thresholds)}
    grads = [g for g in ("class", "r0", "r1") if any(k[1] == g for k in series)] or \
        sorted({k[1] for k in series})
    fig, axes = plt.subplots(1, len(grads), figsize=(4.6 * len(grads) + 1.8, 4.6), sharex=True, sharey=True,
                             squeeze=False)
    for ax, grad in zip(axes[0], grads):
        for (lap, g, th), (ts, es) in series.items():
            if g != grad:
                continue
            ts, es = np.asarray(ts, float), np.asarray(es, float)
            keep = (ts > 0) & (es > 0) & np.isfinite(ts) & np.isfinite(es)
            if not keep.any():
                continue
            fm = lap == "fatehi_manzari"
            ax.plot(ts[keep], es[keep], "--" if fm else "-", marker="s" if fm else "o", ms=3.5,
                    mfc="none" if fm else colour.get(th, "k"), color=colour.get(th, "k"), lw=0.9)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("run time (s)")
        ax.set_title(f"relaxed with {grad}", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("relative L2 error")
    handles = [Line2D([], [], color=colour[t], marker="o", lw=1, label="raw cloud" if t is None else f"Stokes <= {t:g}")
               for t in thresholds]
    handles += [Line2D([], [], color="k", marker="o", lw=1, label="weak (gradient of the panel)"),
                Line2D([], [], color="k", marker="s", mfc="none", ls="--", lw=1, label="Fatehi-Manzari")]
    fig.legend(handles=handles, loc="center right", fontsize=7, frameon=False)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0, 1 - 1.7 / (4.6 * len(grads) + 1.8), 1))
    return save_figure(fig, path)
