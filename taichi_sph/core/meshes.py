"""Mesh domains (docs/domains.md, "Mesh domains"): a closed triangulated surface read by trimesh and checked, its
signed distance exact from libigl; a mesh file's problems named from its bytes, and its triangles counted unread.
"""

from __future__ import annotations

import collections
import functools
import math
import os
import stat

import numpy as np

from taichi_sph.core.domains import Domain, on_grid
from taichi_sph.errors import CloudError

MESH_CHUNK = 2**20   # points a libigl call takes: bounded memory (about 100 bytes a point), few tree builds
MESH_SIGN_BAND = 1e-4  # x the mesh's size: nearer than this its sign is the pseudonormal's, not the winding number's
MESH_VOXELS = 64       # voxels along a mesh's longest side for its table of signs (Mesh._voxels)
MESH_FILE_BYTES = 16    # bytes a triangle takes at least in a mesh file with shared vertices (OFF 32, glTF 18-24)
MESH_SLIVER = 1e-9     # x the mesh's size: a triangle thinner than this has zero area (Mesh drops or mends it)


def _ascii_stl(head: bytes) -> bool:
    """Whether an STL file whose first bytes are ``head`` is ASCII (it begins with 'solid'), else binary."""
    return head.lstrip()[:5].lower() == b"solid"


def _stl_problem(path: str) -> str | None:
    """Why a .stl file cannot hold a surface (empty, too short, truncated, no facet), from its bytes alone, or None.
    Read before trimesh, whose own reading of such bytes depends on optional packages (charset_normalizer)."""
    size = os.path.getsize(path)
    if size == 0:
        return "is an empty file (0 bytes)"
    with open(path, "rb") as f:
        head = f.read(84)
    if _ascii_stl(head):
        with open(path, "rb") as f:
            return None if b"facet" in f.read() else "has no triangles (an ASCII STL with no facet)"
    if size < 84:
        return (f"cannot read as STL (neither ASCII, which begins with 'solid', nor binary: {size} bytes, fewer than "
                "a binary STL's 84-byte header)")
    count = int(np.frombuffer(head[80:84], "<u4")[0])
    if size == 84 + 50 * count:
        return "has no triangles (a binary STL of 0 facets)" if count == 0 else None
    return (f"cannot read as STL (not ASCII, which begins with 'solid'; as binary its header says {count} triangles, "
            f"which take 84 + 50 x {count} = {84 + 50 * count} bytes, and the file has {size}"
            f"{': truncated?' if size < 84 + 50 * count else ''})")


def _ply_problem(path: str) -> str | None:
    """Why a .ply file cannot hold a surface, from its header alone (empty, not PLY, no end of header, no vertex
    element with x, y, z), or None; trimesh's own errors for these say 'Not a ply file!' or only a missing key."""
    if os.path.getsize(path) == 0:
        return "is an empty file (0 bytes)"
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    if not head.startswith(b"ply"):
        return "cannot read as PLY (it does not begin with 'ply', the first line of every PLY file)"
    end = head.find(b"end_header")
    if end < 0:
        return "cannot read as PLY (no 'end_header' line closes its header in the first 64 KiB)"
    element, vertex = None, set()
    for line in head[:end].decode("ascii", "replace").splitlines():
        words = line.split()
        if words[:1] == ["element"]:
            element = words[1] if len(words) > 1 else None
        elif words[:1] == ["property"] and element == "vertex" and len(words) >= 3:
            vertex.add(words[-1])
    if not {"x", "y", "z"} <= vertex:
        given = f"the properties {', '.join(sorted(vertex))}" if vertex else "no properties"
        return f"cannot read as PLY (its header gives the vertices {given}; expected x, y and z)"
    return None


def _no_triangles(path: str) -> str:
    """Why a file trimesh read gave no triangles (trimesh returns an empty mesh where it cannot read one)."""
    if os.path.getsize(path) == 0:
        return "is an empty file (0 bytes)"
    if path.lower().endswith(".stl"):
        return _stl_problem(path) or "cannot read as STL (an ASCII STL whose facets trimesh cannot parse)"
    import trimesh

    try:
        points = len(trimesh.load(path, process=False).vertices)
    except Exception:  # noqa: BLE001 - only for the message
        points = 0
    return f"has no triangles: a point cloud is not a surface ({points} points)" if points else "has no triangles"


