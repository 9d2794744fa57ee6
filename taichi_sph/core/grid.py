"""The cell-list grid (docs/conventions.md §4): nodes binned into cells of size >= R / reach, sorted into cell
order, walked row by row; and the neighbour list with a skin built on such a grid.

After binning, the positions and volumes are copied in cell order into structure-of-arrays buffers
xs[a, k], vs[k] (k = position in the cell order). The cells of one row (same transverse cell
coordinates, consecutive x cells) are then one contiguous range of k, so a node visits its
(2 reach + 1)^(d-1) rows as as many unit-stride loops: loops that LLVM vectorises, with no neighbour
table written (rows entirely beyond R are skipped). Cells are x_split times finer along x than across, so
that a row spans (2 + 1/x_split) R around the node's x cell instead of 3 R: fewer candidates, rows as many.

Kernels take the grid's scalars as one :data:`GridParams` struct (origin, cells per axis, 1/cell per axis,
the reach in x cells, (R/cell)^2, R^2) next to its arrays. The struct's reals are f64 and are cast to the working precision inside the kernels,
so that one struct type serves both precisions (the cast rounds as the launch of a ``float`` argument does).
"""

import math
import time

import numpy as np
import taichi as ti

from taichi_sph import runtime
from taichi_sph.config import MAX_NEIGHBOUR_BYTES
from taichi_sph.core.device import copy
from taichi_sph.errors import RunError

SLACK = 1e-3   # cells: the row-skip test is widened by this much so that rounding never drops a node within R
# the walks run each row's loop to a multiple of ROW_BLOCK candidates (the extra ones masked): LLVM's vector body
# takes 8 f64 at a time (4 lanes, interleave 2) and left each row's remainder to scalar code
ROW_BLOCK = 8

# the two styles of the table fill (search_row), the same table entry for entry: which is faster depends on the CPU,
# so the first fill of FILL_TRIAL_MIN nodes or more in a process times both and keeps the faster for its dimension
# (docs/benchmarks.md, "The table fill: blocks or a branch")
BLOCKS, BRANCH = 0, 1
FILL_STYLES = {"blocks": BLOCKS, "branch": BRANCH}
FILL_TRIAL_MIN = 50_000
FILL_TRIAL_ROWS = 250_000  # the rows the trial fills: enough that the table leaves the cache, as a large one does
_fill_choice: dict[int, int] = {}     # dimension -> the style the trial chose in this process


def fill_name(style: int) -> str:
    """The name of a fill style (a value of FILL_STYLES)."""
    return next(name for name, value in FILL_STYLES.items() if value == style)

# cells are X_SPLIT times finer along x than across (CellGrid's default): a row then spans 2 X_SPLIT + 1 x cells,
# (2 + 1/X_SPLIT) R instead of 3 R
X_SPLIT = 4
SCAN_BLOCK = 1024   # cells a thread scans in the parallel sort of the cells (:func:`_sort_parallel`)

# glo: the grid's lower corner, gn: cells per axis (entries beyond the dimension unused), inv_cell: 1/cell per axis,
# x_reach: the reach in x cells (the transverse reach is the kernels' template argument), r2c: (R / cell)^2 with the
# transverse cell
GridParams = ti.types.struct(glo=ti.types.vector(3, ti.f64), gn=ti.types.vector(3, ti.i32),
                             inv_cell=ti.types.vector(3, ti.f64), x_reach=ti.i32, r2c=ti.f64, r2=ti.f64)


@ti.func
def origin(grid, dim: ti.template()):
    """The grid's lower corner and its cells per axis as d-vectors in the working precision."""
    g = ti.Vector([ti.cast(grid.glo[a], float) for a in ti.static(range(dim))])
    n = ti.Vector([grid.gn[a] for a in ti.static(range(dim))])
    return g, n


