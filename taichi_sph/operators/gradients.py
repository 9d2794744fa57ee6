"""Meshless gradients, their duals and the Stokes default (paper eq. 5-10, 19-20).

Coefficients are those of V_i grad_i f = sum_j A_ij f_j (eq. 2); with r = x_j - x_i:

=====  ==========================================  ===============================================
name   grad_i f                                     grad*_i g
=====  ==========================================  ===============================================
class  -sum_j V_j gradW(r) f_j              (eq. 5)  same (self-dual)
r0     -sum_j V_j gradW(r) (f_j - f_i)      (eq. 6)  -sum_j V_j gradW(r) (g_j + g_i)          (eq. 7)
r1     -sum_j V_j B_i gradW(r) (f_j - f_i)  (eq. 8)  -sum_j V_j (B_i g_i + B_j g_j) gradW(r)  (eq. 10)
=====  ==========================================  ===============================================

with B_i^-1 = -sum_j V_j gradW(r) (x) r (eq. 9). Every sum runs over the neighbour list of the
cloud (all nodes, fixed ones included).
"""

import numpy as np
import scipy.sparse as sp
import taichi as ti

from taichi_sph.core.cloud import Cloud
from taichi_sph.core.device import norm_stats
from taichi_sph.core.grid import ROW_BLOCK, GridParams, cell_units, centre, mask, row_range, sorted_point
from taichi_sph.core.kernels import grad_w, shape_dq_over_q, w
from taichi_sph.core.layouts import CloudError

GRADIENTS = ("class", "r0", "r1")
CLASS, R0, R1 = 0, 1, 2
# the (a, c), a <= c, entries of a symmetric d x d matrix, in the order of its packed rows
UPPER = {d: [(a, c) for a in range(d) for c in range(a, d)] for d in (2, 3)}
B_TOLERANCE = 1e-8   # |det B^-1| below this times its scale (||B^-1||_F/sqrt(d))^d is called singular
SMOOTH_BLOCKS = 8    # blocks per axis of the smooth part of the Stokes default (8 x 8 in 2D; docs/conventions.md §2)


class SingularBError(CloudError):
    """The R1 matrix B_i^-1 of eq. 9 is singular or nearly so at some node."""

    def __init__(self, message: str, node: int):
        super().__init__(message)
        self.node = node


def check_pair(cloud, ops) -> None:
    """TypeError unless ``cloud`` is a Cloud and ``ops`` an Operators, ValueError unless ``ops`` is that cloud's
    (another cloud's operators gave its numbers for this one)."""
    if not isinstance(cloud, Cloud):
        raise TypeError(f"cloud: expected a Cloud (Cloud(make_cloud(...))), got {type(cloud).__name__}")
    if not isinstance(ops, Operators):
        raise TypeError(f"ops: expected the cloud's Operators (Operators(cloud)), got {type(ops).__name__}")
    if ops.cloud is not cloud:
        raise ValueError(f"ops: the Operators of another cloud ({ops.cloud.n} nodes; this one has {cloud.n}): pass "
                         "Operators(cloud)")


def gradient_id(name: str) -> int:
    """Compile-time id of a gradient name."""
    if name not in GRADIENTS:
        raise ValueError(f"gradient: expected one of {', '.join(GRADIENTS)}, got {name!r}")
    return GRADIENTS.index(name)


@ti.func
def guarded_inverse(m, tol, b: ti.template(), bad: ti.template(), i, dim: ti.template()):
    """b[i] = m^-1 unless |det m| <= tol (||m||_F/sqrt(d))^d; then b[i] = 0 and node i is counted in bad."""
    scale = (m.norm() / ti.sqrt(float(dim))) ** dim
    det = m.determinant()
    if ti.abs(det) > tol * scale and scale > 0:
        b[i] = m.inverse()
    else:
        b[i] = ti.Matrix.zero(float, dim, dim)
        ti.atomic_add(bad[0], 1)
        ti.atomic_min(bad[1], i)


