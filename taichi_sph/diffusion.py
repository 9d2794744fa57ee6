"""Meshless Laplacians as SciPy sparse matrices and the Dirichlet problem on the interior unknowns (paper 2.3-2.5).

With V_i grad_i f = sum_j A_ij f_j (eq. 2; A_a, a < d, the components) and the k-sums over all
nodes, fixed ones included (DESIGN.md §2 "Laplacians"):

===============  ======================================================  ==============================
name             matrix                                                  Dirichlet system on I
===============  ======================================================  ==============================
weak (eq. 16)    K = sum_a A_a^T diag(1/V) A_a  (SPD on I)               K_II u_I = V_I s_I - K_IB g_B
fatehi_manzari   K_ij = -2 V_i V_j gradW(r).r/|r|^2, K_ii = -sum K_ij    K_II u_I = V_I s_I - K_IB g_B
(eq. 17)         (r = x_j - x_i, SPD on I)
strong (eq. 13)  (-Δ)_ij = -sum_k A_ik.A_kj / (V_i V_k)  (not symmetric)  (-Δ)_II u_I = s_I - (-Δ)_IB g_B
===============  ======================================================  ==============================

The weak system, the one used at large N (about 63-72 nonzeros per row in 2D with Wendland C2 and
h = 1.2 dx), is assembled by :func:`weak_system` without forming the full K: Taichi kernels
enumerate each interior row's pattern (the nodes j that share some k with i: k in {i} + N(i),
j in {k} + N(k)) in cell order, then accumulate K_ij = sum_k A_ki.A_kj / V_k into that CSR row by
binary search, and move the fixed columns into the right-hand side. The unknowns are numbered in
cell order (rows and columns sorted, neighbours close in memory). :func:`weak_matrix` is the
plain SciPy product, kept as the reference the fast path is tested against.
"""

import math
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import taichi as ti

from .errors import CloudError
from .kernels import grad_w
from .operators import CLASS, Operators, _coefficients, gradient_id

LAPLACIANS = ("weak", "fatehi_manzari", "strong")
SYMMETRIC = {"weak": True, "fatehi_manzari": True, "strong": False}
PAD = 1.0 + 1e-9   # the pattern search radius 2R is padded so that rounding never drops a pair at distance ~2R


# ---------------------------------------------------------------------------------------------
# Taichi kernels


@ti.func
def _find(indices: ti.template(), lo, hi, key):
    """Position of ``key`` in the sorted slice indices[lo:hi], or -1 (binary search)."""
    a, b = lo, hi
    while a < b:
        m = (a + b) // 2
        if indices[m] < key:
            a = m + 1
        else:
            b = m
    pos = -1
    if a < hi:
        if indices[a] == key:
            pos = a
    return pos


@ti.func
def _linked(i, j, x: ti.template(), nbr: ti.template(), nbr_count: ti.template(), r2, gid: ti.template()):
    """Whether some k carries both A_ki and A_kj (k in {i} + N(i), j in {k} + N(k); class: no diagonal)."""
    found = j == i
    if ti.static(gid != CLASS):
        if not found:
            found = (x[j] - x[i]).norm_sqr() < r2    # the same test as the neighbour search
    m = 0
    while not found and m < nbr_count[i]:
        k = nbr[i, m]
        if k != j:
            found = (x[j] - x[k]).norm_sqr() < r2
        m += 1
    return found


