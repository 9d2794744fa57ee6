"""A scene's host cloud (docs/domains.md): generated in any domain, or read from any cloud file. NumPy only.

Box domains (the list form ``[[lo...], [hi...]]``, ``{box: ...}`` or none) go through
:func:`~taichi_sph.core.layouts.make_cloud` unchanged. Any other domain: exactly ``n`` interior
nodes (halton, random; the lattice count for cartesian, jittered), fixed layers on the level sets
(k - 1/2) dx outside the boundary, V = |Omega| / n. A file (:func:`~taichi_sph.core.readers.read_cloud`)
keeps its volumes and fixed flags; missing volumes are |Omega| / N (the domain given, else the
bounding box), and with a domain and ``boundary_layers`` fixed layers are added around it. Fixed layers are
those of :func:`~taichi_sph.core.sampling.boundary_layers`, evened along their level sets (:func:`even_layers`)
and in 2D resampled at equal arc length (:func:`resample_layers`).
"""

from __future__ import annotations

import copy
import json
import os

import numpy as np

from taichi_sph.core.domain_spec import domain_from_spec
from taichi_sph.core.domains import Box, Domain
from taichi_sph.core.layouts import (CloudArrays, auto_layers, check_scale, lattice, make_cloud, outside_region,
                                     spatial_order)
from taichi_sph.core.sampling import boundary_layers, fill
from taichi_sph.core.spec_files import resolve_domain_paths
from taichi_sph.errors import CloudError

# A domain's largest inscribed half-width max(-phi) must be at least this many dx: the cloud is then at least one
# node spacing across, and the device's grid of phi (cells of core.cloud.SDF_CELL = dx/4, multilinear between its
# nodes) has two cells from each wall to the middle, so its interpolant is negative inside along every grid line
# across; thinner, the grid's phi is positive across the whole domain and the projection moves nodes outside it
MIN_HALF_WIDTH = 0.5
THIN_CELL = 0.25        # the lattice (in dx) on which check_thickness looks for a point that deep: the grid's cell
THIN_PROBE = 4096       # interior nodes check_thickness reads first (most lie deeper than dx/2 in any thick domain)


def scene_domain(spec, dim: int) -> Domain | None:
    """The region of a ``cloud.domain`` mapping, or None for a box (list form, ``{box: ...}`` or no domain)."""
    if spec is None or isinstance(spec, (list, tuple)):
        return None
    region = domain_from_spec(spec, dim)
    return None if isinstance(region, Box) else region


def domain_box(spec, dim: int) -> np.ndarray:
    """The box (2, d) of a ``cloud.domain``: itself for the list form, the bounding box of a mapping."""
    if spec is None:
        return np.array([np.zeros(dim), np.ones(dim)])
    if isinstance(spec, (list, tuple)):
        return np.asarray(spec, float).reshape(2, dim)
    return domain_from_spec(spec, dim).bounds()


EVEN_ITERATIONS = 40   # tangential smoothing steps of the fixed layers (see :func:`even_layers`)
EVEN_REACH = 1.5       # ... between nodes of one layer closer than this many dx
EVEN_STEP = 0.1        # ... each step moves a node by this fraction of its repulsion
EVEN_SKIN = 0.3        # ... the pairs are sought within EVEN_REACH + this many dx, again once a node moved half of it


def layer_of(region: Domain, p: np.ndarray, dx: float) -> np.ndarray:
    """The layer k = ceil(phi / dx) of each fixed node, whose level set is phi = (k - 1/2) dx."""
    return np.ceil(region.phi(p) / dx - 1e-9).astype(np.int64)


