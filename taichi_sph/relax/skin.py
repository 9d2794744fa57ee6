"""The neighbour list with a skin that relaxation uses: neighbours within R + skin, rebuilt only when a node
has moved more than skin/2 since the last build."""

import math
import time

import numpy as np
import taichi as ti

from taichi_sph.core.cloud import MAX_NEIGHBOUR_BYTES, Cloud, _bin, _scan_scatter, _search
from taichi_sph.errors import RunError


@ti.kernel
def _copy_all(src: ti.types.ndarray(), dst: ti.types.ndarray()):
    for i in range(src.shape[0]):
        dst[i] = src[i]


class SkinList:
    """Neighbours within R + skin on the cloud's cell grid; valid while every node stays within skin/2 of x_build."""

    def __init__(self, cloud: Cloud, skin: float):
        self.cloud, self.skin = cloud, float(skin)
        self.radius = cloud.radius + self.skin
        n, dim = cloud.n, cloud.dim
        # own grid of cells >= R + skin (as Cloud._setup_grid does for R), so one ring of cells holds every neighbour
        x = cloud.arrays.x
        lo = np.minimum(x.min(axis=0), cloud.arrays.domain[0])
        hi = np.maximum(x.max(axis=0), cloud.arrays.domain[1])
        cell = self.radius
        extent = hi - lo + 2 * cell
        cell = max(cell, float((np.prod(extent) / max(8 * n, 1 << 16)) ** (1.0 / dim)))
        self.cell = cell
        self.reach = max(1, math.ceil(self.radius / cell - 1e-12))
        gn = np.maximum(1, np.ceil(extent / cell).astype(np.int32))
        self._glo = ti.ndarray(cloud.ti_real, shape=dim)
        self._glo.from_numpy((lo - cell).astype(cloud.real))
        self._gn = ti.ndarray(ti.i32, shape=dim)
        self._gn.from_numpy(gn.astype(np.int32))
        ncells = int(np.prod(gn.astype(np.int64)))
        self._cell_of = ti.ndarray(ti.i32, shape=n)
        self._cell_count = ti.ndarray(ti.i32, shape=ncells)
        self._cell_start = ti.ndarray(ti.i32, shape=ncells + 1)
        self._sorted = ti.ndarray(ti.i32, shape=n)
        self._stats = ti.ndarray(ti.i32, shape=3)
        grow = (self.radius / cloud.radius) ** dim
        self.nbr = ti.ndarray(ti.i32, shape=(n, int(cloud.capacity * grow) + 4))
        self.nbr_count = ti.ndarray(ti.i32, shape=n)
        self.x_build = ti.ndarray(ti.types.vector(dim, cloud.ti_real), shape=n)
        self.builds = 0
        self.time = 0.0

    def build(self) -> None:
        """Rebin the current positions and fill the table (grown if some node overflows it)."""
        t0 = time.perf_counter()
        c = self.cloud
        self._cell_count.fill(0)
        self._cell_start.fill(0)
        inv = 1.0 / self.cell
        _bin(c.x, self._glo, inv, self._gn, self._cell_of, self._cell_count, c.dim)
        _scan_scatter(self._cell_count, self._cell_start, self._cell_of, self._sorted)
        while True:
            self._stats.from_numpy(np.array([0, 0, c.n], np.int32))
            _search(c.x, self._glo, inv, self._gn, self._cell_start, self._sorted, self.radius ** 2,
                    self.nbr, self.nbr_count, self._stats, c.dim, self.reach)
            most = int(self._stats.to_numpy()[0])
            if most <= self.nbr.shape[1]:
                break
            if most * c.n * 4 > MAX_NEIGHBOUR_BYTES:
                raise RunError(f"relax: node neighbourhoods hold up to {most} nodes; the neighbour list would need "
                               f"{most * c.n * 4 / 2**30:.1f} GiB (nodes clustered)")
            self.nbr = ti.ndarray(ti.i32, shape=(c.n, int(most * 1.25) + 4))
        _copy_all(c.x, self.x_build)
        self.builds += 1
        self.time += time.perf_counter() - t0
