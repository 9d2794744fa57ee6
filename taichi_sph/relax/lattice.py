"""A lattice start (``relax.start: lattice``, docs/relax.md "A lattice start"): the moving nodes placed one to one
on the sites of one lattice of their own density before the relaxation.

A relaxation from a random cloud spends most of its iterations coarsening grains: the hexatic order grows slowly,
and an absolute threshold needs larger grains on a larger cloud (docs/relax.md, "What bounds active at 10⁵"). A
Bravais lattice has grad*_i 1 = 0 at every node whose support it fills (each neighbour x_j has its mirror 2 x_i -
x_j, and grad W is odd), so a cloud placed on one lattice is one grain. Where a lattice meets the fixed layers it
leaves a coherent defect along the walls, which a Dirichlet problem's error follows (2.4 times FIRE's R1 error at
threshold 1); so the nodes within a band at the walls (``relax.lattice_band`` kernel supports) keep their given
positions and relax as a given cloud's do, and only the inner box is placed (docs/relax.md, "A lattice start").

The lattice is hexagonal in 2D and simple hexagonal in 3D (hexagonal planes stacked above each other), scaled
along each axis to fill the (inner) box with ``m_x m_y (m_z)`` sites, the counts chosen closest above the number of
moving nodes there with each spacing within ASPECT_TOLERANCE of the ideal ratio (the least distorted lattice where
none is, on small clouds); the extra sites are removed evenly from the first and last rows (planes in 3D). The assignment is a
sorted transport: the nodes are ranked along the last axis and dealt to the rows (planes) in that order, each
row's nodes ranked along the next axis, and so on. It is one to one, O(N log N), and moves a node about a spacing
on a uniform cloud (the largest moves are the discrepancy of the ranks, a few spacings).
"""

from __future__ import annotations

import math

import numpy as np

from taichi_sph.config import LATTICE_MIN_PER_AXIS
from taichi_sph.errors import CloudError

ASPECT_TOLERANCE = 0.04   # each axis's spacing within 4 % of the ideal lattice's (the cloud's box sets them)
SEARCH = 0.1              # the site counts searched: within 10 % of the ideal count along each axis
MIN_PER_AXIS = LATTICE_MIN_PER_AXIS   # fewer sites along an axis: no lattice (the walls' rows would be all of it)
VOLUME_RTOL = 1e-9        # moving nodes' volumes equal to this: a uniform density, which one lattice has
FILL_RTOL = 0.01          # ... and adding up to the box's measure within this: the nodes fill the box


def ratios(dim: int) -> np.ndarray:
    """Spacing along each axis over the spacing of a row (hexagonal: rows sqrt(3)/2 apart; 3D: planes a apart)."""
    return np.array([1.0, math.sqrt(3.0) / 2.0] + [1.0] * (dim - 2))


def why_not(arrays) -> str | None:
    """Why the cloud cannot start from a lattice (None: it can): a non-box domain, unequal volumes of the moving
    nodes, too few of them, or volumes that do not add up to the box (nodes in a part of it)."""
    if arrays.region is not None:
        return "the domain is not a box (the lattice fills the box: its sites would fall outside the domain)"
    moving = ~arrays.fixed
    v = arrays.volume[moving]
    if len(v) and not np.ptp(v) <= VOLUME_RTOL * float(np.max(np.abs(v))):
        return ("the moving nodes' volumes differ (one lattice has one density: a cloud of varying spacing would "
                "lose it)")
    if int(moving.sum()) < MIN_PER_AXIS ** arrays.x.shape[1]:
        return f"fewer than {MIN_PER_AXIS}^{arrays.x.shape[1]} moving nodes"
    lo, hi = arrays.domain[0], arrays.domain[1]
    inner = np.all((arrays.x[arrays.fixed] > lo) & (arrays.x[arrays.fixed] < hi), axis=1)
    if inner.any():   # a file's box around its fixed layers: the sites would fall on them
        first = int(np.flatnonzero(arrays.fixed)[np.argmax(inner)])
        return (f"{int(inner.sum())} fixed nodes lie inside the box {np.asarray(arrays.domain).tolist()} (node "
                f"{first} at {arrays.x[first].tolist()}), where the lattice's sites go (give the file's cloud.domain "
                "as the box its moving nodes fill)")
    box = float(np.prod(hi - lo))
    if not abs(float(v.sum()) - box) <= FILL_RTOL * box:
        return (f"the moving nodes' volumes add up to {float(v.sum()):.4g}, not the box's {box:.4g} (the lattice "
                "fills the box at their density)")
    return None


