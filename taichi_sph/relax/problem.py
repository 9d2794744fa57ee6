"""The relaxation problem (section 2.6): grad*_i 1 of the moving nodes, its norms, V and checks.

A :class:`RelaxProblem` holds the device buffers of one relaxation. It evaluates grad*1 on every node by the
cell-row walk of a fresh rebin (:class:`~taichi_sph.operators.gradients.CellWalk`), and keeps a skin list (radius
R + skin, rebuilt only when a node has moved more than skin/2; kernel sums over the extra pairs add exact zeros)
for V, the active sets and the evaluations of small subsets. The methods (``descent``, ``fire``) move ``cloud.x``
and call back here; nothing in this module knows which method runs.
"""

import math
from enum import IntEnum

import numpy as np
import taichi as ti

from taichi_sph.core.cloud import Cloud
from taichi_sph.core.device import NONE_FOUND, copy, copy_moving, is_finite, norm_stats, power_iteration, random_unit
from taichi_sph.core.kernels import w
from taichi_sph.core.sdf import UNKNOWN, may_exceed, pull_inside, record
from taichi_sph.errors import RunError
from taichi_sph.operators.gradients import CLASS, R0, R1, CellWalk, gradient_id, table_functional
from taichi_sph.relax.rebuild import PartialRebuild
from taichi_sph.relax.skin import SkinList

WALL_MARGIN = 0.01       # non-box domains: moving nodes are kept at phi <= -WALL_MARGIN dx


class Red(IntEnum):
    """The slots of an evaluation's reduction array (:meth:`RelaxProblem.evaluate`; active appends the last two)."""

    SUM = 0             # sum |grad*_i 1| over the moving nodes
    SQUARES = 1         # sum |grad*_i 1|^2
    MAX = 2             # max |grad*_i 1|
    GV = 3              # sum grad*_i 1 . v_i (FIRE's power is -GV)
    VV = 4              # sum |v_i|^2
    FIRST_BAD = 5       # the first node with a non-finite grad*1 or x (NONE_FOUND: none)
    SINGULAR = 6        # r1: nodes whose B matrix is singular ...
    FIRST_SINGULAR = 7  # ... and the first of them
    ACTIVE_SQUARES = 8  # active: sum |grad*_i 1|^2 over the active set
    RISEN = 9           # active: the largest |grad*_i 1| of the frozen nodes around the set


# Kernels that give several scalars write them into a small numpy array of the runtime's real type (a vector
# return type would be fixed at import, before ti.init chooses the precision; a numpy argument costs the host less
# than an ndarray's to_numpy: docs/relax.md, "The host's share").


@ti.kernel
def _reduce(g: ti.types.ndarray(), x: ti.types.ndarray(), v: ti.types.ndarray(), fixed: ti.types.ndarray(),
            bad: ti.types.ndarray(), out: ti.types.ndarray(), dim: ti.template()):
    """out = [sum |g|, sum |g|^2, max |g|, sum g.v, sum |v|^2, first node with a non-finite g or x, #B singular,
    first] over the moving nodes (one pass: FIRE's power and mixing need g.v and |v|^2 of the same state)."""
    s1, s2, smax, gv, vv, first = 0.0, 0.0, 0.0, 0.0, 0.0, NONE_FOUND
    for i in range(g.shape[0]):
        if fixed[i] == 0:
            gi = g[i]
            q = gi.norm_sqr()
            if not (is_finite(q) and is_finite(x[i].norm_sqr())):
                ti.atomic_min(first, float(i))
            else:
                s = ti.sqrt(q)
                s1 += s
                s2 += q
                ti.atomic_max(smax, s)
                gv += gi.dot(v[i])
                vv += v[i].norm_sqr()
    out[0], out[1], out[2], out[3] = s1, s2, smax, gv
    out[4], out[5], out[6], out[7] = vv, first, float(bad[0]), float(bad[1])


@ti.kernel
def _reset_flags(bad: ti.types.ndarray(), n: int):
    bad[0] = 0
    bad[1] = n


