"""Linear solvers for the diffusion systems: plain functions (matrix, rhs) -> (x, info).

``direct``    SuperLU (scipy.sparse.linalg.splu; SPD: minimum degree on A + A^T without pivoting);
``cg``        preconditioned conjugate gradients (:func:`pcg`, in pyamg's ``krylov.cg`` convention) for the symmetric
              positive definite ones (weak, Fatehi-Manzari);
``gmres``     restarted GMRES(50), and ``bicgstab`` (SciPy), for the non-symmetric strong Laplacian;
``auto``      symmetric: direct up to DIRECT_LIMIT_SPD unknowns, else CG (AMG-CG is 6 times faster than LU at 4e4
              on the weak R1 Laplacian); non-symmetric: direct up to DIRECT_LIMIT unknowns (GMRES stalls on the
              strong Laplacian of poorly compatible clouds, whose spectrum reaches Re < 0), else GMRES; never
              direct beyond DIRECT_NNZ_LIMIT nonzeros (3D fill-in).

The iterative solvers are preconditioned by one V-cycle of pyamg's smoothed aggregation (``amg``):
symmetric Gauss-Seidel smoothing, prolongator smoothing with local (eigenvalue-free) Jacobi weights (the
default power-iteration estimate of the spectral radius cost 3/4 of the set-up on the weak Laplacian for
3-7 fewer iterations in 30-38), the hierarchy stored in float32 (half the memory traffic of a cycle; CG, its
residuals and its stopping test stay in float64; ``amg64`` keeps the hierarchy in float64), and the cycle
run by :class:`VCycle` without the two extra fine residuals of pyamg's ``aspreconditioner``.
With ``backend: taichi`` (the default for CG when Taichi runs on the CPU) CG's products and the fine level
of the hierarchy run in Taichi (:mod:`.amg`, :mod:`.sparse`): one forward Gauss-Seidel sweep before the
coarse correction and one backward after, pyamg's hierarchy below the fine level; deterministic and
independent of the thread count.
``amg_parity`` builds the same hierarchy on the near-null space of the weak Laplacian on a lattice: the
constant and the 2^d - 1 parity modes of :func:`parity_modes` (they have a vanishing collocated gradient,
so K barely sees them and smoothing cannot reduce them); it needs the unknowns' ``coordinates``.

A solver that does not converge never raises: ``info`` says ``converged: False`` with the residual it
reached. ``info`` = {method, preconditioner, iterations, residual (relative, ||b - A x|| / ||b||,
recomputed in float64), converged, time, setup_time, solve_time, note} (Krylov: and backend).
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from taichi_sph.config import MIN_TOL

METHODS = ("auto", "direct", "cg", "gmres", "bicgstab")
PRECONDITIONERS = ("amg", "amg64", "amg_parity", "none")
BACKENDS = ("auto", "taichi", "pyamg")
DIRECT_LIMIT = 100_000          # auto: a direct factorisation up to this many unknowns (non-symmetric) ...
DIRECT_LIMIT_SPD = 25_000       # ... (symmetric positive definite) ...
DIRECT_NNZ_LIMIT = 8_000_000    # ... and nonzeros (2D weak R1 at 1e5: 6.3e6, LU 13 s, 2.4 GB; 3D fills far more)
DIRECT_LIMIT_3D = 3_000         # ... in 3D, either symmetry (3D weak 1e4: LU 9.4 s, AMG-CG 0.54 s; at 3e3 even)
MAX_ITERATIONS = 2000           # default iteration cap of the Krylov solvers
GMRES_RESTART = 50
ACCURACY_SLACK = 100.0          # an iterative solve is called converged if its true residual is below slack * tol
CYCLE_GROWTH_LIMIT = 1e4        # a V-cycle M with |A M r| / |r| above this on a random r diverges: not used


def relative_residual(a, x: np.ndarray, b: np.ndarray) -> float:
    """||b - A x|| / ||b|| (the absolute residual when b = 0)."""
    r = b - a @ x
    nr, nb = math.sqrt(_dot(r, r)), math.sqrt(_dot(b, b))
    return nr / nb if nb > 0 else nr


def choose(n: int, symmetric: bool, method: str = "auto", nnz: int = 0, dim: int = 2) -> str:
    """The method ``auto`` stands for at this size (unknowns, nonzeros), symmetry and dimension of the cloud."""
    if method != "auto":
        return method
    limit = DIRECT_LIMIT_3D if dim == 3 else DIRECT_LIMIT_SPD if symmetric else DIRECT_LIMIT
    if n <= limit and nnz <= DIRECT_NNZ_LIMIT:
        return "direct"
    return "cg" if symmetric else "gmres"


def _dot(u: np.ndarray, v: np.ndarray) -> float:
    """Inner product without BLAS threads (OpenBLAS's threaded ddot crawls when the cores are shared)."""
    return float(np.einsum("i,i->", u, v))


class VCycle:
    """One V-cycle of a pyamg hierarchy, r -> M^-1 r, run in the hierarchy's precision.

    pyamg's own ``aspreconditioner`` calls ``solve(maxiter=1)``, which also forms the fine residual before
    and after the cycle: two extra fine-level products per application.
    """

    def __init__(self, ml, dtype=np.float64):
        self.ml, self.levels, self.dtype = ml, ml.levels, np.dtype(dtype)

    def _cycle(self, lvl: int, b: np.ndarray) -> np.ndarray:
        level = self.levels[lvl]
        a = level.A
        x = np.zeros_like(b)
        level.presmoother(a, x, b)
        coarse_b = level.R @ (b - a @ x)
        if lvl == len(self.levels) - 2:
            coarse_x = np.asarray(self.ml.coarse_solver(self.levels[-1].A, coarse_b), dtype=b.dtype)
        else:
            coarse_x = self._cycle(lvl + 1, coarse_b)
        x += level.P @ coarse_x
        level.postsmoother(a, x, b)
        return x

    def __call__(self, r: np.ndarray) -> np.ndarray:
        b = np.ascontiguousarray(r, dtype=self.dtype)
        if len(self.levels) == 1:
            x = np.asarray(self.ml.coarse_solver(self.levels[0].A, b))
        else:
            x = self._cycle(0, b)
        return x.astype(np.float64, copy=False)


def sorted_csr(a: sp.spmatrix) -> sp.spmatrix:
    """``a`` as CSR with sorted column indices (sorted in place when ``a`` already is a CSR matrix)."""
    a = a if sp.isspmatrix_csr(a) or isinstance(a, sp.csr_array) else sp.csr_matrix(a)
    if not a.has_sorted_indices:
        a.sort_indices()
    return a


def parity_modes(x: np.ndarray, spacing: float) -> np.ndarray:
    """(n, 2^d): the constant and the products of (-1)^(m_a), m = round((x - min x) / spacing) the lattice indices.

    On a lattice these modes are even about every node, so every collocated gradient of them vanishes away
    from the boundary (docs/diffusion.md); on other clouds they are mere extra candidates.
    """
    m = np.rint((x - x.min(axis=0)) / spacing).astype(np.int64)
    sign = 1.0 - 2.0 * (m % 2)                                   # (-1)^(m_a), (n, d)
    modes = [np.ones(len(x))]
    for a in range(x.shape[1]):
        modes += [mode * sign[:, a] for mode in modes]
    return np.column_stack(modes)


def cycle_growth(a, m, n: int) -> float:
    """|A M r| / |r| for a random r (seed 0): about 1 for a preconditioner M of A, huge or not finite for a V-cycle
    whose smoother diverges."""
    r = np.random.default_rng(0).standard_normal(n)
    with np.errstate(all="ignore"):
        try:
            z = np.asarray(m(r), np.float64)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError):   # e.g. the coarse pinv of a non-finite level
            return math.inf
        if not np.all(np.isfinite(z)):
            return math.inf
        az = a @ z
    growth = math.sqrt(_dot(az, az) / _dot(r, r))
    return growth if math.isfinite(growth) else math.inf


