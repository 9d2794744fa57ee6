"""Point-cloud layouts (docs/conventions.md §4, docs/domains.md), in NumPy: no Taichi needed.

Box domains: interior nodes fill the box; ``layers`` layers of the same lattice, extended on every
side of the domain, are the fixed (boundary) nodes. All volumes are equal, V = |domain| / n_interior,
so that the interior volumes sum to |domain| for every layout (prod(dx_a) on a full lattice). Any other domain (a signed distance,
:mod:`taichi_sph.core.domains`): interior nodes from :func:`~taichi_sph.core.sampling.fill`, fixed layers
on the level sets of :func:`~taichi_sph.core.sampling.boundary_layers`, volumes |Omega| / n.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from taichi_sph.errors import CloudError

LAYOUTS = ("cartesian", "halton", "jittered", "random", "file")
INSIDE_TOLERANCE = 1e-6   # a moving node with phi > this many dx is outside a non-box domain
# the scales float64 carries (docs/bad_input.md): the kernels take h^(d+2) (h^5 in 3D), volumes are dx^d and
# the error norms V e^2; all stay normal floats at both bounds in 2D and 3D (past 1e-50 and 1e50 a 3D diffusion
# run's norms underflow or overflow). Where the nodes lie, float64 must resolve RESOLUTION dx, the level at which
# the run warns that rounding bounds the relaxation (core.cloud.ROUNDING_WARN; a survey in UTM metres at 1 mm
# spacing rounds 1e-6 dx); coarser, generated nodes round onto each other
MIN_SPACING = 1e-30
MAX_EXTENT = 1e30
RESOLUTION = 1e-3
EPS = float(np.finfo(np.float64).eps)


@dataclass
class CloudArrays:
    """A cloud on the host: positions x (N, d), volumes (N,), fixed flags (N,), its box domain (2, d).

    ``region``: the domain when it is not a box (a :class:`~taichi_sph.core.domains.Domain`; ``domain`` is
    then its bounding box), else None.
    """

    x: np.ndarray
    volume: np.ndarray
    fixed: np.ndarray
    domain: np.ndarray
    layout: str = "file"
    meta: dict = field(default_factory=dict)
    region: object = None

    def __post_init__(self):
        """Shapes and types checked and made what every user of the arrays assumes (float64, boolean flags):
        integer 0/1 flags would make ``~fixed`` -1/-2, and a short array would be read past its end on the device."""
        x = np.asarray(self.x)
        if x.ndim != 2 or x.shape[1] not in (2, 3) or x.dtype.kind not in "fiu":   # complex: the imaginary part
            raise CloudError(f"x: expected positions as real numbers of shape (N, 2) or (N, 3), got shape {x.shape} "
                             f"({x.dtype})")                                        # would be dropped
        n, d = x.shape
        volume, fixed = np.asarray(self.volume), np.asarray(self.fixed)
        domain = np.asarray(self.domain)
        for name, a, shape in (("volume", volume, (n,)), ("fixed", fixed, (n,)), ("domain", domain, (2, d))):
            if a.shape != shape or not (a.dtype.kind in "fiu" or a.dtype == bool):
                raise CloudError(f"{name}: expected {'numbers' if name != 'fixed' else 'flags'} of shape {shape} "
                                 f"for {n} nodes in {d}D, got shape {a.shape} ({a.dtype})")
        if fixed.dtype != bool:
            if not np.all((fixed == 0) | (fixed == 1)):
                raise CloudError(f"fixed: expected flags 0 or 1 (or booleans), got values such as "
                                 f"{fixed[(fixed != 0) & (fixed != 1)][0]}")
            fixed = fixed.astype(bool)
        if not np.all(domain[1] >= domain[0]):   # a flat box (hi = lo) is named by check_scale, as a line or plane
            raise CloudError(f"domain: expected [[lo...], [hi...]] with no hi below its lo, got {domain.tolist()}")
        self.x, self.volume = x.astype(np.float64, copy=False), volume.astype(np.float64, copy=False)
        self.fixed, self.domain = fixed, domain.astype(np.float64, copy=False)

    @property
    def dim(self) -> int:
        return self.x.shape[1]

    @property
    def n_total(self) -> int:
        return self.x.shape[0]

    @property
    def n_interior(self) -> int:
        return int(np.count_nonzero(~self.fixed))

    @property
    def dx(self) -> float:
        """Mean spacing of the moving nodes, (mean V)^(1/d) (equals (|domain|/n)^(1/d) for generated clouds)."""
        return float(np.mean(self.volume[~self.fixed]) ** (1.0 / self.dim))

    def save(self, path: str | Path) -> Path:
        """Write an .npz that ``layout: file`` loads (x, volume, fixed, domain[, domain_spec][, relaxed]), atomically.

        ``domain_spec`` (a JSON string, non-box domains) is the scene mapping that rebuilds the region; ``relaxed``
        (JSON, from ``meta["relaxed"]``) the gradient, kernel, h and level the relax stage reached.""" 
        from taichi_sph.files import atomic_path

        path = Path(path)
        extra = {} if self.region is None else {"domain_spec": np.array(json.dumps(self.region.describe()))}
        if isinstance(self.meta.get("relaxed"), dict):   # what the cloud was relaxed for (readers.relaxed_note)
            extra["relaxed"] = np.array(json.dumps(self.meta["relaxed"], sort_keys=True))
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:   # a name of this process: two saving one cache entry
            np.savez(fh, x=self.x, volume=self.volume, fixed=self.fixed, domain=self.domain, **extra)   # collided
        return path


def _shown(box) -> str:
    """A box as a short list (6 digits), for messages."""
    return "[" + ", ".join("[" + ", ".join(f"{v:.6g}" for v in row) + "]" for row in np.asarray(box, float)) + "]"


def resolution_message(where: str, reach: float, dx: float, what: str) -> str:
    """Why nodes that far from the origin cannot be told apart: float64's step eps |x| against dx."""
    spacing = f"{dx:.3g}" if dx > 0 else "0 (the domain's width is lost to rounding)"
    near = f", at most {RESOLUTION * dx / EPS:.2g} from it" if dx > 0 else ""
    return (f"{where}: {what} lies {reach:.3g} from the origin, where float64 resolves only steps of "
            f"{EPS * reach:.2g} (eps |x|), more than {RESOLUTION:g} of the node spacing dx = {spacing}: the nodes' "
            f"positions would round onto each other; expected coordinates nearer the origin{near} (shift them)")


