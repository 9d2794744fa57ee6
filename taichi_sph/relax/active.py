"""FIRE on an active set (docs/relax.md, "active"): only the nodes still far from the threshold move.

The late error of a relaxation is localised: when max |grad*1| is 1-3x the threshold, well under 10 % of the
moving nodes exceed it (docs/relax.md, "Where the error is late in a run"). Every ``active_every`` iterations
(a *global check*) grad*1 is evaluated on every node and the active set A is chosen: the moving nodes with
|grad*_i 1| > ``active_fraction`` x threshold, dilated by ``active_rings`` rings of skin-list neighbours. In
between, FIRE 2.0 (:mod:`~taichi_sph.relax.fire`, its parameters and its restart rule) runs on A alone, every
other node frozen like a fixed node, and grad*1 is evaluated only on E, the nodes whose grad*1 a move of A can
change: A and its skin-list neighbours (for r1 one ring more, since B_j of eq. 9 enters grad*_k 1 of eq. 10).

Invariant: at every iteration ``problem.g`` equals grad*1 at the current positions on every node up to
summation order (a node outside E has no moving neighbour, so its sum is the one last evaluated), hence the
statistics and the stopping rule are those of the whole cloud: the sums over the frozen nodes outside E are
kept from the last selection, those over E are recomputed. The step that reaches the threshold is confirmed
by a global evaluation. Sums are taken over fixed blocks, each serially, then added in block order on the
host: the results are bitwise reproducible (no atomics in sums).

E is evaluated by the cell walk when large, on the skin list when small (WALK_SHARE); while the sets are the whole
cloud the skin list is not rebuilt (nothing reads it), the next selection that is not the whole cloud rebuilds it.
Late in a run (E small) the skin list is rebuilt only where A moved (:mod:`~taichi_sph.relax.rebuild`) and a new
selection walks the previous E alone, which holds every moving node above the level: the same table and the same
sets as the O(N) passes give, so the same positions; only the frozen sums are updated rather than recounted.
"""

import math

import numpy as np
import taichi as ti

from taichi_sph.config import RelaxConfig
from taichi_sph.core.device import CPU_MIN_BLOCK, NONE_FOUND, copy, is_finite
from taichi_sph.operators.gradients import B_TOLERANCE, R1, table_b_matrix, table_dual_row
from taichi_sph.relax.fire import Fire, fire_node
from taichi_sph.relax.problem import Red, RelaxProblem
from taichi_sph.relax.step import Step

BLOCK = 1024            # nodes per serial partial sum (fixed: the sums do not depend on the thread count)
SPREAD = 2 * CPU_MIN_BLOCK   # iterations of the loop over blocks, so that both CPU threads get some (core/device.py)
RESELECT = 10           # iterations between selections of A from the kept grad*1 (no evaluation)
FROZEN, RING, ACTIVE, NEW, OLD = 0, 1, 2, 3, 4   # mark of a node: outside E, in E but frozen, in A, just reached,
#                                                  in the previous E (within _resurround only)
NONE = -1               # no mark: _spread passes over no listed node
SUBSET = 0.5            # a new selection walks the previous E only (serial, O(|E|)) up to |E| = SUBSET N and at most
SUBSET_NODES = 125_000  # this many nodes; above, it scans all nodes on both threads (docs/relax.md, "Exact speedups")
# a selection above this share of the moving nodes takes them all: A = E = the moving nodes, r1's B set every node,
# no rings spread. For class and r0 the whole cloud until few nodes are left costs less than sets with their skin list
# and upkeep (docs/relax.md, "active", "The whole cloud for longer"); for r1 the times were mixed
WHOLE = {"class": 0.05, "r0": 0.05, "r1": 0.5}
# active_fraction and active_rings: null. The weak R1 error follows the mean R1 defect, which a set above the threshold
# itself leaves 2x FIRE's at max 1; class's does not. r1's low level seeds most of the cloud, so its rings only
# widen A: none (docs/relax.md, "Quality of the clouds", "r1's sets without rings")
FRACTION = {"class": 1.0, "r0": 1.0, "r1": 0.2}
# ... and r1's level at most LEVEL_MAX: at threshold 1 a level of 0.2 left the weak R1 error 1.15-1.50x FIRE's from
# 22 500 nodes on, 0.1 gives 0.99-1.08x (docs/relax.md, "r1's level at threshold 1")
LEVEL_MAX = {"class": float("inf"), "r0": float("inf"), "r1": 0.1}
RINGS = {"class": 1, "r0": 1, "r1": 0}
# an E of at least this share of the nodes is evaluated by the cell walk (a rebin and the walk of E), a smaller one
# on the skin list: the break-even of the two at 10^5-10^6 nodes (docs/relax.md, "Evaluations by the cell walk")
WALK_SHARE = {"class": 0.3, "r0": 0.3, "r1": 0.15}
RADIX_BITS = 11         # the digits of the sort of the sets walked from the previous E (2^11 counts a pass)


