"""The command line: ``taichi-sph run SCENE.yaml`` and ``taichi-sph validate SCENE.yaml`` (docs/conventions.md §5).

Exit status: 0 success; 2 anything refused before the first stage computes (bad scene, bad arguments,
bad cloud, an output path the package does not own, a target another run is writing, over the memory
or step budget, a step beyond its stability bound); 1 a failure during the run; 130 Ctrl-C (SIGINT),
143 SIGTERM. Results go to stdout; progress, logs, refusals and Taichi's own output go to stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import math
import os
import signal
import sys
from dataclasses import dataclass
from pathlib import Path

MAX_MESSAGE = 800   # a refusal is cut to this many characters (adversarial scenes make long ones)
MAX_LINE = 600      # each line to this many (the package's own longest refusal, the stability bound, is ~380)

RESUME_HELP = ("keep DIR.staging of an interrupted run; for a sweep, reuse each finished run whose whole "
               "resolved scene (cloud file contents, arch and precision included) hashes the same; every other run "
               "is recomputed and report.md says why. An interrupted run (single or in a sweep) goes on from its last "
               "checkpoint (relax.checkpoint_every, advect.checkpoint_every; docs/studies.md)")
FORCE_HELP = ("replace --out even if it is not a run folder of taichi_sph (a folder with other files, a file, a "
              "symlink); never a folder that contains the current folder, the home folder, the scene file or its "
              "input files")


def _parser() -> argparse.ArgumentParser:
    from taichi_sph import __version__
    from taichi_sph.config import KERNEL_SUPPORT, KernelConfig, StokesConfig

    kernel, stokes = KernelConfig(), StokesConfig()

    p = argparse.ArgumentParser(prog="taichi-sph", description="Meshless (SPH) clouds and operators on Taichi.")
    p.add_argument("--version", action="version", version=f"taichi-sph {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a scene (outputs in outputs/<name>/ unless --out)")
    run.add_argument("scene", type=Path)
    run.add_argument("--out", type=Path, default=None,
                     help="the run folder itself (DIR/metrics.json); replaced only if absent, empty or a run folder")
    run.add_argument("--arch", choices=["auto", "cpu", "cuda", "vulkan"], default=None)
    run.add_argument("--precision", choices=["f32", "f64"], default=None)
    run.add_argument("--resume", action="store_true", help=RESUME_HELP)
    run.add_argument("--force", action="store_true", help=FORCE_HELP)
    run.add_argument("--quiet", action="store_true", help="no progress output (and no Taichi banner)")
    run.add_argument("--scheduler", default=None, metavar="ADDRESS",
                     help="for a sweep: send its runs to this dask.distributed scheduler (tcp://host:8786); "
                          "implies sweep.executor: dask (docs/studies.md)")
    run.add_argument("--executor", choices=["serial", "processes", "dask"], default=None,
                     help="for a sweep: where its runs execute, overriding the scene's sweep.executor")
    run.add_argument("--runs", default=None, metavar="INDICES",
                     help="for a sweep: compute only these runs (indices of runs/<index>/, e.g. 0-5,12); the others "
                          "are reused where finished (with --resume) and listed as skipped otherwise")
    dia = sub.add_parser("diagnose", help="the Stokes default of any cloud file (.npz, .csv/.txt/.xyz, .vtu/.vtk/.ply, "
                                          "PySPH .hdf5/.npz): table, metrics.json, map PNG, cloud.vtu")
    dia.add_argument("file", type=Path)
    dia.add_argument("--kernel", choices=list(KERNEL_SUPPORT), default=kernel.name)
    size = dia.add_mutually_exclusive_group()
    size.add_argument("--h-factor", type=float, default=None,
                      help=f"h = F dx, dx = (mean V)^(1/d) (default {kernel.h_factor:g})")
    size.add_argument("--h", type=float, default=None, help="an absolute smoothing length")
    dia.add_argument("--gradient", default=",".join(stokes.gradients), help="comma-separated gradients (class, r0, r1)")
    dia.add_argument("--out", type=Path, default=None, help="the run folder (default outputs/diagnose_<stem>)")
    for flag in ("--arch", "--precision"):
        dia.add_argument(flag, default=None, choices=["auto", "cpu", "cuda", "vulkan"] if flag == "--arch"
                         else ["f32", "f64"])
    dia.add_argument("--force", action="store_true", help=FORCE_HELP)
    dia.add_argument("--vtk", action=argparse.BooleanOptionalAction, default=True,
                     help="write cloud.vtu (the cloud and its |grad*1|: 55-65 bytes a node; --no-vtk: none)")
    dia.add_argument("--quiet", action="store_true", help="no Taichi banner")
    val = sub.add_parser("validate", help="static checks of a scene (keys, cloud file, name, relax.cache_dir, memory "
                                          "and step budgets), without starting Taichi")
    val.add_argument("scene", type=Path, nargs="+")
    return p


def capped(text: str) -> str:
    """A message cut to a few hundred characters (each line to MAX_LINE)."""
    lines = [ln if len(ln) <= MAX_LINE else ln[:MAX_LINE - 3] + "..." for ln in str(text).splitlines()]
    out = "\n".join(lines)
    return out if len(out) <= MAX_MESSAGE else out[:MAX_MESSAGE - 30].rstrip() + "\n... (message cut)"


@contextlib.contextmanager
def _stdout_to_stderr(quiet: bool):
    """While a run works, everything written to stdout (Taichi's banner, backend warnings from C++) goes to
    stderr; under --quiet Taichi's banner is not printed at all."""
    quiet_env = {"ENABLE_TAICHI_HEADER_PRINT": "False", "TI_LOG_LEVEL": "error"} if quiet else {}
    saved_env = {k: os.environ.get(k) for k in quiet_env}
    os.environ.update({k: v for k, v in quiet_env.items() if saved_env[k] is None})
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:   # no file descriptor 1: nothing to redirect
        saved = None
    if saved is not None:
        os.dup2(2, 1)
    real = sys.stdout
    sink = open(os.devnull, "w") if quiet else None   # Taichi's Python-level prints ("Starting on arch")
    sys.stdout = sink or sys.stderr
    try:
        yield
    finally:
        sys.stderr.flush()
        sys.stdout = real
        if sink is not None:
            sink.close()
        if saved is not None:
            os.dup2(saved, 1)
            os.close(saved)
        for k, v in saved_env.items():
            if v is None:
                os.environ.pop(k, None)


def _validate(paths: list[Path]) -> int:
    from taichi_sph.errors import SceneError
    from taichi_sph.app import budget, ownership
    from taichi_sph.studies.registry import check_study
    from taichi_sph.app.scene import expand_sweep, load_scene

    status = 0
    for path in paths:
        try:
            scene = load_scene(path)
            if scene.study:   # known by name without Taichi; a velocity field's name is checked at run start
                check_study(scene.study, expand_sweep(scene) if scene.sweep else ())
            est = budget.check_scene(scene, expand_sweep(scene) if scene.sweep else ())
            _check_walls(scene)
            ownership.check_cache_dirs(scene, ownership.protected_paths(scene))
        except SceneError as exc:
            print(f"{path}: invalid\n{capped(exc)}", file=sys.stderr)
            status = 2
            continue
        print(f"{path}: ok ({scene.name}: stages {', '.join(scene.stages()) or 'cloud only'}"
              f"{', sweep' if scene.sweep else ''}; memory {est.summary()})")
    return status


def _check_walls(scene) -> None:
    """The run's refusal of relax/diffusion on a cloud without fixed nodes, for every run of the scene."""
    from taichi_sph.app.scene import expand_sweep
    from taichi_sph.core.build import check_walls

    if not scene.sweep:
        return check_walls(scene.cloud, scene.dim, scene.stages())
    for params, sub in expand_sweep(scene):
        label = ", ".join(f"{k}={v}" for k, v in params.items())
        check_walls(sub.cloud, sub.dim, sub.stages(), f"sweep[{label}]: ")


def main(argv: list[str] | None = None, console: bool = False) -> int:
    """Entry point of the console script; returns the exit status. ``console``: once a run or diagnosis has
    committed its folder, SIGINT and SIGTERM are ignored to the end of the process (:func:`console_main`)."""
    args = _parser().parse_args(argv)
    try:
        os.getcwd()
    except FileNotFoundError:   # every relative path, and the checks that never replace the current folder, need it
        print("error: the current folder was removed: change to a folder that exists", file=sys.stderr)
        return 2
    try:
        if args.command == "validate":
            return _validate(args.scene)
        if args.command == "diagnose":
            return _finished(_diagnose(args), console)
        return _finished(_run(args), console)
    except KeyboardInterrupt as exc:   # before or after the run proper (the run reports its own)
        sigterm = bool(exc.args) and exc.args[0] == "SIGTERM"
        print(f"interrupted ({'SIGTERM' if sigterm else 'Ctrl-C'})", file=sys.stderr)
        return 143 if sigterm else 130


def _diagnose(args) -> "int | Committed":
    from taichi_sph.errors import SceneError

    gradients = tuple(g.strip() for g in args.gradient.split(",") if g.strip())
    why = [f"{flag}: expected a positive finite number (got {v:g})" for flag, v in
           (("--h-factor", args.h_factor), ("--h", args.h)) if v is not None and not 0 < v < math.inf]
    if not gradients or set(gradients) - {"class", "r0", "r1"}:
        why.append(f"--gradient: expected comma-separated gradients of class, r0, r1 (got {args.gradient!r})")
    if why:
        print(f"error: {why[0]}", file=sys.stderr)
        return 2
    with _stdout_to_stderr(args.quiet):
        from taichi_sph.app import diagnose

        try:
            metrics = diagnose.run(args.file, args.out, args.kernel, args.h_factor, args.h, gradients, args.arch,
                                   args.precision, args.force, args.quiet, vtk=args.vtk)
        except SceneError as exc:   # the reader's messages begin with the scene key cloud.path, which diagnose lacks
            print(f"error: {capped(str(exc).removeprefix('cloud.path: '))}", file=sys.stderr)
            return 2
        except Exception as exc:  # noqa: BLE001 - a failure while diagnosing: exit 1 with the reason, as run does
            print(f"error during the diagnosis: {capped(f'{type(exc).__name__}: {exc}')}\n(the "
                  "earlier output is untouched; nothing of this diagnosis was kept)", file=sys.stderr)
            return 1
    return Committed(tuple(f"note: {note}" for note in metrics["notes"]) + (diagnose.format_table(metrics),
                                                                             f"-> {metrics['folder']}"))


def _run(args) -> "int | Committed":
    from taichi_sph.errors import SceneError, StagingLost
    from taichi_sph.app.scene import load_scene

    try:
        scene = load_scene(args.scene)
    except SceneError as exc:
        text = str(exc) if str(exc).startswith(str(args.scene)) else f"{args.scene}: {exc}"
        print(f"error: {capped(text)}", file=sys.stderr)
        return 2
    if args.executor is not None:
        if not scene.sweep:
            print(f"error: --executor {args.executor}: places the runs of a sweep, but the scene is not a sweep",
                  file=sys.stderr)
            return 2
        scene.use_executor(args.executor)
    if args.scheduler is not None and (not scene.sweep or scene.executor in ("serial", "processes")):
        why = "the scene is not a sweep" if not scene.sweep else f"--executor {args.executor} says otherwise" \
            if args.executor is not None else f"the scene says sweep.executor: {scene.executor}"
        print(f"error: --scheduler sends the runs of a sweep to Dask, but {why}", file=sys.stderr)
        return 2
    with _stdout_to_stderr(args.quiet):
        from taichi_sph.app.runner import destination, run_scene

        staging = _staging_of(destination(scene, args.out))   # now: the current folder may be removed during the run
        try:
            metrics = run_scene(scene, out=args.out, arch=args.arch, precision=args.precision, resume=args.resume,
                                quiet=args.quiet, force=args.force, scheduler=args.scheduler, runs=args.runs)
        except SceneError as exc:
            print(f"error: {capped(exc)}", file=sys.stderr)
            return 2
        except KeyboardInterrupt as exc:
            sigterm = bool(exc.args) and exc.args[0] == "SIGTERM"
            print(f"interrupted ({'SIGTERM' if sigterm else 'Ctrl-C'}): the earlier output folder is untouched; "
                  f"{_what_is_kept(staging, 'the staging folder holds what finished')}", file=sys.stderr)
            return 143 if sigterm else 130
        except Exception as exc:  # noqa: BLE001 - any failure during the run: exit 1 with the reason
            full = isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)
            print(f"error during the run: {capped(f'{type(exc).__name__}: {exc}')}\n("
                  f"{'the disk of --out is full: free space there or choose another --out; ' if full else ''}"
                  "the earlier output is untouched" + ("" if isinstance(exc, StagingLost) else "; " + _what_is_kept(
                      staging, 'metrics.json in the staging folder records what finished')) + ")",
                  file=sys.stderr)
            return 1
    return Committed((f"{scene.name}: {metrics['status']} in {metrics['timings'].get('total', 0):.2f} s -> "
                      f"{metrics['folder']}",))


