"""FIRE on class after a hexagonal template: does a pull towards one grain replace grain coarsening?

    python benchmarks/relax_template.py [--sizes 2.5e4 1e5] [--runs 0:0:0 1:100:100 3:50:50]

2D scrambled Halton clouds (seed 0, two fixed layers, Wendland C2, h = 1.2 dx), FIRE to max-norm 0.3 on class. Each
run ``c:K:R`` adds the force of U = -eps sum_m cos(k_m . x) for K evaluations, ramped off over R more (k_m the three
reciprocal vectors of the hexagonal lattice of the moving nodes' density, |k_m| = 4 pi / (sqrt 3 a); eps such that
U's curvature at a site, 1.5 eps |k|^2, is c times the lattice stiffness 3/h^2; 0:0:0 is plain FIRE); the first 22
evaluations (the initial one and the stiffness estimate) go without it. Prints the iterations to max 1 and 0.3
(the template's included) and the max when the template is off. Counts, not times: they do not depend on the
machine. docs/relax.md, "A crystal template first", has the table.
"""

from __future__ import annotations

import argparse
import math

import numpy as np
from harness import machine, machine_line, markdown_table

FREE = 22   # evaluations before the template acts: the initial one and the stiffness estimate's


def run(n: int, c: float, k_on: int, ramp: int) -> list:
    from taichi_sph.config import RelaxConfig
    from taichi_sph.core.cloud import Cloud
    from taichi_sph.core.layouts import make_cloud
    from taichi_sph.operators import Operators
    from taichi_sph.operators.gradients import CellWalk
    from taichi_sph.relax import relax_cloud

    cloud = Cloud(make_cloud("halton", 2, n, [[0, 0], [1, 1]], layers=2, seed=0))
    cloud.rebuild()
    ops = Operators(cloud)
    a = math.sqrt(1.0 / int(cloud.arrays.n_interior) / (math.sqrt(3) / 2))   # the moving nodes' own density
    k = 4 * math.pi / (math.sqrt(3) * a)
    ks = np.array([[k * math.cos(t), k * math.sin(t)] for t in np.pi / 6 + 2 * np.pi / 3 * np.arange(3)])
    eps = c * 3.0 / cloud.h ** 2 / (1.5 * k * k)
    calls = [0]
    plain = CellWalk.dual_one

    def with_template(walk, out, *args, **kwargs):   # grad*1, plus grad U while the template is on
        result = plain(walk, out, *args, **kwargs)
        e, calls[0] = calls[0], calls[0] + 1
        f = 1.0 if e < k_on else max(0.0, 1.0 - (e - k_on) / max(ramp, 1))
        if c > 0 and f > 0 and e >= FREE:
            x = cloud.x.to_numpy().astype(np.float64)
            out.from_numpy(out.to_numpy() + (eps * f * (np.sin(x @ ks.T) @ ks)).astype(cloud.real))
        return result

    hist = []
    CellWalk.dual_one = with_template
    try:
        relax_cloud(cloud, ops, RelaxConfig(gradient="class", threshold=0.3, method="fire", history_every=1,
                                            max_iterations=6000), progress=lambda it, s: hist.append((it, s["max"])),
                    track_functional=False)
    finally:
        CellWalk.dual_one = plain
    h = np.array(hist)
    off = k_on + ramp   # iterations: the template is off from about here on
    first = [int(h[np.flatnonzero((h[:, 1] <= t) & (h[:, 0] >= off))[0], 0]) for t in (1.0, 0.3)]
    at_off = float(h[np.searchsorted(h[:, 0], off), 1]) if off > 0 else float(h[0, 1])
    return [int(cloud.arrays.n_interior), f"{c:g}, {k_on}, {ramp}", f"{at_off:.3g}", first[0], first[1]]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=float, nargs="+", default=[2.5e4, 1e5])
    ap.add_argument("--runs", nargs="+", default=["0:0:0", "0.2:100:100", "1:100:100", "3:50:50"])
    args = ap.parse_args(argv)
    from taichi_sph import runtime

    runtime.init(arch="cpu", precision="f64", quiet=True)
    before = machine()
    rows = [run(int(n), float(c), int(k), int(r)) for n in args.sizes for c, k, r in (s.split(":") for s in args.runs)]
    print(markdown_table(["N (moving)", "c, K, R", "max at the template's end", "iterations to max 1",
                          "iterations to max 0.3"], rows))
    print("\n" + machine_line(before, machine()))


if __name__ == "__main__":
    main()
