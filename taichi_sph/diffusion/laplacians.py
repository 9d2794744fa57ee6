"""Meshless Laplacians as SciPy sparse matrices and the Dirichlet problem on the interior unknowns (paper 2.3-2.5).

With V_i grad_i f = sum_j A_ij f_j (eq. 2; A_a, a < d, the components) and the k-sums over all
nodes, fixed ones included (docs/conventions.md §3):

===============  ======================================================  ==============================
name             matrix                                                  Dirichlet system on I
===============  ======================================================  ==============================
weak (eq. 16)    K = sum_a A_a^T diag(1/V) A_a  (SPD on I)               K_II u_I = V_I s_I - K_IB g_B
fatehi_manzari   K_ij = 2 V_i V_j gradW(r).r/|r|^2, K_ii = -sum K_ij     K_II u_I = V_I s_I - K_IB g_B
(eq. 17)         (r = x_j - x_i; gradW(r).r < 0: an SPD M-matrix on I)
strong (eq. 13)  (-Δ)_ij = -sum_k A_ik.A_kj / (V_i V_k)  (not symmetric)  (-Δ)_II u_I = s_I - (-Δ)_IB g_B
===============  ======================================================  ==============================

The weak system, the one used at large N (about 56-72 nonzeros per row in 2D with Wendland C2 and
h = 1.2 dx), is assembled by :func:`weak_system` without forming the full K: it is Gustavson's
sparse product run on the coefficient table of the neighbour lists (k in {i} + N(i), j in {k} + N(k)),
row by row within chunks of consecutive rows that run in parallel, each with its own window over its
columns (a dense accumulator and a two-level bitmap of the columns seen in the current row); the fixed
columns go straight into the right-hand side. The unknowns are numbered in cell order, so that each
row's columns lie in a narrow band; each row is read out of its bitmap in column order (canonical CSR).
:func:`weak_matrix` is the plain SciPy product, kept as the reference the fast path is tested against.

The Laplacians are a registry, :data:`LAPLACIANS` (name -> :class:`Laplacian`): adding one is a function that
returns its N x N matrix and an entry.
"""

import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np
import scipy.sparse as sp
import taichi as ti

from taichi_sph.errors import CloudError
from taichi_sph.core.kernels import grad_w
from taichi_sph.operators.gradients import CLASS, Operators, gradient_id, row_offsets

# ---------------------------------------------------------------------------------------------
# Taichi kernels


@ti.func
def _first_term(gid: ti.template()):
    """First index kk of the terms k of {i} + N(i) (kk = -1 stands for k = i; the class gradient has no A_kk)."""
    start = -1
    if ti.static(gid == CLASS):
        start = 0
    return start


@ti.func
def _term(i, kk, nbr: ti.template()):
    """The node k of term kk: i itself for kk = -1, else i's kk-th neighbour."""
    k = i
    if kk >= 0:
        k = nbr[i, kk]
    return k


@ti.func
def _row_end(k, a_off: ti.template(), gid: ti.template()):
    """End of row k's coefficients A_kj in the table (j in N(k), then the diagonal, which the class gradient lacks)."""
    end = a_off[k + 1]
    if ti.static(gid == CLASS):
        end -= 1
    return end


@ti.func
def _a_ki(i, k, nbr: ti.template(), nbr_count: ti.template(), a_off: ti.template()):
    """Slot of A_ki in the coefficient table: the diagonal if k = i, else i's place in k's neighbour list (-1: none)."""
    slot = a_off[i] + nbr_count[i]
    if k != i:
        slot = -1
        for m in range(nbr_count[k]):
            if nbr[k, m] == i:
                slot = a_off[k] + m
                break
    return slot


@ti.kernel
def _weak_tables(nbr: ti.types.ndarray(), nbr_count: ti.types.ndarray(), a_vals: ti.types.ndarray(),
                 a_off: ti.types.ndarray(), unknown: ti.types.ndarray(), g: ti.types.ndarray(),
                 col: ti.types.ndarray(), lift: ti.types.ndarray(), span: ti.types.ndarray(), gid: ti.template()):
    """Per coefficient A_kj: the unknown number of j (-1: fixed); per node k: lift_k = sum_{j fixed} A_kj g_j and
    the smallest and largest unknown of row k (j in N(k), then k itself unless the gradient is the class one)."""
    for k in range(nbr_count.shape[0]):
        base, cnt = a_off[k], nbr_count[k]
        acc = a_vals[base] * 0.0
        c_lo, c_hi = 1 << 30, -1
        for m in range(cnt + 1):
            j = k
            if m < cnt:
                j = nbr[k, m]
            uj = unknown[j]
            col[base + m] = uj
            if uj < 0:
                acc += a_vals[base + m] * g[j]        # the class gradient's A_kk is zero
            elif base + m < _row_end(k, a_off, gid):
                c_lo = ti.min(c_lo, uj)
                c_hi = ti.max(c_hi, uj)
        lift[k] = acc
        span[k, 0], span[k, 1] = c_lo, c_hi


