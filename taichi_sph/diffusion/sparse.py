"""CSR products and Gauss-Seidel sweeps in Taichi, deterministic (the fine level of AMG-CG).

Every row is summed serially in its stored order and written by one thread, so a product is the same bit
for bit from run to run and whatever the number of threads; the products run row-parallel. The Gauss-Seidel
sweeps run over chunks of consecutive rows fixed by the caller (:func:`chunk_rows`; one chunk by default):
within a chunk the rows are updated one after the other and read the chunk's new values; across chunks they
read the values of the previous sweep (``x_old``), so a sweep does not depend on which thread ran which
chunk (hybrid Gauss-Seidel, Baker, Falgout, Kolev and Yang 2011).

A sweep is one range-for over PIECES consecutive pieces of each chunk. Taichi's CPU backend (1.7) gives each
of its T threads one contiguous block of max(512, ceil(m / T)) of a loop's m iterations, run in order, so with
PIECES = 512 a chunk's pieces run on one thread one after the other and the chunks run in parallel (a loop of
fewer than 1024 iterations would run on one thread). Each piece still waits for its chunk's previous piece
(a counter per chunk): under any other split of the loop the sweep stays the same, only slower.

The arrays are NumPy (the CPU backend reads them in place); sums are accumulated in float64 whatever the
storage precision of the matrix and the vectors.
"""

from dataclasses import dataclass
from typing import Optional

import numpy as np
import taichi as ti

from taichi_sph.core.device import CPU_MIN_BLOCK

_TI = {np.dtype(np.float32): ti.f32, np.dtype(np.float64): ti.f64}
PIECES = CPU_MIN_BLOCK     # pieces per chunk in a sweep's loop (module docstring)
SPIN_LIMIT = 1 << 36   # polls of a piece waiting for its chunk's previous one before the sweep is failed (minutes)


@ti.func
def _dot_row(lo, hi, indices: ti.template(), data: ti.template(), x: ti.template()):
    """sum_{p in [lo, hi)} a_p x_{j_p} in float64, in slot order."""
    acc = ti.cast(0.0, ti.f64)
    for p in range(lo, hi):
        acc += ti.cast(data[p], ti.f64) * ti.cast(x[indices[p]], ti.f64)
    return acc


@ti.kernel
def _matvec(indptr: ti.types.ndarray(), indices: ti.types.ndarray(), data: ti.types.ndarray(),
            x: ti.types.ndarray(), y: ti.types.ndarray(), beta: ti.f64, sign: ti.f64, out: ti.template()):
    """y = beta y + sign A x, row by row (y's old value is not read when beta = 0)."""
    for r in range(y.shape[0]):
        acc = sign * _dot_row(indptr[r], indptr[r + 1], indices, data, x)
        if beta != 0.0:
            acc += beta * ti.cast(y[r], ti.f64)
        y[r] = ti.cast(acc, out)


@ti.kernel
def _residual(indptr: ti.types.ndarray(), indices: ti.types.ndarray(), data: ti.types.ndarray(),
              x: ti.types.ndarray(), b: ti.types.ndarray(), res: ti.types.ndarray(), out: ti.template()):
    """res = b - A x, row by row."""
    for r in range(b.shape[0]):
        res[r] = ti.cast(ti.cast(b[r], ti.f64) - _dot_row(indptr[r], indptr[r + 1], indices, data, x), out)