@ti.func
def cell_units(grid, xi, dim: ti.template()):
    """Point xi in cell units of each axis (its cell is the floor), with the grid's cells per axis."""
    g, n = origin(grid, dim)
    return (xi - g) * ti.Vector([ti.cast(grid.inv_cell[a], float) for a in ti.static(range(dim))]), n


@ti.func
def sorted_point(xs: ti.template(), k, dim: ti.template()):
    """Position of the k-th node in cell order."""
    return ti.Vector([xs[a, k] for a in ti.static(range(dim))])


@ti.func
def _cell_of(p, gn, dim: ti.template()):
    """Integer cell coordinates of point p (in cell units), clamped to the grid."""
    c = ti.Vector.zero(ti.i32, dim)
    for a in ti.static(range(dim)):
        c[a] = ti.min(ti.max(ti.cast(ti.floor(p[a]), ti.i32), 0), gn[a] - 1)
    return c


@ti.func
def _linear(c, gn, dim: ti.template()):
    idx = c[dim - 1]
    for a in ti.static(range(1, dim)):
        idx = idx * gn[dim - 1 - a] + c[dim - 1 - a]
    return idx


@ti.func
def centre(p, n, x_reach, dim: ti.template(), reach: ti.template()):
    """Cell of a point p given in cell units, clamped to [reach, n - 1 - reach] (x_reach along x); and whether it
    was inside that range.

    Clamping contracts distances, so a node within R of p is always within reach cells of the clamped cell.
    """
    c = ti.Vector.zero(ti.i32, dim)
    inside = True
    for a in ti.static(range(dim)):
        f = ti.cast(ti.floor(p[a]), ti.i32)
        ra = reach
        if ti.static(a == 0):
            ra = x_reach
        c[a] = ti.min(ti.max(f, ra), n[a] - 1 - ra)
        if c[a] != f:
            inside = False
    return c, inside