# float32 runs: the kernel gradients are sigma / h^(d+2) g(q) r (core/kernels.py); h^(d+2) within [1/F32_POWER,
# F32_POWER] leaves sigma g(q) four decades inside float32's 1.2e-38 to 3.4e38
F32_POWER = 1e34


def f32_h_range(dim: int) -> tuple[float, float]:
    """The smoothing lengths a float32 run can carry in ``dim`` dimensions (docs/bad_input.md, scales)."""
    return F32_POWER ** (-1.0 / (dim + 2)), F32_POWER ** (1.0 / (dim + 2))


def check_precision(h: float, dim: int, precision: str, key: str) -> None:
    """Refuse an h whose kernel powers float32 cannot hold (f64's range is checked by :func:`check_scale`)."""
    if precision != "f32":
        return
    lo, hi = f32_h_range(dim)
    if lo <= h <= hi:
        return
    raise CloudError(f"{key}: h = {h:.3g} is too {'small' if h < lo else 'large'} for runtime.precision f32: the "
                     f"kernels' powers 1/h^{dim + 2} would be {h ** -(dim + 2.0):.3g}, and float32 holds 1.2e-38 "
                     f"to 3.4e38; expected {lo:.2g} <= h <= {hi:.2g} in {dim}D (give the domain's lengths in other "
                     "units) or runtime.precision f64")


