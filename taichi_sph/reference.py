"""An independent NumPy + SciPy implementation of the kernels and gradients (eq. 5-10, 19): the test oracle.

Written from the formulas, not from ``kernels.py``/``operators.py``, and the way a careful user would:
pairs from ``scipy.spatial.cKDTree.query_pairs(R, output_type='ndarray')`` (each unordered pair once),
vectorised pair terms, and ``np.bincount`` sums; no Python loop over nodes. It is also the baseline of
``benchmarks/bench_stokes.py``. No Taichi import.

Pair convention: for a pair (i, j) with r = x_j - x_i and grad W(-r) = -grad W(r), a term
-V_j gradW(r) c_ij of node i has the mirror term +V_i gradW(r) c_ji at node j.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

KAPPA = {"wendland_c2": 2.0, "cubic_spline": 2.0, "quintic_spline": 3.0}   # support R = kappa h


def _profile(name: str, q: np.ndarray) -> np.ndarray:
    """f(q) with W = sigma_d / h^d f(q)."""
    if name == "wendland_c2":        # Wendland (1995) C2: (1 - q/2)^4 (2q + 1) on [0, 2]
        t = np.clip(1.0 - 0.5 * q, 0.0, None)
        return t**4 * (2.0 * q + 1.0)
    if name == "cubic_spline":       # Monaghan M4 B-spline on [0, 2]
        a, b = np.clip(2.0 - q, 0.0, None), np.clip(1.0 - q, 0.0, None)
        return 0.25 * a**3 - b**3
    if name == "quintic_spline":     # Morris (1996) M6 B-spline on [0, 3]
        a, b, c = (np.clip(s - q, 0.0, None) for s in (3.0, 2.0, 1.0))
        return a**5 - 6.0 * b**5 + 15.0 * c**5
    raise ValueError(f"unknown kernel {name!r}")


def _profile_derivative_over_q(name: str, q: np.ndarray) -> np.ndarray:
    """f'(q)/q, differentiated by hand from the truncated powers of :func:`_profile` (finite at q = 0)."""
    if name == "wendland_c2":        # d/dq [(1 - q/2)^4 (2q + 1)] = -5 q (1 - q/2)^3
        t = np.clip(1.0 - 0.5 * q, 0.0, None)
        return -5.0 * t * t * t
    if name == "cubic_spline":       # q < 1: (-3q + 9/4 q^2)/q ; 1 <= q < 2: -3/4 (2 - q)^2 / q
        a = np.clip(2.0 - q, 0.0, None)
        return np.where(q < 1.0, -3.0 + 2.25 * q, -0.75 * a * a / np.maximum(q, 1.0))
    if name == "quintic_spline":     # -5 (a^4 - 6 b^4 + 15 c^4) / q, whose limit at q = 0 is f''(0) = -120
        a, b, c = (np.clip(s - q, 0.0, None) for s in (3.0, 2.0, 1.0))
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(q > 1e-6, -5.0 * (a**4 - 6.0 * b**4 + 15.0 * c**4) / q, -120.0)
    raise ValueError(f"unknown kernel {name!r}")


def sigma(name: str, dim: int) -> float:
    """sigma_d = 1 / int_{R^d} f(|y|) dy, by exact integration of the polynomial pieces (no table)."""
    kappa = KAPPA[name]
    # integrate f(q) * surface(q) on [0, kappa] exactly with Gauss-Legendre on each polynomial piece
    breaks = np.arange(0.0, kappa + 1.0)
    nodes, weights = np.polynomial.legendre.leggauss(8)   # exact for degree <= 15 (f q^2 has degree 7)
    total = 0.0
    for lo, hi in zip(breaks[:-1], breaks[1:]):
        q = 0.5 * (hi - lo) * nodes + 0.5 * (hi + lo)
        total += 0.5 * (hi - lo) * np.sum(weights * _profile(name, q) * q ** (dim - 1))
    surface = 2.0 * math.pi if dim == 2 else 4.0 * math.pi   # |S^{d-1}|
    return 1.0 / (surface * total)


