"""A mesh domain's distances: the package's Mesh (libigl's bounded search, fast winding number, AABB tree) against
libigl's exact signed distance alone and trimesh's, on the same points, in one run.

    python benchmarks/bench_mesh.py [--faces 1152 20480 81920] [--points 20000] [--grid 64] [--rounds 3]

The meshes: scenes/meshes/capsule.stl (1152 triangles) and icospheres of radius 0.4 about (0.5, 0.5, 0.5)
(20480, 81920, ... triangles; other counts are rounded to the nearest icosphere). Workloads, each the package's
call against the library calls that give the same values:

- near: ``phi_and_normal`` at points within 0.02 of the surface (the fixed layers' projections), against
  ``igl.signed_distance`` (pseudonormal, unbounded) and ``trimesh.proximity.signed_distance``;
- box: ``phi`` at points uniform over the bounding box padded by 0.1, against ``igl.signed_distance``;
- grid: ``phi_on_grid(axes, -0.05)`` on a grid of G^3 nodes over that box (the device grid's call), against
  ``igl.signed_distance`` at the grid's nodes, clipped; beyond 0.05 outside the package holds an upper bound within
  a cell's diagonal of phi, which is checked instead.

Before timing, the package and libigl must agree to 1e-14 (phi) and 1e-9 (normals); trimesh's largest
difference is printed, not required (its candidate search misses the nearest triangle at some points). Rounds
alternate the calls; the table gives the best wall time and the ratios, with the machine and its load.
docs/domains.md ("Mesh domains") quotes it.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
from harness import ROOT, Timing, machine, machine_line, markdown_table, measure

NEAR, BAND, PAD = 0.02, 0.05, 0.1


def meshes(faces: list[int], folder: Path) -> list[Path]:
    import trimesh

    out = []
    for f in faces:
        if f == 1152:
            out.append(ROOT / "scenes" / "meshes" / "capsule.stl")
            continue
        sub = max(0, int(round(np.log(f / 20) / np.log(4))))        # an icosphere has 20 * 4^s triangles
        sphere = trimesh.creation.icosphere(subdivisions=sub, radius=0.4)
        sphere.apply_translation([0.5, 0.5, 0.5])
        path = folder / f"icosphere_{len(sphere.faces)}.ply"      # f32 vertices, as an STL holds
        sphere.export(path)
        out.append(path)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--faces", type=int, nargs="+", default=[1152, 20480, 81920], help="triangle counts")
    ap.add_argument("--points", type=int, default=20_000, help="points of the near and box workloads")
    ap.add_argument("--grid", type=int, default=64, help="grid nodes per axis of the grid workload")
    ap.add_argument("--rounds", type=int, default=3, help="rounds, each timing every call once")
    args = ap.parse_args(argv)
    if min(args.faces) < 1 or args.points < 1 or args.grid < 2 or args.rounds < 1:
        ap.error("--faces, --points and --rounds at least 1, --grid at least 2")
    sys.path.insert(0, str(ROOT))
    import igl
    import trimesh

    from taichi_sph.core.meshes import Mesh

    start = machine()
    rng = np.random.default_rng(0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for path in meshes(args.faces, Path(tmp)):
            m = Mesh(path)
            tm = trimesh.load_mesh(path)
            v, f = m.vertices, m.faces

            def igl_phi(x):
                return igl.signed_distance(x, v, f, igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)[0]

            def igl_phi_and_normal(x):
                s, _, c, _ = igl.signed_distance(x, v, f, igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
                return s, (x - c) / s[:, None]

            on, _ = trimesh.sample.sample_surface(tm, args.points, seed=0)
            near = on + rng.uniform(-NEAR, NEAR, on.shape)
            near = near[np.abs(igl_phi(near)) > 1e-9]          # the normal is (x - c) / phi off the surface
            lo, hi = m.bounds()[0] - PAD, m.bounds()[1] + PAD
            box = rng.uniform(lo, hi, (args.points, 3))
            axes = [np.linspace(lo[a], hi[a], args.grid) for a in range(3)]
            nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
            ours_n, ref_n = m.phi_and_normal(near), igl_phi_and_normal(near)
            grid, exact = m.phi_on_grid(axes, -BAND).ravel(), igl_phi(nodes)
            band = exact < BAND       # beyond the band outside the grid holds an upper bound within a cell's diagonal
            cell = max(float(a[1] - a[0]) for a in axes)
            bound_ok = np.all((grid[~band] >= exact[~band]) & (grid[~band] <= exact[~band] + np.sqrt(3) * cell))
            agree = [np.abs(ours_n[0] - ref_n[0]).max(), np.abs(ours_n[1] - ref_n[1]).max(),
                     np.abs(m.phi(box) - igl_phi(box)).max(),
                     np.abs(grid[band] - np.maximum(exact, -BAND)[band]).max() if bound_ok else np.inf]
            off = np.abs(-trimesh.proximity.signed_distance(tm, near[:2000]) - ref_n[0][:2000]).max()
            if max(agree[0], agree[2], agree[3]) > 1e-14 or agree[1] > 1e-9:
                print(f"{path.name}: the package and libigl disagree ({agree}); nothing timed", file=sys.stderr)
                return 1
            cases = {
                "near": [lambda: m.phi_and_normal(near), lambda: igl_phi_and_normal(near),
                         lambda: trimesh.proximity.signed_distance(tm, near)],
                "box": [lambda: m.phi(box), lambda: igl_phi(box), None],
                "grid": [lambda: m.phi_on_grid(axes, -BAND), lambda: np.maximum(igl_phi(nodes), -BAND), None],
            }
            for name, calls in cases.items():
                timings = [Timing() if c is not None else None for c in calls]
                for _ in range(args.rounds):
                    for c, t in zip(calls, timings):
                        if c is not None:
                            measure(c, 1, sync=False, timing=t)
                best = [t.best if t is not None else None for t in timings]
                n = len(nodes) if name == "grid" else len(near) if name == "near" else len(box)
                rows.append([len(f), name, n, f"{1e3 * best[0]:.1f}", f"{1e3 * best[1]:.1f}",
                             f"{best[1] / best[0]:.2f}",
                             f"{1e3 * best[2]:.1f} ({best[2] / best[0]:.1f}x)" if best[2] else "-"])
            print(f"  done {path.name} (largest differences {', '.join(f'{a:.1e}' for a in agree)}; trimesh "
                  f"{off:.1e})", file=sys.stderr, flush=True)
    end = machine()
    print(markdown_table(["triangles", "workload", "points", "package ms", "libigl alone ms", "libigl / package",
                          "trimesh ms (/ package)"], rows))
    print(f"\nBest of {args.rounds} rounds (wall); {machine_line(start, end)}. "
          f"Command: `python benchmarks/bench_mesh.py {' '.join(sys.argv[1:])}`")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
