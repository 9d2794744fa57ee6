"""Sweeps: run a scene over every combination of its sweep values, gather results, fit exponents
(docs/conventions.md §6-7).

Each run goes to ``runs/<index>/`` inside the sweep's folder. Finished runs are never lost: with
``--resume`` a run whose metrics.json says ok and whose scene hash (the whole resolved scene, cloud file
contents, arch and precision: taichi_sph.app.scene.scene_hash) matches is reused; any other is recomputed,
and metrics.json / report.md say which and why.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from taichi_sph.errors import SceneError, StagingLost
from taichi_sph.studies.fits import fit_power_law
from taichi_sph.app import console, ownership
from taichi_sph.app.executors import map_tasks, plan
from taichi_sph.app.output import describe_failure, write_failure, write_json
from taichi_sph.app.report import write_report
from taichi_sph.config import FitConfig
from taichi_sph.app.scene import Scene, absolute_paths, expand_sweep, real_number, scene_hash


def lookup(metrics: dict, params: dict, path: str):
    """A dotted path in a run's params (exact key) or metrics; None if absent."""
    if path in params:
        return params[path]
    node = metrics
    for part in path.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def compute_fits(fits: list[FitConfig], runs: list[dict]) -> tuple[list[dict], list[dict]]:
    """(made, not made) for every fit of the scene: a power law per group of its ``by`` keys over the finished runs
    with positive values (others skipped), and a reason for each fit or group that could not be made (docs/
    conventions.md §6, ``fits_not_made``): a y, x or by path in no run's metrics (the nearest one named), a value
    that is not a number, too few runs, x that does not vary, or x values collinear in log."""
    ok = [r for r in runs if r.get("status") == "ok"]
    made, not_made = [], []
    for fit in fits:
        why = _unusable(fit, ok)
        if why is not None:
            not_made.append({"what": fit.name, "why": why})
            continue
        rounded = [r for r in ok if "cloud.n" in r.get("params", {}) and isinstance(r.get("cloud"), dict)
                   and r["cloud"].get("n_interior") not in (None, r["params"]["cloud.n"])]
        for by, rows in _groups(fit, ok):
            entry = _fit_group(fit, by, rows)
            if "value" in entry and "cloud.n" in _xkeys(fit) and rounded:   # the requested n, not the cloud's
                r = rounded[0]
                entry["note"] = (f"x cloud.n is the swept (requested) value; {len(rounded)} runs have another "
                                 f"n_interior (cloud.n {r['params']['cloud.n']}: {r['cloud']['n_interior']} nodes); "
                                 "x: cloud.n_interior or cloud.h fits the clouds' own")
            (made if "value" in entry else not_made).append(entry)
    return made, not_made


def _xkeys(fit: FitConfig) -> list[str]:
    return [fit.x] if isinstance(fit.x, str) else list(fit.x)


def _unusable(fit: FitConfig, ok: list[dict]) -> str | None:
    """Why no group of ``fit`` can be made over the finished runs ``ok`` (None: groups can be tried)."""
    import difflib

    if not ok:
        return "no run of the sweep finished"
    values = [("y", fit.y)] + [("x", k) for k in _xkeys(fit)]
    absent = [(which, k) for which, k in values + [("by", b) for b in fit.by]
              if all(lookup(r, r.get("params", {}), k) is None for r in ok)]
    if absent:
        which, k = absent[0]
        paths = sorted({p for r in ok for p in _dotted(r)} | {k for r in ok for k in r.get("params", {})})
        near = difflib.get_close_matches(k, paths, n=1, cutoff=0.6)
        return f"{which}: {k} is in no run's metrics" + (f"; did you mean {near[0]}?" if near else "")
    odd = [(which, k, v) for which, k in values for r in ok
           if (v := lookup(r, r.get("params", {}), k)) is not None and not real_number(v)]
    if odd:
        which, k, v = odd[0]
        return (f"{which}: {k} is not a number (got {json.dumps(v)[:60]}); a power law needs positive numbers (a key "
                "of names can split the runs: by)")
    return None


