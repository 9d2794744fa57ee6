"""Run a scene: build the cloud, check it, run the stages it asks for, write the outputs (docs/conventions.md §5-7)."""

from __future__ import annotations

import contextlib
import os
import platform
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from taichi_sph import __version__
from taichi_sph.errors import RunError, SceneError, StagingLost
from taichi_sph.app import budget, console, ownership
from taichi_sph.app.checkpoint import clear_all
from taichi_sph.app.output import RunFolder, describe_failure, write_failure, write_json
from taichi_sph.app.report import write_report
from taichi_sph.app.scene import Scene, scene_hash
from taichi_sph.app.stages import STAGES
from taichi_sph.app.sweep import Selection, executor_plan, parse_runs, run_sweep


class Interrupted(KeyboardInterrupt):
    """SIGTERM, turned into an exception so that a run can record its failure."""


@contextlib.contextmanager
def terminate_raises():
    """SIGTERM raises :class:`Interrupted` in this thread while inside (the main thread only: elsewhere no handler
    can be set, and Ctrl-C still works); a second SIGTERM is ignored while the first one unwinds, so that the failure
    record gets written (`timeout` and schedulers signal the process, then its group)."""
    fired = []

    def on_term(signum, frame):
        if not fired:
            fired.append(signum)
            raise Interrupted("SIGTERM")

    try:
        old = signal.signal(signal.SIGTERM, on_term)
    except ValueError:
        old = None
    try:
        yield
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)


@dataclass
class RunContext:
    """What a stage sees: the scene, the cloud and its operators, the staging folder, finished results."""

    scene: Scene
    cloud: Any
    ops: Any
    folder: Path
    metrics: dict = field(default_factory=dict)
    quiet: bool = False
    start: Any = None   # the positions an advection started from (the earlier stages' fields belong to them)
    planned: Any = None   # the advect stage's check: (positions on the device, its planned Advection, plan seconds)
    stokes: Any = None    # the stokes stage's |grad*_i 1| ({stokes_<g>: (N,)}) and the device positions they are at

    @property
    def outputs(self):
        return self.scene.outputs

    def log(self, msg: str) -> None:
        console.log(self.scene.name, msg, self.quiet)

    def progress(self, total: float, description: str):
        """A context manager yielding advance(n=1) (taichi_sph.app.console.progress)."""
        return console.progress(self.scene.name, total, description, self.quiet)


def versions() -> dict:
    import scipy
    import taichi

    return {"taichi_sph": __version__, "taichi": ".".join(map(str, taichi.__version__)), "numpy": np.__version__,
            "scipy": scipy.__version__, "python": platform.python_version()}


def build_cloud(scene: Scene):
    """The host cloud of a scene (generated in its domain or read from a file, taichi_sph.core.build)."""
    from taichi_sph.core.build import build_cloud as build, refuse_without_walls

    arrays = build(scene.cloud, scene.dim, scene.kernel, scene.gradients_used(), scene.runtime.seed)
    refuse_without_walls(arrays, scene.stages())
    return arrays


def prepare(scene: Scene, folder: Path, quiet: bool = False) -> RunContext:
    """Build the cloud on the device and make every check that needs it, before any stage computes (exit 2)."""
    from taichi_sph import runtime
    from taichi_sph.core.cloud import ROUNDING_WARN, Cloud
    from taichi_sph.core.layouts import check_cloud
    from taichi_sph.operators.gradients import Operators

    arrays = build_cloud(scene)
    check_cloud(arrays)
    cloud = Cloud(arrays, kernel=scene.kernel.name, h=scene.kernel.h, h_factor=scene.kernel.h_factor, checked=True)
    cloud.rebuild()
    ops = Operators(cloud)
    ctx = RunContext(scene=scene, cloud=cloud, ops=ops, folder=folder, quiet=quiet)
    for note in arrays.meta.get("notes", []):   # what the cloud's reading assumed (metrics.json keeps them too)
        ctx.log(f"cloud: {note}")
    rounding = cloud.rounding
    if rounding > ROUNDING_WARN:   # f32 on a long domain or a huge cloud: say what it costs
        precision = runtime.current().precision
        advice = "use --precision f64" if precision == "f32" else "the coordinates are too large for f64"
        ctx.log(f"warning: in {precision} a device position is rounded by up to {rounding:.2g} dx, so the "
                f"Stokes default cannot be relaxed much below about {rounding / cloud.dx:.2g}; {advice} "
                f"(docs/conventions.md §4)")
    if "r1" in scene.gradients_used():
        ops.b_matrices()   # a singular B is a bad cloud: refuse it now (SingularBError names the node)
    for name in scene.stages():
        check = getattr(STAGES[name], "check", None)
        if check is not None:
            check(ctx, getattr(scene, name))
    return ctx


