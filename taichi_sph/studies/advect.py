"""The gamma-h study of the ALE advection (paper figures 18-20): tables, exponent fits, log-log plots.

Named ``study: gamma_sweep`` in a scene (taichi_sph.studies.registry): a sweep over ``advect.gamma`` and ``cloud.n`` whose runs report
``advect.stokes_time_average`` (and, with ``stokes_gradients: [r1]``, the R1 defect of figure 19).
No Taichi here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from taichi_sph.studies.fits import fit_power_law
from taichi_sph.studies.runs import finished


def _rows(runs: list[dict]) -> list[dict]:
    rows = []
    for r, a in finished(runs, "advect"):
        by = a.get("stokes_time_average_by_gradient") or {}
        rows.append({"gamma": float(a["gamma"]), "n": int(r["cloud"]["n_interior"]), "h": float(r["cloud"]["h"]),
                     "s": float(a["stokes_time_average"]), "s_r1": by.get("r1"),
                     "speed": float(a["ale_speed_time_average"]), "integrator": a["integrator"],
                     "steps": a["steps"], "evaluations": a["gradient_evaluations"], "wall": a.get("wall"),
                     "folder": r.get("folder")})
    return rows


def _fit(rows, key):
    """log y = a log gamma + b log h + c over the rows with gamma > 0 (the paper's fit)."""
    use = [r for r in rows if r["gamma"] > 0 and r.get(key) and r[key] > 0]
    if not any(r.get(key) is not None for r in rows):   # not sampled (stokes_r1 without stokes_gradients: [r1])
        return None
    if len(use) < 4:
        return {"not_made": f"{len(use)} runs with gamma > 0 and a positive value; expected at least 4"}
    for var, what in (("gamma", "advect.gamma"), ("h", "h (cloud.n, kernel.h)")):
        if len({r[var] for r in use}) < 2:
            return {"not_made": f"{what} does not vary over the runs with gamma > 0"}
    xs = np.array([[r["gamma"] for r in use], [r["h"] for r in use]])
    try:
        (a, b), c = fit_power_law(xs, np.array([r[key] for r in use]))
    except ValueError as exc:   # gamma and h collinear in log (gamma ~ h^2 along the sweep): not determined
        return {"not_made": str(exc)}
    pred = c + a * np.log(xs[0]) + b * np.log(xs[1])
    resid = np.log([r[key] for r in use]) - pred
    return {"a_gamma": a, "b_h": b, "log_c": c, "points": len(use), "rms_log_residual": float(np.sqrt(np.mean(resid**2)))}


def _family_fits(rows, key, group, var):
    """Exponent of y against ``var`` within each value of ``group`` (e.g. s ~ h^b at fixed gamma)."""
    out = {}
    for g in sorted({r[group] for r in rows}):
        sub = [r for r in rows if r[group] == g and r.get(key) and r[key] > 0 and r[var] > 0]
        if len(sub) >= 2 and len({r[var] for r in sub}) >= 2:
            (e,), c = fit_power_law(np.array([[r[var] for r in sub]]), np.array([r[key] for r in sub]))
            out[g] = (e, c)
    return out


def gamma_sweep(scene, runs: list[dict], folder: Path) -> dict:
    """Figures 18-20: averaged mean Stokes default against h (per gamma) and against gamma (per N), fits."""
    from taichi_sph.viz.render import plot_loglog_families

    rows = _rows(runs)
    out: dict = {"table": rows, "fits": {}}
    if not rows:
        out["markdown"] = "## gamma sweep\n\nno finished run\n"
        return out
    for key, name in (("s", "stokes"), ("speed", "ale_speed"), ("s_r1", "stokes_r1")):
        fit = _fit(rows, key)
        if fit and "not_made" in fit:
            out["fits"].setdefault("not_made", {})[name] = fit["not_made"]
        elif fit:
            out["fits"][name] = fit
    by_gamma_h = _family_fits(rows, "s", "gamma", "h")
    by_n_gamma = _family_fits([r for r in rows if r["gamma"] > 0], "s", "n", "gamma")
    out["fits"]["stokes_vs_h_by_gamma"] = {str(g): e for g, (e, _) in by_gamma_h.items()}
    out["fits"]["stokes_vs_gamma_by_n"] = {str(n): e for n, (e, _) in by_n_gamma.items()}
    plots = folder / "plots"
    g = scene.advect.gradient if scene.advect is not None else "class"   # the ALE gradient: one for the whole sweep
    sym = f"|grad^{g.upper()}* 1|"
    out["not_drawn"] = []
    if scene.outputs.plots:
        fam = {f"gamma = {g:g}": ([r["h"] for r in rows if r["gamma"] == g], [r["s"] for r in rows if r["gamma"] == g])
               for g in sorted({r["gamma"] for r in rows}, reverse=True)}
        _drawn(out, plot_loglog_families(fam, plots / "fig18_stokes_vs_h.png", "h", f"time-averaged mean {sym}",
                             "figure 18: averaged Stokes default against h",
                             fits={f"gamma = {g:g}": v for g, v in by_gamma_h.items()}), "fig18_stokes_vs_h.png")
        if any(r["s_r1"] for r in rows):
            fam = {f"gamma = {g:g}": ([r["h"] for r in rows if r["gamma"] == g and r["s_r1"]],
                                      [r["s_r1"] for r in rows if r["gamma"] == g and r["s_r1"]])
                   for g in sorted({r["gamma"] for r in rows}, reverse=True)}
            _drawn(out, plot_loglog_families(fam, plots / "fig19_r1_stokes_vs_h.png", "h",
                                             "time-averaged mean |grad^R1* 1|",
                                             f"figure 19: R1 defect while advecting with the {g} ALE term"),
                   "fig19_r1_stokes_vs_h.png")
        fam = {f"N = {n}": ([r["gamma"] for r in rows if r["n"] == n and r["gamma"] > 0],
                            [r["s"] for r in rows if r["n"] == n and r["gamma"] > 0])
               for n in sorted({r["n"] for r in rows})}
        _drawn(out, plot_loglog_families(fam, plots / "fig20_stokes_vs_gamma.png", "gamma",
                                         f"time-averaged mean {sym}", "figure 20: averaged Stokes default against gamma",
                                         fits={f"N = {n}": v for n, v in by_n_gamma.items()}),
               "fig20_stokes_vs_gamma.png (no run with gamma > 0)")
    out["markdown"] = _markdown(rows, out["fits"], g, out["not_drawn"])
    return out


def _drawn(out: dict, path, name: str) -> None:
    if path is None:
        out["not_drawn"].append(name)


def _markdown(rows, fits, gradient: str = "class", not_drawn=()) -> str:
    gammas = sorted({r["gamma"] for r in rows}, reverse=True)
    ns = sorted({r["n"] for r in rows})
    cell = {(r["gamma"], r["n"]): r for r in rows}
    lines = ["## gamma sweep (figures 18-20)", "", f"time-averaged mean Stokes default ({gradient}):", "",
             "| gamma \\ N | " + " | ".join(str(n) for n in ns) + " |", "|---" * (len(ns) + 1) + "|"]
    for g in gammas:
        lines.append(f"| {g:g} | " + " | ".join(f"{cell[(g, n)]['s']:.3g}" if (g, n) in cell else "-" for n in ns)
                     + " |")
    lines.append("")
    for name, paper in (("stokes", "gamma^-0.65 h^0.35"), ("ale_speed", "gamma^0.35 h^0.35"), ("stokes_r1", "-")):
        f = fits.get(name)
        if f:
            lines.append(f"- {name}: gamma^{f['a_gamma']:.3f} h^{f['b_h']:.3f} ({f['points']} runs, rms log residual "
                         f"{f['rms_log_residual']:.3f}); paper: {paper}")
        elif name in fits.get("not_made", {}):
            lines.append(f"- {name}: not fitted: {fits['not_made'][name]}")
    if not_drawn:
        lines.append(f"- not drawn (no point a log axis can show): {', '.join(not_drawn)}")
    return "\n".join(lines) + "\n"
