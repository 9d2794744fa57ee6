"""Domains as signed distance functions (docs/domains.md): primitives, CSG, their measure, filling and fixed layers.

``phi(x) < 0`` inside, ``> 0`` outside, ``|phi|`` the distance to the boundary (exact for the primitives;
for CSG the usual min/max combination, exact away from the creases). On the host (NumPy; polygons with
shapely and SciPy's k-d tree, meshes with trimesh): a domain is built once per cloud from the scene's
``cloud.domain`` mapping, e.g. ``{disc: {centre: [0.5, 0.5], radius: 0.5}}``
or ``{difference: [{box: {min: [0, 0], max: [1, 1]}}, {disc: {centre: [0.5, 0.5], radius: 0.2}}]}``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from taichi_sph.errors import CloudError

QUADRATURE_CELLS = {2: 2048, 3: 192}   # midpoint cells per axis of the bounding box for |Omega| of CSG shapes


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


RING_ROUNDS = (16, 64, 256, 1024)   # pieces of a polygon's ring a point's nearest-point search takes, round by round
RING_CHUNK = 1 << 16          # ... points at a time
RING_PAIRS = 1 << 21          # ... and at most this many (point, piece) pairs at a time (host memory: ~40 bytes a pair)
RING_MAX_PIECES = 200_000     # long edges are cut into pieces no longer than the median edge, up to this many
RING_MIN_VERTICES = 200       # a polygon with fewer vertices measures distances by GEOS alone (benchmarks/bench_polygon.py)


class Ring:
    """The nearest point of a closed polyline, exact, from a k-d tree of the midpoints of its pieces (edges cut no
    longer than the median edge, ``half`` the largest half-length; docs/domains.md, "Polygons with many vertices").

    A piece whose midpoint is at distance m from x is at least m - half from it. So after the k nearest midpoints of x,
    the k-th at distance m_k, the closest of those k pieces, at distance d, is the nearest point of the ring when
    d <= m_k - half, and no point of the ring is nearer than min(d, m_k - half). A point certified neither way after
    the last of :data:`RING_ROUNDS` is left to the caller (``open``)."""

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
    distances and nearest points from :class:`Ring` (exact; GEOS for the few points it leaves open), which takes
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
        NaN); GEOS for the points the ring leaves open (medial points of a ring with many pieces), or for all."""
        import shapely

        if self._ring is None:
            dist, near, open_ = np.empty(len(x)), np.full(x.shape, np.nan), np.ones(len(x), bool)
        else:
            dist, near, open_ = self._ring.nearest(x, band)
        if open_.any():
            pts = shapely.points(x[open_])
            if points:
                near[open_] = shapely.get_coordinates(shapely.shortest_line(self._shape.exterior, pts))[0::2]
                dist[open_] = np.linalg.norm(x[open_] - near[open_], axis=1)
            else:
                dist[open_] = shapely.distance(self._shape.exterior, pts)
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


@dataclass
class Csg(Domain):
    """union (min phi), intersection (max phi) or difference (first minus the rest: max(phi_0, -phi_k))."""

    op: str
    parts: list

    def __post_init__(self):
        self.dim = self.parts[0].dim
        if any(p.dim != self.dim for p in self.parts):
            raise CloudError(f"cloud.domain.{self.op}: parts of different dimensions")

    def phi(self, x):
        return self.phi_clip(x)

    def phi_clip(self, x, lo=-math.inf, hi=math.inf):
        """The parts' phi clipped and combined, part by part: a later part is needed only where it can change the
        value v so far, so it is clipped there too (union: above max(v, 0); intersection: below min(v, 0); a
        subtracted part, whose -phi enters: above max(-v, 0)). Clipping commutes with min and max, and
        clip(-a, lo, hi) = -clip(a, -hi, -lo): the result is clip(phi, lo, hi), exact; a polygon part far from
        where it matters costs one k-d query a point."""
        v = self.parts[0].phi_clip(x, lo, hi)
        for part in self.parts[1:]:
            if self.op == "union":
                v = np.minimum(v, part.phi_clip(x, lo, np.minimum(hi, np.maximum(v, 0.0))))
            elif self.op == "intersection":
                v = np.maximum(v, part.phi_clip(x, np.maximum(lo, np.minimum(v, 0.0)), hi))
            else:
                v = np.maximum(v, -part.phi_clip(x, -hi, np.minimum(-lo, np.maximum(-v, 0.0))))
        return v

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


