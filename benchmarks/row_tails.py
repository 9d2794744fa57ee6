"""Candidates a node's 2D cell walk reads, and how many of them fall in the scalar tail of LLVM's 8-wide loop.

    python benchmarks/row_tails.py --sizes 1e6

For the bench_peer cloud (peer2) and bench_stokes's Halton cloud (halton2), h = 1.2 dx, cells of R: per node, the
candidates of its 3 rows of 3 cells, their count modulo 8 (the scalar remainder before rows were padded) and the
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
            count = np.diff(cloud.grid.cell_start.to_numpy()).reshape(n1, n0)
            row3 = count[:, :-2] + count[:, 1:-1] + count[:, 2:]        # 3 cells centred on x cells 1 .. n0 - 2
            rows = np.stack([row3[:-2], row3[1:-1], row3[2:]])         # the rows y - 1, y, y + 1 of centre y
            nodes = count[1:-1, 1:-1]
            per_node = {k: float((v * nodes).sum() / nodes.sum())
                        for k, v in (("all", rows), ("tail", rows % 8), ("pad", -rows % 8))}
            print(f"{layout} N = {n:.0e}: candidates a node {per_node['all']:.1f}, of which in the scalar tail "
                  f"(unpadded rows) {per_node['tail']:.1f}; masked lanes added by the padding {per_node['pad']:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