@ti.kernel
def _weak_pattern(x: ti.types.ndarray(), nbr: ti.types.ndarray(), nbr_count: ti.types.ndarray(),
                  unknown: ti.types.ndarray(), node: ti.types.ndarray(), cell_of: ti.types.ndarray(),
                  cell_start: ti.types.ndarray(), sorted_ids: ti.types.ndarray(), gn: ti.types.ndarray(),
                  indptr: ti.types.ndarray(), out: ti.types.ndarray(), r2: float, r2_far: float,
                  write: ti.template(), gid: ti.template(), dim: ti.template(), reach: ti.template()):
    """Pattern of each interior row of K (eq. 16): count (write=False: out = counts) or the sorted column indices."""
    for r in range(node.shape[0]):
        i = node[r]
        xi = x[i]
        cnt = 0
        base = 0
        if ti.static(write):
            base = indptr[r]
        c0 = cell_of[i, 0]
        lo0 = ti.max(c0 - reach, 0)
        hi0 = ti.min(c0 + reach, gn[0] - 1)
        # axes 1..d-1 with the last one slowest (t = flattened offset), axis 0 as one contiguous run of cells:
        # the candidates come in ascending cell order, hence ascending unknown number
        span = 2 * reach + 1
        for t in range(span ** (dim - 1)):
            inside = True
            lin_rest = 0
            rem = t
            for q in ti.static(range(dim - 1)):
                a = dim - 1 - q                      # q = 0 -> axis d-1 (slowest), ..., q = d-2 -> axis 1
                div = span ** (dim - 2 - q)
                ca = cell_of[i, a] + rem // div - reach
                rem = rem % div
                if ca < 0 or ca >= gn[a]:
                    inside = False
                lin_rest = lin_rest * gn[a] + ca
            if inside:
                row0 = lin_rest * gn[0]
                for p in range(cell_start[row0 + lo0], cell_start[row0 + hi0 + 1]):
                    j = sorted_ids[p]
                    uj = unknown[j]
                    if uj >= 0:
                        if (x[j] - xi).norm_sqr() < r2_far:
                            if _linked(i, j, x, nbr, nbr_count, r2, gid):
                                if ti.static(write):
                                    out[base + cnt] = uj
                                cnt += 1
        if ti.static(not write):
            out[r] = cnt


@ti.kernel
def _weak_values(volume: ti.types.ndarray(), nbr: ti.types.ndarray(), nbr_count: ti.types.ndarray(),
                 a_vals: ti.types.ndarray(), a_off: ti.types.ndarray(), unknown: ti.types.ndarray(),
                 node: ti.types.ndarray(), s: ti.types.ndarray(), g: ti.types.ndarray(), indptr: ti.types.ndarray(),
                 indices: ti.types.ndarray(), data: ti.types.ndarray(), rhs: ti.types.ndarray(),
                 bad: ti.types.ndarray(), gid: ti.template()):
    """K_ij = sum_k A_ki.A_kj / V_k (eq. 16) into the CSR rows of I; fixed j go to rhs_i = V_i s_i - sum_j K_ij g_j."""
    for r in range(node.shape[0]):
        i = node[r]
        lo, hi = indptr[r], indptr[r + 1]
        for p in range(lo, hi):
            data[p] = 0.0
        acc = 0.0
        start = -1                     # -1 stands for k = i (the diagonal A_ii)
        if ti.static(gid == CLASS):
            start = 0                  # the class gradient has no diagonal
        for kk in range(start, nbr_count[i]):
            k = i
            slot_ki = a_off[i] + nbr_count[i]
            if kk >= 0:
                k = nbr[i, kk]
                slot_ki = -1
                for m in range(nbr_count[k]):
                    if nbr[k, m] == i:
                        slot_ki = a_off[k] + m
                if slot_ki < 0:
                    ti.atomic_add(bad[0], 1)   # asymmetric neighbour list
            if slot_ki >= 0:
                w = a_vals[slot_ki] / volume[k]
                for mm in range(start, nbr_count[k]):
                    j = k
                    slot_kj = a_off[k] + nbr_count[k]
                    if mm >= 0:
                        j = nbr[k, mm]
                        slot_kj = a_off[k] + mm
                    c = w.dot(a_vals[slot_kj])
                    if c != 0.0:               # exact zeros (pairs beyond the support) add nothing
                        uj = unknown[j]
                        if uj < 0:
                            acc -= c * g[j]
                        else:
                            pos = _find(indices, lo, hi, uj)
                            if pos >= 0:
                                data[pos] = data[pos] + c      # one thread per row: no atomics
                            else:
                                ti.atomic_add(bad[1], 1)
        rhs[r] = volume[i] * s[i] + acc


