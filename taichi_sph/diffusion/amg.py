"""Smoothed-aggregation AMG whose fine level runs in Taichi (:mod:`.sparse`); pyamg below it.

The fine level holds almost all of the hierarchy's work on the weak Laplacian (operator complexity about
1.004: its coarse level has ~1/80 of the unknowns), so it is built and cycled here: pyamg's standard
aggregation on A itself (the strength matrix at theta = 0), the tentative prolongator of the candidates,
P = (I - omega D_l1^-1 A) T with pyamg's local Jacobi weights (D_l1 = sum_j |a_ij|, omega = 4/3) and
A_c = P^T A P; then pyamg's :func:`smoothed_aggregation_solver` on A_c with the same settings. The fine
level's smoother is the hybrid Gauss-Seidel of :class:`.sparse.GaussSeidel` over SMOOTHER_CHUNKS chunks of rows
(in parallel, with the l1 divisors on the rows that read another chunk) or one chunk where those rows are more than
BORDER_LIMIT of all (:func:`smoother`); its other products row-parallel: the cycle is deterministic and independent
of the thread count.
"""

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from taichi_sph.diffusion.sparse import Csr, GaussSeidel, cast

OMEGA = 4.0 / 3.0       # pyamg's default Jacobi prolongator damping
SWEEPS = ("symmetric", "single")
# two chunks: both cores of the reference machine sweep; fixed, so that the bits do not depend on the machine's
# thread count. Their border rows take the l1 divisors (with plain ones the hybrid sweep need not converge: it
# stalled CG on 3D systems), and above BORDER_LIMIT border rows one chunk is faster (docs/diffusion.md, "The
# smoother on two cores")
SMOOTHER_CHUNKS = 2
BORDER_LIMIT = 0.2
CHUNK_ROWS = 500_000   # fewer rows: one chunk, whose plain sweep takes fewer CG iterations than the l1 borders cost
#                        and sweeps as fast as two below it (docs/diffusion.md, "The smoother on two cores")


@dataclass
class FineLevel:
    """The fine level: A (float32 or float64 copy of the operator), its smoother, P (n, m) and R = P^T (m, n)."""

    a: Csr
    smoother: GaussSeidel
    p: Csr
    r: Csr


def _prolongator(a: sp.csr_matrix, a_csr: Csr, candidates: np.ndarray):
    """(T-smoothed P, coarse candidates) from pyamg's standard aggregation of A and its tentative prolongator."""
    from pyamg.aggregation import fit_candidates, standard_aggregation

    agg, _ = standard_aggregation(a)
    t, coarse_b = fit_candidates(agg, candidates)
    t = sp.csr_matrix(t)
    at = sp.csr_matrix(a @ t)
    weight = (OMEGA / a_csr.abs_row_sums()).astype(a.dtype)
    p = (t - sp.diags(weight) @ at).tocsr()
    p.sort_indices()
    return p, coarse_b


def hierarchy(a: sp.csr_matrix, dtype=np.float32, candidates: np.ndarray | None = None):
    """(FineLevel, pyamg MultilevelSolver of the coarse operator) for the symmetric matrix ``a`` stored in ``dtype``.

    ``a`` must have sorted indices and a stored diagonal; ``candidates`` (n, k): the near-null space (None:
    the constant).
    """
    import pyamg

    a_f = sp.csr_matrix((cast(a.data, dtype), a.indices, a.indptr), shape=a.shape)   # shares the index arrays
    a_csr = Csr.of(a_f)
    cand = np.ones((a.shape[0], 1), dtype) if candidates is None else np.ascontiguousarray(candidates, dtype)
    p, coarse_b = _prolongator(a_f, a_csr, cand)
    r = p.T.tocsr()
    coarse = (r @ (a_f @ p)).tocsr()
    coarse.sort_indices()
    ml = pyamg.smoothed_aggregation_solver(coarse, B=coarse_b, symmetry="hermitian", strength=None,
                                           improve_candidates=None, smooth=("jacobi", {"weighting": "local"}))
    fine = FineLevel(a_csr, smoother(a_csr), Csr.of(p), Csr.of(r))
    return fine, ml


def smoother(a: Csr) -> GaussSeidel:
    """The fine level's Gauss-Seidel: SMOOTHER_CHUNKS chunks with l1 divisors on their border rows from CHUNK_ROWS
    rows on, or one chunk (fewer rows, or border rows more than BORDER_LIMIT of all)."""
    if a.shape[0] < CHUNK_ROWS:
        return GaussSeidel.on(a)
    gs = GaussSeidel.on(a, rows=max(1, -(-a.shape[0] // SMOOTHER_CHUNKS)), l1=True)
    return gs if gs.border_share <= BORDER_LIMIT else GaussSeidel.on(a)


class FineCycle:
    """One V-cycle r -> M^-1 r: pre-smoothing, R of the fine residual, ``coarse`` (a callable b_c -> x_c, e.g.
    solvers.VCycle of the coarse hierarchy), P, post-smoothing.

    ``sweeps``: ``symmetric`` (forward and backward Gauss-Seidel before and after, as pyamg's default) or
    ``single`` (forward before, backward after: still a symmetric cycle, half the sweeps, more CG iterations).
    The residual after pre-smoothing comes from the last sweep's own equation (:meth:`.GaussSeidel.residual_after`).
    """

    def __init__(self, fine: FineLevel, coarse, sweeps: str = "single"):
        if sweeps not in SWEEPS:
            raise ValueError(f"sweeps: expected one of {', '.join(SWEEPS)}, got {sweeps!r}")
        self.fine, self.coarse, self.sweeps = fine, coarse, sweeps
        self.dtype = fine.a.dtype
        n = fine.a.shape[0]
        # work vectors of the cycle, allocated once (fresh N-sized arrays each cycle cost page faults)
        self._b, self._x, self._res = (np.empty(n, self.dtype) for _ in range(3))

    def __call__(self, r: np.ndarray) -> np.ndarray:
        fine, gs = self.fine, self.fine.smoother
        b, x, res = self._b, self._x, self._res
        np.copyto(b, r, casting="same_kind")
        gs.from_zero(b, out=x)
        if self.sweeps == "symmetric":
            gs.sweep(x, b, backward=True)
            gs.residual_after(x, from_zero=False, out=res)
        else:
            gs.residual_after(x, from_zero=True, out=res)
        coarse_x = np.ascontiguousarray(self.coarse(fine.r.matvec(res)), dtype=self.dtype)
        fine.p.add_matvec(coarse_x, x)
        if self.sweeps == "symmetric":
            gs.sweep(x, b, backward=False)
        gs.sweep(x, b, backward=True)
        return x.astype(np.float64)