def final_stokes(ctx) -> dict:
    """|grad*_i 1| per node at the final positions (after advection too) of every gradient the scene uses, for
    cloud.vtu; a gradient that cannot be evaluated there (a singular B^-1 after advection) is left out."""
    from taichi_sph.operators.gradients import SingularBError

    ctx.cloud.rebuild(require_neighbours=False)
    out = {}
    known = {}
    if ctx.stokes is not None and np.array_equal(ctx.stokes[0], ctx.cloud.x.to_numpy()):   # no node moved since
        known = ctx.stokes[1]
    ale = [ctx.scene.advect.gradient] if ctx.scene.advect is not None else []   # its series is reported at gamma 0 too
    for g in dict.fromkeys(ctx.scene.gradients_used() + ale) or ["class"]:
        if f"stokes_{g}" in known:
            out[f"stokes_{g}"] = known[f"stokes_{g}"]
            continue
        try:
            out[f"stokes_{g}"] = np.linalg.norm(ctx.ops.stokes_default(g), axis=1)
        except SingularBError:
            continue
    return out


def _cloud_metrics(cloud) -> dict:
    a = cloud.arrays
    return {"dim": cloud.dim, "n_total": cloud.n, "n_interior": a.n_interior, "dx": cloud.dx, "h": cloud.h,
            "kernel": cloud.kernel, "layout": a.layout, "boundary_layers": a.meta.get("layers"),
            "max_neighbours": cloud.max_neighbours, "offset": cloud.offset.tolist(), "rounding_dx": cloud.rounding,
            **{k: a.meta[k] for k in ("domain", "n_requested", "notes") if a.meta.get(k)}}   # non-box / file clouds


@dataclass
class Prepared:
    """A context made by :func:`prepare` before the run's folder exists (a refusal then touches no folder)."""

    ctx: RunContext
    seconds: float


def run_single(scene: Scene, folder: Path, runtime_info: dict, quiet: bool = False,
               prepared: Prepared | None = None) -> dict:
    """Run one (non-sweep) scene into ``folder``; returns its metrics (status ok) or raises."""
    metrics: dict[str, Any] = {"name": scene.name, "status": "running", "error": None, **runtime_info,
                               "scene": scene.model_dump(mode="json"),
                               "scene_hash": scene_hash(scene, runtime_info["arch"], runtime_info["precision"]),
                               "timings": {}}
    t_total = time.perf_counter() - (prepared.seconds if prepared is not None else 0.0)   # the total includes it
    try:
        t0 = time.perf_counter()
        if prepared is None:
            ctx = prepare(scene, folder, quiet)
        else:
            ctx, t0 = prepared.ctx, t0 - prepared.seconds
            ctx.folder = folder
        metrics["timings"]["cloud"] = time.perf_counter() - t0
        metrics["cloud"] = _cloud_metrics(ctx.cloud)
        ctx.metrics = metrics
        for name in scene.stages():
            _check_folder(folder, f"before its stage {name}")
            ctx.log(f"stage {name}")
            t0 = time.perf_counter()
            try:
                metrics[name] = STAGES[name].run(ctx, getattr(scene, name))
            except SceneError as exc:   # refusals belong in check(); once a stage computes, a failure is exit 1
                raise RunError(f"{name}: {exc}") from exc
            metrics["timings"][name] = time.perf_counter() - t0
        if scene.outputs.vtk:
            from taichi_sph.app.output import write_vtk

            write_vtk(folder, ctx.cloud.positions(), ctx.cloud.arrays.fixed, ctx.cloud.arrays.volume,
                      extra=final_stokes(ctx), start=ctx.start)
        clear_all(folder)   # checkpoints (taichi_sph.app.checkpoint) are not results
        metrics["timings"]["total"] = time.perf_counter() - t_total
        metrics["status"] = "ok"
        return metrics
    except BaseException as exc:
        metrics["status"] = "failed"
        metrics["error"] = describe_failure(exc)
        metrics["timings"]["total"] = time.perf_counter() - t_total
        if not folder.is_dir():   # removed under the run: no record to write, and the write's error is not the cause
            if isinstance(exc, OSError):
                raise _folder_lost(folder, f"at {type(exc).__name__}: {exc}") from exc
            raise
        write_failure(folder / "metrics.json", metrics)
        raise


