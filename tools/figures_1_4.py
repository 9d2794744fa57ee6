"""Figures 1-4 of the paper (docs/images/relax_halton_2500.png) from a run of scenes/relax_halton_2500.yaml.

    taichi-sph run scenes/relax_halton_2500.yaml --out OUT
    python tools/figures_1_4.py OUT                       # writes docs/images/relax_halton_2500.png

Four panels: the Halton cloud coloured by |grad^class* 1|, then the clouds FIRE relaxed for class, r0 and r1, each
coloured by the Stokes default of its own gradient. The values are recomputed from each run's relaxed_cloud.npz
(the scene's kernel and h); the titles give their mean and max over the moving nodes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "images" / "relax_halton_2500.png"


def stokes(arrays, scene: dict, gradient: str) -> np.ndarray:
    """|grad*_i 1| per node for ``gradient`` on the cloud ``arrays`` (the scene's kernel and h factor)."""
    from taichi_sph.core.cloud import Cloud
    from taichi_sph.operators import Operators

    kernel = scene["kernel"]
    cloud = Cloud(arrays, kernel=kernel["name"], h=kernel["h_factor"] * arrays.dx)
    cloud.rebuild()
    return np.linalg.norm(Operators(cloud).stokes_default(gradient), axis=1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="the --out folder of a run of scenes/relax_halton_2500.yaml")
    ap.add_argument("--image", type=Path, default=OUT,
                    help="where to write (default: the repository's figure; any other existing file is refused)")
    args = ap.parse_args(argv)
    if args.image.exists() and args.image.resolve() != OUT.resolve():
        print(f"figures_1_4: --image {args.image} already exists; refusing to overwrite it", file=sys.stderr)
        return 2

    from taichi_sph import runtime
    from taichi_sph.core.build import load_cloud

    runtime.init("cpu", "f64", quiet=True)
    runs = {}
    for metrics in sorted(args.out.glob("runs/*/metrics.json")):
        m = json.loads(metrics.read_text())
        relax = m.get("relax") or {}
        if m.get("status") == "ok" and relax.get("method") == "fire":
            runs[relax["gradient"]] = (metrics.parent / "relaxed_cloud.npz", m["scene"])
    missing = [g for g in ("class", "r0", "r1") if g not in runs]
    if missing:
        print(f"figures_1_4: {args.out} has no finished FIRE run for {', '.join(missing)}", file=sys.stderr)
        return 2

    from taichi_sph.core.layouts import make_cloud
    from taichi_sph.viz.relax import plot_relax_panels

    path, scene = runs["class"]
    c = scene["cloud"]
    relaxed = load_cloud(path)
    if c.get("layout") != "halton" or c.get("n") != int((~relaxed.fixed).sum()):
        print(f"figures_1_4: {args.out} is not a run of scenes/relax_halton_2500.yaml (cloud {c})", file=sys.stderr)
        return 2
    initial = make_cloud(c["layout"], scene["dim"], c["n"], relaxed.domain, layers=c["boundary_layers"],
                         seed=scene["runtime"]["seed"])
    panels = [(initial, "class", f"Halton, {c['n']} nodes: |grad^class* 1|")]
    panels += [(load_cloud(runs[g][0]), g, f"relaxed for {g} (FIRE)") for g in ("class", "r0", "r1")]
    drawn = []
    for arrays, gradient, title in panels:
        s = stokes(arrays, scene, gradient)
        moving = s[~arrays.fixed]
        drawn.append((arrays.x, arrays.fixed, s, f"{title}: mean {moving.mean():.3g}, max {moving.max():.2g}"))
    plot_relax_panels(drawn, args.image, ncols=2,
                      suptitle="Figures 1-4: Stokes default before and after relaxation (grey x: fixed nodes)")
    print(f"wrote {args.image}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
