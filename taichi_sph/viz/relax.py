"""Plots of a relaxation (section 2.6, figures 1-4): plain functions taking arrays and a path (matplotlib Agg)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from taichi_sph.viz.render import draw_cloud, save_figure  # noqa: E402


def plot_relax_cloud(x: np.ndarray, fixed: np.ndarray, stokes: np.ndarray, path: str | Path, title: str) -> Path:
    """The cloud coloured by |grad*_i 1| (moving nodes; fixed nodes as grey crosses), as in figures 1-4."""
    fig, ax = plt.subplots(figsize=(6.4, 5.6))
    draw_cloud(ax, fig, x, fixed, stokes, title, label="|grad*1|")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_relax_history(history: list, path: str | Path, title: str = "", threshold: float | None = None,
                       norm: str = "max") -> Path:
    """Mean/RMS/max Stokes default against iteration (log scale) and, where recorded, V - V(last iterate) (eq. 19).

    ``history`` rows are [iteration, mean, rms, max, V or None, step] (RelaxResult.history).
    """
    rows = np.array([[r[0], r[1], r[2], r[3], np.nan if r[4] is None else r[4], r[5]] for r in history], float)
    has_v = np.isfinite(rows[:, 4]).any() and len(rows) > 1
    fig, axes = plt.subplots(1, 2 if has_v else 1, figsize=(11.0 if has_v else 6.4, 4.4), squeeze=False)
    ax = axes[0, 0]
    it = np.maximum(rows[:, 0], 0)
    for col, label in ((1, "mean"), (2, "rms"), (3, "max")):
        ax.plot(it, rows[:, col], label=label, lw=1.2)
    if threshold is not None and threshold > 0:
        ax.axhline(threshold, color="k", ls="--", lw=0.8, label=f"threshold ({norm})")
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("|grad*1| over moving nodes")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=9)
    if has_v:
        ax = axes[0, 1]
        v = rows[:, 4]
        dv = v - np.nanmin(v)
        keep = dv > 0
        ax.plot(it[keep], dv[keep], lw=1.2, color="tab:purple")
        ax.set_yscale("log")
        ax.set_xlabel("iteration")
        ax.set_ylabel("V - V(last iterate) (eq. 19)")
        ax.grid(True, which="both", alpha=0.3)
        ax.set_title("functional V", fontsize=9)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_relax_panels(panels: list[tuple[np.ndarray, np.ndarray, np.ndarray, str]], path: str | Path,
                      suptitle: str = "", ncols: int | None = None, dpi: int = 120) -> Path:
    """Several clouds in a grid, each (x, fixed, |grad*1|, title): the layout of the paper's figures 1-4."""
    k = len(panels)
    ncols = ncols or k
    nrows = -(-k // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.6 * ncols, 4.2 * nrows), squeeze=False)
    for ax, (x, fixed, values, title) in zip(axes.flat, panels):
        draw_cloud(ax, fig, x, fixed, values, title, label="|grad*1|", size=3.0)
    for ax in list(axes.flat)[k:]:
        ax.axis("off")
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path, dpi=dpi)
