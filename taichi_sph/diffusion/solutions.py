"""Manufactured solutions of the Dirichlet problem -Δu = s, u = g on the fixed nodes (paper eq. 11;
docs/conventions.md §3).

NumPy only. Each solution is an exact field u*(x) with its source s = -Δu* in closed form; the
Dirichlet values are g = u* at the fixed nodes. They are defined on all of R^d, so they also hold
on the boundary layers outside the domain. They are written in the domain's box coordinates
ξ_a = (x_a - lo_a) / L_a (lo, L: the corner and the sides of the domain's bounding box; the unit box,
ξ = x, by default), so that a domain of any size or place sees the same field:

=========  ====================================================  =====================
name       u*(ξ)                                                  s = -Δu*
=========  ====================================================  =====================
linear     1 + ξ + 2η (+ 3ζ)                                       0 (the patch test)
quadratic  1 + ξ² + 2η² (+ 3ζ²) + ξη                               -(2/L_x² + 4/L_y² (+ 6/L_z²))
trig       sin(πξ) sin(πη) (sin(πζ))                               Σ_a (π/L_a)² u*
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


def _linear(lo: np.ndarray, side: np.ndarray) -> Solution:
    a = LINEAR_SLOPE[:len(lo)]
    return Solution("linear", len(lo), u=lambda x: 1.0 + ((x - lo) / side) @ a, source=lambda x: np.zeros(len(x)),
                    gradient=lambda x: np.broadcast_to(a / side, x.shape).copy())


def _quadratic(lo: np.ndarray, side: np.ndarray) -> Solution:
    c = np.arange(1.0, len(lo) + 1.0)          # 1 + sum_k c_k xi_k^2 + xi eta

    def u(x):
        xi = (x - lo) / side
        return 1.0 + (xi * xi) @ c + xi[:, 0] * xi[:, 1]

    def grad(x):
        xi = (x - lo) / side
        g = 2.0 * c * xi
        g[:, 0] += xi[:, 1]
        g[:, 1] += xi[:, 0]
        return g / side

    lap = float(np.sum(2.0 * c / side**2))
    return Solution("quadratic", len(lo), u=u, source=lambda x: np.full(len(x), -lap), gradient=grad)


def _trig(lo: np.ndarray, side: np.ndarray) -> Solution:
    k = np.pi / side                            # the wavenumbers: half a period across each side

    def u(x):
        return np.prod(np.sin(k * (x - lo)), axis=1)

    def grad(x):
        s, c = np.sin(k * (x - lo)), np.cos(k * (x - lo))
        g = np.empty_like(x)
        for a in range(len(lo)):
            g[:, a] = k[a] * c[:, a] * np.prod(np.delete(s, a, axis=1), axis=1)
        return g

    k2 = float(np.sum(k * k))
    return Solution("trig", len(lo), u=u, source=lambda x: k2 * u(x), gradient=grad)


def solution(name: str, dim: int, box=None) -> Solution:
    """The manufactured solution ``name`` in ``dim`` dimensions (2 or 3), in the coordinates of ``box``
    ([[lo...], [hi...]], the domain's bounding box; None: the unit box)."""
    if dim not in (2, 3):
        raise ValueError(f"dim: expected 2 or 3, got {dim}")
    makers = {"linear": _linear, "quadratic": _quadratic, "trig": _trig}
    if name not in makers:
        raise ValueError(f"diffusion.solution: expected one of {', '.join(SOLUTIONS)}, got {name!r}")
    box = np.array([[0.0] * dim, [1.0] * dim]) if box is None else np.asarray(box, dtype=np.float64).reshape(2, dim)
    side = box[1] - box[0]
    if not (np.all(np.isfinite(box)) and np.all(side > 0)):
        raise ValueError(f"diffusion.solution: expected a box with positive sides, got {box.tolist()}")
    return makers[name](box[0], side)


def errors(u: np.ndarray, u_exact: np.ndarray, volume: np.ndarray, interior: np.ndarray) -> dict:
    """Relative discrete L2 error sqrt(Σ V (u-u*)²)/sqrt(Σ V u*²) and relative max error over the interior nodes.

    ``interior`` is a boolean mask or an index array; the max norm is max|u-u*| / max|u*| (absolute
    if u* vanishes there). Returns {l2, max, l2_abs, max_abs}.
    """
    n = np.shape(u)[0] if np.ndim(u) == 1 else -1
    if n < 0 or np.shape(u_exact) != (n,) or np.shape(volume) != (n,):
        raise ValueError(f"errors: expected u, u_exact and volume of one value per node each, got shapes "
                         f"{np.shape(u)}, {np.shape(u_exact)}, {np.shape(volume)}")
    interior = np.asarray(interior)
    if interior.dtype.kind in "iu" and len(interior) == n > 2 and np.isin(interior, (0, 1)).all():
        raise ValueError("interior: an integer array of 0 and 1, one per node, would be read as indices; pass a "
                         "boolean mask (interior.astype(bool)) or the indices themselves")
    if interior.dtype == bool and interior.shape != (n,):
        raise ValueError(f"interior: a boolean mask needs one flag per node, shape ({n},); got {interior.shape}")
    e = np.asarray(u, float)[interior] - np.asarray(u_exact, float)[interior]
    ue = np.asarray(u_exact, float)[interior]
    v = np.asarray(volume, float)[interior]
    l2_abs = float(np.sqrt(np.sum(v * e * e)))
    norm = float(np.sqrt(np.sum(v * ue * ue)))
    max_abs = float(np.max(np.abs(e))) if e.size else 0.0
    umax = float(np.max(np.abs(ue))) if ue.size else 0.0
    return {"l2": l2_abs / norm if norm > 0 else l2_abs, "max": max_abs / umax if umax > 0 else max_abs,
            "l2_abs": l2_abs, "max_abs": max_abs}
