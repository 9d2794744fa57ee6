"""Relaxation to max-norm 0.3 in 2D domains with curved walls, corners and holes: iterations, converged or not.

Halton clouds of N interior nodes in each domain (auto layers: five for r1 at h = 1.2 dx, Wendland C2),
``relax.method: auto`` (active from 8000 nodes), threshold 0.3, at most 20 000 iterations. Iteration counts do
not depend on the machine; the seconds do (a side note here: bench_domains times a disc against a box).
docs/domains.md quotes the output with the command; the "before" columns there come from the same command
with ``PYTHONPATH`` set to a worktree of an earlier commit. Usage:

    python tools/relax_domains.py [--domains disc plate L annulus] [--gradients r1 class] [--sizes 1e4 4e4]
                                  [--seeds 0]
"""

import argparse
import time

DOMAINS = {
    "disc": {"disc": {"centre": [0.5, 0.5], "radius": 0.5}},
    "plate": {"difference": [{"box": {"min": [0.0, 0.0], "max": [1.0, 1.0]}},
                             {"disc": {"centre": [0.5, 0.5], "radius": 0.2}}]},
    "L": {"polygon": {"vertices": [[0, 0], [1, 0], [1, 0.5], [0.5, 0.5], [0.5, 1], [0, 1]]}},
    "annulus": {"difference": [{"disc": {"centre": [0.5, 0.5], "radius": 0.5}},
                               {"disc": {"centre": [0.5, 0.5], "radius": 0.25}}]},
}


def relax(domain: str, gradient: str, n: int, seed: int) -> dict:
    from taichi_sph.app.scene import parse_scene
    from taichi_sph.config import RelaxConfig
    from taichi_sph.core.build import build_cloud
    from taichi_sph.core.cloud import Cloud
    from taichi_sph.operators import Operators
    from taichi_sph.relax import relax_cloud

    scene = parse_scene({"cloud": {"layout": "halton", "n": n, "boundary_layers": "auto",
                                   "domain": DOMAINS[domain]},
                         "relax": {"gradient": gradient}, "runtime": {"seed": seed}})
    arrays = build_cloud(scene.cloud, scene.dim, scene.kernel, scene.gradients_used(), scene.runtime.seed)
    cloud = Cloud(arrays)
    cloud.rebuild()
    start = time.perf_counter()
    res = relax_cloud(cloud, Operators(cloud), RelaxConfig(gradient=gradient, threshold=0.3, method="auto",
                                                           max_iterations=20_000), track_functional=False)
    return {"fixed": int(arrays.fixed.sum()), "iterations": res.iterations, "converged": res.converged,
            "max": res.final["max"], "seconds": time.perf_counter() - start}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--domains", nargs="+", default=list(DOMAINS), choices=list(DOMAINS))
    ap.add_argument("--gradients", nargs="+", default=["r1", "class"], choices=["class", "r0", "r1"])
    ap.add_argument("--sizes", nargs="+", type=float, default=[1e4, 4e4])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    args = ap.parse_args(argv)
    if min(args.sizes) < 100:
        ap.error(f"--sizes: expected interior node counts of at least 100 (got {min(args.sizes):g})")

    from taichi_sph import runtime

    runtime.init("cpu", "f64", quiet=True)
    print("| domain | gradient | N | seed | fixed nodes | iterations | converged | max | s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for domain in args.domains:
        for gradient in args.gradients:
            for n in (int(v) for v in args.sizes):
                for seed in args.seeds:
                    r = relax(domain, gradient, n, seed)
                    print(f"| {domain} | {gradient} | {n} | {seed} | {r['fixed']} | {r['iterations']} | "
                          f"{'yes' if r['converged'] else 'no'} | {r['max']:.3g} | {r['seconds']:.1f} |", flush=True)


if __name__ == "__main__":
    main()
