"""Linear solvers for the diffusion systems: plain functions (matrix, rhs) -> (x, info); no Taichi.

``direct``    SuperLU (scipy.sparse.linalg.splu), for up to about DIRECT_LIMIT unknowns;
``cg``        conjugate gradients for the symmetric positive definite ones (weak, Fatehi-Manzari);
``gmres``     restarted GMRES, and ``bicgstab``, for the non-symmetric strong Laplacian;
``auto``      direct up to DIRECT_LIMIT unknowns, else CG if symmetric, else GMRES.

The iterative solvers are preconditioned by one V-cycle of pyamg's smoothed aggregation (symmetric
Gauss-Seidel smoothing, prolongator smoothing with a local, eigenvalue-free Jacobi weight: the
default power-iteration estimate of the spectral radius cost 3/4 of the set-up on the weak
Laplacian for no fewer iterations). A solver that does not converge never raises: ``info`` says
``converged: False`` with the residual it reached. ``info`` = {method, preconditioner, iterations,
residual (relative, ||b - A x|| / ||b||, recomputed), converged, time, setup_time, solve_time, note}.
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

METHODS = ("auto", "direct", "cg", "gmres", "bicgstab")
DIRECT_LIMIT = 100_000      # auto: a direct factorisation up to this many unknowns
MAX_ITERATIONS = 2000       # default iteration cap of the Krylov solvers
GMRES_RESTART = 50
ACCURACY_SLACK = 100.0      # an iterative solve is called converged if its true residual is below slack * tol


def relative_residual(a, x: np.ndarray, b: np.ndarray) -> float:
    """||b - A x|| / ||b|| (the absolute residual when b = 0)."""
    r = float(np.linalg.norm(b - a @ x))
    nb = float(np.linalg.norm(b))
    return r / nb if nb > 0 else r


def choose(n: int, symmetric: bool, method: str = "auto") -> str:
    """The method ``auto`` stands for at this size and symmetry."""
    if method != "auto":
        return method
    if n <= DIRECT_LIMIT:
        return "direct"
    return "cg" if symmetric else "gmres"


def amg_preconditioner(a: sp.csr_matrix, symmetric: bool):
    """One V-cycle of smoothed-aggregation AMG (pyamg) as a LinearOperator, and its hierarchy."""
    import pyamg

    ml = pyamg.smoothed_aggregation_solver(
        a, symmetry="hermitian" if symmetric else "nonsymmetric", improve_candidates=None,
        smooth=("jacobi", {"weighting": "local"}))
    return ml.aspreconditioner(cycle="V"), ml


def direct(a: sp.spmatrix, b: np.ndarray, symmetric: bool = False) -> tuple[np.ndarray, dict]:
    """Sparse LU (SuperLU) solve; a singular or failed factorisation is reported, not raised."""
    t0 = time.perf_counter()
    info = {"method": "direct", "preconditioner": None, "iterations": 0, "note": None}
    try:
        lu = spla.splu(sp.csc_matrix(a), permc_spec="MMD_AT_PLUS_A" if symmetric else "COLAMD")
        t1 = time.perf_counter()
        x = lu.solve(np.asarray(b, np.float64))
        info["factor_nnz"] = int(lu.L.nnz + lu.U.nnz)
    except (RuntimeError, MemoryError) as exc:      # "Factor is exactly singular", out of memory
        t1 = time.perf_counter()
        x = np.zeros(len(b))
        info["note"] = f"direct solve failed: {exc}"
    t2 = time.perf_counter()
    res = relative_residual(a, x, b)
    info.update(residual=res, converged=info["note"] is None and math.isfinite(res) and res <= 1e-6,
                setup_time=t1 - t0, solve_time=t2 - t1, time=t2 - t0)
    return x, info


def krylov(a: sp.spmatrix, b: np.ndarray, method: str = "cg", tol: float = 1e-10, symmetric: bool = True,
           maxiter: int = MAX_ITERATIONS, preconditioner: str = "amg", x0: np.ndarray | None = None
           ) -> tuple[np.ndarray, dict]:
    """CG, GMRES(50) or BiCGStab to a relative residual ``tol``, AMG-preconditioned (or ``preconditioner: none``)."""
    t0 = time.perf_counter()
    info: dict = {"method": method, "preconditioner": preconditioner, "note": None}
    m = None
    if preconditioner == "amg":
        try:
            m, ml = amg_preconditioner(sp.csr_matrix(a), symmetric and method == "cg")
            info["amg_levels"] = len(ml.levels)
            info["amg_operator_complexity"] = float(ml.operator_complexity())
        except Exception as exc:  # noqa: BLE001 - a failed set-up falls back to no preconditioner, and says so
            info["preconditioner"] = "none"
            info["note"] = f"AMG set-up failed ({type(exc).__name__}: {exc}); unpreconditioned"
    elif preconditioner != "none":
        raise ValueError(f"preconditioner: expected 'amg' or 'none', got {preconditioner!r}")
    t1 = time.perf_counter()
    count = [0]

    def callback(*_):
        count[0] += 1

    b = np.asarray(b, np.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            if method == "cg":
                x, code = spla.cg(a, b, x0=x0, rtol=tol, atol=0.0, maxiter=maxiter, M=m, callback=callback)
            elif method == "bicgstab":
                x, code = spla.bicgstab(a, b, x0=x0, rtol=tol, atol=0.0, maxiter=maxiter, M=m, callback=callback)
            elif method == "gmres":
                x, code = spla.gmres(a, b, x0=x0, rtol=tol, atol=0.0, restart=GMRES_RESTART,
                                     maxiter=max(1, math.ceil(maxiter / GMRES_RESTART)), M=m, callback=callback,
                                     callback_type="pr_norm")
            else:
                raise ValueError(f"method: expected cg, gmres or bicgstab, got {method!r}")
        except (ArithmeticError, RuntimeError) as exc:   # breakdown
            x, code = np.zeros(len(b)), -1
            info["note"] = f"{method} broke down: {exc}"
    t2 = time.perf_counter()
    res = relative_residual(a, x, b) if np.all(np.isfinite(x)) else math.inf
    converged = code == 0 and math.isfinite(res) and res <= ACCURACY_SLACK * tol
    if code > 0 and info["note"] is None:
        info["note"] = f"{method} did not converge in {count[0]} iterations (relative residual {res:.3g})"
    elif code == 0 and not converged and info["note"] is None:
        info["note"] = f"{method} stopped on its recursive residual but the true one is {res:.3g}"
    info.update(iterations=count[0], residual=res, converged=bool(converged), setup_time=t1 - t0,
                solve_time=t2 - t1, time=t2 - t0)
    return x, info


def solve(a: sp.spmatrix, b: np.ndarray, method: str = "auto", tol: float = 1e-10, symmetric: bool | None = None,
          maxiter: int = MAX_ITERATIONS, preconditioner: str = "amg", x0: np.ndarray | None = None
          ) -> tuple[np.ndarray, dict]:
    """Solve a x = b with one of METHODS; ``symmetric`` defaults to a check of a against its transpose."""
    if method not in METHODS:
        raise ValueError(f"diffusion.solver: expected one of {', '.join(METHODS)}, got {method!r}")
    if symmetric is None:
        symmetric = is_symmetric(a)
    chosen = choose(a.shape[0], symmetric, method)
    if chosen == "cg" and not symmetric:
        raise ValueError("diffusion.solver: cg needs a symmetric matrix; use gmres, bicgstab or direct")
    if chosen == "direct":
        x, info = direct(a, b, symmetric)
    else:
        x, info = krylov(a, b, chosen, tol, symmetric, maxiter, preconditioner, x0)
    info["requested"] = method
    return x, info


def is_symmetric(a: sp.spmatrix, rtol: float = 1e-12) -> bool:
    """Whether |A - A^T| <= rtol max|A| entrywise."""
    d = abs(a - a.T)
    scale = abs(a).max()
    return bool(d.nnz == 0 or d.max() <= rtol * scale)