@ti.func
def table_b_matrix(i, x: ti.template(), volume: ti.template(), nbr: ti.template(), nbr_count: ti.template(),
                   b: ti.template(), bad: ti.template(), h, sig, tol, kid: ti.template(), dim: ti.template()):
    """B_i of eq. 9 from node i's neighbour-table row, guarded (guarded_inverse)."""
    xi = x[i]
    m = ti.Matrix.zero(float, dim, dim)
    for k in range(nbr_count[i]):
        j = nbr[i, k]
        r = x[j] - xi
        m -= volume[j] * grad_w(kid, dim, r, h, sig).outer_product(r)
    guarded_inverse(m, tol, b, bad, i, dim)


@ti.kernel
def table_b_matrices(x: ti.types.ndarray(), volume: ti.types.ndarray(), nbr: ti.types.ndarray(),
                nbr_count: ti.types.ndarray(), b: ti.types.ndarray(), bad: ti.types.ndarray(),
                h: float, sig: float, tol: float, kid: ti.template(), dim: ti.template()):
    """B_i = (-sum_j V_j gradW(x_j - x_i) (x) (x_j - x_i))^-1 (eq. 9), guarded: bad = [count, first node]."""
    for i in range(x.shape[0]):
        table_b_matrix(i, x, volume, nbr, nbr_count, b, bad, h, sig, tol, kid, dim)


@ti.kernel
def table_gradient(f: ti.types.ndarray(), x: ti.types.ndarray(), volume: ti.types.ndarray(), nbr: ti.types.ndarray(),
              nbr_count: ti.types.ndarray(), b: ti.types.ndarray(), out: ti.types.ndarray(),
              h: float, sig: float, gid: ti.template(), kid: ti.template(), dim: ti.template()):
    """Primal gradient grad_i f (eq. 5, 6, 8)."""
    for i in range(x.shape[0]):
        xi, fi = x[i], f[i]
        acc = ti.Vector.zero(float, dim)
        for k in range(nbr_count[i]):
            j = nbr[i, k]
            df = f[j]
            if ti.static(gid != CLASS):
                df -= fi
            acc -= volume[j] * df * grad_w(kid, dim, x[j] - xi, h, sig)
        if ti.static(gid == R1):
            acc = b[i] @ acc
        out[i] = acc


@ti.func
def table_dual_row(i, g: ti.template(), x: ti.template(), volume: ti.template(), nbr: ti.template(),
                   nbr_count: ti.template(), b: ti.template(), h, sig, gid: ti.template(), kid: ti.template(),
                   dim: ti.template(), unit: ti.template()):
    """grad*_i g of node i (eq. 5, 7, 10) over its table row; ``unit`` skips reading g (g = 1: the Stokes
    default)."""
    xi = x[i]
    gi = 1.0
    if ti.static(not unit):
        gi = g[i]
    acc = ti.Vector.zero(float, dim)
    for k in range(nbr_count[i]):
        j = nbr[i, k]
        gj = 1.0
        if ti.static(not unit):
            gj = g[j]
        gw = grad_w(kid, dim, x[j] - xi, h, sig)
        if ti.static(gid == CLASS):
            acc -= volume[j] * gj * gw
        elif ti.static(gid == R0):
            acc -= volume[j] * (gj + gi) * gw
        else:
            acc -= volume[j] * ((gi * b[i] + gj * b[j]) @ gw)
    return acc


@ti.kernel
def table_dual_gradient(g: ti.types.ndarray(), x: ti.types.ndarray(), volume: ti.types.ndarray(),
                   nbr: ti.types.ndarray(), nbr_count: ti.types.ndarray(), b: ti.types.ndarray(),
                   out: ti.types.ndarray(), h: float, sig: float, gid: ti.template(), kid: ti.template(),
                   dim: ti.template(), unit: ti.template()):
    """Dual gradient grad*_i g (eq. 5, 7, 10) of every node (:func:`table_dual_row`)."""
    for i in range(x.shape[0]):
        out[i] = table_dual_row(i, g, x, volume, nbr, nbr_count, b, h, sig, gid, kid, dim, unit)


