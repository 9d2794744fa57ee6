"""The cloud on the Taichi side: positions, volumes, fixed flags and an O(N) cell-list neighbour search.

Every array is a Taichi ndarray allocated once per cloud; kernels are module-level and take the
arrays as arguments, so they compile once per (dimension, precision) and are reused by every
cloud of a sweep. :meth:`Cloud.rebuild` bins the nodes into cells, copies positions and volumes in
cell order (sorted storage) and checks that no node is alone; the Stokes default walks the cells
directly from there. The neighbour list is a fixed-capacity table ``nbr[i, k]`` (k < nbr_count[i]),
built on first access after a rebuild; a search that finds a node with more neighbours than the
capacity grows the table and redoes the search, so a clustered cloud is never truncated.
"""


import math

import numpy as np
import taichi as ti

from taichi_sph import runtime
from taichi_sph.core.kernels import SUPPORT, kernel_id, sigma
from taichi_sph.core.layouts import CloudArrays, CloudError

MAX_NEIGHBOUR_BYTES = 4 * 2**30   # refuse a neighbour table bigger than this (h so large it is O(N^2))
MAX_NEIGHBOURS = 4096             # refuse an h that gives more neighbours per node (expected) than this


@ti.func
def _cell_of(p, glo, inv_cell: float, gn, dim: ti.template()):
    """Integer cell coordinates of point p, clamped to the grid."""
    c = ti.Vector.zero(ti.i32, dim)
    for a in ti.static(range(dim)):
        c[a] = ti.min(ti.max(ti.cast(ti.floor((p[a] - glo[a]) * inv_cell), ti.i32), 0), gn[a] - 1)
    return c


@ti.func
def _linear(c, gn, dim: ti.template()):
    idx = c[dim - 1]
    for a in ti.static(range(1, dim)):
        idx = idx * gn[dim - 1 - a] + c[dim - 1 - a]
    return idx


@ti.kernel
def _bin(x: ti.types.ndarray(), glo: ti.types.ndarray(), inv_cell: float, gn: ti.types.ndarray(),
         cell_of: ti.types.ndarray(), cell_count: ti.types.ndarray(), dim: ti.template()):
    for i in range(x.shape[0]):
        g = ti.Vector([glo[a] for a in ti.static(range(dim))])
        n = ti.Vector([gn[a] for a in ti.static(range(dim))])
        c = _linear(_cell_of(x[i], g, inv_cell, n, dim), n, dim)
        cell_of[i] = c
        ti.atomic_add(cell_count[c], 1)


@ti.kernel
def _scan_scatter(cell_count: ti.types.ndarray(), cell_start: ti.types.ndarray(), cell_of: ti.types.ndarray(),
                  sorted_ids: ti.types.ndarray()):
    # serial on purpose: a deterministic order within each cell makes sums reproducible bit for bit
    ti.loop_config(serialize=True)
    for c in range(cell_count.shape[0]):
        cell_start[c + 1] = cell_start[c] + cell_count[c]
        cell_count[c] = cell_start[c]          # reused as the write cursor
    ti.loop_config(serialize=True)
    for i in range(cell_of.shape[0]):
        c = cell_of[i]
        sorted_ids[cell_count[c]] = i
        cell_count[c] += 1


@ti.kernel
def _search(x: ti.types.ndarray(), glo: ti.types.ndarray(), inv_cell: float, gn: ti.types.ndarray(),
            cell_start: ti.types.ndarray(), sorted_ids: ti.types.ndarray(), r2: float,
            nbr: ti.types.ndarray(), nbr_count: ti.types.ndarray(), stats: ti.types.ndarray(),
            dim: ti.template(), reach: ti.template()):
    """Fill nbr[i, :] with every j != i, |x_j - x_i| < R; stats = [max count, nodes with none, first such]."""
    cap = nbr.shape[1]
    for i in range(x.shape[0]):
        g = ti.Vector([glo[a] for a in ti.static(range(dim))])
        n = ti.Vector([gn[a] for a in ti.static(range(dim))])
        xi = x[i]
        ci = _cell_of(xi, g, inv_cell, n, dim)
        cnt = 0
        for off in ti.static(ti.grouped(ti.ndrange(*([(-reach, reach + 1)] * dim)))):
            cj = ci + off
            if all(cj >= 0) and all(cj < n):
                c = _linear(cj, n, dim)
                for k in range(cell_start[c], cell_start[c + 1]):
                    j = sorted_ids[k]
                    if j != i and (x[j] - xi).norm_sqr() < r2:
                        if cnt < cap:
                            nbr[i, cnt] = j
                        cnt += 1
        nbr_count[i] = cnt
        ti.atomic_max(stats[0], cnt)
        if cnt == 0:
            ti.atomic_add(stats[1], 1)
            ti.atomic_min(stats[2], i)


