"""Carry the full gamma-h study (scenes/gamma_sweep.yaml) across sessions (docs/studies.md).

    python tools/collect_gamma_sweep.py collect --out /work/gamma_sweep_out
        copies every finished run's metrics.json (OUT/runs/<i>/ or OUT.staging/runs/<i>/) into
        docs/data/gamma_sweep/runs/<i>/metrics.json and prints the fitted exponents so far;
    python tools/collect_gamma_sweep.py seed --out /work/gamma_sweep_out
        copies the committed ones into OUT.staging/runs/<i>/ where that run has not finished, so that
        ``taichi-sph run scenes/gamma_sweep.yaml --out OUT --resume`` reuses them (by scene hash, as any
        finished run) and computes only the rest; a run whose scene differs from today's only by keys added
        since with a null value gets today's hash (``scene_hash_as_run`` keeps the old one), any other
        difference (or another package version) leaves it to be recomputed; the runs already finished in
        OUT.staging are re-stamped the same way (e.g. after scene_hash stopped hashing null-valued keys);
    python tools/collect_gamma_sweep.py fits
        prints the fits of the committed runs alone.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "docs" / "data" / "gamma_sweep" / "runs"   # --data DIR: DIR/runs instead
SCENE = ROOT / "scenes" / "gamma_sweep.yaml"


def _ok(path: Path) -> dict | None:
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return m if isinstance(m, dict) and m.get("status") == "ok" else None


def finished(out: Path) -> dict[str, Path]:
    """run index (folder name) -> the metrics.json of each finished run under OUT or OUT.staging."""
    found: dict[str, Path] = {}
    for base in (out.with_name(out.name + ".staging"), out):   # a committed sweep wins over its staging folder
        for f in sorted((base / "runs").glob("*/metrics.json")):
            if _ok(f) is not None:
                found[f.parent.name] = f
    return found


def collect(out: Path) -> int:
    n = 0
    for name, f in finished(out).items():
        dst = DATA / name / "metrics.json"
        if not dst.is_file() or dst.read_bytes() != f.read_bytes():
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(f, dst)
            n += 1
    print(f"{n} new or changed runs copied into {DATA}")
    return n


def _same_up_to_new_nulls(old, new) -> bool:
    """The scene a run was made with equals this one, but for keys added since whose value is null."""
    if isinstance(old, dict) and isinstance(new, dict):
        return all(k in new and _same_up_to_new_nulls(v, new[k]) for k, v in old.items()) and \
            all(new[k] is None for k in new.keys() - old.keys())
    return old == new


def restamp(m: dict, sub) -> dict | None:
    """A committed run's metrics with the scene hash this package gives its scene, if only null keys were added
    to the scene since it ran (the package version must be the same); None otherwise (it is recomputed).
    ``scene_hash_as_run`` keeps the hash it was written with."""
    from taichi_sph import __version__
    from taichi_sph.app.scene import scene_hash, without_unhashed as hashed   # keys that change no result left out

    if m.get("versions", {}).get("taichi_sph") != __version__ or not isinstance(m.get("scene"), dict) or \
            not _same_up_to_new_nulls(hashed(m["scene"]), hashed(sub.model_dump(mode="json"))):
        return None
    want = scene_hash(sub, m["arch"], m["precision"])
    if want == m.get("scene_hash"):
        return m
    return dict(m, scene_hash=want, scene_hash_as_run=m.get("scene_hash_as_run", m.get("scene_hash")))


def seed(out: Path) -> int:
    from taichi_sph.app import ownership
    from taichi_sph.app.output import write_json
    from taichi_sph.app.scene import expand_sweep, load_scene

    subs = [sub for _, sub in expand_sweep(load_scene(SCENE))]

    staging = out.with_name(out.name + ".staging")
    if staging.exists() and not ownership.is_run_folder(staging):
        sys.exit(f"{staging} exists and is not a run folder of taichi_sph; not seeding it")
    staging.mkdir(parents=True, exist_ok=True)
    if not (staging / ownership.MARKER).is_file():
        ownership.write_marker(staging, None)
    n = skipped = 0
    for src in sorted(DATA.glob("*/metrics.json")):
        dst = staging / "runs" / src.parent.name / "metrics.json"
        m = _ok(src)
        if m is None or _ok(dst) is not None:
            continue
        m = restamp(m, subs[int(src.parent.name)])
        if m is None:
            skipped += 1
            continue
        dst.parent.mkdir(parents=True, exist_ok=True)   # write_json makes the file's own folder only
        write_json(dst, m)
        shutil.rmtree(dst.parent / "checkpoint", ignore_errors=True)   # the run is done: no half of it to go on from
        n += 1
    restamped = 0
    for dst in sorted(staging.glob("runs/*/metrics.json")):   # finished in the staging folder under an older hash rule
        m = _ok(dst)
        if m is None or not dst.parent.name.isdigit() or int(dst.parent.name) >= len(subs):
            continue
        new = restamp(m, subs[int(dst.parent.name)])
        if new is not None and new is not m:
            write_json(dst, new)
            restamped += 1
    print(f"{n} committed runs seeded into {staging}" + (f"; {skipped} made with another scene or version "
                                                          "(recomputed)" if skipped else "") +
          (f"; {restamped} finished runs there given today's scene hash" if restamped else ""))
    return n


def fits() -> None:
    from taichi_sph.app.scene import expand_sweep, load_scene
    from taichi_sph.app.sweep import compute_fits

    scene = load_scene(SCENE)
    total = sum(1 for _ in expand_sweep(scene))
    runs = [m for m in (_ok(f) for f in sorted(DATA.glob("*/metrics.json"))) if m is not None]
    print(f"{len(runs)} of {total} runs finished")
    for m in runs:
        a = m["advect"]
        print(f"  {m['folder']}: gamma {a['gamma']:<6g} N {m['cloud']['n_interior']:<6d} s {a['stokes_time_average']:.4g} "
              f"wall {m['timings']['total']:.0f} s")
    made, not_made = compute_fits(scene.fits, runs)
    for f in not_made:
        print(f"  {f['what']}: not made: {f['why']}")
    for f in made:
        by = ", ".join(f"{k}={v}" for k, v in f["by"].items())
        value = f["value"] if isinstance(f["value"], list) else [f["value"]]
        exps = ", ".join(f"{x} ^ {v:.3f}" for x, v in zip(f["x"], value))
        print(f"  {f['what']}{' (' + by + ')' if by else ''}: {exps}  ({len(f['data']['y'])} runs)")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("action", choices=["collect", "seed", "fits"])
    p.add_argument("--out", type=Path, default=Path("/work/gamma_sweep_out"), help="the sweep's --out folder")
    p.add_argument("--data", type=Path, default=None, help="the committed runs (default docs/data/gamma_sweep)")
    args = p.parse_args()
    if args.data is not None:
        global DATA
        DATA = args.data.resolve() / "runs"
    if args.action == "collect":
        collect(args.out)
    elif args.action == "seed":
        seed(args.out)
    fits()


if __name__ == "__main__":
    main()