@ti.kernel
def table_functional(x: ti.types.ndarray(), volume: ti.types.ndarray(), nbr: ti.types.ndarray(),
                nbr_count: ti.types.ndarray(), h: float, sig: float, kid: ti.template(), dim: ti.template()) -> float:
    """V = sum_ij V_i V_j W(x_j - x_i) (eq. 19), the i = j terms included."""
    total = 0.0
    for i in range(x.shape[0]):
        xi = x[i]
        s = volume[i] * w(kid, dim, xi - xi, h, sig)
        for k in range(nbr_count[i]):
            j = nbr[i, k]
            s += volume[j] * w(kid, dim, x[j] - xi, h, sig)
        total += volume[i] * s
    return total


@ti.kernel
def table_coefficients(x: ti.types.ndarray(), volume: ti.types.ndarray(), nbr: ti.types.ndarray(),
                  nbr_count: ti.types.ndarray(), b: ti.types.ndarray(), offsets: ti.types.ndarray(),
                  rows: ti.types.ndarray(), cols: ti.types.ndarray(), vals: ti.types.ndarray(),
                  h: float, sig: float, gid: ti.template(), kid: ti.template(), dim: ti.template()):
    """COO triplets of A_ij (eq. 2): each row's neighbours, then its diagonal (zero for class)."""
    for i in range(x.shape[0]):
        xi, base, vi = x[i], offsets[i], volume[i]
        diag = ti.Vector.zero(float, dim)
        for k in range(nbr_count[i]):
            j = nbr[i, k]
            a = -vi * volume[j] * grad_w(kid, dim, x[j] - xi, h, sig)
            if ti.static(gid == R1):
                a = b[i] @ a
            rows[base + k], cols[base + k] = i, j
            vals[base + k] = a
            diag -= a
        last = base + nbr_count[i]
        rows[last], cols[last] = i, i
        if ti.static(gid == CLASS):
            diag = ti.Vector.zero(float, dim)
        vals[last] = diag


# ---------------------------------------------------------------------------------------------
# Stokes default and B straight from the cell list (no neighbour table): see core/grid.py.
# They are evaluated at the positions of the last Cloud.rebuild() (its sorted copy), node i included,
# so a call after moving the nodes without a rebuild gives the old configuration's values, never a mix.
# Candidates beyond R contribute exactly zero (the kernel profiles vanish there) and so does the node
# itself (gradW(0) = 0), so the sums equal those over the neighbour table, in another order.


@ti.func
def _walk_start(grid, xs: ti.template(), rank: ti.template(), i, dim: ti.template(), reach: ti.template()):
    """Node i at the positions of the last rebuild, in world and cell units, and its centre cell."""
    xi = sorted_point(xs, rank[i], dim)
    p, n = cell_units(grid, xi, dim)
    c, inside = centre(p, n, grid.x_reach, dim, reach)
    return xi, p, n, c, inside


@ti.func
def _walked(k, ids: ti.template(), listed: ti.template()):
    """The k-th node a walk visits: node k, or ids[k] when it walks a list."""
    i = k
    if ti.static(listed):
        i = ids[k]
    return i