class Mesh(Domain):
    """A closed triangulated surface (3D, e.g. an STL read by trimesh), sampled once onto a grid of signed distances.

    The distance is that to the nearest of dense surface samples, its sign that of the offset along the
    normal of the sample's face; between grid nodes phi is trilinear. ``cell`` is the grid spacing.
    """

    def __init__(self, path, cell: float | None = None, samples: int = 100_000, grid: bool = True):
        import trimesh

        self.path = str(path)
        try:
            mesh = trimesh.load_mesh(self.path, force="mesh")
        except Exception as exc:  # noqa: BLE001 - trimesh raises many types for unreadable files
            raise CloudError(f"cloud.domain.mesh.path: cannot read {self.path} as a surface mesh ({exc})"[:300]) from None
        if not mesh.is_watertight:
            raise CloudError(f"cloud.domain.mesh.path: {self.path} is not a closed surface (not watertight)")
        self.dim = 3
        self.tri = np.asarray(mesh.triangles, float)
        self._volume = float(abs(mesh.volume))
        lo, hi = mesh.bounds
        size = float(np.max(hi - lo))
        self.cell = cell or size / 64
        pad = 4 * self.cell
        self.lo = lo - pad
        m = np.ceil((hi - lo + 2 * pad) / self.cell).astype(int) + 1
        axes = [self.lo[a] + np.arange(m[a]) * self.cell for a in range(3)]
        self._hi = np.array([ax[-1] for ax in axes])
        if not grid:          # validation: bounds and volume only, no signed distances
            return
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        from scipy.spatial import cKDTree
        surface, face = trimesh.sample.sample_surface(mesh, samples, seed=0)
        dist, k = cKDTree(surface).query(grid)
        # sign from the normal of the face the nearest sample lies on (robust away from sharp concave edges)
        inside = np.einsum("nk,nk->n", grid - surface[k], mesh.face_normals[face[k]]) < 0
        from scipy.interpolate import RegularGridInterpolator
        self._interp = RegularGridInterpolator(axes, np.where(inside, -dist, dist).reshape(tuple(m)))

    def phi(self, x):
        x = np.asarray(x, float)
        inside_grid = np.clip(x, self.lo, self._hi)
        # beyond the grid: the distance to the grid's box added to its value there (an upper bound, positive)
        return self._interp(inside_grid) + np.linalg.norm(x - inside_grid, axis=1)

    def bounds(self):
        return np.array([self.lo + 4 * self.cell, self._hi - 4 * self.cell])

    def exact_measure(self):
        return self._volume

    def describe(self):
        return {"mesh": {"path": self.path}}


def quadrature_measure(domain: Domain, cells: int | None = None) -> float:
    """|Omega| by cells of the bounding box, each counted by its inside fraction clip(1/2 - phi/h, 0, 1)
    (linear across the cell: second order for smooth boundaries), in slabs to bound memory."""
    b = domain.bounds()
    d = domain.dim
    m = cells or QUADRATURE_CELLS[d]
    h = (b[1] - b[0]) / m
    axes = [b[0][a] + (np.arange(m) + 0.5) * h[a] for a in range(d)]
    rest = np.stack(np.meshgrid(*axes[1:], indexing="ij"), axis=-1).reshape(-1, d - 1)
    cell = float(np.prod(h)) ** (1.0 / d)
    inside = 0.0
    for first in axes[0]:
        pts = np.column_stack([np.full(len(rest), first), rest])
        inside += float(np.sum(np.clip(0.5 - domain.phi_clip(pts, -cell, cell) / cell, 0.0, 1.0)))
    return inside * float(np.prod(h))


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


