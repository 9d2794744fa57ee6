"""Relaxation cost: gradient evaluations and time to reach max-norm Stokes defaults 1 and 0.3, descent vs FIRE.

2D Halton clouds (two fixed layers, Wendland C2, h = 1.2 dx) of N = 1e3, 1e4, 1e5 interior nodes (1e6 with
--sizes 1e6). One run per (N, gradient, method) to the smaller threshold; the crossing of the larger one is read
from the same run's history. Plain descent is capped at --budget seconds per run: where it stops short of a
threshold, its iterations are extrapolated from the growth with N measured on the smaller clouds (marked ~ and
"extrapolated"), and its time from that count times its measured time per iteration at that N.

Also prints the cost of one grad*1 evaluation (with its share of neighbour search) against the NumPy/SciPy
baseline taichi_sph.reference.stokes_default (cKDTree pairs + vectorised sums, rebuilt every call as positions
change). Timing, machine line and tables: benchmarks/harness.py.

    python benchmarks/bench_relax.py [--sizes 1e3 1e4 1e5] [--gradients class r0 r1] [--budget 900] [--arch cpu]
        [--json results.json]   (rewritten after every case: an interrupted run keeps the cases it finished)
    python benchmarks/bench_relax.py --sizes 1e3 4e3 1.6e4 6.4e4 --gradients class --methods fire active --skip-evals
        (FIRE against FIRE on an active set, relax.method: active: equivalent evaluations, wall and CPU time)
    python benchmarks/bench_relax.py --dim 3 --sizes 1e4 1e5 --methods fire active --skip-evals --isolate
        (3D Halton clouds in the unit cube; --isolate: each case in a process of its own, its peak memory reported)
    python benchmarks/bench_relax.py --sizes 1e5 --gradients class r1 --methods fire active --skip-evals --isolate
        --seeds 0 1 2   (each case on three scramblings of the Halton sequence: the spread of the counts)
    python benchmarks/bench_relax.py --sizes 1e5 --gradients class r1 --methods fire active --skip-evals --isolate
        --rounds 3   (each gradient's methods in turn, three times, the order reversed each round: the best and the
        median wall, ratios of the bests; a machine whose speed drifts moves both methods alike)
    python benchmarks/bench_relax.py --sizes 1e5 --gradients r1 --methods fire active prelude --skip-evals --isolate
        (prelude: r1 after a class relaxation to the same threshold, both on the active set: relax.prelude: class)
    python benchmarks/bench_relax.py --sizes 1e4 1e5 1e6 --gradients class r1 --methods fire lattice --skip-evals
        --isolate   (lattice: the lattice start, relax.start: lattice, then FIRE on an active set; lattice_fire:
        then FIRE; lattice_whole: as lattice with every moving node placed, relax.lattice_band: 0)
    python benchmarks/bench_relax.py --from-json a.json b.json   (merge partial runs and print their tables)
    python benchmarks/bench_relax.py --dim 3 --sizes 1e6 --gradients r1 --methods fire --skip-evals --isolate
        --progress 60   (a line on stderr every minute of the run: a run stopped by a timeout tells how far it came)
"""

import argparse
import json
import os
import resource
import subprocess
import sys
import time

import numpy as np

from harness import (clock, machine, machine_line, markdown_header, markdown_row, markdown_table, measure,
                     output_file, since, write_results)

THRESHOLDS = (1.0, 0.3)
# "prelude": r1 relaxed after class to the same threshold, both on the active set (relax.prelude: class);
# "lattice": FIRE on an active set after the lattice start (relax.start: lattice), "lattice_fire" FIRE after it,
# "lattice_whole" as "lattice" with no band at the walls (relax.lattice_band: 0: the start's first version)
PSEUDO = {"prelude": ("active", "class", "given"), "lattice": ("active", "none", "lattice"),
          "lattice_fire": ("fire", "none", "lattice"), "lattice_whole": ("active", "none", "lattice", 0.0)}
