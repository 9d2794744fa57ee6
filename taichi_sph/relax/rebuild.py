"""The skin list rebuilt only where it can have changed (docs/relax.md, "active").

When few nodes S moved since the last build (an active set late in a run), only the rows of S and of the nodes
within R + skin of a node of S, at its build or its current position, can differ from those of a full rebuild;
every other row holds the same neighbours in the same cell order. The moved nodes are found by one O(N) pass,
the grid is rebinned (O(N), a tenth of a build) and those rows alone are searched again: the table is the one a
full rebuild gives, entry for entry (a run is bitwise the same with either).
"""

import time

import numpy as np
import taichi as ti

from taichi_sph.core.grid import GridParams, search_row

FULL_FRACTION = 0.5     # rows to search (a fraction of N) above which a full build is cheaper


@ti.func
def _has_moved(x: ti.template(), x_build: ti.template(), i):
    """Whether node i is away from where the list was built."""
    return (x[i] != x_build[i]).any()


@ti.kernel
def _moved(x: ti.types.ndarray(), x_build: ti.types.ndarray(), flag: ti.types.ndarray(), ids: ti.types.ndarray(),
           count: ti.types.ndarray()):
    """ids[:count] = the nodes with x != x_build (any order: each row is searched on its own), flagged."""
    for i in range(x.shape[0]):
        if _has_moved(x, x_build, i):
            flag[i] = 1
            ids[ti.atomic_add(count[0], 1)] = i


@ti.kernel
def _count_moved(x: ti.types.ndarray(), x_build: ti.types.ndarray()) -> ti.i32:
    """How many nodes have x != x_build (a reduction: cheaper than :func:`_moved`'s shared counter when most moved)."""
    n = 0
    for i in range(x.shape[0]):
        if _has_moved(x, x_build, i):
            n += 1
    return n


@ti.kernel
def _mark_rows(moved: ti.types.ndarray(), n_moved: int, nbr: ti.types.ndarray(), nbr_count: ti.types.ndarray(),
               flag: ti.types.ndarray(), ids: ti.types.ndarray(), count: ti.types.ndarray()):
    """Append to ids the unflagged skin-list neighbours of the moved nodes (each once: an atomic test-and-set)."""
    for k in range(n_moved):
        i = moved[k]
        for q in range(nbr_count[i]):
            j = nbr[i, q]
            if ti.atomic_or(flag[j], 1) == 0:
                ids[ti.atomic_add(count[0], 1)] = j


@ti.kernel
def _search_rows_on(ids: ti.types.ndarray(), lo: int, hi: int, x: ti.types.ndarray(), xs: ti.types.ndarray(),
                    sorted_ids: ti.types.ndarray(), cell_start: ti.types.ndarray(), grid: GridParams,
                    nbr: ti.types.ndarray(), nbr_count: ti.types.ndarray(), dim: ti.template(),
                    reach: ti.template(), style: ti.template()) -> ti.i32:
    """grid.search_row on the nodes ids[lo:hi]; returns their largest count."""
    most = 0
    for k in range(lo, hi):
        i = ids[k]
        search_row(i, x, xs, sorted_ids, cell_start, grid, nbr, nbr_count, dim, reach, style)
        ti.atomic_max(most, nbr_count[i])
    return most


@ti.kernel
def _settle(ids: ti.types.ndarray(), n_ids: int, n_moved: int, x: ti.types.ndarray(), x_build: ti.types.ndarray(),
            flag: ti.types.ndarray()):
    """x_build = x on the moved nodes (the first n_moved of ids); the flags of every listed node cleared."""
    for k in range(n_ids):
        i = ids[k]
        if k < n_moved:
            x_build[i] = x[i]
        flag[i] = 0


class PartialRebuild:
    """Scratch arrays of the partial rebuild of one :class:`~taichi_sph.core.grid.SkinList`."""

    def __init__(self, nl):
        self.nl = nl
        n = nl.cloud.n
        self.flag = ti.ndarray(ti.i32, shape=n)
        self.flag.fill(0)
        self.ids = ti.ndarray(ti.i32, shape=n)
        self.count = ti.ndarray(ti.i32, shape=1)
        self.partial = 0            # partial rebuilds done (counted in nl.builds too)

    def _count(self) -> int:
        return int(self.count.to_numpy()[0])

    def _full(self, t0: float) -> None:
        self.nl.time += time.perf_counter() - t0     # the marking, then the build's own time
        self.nl.build()

    def build(self) -> None:
        """Rebuild nl: the rows that can have changed when few nodes moved, the whole table otherwise."""
        nl, c = self.nl, self.nl.cloud
        t0 = time.perf_counter()
        limit = FULL_FRACTION * c.n
        if _count_moved(c.x, nl.x_build) > limit:   # most moved (a whole-cloud phase): no lists, no flags
            self._full(t0)
            return
        self.count.fill(0)
        _moved(c.x, nl.x_build, self.flag, self.ids, self.count)
        n_moved = self._count()
        _mark_rows(self.ids, n_moved, nl.nbr, nl.nbr_count, self.flag, self.ids, self.count)   # old rows
        n_old = self._count()
        if n_old > limit:
            _settle(self.ids, n_old, 0, c.x, nl.x_build, self.flag)
            self._full(t0)
            return
        g = nl.grid
        g.bin(c.x, c.volume)
        most = _search_rows_on(self.ids, 0, n_moved, c.x, g.xs, g.sorted, g.cell_start, g.params, nl.nbr,
                               nl.nbr_count, g.dim, g.reach, g.style)
        if most < nl.nbr.shape[1]:
            _mark_rows(self.ids, n_moved, nl.nbr, nl.nbr_count, self.flag, self.ids, self.count)   # new rows
            n_all = self._count()
            most = max(most, _search_rows_on(self.ids, n_moved, n_all, c.x, g.xs, g.sorted, g.cell_start,
                                             g.params, nl.nbr, nl.nbr_count, g.dim, g.reach, g.style))
        else:
            n_all = self._count()
        _settle(self.ids, n_all, n_moved, c.x, nl.x_build, self.flag)
        if most >= nl.nbr.shape[1] or n_all > limit:   # a row outgrew the table, or too many rows: a full build
            self._full(t0)
            return
        nl.builds += 1
        self.partial += 1
        nl.time += time.perf_counter() - t0


__all__ = ["PartialRebuild"]
