"""Work-precision of the advection integrators (docs/conventions.md §5 "error against run time").

1. Stiff case: gamma = 0.3, a 10^4-node Cartesian cloud, horizon T (default 0.1: with gamma = 0.3 two
   runs whose positions differ by 1e-9 dx drift apart at rates ~10-60 per unit time (measured on 2500
   nodes), so only very short horizons compare positions; longer ones compare time-averaged levels). Each integrator and setting
   is run from the same cloud; its position error at T is the largest distance of a moving node to
   a reference run with a much smaller RK4 step (the reference's own error is estimated against a
   run with twice its step). Reported with wall time and right-hand-side evaluations.
2. gamma = 0: the return error of a 2500-node cloud after the reversed Taylor-Green flow
   (t = 0 -> 100, reversed at 50) against run time, for the steps tried.

    python benchmarks/work_precision_advect.py [--n 10000] [--T 1] [--out outputs/work_precision]

Writes results.json, table.md and plots (work_precision.png, return_error.png) into --out. Timing, machine
line and tables: benchmarks/harness.py.
"""

from __future__ import annotations

import argparse

import numpy as np

from harness import clock, machine, machine_line, markdown_table, output_folder, since, write_results

OUT_FILES = ("work_precision.png", "work_precision_wall.png", "return_error.png", "results.json", "table.md")  # all it writes


def build(n, layout="cartesian"):
    from taichi_sph.core.cloud import Cloud
    from taichi_sph.core.layouts import make_cloud
    from taichi_sph.operators import Operators

    cloud = Cloud(make_cloud(layout, 2, n, [[0, 0], [1, 1]], layers=2))
    cloud.rebuild()
    return cloud, Operators(cloud)


