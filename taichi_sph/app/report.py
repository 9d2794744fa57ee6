"""report.md: the metrics of a run for a person, as tables."""

from __future__ import annotations

from pathlib import Path

from taichi_sph.files import write_atomic


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        return f"[{len(v)} rows]" if v and isinstance(v[0], (list, dict)) else ", ".join(_fmt(a) for a in v)
    if isinstance(v, dict):
        return ", ".join(f"{k} {_fmt(a)}" for k, a in v.items())
    return str(v)


def _table(header: list[str], rows: list[list]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(_fmt(c) for c in row) + " |" for row in rows]
    return out + [""]


def _section(name: str, data: dict) -> list[str]:
    lines = [f"## {name}", ""]
    if name == "stokes":
        return lines + _table(["gradient", "mean", "rms", "max", "smooth"],
                              [[g, s["mean"], s["rms"], s["max"], s.get("smooth")] for g, s in data.items()])
    scalars = [[k, v] for k, v in data.items() if not (isinstance(v, list) and len(v) > 8)]
    return lines + _table(["key", "value"], scalars)


def report_markdown(m: dict) -> str:
    """The same content as metrics.json, for a person."""
    lines = [f"# {m.get('name')}", "", f"status: **{m.get('status')}**", ""]
    if m.get("error"):
        lines += [f"error: `{m['error']}`", ""]
    if "arch" in m:
        lines += [f"arch {m['arch']}, precision {m['precision']}, versions: {_fmt(m.get('versions', {}))}", ""]
    if m.get("timings"):
        lines += ["## timings (s)", ""] + _table(list(m["timings"]), [list(m["timings"].values())])
    if m.get("cloud"):
        lines += _section("cloud", m["cloud"])
    for stage in ("relax", "stokes", "diffusion", "advect"):
        if isinstance(m.get(stage), dict):
            lines += _section(stage, m[stage])
    if m.get("runs"):
        keys = list(dict.fromkeys(k for r in m["runs"] for k in r.get("params", {})))   # every run's, in order
        rows = []
        for r in m["runs"]:
            res = []
            if r.get("stokes"):
                res.append("stokes " + ", ".join(f"{g} {s['mean']:.3g}" for g, s in r["stokes"].items()))
            if r.get("relax"):
                res.append(f"relax {r['relax'].get('iterations')} it, final max {r['relax']['final']['max']:.3g}")
            if r.get("diffusion"):
                res.append(f"error_l2 {r['diffusion']['error_l2']:.3g}")
            if r.get("advect"):
                res.append(f"stokes avg {r['advect'].get('stokes_time_average', float('nan')):.3g}")
            rows.append([r.get("folder")] + [r.get("params", {}).get(k) for k in keys] +
                        [r.get("status"), "; ".join(res) or r.get("error") or "",
                         (r.get("timings") or {}).get("total", "")])
        lines += ["## runs", ""] + _table(["folder"] + keys + ["status", "results", "time (s)"], rows)
    if m.get("resume"):
        res = m["resume"]
        lines += ["## resume", "", f"reused {len(res['reused'])} finished runs whose scene hash matches"
                  + (f" ({', '.join(str(i) for i in res['reused'])})" if res["reused"] else ""), ""]
        if res["recomputed"]:
            lines += _table(["index", "params", "recomputed because"],
                            [[r["index"], r["params"], r["reason"]] for r in res["recomputed"]])
    if m.get("skipped"):
        lines += ["## not computed", "", f"{len(m['skipped'])} runs left out by --runs and not finished: "
                  + ", ".join(str(i) for i in m["skipped"]), ""]
    if m.get("failures"):
        lines += ["## failures", ""] + _table(["index", "params", "error"],
                                             [[f["index"], f["params"], f["error"]] for f in m["failures"]])
    if m.get("fits"):
        lines += ["## fits", ""] + _table(["what", "y", "x", "by", "value", "standard error", "points", "note"],
                                         [[f["what"], f["y"], f["x"], f["by"], f["value"], f.get("stderr"),
                                           len(f["data"]["y"]), f.get("note") or ""] for f in m["fits"]])
    if m.get("fits_not_made"):
        lines += ["## fits not made", ""] + _table(["what", "group", "why"], [
            [f["what"], ", ".join(f"{k} {v}" for k, v in (f.get("by") or {}).items()), f["why"]]
            for f in m["fits_not_made"]])
    if isinstance(m.get("study"), dict) and m["study"].get("markdown"):
        lines += [m["study"]["markdown"], ""]
    return "\n".join(lines) + "\n"


def write_report(folder: Path, metrics: dict) -> Path:
    """Write report.md atomically into the run folder."""
    return write_atomic(Path(folder) / "report.md", report_markdown(metrics))
