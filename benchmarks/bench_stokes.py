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
import sys
from pathlib import Path

from harness import (Timing, emit_result, machine, machine_line, markdown_table, measure, output_file, peak_rss_mib,
                     run_case, write_results)

GRADIENTS = ("class", "r0", "r1")


def run_size(dim: int, n: int, arch: str, precision: str, repeat: int, baseline_repeat: int,
             gradients: list[str]) -> dict:
    """One size, in this process: our times, the baseline's, the largest difference between the two results."""
    import numpy as np

    from taichi_sph import reference, runtime
    from taichi_sph.core.layouts import make_cloud

    arrays = make_cloud("halton", dim, n, [[0.0] * dim, [1.0] * dim], layers=2, seed=0)
    rt = runtime.init(arch=arch, precision=precision)
    from taichi_sph.core.cloud import Cloud
    from taichi_sph.core.grid import fill_name
    from taichi_sph.operators import Operators

    cloud = Cloud(arrays, kernel="wendland_c2", h_factor=1.2)
    ops = Operators(cloud)
    warm = {"rebuild": measure(cloud.rebuild, 1).best}          # first calls compile the kernels
    for g in gradients:
        warm[g] = measure(lambda: ops.dual_one(g), 1).best

    rebuild, op = Timing(), {g: Timing() for g in gradients}
    cpu = {g: [] for g in gradients}      # process CPU time (all threads) of rebuild + operator
    for _ in range(repeat):
        measure(cloud.rebuild, 1, timing=rebuild)
        for g in gradients:
            measure(lambda: ops.dual_one(g), 1, timing=op[g])
            cpu[g].append(rebuild.cpu[-1] + op[g].cpu[-1])
    ours = {g: ops.stokes_default(g) for g in gradients}
    peak_ours = peak_rss_mib()                 # the grad*1 path only
    table = Timing()       # the (N, K) neighbour table, built on demand (gradient, dual_gradient, A; not grad*1)
    for _ in range(repeat):
        cloud.rebuild()
        measure(lambda: cloud.nbr, 1, timing=table)

    base, diff, defaults = {}, {}, {}
    last = {}
    for g in gradients:
        def baseline():
            last["ref"] = reference.stokes_default(arrays.x, arrays.volume, g, "wendland_c2", cloud.h)

        base[g] = measure(baseline, baseline_repeat, sync=False)
        ref = last["ref"]
        diff[g] = float(np.abs(ours[g] - ref).max() / np.abs(ref).max())
        s = np.linalg.norm(ours[g][cloud.moving], axis=1)
        defaults[g] = {"mean": float(s.mean()), "max": float(s.max())}
    return {"dim": dim, "n": n, "n_total": cloud.n, "arch": rt.arch, "precision": rt.precision,
            "rebuild": rebuild.wall, "op": {g: t.wall for g, t in op.items()}, "cpu": cpu,
            "baseline": {g: t.wall for g, t in base.items()}, "baseline_cpu": {g: t.cpu for g, t in base.items()},
            "warm": warm, "table": table.wall, "fill": fill_name(cloud.grid.style),
            "max_neighbours": cloud.max_neighbours, "diff": diff,
            "stokes": defaults, "peak_ours_mib": peak_ours, "peak_all_mib": peak_rss_mib()}


def _t(wall: list[float], cpu: list[float] | None = None) -> Timing:
    return Timing(wall=list(wall), cpu=list(cpu if cpu is not None else wall))


def stokes_table(results: list[dict]) -> str:
    """The markdown table: one row per (size, gradient)."""
    header = ["dim", "N interior", "N total", "gradient", "rebuild ms", "operator ms", "total ms", "baseline ms",
              "ratio", "CPU ms ours / baseline", "warm-up ms", "peak RSS MiB (ours / +baseline)", "max rel. diff"]
    rows = []
    for r in results:
        rebuild = _t(r["rebuild"])
        for g, times in r["op"].items():
            op, total = _t(times), _t([a + b for a, b in zip(r["rebuild"], times)])
            base = _t(r["baseline"][g], r["baseline_cpu"][g])
            rows.append([f"{r['dim']}D", f"{r['n']:.0e}", r["n_total"], g, rebuild.ms(), op.ms(), total.ms(),
                         base.ms(0), f"{base.best / total.best:.1f}",
                         f"{1e3 * min(r['cpu'][g]):.0f} / {1e3 * base.best_cpu:.0f}",
                         f"{1e3 * (r['warm']['rebuild'] + r['warm'][g]):.0f}",
                         f"{r['peak_ours_mib']:.0f} / {r['peak_all_mib']:.0f}", f"{r['diff'][g]:.1e}"])
    return markdown_table(header, rows)


def neighbour_table(results: list[dict]) -> str:
    return markdown_table(["dim", "N total", "max neighbours", "fill style (trial)", "table ms"],
                          [[f"{r['dim']}D", r["n_total"], r["max_neighbours"], r["fill"], _t(r["table"]).ms()]
                           for r in results])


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
    ap.add_argument("--json", type=Path, help="also write the raw results here (a new file, or one an earlier run of "
                                              "bench_stokes wrote)")
    ap.add_argument("--case", help=argparse.SUPPRESS)          # internal: run one size and print JSON
    args = ap.parse_args(argv)
    json_path = output_file(ap, "--json", args.json, "bench_stokes")
    gradients = [g.strip() for g in args.gradients.split(",")]
    if any(g not in GRADIENTS for g in gradients):
        raise SystemExit(f"--gradients: expected some of {', '.join(GRADIENTS)}, got {args.gradients!r}")
    if args.repeat < 1 or args.baseline_repeat < 1:
        raise SystemExit("--repeat and --baseline-repeat must be at least 1")

    if args.case:
        dim, n = parse_sizes(args.case)[0]
        emit_result(run_size(dim, n, args.arch, args.precision, args.repeat, args.baseline_repeat, gradients))
        return 0

    before = machine()
    results = []
    for dim, n in parse_sizes(args.sizes):
        res = run_case(__file__, ["--case", f"{dim}:{n}", "--arch", args.arch, "--precision", args.precision,
                                  "--repeat", str(args.repeat), "--baseline-repeat", str(args.baseline_repeat),
                                  "--gradients", ",".join(gradients)])
        if "failed" in res:
            raise SystemExit(f"case {dim}D N = {n} failed ({res['failed']})\n{res['output']}")
        results.append(res)
        print(f"  done {dim}D N = {n:.0e}", file=sys.stderr, flush=True)
    after = machine()
    import taichi  # noqa: F401 - for the versions in the machine line

    r0 = results[0]
    print(f"Stokes default grad*1: taichi_sph ({r0['arch']}, {r0['precision']}) vs NumPy/SciPy reference (f64)")
    print(machine_line(before, after))
    print(f"times: best of {args.repeat} (ours) / {args.baseline_repeat} (baseline) runs, median in brackets; "
          "ratio = best baseline / best total (wall); CPU = process time of all threads; peak RSS from ru_maxrss\n")
    print(stokes_table(results))
    print("\nneighbour table (N, K), built on first use after a rebuild by gradient / dual_gradient / "
          "coefficient_matrices (grad*1 does not need it):\n")
    print(neighbour_table(results))
    if json_path:
        write_results(json_path, "bench_stokes", {"machine": before, "machine_after": after, "results": results})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
