"""Does the relaxation method change the diffusion result? Figures 7-9 per method, and each method against a reference.

Named ``study: relax_methods`` in a scene (taichi_sph.studies.registry): the sweep of ``diffusion_convergence``
(:mod:`taichi_sph.studies.diffusion`) with ``relax.method`` swept as well. For every (Laplacian, gradient,
threshold) and every method other than the reference (``fire``, or the first method of the sweep when fire is
absent) it reports, over the cloud sizes both methods reached,

- the geometric mean over N of error_l2(method) / error_l2(reference) (docs/relax.md, "Methods", **auto**: within
  10 % is the acceptance criterion of the relax stage),
- the fitted orders of both and their difference (within +-0.15),

and remakes figures 7-9 from each method's clouds (plots/<method>_diffusion_error_dx_<laplacian>_<gradient>.png);
the rows of every run are in relax_methods.csv.
No Taichi here.
"""

from __future__ import annotations

import math
from pathlib import Path

from taichi_sph.studies.diffusion import COLUMNS, orders_of, plots, rows_of, write_csv
from taichi_sph.studies.fits import fit_order

CSV_NAME = "relax_methods.csv"   # the rows of every method, at the top of the sweep folder
REFERENCE = "fire"
ERROR_RATIO_TOLERANCE = 0.10     # geometric-mean error ratio within 1 +- this
ORDER_TOLERANCE = 0.15           # fitted orders within +- this
LATTICE_SUFFIX = "_lattice"      # a method's runs from the lattice start (relax.start: lattice), apart from its own


def _by_method(runs: list[dict]) -> dict[str, list[dict]]:
    """Rows of the convergence table per relax method the scene asked for (``auto`` apart from the method it picked,
    which each row keeps as ``method_ran``; a method from the lattice start as ``<method>_lattice``), in the order
    of the sweep's runs; the raw cloud (threshold null) is left out."""
    out: dict[str, list[dict]] = {}
    for run in runs:
        relax = run.get("relax")
        if not isinstance(relax, dict) or relax.get("threshold") is None:
            continue
        asked = str(relax.get("method_requested") or relax.get("method"))
        details = relax.get("details") if isinstance(relax.get("details"), dict) else {}
        if relax.get("start", "lattice" if "start" in details else "given") == "lattice":   # records before "start"
            asked += LATTICE_SUFFIX
        for row in rows_of([run]):
            out.setdefault(asked, []).append(dict(row, method=asked, method_ran=relax.get("method")))
    return out


def compare(rows_by_method: dict[str, list[dict]], reference: str | None = None) -> list[dict]:
    """Each method against the reference per (Laplacian, gradient, threshold): error ratio and orders."""
    methods = sorted(rows_by_method)
    if not methods:
        return []
    ref = reference or (REFERENCE if REFERENCE in rows_by_method else next(iter(rows_by_method)))   # the sweep's first
    index = {m: {(r["laplacian"], r["gradient"], r["threshold"], r["n"]): r for r in rows}
             for m, rows in rows_by_method.items()}
    out = []
    for m in methods:
        if m == ref:
            continue
        groups = sorted({k[:3] for k in index[m]} & {k[:3] for k in index.get(ref, {})}, key=str)
        for lap, grad, th in groups:
            ns = sorted(k[3] for k in index[m] if k[:3] == (lap, grad, th) and k in index[ref])
            if not ns:
                continue
            a = [index[m][(lap, grad, th, n)] for n in ns]
            b = [index[ref][(lap, grad, th, n)] for n in ns]
            ratios = [x["error_l2"] / y["error_l2"] for x, y in zip(a, b)]
            gmean = math.exp(sum(math.log(q) for q in ratios) / len(ratios))
            entry = {"laplacian": lap, "gradient": grad, "threshold": th, "method": m, "reference": ref,
                     "n": ns, "error_ratio": ratios, "error_ratio_gmean": gmean,
                     "relax_time_ratio": [x["relax_time"] / y["relax_time"] if y["relax_time"] > 0 else None
                                          for x, y in zip(a, b)]}
            if len(set(ns)) >= 2:
                entry["order"] = fit_order([r["dx"] for r in a], [r["error_l2"] for r in a])
                entry["order_reference"] = fit_order([r["dx"] for r in b], [r["error_l2"] for r in b])
                entry["order_difference"] = entry["order"] - entry["order_reference"]
            entry["within"] = bool(abs(gmean - 1.0) <= ERROR_RATIO_TOLERANCE
                                   and abs(entry.get("order_difference", 0.0)) <= ORDER_TOLERANCE)
            # a smaller error or a higher order is no loss of quality: 'no worse' bounds the loss alone
            entry["no_worse"] = bool(gmean <= 1.0 + ERROR_RATIO_TOLERANCE
                                     and entry.get("order_difference", 0.0) >= -ORDER_TOLERANCE)
            out.append(entry)
    return out