def amg_preconditioner(a: sp.spmatrix, symmetric: bool, dtype=np.float32, candidates: np.ndarray | None = None):
    """Smoothed-aggregation AMG (pyamg) set up on ``a`` stored in ``dtype``: (VCycle, hierarchy).

    ``candidates`` (n, m): the near-null space the aggregates interpolate (None: the constant vector).
    Sorts the column indices of ``a`` in place if they are not (the same matrix).
    """
    import pyamg

    # the float32 copy shares the index arrays with ``a``: pyamg's in-place sort would scramble an unsorted ``a``
    a = sorted_csr(a)
    # at pyamg's default theta = 0 every stored entry is a strong connection, so A itself is the strength
    # matrix (the same aggregates and hierarchy, tested equal) without the two scaled copies of A
    # symmetric_strength_of_connection makes; an explicit zero would not be, so then the default runs
    strength = None if np.all(a.data != 0) else "symmetric"
    ml = pyamg.smoothed_aggregation_solver(
        sp.csr_matrix(a, dtype=dtype), symmetry="hermitian" if symmetric else "nonsymmetric", strength=strength,
        B=None if candidates is None else np.ascontiguousarray(candidates, dtype=dtype), improve_candidates=None, smooth=("jacobi", {"weighting": "local"}))
    return VCycle(ml, dtype), ml