def mesh_faces(path: str) -> int:
    """The triangles a mesh file holds, counted from its bytes without reading the mesh (for the memory budget): a
    binary STL's header, a PLY's ``element face`` line, an ASCII STL's facets, an OBJ's ``f`` lines (a polygon of k
    vertices counted as k - 2 triangles); another format by its size at MESH_FILE_BYTES a triangle. Once per
    process for each file, size and modification time; a file that cannot be read counts 0 (refused elsewhere)."""
    try:
        st = os.stat(path)
    except OSError:
        return 0
    if not stat.S_ISREG(st.st_mode):   # a pipe would block the read (files.not_a_file names it)
        return 0
    return _faces_of(os.path.abspath(path), st.st_size, st.st_mtime_ns)


@functools.lru_cache(maxsize=16)
def _faces_of(path: str, size: int, mtime_ns: int) -> int:
    suffix = os.path.splitext(path)[1].lower()
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 16)
            if suffix == ".stl" and not _ascii_stl(head) and size >= 84:   # binary: its header's count
                return int(np.frombuffer(head[80:84], "<u4")[0])
            if suffix == ".ply" and head.startswith(b"ply"):
                for line in head[:head.find(b"end_header")].splitlines():
                    words = line.split()
                    if words[:2] == [b"element", b"face"] and len(words) > 2 and words[2].isdigit():
                        return int(words[2])
            if suffix not in (".stl", ".obj"):
                return size // MESH_FILE_BYTES
            f.seek(0)
            count, tail = 0, b""
            while chunk := f.read(1 << 24):
                whole, _, tail = (tail + chunk).rpartition(b"\n")
                count += _lines_faces(whole, suffix)
            return count + _lines_faces(tail, suffix)
    except OSError:
        return 0


def _lines_faces(text: bytes, suffix: str) -> int:
    """Triangles in whole lines of an ASCII STL (its facets) or an OBJ (k - 2 for an ``f`` line of k vertices)."""
    if suffix == ".stl":
        return text.lower().count(b"endfacet")
    if not text.startswith(b"f ") and b"\nf " not in text:
        return 0
    return sum(max(len(line.split()) - 3, 0) for line in text.split(b"\n") if line.startswith(b"f "))


