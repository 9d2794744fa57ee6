"""Writes the surface meshes the scenes and tests use (no network here: they are generated, then committed).

    python scenes/meshes/make_meshes.py
"""

from pathlib import Path

import trimesh

HERE = Path(__file__).resolve().parent

if __name__ == "__main__":
    # a capsule (radius 0.25, cylinder length 0.5, axis z) centred at (0.5, 0.5, 0.5): its exact signed distance
    # is known, so the tests can check the mesh domain against it
    capsule = trimesh.creation.capsule(height=0.5, radius=0.25, count=[24, 24])
    capsule.apply_translation([0.5, 0.5, 0.5])
    capsule.export(HERE / "capsule.stl")
    print(f"capsule.stl: {len(capsule.faces)} triangles, volume {capsule.volume:.6f}")