def even_layers(region: Domain, p: np.ndarray, dx: float) -> np.ndarray:
    """Fixed nodes of :func:`~taichi_sph.core.sampling.boundary_layers` spread evenly along their level sets:
    a short repulsion between nodes of one layer, its normal part removed, each step projected back onto the
    layer's level set (k - 1/2) dx. The greedy thinning leaves gaps and pairs along a layer; evened layers
    let the relaxed Stokes default near a curved wall reach that of the middle (docs/domains.md)."""
    from scipy.spatial import cKDTree

    if len(p) == 0:
        return p
    layer = layer_of(region, p, dx)
    target = (layer - 0.5) * dx
    reach, skin = EVEN_REACH * dx, EVEN_SKIN * dx
    built, near = None, None
    for _ in range(EVEN_ITERATIONS):
        if built is None or np.max(np.sum((p - built) ** 2, axis=1)) > (0.5 * skin) ** 2:   # a Verlet list
            built, near = p, cKDTree(p).query_pairs(reach + skin, output_type="ndarray").reshape(-1, 2)
            near = near[layer[near[:, 0]] == layer[near[:, 1]]]
        d = p[near[:, 0]] - p[near[:, 1]]
        r = np.linalg.norm(d, axis=1)
        pairs, d, r = near[r < reach], d[r < reach], r[r < reach]
        f = d * ((reach - r) / np.maximum(r, 1e-300))[:, None]
        force = np.stack([np.bincount(pairs[:, 0], f[:, a], len(p)) - np.bincount(pairs[:, 1], f[:, a], len(p))
                          for a in range(p.shape[1])], axis=1)
        n = region.normal(p)
        force -= np.sum(force * n, axis=1, keepdims=True) * n
        p = p + EVEN_STEP * force
        for _ in range(2):
            phi, n = region.phi_and_normal(p)
            p = p - (phi - target)[:, None] * n
    return p


RESAMPLE_ROUNDS = 3    # arc-length resamplings of a 2D layer curve (see :func:`resample_layers`)
RESAMPLE_REACH = 3.0   # ... a node's successor along its curve is within this many dx
RESAMPLE_CHORD = 1.5   # ... a layer is kept evened if a resampled chord is longer than this many dx,
RESAMPLE_COUNT = 0.3   # ... or its node count changed by more than this fraction (thinning leaves up to 13 % short)
RESAMPLE_EVEN = 0.01   # ... a curve stays as it is when its chords are dx within this fraction
RESAMPLE_KEEP = 0.75   # ... for this share of them (lattice rows along straight edges aligned with the lattice)


def _chords(c: np.ndarray) -> np.ndarray:
    """|c_{i+1} - c_i| around the closed curve of nodes c (in order)."""
    return np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)


def _successors(region: Domain, q: np.ndarray, dx: float) -> np.ndarray | None:
    """The next node along the curve through each node of one 2D layer (counter-clockwise about the outward
    normal): the nearest one ahead along the sum of both nodes' tangents (around a convex corner the next node
    of layer 1 is 57 degrees off the tangent); None unless that is a permutation."""
    from scipy.spatial import cKDTree

    k = min(len(q), 9)
    dist, nb = cKDTree(q).query(q, k=k, distance_upper_bound=RESAMPLE_REACH * dx)
    n = region.normal(q)
    t = np.stack([-n[:, 1], n[:, 0]], axis=1)
    found = nb < len(q)
    j = np.where(found, nb, 0)
    ahead = np.einsum("ikd,ikd->ik", q[j] - q[:, None, :], t[:, None, :] + t[j])   # both tangents: at a kink
    ok = found & (ahead > 0)                                                         # one is one-sided
    if not ok.any(axis=1).all():
        return None
    succ = nb[np.arange(len(q)), np.argmin(np.where(ok, dist, np.inf), axis=1)]
    return succ if np.bincount(succ, minlength=len(q)).max() == 1 else None


