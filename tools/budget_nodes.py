"""The memory budget's node counts (taichi_sph.app.budget.size_of, from the scene alone: the domain's bounding
box) against the cloud a run builds (taichi_sph.core.build.build_cloud), for scenes with non-box domains.

docs/domains.md quotes the output (it builds the clouds; Taichi is not started). Usage:
python tools/budget_nodes.py [SCENE ...]  (default: the shipped disc, plate, annulus and capsule scenes)
"""

import argparse
import sys

from taichi_sph.app.budget import size_of
from taichi_sph.app.scene import load_scene
from taichi_sph.core.build import build_cloud

SCENES = ["scenes/disc.yaml", "scenes/plate_with_hole.yaml", "scenes/annulus_rotation.yaml", "scenes/capsule_3d.yaml"]


def main(paths):
    print("scene | estimated nodes (interior, total) | built nodes (interior, total) | built / estimated total")
    for path in paths:
        scene = load_scene(path)
        est = size_of(scene)
        cloud = build_cloud(scene.cloud, scene.dim, scene.kernel, scene.gradients_used(), scene.runtime.seed)
        print(f"{path} | {est.n_interior}, {est.n_total} | {cloud.n_interior}, {len(cloud.x)} | "
              f"{len(cloud.x) / est.n_total:.3f}")


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenes", nargs="*", default=SCENES, help="scene files (default: %(default)s)")
    main(p.parse_args(sys.argv[1:]).scenes)
