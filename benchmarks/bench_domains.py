"""What a non-box domain costs: relaxation and advection on the unit square (cube) and the disc (ball) inscribed in it.

The same scene keys for both (Halton, two fixed layers, Wendland C2, h = 1.2 dx; the disc's fixed layers follow its
circle, docs/domains.md), N interior nodes each (the disc's dx is smaller: its area is pi/4). Relaxation: class,
``relax.method`` as given (auto: active from 8000 nodes in 2D), to max-norm 0.3. Advection: the solid-body rotation
about the centre with gamma = 0.05 (RK4 at its automatic step, ``--steps`` steps). Each pair runs box then disc, the
order reversed every round; the table gives the best of the rounds and the ratio disc / box. A disc's extra work is
keeping nodes inside (docs/domains.md, "Keeping nodes inside"); its evaluations of grad*1 are those of a box.

    python benchmarks/bench_domains.py [--sizes 1e4 1e5] [--rounds 2] [--steps 40] [--methods auto fire] [--dim 3]

In 3D the unit cube against the ball of radius 1/2 (auto: FIRE in 3D).
"""

from __future__ import annotations

import argparse

from harness import clock, machine, machine_line, markdown_table, since

ROUND = {2: {"disc": {"centre": [0.5, 0.5], "radius": 0.5}}, 3: {"sphere": {"centre": [0.5, 0.5, 0.5], "radius": 0.5}}}


def make_cloud(n: int, domain, dim: int = 2):
    """The scene's cloud (``domain`` None: the unit square or cube) on the device."""
    from taichi_sph.app.scene import parse_scene
    from taichi_sph.core.build import build_cloud
    from taichi_sph.core.cloud import Cloud

    spec = {"layout": "halton", "n": n, "boundary_layers": 2}
    if domain is not None:
        spec["domain"] = domain
    scene = parse_scene({"dim": dim, "cloud": spec})
    cloud = Cloud(build_cloud(scene.cloud, scene.dim, scene.kernel, scene.gradients_used(), scene.runtime.seed))
    cloud.rebuild()
    return cloud


def relax(n: int, domain, method: str, dim: int = 2) -> dict:
    """Class to max-norm 0.3: wall and CPU seconds, iterations, equivalent evaluations."""
    from taichi_sph.config import RelaxConfig
    from taichi_sph.operators import Operators
    from taichi_sph.relax import relax_cloud

    cloud = make_cloud(n, domain, dim)
    start = clock()
    res = relax_cloud(cloud, Operators(cloud), RelaxConfig(gradient="class", threshold=0.3, method=method,
                                                           max_iterations=100_000), track_functional=False)
    wall, cpu = since(start)
    return {"wall": wall, "cpu": cpu, "iterations": res.iterations, "equivalent": res.equivalent_evaluations,
            "converged": res.converged, "method": res.method, "nodes": cloud.n}


def advect(cloud, x0, steps: int) -> dict:
    """``steps`` RK4 steps of the solid rotation with the ALE term from the positions x0: seconds a step (wall, CPU).
    The cloud is reused (its wall rule's grid and records are kernel arguments: advect/rhs.py, ``sdf_wall``)."""
    from taichi_sph.advect.advection import Advection
    from taichi_sph.config import AdvectConfig
    from taichi_sph.operators import Operators

    cloud.x.from_numpy(x0)
    cloud.rebuild()
    config = AdvectConfig(velocity={"name": "solid_rotation"}, gamma=0.05, integrator="rk4", t_end=1.0,
                          frames_every=0)
    dt = Advection(cloud, Operators(cloud), config).make_plan().dt
    adv = Advection(cloud, Operators(cloud), config.model_copy(update={"t_end": steps * dt, "dt": dt,
                                                                      "stokes_every": steps * dt}))
    adv.make_plan()
    start = clock()
    res = adv.run()
    wall, cpu = since(start)
    return {"wall": wall / res.steps, "cpu": cpu / res.steps, "steps": res.steps, "nodes": cloud.n}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", nargs="+", type=float, default=[1e4, 1e5])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--methods", nargs="+", default=["auto"], choices=["auto", "fire", "active", "descent", "newton"],
                    help="relax.method of the relaxations")
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--dim", type=int, choices=(2, 3), default=2)
    args = ap.parse_args(argv)
    if args.rounds < 1 or args.steps < 1:
        ap.error(f"--rounds and --steps must be at least 1 (got {args.rounds}, {args.steps})")
    if min(args.sizes) < 100:
        ap.error(f"--sizes: expected interior node counts of at least 100 (got {min(args.sizes):g})")

    from taichi_sph import runtime

    rt = runtime.init(args.arch, "f64", quiet=True)
    before = machine()
    print(f"arch {rt.arch}, f64, {args.dim}D")
    dim, rounded = args.dim, ROUND[args.dim]
    name = "disc" if dim == 2 else "ball"
    for m in args.methods:           # compile every kernel before timing
        for domain in (None, rounded):
            relax(6000, domain, m, dim)
    rows = []
    for n in (int(v) for v in args.sizes):
        clouds = {}
        for label, domain in (("box", None), (name, rounded)):   # one cloud each for the advection, compiled here
            cloud = make_cloud(n, domain, dim)
            clouds[label] = (cloud, cloud.x.to_numpy())
            advect(*clouds[label], 1)
        cases = [(f"relax, {m}", lambda label, m=m: relax(n, None if label == "box" else rounded, m, dim))
                 for m in args.methods]
        cases.append(("advect, a step", lambda label: advect(*clouds[label], args.steps)))
        for work, fn in cases:
            best = {}
            for k in range(args.rounds):
                for label in (("box", name) if k % 2 == 0 else (name, "box")):
                    r = fn(label)
                    if label not in best or r["wall"] < best[label]["wall"]:
                        best[label] = r
            b, d = best["box"], best[name]
            unit = 1e3 if work.startswith("advect") else 1.0
            detail = (lambda r: f"{r['iterations']} it, {r['equivalent']:.0f} equiv." if "iterations" in r
                      else f"{r['steps']} steps")
            rows.append([n, work, f"{b['nodes']} / {d['nodes']}", f"{unit * b['wall']:.2f} [{unit * b['cpu']:.2f}]",
                         f"{unit * d['wall']:.2f} [{unit * d['cpu']:.2f}]", f"{d['wall'] / b['wall']:.2f}",
                         f"{detail(b)} / {detail(d)}"])
            print(f"N={n:.0e} {work}: box {b['wall']:.3f}, {name} {d['wall']:.3f}", flush=True)
    print(f"\nBest of {args.rounds} rounds; relax in s, advect in ms a step; wall [process CPU]")
    print(markdown_table(["N", "work", f"nodes box / {name}", "box", name, f"{name} / box", f"counts box / {name}"],
                         rows))
    print(machine_line(before, machine()))


if __name__ == "__main__":
    main()