def markdown(comparison: list[dict], orders: dict[str, list[dict]]) -> str:
    lines = ["## relaxation methods: the diffusion error on each method's clouds", "",
             f"Geometric mean over N of error_l2(method) / error_l2(reference), and the fitted orders (slope of log "
             f"error against log dx); 'within': ratio within 1 +- {ERROR_RATIO_TOLERANCE:g} and orders within "
             f"+-{ORDER_TOLERANCE:g}; 'no worse': ratio at most {1 + ERROR_RATIO_TOLERANCE:g} and order at least the "
             f"reference's - {ORDER_TOLERANCE:g}.", "",
             "| Laplacian | gradient | threshold | method | reference | N | error ratio (gmean) | order | "
             "order (reference) | difference | within | no worse |", "|---" * 12 + "|"]
    for e in comparison:
        lines.append(f"| {e['laplacian']} | {e['gradient']} | {e['threshold']:g} | {e['method']} | {e['reference']} | "
                     f"{min(e['n'])}-{max(e['n'])} ({len(e['n'])}) | {e['error_ratio_gmean']:.3f} | "
                     f"{e.get('order', float('nan')):.2f} | {e.get('order_reference', float('nan')):.2f} | "
                     f"{e.get('order_difference', float('nan')):+.2f} | {'yes' if e['within'] else 'NO'} | "
                     f"{'yes' if e['no_worse'] else 'NO'} |")
    for m, es in sorted(orders.items()):
        lines += ["", f"Orders on the clouds relaxed by {m}:", "", "| Laplacian | gradient | threshold | runs | order (L2) |",
                  "|---|---|---|---|---|"]
        lines += [f"| {e['laplacian']} | {e['gradient']} | {e['threshold']:g} | {e['points']} | {e['order_l2']:.2f} |"
                  for e in es]
    return "\n".join(lines) + "\n"


def relax_methods(scene, runs: list[dict], folder: Path) -> dict:
    """The comparison and the per-method figures from a sweep's runs (see the module docstring)."""
    folder = Path(folder)
    by = _by_method(runs)
    orders = {m: orders_of(rows) for m, rows in by.items()}
    comparison = compare(by)
    out = {"comparison": comparison,
           "orders": {m: [{k: v for k, v in e.items() if k not in ("dx", "error_l2")} for e in es]
                      for m, es in orders.items()},
           "fits": [{"what": "order", "by": {"method": m, "laplacian": e["laplacian"], "gradient": e["gradient"],
                                              "threshold": e["threshold"]}, "value": e["order_l2"],
                     "x": e["dx"], "y": e["error_l2"]} for m, es in orders.items() for e in es],
           "files": []}
    if not by:
        out["markdown"] = "## relaxation methods\n\nno finished run with a relaxed cloud and a diffusion result\n"
        return out
    folder.mkdir(parents=True, exist_ok=True)
    out["files"].append(write_csv([r for m in sorted(by) for r in by[m]], folder / CSV_NAME,
                                  ["method", "method_ran"] + COLUMNS).name)
    for m, rows in sorted(by.items()):
        if scene is None or scene.outputs.plots:
            out["files"] += ["plots/" + f for f in plots(rows, orders[m], folder / "plots", prefix=f"{m}_",
                                                         title=f"relax {m}: ")]
    out["markdown"] = markdown(comparison, orders)
    return out