@ti.kernel
def _seed(g: ti.types.ndarray(), fixed: ti.types.ndarray(), mark: ti.types.ndarray(), level: float):
    """mark_i = ACTIVE for a moving node with |grad*_i 1| > level, FROZEN otherwise."""
    for i in range(mark.shape[0]):
        mark[i] = FROZEN
        if fixed[i] == 0 and g[i].norm() > level:
            mark[i] = ACTIVE


@ti.kernel
def _spread(ids: ti.types.ndarray(), n_ids: int, nbr: ti.types.ndarray(), nbr_count: ti.types.ndarray(),
            fixed: ti.types.ndarray(), mark: ti.types.ndarray(), old: int, new: int, moving_only: int, inner: int):
    """One ring: a skin-list neighbour marked ``old`` of a listed node becomes ``new`` (the same value from every
    writer, so the order of the writes does not matter); listed nodes marked ``inner`` (whose neighbours are all
    listed already) are passed over."""
    for k in range(n_ids):
        i = ids[k]
        if mark[i] != inner:
            for q in range(nbr_count[i]):
                j = nbr[i, q]
                if mark[j] == old and (moving_only == 0 or fixed[j] == 0):
                    mark[j] = new


@ti.func
def _share(t, n_blocks):
    """The blocks [lo, hi) that iteration t of a loop over SPREAD iterations sums (each block whole, in order)."""
    return t * n_blocks // SPREAD, (t + 1) * n_blocks // SPREAD


@ti.kernel
def _count_blocks(mark: ti.types.ndarray(), lo: int, hi: int, new: int, counts: ti.types.ndarray()):
    """Per block of BLOCK nodes: a NEW mark becomes ``new``; counts[b] = how many have lo <= mark <= hi."""
    n = mark.shape[0]
    n_blocks = (n + BLOCK - 1) // BLOCK
    for t in range(SPREAD):
        lo_b, hi_b = _share(t, n_blocks)
        for blk in range(lo_b, hi_b):
            c = 0
            for i in range(blk * BLOCK, ti.min(n, blk * BLOCK + BLOCK)):
                if mark[i] == NEW:
                    mark[i] = new
                if lo <= mark[i] <= hi:
                    c += 1
            counts[blk] = c


@ti.kernel
def _scan(counts: ti.types.ndarray(), n_blocks: int) -> int:
    """counts[:n_blocks] -> their exclusive prefix sums (serial: one entry a block); returns the total."""
    total = 0
    ti.loop_config(serialize=True)
    for b in range(n_blocks):
        c = counts[b]
        counts[b] = total
        total += c
    return total


@ti.kernel
def _write_blocks(mark: ti.types.ndarray(), lo: int, hi: int, start: ti.types.ndarray(), ids: ti.types.ndarray()):
    """Each block's nodes with lo <= mark <= hi, in increasing order, from ids[start[b]] on."""
    n = mark.shape[0]
    n_blocks = (n + BLOCK - 1) // BLOCK
    for t in range(SPREAD):
        lo_b, hi_b = _share(t, n_blocks)
        for blk in range(lo_b, hi_b):
            k = start[blk]
            for i in range(blk * BLOCK, ti.min(n, blk * BLOCK + BLOCK)):
                if lo <= mark[i] <= hi:
                    ids[k] = i
                    k += 1