@ti.kernel
def _functional_change(x_old: ti.types.ndarray(), x: ti.types.ndarray(), volume: ti.types.ndarray(),
                       nbr: ti.types.ndarray(), nbr_count: ti.types.ndarray(), h: float, sig: float,
                       kid: ti.template(), dim: ti.template()) -> float:
    """V(x) - V(x_old) of eq. 19, summed pair by pair (no cancellation of two totals)."""
    total = 0.0
    for i in range(x.shape[0]):
        s = 0.0
        for k in range(nbr_count[i]):
            j = nbr[i, k]
            s += volume[j] * (w(kid, dim, x[j] - x[i], h, sig) - w(kid, dim, x_old[j] - x_old[i], h, sig))
        total += volume[i] * s
    return total


@ti.kernel
def _keep_inside(x: ti.types.ndarray(), x_old: ti.types.ndarray(), g: ti.types.ndarray(), v: ti.types.ndarray(),
                 volume: ti.types.ndarray(), fixed: ti.types.ndarray(), x_build: ti.types.ndarray(),
                 values: ti.types.ndarray(), origin: ti.types.ndarray(), inv_cell: float,
                 margin: float, x_ref: ti.types.ndarray(), phi_ref: ti.types.ndarray(), lip: float, tol: float,
                 out: ti.types.ndarray(), ids: ti.types.ndarray(), n_ids: int, listed: ti.template(),
                 dim: ti.template()):
    """The box clamp's analogue for a signed-distance domain: a moving node beyond phi = -margin goes back along
    grad phi, and loses the outward part of its velocity; out = [max |x - x_build|^2, sum V_k g_k.(x_k - x_old_k)]
    over the nodes (``listed``: ids[:n_ids]). A node whose record proves it inside (sdf.may_exceed) is not
    evaluated: the same positions as evaluating it (docs/domains.md, "Keeping nodes inside")."""
    d2 = 0.0
    lin = 0.0
    for kk in range(n_ids):
        i = kk
        if ti.static(listed):
            i = ids[kk]
        if fixed[i] == 0:
            p = x[i]
            if may_exceed(i, p, -margin, x_ref, phi_ref, lip):
                p, nrm, phi = pull_inside(p, values, origin, inv_cell, margin, dim)
                vn = v[i].dot(nrm)
                if vn > 0:
                    v[i] -= vn * nrm
                x[i] = p
                record(i, p, phi, tol, x_ref, phi_ref)
                if nrm.norm_sqr() > 0:   # moved: phi at p is not known
                    phi_ref[i] = UNKNOWN
            lin += volume[i] * g[i].dot(p - x_old[i])
            ti.atomic_max(d2, (p - x_build[i]).norm_sqr())
    out[0], out[1] = d2, lin


