"""Time of grad*1 (the Stokes default) per gradient: taichi_sph against the NumPy/SciPy reference, in one run.

    python benchmarks/bench_stokes.py                          # 2D N = 1e4, 1e5, 1e6 and 3D N = 1e5, CPU, f64
    python benchmarks/bench_stokes.py --arch cuda --precision f32 --sizes 2:1e6 --repeat 10

Each size runs in a fresh process (so that its peak memory is its own): a Halton cloud of N interior nodes with
two fixed layers, Wendland C2, h = 1.2 dx. "rebuild" is Cloud.rebuild() (binning, sorted copy, no-neighbour
check), "operator" is Operators.dual_one(gradient) (for r1 the B matrices of eq. 9 included), both after a
warm-up call that compiles the kernels (reported apart). The baseline is taichi_sph.reference.stokes_default:
cKDTree pairs (query_pairs, output_type='ndarray') and vectorised NumPy sums, pair search included.
Times are the best of --repeat runs (median in brackets); peak memory is the process's ru_maxrss
(resource.getrusage; tracemalloc does not see Taichi's allocations), after our part and after the baseline.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GRADIENTS = ("class", "r0", "r1")


def peak_rss_mib() -> float:
    """Peak resident set size of this process so far, MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def machine() -> dict:
    """CPU model, cores and load, for the table's caption."""
    model = platform.processor() or "unknown"
    try:
        for line in subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout.splitlines():
            if line.lower().startswith("model name"):
                model = line.split(":", 1)[1].strip()
    except (OSError, subprocess.CalledProcessError):
        pass
    return {"cpu": model, "cores": os.cpu_count(), "load": [round(v, 2) for v in os.getloadavg()]}


def run_case(dim: int, n: int, arch: str, precision: str, repeat: int, baseline_repeat: int,
             gradients: list[str]) -> dict:
    """One size, in this process: our times, the baseline's, the largest difference between the two results."""
    import numpy as np

    sys.path.insert(0, str(ROOT))
    from taichi_sph import reference, runtime
    from taichi_sph.core.layouts import make_cloud

    arrays = make_cloud("halton", dim, n, [[0.0] * dim, [1.0] * dim], layers=2, seed=0)
    rt = runtime.init(arch=arch, precision=precision)
    import taichi as ti

    from taichi_sph.core.cloud import Cloud
    from taichi_sph.operators.gradients import Operators

    cloud = Cloud(arrays, kernel="wendland_c2", h_factor=1.2)
    ops = Operators(cloud)
    t0 = time.perf_counter()
    cloud.rebuild()
    ti.sync()
    warm = {"rebuild": time.perf_counter() - t0}
    for g in gradients:
        t0 = time.perf_counter()
        ops.dual_one(g)
        ti.sync()
        warm[g] = time.perf_counter() - t0

    rebuild, op = [], {g: [] for g in gradients}
    cpu = {g: [] for g in gradients}      # process CPU time (all threads) of rebuild + operator
    for _ in range(repeat):
        c0 = time.process_time()
        t0 = time.perf_counter()
        cloud.rebuild()
        ti.sync()
        rebuild.append(time.perf_counter() - t0)
        c_rebuild = time.process_time() - c0
        for g in gradients:
            c0 = time.process_time()
            t0 = time.perf_counter()
            ops.dual_one(g)
            ti.sync()
            op[g].append(time.perf_counter() - t0)
            cpu[g].append(c_rebuild + time.process_time() - c0)
    ours = {g: ops.stokes_default(g) for g in gradients}
    peak_ours = peak_rss_mib()                 # the grad*1 path only
    table_times = []       # the (N, K) neighbour table, built on demand (gradient, dual_gradient, A; not grad*1)
    for _ in range(repeat):
        cloud.rebuild()
        ti.sync()
        t0 = time.perf_counter()
        _ = cloud.nbr
        ti.sync()
        table_times.append(time.perf_counter() - t0)

    base, base_cpu, diff, defaults = {}, {}, {}, {}
    for g in gradients:
        times, ctimes = [], []
        for _ in range(baseline_repeat):
            c0 = time.process_time()
            t0 = time.perf_counter()
            ref = reference.stokes_default(arrays.x, arrays.volume, g, "wendland_c2", cloud.h)
            times.append(time.perf_counter() - t0)
            ctimes.append(time.process_time() - c0)
        base[g] = times
        base_cpu[g] = ctimes
        diff[g] = float(np.abs(ours[g] - ref).max() / np.abs(ref).max())
        s = np.linalg.norm(ours[g][cloud.moving], axis=1)
        defaults[g] = {"mean": float(s.mean()), "max": float(s.max())}
    return {"dim": dim, "n": n, "n_total": cloud.n, "arch": rt.arch, "precision": rt.precision,
            "rebuild": rebuild, "op": op, "cpu": cpu, "baseline": base, "baseline_cpu": base_cpu, "warm": warm,
            "table": table_times, "max_neighbours": cloud.max_neighbours, "diff": diff, "stokes": defaults,
            "peak_ours_mib": peak_ours, "peak_all_mib": peak_rss_mib()}


def best(v: list[float]) -> float:
    return 1e3 * min(v)


