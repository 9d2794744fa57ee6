"""SPH kernels (docs/conventions.md §1): normalisation by quadrature, gradients against finite differences,
Taichi vs NumPy.

The Taichi functions ``kernels.w`` / ``kernels.grad_w`` are evaluated through a tiny test kernel; the NumPy
kernels of ``reference.py`` (written independently from the formulas) are checked by the same oracles.
"""

import math

import numpy as np
import pytest
import taichi as ti

from taichi_sph import reference
from taichi_sph.core import kernels

NAMES = list(kernels.KERNEL_IDS)


@ti.kernel
def _evaluate(r: ti.types.ndarray(), out_w: ti.types.ndarray(), out_g: ti.types.ndarray(), h: float, sig: float,
              kid: ti.template(), dim: ti.template()):
    for p in range(r.shape[0]):
        v = ti.Vector([r[p, a] for a in ti.static(range(dim))])
        out_w[p] = kernels.w(kid, dim, v, h, sig)
        g = kernels.grad_w(kid, dim, v, h, sig)
        for a in ti.static(range(dim)):
            out_g[p, a] = g[a]


def taichi_kernel(name: str, dim: int, r: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """(W (P,), gradW (P, d)) of the Taichi kernel at displacement vectors r (P, d)."""
    r = np.ascontiguousarray(r, dtype=np.float64)
    out_w, out_g = np.zeros(len(r)), np.zeros_like(r)
    _evaluate(r, out_w, out_g, h, kernels.sigma(name, dim), kernels.kernel_id(name), dim)
    return out_w, out_g


def grid(dim: int, half: float, m: int) -> tuple[np.ndarray, float]:
    """Midpoint-rule nodes of the cube [-half, half]^d with m cells per axis, and the cell volume."""
    c = -half + (np.arange(m) + 0.5) * (2 * half / m)
    pts = np.stack(np.meshgrid(*([c] * dim), indexing="ij"), axis=-1).reshape(-1, dim)
    return pts, (2 * half / m) ** dim


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("name", NAMES)
def test_normalisation_grid_quadrature(name, dim):
    """int W_h = 1 by a d-dimensional midpoint rule over the support box, for two smoothing lengths."""
    for h in (1.0, 0.37):
        radius = kernels.SUPPORT[name] * h
        # W is C2 with compact support: the midpoint rule converges at least as O(cell^2); with 300 (2D)
        # or 100 (3D) cells per axis the error is below 1e-5, far below the 0.3 % a wrong sigma_d gives
        pts, cell = grid(dim, radius, 300 if dim == 2 else 100)
        wt, _ = taichi_kernel(name, dim, pts, h)
        wr = reference.w(name, dim, pts, h)
        assert abs(wt.sum() * cell - 1.0) < 1e-5, f"{name} {dim}D Taichi kernel integrates to {wt.sum() * cell}"
        assert abs(wr.sum() * cell - 1.0) < 1e-5, f"{name} {dim}D reference kernel integrates to {wr.sum() * cell}"


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("name", NAMES)
def test_normalisation_radial_gauss(name, dim):
    """|S^(d-1)| int_0^R W(q e_x) q^(d-1) dq = 1 to round-off: Gauss-Legendre is exact on each polynomial piece."""
    h = 0.8
    kappa = kernels.SUPPORT[name]
    nodes, weights = np.polynomial.legendre.leggauss(10)   # exact up to degree 19; W(q) q^2 has degree <= 7
    total = 0.0
    for lo in range(int(kappa)):                            # the pieces [0,1], [1,2], [2,3] in units of h
        q = lo + 0.5 * (nodes + 1.0)
        r = np.zeros((len(q), dim))
        r[:, 0] = q * h
        wt, _ = taichi_kernel(name, dim, r, h)
        total += 0.5 * h * np.sum(weights * wt * (q * h) ** (dim - 1))
    surface = 2 * math.pi if dim == 2 else 4 * math.pi
    # only round-off is left (sums of ~30 terms of size ~1): 1e-12
    assert abs(surface * total - 1.0) < 1e-12, f"{name} {dim}D: radial integral {surface * total}"


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("name", NAMES)
def test_gradient_against_finite_differences(name, dim):
    """gradW(r) against central differences of W, at random r inside the support; also gradW(0) = 0."""
    rng = np.random.default_rng(3)
    h = 0.6
    kappa = kernels.SUPPORT[name]
    direction = rng.normal(size=(400, dim))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    q = rng.uniform(0.02, kappa - 0.02, size=400)
    r = direction * (q * h)[:, None]
    _, gt = taichi_kernel(name, dim, r, h)
    delta = 1e-5 * h
    fd = np.empty_like(r)
    for a in range(dim):
        e = np.zeros(dim)
        e[a] = delta
        wp, _ = taichi_kernel(name, dim, r + e, h)
        wm, _ = taichi_kernel(name, dim, r - e, h)
        fd[:, a] = (wp - wm) / (2 * delta)
    scale = np.abs(gt).max()
    # truncation O(delta^2 W''') ~ 1e-10 relative, round-off ~ eps W / delta ~ 1e-11 relative: 1e-7 is safe,
    # and a wrong derivative (a factor, a missing 1/h, a sign) is O(1)
    assert np.abs(gt - fd).max() < 1e-7 * scale
    _, gr = taichi_kernel(name, dim, np.zeros((1, dim)), h)
    assert np.all(gr == 0.0)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("name", NAMES)
def test_taichi_matches_reference(name, dim):
    """The Taichi kernels and the independent NumPy ones agree to round-off (inside and outside the support)."""
    rng = np.random.default_rng(5)
    h = 1.3
    r = rng.uniform(-1.1, 1.1, size=(2000, dim)) * kernels.SUPPORT[name] * h
    wt, gt = taichi_kernel(name, dim, r, h)
    wr, gr = reference.w(name, dim, r, h), reference.grad_w(name, dim, r, h)
    # same formulas evaluated in a different order: agreement to a few ulps of the largest value
    assert np.abs(wt - wr).max() < 1e-13 * np.abs(wr).max()
    assert np.abs(gt - gr).max() < 1e-13 * np.abs(gr).max()
    outside = np.linalg.norm(r, axis=1) >= kernels.SUPPORT[name] * h
    assert outside.any() and np.all(wt[outside] == 0.0) and np.all(gt[outside] == 0.0)


@pytest.mark.parametrize("name", NAMES)
def test_reference_gradient_finite_differences(name):
    """The reference gradW is the derivative of the reference W (so the oracle is itself checked)."""
    rng = np.random.default_rng(8)
    for dim in (2, 3):
        r = rng.normal(size=(300, dim))
        r *= (rng.uniform(0.02, reference.KAPPA[name] - 0.02, 300) / np.linalg.norm(r, axis=1))[:, None]
        g = reference.grad_w(name, dim, r, 1.0)
        fd = np.stack([(reference.w(name, dim, r + 1e-5 * e, 1.0) - reference.w(name, dim, r - 1e-5 * e, 1.0)) / 2e-5
                       for e in np.eye(dim)], axis=1)
        assert np.abs(g - fd).max() < 1e-7 * np.abs(g).max()   # same budget as above