def w(name: str, dim: int, r: np.ndarray, h: float) -> np.ndarray:
    """W_h(r) for displacement vectors r (..., d)."""
    q = np.sqrt(np.sum(r * r, axis=-1)) / h
    return sigma(name, dim) / h**dim * _profile(name, q)


def grad_w(name: str, dim: int, r: np.ndarray, h: float) -> np.ndarray:
    """grad W_h(r) = sigma/h^(d+2) (f'(q)/q) r for displacement vectors r (..., d)."""
    q = np.sqrt(np.sum(r * r, axis=-1)) / h
    return (sigma(name, dim) / h ** (dim + 2) * _profile_derivative_over_q(name, q))[..., None] * r


class Pairs:
    """Every unordered pair (i, j), i < j, |x_j - x_i| <= R (cKDTree), with r = x_j - x_i and gradW(r).

    Pair data are stored per component, ``r[a]`` and ``grad_w[a]`` of shape (P,), so every gather
    and sum runs on contiguous 1D arrays.
    """

    def __init__(self, x: np.ndarray, volume: np.ndarray, kernel: str, h: float):
        x = np.asarray(x, dtype=np.float64)
        self.volume = np.asarray(volume, dtype=np.float64)
        self.n, self.dim = x.shape
        self.kernel, self.h = kernel, float(h)
        self.radius = KAPPA[kernel] * self.h
        ij = cKDTree(x).query_pairs(self.radius, output_type="ndarray")
        self.i, self.j = ij[:, 0], ij[:, 1]
        cols = [np.ascontiguousarray(x[:, a]) for a in range(self.dim)]
        self.r = np.stack([c[self.j] - c[self.i] for c in cols])          # (d, P)
        q = np.sqrt(np.sum(self.r * self.r, axis=0))
        q /= self.h
        scale = _profile_derivative_over_q(kernel, q)
        scale *= sigma(kernel, self.dim) / self.h ** (self.dim + 2)
        self.q = q
        self.grad_w = self.r * scale                                       # (d, P)
        self.vi, self.vj = self.volume[self.i], self.volume[self.j]

    def sum_i(self, c: np.ndarray) -> np.ndarray:
        """(N,) sums of pair values c (P,) over the pairs where the node is i."""
        return np.bincount(self.i, c, minlength=self.n)

    def sum_j(self, c: np.ndarray) -> np.ndarray:
        """(N,) sums of pair values c (P,) over the pairs where the node is j."""
        return np.bincount(self.j, c, minlength=self.n)

    def antisymmetric(self, c: np.ndarray) -> np.ndarray:
        """-sum_j V_j c_ij at node i and +V_i c_ij at node j, for pair vectors c (d, P): returns (N, d)."""
        return np.stack([self.sum_i(-self.vj * c[a]) + self.sum_j(self.vi * c[a]) for a in range(self.dim)], axis=1)


def b_matrices(p: Pairs, tol: float = 1e-8) -> np.ndarray:
    """B_i = (-sum_j V_j gradW(x_j - x_i) (x) (x_j - x_i))^-1 (eq. 9), (N, d, d); ValueError naming a singular node."""
    d, n = p.dim, p.n
    binv = np.empty((n, d, d))
    for a in range(d):
        for b in range(d):
            outer = p.grad_w[a] * p.r[b]          # gradW(r) (x) r is even in r: the same at both ends of a pair
            binv[:, a, b] = -(p.sum_i(p.vj * outer) + p.sum_j(p.vi * outer))
    scale = (np.linalg.norm(binv, axis=(1, 2)) / math.sqrt(d)) ** d
    det = np.linalg.det(binv)
    bad = ~(np.abs(det) > tol * scale) | ~(scale > 0)
    if bad.any():
        raise ValueError(f"reference: B^-1 of eq. 9 is singular at node {int(np.flatnonzero(bad)[0])}")
    return np.linalg.inv(binv)


