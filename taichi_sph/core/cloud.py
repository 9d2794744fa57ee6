"""The cloud on the Taichi side: positions, volumes, fixed flags and an O(N) cell-list neighbour search.

Every array is a Taichi ndarray allocated once per cloud; kernels are module-level and take the
arrays as arguments, so they compile once per (dimension, precision) and are reused by every
cloud of a sweep. :meth:`Cloud.rebuild` bins the nodes into cells, copies positions and volumes in
cell order (sorted storage, a :class:`~taichi_sph.core.grid.CellGrid`) and checks that no node is
alone; the Stokes default walks the cells directly from there. The neighbour list is a fixed-capacity
table ``nbr[i, k]`` (k < nbr_count[i]), built on first access after a rebuild; a search that finds a
node with more neighbours than the capacity grows the table and redoes the search, so a clustered
cloud is never truncated.
"""


import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import taichi as ti

from taichi_sph import runtime
from taichi_sph.config import MAX_NEIGHBOUR_BYTES, MAX_NEIGHBOURS, KernelConfig
from taichi_sph.core.grid import CellGrid
from taichi_sph.core.kernels import spec
from taichi_sph.core.layouts import CloudArrays, CloudError, check_duplicates, check_precision, check_values

MAX_CELLS_PER_RADIUS_3D = 3   # 4 compiles for minutes (docs/bad_input.md, cells_per_radius)


@dataclass(frozen=True)
class Keys:
    """How the caller sets h in its own words, for the messages of a cloud and its operators: a scene's keys, or a
    command's options (taichi-sph diagnose: --h, --h-factor)."""

    h: str = "kernel.h"
    h_factor: str = "kernel.h_factor"
    singular_b: str = "Use a larger h, more boundary layers, or another gradient"   # what to do for a singular B


SCENE_KEYS = Keys()
KERNEL = KernelConfig()   # the scene's kernel defaults, which a Cloud's are

SDF_CELL = 0.25                   # cell of the device signed-distance grid of a non-box domain, in dx


FAR = 8.0                         # an axis is offset when its nodes lie at least this many spans from 0
ROUNDING_WARN = 1e-3              # a device position rounded by more than this many dx is reported (runner)


def device_offset(x: np.ndarray) -> np.ndarray:
    """The offset o (d,) of the device positions x - o (docs/conventions.md §4, "Device coordinates"): per axis the
    node coordinate nearest to 0 when every node lies within a factor 2 of it, on one side of 0, at least FAR spans
    from 0 (then x - o and (x - o) + o are exact in f64 by Sterbenz's lemma), else 0."""
    lo, hi = x.min(axis=0), x.max(axis=0)
    span = hi - lo
    pos = (lo > 0) & (hi <= 2 * lo) & (lo >= FAR * span)
    neg = (hi < 0) & (lo >= 2 * hi) & (-hi >= FAR * span)
    return np.where(pos, lo, np.where(neg, hi, 0.0))


ISOLATED = 4.0   # a node with no neighbour whose nearest other node lies beyond this many R is named isolated


