"""Smooth or local: the share of grad*1, and of the motion still to come, that long wavelengths carry in a relaxation.

    python benchmarks/relax_modes.py [--n 1e5] [--gradients class r1] [--seeds 0 1] [--method fire] [--oracle]

2D scrambled Halton clouds (two fixed layers, Wendland C2, h = 1.2 dx), relaxed to max-norm 0.3 (every run
deterministic: the cloud at "the first iteration with max < t" is the run to threshold t). Prints, per gradient:

1. the RMS of the means of grad*1 over square blocks of b dx as a share of its RMS (white noise: about 1/b);
2. for the displacement d from the cloud at max < 1 to the final one: the share of its RMS in S_L(d), its Gaussian
   smoothing over L dx on a dx grid (interior), and |curl S_L| / |div S_L| (an isotropic random field: about 1);
3. with --oracle (class, first seed): max and mean of grad*1 away from the walls after adding S_L(d) or d - S_L(d)
   to the cloud at max < 1, and FIRE's iterations from those clouds to 0.3 (from rest), against the cloud itself.

docs/relax.md, "Smooth or local?", has the tables and what they mean.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from harness import ROOT, machine, machine_line, markdown_table

BLOCKS = (4, 8, 16, 32)
WIDTHS = (8, 16, 32)
LEVELS = {"class": (5.0, 2.0, 1.0, 0.5), "r1": (3.0, 1.0, 0.5)}
FINAL = 0.3
WALL = 40     # dx: the oracle's statistics leave out the nodes nearer the walls than this (at most a quarter box)


def relaxed(n: int, gradient: str, method: str, seed: int, threshold: float, x0=None):
    """(cloud arrays, positions, iterations, grad*1 of every node, dx) after relaxing to ``threshold``."""
    from taichi_sph.config import RelaxConfig
    from taichi_sph.core.cloud import Cloud
    from taichi_sph.core.layouts import make_cloud
    from taichi_sph.operators import Operators
    from taichi_sph.relax import relax_cloud

    arrays = make_cloud("halton", 2, n, [[0, 0], [1, 1]], layers=2, seed=seed)
    if x0 is not None:
        arrays.x[:] = x0
    cloud = Cloud(arrays)
    cloud.rebuild()
    ops = Operators(cloud)
    config = RelaxConfig(gradient=gradient, threshold=threshold, method=method, max_iterations=100_000)
    res = relax_cloud(cloud, ops, config, track_functional=False)
    cloud.rebuild()
    return arrays, cloud.positions().copy(), res.iterations, ops.stokes_default(gradient), cloud.dx


def block_share(x: np.ndarray, f: np.ndarray, size: float) -> float:
    """RMS of the means of f over square blocks of ``size`` (each node given its block's mean) over the RMS of f."""
    cell = np.floor(x / size).astype(np.int64)
    _, inv, count = np.unique(cell[:, 0] * (1 << 31) + cell[:, 1], return_inverse=True, return_counts=True)
    means = np.stack([np.bincount(inv, f[:, a]) / count for a in range(f.shape[1])], axis=1)
    return float(np.sqrt((means[inv] ** 2).sum(1).mean() / (f ** 2).sum(1).mean()))


def smoothed(x: np.ndarray, d: np.ndarray, width: float, dx: float):
    """S_L(d): d binned on a dx grid, Gaussian-smoothed over ``width`` (normalised by the smoothed node count);
    returns (the grid's two components, the values at the nodes, the grid's interior slices)."""
    from scipy import ndimage

    off = x.min(axis=0) - 1.5 * dx   # cells centred on a lattice of spacing dx through the lowest node
    m = int(np.ceil((x.max() - x.min()) / dx)) + 4
    idx = np.floor((x - off) / dx).astype(np.int64)
    count = np.zeros((m, m))
    np.add.at(count, (idx[:, 0], idx[:, 1]), 1.0)
    sigma = width / dx
    weight = np.maximum(ndimage.gaussian_filter(count, sigma, mode="constant"), 1e-12)
    grid, at_nodes = [], np.zeros_like(d)
    for a in range(2):
        s = np.zeros((m, m))
        np.add.at(s, (idx[:, 0], idx[:, 1]), d[:, a])
        g = ndimage.gaussian_filter(s, sigma, mode="constant") / weight
        grid.append(g)
        at_nodes[:, a] = ndimage.map_coordinates(g, [(x[:, 0] - off[0]) / dx - 0.5, (x[:, 1] - off[1]) / dx - 0.5],
                                                 order=1, mode="nearest")
    k = min(int(3 * sigma) + 4, m // 2 - 2)   # the interior, at least a few cells on a small cloud
    return grid, at_nodes, (slice(k, m - k), slice(k, m - k))


def curl_over_div(grid, inner) -> tuple[float, float]:
    """(RMS |S_L| over the interior, RMS curl / RMS div of the gridded field there)."""
    u, v = grid
    du, dv = np.gradient(u), np.gradient(v)
    div, curl = du[0] + dv[1], dv[0] - du[1]
    rms = float(np.sqrt(np.mean(u[inner] ** 2 + v[inner] ** 2)))
    with np.errstate(divide="ignore", invalid="ignore"):   # a field with no divergence: inf
        return rms, float(np.sqrt(np.mean(curl[inner] ** 2) / np.mean(div[inner] ** 2)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=float, default=1e5, help="interior nodes")
    ap.add_argument("--gradients", nargs="+", default=["class", "r1"], choices=["class", "r1"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--method", default="fire", choices=["fire", "active"])
    ap.add_argument("--oracle", action="store_true", help="also the oracle runs (class, first seed)")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from taichi_sph import runtime

    runtime.init(arch="cpu", precision="f64", quiet=True)
    before = machine()
    n = int(args.n)
    shares, motion, told = [], [], None
    for gradient in args.gradients:
        for seed in args.seeds:
            arrays, xe, it_end, _, dx = relaxed(n, gradient, args.method, seed, FINAL)
            moving = ~arrays.fixed.astype(bool)
            for level in LEVELS[gradient]:
                _, x, it, g, _ = relaxed(n, gradient, args.method, seed, level)
                if level == 1.0:
                    x1, it1 = x, it
                g = g[moving]
                shares.append([gradient, seed, f"< {level:g}", it, f"{np.linalg.norm(g, axis=1).mean():.4f}"]
                              + [f"{block_share(x[moving], g, b * dx):.3f}" for b in BLOCKS])
            d = np.where(moving[:, None], xe - x1, 0.0) / dx
            rms_d = float(np.sqrt((d[moving] ** 2).sum(1).mean()))
            row = [gradient, seed, f"{it1} → {it_end}", f"{rms_d:.3f}"]
            parts, ratios = [], []
            for width in WIDTHS:
                grid, _, inner = smoothed(x1, d, width * dx, dx)
                rms, ratio = curl_over_div(grid, inner)
                parts.append(f"{rms / rms_d:.2f}")
                ratios.append(f"{ratio:.1f}")
            motion.append(row + [" / ".join(parts), " / ".join(ratios)])
            if args.oracle and gradient == "class" and seed == args.seeds[0]:
                told = oracle(n, gradient, args.method, seed, arrays, x1, xe, d * dx, dx, it_end - it1)
    print(machine_line(before, machine()))
    print(f"\n2D Halton {n}, {args.method}: the share of RMS grad*1 in means over b dx blocks\n")
    print(markdown_table(["gradient", "seed", "max", "iteration", "mean"] + [f"{b} dx" for b in BLOCKS], shares))
    print(f"\nThe displacement from max < 1 to max < {FINAL} (in dx), its Gaussian smoothing S_L, "
          f"L = {' / '.join(str(w) for w in WIDTHS)} dx\n")
    print(markdown_table(["gradient", "seed", "iterations", "RMS of d", "RMS S_L / RMS d", "curl / div of S_L (RMS)"],
                         motion))
    if told:
        print(told)
    return 0


def _with_positions(arrays, x):
    """A copy of the cloud arrays at positions x."""
    import copy

    a = copy.deepcopy(arrays)
    a.x[:] = x
    return a


def oracle(n, gradient, method, seed, arrays, x1, xe, d, dx, left) -> str:
    """Statistics away from the walls after adding the smooth (or the rest of the) remaining motion, and FIRE's
    iterations from those clouds to the final threshold, from rest."""
    from taichi_sph.core.cloud import Cloud
    from taichi_sph.operators import Operators

    moving = ~arrays.fixed.astype(bool)
    inner = moving & (np.min(np.minimum(x1, 1 - x1), axis=1) > min(WALL * dx, 0.25))   # a small cloud: its centre

    def stats(x):
        c = Cloud(_with_positions(arrays, x))
        c.rebuild()
        s = np.linalg.norm(Operators(c).stokes_default(gradient), axis=1)[inner]
        return f"{s.max():.3f} / {s.mean():.4f}"

    rows = [["the cloud at max < 1", stats(x1), relaxed(n, gradient, method, seed, FINAL, x1)[2]],
            ["the final cloud", stats(xe), f"(the run itself: {left} more)"]]
    for width in WIDTHS:
        _, sd, _ = smoothed(x1, d, width * dx, dx)
        sd[~moving] = 0.0
        rows.append([f"+ S_{width}(d)", stats(x1 + sd), relaxed(n, gradient, method, seed, FINAL, x1 + sd)[2]])
        rows.append([f"+ d - S_{width}(d)", stats(x1 + d - sd), ""])
    head = f"\nOracle ({gradient}, seed {seed}): max / mean of |grad*1| {WALL} dx or more from the walls, and " \
           f"{method}'s iterations to {FINAL} from rest\n\n"
    return head + markdown_table(["cloud", "max / mean", "iterations to 0.3"], rows)


if __name__ == "__main__":
    raise SystemExit(main())
