"""The h-convergence study of the diffusion problem (paper section 2.6, figures 7-9): tables, orders, plots.

Named ``study: diffusion_convergence`` in a scene (taichi_sph.studies.registry): a sweep over ``cloud.n``, ``relax.threshold`` (null: the raw
cloud) and the zipped ``relax.gradient,diffusion.gradient`` (and optionally ``diffusion.laplacian``) whose runs
report ``diffusion.error_l2``. Produces

- a convergence table (one row per run: gradient, Laplacian, threshold, N, dx, the Stokes default reached,
  errors, the times of relax / assemble / solve),
- least-squares orders (slope of log error against log dx) per (Laplacian, gradient, threshold), next to the
  paper's 2.03, 2.08, 2.10 for R1 at thresholds 1, 0.5, 0.3,
- plots/diffusion_error_dx_<laplacian>_<gradient>.png (error against dx, one curve per threshold: figures 7-9)
  and plots/diffusion_work_precision.png (error against run time, every curve),
- diffusion_convergence.csv.

No Taichi here.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from taichi_sph.studies.fits import fit_order
from taichi_sph.studies.runs import finished

CSV_NAME = "diffusion_convergence.csv"   # the study's table, at the top of the sweep folder
PAPER_ORDERS = {("weak", "r1", 1.0): 2.03, ("weak", "r1", 0.5): 2.08, ("weak", "r1", 0.3): 2.10}
FIGURE = {"class": 7, "r0": 8, "r1": 9}          # the paper's figure for each gradient (weak Laplacian)
COLUMNS = ["laplacian", "gradient", "threshold", "n", "dx", "stokes_max", "stokes_mean", "stokes_smooth", "error_l2",
           "error_max", "relax_time", "assemble_time", "solve_time", "total_time", "solver", "iterations", "converged",
           "relax_iterations", "relax_gradient", "relax_norm", "relax_converged", "folder"]


def _threshold(run: dict):
    p = run.get("params", {})
    if "relax.threshold" in p:
        return p["relax.threshold"]
    r = run.get("relax")
    return r.get("threshold") if isinstance(r, dict) else None


def rows_of(runs: list[dict]) -> list[dict]:
    """One table row per finished run that has a diffusion result."""
    rows = []
    for run, d in finished(runs, "diffusion"):
        relax = run.get("relax") if isinstance(run.get("relax"), dict) else {}
        times = d.get("times", {})
        relax_time = float(relax.get("wall_time") or 0.0)          # the original cost, also for a cached cloud
        stokes = d.get("stokes") or {}
        row = {"laplacian": d["laplacian"], "gradient": d["gradient"],
               "relax_gradient": relax.get("gradient"), "threshold": _threshold(run),
               "n": int(run["cloud"]["n_interior"]), "dx": float(run["cloud"]["dx"]),
               "stokes_gradient": d.get("stokes_gradient"), "stokes_max": stokes.get("max"),
               "stokes_mean": stokes.get("mean"), "stokes_smooth": stokes.get("smooth"),
               "error_l2": float(d["error_l2"]), "error_max": float(d["error_max"]),
               "relax_time": relax_time, "assemble_time": float(times.get("assemble", 0.0)),
               "solve_time": float(times.get("solve", 0.0)), "solver": d.get("solver"),
               "iterations": d.get("iterations"), "converged": d.get("converged"),
               "relax_iterations": relax.get("iterations"), "relax_cached": relax.get("cached"),
               "relax_norm": relax.get("norm"), "relax_converged": relax.get("converged"),
               "folder": run.get("folder")}
        row["total_time"] = row["relax_time"] + row["assemble_time"] + row["solve_time"]
        rows.append(row)
    return rows


def _key(row: dict) -> tuple:
    """(Laplacian, gradient, threshold): for Fatehi-Manzari, the gradient is the one the cloud was relaxed with
    (diffusion.gradient is zipped with relax.gradient in the sweep)."""
    return row["laplacian"], row["gradient"], row["threshold"]


def _sort_thresholds(values) -> list:
    """None (raw cloud) first, then decreasing thresholds."""
    return sorted(values, key=lambda t: (t is not None, -(t if t is not None else 0.0)))


def _label(threshold) -> str:
    return "raw cloud" if threshold is None else f"Stokes <= {threshold:g}"


def _not_as_labelled(lap: str, grad: str, threshold, rows: list[dict]) -> str | None:
    """Why a group's clouds are not what its label (and the paper's order beside it) says, or None: relaxations that
    stopped above the threshold, another norm than the paper's max, a relax gradient other than the Laplacian's."""
    if threshold is None:
        return None
    why = []
    short = sum(r.get("relax_converged") is False for r in rows)
    if short:
        why.append(f"{short} of {len(rows)} clouds stopped above the threshold (relax converged: false)")
    norms = sorted({r["relax_norm"] for r in rows if r.get("relax_norm") not in (None, "max")})
    if norms:
        why.append(f"relax.norm {', '.join(norms)} (the paper's thresholds are max-norm)")
    other = sorted({r["relax_gradient"] for r in rows if r.get("relax_gradient") not in (None, grad)})
    if other and lap != "fatehi_manzari":   # Fatehi-Manzari's gradient is the relaxed one (_key)
        why.append(f"relaxed with {', '.join(other)}, not {grad}")
    return "; ".join(why) or None


def orders_of(rows: list[dict]) -> list[dict]:
    """Least-squares order of error_l2 (and error_max) against dx per (Laplacian, gradient, threshold)."""
    groups: dict[tuple, list] = {}
    for r in rows:
        groups.setdefault(_key(r), []).append(r)
    out = []
    for (lap, grad, th), rs in groups.items():
        rs = sorted(rs, key=lambda r: r["dx"])
        dx = [r["dx"] for r in rs]
        if len({round(v, 12) for v in dx}) < 2:
            continue
        note = _not_as_labelled(lap, grad, th, rs)
        entry = {"laplacian": lap, "gradient": grad, "threshold": th, "points": len(rs),
                 "order_l2": fit_order(dx, [r["error_l2"] for r in rs]),
                 "order_max": fit_order(dx, [r["error_max"] for r in rs]),
                 "dx": dx, "error_l2": [r["error_l2"] for r in rs],
                 "paper": None if note else PAPER_ORDERS.get((lap, grad, th)), "note": note}
        out.append(entry)
    order = {g: k for k, g in enumerate(("class", "r0", "r1"))}
    ths = _sort_thresholds({e["threshold"] for e in out})
    out.sort(key=lambda e: (e["laplacian"] != "weak", order.get(e["gradient"], 9), ths.index(e["threshold"])))
    return out


def _fmt(v, spec=".3g"):
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float):
        return format(v, spec) if math.isfinite(v) else str(v)
    return str(v)


def markdown(rows: list[dict], orders: list[dict]) -> str:
    """The study's section of report.md: orders (next to the paper's) and the convergence table."""
    lines = ["## diffusion convergence (figures 7-9)", "",
             "Orders: least-squares slope of log(relative L2 error) against log(dx); the Fatehi-Manzari rows are "
             "on the clouds relaxed with the gradient named.", "",
             "| Laplacian | gradient | threshold | runs | order (L2) | order (max) | paper | not as labelled |",
             "|---|---|---|---|---|---|---|---|"]
    for e in orders:
        lines.append(f"| {e['laplacian']} | {e['gradient']} | {_fmt(e['threshold'])} | {e['points']} | "
                     f"{e['order_l2']:.2f} | {e['order_max']:.2f} | {_fmt(e['paper'], '.2f')} | "
                     f"{e.get('note') or ''} |")
    lines += ["", "| Laplacian | gradient | threshold | N | dx | Stokes max | Stokes mean | Stokes smooth | error L2 | "
              "error max | relax (s) | assemble (s) | solve (s) | solver | it. |", "|---" * 15 + "|"]
    order = {g: k for k, g in enumerate(("class", "r0", "r1"))}
    ths = _sort_thresholds({r["threshold"] for r in rows})
    for r in sorted(rows, key=lambda r: (r["laplacian"] != "weak", order.get(_key(r)[1], 9),
                                         ths.index(r["threshold"]), r["n"])):
        lines.append(f"| {r['laplacian']} | {_key(r)[1]} | {_fmt(r['threshold'])} | {r['n']} | {r['dx']:.4g} | "
                     f"{_fmt(r['stokes_max'])} | {_fmt(r['stokes_mean'])} | {_fmt(r['stokes_smooth'])} | "
                     f"{r['error_l2']:.3e} | "
                     f"{r['error_max']:.3e} | {r['relax_time']:.2f} | {r['assemble_time']:.2f} | "
                     f"{r['solve_time']:.2f} | {r['solver']}{'' if r['converged'] else ' (not converged)'} | "
                     f"{_fmt(r['iterations'])} |")
    return "\n".join(lines) + "\n"


def write_csv(rows: list[dict], path: Path, columns: list[str] = COLUMNS) -> Path:
    path = Path(path)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in columns})
    return path


def plots(rows: list[dict], orders: list[dict], folder: Path, prefix: str = "", title: str = "") -> list[str]:
    """Error against dx per (Laplacian, gradient), one curve per threshold; the work-precision plot (file names
    and titles prefixed by ``prefix`` and ``title``)."""
    from taichi_sph.viz.render import plot_convergence, plot_work_precision

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    files = []
    fit = {(e["laplacian"], e["gradient"], e["threshold"]): e["order_l2"] for e in orders}
    flagged = {(e["laplacian"], e["gradient"], e["threshold"]) for e in orders if e.get("note")}
    pairs = sorted({(_key(r)[0], _key(r)[1]) for r in rows}, key=lambda p: (p[0] != "weak", p[1]))
    for lap, grad in pairs:
        sub = [r for r in rows if _key(r)[:2] == (lap, grad)]
        curves, labels = {}, {}
        for th in _sort_thresholds({r["threshold"] for r in sub}):
            rs = sorted((r for r in sub if r["threshold"] == th), key=lambda r: r["dx"])
            label = _label(th) + (" (not as labelled: report.md)" if (lap, grad, th) in flagged else "")
            curves[label] = ([r["dx"] for r in rs], [r["error_l2"] for r in rs])
            labels[label] = fit.get((lap, grad, th))
        fig = f"figure {FIGURE[grad]}: " if lap == "weak" and grad in FIGURE else ""
        what = f"{lap} Laplacian, {grad} gradient" if lap != "fatehi_manzari" else \
            f"Fatehi-Manzari Laplacian on clouds relaxed with {grad}"
        path = folder / f"{prefix}diffusion_error_dx_{lap}_{grad}.png"
        plot_convergence(curves, path, "dx", "relative L2 error", f"{title}{fig}{what}", orders=labels)
        files.append(path.name)
    series = {}
    for key in sorted({_key(r) for r in rows}, key=lambda k: (k[0] != "weak", k[1], k[2] is not None, -(k[2] or 0))):
        rs = sorted((r for r in rows if _key(r) == key), key=lambda r: r["n"])
        series[key] = ([r["total_time"] for r in rs], [r["error_l2"] for r in rs])
    path = folder / f"{prefix}diffusion_work_precision.png"
    plot_work_precision(series, path, thresholds=_sort_thresholds({k[2] for k in series}))
    files.append(path.name)
    return files


def diffusion_convergence(scene, runs: list[dict], folder: Path) -> dict:
    """Figures 7-9 and the work-precision plot from a sweep's runs (see the module docstring)."""
    return diffusion_study(runs, folder, plots_on=scene.outputs.plots)


def diffusion_study(runs: list[dict], folder: str | Path, plots_on: bool = True) -> dict:
    """The study on gathered runs (each with params, cloud, relax, diffusion metrics): table, orders, plots, CSV."""
    folder = Path(folder)
    rows = rows_of(runs)
    orders = orders_of(rows)
    out = {"table": rows, "orders": [{k: v for k, v in e.items() if k not in ("dx", "error_l2")} for e in orders],
           "fits": [{"what": "order", "by": {"laplacian": e["laplacian"], "gradient": e["gradient"],
                                              "threshold": e["threshold"]},
                     "value": e["order_l2"], "x": e["dx"], "y": e["error_l2"]} for e in orders],
           "files": []}
    if not rows:
        out["markdown"] = "## diffusion convergence\n\nno finished run with a diffusion result\n"
        return out
    folder.mkdir(parents=True, exist_ok=True)
    out["files"].append(write_csv(rows, folder / CSV_NAME).name)
    if plots_on:
        out["files"] += ["plots/" + f for f in plots(rows, orders, folder / "plots")]
    out["markdown"] = markdown(rows, orders)
    return out
