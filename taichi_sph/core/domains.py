"""Domains as signed distance functions (docs/domains.md): primitives, CSG, their measure, filling and fixed layers.

``phi(x) < 0`` inside, ``> 0`` outside, ``|phi|`` the distance to the boundary (exact for the primitives;
for CSG the usual min/max combination, exact away from the creases). On the host (NumPy; polygons with
shapely and SciPy's k-d tree, meshes with trimesh and libigl): a domain is built once per cloud from the scene's
``cloud.domain`` mapping, e.g. ``{disc: {centre: [0.5, 0.5], radius: 0.5}}``
or ``{difference: [{box: {min: [0, 0], max: [1, 1]}}, {disc: {centre: [0.5, 0.5], radius: 0.2}}]}``.
"""

from __future__ import annotations

import functools
import math
import os
import stat
from dataclasses import dataclass

import numpy as np

from taichi_sph.errors import CloudError
from taichi_sph.files import not_a_file, sha256_of

QUADRATURE_CELLS = {2: 2048, 3: 192}   # |box|^(1/d) / the side of the (near cubic) midpoint cells for |Omega| of CSG
QUADRATURE_BLOCKS = 16                 # blocks of cells along the longest side where the adaptive quadrature starts
MESH_CHUNK = 2**20   # points a libigl call takes: bounded memory (about 100 bytes a point), few tree builds
GRID_POINTS = 2**20  # grid points evaluated at a time by Domain.phi_on_grid
MESH_SIGN_BAND = 1e-4  # x the mesh's size: nearer than this its sign is the pseudonormal's, not the winding number's
MESH_VOXELS = 64       # voxels along a mesh's longest side for its table of signs (Mesh._voxels)
MEASURE_CACHE = 64     # CSG measures a process keeps (Csg.measure), by the shape's mapping
MESH_CACHE = 4         # checked meshes a process keeps (by path and contents): validate, the run and each case of a
                       # sweep build the domain again, and a large surface's checks take seconds (docs/domains.md)
MESH_FILE_BYTES = 16    # bytes a triangle takes at least in a mesh file with shared vertices (OFF 32, glTF 18-24)
MESH_SLIVER = 1e-9     # x the mesh's size: a triangle thinner than this has zero area (Mesh drops or mends it)
FILL_SAMPLES = 10**8   # halton/random samples fill may draw (n / the share of its boxes the domain fills): ~1 min
LATTICE_BLOCK = 4      # lattice cells a side of the finest blocks that near_lattice tests against phi


class Domain:
    """A region of R^d given by its signed distance; subclasses are the primitives and the CSG nodes."""

    dim: int

    def phi(self, x: np.ndarray) -> np.ndarray:
        """Signed distance (N,) of points x (N, d)."""
        raise NotImplementedError

    def bounds(self) -> np.ndarray:
        """A box (2, d) that contains the domain."""
        raise NotImplementedError

    def exact_measure(self) -> float | None:
        """|Omega| in closed form, or None (then :meth:`measure` integrates)."""
        return None

    def measure(self) -> float:
        """|Omega|: exact for primitives, midpoint quadrature of the indicator for CSG."""
        exact = self.exact_measure()
        return exact if exact is not None else quadrature_measure(self)

    def normal(self, x: np.ndarray, eps: float | None = None) -> np.ndarray:
        """Outward unit normals grad phi (N, d), by central differences."""
        x = np.asarray(x, float)
        eps = eps or 1e-6 * float(np.max(self.bounds()[1] - self.bounds()[0]))
        g = np.empty_like(x)
        for a in range(self.dim):
            e = np.zeros(self.dim)
            e[a] = eps
            g[:, a] = (self.phi(x + e) - self.phi(x - e)) / (2 * eps)
        return g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-300)

    def inside(self, x: np.ndarray) -> np.ndarray:
        """phi < 0 (N,): the points strictly inside."""
        return self.phi(x) < 0

    def outside(self, x: np.ndarray) -> np.ndarray:
        """phi > 0 (N,): the points strictly outside (neither inside nor on the boundary)."""
        return self.phi(x) > 0

    def phi_clip(self, x: np.ndarray, lo: float = -math.inf, hi: float = math.inf) -> np.ndarray:
        """phi clipped to [lo, hi] (lo <= 0 <= hi, numbers or one a point): exact between, so its sign, its zero set
        and the level sets in between are phi's; what the fixed layers and the device grid need, and cheaper than
        :meth:`phi` for a polygon, whose far points it need not measure."""
        return np.clip(self.phi(x), lo, hi)

    def phi_and_normal(self, x: np.ndarray, eps: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(phi, grad phi) at x: :meth:`phi` and :meth:`normal`, or one evaluation where a subclass has both."""
        return self.phi(x), self.normal(x, eps)

    def phi_on_grid(self, axes: list, lo: float) -> np.ndarray:
        """:meth:`phi_clip` (x, lo) at the nodes of the grid with these coordinates per axis (uniform), an array of
        their shape. A subclass may store, where phi > -lo, an upper bound of phi within a cell's diagonal of it (Mesh
        does): the device grid reads only the sign and the slope there, and its Lipschitz bound from the values."""
        return on_grid(axes, lambda points: self.phi_clip(points, lo))

    def project_inside(self, x: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Points moved along -grad phi onto phi = -margin where they lie beyond it (the box clamp's analogue)."""
        x = np.array(x, float)
        for _ in range(4):   # a few Newton steps: exact in one for the primitives, close for CSG creases
            d = self.phi_clip(x, -2.0 * margin) + margin     # deeper inside than the margin: nothing to do
            out = d > 0
            if not out.any():
                break
            x[out] -= d[out, None] * self.normal(x[out])
        return x

    def describe(self) -> dict:
        """The scene mapping that rebuilds this domain."""
        raise NotImplementedError