@ti.func
def row(ro: ti.template(), c, p, n, inside, grid, dim: ti.template(), reach: ti.template()):
    """Linear indices (first, last) of the 2 x_reach + 1 cells of transverse row number ro around cell c; first > last
    when the row lies entirely beyond R of p (p in cell units)."""
    r2c = ti.cast(grid.r2c, float)
    w = ti.static(2 * reach + 1)
    dt2 = 0.0 * p[0]
    line = 0
    for a in ti.static(range(dim - 1, 0, -1)):           # slowest axis first: linear = c0 + n0 (c1 + n1 c2)
        o = ti.static((ro // w ** (a - 1)) % w - reach)
        ca = c[a] + o
        line = line * n[a] + ca
        if ti.static(o > 0):
            d = ca - p[a]                                  # distance to the near face of the row, in cells
            dt2 += d * d
        elif ti.static(o < 0):
            d = p[a] - (ca + 1)
            dt2 += d * d
    lo = c[0] - grid.x_reach
    hi = c[0] + grid.x_reach
    if inside and dt2 >= r2c + SLACK:                      # the row lies beyond R (a clamped node scans all rows)
        hi = lo - 1
    # the bounds depend on the cell only, not on the node: cutting each node's row to its chord (as many x cells
    # as sqrt(R^2 - dt^2) needs) visits fewer candidates but was measured slower, with or without its square root
    # (the loops' trip counts then change from node to node); the finer x cells cut the rows at the cell's level
    base = line * n[0]
    return base + lo, base + hi


@ti.func
def row_range(ro: ti.template(), c, p, n, inside, grid, cell_start: ti.template(), dim: ti.template(),
              reach: ti.template()):
    """(k0, k1, k_end) of row ro in cell order: its nodes are k0 <= k < k1; k_end rounds k1 - k0 up to ROW_BLOCK.

    A walk loops over k0 <= k < k_end and weighs candidate k by :func:`mask`: the sorted arrays hold ROW_BLOCK
    zero entries beyond the last node, so every k read is valid.
    """
    first, last = row(ro, c, p, n, inside, grid, dim, reach)
    k0, k1 = cell_start[first], cell_start[last + 1]
    return k0, k1, k0 + (k1 - k0 + ROW_BLOCK - 1) // ROW_BLOCK * ROW_BLOCK


@ti.func
def mask(k, k1, value):
    """value for a candidate of the row (k < k1), zero for the padding of :func:`row_range`."""
    return ti.select(k < k1, value, 0.0 * value)


@ti.kernel
def _bin(x: ti.types.ndarray(), grid: GridParams, cell_of: ti.types.ndarray(), dim: ti.template()):
    for i in range(x.shape[0]):
        p, n = cell_units(grid, x[i], dim)
        cell_of[i] = _linear(_cell_of(p, n, dim), n, dim)


@ti.kernel
def _scan_scatter(cell_count: ti.types.ndarray(), cell_start: ti.types.ndarray(), cell_of: ti.types.ndarray(),
                  sorted_ids: ti.types.ndarray()):
    # serial on purpose: a deterministic order within each cell makes sums reproducible bit for bit; the count
    # is here too, as plain increments cost less than the parallel atomic ones (measured)
    ti.loop_config(serialize=True)
    for i in range(cell_of.shape[0]):
        cell_count[cell_of[i]] += 1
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
def _sort_parallel(cell_count: ti.types.ndarray(), cell_start: ti.types.ndarray(), cell_of: ti.types.ndarray(),
                   sorted_ids: ti.types.ndarray(), block_sum: ti.types.ndarray()):
    """:func:`_scan_scatter`'s result, sorted_ids and cell_start identical, by parallel passes for a GPU: atomic
    counts, a scan over blocks of SCAN_BLOCK cells, an atomic scatter (any order within a cell), then each cell's
    ids sorted by an insertion sort (a cell holds a few nodes), which restores the serial order."""
    ncells = cell_count.shape[0]
    nb = block_sum.shape[0]
    for i in range(cell_of.shape[0]):
        ti.atomic_add(cell_count[cell_of[i]], 1)
    for b in range(nb):
        s = 0
        for c in range(b * SCAN_BLOCK, ti.min((b + 1) * SCAN_BLOCK, ncells)):
            s += cell_count[c]
        block_sum[b] = s
    ti.loop_config(serialize=True)
    for _ in range(1):   # the blocks' offsets: ncells / SCAN_BLOCK of them
        run = 0
        for b in range(nb):
            t = block_sum[b]
            block_sum[b] = run
            run += t
        cell_start[ncells] = run
    for b in range(nb):
        run = block_sum[b]
        for c in range(b * SCAN_BLOCK, ti.min((b + 1) * SCAN_BLOCK, ncells)):
            cell_start[c] = run
            run += cell_count[c]
            cell_count[c] = cell_start[c]          # reused as the write cursor
    n = cell_of.shape[0]
    for r in range(n):   # in decreasing ids, so that the sort below has work on a CPU too (tested there)
        i = n - 1 - r
        k = ti.atomic_add(cell_count[cell_of[i]], 1)
        sorted_ids[k] = i
    for c in range(ncells):
        lo, hi = cell_start[c], cell_start[c + 1]
        for a in range(lo + 1, hi):
            v = sorted_ids[a]
            b = a - 1
            while b >= lo and sorted_ids[b] > v:
                sorted_ids[b + 1] = sorted_ids[b]
                b -= 1
            sorted_ids[b + 1] = v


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
            cell_start: ti.types.ndarray(), grid: GridParams, stats: ti.types.ndarray(), dim: ti.template(),
            reach: ti.template()):
    """stats[1] += nodes with no j != i, |x_j - x_i| < R; stats[2] = min such node.

    Walks the nodes in cell order (contiguous reads). The nodes just before and after in cell order (same or next
    cell) are tried first; only a node that has neither within R walks its rows, and stops at the first neighbour.
    """
    last_k = x.shape[0] - 1
    r2 = ti.cast(grid.r2, float)
    for k0 in range(x.shape[0]):
        xi = sorted_point(xs, k0, dim)
        before = sorted_point(xs, ti.max(k0 - 1, 0), dim) - xi
        after = sorted_point(xs, ti.min(k0 + 1, last_k), dim) - xi
        found = (k0 > 0 and before.norm_sqr() < r2) or (k0 < last_k and after.norm_sqr() < r2)
        if not found:                      # rare: the cell and the rows only for the nodes the check missed
            i = sorted_ids[k0]
            p, n = cell_units(grid, xi, dim)
            c, inside = centre(p, n, grid.x_reach, dim, reach)
            for ro in ti.static(range((2 * reach + 1) ** (dim - 1))):
                if not found:
                    first, last = row(ro, c, p, n, inside, grid, dim, reach)
                    for k in range(cell_start[first], cell_start[last + 1]):
                        r = sorted_point(xs, k, dim) - xi
                        if r.norm_sqr() < r2 and sorted_ids[k] != i:
                            found = True
                            break
            if not found:
                ti.atomic_add(stats[1], 1)
                ti.atomic_min(stats[2], i)


@ti.kernel
def _most_neighbours(x: ti.types.ndarray(), xs: ti.types.ndarray(), cell_start: ti.types.ndarray(), grid: GridParams,
                     stats: ti.types.ndarray(), dim: ti.template(), reach: ti.template()):
    """stats[0] = the largest number of j != i with |x_j - x_i| < R: the walk of :func:`search_row` in cell order,
    counting, not storing (the node itself, at distance 0, is subtracted: repeated nodes are refused before)."""
    r2 = ti.cast(grid.r2, float)
    for k0 in range(x.shape[0]):
        xi = sorted_point(xs, k0, dim)
        p, n = cell_units(grid, xi, dim)
        c, inside = centre(p, n, grid.x_reach, dim, reach)
        cnt = -1
        for ro in ti.static(range((2 * reach + 1) ** (dim - 1))):
            first, last = row(ro, c, p, n, inside, grid, dim, reach)
            for k in range(cell_start[first], cell_start[last + 1]):
                cnt += ti.select((sorted_point(xs, k, dim) - xi).norm_sqr() < r2, 1, 0)
        ti.atomic_max(stats[0], cnt)


@ti.func
def search_row(i, x: ti.template(), xs: ti.template(), sorted_ids: ti.template(), cell_start: ti.template(), grid,
               nbr: ti.template(), nbr_count: ti.template(), dim: ti.template(), reach: ti.template(),
               style: ti.template()):
    """Fill nbr[i, :] with every j != i, |x_j - x_i| < R, in cell order (deterministic); the count may exceed the
    capacity.

    A hit is written to slot min(count, K - 1), so a count equal to or above K means the table must grow. Two
    styles give the same table entry for entry (:data:`FILL_STYLES`; which is faster depends on the CPU,
    docs/benchmarks.md "The table fill: blocks or a branch"): BLOCKS takes candidates ROW_BLOCK at a time (the
    padding of the sorted arrays makes every read valid), their distances first so that they vectorise, then, if
    any is a hit, one predicated store each (a miss to the scratch slot K - 1); BRANCH stores a hit behind one
    branch a candidate, and a miss costs no store.
    """
    last = nbr.shape[1] - 1
    r2 = ti.cast(grid.r2, float)
    xi = x[i]
    p, n = cell_units(grid, xi, dim)
    c, inside = centre(p, n, grid.x_reach, dim, reach)
    cnt = 0
    for ro in ti.static(range((2 * reach + 1) ** (dim - 1))):
        first, end = row(ro, c, p, n, inside, grid, dim, reach)
        k0, k1 = cell_start[first], cell_start[end + 1]
        if ti.static(style == BLOCKS):
            for blk in range((k1 - k0 + ROW_BLOCK - 1) // ROW_BLOCK):
                kb = k0 + blk * ROW_BLOCK
                hit = ti.Vector.zero(ti.i32, ROW_BLOCK)
                ids = ti.Vector.zero(ti.i32, ROW_BLOCK)
                for t in ti.static(range(ROW_BLOCK)):
                    k = kb + t
                    ids[t] = sorted_ids[ti.min(k, k1 - 1)]
                    r = sorted_point(xs, k, dim) - xi
                    hit[t] = ti.select((r.norm_sqr() < r2) & (k < k1) & (ids[t] != i), 1, 0)
                if hit.sum() > 0:
                    for t in ti.static(range(ROW_BLOCK)):
                        nbr[i, ti.select(hit[t] == 1, ti.min(cnt, last), last)] = ids[t]
                        cnt += hit[t]
        else:
            for k in range(k0, k1):
                r = sorted_point(xs, k, dim) - xi
                j = sorted_ids[k]
                if r.norm_sqr() < r2 and j != i:
                    nbr[i, ti.min(cnt, last)] = j
                    cnt += 1
    nbr_count[i] = cnt


@ti.kernel
def _search_rows(rows: int, x: ti.types.ndarray(), xs: ti.types.ndarray(), sorted_ids: ti.types.ndarray(),
                 cell_start: ti.types.ndarray(), grid: GridParams, nbr: ti.types.ndarray(),
                 nbr_count: ti.types.ndarray(), dim: ti.template(), reach: ti.template(), style: ti.template()):
    """:func:`search_row` on the nodes 0 <= i < rows."""
    for i in range(rows):
        search_row(i, x, xs, sorted_ids, cell_start, grid, nbr, nbr_count, dim, reach, style)


@ti.kernel
def _max_count(nbr_count: ti.types.ndarray()) -> ti.i32:
    most = 0
    for i in range(nbr_count.shape[0]):
        ti.atomic_max(most, nbr_count[i])
    return most


class CellGrid:
    """A cell grid over a cloud's bounding box (domain included) for a search radius R, and the sorted copy.

    Arrays (Taichi ndarrays, allocated once): ``cell_of`` (N,), ``cell_count`` (cells,), ``cell_start``
    (cells + 1,), ``sorted`` (N,) node ids in cell order, ``xs`` (d, N + ROW_BLOCK) and ``vs`` (N + ROW_BLOCK,)
    positions and volumes in cell order (zero beyond N), ``rank`` (N,) the position of each node in cell order.
    ``params`` is the :data:`GridParams` of the kernels. Everything is valid for the positions of the last :meth:`bin`.
    ``cell`` and ``reach`` are the transverse cell and reach; along x the cells are ``x_split`` times finer and the
    reach is ``x_reach`` of them (x_split = 1: cubic cells).
    """

    def __init__(self, x: np.ndarray, domain: np.ndarray, radius: float, ti_real, cells_per_radius: int = 1,
                 x_split: int = X_SPLIT):
        n, dim = x.shape
        real = np.float64 if ti_real == ti.f64 else np.float32
        self.n, self.dim, self.radius = n, dim, float(radius)
        lo = np.minimum(x.min(axis=0), domain[0])
        hi = np.maximum(x.max(axis=0), domain[1])
        cell = self.radius / cells_per_radius
        extent = hi - lo + 2 * cell
        # a grid finer than the nodes would cost memory for nothing: coarsen it (still correct, cells >= R/reach)
        max_cells = max(8 * n, 1 << 16)
        cell = max(cell, float((np.prod(extent) * x_split / max_cells) ** (1.0 / dim)))
        self.cell, self.x_split = cell, int(x_split)
        self.reach = max(1, math.ceil(self.radius / cell - 1e-12))
        sizes = np.full(dim, cell)
        sizes[0] = cell / self.x_split                                      # x cells x_split times finer
        self.x_reach = max(1, math.ceil(self.radius / sizes[0] - 1e-12))
        reaches = np.full(dim, self.reach)
        reaches[0] = self.x_reach
        self.dims = np.maximum(2 * reaches + 1, np.ceil(extent / sizes).astype(np.int32))   # room for a clamped block
        self.glo = (lo - cell).astype(real)
        self.r2c = float((self.radius / cell) ** 2)                       # R^2 in (transverse) cell units
        glo3, gn3, inv3 = np.zeros(3), np.ones(3, np.int64), np.ones(3)
        glo3[:dim], gn3[:dim], inv3[:dim] = self.glo, self.dims, 1.0 / sizes
        self.params = GridParams(glo=ti.Vector([float(v) for v in glo3]), gn=ti.Vector([int(v) for v in gn3]),
                                 inv_cell=ti.Vector([float(v) for v in inv3]), x_reach=self.x_reach, r2c=self.r2c,
                                 r2=self.radius**2)
        ncells = int(np.prod(self.dims.astype(np.int64)))
        self.cell_of = ti.ndarray(ti.i32, shape=n)
        self.cell_count = ti.ndarray(ti.i32, shape=ncells)
        self.cell_start = ti.ndarray(ti.i32, shape=ncells + 1)
        self.sorted = ti.ndarray(ti.i32, shape=n)
        self.xs = ti.ndarray(ti_real, shape=(dim, n + ROW_BLOCK))     # padding for row_range
        self.vs = ti.ndarray(ti_real, shape=n + ROW_BLOCK)
        self.xs.fill(0)
        self.vs.fill(0)
        self.rank = ti.ndarray(ti.i32, shape=n)
        self._stats = ti.ndarray(ti.i32, shape=3)
        self.parallel_sort = runtime.current().arch != "cpu"
        self._block_sum = ti.ndarray(ti.i32, shape=-(-ncells // SCAN_BLOCK))

    def bin(self, x, volume) -> None:
        """Bin the positions x into the cells, sort them into cell order and copy x and volume in that order (the
        sort serial on a CPU, where it is the faster, parallel on a GPU: the same order; docs/benchmarks.md, "The cell
        sort on a GPU")."""
        self.cell_count.fill(0)
        self.cell_start.fill(0)
        _bin(x, self.params, self.cell_of, self.dim)
        if self.parallel_sort:
            _sort_parallel(self.cell_count, self.cell_start, self.cell_of, self.sorted, self._block_sum)
        else:
            _scan_scatter(self.cell_count, self.cell_start, self.cell_of, self.sorted)
        _gather_sorted(x, volume, self.sorted, self.xs, self.vs, self.rank, self.dim)

    def most_neighbours(self, x) -> int:
        """The largest neighbour count within R, without a table (metrics of runs that need none)."""
        self._stats.from_numpy(np.array([0, 0, self.n], np.int32))
        _most_neighbours(x, self.xs, self.cell_start, self.params, self._stats, self.dim, self.reach)
        return int(self._stats.to_numpy()[0])

    def lonely(self, x) -> tuple[int, int]:
        """(number of nodes with no other node within R, the first of them or N)."""
        self._stats.from_numpy(np.array([0, 0, self.n], np.int32))
        _lonely(x, self.xs, self.sorted, self.rank, self.cell_start, self.params, self._stats, self.dim, self.reach)
        _, count, first = (int(v) for v in self._stats.to_numpy())
        return count, first

    @property
    def style(self) -> int:
        """The fill style of this dimension: the one the process's trial chose, BLOCKS before any trial."""
        return _fill_choice.get(self.dim, BLOCKS)

    def fill_table(self, x, nbr, nbr_count, overflow, style: int | None = None) -> tuple:
        """Fill the neighbour table nbr (N, K) / nbr_count (N,) within R, growing nbr until no node overflows it.

        ``overflow(most)`` returns the exception to raise when a table of ``most`` columns would exceed
        MAX_NEIGHBOUR_BYTES. ``style`` (a value of :data:`FILL_STYLES`) forces a fill; by default the first fill of
        FILL_TRIAL_MIN nodes or more in a process chooses one by :meth:`fill_trial`. Returns (the table, possibly
        reallocated; the largest count).
        """
        if style is None and self.dim not in _fill_choice and self.n >= FILL_TRIAL_MIN:
            _fill_choice[self.dim] = self.fill_trial(x, nbr, nbr_count)
        style = self.style if style is None else style
        while True:
            self._fill_rows(self.n, x, nbr, nbr_count, style)
            most = int(_max_count(nbr_count))
            if most < nbr.shape[1]:        # the last column is the scratch slot of the branch-free writes
                return nbr, most
            if (most + 1) * self.n * 4 > MAX_NEIGHBOUR_BYTES:
                raise overflow(most)
            nbr = ti.ndarray(ti.i32, shape=(self.n, int(most * 1.25) + 4))

    def fill_trial(self, x, nbr, nbr_count, rounds: int = 3) -> int:
        """The faster fill style on the first FILL_TRIAL_ROWS rows of this table: each style once to compile, then
        the best of ``rounds`` timed."""
        rows = min(self.n, FILL_TRIAL_ROWS)
        best = {}
        for style in FILL_STYLES.values():
            self._fill_rows(rows, x, nbr, nbr_count, style)
        for _ in range(rounds):
            for style in FILL_STYLES.values():
                ti.sync()
                t0 = time.perf_counter()
                self._fill_rows(rows, x, nbr, nbr_count, style)
                ti.sync()
                best[style] = min(best.get(style, math.inf), time.perf_counter() - t0)
        return min(best, key=best.get)

    def _fill_rows(self, rows: int, x, nbr, nbr_count, style: int) -> None:
        """:func:`search_row` of the given style on the nodes 0 <= i < rows."""
        _search_rows(rows, x, self.xs, self.sorted, self.cell_start, self.params, nbr, nbr_count, self.dim,
                     self.reach, style)


class SkinList:
    """Neighbours within R + skin on a cell grid of its own; valid while every node stays within skin/2 of x_build."""

    def __init__(self, cloud, skin: float):
        self.cloud, self.skin = cloud, float(skin)
        self.radius = cloud.radius + self.skin
        n, dim = cloud.n, cloud.dim
        # cells >= R + skin across (one ring of them holds every neighbour), X_SPLIT times finer along x as the
        # cloud's: rows of 2.25 (R + skin) instead of 3 (docs/relax.md, "The skin list's cells")
        self.grid = CellGrid(cloud.initial_device(), cloud.box, self.radius, cloud.ti_real)
        grow = (self.radius / cloud.radius) ** dim
        self.nbr = ti.ndarray(ti.i32, shape=(n, int(cloud.table_width * grow) + 4))   # the cloud's own is not built
        self.nbr_count = ti.ndarray(ti.i32, shape=n)
        self.x_build = ti.ndarray(ti.types.vector(dim, cloud.ti_real), shape=n)
        self.builds = 0
        self.time = 0.0

    def build(self) -> None:
        """Rebin the current positions and fill the table (grown if some node overflows it)."""
        t0 = time.perf_counter()
        c = self.cloud
        self.grid.bin(c.x, c.volume)

        def overflow(most):
            return RunError(f"relax: node neighbourhoods hold up to {most} nodes; the neighbour list would need "
                            f"{most * c.n * 4 / 2**30:.1f} GiB (nodes clustered)")

        self.nbr, _ = self.grid.fill_table(c.x, self.nbr, self.nbr_count, overflow)
        copy(self.x_build, c.x)
        self.builds += 1
        self.time += time.perf_counter() - t0


__all__ = ["BLOCKS", "BRANCH", "CellGrid", "FILL_STYLES", "FILL_TRIAL_MIN", "FILL_TRIAL_ROWS", "GridParams",
           "ROW_BLOCK", "SkinList", "X_SPLIT", "cell_units", "centre", "fill_name", "mask",
           "origin", "row", "row_range", "search_row", "sorted_point"]
