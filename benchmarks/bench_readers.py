"""Repeated nodes in a cloud file: the package's check (core.readers.repeated_node, rows hashed, only those sharing a
hash compared) against NumPy's np.unique(x, axis=0) alone, on the same positions, in one run.

    python benchmarks/bench_readers.py [--sizes 1e6 1e7] [--dim 2] [--rounds 3]

Uniform random positions with one node repeated (the last row equals row 5), so both must find the same pair.
Rounds alternate the two; the table gives the best wall time and the ratio NumPy / package, with the machine and
its load. docs/bad_input.md ("Repeated nodes") quotes it.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from harness import ROOT, Timing, machine, machine_line, markdown_table, measure


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=float, nargs="+", default=[1e6, 1e7], help="nodes")
    ap.add_argument("--dim", type=int, choices=(2, 3), default=2)
    ap.add_argument("--rounds", type=int, default=3, help="rounds, each timing both once")
    args = ap.parse_args(argv)
    if min(args.sizes) < 10 or args.rounds < 1:
        ap.error("--sizes at least 10, --rounds at least 1")
    sys.path.insert(0, str(ROOT))
    from taichi_sph.core.readers import repeated_node, repeated_row

    start = machine()
    rows = []
    for n in (int(s) for s in args.sizes):
        x = np.random.default_rng(0).random((n, args.dim))
        x[-1] = x[5]
        ours, ref = repeated_node(x), repeated_row(x)   # np.unique over all rows
        if ours != ref or ours != (5, n - 1, 1):
            print(f"N = {n}: the package gives {ours}, NumPy {ref}, expected (5, {n - 1}, 1); nothing timed",
                  file=sys.stderr)
            return 1
        t_ours, t_ref = Timing(), Timing()
        for _ in range(args.rounds):
            measure(lambda: repeated_node(x), 1, sync=False, timing=t_ours)
            measure(lambda: repeated_row(x), 1, sync=False, timing=t_ref)
        rows.append([f"{n:.0e}", f"{t_ours.best:.2f}", f"{t_ref.best:.2f}", f"{t_ref.best / t_ours.best:.1f}"])
        print(f"  done N = {n}", file=sys.stderr, flush=True)
    end = machine()
    print(markdown_table(["nodes", "package s", "np.unique s", "NumPy / package"], rows, ["---:"] * 4))
    print(f"\n{args.dim}D, best of {args.rounds} rounds (wall); {machine_line(start, end)}. "
          f"Command: `python benchmarks/bench_readers.py {' '.join(sys.argv[1:])}`")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
