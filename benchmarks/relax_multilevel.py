"""FIRE on class after a coarse cloud: does order made at half the resolution carry over to the full one?

    python benchmarks/relax_multilevel.py [--sizes 2.5e4 1e5] [--coarse-threshold 0.3]

2D scrambled Halton clouds (seeds 0 and 1, the unit box, two fixed layers of the lattice at the cloud's spacing, Wendland
C2, h = 1.2 dx), FIRE to max-norm 0.3 on class, three ways:

- ``plain``: FIRE on the N nodes;
- ``subset``: FIRE first on the first N/4 Halton nodes alone (a low-discrepancy set of their own, with fixed layers
  at twice the spacing and h = 1.2 of it), to the coarse threshold; then FIRE on all N, the quarter where the
  coarse run left it and the other nodes where they were;
- ``midpoints``: the coarse run as in ``subset``, then a new cloud made of its moving nodes and the midpoints of
  its Delaunay edges (the lattice of half the spacing where the coarse cloud is a lattice), cut or filled at random
  to N. Not a relaxation of the given nodes: the most that inheriting the coarse order could give.

Prints the coarse run's iterations, then each way's iterations to max 3, 1 and 0.3 on the full cloud, and its cost
in evaluations of the full cloud (the coarse run's evaluations count N/4 nodes each). Counts, not times: they do
not depend on the machine. docs/relax.md, "A coarse cloud first", has the table.
"""

from __future__ import annotations

import argparse

import numpy as np
from harness import machine, machine_line, markdown_table

UNIT = [[0.0, 0.0], [1.0, 1.0]]


def cloud_of(interior: np.ndarray):
    """The interior nodes with the fixed layers of the lattice at their spacing, in the generator's node order."""
    from taichi_sph.core.layouts import CloudArrays, lattice, make_cloud, spatial_order

    base = make_cloud("cartesian", 2, len(interior), UNIT, layers=2)
    _, spacing = lattice(np.array(UNIT), len(interior))
    x = np.concatenate([interior, base.x[base.fixed]])
    fixed = np.concatenate([np.zeros(len(interior), bool), np.ones(int(base.fixed.sum()), bool)])
    order = spatial_order(x, float(spacing.max()))
    return CloudArrays(x=x[order], volume=np.full(len(x), 1.0 / len(interior)), fixed=fixed[order],
                       domain=np.array(UNIT), layout="file")


def fire(interior: np.ndarray, threshold: float):
    """FIRE on class to ``threshold``: (relaxed interior nodes, iterations to 3 / 1 / threshold, evaluations)."""
    from taichi_sph.config import RelaxConfig
    from taichi_sph.core.cloud import Cloud
    from taichi_sph.operators import Operators
    from taichi_sph.relax import relax_cloud

    arrays = cloud_of(interior)
    cloud = Cloud(arrays)
    cloud.rebuild()
    hist = []
    result = relax_cloud(cloud, Operators(cloud), RelaxConfig(gradient="class", threshold=threshold, method="fire",
                                                              history_every=1, max_iterations=8000),
                         progress=lambda it, s: hist.append((it, s["max"])), track_functional=False)
    h = np.array(hist)
    first = [int(h[np.flatnonzero(h[:, 1] <= t)[0], 0]) if np.any(h[:, 1] <= t) else None
             for t in (3.0, 1.0, threshold)]
    return cloud.positions()[~arrays.fixed], first, int(result.gradient_evaluations)


def midpoints(coarse: np.ndarray, n: int) -> np.ndarray:
    """The coarse moving nodes and the midpoints of their Delaunay edges inside the box, cut or filled to n."""
    from scipy.spatial import Delaunay

    edges = Delaunay(coarse).simplices[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    mid = coarse[edges].mean(axis=1)
    sites = np.concatenate([coarse, mid[np.all((mid > 0) & (mid < 1), axis=1)]])
    rng = np.random.default_rng(0)
    if len(sites) >= n:
        return sites[np.sort(rng.choice(len(sites), n, replace=False))]
    return np.concatenate([sites, rng.random((n - len(sites), 2))])


def rows_for(n: int, seed: int, coarse_threshold: float) -> list[list]:
    from scipy.stats import qmc

    pts = qmc.Halton(d=2, scramble=True, seed=seed).random(n)
    _, plain, plain_evals = fire(pts, 0.3)
    nc = n // 4
    coarse, coarse_first, coarse_evals = fire(pts[:nc], coarse_threshold)
    _, sub, sub_evals = fire(np.concatenate([coarse, pts[nc:]]), 0.3)
    _, mid, mid_evals = fire(midpoints(coarse, n), 0.3)
    pre = coarse_evals * nc / n
    fmt = lambda first: " / ".join("-" if f is None else str(f) for f in first)
    return [[n, seed, "plain", "", fmt(plain), plain_evals],
            [n, seed, "subset", coarse_first[-1], fmt(sub), f"{pre + sub_evals:.0f}"],
            [n, seed, "midpoints", coarse_first[-1], fmt(mid), f"{pre + mid_evals:.0f}"]]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=float, nargs="+", default=[2.5e4, 1e5])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--coarse-threshold", type=float, default=0.3)
    args = ap.parse_args(argv)
    from taichi_sph import runtime

    runtime.init(arch="cpu", precision="f64", quiet=True)
    before = machine()
    rows = [r for n in args.sizes for seed in args.seeds for r in rows_for(int(n), seed, args.coarse_threshold)]
    print(markdown_table(["N (moving)", "seed", "way", f"coarse iterations to {args.coarse_threshold:g}",
                          "iterations to max 3 / 1 / 0.3", "evaluations of the full cloud"], rows))
    print("\n" + machine_line(before, machine()))


if __name__ == "__main__":
    main()