@ti.kernel
def _weak_window(nbr: ti.types.ndarray(), nbr_count: ti.types.ndarray(), span: ti.types.ndarray(),
                 node: ti.types.ndarray(), lo: ti.types.ndarray(), hi: ti.types.ndarray(), gid: ti.template()):
    """Smallest and largest column of each interior row of K: the extremes of the rows k in {i} + N(i)."""
    for r in range(node.shape[0]):
        i = node[r]
        c_lo, c_hi = r, r
        for kk in range(_first_term(gid), nbr_count[i]):
            k = _term(i, kk, nbr)
            c_lo = ti.min(c_lo, span[k, 0])
            c_hi = ti.max(c_hi, span[k, 1])
        lo[r], hi[r] = c_lo, c_hi


@ti.func
def _lowest_bit(word):
    """Index of the lowest set bit of a nonzero u64 word."""
    return 63 - ti.cast(ti.math.clz(word & (~word + ti.u64(1))), ti.i32)


@ti.func
def _see(bits: ti.template(), summary: ti.template(), wb, sb, b):
    """Set bit b of the row's bitmap (and its word's summary bit); whether it was clear (column new to the row)."""
    q = b >> 6
    bit = ti.u64(1) << ti.u64(b & 63)
    word = bits[wb + q]
    if word == 0:
        s = sb + (q >> 6)
        summary[s] = summary[s] | (ti.u64(1) << ti.u64(q & 63))
    bits[wb + q] = word | bit
    return (word & bit) == 0


@ti.func
def _read_row(bits: ti.template(), summary: ti.template(), wb, sb, b_lo, b_hi, c0, acc_pool: ti.template(), base,
              indices: ti.template(), data: ti.template(), p, end, fill: ti.template()):
    """Number of columns in the row's bitmap (bits b_lo..b_hi), clearing it; with fill, also write them in
    increasing order from position p on (below end) with their accumulated values (else those arrays are unused)."""
    n = 0
    for sw in range(b_lo >> 12, (b_hi >> 12) + 1):
        s_word = summary[sb + sw]
        summary[sb + sw] = ti.u64(0)
        while s_word != 0:
            q = sw * 64 + _lowest_bit(s_word)
            s_word &= s_word - ti.u64(1)
            word = bits[wb + q]
            bits[wb + q] = ti.u64(0)
            if ti.static(fill):
                while word != 0:
                    b = q * 64 + _lowest_bit(word)
                    word &= word - ti.u64(1)
                    if p + n < end:
                        indices[p + n] = b + c0
                        data[p + n] = acc_pool[base + b]
                    n += 1
            else:
                n += ti.cast(ti.math.popcnt(word), ti.i32)
    return n


@ti.kernel
def _weak_count(nbr: ti.types.ndarray(), nbr_count: ti.types.ndarray(), a_off: ti.types.ndarray(),
                col: ti.types.ndarray(), node: ti.types.ndarray(), chunk_rows: ti.types.ndarray(),
                window: ti.types.ndarray(), lo: ti.types.ndarray(), hi: ti.types.ndarray(),
                bits: ti.types.ndarray(), summary: ti.types.ndarray(), counts: ti.types.ndarray(),
                gid: ti.template()):
    """Number of distinct columns of each interior row of K (Gustavson's symbolic pass): the population of the
    row's bitmap over the chunk's column window, cleared after each row (window: see _weak_fill)."""
    for ch in range(chunk_rows.shape[0] - 1):
        c0, wb, sb = window[ch, 0], window[ch, 2], window[ch, 3]
        for r in range(chunk_rows[ch], chunk_rows[ch + 1]):   # serial within a chunk: the bitmap is the row's
            i = node[r]
            for kk in range(_first_term(gid), nbr_count[i]):
                k = _term(i, kk, nbr)
                for t in range(a_off[k], _row_end(k, a_off, gid)):
                    uj = col[t]
                    if uj >= 0:
                        _see(bits, summary, wb, sb, uj - c0)
            counts[r] = _read_row(bits, summary, wb, sb, lo[r] - c0, hi[r] - c0, c0, counts, 0, counts, counts,
                                  0, 0, False)


