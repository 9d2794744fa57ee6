"""A polygon's distances: the package's Polygon (core.domains.Ring, GEOS for the points it leaves open) against
GEOS alone (shapely), on the same points, in one run.

    python benchmarks/bench_polygon.py [--vertices 100 400 4000] [--points 20000] [--rounds 3]

The outline is an ellipse with a 9-fold wave (semi-axes 0.5 and 0.4 about (0.5, 0.5), radius times
1 + 0.1 sin 9t), V vertices. Three workloads, each the package's call against the GEOS calls it replaces:

- near: ``phi_and_normal`` at points within 0.02 of the boundary (what the fixed layers and projections ask),
  against ``shapely.shortest_line`` + ``contains_xy``;
- box: ``phi`` at points uniform over the bounding box, against ``shapely.distance`` + ``contains_xy``;
- band: ``phi_clip(x, -0.02)`` at the box points (what the device grid of phi asks), against GEOS's ``phi``
  clipped.

Before timing, each pair's results must agree to 1e-14 (phi) and 1e-9 (normals). Rounds
alternate the two; the table gives the best wall time and the ratio GEOS / package, with the machine and its
load. docs/domains.md ("Polygons with many vertices") quotes it.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from harness import ROOT, Timing, machine, machine_line, markdown_table, measure

BAND = 0.02


def outline(v: int) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, v, endpoint=False)
    r = 1 + 0.1 * np.sin(9 * t)
    return np.c_[0.5 + 0.5 * r * np.cos(t), 0.5 + 0.4 * r * np.sin(t)]


def geos(poly, x):
    """phi and the normal by GEOS alone: the nearest point of the ring, containment for the sign."""
    import shapely

    c = shapely.get_coordinates(shapely.shortest_line(poly._shape.exterior, shapely.points(x)))[0::2]
    inside = shapely.contains_xy(poly._shape, x[:, 0], x[:, 1])
    d = x - c
    r = np.linalg.norm(d, axis=1)
    return np.where(inside, -r, r), np.where(inside[:, None], -d, d) / np.maximum(r, 1e-300)[:, None]


def geos_phi(poly, x):
    import shapely

    dist = shapely.distance(poly._shape.exterior, shapely.points(x))
    return np.where(shapely.contains_xy(poly._shape, x[:, 0], x[:, 1]), -dist, dist)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vertices", type=int, nargs="+", default=[100, 400, 4000], help="outline sizes")
    ap.add_argument("--points", type=int, default=20_000, help="points of each workload")
    ap.add_argument("--rounds", type=int, default=7, help="rounds, each timing both once")
    args = ap.parse_args(argv)
    if min(args.vertices) < 3 or args.points < 1 or args.rounds < 1:
        ap.error("--vertices at least 3, --points and --rounds at least 1")
    sys.path.insert(0, str(ROOT))
    from taichi_sph.core.domains import Polygon

    start = machine()
    rng = np.random.default_rng(0)
    rows = []
    for v in args.vertices:
        verts = outline(v)
        poly = Polygon(verts)
        at = verts[rng.integers(0, v, args.points)]
        near = at + rng.uniform(-BAND, BAND, (args.points, 2))
        box = rng.uniform(verts.min(axis=0) - 0.05, verts.max(axis=0) + 0.05, (args.points, 2))
        cases = {
            "near": (lambda: poly.phi_and_normal(near), lambda: geos(poly, near)),
            "box": (lambda: poly.phi(box), lambda: geos_phi(poly, box)),
            "band": (lambda: poly.phi_clip(box, -BAND), lambda: np.maximum(geos_phi(poly, box), -BAND)),
        }
        ours_n, ref_n = cases["near"][0](), cases["near"][1]()
        agree = [np.abs(ours_n[0] - ref_n[0]).max(), np.abs(ours_n[1] - ref_n[1]).max()]
        for name in ("box", "band"):
            agree.append(np.abs(cases[name][0]() - cases[name][1]()).max())
        if max(agree[0], agree[2], agree[3]) > 1e-14 or agree[1] > 1e-9:
            print(f"V = {v}: the package and GEOS disagree ({agree}); nothing timed", file=sys.stderr)
            return 1
        for name, (ours, ref) in cases.items():
            t_ours, t_ref = Timing(), Timing()
            for _ in range(args.rounds):
                measure(ours, 1, sync=False, timing=t_ours)
                measure(ref, 1, sync=False, timing=t_ref)
            rows.append([v, name, f"{1e3 * t_ours.best:.1f}", f"{1e3 * t_ref.best:.1f}",
                         f"{t_ref.best / t_ours.best:.2f}"])
        print(f"  done V = {v} (largest differences {', '.join(f'{a:.1e}' for a in agree)})", file=sys.stderr,
              flush=True)
    end = machine()
    print(markdown_table(["vertices", "workload", "package ms", "GEOS alone ms", "GEOS / package"], rows))
    print(f"\n{args.points} points a workload, best of {args.rounds} rounds (wall); {machine_line(start, end)}. "
          f"Command: `python benchmarks/bench_polygon.py {' '.join(sys.argv[1:])}`")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