def fine_amg_preconditioner(a: sp.spmatrix, dtype=np.float32, candidates: np.ndarray | None = None,
                            sweeps: str = "single"):
    """Smoothed-aggregation AMG with the fine level in Taichi (:mod:`.amg`) for a symmetric ``a``: (cycle, pyamg
    hierarchy of the coarse operator). ``sweeps``: of :class:`.amg.FineCycle` (``single``: one forward
    Gauss-Seidel sweep before the coarse correction, one backward after; more iterations than ``symmetric``,
    less work in all on the weak Laplacian). Needs Taichi initialised on the CPU; sorts ``a``'s indices in place."""
    from taichi_sph.diffusion import amg

    a = sorted_csr(a)
    fine, ml = amg.hierarchy(a, dtype, candidates)
    return amg.FineCycle(fine, VCycle(ml, dtype), sweeps), ml


def pcg(a, b: np.ndarray, x0: np.ndarray | None = None, tol: float = 1e-10, maxiter: int = MAX_ITERATIONS, M=None,
        callback=None, residuals: list | None = None) -> tuple[np.ndarray, int]:
    """Preconditioned CG in pyamg's convention (``pyamg.krylov.cg``): (x, info).

    Stops when ||b - A x|| <= tol ||b|| (recursive residual). info = 0: converged; info = maxiter: not
    converged in maxiter iterations; info = -1: breakdown (p.Ap <= 0 or not finite: A or M not positive
    definite). ``M`` is a callable r -> M^-1 r (a :class:`VCycle`); ``callback(x)`` runs after each
    iteration; ``residuals``, a list, receives the recursive residual norms (the initial one first).
    """
    b = np.asarray(b, np.float64)
    x = np.zeros_like(b) if x0 is None else np.array(x0, np.float64)
    r = b - a @ x if x0 is not None else b.copy()
    target = tol * math.sqrt(_dot(b, b))
    norm_r = math.sqrt(_dot(r, r))
    if residuals is not None:
        residuals[:] = [norm_r]
    if norm_r <= target:
        return x, 0
    z = M(r) if M is not None else r.copy()
    p = z.copy()
    rz = _dot(r, z)
    q, step = np.empty_like(b), np.empty_like(b)          # work vectors: no N-sized temporaries per iteration
    # sparse.Csr (duck-typed: this module imports Taichi's kernels only for the taichi backend) writes A p into q
    into = a.matvec if hasattr(a, "add_matvec") else None
    for _ in range(maxiter):
        if into is not None:
            into(p, out=q)
        else:
            q = a @ p
        pq = _dot(p, q)
        if not (pq > 0 and math.isfinite(pq)):
            return x, -1
        alpha = rz / pq
        x += np.multiply(p, alpha, out=step)
        r -= np.multiply(q, alpha, out=step)
        norm_r = math.sqrt(_dot(r, r))
        if residuals is not None:
            residuals.append(norm_r)
        if callback is not None:
            callback(x)
        if norm_r <= target:
            return x, 0
        z = M(r) if M is not None else r
        rz_new = _dot(r, z)
        p *= rz_new / rz
        p += z
        rz = rz_new
    return x, maxiter