@ti.data_oriented
class Cloud:
    """Nodes of one cloud on the device, with its kernel, smoothing length h and neighbour list.

    Arrays (Taichi ndarrays): ``x`` (N, d) positions less ``offset`` (:func:`device_offset`: zero unless the cloud
    lies far from the origin; :meth:`positions` adds it back), ``volume`` (N,), ``fixed`` (N,) int32 (1 = fixed),
    ``nbr`` (N, K) int32 and ``nbr_count`` (N,) int32 after :meth:`rebuild`; ``grid``, the cell grid of the
    support R (its sorted copy is that of the last rebuild); ``box``, the domain box in device coordinates.
    """

    def __init__(self, arrays: CloudArrays, kernel: str = KERNEL.name, h: float | None = None,
                 h_factor: float = KERNEL.h_factor, cells_per_radius: int = 1, checked: bool = False,
                 keys: Keys = SCENE_KEYS):
        rt = self._runtime = runtime.current()
        if not isinstance(arrays, CloudArrays):
            raise CloudError(f"Cloud: expected the CloudArrays of make_cloud or read_cloud, got {type(arrays).__name__}")
        self.keys = keys
        for key, v in ((keys.h, h), (keys.h_factor, h_factor)):
            if (v is not None or key == keys.h_factor) and (
                    isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating))):
                raise CloudError(f"{key}: expected a number, got {v!r}")
        if isinstance(cells_per_radius, bool) or not isinstance(cells_per_radius, (int, np.integer)) \
                or cells_per_radius < 1:
            raise CloudError(f"cells_per_radius: expected a whole number of cells per support radius >= 1, got "
                             f"{cells_per_radius!r}")
        if arrays.dim == 3 and cells_per_radius > MAX_CELLS_PER_RADIUS_3D:   # kernels unroll (2 c + 1)^2 rows a cell
            raise CloudError(f"cells_per_radius: {cells_per_radius} in 3D unrolls {(2 * cells_per_radius + 1) ** 2} "
                             "cell rows in every kernel, which Taichi does not compile in minutes (4: no result in "
                             f"500 s); expected 1 to {MAX_CELLS_PER_RADIUS_3D} in 3D (1 is the fastest, "
                             "docs/benchmarks.md)")
        check_values(arrays)   # the O(N) checks: a Python caller's arrays too, before dx and h are taken from them
        if not checked:   # duplicates gave non-finite Fatehi-Manzari entries; the runner and diagnose checked them
            check_duplicates(arrays)
        self.real = rt.real
        self.arrays = arrays
        self.dim, self.n = arrays.dim, arrays.n_total
        k = spec(kernel)
        self.kernel, self.kid = kernel, k.id
        self.dx = arrays.dx
        self.h = float(h) if h is not None else h_factor * self.dx
        # how the scene set h, for messages that name the key
        self._h_key = f"{keys.h} = {h:g}" if h is not None else f"{keys.h_factor} = {h_factor:g}, h = {self.h:.4g}"
        if not (self.h > 0 and math.isfinite(self.h)):
            key = keys.h if h is not None else keys.h_factor
            raise CloudError(f"{key}: expected a positive smoothing length, got {h if h is not None else h_factor!r} "
                             f"(h = {self.h:.4g})")
        check_precision(self.h, self.dim, rt.precision, self._h_key.split(" = ")[0])
        self.sigma = k.sigma[self.dim]
        self.radius = k.support * self.h
        self.ti_real = ti.f64 if rt.precision == "f64" else ti.f32
        vec = ti.types.vector(self.dim, self.ti_real)
        self.offset = device_offset(arrays.x)
        self.box = arrays.domain - self.offset
        self.x = ti.ndarray(vec, shape=self.n)
        self.x.from_numpy(self.to_device(arrays.x))
        self.volume = ti.ndarray(self.ti_real, shape=self.n)
        self.volume.from_numpy(arrays.volume.astype(self.real))
        self.fixed = ti.ndarray(ti.i32, shape=self.n)
        self.fixed.from_numpy(arrays.fixed.astype(np.int32))
        self.moving = ~arrays.fixed   # boolean: CloudArrays makes the flags so
        self._capacity0 = self._initial_capacity()          # refuses an O(N^2) h before anything is allocated
        self.grid = CellGrid(self.initial_device(), self.box, self.radius, self.ti_real, cells_per_radius)
        self.cell, self.reach = self.grid.cell, self.grid.reach
        self._nbr_count = None                              # the (N, K) table is built on first use after a
        self._nbr = None                                    # rebuild (see :attr:`nbr`)
        self._table_version = -1
        self._max_neighbours = 0
        self.lonely = 0
        self.version = 0   # bumped on every rebuild: operators cache per-configuration data on it
        self._sdf = None

    @property
    def sdf(self):
        """The non-box domain's signed distances on the device (:class:`~taichi_sph.core.sdf.SdfGrid`, cells of
        SDF_CELL dx, sampled on first use), or None for a box: relaxation and advection keep nodes inside with it."""
        if self._sdf is None and self.arrays.region is not None:
            from taichi_sph.core.sdf import SdfGrid

            self._sdf = SdfGrid.sample(self.arrays.region, SDF_CELL * self.dx, self.offset)
        return self._sdf

    def _initial_capacity(self) -> int:
        ratio = self.radius / self.dx   # a huge h (1e300) must be refused here, not overflow a square
        ball = (math.pi * ratio**2 if self.dim == 2 else 4.0 / 3.0 * math.pi * ratio**3) if ratio < 1e50 else math.inf
        expected = ball   # neighbours per node on a uniform cloud (refused before allocation)
        if expected > MAX_NEIGHBOURS:
            need = expected * self.n * 4
            many, size = (f"about {expected:.0f}", f"{need / 2**30:.2g} GiB") if expected < 1e100 else (
                "more than 1e100", "beyond any memory")
            raise CloudError(
                f"{self._h_key}: support R = {self.radius:.4g} gives {many} neighbours per node "
                f"(expected at most {MAX_NEIGHBOURS}); the neighbour table of {self.n} nodes would be O(N^2) "
                f"({size}); use a smaller {self.keys.h} or {self.keys.h_factor}")
        return max(8, int(1.5 * expected) + 8)

    @property
    def table_width(self) -> int:
        """Columns of the neighbour table without building it: the table's once built, else the initial capacity
        (1.5 x the expected neighbours + 8), which lists sized from the cloud's (core.grid.SkinList) start from."""
        return self._nbr.shape[1] if self._nbr is not None else self._capacity0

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
        """Largest neighbour count of the current positions: the table's when it is current, else counted by a walk
        of the cells (no table is built for it)."""
        if self._table_version == self.version or self.version == 0:
            self._ensure_table()
            return self._max_neighbours
        return self.grid.most_neighbours(self.x)

    def rebuild(self, require_neighbours: bool = True, count_lonely: bool = True) -> None:
        """Rebin the nodes into the cell list (O(N)) and check that every node has a neighbour.

        ``require_neighbours=False`` only counts the nodes without one (:attr:`lonely`); ``count_lonely=False`` skips
        that pass too (:attr:`lonely` is then None), for callers that rebin every step and read no count (relax).
        The neighbour table is rebuilt lazily, on the next access to :attr:`nbr` / :attr:`nbr_count`.
        """
        self.check_runtime()
        self.grid.bin(self.x, self.volume)
        self.version += 1
        if not (require_neighbours or count_lonely):
            self.lonely = None
            return
        lonely, first = self.grid.lonely(self.x)
        self.lonely = lonely
        if require_neighbours and lonely:
            x = self.positions()
            gap = float(np.sqrt(np.min(np.sum((np.delete(x, first, axis=0) - x[first]) ** 2, axis=1)))) \
                if self.n > 1 else math.inf
            where = f"cloud: node {first} at {x[first].tolist()} has no neighbour within the support R = " \
                    f"{self.radius:.4g} ({lonely} such nodes)"
            if gap > ISOLATED * self.radius:   # one far node: the message a small h would get misleads
                raise CloudError(f"{where}: it lies {gap:.4g} from its nearest other node, {gap / self.radius:.3g} "
                                 f"times R ({self._h_key}): an isolated node, not too small an h; expected every "
                                 "node near the others (remove it, or correct its coordinates)")
            raise CloudError(f"{where}: h is too small for this cloud ({self._h_key}), or the node is isolated")

    def _ensure_table(self) -> None:
        """Fill the neighbour table for the current cell list, growing it until no node overflows."""
        self.check_runtime()
        if self._table_version == self.version:
            return
        if self._nbr is None:
            need = self.n * self._capacity0 * 4
            if need > MAX_NEIGHBOUR_BYTES:   # built only by the stages that need it: checked here, not at __init__
                raise CloudError(
                    f"{self._h_key}: the neighbour table of {self.n} nodes ({self._capacity0} columns for about "
                    f"{(self._capacity0 - 8) / 1.5:.0f} neighbours a node) would take {need / 2**30:.2g} GiB, more "
                    f"than the {MAX_NEIGHBOUR_BYTES / 2**30:g} GiB one table can hold (Taichi indexes an array's "
                    f"elements with 32-bit integers); use fewer nodes or a smaller {self.keys.h} or "
                    f"{self.keys.h_factor}")
            self._nbr_count = ti.ndarray(ti.i32, shape=self.n)
            self._nbr = ti.ndarray(ti.i32, shape=(self.n, self._capacity0))
            self._nbr_count.fill(0)
        if self.version == 0:                     # before the first rebuild: an empty table of the initial capacity
            return
        def overflow(most):
            return CloudError(f"cloud: node neighbourhoods hold up to {most} nodes; the neighbour list would "
                              f"need {most * self.n * 4 / 2**30:.1f} GiB (strongly clustered cloud or h too large)")

        self._nbr, most = self.grid.fill_table(self.x, self._nbr, self._nbr_count, overflow)
        self._max_neighbours = most
        self._table_version = self.version

    def positions(self) -> np.ndarray:
        """Positions (N, d) as a NumPy array (a copy), in the cloud's own coordinates."""
        self.check_runtime()
        return self.to_host(self.x.to_numpy())

    def check_runtime(self) -> None:
        """RuntimeError if Taichi was initialised again since this cloud was made (its arrays are then gone)."""
        if runtime.current() is not self._runtime:
            raise RuntimeError(f"this cloud was made under runtime.init({self._runtime.arch}, "
                               f"{self._runtime.precision}); Taichi has been initialised again since, which frees its "
                               "arrays: make the Cloud (and its Operators) again")

    @property
    def rounding(self) -> float:
        """The rounding of a device position in dx: eps of the precision times the largest device coordinate over dx
        (its Stokes default cannot be relaxed much below about rounding / dx; docs/conventions.md §4)."""
        scale = float(np.max(np.abs(self.box)))   # the nodes inside it; fixed layers a few dx beyond
        scale = max(scale, float(np.max(np.abs(self.initial_device()))))
        return float(np.finfo(self.real).eps) * scale / self.dx

    def to_device(self, x: np.ndarray) -> np.ndarray:
        """Positions in the cloud's coordinates as device coordinates (less ``offset``) of the device precision."""
        return (np.asarray(x, dtype=np.float64) - self.offset).astype(self.real)

    def initial_device(self) -> np.ndarray:
        """The positions the cloud was made with, in device coordinates (float64; no copy when the offset is 0)."""
        return self.arrays.x - self.offset if self.offset.any() else self.arrays.x

    def to_host(self, x: np.ndarray) -> np.ndarray:
        """Device coordinates (an array read from the device) back in the cloud's own, float64."""
        return np.asarray(x, dtype=np.float64) + self.offset

    def rebase(self, x: np.ndarray, offset) -> np.ndarray:
        """Device coordinates saved with another cloud's ``offset`` (a checkpoint's; None: zero) in this cloud's,
        unchanged (bit for bit) when the offsets agree."""
        saved = np.zeros(self.dim) if offset is None else np.asarray(offset, dtype=np.float64)
        return x if np.array_equal(saved, self.offset) else self.to_device(np.asarray(x, np.float64) + saved)

    def set_positions(self, x: np.ndarray) -> None:
        """Replace all positions (host to device) and rebuild the neighbour list."""
        self.check_runtime()
        x = np.asarray(x)
        if x.shape != (self.n, self.dim) or x.dtype.kind not in "fiu" or not np.all(np.isfinite(x)):
            what = f"shape {x.shape}" if x.shape != (self.n, self.dim) else "non-finite or non-real values"
            raise CloudError(f"positions: expected finite real ({self.n}, {self.dim}) positions, got {what}")
        check_duplicates(dataclasses.replace(self.arrays, x=np.asarray(x, np.float64)))   # eq. 17 is 0/0 there
        old = self.x.to_numpy()
        self.x.from_numpy(self.to_device(x))
        try:
            self.rebuild()
        except CloudError:   # refused (a node with no neighbour): the cloud stays as it was
            self.x.from_numpy(old)
            self.rebuild()
            raise

    def neighbour_count(self, i: int) -> int:
        """Neighbours j != i of node ``i`` within R at the current positions, counted on the host in O(N) without
        building the table (for messages: a wide h's table may not fit)."""
        x = self.x.to_numpy()
        return int(np.count_nonzero(np.sum((x - x[i]) ** 2, axis=1) < self.radius**2)) - 1

    def neighbour_lists(self) -> tuple[np.ndarray, np.ndarray]:
        """(nbr_count (N,), nbr (N, K)) on the host, for tests and export."""
        return self.nbr_count.to_numpy(), self.nbr.to_numpy()

    def to_arrays(self) -> CloudArrays:
        """The cloud as it is now (current positions) on the host."""
        a = self.arrays
        return CloudArrays(x=self.positions(), volume=a.volume.copy(), fixed=a.fixed.copy(), domain=a.domain.copy(),
                           layout=a.layout, meta=dict(a.meta), region=a.region)