def counts(n: int, extent: np.ndarray) -> tuple[int, ...]:
    """Sites per axis (m_0, ..., m_{d-1}), product >= n and closest to it, each spacing extent_k / m_k within
    ASPECT_TOLERANCE of the ideal lattice's ratio to the others; where no count is (a few sites along an axis), the
    least distorted lattice."""
    d = len(extent)
    r = ratios(d)
    a = float(np.prod(extent / r) / n) ** (1.0 / d)   # the row spacing of the ideal lattice of n sites
    ideal = extent / (r * a)
    best = None
    ranges = [range(max(MIN_PER_AXIS, int(m * (1 - SEARCH))), int(m * (1 + SEARCH)) + 2) for m in ideal[:-1]]
    for head in np.stack(np.meshgrid(*ranges, indexing="ij"), -1).reshape(-1, d - 1):
        head = [int(v) for v in head]
        last = -(-n // math.prod(head))
        m = np.array(head + [last])
        spacing = extent / m / r
        off = float(np.max(np.abs(spacing / spacing.mean() - 1.0)))
        extra = math.prod(head) * last - n
        if last >= MIN_PER_AXIS:   # within the tolerance, the fewest extra sites; else the least distortion and loss
            key = (0, extra, off) if off <= ASPECT_TOLERANCE else (1, off + extra / n, 0)
            if best is None or key < best[0]:
                best = (key, tuple(int(v) for v in m))
    if best is None:
        raise CloudError(f"relax.start: lattice: no lattice of {n} sites with {MIN_PER_AXIS} or more along each axis "
                         f"fits the box {extent.tolist()}; use start: given")
    return best[1]


def sites(n: int, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, tuple[int, ...], int]:
    """The n sites in the box [lo, hi], the counts per axis and the number of sites removed from the first and last
    rows (planes)."""
    extent = np.asarray(hi, float) - np.asarray(lo, float)
    d = len(extent)
    m = counts(n, extent)
    idx = np.stack(np.meshgrid(*[np.arange(k) for k in m], indexing="ij"), -1).reshape(-1, d).astype(float)
    shift = np.zeros_like(idx)
    shift[:, 0] = 0.5 * (idx[:, 1] % 2) - 0.25   # every other row half a site along x: hexagonal
    pos = lo + (idx + 0.5 + shift) * (extent / np.array(m))
    extra = len(pos) - n
    if extra:
        last = idx[:, d - 1]
        drop = []
        for layer, k in ((0, extra // 2), (m[-1] - 1, extra - extra // 2)):
            ids = np.flatnonzero(last == layer)
            if k:
                drop.append(ids[np.linspace(0, len(ids) - 1, k + 2)[1:-1].round().astype(int)])
        pos = np.delete(pos, np.concatenate(drop), axis=0)
    return pos, m, extra


def assign(x: np.ndarray, s: np.ndarray, axis: int | None = None) -> np.ndarray:
    """For each point of x, the index of its site in s (one to one, len(x) == len(s)): both ranked along ``axis``
    (the last first), dealt in groups of the sites' layers along it, each group assigned along the next axis."""
    axis = x.shape[1] - 1 if axis is None else axis
    out = np.empty(len(x), np.int64)
    order_x = np.argsort(x[:, axis], kind="stable")
    if axis == 0:
        out[order_x] = np.argsort(s[:, 0], kind="stable")
        return out
    span = float(np.ptp(s[:, axis])) or 1.0
    layer = np.round((s[:, axis] - s[:, axis].min()) / span, 9)   # relative: a box of 1e-9 keeps its rows apart
    order_s = np.lexsort((layer,))
    _, sizes = np.unique(layer[order_s], return_counts=True)
    start = 0
    for size in sizes:
        xi, si = order_x[start:start + size], order_s[start:start + size]
        out[xi] = si[assign(x[xi], s[si], axis - 1)]
        start += size
    return out


def refusal(arrays) -> str | None:
    """The message that refuses a lattice start for this cloud (:func:`why_not`, or no site counts fit its box:
    :func:`counts`), or None."""
    reason = why_not(arrays)
    if reason is not None:
        return (f"relax.start: lattice needs a box domain and equal volumes of the moving nodes: {reason}; use start: "
                "given")
    try:
        counts(int((~arrays.fixed).sum()), arrays.domain[1] - arrays.domain[0])
    except CloudError as exc:
        return str(exc)
    return None


def band_width(arrays, band: float) -> np.ndarray:
    """The width along each axis of the band at the walls whose nodes keep their given positions: ``band`` (a
    length), at most a quarter of the box's extent along that axis (the lattice keeps the middle half at least)."""
    extent = arrays.domain[1] - arrays.domain[0]
    return np.minimum(float(band), 0.25 * extent)


def place(arrays, band: float = 0.0) -> tuple[np.ndarray, dict]:
    """The positions of the cloud with its moving nodes farther than ``band`` from the box's walls on the sites of
    one lattice that fills the inner box at their number (fixed nodes and the band's nodes as they are, bit for
    bit), and what the placement did: the counts per axis, the sites removed, the band's width and node count, and
    the mean and largest move in dx. A band too thin for the inner box's lattice (fewer than MIN_PER_AXIS sites
    along an axis) is dropped: the whole box is placed."""
    reason = refusal(arrays)
    if reason is not None:
        raise CloudError(reason)
    moving = ~arrays.fixed
    x = arrays.x.copy()
    lo, hi = arrays.domain[0], arrays.domain[1]
    width = band_width(arrays, band)
    inner = moving & np.all((x > lo + width) & (x < hi - width), axis=1)
    try:
        if inner.sum() < MIN_PER_AXIS ** x.shape[1]:
            raise CloudError("too few nodes inside the band")
        s, m, extra = sites(int(inner.sum()), lo + width, hi - width)
    except CloudError:   # no lattice inside the band: the whole box's (the refusal above checked it)
        width, inner = np.zeros_like(width), moving
        s, m, extra = sites(int(inner.sum()), lo, hi)
    new = s[assign(x[inner], s)]
    move = np.sqrt(((new - x[inner]) ** 2).sum(axis=1)) / arrays.dx
    x[inner] = new
    info = {"lattice": "hexagonal" if x.shape[1] == 2 else "simple hexagonal", "sites": list(m), "removed": int(extra),
            "band": width.tolist(), "band_nodes": int(moving.sum() - inner.sum()),
            "mean_move": float(move.mean()), "max_move": float(move.max())}
    return x, info