@dataclass
class Box(Domain):
    lo: np.ndarray
    hi: np.ndarray

    def __post_init__(self):
        self.lo, self.hi = np.asarray(self.lo, float), np.asarray(self.hi, float)
        self.dim = len(self.lo)

    def phi(self, x):
        c, half = 0.5 * (self.lo + self.hi), 0.5 * (self.hi - self.lo)
        q = np.abs(np.asarray(x, float) - c) - half
        return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)

    def bounds(self):
        return np.array([self.lo, self.hi])

    def exact_measure(self):
        return float(np.prod(self.hi - self.lo))

    def describe(self):
        return {"box": {"min": self.lo.tolist(), "max": self.hi.tolist()}}


@dataclass
class Ball(Domain):
    """A disc (2D) or a sphere (3D)."""

    centre: np.ndarray
    radius: float

    def __post_init__(self):
        self.centre = np.asarray(self.centre, float)
        self.dim = len(self.centre)

    def phi(self, x):
        return np.linalg.norm(np.asarray(x, float) - self.centre, axis=1) - self.radius

    def bounds(self):
        return np.array([self.centre - self.radius, self.centre + self.radius])

    def exact_measure(self):
        return math.pi * self.radius**2 if self.dim == 2 else 4.0 / 3.0 * math.pi * self.radius**3

    def describe(self):
        return {("disc" if self.dim == 2 else "sphere"): {"centre": self.centre.tolist(), "radius": self.radius}}


RING_ROUNDS = (16, 64)   # pieces of a polygon's ring a point's nearest-point search takes, round by round
RING_CHUNK = 1 << 16          # ... points at a time
RING_PAIRS = 1 << 21          # ... and at most this many (point, piece) pairs at a time (host memory: ~40 bytes a pair)
RING_MAX_PIECES = 200_000     # long edges are cut into pieces no longer than the median edge, up to this many
RING_MIN_VERTICES = 200       # a polygon with fewer vertices measures distances by GEOS alone (benchmarks/bench_polygon.py)
RING_RTREE_PIECES = 40_000    # from this many pieces, points with no band go to the pieces' R-tree without rounds