# ---------------------------------------------------------------------------------------------
# Sorted storage and row walks: the fast path of rebuild() and of the Stokes default
#
# After binning, the positions and volumes are copied in cell order into structure-of-arrays
# buffers xs[a, k], vs[k] (k = position in the cell order). The cells of one row (same transverse
# cell coordinates, consecutive x cells) are then one contiguous range of k, so a node visits its
# (2 reach + 1)^(d-1) rows as as many unit-stride loops: loops that LLVM vectorises, with no
# neighbour table written (rows entirely beyond R are skipped).

SLACK = 1e-3   # cells: the row-skip test is widened by this much so that rounding never drops a node within R


@ti.func
def _centre(p, n, dim: ti.template(), reach: ti.template()):
    """Cell of a point p given in cell units, clamped to [reach, n - 1 - reach]; and whether it was inside that range.

    Clamping contracts distances, so a node within R of p is always within reach cells of the clamped cell.
    """
    c = ti.Vector.zero(ti.i32, dim)
    inside = True
    for a in ti.static(range(dim)):
        f = ti.cast(ti.floor(p[a]), ti.i32)
        c[a] = ti.min(ti.max(f, reach), n[a] - 1 - reach)
        if c[a] != f:
            inside = False
    return c, inside


@ti.func
def _row(ro: ti.template(), c, p, n, inside, r2c, dim: ti.template(), reach: ti.template()):
    """Linear indices (first, last) of the 2 reach + 1 cells of transverse row number ro around cell c; first > last
    when the row lies entirely beyond R of p (p in cell units, r2c = (R / cell)^2)."""
    w = ti.static(2 * reach + 1)
    dt2 = 0.0 * p[0]
    row = 0
    for a in ti.static(range(dim - 1, 0, -1)):           # slowest axis first: linear = c0 + n0 (c1 + n1 c2)
        o = ti.static((ro // w ** (a - 1)) % w - reach)
        ca = c[a] + o
        row = row * n[a] + ca
        if ti.static(o > 0):
            d = ca - p[a]                                  # distance to the near face of the row, in cells
            dt2 += d * d
        elif ti.static(o < 0):
            d = p[a] - (ca + 1)
            dt2 += d * d
    lo = c[0] - reach
    hi = c[0] + reach
    if inside and dt2 >= r2c + SLACK:                      # the row lies beyond R (a clamped node scans all rows)
        hi = lo - 1
    # cutting the row further to the ball's chord makes the loops shorter than LLVM's vector width times its
    # interleave (16): measured slower, in 2D and 3D, than the whole 2 reach + 1 cells
    base = row * n[0]
    return base + lo, base + hi


@ti.kernel
def _gather_sorted(x: ti.types.ndarray(), volume: ti.types.ndarray(), sorted_ids: ti.types.ndarray(),
                   xs: ti.types.ndarray(), vs: ti.types.ndarray(), rank: ti.types.ndarray(), dim: ti.template()):
    """xs[a, k] = x[sorted[k]][a], vs[k] = volume[sorted[k]]: positions and volumes in cell order; rank = sorted^-1."""
    for k in range(sorted_ids.shape[0]):
        i = sorted_ids[k]
        for a in ti.static(range(dim)):
            xs[a, k] = x[i][a]
        vs[k] = volume[i]
        rank[i] = k


@ti.kernel
def _lonely(x: ti.types.ndarray(), xs: ti.types.ndarray(), sorted_ids: ti.types.ndarray(), rank: ti.types.ndarray(),
            glo: ti.types.ndarray(), inv_cell: float, gn: ti.types.ndarray(), cell_start: ti.types.ndarray(),
            r2c: float, r2: float, stats: ti.types.ndarray(), dim: ti.template(), reach: ti.template()):
    """stats[1] += nodes with no j != i, |x_j - x_i| < R; stats[2] = min such node.

    The nodes just before and after i in cell order (same or next cell) are tried first; only a node
    that has neither within R walks its rows, and stops at the first neighbour.
    """
    last_k = x.shape[0] - 1
    for i in range(x.shape[0]):
        xi = x[i]
        k0 = rank[i]
        before = ti.Vector([xs[a, ti.max(k0 - 1, 0)] for a in ti.static(range(dim))]) - xi
        after = ti.Vector([xs[a, ti.min(k0 + 1, last_k)] for a in ti.static(range(dim))]) - xi
        found = (k0 > 0 and before.norm_sqr() < r2) or (k0 < last_k and after.norm_sqr() < r2)
        g = ti.Vector([glo[a] for a in ti.static(range(dim))])
        n = ti.Vector([gn[a] for a in ti.static(range(dim))])
        p = (xi - g) * inv_cell
        c, inside = _centre(p, n, dim, reach)
        for ro in ti.static(range((2 * reach + 1) ** (dim - 1))):
            if not found:
                first, last = _row(ro, c, p, n, inside, r2c, dim, reach)
                for k in range(cell_start[first], cell_start[last + 1]):
                    r = ti.Vector([xs[a, k] for a in ti.static(range(dim))]) - xi
                    if r.norm_sqr() < r2 and sorted_ids[k] != i:
                        found = True
                        break
        if not found:
            ti.atomic_add(stats[1], 1)
            ti.atomic_min(stats[2], i)


@ti.kernel
def _search_rows(x: ti.types.ndarray(), xs: ti.types.ndarray(), sorted_ids: ti.types.ndarray(),
                 glo: ti.types.ndarray(), inv_cell: float, gn: ti.types.ndarray(), cell_start: ti.types.ndarray(),
                 r2c: float, r2: float, nbr: ti.types.ndarray(), nbr_count: ti.types.ndarray(),
                 dim: ti.template(), reach: ti.template()):
    """Fill nbr[i, :] with every j != i, |x_j - x_i| < R, in cell order (deterministic); counts may exceed the capacity.

    The write is unconditional (to slot min(count, K - 1)) and the count advances only on a hit: no branch
    to mispredict. A count equal to or above K therefore means the table must grow.
    """
    last = nbr.shape[1] - 1
    for i in range(x.shape[0]):
        g = ti.Vector([glo[a] for a in ti.static(range(dim))])
        n = ti.Vector([gn[a] for a in ti.static(range(dim))])
        xi = x[i]
        p = (xi - g) * inv_cell
        c, inside = _centre(p, n, dim, reach)
        cnt = 0
        for ro in ti.static(range((2 * reach + 1) ** (dim - 1))):
            first, end = _row(ro, c, p, n, inside, r2c, dim, reach)
            for k in range(cell_start[first], cell_start[end + 1]):
                j = sorted_ids[k]
                r = ti.Vector([xs[a, k] for a in ti.static(range(dim))]) - xi
                nbr[i, ti.min(cnt, last)] = j
                cnt += ti.select((r.norm_sqr() < r2) & (j != i), 1, 0)
        nbr_count[i] = cnt


@ti.kernel
def _max_count(nbr_count: ti.types.ndarray()) -> ti.i32:
    most = 0
    for i in range(nbr_count.shape[0]):
        ti.atomic_max(most, nbr_count[i])
    return most


@ti.data_oriented
class Cloud:
    """Nodes of one cloud on the device, with its kernel, smoothing length h and neighbour list.

    Arrays (Taichi ndarrays): ``x`` (N, d) positions, ``volume`` (N,), ``fixed`` (N,) int32 (1 = fixed),
    ``nbr`` (N, K) int32 and ``nbr_count`` (N,) int32 after :meth:`rebuild`.
    """

    def __init__(self, arrays: CloudArrays, kernel: str = "wendland_c2", h: float | None = None,
                 h_factor: float = 1.2, cells_per_radius: int = 1):
        rt = runtime.current()
        self.real = rt.real
        self.arrays = arrays
        self.dim, self.n = arrays.dim, arrays.n_total
        self.kernel, self.kid = kernel, kernel_id(kernel)
        self.dx = arrays.dx
        self.h = float(h) if h is not None else h_factor * self.dx
        # how the scene set h, for messages that name the key
        self._h_key = f"kernel.h = {h:g}" if h is not None else f"kernel.h_factor = {h_factor:g}, h = {self.h:.4g}"
        if not (self.h > 0 and math.isfinite(self.h)):
            raise CloudError(f"kernel.h: expected a positive smoothing length, got {self.h}")
        self.sigma = sigma(kernel, self.dim)
        self.radius = SUPPORT[kernel] * self.h
        self.ti_real = ti.f64 if rt.precision == "f64" else ti.f32
        vec = ti.types.vector(self.dim, self.ti_real)
        self.x = ti.ndarray(vec, shape=self.n)
        self.x.from_numpy(arrays.x.astype(self.real))
        self.volume = ti.ndarray(self.ti_real, shape=self.n)
        self.volume.from_numpy(arrays.volume.astype(self.real))
        self.fixed = ti.ndarray(ti.i32, shape=self.n)
        self.fixed.from_numpy(arrays.fixed.astype(np.int32))
        self.moving = ~arrays.fixed
        self._setup_grid(cells_per_radius)
        self._capacity0 = self._initial_capacity()          # refuses an O(N^2) h before anything is allocated
        self._nbr_count = None                              # the (N, K) table is built on first use after a
        self._nbr = None                                    # rebuild (see :attr:`nbr`)
        self._table_version = -1
        self._max_neighbours = 0
        self._stats = ti.ndarray(ti.i32, shape=3)
        self.lonely = 0
        self.version = 0   # bumped on every rebuild: operators cache per-configuration data on it

    def _setup_grid(self, cells_per_radius: int) -> None:
        lo = np.minimum(self.arrays.x.min(axis=0), self.arrays.domain[0])
        hi = np.maximum(self.arrays.x.max(axis=0), self.arrays.domain[1])
        cell = self.radius / cells_per_radius
        extent = hi - lo + 2 * cell
        # a grid finer than the nodes would cost memory for nothing: coarsen it (still correct, cells >= R/reach)
        max_cells = max(8 * self.n, 1 << 16)
        cell = max(cell, float((np.prod(extent) / max_cells) ** (1.0 / self.dim)))
        self.cell = cell
        self.reach = max(1, math.ceil(self.radius / cell - 1e-12))
        gn = np.maximum(2 * self.reach + 1, np.ceil(extent / cell).astype(np.int32))   # room for a clamped block
        self._glo = ti.ndarray(self.ti_real, shape=self.dim)
        self._glo.from_numpy((lo - cell).astype(self.real))
        self._gn = ti.ndarray(ti.i32, shape=self.dim)
        self._gn.from_numpy(gn.astype(np.int32))
        ncells = int(np.prod(gn.astype(np.int64)))
        self._cell_of = ti.ndarray(ti.i32, shape=self.n)
        self._cell_count = ti.ndarray(ti.i32, shape=ncells)
        self._cell_start = ti.ndarray(ti.i32, shape=ncells + 1)
        self._sorted = ti.ndarray(ti.i32, shape=self.n)
        self._xs = ti.ndarray(self.ti_real, shape=(self.dim, self.n))     # positions in cell order (SoA)
        self._vs = ti.ndarray(self.ti_real, shape=self.n)                 # volumes in cell order
        self._rank = ti.ndarray(ti.i32, shape=self.n)                     # position of each node in cell order
        self._r2c = float((self.radius / cell) ** 2)                      # R^2 in cell units

    def _initial_capacity(self) -> int:
        ball = math.pi * self.radius**2 if self.dim == 2 else 4.0 / 3.0 * math.pi * self.radius**3
        expected = ball / self.dx**self.dim   # neighbours per node on a uniform cloud (refused before allocation)
        need = expected * self.n * 4
        if need > MAX_NEIGHBOUR_BYTES or expected > MAX_NEIGHBOURS:
            raise CloudError(
                f"{self._h_key}: support R = {self.radius:.4g} gives about {expected:.0f} neighbours per node "
                f"(expected at most {MAX_NEIGHBOURS}); the neighbour table of {self.n} nodes would be O(N^2) "
                f"({need / 2**30:.2g} GiB); use a smaller kernel.h or kernel.h_factor")
        return max(8, int(1.5 * expected) + 8)

    @property
    def capacity(self) -> int:
        """Columns K of the neighbour table (builds the table if it is stale); the last one is scratch."""
        return self.nbr.shape[1]

    @property
    def nbr(self):
        """Neighbour table (N, K) int32 of the current positions: row i lists nbr_count[i] nodes j != i with
        |x_j - x_i| < R. Built on first use after each :meth:`rebuild` (the Stokes default does not need it)."""
        self._ensure_table()
        return self._nbr

    @property
    def nbr_count(self):
        """Neighbour counts (N,) int32 of the current positions (see :attr:`nbr`)."""
        self._ensure_table()
        return self._nbr_count

    @property
    def max_neighbours(self) -> int:
        """Largest neighbour count of the current positions."""
        self._ensure_table()
        return self._max_neighbours

    def rebuild(self, require_neighbours: bool = True) -> None:
        """Rebin the nodes into the cell list (O(N)) and check that every node has a neighbour.

        The neighbour table is rebuilt lazily, on the next access to :attr:`nbr` / :attr:`nbr_count`.
        """
        self._cell_count.fill(0)
        self._cell_start.fill(0)
        inv = 1.0 / self.cell
        _bin(self.x, self._glo, inv, self._gn, self._cell_of, self._cell_count, self.dim)
        _scan_scatter(self._cell_count, self._cell_start, self._cell_of, self._sorted)
        _gather_sorted(self.x, self.volume, self._sorted, self._xs, self._vs, self._rank, self.dim)
        self.version += 1
        self._stats.from_numpy(np.array([0, 0, self.n], np.int32))
        _lonely(self.x, self._xs, self._sorted, self._rank, self._glo, inv, self._gn, self._cell_start, self._r2c,
                self.radius**2, self._stats, self.dim, self.reach)
        _, lonely, first = (int(v) for v in self._stats.to_numpy())
        self.lonely = lonely
        if require_neighbours and lonely:
            raise CloudError(f"cloud: node {first} at {self.positions()[first].tolist()} has no neighbour within the "
                             f"support R = {self.radius:.4g} ({lonely} such nodes): h is too small for this cloud "
                             f"({self._h_key}), or the node is isolated")

    def _ensure_table(self) -> None:
        """Fill the neighbour table for the current cell list, growing it until no node overflows."""
        if self._table_version == self.version:
            return
        if self._nbr is None:
            self._nbr_count = ti.ndarray(ti.i32, shape=self.n)
            self._nbr = ti.ndarray(ti.i32, shape=(self.n, self._capacity0))
            self._nbr_count.fill(0)
        if self.version == 0:                     # before the first rebuild: an empty table of the initial capacity
            return
        inv = 1.0 / self.cell
        while True:
            _search_rows(self.x, self._xs, self._sorted, self._glo, inv, self._gn, self._cell_start, self._r2c,
                         self.radius**2, self._nbr, self._nbr_count, self.dim, self.reach)
            most = int(_max_count(self._nbr_count))
            if most < self._nbr.shape[1]:        # the last column is the scratch slot of the branch-free writes
                break
            if (most + 1) * self.n * 4 > MAX_NEIGHBOUR_BYTES:
                raise CloudError(f"cloud: node neighbourhoods hold up to {most} nodes; the neighbour list would "
                                 f"need {most * self.n * 4 / 2**30:.1f} GiB (strongly clustered cloud or h too large)")
            self._nbr = ti.ndarray(ti.i32, shape=(self.n, int(most * 1.25) + 4))
        self._max_neighbours = most
        self._table_version = self.version

    def positions(self) -> np.ndarray:
        """Positions (N, d) as a NumPy array (a copy)."""
        return self.x.to_numpy().astype(np.float64)

    def set_positions(self, x: np.ndarray) -> None:
        """Replace all positions (host to device) and rebuild the neighbour list."""
        self.x.from_numpy(np.asarray(x, dtype=self.real))
        self.rebuild()

    def neighbour_lists(self) -> tuple[np.ndarray, np.ndarray]:
        """(nbr_count (N,), nbr (N, K)) on the host, for tests and export."""
        return self.nbr_count.to_numpy(), self.nbr.to_numpy()

    def to_arrays(self) -> CloudArrays:
        """The cloud as it is now (current positions) on the host."""
        a = self.arrays
        return CloudArrays(x=self.positions(), volume=a.volume.copy(), fixed=a.fixed.copy(), domain=a.domain.copy(),
                           layout=a.layout, meta=dict(a.meta))