@ti.kernel
def _weak_fill(volume: ti.types.ndarray(), nbr: ti.types.ndarray(), nbr_count: ti.types.ndarray(),
               a_vals: ti.types.ndarray(), a_off: ti.types.ndarray(), col: ti.types.ndarray(),
               lift: ti.types.ndarray(), node: ti.types.ndarray(), s: ti.types.ndarray(),
               chunk_rows: ti.types.ndarray(), window: ti.types.ndarray(), lo: ti.types.ndarray(),
               hi: ti.types.ndarray(), acc_pool: ti.types.ndarray(), bits: ti.types.ndarray(),
               summary: ti.types.ndarray(), indptr: ti.types.ndarray(), indices: ti.types.ndarray(),
               data: ti.types.ndarray(), rhs: ti.types.ndarray(), bad: ti.types.ndarray(), gid: ti.template()):
    """K_ij = sum_k A_ki.A_kj / V_k (eq. 16) into CSR rows of I, and rhs_i = V_i s_i - sum_k A_ki.lift_k / V_k.

    Gustavson's numeric pass with a dense accumulator over the chunk's column window and a two-level
    bitmap of the columns seen in the current row (one bit per column, one summary bit per word): the
    row is read out of the bitmap in increasing column order (canonical CSR, no sort), clearing it.
    window[ch] = (first column, accumulator offset, bitmap word offset, summary word offset).
    """
    for ch in range(chunk_rows.shape[0] - 1):
        c0, base, wb, sb = window[ch, 0], window[ch, 1], window[ch, 2], window[ch, 3]
        for r in range(chunk_rows[ch], chunk_rows[ch + 1]):   # serial within a chunk: the bitmap is the row's
            i = node[r]
            acc = 0.0
            for kk in range(_first_term(gid), nbr_count[i]):
                k = _term(i, kk, nbr)
                slot_ki = _a_ki(i, k, nbr, nbr_count, a_off)
                if slot_ki < 0:
                    ti.atomic_add(bad[0], 1)   # one-sided neighbour pair
                else:
                    w = a_vals[slot_ki] / volume[k]
                    acc -= w.dot(lift[k])
                    for t in range(a_off[k], _row_end(k, a_off, gid)):
                        uj = col[t]
                        if uj >= 0:
                            c = w.dot(a_vals[t])
                            b = uj - c0
                            fresh = _see(bits, summary, wb, sb, b)
                            acc_pool[base + b] = ti.select(fresh, c, acc_pool[base + b] + c)
            rhs[r] = volume[i] * s[i] + acc
            p, end = indptr[r], indptr[r + 1]
            p += _read_row(bits, summary, wb, sb, lo[r] - c0, hi[r] - c0, c0, acc_pool, base, indices, data,
                           p, end, True)
            if p != end:
                ti.atomic_add(bad[1], 1)


@ti.kernel
def _fm_coefficients(x: ti.types.ndarray(), volume: ti.types.ndarray(), nbr: ti.types.ndarray(),
                     nbr_count: ti.types.ndarray(), offsets: ti.types.ndarray(), cols: ti.types.ndarray(),
                     vals: ti.types.ndarray(), h: float, sig: float, kid: ti.template(), dim: ti.template()):
    """CSR rows of eq. 17 times V_i: K_ij = 2 V_i V_j gradW(r).r/|r|^2 < 0 (r = x_j - x_i), then K_ii = -sum_j K_ij."""
    for i in range(x.shape[0]):
        xi, base, vi = x[i], offsets[i], volume[i]
        diag = 0.0
        for k in range(nbr_count[i]):
            j = nbr[i, k]
            r = x[j] - xi
            kij = 2.0 * vi * volume[j] * grad_w(kid, dim, r, h, sig).dot(r) / r.norm_sqr()
            cols[base + k] = j
            vals[base + k] = kij
            diag -= kij
        last = base + nbr_count[i]
        cols[last] = i
        vals[last] = diag


# ---------------------------------------------------------------------------------------------
# Matrices


def coefficient_table(ops: Operators, gradient: str):
    """A_kj (eq. 2) as a device ndarray (nnz, d) in neighbour-list CSR layout, and its row offsets (N + 1,)."""
    _, _, vals, off, offsets = ops.coefficient_triplets(gradient)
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
    """V_i times the Fatehi-Manzari Laplacian of eq. 17, N x N CSR from Taichi-written rows.

    The sign is the paper's eq. 17, (-Δ)_ij = 2 V_j gradW(r).r/|r|^2 (negative off the diagonal), which
    makes K positive definite, and the patch-test oracle (K u)_i = -V_i a.grad^R0*_i 1 holds with it
    (docs/conventions.md §3).
    """
    offsets = row_offsets(cloud)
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
    return _entry(laplacian).matrix(ops, gradient)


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