def _compact(mark, lo: int, hi: int, ids, new: int, counts) -> int:
    """ids = the nodes with lo <= mark <= hi in increasing order (blocks counted and written on both threads, their
    offsets scanned in order: the list is the same whatever the threads); a NEW mark becomes ``new``; returns how
    many. ``counts``: an int32 ndarray of one entry a block."""
    _count_blocks(mark, lo, hi, new, counts)
    n = int(_scan(counts, (mark.shape[0] + BLOCK - 1) // BLOCK))
    _write_blocks(mark, lo, hi, counts, ids)
    return n


@ti.kernel
def _grow(e_g: ti.types.ndarray(), n_g: int, act: ti.types.ndarray(), n_act: int, g: ti.types.ndarray(),
          fixed: ti.types.ndarray(), mark: ti.types.ndarray(), nbr: ti.types.ndarray(), nbr_count: ti.types.ndarray(),
          level: float, rings: int, out: ti.types.ndarray()):
    """class/r0: the frozen nodes of E above ``level`` join A with ``rings`` rings, and E grows around them, in
    one serial pass over E and the new nodes (O(|E|), deterministic order); out = [|A|, |E|, sum |g|, sum |g|^2
    of the nodes that left the frozen set]."""
    ti.loop_config(serialize=True)
    for _ in range(1):
        na, ng, s1, s2 = n_act, n_g, 0.0, 0.0
        for k in range(n_g):
            i = e_g[k]
            if mark[i] == RING and g[i].norm() > level:
                mark[i] = ACTIVE
                act[na] = i
                na += 1
        lo = n_act
        for _r in range(rings):
            hi = na
            for k in range(lo, hi):
                i = act[k]
                for q in range(nbr_count[i]):
                    j = nbr[i, q]
                    if fixed[j] == 0 and mark[j] != ACTIVE:
                        if mark[j] == FROZEN:   # it joins E: its kept value leaves the frozen sums
                            e_g[ng] = j
                            ng += 1
                            s1 += g[j].norm()
                            s2 += g[j].norm_sqr()
                        mark[j] = ACTIVE
                        act[na] = j
                        na += 1
            lo = hi
        for k in range(n_act, na):
            i = act[k]
            for q in range(nbr_count[i]):
                j = nbr[i, q]
                if fixed[j] == 0 and mark[j] == FROZEN:
                    mark[j] = RING
                    e_g[ng] = j
                    ng += 1
                    s1 += g[j].norm()
                    s2 += g[j].norm_sqr()
        out[0], out[1], out[2], out[3] = float(na), float(ng), s1, s2


@ti.func
def _join(j, mark: ti.template(), fixed: ti.template(), g: ti.template(), to, r1, ids: ti.template(), n, s1, s2):
    """Node j, still unmarked (FROZEN or OLD), becomes ``to`` and is appended to ids; a moving node that was
    outside the previous E adds to the sums of the nodes leaving the frozen set."""
    if (mark[j] == FROZEN or mark[j] == OLD) and (fixed[j] == 0 or r1):
        if mark[j] == FROZEN and fixed[j] == 0:
            s1 += g[j].norm()
            s2 += g[j].norm_sqr()
        mark[j] = to
        ids[n] = j
        n += 1
    return n, s1, s2


@ti.func
def _sort_ids(ids: ti.template(), n, tmp: ti.template(), counts: ti.template()):
    """ids[:n] (distinct node ids) in increasing order: a serial LSD radix sort, RADIX_BITS a digit (tmp[:n] and
    counts[:2^RADIX_BITS] scratch)."""
    size = ti.static(1 << RADIX_BITS)
    top = ids.shape[0] - 1          # the largest id there can be
    shift = 0
    while n > 1 and (top >> shift) > 0:
        for d in range(size):
            counts[d] = 0
        for k in range(n):
            counts[(ids[k] >> shift) & (size - 1)] += 1
        total = 0
        for d in range(size):
            c = counts[d]
            counts[d] = total
            total += c
        for k in range(n):
            d = (ids[k] >> shift) & (size - 1)
            tmp[counts[d]] = ids[k]
            counts[d] += 1
        for k in range(n):
            ids[k] = tmp[k]
        shift += RADIX_BITS


@ti.kernel
def _resurround(old: ti.types.ndarray(), n_old: int, act: ti.types.ndarray(), n_act: int, e_b: ti.types.ndarray(),
                e_g: ti.types.ndarray(), g: ti.types.ndarray(), v: ti.types.ndarray(), fixed: ti.types.ndarray(),
                mark: ti.types.ndarray(), nbr: ti.types.ndarray(), nbr_count: ti.types.ndarray(), level: float,
                rings: int, reseed: int, r1: int, out: ti.types.ndarray(), counts: ti.types.ndarray(),
                dim: ti.template()):
    """The sets of :meth:`Active._select` (``reseed``) or :meth:`Active._surround` from the previous E = e_g[:n_old]
    alone, which holds every moving node above the level (outside E no value changed since it was at most the level),
    in one serial pass over the old and new sets (O(|E|), deterministic), the lists then sorted as the O(N)
    compactions give them (``old`` and ``counts`` scratch); v = 0 off the new A.
    out = [|A|, |B set|, |E|, sum |g|, sum |g|^2 of the nodes entering E, the same of those leaving, their max]."""
    ti.loop_config(serialize=True)
    for _ in range(1):
        for k in range(n_old):
            old[k] = e_g[k]
        for k in range(n_old):
            i = old[k]
            if reseed or mark[i] != ACTIVE:
                mark[i] = OLD
        na, s1, s2 = n_act, 0.0, 0.0
        if reseed:
            na = 0
            for k in range(n_old):
                i = old[k]
                if fixed[i] == 0 and g[i].norm() > level:
                    mark[i] = ACTIVE
                    act[na] = i
                    na += 1
            lo = 0
            for _r in range(rings):
                hi = na
                for k in range(lo, hi):
                    i = act[k]
                    for q in range(nbr_count[i]):
                        na, s1, s2 = _join(nbr[i, q], mark, fixed, g, ACTIVE, 0, act, na, s1, s2)
                lo = hi
        for k in range(na):
            e_b[k] = act[k]
        nb = na
        for k in range(na):
            i = act[k]
            for q in range(nbr_count[i]):
                nb, s1, s2 = _join(nbr[i, q], mark, fixed, g, RING, r1, e_b, nb, s1, s2)
        for k in range(nb):
            e_g[k] = e_b[k]
        ng = nb
        if r1:   # B_j of a neighbour of A changes, and with it grad*_k 1 of j's neighbours k
            for k in range(na, nb):   # A's neighbours are all in the B set already
                i = e_b[k]
                for q in range(nbr_count[i]):
                    ng, s1, s2 = _join(nbr[i, q], mark, fixed, g, RING, 1, e_g, ng, s1, s2)
        l1, l2, lmax = 0.0, 0.0, 0.0
        for k in range(n_old):
            i = old[k]
            if mark[i] == OLD:
                mark[i] = FROZEN
                if fixed[i] == 0:
                    l1 += g[i].norm()
                    l2 += g[i].norm_sqr()
                    lmax = ti.max(lmax, g[i].norm())
            if mark[i] != ACTIVE:
                v[i] = ti.Vector.zero(float, dim)
        if reseed:
            _sort_ids(act, na, old, counts)
        _sort_ids(e_b, nb, old, counts)
        _sort_ids(e_g, ng, old, counts)
        out[0], out[1], out[2], out[3], out[4] = float(na), float(nb), float(ng), s1, s2
        out[5], out[6], out[7] = l1, l2, lmax


@ti.kernel
def _count_above(ids: ti.types.ndarray(), n_ids: int, g: ti.types.ndarray(), fixed: ti.types.ndarray(),
                 level: float) -> int:
    """How many listed moving nodes have |grad*_i 1| > level."""
    n = 0
    for k in range(n_ids):
        i = ids[k]
        if fixed[i] == 0 and g[i].norm() > level:
            n += 1
    return n


@ti.kernel
def _whole(fixed: ti.types.ndarray(), mark: ti.types.ndarray(), act: ti.types.ndarray(), e_b: ti.types.ndarray(),
           e_g: ti.types.ndarray()) -> int:
    """The sets of the whole cloud: A = E = the moving nodes (increasing order), r1's B set every node; returns |A|."""
    n = 0
    ti.loop_config(serialize=True)
    for i in range(mark.shape[0]):
        e_b[i] = i
        mark[i] = FROZEN
        if fixed[i] == 0:
            mark[i] = ACTIVE
            act[n] = i
            e_g[n] = i
            n += 1
    return n


@ti.kernel
def _b_on(ids: ti.types.ndarray(), n_ids: int, x: ti.types.ndarray(), volume: ti.types.ndarray(),
          nbr: ti.types.ndarray(), nbr_count: ti.types.ndarray(), b: ti.types.ndarray(), bad: ti.types.ndarray(),
          h: float, sig: float, tol: float, kid: ti.template(), dim: ti.template()):
    """B_i of eq. 9 on the listed nodes (the sums of gradients.table_b_matrices, the same guard)."""
    for k in range(n_ids):
        table_b_matrix(ids[k], x, volume, nbr, nbr_count, b, bad, h, sig, tol, kid, dim)


@ti.kernel
def _dual_one_on(ids: ti.types.ndarray(), n_ids: int, x: ti.types.ndarray(), volume: ti.types.ndarray(),
                 nbr: ti.types.ndarray(), nbr_count: ti.types.ndarray(), b: ti.types.ndarray(),
                 out: ti.types.ndarray(), h: float, sig: float, gid: ti.template(), kid: ti.template(),
                 dim: ti.template()):
    """grad*_i 1 (eq. 5, 7, 10 with g = 1) on the listed nodes, summed in skin-list order
    (gradients.table_dual_row)."""
    for k in range(n_ids):
        i = ids[k]
        out[i] = table_dual_row(i, out, x, volume, nbr, nbr_count, b, h, sig, gid, kid, dim, True)


@ti.kernel
def _block_sums(ids: ti.types.ndarray(), n_ids: int, use_ids: int, lo: int, hi: int, g: ti.types.ndarray(),
                x: ti.types.ndarray(), v: ti.types.ndarray(), fixed: ti.types.ndarray(), mark: ti.types.ndarray(),
                part: ti.types.ndarray(), bad: ti.types.ndarray(), flags: ti.types.ndarray()):
    """Per block of BLOCK nodes (the listed ones, or all with lo <= mark <= hi), summed serially:
    part[b] = [sum |g|, sum |g|^2, max |g|, then over A: sum g.v, sum |v|^2, sum |g|^2, first non-finite node,
    max |g| over the frozen nodes of E]; flags = r1's guard flags (bad) read in the same launch."""
    flags[0], flags[1] = bad[0], bad[1]
    n = mark.shape[0]
    if use_ids:
        n = n_ids
    n_blocks = (n + BLOCK - 1) // BLOCK
    for t in range(SPREAD):
        lo_b, hi_b = _share(t, n_blocks)
        for blk in range(lo_b, hi_b):
            s1, s2, smax, gv, vv, ff, first, rmax = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, NONE_FOUND, 0.0
            for k in range(blk * BLOCK, ti.min(n, blk * BLOCK + BLOCK)):
                i = k
                if use_ids:
                    i = ids[k]
                if fixed[i] == 0 and (use_ids or lo <= mark[i] <= hi):
                    gi = g[i]
                    q = gi.norm_sqr()
                    if not (is_finite(q) and is_finite(x[i].norm_sqr())):
                        first = ti.min(first, float(i))
                    else:
                        s = ti.sqrt(q)
                        s1 += s
                        s2 += q
                        smax = ti.max(smax, s)
                        if mark[i] == ACTIVE:
                            gv += gi.dot(v[i])
                            vv += v[i].norm_sqr()
                            ff += q
                        elif mark[i] == RING:
                            rmax = ti.max(rmax, s)
            part[blk, 0], part[blk, 1], part[blk, 2], part[blk, 3] = s1, s2, smax, gv
            part[blk, 4], part[blk, 5], part[blk, 6], part[blk, 7] = vv, ff, first, rmax


@ti.kernel
def _fire_step_on(ids: ti.types.ndarray(), n_ids: int, x: ti.types.ndarray(), v: ti.types.ndarray(),
                  g: ti.types.ndarray(), box: ti.types.ndarray(), x_build: ti.types.ndarray(), dt: float, mix: float,
                  ratio: float, back: float, max_move: float, dim: ti.template()) -> float:
    """FIRE's step (fire.fire_node) on the listed (active) nodes only; returns their max |x - x_build|^2."""
    d2 = 0.0
    for k in range(n_ids):
        ti.atomic_max(d2, fire_node(ids[k], x, v, g, box, x_build, dt, mix, ratio, back, max_move, dim))
    return d2


@ti.kernel
def _freeze(mark: ti.types.ndarray(), v: ti.types.ndarray(), dim: ti.template()):
    """v_i = 0 off the active set (a frozen node has no velocity)."""
    for i in range(mark.shape[0]):
        if mark[i] != ACTIVE:
            v[i] = ti.Vector.zero(float, dim)


@ti.kernel
def _unmark_ring(mark: ti.types.ndarray()):
    """Every mark but ACTIVE back to FROZEN."""
    for i in range(mark.shape[0]):
        if mark[i] != ACTIVE:
            mark[i] = FROZEN


@ti.kernel
def _mark_sets(act: ti.types.ndarray(), n_act: int, e_g: ti.types.ndarray(), n_g: int, mark: ti.types.ndarray()):
    """mark = ACTIVE on A, RING on the rest of E, FROZEN elsewhere (a checkpoint's sets)."""
    for i in range(mark.shape[0]):
        mark[i] = FROZEN
    for k in range(n_g):
        mark[e_g[k]] = RING
    for k in range(n_act):
        mark[act[k]] = ACTIVE


@ti.kernel
def _drift(a: ti.types.ndarray(), b: ti.types.ndarray(), fixed: ti.types.ndarray(), mark: ti.types.ndarray()) -> float:
    """max over the moving nodes outside E of |a_i - b_i| (their kept grad*1 against a new evaluation)."""
    d = 0.0
    for i in range(a.shape[0]):
        if fixed[i] == 0 and mark[i] == FROZEN:
            ti.atomic_max(d, (a[i] - b[i]).norm())
    return d


class Active(Fire):
    """FIRE 2.0 on the active set; a global check every ``active_every`` iterations and at the threshold."""

    def __init__(self, problem: RelaxProblem, config: RelaxConfig, lam, red: np.ndarray):
        super().__init__(problem, config, lam, red)
        c, n = problem.cloud, problem.cloud.n
        self.threshold = float(config.threshold)   # of the max norm (RelaxConfig refuses another with active)
        if config.active_fraction is None:
            self.level = min(FRACTION[config.gradient] * float(config.threshold), LEVEL_MAX[config.gradient])
        else:
            self.level = config.active_fraction * float(config.threshold)
        self.rings = RINGS[config.gradient] if config.active_rings is None else config.active_rings
        self.every = config.active_every
        self.whole_until = config.active_whole_until   # the whole cloud moves while the max is above this
        self.mark = ti.ndarray(ti.i32, shape=n)
        self.act = ti.ndarray(ti.i32, shape=n)     # A: increasing node order after a selection, growths appended
        self.e_b = ti.ndarray(ti.i32, shape=n)     # r1: the nodes whose B changes (A and its neighbours, fixed too)
        self.e_g = ti.ndarray(ti.i32, shape=n)     # E: the nodes whose grad*1 changes
        # small results the host reads every iteration: numpy arrays that the kernels write (a launch is cheaper than
        # an ndarray's to_numpy; docs/relax.md, "The host's share")
        self.part = np.zeros(((n + BLOCK - 1) // BLOCK, 8), dtype=c.real)
        self.flags = np.zeros(2, dtype=np.int32)   # r1's guard flags at the last _sums
        self.blocks = ti.ndarray(ti.i32, shape=(n + BLOCK - 1) // BLOCK)   # per-block counts of _compact
        self.n_act = self.n_b = self.n_g = 0
        self.grown = np.zeros(8, dtype=c.real)
        self.old_e = ti.ndarray(ti.i32, shape=n)   # the previous E while the sets are walked from it
        self.radix = ti.ndarray(ti.i32, shape=1 << RADIX_BITS)   # the counts of _sort_ids
        self.added = 0                             # incremental growths of A between global checks
        self.frozen = np.zeros(3)                  # sum |g|, sum |g|^2, max |g| over the moving nodes outside E
        self.last_check = 0                        # iteration of the last global check
        self.checks = 1                            # global evaluations (the initial one included)
        self.drift = 0.0                           # largest |g kept - g re-evaluated| seen at a global check
        self.active_sizes = []                     # [iteration, |A|, |E|] at each selection
        self.whole = False                         # A = E = every moving node (WHOLE)
        self.builds_seen = problem.nl.builds
        self.kept = True                           # r1: B and s1 current on every node (problem.evaluate's)
        self._select(0, everywhere=True, top=float(red[Red.MAX]))
        self.red = self._combine(self._sums(self.e_g, self.n_g, 0, 0, True), 0)   # |F|^2 over A, not the cloud

    # -- the sets

    def _select(self, it: int, everywhere: bool = False, top: float = math.inf) -> None:
        """A from the current (exact) grad*1, then E; FIRE's velocity is zeroed off A (``everywhere``: from all N
        nodes, as after a global evaluation; otherwise from the previous E when it is small). ``top``: the cloud's
        max |grad*1|; above ``active_whole_until`` the sets are the whole cloud."""
        p, c = self.p, self.p.cloud
        small = not everywhere and self._walk_previous()   # every node above the level is in E
        if small:
            above = int(_count_above(self.e_g, self.n_g, p.g, c.fixed, self.level))
        else:
            _seed(p.g, c.fixed, self.mark, self.level)
            self.n_act = above = _compact(self.mark, ACTIVE, ACTIVE, self.act, ACTIVE, self.blocks)
        hold = self.whole_until is not None and top > self.whole_until
        self.whole = hold or above > WHOLE[p.gradient] * p.n_moving
        if self.whole:   # most of the cloud moves: its sets are the whole cloud, without the O(N |A| K) rings
            self._take_whole()
        elif small:
            self._resurround(True)
        else:
            nl = p.neighbours()
            for _ in range(self.rings):
                _spread(self.act, self.n_act, nl.nbr, nl.nbr_count, c.fixed, self.mark, FROZEN, NEW, 1, NONE)
                self.n_act = _compact(self.mark, ACTIVE, ACTIVE, self.act, ACTIVE, self.blocks)
            _freeze(self.mark, p.v, c.dim)
            self._surround(everywhere=True)
        self.active_sizes.append([it, self.n_act, self.n_g])

    def _walk_previous(self) -> bool:
        """Whether new sets are walked from the previous E (small enough) rather than from all nodes."""
        return self.n_g <= min(SUBSET * self.p.cloud.n, SUBSET_NODES)

    def _take_whole(self) -> None:
        """A = E = every moving node (velocities kept: a frozen node's is zero), r1's B set every node."""
        p, c = self.p, self.p.cloud
        self.n_act = self.n_g = _whole(c.fixed, self.mark, self.act, self.e_b, self.e_g)
        self.n_b = c.n
        self.frozen = np.zeros(3)
        self.builds_seen = p.nl.builds

    def _resurround(self, reseed: bool) -> bool:
        """:func:`_resurround` when E is small (the frozen sums updated by the nodes leaving and entering E, the frozen
        max kept an upper bound); False otherwise."""
        p, c = self.p, self.p.cloud
        if not self._walk_previous():
            return False
        nl = p.neighbours()
        _resurround(self.old_e, self.n_g, self.act, self.n_act, self.e_b, self.e_g, p.g, p.v, c.fixed, self.mark,
                    nl.nbr, nl.nbr_count, self.level, self.rings, int(reseed), int(p.gid == R1), self.grown,
                    self.radix, c.dim)
        na, nb, ng, s1, s2, l1, l2, lmax = self.grown.astype(np.float64)
        self.n_act, self.n_b, self.n_g = int(na), int(nb), int(ng)
        self.frozen = np.array([self.frozen[0] - s1 + l1, self.frozen[1] - s2 + l2, max(self.frozen[2], lmax)])
        self.builds_seen = p.nl.builds
        return True

    def _surround(self, everywhere: bool = False) -> None:
        """E (and r1's B set) from A on the current skin list; the frozen sums outside E (``everywhere``: by O(N)
        passes, as after a selection from all nodes)."""
        p, c = self.p, self.p.cloud
        if self.whole:   # E is every moving node whatever the list
            self.builds_seen = p.nl.builds
            return
        if not everywhere and self._resurround(False):
            return
        nl = p.neighbours()
        _unmark_ring(self.mark)
        _spread(self.act, self.n_act, nl.nbr, nl.nbr_count, c.fixed, self.mark, FROZEN, NEW, int(p.gid != R1), NONE)
        self.n_b = _compact(self.mark, RING, ACTIVE, self.e_b, RING, self.blocks)
        if p.gid == R1:   # B_j of a neighbour of A changes, and with it grad*_k 1 of j's neighbours k
            # A's neighbours (fixed ones too) are all in the B set already: spread from its ring alone
            _spread(self.e_b, self.n_b, nl.nbr, nl.nbr_count, c.fixed, self.mark, FROZEN, NEW, 0, ACTIVE)
        self.n_g = _compact(self.mark, RING, ACTIVE, self.e_g, RING, self.blocks)
        part = self._sums(self.e_g, 0, FROZEN, FROZEN, False)
        self.frozen = np.array([part[:, 0].sum(), part[:, 1].sum(), part[:, 2].max(initial=0.0)])
        self.builds_seen = p.nl.builds

    def _add(self, it: int, largest: float) -> None:
        """The frozen nodes of E above the level join A (class/r0: :func:`_grow`, O(|E|); r1: a new selection)."""
        p, c = self.p, self.p.cloud
        if p.gid == R1:
            self._select(it, top=largest)
            return
        nl = p.neighbours()
        _grow(self.e_g, self.n_g, self.act, self.n_act, p.g, c.fixed, self.mark, nl.nbr, nl.nbr_count,
              self.level, self.rings, self.grown)
        na, ng, s1, s2 = self.grown[:4].astype(np.float64)
        self.n_act, self.n_g = int(na), int(ng)
        self.frozen = np.array([self.frozen[0] - s1, self.frozen[1] - s2, self.frozen[2]])
        if self.frozen[2] >= largest:   # the kept frozen max may have left the frozen set: recount (O(N), rare)
            part = self._sums(self.e_g, 0, FROZEN, FROZEN, False)
            self.frozen = np.array([part[:, 0].sum(), part[:, 1].sum(), part[:, 2].max(initial=0.0)])
        self.added += 1

    def _sums(self, ids, n_ids: int, lo: int, hi: int, use_ids: bool) -> np.ndarray:
        """The block partial sums of :func:`_block_sums` (host array, one row per block used)."""
        p, c = self.p, self.p.cloud
        _block_sums(ids, n_ids, int(use_ids), lo, hi, p.g, c.x, p.v, c.fixed, self.mark, self.part, p.bad, self.flags)
        n = n_ids if use_ids else c.n
        return self.part[:(n + BLOCK - 1) // BLOCK].astype(np.float64)

    # -- evaluations

    def _evaluate_subset(self, it: int) -> np.ndarray:
        """grad*1 on E only; the reductions [s1, s2, max, g.v, |v|^2, |g|^2 over A, first bad] of the whole cloud.

        A large E is walked by cells (a rebin, then the walk over the listed nodes), a small one on the skin list
        (WALK_SHARE); r1's B set and s1 are walked on the B set when the others' are current, on every node
        otherwise."""
        p, c = self.p, self.p.cloud
        r1 = p.gid == R1
        if r1:
            p.reset_bad()
        walk = self.n_g >= WALK_SHARE[p.gradient] * c.n
        n_b = c.n if walk and not self.kept else self.n_b     # a walk after a skin-list one takes B everywhere
        p.equivalent += (0.5 * (n_b + self.n_g) if r1 else self.n_g) / c.n
        if walk:
            p.rebin()
            if r1:
                if self.kept:
                    p.walk.b_matrices(self.e_b, self.n_b)
                else:
                    p.walk.b_matrices()
                    self.kept = True
            p.walk.dual_one(p.g, self.e_g, self.n_g)
        else:
            nl = p.neighbours()
            if r1:
                _b_on(self.e_b, self.n_b, c.x, c.volume, nl.nbr, nl.nbr_count, p.b, p.bad, c.h, c.sigma, B_TOLERANCE,
                      c.kid, c.dim)
                self.kept = False   # s1 of eq. 10 was not updated on the B set
            _dual_one_on(self.e_g, self.n_g, c.x, c.volume, nl.nbr, nl.nbr_count, p.b, p.g, c.h, c.sigma, p.gid,
                         c.kid, c.dim)
        p.evaluations += 1
        part = self._sums(self.e_g, self.n_g, 0, 0, True)
        return self._combine(part, it)

    def _combine(self, part: np.ndarray, it: int) -> np.ndarray:
        """Totals of E's partial sums and the frozen ones; raises RunError on a non-finite value (problem.check)."""
        p = self.p
        first = part[:, 6].min(initial=NONE_FOUND)
        bad = self.flags if p.gid == R1 else np.zeros(2)
        red = np.array([part[:, 0].sum() + self.frozen[0], part[:, 1].sum() + self.frozen[1],
                        max(part[:, 2].max(initial=0.0), self.frozen[2]), part[:, 3].sum(), part[:, 4].sum(),
                        first, float(bad[0]), float(bad[1]), part[:, 5].sum(), part[:, 7].max(initial=0.0)])
        p.check(red, it)
        return red

    def _global_check(self, it: int) -> np.ndarray:
        """grad*1 on every node (the drift of the kept values recorded), a new A and E, the reductions."""
        p = self.p
        full = p.evaluate(p.g_alt)
        self.kept = True
        p.check(full, it)
        self.drift = max(self.drift, float(_drift(p.g_alt, p.g, p.cloud.fixed, self.mark)))
        copy(p.g, p.g_alt)
        self.checks += 1
        self.last_check = it
        self._select(it, everywhere=True, top=float(full[Red.MAX]))
        return self._combine(self._sums(self.e_g, self.n_g, 0, 0, True), it)

    # -- the method

    def details(self) -> dict:
        """Global checks, the largest drift of a kept grad*1 (summation order after a rebuild), [it, |A|, |E|]."""
        return {"global_checks": self.checks, "growths": self.added, "drift": self.drift,
                "active_sizes": self.active_sizes}

    def state_dict(self) -> dict:
        d = super().state_dict()
        d.update(active=self.act.to_numpy()[:self.n_act].tolist(), evaluated=self.e_g.to_numpy()[:self.n_g].tolist(),
                 frozen=self.frozen.tolist(), last_check=self.last_check, checks=self.checks, added=self.added,
                 drift=self.drift, active_sizes=self.active_sizes, whole=self.whole, kept=self.kept)
        return d

    def load_state_dict(self, d: dict) -> None:
        super().load_state_dict(d)
        p, c = self.p, self.p.cloud
        for name, key in (("act", "active"), ("e_g", "evaluated")):   # the lists in their saved order
            ids = np.asarray(d[key], dtype=np.int32)
            buf = np.zeros(c.n, dtype=np.int32)
            buf[:len(ids)] = ids
            getattr(self, name).from_numpy(buf)
        self.n_act, self.n_g = len(d["active"]), len(d["evaluated"])
        self.whole = bool(d.get("whole", False))
        self.kept = bool(d.get("kept", False))
        if self.whole:
            self._take_whole()
        else:
            _mark_sets(self.act, self.n_act, self.e_g, self.n_g, self.mark)
            if p.gid == R1:
                self._surround()   # sorted lists, the frozen sums of kept values: as the run had them
        self.frozen = np.asarray(d["frozen"], dtype=np.float64)
        self.builds_seen = p.nl.builds
        self.last_check, self.checks, self.drift = int(d["last_check"]), int(d["checks"]), float(d["drift"])
        self.added = int(d["added"])
        self.active_sizes = [list(r) for r in d["active_sizes"]]

    def step(self, it: int, stats: dict) -> Step:
        p, c, red = self.p, self.p.cloud, self.red
        power = -red[Red.GV]
        vv, ff = red[Red.VV], red[Red.ACTIVE_SQUARES]
        back, ratio = self.control(it, power, vv, ff)
        dt = self.dt
        d2 = _fire_step_on(self.act, self.n_act, c.x, p.v, p.g, p.box, p.nl.x_build, dt, self.mix, ratio, back,
                           self.cap, c.dim)
        if c.sdf is not None:   # only A moved (every node at the start: a node may begin within the margin)
            d2 = p.keep_inside(*((self.act, self.n_act) if it > 0 else ()))[0]
        self.dt_prev = dt
        p.ensure_list(d2, partial=True)
        if not self.whole:   # E holds A's skin-list neighbours: the list must be current (the whole cloud needs none)
            p.neighbours()
        if p.nl.builds != self.builds_seen:   # new neighbours of A: E grows with them
            self._surround()
        if it + 1 - self.last_check >= self.every:
            red = self._global_check(it + 1)
        else:
            red = self._evaluate_subset(it + 1)
            if (it + 1 - self.last_check) % RESELECT == 0:   # A shrinks too: from the kept (exact) grad*1
                self._select(it + 1, top=float(red[Red.MAX]))
                red = self._combine(self._sums(self.e_g, self.n_g, 0, 0, True), it + 1)
            elif red[Red.RISEN] > self.level:   # a frozen neighbour of A rose above the level: it must move too
                self._add(it + 1, float(red[Red.MAX]))
                red = self._combine(self._sums(self.e_g, self.n_g, 0, 0, True), it + 1)
            if red[Red.MAX] <= self.threshold:   # confirm the threshold on the whole cloud
                red = self._global_check(it + 1)
        self.red = red
        return Step(p.stats(red), dt / c.h)
