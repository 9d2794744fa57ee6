"""The command line: ``taichi-sph run SCENE.yaml`` and ``taichi-sph validate SCENE.yaml`` (docs/conventions.md §5).

Exit status: 0 success; 2 anything refused before the first stage computes (bad scene, bad
arguments, bad cloud, a step beyond its stability bound); 1 a failure during the run.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="taichi-sph", description="Meshless (SPH) clouds and operators on Taichi.")
    sub = p.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a scene (outputs in outputs/<name>/ unless --out)")
    run.add_argument("scene", type=Path)
    run.add_argument("--out", type=Path, default=None, help="the run folder itself (DIR/metrics.json)")
    run.add_argument("--arch", choices=["auto", "cpu", "cuda", "vulkan"], default=None)
    run.add_argument("--precision", choices=["f32", "f64"], default=None)
    run.add_argument("--resume", action="store_true", help="reuse finished runs / checkpoints of an interrupted run")
    run.add_argument("--quiet", action="store_true", help="no progress output")
    val = sub.add_parser("validate", help="static checks of a scene, without starting Taichi")
    val.add_argument("scene", type=Path, nargs="+")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; returns the exit status."""
    args = _parser().parse_args(argv)
    from taichi_sph.errors import SceneError
    from taichi_sph.app.scene import load_scene

    if args.command == "validate":
        status = 0
        for path in args.scene:
            try:
                scene = load_scene(path)
            except SceneError as exc:
                print(f"{path}: invalid\n{exc}", file=sys.stderr)
                status = 2
                continue
            print(f"{path}: ok ({scene.name}: stages {', '.join(scene.stages()) or 'cloud only'}"
                  f"{', sweep' if scene.sweep else ''})")
        return status
    try:
        scene = load_scene(args.scene)
    except SceneError as exc:
        print(f"error: {args.scene}: {exc}", file=sys.stderr)
        return 2
    from taichi_sph.app.runner import run_scene

    try:
        metrics = run_scene(scene, out=args.out, arch=args.arch, precision=args.precision, resume=args.resume,
                            quiet=args.quiet)
    except SceneError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        print(f"interrupted ({exc.args[0] if exc.args else 'Ctrl-C'}): the earlier output folder is untouched; "
              "the staging folder holds what finished", file=sys.stderr)
        return 1
    except Exception as exc:  # noqa: BLE001 - any failure during the run: exit 1 with the reason
        print(f"error during the run: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    print(f"{scene.name}: {metrics['status']} in {metrics['timings'].get('total', 0):.2f} s -> {metrics['folder']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