def _staging_of(dest: Path) -> Path | None:
    """The absolute staging folder of ``dest`` (None if the current folder is already gone, or for ``/``, which the
    run refuses)."""
    from taichi_sph.app.ownership import staging_path

    with contextlib.suppress(OSError, ValueError):
        return staging_path(dest)
    return None


def _what_is_kept(staging: Path | None, kept: str) -> str:
    """``kept`` if the run's staging folder has its metrics.json, what a sweep's finished runs there are, else that the
    run wrote none (it failed first)."""
    with contextlib.suppress(OSError):
        if staging is not None and (staging / "metrics.json").is_file():
            return kept
        runs = sorted(staging.glob("runs/*/metrics.json")) if staging is not None else []
        if runs:   # a sweep stopped before its own record (a full disk): its runs' records are there for --resume
            return (f"the staging folder {staging} holds the records of {len(runs)} runs, which --resume reuses where "
                    "they finished")
    return "the run left no staging folder with a record (it stopped before writing one)"


def console_main() -> int:
    """The console script: :func:`main` with ``console``; output piped into a reader that stops early (``| head``)
    ends the output quietly, as for other command-line tools."""
    try:
        status = main(console=True)
        sys.stdout.flush()
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())   # Python's final flush must not fail again
        return 141   # 128 + SIGPIPE, what a shell reports for a tool stopped by a closed pipe
    return status


def _finished(status, console: bool) -> int:
    """The status of a run or diagnosis, its output committed when ``status`` is a :class:`Committed`: a signal
    from then on (the report, the interpreter's and Taichi's shutdown, a second or so) is ignored in the console,
    where it would turn an ok run's status into 130/143."""
    if console and isinstance(status, Committed):
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, signal.SIG_IGN)
    if isinstance(status, Committed):
        status.report()
        return 0
    return status


@dataclass(frozen=True)
class Committed:
    """A run or diagnosis whose folder is in place, and what it prints."""

    lines: tuple[str, ...]

    def report(self) -> None:
        for line in self.lines:
            print(line)


if __name__ == "__main__":
    sys.exit(console_main())
