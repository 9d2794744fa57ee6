"""Manufactured solutions of the Dirichlet problem -Δu = s, u = g on the fixed nodes (paper eq. 11;
docs/conventions.md §3).

NumPy only. Each solution is an exact field u*(x) with its source s = -Δu* in closed form; the
Dirichlet values are g = u* at the fixed nodes. They are defined on all of R^d, so they also hold
on the boundary layers outside the domain.

=========  ====================================================  =====================
name       u*(x)                                                  s = -Δu*
=========  ====================================================  =====================
linear     1 + x + 2y (+ 3z)                                       0 (the patch test)
quadratic  1 + x² + 2y² (+ 3z²) + xy                               -(2 + 4 (+ 6))
trig       sin(πx) sin(πy) (sin(πz))                               d π² u*
=========  ====================================================  =====================
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

SOLUTIONS = ("linear", "quadratic", "trig")
LINEAR_SLOPE = np.array([1.0, 2.0, 3.0])   # a of the linear field u = 1 + a.x (the patch test's a)


@dataclass(frozen=True)
class Solution:
    """An exact field u*(x) (x: (N, d) -> (N,)) and its source s = -Δu*."""

    name: str
    dim: int
    u: Callable[[np.ndarray], np.ndarray]
    source: Callable[[np.ndarray], np.ndarray]
    gradient: Callable[[np.ndarray], np.ndarray]   # ∇u* (N, d), for checks


def _linear(dim: int) -> Solution:
    a = LINEAR_SLOPE[:dim]
    return Solution("linear", dim, u=lambda x: 1.0 + x @ a, source=lambda x: np.zeros(len(x)),
                    gradient=lambda x: np.broadcast_to(a, x.shape).copy())


def _quadratic(dim: int) -> Solution:
    c = np.arange(1.0, dim + 1.0)          # 1 + sum_k c_k x_k^2 + x y

    def u(x):
        return 1.0 + (x * x) @ c + x[:, 0] * x[:, 1]

    def grad(x):
        g = 2.0 * c * x
        g[:, 0] += x[:, 1]
        g[:, 1] += x[:, 0]
        return g

    lap = 2.0 * c.sum()
    return Solution("quadratic", dim, u=u, source=lambda x: np.full(len(x), -lap), gradient=grad)


def _trig(dim: int) -> Solution:
    def u(x):
        return np.prod(np.sin(np.pi * x), axis=1)

    def grad(x):
        s, c = np.sin(np.pi * x), np.cos(np.pi * x)
        g = np.empty_like(x)
        for a in range(dim):
            g[:, a] = np.pi * c[:, a] * np.prod(np.delete(s, a, axis=1), axis=1)
        return g

    return Solution("trig", dim, u=u, source=lambda x: dim * np.pi**2 * u(x), gradient=grad)


def solution(name: str, dim: int) -> Solution:
    """The manufactured solution ``name`` in ``dim`` dimensions (2 or 3)."""
    if dim not in (2, 3):
        raise ValueError(f"dim: expected 2 or 3, got {dim}")
    makers = {"linear": _linear, "quadratic": _quadratic, "trig": _trig}
    if name not in makers:
        raise ValueError(f"diffusion.solution: expected one of {', '.join(SOLUTIONS)}, got {name!r}")
    return makers[name](dim)


def errors(u: np.ndarray, u_exact: np.ndarray, volume: np.ndarray, interior: np.ndarray) -> dict:
    """Relative discrete L2 error sqrt(Σ V (u-u*)²)/sqrt(Σ V u*²) and relative max error over the interior nodes.

    ``interior`` is a boolean mask or an index array; the max norm is max|u-u*| / max|u*| (absolute
    if u* vanishes there). Returns {l2, max, l2_abs, max_abs}.
    """
    e = np.asarray(u, float)[interior] - np.asarray(u_exact, float)[interior]
    ue = np.asarray(u_exact, float)[interior]
    v = np.asarray(volume, float)[interior]
    l2_abs = float(np.sqrt(np.sum(v * e * e)))
    norm = float(np.sqrt(np.sum(v * ue * ue)))
    max_abs = float(np.max(np.abs(e))) if e.size else 0.0
    umax = float(np.max(np.abs(ue))) if ue.size else 0.0
    return {"l2": l2_abs / norm if norm > 0 else l2_abs, "max": max_abs / umax if umax > 0 else max_abs,
            "l2_abs": l2_abs, "max_abs": max_abs}