def one_run(cloud, ops, x0, reverse_at=None, **kw):
    """One advection from x0 with the AdvectConfig keys ``kw`` (``reverse_at``: the velocity's)."""
    from taichi_sph.advect.advection import Advection
    from taichi_sph.config import AdvectConfig, VelocityConfig

    cloud.set_positions(x0)
    kw.setdefault("stokes_every", kw.get("t_end", 1.0))
    t = clock()
    adv = Advection(cloud, ops, AdvectConfig(velocity=VelocityConfig(reverse_at=reverse_at), **kw))
    res = adv.run()
    wall = since(t)[0]
    return cloud.positions(), res, wall


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10000)
    ap.add_argument("--gamma", type=float, default=0.3)
    ap.add_argument("--T", type=float, default=0.1, help="horizon; gamma = 0.3 separates nearby runs at rates ~10-60 per unit time")
    ap.add_argument("--ref-dt", type=float, default=5e-5)
    ap.add_argument("--n0", type=int, default=2500, help="cloud of the gamma = 0 return-error study")
    ap.add_argument("--t0", type=float, default=100.0, help="horizon of the gamma = 0 study (reversed at half)")
    ap.add_argument("--levels", action="store_true",
                    help="also: time-averaged Stokes level of a longer stiff run (--n-levels nodes, t in [0, --T-levels])")
    ap.add_argument("--n-levels", type=int, default=2500)
    ap.add_argument("--T-levels", type=float, default=5.0)
    ap.add_argument("--skip-stiff", action="store_true")
    ap.add_argument("--skip-return", action="store_true")
    ap.add_argument("--out", default="outputs/work_precision")
    ap.add_argument("--arch", default="cpu")
    args = ap.parse_args(argv)
    out = output_folder(ap, "--out", args.out, OUT_FILES)
    out.mkdir(parents=True, exist_ok=True)

    from taichi_sph import runtime

    before = machine()
    runtime.init(arch=args.arch, precision="f64")
    from taichi_sph.viz.render import plot_lines

    results = {"stiff": [], "return": [], "levels": [], "settings": vars(args)}
    lines = []
    if not args.skip_stiff:
        cloud, ops = build(args.n)
        x0 = cloud.positions()
        mov = cloud.moving
        common = dict(gamma=args.gamma, t_end=args.T, reverse_at=None)
        x_ref, r_ref, w_ref = one_run(cloud, ops, x0, integrator="rk4", dt=args.ref_dt, **common)
        x_ref2, _, w_ref2 = one_run(cloud, ops, x0, integrator="rk4", dt=2 * args.ref_dt, **common)
        ref_err = float(np.linalg.norm(x_ref2 - x_ref, axis=1)[mov].max()) / 15.0   # Richardson: (2^4 - 1)
        print(f"reference rk4 dt {args.ref_dt:g}: {w_ref:.1f} s, estimated own error {ref_err:.2e} "
              f"({ref_err / cloud.dx:.2e} dx)", flush=True)
        results["reference"] = {"dt": args.ref_dt, "wall": w_ref, "error_estimate": ref_err, "dx": cloud.dx,
                                "h": cloud.h, "rho": r_ref.rho_initial, "rho_max": r_ref.rho_max,
                                "n_total": cloud.n}
        from taichi_sph.advect.tableaux import BETA

        bound = BETA["rk4"] / r_ref.rho_max
        configs = [("rk4", {"dt": f * bound}, f"dt = {f:g} x 2.785/rho_max") for f in (0.9, 0.6, 0.4)]
        configs += [("rk4", {}, "dt auto")]
        configs += [("dopri5", {"tol": tol}, f"tol {tol:g} dx") for tol in (1e-3, 1e-5, 1e-7)]
        configs += [("rkc", {"tol": tol}, f"tol {tol:g} dx") for tol in (1e-2, 1e-3, 1e-4, 1e-5)]
        configs += [("rkc", {"dt": dt}, f"dt = {dt:g} fixed") for dt in (0.004, 0.002, 0.001)]
        for integ, kw, label in configs:
            try:
                x, res, wall = one_run(cloud, ops, x0, integrator=integ, stability_check=False, **kw, **common)
            except Exception as exc:  # noqa: BLE001 - a blow-up is a result of the study, recorded as such
                print(f"{integ:7s} {label:28s} failed: {exc}", flush=True)
                results["stiff"].append({"integrator": integ, "setting": label, "error": None,
                                         "failure": str(exc)[:300]})
                continue
            err = float(np.linalg.norm(x - x_ref, axis=1)[mov].max())
            row = {"integrator": integ, "setting": label, "steps": res.steps, "rejected": res.rejected,
                   "evaluations": res.evaluations + res.spectral_evaluations, "wall": wall, "error": err,
                   "error_dx": err / cloud.dx, "stokes_mean_T": res.series["class"][-1][1],
                   "rkc_stages_max": res.stages_max}
            results["stiff"].append(row)
            print(f"{integ:7s} {label:28s} steps {res.steps:6d} (+{res.rejected} rej) evals {row['evaluations']:7d} "
                  f"wall {wall:8.1f} s  error {err:.2e} ({err / cloud.dx:.2e} dx)", flush=True)
        lines += [f"### Stiff case: gamma = {args.gamma}, {cloud.n} nodes ({int(mov.sum())} moving), t in [0, {args.T}]",
                  "", f"rho at t = 0: {r_ref.rho_initial:.4g} ({r_ref.rho_initial * cloud.h**2 / args.gamma:.2f} gamma/h^2), "
                  f"max along the reference run {r_ref.rho_max:.4g}; RK4 bound 2.785/rho_max = {bound:.3g}; "
                  f"reference RK4 dt = {args.ref_dt:g} ({w_ref:.0f} s), own error ~{ref_err / cloud.dx:.1e} dx", ""]
        rows = [[r["integrator"], r["setting"], "-", "-", "-", f"failed: {r['failure'][:80]}"] if r.get("error") is None
                else [r["integrator"], r["setting"], f"{r['steps']} ({r['rejected']})", r["evaluations"],
                      f"{r['wall']:.1f}", f"{r['error_dx']:.2e}"] for r in results["stiff"]]
        lines += [markdown_table(["integrator", "setting", "steps (rejected)", "RHS evaluations", "wall (s)",
                                  "position error (dx)"], rows, align=["---", "---", "---:", "---:", "---:", "---:"])]
        lines.append("")
        for key, name, xlabel in (("evaluations", "work_precision.png", "right-hand-side evaluations (rebuild + grad*1)"),
                                  ("wall", "work_precision_wall.png", "wall time (s)")):
            series = {}
            for integ in ("rk4", "dopri5", "rkc"):
                pts = sorted((r[key], r["error_dx"]) for r in results["stiff"]
                             if r["integrator"] == integ and r.get("error"))
                if pts:
                    series[integ] = (np.array([p[0] for p in pts]), np.array([p[1] for p in pts]))
            if series:
                plot_lines(series, out / name, xlabel, "max position error at T (dx)",
                           f"work-precision, gamma = {args.gamma}, {cloud.n} nodes, T = {args.T}", logx=True,
                           logy=True, markers=True)
    if not args.skip_return:
        cloud, ops = build(args.n0)
        x0 = cloud.positions()
        configs = [("rk4", {"dt": dt}, f"dt = {dt:g}") for dt in (0.05, 0.02, 0.01, 0.005)]
        configs += [("dopri5", {"tol": tol}, f"tol {tol:g} dx") for tol in (1e-4, 1e-6, 1e-8)]
        configs += [("rkc", {"tol": tol}, f"tol {tol:g} dx") for tol in (1e-4, 1e-6)]
        for integ, kw, label in configs:
            x, res, wall = one_run(cloud, ops, x0, integrator=integ, t_end=args.t0, reverse_at=0.5 * args.t0, gamma=0.0,
                                   stokes_every=0.5, **kw)
            s = np.array(res.series["class"])
            w = (s[:, 0] >= 0.1 * args.t0) & (s[:, 0] <= 0.9 * args.t0)
            row = {"integrator": integ, "setting": label, "steps": res.steps, "wall": wall,
                   "return_error": res.return_error, "return_error_dx": res.return_error / cloud.dx,
                   "stokes_mean_average": float(s[w, 1].mean()), "stokes_mean_max": float(s[:, 1].max())}
            results["return"].append(row)
            print(f"gamma 0 {integ:7s} {label:14s} steps {res.steps:6d} wall {wall:7.1f} s return error "
                  f"{res.return_error:.2e} ({row['return_error_dx']:.2e} dx)", flush=True)
        lines += [f"### gamma = 0: return error after t = {args.t0:g} (reversed at {args.t0 / 2:g}), {cloud.n} nodes", "",
                  markdown_table(["integrator", "setting", "steps", "wall (s)", "return error", "return error (dx)",
                                  "mean Stokes avg [0.1, 0.9] T"],
                                 [[r["integrator"], r["setting"], r["steps"], f"{r['wall']:.1f}",
                                   f"{r['return_error']:.2e}", f"{r['return_error_dx']:.2e}",
                                   f"{r['stokes_mean_average']:.2f}"] for r in results["return"]],
                                 align=["---", "---"] + ["---:"] * 5)]
        series = {}
        for integ in ("rk4", "dopri5", "rkc"):
            pts = sorted((r["wall"], r["return_error_dx"]) for r in results["return"] if r["integrator"] == integ)
            series[integ] = (np.array([p[0] for p in pts]), np.array([p[1] for p in pts]))
        plot_lines(series, out / "return_error.png", "wall time (s)", "return error (dx)",
                   f"gamma = 0 return error, {cloud.n} nodes", logx=True, logy=True, markers=True)
    if args.levels:
        # chaotic regime: positions are not comparable, the time-averaged level is (what the gamma sweep measures)
        cloud, ops = build(args.n_levels)
        x0 = cloud.positions()
        T = args.T_levels
        common = dict(gamma=args.gamma, t_end=T, reverse_at=None, stokes_every=T / 100)
        from taichi_sph.advect.tableaux import BETA

        probe = one_run(cloud, ops, x0, integrator="rk4", t_end=1e-3, gamma=args.gamma, reverse_at=None,
                        dt=1e-4)[1].rho_initial
        configs = [("rk4", {"dt": f * BETA["rk4"] / (1.5 * probe)}, f"dt = {f:g} x 2.785/(1.5 rho0)") for f in (0.9, 0.3)]
        configs += [("dopri5", {"tol": 1e-3}, "tol 0.001 dx"), ("dopri5", {"tol": 1e-6}, "tol 1e-06 dx")]
        configs += [("rkc", {"tol": tol}, f"tol {tol:g} dx") for tol in (1e-2, 1e-3, 1e-4)]
        configs += [("rkc", {"dt": dt}, f"dt = {dt:g} fixed") for dt in (0.008, 0.004, 0.002)]
        for integ, kw, label in configs:
            x, res, wall = one_run(cloud, ops, x0, integrator=integ, **kw, **common)
            s = np.array(res.series["class"])
            w = s[:, 0] >= 0.1 * T
            row = {"integrator": integ, "setting": label, "steps": res.steps, "rejected": res.rejected,
                   "evaluations": res.evaluations + res.spectral_evaluations, "wall": wall,
                   "level": float(s[w, 1].mean()), "level_max": float(s[w, 2].mean()),
                   "rkc_stages_mean": res.stages_total / max(res.steps + res.rejected, 1)}
            results["levels"].append(row)
            print(f"level {integ:7s} {label:28s} steps {res.steps:6d} evals {row['evaluations']:7d} wall {wall:7.1f} s "
                  f"mean level {row['level']:.4f} (max {row['level_max']:.3f})", flush=True)
        lines += ["", f"### Stiff case, time-averaged level: gamma = {args.gamma}, {cloud.n} nodes, mean over "
                  f"t in [{0.1 * T:g}, {T:g}]", "",
                  markdown_table(["integrator", "setting", "steps", "RHS evaluations", "wall (s)", "mean Stokes level",
                                  "max level"],
                                 [[r["integrator"], r["setting"], r["steps"], r["evaluations"], f"{r['wall']:.1f}",
                                   f"{r['level']:.4f}", f"{r['level_max']:.3f}"] for r in results["levels"]],
                                 align=["---", "---"] + ["---:"] * 5)]
    lines += ["", machine_line(before, machine())]
    write_results(out / "results.json", "work_precision_advect", results)
    write_results(out / "table.md", "work_precision_advect", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