class RelaxProblem:
    """Device buffers and evaluation of grad*1 for one relaxation of ``cloud`` (skin in length units).

    ``g`` holds grad*1 at ``cloud.x``; ``g_alt`` a trial point's; ``v`` FIRE's velocity; ``x_old`` the
    point before the last step; ``box`` the domain [lo, hi] onto which moving nodes are clamped (a non-box
    domain: its bounding box, then :meth:`keep_inside` projects along the signed distance's gradient).
    """

    def __init__(self, cloud: Cloud, gradient: str, skin: float):
        self.cloud = cloud
        self.gradient = gradient
        self.gid = gradient_id(gradient)
        self.has_functional = self.gid in (CLASS, R0)   # grad*1 is dV/dx (eq. 20) for class and r0
        vec = ti.types.vector(cloud.dim, cloud.ti_real)
        n = cloud.n
        self.g = ti.ndarray(vec, shape=n)
        self.g_alt = ti.ndarray(vec, shape=n)
        self.v = ti.ndarray(vec, shape=n)
        self.v.fill(0)
        self.x_old = ti.ndarray(vec, shape=n)
        copy(self.x_old, cloud.x)   # fixed entries are read by the V change and never written again
        self.box = ti.ndarray(cloud.ti_real, shape=(2, cloud.dim))
        self.box.from_numpy(cloud.box.astype(cloud.real))
        self.b = ti.ndarray(ti.types.matrix(cloud.dim, cloud.dim, cloud.ti_real), shape=n if self.gid == R1 else 1)
        self.scalars = np.zeros(8, dtype=cloud.real)
        self.bad = ti.ndarray(ti.i32, shape=2)
        _reset_flags(self.bad, n)
        self.walk = CellWalk(cloud, self.gid, self.b, self.bad)   # r1: B_i and s1_i of the last walk, node order
        self.nl = SkinList(cloud, skin)
        self.nl.build()
        self.rebuild = None       # the partial rebuild's scratch arrays, once a method asks for one
        self.pending = False      # a rebuild of the skin list that its next use makes (ensure_list, neighbours)
        self.pending_partial = False
        self.evaluations = 0
        self.equivalent = 0.0     # work in full evaluations: a subset evaluation counts its share of the nodes
        self.functionals = 0
        self.n_moving = int(cloud.arrays.n_interior)

    def state_dict(self) -> dict:
        """Positions, the skin list's build positions, grad*1, FIRE's velocities and the counters (a checkpoint)."""
        c, nl = self.cloud, self.nl
        arrays = {"x": c.x.to_numpy(), "x_build": nl.x_build.to_numpy(), "g": self.g.to_numpy(), "v": self.v.to_numpy()}
        if self.gid == R1:   # the kept B_i and s1_i (active evaluates them on a subset only)
            arrays.update(b=self.b.to_numpy(), s1=self.walk.s1.to_numpy())
        return {"arrays": arrays,   # positions in device coordinates, with their offset
                "meta": {"offset": c.offset.tolist(), "evaluations": self.evaluations, "equivalent": self.equivalent,
                         "functionals": self.functionals, "builds": nl.builds,
                         "build_time": nl.time, "pending": [self.pending, self.pending_partial]}}

    def load_state_dict(self, d: dict) -> None:
        """Back to a saved state: the skin list is rebuilt at its saved build positions (same pairs, same order)."""
        c, nl, a, m = self.cloud, self.nl, d["arrays"], d["meta"]
        c.x.from_numpy(c.rebase(a["x_build"], m.get("offset")))
        nl.build()
        c.x.from_numpy(c.rebase(a["x"], m.get("offset")))
        self.g.from_numpy(a["g"])
        self.v.from_numpy(a["v"])
        if self.gid == R1 and "b" in a:
            self.b.from_numpy(a["b"])
            self.walk.s1.from_numpy(a["s1"])
        elif self.gid == R1:   # a checkpoint from before B and s1 were saved: both at the resumed positions
            self.rebin()
            self.reset_bad()
            self.walk.b_matrices()
        self.evaluations, self.functionals = int(m["evaluations"]), int(m["functionals"])
        self.equivalent = float(m.get("equivalent", self.evaluations))
        nl.builds, nl.time = int(m["builds"]), float(m["build_time"])
        self.pending, self.pending_partial = (bool(v) for v in m.get("pending", (False, False)))

    def keep_inside(self, ids=None, n_ids: int = 0) -> tuple[float, float]:
        """Non-box domains: project the moving nodes (or ids[:n_ids]) inside (:func:`_keep_inside`); returns its two
        reductions."""
        c, s = self.cloud, self.cloud.sdf
        x_ref, phi_ref = s.bounds(c.n)
        listed = ids is not None
        _keep_inside(c.x, self.x_old, self.g, self.v, c.volume, c.fixed, self.nl.x_build, s.values, s.origin,
                     1.0 / s.cell, WALL_MARGIN * c.dx, x_ref, phi_ref, s.lipschitz, s.round_off, self.scalars,
                     ids if listed else self.walk.none, n_ids if listed else c.n, listed, c.dim)
        d2, lin = self.scalars[:2].astype(np.float64)
        return float(d2), float(lin)

    def rebin(self) -> None:
        """Rebin the cloud for the cell walk at the current positions (no lonely count: nothing here reads it)."""
        self.cloud.rebuild(require_neighbours=False, count_lonely=False)

    def reset_bad(self) -> None:
        """r1's guard flags of B (bad = [count, first node]) back to none before a B evaluation."""
        _reset_flags(self.bad, self.cloud.n)

    def ensure_list(self, d2: float, partial: bool = False) -> None:
        """Note that the skin list needs a rebuild when some node moved more than skin/2 since its build; the
        build waits for the list's next use (:meth:`neighbours`): the evaluations of every node walk the cells."""
        if d2 > (0.5 * self.nl.skin) ** 2:
            self.pending = True
            self.pending_partial = partial

    def neighbours(self) -> SkinList:
        """The skin list, valid at the current positions: a pending rebuild is made first (partial: only the rows
        that can have changed, :mod:`~taichi_sph.relax.rebuild`; the same table)."""
        if self.pending:
            self.pending = False
            if not self.pending_partial:
                self.nl.build()
            else:
                if self.rebuild is None:
                    self.rebuild = PartialRebuild(self.nl)
                self.rebuild.build()
        return self.nl

    def evaluate(self, out=None) -> np.ndarray:
        """grad*_i 1 into ``out`` (default self.g) and the reductions (host vector of 8, see _reduce).

        Every node's sum is taken by the cell-row walk of a fresh rebin (cheaper than the skin list's rows from
        10^4-10^5 nodes on: docs/relax.md, "Evaluations by the cell walk"); r1's B and s1 are then current on every
        node."""
        c = self.cloud
        out = self.g if out is None else out
        self.rebin()
        if self.gid == R1:
            self.reset_bad()
            self.walk.b_matrices()
        self.walk.dual_one(out)
        self.evaluations += 1
        self.equivalent += 1.0
        _reduce(out, c.x, self.v, c.fixed, self.bad, self.scalars, c.dim)
        return self.scalars.astype(np.float64)

    def stats(self, red: np.ndarray) -> dict:
        """{mean, rms, max} of |grad*_i 1| over the moving nodes from a reduction of :meth:`evaluate`."""
        return norm_stats(red[Red.SUM], red[Red.SQUARES], red[Red.MAX], self.n_moving)

    def check(self, red: np.ndarray, iteration: int) -> None:
        """Raise RunError naming the iteration and node on a non-finite value or a singular R1 matrix."""
        if red[Red.FIRST_BAD] < NONE_FOUND:
            node = int(red[Red.FIRST_BAD])
            x = self.cloud.positions()[node].tolist()
            raise RunError(f"relax: non-finite value at iteration {iteration}, node {node} (x = {x}, "
                           f"grad*1 = {self.g.to_numpy()[node].tolist()})")
        if self.gid == R1 and red[Red.SINGULAR] > 0:
            node = int(red[Red.FIRST_SINGULAR])
            raise RunError(f"relax: the R1 matrix B^-1 (eq. 9) became singular at iteration {iteration}, node {node} "
                           f"({int(red[Red.SINGULAR])} such nodes)")

    def functional(self) -> float:
        """V of eq. 19 at cloud.x."""
        c, nl = self.cloud, self.neighbours()
        self.functionals += 1
        return float(table_functional(c.x, c.volume, nl.nbr, nl.nbr_count, c.h, c.sigma, c.kid, c.dim))

    def functional_change(self) -> float:
        """V(cloud.x) - V(x_old)."""
        c, nl = self.cloud, self.neighbours()
        self.functionals += 1
        return float(_functional_change(self.x_old, c.x, c.volume, nl.nbr, nl.nbr_count, c.h, c.sigma, c.kid, c.dim))

    def stiffness(self, iterations: int = 20, seed: int = 0) -> float:
        """lambda_max of d(grad*1)/dx (power iteration on finite differences about x, self.g = grad*1(x) given).

        Leaves x, self.g and r1's B and s1 as they were (x restored bit for bit)."""
        c = self.cloud
        x0 = self.x_old
        copy(x0, c.x)
        self.v.from_numpy(random_unit(c.n, c.dim, ~c.arrays.fixed, seed, c.real))
        eps = (1e-7 if c.real == np.float64 else 3e-3) * c.h * math.sqrt(self.n_moving)   # |eps d_i| ~ 1e-7 h
        kept = (self.b.to_numpy(), self.walk.s1.to_numpy()) if self.gid == R1 else None
        est = power_iteration(c.x, x0, self.v, self.g_alt, self.g, c.fixed, eps, lambda: self.evaluate(self.g_alt),
                              iterations, divide=False)
        copy_moving(c.x, x0, c.fixed)
        if kept is not None:   # r1's B and s1 of x, not of the last trial point (active keeps them)
            self.b.from_numpy(kept[0])
            self.walk.s1.from_numpy(kept[1])
        self.v.fill(0)
        return est.largest

    def step_stiffness(self, iterations: int = 20) -> float:
        """:meth:`stiffness`, or the lattice value 3/h^2 (class; 6/h^2 otherwise, docs/conventions.md §2) when the
        estimate fails."""
        lam = self.stiffness(iterations)
        if not (lam > 0 and math.isfinite(lam)):
            lam = 3.0 / self.cloud.h ** 2 * (2.0 if self.gid != CLASS else 1.0)
        return lam