def check_scale(box, n: int, where: str = "cloud.domain") -> float:
    """Refuse a domain float64 cannot carry: its extent, its distance from the origin against the node spacing
    dx = (|box| / n)^(1/d), or dx itself; returns dx."""
    box = np.asarray(box, dtype=np.float64)
    with np.errstate(over="ignore"):   # sides of a box at +-1e308 overflow to inf: refused below, without a warning
        lengths = box[1] - box[0]
    extent = float(np.max(lengths))
    if not (np.all(np.isfinite(box)) and extent <= MAX_EXTENT):
        span = f"spans {extent:.3g}" if math.isfinite(extent) else "overflows float64"
        raise CloudError(f"{where}: its bounding box {_shown(box)} {span}; expected a domain at most {MAX_EXTENT:g} "
                         "across: float64 cannot hold the kernels' powers h^(d+2) and the volumes of a larger one "
                         "(give its lengths in other units)")
    with np.errstate(divide="ignore"):   # in logs: the product of the sides may underflow; a side lost to rounding is 0
        log_dx = (float(np.sum(np.log(np.maximum(lengths, 0.0)))) - math.log(n)) / len(lengths)
    dx = math.exp(log_dx)
    reach = float(np.max(np.abs(box)))
    flat = np.flatnonzero(~(lengths > 0))
    if len(flat) and extent > 0 and EPS * reach <= RESOLUTION * extent:   # not lost to rounding: really flat
        raise CloudError(f"{where}: its bounding box {_shown(box)} has no extent along {'xyz'[flat[0]]}: the nodes "
                         f"lie on a {'line' if len(lengths) == 2 else 'plane'}; expected a {len(lengths)}D cloud")
    if EPS * reach > RESOLUTION * dx:
        raise CloudError(resolution_message(where, reach, dx, f"its bounding box {_shown(box)} ({n} nodes)"))
    if dx < MIN_SPACING:
        raise CloudError(f"{where}: its node spacing dx = (|box| / n)^(1/d) would be about {dx:.3g} ({n} nodes in "
                         f"the bounding box {_shown(box)}), less than {MIN_SPACING:g}: float64 cannot hold the "
                         "kernels' powers h^(d+2) of such a cloud; expected a larger domain (give its lengths in "
                         "other units) or fewer nodes")
    return dx


def lattice(domain: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Cells per axis m_a = round(L_a/dx) and their sizes dx_a = L_a/m_a, with dx = (|domain|/n)^(1/d); an axis
    shorter than dx/2 takes one cell, and dx is then that of the other axes alone (docs/conventions.md §1)."""
    lengths = domain[1] - domain[0]
    thin = np.zeros(len(lengths), bool)
    while True:
        dx = (np.prod(lengths[~thin]) / n) ** (1.0 / np.count_nonzero(~thin))
        more = thin | (lengths < 0.5 * dx)
        if more.all() or (more == thin).all():
            break
        thin = more
    m = np.where(thin, 1, np.maximum(1, np.rint(lengths / dx))).astype(np.int64)
    return m, lengths / m


def lattice_nodes(domain: np.ndarray, m: np.ndarray, dxa: np.ndarray, layers: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Cell centres (k + 1/2) dx_a for k in [-layers, m_a + layers); returns (x, inside-domain mask)."""
    axes = [np.arange(-layers, m[a] + layers) for a in range(len(m))]
    k = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(m))
    inside = np.all((k >= 0) & (k < m), axis=1)
    return domain[0] + (k + 0.5) * dxa, inside


def check_box_thickness(domain, n: int, layout: str) -> None:
    """CloudError for a box thinner than the node spacing dx = (|box| / n)^(1/d) in a layout that is not a lattice:
    its nodes get the volume dx^d while the fixed layers follow the lattice, of cells as thin as the box (a halton
    plate 0.2 x 0.2 x 0.001 of 80 nodes: fixed nodes 7.8 times too heavy, class mean 28). A cartesian lattice takes
    one cell across, of its own volume."""
    if layout in ("cartesian", "file"):
        return
    domain = np.asarray(domain, dtype=np.float64)
    sides = domain[1] - domain[0]
    dx = float(np.prod(sides) / n) ** (1.0 / len(sides))
    if float(sides.min()) < dx:
        more = n * (dx / float(sides.min())) ** len(sides)
        raise CloudError(f"cloud.domain: the box is too thin for cloud.n = {n} in a {layout} cloud: its smallest side "
                         f"{float(sides.min()):.3g} is less than the node spacing dx = {dx:.3g} (the largest inscribed "
                         f"half-width {0.5 * float(sides.min()):.3g} below dx/2, as a domain's is refused); expected a "
                         f"thicker box, more nodes (about cloud.n >= {more:.2g}), or layout: cartesian (a lattice one "
                         "cell across)")


