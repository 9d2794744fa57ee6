"""Radial SPH kernels W(r) and their gradients as Taichi functions (docs/conventions.md §1).

Each kernel is selected by a compile-time id (``ti.static``), so one kernel body serves all
three. ``grad_w(r)`` is the gradient with respect to the argument r (r = x_j - x_i); it is
written as ``sigma / h^(d+2) * g(q) * r`` with g(q) = W'(q)/q finite at q = 0, so that
coincident nodes give a zero gradient rather than 0/0.

Adding a kernel: an id, a :data:`KERNELS` entry, and its branches in :func:`shape` and :func:`shape_dq_over_q`.
"""


import math
from dataclasses import dataclass

import taichi as ti

from taichi_sph.config import KERNEL_SUPPORT

WENDLAND_C2, CUBIC_SPLINE, QUINTIC_SPLINE = 0, 1, 2


@dataclass(frozen=True)
class KernelSpec:
    """One kernel: its compile-time id, support kappa (R = kappa h) and sigma_d (d = 2, 3) of W = sigma_d/h^d f(q)."""

    id: int
    support: float
    sigma: dict


KERNELS = {
    "wendland_c2": KernelSpec(WENDLAND_C2, KERNEL_SUPPORT["wendland_c2"],
                              {2: 7.0 / (4.0 * math.pi), 3: 21.0 / (16.0 * math.pi)}),
    "cubic_spline": KernelSpec(CUBIC_SPLINE, KERNEL_SUPPORT["cubic_spline"], {2: 10.0 / (7.0 * math.pi), 3: 1.0 / math.pi}),
    # Morris (1996); the 3/(359 pi) of some books integrates to 1.003 in 3D
    "quintic_spline": KernelSpec(QUINTIC_SPLINE, KERNEL_SUPPORT["quintic_spline"],
                                 {2: 7.0 / (478.0 * math.pi), 3: 1.0 / (120.0 * math.pi)}),
}
KERNEL_IDS = {name: k.id for name, k in KERNELS.items()}
SUPPORT = {name: k.support for name, k in KERNELS.items()}   # kappa: R = kappa h


def spec(name: str) -> KernelSpec:
    """The table entry of a kernel name; raises ValueError naming the known ones."""
    if name not in KERNELS:
        raise ValueError(f"kernel.name: expected one of {', '.join(KERNELS)}, got {name!r}")
    return KERNELS[name]


def kernel_id(name: str) -> int:
    """Compile-time id of a kernel name; raises ValueError naming the known ones."""
    return spec(name).id


def sigma(name: str, dim: int) -> float:
    """Normalisation constant sigma_d of W = sigma_d / h^d f(q)."""
    return spec(name).sigma[dim]


@ti.func
def shape(kid: ti.template(), q):
    """f(q), the kernel profile without its normalisation (W = sigma/h^d f(q))."""
    f = 0.0 * q
    if ti.static(kid == WENDLAND_C2):
        if q < 2.0:
            t = 1.0 - 0.5 * q
            f = t * t * t * t * (2.0 * q + 1.0)
    elif ti.static(kid == CUBIC_SPLINE):
        if q < 1.0:
            f = 1.0 - 1.5 * q * q + 0.75 * q * q * q
        elif q < 2.0:
            t = 2.0 - q
            f = 0.25 * t * t * t
    else:
        a, b, c = ti.max(3.0 - q, 0.0), ti.max(2.0 - q, 0.0), ti.max(1.0 - q, 0.0)
        f = a ** 5 - 6.0 * b ** 5 + 15.0 * c ** 5
    return f


@ti.func
def shape_dq_over_q(kid: ti.template(), q):
    """f'(q)/q, finite at q = 0; branch-free (clamped powers and selects), so that loops over candidates vectorise."""
    g = 0.0 * q
    if ti.static(kid == WENDLAND_C2):
        t = ti.max(1.0 - 0.5 * q, 0.0)
        g = -5.0 * t * t * t
    elif ti.static(kid == CUBIC_SPLINE):
        t = ti.max(2.0 - q, 0.0)
        g = ti.select(q < 1.0, -3.0 + 2.25 * q, -0.75 * t * t / ti.max(q, 1.0))
    else:
        # q < 1: -5 (a^4 - 6 b^4 + 15 c^4)/q expanded exactly (24q - 24q^3 + 10q^4 over q): no cancellation at q -> 0
        a, b = ti.max(3.0 - q, 0.0), ti.max(2.0 - q, 0.0)
        a2, b2 = a * a, b * b
        g = ti.select(q < 1.0, -120.0 + q * q * (120.0 - 50.0 * q),
                      -5.0 * (a2 * a2 - 6.0 * b2 * b2) / ti.max(q, 1.0))
    return g


@ti.func
def w(kid: ti.template(), dim: ti.template(), r, h, sig):
    """W_h(r) for a displacement vector r; sig is sigma_d (see :func:`sigma`)."""
    return sig / h ** dim * shape(kid, r.norm() / h)


@ti.func
def grad_w(kid: ti.template(), dim: ti.template(), r, h, sig):
    """grad W_h(r) with respect to r (radial: grad W(-r) = -grad W(r))."""
    return (sig / h ** (dim + 2) * shape_dq_over_q(kid, r.norm() / h)) * r