def _check_folder(folder: Path, when: str) -> None:
    """StagingLost if the run's folder is gone (a sweep's run folder lies in the staging folder, which has the
    marker: taichi_sph.app.ownership.check_staging)."""
    if not folder.is_dir():
        raise _folder_lost(folder, when)


def _folder_lost(folder: Path, where: str) -> StagingLost:
    return StagingLost(f"the run's folder {folder} was removed during the run: the run stops {where}; nothing "
                       "replaces --out, run again")


def check_outputs(scene: Scene, dest: Path, force: bool = False) -> list:
    """Every path the run will replace or write must be its own (taichi_sph.app.ownership): DIR, DIR.staging
    and relax.cache_dir of each run; returns the protected paths (OutputError otherwise, exit 2)."""
    protected = ownership.protected_paths(scene)
    ownership.check_target(dest, protected, force)
    ownership.check_cache_dirs(scene, protected, force)
    return protected


def destination(scene: Scene, out: str | Path | None) -> Path:
    """The folder a run of ``scene`` writes: ``out``, else outputs/<name>/."""
    return Path(out) if out is not None else Path("outputs") / scene.name


def run_scene(scene: Scene, out: str | Path | None = None, arch: str | None = None, precision: str | None = None,
              resume: bool = False, quiet: bool = False, force: bool = False, scheduler: str | None = None,
              runs: str | None = None) -> dict:
    """Run a scene (or a sweep) into ``out`` (default outputs/<name>/) and return its metrics.

    Raises SceneError (bad scene, cloud or output path, over budget: nothing computed, no staging folder
    left), RunError or another exception (failure during the run); in every case the previous contents of
    ``out`` are untouched. ``resume`` keeps the staging folder of an interrupted sweep and reuses each
    finished run whose scene hash matches; ``force`` replaces an output path that is not a run folder;
    ``scheduler``: a dask.distributed scheduler address for the runs of a sweep (taichi_sph.app.executors);
    ``runs``: the run indices of a sweep to compute (``0-5,12``; the others are reused when finished, else
    skipped); with ``resume`` the finished runs of a committed ``out`` are reused too (docs/studies.md).
    """
    from taichi_sph.app.scene import expand_sweep
    from taichi_sph import runtime
    from taichi_sph.studies.registry import check_study

    dest = destination(scene, out)
    only = None
    if runs is not None:
        if not scene.sweep:
            raise SceneError(f"--runs {runs}: picks runs of a sweep, but the scene is not a sweep")
        only = frozenset(parse_runs(runs, len(list(expand_sweep(scene)))))
    if scene.study:   # an unknown study is a bad scene: refuse it now, not after every run of the sweep
        check_study(scene.study, expand_sweep(scene) if scene.sweep else ())
    estimate = budget.check_scene(scene, expand_sweep(scene) if scene.sweep else ())
    console.log(scene.name, f"memory estimate {estimate.summary()}", quiet)
    if scene.sweep:   # a bad --scheduler or executor is refused before any folder is touched
        executor_plan(scene, len(list(expand_sweep(scene))), scheduler)
    dest = ownership.absolute(dest)   # as the OS reads it: D/link/.. is where the link points, up one
    check_outputs(scene, dest, force)
    with terminate_raises(), ownership.target_lock(dest, lambda msg: console.log(scene.name, msg, quiet)):
        protected = check_outputs(scene, dest, force)   # again, under the lock
        rt_cfg = scene.runtime
        try:
            rt = runtime.init(arch=arch or rt_cfg.arch, precision=precision or rt_cfg.precision,
                              seed=rt_cfg.seed, quiet=quiet)
        except (RuntimeError, ValueError) as exc:   # an arch this machine lacks is a bad argument: exit 2
            raise SceneError(f"runtime.arch (or --arch): {exc}") from None
        info = {"versions": versions(), "arch": rt.arch, "precision": rt.precision}
        prepared = None
        if not scene.sweep:   # the cloud's checks first: a refusal leaves an earlier staging folder as it was
            t0 = time.perf_counter()
            ctx = prepare(scene, Path(os.devnull), quiet)   # the folder is set once it exists
            prepared = Prepared(ctx, time.perf_counter() - t0)
        kind, staging = "sweep" if scene.sweep else "single run", ownership.staging_path(dest)
        this = scene_hash(scene, rt.arch, rt.precision)
        other = ownership.staging_kind(staging) if resume else None
        why = None
        if other not in (None, kind):   # nothing of another kind of run's staging folder is this run's
            why = f"holds a {other}'s outputs, not this {kind}'s"
        elif other == "single run" and ownership.marker_hash(staging) not in (None, this):
            # another scene's single run: its checkpoints are refused by their hash, and its frames, fields and
            # images would stay beside this run's in the committed folder
            why = f"holds the outputs of another scene (hash {ownership.marker_hash(staging)}, this one {this})"
        if why is not None:
            console.log(scene.name, f"--resume: the staging folder {staging} {why}: starting afresh", quiet)
        run = RunFolder(dest, protected, resume=resume and why is None, force=force, scene_hash=this)
        # a committed sweep's finished runs count even if its own metrics.json was lost (they are found by hash)
        # (--runs without --resume: for the runs left out, which keep what they had)
        previous = run.dest if (resume or only is not None) and ((run.dest / "metrics.json").is_file()
                                                                  or (run.dest / "runs").is_dir()) else None
        return _run_into(scene, run, info, resume, quiet, scheduler, Selection(only, previous), prepared)


