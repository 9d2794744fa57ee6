"""Nodes in a domain (docs/domains.md): the interior nodes of a layout (:func:`fill`) and the fixed layers on the
level sets outside the boundary (:func:`boundary_layers`), from lattices built near the band that holds them.
"""

from __future__ import annotations

import math

import numpy as np

from taichi_sph.core.domains import GRID_POINTS, QUADRATURE_BLOCKS, Csg, Domain
from taichi_sph.errors import CloudError

FILL_SAMPLES = 10**8   # halton/random samples fill may draw (n / the share of its boxes the domain fills): ~1 min
LATTICE_BLOCK = 4      # lattice cells a side of the finest blocks that near_lattice tests against phi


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
    the others (Csg.apart) alone, else the whole domain in its box."""
    if isinstance(domain, Csg) and domain.op == "union":
        groups = domain.apart()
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
