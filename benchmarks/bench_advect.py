"""Wall time of one RK4 step of the ALE advection (eq. 23-24), Taichi against NumPy/cKDTree, in the same run.

Each RK4 step has four stages; with gamma > 0 every stage rebuilds the neighbour list and evaluates
grad^CLASS* 1. The baseline does the same step the way a careful NumPy user would: cKDTree pairs
and vectorised pair sums (``taichi_sph.reference``), Taylor-Green velocity in NumPy. Both start from
the same jittered lattice; the positions after the step are compared. Timing, machine line and table:
benchmarks/harness.py.

    python benchmarks/bench_advect.py [--sizes 1e4 1e5 1e6] [--arch cpu] [--steps 3]
"""

from __future__ import annotations

import argparse

import numpy as np

from harness import machine, machine_line, markdown_table, measure


def numpy_step(x, volume, fixed, h, gamma, dt, kernel="wendland_c2"):
    """One RK4 step of dx/dt = v(x) - gamma grad*1 with cKDTree pairs at every stage (reference.py)."""
    from taichi_sph import reference as ref

    def f(y):
        g = ref.dual_one(ref.Pairs(y, volume, kernel, h), "class")
        yc = np.clip(y, 0.0, 1.0)   # v at the position clamped to the box, as taichi_sph.advect.advection does
        px, py = np.pi * yc[:, 0], np.pi * yc[:, 1]
        v = np.stack([np.sin(px) * np.cos(py), -np.cos(px) * np.sin(py)], axis=1)
        out = v - gamma * g
        # walls, as taichi_sph.advect.advection: outside the box only the components pointing back in remain
        out = np.where(y < 0.0, np.maximum(out, 0.0), np.where(y > 1.0, np.minimum(out, 0.0), out))
        out[fixed] = 0.0
        return out

    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=float, nargs="+", default=[1e4, 1e5, 1e6])
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--steps", type=int, default=3, help="timed Taichi steps per size (after one warm-up step); the fastest is reported")
    ap.add_argument("--numpy-steps", type=int, default=2)
    ap.add_argument("--gamma", type=float, default=0.01)
    args = ap.parse_args(argv)

    from taichi_sph import runtime

    before = machine()
    rt = runtime.init(arch=args.arch, precision="f64")
    from taichi_sph.advect.advection import Advection
    from taichi_sph.config import AdvectConfig, VelocityConfig
    from taichi_sph.core.cloud import Cloud
    from taichi_sph.core.layouts import make_cloud
    from taichi_sph.operators import Operators

    rows = []
    for size in args.sizes:
        n = int(size)
        arrays = make_cloud("jittered", 2, n, [[0, 0], [1, 1]], layers=2, seed=1, jitter=0.3)
        cloud = Cloud(arrays)
        cloud.rebuild()
        ops = Operators(cloud)
        dt = 0.2 * cloud.h   # a CFL-like step; the stability check is irrelevant to the timing
        adv = Advection(cloud, ops, AdvectConfig(integrator="rk4", gamma=args.gamma, dt=dt, t_end=dt,
                                                 velocity=VelocityConfig(reverse_at=None), stability_check=False))
        stepper, state = adv.stepper, adv.state

        def step():
            stepper.step(state, 0.0, dt)
            stepper.accept(state)

        x0 = cloud.positions()
        measure(step, 1)                                           # warm-up (compiles every kernel)
        x_one = cloud.positions()
        cloud.set_positions(x0)
        # the fastest of the repeats: the machine may be shared
        t_taichi = measure(step, args.steps).best
        last = {}

        def baseline():
            last["x"] = numpy_step(x0, arrays.volume, arrays.fixed, cloud.h, args.gamma, dt)

        t_numpy = measure(baseline, args.numpy_steps, sync=False).best
        x_np = last["x"]
        diff = float(np.abs(x_np - x_one).max())
        rows.append((arrays.n_total, t_taichi, t_numpy, diff))
        print(f"N = {arrays.n_total:>9d}  taichi {t_taichi * 1e3:10.2f} ms/step  numpy {t_numpy * 1e3:10.2f} ms/step  "
              f"ratio {t_numpy / t_taichi:6.1f}  |x_taichi - x_numpy| = {diff:.2e}", flush=True)
    print()
    print(f"RK4 step with gamma = {args.gamma} (4 rebuilds + 4 grad*1), arch {rt.arch}, f64")
    print(machine_line(before, machine()))
    print(markdown_table(["nodes (total)", "Taichi ms/step", "NumPy/cKDTree ms/step", "NumPy / Taichi",
                          "max position difference"],
                         [[n, f"{a * 1e3:.1f}", f"{b * 1e3:.1f}", f"{b / a:.1f}", f"{d:.1e}"] for n, a, b, d in rows],
                         align=["---:"] * 5))


if __name__ == "__main__":
    main()