def _mend_slivers(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, list]:
    """(faces without zero-area triangles, each one's index in the file, the file's slivers left). A sliver is a
    triangle thinner than MESH_SLIVER of the mesh's size. One with a repeated vertex is dropped. One whose third
    vertex lies on its long edge (an STL exporter's closing of a T-junction) is dropped and the one triangle across
    that edge split at that vertex, in its own orientation: the same surface without the T-junction, which the
    checks would otherwise see as two triangles crossing. A sliver whose long edge has no single triangle across it
    is left."""
    size = float(np.max(np.ptp(vertices, axis=0)))

    def thin(f):
        t = vertices[f]
        edges = np.roll(t, -1, axis=1) - t                                    # edge k: vertex k to k + 1
        length = np.linalg.norm(edges, axis=2)
        twice_area = np.linalg.norm(np.cross(edges[:, 0], edges[:, 2]), axis=1)
        return twice_area <= MESH_SLIVER * size * length.max(axis=1), np.argmax(length, axis=1)

    faces = np.asarray(faces, np.int64)
    slim, longest = thin(faces)
    count, most, nv = len(faces), 3 * len(faces) + 8, len(vertices)   # never feeds on its own output for long
    # the faces at each edge (a, b), a < b, keyed a nv + b: the file's sorted once, the split halves in a dict
    edges = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    order = np.argsort(edges.min(axis=1) * nv + edges.max(axis=1), kind="stable")
    keys, owner = (edges.min(axis=1) * nv + edges.max(axis=1))[order], np.repeat(np.arange(count), 3)[order]
    added: dict[int, list[int]] = {}
    rows = [faces]                                                           # the file's faces, then the halves
    alive, origin = np.zeros(most + 2, bool), np.zeros(most + 2, np.int64)
    alive[:count], origin[:count] = True, np.arange(count)
    longest = np.concatenate([longest, np.zeros(most + 2 - count, np.int64)])
    extra: list = []

    def face(k):
        return faces[k] if k < len(faces) else extra[k - len(faces)]

    def at_edge(a, b) -> list:
        key = min(a, b) * nv + max(a, b)
        lo, hi = np.searchsorted(keys, key), np.searchsorted(keys, key, side="right")
        return [f for f in [*owner[lo:hi].tolist(), *added.get(key, ())] if alive[f]]

    queue, left = collections.deque(np.flatnonzero(slim).tolist()), []
    while queue and count < most:
        k = queue.popleft()
        if not alive[k]:   # split already, as the triangle across another sliver: its halves are queued if thin
            continue
        a, b, v = (int(face(k)[(longest[k] + r) % 3]) for r in range(3))
        alive[k] = False
        if len({a, b, v}) < 3:
            continue
        across = at_edge(a, b)
        if len(across) != 1:
            alive[k] = True
            left.append(k)
            continue
        n = face(across[0])
        r = int(np.flatnonzero((n != a) & (n != b))[0])
        p, q, u = (int(w) for w in (n[(r + 1) % 3], n[(r + 2) % 3], n[r]))   # the triangle is (p, q, u) in order
        new = np.array([[p, v, u], [v, q, u]])
        alive[across[0]] = False
        extra_slim, extra_longest = thin(new)
        for i, tri in enumerate(new):
            for s, t in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
                added.setdefault(min(s, t) * nv + max(s, t), []).append(count + i)
        queue.extend(count + i for i in np.flatnonzero(extra_slim))
        extra.extend(new)
        alive[count:count + 2], origin[count:count + 2] = True, origin[across[0]]
        longest[count:count + 2] = extra_longest
        count += 2
    rows.append(np.asarray(extra, np.int64).reshape(-1, 3))
    every = np.vstack(rows)
    live = alive[:count]
    return every[live], origin[:count][live], [int(origin[k]) for k in [*left, *queue] if alive[k]]


