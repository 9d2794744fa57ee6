"""Where the max of grad*1 sits in a relaxed 2D cloud: at the lattice defects, and how many defects a threshold allows.

    python benchmarks/relax_defects.py [--sizes 1e4 1e5] [--gradient class] [--method fire] [--levels 1 0.3]

2D scrambled Halton clouds (two fixed layers, Wendland C2, h = 1.2 dx), each relaxed from the raw cloud to each
level (a run is deterministic: the cloud at "the first iteration with max <= t" is the run to threshold t). A
relaxed cloud is locally hexagonal; a *defect* is an inner node (moving, more than 4 dx from the walls) whose
Delaunay degree is not 6 (the 5-7 pairs of grain boundaries and dislocations). Prints, per size and level: the
share of inner nodes that are defects, and by hops on the Delaunay graph to the nearest defect (0 = a defect,
1 = its neighbour, ...): the share of the nodes, their mean |grad*1|, and the share of the 1 % and the 0.1 % with
the largest |grad*1| that lie there.

docs/relax.md, "What bounds active at 10⁵", has the tables and what they mean.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from harness import machine, machine_line, markdown_table
from relax_modes import relaxed

WALL = 4       # dx: inner nodes are this far from the box walls at least (the fixed layers' degrees are irregular)
HOPS = 3       # the last row gathers the nodes this many hops from a defect and more


def hops_to_defect(x: np.ndarray, inner: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(defect mask, hops on the Delaunay graph from each node to the nearest defect), defects among ``inner``."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra
    from scipy.spatial import Delaunay

    ptr, nbr = Delaunay(x).vertex_neighbor_vertices
    degree = np.diff(ptr)
    defect = inner & (degree != 6)
    if not defect.any():
        return defect, np.full(len(x), np.inf)
    graph = csr_matrix((np.ones(len(nbr)), nbr, ptr), shape=(len(x), len(x)))
    return defect, dijkstra(graph, unweighted=True, indices=np.flatnonzero(defect), min_only=True)


def analyse(x: np.ndarray, g: np.ndarray, moving: np.ndarray, dx: float) -> dict:
    """The defect share and the rows by hops (share of nodes, mean |g|, share of the top 1 % and 0.1 % of |g|)."""
    inner = moving & np.all((x > WALL * dx) & (x < 1 - WALL * dx), axis=1)
    defect, hops = hops_to_defect(x, inner)
    s, k = np.linalg.norm(g, axis=1)[inner], np.minimum(hops[inner], HOPS).astype(int)
    tops = {q: k[s >= np.quantile(s, 1 - q)] for q in (0.01, 0.001)}
    rows = [[k_, float(np.mean(k == k_)), float(s[k == k_].mean())] + [float(np.mean(t == k_)) for t in tops.values()]
            for k_ in range(HOPS + 1)]
    return {"defects": float(defect.sum() / inner.sum()), "inner": int(inner.sum()), "max": float(s.max()),
            "rows": rows}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=float, nargs="+", default=[1e4, 1e5])
    ap.add_argument("--gradient", default="class", choices=["class", "r0", "r1"])
    ap.add_argument("--method", default="fire", choices=["fire", "active", "descent"])
    ap.add_argument("--levels", type=float, nargs="+", default=[1.0, 0.3])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    from taichi_sph import runtime

    runtime.init(arch="cpu", precision="f64", quiet=True)
    before = machine()
    for n in (int(v) for v in args.sizes):
        for level in args.levels:
            arrays, x, iterations, g, dx = relaxed(n, args.gradient, args.method, args.seed, level)
            r = analyse(x, g, ~np.asarray(arrays.fixed, bool), dx)
            print(f"\nN = {n}, {args.gradient} by {args.method} to max {level}: {iterations} iterations, max "
                  f"{r['max']:.3f} over the {r['inner']} inner nodes, of which {r['defects']:.2%} are defects")
            print(markdown_table(["hops to a defect", "nodes", "mean abs(grad*1)", "of the top 1 %", "of the top 0.1 %"],
                                 [[f"{k}{'+' if k == HOPS else ''}", f"{a:.1%}", f"{m:.4f}", f"{t1:.1%}", f"{t2:.1%}"]
                                  for k, a, m, t1, t2 in r["rows"]]))
            sys.stdout.flush()
    print("\n" + machine_line(before, machine()))


if __name__ == "__main__":
    main()