def direct(a: sp.spmatrix, b: np.ndarray, symmetric: bool = False) -> tuple[np.ndarray, dict]:
    """Sparse LU (SuperLU) solve; a singular or failed factorisation is reported, not raised."""
    t0 = time.perf_counter()
    info = {"method": "direct", "preconditioner": None, "iterations": 0, "note": None}
    try:
        if symmetric:   # SPD: no pivoting, minimum degree on A + A^T (10 times faster than with pivoting at 1e4)
            lu = spla.splu(sp.csc_matrix(a), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                           options={"SymmetricMode": True})
        else:
            lu = spla.splu(sp.csc_matrix(a), permc_spec="COLAMD")
        t1 = time.perf_counter()
        x = lu.solve(np.asarray(b, np.float64))
        info["factor_nnz"] = int(lu.L.nnz + lu.U.nnz)
    except (RuntimeError, MemoryError) as exc:      # "Factor is exactly singular", out of memory
        t1 = time.perf_counter()
        x = np.zeros(len(b))
        info["note"] = f"direct solve failed: {exc}"
    t2 = time.perf_counter()
    res = relative_residual(a, x, b) if np.all(np.isfinite(x)) else math.inf
    info.update(residual=res, converged=info["note"] is None and math.isfinite(res) and res <= 1e-6,
                setup_time=t1 - t0, solve_time=t2 - t1, time=t2 - t0)
    return x, info


