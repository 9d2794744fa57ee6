"""FIRE on class with heat: does noise (a quench from a finite temperature) shorten the way to max 1 / 0.3?

    python benchmarks/relax_heat.py --n 1e5 --seed 0 --max-iterations 6000 --runs plain f,s=1e-6,K=1,ns=3 \
        f,s=0.3,K=100,sc=rms,ns=2 --out heat.jsonl

docs/relax.md, "Temperature first", has the tables (61 runs at 1e5, 30-90 s each on the AMD machine) and the runs
behind each row. Counts, not times: they do not depend on the machine.

2D scrambled Halton cloud (make_cloud("halton", ..., layers=2, seed)), Wendland C2, h = 1.2 dx, FIRE on class to
max 0.3, as in benchmarks/relax_template.py. Noise enters by wrapping CellWalk.dual_one (the relaxation's only
evaluation of grad*1), after the first FREE evaluations (the initial one and the power iteration's).

Run spec: "mode,key=val,...". Common keys: s (amplitude), K (iterations of the linear ramp, sigma = s (1 - it/K)+),
sc (scale: "rms" = the current RMS of the clean grad*1 over the moving nodes; "dx" = 1/dx), q (fraction of the
moving nodes with the largest clean |grad*1| that get noise; 1 = all), ns (noise seed), cyc (cycles: the ramp is
repeated cyc times, the amplitude of cycle c being s * decay^c), decay, t0 (the schedule starts at iteration t0).
  plain                       : no noise
  f,...                       : Gaussian noise added to the force (per component std sigma)
  x,s=..,K=..,M=..            : positions of the moving nodes perturbed every M iterations by s*dx*(1-it/K)+ N(0,1)
                                (clipped into the box), then grad*1 evaluated there (no extra evaluation)
The iterations to max 3 / 1 / 0.3 are those of the CLEAN max (without the noise), which the wrapper computes on every
evaluation; once the clean max is <= the threshold no noise is added, so the run stops there.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np

FREE = None   # measured: evaluations before FIRE's first step


def parse(spec: str) -> dict:
    parts = spec.split(",")
    d = {"mode": parts[0], "s": 0.0, "K": 0, "sc": "rms", "q": 1.0, "ns": 12345, "M": 1, "cyc": 1, "decay": 0.5, "t0": 0}
    for p in parts[1:]:
        k, v = p.split("=")
        d[k] = v if k == "sc" else (int(v) if k in ("K", "M", "ns", "cyc", "t0") else float(v))
    return d


def amplitude(it: int, d: dict) -> float:
    """s (1 - t/K)+ within the cycle, for cyc cycles of K iterations each, cycle c at s decay^c."""
    K = d["K"]
    it = it - d["t0"]   # t0: the heat starts at iteration t0 (a reheat on the plateau)
    if d["mode"] == "plain" or K <= 0 or it < 0:
        return 0.0
    c, t = divmod(it, K)
    if c >= d["cyc"]:
        return 0.0
    return d["s"] * d["decay"] ** c * max(0.0, 1.0 - t / K)


def run(n: int, seed: int, spec: str, threshold: float, max_iterations: int) -> dict:
    from taichi_sph.config import RelaxConfig
    from taichi_sph.core.cloud import Cloud
    from taichi_sph.core.layouts import make_cloud
    from taichi_sph.operators import Operators
    from taichi_sph.operators.gradients import CellWalk
    from taichi_sph.relax import relax_cloud

    d = parse(spec)
    cloud = Cloud(make_cloud("halton", 2, n, [[0, 0], [1, 1]], layers=2, seed=seed))
    cloud.rebuild()
    ops = Operators(cloud)
    moving = ~cloud.arrays.fixed
    box = cloud.box
    dx = cloud.dx
    rng = np.random.default_rng(d["ns"])
    calls = [0]
    clean = []          # per evaluation: (clean max, clean rms, amplitude used)
    it_of_eval = {}     # evaluation index -> iteration (from the progress callback)
    state = {"it": 0}   # the iteration whose evaluation comes next (FIRE's step it -> it+1 evaluates)
    plain = CellWalk.dual_one
    nm = int(moving.sum())

    def noisy(walk, out, *args, **kwargs):
        e = calls[0]
        calls[0] += 1
        it = e - FREE + 1 if FREE is not None else -1   # the iteration this evaluation belongs to (1, 2, ...)
        amp = amplitude(it - 1, d) if it >= 1 else 0.0
        if d["mode"] == "x" and amp > 0 and (it - 1) % d["M"] == 0:
            x = cloud.x.to_numpy()
            xm = x[moving] + amp * dx * rng.standard_normal((nm, 2))
            x[moving] = np.clip(xm, box[0], box[1])
            cloud.x.from_numpy(x.astype(cloud.real))
            cloud.rebuild(require_neighbours=False, count_lonely=False)   # the walk's sorted copy of the new x
        result = plain(walk, out, *args, **kwargs)
        g = out.to_numpy()
        gm = np.asarray(g[moving], dtype=np.float64)
        a = np.sqrt((gm * gm).sum(axis=1))
        cmax, crms = float(a.max()), float(np.sqrt((a * a).mean()))
        used = 0.0
        if d["mode"] == "f" and amp > 0 and cmax > threshold:
            sigma = amp * (crms if d["sc"] == "rms" else 1.0 / dx)
            noise = sigma * rng.standard_normal((nm, 2))
            if d["q"] < 1.0:
                k = max(1, int(round(d["q"] * nm)))
                sel = np.argpartition(a, nm - k)[nm - k:]
                mask = np.zeros(nm, bool)
                mask[sel] = True
                noise[~mask] = 0.0
            gm = gm + noise
            g[moving] = gm.astype(cloud.real)
            out.from_numpy(g)
            used = sigma
        elif d["mode"] == "x" and amp > 0:
            used = amp
        clean.append((cmax, crms, used))
        return result

    hist = []
    CellWalk.dual_one = noisy
    t0 = time.perf_counter()
    try:
        res = relax_cloud(cloud, ops, RelaxConfig(gradient="class", threshold=threshold, method="fire",
                                                  history_every=1, max_iterations=max_iterations),
                          progress=lambda it, s: hist.append((it, s["max"], calls[0] - 1)), track_functional=False)
    finally:
        CellWalk.dual_one = plain
    wall = time.perf_counter() - t0
    # iteration -> clean max of its evaluation
    rows = {}
    for it, noisy_max, e in hist:
        rows[it] = (clean[e][0], noisy_max, clean[e][2], clean[e][1])
    its = sorted(rows)
    first = {}
    for t in (3.0, 1.0, threshold):
        hit = [i for i in its if rows[i][0] <= t]
        first[t] = hit[0] if hit else None
    noise_end = max([i for i in its if rows[i][2] > 0], default=0)
    out = {"n": int(cloud.arrays.n_interior), "seed": seed, "spec": spec, "to3": first[3.0], "to1": first[1.0],
           "to03": first[threshold], "iterations": res.iterations, "evaluations": res.gradient_evaluations,
           "restarts": res.rejected, "converged": res.converged, "noise_last_it": noise_end, "wall_s": round(wall, 1),
           "max0": clean[0][0], "rms0": clean[0][1], "dx": dx,
           "first_evals": hist[0][2] if hist else None,
           "trace": [[i, round(rows[i][0], 4), round(rows[i][3], 5), round(rows[i][2], 5)] for i in its if i % 25 == 0 or i < 5]}
    return out


def main(argv=None) -> None:
    global FREE
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=float, default=2.5e4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threshold", type=float, default=0.3)
    ap.add_argument("--max-iterations", type=int, default=6000)
    ap.add_argument("--free", type=int, default=21, help="evaluations before FIRE's first step's evaluation")
    ap.add_argument("--runs", nargs="+", default=["plain"])
    ap.add_argument("--out", default="relax_heat.jsonl")
    args = ap.parse_args(argv)
    FREE = args.free
    from taichi_sph import runtime

    runtime.init(arch="cpu", precision="f64", quiet=True)
    for spec in args.runs:
        r = run(int(args.n), args.seed, spec, args.threshold, args.max_iterations)
        r["cmd"] = " ".join(sys.argv)
        line = json.dumps(r)
        with open(args.out, "a") as f:
            f.write(line + "\n")
        short = {k: r[k] for k in ("n", "seed", "spec", "to3", "to1", "to03", "iterations", "restarts",
                                   "noise_last_it", "wall_s", "first_evals")}
        print(json.dumps(short), flush=True)


if __name__ == "__main__":
    main()