def _run_into(scene: Scene, run: RunFolder, info: dict, resume: bool, quiet: bool,
              scheduler: str | None = None, select: Selection = Selection(), prepared: Prepared | None = None) -> dict:
    """Run the scene into the staging folder and commit it; a refusal removes the staging folder it made."""
    metrics = None
    try:
        if scene.sweep:
            metrics = run_sweep(scene, run.path, info, run_single, resume=resume, quiet=quiet, scheduler=scheduler,
                                select=select)
        else:
            metrics = run_single(scene, run.path, info, quiet=quiet, prepared=prepared)
        write_report(run.path, metrics)
        write_json(run.path / "metrics.json", metrics)
        if metrics["status"] != "ok":
            raise RunError(metrics.get("error") or "some runs failed")
        run.commit()
        metrics["folder"] = str(run.dest)
        return metrics
    except SceneError:   # refused before any stage computed: nothing to keep
        run.discard()
        raise
    except BaseException as exc:
        # run_single / run_sweep record their own failures; a failure after they returned (a result that
        # cannot be written, e.g. NaN, or a commit that fails) must not leave a staging folder that looks whole
        if metrics is not None and metrics.get("status") == "ok" and run.path.exists():
            write_failure(run.path / "metrics.json", dict(metrics, status="failed", error=describe_failure(exc)))
        raise
