"""Compare the metrics.json files of two trees of run folders (e.g. before and after a refactor).

    python tools/compare_metrics.py BEFORE_DIR AFTER_DIR [--rtol 1e-12] [--atol 0]

Every metrics.json under BEFORE_DIR is matched with the one at the same relative path under AFTER_DIR;
numbers are compared exactly and then with the relative tolerance (or, with --atol, an absolute one: a
residual of 1e-14 is round-off whatever its relative change). Status per file and per scene (the
top-level folder): bitwise, round-off (max rel, all within rtol) or DIFFERS; the exit status is 1 when a
number differs beyond rtol, a key of BEFORE is missing AFTER, or a file is missing.

Keys left out (at any depth): the IGNORED names (timings, versions, folder, path, paths, host, hostname,
wall, wall_time, time, seconds, cpu_time, elapsed, run_time, relax_time, solve_time, assembly_time,
setup_time, markdown: a study's report text, whose tables have timing columns), any name ending in _time, _seconds, _s, _path, _dir or _folder, and any name starting with
time or wall_ (wall_plan: timings). Strings holding a "/" or "\\" (paths) are not compared.
With --partial, the runs of a sweep still running AFTER are read from its staging folder
(NAME.staging/runs/<i>/metrics.json) and its unfinished runs are skipped.
Keys only AFTER (e.g. new scene defaults such as runtime.memory_limit, or scene_hash) are listed as new
keys and do not count as differences.

A scene refused before any stage computes leaves no metrics.json; for every NAME.log under BEFORE the
lines other than Taichi's banner and log lines ("[Taichi]", "[W ", "[I "), "NAME: ok in ..." and the note
"(the earlier output is untouched ...)" are compared with AFTER's NAME.log, with the exit codes of
summary.txt's "SCENE rc=N" lines, for every scene finished AFTER that did not exit 0 in both trees. A BEFORE NAME.staging/metrics.json whose scene exited 2 in both trees is skipped (a
refusal that left its staging folder behind).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

IGNORED = {"timings", "versions", "folder", "path", "paths", "host", "hostname", "wall_time", "time", "seconds",
           "cpu_time", "elapsed", "wall", "run_time", "relax_time", "solve_time", "assembly_time", "setup_time",
           "markdown"}   # markdown: a study's report text, its tables carry timing columns


def _ignored(key: str) -> bool:
    k = key.lower()
    return (k in IGNORED or k.endswith(("_time", "_seconds", "_s", "_path", "_dir", "_folder"))
            or k.startswith(("time", "wall_")))


def walk(a, b, where: str, out: list, rtol: float) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if _ignored(str(k)):
                continue
            if k not in a:
                out.append((where + "." + str(k), "new", "new"))
                continue
            if k not in b:
                out.append((where + "." + str(k), "only in before", None))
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
        out.append((where, f"{a!r} vs {b!r}", rel, abs(a - b)))
    elif a != b:
        if isinstance(a, str) and isinstance(b, str) and ("/" in a or "\\" in a):
            return   # a path
        out.append((where, f"{a!r} vs {b!r}", None))


def _log_lines(path: Path) -> list[str]:
    """What a run said, less Taichi's banner, the success line (a time and a path) and the staging note."""
    keep = []
    for ln in path.read_text(errors="replace").splitlines():
        if ln.startswith(("[Taichi]", "[W ", "[I ", "(the earlier output")) or f"{path.stem}: ok in " in ln:
            continue
        keep.append(ln)
    return keep