# before timing, each method relaxes a cloud this large (to max-norm 0.3, at most 2000 iterations) so that the
# timed run compiles no kernel of its own: active's partial paths (the partial rebuild, the sets' upkeep) need
# sets smaller than the cloud, which 100 nodes never give (docs/relax.md, "The benchmark's warm-up")
WARM_UP = {2: 6000, 3: 8000}


def _best_of(fn, reps: int) -> tuple[float, float]:
    """(wall, process CPU) seconds of one call: the smallest of `reps` timed calls (the least disturbed)."""
    t = measure(fn, reps)
    return t.best, t.best_cpu


def numpy_dual_class(x: np.ndarray, volume: np.ndarray, h: float) -> np.ndarray:
    """The baseline: grad^CLASS*_i 1 from scratch (cKDTree pairs and vectorised sums, taichi_sph.reference)."""
    from taichi_sph import reference

    return reference.stokes_default(x, volume, "class", "wendland_c2", h)


def time_evaluations(n: int, reps: int) -> dict:
    """Seconds per grad*1 evaluation: ours (skin list) and one skin-list build vs NumPy/cKDTree (class)."""
    from taichi_sph.core.cloud import Cloud
    from taichi_sph.core.layouts import make_cloud
    from taichi_sph.config import RELAX_SKIN as SKIN
    from taichi_sph.relax import RelaxProblem

    arrays = make_cloud("halton", 2, n, [[0, 0], [1, 1]], layers=2)
    cloud = Cloud(arrays)
    cloud.rebuild()
    out = {}
    for g in ("class", "r1"):
        st = RelaxProblem(cloud, g, SKIN * cloud.dx)
        st.evaluate()
        out[f"eval_{g}"], out[f"eval_{g}_cpu"] = _best_of(st.evaluate, reps)
        if g == "class":
            out["build"], out["build_cpu"] = _best_of(st.nl.build, max(2, reps // 3))
            np_ref = numpy_dual_class(arrays.x, arrays.volume, cloud.h)
            out["max_diff_vs_numpy"] = float(np.abs(st.g.to_numpy() - np_ref).max() / np.abs(np_ref).max())
    out["numpy_class"], out["numpy_class_cpu"] = _best_of(
        lambda: numpy_dual_class(arrays.x, arrays.volume, cloud.h), max(2, reps // 3))
    return out


def run_one(n: int, gradient: str, method: str, budget: float, max_iterations: int, dim: int = 2,
            seed: int = 0, report_every: float = 0.0) -> dict:
    """One relaxation to the smallest threshold; the time and evaluation count at each threshold crossing (the
    Halton sequence scrambled by ``seed``); with ``report_every`` > 0 a line on stderr that often (seconds), so
    that a run stopped by a timeout still tells how far it came."""
    from taichi_sph.config import RelaxConfig
    from taichi_sph.core.cloud import Cloud
    from taichi_sph.core.layouts import make_cloud
    from taichi_sph.operators import Operators
    from taichi_sph.relax import relax_cloud

    arrays = make_cloud("halton", dim, n, [[0] * dim, [1] * dim], layers=2, seed=seed)
    cloud = Cloud(arrays)
    cloud.rebuild()
    ops = Operators(cloud)
    stamps = [(0, 0.0, 0.0)]
    start = clock()

    last = [0.0]

    def progress(iteration, stats):
        stamps.append((iteration, *since(start)))
        if report_every > 0 and stamps[-1][1] - last[0] >= report_every:
            last[0] = stamps[-1][1]
            print(f"  {dim}D N={n:.0e} {gradient} {method}: iteration {iteration}, max {stats['max']:.4g}, "
                  f"{stamps[-1][1]:.0f} s wall, {stamps[-1][2]:.0f} s cpu", file=sys.stderr, flush=True)

    # the benchmark's own method names (PSEUDO): the relax method, prelude and start they stand for; every other
    # method as named, from the given cloud
    spec = PSEUDO.get(method, (method, "none", "given"))
    band = {"lattice_band": spec[3]} if len(spec) > 3 else {}   # lattice_whole: no band at the walls
    config = RelaxConfig(gradient=gradient, threshold=min(THRESHOLDS), history_every=1, max_iterations=max_iterations,
                         method=spec[0], prelude=spec[1], start=spec[2], **band)
    res = relax_cloud(cloud, ops, config, progress=progress, track_functional=False, time_limit=budget)
    wall = np.array([s[1] for s in stamps])
    cpu = np.array([s[2] for s in stamps])
    its = np.array([s[0] for s in stamps])
    overhead = res.gradient_evaluations - res.iterations        # initial evaluation + stiffness estimate
    hist = np.array([[row[0], row[3]] for row in res.history])
    out = {"n": n, "dim": dim, "seed": seed, "gradient": gradient, "method": method, "iterations": res.iterations,
           "evaluations": res.gradient_evaluations, "wall": res.wall_time, "converged": res.converged,
           "message": res.message, "initial_max": res.initial["max"], "rebuilds": res.rebuilds,
           "rebuild_time": res.rebuild_time, "stiffness": res.stiffness, "step": res.step,
           "equivalent": res.equivalent_evaluations, "cpu": float(cpu[-1]), "final_max": res.final["max"],
           "global_checks": res.details.get("global_checks"),
           "linear_iterations": res.details.get("linear_iterations"),
           "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
           "time_per_iteration": res.wall_time / max(res.iterations, 1),
           "cpu_per_iteration": float(cpu[-1]) / max(res.iterations, 1), "crossings": {}}
    for thr in THRESHOLDS:
        below = np.flatnonzero(hist[:, 1] <= thr)
        if len(below):
            k = int(hist[below[0], 0])
            idx = int(np.searchsorted(its, k))
            idx = min(idx, len(wall) - 1)
            out["crossings"][str(thr)] = {"iterations": k, "evaluations": overhead + k, "wall": float(wall[idx]),
                                          "cpu": float(cpu[idx]), "measured": True}
    return out


def extrapolate(results: list[dict]) -> list[dict]:
    """Fill capped crossings from the growth exponent of the measured ones (same gradient, method, threshold)."""
    fits = []
    for g, m, seed in sorted({(r["gradient"], r["method"], r.get("seed", 0)) for r in results}):
        rows = sorted([r for r in results if r["gradient"] == g and r["method"] == m and r.get("seed", 0) == seed],
                      key=lambda r: r["n"])
        for thr in map(str, THRESHOLDS):
            meas = [(r["n"], r["crossings"][thr]["evaluations"]) for r in rows
                    if thr in r["crossings"] and r["crossings"][thr]["measured"]]
            if len(meas) >= 2:
                ns, ev = np.log([p[0] for p in meas]), np.log([p[1] for p in meas])
                b, a = np.polyfit(ns, ev, 1)
                fits.append({"gradient": g, "method": m, "seed": seed, "threshold": float(thr),
                             "exponent": float(b), "sizes": [p[0] for p in meas]})
            else:
                b = None
            for r in rows:
                if thr in r["crossings"]:
                    continue
                if "stagnated" in r["message"]:   # it stopped making progress: no count to extrapolate
                    r["crossings"][thr] = {"iterations": r["iterations"], "evaluations": r["evaluations"],
                                           "wall": r["wall"], "cpu": r["cpu_per_iteration"] * r["iterations"],
                                           "measured": False, "stalled": True}
                    continue
                if b is None or not meas:
                    continue
                n0, e0 = meas[-1]
                est = e0 * (r["n"] / n0) ** b
                # it ran this far without reaching the threshold: then the count is only known to exceed that
                bound = est <= r["evaluations"]
                est = max(est, r["evaluations"])
                r["crossings"][thr] = {"iterations": int(est), "evaluations": int(est),
                                       "wall": float(est * r["time_per_iteration"]),
                                       "cpu": float(est * r["cpu_per_iteration"]),
                                       "measured": False, "lower_bound": bool(bound),
                                       "from": f"N^{b:.2f} fitted on N = {[p[0] for p in meas]}"}
    return fits


def best_run(runs: list[dict]) -> dict:
    """The run of least wall time among repeats of one case (its CPU time the least of theirs), with every repeat's
    wall and CPU time (``walls``, ``cpus``). The counts of a converged case do not depend on the repeat, and
    converged repeats that differ are refused; where a repeat stopped at the time budget (descent's cap) the counts
    depend on the machine's speed, and the repeat that got furthest is kept."""
    keys = ("iterations", "evaluations", "equivalent")
    if not all(r["converged"] for r in runs):
        best = dict(max(runs, key=lambda r: r["iterations"]))
    elif any(tuple(r[k] for k in keys) != tuple(runs[0][k] for k in keys) for r in runs):
        raise RuntimeError(f"repeats of {runs[0]['n']}:{runs[0]['gradient']}:{runs[0]['method']} differ: "
                           + "; ".join(str([r[k] for k in keys]) for r in runs))
    else:
        best = dict(min(runs, key=lambda r: r["wall"]))
    best["walls"], best["cpus"] = [r["wall"] for r in runs], [r["cpu"] for r in runs]
    if best["converged"]:
        best["cpu"] = min(best["cpus"])
    return best


def _time(r: dict, key: str) -> str:
    """A run's wall or CPU seconds: the best of its repeats, their median in brackets when there are several."""
    many = r.get(key + "s", [])
    return f"{r[key]:.3g}" + (f" [{np.median(many):.3g}]" if len(many) > 1 else "")


def _seeds(results: list[dict]) -> list[int]:
    """The scrambling seeds of the results, in order (a seed column is shown when there are several)."""
    return sorted({r.get("seed", 0) for r in results})


def table(results: list[dict], fits: list[dict]) -> str:
    rows = []
    keyed = {(r["n"], r["gradient"], r["method"], r.get("seed", 0)): r for r in results}
    seeds = _seeds(results)
    for n, seed in sorted({(r["n"], r.get("seed", 0)) for r in results}):
        for g in ("class", "r0", "r1"):
            d, f = keyed.get((n, g, "descent", seed)), keyed.get((n, g, "fire", seed))
            if d is None and f is None:
                continue
            for thr in map(str, THRESHOLDS):
                cd = d["crossings"].get(thr) if d else None
                cf = f["crossings"].get(thr) if f else None

                def cell(c):
                    if c is None:
                        return "-", "-", "-"
                    if c.get("stalled"):
                        return f"stalled (>{c['evaluations']})", f">{c['wall']:.3g}", f">{c['cpu']:.3g}"
                    mark = "" if c["measured"] else (">" if c.get("lower_bound") else "~")
                    return f"{mark}{c['evaluations']}", f"{mark}{c['wall']:.3g}", f"{mark}{c['cpu']:.3g}"

                de, dw, dc = cell(cd)
                fe, fw, fc = cell(cf)
                gt = ">" if cd and (cd.get("lower_bound") or cd.get("stalled")) else ""
                er = f"{gt}{cd['evaluations'] / cf['evaluations']:.1f}" if cd and cf else "-"
                cr = f"{gt}{cd['cpu'] / cf['cpu']:.1f}" if cd and cf else "-"
                lead = [f"{n:.0e}"] + ([seed] if len(seeds) > 1 else [])
                rows.append(lead + [g, thr, de, dw, dc, fe, fw, fc, er, cr])
    lines = [markdown_table(["N"] + (["seed"] if len(seeds) > 1 else []) + [
        "gradient", "max-norm threshold", "descent evals", "descent wall s", "descent cpu s", "FIRE evals",
        "FIRE wall s", "FIRE cpu s", "evals ratio", "cpu ratio"], rows)]
    stopped = [r for r in results if not r["converged"]]
    if stopped:
        lines += ["", "Runs that stopped short of the smaller threshold (~: extrapolated from the growth with N; "
                  ">: the extrapolation is below what the run already took, so only a lower bound is known; "
                  "stalled: the run stopped improving, see its message):", ""]
        lines += [f"- N = {r['n']:.0e}, {r['gradient']}, {r['method']}, seed {r.get('seed', 0)}: {r['message']}"
                  for r in stopped]
    lines += ["", "Growth of the evaluation count with N (least-squares exponent of evals ~ N^b):", "",
              markdown_table(["gradient", "method"] + (["seed"] if len(seeds) > 1 else []) + ["threshold", "b",
                                                                                              "sizes fitted"],
                             [[f["gradient"], f["method"]] + ([f.get("seed", 0)] if len(seeds) > 1 else [])
                              + [f["threshold"], f"{f['exponent']:.2f}", ", ".join(f"{s:.0e}" for s in f["sizes"])]
                              for f in fits])]
    return "\n".join(lines)


def _gb(r) -> str:
    """Peak resident memory of a case's process (meaningful per case with --isolate)."""
    return f"{r['peak_rss_gb']:.2f}" if r and r.get("peak_rss_gb") is not None else "-"


# compared with FIRE from the given cloud
SET_METHODS = ("active", "prelude", "lattice", "lattice_fire", "lattice_whole")


def active_table(results: list[dict]) -> str:
    """FIRE against FIRE on an active set (and r1's class prelude then active: method "prelude"), to the smaller
    threshold: evaluations, their work, time; growth with N."""
    keyed = {(r["n"], r["gradient"], r["method"], r.get("seed", 0)): r for r in results}
    seeds = _seeds(results)
    rows, fits = [], []
    for g in ("class", "r0", "r1"):
        for n, seed in sorted({(r["n"], r.get("seed", 0)) for r in results}):
            f = keyed.get((n, g, "fire", seed))
            for m in SET_METHODS:
                a = keyed.get((n, g, m, seed))
                if a is None:
                    continue
                fe = f"{f['evaluations']}" if f else "-"
                lead = [f"{n:.2g}"] + ([seed] if len(seeds) > 1 else [])
                rows.append(lead + [
                    g, m, fe, _time(f, "wall") if f else "-", _time(f, "cpu") if f else "-",
                    f"{f['rebuilds']}" if f else "-", a["iterations"], a["evaluations"], f"{a['equivalent']:.0f}",
                    a["global_checks"], _time(a, "wall"), _time(a, "cpu"), a["rebuilds"],
                    f"{f['evaluations'] / a['equivalent']:.1f}" if f else "-",
                    f"{f['wall'] / a['wall']:.1f}" if f else "-", f"{f['cpu'] / a['cpu']:.1f}" if f else "-",
                    "yes" if a["converged"] else "no", _gb(f), _gb(a)])
        for m, key in (("fire", "evaluations"), ("active", "equivalent"), ("active", "cpu"), ("fire", "cpu"),
                       ("prelude", "cpu"), ("lattice", "equivalent"), ("lattice", "cpu"), ("lattice", "wall"),
                       ("lattice_fire", "evaluations"), ("lattice_fire", "cpu"), ("lattice_whole", "equivalent"),
                       ("lattice_whole", "wall")):
            pts = sorted((r["n"], r[key]) for r in results if r["gradient"] == g and r["method"] == m and r["converged"])
            if len(pts) >= 2:
                b = np.polyfit(np.log([p[0] for p in pts]), np.log([p[1] for p in pts]), 1)[0]
                fits.append([g, m, key, f"{b:.2f}", ", ".join(f"{p[0]:.2g}" for p in pts)])
    head = ["N"] + (["seed"] if len(seeds) > 1 else []) + [
            "gradient", "method", "FIRE evals", "FIRE wall s", "FIRE cpu s", "FIRE rebuilds", "it.", "evals",
            "equiv. evals", "global checks", "wall s", "cpu s", "rebuilds", "work FIRE / method",
            "wall FIRE / method", "cpu FIRE / method", "converged", "FIRE peak GB", "peak GB"]
    return "\n".join([markdown_table(head, rows), "", "Growth with N (least-squares exponent b of cost ~ N^b, to the "
                      "smaller threshold):", "", markdown_table(["gradient", "method", "cost", "b", "sizes"], fits)])


BENCHMARK = "bench_relax"


def methods_for(gradient: str, methods: list[str]) -> list[str]:
    """The methods of --methods that apply to a gradient (the prelude is r1's)."""
    return [m for m in methods if m != "prelude" or gradient == "r1"]


def merged(paths: list[str]) -> list[dict]:
    """The results of several --json files, one per (dim, N, gradient, method): a later file's case wins."""
    out: dict[tuple, dict] = {}
    for path in paths:
        with open(path) as fh:
            for r in json.load(fh)["results"]:
                out[(r.get("dim", 2), r["n"], r["gradient"], r["method"], r.get("seed", 0))] = r
    return list(out.values())


def isolated(n: int, gradient: str, method: str, budget: float, args, seed: int = 0) -> dict:
    """One case in a fresh process (so that its peak resident memory is its own): this script with --case."""
    cmd = [sys.executable, os.path.abspath(__file__), "--case", f"{n}:{gradient}:{method}:{budget}:{seed}",
           "--dim", str(args.dim), "--arch", args.arch, "--progress", str(args.progress)]
    # with --progress the case's lines go straight to this stderr (its error text is then there too)
    done = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=None if args.progress > 0 else subprocess.PIPE,
                          text=True, check=False)
    lines = [ln for ln in done.stdout.splitlines() if ln.startswith("CASE ")]
    if done.returncode != 0 or not lines:
        raise RuntimeError(f"case {n}:{gradient}:{method} failed (exit {done.returncode}): "
                           f"{(done.stderr or '(its stderr is above)')[-2000:]}")
    return json.loads(lines[-1][5:])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", nargs="+", type=float, default=[1e3, 1e4, 1e5])
    ap.add_argument("--gradients", nargs="+", default=["class", "r0", "r1"])
    ap.add_argument("--methods", nargs="+", default=["descent", "fire"],
                    help="descent fire newton active prelude (r1: class first, then active) lattice (the lattice "
                         "start, then active) lattice_fire (the lattice start, then FIRE) lattice_whole (lattice "
                         "without the band at the walls)")
    ap.add_argument("--skip-evals", action="store_true", help="no per-evaluation cost table")
    ap.add_argument("--budget", type=float, default=900.0, help="seconds a descent run may take before its cap")
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--json", default=None, help="write the results here (after every case; a new file, or one an "
                                                 "earlier run of bench_relax wrote)")
    ap.add_argument("--evals-only", action="store_true", help="only the per-evaluation cost table")
    ap.add_argument("--from-json", nargs="+", default=None,
                    help="only print the tables of results files written by --json (several: merged, a later file's "
                         "case replacing an earlier one's)")
    ap.add_argument("--dim", type=int, choices=(2, 3), default=2, help="Halton clouds in the unit square or cube")
    ap.add_argument("--isolate", action="store_true",
                    help="each (N, gradient, method) in a process of its own: its peak memory is that case's")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0],
                    help="scrambling seeds of the Halton clouds: each case on each (a seed column when several)")
    ap.add_argument("--rounds", type=int, default=1,
                    help="run each gradient's methods in turn this many times, the order reversed every round; the "
                         "tables give the best wall and CPU time [median] and the ratios of the bests")
    ap.add_argument("--progress", type=float, default=0.0, metavar="SECONDS",
                    help="a line on stderr every SECONDS of a run (iteration, max, times): a run stopped by a timeout "
                         "still tells how far it came")
    ap.add_argument("--case", default=None, help=argparse.SUPPRESS)   # N:gradient:method:budget:seed, one case
    args = ap.parse_args(argv)
    if args.rounds < 1:
        ap.error(f"--rounds must be at least 1 (got {args.rounds})")
    json_path = None if args.case else output_file(ap, "--json", args.json, BENCHMARK)
    if args.from_json:
        results = merged(args.from_json)
        for r in results:   # redo the extrapolation with the current rules
            r["crossings"] = {k: c for k, c in r["crossings"].items() if c["measured"]}
        for dim in sorted({r.get("dim", 2) for r in results}):
            rs = [r for r in results if r.get("dim", 2) == dim]
            print(f"\n{dim}D:\n")
            print(table(rs, extrapolate(rs)))
            if any(r["method"] in SET_METHODS for r in rs):
                print("\n" + active_table(rs))
        return
    if args.case:
        from taichi_sph import runtime

        n, g, m, budget, seed = args.case.split(":")
        runtime.init(arch=args.arch, precision="f64")
        run_one(WARM_UP[args.dim], g, m, 60.0, 2000, args.dim)      # compile first
        print("CASE " + json.dumps(run_one(int(n), g, m, float(budget), 10**7, args.dim, int(seed), args.progress)))
        return

    from taichi_sph import runtime

    rt = runtime.init(arch=args.arch, precision="f64")
    print(f"arch {rt.arch}, f64, {args.dim}D; {machine_line(machine())}")
    for g in ([] if args.isolate else args.gradients):      # compile every kernel before timing
        for m in methods_for(g, args.methods):
            run_one(WARM_UP[args.dim], g, m, 60.0, 2000, args.dim)
    print("wall times under the load average shown; cpu = process CPU time (both threads), less sensitive to it")

    print("\nCost of one grad*1 evaluation, best of several calls, ms of wall time (process CPU time, both threads),")
    print("ours vs NumPy/cKDTree (class; the tree is rebuilt each call, as positions change):\n")
    print(markdown_header(["N", "ours class", "ours r1", "skin-list build", "NumPy class (tree + sums)",
                           "NumPy / ours (class, wall)", "agreement"]))
    evals = {}
    for n in ([] if args.skip_evals or args.dim != 2 else args.sizes):
        n = int(n)
        e = time_evaluations(n, reps=max(5, int(2e5 / n)))
        evals[n] = e

        def ms(key):
            return f"{1e3 * e[key]:.3g} ({1e3 * e[key + '_cpu']:.3g})"

        print(markdown_row([f"{n:.0e}", ms("eval_class"), ms("eval_r1"), ms("build"), ms("numpy_class"),
                            f"{e['numpy_class'] / e['eval_class']:.1f}", f"{e['max_diff_vs_numpy']:.1e}"]), flush=True)
    if args.evals_only:
        return

    results = []

    def save(fits=None):
        if json_path:
            write_results(json_path, BENCHMARK, {"evaluations": {str(k): v for k, v in evals.items()},
                                                 "results": results + [best_run(r) for r in runs.values() if r],
                                                 "fits": fits, "complete": fits is not None})

    runs: dict[str, list[dict]] = {}
    for n, seed in ((int(n), seed) for n in args.sizes for seed in args.seeds):
        for g in args.gradients:
            methods = methods_for(g, args.methods)
            runs = {m: [] for m in methods}
            for k in range(args.rounds):
                for m in (methods if k % 2 == 0 else methods[::-1]):
                    budget = args.budget if m == "descent" else 20 * args.budget   # FIRE is never capped in practice
                    t0 = time.perf_counter()
                    r = (isolated(n, g, m, budget, args, seed) if args.isolate
                         else run_one(n, g, m, budget, 10**7, args.dim, seed, args.progress))
                    runs[m].append(r)
                    print(f"N={n:.0e} {args.dim}D seed {seed} {g} {m}"
                          + (f" round {k + 1}" if args.rounds > 1 else "")
                          + f": {r['iterations']} it, {r['evaluations']} evals, {r['equivalent']:.0f} equiv., "
                          f"{r['wall']:.1f} s, peak {r['peak_rss_gb']:.2f} GB, {r['message']} "
                          f"({time.perf_counter() - t0:.0f} s, load {os.getloadavg()[0]:.1f})", flush=True)
                    save()
            results += [best_run(runs[m]) for m in methods]
            runs = {}
    fits = extrapolate(results)
    if set(SET_METHODS) & set(args.methods):
        print("\nFIRE vs FIRE on an active set (relax.method: active; prelude: r1 after class, both on the active set), "
              "to max-norm 0.3 ('equiv. evals': the work of the evaluations in full evaluations, sum of nodes evaluated "
              "/ N; the prelude's class evaluations counted as evaluations):\n")
        print(active_table(results))
    if {"descent", "fire"} & set(args.methods):
        print("\n" + table(results, fits))
    save(fits)


if __name__ == "__main__":
    main()