@ti.kernel
def _dual_one_rows(rank: ti.types.ndarray(), xs: ti.types.ndarray(), vs: ti.types.ndarray(),
                   cell_start: ti.types.ndarray(), grid: GridParams, inv_h: float, scale: float,
                   out: ti.types.ndarray(), ids: ti.types.ndarray(), n_ids: int, kid: ti.template(),
                   dim: ti.template(), reach: ti.template(), listed: ti.template()):
    """grad*_i 1 = scale * sum_j V_j g(q_ij) (x_j - x_i), scale = -c sigma/h^(d+2) (c = 1 class, eq. 5; 2 r0, eq. 7)."""
    for kk in range(n_ids):
        i = _walked(kk, ids, listed)
        xi, p, n, c, inside = _walk_start(grid, xs, rank, i, dim, reach)
        acc = ti.Vector.zero(float, dim)
        for ro in ti.static(range((2 * reach + 1) ** (dim - 1))):
            k0, k1, k_end = row_range(ro, c, p, n, inside, grid, cell_start, dim, reach)
            for k in range(k0, k_end):
                r = sorted_point(xs, k, dim) - xi
                acc += (mask(k, k1, vs[k]) * shape_dq_over_q(kid, r.norm() * inv_h)) * r
        out[i] = scale * acc