def _exit_codes(folder: Path) -> dict:
    """scene name -> rc from summary.txt lines "scenes/x/NAME.yaml rc=N ..."."""
    f, out = folder / "summary.txt", {}
    if f.exists():
        for ln in f.read_text().splitlines():
            parts = ln.split()
            if len(parts) >= 2 and parts[1].startswith("rc="):
                out[Path(parts[0]).stem] = int(parts[1][3:])
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("before", type=Path)
    p.add_argument("after", type=Path)
    p.add_argument("--rtol", type=float, default=1e-12)
    p.add_argument("--atol", type=float, default=0.0)
    p.add_argument("--partial", action="store_true",
                   help="a sweep still running AFTER: compare the runs finished in its staging folder, skip the rest")
    args = p.parse_args(argv)
    rc_a, rc_b = _exit_codes(args.before), _exit_codes(args.after)
    bad, scenes = 0, {}

    def note(rel: Path, status: str, rank: int, worst: float = 0.0) -> None:
        top = rel.parts[0].removesuffix(".staging").removesuffix(".log")
        r0, s0, w0 = scenes.get(top, (-1, "", 0.0))
        w = max(w0, worst)
        if rank > r0:
            scenes[top] = (rank, status, w)
        else:
            scenes[top] = (r0, s0 if rank < 1 or r0 > 1 else f"round-off (max rel {w:.1e})", w)

    for fa in sorted(args.before.rglob("metrics.json")):
        rel = fa.relative_to(args.before)
        fb = args.after / rel
        name = rel.parts[0].removesuffix(".staging")
        if not fb.exists() and args.partial and len(rel.parts) > 2:   # a sweep still running: its finished runs
            fb = args.after / (rel.parts[0] + ".staging") / Path(*rel.parts[1:])
            if not fb.exists():
                continue
        if not fb.exists() and rel.parts[0].endswith(".staging") and rc_a.get(name) == 2 == rc_b.get(name):
            continue   # a refusal's staging folder: its log is compared below
        if not fb.exists():
            print(f"{rel}: missing after")
            note(rel, "missing after", 3)
            bad += 1
            continue
        diffs: list = []
        walk(json.loads(fa.read_text()), json.loads(fb.read_text()), "", diffs, args.rtol)
        new = [d[0] for d in diffs if d[2] == "new"]
        diffs = [d for d in diffs if d[2] != "new"]
        # beyond rtol but within atol (a residual of 1e-14): not a difference, and left out of max rel
        tiny = [d for d in diffs if d[2] is not None and d[2] > args.rtol and d[3] <= args.atol]
        worst = max((d[2] for d in diffs if d[2] is not None and d not in tiny), default=0.0)
        hard = [d for d in diffs if d[2] is None or (d[2] > args.rtol and d not in tiny)]
        status = "bitwise" if not diffs else (f"round-off (max rel {worst:.1e}" + (
            f"; {len(tiny)} more only within atol)" if tiny else ")") if not hard else "DIFFERS")
        print(f"{rel}: {status}" + (f"; new keys: {', '.join(k.lstrip('.') for k in new)}" if new else ""))
        for d in hard[:8]:
            print(f"    {d[0]}: {d[1]}" + (f" (rel {d[2]:.1e})" if d[2] is not None else ""))
        note(rel, status, 0 if not diffs else (1 if not hard else 2), worst)
        bad += bool(hard)
    for la in sorted(args.before.glob("*.log")):
        lb = args.after / la.name
        if not lb.exists() or la.stem not in rc_b or (rc_a.get(la.stem) == 0 == rc_b[la.stem]):
            continue   # not finished after, or a success (its metrics.json is compared above)
        same_rc = rc_a.get(la.stem) == rc_b.get(la.stem)
        same_log = _log_lines(la) == _log_lines(lb)
        if same_rc and same_log and la.stem in scenes:
            continue
        status = (f"exit {rc_a.get(la.stem)}, same message" if same_rc and same_log else
                  f"DIFFERS: exit {rc_a.get(la.stem)} vs {rc_b.get(la.stem)}" + ("" if same_log else ", messages differ"))
        print(f"{la.name}: {status}")
        if not same_log:
            for x, y in zip(_log_lines(la) + [""] * 9, _log_lines(lb) + [""] * 9):
                if x != y:
                    print(f"    before: {x[:300]}\n    after:  {y[:300]}")
                    break
        if la.stem not in scenes or not (same_rc and same_log):
            scenes[la.stem] = (0 if same_rc and same_log else 2, status, 0.0)
        bad += not (same_rc and same_log)
    print("\nper scene:")
    for top in sorted(scenes):
        print(f"  {top}: {scenes[top][1]}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