def _apply_pairwise(b: np.ndarray, gi: np.ndarray, gj: np.ndarray, p: Pairs) -> np.ndarray:
    """(B_i g_i + B_j g_j) gradW(r) for every pair, (d, P)."""
    out = np.zeros_like(p.grad_w)
    for a in range(p.dim):
        for c in range(p.dim):
            bac = b[:, a, c]
            out[a] += (bac[p.i] * gi + bac[p.j] * gj) * p.grad_w[c]
    return out


def gradient(p: Pairs, name: str, f: np.ndarray, b: np.ndarray | None = None) -> np.ndarray:
    """Primal gradient (eq. 5, 6, 8) of f (N,), returned as (N, d)."""
    f = np.asarray(f, dtype=np.float64)
    fi, fj = f[p.i], f[p.j]
    gw = p.grad_w
    if name == "class":
        # node i: -V_j gradW(r) f_j ; node j: -V_i gradW(-r) f_i = +V_i gradW(r) f_i
        return np.stack([p.sum_i(-p.vj * fj * gw[a]) + p.sum_j(p.vi * fi * gw[a]) for a in range(p.dim)], axis=1)
    if name in ("r0", "r1"):
        # node i: -V_j gradW(r) (f_j - f_i) ; node j: -V_i gradW(-r) (f_i - f_j) = -V_i gradW(r) (f_j - f_i)
        df = fj - fi
        out = np.stack([p.sum_i(-p.vj * df * gw[a]) + p.sum_j(-p.vi * df * gw[a]) for a in range(p.dim)], axis=1)
        if name == "r1":
            b = b_matrices(p) if b is None else b
            out = np.einsum("nab,nb->na", b, out)
        return out
    raise ValueError(f"unknown gradient {name!r}")


def dual_gradient(p: Pairs, name: str, g: np.ndarray, b: np.ndarray | None = None) -> np.ndarray:
    """Dual gradient (eq. 5, 7, 10) of g (N,), returned as (N, d)."""
    g = np.asarray(g, dtype=np.float64)
    gi, gj = g[p.i], g[p.j]
    if name == "class":
        return gradient(p, "class", g)
    if name == "r0":
        # -V_j gradW(r) (g_j + g_i) at i, +V_i gradW(r) (g_i + g_j) at j
        return p.antisymmetric((gi + gj) * p.grad_w)
    if name == "r1":
        b = b_matrices(p) if b is None else b
        # node i: -V_j (B_i g_i + B_j g_j) gradW(r); node j: the same vector with gradW(-r) = -gradW(r)
        return p.antisymmetric(_apply_pairwise(b, gi, gj, p))
    raise ValueError(f"unknown gradient {name!r}")


def dual_one(p: Pairs, name: str) -> np.ndarray:
    """grad*_i 1 (N, d), the Stokes default vectors (eq. 5, 7, 10 with g = 1)."""
    if name == "class":
        return p.antisymmetric(p.grad_w)
    if name == "r0":
        return 2.0 * p.antisymmetric(p.grad_w)
    if name == "r1":
        ones = np.ones(len(p.i))
        return p.antisymmetric(_apply_pairwise(b_matrices(p), ones, ones, p))
    raise ValueError(f"unknown gradient {name!r}")


def stokes_default(x: np.ndarray, volume: np.ndarray, name: str, kernel: str = "wendland_c2",
                   h: float = 1.0) -> np.ndarray:
    """grad*_i 1 (N, d) from scratch (pair search included): the benchmark baseline."""
    return dual_one(Pairs(x, volume, kernel, h), name)


def functional(p: Pairs) -> float:
    """V = sum_ij V_i V_j W(x_j - x_i) (eq. 19), the i = j terms (W(0) = sigma/h^d f(0)) included."""
    w0 = sigma(p.kernel, p.dim) / p.h**p.dim * float(_profile(p.kernel, np.zeros(1))[0])
    w_pairs = sigma(p.kernel, p.dim) / p.h**p.dim * _profile(p.kernel, p.q)
    return float(np.sum(p.volume**2) * w0 + 2.0 * np.sum(p.vi * p.vj * w_pairs))
