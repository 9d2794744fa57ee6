"""How long a polygon domain takes to set up: the host cloud (fill, fixed layers) and the device grid of phi.

An ellipse outline of V vertices (semi-axes 0.5 and 0.3 about (0.5, 0.5)), N interior Halton nodes, auto layers
of an r1 scene. docs/domains.md ("Polygons with many vertices") quotes the output; the "before" numbers there
come from the same command with ``PYTHONPATH`` on a worktree of an earlier commit. Usage:

    python tools/polygon_build.py V N
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from harness import machine, machine_line  # noqa: E402  (the benchmarks' machine and load line)


def main(v: int, n: int) -> None:
    from taichi_sph import runtime

    before = machine()
    runtime.init("cpu", "f64", quiet=True)
    from taichi_sph.app.scene import parse_scene
    from taichi_sph.core.build import build_cloud
    from taichi_sph.core.cloud import Cloud

    a = np.linspace(0, 2 * np.pi, v, endpoint=False)
    vertices = np.c_[0.5 + 0.5 * np.cos(a), 0.5 + 0.3 * np.sin(a)].tolist()
    scene = parse_scene({"cloud": {"layout": "halton", "n": n, "boundary_layers": "auto",
                                   "domain": {"polygon": {"vertices": vertices}}}, "relax": {"gradient": "r1"}})
    start = time.perf_counter()
    arrays = build_cloud(scene.cloud, scene.dim, scene.kernel, scene.gradients_used(), scene.runtime.seed)
    built = time.perf_counter()
    Cloud(arrays).sdf
    print(f"{v} vertices, N = {n}: host cloud {built - start:.1f} s, device grid of phi "
          f"{time.perf_counter() - built:.1f} s, {int(arrays.fixed.sum())} fixed nodes")
    print(machine_line(before, machine()))


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("vertices", type=int, help="vertices of the outline (at least 3)")
    ap.add_argument("n", type=float, help="interior nodes (at least 100)")
    args = ap.parse_args()
    if args.vertices < 3 or args.n < 100:
        ap.error(f"expected at least 3 vertices and 100 nodes (got {args.vertices}, {args.n:g})")
    main(args.vertices, int(args.n))
