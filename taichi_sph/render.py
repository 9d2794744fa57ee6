"""Offscreen images and plots (matplotlib Agg): plain functions taking arrays and a path."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .output import atomic_target  # noqa: E402


def save_figure(fig, path: str | Path, dpi: int = 120) -> Path:
    """Save a figure atomically and close it."""
    path = Path(path)
    tmp = atomic_target(path)
    fig.savefig(tmp, dpi=dpi, format=path.suffix.lstrip(".") or "png")
    plt.close(fig)
    os.replace(tmp, path)
    return path


def draw_cloud(ax, fig, x: np.ndarray, fixed: np.ndarray, values: np.ndarray | None, title: str = "",
               label: str = "", cmap: str = "viridis", vmin: float | None = None, vmax: float | None = None,
               size: float | None = None) -> None:
    """Scatter the moving nodes coloured by ``values`` (one per node) and the fixed nodes as grey crosses.

    3D clouds are drawn as their (x, y) projection.
    """
    x = np.asarray(x)
    fixed = np.asarray(fixed, bool)
    moving = ~fixed
    s = size if size is not None else max(0.5, min(30.0, 12000.0 / max(len(x), 1)))
    ax.scatter(x[fixed, 0], x[fixed, 1], s=s * 0.8, c="0.6", marker="x", linewidths=0.6)
    if values is None:
        ax.scatter(x[moving, 0], x[moving, 1], s=s, c="tab:blue")
    else:
        sc = ax.scatter(x[moving, 0], x[moving, 1], s=s, c=np.asarray(values)[moving], cmap=cmap, vmin=vmin, vmax=vmax)
        fig.colorbar(sc, ax=ax, label=label, shrink=0.8)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("x")
    ax.set_ylabel("y")


def plot_cloud(x: np.ndarray, fixed: np.ndarray, values: np.ndarray | None, path: str | Path, title: str = "",
               **style) -> Path:
    """One cloud picture (see :func:`draw_cloud` for the style keywords)."""
    fig, ax = plt.subplots(figsize=(6.4, 5.6))
    draw_cloud(ax, fig, x, fixed, values, title, **style)
    fig.tight_layout()
    return save_figure(fig, path)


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


def plot_lines(series: dict[str, tuple[np.ndarray, np.ndarray]], path: str | Path, xlabel: str, ylabel: str,
               title: str = "", logx: bool = False, logy: bool = False, markers: bool = False) -> Path:
    """One curve per entry of ``series`` {label: (x, y)}."""
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for label, (xs, ys) in series.items():
        ax.plot(xs, ys, marker="o" if markers else None, ms=3, label=label)
    ax.set_xscale("log" if logx else "linear")
    ax.set_yscale("log" if logy else "linear")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    if len(series) > 1:
        ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)
