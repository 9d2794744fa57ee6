"""The fixed layers of a domain (taichi_sph.core.build.fixed_layers: lattice band, projection, thinning, evening):
wall time and node count for the unit cube, a ball and a disc.

    python benchmarks/bench_layers.py [--dx 0.01 0.01 0.001] [--layers 2] [--rounds 1]

A cloud file imported into a domain with ``boundary_layers`` gets these layers, and so does every generated cloud
in a domain that is not a box. The table gives the best wall time of --rounds calls and the sum of the layers'
coordinates (the same digits from run to run: the layers do not depend on the machine), with the machine and its
load. docs/domains.md ("Fixed layers") quotes it.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from harness import ROOT, machine, machine_line, markdown_table, measure


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dx", type=float, nargs=3, default=[0.01, 0.01, 0.001],
                    help="node spacings of the cube, the ball and the disc")
    ap.add_argument("--layers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=1)
    args = ap.parse_args(argv)
    from taichi_sph.core.build import fixed_layers
    from taichi_sph.core.domains import Ball, Box

    before = machine()
    rows = []
    for name, domain, dx in (("unit cube", Box(np.zeros(3), np.ones(3)), args.dx[0]),
                             ("ball r 0.5", Ball(np.full(3, 0.5), 0.5), args.dx[1]),
                             ("disc r 0.5", Ball(np.full(2, 0.5), 0.5), args.dx[2])):
        out = []
        t = measure(lambda: out.append(fixed_layers(domain, dx, args.layers)), args.rounds, sync=False)
        rows.append([name, f"{dx:g}", len(out[-1]), f"{t.best:.3g}", f"{float(np.abs(out[-1]).sum()):.10g}"])
    print(markdown_table(["domain", "dx", "fixed nodes", "wall s", "sum of |coordinates|"], rows))
    print(machine_line(before, machine()))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