def _groups(fit: FitConfig, ok: list[dict]) -> list[tuple[dict, list]]:
    """(the ``by`` keys' values, the (x values, y) of its runs with positive values) for each group of ``fit``, in the
    order of its first run (a group whose runs have none is kept, empty: it is reported)."""
    groups: dict[tuple, list] = {}
    for run in ok:
        key = tuple((b, json.dumps(lookup(run, run["params"], b))) for b in fit.by)   # values may be lists
        rows = groups.setdefault(key, [])
        xv = [lookup(run, run["params"], k) for k in _xkeys(fit)]
        yv = lookup(run, run["params"], fit.y)
        if yv is not None and all(v is not None for v in xv) and yv > 0 and all(v > 0 for v in xv):
            rows.append((xv, yv))
    return [({b: json.loads(v) for b, v in key}, rows) for key, rows in groups.items()]


def _fit_group(fit: FitConfig, by: dict, rows: list) -> dict:
    """The fit of one group (an entry of ``fits``, with ``value``), or why it cannot be made (of ``fits_not_made``)."""
    xkeys = _xkeys(fit)
    where = f" in the group {', '.join(f'{b} = {v}' for b, v in by.items())}" if by else ""
    xs = np.array([r[0] for r in rows], dtype=float).T.reshape(len(xkeys), len(rows))
    ys = np.array([r[1] for r in rows], dtype=float)
    if len(rows) < len(xkeys) + 1:
        why = (f"{len(rows)} finished run{'s' if len(rows) != 1 else ''} with positive values of {fit.y} and "
               f"{', '.join(xkeys)}{where}; expected at least {len(xkeys) + 1}")
    elif np.any(np.ptp(xs, axis=1) == 0):
        why = f"{xkeys[int(np.flatnonzero(np.ptp(xs, axis=1) == 0)[0])]} does not vary{where}"
    else:
        try:
            exps, c, err = fit_power_law(xs, ys, stderr=True)
        except ValueError as exc:   # collinear in log: only a combination of the exponents is known
            why = f"x: {', '.join(xkeys)}: {exc}{where}"
        else:
            one = len(exps) == 1
            return {"what": fit.name, "y": fit.y, "x": xkeys, "by": by, "value": exps[0] if one else exps,
                    "stderr": err[0] if one and err else err, "intercept": c,
                    "data": {"x": xs.tolist(), "y": ys.tolist()}}
    return {"what": fit.name, **({"by": by} if by else {}), "why": why}


def _dotted(node: dict, prefix: str = "") -> list[str]:
    """Every dotted path to a number in a run's metrics."""
    out = []
    for k, v in node.items():
        if isinstance(v, dict):
            out += _dotted(v, f"{prefix}{k}.")
        elif real_number(v):
            out.append(f"{prefix}{k}")
    return out


def parse_runs(spec: str, total: int) -> set[int]:
    """``--runs 0-5,12``: the run indices (the names of runs/<index>/) a sweep computes; SceneError if bad."""
    picked: set[int] = set()
    for part in spec.split(","):
        lo, sep, hi = part.strip().partition("-")
        try:
            a, b = int(lo), int(hi) if sep else int(lo)
        except ValueError:
            raise SceneError(f"--runs {spec!r}: expected run indices and ranges such as 0-5,12 "
                             f"(the sweep has runs 0-{total - 1})") from None
        if 0 <= b < a:
            raise SceneError(f"--runs {spec!r}: {part.strip()!r} ends before it starts; expected a range low-high "
                             f"such as {b}-{a}")
        if not 0 <= a <= b < total:
            raise SceneError(f"--runs {spec!r}: {part.strip()!r} is outside the sweep's runs 0-{total - 1}")
        picked.update(range(a, b + 1))
    return picked


