"""The relax stage (section 2.6): move the moving nodes until the Stokes default is below the threshold.

Writes ``relaxed_cloud.npz`` (loadable with ``cloud: {layout: file, path: ...}``), before/after pictures
coloured by |grad*1| (``outputs.image``) and the history plot (``outputs.plots``). With ``relax.cache``
a relaxed cloud is stored under ``relax.cache_dir`` keyed by a hash of the cloud and relax settings
(:func:`cache_path`), so that a sweep over later stages relaxes each cloud once.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from taichi_sph import runtime
from taichi_sph.core.spec_files import content_spec
from taichi_sph.errors import CloudError, RunError
from taichi_sph.files import sha256_of

CLOUD_FILE = "relaxed_cloud.npz"
CACHE_VERSION = 9   # bump when the algorithm changes what a cached cloud would be
# settings that do not change the relaxed cloud (left out of the cache key)
_NOT_IN_KEY = ("history_every", "cache", "cache_dir", "checkpoint_every")


def cache_key(scene, cfg, precision: str | None = None) -> str:
    """A hash of everything that determines the relaxed cloud: dim, cloud, kernel, seed, precision (the run's, which
    --precision may set; else the scene's), relax settings."""
    cloud = scene.cloud.model_dump(mode="json")
    cloud["domain"] = content_spec(cloud["domain"])   # a mesh's contents, not its name
    spec = {
        "version": CACHE_VERSION,
        "dim": scene.dim,
        "cloud": cloud,
        "kernel": scene.kernel.model_dump(mode="json"),
        "seed": scene.runtime.seed,
        "precision": precision or scene.runtime.precision,
        "relax": {k: v for k, v in cfg.model_dump(mode="json").items() if k not in _NOT_IN_KEY},
    }
    if scene.cloud.layout == "file":   # the file's content, not its name
        spec["cloud_file_sha256"] = sha256_of(scene.cloud.path)
    text = json.dumps(spec, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def cache_path(scene, cfg, root: str | Path | None = None, precision: str | None = None) -> Path:
    """Path of the cached relaxed cloud for this cloud + relax settings: <root>/relax-<hash>.npz (may not exist).

    The metrics of that relaxation sit beside it with the suffix .json.
    """
    root = Path(root if root is not None else cfg.cache_dir)
    return root / f"relax-{cache_key(scene, cfg, precision)}.npz"


# a cached cloud's max |grad*1| recomputed against its record: the same sums in another order, round-off apart
CACHE_RTOL = {"f64": 1e-9, "f32": 1e-5}


def _load_cached(path: Path, cloud):
    """The cached positions and metrics if they fit this cloud (same size, same fixed nodes), else None."""
    meta = path.with_suffix(".json")
    if not (path.is_file() and meta.is_file()):
        return None
    from taichi_sph.core.build import load_cloud

    from taichi_sph.app.checkpoint import meta_problem

    try:
        arrays = load_cloud(path)
        metrics = json.loads(meta.read_text())
    except Exception:  # noqa: BLE001 - an unreadable cache entry is recomputed, not fatal
        return None
    norms = {"mean": float, "rms": float, "max": float}
    if meta_problem(metrics, {"iterations": int, "converged": bool, "final": norms}, "cache") is not None \
            or metrics["iterations"] < 0 or min(metrics["final"].values()) < 0:   # [], {}, null: a damaged record
        return None
    ref = cloud.arrays
    if arrays.x.shape != ref.x.shape or not np.array_equal(arrays.fixed, ref.fixed) or \
            not np.array_equal(arrays.x[ref.fixed], cloud.positions()[ref.fixed]):   # as the device holds them (f32)
        return None
    return arrays, metrics


def check(ctx, cfg) -> None:
    """Before any stage computes: a lattice start (relax.start: lattice) the cloud can take (CloudError, exit 2: a
    file cloud of unequal volumes, or nodes in a part of the box; validate refuses a non-box domain already)."""
    if cfg.threshold is None or cfg.start != "lattice":   # auto: the given cloud where the lattice cannot start
        return
    from taichi_sph.relax.lattice import refusal

    reason = refusal(ctx.cloud.arrays)
    if reason is not None:
        raise CloudError(reason)


def _checkpoint_problem(cloud, arrays: dict, meta: dict) -> str | None:
    """What is wrong with a relax checkpoint for this cloud (None: nothing; ``Checkpoints.load``): its arrays' shapes
    and dtypes, and the keys and numbers of its state (those ``relax_cloud`` reads on resuming)."""
    from taichi_sph.app.checkpoint import array_problem, meta_problem

    n, d = cloud.n, cloud.dim
    for name, shape, required in (("x", (n, d), True), ("x_build", (n, d), True), ("g", (n, d), True),
                                  ("v", (n, d), True), ("b", (n, d, d), False), ("s1", (n, d), False)):
        problem = array_problem(arrays, name, shape, cloud.real, required)
        if problem is not None:
            return problem
    norms = {"mean": float, "rms": float, "max": float}
    spec = {"offset?": list, "evaluations": int, "equivalent?": float, "functionals": int, "builds": int,
            "build_time": float, "pending?": list, "it": int, "stats": norms, "initial": norms, "history": list,
            "method": dict, "best": norms, "best_at": int, "finished": bool, "reason": str,
            "stiffness?": (float, None), "stage?": ("prelude", "main", "smooth")}
    state = meta["state"]
    problem = meta_problem(state, spec, "state")
    if problem is None and "stage" in state:   # a stage after a prelude: the earlier stages' numbers
        more = {"prelude": {"initial": norms}}
        if state["stage"] != "prelude":
            more["prelude"].update(iterations=int, gradient_evaluations=int, equivalent_evaluations=float,
                                   rebuilds=int)
        if state["stage"] == "smooth":
            more.update(main=dict, smooth=dict)
        problem = meta_problem(state, more, "state")
    offset = state.get("offset", [0.0] * d)
    if problem is None and (not isinstance(offset, list) or len(offset) != d or
                            any(meta_problem(v, float, "") for v in offset)):
        problem = f"state.offset is not a list of {d} finite numbers"
    return problem


def _stokes_norms(ops, gradient: str) -> np.ndarray:
    vec = ops.stokes_default(gradient)
    return np.linalg.norm(vec, axis=1)


RELAX_LOG_EVERY = 10.0   # seconds between the relaxation's lines in a log (stderr not a terminal)


@contextlib.contextmanager
def _progress(ctx, cfg):
    """A rich status line on stderr: iterations and the chosen norm of the Stokes default against the threshold;
    into a log (stderr not a terminal), that line every RELAX_LOG_EVERY seconds."""
    if ctx.quiet:
        yield None
        return
    if not sys.stderr.isatty():   # a batch job's log: a long relaxation must not look hung
        t0, last = time.perf_counter(), [time.perf_counter()]

        def line(it: int, stats: dict) -> None:
            now = time.perf_counter()
            if now - last[0] >= RELAX_LOG_EVERY:
                last[0] = now
                ctx.log(f"relax: iteration {it}: {cfg.norm} {stats[cfg.norm]:.4g} (threshold {cfg.threshold:.4g}), "
                        f"{now - t0:.0f} s")
        yield line
        return
    from rich.console import Console
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    columns = (SpinnerColumn(), TextColumn("{task.description}"), TextColumn("{task.fields[status]}"),
               TimeElapsedColumn())
    with Progress(*columns, console=Console(stderr=True), transient=True) as bar:
        task = bar.add_task(f"[{ctx.scene.name}] relax {cfg.gradient} ({cfg.method})", total=None, status="")

        def report(it: int, stats: dict) -> None:
            bar.update(task, status=f"iteration {it}: {cfg.norm} {stats[cfg.norm]:.4g} "
                                    f"(threshold {cfg.threshold:.4g})")
        yield report


def run(ctx, cfg) -> dict:
    """Relax ctx.cloud in place (docs/conventions.md §7 ``relax`` keys); later stages see the relaxed cloud."""
    from taichi_sph.app.output import write_json
    from taichi_sph.relax import relax_cloud

    cloud, ops = ctx.cloud, ctx.ops
    if cfg.threshold is None:
        raise RunError("relax: threshold is null; the stage should have been skipped")
    fixed = cloud.arrays.fixed
    box = np.asarray(cloud.arrays.domain, dtype=np.float64)
    size = float(np.exp(np.mean(np.log(box[1] - box[0]))))   # |box|^(1/d): the domain's length
    if not 0.1 <= size <= 10:   # the threshold is absolute: grad*1 scales as 1/L on clouds of one shape
        ctx.log(f"warning: relax.threshold {cfg.threshold:g} is absolute (grad*1 has units 1/length): this domain is "
                f"L = {size:.3g} across, where it means {cfg.threshold * size:.3g} on the unit square of the paper's "
                "levels; for a level t there, give relax.threshold = t / L")
    want_image = ctx.outputs.image
    before = None
    if want_image:
        x_before = cloud.positions()
        before = _stokes_norms(ops, cfg.gradient)

    cached = None
    cpath = cache_path(ctx.scene, cfg, precision=runtime.current().precision) if cfg.cache else None
    if cpath is not None:
        cached = _load_cached(cpath, cloud)
    out_file = ctx.folder / CLOUD_FILE
    if cached is not None:
        arrays, metrics = cached
        ctx.log(f"relax: reusing the cached relaxed cloud {cpath}")
        x0 = cloud.positions()
        cloud.set_positions(arrays.x)
        found = ops.stokes_stats(cfg.gradient)["max"]
        tol = CACHE_RTOL[runtime.current().precision]
        if not math.isclose(found, metrics["final"]["max"], rel_tol=tol, abs_tol=tol):
            ctx.log(f"relax: the cached cloud {cpath} has max {found:.6g}, its record says "
                    f"{metrics['final']['max']:.6g}: relaxing again")
            cloud.set_positions(x0)
            cached = None
    if cached is not None:
        shutil.copyfile(cpath, out_file)
        metrics = dict(metrics, cached=True, cache_file=str(cpath))
        history = metrics.get("history", [])
    else:
        from taichi_sph.app.checkpoint import Checkpoints

        ck = Checkpoints(ctx.folder, "relax", cfg.checkpoint_every, ctx.metrics.get("scene_hash"), ctx.log)
        x_device = cloud.x.to_numpy()   # where the stage begins, should a checkpoint fail to restore
        saved = ck.load(check=lambda arrays, meta: _checkpoint_problem(cloud, arrays, meta))
        smooth_before = ops.stokes_stats(cfg.gradient)["smooth"]   # of the cloud as the scene made it
        cpu0 = time.process_time()

        def start_over() -> None:   # a checkpoint that did not restore: the stage from its start
            cloud.x.from_numpy(x_device)
            cloud.rebuild()

        with _progress(ctx, cfg) as report, ck.guard():
            result = ck.resume(lambda resume: relax_cloud(cloud, ops, cfg, progress=ck.watch(report), checkpoint=ck,
                                                          resume=resume), saved, start_over)
        cpu = time.process_time() - cpu0
        ctx.log(f"relax: {result.message} ({result.gradient_evaluations} evaluations, {result.wall_time:.2f} s)")
        arrays = cloud.to_arrays()
        arrays.meta = dict(arrays.meta, relaxed={
            "gradient": cfg.gradient, "kernel": cloud.kernel, "h": cloud.h, "h_dx": cloud.h / cloud.dx,
            "norm": cfg.norm, "threshold": cfg.threshold, "reached": result.final[cfg.norm]})
        arrays.save(out_file)
        final = dict(result.final, smooth=ops.stokes_stats(cfg.gradient)["smooth"])
        if cloud.offset.any():   # go on from the positions saved, rounded to the cloud's coordinates: as a cache hit
            cloud.set_positions(arrays.x)   # does (docs/conventions.md §4, "Device coordinates"); the final
            final = dict(ops.stokes_stats(cfg.gradient))   # numbers are those of the positions saved
        history = result.history
        metrics = {
            "gradient": cfg.gradient, "method": result.method, "method_requested": cfg.method,
            "start": result.start, "start_requested": cfg.start,
            "norm": cfg.norm, "threshold": cfg.threshold,
            "iterations": result.iterations, "gradient_evaluations": result.gradient_evaluations,
            "equivalent_evaluations": result.equivalent_evaluations,
            "converged": result.converged, "message": result.message,
            "initial": dict(result.initial, smooth=smooth_before),
            "final": final,
            "step": result.step, "stiffness": result.stiffness, "rejected": result.rejected,
            "functional_evaluations": result.functional_evaluations, "rebuilds": result.rebuilds,
            "wall_time": result.wall_time + ck.earlier, "cpu_time": cpu, "rebuild_time": result.rebuild_time,
            "history": history, "cached": False,
        }
        if result.details:   # a method's own diagnostics (active: global checks, set sizes)
            metrics["details"] = result.details
        if cfg.checkpoint_every is not None or ck.resumed is not None or ck.discarded is not None:
            metrics["checkpoints"] = ck.summary()
        if cpath is not None:
            try:
                cpath.parent.mkdir(parents=True, exist_ok=True)
                arrays.save(cpath)
                write_json(cpath.with_suffix(".json"), metrics)
                metrics["cache_file"] = str(cpath)
            except OSError as exc:   # a full or unwritable cache folder costs the cache, not the run
                metrics["cache_error"] = f"{type(exc).__name__}: {exc}"[:300]
                ctx.log(f"relax: the relaxed cloud was not cached in {cpath.parent} ({metrics['cache_error']}); "
                        "the run goes on without it")
    metrics["cloud_file"] = CLOUD_FILE
    if ctx.outputs.fields:   # the relaxed positions and their |grad*1| (later stages add theirs at the same x)
        from taichi_sph.app.output import save_fields

        save_fields(ctx.folder, x=cloud.positions(), fixed=fixed, volume=cloud.arrays.volume,
                    **{f"stokes_{cfg.gradient}": _stokes_norms(ops, cfg.gradient)})

    if want_image or ctx.outputs.plots:
        from taichi_sph.viz.relax import plot_relax_cloud, plot_relax_history

        name = ctx.scene.name
        if want_image:
            after = _stokes_norms(ops, cfg.gradient)
            ini, fin = metrics["initial"], metrics["final"]
            plot_relax_cloud(x_before, fixed, before, ctx.folder / "relax_before.png",
                             f"{name}: before relaxation, |grad^{cfg.gradient}* 1| mean {ini['mean']:.3g}, "
                             f"max {ini['max']:.3g}")
            plot_relax_cloud(cloud.positions(), fixed, after, ctx.folder / "relax_after.png",
                             f"{name}: relaxed ({metrics['method']}, {metrics['iterations']} it.), "
                             f"|grad^{cfg.gradient}* 1| mean {fin['mean']:.3g}, max {fin['max']:.3g}")
        if ctx.outputs.plots and history:
            (ctx.folder / "plots").mkdir(exist_ok=True)
            plot_relax_history(history, ctx.folder / "plots" / "relax_history.png",
                               f"{name}: {cfg.gradient}, {metrics['method']}", threshold=cfg.threshold, norm=cfg.norm)
    return metrics