@ti.kernel
def _b_rows(rank: ti.types.ndarray(), xs: ti.types.ndarray(), vs: ti.types.ndarray(), cell_start: ti.types.ndarray(),
            grid: GridParams, inv_h: float, scale: float, b: ti.types.ndarray(), vbs: ti.types.ndarray(),
            s1: ti.types.ndarray(), bad: ti.types.ndarray(), tol: float, ids: ti.types.ndarray(), n_ids: int,
            kid: ti.template(), dim: ti.template(), reach: ti.template(), listed: ti.template()):
    """B_i of eq. 9 from the cell rows (scale = -sigma/h^(d+2)), guarded as in :func:`b_matrices`; in the same walk
    s1_i = sum_j V_j g r (the first sum of eq. 10) and V_i B_i packed in cell order (vbs, its symmetric half)."""
    for kk in range(n_ids):
        i = _walked(kk, ids, listed)
        xi, p, n, c, inside = _walk_start(grid, xs, rank, i, dim, reach)
        m = ti.Vector.zero(float, dim * (dim + 1) // 2)          # B^-1 is symmetric: its upper half
        s = ti.Vector.zero(float, dim)
        for ro in ti.static(range((2 * reach + 1) ** (dim - 1))):
            k0, k1, k_end = row_range(ro, c, p, n, inside, grid, cell_start, dim, reach)
            for k in range(k0, k_end):
                r = sorted_point(xs, k, dim) - xi
                gr = (mask(k, k1, vs[k]) * shape_dq_over_q(kid, r.norm() * inv_h)) * r
                s += gr
                for u, ac in ti.static(enumerate(UPPER[dim])):
                    m[u] += gr[ac[0]] * r[ac[1]]
        full = ti.Matrix.zero(float, dim, dim)
        for u, ac in ti.static(enumerate(UPPER[dim])):
            full[ac[0], ac[1]] = scale * m[u]
            full[ac[1], ac[0]] = scale * m[u]
        guarded_inverse(full, tol, b, bad, i, dim)
        k = rank[i]
        bi, vk = b[i], vs[k]
        for u, ac in ti.static(enumerate(UPPER[dim])):
            vbs[u, k] = vk * bi[ac[0], ac[1]]
        s1[i] = s


@ti.kernel
def _dual_one_r1_rows(rank: ti.types.ndarray(), xs: ti.types.ndarray(), cell_start: ti.types.ndarray(),
                      grid: GridParams, vbs: ti.types.ndarray(), b: ti.types.ndarray(), s1: ti.types.ndarray(),
                      inv_h: float, scale: float, out: ti.types.ndarray(), ids: ti.types.ndarray(), n_ids: int,
                      kid: ti.template(), dim: ti.template(), reach: ti.template(), listed: ti.template()):
    """grad^R1*_i 1 = -sum_j V_j (B_i + B_j) gradW (eq. 10) = scale (B_i s1_i + sum_j (V_j B_j) g r), s1 and V_j B_j
    (symmetric, packed) from :func:`_b_rows`."""
    for kk in range(n_ids):
        i = _walked(kk, ids, listed)
        xi, p, n, c, inside = _walk_start(grid, xs, rank, i, dim, reach)
        s2 = ti.Vector.zero(float, dim)
        for ro in ti.static(range((2 * reach + 1) ** (dim - 1))):
            k0, k1, k_end = row_range(ro, c, p, n, inside, grid, cell_start, dim, reach)
            for k in range(k0, k_end):
                r = sorted_point(xs, k, dim) - xi
                gr = mask(k, k1, shape_dq_over_q(kid, r.norm() * inv_h)) * r
                for u, ac in ti.static(enumerate(UPPER[dim])):
                    s2[ac[0]] += vbs[u, k] * gr[ac[1]]
                    if ti.static(ac[0] != ac[1]):
                        s2[ac[1]] += vbs[u, k] * gr[ac[0]]
        out[i] = scale * (b[i] @ s1[i] + s2)


@ti.kernel
def _pack_vb(rank: ti.types.ndarray(), vs: ti.types.ndarray(), b: ti.types.ndarray(), vbs: ti.types.ndarray(),
             dim: ti.template()):
    """V_i B_i of every node (B in node order) into the cell order of the last rebuild, as :func:`_b_rows` writes it."""
    for i in range(rank.shape[0]):
        k = rank[i]
        bi, vk = b[i], vs[k]
        for u, ac in ti.static(enumerate(UPPER[dim])):
            vbs[u, k] = vk * bi[ac[0], ac[1]]


class CellWalk:
    """grad*_i 1 by the cell-row walk of the last :meth:`Cloud.rebuild`, on every node or on a list of them.

    r1 keeps B_i (eq. 9) in node order in ``b`` (its guard's flags in ``bad``) and s1_i of eq. 10 between walks: a
    walk of B over a list leaves the other nodes' values as they were (exact where none of their neighbours moved)
    and packs every node's V_i B_i into the new cell order for the dual walk.
    """

    def __init__(self, cloud: Cloud, gid: int, b, bad, tol: float = B_TOLERANCE):
        c = cloud
        self.cloud, self.gid, self.b, self.bad, self.tol = c, gid, b, bad, tol
        self.none = ti.ndarray(ti.i32, shape=1)   # the ids of a walk over every node (not read)
        self.vbs = self.s1 = None
        if gid == R1:   # V_j B_j in cell order (packed symmetric half, SoA, padded as xs) and s1 of eq. 10
            self.vbs = ti.ndarray(c.ti_real, shape=(c.dim * (c.dim + 1) // 2, c.n + ROW_BLOCK))
            self.vbs.fill(0)
            self.s1 = ti.ndarray(ti.types.vector(c.dim, c.ti_real), shape=c.n)

    def _list(self, ids, n_ids: int):
        return (self.none, self.cloud.n, False) if ids is None else (ids, n_ids, True)

    def b_matrices(self, ids=None, n_ids: int = 0) -> None:
        """r1: B_i and s1_i on every node or on ids[:n_ids] (guarded: bad = [count, first node]), then V_j B_j of
        every node in cell order."""
        c, gr = self.cloud, self.cloud.grid
        ids, n, listed = self._list(ids, n_ids)
        _b_rows(gr.rank, gr.xs, gr.vs, gr.cell_start, gr.params, 1.0 / c.h, -c.sigma / c.h ** (c.dim + 2), self.b,
                self.vbs, self.s1, self.bad, self.tol, ids, n, c.kid, c.dim, c.reach, listed)
        if listed:
            _pack_vb(gr.rank, gr.vs, self.b, self.vbs, c.dim)

    def dual_one(self, out, ids=None, n_ids: int = 0):
        """grad*_i 1 into ``out`` on every node or on ids[:n_ids] (r1: after :meth:`b_matrices` on this rebuild)."""
        c, gr = self.cloud, self.cloud.grid
        ids, n, listed = self._list(ids, n_ids)
        scale = -c.sigma / c.h ** (c.dim + 2)
        if self.gid == R1:
            _dual_one_r1_rows(gr.rank, gr.xs, gr.cell_start, gr.params, self.vbs, self.b, self.s1, 1.0 / c.h, scale,
                              out, ids, n, c.kid, c.dim, c.reach, listed)
        else:
            _dual_one_rows(gr.rank, gr.xs, gr.vs, gr.cell_start, gr.params, 1.0 / c.h,
                           scale * (2.0 if self.gid == R0 else 1.0), out, ids, n, c.kid, c.dim, c.reach, listed)
        return out


def row_offsets(cloud: Cloud) -> np.ndarray:
    """Row offsets (N + 1,) int64 of the neighbour-list CSR layout (each row: its neighbours, then the diagonal)."""
    counts = cloud.nbr_count.to_numpy().astype(np.int64) + 1
    offsets = np.zeros(cloud.n + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    if offsets[-1] >= 2**31:
        raise CloudError(f"cloud: {offsets[-1]} coefficients exceed the int32 index range")
    return offsets


def stokes_stats(dual_one: np.ndarray, moving: np.ndarray, x: np.ndarray | None = None, box=None) -> dict:
    """Mean, RMS and max of s_i = |grad*_i 1| over the moving nodes (docs/conventions.md §2); with the positions
    and the domain's box, its smooth part too (:func:`smooth_part`)."""
    g = np.asarray(dual_one, dtype=np.float64)
    moving = np.asarray(moving)
    if moving.dtype != bool or moving.shape != g.shape[:1]:   # 0/1 integers would index nodes 0 and 1
        raise ValueError(f"moving: expected a boolean mask of shape ({len(g)},), True for the moving nodes "
                         f"(cloud.moving); got {moving.dtype} of shape {moving.shape}")
    if not moving.any():
        raise ValueError("moving: the mask selects no node; the Stokes default is taken over the moving nodes")
    s = np.linalg.norm(g[moving], axis=1)
    out = norm_stats(s.sum(), np.dot(s, s), s.max(), len(s))
    if x is not None:
        if box is None:   # the positions' own bounds
            box = np.array([np.min(x, axis=0), np.max(x, axis=0)])
        out["smooth"] = smooth_part(g, x, moving, box)
    return out


def smooth_part(dual_one: np.ndarray, x: np.ndarray, moving: np.ndarray, box, blocks: int = SMOOTH_BLOCKS) -> float:
    """RMS over the moving nodes of the mean of grad*_i 1 in each of blocks^d equal blocks of the box [lo, hi]: the part
    of the Stokes default that does not average out (docs/conventions.md §2, "Smooth part")."""
    g, x, box = (np.asarray(a, dtype=np.float64) for a in (dual_one, x, box))
    lo, hi = box[0], box[1]
    cell = np.clip(((x[moving] - lo) / (hi - lo) * blocks).astype(np.int64), 0, blocks - 1)
    key = np.ravel_multi_index(cell.T, (blocks,) * x.shape[1])
    count = np.bincount(key, minlength=blocks ** x.shape[1])
    means = np.stack([np.bincount(key, weights=g[moving, a], minlength=count.size) for a in range(x.shape[1])], axis=1)
    means /= np.maximum(count, 1)[:, None]
    return float(np.sqrt(np.sum(count * np.sum(means * means, axis=1)) / count.sum()))


class Operators:
    """The gradients of one cloud; the R1 matrices are computed only when an R1 operator is asked for."""

    def __init__(self, cloud: Cloud, b_tolerance: float = B_TOLERANCE):
        if not isinstance(cloud, Cloud):
            raise TypeError(f"Operators: expected a Cloud (Cloud(make_cloud(...))), got {type(cloud).__name__}")
        cloud.check_runtime()
        if isinstance(b_tolerance, bool) or not isinstance(b_tolerance, (int, float, np.floating)) \
                or not 0 <= b_tolerance < 1:
            raise ValueError(f"b_tolerance: expected a number in [0, 1), the |det B^-1| relative to its scale below which B is "
                             f"called singular, got {b_tolerance!r}")
        if cloud.version == 0:   # never searched: every sum would see no neighbour (zeros, a "singular" B)
            cloud.rebuild()
        self.cloud = cloud
        self.b_tolerance = b_tolerance
        vec = ti.types.vector(cloud.dim, cloud.ti_real)
        self.out = ti.ndarray(vec, shape=cloud.n)
        self._scalar = ti.ndarray(cloud.ti_real, shape=cloud.n)
        self._b = None
        self._b_version = -1
        self._dummy_b = ti.ndarray(ti.types.matrix(cloud.dim, cloud.dim, cloud.ti_real), shape=1)
        self._bad = ti.ndarray(ti.i32, shape=2)
        self._walks = {}       # gradient id -> its CellWalk (r1's holds the B matrices), made on first use

    def _common(self):
        c = self.cloud
        return c.x, c.volume, c.nbr, c.nbr_count

    def b_matrices(self):
        """The R1 matrices B_i (eq. 9) at the positions of the last rebuild (device ndarray (N, d, d))."""
        c = self.cloud
        c.check_runtime()
        if self._b is None:
            self._b = ti.ndarray(ti.types.matrix(c.dim, c.dim, c.ti_real), shape=c.n)
        if self._b_version != c.version:
            self._bad.from_numpy(np.array([0, c.n], np.int32))
            self._walk(R1).b_matrices()
            count, first = (int(v) for v in self._bad.to_numpy())
            if count:
                kind = "fixed" if c.arrays.fixed[first] else "moving"
                raise SingularBError(
                    f"r1: the matrix B^-1 of eq. 9 is singular or nearly so at {kind} node {first} "
                    f"(x = {c.positions()[first].tolist()}, {c.neighbour_count(first)} neighbours; "
                    f"{count} such nodes): its neighbours are collinear/coplanar or too few. {c.keys.singular_b}",
                    node=first)
            self._b_version = c.version
        return self._b

    def _b_or_dummy(self, gid: int):
        return self.b_matrices() if gid == R1 else self._dummy_b

    def dual_one(self, gradient: str, out=None):
        """grad*_i 1 for every node into a device ndarray (N, d): the Stokes default vectors (no host copy).

        Walks the cell list of the last :meth:`Cloud.rebuild` (no neighbour table), at the positions it binned.
        Without ``out`` the result is the operators' own buffer, which their next call (any gradient) overwrites:
        keep it with ``.to_numpy()`` or pass ``out``.
        """
        gid = gradient_id(gradient)
        out = self.out if out is None else self._checked_out(out)
        if gid == R1:
            self.b_matrices()
        return self._walk(gid).dual_one(out)

    def _checked_out(self, out):
        """``out`` if it is a device vector ndarray (N,) of the cloud's dimension and precision, else ValueError."""
        c = self.cloud
        n = getattr(out, "n", None)
        if not isinstance(out, ti.Ndarray) or tuple(out.shape) != (c.n,) or n != c.dim or out.dtype != c.ti_real:
            what = (f"a {type(out).__name__} of shape {tuple(getattr(out, 'shape', ()))}, {n or 1} components, "
                    f"{getattr(out, 'dtype', type(out).__name__)}")
            raise ValueError(f"out: expected a Taichi vector ndarray of shape ({c.n},), {c.dim} components, "
                             f"{c.ti_real} (ti.ndarray(ti.types.vector({c.dim}, {c.ti_real}), shape={c.n})); got {what}")
        return out

    def _walk(self, gid: int) -> CellWalk:
        self.cloud.check_runtime()
        if gid not in self._walks:
            b = self._b if gid == R1 else self._dummy_b
            self._walks[gid] = CellWalk(self.cloud, gid, b, self._bad, self.b_tolerance)
        return self._walks[gid]

    def stokes_default(self, gradient: str) -> np.ndarray:
        """grad*_i 1 (N, d) on the host; its norm over moving nodes is the Stokes default."""
        return self.dual_one(gradient).to_numpy().astype(np.float64)

    def stokes_stats(self, gradient: str) -> dict:
        """Mean/RMS/max Stokes default over the moving nodes, and its smooth part."""
        c = self.cloud
        return stokes_stats(self.stokes_default(gradient), c.moving, c.positions(), c.arrays.domain)

    def gradient(self, gradient: str, f: np.ndarray) -> np.ndarray:
        """Primal gradient (eq. 5, 6, 8) of a nodal field f (N,), returned as (N, d)."""
        gid, c = gradient_id(gradient), self.cloud
        self._scalar.from_numpy(self._field("f", f))
        table_gradient(self._scalar, *self._common(), self._b_or_dummy(gid), self.out, c.h, c.sigma, gid, c.kid,
                       c.dim)
        return self.out.to_numpy().astype(np.float64)

    def dual_gradient(self, gradient: str, g: np.ndarray) -> np.ndarray:
        """Dual gradient (eq. 5, 7, 10) of a nodal field g (N,), returned as (N, d)."""
        gid, c = gradient_id(gradient), self.cloud
        self._scalar.from_numpy(self._field("g", g))
        table_dual_gradient(self._scalar, *self._common(), self._b_or_dummy(gid), self.out, c.h, c.sigma, gid,
                            c.kid, c.dim, False)
        return self.out.to_numpy().astype(np.float64)

    def _field(self, name: str, f) -> np.ndarray:
        """A nodal field (N,) of real numbers in the cloud's precision; ValueError naming it otherwise."""
        c = self.cloud
        c.check_runtime()
        f = np.asarray(f)
        if f.shape != (c.n,) or f.dtype.kind not in "fiub":
            raise ValueError(f"{name}: expected a real field of one value per node, shape ({c.n},); got shape "
                             f"{f.shape} ({f.dtype})")
        return f.astype(c.real, copy=False)

    def functional(self) -> float:
        """The functional V of eq. 19."""
        c = self.cloud
        return float(table_functional(*self._common(), c.h, c.sigma, c.kid, c.dim))

    def coefficient_triplets(self, gradient: str):
        """A_ij (eq. 2) as device COO triplets in neighbour-list CSR layout (each row: its neighbours, then the
        diagonal): (rows, cols, vals (nnz, d), row offsets on the device (N + 1,) int32, the same on the host)."""
        gid, c = gradient_id(gradient), self.cloud
        offsets = row_offsets(c)
        nnz = int(offsets[-1])
        off = ti.ndarray(ti.i32, shape=c.n + 1)
        off.from_numpy(offsets.astype(np.int32))
        rows, cols = ti.ndarray(ti.i32, shape=nnz), ti.ndarray(ti.i32, shape=nnz)
        vals = ti.ndarray(ti.types.vector(c.dim, c.ti_real), shape=nnz)
        table_coefficients(*self._common(), self._b_or_dummy(gid), off, rows, cols, vals, c.h, c.sigma, gid, c.kid,
                           c.dim)
        return rows, cols, vals, off, offsets

    def coefficient_matrices(self, gradient: str) -> list[sp.csr_matrix]:
        """A_a (a = 0..d-1) of V_i grad_i f = sum_j A_ij f_j as SciPy CSR, from COO triplets written in Taichi."""
        c = self.cloud
        rows, cols, vals, _, _ = self.coefficient_triplets(gradient)
        r, k, v = rows.to_numpy(), cols.to_numpy(), vals.to_numpy().astype(np.float64)
        return [sp.csr_matrix((v[:, a], (r, k)), shape=(c.n, c.n)) for a in range(c.dim)]
