"""Compare the metrics.json files of two trees of run folders (e.g. before and after a refactor).

    python tools/compare_metrics.py BEFORE_DIR AFTER_DIR [--rtol 1e-12]

Every metrics.json under BEFORE_DIR is matched with the one at the same relative path under AFTER_DIR.
Timings, versions, host names, folders and paths are left out; numbers are compared exactly and then
with the relative tolerance; the exit status is 1 when a number differs beyond it or a file is missing.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

IGNORED = {"timings", "versions", "folder", "path", "paths", "host", "hostname", "wall_time", "time", "seconds",
           "cpu_time", "elapsed", "wall", "run_time", "relax_time", "solve_time", "assembly_time", "setup_time"}


def _ignored(key: str) -> bool:
    k = key.lower()
    return k in IGNORED or k.endswith(("_time", "_seconds", "_s", "_path", "_dir", "_folder")) or k.startswith("time")


def walk(a, b, where: str, out: list, rtol: float) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if _ignored(str(k)):
                continue
            if k not in a or k not in b:
                out.append((where + "." + str(k), "only in " + ("before" if k in a else "after"), None))
                continue
            walk(a[k], b[k], f"{where}.{k}", out, rtol)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            out.append((where, f"length {len(a)} vs {len(b)}", None))
            return
        for i, (x, y) in enumerate(zip(a, b)):
            walk(x, y, f"{where}[{i}]", out, rtol)
    elif isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        if a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b)):
            return
        rel = abs(a - b) / max(abs(a), abs(b), 1e-300)
        out.append((where, f"{a!r} vs {b!r}", rel))
    elif a != b:
        if isinstance(a, str) and isinstance(b, str) and ("/" in a or "\\" in a):
            return   # a path
        out.append((where, f"{a!r} vs {b!r}", None))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("before", type=Path)
    p.add_argument("after", type=Path)
    p.add_argument("--rtol", type=float, default=1e-12)
    args = p.parse_args(argv)
    bad = 0
    for fa in sorted(args.before.rglob("metrics.json")):
        rel = fa.relative_to(args.before)
        fb = args.after / rel
        if not fb.exists():
            print(f"{rel}: missing after")
            bad += 1
            continue
        diffs: list = []
        walk(json.loads(fa.read_text()), json.loads(fb.read_text()), "", diffs, args.rtol)
        exact = not diffs
        worst = max((d[2] for d in diffs if d[2] is not None), default=0.0)
        hard = [d for d in diffs if d[2] is None or d[2] > args.rtol]
        status = "bitwise" if exact else (f"round-off (max rel {worst:.1e})" if not hard else "DIFFERS")
        print(f"{rel}: {status}")
        for d in hard[:8]:
            print(f"    {d[0]}: {d[1]}" + (f" (rel {d[2]:.1e})" if d[2] is not None else ""))
        bad += bool(hard)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