OTHER_SCENE = ("its scene differs", "it was written without a scene hash")   # reasons whose folder is emptied


def _reusable(done: Path, sub: Scene, info: dict) -> tuple[dict | None, str | None]:
    """A finished run's metrics if its whole resolved scene has this run's hash, else (None, why not)."""
    try:
        old = json.loads(done.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return None, "its metrics.json cannot be read"
    if not isinstance(old, dict):
        return None, "its metrics.json cannot be read"
    want = scene_hash(sub, info["arch"], info["precision"])
    if old.get("scene_hash") is None:
        return None, OTHER_SCENE[1]
    if old["scene_hash"] != want:
        return None, f"{OTHER_SCENE[0]} (hash {old['scene_hash']}, this scene {want})"
    if old.get("status") != "ok":   # same scene: its folder (a checkpoint) is kept for the new attempt
        return None, "it had not finished"
    return old, None


def _failure_record(done: Path, exc: BaseException) -> dict:
    """The failure record run_single wrote for a run (what finished, the error), or a minimal one."""
    error = f"{type(exc).__name__}: {exc}"
    try:
        old = json.loads(done.read_text())
        if old.get("status") == "failed":
            return dict(old, error=error)
    except (OSError, ValueError):
        pass
    return {"status": "failed", "error": error}


@dataclass(frozen=True)
class RunTask:
    """One run of a sweep as sent to an executor (pickled): its resolved scene and the folder it writes."""

    index: int
    total: int
    params: dict
    scene: Scene
    folder: Path          # the sweep's staging folder (shared filesystem)
    info: dict
    quiet: bool
    run_one: Callable     # the runner's run_single (a module-level function: pickled by name)

    @property
    def run_dir(self) -> Path:
        return self.folder / "runs" / f"{self.index:03d}"


def run_task(task: RunTask) -> dict:
    """Run one run of a sweep into runs/<index>/ (metrics.json, report.md), in whatever process executes it;
    Taichi starts once per process (runtime.init returns at once when it already runs)."""
    from taichi_sph import runtime

    with contextlib.redirect_stdout(io.StringIO()) if task.quiet else contextlib.nullcontext():
        # a worker's own start prints "[Taichi] Starting on arch" (the CLI's --quiet sink is the parent's)
        runtime.init(arch=task.info["arch"], precision=task.info["precision"], seed=task.scene.runtime.seed,
                     quiet=task.quiet)
    run_dir, params = task.run_dir, task.params
    done = run_dir / "metrics.json"
    (task.folder / "runs").mkdir(exist_ok=True)   # not parents: a staging folder removed is not made again
    run_dir.mkdir(exist_ok=True)
    label = ", ".join(f"{k}={v}" for k, v in params.items())
    console.log(task.scene.name, f"run {task.index + 1}/{task.total}: {label}", task.quiet)
    try:
        m = task.run_one(task.scene, run_dir, task.info, quiet=task.quiet)
    except (KeyboardInterrupt, SystemExit):
        raise
    except Exception as exc:  # noqa: BLE001 - one failed run must not lose the others (SceneError included)
        m = _failure_record(done, exc)
    m["params"], m["folder"] = params, str(run_dir.relative_to(task.folder))
    try:
        write_json(done, m)
    except ValueError as exc:   # a non-finite result: that run failed, the sweep goes on
        m = {"status": "failed", "error": f"{type(exc).__name__}: {exc}", "timings": m.get("timings"),
             "params": params, "folder": m["folder"]}
        write_json(done, m)
    write_report(run_dir, m)
    return m


def executor_plan(scene: Scene, n_tasks: int, scheduler: str | None = None):
    """Where the runs go: ``sweep.executor`` (default serial: a Taichi run already uses every core for its
    kernels), dask when a scheduler address is given; SceneError for serial/processes with an address."""
    if scheduler is not None and scene.executor in ("serial", "processes"):
        raise SceneError(f"--scheduler {scheduler}: sends the runs to Dask, but the executor is {scene.executor} "
                         "(--executor, or the scene's sweep.executor); use dask or leave it out")
    executor = "dask" if scheduler is not None else (scene.executor or "serial")
    if executor == "dask":
        try:
            import dask.distributed  # noqa: F401
        except ImportError:
            raise SceneError("sweep.executor: dask needs the dask extra: pip install 'taichi_sph[dask]'") from None
    if scheduler is not None:
        check_scheduler(scheduler)
    return plan(executor, max(n_tasks, 1), scheduler)


NETWORK_SCHEMES = ("tcp", "tls", "ws", "wss")   # Dask's comms that reach a scheduler of another process


def check_scheduler(address: str) -> None:
    """Refuse (SceneError, exit 2) a --scheduler that Dask cannot parse (no port, an unknown scheme such as http://),
    before any folder is made; an address nobody answers at fails when the run connects (exit 1, after 20 s)."""
    from distributed.comm import parse_address
    from distributed.comm.addressing import parse_host_port
    from distributed.comm.registry import get_backend

    expected = "expected a Dask scheduler address such as tcp://127.0.0.1:8786 (tcp, tls, ws or wss)"
    try:
        scheme, location = parse_address(address)
        if scheme not in NETWORK_SCHEMES:   # inproc: this process only; ucx: failed late without ucx-py
            raise ValueError(f"the scheme {scheme}:// is not one taichi_sph sends runs over")
        get_backend(scheme)
        host, port = parse_host_port(location)
        if not 0 < int(port) < 65536:
            raise ValueError(f"port {port} is not a TCP port (1 to 65535)")
    except ValueError as exc:
        raise SceneError(f"--scheduler {address!r}: {exc}; {expected}") from None


@dataclass(frozen=True)
class Selection:
    """Which runs a sweep computes (``--runs``; None: all) and the committed sweep folder whose finished runs
    ``--resume`` also reuses (None: only the staging folder's)."""

    only: frozenset[int] | None = None
    previous: Path | None = None


def run_sweep(scene: Scene, folder: Path, info: dict, run_one: Callable, resume: bool = False,
              quiet: bool = False, scheduler: str | None = None, select: Selection = Selection()) -> dict:
    """Run every combination (or those of ``select.only``) into folder/runs/<i>/ with ``run_one(scene, folder,
    info, quiet)`` (the runner's run_single) on the scene's executor; a failed run is recorded and the others go
    on; a run not selected and not finished is listed under ``skipped``."""
    combos = list(expand_sweep(scene))
    whole_hash = scene_hash(scene, info["arch"], info["precision"])   # of the sweep's scene; each run has its own
    runs, failures = [], []
    resumed: dict = {"reused": [], "recomputed": [], "skipped": [], "kept": [], "held": []}
    t0 = time.perf_counter()
    executor_plan(scene, len(combos), scheduler)   # a refusal before any run
    ran = False
    try:
        ex = _run_all(scene, combos, folder, info, run_one, resume, quiet, runs, failures, resumed, scheduler,
                      select)
        ran = True   # what fails from here (the fits, the study) fails after the runs
        metrics_resume = {}
        if resume:
            metrics_resume["resume"] = {k: resumed[k] for k in ("reused", "recomputed")}
            if resumed["held"]:
                metrics_resume["resume"]["held"] = resumed["held"]
                console.log(scene.name, f"resume: {len(resumed['held'])} finished runs this sweep no longer asks for "
                            f"(values no longer swept, or an earlier version of the scene) kept in {HELD}/", quiet)
            for r in resumed["recomputed"]:
                console.log(scene.name, f"resume: run {r['index']} (runs/{r['index']:03d}) recomputed: {r['reason']}",
                            quiet)
        if select.only is not None:
            metrics_resume["skipped"] = resumed["skipped"]
            if not resume:
                metrics_resume["kept"] = resumed["kept"]
                if resumed["kept"]:
                    console.log(scene.name, f"--runs: {len(resumed['kept'])} runs left out kept from {select.previous}"
                                " (finished, the same scene)", quiet)
                if resumed["held"]:
                    metrics_resume["held"] = resumed["held"]
                    console.log(scene.name, f"--runs: {len(resumed['held'])} finished runs of {select.previous} this "
                                "sweep no longer asks for (an earlier version of the scene, or values no longer swept) "
                                f"kept in {select.previous / HELD}/ (by scene hash; --resume reuses them when they "
                                "come back)", quiet)
            if resumed["skipped"]:
                console.log(scene.name, f"--runs: {len(resumed['skipped'])} of {len(combos)} runs not computed "
                            "(resume with --runs to add them)", quiet)
        metrics = {"name": scene.name, "status": "ok" if not failures else "failed",
                   "error": None if not failures else f"{len(failures)} of {len(combos)} runs failed", **info,
                   "scene": scene.model_dump(mode="json"), "scene_hash": whole_hash,
                   "timings": {"total": time.perf_counter() - t0}, "runs": runs, "failures": failures, **metrics_resume}
        metrics["fits"], unmade = compute_fits(scene.fits, runs)
        if unmade:
            metrics["fits_not_made"] = unmade
            for f in unmade:
                console.log(scene.name, f"warning: fit {f['what']} not made: {f['why']}", quiet)
        if ex.executor != "serial":
            metrics["executor"] = {"executor": ex.executor, "workers": ex.workers, "threads": ex.threads,
                                   "scheduler": ex.scheduler}
        if scene.study:
            from taichi_sph.studies.registry import run_study   # the studies pull in matplotlib: only when used

            metrics["study"] = run_study(scene.study, scene, runs, folder)
    except BaseException as exc:   # Ctrl-C, SIGTERM, a failing study: the staging folder says so, lists what finished
        where = " after the runs" if ran else f" at run {len(runs) + 1}/{len(combos)}"
        if isinstance(exc, StagingLost):   # no folder to write the record into
            raise
        write_failure(folder / "metrics.json", {
            "name": scene.name, "status": "failed", "error": f"{describe_failure(exc)}{where}",
            **info, "scene": scene.model_dump(mode="json"), "scene_hash": whole_hash,
            "timings": {"total": time.perf_counter() - t0}, "runs": runs, "failures": failures})
        raise
    return metrics


def finished_by_hash(previous: Path | None) -> dict[str, Path]:
    """scene hash -> folder of each finished run of a sweep folder, those it keeps in runs.held/ included (runs
    are found by what they computed, not by index: values added to a sweep's lists move the indices)."""
    found: dict[str, Path] = {}
    for done in sorted([*previous.glob("runs/*/metrics.json"), *previous.glob(f"{HELD}/*/metrics.json")])\
            if previous is not None else []:
        if done.parent.name.endswith(PART):   # a copy that a Ctrl-C cut short: its metrics may say ok
            continue
        try:
            m = json.loads(done.read_text())
        except (OSError, ValueError, UnicodeDecodeError):
            continue
        if isinstance(m, dict) and m.get("status") == "ok" and isinstance(m.get("scene_hash"), str):
            found.setdefault(m["scene_hash"], done.parent)
    return found


def _from_previous(task: RunTask, previous: Path | None, by_hash: dict[str, Path]) -> dict | None:
    """Carry a run of the committed sweep folder into the staging folder: a finished one with this run's scene
    hash, wherever it is (returned: reused), or the checkpoint of an unfinished run of the same index where the
    staging folder has nothing of that run (the run goes on from it if its stages accept the checkpoint's scene
    hash). None unless reused."""
    src = by_hash.get(scene_hash(task.scene, task.info["arch"], task.info["precision"]))
    if src is not None:
        old, why = _reusable(src / "metrics.json", task.scene, task.info)
        if why is None:
            if task.run_dir.exists():
                ownership.remove(task.run_dir, ownership.protected_paths())
            _copy_run(src, task.run_dir)
            return _adopt(task, old)
    same = previous / "runs" / task.run_dir.name if previous is not None else None
    if same is not None and (same / "checkpoint").is_dir() and not task.run_dir.exists():
        _copy_run(same, task.run_dir)
    return None


HELD = ownership.SWEEP_DIRS[1]   # finished runs of a sweep folder that no index holds now (named by scene hash)
PART = ".part"                   # a run folder being copied (:func:`_copy_run`); never a finished run


def _hold_runs(folder: Path, wanted: list[str], previous: Path | None) -> tuple[dict[str, Path], dict[int, str]]:
    """Keep every finished run that is not at its index in the new sweep in folder/runs.held/<hash>: a staging
    run is moved there, a committed one (of ``previous``, whose folder the commit replaces) copied; a run of a
    value no longer swept is thereby kept for the day it comes back (docs/studies.md). Returns hash -> held
    folder, for :func:`_from_previous` to find runs whose index moved, and index -> hash of the staging runs
    moved away from an index (for the reason it is recomputed)."""
    held = folder / HELD
    moved: dict[int, str] = {}
    for index_dir in sorted((folder / "runs").glob("[0-9]*")) if (folder / "runs").is_dir() else []:
        h = _finished_hash(index_dir) or _unfinished_hash(index_dir)   # a checkpoint is held as a result is
        index = int(index_dir.name) if index_dir.name.isdigit() else -1
        if h is None or (0 <= index < len(wanted) and wanted[index] == h):
            continue
        held.mkdir(exist_ok=True)
        moved[index] = h
        if (held / h).exists() and _unfinished_hash(held / h) == h and _finished_hash(index_dir) == h:
            ownership.remove(held / h, ownership.protected_paths())   # a finished run over a checkpoint of its scene
        if (held / h).exists():   # the same scene twice: one copy is enough
            ownership.remove(index_dir, ownership.protected_paths())
        else:
            os.replace(index_dir, held / h)
    if previous is not None and previous.resolve() != folder.resolve():
        for h, src in finished_by_hash(previous).items():
            at = _index_of(src)
            if not (held / h).exists() and not (at is not None and at < len(wanted) and wanted[at] == h
                                                   and _finished_hash(folder / "runs" / src.name) == h):
                held.mkdir(exist_ok=True)
                _copy_run(src, held / h)
            if at is not None and at < len(wanted) and wanted[at] != h:   # the committed run of an index whose
                moved.setdefault(at, h)                                     # scene changed: why it is recomputed
    for part in sorted(held.glob(f"*{PART}")) if held.is_dir() else []:   # copies cut short by an interruption
        ownership.remove(part, ownership.protected_paths())
    found = {p.name: p for p in sorted(held.iterdir()) if (p / "metrics.json").is_file()} if held.is_dir() else {}
    return found, moved


def _hold_others(folder: Path, wanted: set[str], by_hash: dict[str, Path]) -> None:
    """--runs without --resume: copy each finished run of the committed sweep (``by_hash``: its runs/ and runs.held/)
    whose scene hash no combination of this sweep has (an earlier version of the scene, a value no longer swept)
    into folder/runs.held/<hash>, as --resume does, so that the commit does not delete it with the old folder (docs/
    studies.md); a run of a hash this sweep has is kept at its index, or computed again there."""
    for h, src in sorted(by_hash.items()):
        if h not in wanted and not (folder / HELD / h).exists():
            (folder / HELD).mkdir(exist_ok=True)
            _copy_run(src, folder / HELD / h)


def _finished_hash(run_dir: Path) -> str | None:
    """The scene hash of a finished run's folder, else None."""
    try:
        m = json.loads((run_dir / "metrics.json").read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    h = m.get("scene_hash") if isinstance(m, dict) and m.get("status") == "ok" else None
    return h if isinstance(h, str) else None


def _unfinished_hash(run_dir: Path) -> str | None:
    """The scene hash of an unfinished run's folder that holds a checkpoint (its failure record names the hash), else
    None: its computed time is kept with it when a list edit moves its index (:func:`_hold_runs`)."""
    if not (run_dir / "checkpoint").is_dir():
        return None
    try:
        m = json.loads((run_dir / "metrics.json").read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    h = m.get("scene_hash") if isinstance(m, dict) and m.get("status") != "ok" else None
    return h if isinstance(h, str) else None


def _resume_held(held: Path, run_dir: Path, want: str) -> bool:
    """Move the held unfinished run of hash ``want`` (its checkpoint) to ``run_dir``, where nothing of it is; whether
    one was moved (the run then goes on from its checkpoint, where the stages accept it)."""
    src = held / want
    if run_dir.exists() or not src.is_dir() or _unfinished_hash(src) != want:
        return False
    run_dir.parent.mkdir(exist_ok=True)
    os.replace(src, run_dir)
    return True


def _index_of(run_dir: Path) -> int | None:
    return int(run_dir.name) if run_dir.parent.name == "runs" and run_dir.name.isdigit() else None


def _adopt(task: RunTask, old: dict) -> dict:
    """A reused run's metrics as this sweep names it: its params (a key swept now, at the value the run had as
    its default, was not in them) and its folder (it may come from another index); rewritten if they changed."""
    new = dict(old, params=task.params, folder=str(task.run_dir.relative_to(task.folder)))
    if new != old:
        write_json(task.run_dir / "metrics.json", new)
    return new


def _copy_run(src: Path, dst: Path) -> None:
    """Copy a run folder whole or not at all (a Ctrl-C midway leaves no half run that looks finished)."""
    part = dst.with_name(dst.name + PART)
    if part.exists():
        ownership.remove(part, ownership.protected_paths())
    shutil.copytree(src, part, symlinks=True)
    os.replace(part, dst)


def _run_all(scene: Scene, combos: list, folder: Path, info: dict, run_one: Callable, resume: bool, quiet: bool,
             runs: list, failures: list, resumed: dict, scheduler: str | None = None, select: Selection = Selection()):
    """The loop of :func:`run_sweep`: appends each run's metrics to ``runs`` (failures also to ``failures``;
    with ``resume``, the finished runs reused (from the staging folder, else from ``select.previous``) and the
    ones recomputed, with the reason, to ``resumed``; the runs left out by ``select.only`` to its ``skipped``),
    in the order of the combinations whatever order they finish in; returns the executor plan."""
    done_runs: dict[int, dict] = {}
    tasks = []
    keep_left_out = select.only is not None   # --runs: a run left out keeps its finished result (docs/studies.md)
    by_hash = finished_by_hash(select.previous) if resume or keep_left_out else {}
    wanted = [scene_hash(sub, info["arch"], info["precision"]) for _, sub in combos] if resume else []
    moved: dict[int, str] = {}
    if resume:   # finished runs found by hash wherever they are, before any index is emptied; none is lost
        found, moved = _hold_runs(folder, wanted, select.previous)
        by_hash = {**by_hash, **found}
    elif keep_left_out:   # --runs without --resume: a finished run of DIR that no run of this sweep has is held too
        _hold_others(folder, {scene_hash(sub, info["arch"], info["precision"]) for _, sub in combos}, by_hash)
    for index, (params, sub) in enumerate(combos):
        task = RunTask(index, len(combos), params, absolute_paths(sub), folder, info, quiet, run_one)
        done = task.run_dir / "metrics.json"
        why = None
        if index in moved and moved[index] not in wanted:   # its finished run, of a scene no index has: held
            why = (f"{OTHER_SCENE[0]} (hash {moved[index]}, this scene {wanted[index]}; its run is kept in "
                   f"{HELD}/{moved[index]})")
        if resume and done.is_file():
            old, why = _reusable(done, sub, info)
            if why is None:
                done_runs[index] = _adopt(task, old)
                resumed["reused"].append(index)
                continue
            if why.startswith(OTHER_SCENE):   # no file of another scene's run may stay beside the new one
                ownership.remove(task.run_dir, ownership.protected_paths())
        if resume and (old := _from_previous(task, select.previous, by_hash)) is not None:
            done_runs[index] = old
            resumed["reused"].append(index)
            continue
        if resume and _resume_held(folder / HELD, task.run_dir, wanted[index]):
            console.log(scene.name, f"run {index + 1}/{len(combos)}: its checkpoint, held from another index, "
                        "moved back", quiet)
        if select.only is not None and index not in select.only:
            if not resume and (old := _from_previous(task, select.previous, by_hash)) is not None:
                done_runs[index] = old   # finished in DIR with this scene: kept, not dropped with the old DIR
                resumed["kept"].append(index)
                continue
            resumed["skipped"].append(index)   # its folder (a checkpoint of this scene) stays for a later --runs
            continue
        if why is not None:
            resumed["recomputed"].append({"index": index, "params": params, "reason": why})
        tasks.append(task)
    if resume and (folder / "runs").is_dir():   # runs of a sweep that had more combinations
        keep = {t.run_dir for t in tasks} | {folder / "runs" / f"{i:03d}" for i in [*done_runs, *resumed["skipped"]]}
        for stale in sorted(set((folder / "runs").iterdir()) - keep):
            ownership.remove(stale, ownership.protected_paths())
    held = folder / HELD
    if held.is_dir():   # a held run now at an index is there twice: the index keeps it
        for index in done_runs:
            h = _finished_hash(folder / "runs" / f"{index:03d}")
            if h is not None and (held / h).exists():
                ownership.remove(held / h, ownership.protected_paths())
        resumed["held"] = sorted(p.name for p in held.iterdir())
        if not resumed["held"]:
            held.rmdir()
    ex = executor_plan(scene, len(tasks), scheduler)
    if not tasks:   # every run reused (or left out): no worker starts, and metrics.json says so
        ex = dataclasses.replace(ex, workers=0, threads=0, reason="no run to compute")
    elif ex.executor != "serial":
        console.log(scene.name, f"{len(tasks)} runs on {ex.executor}: {ex.reason}", quiet)

    def gather():
        runs[:] = [done_runs[k] for k in sorted(done_runs)]
        failures[:] = [{"index": k, "params": combos[k][0], "error": done_runs[k].get("error")}
                       for k in sorted(done_runs) if done_runs[k].get("status") != "ok"]

    try:
        for k, m, error in map_tasks(run_task, tasks, ex, lambda msg: console.log(scene.name, msg, quiet)):
            task = tasks[k]
            if error is None and m.get("status") == "ok" and not (task.run_dir / "metrics.json").is_file():
                error = RuntimeError(f"its result came back, but {task.run_dir} holds no metrics.json: not this "
                                     "sweep's run")   # a result that belongs to another folder is never adopted
            if error is not None:   # the task itself failed (a worker died, a result that did not come back)
                m = {"status": "failed", "error": f"{type(error).__name__}: {error}", "params": task.params,
                     "folder": str(task.run_dir.relative_to(folder))}
            done_runs[task.index] = m
            if m["status"] != "ok":
                console.log(scene.name, f"run {task.index + 1}/{len(combos)} failed: {m.get('error')}", quiet)
            elif ex.executor != "serial":
                console.log(scene.name, f"run {task.index + 1}/{len(combos)} {m['status']}", quiet)
            ownership.check_staging(folder, f"after run {task.index + 1} of {len(combos)}")
    finally:
        gather()
    return ex
