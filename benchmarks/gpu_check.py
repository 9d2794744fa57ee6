"""One table of every stage on one arch: Stokes grad*1 (pairs/s), relaxation, weak diffusion assembly, advection.

    python benchmarks/gpu_check.py --arch cuda                 # what benchmarks/gpu_check.sh runs
    python benchmarks/gpu_check.py --arch cpu --scale 0.001    # a dry run of the same path on a CPU

No NumPy baseline here (at 10^7 nodes it would take minutes): the CPU ratios come from bench_stokes.py,
bench_peer.py, bench_diffusion.py and bench_advect.py. Each row is the best of --repeat timed calls after
one warm-up call (Taichi compiles there; ti.sync() before the clock stops). Pairs are the ordered pairs
(i, j), j != i, within the support R (the neighbour counts summed); pairs/s divides them by the time of
rebuild + grad*1, the work a relaxation or advection step does per evaluation.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from harness import machine, machine_line, markdown_table, measure

# (stage, dim, N interior at --scale 1); 2D 1e7 is the pairs/s case
STOKES = [(2, 1_000_000), (2, 10_000_000), (3, 1_000_000)]
RELAX, DIFFUSION, ADVECT = 1_000_000, 1_000_000, 1_000_000
RELAX_ITERATIONS = 20
RELAX_AUTO, RELAX_AUTO_LIMIT = 1_000_000, 90.0   # relax.method auto (FIRE on a GPU) to max-norm 0.3, capped in seconds


def _n(n: int, scale: float) -> int:
    return max(400, int(n * scale))


def stokes_rows(scale: float, repeat: int) -> list[list]:
    from taichi_sph.core.cloud import Cloud
    from taichi_sph.core.layouts import make_cloud
    from taichi_sph.operators import Operators

    rows = []
    for dim, n0 in STOKES:
        n = _n(n0, scale)
        arrays = make_cloud("jittered", dim, n, [[0.0] * dim, [1.0] * dim], layers=3, seed=0, jitter=0.35)
        cloud = Cloud(arrays, kernel="cubic_spline", h_factor=1.2)
        ops = Operators(cloud)
        measure(cloud.rebuild, 1)
        pairs = int(cloud.nbr_count.to_numpy().astype(np.int64).sum())   # the table, once, for the count only
        for g in ("class", "r1"):
            measure(lambda: ops.dual_one(g), 1)
            best = float("inf")
            for _ in range(repeat):
                t = measure(cloud.rebuild, 1).best + measure(lambda: ops.dual_one(g), 1).best
                best = min(best, t)
            rows.append([f"Stokes {dim}D grad*1 {g} (rebuild + operator)", f"{cloud.n:,}", f"{1e3 * best:.2f}",
                         f"{pairs / best:.3g}"])
        del ops, cloud
    return rows


def relax_rows(scale: float) -> list:
    """FIRE's cost per iteration (a fixed count), and relax.method auto to max-norm 0.3 (class; capped in time)."""
    from taichi_sph.config import RelaxConfig
    from taichi_sph.core.cloud import Cloud
    from taichi_sph.core.layouts import make_cloud
    from taichi_sph.operators import Operators
    from taichi_sph.relax import relax_cloud

    def run(n: int, time_limit=None, **settings):
        cloud = Cloud(make_cloud("halton", 2, n, [[0.0, 0.0], [1.0, 1.0]], layers=2, seed=0))
        cloud.rebuild()
        ops = Operators(cloud)
        config = RelaxConfig(gradient="class", **settings)
        t0 = time.perf_counter()
        res = relax_cloud(cloud, ops, config, track_functional=False, time_limit=time_limit)
        return time.perf_counter() - t0, res

    for method in ("fire", "active"):                     # warm-up: compiles the relaxation kernels
        run(400, method=method, threshold=0.3, max_iterations=5)
    n = _n(RELAX, scale)
    t, res = run(n, method="fire", threshold=0.0, max_iterations=RELAX_ITERATIONS, history_every=RELAX_ITERATIONS)
    rows = [[f"relax fire, class, {RELAX_ITERATIONS} iterations (2D Halton)", f"{n:,}", f"{1e3 * t:.1f}",
             f"{res.gradient_evaluations} evaluations"]]
    n = _n(RELAX_AUTO, scale)
    t, res = run(n, RELAX_AUTO_LIMIT, threshold=0.3, history_every=100)
    rows.append([f"relax auto ({res.method}), class, to max-norm 0.3 (2D Halton)", f"{n:,}", f"{1e3 * t:.1f}",
                 f"{res.iterations} it., {res.equivalent_evaluations:.0f} equiv. evals, "
                 + ("converged" if res.converged else f"stopped at max {res.final['max']:.3g}")])
    return rows


