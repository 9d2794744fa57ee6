"""Fixed layers around a curved wall: level-set layers (core.sampling.boundary_layers), the same evened along
their level sets (core.build.even_layers), the evened ones resampled at equal arc length (core.build.fixed_layers,
what clouds use) and a staircase of lattice cells (the nodes of the lattice of spacing dx with 0 < phi <= L dx,
as a box's layers would be cut).

For a disc of n Halton nodes (auto layers for r1), relaxes each cloud with the same settings and prints the
Stokes default (class, r1) over the nodes within 2 dx of the wall and over the middle (phi < -0.2), before and
after. With ``r1`` first, relaxes each cloud with R1 itself (FIRE, max-norm ``threshold``, 1 as
scenes/disc_convergence.yaml by default) and prints the iterations it took, or that it did not converge within
``iterations``. docs/domains.md quotes the output, with the command next to the numbers. Usage:
python tools/layers_near_wall.py [r1] [n] [iterations] [threshold]
"""

import argparse
import sys

import numpy as np

from taichi_sph import runtime
from taichi_sph.config import RelaxConfig
from taichi_sph.core.build import even_layers, fixed_layers
from taichi_sph.core.cloud import Cloud
from taichi_sph.core.domains import Ball
from taichi_sph.core.kernels import SUPPORT
from taichi_sph.core.layouts import CloudArrays, auto_layers, spatial_order
from taichi_sph.core.sampling import boundary_layers, fill
from taichi_sph.operators.gradients import Operators
from taichi_sph.relax import relax_cloud


def staircase(domain, dx, layers):
    b = domain.bounds()
    pad = (layers + 1) * dx
    m = np.ceil((b[1] - b[0] + 2 * pad) / dx).astype(np.int64)
    axes = [b[0][a] - pad + (np.arange(m[a]) + 0.5) * dx for a in range(domain.dim)]
    p = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, domain.dim)
    phi = domain.phi(p)
    return p[(phi > 0) & (phi <= layers * dx)]


def stats(ops, cloud, masks):
    out = {}
    for g in ("class", "r1"):
        s = np.linalg.norm(ops.stokes_default(g), axis=1)
        out[g] = {k: (float(s[m].mean()), float(s[m].max())) for k, m in masks.items()}
    return out


def main(n=3000, iterations=2000, threshold=1.0, r1=False):
    runtime.init(arch="cpu", precision="f64")
    disc = Ball([0.5, 0.5], 0.5)
    interior, dx = fill(disc, "halton", n, np.random.default_rng(0))
    layers = auto_layers(SUPPORT["wendland_c2"], 1.2 * dx, dx, ["r1"])
    level_sets = boundary_layers(disc, dx, layers)
    for name, boundary in (("level sets", level_sets),
                           ("level sets, evened", even_layers(disc, level_sets, dx)),
                           ("level sets, evened and resampled", fixed_layers(disc, dx, layers)),
                           ("staircase", staircase(disc, dx, layers))):
        x = np.concatenate([interior, boundary])
        fixed = np.concatenate([np.zeros(len(interior), bool), np.ones(len(boundary), bool)])
        order = spatial_order(x, dx)
        a = CloudArrays(x=x[order], volume=np.full(len(x), disc.measure() / n), fixed=fixed[order],
                        domain=disc.bounds(), layout="halton", region=disc)
        cloud = Cloud(a)
        cloud.rebuild()
        ops = Operators(cloud)
        if r1:
            res = relax_cloud(cloud, ops, RelaxConfig(gradient="r1", threshold=threshold, norm="max", method="fire",
                                                      max_iterations=iterations))
            print(f"{name}: {len(boundary)} fixed nodes in {layers} layers; R1 relaxation to max |grad^R1* 1| < {threshold:g}: "
                  + (f"{res.iterations} iterations" if res.converged else f"not converged in {res.iterations}"))
            continue
        before = stats(ops, cloud, _masks(disc, cloud, dx))
        relax_cloud(cloud, ops, RelaxConfig(gradient="class", threshold=0.0, method="fire",
                                            max_iterations=iterations))
        after = stats(ops, cloud, _masks(disc, cloud, dx))
        print(f"{name}: {len(boundary)} fixed nodes in {layers} layers")
        for when, st in (("before", before), ("after", after)):
            for g, parts in st.items():
                print(f"  {when:6s} {g:5s} " + "  ".join(f"{k}: mean {v[0]:.3g} max {v[1]:.3g}" for k, v in parts.items()))


def _masks(disc, cloud, dx):
    phi = disc.phi(cloud.positions())
    moving = cloud.moving
    return {"wall (phi > -2 dx)": moving & (phi > -2 * dx), "middle (phi < -0.2)": moving & (phi < -0.2)}


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("words", nargs="*", metavar="[r1] [n] [iterations] [threshold]",
                   help="r1 first: relax with R1 itself; n Halton nodes (3000), iterations (2000), threshold (1)")
    words = p.parse_args(argv).words
    r1 = words[:1] == ["r1"]
    rest = words[r1:]
    if len(rest) > 3:
        p.error(f"at most n, iterations and threshold after r1; got {rest}")
    try:
        counts = [int(v) for v in rest[:2]]
        thresholds = [float(v) for v in rest[2:3]]
    except ValueError as e:
        p.error(f"n and iterations are integers, threshold a number: {e}")
    return dict(zip(("n", "iterations"), counts)) | dict(zip(("threshold",), thresholds)) | {"r1": r1}


if __name__ == "__main__":
    main(**parse(sys.argv[1:]))
