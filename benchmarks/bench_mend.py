"""Mending T-junctions of a mesh file (taichi_sph.core.meshes._mend_slivers) against a scan of every triangle for
each sliver (the way it was found before 2026-12-25, kept here as the baseline), on the same mesh, in one run.

    python benchmarks/bench_mend.py [--cases 6:1000 7:2000 8:10000] [--rounds 1] [--no-scan-above 400000]

A case K:M is ``trimesh.creation.icosphere(K)`` with M edges split at their middle, each closed by the zero-area
triangle an STL exporter writes there (the construction of tests/test_domains.py's
``test_a_mesh_with_many_t_junctions_is_mended_into_the_same_closed_surface``). Both ways must give the same
triangles; the table gives the best wall time of each and their ratio, with the machine and its load. The scan is
quadratic (each sliver reads every triangle) and is skipped above --no-scan-above triangles. docs/domains.md
("Mesh domains") quotes it.
"""

from __future__ import annotations

import argparse
import collections
import sys

import numpy as np
from harness import ROOT, machine, machine_line, markdown_table, measure


def t_junctions(subdivisions: int, splits: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """An icosphere with ``splits`` edges split at their middle, each closed by a zero-area triangle."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions, radius=0.5)
    v, f = [*sphere.vertices], sphere.faces.tolist()
    used, done = set(), 0
    for k in np.random.default_rng(seed).permutation(len(f)):
        a, b, c = f[k]
        if done == splits or used & {a, b, c}:
            continue
        used |= {a, b, c}
        v.append((sphere.vertices[a] + sphere.vertices[b]) / 2)
        f[k] = [a, len(v) - 1, c]
        f += [[len(v) - 1, b, c], [b, a, len(v) - 1]]
        done += 1
    return np.array(v), np.array(f)


def scan_mend(vertices: np.ndarray, faces: np.ndarray, sliver: float) -> tuple[np.ndarray, np.ndarray, list]:
    """The baseline: the same mending, the triangle across each sliver found by a scan of all triangles."""
    size = float(np.max(np.ptp(vertices, axis=0)))

    def thin(f):
        t = vertices[f]
        edges = np.roll(t, -1, axis=1) - t
        length = np.linalg.norm(edges, axis=2)
        twice_area = np.linalg.norm(np.cross(edges[:, 0], edges[:, 2]), axis=1)
        return twice_area <= sliver * size * length.max(axis=1), np.argmax(length, axis=1)

    faces = np.asarray(faces, np.int64)
    slim, longest = thin(faces)
    origin, alive = np.arange(len(faces)), np.ones(len(faces), bool)
    queue, left, most = collections.deque(np.flatnonzero(slim).tolist()), [], 3 * len(faces) + 8
    while queue and len(faces) < most:
        k = queue.popleft()
        a, b, v = (faces[k][(longest[k] + r) % 3] for r in range(3))
        alive[k] = False
        if len({a, b, v}) < 3:
            continue
        across = np.flatnonzero(alive & np.any(faces == a, axis=1) & np.any(faces == b, axis=1))
        if len(across) != 1:
            alive[k] = True
            left.append(k)
            continue
        n = faces[across[0]]
        r = int(np.flatnonzero((n != a) & (n != b))[0])
        p, q, u = n[(r + 1) % 3], n[(r + 2) % 3], n[r]
        new = np.array([[p, v, u], [v, q, u]])
        alive[across[0]] = False
        extra_slim, extra_longest = thin(new)
        queue.extend(len(faces) + i for i in np.flatnonzero(extra_slim))
        faces, origin = np.vstack([faces, new]), np.r_[origin, origin[across], origin[across]]
        alive, longest = np.r_[alive, True, True], np.r_[longest, extra_longest]
    return faces[alive], origin[alive], [int(origin[k]) for k in [*left, *queue] if alive[k]]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", nargs="+", default=["6:1000", "7:2000", "8:10000"], help="subdivisions:splits")
    ap.add_argument("--rounds", type=int, default=1, help="timed calls of each way")
    ap.add_argument("--no-scan-above", type=int, default=400_000, help="skip the scan above this many triangles")
    args = ap.parse_args(argv)
    from taichi_sph.core.meshes import MESH_SLIVER, _mend_slivers

    before = machine()
    rows = []
    for case in args.cases:
        k, m = (int(s) for s in case.split(":"))
        v, f = t_junctions(k, m)
        ours = measure(lambda: _mend_slivers(v, f), args.rounds, sync=False)
        row = [f"icosphere({k})", len(f), m, f"{ours.best:.3g}"]
        if len(f) <= args.no_scan_above:
            scan = measure(lambda: scan_mend(v, f, MESH_SLIVER), args.rounds, sync=False)
            a, b = _mend_slivers(v, f), scan_mend(v, f, MESH_SLIVER)
            if not (np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]):
                print(f"bench_mend: {case}: the two ways differ", file=sys.stderr)
                return 1
            row += [f"{scan.best:.3g}", f"{scan.best / ours.best:.0f}"]
        else:
            row += ["(skipped)", "-"]
        rows.append(row)
    print(markdown_table(["mesh", "triangles", "T-junctions", "edge table s", "scan s", "scan / table"], rows))
    print(machine_line(before, machine()))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
