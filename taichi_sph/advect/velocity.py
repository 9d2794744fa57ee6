"""Prescribed velocity fields v(x, t) for node advection (paper eq. 22-23), as Taichi functions.

A field is a ``@ti.func`` ``f(x, t, p)`` returning a vector of the cloud's dimension, where ``p`` is a
5-vector of parameters: ``p[0]`` the amplitude U, ``p[1:1+d]`` the centre (``advect.velocity.centre``,
default the centre of the domain's box) and ``p[1+d]`` the radius (``advect.velocity.radius``, default
half the box's smallest side; :func:`field_params`; in 2D ``p[4]`` is unused). Register one in a few lines::

    @register("shear", dims=(2,), max_speed=lambda amplitude: amplitude)
    @ti.func
    def shear(x, t, p):
        return p[0] * ti.Vector([x[1] - 0.5, 0.0])

The right-hand side (``taichi_sph.advect.rhs``) multiplies v by -1 after ``reverse_at`` (the time reversal of the
paper's figures 10-16); fields themselves need not know about it. Coordinates are physical: the
fields below have zero normal velocity on the walls of the unit box (and of any box with integer
corners), except ``rotation`` (its corners turn out of the box), ``solid_rotation`` (tangent to every circle about the centre: a disc, an annulus; in 3D
to every sphere about it and every surface of revolution about the z axis through it: a ball, a capsule
along z) and ``disc_stream`` (zero on the circle of the given centre and radius).
"""

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import taichi as ti

PI = math.pi
N_PARAMS = 5   # length of the parameter vector p handed to every field


@dataclass(frozen=True)
class VelocityField:
    """A registered field: its Taichi function, the dimensions it supports and a bound on |v|."""

    name: str
    func: Callable          # @ti.func f(x, t, p) -> vector
    dims: tuple             # dimensions the field is defined in
    max_speed: Callable     # amplitude -> sup |v| over the box (the CFL bound of dt: auto uses it)
    doc: str


FIELDS: dict[str, VelocityField] = {}


def register(name: str, dims: tuple = (2,), max_speed: Callable | None = None):
    """Decorator: add a ``@ti.func f(x, t, p)`` to the registry under ``name``."""

    def wrap(func):
        FIELDS[name] = VelocityField(name=name, func=func, dims=tuple(dims),
                                     max_speed=max_speed or (lambda amplitude: abs(amplitude)),
                                     doc=(getattr(func, "__doc__", None) or "").strip())
        return func

    return wrap


def get(name: str, dim: int) -> VelocityField:
    """The field called ``name``; ValueError naming the known fields, or the dimensions it supports."""
    if name not in FIELDS:
        raise ValueError(f"advect.velocity.name: expected one of {', '.join(sorted(FIELDS))}, got {name!r}")
    field = FIELDS[name]
    if dim not in field.dims:
        raise ValueError(f"advect.velocity.name: {name!r} is defined for dim {list(field.dims)}, the scene has dim {dim}")
    return field


def field_params(config, box: np.ndarray) -> np.ndarray:
    """p[1:] of a velocity section: the centre (default the box's) and the radius (default half the box's
    smallest side), zero-padded to N_PARAMS - 1; ValueError naming the key for a centre of the wrong length."""
    d = box.shape[1]
    centre = np.asarray(config.centre if config.centre is not None else 0.5 * (box[0] + box[1]), float)
    if centre.shape != (d,):
        raise ValueError(f"advect.velocity.centre: expected {d} numbers, got {config.centre!r}")
    radius = config.radius if config.radius is not None else 0.5 * float(np.min(box[1] - box[0]))
    return np.concatenate([centre, [radius], np.zeros(N_PARAMS - 2 - d)])


@register("taylor_green", dims=(2,), max_speed=lambda amplitude: abs(amplitude))
@ti.func
def taylor_green(x, t, p):
    """Taylor-Green vortex v = U (sin pi x cos pi y, -cos pi x sin pi y) (paper section 3, figure 10)."""
    return p[0] * ti.Vector([ti.sin(PI * x[0]) * ti.cos(PI * x[1]), -ti.cos(PI * x[0]) * ti.sin(PI * x[1])])