def _cycle_order(succ: np.ndarray) -> list[np.ndarray]:
    """The cycles of the permutation ``succ``, each in its order from its lowest index (list ranking)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    m = len(succ)
    _, label = connected_components(coo_matrix((np.ones(m), (np.arange(m), succ)), shape=(m, m)), directed=False)
    _, start = np.unique(label, return_index=True)
    nxt = succ.copy()
    nxt[np.argsort(succ)[start]] = -1          # the predecessor of each start ends its list
    left = (nxt >= 0).astype(np.int64)         # steps to the end of the list, by pointer jumping
    while (nxt >= 0).any():
        on = nxt >= 0
        left_new, nxt_new = left.copy(), nxt.copy()
        left_new[on] += left[nxt[on]]
        nxt_new[on] = nxt[nxt[on]]
        left, nxt = left_new, nxt_new
    order = np.lexsort((-left, label))
    return np.split(order, np.cumsum(np.bincount(label))[:-1])


def _resample_curve(region: Domain, c: np.ndarray, level: float, dx: float) -> np.ndarray:
    """A closed curve of nodes ``c`` (in order) replaced by round(L / dx) nodes at equal arc length of its
    polygon, from its first node, projected onto the level set; repeated as the projection moves them. A curve
    that is already even (lattice rows along straight edges aligned with the lattice) stays as it is."""
    if np.mean(np.abs(_chords(c) / dx - 1) < RESAMPLE_EVEN) >= RESAMPLE_KEEP:
        return c
    m = None
    for _ in range(RESAMPLE_ROUNDS):
        loop = np.vstack([c, c[:1]])
        s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(loop, axis=0), axis=1))]
        m = m or max(3, int(round(s[-1] / dx)))
        at = np.arange(m) * (s[-1] / m)
        c = np.stack([np.interp(at, s, loop[:, a]) for a in range(2)], axis=1)
        for _ in range(2):
            phi, n = region.phi_and_normal(c)
            c = c - (phi - level)[:, None] * n
    return c


def resample_layers(region: Domain, p: np.ndarray, dx: float) -> np.ndarray:
    """2D fixed layers with exactly even spacing: each closed curve of a layer's nodes, found by
    :func:`_successors`, resampled at equal arc length (:func:`_resample_curve`). The repulsion of
    :func:`even_layers` leaves gaps of 0.75-1.35 dx and about 4 % too few nodes on a disc, after which an R1
    relaxation to 0.3 stagnates (docs/domains.md, "Fixed layers"). A layer whose curves cannot be followed
    (a level set that touches itself) keeps its evened nodes, as does one where the resampling went wrong: a
    chord above 1.5 dx, two nodes closer than dx/2, or the count changed by more than 30 %."""
    from scipy.spatial import cKDTree

    if len(p) == 0 or region.dim != 2:
        return p
    layer = layer_of(region, p, dx)
    out = []
    for k in np.unique(layer):
        q = p[layer == k]
        succ = _successors(region, q, dx) if len(q) >= 3 else None
        new = None
        if succ is not None:
            cycles = _cycle_order(succ)
            curves = [_resample_curve(region, q[c], (k - 0.5) * dx, dx) for c in cycles]
            new = None if all(len(a) == len(c) and np.array_equal(a, q[c]) for a, c in zip(curves, cycles)) \
                else np.concatenate(curves)
        if new is not None:
            chord = max(_chords(c).max() for c in curves)
            near = cKDTree(new).query(new, k=2)[0][:, 1].min() if len(new) > 1 else 0.0
            if chord > RESAMPLE_CHORD * dx or near < dx / 2 or abs(len(new) - len(q)) > RESAMPLE_COUNT * len(q):
                new = None
        out.append(q if new is None else new)
    return np.concatenate(out)


def fixed_layers(region: Domain, dx: float, layers: int) -> np.ndarray:
    """``layers`` fixed layers outside ``region`` on its level sets, evened (:func:`even_layers`), in 2D
    resampled at equal arc length (:func:`resample_layers`)."""
    if layers <= 0:
        return np.zeros((0, region.dim))
    return resample_layers(region, even_layers(region, boundary_layers(region, dx, layers), dx), dx)


def _layers(cfg, dx: float, kernel, gradients: list) -> int:
    from taichi_sph.core.kernels import SUPPORT

    if cfg.boundary_layers != "auto":
        return int(cfg.boundary_layers)
    h = kernel.h if kernel.h is not None else kernel.h_factor * dx
    return auto_layers(SUPPORT[kernel.name], h, dx, gradients)


def domain_cloud(region: Domain, cfg, n: int, kernel, gradients: list, seed: int) -> CloudArrays:
    """Interior nodes filling ``region`` and fixed layers that follow its boundary; V = |Omega| / n_interior."""
    rng = np.random.default_rng(seed)
    interior, spacing = fill(region, cfg.layout, n, rng, scramble=cfg.scramble, seed=seed, jitter=cfg.jitter)
    check_thickness(region, interior, spacing, n)
    measure = region.measure()
    dx = (measure / len(interior)) ** (1.0 / region.dim)
    layers = _layers(cfg, dx, kernel, gradients)
    boundary = fixed_layers(region, spacing, layers)
    return _assemble(interior, boundary, measure / len(interior), region, cfg.layout,
                     {"layers": layers, "n_requested": n, "domain": region.describe()})


def check_thickness(region: Domain, interior: np.ndarray, dx: float, n: int, path: str | None = None) -> None:
    """Refuse a domain whose largest inscribed half-width max(-phi) is below MIN_HALF_WIDTH dx. Some of the first
    THIN_PROBE nodes deep enough prove it thick; else a point that deep is sought on a lattice of THIN_CELL dx
    (blocks far from that depth are skipped, so a thin domain costs about its nodes): the deepest point lies within
    a cell's half-diagonal r of a lattice point, so none within r of the depth proves the domain thinner. ``path``:
    the cloud file whose ``n`` moving nodes these are (cloud.n is then not the scene's to change)."""
    from taichi_sph.core.sampling import near_lattice

    need = MIN_HALF_WIDTH * dx
    probe = interior[np.linspace(0, len(interior) - 1, min(len(interior), THIN_PROBE)).astype(np.int64)]
    depth = float(np.max(-region.phi_clip(probe, -need, need), initial=0.0))
    if depth >= need:
        return
    d, b = region.dim, region.bounds()
    cell = THIN_CELL * dx
    r = 0.5 * np.sqrt(d) * cell
    count = np.ceil((b[1] - b[0]) / cell).astype(np.int64) + 1
    p = near_lattice(region, b[0], np.zeros(d, np.int64), count, cell, -np.inf, -(need - r))
    if len(p):
        deep = -region.phi_clip(p, -need, need)
        if float(deep.max()) >= need - r:
            return
        depth = max(depth, float(deep.max()))
    depth = max(depth, float(np.max(-region.phi_clip(interior, -need, need), initial=0.0)))
    more = n * (dx / (2 * max(depth, 1e-300 * dx))) ** d
    whose = f"cloud.n = {n}" if path is None else f"the {n} moving nodes of cloud.path {path}"
    finer = f"more nodes (about cloud.n >= {more:.2g} makes dx small enough)" if path is None else \
        f"a finer cloud (about {more:.2g} moving nodes make dx small enough)"
    raise CloudError(f"cloud.domain: the domain is too thin for {whose}: its largest inscribed half-width "
                     f"max(-phi) is about {depth:.3g} ({depth / dx:.2g} dx), less than dx/2 = {need:.3g} for the node "
                     f"spacing dx = {dx:.3g}; an SPH cloud needs at least one node spacing across the domain (and the "
                     "device's grid of phi, of cells dx/4, two cells from each wall to the middle); expected a "
                     f"thicker domain, or {finer}")


def check_thin(region: Domain, n: int) -> None:
    """:func:`check_thickness` before any node is placed (``validate``): THIN_PROBE points of the bounding box's
    Halton sequence inside the domain stand for the interior nodes."""
    from scipy.stats import qmc

    d, b = region.dim, region.bounds()
    check_scale(b, n, "cloud.domain")   # a box float64 cannot carry, named as the budget names it
    p = b[0] + (b[1] - b[0]) * qmc.Halton(d, seed=0).random(THIN_PROBE)
    check_thickness(region, p[region.inside(p)], (region.measure() / n) ** (1.0 / d), n)


def check_moving_inside(path, x: np.ndarray, volume: np.ndarray, fixed: np.ndarray, region: Domain) -> None:
    """CloudError naming the first moving node of a cloud file outside its domain, in the file's order (before
    layers and reordering), beyond layouts.INSIDE_TOLERANCE dx."""
    out = outside_region(region, x, ~fixed, float(np.mean(volume[~fixed])) ** (1.0 / x.shape[1]))
    if out.any():
        bad = int(np.flatnonzero(out)[0])
        raise CloudError(f"cloud.path: {path}: moving node {bad} (0-based, in file order) at {x[bad].tolist()} is "
                         f"outside the domain {_shown(region.describe())} ({int(out.sum())} such nodes); expected the "
                         "moving nodes inside it (or fixed: 1 for those outside)")


def check_file_in_domain(path, x: np.ndarray, volume: np.ndarray, fixed: np.ndarray, region: Domain) -> None:
    """A cloud file's moving nodes inside its domain (:func:`check_moving_inside`), and a domain not thinner than
    their spacing (:func:`check_thickness`, as a generated cloud's) unless it is a box."""
    check_moving_inside(path, x, volume, fixed, region)
    moving = ~fixed
    if not isinstance(region, Box) and moving.any():
        check_thickness(region, x[moving], float(np.mean(volume[moving])) ** (1.0 / x.shape[1]),
                        int(moving.sum()), str(path))


def _assemble(interior, boundary, volume: float, region, layout: str, meta: dict, fixed_interior=None,
              volumes=None) -> CloudArrays:
    x = np.concatenate([interior, boundary])
    fixed = np.concatenate([np.zeros(len(interior), bool) if fixed_interior is None else fixed_interior,
                            np.ones(len(boundary), bool)])
    vol = np.full(len(x), volume) if volumes is None else np.concatenate([volumes, np.full(len(boundary), volume)])
    b = region.bounds() if region is not None else np.array([x.min(axis=0), x.max(axis=0)])
    order = spatial_order(x, volume ** (1.0 / x.shape[1]))
    return CloudArrays(x=x[order], volume=vol[order], fixed=fixed[order], domain=b, layout=layout, meta=meta,
                       region=region if not isinstance(region, Box) else None)


def load_cloud(path, dim: int | None = None) -> CloudArrays:
    """A cloud file as it is, nothing added (this package's .npz of :meth:`CloudArrays.save` back, its domain and
    domain_spec with it): :func:`file_cloud` without a scene's domain."""
    from taichi_sph.config import CloudConfig

    return file_cloud(CloudConfig(layout="file", path=str(path)), dim, None, [])


def file_cloud(cfg, dim: int, kernel, gradients: list) -> CloudArrays:
    """A cloud file of any format; volumes, fixed flags and layers completed as the module docstring says."""
    from taichi_sph.core.readers import check_contents, read_cloud

    c = read_cloud(cfg.path, dim)
    notes = list(c.notes)
    n, d = c.x.shape
    region = domain_from_spec(cfg.domain, d) if cfg.domain is not None else None
    if region is None and c.spec is not None:   # a mesh path stored relative: read beside the file first
        spec = copy.deepcopy(c.spec)   # the reader's memory keeps the file's own
        resolve_domain_paths(spec, os.path.dirname(os.path.abspath(cfg.path)))
        region = domain_from_spec(spec, d, where=f"{cfg.path}: domain_spec")
    if region is None and c.domain is not None:
        region = Box(c.domain[0], c.domain[1])
    fixed = np.zeros(n, bool) if c.fixed is None else c.fixed
    if c.fixed is None:
        notes.append("no fixed flags in the file: every node moves")
    n_moving = check_contents(cfg.path, c, region is not None)   # validate's checks of the file, before any volume
    if c.volume is None:
        if region is not None:
            measure, what = region.measure(), "|Omega|"
        else:
            measure, what = float(np.prod(c.x.max(axis=0) - c.x.min(axis=0))), "|bounding box|"
        if not measure > 0 or n_moving == 0:
            raise CloudError(f"cloud.path: {cfg.path}: cannot give the nodes volumes ({what} = {measure:g}, "
                             f"{n_moving} moving nodes)")
        volume = np.full(n, measure / n_moving)
        notes.append(f"no volumes in the file: V = {what} / N = {measure / n_moving:.4g}")
    else:
        volume = np.asarray(c.volume, float)
    if region is not None:   # named here, in the file's order and by its domain, before layers and reordering
        check_file_in_domain(cfg.path, c.x, volume, fixed, region)
    meta = {"path": str(cfg.path), "format": c.format, "notes": notes}
    add = "boundary_layers" in cfg.model_fields_set and cfg.domain is not None
    if not add:
        if region is not None:
            b = region.bounds()
        elif c.format == "npz":   # this package's own file without a domain: the unit box, as it always was
            b = np.array([np.zeros(d), np.ones(d)])
        else:
            b = np.array([c.x.min(axis=0), c.x.max(axis=0)])
        if c.domain is not None and (region is None or isinstance(region, Box)):
            b = c.domain
        meta["layers"] = None
        if region is not None:   # the file's own domain (or the scene's): metrics.json's cloud.domain
            meta["domain"] = region.describe()
        return CloudArrays(x=c.x, volume=volume, fixed=fixed, domain=b, layout="file", meta=meta,
                           region=region if not isinstance(region, Box) else None)
    mean_v = float(np.mean(volume[~fixed])) if n_moving else float(np.mean(volume))
    dx = mean_v ** (1.0 / d)
    layers = _layers(cfg, dx, kernel, gradients)
    boundary = fixed_layers(region, dx, layers)
    meta.update(layers=layers, domain=region.describe())
    notes.append(f"{len(boundary)} fixed nodes in {layers} layers added around {cfg.domain}"[:200])
    return _assemble(c.x, boundary, mean_v, region, "file", meta, fixed_interior=fixed, volumes=volume)


def _shown(spec) -> str:
    text = json.dumps(spec)
    return text if len(text) <= 200 else text[:200] + "..."


def build_cloud(cfg, dim: int, kernel, gradients: list, seed: int) -> CloudArrays:
    """The host cloud of a scene's ``cloud`` section; auto layers cover the support of every gradient used."""
    if cfg.layout == "file":
        return file_cloud(cfg, dim, kernel, gradients)
    n = cfg.n_interior
    region = scene_domain(cfg.domain, dim)
    if region is not None:
        check_scale(region.bounds(), n)   # as validate's budget does: before the sampling rounds nodes together
        return domain_cloud(region, cfg, n, kernel, gradients, seed)
    domain = domain_box(cfg.domain, dim)
    check_scale(domain, n)   # before the lattice's products overflow
    layers = cfg.boundary_layers
    if layers == "auto":
        from taichi_sph.core.kernels import SUPPORT

        m, dxa = lattice(domain, n)
        n_int = int(np.prod(m)) if cfg.layout == "cartesian" else n
        dx = float((np.prod(domain[1] - domain[0]) / n_int) ** (1.0 / dim))
        h = kernel.h if kernel.h is not None else kernel.h_factor * dx
        layers = auto_layers(SUPPORT[kernel.name], h, float(dxa.max()), gradients)
    return make_cloud(cfg.layout, dim, n, domain, layers=int(layers), seed=seed, scramble=cfg.scramble,
                      jitter=cfg.jitter)


WALL_STAGES = ("relax", "diffusion")   # stages that need fixed nodes (Dirichlet values, complete supports)


def refuse_without_walls(arrays: CloudArrays, stages: list) -> None:
    """A cloud without fixed nodes has no Dirichlet values and nothing that completes the supports: only the
    Stokes diagnosis (and advection) can run on it."""
    _refuse_walls(bool(arrays.fixed.any()), stages)


def check_walls(cfg, dim: int, stages: list, prefix: str = "") -> None:
    """:func:`refuse_without_walls` from the scene alone (``validate``): the layers the scene adds, else a file
    cloud's own fixed flags, read with :func:`~taichi_sph.core.readers.read_cloud` (NumPy, no layers built)."""
    if not any(s in stages for s in WALL_STAGES):
        return
    walls = cfg.boundary_layers != 0   # auto is at least one layer
    if cfg.layout == "file" and not ("boundary_layers" in cfg.model_fields_set and cfg.domain is not None and walls):
        from taichi_sph.core.readers import read_cloud

        fixed = read_cloud(cfg.path, dim).fixed
        walls = fixed is not None and bool(np.any(fixed))
    _refuse_walls(walls, stages, prefix)


def _refuse_walls(has_fixed: bool, stages: list, prefix: str = "") -> None:
    need = [s for s in WALL_STAGES if s in stages]
    if need and not has_fixed:
        raise CloudError(f"{prefix}cloud: no fixed nodes (no 'fixed' flags in the file, no layers added): "
                         f"{' and '.join(need)} cannot run (incomplete supports at the edge, no Dirichlet values); "
                         "give the file a 'fixed' column, or cloud.domain and cloud.boundary_layers; stokes and "
                         "taichi-sph diagnose run without them")
