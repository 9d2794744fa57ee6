"""The cloud on the Taichi side: positions, volumes, fixed flags and an O(N) cell-list neighbour search.

Every array is a Taichi ndarray allocated once per cloud; kernels are module-level and take the
arrays as arguments, so they compile once per (dimension, precision) and are reused by every
cloud of a sweep. The neighbour list is a fixed-capacity table ``nbr[i, k]`` (k < nbr_count[i]);
a rebuild that finds a node with more neighbours than the capacity grows the table and redoes
the search, so a clustered cloud is never truncated.
"""


import math

import numpy as np
import taichi as ti

from . import runtime
from .kernels import SUPPORT, kernel_id, sigma
from .layouts import CloudArrays, CloudError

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
        self.nbr_count = ti.ndarray(ti.i32, shape=self.n)
        self.nbr = ti.ndarray(ti.i32, shape=(self.n, self._initial_capacity()))
        self._stats = ti.ndarray(ti.i32, shape=3)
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
        gn = np.maximum(1, np.ceil(extent / cell).astype(np.int32))
        self._glo = ti.ndarray(self.ti_real, shape=self.dim)
        self._glo.from_numpy((lo - cell).astype(self.real))
        self._gn = ti.ndarray(ti.i32, shape=self.dim)
        self._gn.from_numpy(gn.astype(np.int32))
        ncells = int(np.prod(gn.astype(np.int64)))
        self._cell_of = ti.ndarray(ti.i32, shape=self.n)
        self._cell_count = ti.ndarray(ti.i32, shape=ncells)
        self._cell_start = ti.ndarray(ti.i32, shape=ncells + 1)
        self._sorted = ti.ndarray(ti.i32, shape=self.n)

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
        return self.nbr.shape[1]

    def rebuild(self, require_neighbours: bool = True) -> None:
        """Rebin the nodes and rebuild the neighbour list (O(N)); grows the table if a node overflows it."""
        self._cell_count.fill(0)
        self._cell_start.fill(0)
        inv = 1.0 / self.cell
        _bin(self.x, self._glo, inv, self._gn, self._cell_of, self._cell_count, self.dim)
        _scan_scatter(self._cell_count, self._cell_start, self._cell_of, self._sorted)
        while True:
            self._stats.from_numpy(np.array([0, 0, self.n], np.int32))
            _search(self.x, self._glo, inv, self._gn, self._cell_start, self._sorted, self.radius**2,
                    self.nbr, self.nbr_count, self._stats, self.dim, self.reach)
            most, lonely, first = (int(v) for v in self._stats.to_numpy())
            if most <= self.capacity:
                break
            if most * self.n * 4 > MAX_NEIGHBOUR_BYTES:
                raise CloudError(f"cloud: node neighbourhoods hold up to {most} nodes; the neighbour list would "
                                 f"need {most * self.n * 4 / 2**30:.1f} GiB (strongly clustered cloud or h too large)")
            self.nbr = ti.ndarray(ti.i32, shape=(self.n, int(most * 1.25) + 4))
        self.max_neighbours, self.lonely = most, lonely
        self.version += 1
        if require_neighbours and lonely:
            raise CloudError(f"cloud: node {first} at {self.positions()[first].tolist()} has no neighbour within the "
                             f"support R = {self.radius:.4g} ({lonely} such nodes): h is too small for this cloud "
                             f"({self._h_key}), or the node is isolated")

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
