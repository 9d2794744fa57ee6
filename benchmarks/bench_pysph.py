"""The PySPH side of benchmarks/bench_peer.py: grad*1 of the class gradient as a PySPH Equation, timed.

    echo "time 7" | /work/.pysph-venv/bin/python benchmarks/bench_pysph.py --cloud cloud.npz --h 0.012 --out result.npz

Runs with the python of the venv built by benchmarks/build_pysph.sh (PySPH needs numpy < 2) and imports only
numpy, pysph and benchmarks/harness.py (standard library only at import; not taichi_sph). It reads the cloud
the driver wrote (x (N, 2), volume (N,)), puts every node in one particle array with h and V, and evaluates,
with the CubicSpline kernel and OpenMP (OMP_NUM_THREADS threads),

    grad*_i 1 = sum_j V_j DWIJ,    DWIJ = grad W(x_i - x_j) = -grad W(x_j - x_i),

which is -sum_j V_j grad W(x_j - x_i), the class gradient's grad*1 of taichi_sph (docs/conventions.md §2).
One timed run is LinkedListNNPS.update() (binning) then AccelerationEval.compute() (the neighbour queries
and the pair sum, no neighbour cache). The first run, which compiles the generated Cython, writes result.npz
(dual_one (N, 2)) and is reported apart. Then, for each line "time K" on stdin, K timed runs: the replies
are lines "BENCH {json}" on stdout (harness Timings: wall and process CPU seconds of each update and of each
sum), so that the driver can interleave them with its own runs under the same load.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

import numpy as np
import pysph
from compyle.config import get_config
from pysph.base.kernels import CubicSpline
from pysph.base.nnps import LinkedListNNPS
from pysph.base.nnps_base import get_number_of_threads
from pysph.base.utils import get_particle_array
from pysph.sph.acceleration_eval import AccelerationEval
from pysph.sph.equation import Equation
from pysph.sph.sph_compiler import SPHCompiler

from harness import Timing, clock, measure, since


class DualOne(Equation):
    """grad*_i 1 = sum_j V_j DWIJ (the class gradient's Stokes default)."""

    def initialize(self, d_idx, d_gx, d_gy):
        d_gx[d_idx] = 0.0
        d_gy[d_idx] = 0.0

    def loop(self, d_idx, s_idx, s_V, d_gx, d_gy, DWIJ):
        d_gx[d_idx] += s_V[s_idx] * DWIJ[0]
        d_gy[d_idx] += s_V[s_idx] * DWIJ[1]


def say(obj: dict) -> None:
    """One reply to the driver: a line "BENCH {json}" on stdout (other output of PySPH is ignored there)."""
    print("BENCH " + json.dumps(obj), flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cloud", required=True, help=".npz with x (N, 2) and volume (N,)")
    ap.add_argument("--h", type=float, required=True, help="smoothing length (W = sigma/h^2 f(r/h), support 2h)")
    ap.add_argument("--out", required=True, help="result .npz")
    args = ap.parse_args(argv)

    data = np.load(args.cloud)
    x = np.asarray(data["x"], dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 2:
        raise SystemExit(f"bench_pysph: expected x of shape (N, 2), got {x.shape}")
    volume = np.asarray(data["volume"], dtype=np.float64)
    get_config().use_openmp = True
    get_config().use_double = True

    pa = get_particle_array(name="cloud", x=x[:, 0].copy(), y=x[:, 1].copy(), h=np.full(len(x), args.h),
                            m=volume.copy(), rho=np.ones(len(x)))
    pa.add_property("V")
    pa.V[:] = volume
    for name in ("gx", "gy"):
        pa.add_property(name)
    kernel = CubicSpline(dim=2)
    equations = [DualOne(dest="cloud", sources=["cloud"])]
    evaluator = AccelerationEval([pa], equations, kernel)
    start = clock()
    SPHCompiler(evaluator, None).compile()
    nnps = LinkedListNNPS(dim=2, particles=[pa], radius_scale=kernel.radius_scale, cache=False)
    evaluator.set_nnps(nnps)
    nnps.update()
    evaluator.compute(0.0, 0.1)
    first = since(start)[0]

    np.savez(args.out, dual_one=np.stack([pa.gx, pa.gy], axis=1))
    say({"first": first, "threads": get_number_of_threads(), "pysph": pysph.__version__, "numpy": np.__version__})
    for line in sys.stdin:                    # "time K": K timed runs, reported as one line
        word, k = line.split()
        if word != "time":
            raise SystemExit(f"bench_pysph: unknown request {line.strip()!r}")
        update, pair_sum = Timing(), Timing()
        for _ in range(int(k)):
            measure(nnps.update, 1, sync=False, timing=update)
            measure(lambda: evaluator.compute(0.0, 0.1), 1, sync=False, timing=pair_sum)
        say({"update": dataclasses.asdict(update), "pair_sum": dataclasses.asdict(pair_sum)})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
