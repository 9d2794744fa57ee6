"""Before/after of rebuild + grad*1: the working tree's taichi_sph against a git revision's, interleaved.

    python benchmarks/ab_stokes.py --against HEAD~1 --cases peer2:1e6:class,peer2:1e6:r1,halton3:1e5:r1

The revision's package is exported (git archive) to a temporary folder and imported as ``taichi_sph_ab``, so both
versions' kernels run in one Taichi runtime on the same arrays; rounds alternate the two (3 runs each a round),
so a change of load on a shared machine hits both alike. A case is layout:N:gradient with layout peer2 (the
bench_peer cloud: 2D jittered lattice, 3 layers, cubic spline), peer3 (its 3D analogue, m^3 nodes), halton2 or
halton3 (bench_stokes's clouds: 2 layers, Wendland C2), optionally +kernel for another kernel
(peer2+wendland_c2:1e6:class); h = 1.2 dx. Printed: best wall (process CPU) ms of
rebuild and of the operator for each version, and the largest difference of the two grad*1 relative to the
largest value (a change of summation order shows as round-off).
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from harness import ROOT, Timing, machine, machine_line, markdown_table, measure

ALIAS = "taichi_sph_ab"


def export(rev: str, into: Path) -> None:
    """The revision's taichi_sph/ as into/taichi_sph_ab/, its absolute imports renamed."""
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "taichi_sph"], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=tar, check=True)
    (into / "taichi_sph").rename(into / ALIAS)
    pattern = re.compile(r"\btaichi_sph\b")
    for path in (into / ALIAS).rglob("*.py"):
        path.write_text(pattern.sub(ALIAS, path.read_text()))


def make(layout: str, n: int):
    """(arrays, kernel) of a case's cloud."""
    from taichi_sph.core.layouts import make_cloud

    if layout == "peer2":
        from bench_peer import make_target_cloud

        return make_target_cloud(n), "cubic_spline"
    if layout == "peer3":
        m = round(n ** (1 / 3))
        return make_cloud("jittered", 3, m**3, [[0.0] * 3, [1.0] * 3], layers=3, seed=0, jitter=0.35), "cubic_spline"
    if layout in ("halton2", "halton3"):
        d = int(layout[-1])
        return make_cloud("halton", d, n, [[0.0] * d, [1.0] * d], layers=2, seed=0), "wendland_c2"
    raise SystemExit(f"--cases: unknown layout {layout!r} (peer2, peer3, halton2, halton3)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", default="HEAD", help="git revision to compare the working tree with")
    ap.add_argument("--cases", default="peer2:1e6:class", help="comma-separated layout:N:gradient")
    ap.add_argument("--rounds", type=int, default=4, help="rounds; each times 3 runs of each version")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    tmp = tempfile.TemporaryDirectory(prefix="ab_stokes_")
    export(args.against, Path(tmp.name))
    sys.path.insert(0, tmp.name)
    from taichi_sph import runtime

    start = machine()
    rt = runtime.init(arch="cpu", precision="f64")
    __import__(f"{ALIAS}.runtime")
    sys.modules[f"{ALIAS}.runtime"]._current = rt          # one Taichi runtime for both versions
    from taichi_sph.core.cloud import Cloud
    from taichi_sph.operators import Operators

    versions = {args.against: (__import__(f"{ALIAS}.core.cloud", fromlist=["Cloud"]).Cloud,
                               __import__(f"{ALIAS}.operators", fromlist=["Operators"]).Operators),
                "working tree": (Cloud, Operators)}
    rows = []
    for case in args.cases.split(","):
        layout, n, gradient = case.split(":")
        layout, _, other = layout.partition("+")
        arrays, kernel = make(layout, int(float(n)))
        kernel = other or kernel
        runs = {}
        for name, (cloud_cls, ops_cls) in versions.items():
            cloud = cloud_cls(arrays, kernel=kernel, h=1.2 * arrays.dx)
            ops = ops_cls(cloud)
            cloud.rebuild()
            runs[name] = (cloud, ops, ops.stokes_default(gradient), Timing(), Timing())
        (a, b) = (runs[k][2] for k in versions)
        diff = float(np.abs(b - a).max() / np.abs(a).max())
        for _ in range(args.rounds):
            for cloud, ops, _, rebuild, op in runs.values():
                for _ in range(3):
                    measure(cloud.rebuild, 1, timing=rebuild)
                    measure(lambda: ops.dual_one(gradient), 1, timing=op)
        row = [case, f"{arrays.n_total:,}"]
        for cloud, ops, _, rebuild, op in runs.values():
            row += [f"{1e3 * rebuild.best:.1f} ({1e3 * rebuild.best_cpu:.1f})",
                    f"{1e3 * op.best:.1f} ({1e3 * op.best_cpu:.1f})"]
        (_, _, _, _, op_a), (_, _, _, _, op_b) = runs.values()
        rows.append(row + [f"{op_a.best_cpu / op_b.best_cpu:.2f}", f"{diff:.1e}"])
        print(f"  done {case}", file=sys.stderr, flush=True)
        del runs
    end = machine()
    old, new = versions
    header = ["case", "N total", f"{old}: rebuild ms", f"{old}: operator ms", f"{new}: rebuild ms",
              f"{new}: operator ms", "operator CPU old / new", "max rel. diff"]
    print(markdown_table(header, rows))
    print(f"\nbest of {3 * args.rounds} runs, wall (process CPU, all threads); h = 1.2 dx, f64, arch cpu; "
          f"{machine_line(start, end)}. Command: `python benchmarks/ab_stokes.py {' '.join(sys.argv[1:])}`")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