def median(v: list[float]) -> float:
    s = sorted(v)
    return 1e3 * s[len(s) // 2]


def table(results: list[dict]) -> str:
    """The markdown table: one row per (size, gradient)."""
    lines = ["| dim | N interior | N total | gradient | rebuild ms | operator ms | total ms | baseline ms | ratio "
             "| CPU ms ours / baseline | warm-up ms | peak RSS MiB (ours / +baseline) | max rel. diff |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        for g, times in r["op"].items():
            total = [a + b for a, b in zip(r["rebuild"], times)]
            lines.append(
                f"| {r['dim']}D | {r['n']:.0e} | {r['n_total']} | {g} "
                f"| {best(r['rebuild']):.1f} [{median(r['rebuild']):.1f}] | {best(times):.1f} [{median(times):.1f}] "
                f"| {best(total):.1f} [{median(total):.1f}] "
                f"| {best(r['baseline'][g]):.0f} [{median(r['baseline'][g]):.0f}] "
                f"| {min(r['baseline'][g]) / min(total):.1f} "
                f"| {best(r['cpu'][g]):.0f} / {best(r['baseline_cpu'][g]):.0f} "
                f"| {1e3 * (r['warm']['rebuild'] + r['warm'][g]):.0f} "
                f"| {r['peak_ours_mib']:.0f} / {r['peak_all_mib']:.0f} | {r['diff'][g]:.1e} |")
    return "\n".join(lines)


def parse_sizes(text: str) -> list[tuple[int, int]]:
    """'2:1e4,2:1e5,3:1e5' -> [(2, 10000), (2, 100000), (3, 100000)]."""
    out = []
    for item in text.split(","):
        dim, n = item.split(":")
        if dim.strip() not in ("2", "3"):
            raise SystemExit(f"--sizes: dimension must be 2 or 3, got {dim!r} in {item!r}")
        out.append((int(dim), int(float(n))))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="cpu", choices=["auto", "cpu", "cuda", "vulkan"])
    ap.add_argument("--precision", default="f64", choices=["f32", "f64"])
    ap.add_argument("--sizes", default="2:1e4,2:1e5,2:1e6,3:1e5", help="comma-separated dim:N (N interior nodes)")
    ap.add_argument("--repeat", type=int, default=7, help="timed runs of ours per size (best and median shown)")
    ap.add_argument("--baseline-repeat", type=int, default=3, help="timed runs of the NumPy baseline per gradient")
    ap.add_argument("--gradients", default=",".join(GRADIENTS))
    ap.add_argument("--json", type=Path, help="also write the raw results here")
    ap.add_argument("--case", help=argparse.SUPPRESS)          # internal: run one size and print JSON
    args = ap.parse_args(argv)
    gradients = [g.strip() for g in args.gradients.split(",")]
    if any(g not in GRADIENTS for g in gradients):
        raise SystemExit(f"--gradients: expected some of {', '.join(GRADIENTS)}, got {args.gradients!r}")
    if args.repeat < 1 or args.baseline_repeat < 1:
        raise SystemExit("--repeat and --baseline-repeat must be at least 1")

    if args.case:
        dim, n = parse_sizes(args.case)[0]
        res = run_case(dim, n, args.arch, args.precision, args.repeat, args.baseline_repeat, gradients)
        print("RESULT " + json.dumps(res))
        return 0

    before = machine()
    results = []
    for dim, n in parse_sizes(args.sizes):
        cmd = [sys.executable, __file__, "--case", f"{dim}:{n}", "--arch", args.arch, "--precision", args.precision,
               "--repeat", str(args.repeat), "--baseline-repeat", str(args.baseline_repeat),
               "--gradients", ",".join(gradients)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
        if proc.returncode != 0 or not lines:
            sys.stderr.write(proc.stdout + proc.stderr)
            raise SystemExit(f"case {dim}D N = {n} failed (exit {proc.returncode})")
        results.append(json.loads(lines[-1][len("RESULT "):]))
        print(f"  done {dim}D N = {n:.0e}", file=sys.stderr, flush=True)
    after = machine()
    import numpy
    import scipy
    import taichi

    r0 = results[0]
    print(f"Stokes default grad*1: taichi_sph ({r0['arch']}, {r0['precision']}) vs NumPy/SciPy reference (f64)")
    print(f"machine: {before['cpu']}, {before['cores']} cores; load average {before['load']} before, "
          f"{after['load']} after; taichi {'.'.join(map(str, taichi.__version__))}, numpy {numpy.__version__}, "
          f"scipy {scipy.__version__}")
    print(f"times: best of {args.repeat} (ours) / {args.baseline_repeat} (baseline) runs, median in brackets; "
          "ratio = best baseline / best total (wall); CPU = process time of all threads; peak RSS from ru_maxrss\n")
    print(table(results))
    print("\nneighbour table (N, K), built on first use after a rebuild by gradient / dual_gradient / "
          "coefficient_matrices (grad*1 does not need it):\n")
    print("| dim | N total | max neighbours | table ms |\n|---|---|---|---|")
    for r in results:
        print(f"| {r['dim']}D | {r['n_total']} | {r['max_neighbours']} | {best(r['table']):.1f} [{median(r['table']):.1f}] |")
    if args.json:
        args.json.write_text(json.dumps({"machine": before, "machine_after": after, "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
