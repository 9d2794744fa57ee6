"""Weak R1 diffusion (eq. 16): assembly and solve time and peak memory, ours vs a plain NumPy/SciPy/pyamg pipeline.

    python benchmarks/bench_diffusion.py                       # N = 1e4, 1e5, 1e6 (2D, jittered lattice clouds)
    python benchmarks/bench_diffusion.py --sizes 1e4,1e5 --markdown out.md
    python benchmarks/bench_diffusion.py --sizes 4e4 --layout cartesian --preconditioners amg,amg_parity
    python benchmarks/bench_diffusion.py --sizes 1e6 --preconditioners amg:pyamg,amg --direct-limit 0 --skip-baseline

A preconditioner ``name:backend`` picks the solvers' backend (``amg:pyamg``: pyamg's hierarchy and smoother with
SciPy products; plain ``amg``: ``auto``, the Taichi fine level on the CPU).

Each row gives the phases: cloud (binning, B), assembly [A table, pattern of K_II, values and lift],
AMG set-up and CG iterations (with their count).

Every measurement runs in its own process (peak RSS is that process's high-water mark, Taichi's runtime
included). Both pipelines solve the same problem on the same cloud (jittered n = m^2 lattice, two fixed
layers, Wendland C2, h = 1.2 dx, u* = sin(πx) sin(πy)) to a relative residual of 1e-8 and report the
relative L2 error (equal to a few digits: the same K up to round-off).

ours      Cloud + Taichi cell list, B (eq. 9), A table and K_II with the Dirichlet lift assembled in Taichi
          (taichi_sph.diffusion.laplacians.weak_system), then taichi_sph.diffusion.solvers: AMG-CG (smoothed aggregation, local
          prolongator weights; the fine level in Taichi) or SuperLU (SPD mode) up to --direct-limit unknowns.
baseline  cKDTree pairs and B (eq. 9) from taichi_sph.reference -> NumPy A (COO -> CSR) -> K = sum_a A_a^T V^-1 A_a
          (SciPy) -> K[I][:, I], lift K[I][:, B] g -> pyamg smoothed_aggregation_solver (defaults) -> pyamg CG.

Wall times on a shared machine move with the load of other processes; the CPU columns (process time of all
threads) are the steadier ones, and the table prints the load average next to each row. Timing, cases in
their own process, machine line and tables: benchmarks/harness.py.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from harness import (clock as _clock, emit_result, machine, machine_line, markdown_table, output_file, peak_rss_mib,
                     run_case, write_results)
from harness import since as _since

TOL = 1e-8


def _cloud(n: int, layout: str = "jittered"):
    from taichi_sph.core.layouts import make_cloud

    return make_cloud(layout, 2, n, [[0.0, 0.0], [1.0, 1.0]], layers=2, seed=0)


def _problem(x):
    from taichi_sph.diffusion.solutions import solution

    sol = solution("trig", 2)
    return sol, sol.u(x), sol.source(x)


def run_ours(n: int, solver: str, layout: str = "jittered", preconditioner: str = "amg") -> dict:
    from taichi_sph import runtime

    runtime.init("cpu", "f64")
    from taichi_sph.core.cloud import Cloud
    from taichi_sph.diffusion.laplacians import weak_system
    from taichi_sph.operators import Operators
    from taichi_sph.diffusion.solutions import errors
    from taichi_sph.diffusion.solvers import solve

    t = _clock()                      # compile every kernel on a small cloud (Taichi's cache makes this short)
    warm = Cloud(_cloud(400))
    warm.rebuild()
    wops = Operators(warm)
    weak_system(wops, "r1", np.zeros(warm.n), np.zeros(warm.n))
    warmup = _since(t)

    out = {"pipeline": "ours", "n": n, "solver": solver, "warmup": warmup[0], "layout": layout,
           "preconditioner": preconditioner}
    t = _clock()
    arrays = _cloud(n, layout)
    cloud = Cloud(arrays)
    cloud.rebuild()
    ops = Operators(cloud)
    ops.b_matrices()
    out["cloud"], out["cloud_cpu"] = _since(t)
    sol, u_exact, s = _problem(arrays.x)
    t = _clock()
    system = weak_system(ops, "r1", s, u_exact)
    out["assemble"], out["assemble_cpu"] = _since(t)
    out["parts"] = system.times
    t = _clock()
    name, _, backend = preconditioner.partition(":")
    u, info = solve(system.matrix, system.rhs, solver, tol=TOL, symmetric=True, preconditioner=name,
                    coordinates=(arrays.x[system.interior], arrays.dx), backend=backend or "auto")
    out["backend"] = info.get("backend")
    out["solve"], out["solve_cpu"] = _since(t)
    out["setup"], out["iterate"] = info["setup_time"], info["solve_time"]
    out.update(iterations=info["iterations"], residual=info["residual"], converged=info["converged"],
               nnz_per_row=system.matrix.nnz / system.matrix.shape[0], n_unknowns=system.matrix.shape[0])
    out["error_l2"] = errors(system.expand(u, u_exact), u_exact, arrays.volume, ~arrays.fixed)["l2"]
    return out


def run_baseline(n: int, layout: str = "jittered") -> dict:
    """The plain pipeline (no Taichi): reference pairs and B, NumPy coefficients, SciPy products, pyamg defaults."""
    import pyamg
    import scipy.sparse as sp

    from taichi_sph import reference
    from taichi_sph.diffusion.solutions import errors

    out = {"pipeline": "baseline", "n": n, "solver": "cg", "layout": layout}
    t = _clock()
    arrays = _cloud(n, layout)
    x, vol, fixed = arrays.x, arrays.volume, arrays.fixed
    nn, d = x.shape
    pairs = reference.Pairs(x, vol, "wendland_c2", 1.2 * arrays.dx)   # each unordered pair once, with gradW(r)
    out["cloud"], out["cloud_cpu"] = _since(t)

    t = _clock()
    bmat = reference.b_matrices(pairs)
    i, j, gw = pairs.i, pairs.j, pairs.grad_w.T                      # gw: (P, d), r = x_j - x_i
    vv = (pairs.vi * pairs.vj)[:, None]
    # A_ij = -V_i V_j B_i gradW(r) (eq. 8) in row i; row j has -V_j V_i B_j gradW(-r) = +V_i V_j B_j gradW(r)
    coef = np.concatenate([-vv * np.einsum("kab,kb->ka", bmat[i], gw), vv * np.einsum("kab,kb->ka", bmat[j], gw)])
    rows, cols = np.concatenate([i, j]), np.concatenate([j, i])
    del pairs, gw, vv, bmat
    a_mats = []
    for a in range(d):
        off = sp.csr_matrix((coef[:, a], (rows, cols)), shape=(nn, nn))
        a_mats.append(off - sp.diags(np.asarray(off.sum(axis=1)).ravel()))
    del coef, rows, cols, i, j
    out["coefficients"], out["coefficients_cpu"] = _since(t)

    t = _clock()
    inv_v = sp.diags(1.0 / vol)
    k = a_mats[0].T @ inv_v @ a_mats[0]
    for a in range(1, d):
        k = k + a_mats[a].T @ inv_v @ a_mats[a]
    k = k.tocsr()
    del a_mats
    sol_u = np.prod(np.sin(np.pi * x), axis=1)
    s = d * np.pi**2 * sol_u
    interior, boundary = np.flatnonzero(~fixed), np.flatnonzero(fixed)
    k_rows = k[interior]
    del k
    rhs = vol[interior] * s[interior] - k_rows[:, boundary] @ sol_u[boundary]
    k_ii = k_rows[:, interior].tocsr()
    del k_rows
    out["matrix"], out["matrix_cpu"] = _since(t)
    out["assemble"] = out["coefficients"] + out["matrix"]
    out["assemble_cpu"] = out["coefficients_cpu"] + out["matrix_cpu"]

    t = _clock()
    ml = pyamg.smoothed_aggregation_solver(k_ii, symmetry="hermitian")
    out["setup"] = _since(t)[0]
    res = []
    t2 = _clock()
    u_i = ml.solve(rhs, tol=TOL, accel="cg", residuals=res, maxiter=2000)
    out["iterate"] = _since(t2)[0]
    out["solve"], out["solve_cpu"] = _since(t)
    out["iterations"] = len(res) - 1
    out["residual"] = float(np.linalg.norm(rhs - k_ii @ u_i) / np.linalg.norm(rhs))
    out["converged"] = out["residual"] <= 100 * TOL
    out["nnz_per_row"] = k_ii.nnz / k_ii.shape[0]
    out["n_unknowns"] = k_ii.shape[0]
    u = sol_u.copy()
    u[interior] = u_i
    out["error_l2"] = errors(u, sol_u, vol, ~fixed)["l2"]
    return out


def child(argv) -> None:
    kind, n, layout = argv[0], int(float(argv[1])), argv[3]
    out = run_ours(n, argv[2], layout, argv[4]) if kind == "ours" else run_baseline(n, layout)
    out["total"] = out["cloud"] + out["assemble"] + out["solve"]      # the pipeline's work, imports excluded
    out["total_cpu"] = out["cloud_cpu"] + out["assemble_cpu"] + out["solve_cpu"]
    out["peak_rss_gb"] = peak_rss_mib() / 1024.0
    out["load"] = os.getloadavg()[0]
    emit_result(out)


def measure(kind: str, n: int, solver: str = "cg", layout: str = "jittered", preconditioner: str = "amg",
            timeout: float = 3600) -> dict:
    """One pipeline at one size in its own process (its peak RSS is its own)."""
    res = run_case(__file__, ["--child", kind, str(n), solver, layout, preconditioner], timeout=timeout)
    if "failed" in res:
        return {"pipeline": kind, "n": n, "solver": solver, "failed": res["failed"]}
    return res


def _f(v, spec):
    return "-" if v is None else format(v, spec)


def table(results: list[dict]) -> str:
    header = ["N", "pipeline", "solver", "cloud (s)", "assemble (s) [A table / pattern / values]", "AMG setup / LU (s)", "iterate (s)", "iterations",
              "total wall (s)", "total CPU (s)", "peak RSS (GB)", "rel. residual", "L2 error", "nnz/row", "load"]
    rows = []
    for r in results:
        if "failed" in r:
            rows.append([r["n"], r["pipeline"], r["solver"], f"failed: {r['failed']}"])
            continue
        parts = r.get("parts")
        assemble = f"{r['assemble']:.2f}" + ("" if not parts else " [" + " / ".join(
            f"{parts[k]:.2f}" for k in ("coefficients", "pattern", "values")) + "]")
        solver = r["solver"] + (f" ({r['preconditioner']})" if r["pipeline"] == "ours" and r["solver"] == "cg" else "")
        rows.append([r["n"], r["pipeline"], solver, f"{r['cloud']:.2f}", assemble,
                     f"{r['setup']:.2f}", f"{r['iterate']:.2f}", r["iterations"], f"{r['total']:.1f}",
                     f"{r['total_cpu']:.1f}", f"{r['peak_rss_gb']:.2f}", f"{r['residual']:.1e}", f"{r['error_l2']:.3e}",
                     f"{r['nnz_per_row']:.1f}", f"{r['load']:.1f}"])
    return markdown_table(header, rows)


def ratios(results: list[dict]) -> str:
    rows = []
    for n in sorted({r["n"] for r in results}):
        ours = next((r for r in results if r["n"] == n and r["pipeline"] == "ours" and r["solver"] == "cg"
                     and "failed" not in r), None)
        base = next((r for r in results if r["n"] == n and r["pipeline"] == "baseline" and "failed" not in r), None)
        if ours and base:
            rows.append([n] + [f"{base[k] / ours[k]:.1f}" for k in ("assemble", "assemble_cpu", "solve", "total",
                                                                     "total_cpu", "peak_rss_gb")])
    return markdown_table(["N", "baseline / ours (cg): assemble wall", "assemble CPU", "solve wall", "total wall",
                           "total CPU", "peak RSS"], rows)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--child":
        child(argv[1:])
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1e4,1e5,1e6", help="interior nodes (rounded to a square lattice m^2)")
    ap.add_argument("--direct-limit", type=float, default=1e5, help="also run the direct solver up to this N")
    ap.add_argument("--skip-baseline", action="store_true")
    ap.add_argument("--layout", default="jittered", choices=["jittered", "cartesian", "halton"],
                    help="the cloud (halton: N is used as given)")
    ap.add_argument("--preconditioners", default="amg", help="comma-separated, each a row of ours (cg)")
    ap.add_argument("--markdown", help="also write the tables to this file")
    args = ap.parse_args(argv)
    md_path = output_file(ap, "--markdown", args.markdown, "bench_diffusion")
    before = machine()
    results = []
    for size in args.sizes.split(","):
        m = int(round(np.sqrt(float(size))))
        n = m * m if args.layout != "halton" else int(float(size))   # a full lattice: every site used once
        runs = [("ours", "cg", p) for p in args.preconditioners.split(",")]
        runs += [("ours", "direct", "amg")] if n <= args.direct_limit else []
        runs += [] if args.skip_baseline else [("baseline", "cg", "-")]
        for kind, solver, preconditioner in runs:
            r = measure(kind, n, solver, args.layout, preconditioner)
            results.append(r)
            print(json.dumps(r), flush=True)
    text = f"## weak R1 diffusion, 2D {args.layout} cloud, relative residual 1e-8\n\n" + machine_line(before, machine()) + \
        "\n\n" + table(results) + "\n\n" + ratios(results) + "\n"
    print(text)
    if md_path:
        write_results(md_path, "bench_diffusion", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