def make_cloud(layout: str, dim: int, n: int, domain, layers: int = 2, seed: int = 0,
               scramble: bool = True, jitter: float = 0.5) -> CloudArrays:
    """Generate a cloud of n interior nodes (cartesian: the nearest full lattice) plus fixed layers."""
    if dim not in (2, 3):
        raise CloudError(f"dim: expected 2 or 3, got {dim!r}")
    domain = np.asarray(domain, dtype=np.float64)
    if domain.shape != (2, dim) or not np.all(domain[1] > domain[0]):
        raise CloudError(f"cloud.domain: expected [[lo x {dim}], [hi x {dim}]] with every hi above its lo, got "
                         f"{domain.tolist()}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise CloudError(f"cloud.n: expected a positive whole number of interior nodes, got {n!r}")
    if isinstance(layers, bool) or not isinstance(layers, (int, np.integer)) or layers < 0:
        raise CloudError(f"cloud.boundary_layers: expected a whole number >= 0, got {layers!r}")
    if isinstance(jitter, bool) or not isinstance(jitter, (int, float, np.integer, np.floating)) or not 0 <= jitter <= 1:
        raise CloudError(f"cloud.jitter: expected a number between 0 and 1 (of a lattice cell), got {jitter!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise CloudError(f"runtime.seed: expected a whole number >= 0 (it seeds the cloud), got {seed!r}")
    check_scale(domain, n)   # first: the spacing below is then a float64 number
    check_box_thickness(domain, n, layout)
    m, dxa = lattice(domain, n)
    rng = np.random.default_rng(seed)
    lo, lengths = domain[0], domain[1] - domain[0]
    if layout == "cartesian":
        interior, _ = lattice_nodes(domain, m, dxa)
    elif layout == "halton":
        from scipy.stats import qmc

        interior = lo + qmc.Halton(d=dim, scramble=scramble, seed=seed).random(n) * lengths
    elif layout == "random":
        interior = lo + rng.random((n, dim)) * lengths
    elif layout == "jittered":
        # n distinct lattice sites, each moved by up to jitter*dx/2 per axis: from the nearest lattice, or, when
        # it has fewer than n sites, from one refined an axis at a time until it has enough (a site drawn twice
        # would give two nodes closer than the jitter)
        mj = m.copy()
        while int(np.prod(mj)) < n:
            mj[int(np.argmax(lengths / mj))] += 1
        dxj = lengths / mj
        sites, _ = lattice_nodes(domain, mj, dxj)
        pick = rng.choice(len(sites), size=n, replace=False)
        interior = sites[pick] + (rng.random((n, dim)) - 0.5) * jitter * dxj
        interior = np.clip(interior, domain[0], domain[1])
    else:
        raise CloudError(f"cloud.layout: expected one of {', '.join(LAYOUTS[:-1])} for a generated cloud, got {layout!r}")
    boundary, inside = lattice_nodes(domain, m, dxa, layers)
    boundary = boundary[~inside]
    x = np.concatenate([interior, boundary])
    fixed = np.concatenate([np.zeros(len(interior), bool), np.ones(len(boundary), bool)])
    volume = np.full(len(x), float(np.prod(lengths)) / len(interior))   # equal volumes: interior ones sum to |domain|
    order = spatial_order(x, float(dxa.max()))
    return CloudArrays(x=x[order], volume=volume[order], fixed=fixed[order], domain=domain, layout=layout,
                       meta={"layers": layers, "lattice": m.tolist()})


def spatial_order(x: np.ndarray, spacing: float) -> np.ndarray:
    """A permutation that sorts nodes by cells of 2*spacing (row-major): neighbours end up close in memory."""
    cell = np.floor((x - x.min(axis=0)) / (2.0 * spacing)).astype(np.int64)
    return np.lexsort(tuple(cell[:, a] for a in range(x.shape[1])))


def auto_layers(support: float, h: float, dx: float, gradients: list[str]) -> int:
    """Layers that cover the support ceil(kappa h/dx - 1/2), or twice it when r1 is used."""
    reach = support * h * (2.0 if "r1" in gradients else 1.0)
    return max(1, math.ceil(reach / dx - 0.5))


def first_non_finite(x: np.ndarray) -> int | None:
    """The first node (row of x) with a NaN or infinite coordinate, or None."""
    bad = np.flatnonzero(~np.all(np.isfinite(x), axis=1))
    return int(bad[0]) if len(bad) else None


def bad_volumes(volume: np.ndarray) -> np.ndarray:
    """The nodes whose volume is not a positive finite number (NaN, infinite, zero or negative), in order: the one
    volume test of a cloud's check (:func:`check_values`) and a cloud file's (readers.check_contents)."""
    volume = np.asarray(volume, dtype=np.float64)
    return np.flatnonzero(~((volume > 0) & np.isfinite(volume)))


def check_values(c: CloudArrays) -> None:
    """The O(N) checks of a cloud's values (Cloud makes them for any arrays): finite positions, its scale,
    positive finite volumes, a moving node. (Moving nodes outside the domain are a scene's error, check_cloud's: an
    advected cloud may hold some.)"""
    if (bad := first_non_finite(c.x)) is not None:
        raise CloudError(f"cloud: node {bad} has a non-finite position {c.x[bad].tolist()}")
    check_scale(c.domain, max(c.n_interior, 1), "cloud")   # a file's cloud too: coordinates of 1e-160, 1e40
    if len(bad := bad_volumes(c.volume)):
        bad = int(bad[0])
        raise CloudError(f"cloud: node {bad} has volume {c.volume[bad]}, expected a positive finite volume")
    if c.n_interior == 0:
        raise CloudError("cloud: no moving (interior) node")


def _refuse_outside(c: CloudArrays, outside: np.ndarray) -> None:
    if outside.any():
        bad = int(np.flatnonzero(outside)[0])
        raise CloudError(f"cloud: moving node {bad} at {c.x[bad].tolist()} is outside the domain "
                         f"{c.domain.tolist()} ({int(outside.sum())} such nodes)")


def check_cloud(c: CloudArrays) -> None:
    """Checks that need the cloud itself: :func:`check_values`, volumes in the positions' units, moving nodes inside
    the domain, duplicates."""
    check_values(c)
    moving = ~c.fixed
    span = float(np.max(np.ptp(c.x, axis=0)))
    if len(c.x) > 1 and c.dx > 10 * span:   # volumes in other units: every pair would "coincide" within 1e-9 dx
        box = float(np.prod(np.maximum(np.ptp(c.x, axis=0), span * 1e-12)))
        raise CloudError(f"cloud: the volumes (mean {float(np.mean(c.volume[moving])):.3g} over the {c.n_interior} "
                         f"moving nodes) give a node spacing (mean V)^(1/d) = {c.dx:.3g}, more than ten times what the "
                         f"whole cloud spans ({span:.3g}); expected volumes of about |bounding box| / N = {box / len(c.x):.3g} (or "
                         "none in the file: they are then |Omega| / N)")
    check_inside(c)
    check_duplicates(c)


def check_inside(c: CloudArrays) -> None:
    """CloudError if a moving node lies outside the domain (its box, or its region's signed distance beyond
    INSIDE_TOLERANCE dx)."""
    moving = ~c.fixed
    outside = moving & np.any((c.x < c.domain[0]) | (c.x > c.domain[1]), axis=1)
    if c.region is not None:
        outside |= outside_region(c.region, c.x, moving, c.dx)
    _refuse_outside(c, outside)


def outside_region(region, x: np.ndarray, moving: np.ndarray, dx: float) -> np.ndarray:
    """The moving nodes whose signed distance to ``region`` is beyond INSIDE_TOLERANCE dx (the one test of both the
    cloud's check and a cloud file's, core.build.check_moving_inside)."""
    return moving & (region.phi_clip(x, -dx, dx) > INSIDE_TOLERANCE * dx)


def check_duplicates(c: CloudArrays) -> None:
    """CloudError if two nodes lie within 1e-9 dx of each other (kernel gradients and eq. 17 are undefined at zero
    distance)."""
    from scipy.spatial import cKDTree

    tol = 1e-9 * c.dx
    pairs = cKDTree(c.x).query_pairs(tol, output_type="ndarray")
    if len(pairs):
        i, j = (int(v) for v in pairs[0])
        reach = float(np.max(np.abs(c.x)))
        if c.layout != "file" and EPS * reach > RESOLUTION * c.dx:   # generated: rounding made them coincide
            raise CloudError(f"{resolution_message('cloud.domain', reach, c.dx, 'the cloud')} (nodes {i} and {j} "
                             f"coincide at {c.x[i].tolist()}, {len(pairs)} such pairs)")
        raise CloudError(f"cloud: nodes {i} and {j} coincide at {c.x[i].tolist()} ({len(pairs)} duplicate pairs); "
                         "remove duplicates: kernel gradients and eq. 17 are undefined at zero distance")
