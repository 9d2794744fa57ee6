"""Domains as signed distance functions (docs/domains.md): the primitives, polygons, CSG, and their measure.

``phi(x) < 0`` inside, ``> 0`` outside, ``|phi|`` the distance to the boundary (exact for the primitives;
for CSG the usual min/max combination, exact away from the creases), on the host (NumPy; polygons with
shapely and SciPy's k-d tree).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from taichi_sph.core.spec_files import content_spec
from taichi_sph.errors import CloudError

QUADRATURE_CELLS = {2: 2048, 3: 192}   # |box|^(1/d) / the side of the (near cubic) midpoint cells for |Omega| of CSG
QUADRATURE_BLOCKS = 16                 # blocks of cells along the longest side where the adaptive quadrature starts
GRID_POINTS = 2**20  # grid points evaluated at a time by Domain.phi_on_grid
MEASURE_CACHE = 64     # CSG measures a process keeps (Csg.measure), by the shape's mapping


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

    def phi_and_normal(self, x, eps=None):
        """(phi, grad phi) in closed form: outside, towards the nearest point of the box; inside, the nearest face's
        normal (where faces tie, as at the centre, the first of them: phi has no gradient there)."""
        x = np.asarray(x, float)
        c, half = 0.5 * (self.lo + self.hi), 0.5 * (self.hi - self.lo)
        side = np.where(x >= c, 1.0, -1.0)
        q = np.abs(x - c) - half
        out = np.maximum(q, 0.0)
        far = np.linalg.norm(out, axis=1)
        phi = far + np.minimum(q.max(axis=1), 0.0)
        n = np.zeros_like(x)
        beyond = far > 0
        n[beyond] = out[beyond] / far[beyond, None]
        within = np.flatnonzero(~beyond)
        n[within, np.argmax(q[within], axis=1)] = 1.0
        return phi, n * side

    def normal(self, x, eps=None):
        return self.phi_and_normal(x, eps)[1]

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

    def phi_and_normal(self, x, eps=None):
        """(phi, grad phi) in closed form: the radial direction (at the centre, none: phi has no gradient there)."""
        r = np.asarray(x, float) - self.centre
        big = np.max(np.abs(r), axis=1, keepdims=True)   # scaled first: |r| of 1e-200 would underflow to 0
        u = r / np.where(big > 0, big, 1.0)
        length = np.linalg.norm(u, axis=1)
        return np.linalg.norm(r, axis=1) - self.radius, u / np.maximum(length, 1.0)[:, None]

    def normal(self, x, eps=None):
        return self.phi_and_normal(x, eps)[1]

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

    @classmethod
    def checked(cls, vertices: np.ndarray, at: str) -> Polygon:
        """The polygon of these vertices (finite, at least 3), refused (CloudError at ``at``.vertices) unless its area
        is positive and finite and it is simple."""
        import shapely

        poly = cls(vertices)
        area = poly.exact_measure()
        shape = poly._shape
        crossing = math.isfinite(area) and not shape.is_valid and shapely.area(shapely.make_valid(shape)) > 0
        if not crossing and (not area > 0 or not math.isfinite(area)):   # a bow-tie's lobes cancel in the shoelace
            raise CloudError(f"{at}.vertices: the polygon's area is {area:g}; expected a positive finite area")
        if not poly._shape.is_valid:
            raise CloudError(f"{at}.vertices: expected a simple polygon, its vertices in order; this one is not "
                             f"({shapely.is_valid_reason(poly._shape)}): split it into simple ones and combine "
                             "them with union or difference")
        return poly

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
        with np.errstate(over="ignore", invalid="ignore"):   # huge vertices: inf, refused by Polygon.checked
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
            groups = self.apart()
            _MEASURES[key] = (quadrature_measure(self) if len(groups) == 1 else
                              sum(g[0].measure() if len(g) == 1 else quadrature_measure(Csg("union", g)) for g in groups))
        return _MEASURES[key]

    def apart(self) -> list:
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

