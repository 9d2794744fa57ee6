"""Reductions returned from kernels keep the run's precision (types built at import are not f32)."""

import numpy as np
import taichi as ti

from taichi_sph.core.device import norm_sums


def test_norm_sums_returns_f64_sums_in_an_f64_run():
    n = 1000
    g = ti.ndarray(ti.types.vector(2, ti.f64), shape=n)
    fixed = ti.ndarray(ti.i32, shape=n)
    vals = np.zeros((n, 2))
    vals[:, 0] = 1.0 + np.arange(n) * 1e-9   # sums and max not representable in f32
    g.from_numpy(vals)
    fixed.from_numpy(np.zeros(n, np.int32))
    total, sq, mx, bad = norm_sums(g, fixed)
    assert bad == 0 and mx == vals[:, 0].max()
    assert abs(total - vals[:, 0].sum()) <= 1e-12 * n and abs(sq - (vals[:, 0] ** 2).sum()) <= 1e-12 * n
    assert float(np.float32(total)) != total