class Ring:
    """The nearest point of a closed polyline, exact, from a k-d tree of the midpoints of its pieces (edges cut no
    longer than the median edge, ``half`` the largest half-length; docs/domains.md, "Polygons with many vertices").

    A piece whose midpoint is at distance m from x is at least m - half from it. So after the k nearest midpoints of x,
    the k-th at distance m_k, the closest of those k pieces, at distance d, is the nearest point of the ring when
    d <= m_k - half, and no point of the ring is nearer than min(d, m_k - half). A point certified neither way after
    the last of :data:`RING_ROUNDS`, or with no band on a ring of :data:`RING_RTREE_PIECES` pieces or more, is left
    open for :meth:`settle`."""

    def __init__(self, vertices: np.ndarray):
        from scipy.spatial import cKDTree

        a = np.asarray(vertices, float)
        b = np.roll(a, -1, axis=0)
        length = np.linalg.norm(b - a, axis=1)
        cap = max(float(np.median(length)), float(length.sum()) / RING_MAX_PIECES)
        n = np.maximum(1, np.ceil(length / cap)).astype(np.int64)
        edge = np.repeat(np.arange(len(a)), n)
        j = np.arange(len(edge)) - np.repeat(np.cumsum(n) - n, n)
        d = (b - a)[edge]
        start = a[edge] + (j / n[edge])[:, None] * d
        end = np.where((j + 1 == n[edge])[:, None], b[edge], a[edge] + ((j + 1) / n[edge])[:, None] * d)
        ab = end - start
        ab2 = np.einsum("kd,kd->k", ab, ab)
        self.ax, self.ay, self.bx, self.by = start[:, 0], start[:, 1], ab[:, 0], ab[:, 1]
        self.inv2 = np.divide(1.0, ab2, out=np.zeros_like(ab2), where=ab2 > 0)   # a piece of length 0: its start
        self.half = 0.5 * float(np.sqrt(ab2.max()))
        self.size = len(start)
        self.tree = cKDTree(start + 0.5 * ab)

    @functools.cached_property
    def _rtree(self):
        import shapely

        start = np.c_[self.ax, self.ay]
        return shapely.STRtree(shapely.linestrings(np.stack([start, start + np.c_[self.bx, self.by]], axis=1)))

    def settle(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance, nearest point), exact, for the points :meth:`nearest` leaves open: the nearest piece from
        GEOS's R-tree of the pieces (STRtree), whose bounding boxes prune the far pieces that the midpoints'
        certificate cannot (O(log pieces) a point where GEOS's whole ring takes O(vertices))."""
        import shapely

        x = np.asarray(x, float).reshape(-1, 2)
        idx = self._rtree.query_nearest(shapely.points(x), all_matches=False)[1]
        d, cx, cy = self._closest(x, idx[:, None])
        return d[:, 0], np.c_[cx[:, 0], cy[:, 0]]

    def _closest(self, x: np.ndarray, idx: np.ndarray):
        """Distances (m, k) from the points x (m, 2) to pieces idx (m, k), and the closest points' coordinates."""
        ax, ay, bx, by = self.ax[idx], self.ay[idx], self.bx[idx], self.by[idx]
        px, py = x[:, :1] - ax, x[:, 1:] - ay
        t = np.clip((px * bx + py * by) * self.inv2[idx], 0.0, 1.0)
        cx, cy = ax + t * bx, ay + t * by
        return np.hypot(x[:, :1] - cx, x[:, 1:] - cy), cx, cy

    def nearest(self, x: np.ndarray, band: float = math.inf) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(distance (m,), nearest point (m, 2), open (m,) bool): exact where the distance is below ``band`` (a number
        or one a point); where the ring is certified at least band away, distance = band and the point is NaN; open:
        neither certified."""
        x = np.asarray(x, float).reshape(-1, 2)
        band = np.broadcast_to(np.asarray(band, float), len(x))
        dist, near = band.copy(), np.full(x.shape, np.nan)
        todo = np.ones(len(x), bool)
        for lo in range(0, len(x), RING_CHUNK):
            part = np.arange(lo, min(lo + RING_CHUNK, len(x)))
            measured = band[part] > 0                         # a band of 0: nothing to measure
            todo[part[~measured]] = False
            part = part[measured]
            if not len(part):
                continue
            if self.size >= RING_RTREE_PIECES:                # unbounded points of a long ring: the R-tree's
                part = part[np.isfinite(band[part])]          # (settle), which the rounds would reach anyway
                if not len(part):
                    continue
            top = float(band[part].max())
            if top < math.inf:                                # far points need one midpoint: m_1 - half >= band
                m1, _ = self.tree.query(x[part], k=1, distance_upper_bound=top + self.half)   # inf beyond: pruned
                far = m1 - self.half >= band[part]
                todo[part[far]] = False
                part = part[~far]
            for k in RING_ROUNDS:
                k = min(k, self.size)
                left = []
                for sub in np.array_split(part, -(-len(part) * k // RING_PAIRS)) if len(part) else []:
                    left.append(self._round(x, sub, k, band, dist, near, todo))
                part = np.concatenate(left) if left else part
                if not len(part) or k == self.size:
                    break
        return dist, near, todo

    def _round(self, x, part, k, band, dist, near, todo):
        """One round of :meth:`nearest` on the points ``part`` with the k nearest pieces; returns those still open."""
        mid, idx = self.tree.query(x[part], k=k)
        mid, idx = mid.reshape(len(part), k), idx.reshape(len(part), k)
        d, cx, cy = self._closest(x[part], idx)
        best = np.argmin(d, axis=1)
        rows = np.arange(len(part))
        d_best = d[rows, best]
        bound = np.inf if k == self.size else mid[:, -1] - self.half   # beyond the k nearest pieces
        exact = (d_best <= bound) & (d_best < band[part])
        far = np.minimum(d_best, bound) >= band[part]
        dist[part[exact]] = d_best[exact]
        near[part[exact]] = np.column_stack([cx[rows, best], cy[rows, best]])[exact]
        todo[part[exact | far]] = False
        return part[~(exact | far)]


@dataclass
class Polygon(Domain):
    """A simple polygon (2D), vertices in order (either orientation). Containment from GEOS through shapely;
    distances and nearest points from :class:`Ring` (exact; its R-tree for the points it leaves open), which takes
    O(log vertices) a point near the boundary where GEOS takes O(vertices), or from GEOS alone below
    :data:`RING_MIN_VERTICES` vertices (docs/domains.md, "Polygons with many vertices")."""

    vertices: np.ndarray

    def __post_init__(self):
        v = np.asarray(self.vertices, float)
        if v.ndim == 2 and len(v):        # a vertex repeated next to itself (a closed ring's last one, say) is dropped
            v = v[np.any(v != np.roll(v, 1, axis=0), axis=1)]
        self.vertices = v
        self.dim = 2

    @functools.cached_property
    def _shape(self):
        import shapely

        shape = shapely.Polygon(self.vertices)
        shapely.prepare(shape)
        return shape

    @functools.cached_property
    def _ring(self) -> Ring | None:
        return Ring(self.vertices) if len(self.vertices) >= RING_MIN_VERTICES else None

    def _nearest(self, x, band=math.inf, points=True):
        """(distance, nearest point or None) of points x (m, 2) to the boundary: exact below band, else band (point
        NaN); the ring's R-tree for the points its rounds leave open (:meth:`Ring.settle`), or GEOS for all."""
        import shapely

        if self._ring is None:
            dist, near, open_ = np.empty(len(x)), np.full(x.shape, np.nan), np.ones(len(x), bool)
        else:
            dist, near, open_ = self._ring.nearest(x, band)
        if open_.any():
            if self._ring is not None:
                dist[open_], near[open_] = self._ring.settle(x[open_])
            elif points:
                pts = shapely.points(x[open_])
                near[open_] = shapely.get_coordinates(shapely.shortest_line(self._shape.exterior, pts))[0::2]
                dist[open_] = np.linalg.norm(x[open_] - near[open_], axis=1)
            else:
                dist[open_] = shapely.distance(self._shape.exterior, shapely.points(x[open_]))
            band = np.broadcast_to(np.asarray(band, float), len(x))
            clipped = open_ & (dist >= band)
            dist[clipped], near[clipped] = band[clipped], np.nan
        return dist, (near if points else None)

    def phi(self, x):
        return self.phi_clip(x)

    def phi_clip(self, x, lo=-math.inf, hi=math.inf):
        x = np.asarray(x, float).reshape(-1, 2)
        lo, hi = (np.broadcast_to(np.asarray(v, float), len(x)) for v in (lo, hi))
        inside = self.inside(x)
        if self._ring is None:                                       # GEOS: the exact distance costs the same
            dist, _ = self._nearest(x, points=False)
        else:
            near = np.minimum(-lo, hi)
            dist, _ = self._nearest(x, near, points=False)
            longer = (dist >= near) & np.where(inside, -lo > hi, hi > -lo)   # the side with the wider band
            if longer.any():
                dist[longer], _ = self._nearest(x[longer], np.maximum(-lo, hi)[longer], points=False)
        return np.where(inside, -np.minimum(dist, -lo), np.minimum(dist, hi))

    def inside(self, x):
        import shapely

        x = np.asarray(x, float).reshape(-1, 2)
        return shapely.contains_xy(self._shape, x[:, 0], x[:, 1])

    def outside(self, x):
        import shapely

        x = np.asarray(x, float).reshape(-1, 2)
        return ~shapely.intersects_xy(self._shape, x[:, 0], x[:, 1])

    def phi_and_normal(self, x, eps=None):
        """phi = -+|x - c| and grad phi = sign(phi) (x - c) / |x - c| from one search for the nearest point c of
        the boundary; central differences for the normal where x is on it (within 1e-9 of the polygon's size)."""
        x = np.asarray(x, float).reshape(-1, 2)
        r, c = self._nearest(x)
        inside = self.inside(x)
        d = x - c
        n = np.where(inside[:, None], -d, d) / np.maximum(r, 1e-300)[:, None]
        on = r <= 1e-9 * float(np.max(self.bounds()[1] - self.bounds()[0]))
        if on.any():
            n[on] = Domain.normal(self, x[on], eps)
        return np.where(inside, -r, r), n

    def normal(self, x, eps=None):
        return self.phi_and_normal(x, eps)[1]

    def bounds(self):
        return np.array([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    def exact_measure(self):
        x, y = self.vertices[:, 0], self.vertices[:, 1]
        with np.errstate(over="ignore", invalid="ignore"):   # huge vertices: inf, refused by domain_from_spec
            return float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2.0)

    def describe(self):
        return {"polygon": {"vertices": self.vertices.tolist()}}


_MEASURES: dict[str, float] = {}   # Csg.measure's quadratures, by shape


@dataclass
class Csg(Domain):
    """union (min phi), intersection (max phi) or difference (first minus the rest: max(phi_0, -phi_k))."""

    op: str
    parts: list

    def __post_init__(self):
        self.dim = self.parts[0].dim
        if any(p.dim != self.dim for p in self.parts):
            raise CloudError(f"cloud.domain.{self.op}: parts of different dimensions")

    def measure(self):
        """The quadrature of :class:`Domain`, once per process for each shape (a cloud's build asks three times, and
        validate, the run and each case of a sweep build the domain again): kept by the shape's scene mapping, each
        mesh by its contents (:func:`content_spec`)."""
        import json

        key = json.dumps([self.dim, content_spec(self.describe())], sort_keys=True)
        if key not in _MEASURES:
            while len(_MEASURES) >= MEASURE_CACHE:
                _MEASURES.pop(next(iter(_MEASURES)))   # the oldest
            groups = self._apart()
            _MEASURES[key] = (quadrature_measure(self) if len(groups) == 1 else
                              sum(g[0].measure() if len(g) == 1 else quadrature_measure(Csg("union", g)) for g in groups))
        return _MEASURES[key]

    def _apart(self) -> list:
        """A union's parts in groups whose bounding boxes meet no other group's (one group for another op): the groups
        are disjoint, so |Omega| is the sum of theirs, each measured over its own box (exactly for a part alone with
        a closed form), where one quadrature over the union's box spends its cells between them."""
        if self.op != "union":
            return [self.parts]
        boxes = [p.bounds() for p in self.parts]
        group = list(range(len(self.parts)))
        for i in range(len(boxes)):
            for j in range(i):
                if np.all(boxes[i][0] <= boxes[j][1]) and np.all(boxes[j][0] <= boxes[i][1]):
                    old, new = group[i], group[j]
                    group = [new if g == old else g for g in group]
        return [[p for p, g in zip(self.parts, group) if g == k] for k in sorted(set(group))]

    def phi(self, x):
        return self.phi_clip(x)

    def phi_clip(self, x, lo=-math.inf, hi=math.inf):
        """The parts' phi clipped and combined, part by part: a later part is needed only where it can change the
        value v so far, so it is clipped there too (union: above max(v, 0); intersection: below min(v, 0); a
        subtracted part, whose -phi enters: above max(-v, 0)). Clipping commutes with min and max, and
        clip(-a, lo, hi) = -clip(a, -hi, -lo): the result is clip(phi, lo, hi), exact; a polygon part far from
        where it matters costs one k-d query a point."""
        return self._combine(x, lo, hi)[0]

    def _combine(self, x, lo=-math.inf, hi=math.inf):
        """(:meth:`phi_clip`, the index of the part that gives each value; the first part's on a tie)."""
        v = self.parts[0].phi_clip(x, lo, hi)
        owner = np.zeros(len(v), np.int64)
        for k, part in enumerate(self.parts[1:], start=1):
            if self.op == "union":
                p = part.phi_clip(x, lo, np.minimum(hi, np.maximum(v, 0.0)))
                take = p < v
            elif self.op == "intersection":
                p = part.phi_clip(x, np.maximum(lo, np.minimum(v, 0.0)), hi)
                take = p > v
            else:
                p = -part.phi_clip(x, -hi, np.minimum(-lo, np.maximum(-v, 0.0)))
                take = p > v
            v = np.where(take, p, v)
            owner[take] = k
        return v, owner

    def phi_and_normal(self, x, eps=None):
        """(phi, grad phi): the normal of the part that gives phi at each point (reversed for a subtracted part),
        from that part's own :meth:`phi_and_normal` (a polygon's or a mesh's exact one, central differences of a
        primitive's phi with this domain's eps), called on the points it owns only. At a crease, where two parts
        give the same value, the first part's normal. Central differences of the combination cost 2d + 1
        evaluations of every part."""
        x = np.asarray(x, float).reshape(-1, self.dim)
        eps = eps or 1e-6 * float(np.max(self.bounds()[1] - self.bounds()[0]))
        v, owner = self._combine(x)
        n = np.empty_like(x)
        for k, part in enumerate(self.parts):
            mine = owner == k
            if mine.any():
                n[mine] = part.phi_and_normal(x[mine], eps)[1] * (-1.0 if self.op == "difference" and k else 1.0)
        return v, n

    def normal(self, x, eps=None):
        return self.phi_and_normal(x, eps)[1]

    def inside(self, x):
        """phi < 0 from the parts' own tests: min < 0 (union), max < 0 (intersection), phi_0 < 0 < phi_k (difference)."""
        if self.op == "union":
            return np.any([p.inside(x) for p in self.parts], axis=0)
        if self.op == "intersection":
            return np.all([p.inside(x) for p in self.parts], axis=0)
        return self.parts[0].inside(x) & np.all([p.outside(x) for p in self.parts[1:]], axis=0)

    def outside(self, x):
        if self.op == "union":
            return np.all([p.outside(x) for p in self.parts], axis=0)
        if self.op == "intersection":
            return np.any([p.outside(x) for p in self.parts], axis=0)
        return self.parts[0].outside(x) | np.any([p.inside(x) for p in self.parts[1:]], axis=0)

    def bounds(self):
        b = np.stack([p.bounds() for p in self.parts])
        if self.op == "union":
            return np.array([b[:, 0].min(axis=0), b[:, 1].max(axis=0)])
        if self.op == "intersection":
            return np.array([b[:, 0].max(axis=0), b[:, 1].min(axis=0)])
        return b[0]

    def describe(self):
        return {self.op: [p.describe() for p in self.parts]}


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
    origin, alive = np.arange(len(faces)), np.ones(len(faces), bool)
    queue, left, most = list(np.flatnonzero(slim)), [], 3 * len(faces) + 8
    while queue and len(faces) < most:                                       # never feeds on its own output for long
        k = queue.pop(0)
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
        p, q, u = n[(r + 1) % 3], n[(r + 2) % 3], n[r]                       # the triangle is (p, q, u) in order
        new = np.array([[p, v, u], [v, q, u]])
        alive[across[0]] = False
        extra_slim, extra_longest = thin(new)
        queue += [len(faces) + i for i in np.flatnonzero(extra_slim)]
        faces, origin = np.vstack([faces, new]), np.r_[origin, origin[across], origin[across]]
        alive, longest = np.r_[alive, True, True], np.r_[longest, extra_longest]
    return faces[alive], origin[alive], [int(origin[k]) for k in left + queue if alive[k]]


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


def on_grid(axes: list, f) -> np.ndarray:
    """f(points) at the nodes of the grid with these coordinates per axis, as an array of the grid's shape:
    GRID_POINTS points at a time, in slabs of the first axis (bounded host memory)."""
    shape = tuple(len(a) for a in axes)
    values = np.empty(shape)
    rest = np.stack(np.meshgrid(*axes[1:], indexing="ij"), axis=-1).reshape(-1, len(axes) - 1)
    per = max(1, GRID_POINTS // len(rest))
    for k in range(0, shape[0], per):
        first = np.repeat(axes[0][k:k + per], len(rest))
        values[k:k + per] = f(np.column_stack([first, np.tile(rest, (len(first) // len(rest), 1))])).reshape(
            (-1, *shape[1:]))
    return values


def _inside_a_corner(domain: Domain, lows: np.ndarray, h: np.ndarray) -> bool:
    """Whether phi < 0 at a corner of any of the cells with these lower corners (cells of sides h)."""
    d = domain.dim
    step = np.stack(np.meshgrid(*[[0.0, 1.0]] * d, indexing="ij"), axis=-1).reshape(-1, d) * h
    chunk = max(1, GRID_POINTS // len(step))
    for s in range(0, len(lows), chunk):
        if np.any(domain.phi((lows[s:s + chunk][:, None, :] + step).reshape(-1, d)) < 0):
            return True
    return False


def quadrature_measure(domain: Domain, cells: int | None = None) -> float:
    """|Omega| by the midpoint rule on cells of the bounding box, each counted by its inside fraction
    clip(1/2 - phi/w, 0, 1), linear across the cell: second order for smooth boundaries. The cells are as near cubic
    as the box allows, about |box|^(1/d) / cells (QUADRATURE_CELLS) a side, and w is their shortest side: the ramp's
    width must be the cell's extent along the normal, which makes it exact for the box's own walls and nearly so for
    any plane along an axis (an isotropic width over elongated cells is not). Adaptive, with the uniform grid's sum:
    a block of 2^k cells a side whose centre is farther from the boundary than its half-diagonal is counted whole
    (phi is 1-Lipschitz: each of its cells has the fraction 0 or 1), the others split, so phi is evaluated near
    the boundary only (docs/domains.md, "The measure of a CSG domain")."""
    b = domain.bounds()
    d = domain.dim
    m = cells or QUADRATURE_CELLS[d]
    extent = b[1] - b[0]
    n = np.maximum(1, np.rint(extent / (float(np.prod(extent)) ** (1.0 / d) / m))).astype(np.int64)   # cells per axis
    h = extent / n
    w = float(h.min())
    size = 1 << max(0, int(np.log2(n.max() / QUADRATURE_BLOCKS)))            # cells a side of the first blocks
    corner = np.stack(np.meshgrid(*[np.arange(0, v, size) for v in n], indexing="ij"), axis=-1).reshape(-1, d)
    whole, fractions, band = 0, 0.0, None
    half = 0.5 * float(np.linalg.norm(h))                                    # a cell's half-diagonal
    while len(corner):
        # a block whose centre is this far from the boundary holds cells of fraction 0 or 1 only (|phi| >= w/2 at
        # each cell's centre); a block refined from one nearer than its parent's threshold is within band of the
        # boundary, so phi_clip need not sign any point beyond its band (a mesh's costliest step)
        threshold = (size - 1) * half + 0.5 * w
        band = threshold if band is None else band + size * half
        centres = b[0] + (corner + 0.5 * size) * h
        phi = np.concatenate([domain.phi_clip(centres[s:s + GRID_POINTS], -band, band)
                              for s in range(0, len(centres), GRID_POINTS)])
        if size == 1:
            if whole == 0 and not np.any(phi < 0) and not _inside_a_corner(domain, b[0] + corner * h, h):
                return 0.0   # phi >= 0 at every cell's centre and corner: no inside (a disc minus the same disc)
            fractions = float(np.sum(np.clip(0.5 - phi / w, 0.0, 1.0)))
            break
        whole += int(np.count_nonzero(phi <= -threshold)) * size**d
        band = threshold
        size //= 2
        step = np.stack(np.meshgrid(*[[0, size]] * d, indexing="ij"), axis=-1).reshape(-1, d)
        corner = (corner[np.abs(phi) < threshold][:, None, :] + step).reshape(-1, d)
        corner = corner[np.all(corner < n, axis=1)]                          # beyond the box: outside
    return (whole + fractions) * float(np.prod(h))


# --------------------------------------------------------------------------------------------- scene mapping

def _vec(spec: dict, key: str, where: str, dim: int) -> np.ndarray:
    if key not in spec:
        raise CloudError(f"{where}.{key}: required")
    try:
        v = np.asarray(spec[key], float)
    except (TypeError, ValueError):
        v = np.zeros(0)   # not numbers: refused below
    if v.shape != (dim,) or not np.all(np.isfinite(v)):
        raise CloudError(f"{where}.{key}: expected {dim} finite numbers, got {spec[key]!r}")
    return v


def _positive(spec: dict, key: str, where: str) -> float:
    v = spec.get(key)
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not (v > 0 and math.isfinite(v)):
        raise CloudError(f"{where}.{key}: expected a positive number, got {v!r}")
    return float(v)


DOMAIN_KEYS = {"box": ("min", "max"), "disc": ("centre", "radius"), "sphere": ("centre", "radius"),
               "polygon": ("vertices",), "mesh": ("path",)}   # a primitive's parameters: any other key is refused


FILE_KEYS = {"mesh": "path", "polygon": "vertices"}   # a primitive's key that may name a file (polygon: a string)


def resolve_domain_paths(spec, base) -> None:
    """Make every relative file of a domain mapping (``mesh: {path: ...}``, ``polygon: {vertices: FILE}``) absolute
    where it names a file under ``base`` (the scene's folder, or a cloud file's for the domain it stores), in place; a
    path found nowhere stays as given, for the message that names it."""
    if isinstance(spec, list):
        for part in spec:
            resolve_domain_paths(part, base)
    elif isinstance(spec, dict):
        for kind, body in spec.items():
            key = FILE_KEYS.get(kind)
            if key is not None and isinstance(body, dict) and isinstance(body.get(key), str) and base is not None:
                given = os.path.expanduser(body[key])
                if not os.path.isabs(given) and os.path.lexists(os.path.join(base, given)):
                    body[key] = os.path.abspath(os.path.join(base, given))
            elif kind in ("union", "intersection", "difference"):
                resolve_domain_paths(body, base)


def read_vertices(path: str, at: str) -> np.ndarray:
    """A polygon's vertices from a file: ``.npy`` (an (N, 2) array) or text of two columns x, y (comma or whitespace
    separated, one header line allowed), for outlines too long for a scene (docs/domains.md)."""
    if (why := not_a_file(path)) is not None:
        raise CloudError(f"{at}.vertices: {why} (a string names a file of vertices, .npy or text x, y; expected that, "
                         "or at least 3 points [x, y] of finite numbers)")
    try:
        if path.lower().endswith(".npy"):
            v = np.load(path, allow_pickle=False)
        else:
            with open(path, encoding="utf-8-sig") as fh:
                lines = [ln for ln in fh.read().splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
            sep = "," if lines and "," in lines[0] else None
            try:
                float(lines[0].split(sep)[0]) if lines else None
            except ValueError:
                lines = lines[1:]   # a header line (x, y)
            v = np.loadtxt(lines, delimiter=sep, ndmin=2) if lines else np.zeros((0, 2))
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise CloudError(f"{at}.vertices: cannot read {path} as vertices ({str(exc)[:100]}); expected a .npy array "
                         "(N, 2) or text of two columns x, y") from None
    if v.dtype.kind not in "iuf" or v.ndim != 2 or v.shape[1] != 2:
        raise CloudError(f"{at}.vertices: {path} holds an array of {v.dtype} of shape {v.shape}; expected (N, 2) "
                         "numbers x, y")
    return v.astype(np.float64)


def domain_from_spec(spec, dim: int, where: str = "cloud.domain", top: bool = True) -> Domain:
    """A Domain from the scene's mapping (or the legacy box list [[lo...], [hi...]]); a combination (``top``: not a
    part of another) must enclose a region: CloudError if its bounds or quadrature measure say it is empty."""
    if spec is None:
        return Box(np.zeros(dim), np.ones(dim))
    if isinstance(spec, (list, tuple)):
        b = np.asarray(spec, float)
        if b.shape != (2, dim) or not np.all(b[1] > b[0]):
            raise CloudError(f"{where}: expected [[lo...], [hi...]] with hi > lo in {dim}D, got {spec!r}")
        return Box(b[0], b[1])
    if not isinstance(spec, dict) or len(spec) != 1:
        got = f"got the keys {', '.join(map(str, spec))}" if isinstance(spec, dict) and spec else f"got {spec!r:.80}"
        raise CloudError(f"{where}: expected a mapping of exactly one key, one of box, disc, sphere, polygon, mesh, "
                         f"union, intersection, difference ({got})")
    (kind, body), = spec.items()
    at = f"{where}.{kind}"
    if kind in ("union", "intersection", "difference"):
        if not isinstance(body, list) or len(body) < 2:
            raise CloudError(f"{at}: expected a list of at least two domains")
        region = Csg(kind, [domain_from_spec(p, dim, f"{at}[{k}]", top=False) for k, p in enumerate(body)])
        if top:
            b = region.bounds()
            with np.errstate(all="ignore"):   # a box beyond float64's range: named below, not warned about
                measure = region.measure() if np.all(np.isfinite(b)) and np.all(b[1] > b[0]) else 0.0
            if not math.isfinite(measure):
                raise CloudError(f"{at}: float64 cannot measure the domain (|Omega| = {measure:g} over its bounding "
                                 f"box {b.tolist()}); expected a domain at most 1e30 across (give its lengths in "
                                 "other units)")
            if not measure > 0:
                expected = {"intersection": "parts that overlap", "union": "parts that enclose a region",
                            "difference": "a first part that the others do not cover"}[kind]
                raise CloudError(f"{at}: the domain is empty (|Omega| = {measure:g} by quadrature over its bounding "
                                 f"box {np.round(b, 12).tolist()}): its parts leave no region; expected {expected}")
        return region
    if not isinstance(body, dict):
        keys = DOMAIN_KEYS.get(kind)
        form = f" {{{kind}: {{{', '.join(f'{k}: ...' for k in keys)}}}}}" if keys else ""
        raise CloudError(f"{at}: expected a mapping of its parameters{form} (got {str(body)[:80]})"
                         + (" (a box as a list is cloud.domain: [[lo...], [hi...]], without the key)"
                            if kind == "box" and isinstance(body, list) else ""))
    unknown = sorted(set(map(str, body)) - set(DOMAIN_KEYS.get(kind, body)))
    if unknown:   # worded as the scene's own unknown keys (app/scene.py)
        import difflib

        near = difflib.get_close_matches(unknown[0], DOMAIN_KEYS[kind], n=1, cutoff=0.5)
        hint = (f"; did you mean {at}.{near[0]}?" if near else f"; known keys: {', '.join(DOMAIN_KEYS[kind])}")
        if kind == "mesh" and unknown[0] == "cell":
            hint = " (a mesh's distance is exact now: there is no grid to size); remove it"
        raise CloudError(f"{at}.{unknown[0]}: unknown key{hint}")
    if kind == "box":
        lo, hi = _vec(body, "min", at, dim), _vec(body, "max", at, dim)
        if not np.all(hi > lo):
            raise CloudError(f"{at}: expected max > min on every axis")
        return Box(lo, hi)
    if kind in ("disc", "sphere"):
        if (kind == "disc") != (dim == 2):
            raise CloudError(f"{at}: a {kind} is {'2' if kind == 'disc' else '3'}D but the scene says dim: {dim}")
        return Ball(_vec(body, "centre", at, dim), _positive(body, "radius", at))
    if kind == "mesh":
        if dim != 3:
            raise CloudError(f"{at}: a mesh domain is 3D but the scene says dim: {dim}")
        path = body.get("path")
        if not isinstance(path, str) or not path:
            raise CloudError(f"{at}.path: expected the path of a closed surface mesh (.stl, .obj, .ply)")
        if (why := not_a_file(path)) is not None:
            raise CloudError(f"{at}.path: {why}")
        return _checked_mesh(path, os.path.abspath(path), sha256_of(path))
    if kind == "polygon":
        if dim != 2:
            raise CloudError(f"{at}: a polygon is 2D but the scene says dim: {dim}")
        given = body.get("vertices", [])
        try:
            v = np.asarray(given, float) if not isinstance(given, str) else None
        except (TypeError, ValueError):
            v = np.zeros((0, 2))   # not numbers: refused below
        if v is None:
            v = read_vertices(given, at)
        if v.ndim != 2 or v.shape[1] != 2 or len(v) < 3 or not np.all(np.isfinite(v)):
            raise CloudError(f"{at}.vertices: expected at least 3 points [x, y] of finite numbers "
                             f"(got {body.get('vertices')!r:.120})")
        import shapely

        poly = Polygon(v)
        area = poly.exact_measure()
        crossing = math.isfinite(area) and not poly._shape.is_valid and shapely.area(shapely.make_valid(poly._shape)) > 0
        if not crossing and (not area > 0 or not math.isfinite(area)):   # a bow-tie's lobes cancel in the shoelace
            raise CloudError(f"{at}.vertices: the polygon's area is {area:g}; expected a positive finite area")
        if not poly._shape.is_valid:
            raise CloudError(f"{at}.vertices: expected a simple polygon, its vertices in order; this one is not "
                             f"({shapely.is_valid_reason(poly._shape)}): split it into simple ones and combine "
                             "them with union or difference")
        return poly
    raise CloudError(f"{where}: unknown domain {kind!r}; expected box, disc, sphere, polygon, mesh, union, "
                     "intersection, difference")


@functools.lru_cache(maxsize=MESH_CACHE)
def _checked_mesh(path: str, where: str, digest: str) -> Mesh:
    """The Mesh of the file ``path`` (``where`` in full) whose bytes have SHA-256 ``digest``, read and checked once
    per process; a refused one is not kept (lru_cache keeps no exception): it is checked, and refused, again."""
    return Mesh(path)


def domain_files(spec) -> list[tuple[str, str]]:
    """(kind, path) of every file in a ``cloud.domain`` mapping (meshes, polygons' vertices files), nested ones
    included (inputs no run may remove)."""
    if isinstance(spec, list):
        return [p for part in spec for p in domain_files(part)]
    if not isinstance(spec, dict):
        return []
    out = []
    for kind, body in spec.items():
        key = FILE_KEYS.get(kind)
        if key is not None and isinstance(body, dict) and isinstance(body.get(key), str):
            out.append((kind, body[key]))
        elif kind in ("union", "intersection", "difference"):
            out += domain_files(body)
    return out


def content_spec(spec):
    """A copy of a ``cloud.domain`` mapping with each file (a mesh's path, a polygon's vertices file) replaced by
    ``sha256:`` of its bytes: what the scene hash and the relax cache key read, so that an edited mesh is a different
    domain, a renamed one not."""
    if isinstance(spec, list):
        return [content_spec(part) for part in spec]
    if not isinstance(spec, dict):
        return spec
    out = {}
    for kind, body in spec.items():
        key = FILE_KEYS.get(kind)
        if key is not None and isinstance(body, dict) and isinstance(body.get(key), str):
            body = dict(body, **{key: "sha256:" + sha256_of(body[key])})
        out[kind] = content_spec(body) if kind in ("union", "intersection", "difference") else body
    return out


# --------------------------------------------------------------------------------------------- clouds in a domain

def near_lattice(domain: Domain, base: np.ndarray, first: np.ndarray, count: np.ndarray, dx: float, lo: float,
                  hi: float) -> np.ndarray:
    """The lattice points base + (k + 1/2) dx, first <= k < first + count per axis, of the blocks that may hold a
    point with lo < phi <= hi, in row-major order of k (as a full meshgrid gives them). phi is 1-Lipschitz (CSG's
    min and max of such), so a block whose centre has phi beyond [lo - r, hi + r], r its half-diagonal, holds none;
    blocks are split from about QUADRATURE_BLOCKS a side down to LATTICE_BLOCK cells, so memory and time follow
    the points near the band, not the box (a union of parts far apart, a thin shell's layers)."""
    d = len(count)
    size = 1 << max(0, int(math.ceil(math.log2(max(float(count.max()) / QUADRATURE_BLOCKS, 1.0)))))
    corner = np.stack(np.meshgrid(*[np.arange(0, v, size) for v in count], indexing="ij"), axis=-1).reshape(-1, d)
    while True:
        r = 0.5 * math.sqrt(d) * size * dx * (1 + 1e-9)
        centres = base + (first + corner + 0.5 * size) * dx
        v = np.concatenate([domain.phi_clip(centres[s:s + GRID_POINTS], lo - 2 * r, hi + 2 * r)
                            for s in range(0, len(centres), GRID_POINTS)]) if len(centres) else np.zeros(0)
        corner = corner[(v > lo - r) & (v <= hi + r)]
        if size <= LATTICE_BLOCK:
            break
        size //= 2
        step = np.stack(np.meshgrid(*[[0, size]] * d, indexing="ij"), axis=-1).reshape(-1, d)
        corner = (corner[:, None, :] + step).reshape(-1, d)
        corner = corner[np.all(corner < count, axis=1)]
    offsets = np.stack(np.meshgrid(*[np.arange(size)] * d, indexing="ij"), axis=-1).reshape(-1, d)
    k = (corner[:, None, :] + offsets).reshape(-1, d)
    k = k[np.all(k < count, axis=1)]
    k = k[np.lexsort(tuple(k[:, a] for a in reversed(range(d))))]
    return base + (first + k + 0.5) * dx


def _groups(domain: Domain) -> list:
    """(region, box) pieces whose boxes a halton/random fill samples apart: each group of a union's parts far from
    the others (Csg._apart) alone, else the whole domain in its box."""
    if isinstance(domain, Csg) and domain.op == "union":
        groups = domain._apart()
        if len(groups) > 1:
            return [(g[0] if len(g) == 1 else Csg("union", g)) for g in groups]
    return [domain]


def fill(domain: Domain, layout: str, n: int, rng: np.random.Generator, scramble: bool = True, seed: int = 0,
         jitter: float = 0.5) -> tuple[np.ndarray, float]:
    """Interior nodes and the spacing dx = (|Omega|/n)^(1/d): exactly n for halton/random (each separate part of a
    union sampled in its own box, with its share of n), the lattice's count (nearest to n) for cartesian/jittered
    (the lattice built near the domain only, :func:`near_lattice`)."""
    d = domain.dim
    b = domain.bounds()
    measure = domain.measure()
    dx = (measure / n) ** (1.0 / d)
    if layout in ("halton", "random"):
        pieces = _groups(domain)
        sizes = [p.measure() for p in pieces]
        boxes = [float(np.prod(np.diff(p.bounds(), axis=0))) for p in pieces]
        ratio = sum(sizes) / sum(boxes)
        if n / ratio > FILL_SAMPLES:   # rejection sampling draws n / ratio points: refuse before hours of it
            raise CloudError(f"cloud.domain: the domain fills {ratio:.3g} of its bounding box "
                             f"{np.round(b, 12).tolist()}{' (of its parts’ boxes)' if len(pieces) > 1 else ''}: "
                             f"placing {n} {layout} nodes would draw about {n / ratio:.3g} samples, more than "
                             f"{FILL_SAMPLES:.0g}; expected a domain that fills more of its box (a thinner domain needs "
                             "fewer cloud.n, or split it into parts far apart, combined with union)")
        share = np.array(sizes) / sum(sizes) * n                      # n split by measure, largest remainders
        counts = np.floor(share).astype(np.int64)
        counts[np.argsort(counts - share)[:n - int(counts.sum())]] += 1
        out = [_sample(p, layout, int(c), rng, scramble, seed) for p, c in zip(pieces, counts) if c > 0]
        return np.concatenate(out), dx
    if layout not in ("cartesian", "jittered"):
        raise CloudError(f"cloud.layout: expected cartesian, halton, jittered or random, got {layout!r}")
    m = np.maximum(1, np.rint((b[1] - b[0]) / dx)).astype(np.int64)
    p = near_lattice(domain, b[0], np.full(d, -1), m + 2, dx, -math.inf, 0.0)
    p = p[domain.inside(p)]
    if layout == "jittered":
        p = domain.project_inside(p + (rng.random(p.shape) - 0.5) * jitter * dx, margin=1e-9 * dx)
    return p, dx


def _sample(domain: Domain, layout: str, n: int, rng: np.random.Generator, scramble: bool, seed: int) -> np.ndarray:
    """n halton or random points inside ``domain``, by rejection from its bounding box."""
    d = domain.dim
    b = domain.bounds()
    out, total = [], 0
    if layout == "halton":
        from scipy.stats import qmc
        sampler = qmc.Halton(d=d, scramble=scramble, seed=seed)
    tries = 0
    while total < n:
        tries += 1
        if total == 0 and tries > 64:   # a region the quadrature saw but no sample hits: never loop forever
            raise CloudError(f"cloud.domain: no {layout} point of 64 batches fell inside the domain; it is too "
                             "thin for its bounding box")
        batch = max(1024, 2 * (n - total))
        u = sampler.random(batch) if layout == "halton" else rng.random((batch, d))
        p = b[0] + u * (b[1] - b[0])
        p = p[domain.inside(p)]
        out.append(p)
        total += len(p)
    return np.concatenate(out)[:n]


def boundary_layers(domain: Domain, dx: float, layers: int) -> np.ndarray:
    """Fixed nodes in ``layers`` layers that follow the boundary: lattice nodes of the band 0 < phi <= layers dx,
    each moved onto the level set phi = (k - 1/2) dx of its layer k, then thinned to a spacing of about dx."""
    from scipy.spatial import cKDTree

    d = domain.dim
    b = domain.bounds()
    pad = (layers + 1) * dx
    m = np.ceil((b[1] - b[0] + 2 * pad) / dx).astype(np.int64)
    p = near_lattice(domain, b[0] - pad, np.zeros(d, np.int64), m, dx, 0.0, layers * dx)
    phi = domain.phi_clip(p, -dx, pad)
    band = (phi > 0) & (phi <= layers * dx)
    p, phi = p[band], phi[band]
    k = np.ceil(phi / dx)
    target = (k - 0.5) * dx
    for _ in range(3):
        phi_p, n = domain.phi_and_normal(p)
        p = p - (phi_p - target)[:, None] * n
    keep = np.ones(len(p), bool)
    tree = cKDTree(p)
    pairs = tree.query_pairs(0.6 * dx, output_type="ndarray")
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))] if len(pairs) else pairs
    for i, j in pairs:   # greedy thinning in a fixed order, the lower index stays
        if keep[i] and keep[j]:
            keep[j] = False
    return p[keep]