@ti.kernel
def _gauss_seidel(indptr: ti.types.ndarray(), indices: ti.types.ndarray(), data: ti.types.ndarray(),
                  seg: ti.types.ndarray(), div: ti.types.ndarray(), x: ti.types.ndarray(),
                  x_old: ti.types.ndarray(), b: ti.types.ndarray(), chunks: ti.types.ndarray(),
                  done: ti.types.ndarray(), backward: ti.template(), from_zero: ti.template(), out: ti.template()):
    """One hybrid Gauss-Seidel sweep x_r += (b_r - sum_j a_rj x_j) / div_r, forward or backward in each chunk.

    ``seg[r]`` = (first slot with a column in r's chunk, the diagonal's slot, first slot past the chunk). In a
    forward sweep the columns before the chunk and after r hold the previous sweep's values (x_old), those
    of the chunk before r the new ones (x); backward, the other way round. ``from_zero`` (forward, x = 0):
    only the chunk's columns before r are nonzero. ``div_r`` = a_rr + sum_{j outside r's chunk} |a_rj| (the
    l1 variant, convergent whatever the coupling between chunks) or a_rr. ``done`` (chunks,) zeros: the pieces
    of each chunk finished (module docstring).
    """
    for piece in range((chunks.shape[0] - 1) * PIECES):
        ch, k = piece // PIECES, piece % PIECES
        spins, limit = ti.cast(0, ti.i64), ti.i64(SPIN_LIMIT)
        while ti.atomic_add(done[ch], 0) < k and spins < limit:   # the chunk's previous piece (normally done)
            spins += 1
        if spins >= limit:                         # never seen: a scheduler that would deadlock; flagged, not hung
            ti.atomic_add(done[chunks.shape[0] - 1], 1)
        lo, hi = chunks[ch], chunks[ch + 1]
        m = ti.cast(hi - lo, ti.i64)
        start, stop = ti.cast(m * k // PIECES, ti.i32), ti.cast(m * (k + 1) // PIECES, ti.i32)
        for t in range(stop - start):
            r = lo + start + t
            if ti.static(backward):                # piece k: the k-th from the chunk's end, rows descending
                r = hi - 1 - start - t
            first, d, last = seg[r, 0], seg[r, 1], seg[r, 2]
            acc = ti.cast(b[r], ti.f64)
            if ti.static(from_zero):
                acc -= _dot_row(first, d, indices, data, x)
            elif ti.static(backward):
                acc -= _dot_row(indptr[r], d, indices, data, x_old)
                acc -= _dot_row(d + 1, last, indices, data, x)
                acc -= _dot_row(last, indptr[r + 1], indices, data, x_old)
            else:
                acc -= _dot_row(indptr[r], first, indices, data, x_old)
                acc -= _dot_row(first, d, indices, data, x)
                acc -= _dot_row(d + 1, indptr[r + 1], indices, data, x_old)
            dr = ti.cast(div[r], ti.f64)
            if ti.static(not from_zero):       # x_r += (b - A x)_r / div_r: the l1 weight acts on x_r's old value
                acc += (dr - ti.cast(data[d], ti.f64)) * ti.cast(x_old[r], ti.f64)
            x[r] = ti.cast(acc / dr, out)
        ti.atomic_add(done[ch], 1)


@ti.kernel
def _sweep_residual(indptr: ti.types.ndarray(), indices: ti.types.ndarray(), data: ti.types.ndarray(),
                    seg: ti.types.ndarray(), div: ti.types.ndarray(), x: ti.types.ndarray(),
                    x_old: ti.types.ndarray(), res: ti.types.ndarray(), from_zero: ti.template(),
                    out: ti.template()):
    """res = b - A x right after a sweep, from the entries the sweep read old values at (about half the row).

    After the forward sweep from zero (x_old unused): res_r = (div_r - a_rr) x_r - sum over the columns before
    r's chunk and after r of a_rj x_j. After a backward sweep from x_old: res_r = (div_r - a_rr) dx_r - sum over
    the columns before r and past r's chunk of a_rj dx_j, dx = x - x_old (the sweep's own equation, subtracted).
    """
    for r in range(res.shape[0]):
        first, d, last = seg[r, 0], seg[r, 1], seg[r, 2]
        extra = ti.cast(div[r], ti.f64) - ti.cast(data[d], ti.f64)
        acc = ti.cast(0.0, ti.f64)
        if ti.static(from_zero):
            acc = extra * ti.cast(x[r], ti.f64)
            acc -= _dot_row(indptr[r], first, indices, data, x)
            acc -= _dot_row(d + 1, indptr[r + 1], indices, data, x)
        else:
            acc = extra * (ti.cast(x[r], ti.f64) - ti.cast(x_old[r], ti.f64))
            for p in range(indptr[r], d):
                j = indices[p]
                acc -= ti.cast(data[p], ti.f64) * (ti.cast(x[j], ti.f64) - ti.cast(x_old[j], ti.f64))
            for p in range(last, indptr[r + 1]):
                j = indices[p]
                acc -= ti.cast(data[p], ti.f64) * (ti.cast(x[j], ti.f64) - ti.cast(x_old[j], ti.f64))
        res[r] = ti.cast(acc, out)


@ti.kernel
def _segments(indptr: ti.types.ndarray(), indices: ti.types.ndarray(), data: ti.types.ndarray(),
              chunks: ti.types.ndarray(), rows: ti.i32, seg: ti.types.ndarray(), div: ti.types.ndarray(), l1: ti.i32,
              out: ti.template()) -> ti.i32:
    """seg and div of :func:`_gauss_seidel` per row (columns sorted; row r in chunk r // rows, as
    :func:`chunk_rows` cuts them); returns the number of rows without a diagonal."""
    missing = 0
    for r in range(seg.shape[0]):
        ch = r // rows
        lo, hi = chunks[ch], chunks[ch + 1]
        end = indptr[r + 1]
        first, d, last = end, -1, end
        off = ti.cast(0.0, ti.f64)
        for p in range(indptr[r], end):
            j = indices[p]
            if j >= lo and first == end:
                first = p
            if j == r:
                d = p
            if j >= hi and last == end:
                last = p
            if j < lo or j >= hi:
                off += ti.abs(ti.cast(data[p], ti.f64))
        seg[r, 0], seg[r, 1], seg[r, 2] = first, d, last
        if d < 0:
            missing += 1
        else:
            div[r] = ti.cast(ti.cast(data[d], ti.f64) + l1 * off, out)
    return missing


@ti.kernel
def _cast(src: ti.types.ndarray(), dst: ti.types.ndarray(), out: ti.template()):
    for p in range(src.shape[0]):
        dst[p] = ti.cast(src[p], out)


def cast(values: np.ndarray, dtype) -> np.ndarray:
    """``values.astype(dtype)`` (``values`` itself if it already is), converted by a parallel loop: the first
    writes to a fresh array of 10^8 entries are mostly page faults, which two threads take in half the time."""
    dtype = np.dtype(dtype)
    if values.dtype == dtype:
        return values
    dst = np.empty(values.shape, dtype)
    _cast(np.ascontiguousarray(values), dst, _TI[dtype])
    return dst


@ti.kernel
def _abs_row_sums(indptr: ti.types.ndarray(), data: ti.types.ndarray(), sums: ti.types.ndarray(), out: ti.template()):
    """out_r = sum_j |a_rj| (the Gershgorin weight of the local Jacobi prolongator smoothing)."""
    for r in range(sums.shape[0]):
        acc = ti.cast(0.0, ti.f64)
        for p in range(indptr[r], indptr[r + 1]):
            acc += ti.abs(ti.cast(data[p], ti.f64))
        sums[r] = ti.cast(acc, out)


def chunk_rows(n: int, rows: int) -> np.ndarray:
    """Boundaries (m + 1,) of consecutive chunks of ``rows`` rows (the last one shorter)."""
    return np.append(np.arange(0, n, rows), n).astype(np.int32)


@dataclass
class Csr:
    """A CSR matrix for the kernels above: indptr (n + 1,) and indices (nnz,) int32, data (nnz,), shape (n, m)."""

    indptr: np.ndarray
    indices: np.ndarray
    data: np.ndarray
    shape: tuple

    @classmethod
    def of(cls, a, dtype=None) -> "Csr":
        """The arrays of the SciPy matrix ``a``, shared where the types already match (no copy of an int32 CSR)."""
        a = a if a.format == "csr" else a.tocsr()
        dtype = a.dtype if dtype is None else np.dtype(dtype)
        return cls(np.ascontiguousarray(a.indptr, np.int32), np.ascontiguousarray(a.indices, np.int32),
                   np.ascontiguousarray(a.data, dtype), tuple(a.shape))

    @property
    def dtype(self):
        return self.data.dtype

    def matvec(self, x: np.ndarray, out: Optional[np.ndarray] = None) -> np.ndarray:
        """A x (into ``out`` if given, else a new vector of x's dtype)."""
        y = np.empty(self.shape[0], x.dtype) if out is None else out
        _matvec(self.indptr, self.indices, self.data, x, y, 0.0, 1.0, _TI[y.dtype])
        return y

    def __matmul__(self, x: np.ndarray) -> np.ndarray:
        return self.matvec(np.ascontiguousarray(x))

    def add_matvec(self, x: np.ndarray, y: np.ndarray) -> None:
        """y += A x in place."""
        _matvec(self.indptr, self.indices, self.data, x, y, 1.0, 1.0, _TI[y.dtype])

    def residual(self, x: np.ndarray, b: np.ndarray, out: Optional[np.ndarray] = None) -> np.ndarray:
        """b - A x."""
        r = np.empty_like(b) if out is None else out
        _residual(self.indptr, self.indices, self.data, x, b, r, _TI[r.dtype])
        return r

    def abs_row_sums(self) -> np.ndarray:
        """sum_j |a_ij| per row, in the matrix's dtype."""
        out = np.empty(self.shape[0], self.data.dtype)
        _abs_row_sums(self.indptr, self.data, out, _TI[out.dtype])
        return out


@dataclass
class GaussSeidel:
    """Hybrid Gauss-Seidel on a square :class:`Csr` with sorted columns, over fixed row chunks."""

    a: Csr
    seg: np.ndarray        # (n, 3) int32, see _gauss_seidel
    div: np.ndarray        # (n,) the divisor of each row (its diagonal, l1: plus its off-chunk |a_rj|)
    chunks: np.ndarray     # (m + 1,) chunk boundaries
    x_old: np.ndarray      # (n,) the previous sweep's values (work vector)
    done: np.ndarray       # (chunks + 1,) int32: pieces finished per chunk in the running sweep, stalls

    @classmethod
    def on(cls, a: Csr, rows: Optional[int] = None, l1: bool = False) -> "GaussSeidel":
        """Chunks of ``rows`` rows, swept in parallel (None: one chunk, plain Gauss-Seidel on one thread; a chunk
        border can cost CG iterations, docs/diffusion.md); ``l1``: the l1 divisors (convergent whatever the chunks,
        but they damp the rows near the borders). Raises ValueError if a row has no stored diagonal."""
        n = a.shape[0]
        rows = max(n, 1) if rows is None else rows
        chunks = chunk_rows(n, rows)
        seg = np.empty((n, 3), np.int32)
        div = np.empty(n, a.dtype)
        missing = _segments(a.indptr, a.indices, a.data, chunks, rows, seg, div, int(l1), _TI[a.dtype])
        if missing:
            raise ValueError(f"Gauss-Seidel: {missing} rows without a stored diagonal entry")
        return cls(a, seg, div, chunks, np.zeros(n, a.dtype), np.zeros(len(chunks), np.int32))

    @property
    def border_share(self) -> float:
        """The share of rows with entries in another chunk (0 for one chunk): the rows that read the previous
        sweep's values."""
        ip = self.a.indptr
        n = len(ip) - 1
        if n == 0:
            return 0.0
        border = (self.seg[:, 0] > ip[:-1]) | (self.seg[:, 2] < ip[1:])
        return float(np.count_nonzero(border)) / n

    def sweep(self, x: np.ndarray, b: np.ndarray, backward: bool) -> None:
        """One forward or backward sweep on x in place."""
        np.copyto(self.x_old, x)
        self.done.fill(0)
        a = self.a
        _gauss_seidel(a.indptr, a.indices, a.data, self.seg, self.div, x, self.x_old, b, self.chunks, self.done,
                      backward, False, _TI[x.dtype])
        self._check()

    def from_zero(self, b: np.ndarray, out: Optional[np.ndarray] = None) -> np.ndarray:
        """The forward sweep from x = 0 (reads only the chunk's columns below the diagonal), into ``out`` if
        given (overwritten), else a new vector."""
        x = np.zeros_like(b) if out is None else out
        self.done.fill(0)
        a = self.a
        _gauss_seidel(a.indptr, a.indices, a.data, self.seg, self.div, x, self.x_old, b, self.chunks, self.done,
                      False, True, _TI[x.dtype])
        self._check()
        return x

    def _check(self) -> None:
        if self.done[-1]:
            raise RuntimeError(f"Gauss-Seidel: {int(self.done[-1])} pieces of a sweep gave up waiting for the previous "
                               "piece of their chunk (this Taichi version schedules the sweep's loop differently; "
                               "use one chunk: GaussSeidel.on(a, rows=None))")

    def residual_after(self, x: np.ndarray, from_zero: bool, out: Optional[np.ndarray] = None) -> np.ndarray:
        """b - A x right after :meth:`from_zero` (``from_zero``) or a backward :meth:`sweep` gave x (half a pass),
        into ``out`` if given."""
        a, res = self.a, (np.empty_like(x) if out is None else out)
        _sweep_residual(a.indptr, a.indices, a.data, self.seg, self.div, x, self.x_old, res, from_zero, _TI[x.dtype])
        return res
