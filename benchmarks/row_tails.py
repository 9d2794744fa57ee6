"""Candidates a node's 2D cell walk reads, and how many of them fall in the scalar tail of LLVM's 8-wide loop.

    python benchmarks/row_tails.py --sizes 1e6

For the bench_peer cloud (peer2) and bench_stokes's Halton cloud (halton2), h = 1.2 dx, the cloud's grid (cells of R
across, x_split times finer along x): per node, the candidates of its 3 rows of 2 x_reach + 1 x cells (the rows beyond
R are not skipped here), their count modulo 8 (the scalar remainder before rows were padded) and the
masked lanes that padding each row to a multiple of 8 (grid.ROW_BLOCK) adds, averaged over the nodes.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from harness import ROOT


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1e6", help="comma-separated N interior")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from ab_stokes import make
    from taichi_sph import runtime

    runtime.init(arch="cpu", precision="f64", quiet=True)
    from taichi_sph.core.cloud import Cloud

    for n in (int(float(s)) for s in args.sizes.split(",")):
        for layout in ("peer2", "halton2"):
            arrays, kernel = make(layout, n)
            cloud = Cloud(arrays, kernel=kernel, h=1.2 * arrays.dx)
            cloud.rebuild()
            n0, n1 = cloud.grid.dims
            xr = cloud.grid.x_reach
            count = np.diff(cloud.grid.cell_start.to_numpy()).reshape(n1, n0)
            run = np.concatenate([np.zeros((n1, 1), np.int64), np.cumsum(count, axis=1)], axis=1)
            row = run[:, 2 * xr + 1:] - run[:, :-2 * xr - 1]            # 2 xr + 1 x cells centred on xr .. n0-1-xr
            rows = np.stack([row[:-2], row[1:-1], row[2:]])            # the rows y - 1, y, y + 1 of centre y
            nodes = count[1:-1, xr:n0 - xr]
            per_node = {k: float((v * nodes).sum() / nodes.sum())
                        for k, v in (("all", rows), ("tail", rows % 8), ("pad", -rows % 8))}
            print(f"{layout} N = {n:.0e}: candidates a node {per_node['all']:.1f}, of which in the scalar tail "
                  f"(unpadded rows) {per_node['tail']:.1f}; masked lanes added by the padding {per_node['pad']:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