def cell_order(xh: np.ndarray, cell: float) -> np.ndarray:
    """A permutation sorting nodes by cells of size ``cell`` (last axis slowest): rows of K stay narrow bands."""
    c = np.floor((xh - xh.min(axis=0)) / cell).astype(np.int64)
    return np.lexsort(tuple(c[:, a] for a in range(xh.shape[1]))).astype(np.int32)


def _chunks(lo: np.ndarray, hi: np.ndarray, max_chunks: int, pool_limit: int):
    """Split the rows into consecutive chunks, each with a window over its columns [min lo, max hi]: its row
    range, window[ch] = (first column, accumulator, bitmap word and summary word offsets), and the pool sizes."""
    n = len(lo)
    chunks = max(1, min(max_chunks, n // 64))
    while True:
        rows = np.linspace(0, n, chunks + 1).round().astype(np.int64)
        rows = np.unique(rows)
        col_lo = np.minimum.reduceat(lo, rows[:-1])
        col_hi = np.maximum.reduceat(hi, rows[:-1])
        width = (col_hi - col_lo + 1).astype(np.int64)
        if chunks == 1 or width.sum() <= pool_limit:
            break
        chunks = max(1, chunks // 2)
    words = (width >> 6) + 1
    sizes = np.stack([width, words, (words >> 6) + 1])
    offsets = np.zeros((3, len(width) + 1), np.int64)
    np.cumsum(sizes, axis=1, out=offsets[:, 1:])
    window = np.stack([col_lo, *offsets[:, :-1]], axis=1).astype(np.int32)
    return rows.astype(np.int32), window, [int(v) for v in offsets[:, -1]]


def _per_node(ops: Operators, **arrays) -> None:
    """ValueError unless each array holds one finite real value per node (the kernels read N of them, past a
    shorter one's end; a NaN source gave u all NaN with no note) and the cloud has fixed nodes (without them the
    Dirichlet problem has no boundary: its matrix is singular)."""
    for name, a in arrays.items():
        if np.shape(a) != (ops.cloud.n,):
            raise ValueError(f"{name}: expected one value per node, shape ({ops.cloud.n},); got shape {np.shape(a)}")
        a = np.asarray(a)
        if a.dtype.kind not in "fiub" or not np.all(np.isfinite(a)):
            what = "complex values" if a.dtype.kind == "c" else "non-finite values" if a.dtype.kind in "fiub" else \
                f"values of type {a.dtype}"
            raise ValueError(f"{name}: expected finite real values at the nodes, got {what}")
    if not np.any(ops.cloud.arrays.fixed):
        raise ValueError("cloud: has no fixed nodes, so the Dirichlet problem has no boundary and its matrix is "
                         "singular; give the cloud boundary layers (make_cloud(..., layers=2)) or fixed nodes")


def weak_system(ops: Operators, gradient: str, s: np.ndarray, g: np.ndarray, max_chunks: int | None = None
                ) -> System:
    """K_II u_I = V_I s_I - K_IB g_B for the weak Laplacian (eq. 16), assembled in Taichi without forming K.

    ``s`` (N,) is the source at the nodes (used on the interior ones), ``g`` (N,) the Dirichlet values
    (used on the fixed ones). Unknowns are numbered in cell order (``System.interior``); the rows are
    split into chunks that run in parallel, each one row after the other with its own column window
    (Gustavson's sparse product, on the coefficient table of the neighbour lists).
    """
    from taichi_sph import runtime

    _per_node(ops, s=s, g=g)
    times = {}
    t0 = time.perf_counter()
    c, gid = ops.cloud, gradient_id(gradient)
    a_vals, a_off, _ = coefficient_table(ops, gradient)
    ti.sync()
    times["coefficients"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    fixed = c.arrays.fixed
    order = cell_order(c.positions(), c.radius)
    interior = order[~fixed[order]]                 # unknowns in cell order
    n_i = len(interior)
    unknown = np.full(c.n, -1, np.int32)
    unknown[interior] = np.arange(n_i, dtype=np.int32)
    col = ti.ndarray(ti.i32, shape=a_vals.shape[0])
    lift = ti.ndarray(ti.types.vector(c.dim, c.ti_real), shape=c.n)
    span = np.empty((c.n, 2), np.int32)
    _weak_tables(c.nbr, c.nbr_count, a_vals, a_off, unknown, np.ascontiguousarray(g, dtype=c.real), col, lift,
                 span, gid)
    lo, hi = np.empty(n_i, np.int32), np.empty(n_i, np.int32)
    _weak_window(c.nbr, c.nbr_count, span, interior, lo, hi, gid)
    del span
    if max_chunks is None:       # Taichi's CPU threads take a range-for in blocks of 512 iterations: 4 blocks
        max_chunks = 2048 if runtime.current().arch == "cpu" else 16384
    chunk_rows, window, pool = _chunks(lo, hi, max_chunks, pool_limit=max(24 * n_i, 1 << 24))
    bits = np.zeros(pool[1], np.uint64)
    summary = np.zeros(pool[2], np.uint64)
    counts = np.empty(n_i, np.int32)
    _weak_count(c.nbr, c.nbr_count, a_off, col, interior, chunk_rows, window, lo, hi, bits, summary, counts, gid)
    indptr = np.zeros(n_i + 1, np.int64)
    np.cumsum(counts, out=indptr[1:])
    del counts
    nnz = int(indptr[-1])
    if nnz >= 2**31:
        raise CloudError(f"diffusion: the weak Laplacian would have {nnz} nonzeros, beyond the int32 index range")
    indptr = indptr.astype(np.int32)
    times["pattern"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    acc_pool = np.empty(pool[0], c.real)
    indices = np.empty(nnz, np.int32)
    data = np.empty(nnz, c.real)
    rhs = np.empty(n_i, c.real)
    bad = np.zeros(2, np.int32)
    _weak_fill(c.volume, c.nbr, c.nbr_count, a_vals, a_off, col, lift, interior,
               np.ascontiguousarray(s, dtype=c.real), chunk_rows, window, lo, hi, acc_pool, bits, summary, indptr,
               indices, data, rhs, bad, gid)
    ti.sync()
    if bad.any():
        raise RuntimeError(f"weak_system: inconsistent neighbour list ({bad[0]} one-sided pairs, "
                           f"{bad[1]} rows whose pattern changed); rebuild the cloud's neighbour list")
    k = sp.csr_matrix((data.astype(np.float64, copy=False), indices, indptr), shape=(n_i, n_i))
    k.has_sorted_indices = True          # rows read out of the bitmap in column order, no duplicates
    times["values"] = time.perf_counter() - t0
    return System(matrix=k, rhs=rhs.astype(np.float64, copy=False), interior=interior.astype(np.int64),
                  symmetric=True, laplacian="weak", gradient=gradient, times=times)


@dataclass(frozen=True)
class Laplacian:
    """A registry entry: the full N x N matrix (ops, gradient) -> CSR; whether it is symmetric; whether it is
    V_i times the operator (then the Dirichlet right-hand side is V_i s_i); and an optional fast path
    (ops, gradient, s, g) -> System that :func:`assemble` uses instead of the full matrix."""

    matrix: Callable[[Operators, str], sp.csr_matrix]
    symmetric: bool
    volume_weighted: bool
    system: Optional[Callable[..., System]] = None


LAPLACIANS = {
    "weak": Laplacian(weak_matrix, symmetric=True, volume_weighted=True, system=weak_system),
    "fatehi_manzari": Laplacian(lambda ops, gradient: fatehi_manzari_matrix(ops.cloud), symmetric=True,
                                volume_weighted=True),
    "strong": Laplacian(strong_matrix, symmetric=False, volume_weighted=False),
}


def _entry(laplacian: str) -> Laplacian:
    if laplacian not in LAPLACIANS:
        raise ValueError(f"diffusion.laplacian: expected one of {', '.join(LAPLACIANS)}, got {laplacian!r}")
    return LAPLACIANS[laplacian]


def assemble(ops: Operators, laplacian: str, gradient: str, s: np.ndarray, g: np.ndarray) -> System:
    """The Dirichlet system of a registered Laplacian for source s (N,) and boundary values g (N,)
    (docs/conventions.md §3)."""
    entry = _entry(laplacian)
    gradient_id(gradient)   # ValueError naming it, also for fatehi_manzari, which uses none
    _per_node(ops, s=s, g=g)
    if entry.system is not None:
        return entry.system(ops, gradient, s, g)
    t0 = time.perf_counter()
    cloud = ops.cloud
    k = entry.matrix(ops, gradient)
    t1 = time.perf_counter()
    v = cloud.arrays.volume
    rhs = np.asarray(s, np.float64) * (v if entry.volume_weighted else 1.0)
    k_ii, b, interior = dirichlet(k, cloud.arrays.fixed, rhs, g)
    return System(matrix=k_ii, rhs=b, interior=interior, symmetric=entry.symmetric, laplacian=laplacian,
                  gradient=gradient, times={"matrix": t1 - t0, "dirichlet": time.perf_counter() - t1})