def krylov(a: sp.spmatrix, b: np.ndarray, method: str = "cg", tol: float = 1e-10, symmetric: bool = True,
           maxiter: int = MAX_ITERATIONS, preconditioner: str = "amg", x0: np.ndarray | None = None,
           coordinates: tuple[np.ndarray, float] | None = None, backend: str = "auto") -> tuple[np.ndarray, dict]:
    """CG, GMRES(50) or BiCGStab to a relative residual ``tol``, AMG-preconditioned (or ``preconditioner: none``).

    ``coordinates`` = (positions of the unknowns (n, d), lattice spacing): needed by ``amg_parity``.
    ``backend``: ``taichi`` (CG only: the products of CG and the fine AMG level in Taichi, :mod:`.amg`),
    ``pyamg`` (SciPy products, pyamg's hierarchy and smoother) or ``auto`` (taichi for CG when Taichi runs on
    the CPU, else pyamg).
    """
    if preconditioner not in PRECONDITIONERS:
        raise ValueError(f"preconditioner: expected one of {', '.join(PRECONDITIONERS)}, got {preconditioner!r}")
    if preconditioner == "amg_parity" and coordinates is None:
        raise ValueError("preconditioner: amg_parity needs the coordinates of the unknowns")
    backend = choose_backend(backend, method, symmetric)
    t0 = time.perf_counter()
    info: dict = {"method": method, "preconditioner": preconditioner, "backend": backend, "note": None}
    m, fallback = None, None
    if backend == "taichi":
        from taichi_sph import runtime
        from taichi_sph.diffusion.sparse import Csr

        runtime.current()   # RuntimeError "Taichi is not initialised: call taichi_sph.runtime.init ..."
        a = sorted_csr(a)
        product = Csr.of(a, np.float64)
    else:
        product = a
    if preconditioner != "none":
        try:
            dtype = np.float64 if preconditioner == "amg64" else np.float32
            candidates = parity_modes(*coordinates) if preconditioner == "amg_parity" else None
            if backend == "taichi":
                m, ml = fine_amg_preconditioner(a, dtype, candidates)
                info["amg_levels"] = len(ml.levels) + 1
                info["amg_operator_complexity"] = 1.0 + sum(lvl.A.nnz for lvl in ml.levels) / a.nnz
            else:
                m, ml = amg_preconditioner(a, symmetric and method == "cg", dtype, candidates)
                info["amg_levels"] = len(ml.levels)
                info["amg_operator_complexity"] = float(ml.operator_complexity())
        except Exception as exc:  # noqa: BLE001 - a failed set-up falls back to no preconditioner, and says so
            m = None
            fallback = f"AMG set-up failed ({type(exc).__name__}: {exc}); unpreconditioned"
        if m is not None and not (growth := cycle_growth(product, m, len(b))) <= CYCLE_GROWTH_LIMIT:
            # Gauss-Seidel on rows far from diagonal dominance (the strong Laplacian of an unrelaxed cloud,
            # docs/diffusion.md "Solvers"): each cycle multiplies the error, and the Krylov solve ends in inf
            m = None
            fallback = (f"the AMG V-cycle diverges on this matrix (|A M r| / |r| = {growth:.2g} on a random r); "
                        "unpreconditioned")
        if m is None:
            info["preconditioner"] = "none"
    t1 = time.perf_counter()
    count = [0]

    def callback(*_):
        count[0] += 1

    b = np.asarray(b, np.float64)
    op = None if m is None else spla.LinearOperator(a.shape, matvec=m, dtype=np.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            if method == "cg":
                x, code = pcg(product, b, x0=x0, tol=tol, maxiter=maxiter, M=m, callback=callback)
                if code < 0:   # its last iterate is kept where finite: the residual below says what it is worth
                    if not np.all(np.isfinite(x)):
                        x, count[0] = np.zeros(len(b)), 0
                    info["note"] = (f"cg broke down at iteration {count[0] + 1}: p.Ap <= 0, the matrix or "
                                    f"preconditioner is not SPD (or round-off ended the descent)")
            elif method == "bicgstab":
                x, code = spla.bicgstab(a, b, x0=x0, rtol=tol, atol=0.0, maxiter=maxiter, M=op, callback=callback)
            elif method == "gmres":
                restart = max(1, min(GMRES_RESTART, maxiter))   # maxiter 1 is one iteration, not a cycle of 50
                x, code = spla.gmres(a, b, x0=x0, rtol=tol, atol=0.0, restart=restart,
                                     maxiter=max(1, math.ceil(maxiter / restart)), M=op, callback=callback,
                                     callback_type="pr_norm")
            else:
                raise ValueError(f"method: expected cg, gmres or bicgstab, got {method!r}")
        except RuntimeError as exc:   # breakdown
            x, code = np.zeros(len(b)), -1
            info["note"] = f"{method} broke down: {exc}"
    t2 = time.perf_counter()
    res = relative_residual(product, x, b) if np.all(np.isfinite(x)) else math.inf
    converged = code == 0 and math.isfinite(res) and res <= ACCURACY_SLACK * tol
    if code > 0 and info["note"] is None:
        info["note"] = f"{method} did not converge in {count[0]} iterations (relative residual {res:.3g})"
    elif code == 0 and not converged and info["note"] is None:
        info["note"] = f"{method} stopped on its recursive residual but the true one is {res:.3g}"
    elif code < 0 and info["note"] is None:   # SciPy's breakdown (e.g. a tolerance below round-off)
        info["note"] = (f"{method} broke down after {count[0]} iterations (SciPy info {code}; relative residual "
                        f"{res:.3g})")
    if fallback is not None:
        info["note"] = fallback + (f"; {info['note']}" if info["note"] else "")
    info.update(iterations=count[0], residual=res, converged=bool(converged), setup_time=t1 - t0,
                solve_time=t2 - t1, time=t2 - t0)
    return x, info


def choose_backend(backend: str, method: str, symmetric: bool) -> str:
    """The backend ``auto`` stands for: taichi for CG on a symmetric matrix when Taichi runs on the CPU."""
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "taichi" and not (method == "cg" and symmetric):
        raise ValueError("backend: taichi runs CG on a symmetric matrix only")
    if backend != "auto":
        return backend
    from taichi_sph import runtime

    try:
        arch = runtime.current().arch
    except RuntimeError:           # Taichi not initialised: SciPy and pyamg need nothing of it
        return "pyamg"
    return "taichi" if arch == "cpu" and method == "cg" and symmetric else "pyamg"


def solve(a: sp.spmatrix, b: np.ndarray, method: str = "auto", tol: float = 1e-10, symmetric: bool | None = None,
          maxiter: int = MAX_ITERATIONS, preconditioner: str = "amg", x0: np.ndarray | None = None,
          coordinates: tuple[np.ndarray, float] | None = None, backend: str = "auto", dim: int = 2
          ) -> tuple[np.ndarray, dict]:
    """Solve a x = b with one of METHODS; ``symmetric`` defaults to a check of a against its transpose.

    ``coordinates``: (positions of the unknowns, spacing), for ``preconditioner: amg_parity``; ``backend``:
    of the Krylov solvers (:func:`krylov`); ``dim``: the cloud's, for ``auto`` (:func:`choose`)."""
    if method not in METHODS:
        raise ValueError(f"diffusion.solver: expected one of {', '.join(METHODS)}, got {method!r}")
    # tol 0 ran CG into round-off until p.Ap <= 0, then gave u = 0 (the scene refuses it too)
    if isinstance(tol, bool) or not isinstance(tol, (int, float, np.floating)) or not MIN_TOL <= tol < 1:
        raise ValueError(f"diffusion.tol: expected a relative residual from {MIN_TOL:g} (float64's round-off) to 1, "
                         f"got {tol!r}")
    if isinstance(maxiter, bool) or not isinstance(maxiter, (int, np.integer)) or maxiter < 1:
        raise ValueError(f"diffusion.maxiter: expected a whole number of iterations >= 1, got {maxiter!r}")
    a, b, x0 = _checked(a, b, x0)
    if symmetric is not None and not isinstance(symmetric, (bool, np.bool_)):
        raise ValueError(f"symmetric: expected True, False or None (checked), got {symmetric!r}")
    if symmetric is None:
        symmetric = is_symmetric(a)
    chosen = choose(a.shape[0], symmetric, method, a.nnz, dim)
    if chosen == "cg" and not symmetric:
        raise ValueError("diffusion.solver: cg needs a symmetric matrix; use gmres, bicgstab or direct")
    if chosen == "direct":
        x, info = direct(a, b, symmetric)
    else:
        x, info = krylov(a, b, chosen, tol, symmetric, maxiter, preconditioner, x0, coordinates, backend)
    info["requested"] = method
    return x, info


def _checked(a, b, x0):
    """(a as CSR, b and x0 as float64 vectors) of a square sparse system with finite entries; ValueError naming the
    argument otherwise (a wrong-length x0 made the Taichi product read past its end; NaN in a gave SciPy's bare
    "array must not contain infs or NaNs")."""
    if not sp.issparse(a):
        raise ValueError(f"a: expected a SciPy sparse matrix (scipy.sparse.csr_matrix), got {type(a).__name__}")
    if a.ndim != 2 or a.shape[0] != a.shape[1] or a.shape[0] == 0:
        raise ValueError(f"a: expected a square matrix with at least one row, got shape {a.shape}")
    a = sp.csr_matrix(a)
    if a.dtype.kind not in "fiu" or not np.all(np.isfinite(a.data)):
        bad = "complex" if a.dtype.kind == "c" else "non-finite"
        raise ValueError(f"a: expected finite real entries, got {bad} ones (a NaN or inf in the matrix: a cloud with "
                         "duplicate nodes, or an operator of a singular B)")
    if a.dtype.kind in "iu":
        a = a.astype(np.float64)
    n = a.shape[0]
    out = []
    for name, v in (("b", b), ("x0", x0)):
        if v is None:
            out.append(None)
            continue
        v = np.asarray(v)
        if v.shape != (n,):
            raise ValueError(f"{name}: expected a vector of the matrix's {n} rows, got shape {v.shape}")
        if v.dtype.kind not in "fiu" or not np.all(np.isfinite(v)):
            raise ValueError(f"{name}: expected finite real values, got {'complex' if v.dtype.kind == 'c' else 'NaN or inf'}"
                             " ones")
        out.append(v.astype(np.float64, copy=False))
    return a, out[0], out[1]


def is_symmetric(a: sp.spmatrix, rtol: float = 1e-12) -> bool:
    """Whether |A - A^T| <= rtol max|A| entrywise."""
    d = abs(a - a.T)
    scale = abs(a).max()
    return bool(d.nnz == 0 or d.max() <= rtol * scale)