def domain_from_spec(spec, dim: int, where: str = "cloud.domain", grid: bool = True) -> Domain:
    """A Domain from the scene's mapping (or the legacy box list [[lo...], [hi...]]); ``grid=False`` (static
    validation) reads a mesh's bounds and volume without sampling its signed distances."""
    if spec is None:
        return Box(np.zeros(dim), np.ones(dim))
    if isinstance(spec, (list, tuple)):
        b = np.asarray(spec, float)
        if b.shape != (2, dim) or not np.all(b[1] > b[0]):
            raise CloudError(f"{where}: expected [[lo...], [hi...]] with hi > lo in {dim}D, got {spec!r}")
        return Box(b[0], b[1])
    if not isinstance(spec, dict) or len(spec) != 1:
        raise CloudError(f"{where}: expected one of box, disc, sphere, polygon, union, intersection, difference")
    (kind, body), = spec.items()
    at = f"{where}.{kind}"
    if kind in ("union", "intersection", "difference"):
        if not isinstance(body, list) or len(body) < 2:
            raise CloudError(f"{at}: expected a list of at least two domains")
        return Csg(kind, [domain_from_spec(p, dim, f"{at}[{k}]", grid) for k, p in enumerate(body)])
    if not isinstance(body, dict):
        raise CloudError(f"{at}: expected a mapping of its parameters")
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
        if not Path(path).is_file():
            raise CloudError(f"{at}.path: no such file {path!r}")
        return Mesh(path, cell=body.get("cell"), grid=grid)
    if kind == "polygon":
        if dim != 2:
            raise CloudError(f"{at}: a polygon is 2D but the scene says dim: {dim}")
        try:
            v = np.asarray(body.get("vertices", []), float)
        except (TypeError, ValueError):
            v = np.zeros((0, 2))   # not numbers: refused below
        if v.ndim != 2 or v.shape[1] != 2 or len(v) < 3 or not np.all(np.isfinite(v)):
            raise CloudError(f"{at}.vertices: expected at least 3 points [x, y] of finite numbers "
                             f"(got {body.get('vertices')!r:.120})")
        poly = Polygon(v)
        area = poly.exact_measure()
        if not area > 0 or not math.isfinite(area):
            raise CloudError(f"{at}.vertices: the polygon's area is {area:g}; expected a positive finite area")
        if not poly._shape.is_valid:
            import shapely

            raise CloudError(f"{at}.vertices: expected a simple polygon, its vertices in order; this one is not "
                             f"({shapely.is_valid_reason(poly._shape)}): split it into simple ones and combine "
                             "them with union or difference")
        return poly
    raise CloudError(f"{where}: unknown domain {kind!r}; expected box, disc, sphere, polygon, mesh, union, "
                     "intersection, difference")


def content_spec(spec):
    """A copy of a ``cloud.domain`` mapping with each mesh's path replaced by ``sha256:`` of the file's bytes: what
    the scene hash and the relax cache key read, so that an edited mesh is a different domain, a renamed one not."""
    if isinstance(spec, list):
        return [content_spec(part) for part in spec]
    if not isinstance(spec, dict):
        return spec
    out = {}
    for kind, body in spec.items():
        if kind == "mesh" and isinstance(body, dict) and isinstance(body.get("path"), str):
            import hashlib

            body = dict(body, path="sha256:" + hashlib.sha256(Path(body["path"]).read_bytes()).hexdigest())
        out[kind] = content_spec(body) if kind in ("union", "intersection", "difference") else body
    return out


# --------------------------------------------------------------------------------------------- clouds in a domain

def fill(domain: Domain, layout: str, n: int, rng: np.random.Generator, scramble: bool = True, seed: int = 0,
         jitter: float = 0.5) -> tuple[np.ndarray, float]:
    """Interior nodes and the spacing dx = (|Omega|/n)^(1/d): exactly n for halton/random, the lattice's count
    (nearest to n) for cartesian/jittered."""
    d = domain.dim
    b = domain.bounds()
    dx = (domain.measure() / n) ** (1.0 / d)
    if layout in ("halton", "random"):
        out, total = [], 0
        if layout == "halton":
            from scipy.stats import qmc
            sampler = qmc.Halton(d=d, scramble=scramble, seed=seed)
        while total < n:
            batch = max(1024, 2 * (n - total))
            u = sampler.random(batch) if layout == "halton" else rng.random((batch, d))
            p = b[0] + u * (b[1] - b[0])
            p = p[domain.inside(p)]
            out.append(p)
            total += len(p)
        return np.concatenate(out)[:n], dx
    m = np.maximum(1, np.rint((b[1] - b[0]) / dx)).astype(np.int64)
    axes = [b[0][a] + (np.arange(-1, m[a] + 1) + 0.5) * dx for a in range(d)]
    p = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, d)
    p = p[domain.inside(p)]
    if layout == "jittered":
        p = domain.project_inside(p + (rng.random(p.shape) - 0.5) * jitter * dx, margin=1e-9 * dx)
    elif layout != "cartesian":
        raise CloudError(f"cloud.layout: expected cartesian, halton, jittered or random, got {layout!r}")
    return p, dx


def boundary_layers(domain: Domain, dx: float, layers: int) -> np.ndarray:
    """Fixed nodes in ``layers`` layers that follow the boundary: lattice nodes of the band 0 < phi <= layers dx,
    each moved onto the level set phi = (k - 1/2) dx of its layer k, then thinned to a spacing of about dx."""
    from scipy.spatial import cKDTree

    d = domain.dim
    b = domain.bounds()
    pad = (layers + 1) * dx
    m = np.ceil((b[1] - b[0] + 2 * pad) / dx).astype(np.int64)
    axes = [b[0][a] - pad + (np.arange(m[a]) + 0.5) * dx for a in range(d)]
    p = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, d)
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