@register("taylor_green_3d", dims=(3,), max_speed=lambda amplitude: 2.0 * abs(amplitude))
@ti.func
def taylor_green_3d(x, t, p):
    """3D Taylor-Green cell U (sin pi x cos pi y cos pi z, cos pi x sin pi y cos pi z, -2 cos pi x cos pi y sin pi z).

    Divergence-free (1 + 1 - 2 = 0) with zero normal velocity on the walls of the unit cube.
    """
    sx, sy, sz = ti.sin(PI * x[0]), ti.sin(PI * x[1]), ti.sin(PI * x[2])
    cx, cy, cz = ti.cos(PI * x[0]), ti.cos(PI * x[1]), ti.cos(PI * x[2])
    return p[0] * ti.Vector([sx * cy * cz, cx * sy * cz, -2.0 * cx * cy * sz])


@register("deformation_3d", dims=(3,), max_speed=lambda amplitude: 2.0 * abs(amplitude))
@ti.func
def deformation_3d(x, t, p):
    """LeVeque's 3D deformation U (2 sin^2 pi x sin 2pi y sin 2pi z, -sin 2pi x sin^2 pi y sin 2pi z, -sin 2pi x sin 2pi y sin^2 pi z).

    Divergence-free, zero normal velocity on the unit cube's walls; strongly stretching.
    """
    sx, sy, sz = ti.sin(PI * x[0]), ti.sin(PI * x[1]), ti.sin(PI * x[2])
    s2x, s2y, s2z = ti.sin(2 * PI * x[0]), ti.sin(2 * PI * x[1]), ti.sin(2 * PI * x[2])
    return p[0] * ti.Vector([2.0 * sx * sx * s2y * s2z, -s2x * sy * sy * s2z, -s2x * s2y * sz * sz])


@register("rotation", dims=(2,), max_speed=lambda amplitude: abs(amplitude) * math.sqrt(0.5))
@ti.func
def rotation(x, t, p):
    """Rigid rotation about (0.5, 0.5) with angular speed U: v = U (-(y - 1/2), x - 1/2). Not tangent to the box's
    walls: the corners turn out of it and the wall rule stops them, so it returns exactly only inside the inscribed
    disc (reversed at t = 1 in the unit box the return error is several dx and grows with N: 7.0 dx at 900 nodes,
    11.6 dx at 2500, rk4, dt auto; solid_rotation in a disc domain returns)."""
    return p[0] * ti.Vector([-(x[1] - 0.5), x[0] - 0.5])


@register("solid_rotation", dims=(2, 3), max_speed=lambda amplitude: abs(amplitude))
@ti.func
def solid_rotation(x, t, p):
    """Solid-body rotation about c = p[1:1+d], speed U at the radius R = p[1+d]: v = U/R (-(y - c_y), x - c_x[, 0]).

    Tangent to every circle about c: zero normal velocity on the walls of a disc or an annulus centred there;
    in 3D the axis is z through c, so v is tangent to every sphere about c (v . (x - c) = 0) and to every
    surface of revolution about that axis. |v| <= U within the radius R of the axis.
    """
    v = x * 0.0
    if ti.static(x.n == 2):
        v = p[0] / p[3] * ti.Vector([-(x[1] - p[2]), x[0] - p[1]])
    else:
        v = p[0] / p[4] * ti.Vector([-(x[1] - p[2]), x[0] - p[1], 0.0])
    return v


@register("disc_stream", dims=(2,), max_speed=lambda amplitude: 4.0 / 3.0 * abs(amplitude))
@ti.func
def disc_stream(x, t, p):
    """v = (d psi/dy, -d psi/dx) of the stream function psi = U y' q^2, q = 1 - |x'|^2/R^2, x' = x - c.

    Divergence-free and zero (both components) on the circle |x'| = R (c = p[1:3], R = p[3]): a dipole that
    shears a disc; |v| <= 4U/3 inside it.
    """
    xx, yy, r2 = x[0] - p[1], x[1] - p[2], p[3] * p[3]
    q = 1.0 - (xx * xx + yy * yy) / r2
    return p[0] * q * ti.Vector([q - 4.0 * yy * yy / r2, 4.0 * xx * yy / r2])
