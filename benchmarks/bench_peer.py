"""Peer benchmark: rebuild + class grad*1 in taichi_sph, PySPH and NumPy/cKDTree on identical clouds, in one run.

    benchmarks/build_pysph.sh                                   # once: PySPH in /work/.pysph-venv
    python benchmarks/bench_peer.py                             # N = 1e4, 1e5
    python benchmarks/bench_peer.py --sizes 1e4,1e5,1e6 --rounds 3 --repeat 5 --pysph-python VENV/bin/python

The cloud is the target case of issue 12: a 2D jittered lattice on the unit square (jitter 0.35 dx, every lattice
site used once, so N interior is rounded to the nearest square m^2), 3 fixed layers, cubic spline, h = 1.2 dx,
f64. It is written as .npz and the same arrays go to all three codes:

- taichi_sph: Cloud.rebuild() + Operators.dual_one("class") (public API, CPU, Taichi's default threads);
- NumPy: taichi_sph.reference.stokes_default (cKDTree pairs, vectorised pair terms, bincount), one thread;
- PySPH: benchmarks/bench_pysph.py run by the python of PySPH's own venv (numpy < 2): LinkedListNNPS.update()
  + the same pair sum as a PySPH Equation, OpenMP with --threads threads; its result comes back as .npz. Its
  process stays up between rounds with OMP_WAIT_POLICY=passive (--omp-wait-policy): its threads sleep, rather
  than spin, when idle and between parallel regions, so they take no core from the other codes or from each other.

Sharing: with Linux's autogroup scheduling (/proc/sys/kernel/sched_autogroup_enabled = 1) every session is one
scheduling group and nice only orders processes within their group, so a nice-19 job started from another
session still takes its fair share, half the machine against one busy group. The three codes run in this
script's group: a one-thread code (NumPy) loses nothing to such a job while a two-thread one is held to about
one core. The script prints the autogroup setting, the cores other processes kept busy during the run and each
code's cores used (process CPU / wall, medians), so that the wall-clock ratios can be read against them.

First every code computes grad*1 once (warm-up: Taichi's and PySPH's compilation happen here) and the three
results are compared, relative to the largest |grad*1| of the NumPy result; if one differs by more than
--tolerance nothing is timed. Then --rounds rounds each time --repeat runs of taichi_sph, as many of PySPH
(whose process stays up between rounds) and one of NumPy, so that a change of load on a shared machine hits
all three alike; the table shows the best run (median in brackets), wall and process CPU time (all threads),
with benchmarks/harness.py. The table, the machine line (CPU, cores, load at start and end, versions), the
date and the command are printed as markdown for docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import os
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from harness import (ROOT, Timing, machine, machine_line, markdown_table, measure, output_file, output_folder,
                     write_results)

PYSPH_SCRIPT = Path(__file__).resolve().with_name("bench_pysph.py")
DEFAULT_PYSPH_PYTHON = "/work/.pysph-venv/bin/python"
KERNEL, H_FACTOR, JITTER, LAYERS = "cubic_spline", 1.2, 0.35, 3


def busy_ticks() -> int:
    """Clock ticks all CPUs spent busy since boot (/proc/stat: user, nice, system, irq, softirq, steal)."""
    with open("/proc/stat") as f:
        v = [int(t) for t in f.readline().split()[1:]]
    return v[0] + v[1] + v[2] + v[5] + v[6] + v[7]


def own_seconds() -> float:
    """CPU seconds of this process and of its children that were waited for (PySPH's, once closed)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def sharing(start: tuple, end: tuple) -> str:
    """The autogroup setting and the cores that processes other than this script's kept busy between two
    (wall, busy ticks, own seconds) samples."""
    try:
        autogroup = {"1": "on", "0": "off"}[Path("/proc/sys/kernel/sched_autogroup_enabled").read_text().strip()]
    except (OSError, KeyError):
        autogroup = "unknown"
    wall = end[0] - start[0]
    others = (end[1] - start[1]) / os.sysconf("SC_CLK_TCK") - (end[2] - start[2])
    return (f"scheduler autogroup {autogroup}; other processes kept {max(others, 0.0) / wall:.2f} of "
            f"{os.cpu_count()} cores busy on average during the run")


def sample() -> tuple:
    import time

    return time.perf_counter(), busy_ticks(), own_seconds()


def relative_difference(a: np.ndarray, ref: np.ndarray) -> float:
    """max |a - ref| / max |ref| over all nodes and components."""
    return float(np.abs(a - ref).max() / np.abs(ref).max())


def total(a: Timing, b: Timing) -> Timing:
    """Run by run sums of two phases timed one after the other."""
    return Timing([x + y for x, y in zip(a.wall, b.wall)], [x + y for x, y in zip(a.cpu, b.cpu)])


def make_target_cloud(n: int):
    """The jittered lattice of issue 12 with m^2 interior nodes, m = round(sqrt(n)), on the unit square."""
    from taichi_sph.core.layouts import make_cloud

    m = max(2, round(n ** 0.5))
    return make_cloud("jittered", 2, m * m, [[0.0, 0.0], [1.0, 1.0]], layers=LAYERS, seed=0, jitter=JITTER)


class PySPH:
    """bench_pysph.py in PySPH's venv, kept running: its result comes back as .npz, its timings on request."""

    def __init__(self, python: str, cloud: Path, h: float, threads: int, workdir: Path, wait_policy: str = ""):
        out = workdir / f"pysph_{cloud.stem}.npz"
        self.cmd = [python, str(PYSPH_SCRIPT), "--cloud", str(cloud), "--h", repr(h), "--out", str(out)]
        env = dict(os.environ, OMP_NUM_THREADS=str(threads))
        env.pop("OMP_WAIT_POLICY", None)
        if wait_policy:
            env["OMP_WAIT_POLICY"] = wait_policy
        self.proc = subprocess.Popen(self.cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
        self.info = self._reply()
        with np.load(out) as data:
            self.dual_one = data["dual_one"]
        self.update, self.pair_sum = Timing(), Timing()

    def _reply(self) -> dict:
        for line in self.proc.stdout:
            if line.startswith("BENCH "):
                return json.loads(line[len("BENCH "):])
        raise SystemExit(f"bench_pysph.py stopped (exit {self.proc.wait()}): {shlex.join(self.cmd)}")

    def time(self, k: int) -> None:
        """k more timed runs (update, then the pair sum)."""
        self.proc.stdin.write(f"time {k}\n")
        self.proc.stdin.flush()
        t = self._reply()
        self.update.wall += t["update"]["wall"]
        self.update.cpu += t["update"]["cpu"]
        self.pair_sum.wall += t["pair_sum"]["wall"]
        self.pair_sum.cpu += t["pair_sum"]["cpu"]

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait()


WORKDIR_FILES = ("cloud_*.npz", "pysph_cloud_*.npz")   # all that bench_peer writes into --workdir


def run_size(n: int, args, workdir: Path) -> dict:
    """One size: the three results, their agreement, then (if they agree) the interleaved timings."""
    from taichi_sph import reference
    from taichi_sph.core.cloud import Cloud
    from taichi_sph.operators import Operators

    arrays = make_target_cloud(n)
    h = H_FACTOR * arrays.dx
    path = arrays.save(workdir / f"cloud_{arrays.n_interior}.npz")
    res = {"n": arrays.n_interior, "n_total": arrays.n_total, "h": h}

    cloud = Cloud(arrays, kernel=KERNEL, h=h)
    ops = Operators(cloud)
    rebuild, op = measure(cloud.rebuild, 1), measure(lambda: ops.dual_one("class"), 1)
    res["ours_first"] = rebuild.best + op.best
    g_ours = ops.stokes_default("class")
    pairs = reference.Pairs(arrays.x, arrays.volume, KERNEL, h)
    g_ref = reference.dual_one(pairs, "class")
    res["pairs"] = len(pairs.i)
    del pairs
    peer = PySPH(args.pysph_python, path, h, args.threads, workdir, args.omp_wait_policy)
    try:
        res["pysph_first"] = peer.info["first"]
        res["pysph_threads"], res["pysph_version"], res["pysph_numpy"] = (
            peer.info[k] for k in ("threads", "pysph", "numpy"))
        res["diff"] = {"taichi_sph": relative_difference(g_ours, g_ref),
                       "pysph": relative_difference(peer.dual_one, g_ref),
                       "taichi_sph_pysph": relative_difference(g_ours, peer.dual_one)}
        print(f"N = {res['n']}: max relative difference of grad*1 (to max |grad*1| = {np.abs(g_ref).max():.3g}): "
              f"taichi_sph vs NumPy {res['diff']['taichi_sph']:.1e}, PySPH vs NumPy {res['diff']['pysph']:.1e}, "
              f"taichi_sph vs PySPH {res['diff']['taichi_sph_pysph']:.1e}", file=sys.stderr, flush=True)
        bad = {k: v for k, v in res["diff"].items() if not v <= args.tolerance}
        if bad:
            raise SystemExit(f"N = {res['n']}: results disagree beyond --tolerance {args.tolerance:g} ({bad}); "
                             "not timing")
        rebuild, op, base = Timing(), Timing(), Timing()
        for _ in range(args.rounds):              # interleaved, so that a change of load hits all three alike
            for _ in range(args.repeat):
                measure(cloud.rebuild, 1, timing=rebuild)
                measure(lambda: ops.dual_one("class"), 1, timing=op)
            peer.time(args.repeat)
            measure(lambda: reference.stokes_default(arrays.x, arrays.volume, "class", KERNEL, h), 1, timing=base)
    finally:
        peer.close()
    res["timings"] = {"ours_rebuild": rebuild, "ours": total(rebuild, op), "numpy": base,
                      "pysph_update": peer.update, "pysph": total(peer.update, peer.pair_sum)}
    return res


def cores(t: Timing) -> float:
    """Median process CPU over median wall of a code's runs: the cores it kept busy."""
    return sorted(t.cpu)[len(t.cpu) // 2] / t.median


def table(results: list[dict]) -> str:
    """The markdown table, one row per size; ratios are of the best times."""
    header = ["N interior", "N total", "pairs in support", "taichi_sph ms (rebuild + ∇\\*1)", "of which rebuild",
              "PySPH ms (update + sum)", "of which update", "NumPy ms", "PySPH / taichi_sph, wall (CPU)",
              "NumPy / taichi_sph, wall (CPU)", "CPU ms taichi_sph / PySPH / NumPy",
              "cores used taichi_sph / PySPH / NumPy", "first call ms taichi_sph / PySPH",
              "max rel. diff vs NumPy: taichi_sph, PySPH"]
    rows = []
    for r in results:
        t = r["timings"]

        def ratio(peer: str) -> str:
            return f"{t[peer].best / t['ours'].best:.1f}× ({t[peer].best_cpu / t['ours'].best_cpu:.1f}×)"

        rows.append([f"{r['n']:,}", f"{r['n_total']:,}", f"{r['pairs']:,}", t["ours"].ms(), t["ours_rebuild"].ms(),
                     t["pysph"].ms(), t["pysph_update"].ms(), t["numpy"].ms(), ratio("pysph"), ratio("numpy"),
                     " / ".join(f"{1e3 * t[k].best_cpu:.0f}" for k in ("ours", "pysph", "numpy")),
                     " / ".join(f"{cores(t[k]):.2f}" for k in ("ours", "pysph", "numpy")),
                     f"{1e3 * r['ours_first']:.0f} / {1e3 * r['pysph_first']:.0f}",
                     f"{r['diff']['taichi_sph']:.1e}, {r['diff']['pysph']:.1e}"])
    return markdown_table(header, rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1e4,1e5", help="comma-separated N interior (rounded to a square)")
    ap.add_argument("--rounds", type=int, default=3, help="rounds per size; each times every code (NumPy once)")
    ap.add_argument("--repeat", type=int, default=5, help="timed runs of taichi_sph and of PySPH per round")
    ap.add_argument("--threads", type=int, default=os.cpu_count(), help="OpenMP threads of PySPH")
    ap.add_argument("--omp-wait-policy", default="passive",
                    help="OMP_WAIT_POLICY of PySPH's process ('' leaves libgomp's default: spin a while, then sleep)")
    ap.add_argument("--pysph-python", default=DEFAULT_PYSPH_PYTHON, help="python of the venv of build_pysph.sh")
    ap.add_argument("--tolerance", type=float, default=1e-12, help="largest relative difference accepted")
    ap.add_argument("--workdir", type=Path, help="where the .npz clouds and results go (default: a temporary folder; "
                                                 "an absent, empty or earlier --workdir)")
    ap.add_argument("--json", type=Path, help="also write the raw results here (a new file, or one an earlier run of "
                                              "bench_peer wrote)")
    args = ap.parse_args(argv)
    json_path = output_file(ap, "--json", args.json, "bench_peer")
    if args.workdir is not None:
        output_folder(ap, "--workdir", args.workdir, WORKDIR_FILES)
    sizes = [int(float(s)) for s in args.sizes.split(",")]
    if min(args.rounds, args.repeat, args.threads) < 1 or any(n < 4 for n in sizes):
        raise SystemExit("--rounds, --repeat and --threads must be at least 1, sizes at least 4")
    if not Path(args.pysph_python).is_file():
        raise SystemExit(f"--pysph-python: no {args.pysph_python}; build PySPH first with benchmarks/build_pysph.sh")

    sys.path.insert(0, str(ROOT))
    from taichi_sph import runtime

    start, when, shared0 = machine(), dt.datetime.now(dt.timezone.utc), sample()
    rt = runtime.init(arch="cpu", precision="f64")
    with tempfile.TemporaryDirectory(prefix="bench_peer_") as tmp:
        workdir = args.workdir or Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        results = []
        for n in sizes:
            results.append(run_size(n, args, workdir))
            print(f"  done N = {results[-1]['n']}", file=sys.stderr, flush=True)
    end, shared = machine(), sharing(shared0, sample())
    r0 = results[0]
    command = shlex.join(["python", "benchmarks/bench_peer.py", *(sys.argv[1:] if argv is None else argv)])
    print(table(results))
    print(f"\n2D jittered lattice (jitter {JITTER} dx, {LAYERS} fixed layers), {KERNEL}, h = {H_FACTOR} dx, "
          f"{rt.precision}, arch {rt.arch}; best of {args.rounds * args.repeat} runs [median] (NumPy: of "
          f"{args.rounds}) in {args.rounds} interleaved rounds; CPU = process CPU time of all threads. "
          f"PySPH {r0['pysph_version']} (numpy {r0['pysph_numpy']}, OpenMP, {r0['pysph_threads']} threads, "
          f"OMP_WAIT_POLICY={args.omp_wait_policy or 'unset'}); {shared}.")
    print(f"{machine_line(start, end)}; {when:%Y-%m-%d %H:%M} UTC. Command: `{command}`")
    if json_path:
        for r in results:
            r["timings"] = {k: dataclasses.asdict(v) for k, v in r["timings"].items()}
        write_results(json_path, "bench_peer", {"machine": {"start": start, "end": end}, "sharing": shared,
                                                "date": when.isoformat(), "command": command, "results": results})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
