"""Small device helpers on per-node vector ndarrays: copies, scaling, perturbation, norms, power iteration.

Argument order: the array written comes first (``copy(dst, src)``, like ``numpy.copyto``); a
``fixed`` mask (1 for a fixed node) comes after the arrays it restricts. Reductions run over the
moving nodes (``fixed[i] == 0``).
"""


import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import taichi as ti

# Taichi 1.7's CPU backend gives each of its T threads one contiguous block of max(CPU_MIN_BLOCK, ceil(m / T)) of a
# range-for's m iterations, run in order: a loop of fewer than 2 CPU_MIN_BLOCK iterations runs on one thread
CPU_MIN_BLOCK = 512
NONE_FOUND = 1e30   # a reduction's "first node" when no node is found: above any index, and float32 holds it


@ti.func
def clamp_to_box(p, box: ti.template(), dim: ti.template()):
    """p with each coordinate a clamped onto [box[0, a], box[1, a]] (the box domain's projection)."""
    for a in ti.static(range(dim)):
        p[a] = ti.min(ti.max(p[a], box[0, a]), box[1, a])
    return p


@ti.func
def is_finite(v):
    """False for NaN and inf: a comparison that fast-math keeps (isnan may be folded away)."""
    return ti.abs(v) < 1e300


@ti.kernel
def copy(dst: ti.types.ndarray(), src: ti.types.ndarray()):
    """dst = src."""
    for i in range(src.shape[0]):
        dst[i] = src[i]


@ti.kernel
def copy_moving(dst: ti.types.ndarray(), src: ti.types.ndarray(), fixed: ti.types.ndarray()):
    """dst = src on the moving nodes."""
    for i in range(src.shape[0]):
        if fixed[i] == 0:
            dst[i] = src[i]


@ti.kernel
def scale(d: ti.types.ndarray(), s: float):
    """d = s d."""
    for i in range(d.shape[0]):
        d[i] = s * d[i]


@ti.kernel
def perturb(x: ti.types.ndarray(), x0: ti.types.ndarray(), d: ti.types.ndarray(), eps: float,
            fixed: ti.types.ndarray()):
    """x = x0 + eps d on the moving nodes."""
    for i in range(x.shape[0]):
        if fixed[i] == 0:
            x[i] = x0[i] + eps * d[i]


@ti.kernel
def difference(d: ti.types.ndarray(), g1: ti.types.ndarray(), g0: ti.types.ndarray(), fixed: ti.types.ndarray(),
               s: float, divide: ti.template()) -> float:
    """d = s (g1 - g0), or (g1 - g0) / s with ``divide`` (another rounding), on the moving nodes (zero
    elsewhere); returns |d|^2."""
    total = 0.0
    for i in range(d.shape[0]):
        if fixed[i] == 0:
            if ti.static(divide):
                d[i] = (g1[i] - g0[i]) / s
            else:
                d[i] = s * (g1[i] - g0[i])
            total += d[i].norm_sqr()
        else:
            d[i] = 0.0 * g0[i]
    return total


@ti.kernel
def norm_sums(g: ti.types.ndarray(), fixed: ti.types.ndarray()) -> (float, float, float, float):
    """(sum |g_i|, sum |g_i|^2, max |g_i|, non-finite count) over the moving nodes (a tuple of ``float``: the
    precision of ti.init; a ti.types.vector(4, float) built at import, before ti.init, would be f32)."""
    total, sq, mx, bad = 0.0, 0.0, 0.0, 0.0
    for i in range(g.shape[0]):
        if fixed[i] == 0:
            s = g[i].norm()
            if is_finite(s):
                total += s
                sq += s * s
                ti.atomic_max(mx, s)
            else:
                bad += 1.0
    return total, sq, mx, bad


def norm_stats(total: float, squares: float, largest: float, n_moving: int) -> dict:
    """{mean, rms, max} of |g_i| over n_moving nodes from the sums of |g_i| and |g_i|^2 and the max."""
    return {"mean": float(total / n_moving), "rms": float(math.sqrt(squares / n_moving)), "max": float(largest)}


@ti.kernel
def max_distance(x: ti.types.ndarray(), x0: ti.types.ndarray(), fixed: ti.types.ndarray()) -> float:
    """max over the moving nodes of |x_i - x0_i|."""
    d = 0.0
    for i in range(x.shape[0]):
        if fixed[i] == 0:
            ti.atomic_max(d, (x[i] - x0[i]).norm())
    return d


def random_unit(n: int, dim: int, moving: np.ndarray, seed: int, real) -> np.ndarray:
    """A seeded random (n, dim) vector of norm 1, zero on the fixed nodes (start of a power iteration)."""
    d = np.random.default_rng(seed).standard_normal((n, dim)) * moving[:, None]
    return (d / np.linalg.norm(d)).astype(real)


@dataclass
class PowerEstimate:
    last: float      # the last estimate |J v| (0 if none was finite and positive)
    largest: float   # the largest estimate
    broke: bool      # an estimate was zero or not finite (the iteration stopped there)


def power_iteration(x, x_base, v, f, f_base, fixed, delta: float, evaluate: Callable[[], None],
                    iterations: int, divide: bool = True) -> PowerEstimate:
    """|J| by power iteration on finite differences J v = (f(x_base + delta v) - f(x_base)) / delta.

    ``v`` (unit norm) is the start vector and ends as the last iterate; ``f_base`` holds f(x_base);
    ``evaluate()`` writes f(x) into ``f``. ``x`` is left perturbed: the caller restores it.
    ``divide``: divide by delta (else multiply by 1/delta; the two round differently).
    """
    est = PowerEstimate(0.0, 0.0, False)
    for _ in range(iterations):
        perturb(x, x_base, v, delta, fixed)
        evaluate()
        norm = math.sqrt(max(difference(v, f, f_base, fixed, delta if divide else 1.0 / delta, divide), 0.0))
        if not (norm > 0 and math.isfinite(norm)):
            est.broke = True
            break
        est.last, est.largest = norm, max(est.largest, norm)
        scale(v, 1.0 / norm)
    return est