def _self_intersection(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """A pair of faces that cross each other (shared edges and vertices do not count), or an empty (0, 2) array:
    CGAL's exact predicates, through libigl (its first pair only)."""
    from igl.copyleft.cgal import remesh_self_intersections

    out = remesh_self_intersections(np.ascontiguousarray(vertices, np.float64), np.ascontiguousarray(faces, np.int64),
                                    detect_only=True, first_only=True)
    return np.asarray(out[2], np.int64).reshape(-1, 2)


class Mesh(Domain):
    """A closed, consistently oriented triangulated surface (3D: STL, OBJ, PLY read by trimesh), turned outward on
    reading. phi is exact (docs/domains.md, "Mesh domains"): the distance to the nearest triangle (libigl's AABB
    tree), signed by the pseudonormal there, or where no nearest point is sought by the winding number (the same
    sign beyond MESH_SIGN_BAND of the surface)."""

    def __init__(self, path):
        import trimesh

        self.path = str(path)
        problem = {".stl": _stl_problem, ".ply": _ply_problem}.get(os.path.splitext(self.path)[1].lower())
        if problem is not None and os.path.isfile(self.path) and (why := problem(self.path)):
            raise CloudError(f"cloud.domain.mesh.path: {self.path} {why}; expected a closed surface mesh (.stl, .obj, "
                             ".ply)")
        try:
            mesh = trimesh.load_mesh(self.path, force="mesh", process=False)
        except Exception as exc:  # noqa: BLE001 - trimesh raises many types for unreadable files
            raise CloudError(f"cloud.domain.mesh.path: cannot read {self.path} as a surface mesh "
                             f"({type(exc).__name__}: {exc}); expected a closed surface mesh (.stl, .obj, .ply)"[:300]
                             ) from None
        shape = np.shape(mesh.vertices)
        if len(shape) != 2 or (shape[0] and shape[1] != 3):   # an OBJ's 'v x y': every later check assumes 3D
            raise CloudError(f"cloud.domain.mesh.path: {self.path} has {shape[1] if len(shape) == 2 else '?'}D "
                             f"vertices ({shape[0] if shape else 0} of them); expected a closed 3D surface (x, y, z "
                             "per vertex)")
        if len(mesh.vertices) and not np.all(np.isfinite(mesh.vertices)):
            raise CloudError(f"cloud.domain.mesh.path: {self.path} has vertices that are not finite numbers")
        extent = float(np.ptp(mesh.vertices, axis=0).max()) if len(mesh.vertices) else 0.0
        if extent > 0:   # a triangle soup (STL) is joined at equal vertices: to 10 digits of its size, any scale
            mesh.merge_vertices(digits_vertex=int(np.floor(-np.log10(extent))) + 10)
        if len(mesh.faces) == 0:
            raise CloudError(f"cloud.domain.mesh.path: {self.path} {_no_triangles(self.path)}; expected a closed "
                             "surface mesh (.stl, .obj, .ply)")
        faces, origin, slivers = _mend_slivers(np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64))
        if slivers:
            raise CloudError(f"cloud.domain.mesh.path: triangle {slivers[0]} (0-based, in file order) of {self.path} "
                             "has zero area and no single triangle across its long edge to mend it by; expected "
                             "triangles of positive area")
        if not np.array_equal(faces, mesh.faces):   # slivers dropped or mended: the checks see the surface without them
            mesh = trimesh.Trimesh(mesh.vertices, faces, process=False)
        if len(mesh.faces) == 0 or not mesh.is_watertight:
            raise CloudError(f"cloud.domain.mesh.path: {self.path} is not a closed surface (not watertight)")
        if not mesh.is_winding_consistent:
            raise CloudError(f"cloud.domain.mesh.path: the triangles of {self.path} are not consistently oriented")
        volume = float(mesh.volume)
        if not volume != 0 or not math.isfinite(volume):
            raise CloudError(f"cloud.domain.mesh.path: {self.path} encloses a volume of {volume:g}; expected a "
                             "positive finite volume")
        faces = np.asarray(mesh.faces, np.int64)
        crossing = _self_intersection(mesh.vertices, faces)
        if len(crossing):   # the pseudonormal and the winding number are exact only for a surface that does not
            i, j = (int(k) for k in crossing[0])                    # cross itself
            where = np.round(mesh.vertices[faces[i]].mean(axis=0), 6).tolist()
            i, j = int(origin[i]), int(origin[j])                   # as numbered in the file
            raise CloudError(f"cloud.domain.mesh.path: {self.path} intersects itself (triangles {i} and {j} cross, the "
                             f"first near {where}); expected a surface that does not cross itself (repair it, or give "
                             "each body its own mesh and combine them with union or difference)")
        self.dim = 3
        self.vertices = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(faces if volume > 0 else faces[:, ::-1])   # outward: winding 1 inside
        self._volume = abs(volume)
        self._box = np.asarray(mesh.bounds, float)
        size = float(np.max(self._box[1] - self._box[0]))
        # libigl sees the mesh centred and of size 1 (_local): its fast winding number sums small powers of the
        # coordinates in f32, which vanish at a size of 1e-20 once Taichi has set flush-to-zero for the process; the
        # sign and the winding number do not change under translation and scaling, distances scale by size
        self._centre, self._size = 0.5 * (self._box[0] + self._box[1]), size
        self._unit = self._local(self.vertices)
        self._touch = 1e-12 * size   # this near the surface a point is on it for the normal (no direction to it)
        # the fast winding number fails within ~1e-8 of the surface (as if summed in f32): its sign is the
        # pseudonormal's beyond this distance (measured down to 1e-6), not nearer
        self._near = MESH_SIGN_BAND * size
        self._voxels   # noqa: B018 - built now: it refuses overlapping bodies before any run starts

    @functools.cached_property
    def _winding(self):
        import igl

        bvh = igl.FastWindingNumberBVH()
        bvh.init(self._unit, self.faces)
        return bvh

    @functools.cached_property
    def _tree(self):
        import igl

        tree = igl.AABB()
        tree.init(self._unit, self.faces)
        return tree

    def _local(self, x):
        """Points in the coordinates libigl reads: (x - centre) / size, the mesh within [-1/2, 1/2]^3."""
        return np.ascontiguousarray((np.asarray(x, np.float64).reshape(-1, 3) - self._centre) / self._size)

    def _chunks(self, x):
        x = self._local(x)
        return x, [slice(k, k + MESH_CHUNK) for k in range(0, len(x), MESH_CHUNK)]

    @functools.cached_property
    def _voxels(self):
        """(lower corner, voxel size, the sign of each voxel of a MESH_VOXELS grid over the box: -1 or +1 where the
        whole voxel lies on one side, 0 where the surface may cross it). A voxel's centre farther from the surface
        than the voxel's half-diagonal gives the voxel its sign (phi is 1-Lipschitz)."""
        size = float(np.max(self._box[1] - self._box[0])) / MESH_VOXELS
        m = np.maximum(np.ceil((self._box[1] - self._box[0]) / size).astype(np.int64), 1)
        lo = self._box[0]
        axes = [lo[a] + (np.arange(m[a]) + 0.5) * size for a in range(3)]
        reach = 0.5 * math.sqrt(3.0) * size * (1 + 1e-9)
        near = ~np.isnan(on_grid(axes, lambda c: self._banded(c, reach)))
        centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)[~near]
        w = self._winding.winding_number(self._local(centres))
        twice = (w > 1.5) | (w < -0.5)
        if twice.any():   # overlapping or nested bodies: the nearest triangle may then lie inside the domain
            raise CloudError(f"cloud.domain.mesh.path: {self.path} encloses a region more than once (winding number "
                             f"{w[twice][0]:.0f} at {np.round(centres[twice][0], 6).tolist()}): overlapping or nested "
                             "bodies; give each body its own mesh and combine them with union or difference")
        table = np.zeros(tuple(m), np.int8)
        table[~near] = np.where(w > 0.5, -1, 1)
        return lo, size, table

    def _sign(self, x):
        """-1 inside (winding number > 1/2), +1 elsewhere: by the voxel table where a voxel lies on one side
        (outside the box: +1), the winding number in the voxels the surface may cross."""
        lo, size, table = self._voxels
        k = np.floor((x - lo) / size).astype(np.int64)
        box = np.all((k >= 0) & (k < table.shape), axis=1)
        sign = np.ones(len(x))
        sign[box] = table[tuple(k[box].T)]
        open_ = sign == 0
        if open_.any():
            sign[open_] = np.where(self._winding.winding_number(self._local(x[open_])) > 0.5, -1.0, 1.0)
        return sign

    def _closest(self, x):
        """(phi, closest points, closest faces). A call of at least half as many points as triangles is libigl's
        signed distance (its own tree, the pseudonormal's sign); a smaller one, whose tree would cost more than
        its queries (benchmarks/bench_mesh.py), reads the prebuilt tree, its sign the winding number's (the
        pseudonormal's within MESH_SIGN_BAND of the surface, where the two can differ)."""
        import igl

        x = np.ascontiguousarray(x, dtype=np.float64).reshape(-1, 3)
        u, parts = self._chunks(x)
        phi, c, f = np.empty(len(x)), np.empty_like(x), np.empty(len(x), np.int64)
        if 2 * len(x) >= len(self.faces):
            for s in parts:
                phi[s], f[s], c[s], _ = igl.signed_distance(u[s], self._unit, self.faces,
                                                            igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
            return phi * self._size, self._centre + c * self._size, f
        d2, f, c = self._tree.squared_distance(self._unit, self.faces, u)
        phi = self._sign(x) * np.sqrt(d2) * self._size
        near = np.abs(phi) <= self._near
        if near.any():
            phi[near] = self._banded(x[near], self._near)
        return phi, self._centre + c * self._size, f

    def _banded(self, x, band):
        """phi where |phi| <= ``band`` (libigl's bounded search: far points cost little; the sign that of the
        pseudonormal at the closest point, which is the winding number's), NaN elsewhere."""
        import igl

        u, parts = self._chunks(x)
        out = np.empty(len(u))
        reach = band / self._size
        for s in parts:
            out[s] = igl.signed_distance(u[s], self._unit, self.faces, igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL,
                                         -reach, reach)[0]
        return out * self._size

    def phi(self, x):
        return self._closest(x)[0]

    def phi_clip(self, x, lo=-math.inf, hi=math.inf):
        """One bounded search, its band the widest any point asks (bounds per point, as Csg passes them); the
        points beyond it get the bound of their side (the winding number's sign), or phi on an unbounded side."""
        x = np.ascontiguousarray(x, dtype=np.float64).reshape(-1, 3)
        lo, hi = (np.broadcast_to(np.asarray(v, np.float64), len(x)) for v in (lo, hi))
        bounded = np.isfinite(lo) | np.isfinite(hi)
        phi = np.full(len(x), np.nan)
        if bounded.any():
            width = np.maximum(np.where(np.isfinite(lo), -lo, 0.0), np.where(np.isfinite(hi), hi, 0.0))[bounded]
            phi[bounded] = self._banded(x[bounded], max(float(width.max()), self._near))
        far = np.isnan(phi)
        if far.any():
            side = np.where(self._sign(x[far]) < 0, lo[far], hi[far])
            exact = np.isinf(side)
            if exact.any():
                side[exact] = self.phi(x[far][exact])
            phi[far] = side
        return np.clip(phi, lo, hi)

    def phi_on_grid(self, axes, lo):
        """The bounded search (band -lo) at every node; then the nodes beyond the band form regions of one sign
        each (two neighbouring nodes both farther from the surface than their spacing lie on one side), signed by
        one winding number a region. Inside: lo. Outside: the band plus the distance to the nearest node within it
        (a Euclidean distance transform), an upper bound of phi within a cell's diagonal, its slope at most 2 per
        axis where it meets the band: the projection reads the slope there, and the exact search costs most."""
        from scipy import ndimage

        band = max(-lo, self._near)
        spacing = [float(np.max(np.diff(a), initial=0.0)) for a in axes]
        if not max(spacing) < band:
            return super().phi_on_grid(axes, lo)
        values = on_grid(axes, lambda points: self._banded(points, band))
        label, count = ndimage.label(np.isnan(values))
        if count:
            flat = label.ravel()
            at = np.flatnonzero(flat)
            first = np.empty(count + 1, np.int64)
            first[flat[at[::-1]]] = at[::-1]                                  # each region's first node
            node = np.column_stack([a[k] for a, k in zip(axes, np.unravel_index(first[1:], label.shape))])
            outside = np.r_[False, self._sign(node) > 0][label]
            values[(label > 0) & ~outside] = lo
            if outside.any():
                values[outside] = band + ndimage.distance_transform_edt(outside, sampling=spacing)[outside]
        return np.maximum(values, lo)

    def inside(self, x):
        return self.phi_clip(x, -self._near, self._near) < 0

    def outside(self, x):
        return self.phi_clip(x, -self._near, self._near) > 0

    def phi_and_normal(self, x, eps=None):
        """phi and its gradient (x - c) / phi from the closest point c; on the surface, the closest face's normal."""
        x = np.ascontiguousarray(x, dtype=np.float64).reshape(-1, 3)
        phi, c, f = self._closest(x)
        on = np.abs(phi) <= self._touch
        n = (x - c) / np.where(on, 1.0, phi)[:, None]
        if on.any():
            a, b, e = (self._unit[self.faces[f[on], k]] for k in range(3))
            n[on] = np.cross(b - a, e - a)
        return phi, n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    def normal(self, x, eps=None):
        return self.phi_and_normal(x, eps)[1]

    def bounds(self):
        return self._box.copy()

    def exact_measure(self):
        return self._volume

    def describe(self):
        return {"mesh": {"path": self.path}}