@ti.kernel
def _fm_coefficients(x: ti.types.ndarray(), volume: ti.types.ndarray(), nbr: ti.types.ndarray(),
                     nbr_count: ti.types.ndarray(), offsets: ti.types.ndarray(), cols: ti.types.ndarray(),
                     vals: ti.types.ndarray(), h: float, sig: float, kid: ti.template(), dim: ti.template()):
    """CSR rows of eq. 17: K_ij = -2 V_i V_j gradW(r).r/|r|^2 (r = x_j - x_i), then K_ii = -sum_j K_ij."""
    for i in range(x.shape[0]):
        xi, base, vi = x[i], offsets[i], volume[i]
        diag = 0.0
        for k in range(nbr_count[i]):
            j = nbr[i, k]
            r = x[j] - xi
            kij = -2.0 * vi * volume[j] * grad_w(kid, dim, r, h, sig).dot(r) / r.norm_sqr()
            cols[base + k] = j
            vals[base + k] = kij
            diag -= kij
        last = base + nbr_count[i]
        cols[last] = i
        vals[last] = diag


# ---------------------------------------------------------------------------------------------
# Matrices


def _offsets(cloud) -> np.ndarray:
    """Row offsets of the neighbour-list CSR layout (each row: its neighbours, then the diagonal)."""
    counts = cloud.nbr_count.to_numpy().astype(np.int64) + 1
    offsets = np.zeros(cloud.n + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    if offsets[-1] >= 2**31:
        raise CloudError(f"cloud: {offsets[-1]} coefficients exceed the int32 index range")
    return offsets


def coefficient_table(ops: Operators, gradient: str):
    """A_kj (eq. 2) as a device ndarray (nnz, d) in neighbour-list CSR layout, and its row offsets (N + 1,)."""
    c, gid = ops.cloud, gradient_id(gradient)
    offsets = _offsets(c)
    nnz = int(offsets[-1])
    off = ti.ndarray(ti.i32, shape=c.n + 1)
    off.from_numpy(offsets.astype(np.int32))
    rows, cols = ti.ndarray(ti.i32, shape=nnz), ti.ndarray(ti.i32, shape=nnz)
    vals = ti.ndarray(ti.types.vector(c.dim, c.ti_real), shape=nnz)
    _coefficients(*ops._common(), ops._b_or_dummy(gid), off, rows, cols, vals, c.h, c.sigma, gid, c.kid, c.dim)
    del rows, cols
    return vals, off, offsets


def weak_matrix(ops: Operators, gradient: str) -> sp.csr_matrix:
    """The full weak Laplacian K = sum_a A_a^T diag(1/V) A_a (eq. 16), N x N, by a SciPy product (reference path)."""
    a = ops.coefficient_matrices(gradient)
    v = ops.cloud.arrays.volume
    b = sp.vstack([sp.diags(1.0 / np.sqrt(v)) @ ai for ai in a], format="csr")
    k = (b.T @ b).tocsr()
    k.sort_indices()
    return k


def fatehi_manzari_matrix(cloud) -> sp.csr_matrix:
    """The Fatehi-Manzari Laplacian of eq. 17 (positive sign, DESIGN.md §2), N x N CSR from Taichi-written rows."""
    offsets = _offsets(cloud)
    nnz = int(offsets[-1])
    off = ti.ndarray(ti.i32, shape=cloud.n + 1)
    off.from_numpy(offsets.astype(np.int32))
    cols = np.empty(nnz, np.int32)
    vals = np.empty(nnz, cloud.real)
    _fm_coefficients(cloud.x, cloud.volume, cloud.nbr, cloud.nbr_count, off, cols, vals, cloud.h, cloud.sigma,
                     cloud.kid, cloud.dim)
    k = sp.csr_matrix((vals.astype(np.float64, copy=False), cols, offsets.astype(np.int32)), shape=(cloud.n, cloud.n))
    k.sort_indices()
    return k


def strong_matrix(ops: Operators, gradient: str) -> sp.csr_matrix:
    """The strong Laplacian (-Δ)_ij = -sum_k A_ik.A_kj / (V_i V_k) (eq. 13), N x N CSR (not symmetric)."""
    a = ops.coefficient_matrices(gradient)
    inv_v = sp.diags(1.0 / ops.cloud.arrays.volume)
    left = sp.hstack(a, format="csr")                              # N x dN
    right = sp.vstack([inv_v @ ai for ai in a], format="csr")      # dN x N
    k = (-(inv_v @ (left @ right))).tocsr()
    k.sort_indices()
    return k


def laplacian_matrix(ops: Operators, laplacian: str, gradient: str = "r1") -> sp.csr_matrix:
    """The full N x N matrix of one of LAPLACIANS (the weak one by the reference SciPy product)."""
    if laplacian == "weak":
        return weak_matrix(ops, gradient)
    if laplacian == "fatehi_manzari":
        return fatehi_manzari_matrix(ops.cloud)
    if laplacian == "strong":
        return strong_matrix(ops, gradient)
    raise ValueError(f"diffusion.laplacian: expected one of {', '.join(LAPLACIANS)}, got {laplacian!r}")


# ---------------------------------------------------------------------------------------------
# Dirichlet systems


@dataclass
class System:
    """A Dirichlet problem on the interior unknowns: matrix @ u[interior] = rhs."""

    matrix: sp.csr_matrix
    rhs: np.ndarray
    interior: np.ndarray              # node index of each unknown (the numbering of matrix and rhs)
    symmetric: bool
    laplacian: str
    gradient: str
    times: dict = field(default_factory=dict)

    def expand(self, u_interior: np.ndarray, g: np.ndarray) -> np.ndarray:
        """The nodal field: the solution on the interior nodes, g on the fixed ones."""
        u = np.array(g, dtype=np.float64, copy=True)
        u[self.interior] = u_interior
        return u


def dirichlet(k: sp.csr_matrix, fixed: np.ndarray, rhs: np.ndarray, g: np.ndarray,
              interior: np.ndarray | None = None) -> tuple[sp.csr_matrix, np.ndarray, np.ndarray]:
    """Eliminate the fixed nodes: (K_II, rhs_I - K_IB g_B, interior) from a full N x N matrix (O(nnz), no K copy)."""
    fixed = np.asarray(fixed, bool)
    interior = np.flatnonzero(~fixed) if interior is None else np.asarray(interior)
    k_rows = k[interior]
    g_b = np.where(fixed, np.asarray(g, np.float64), 0.0)
    b = np.asarray(rhs, np.float64)[interior] - k_rows @ g_b
    number = np.full(len(fixed), -1, np.int64)
    number[interior] = np.arange(len(interior))
    keep = ~fixed[k_rows.indices]
    kept = np.zeros(len(keep) + 1, np.int64)
    np.cumsum(keep, out=kept[1:])
    indptr = kept[k_rows.indptr]
    k_ii = sp.csr_matrix((k_rows.data[keep], number[k_rows.indices[keep]].astype(np.int32), indptr),
                         shape=(len(interior), len(interior)))
    return k_ii, b, interior


def _cell_grid(xh: np.ndarray, radius: float, far: float):
    """Host cell list for the pattern search: cells >= R, coarsened if the grid would outnumber the nodes."""
    n, dim = xh.shape
    cell = max(radius, 0.5 * far)     # two cells cover the pattern radius
    lo = xh.min(axis=0)
    extent = xh.max(axis=0) - lo
    while True:
        gn = np.floor(extent / cell).astype(np.int64) + 1
        if np.prod(gn) <= 8 * n + 65536:
            break
        cell *= 1.5
    c = np.minimum(np.floor((xh - lo) / cell).astype(np.int64), gn - 1)
    lin = c[:, dim - 1].copy()
    for a in range(dim - 2, -1, -1):
        lin = lin * gn[a] + c[:, a]
    order = np.argsort(lin, kind="stable")
    counts = np.bincount(lin, minlength=int(np.prod(gn)))
    start = np.zeros(len(counts) + 1, np.int64)
    np.cumsum(counts, out=start[1:])
    reach = max(1, math.ceil(far / cell - 1e-12))
    return c.astype(np.int32), start.astype(np.int32), order.astype(np.int32), gn.astype(np.int32), reach


def weak_system(ops: Operators, gradient: str, s: np.ndarray, g: np.ndarray) -> System:
    """K_II u_I = V_I s_I - K_IB g_B for the weak Laplacian (eq. 16), assembled in Taichi without forming K.

    ``s`` (N,) is the source at the nodes (used on the interior ones), ``g`` (N,) the Dirichlet values
    (used on the fixed ones). Unknowns are numbered in cell order (``System.interior``).
    """
    times = {}
    t0 = time.perf_counter()
    c, gid = ops.cloud, gradient_id(gradient)
    a_vals, a_off, _ = coefficient_table(ops, gradient)
    ti.sync()
    times["coefficients"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    xh = c.positions()
    fixed = c.arrays.fixed
    far = 2.0 * c.radius * PAD
    cell_of, cell_start, order, gn, reach = _cell_grid(xh, c.radius, far)
    interior = order[~fixed[order]]                 # unknowns in cell order
    n_i = len(interior)
    unknown = np.full(c.n, -1, np.int32)
    unknown[interior] = np.arange(n_i, dtype=np.int32)
    counts = np.empty(n_i, np.int32)
    dummy = np.zeros(1, np.int32)
    args = (c.x, c.nbr, c.nbr_count, unknown, interior, cell_of, cell_start, order, gn)
    _weak_pattern(*args, dummy, counts, c.radius**2, far * far, False, gid, c.dim, reach)
    indptr = np.zeros(n_i + 1, np.int64)
    np.cumsum(counts, out=indptr[1:])
    nnz = int(indptr[-1])
    if nnz >= 2**31:
        raise CloudError(f"diffusion: the weak Laplacian would have {nnz} nonzeros, beyond the int32 index range")
    indptr = indptr.astype(np.int32)
    del counts
    indices = np.empty(nnz, np.int32)
    _weak_pattern(*args, indptr, indices, c.radius**2, far * far, True, gid, c.dim, reach)
    ti.sync()
    times["pattern"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    data = np.empty(nnz, c.real)
    rhs = np.empty(n_i, c.real)
    bad = np.zeros(2, np.int32)
    _weak_values(c.volume, c.nbr, c.nbr_count, a_vals, a_off, unknown, interior,
                 np.ascontiguousarray(s, dtype=c.real), np.ascontiguousarray(g, dtype=c.real),
                 indptr, indices, data, rhs, bad, gid)
    ti.sync()
    if bad.any():
        raise RuntimeError(f"weak_system: inconsistent neighbour list ({bad[0]} one-sided pairs, "
                           f"{bad[1]} entries outside the pattern); rebuild the cloud's neighbour list")
    k = sp.csr_matrix((data.astype(np.float64, copy=False), indices, indptr), shape=(n_i, n_i))
    k.has_sorted_indices = True
    times["values"] = time.perf_counter() - t0
    return System(matrix=k, rhs=rhs.astype(np.float64, copy=False), interior=interior.astype(np.int64),
                  symmetric=True, laplacian="weak", gradient=gradient, times=times)


def assemble(ops: Operators, laplacian: str, gradient: str, s: np.ndarray, g: np.ndarray) -> System:
    """The Dirichlet system of one of LAPLACIANS for source s (N,) and boundary values g (N,) (DESIGN.md §2)."""
    if laplacian == "weak":
        return weak_system(ops, gradient, s, g)
    t0 = time.perf_counter()
    cloud = ops.cloud
    k = laplacian_matrix(ops, laplacian, gradient)
    t1 = time.perf_counter()
    v = cloud.arrays.volume
    rhs = np.asarray(s, np.float64) * (v if laplacian == "fatehi_manzari" else 1.0)
    k_ii, b, interior = dirichlet(k, cloud.arrays.fixed, rhs, g)
    return System(matrix=k_ii, rhs=b, interior=interior, symmetric=SYMMETRIC[laplacian], laplacian=laplacian,
                  gradient=gradient, times={"matrix": t1 - t0, "dirichlet": time.perf_counter() - t1})