def diffusion_row(scale: float, repeat: int) -> list:
    from taichi_sph.core.cloud import Cloud
    from taichi_sph.core.layouts import make_cloud
    from taichi_sph.diffusion.laplacians import weak_system
    from taichi_sph.operators import Operators

    def setup(n: int):
        cloud = Cloud(make_cloud("jittered", 2, n, [[0.0, 0.0], [1.0, 1.0]], layers=2, seed=0))
        cloud.rebuild()
        return cloud, Operators(cloud)

    cloud, ops = setup(400)
    weak_system(ops, "r1", np.zeros(cloud.n), np.zeros(cloud.n))
    n = _n(DIFFUSION, scale)
    cloud, ops = setup(n)
    s, g = np.ones(cloud.n), np.zeros(cloud.n)
    best, nnz = float("inf"), 0
    for _ in range(repeat):
        t0 = time.perf_counter()
        system = weak_system(ops, "r1", s, g)
        best = min(best, time.perf_counter() - t0)
        nnz = system.matrix.nnz
    return ["weak R1 assembly (A table + K_II + lift, 2D jittered)", f"{cloud.n:,}", f"{1e3 * best:.1f}",
            f"{nnz / system.matrix.shape[0]:.1f} nonzeros/row"]


def advect_row(scale: float, repeat: int) -> list:
    from taichi_sph.advect.advection import Advection
    from taichi_sph.config import AdvectConfig, VelocityConfig
    from taichi_sph.core.cloud import Cloud
    from taichi_sph.core.layouts import make_cloud
    from taichi_sph.operators import Operators

    n = _n(ADVECT, scale)
    cloud = Cloud(make_cloud("jittered", 2, n, [[0, 0], [1, 1]], layers=2, seed=1, jitter=0.3))
    cloud.rebuild()
    ops = Operators(cloud)
    dt = 0.2 * cloud.h
    adv = Advection(cloud, ops, AdvectConfig(integrator="rk4", gamma=0.01, dt=dt, t_end=dt,
                                             velocity=VelocityConfig(reverse_at=None), stability_check=False))

    def step():
        adv.stepper.step(adv.state, 0.0, dt)
        adv.stepper.accept(adv.state)

    measure(step, 1)
    return ["advection RK4 step, gamma = 0.01 (4 rebuilds + 4 grad*1)", f"{cloud.n:,}",
            f"{1e3 * measure(step, repeat).best:.2f}", "-"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="cuda", choices=["cpu", "cuda", "vulkan", "auto"])
    ap.add_argument("--precision", default="f64", choices=["f32", "f64"])
    ap.add_argument("--scale", type=float, default=1.0, help="multiply every N by this (a CPU dry run: 0.001)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--only", default="stokes,relax,diffusion,advect", help="comma-separated stages")
    args = ap.parse_args(argv)
    from taichi_sph import runtime

    before = machine()
    rt = runtime.init(arch=args.arch, precision=args.precision)
    only = set(args.only.split(","))
    rows = []
    t0 = time.perf_counter()

    def done(new: list[list]) -> None:      # each row as it comes: a run cut short by its timeout keeps them
        for r in new:
            print(f"{time.perf_counter() - t0:6.1f} s  " + " | ".join(str(v) for v in r), flush=True)
        rows.extend(new)

    if "stokes" in only:
        done(stokes_rows(args.scale, args.repeat))
    if "relax" in only:
        done(relax_rows(args.scale))
    if "diffusion" in only:
        done([diffusion_row(args.scale, min(args.repeat, 3))])
    if "advect" in only:
        done([advect_row(args.scale, args.repeat)])
    print(f"\ntaichi_sph on arch {rt.arch}, {rt.precision}; best of {args.repeat} after a warm-up call; "
          f"{time.perf_counter() - t0:.0f} s in all")
    print(machine_line(before, machine()))
    print(markdown_table(["work", "N total", "ms", "pairs/s (grad*1) or note"], rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
