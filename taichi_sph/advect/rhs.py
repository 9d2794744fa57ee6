"""The right-hand side of the node motion: f_i = sign v(x_i, t) - gamma grad*_i 1 (paper eq. 23-24).

Moving nodes follow the prescribed velocity v (:mod:`taichi_sph.advect.velocity`) minus the ALE
velocity c_i = gamma grad*_i 1 of the chosen dual gradient; fixed nodes never move. With gamma > 0
every evaluation rebuilds the neighbour list and evaluates grad*1 on the device (:meth:`prepare_point`);
the steppers then combine f into their stages inside their own kernels through :func:`f_node`.
"""

import math

import numpy as np
import taichi as ti

from taichi_sph.advect import velocity as vel
from taichi_sph.config import AdvectConfig
from taichi_sph.core.sdf import may_exceed, phi_and_normal, record
from taichi_sph.errors import CloudError, RunError


@ti.func
def box_wall(i, xi, f, p: ti.template(), phi: ti.template(), origin: ti.template(), x_ref: ti.template(),
             phi_ref: ti.template()):
    """A node outside the domain box (p[N_PARAMS:] = lo, hi) keeps only the components of f that point back in
    (node i at xi)."""
    for a in ti.static(range(xi.n)):
        if xi[a] < p[vel.N_PARAMS + a]:
            f[a] = ti.max(f[a], 0.0)
        elif xi[a] > p[vel.N_PARAMS + xi.n + a]:
            f[a] = ti.min(f[a], 0.0)
    return f


@ti.func
def sdf_wall(i, xi, f, p: ti.template(), phi: ti.template(), origin: ti.template(), x_ref: ti.template(),
             phi_ref: ti.template()):
    """The wall rule of a signed-distance domain (grid values ``phi`` from ``origin``; core/sdf.py): :func:`box_wall`
    on its bounding box, and a node outside (phi > 0) keeps no component of f along the outward normal grad phi.
    phi is read only where node i's record (x_ref, phi_ref: the cloud's, shared with the relaxation's projection
    and the escape check) cannot prove it inside."""
    f = box_wall(i, xi, f, p, phi, origin, x_ref, phi_ref)
    base = vel.N_PARAMS + 3 * xi.n
    if may_exceed(i, xi, 0.0, x_ref, phi_ref, p[base + 1]):
        value, nrm = phi_and_normal(xi, phi, origin, p[base], xi.n)
        record(i, xi, value, p[base + 2], x_ref, phi_ref)
        if value > 0:
            fn = f.dot(nrm)
            if fn > 0:
                f -= fn * nrm
    return f


@ti.func
def f_node(i, xi, fixed_i, gi, t, sign, gamma, p: ti.template(), phi: ti.template(), origin: ti.template(),
           x_ref: ti.template(), phi_ref: ti.template(), field: ti.template(), use_g: ti.template(),
           wall: ti.template()):
    """f_i = sign v(x_i, t) - gamma grad*_i 1 for a moving node i at xi (eq. 23-24), 0 for a fixed one.

    Walls: v is evaluated at x_i clamped to the domain box, and ``wall`` (:func:`box_wall`, or
    :func:`sdf_wall` for a non-box domain) removes what points out of the domain for a node outside it.
    Inside the domain this is eq. 23-24 unchanged; a node that the ALE term pushed past a wall meets the
    wall's velocity (zero normal component) instead of the field's continuation beyond it, and cannot drift
    out through the gaps of the fixed layers.
    """
    pv = ti.Vector([p[a] for a in ti.static(range(vel.N_PARAMS))])
    xc = xi
    for a in ti.static(range(xi.n)):   # clamped to the box, then in the cloud's coordinates (the field's)
        lo, hi, offset = p[vel.N_PARAMS + a], p[vel.N_PARAMS + xi.n + a], p[vel.N_PARAMS + 2 * xi.n + a]
        xc[a] = ti.min(ti.max(xi[a], lo), hi) + offset
    f = sign * field(xc, t, pv)
    if ti.static(use_g):
        f -= gamma * gi
    f = wall(i, xi, f, p, phi, origin, x_ref, phi_ref)
    if fixed_i != 0:
        f *= 0.0
    return f


@ti.kernel
def _rhs(x: ti.types.ndarray(), fixed: ti.types.ndarray(), g: ti.types.ndarray(), out: ti.types.ndarray(),
         t: float, sign: float, gamma: float, p: ti.types.ndarray(), phi: ti.types.ndarray(),
         origin: ti.types.ndarray(), x_ref: ti.types.ndarray(), phi_ref: ti.types.ndarray(), field: ti.template(),
         use_g: ti.template(), wall: ti.template()):
    """out_i = f_i(x) (eq. 23-24)."""
    for i in range(x.shape[0]):
        out[i] = f_node(i, x[i], fixed[i], g[i], t, sign, gamma, p, phi, origin, x_ref, phi_ref, field, use_g, wall)


class RightHandSide:
    """f of eq. 23-24 for one cloud: the velocity field and its parameters, gamma, and grad*1 into ``g``."""

    def __init__(self, cloud, ops, config: AdvectConfig):
        self.cloud, self.ops = cloud, ops
        self.gradient, self.gamma = config.gradient, config.gamma
        self.amplitude, self.reverse_at = config.velocity.amplitude, config.velocity.reverse_at
        self.field = vel.get(config.velocity.name, cloud.dim)
        self.use_g = config.gamma > 0
        self.g = ti.ndarray(ti.types.vector(cloud.dim, cloud.ti_real), shape=cloud.n)   # grad*1 at cloud.x
        # p = [U, the field's parameters, the box in device coordinates (lo, hi), Cloud.offset[, the grid's]]
        params = [[config.velocity.amplitude], vel.field_params(config.velocity, cloud.arrays.domain), cloud.box[0],
                  cloud.box[1], cloud.offset]
        grid = cloud.sdf
        if grid is None:          # the box: the grid and records are not read (one-element placeholders)
            self.wall = box_wall
            self.phi = ti.ndarray(cloud.ti_real, shape=(1,) * cloud.dim)
            self.origin = ti.ndarray(cloud.ti_real, shape=cloud.dim)
            self.x_ref = ti.ndarray(ti.types.vector(cloud.dim, cloud.ti_real), shape=1)
            self.phi_ref = ti.ndarray(cloud.ti_real, shape=1)
        else:                     # kernel arguments, not a closure: the kernels compile once, not once per cloud
            self.wall = sdf_wall
            self.phi, self.origin = grid.values, grid.origin
            self.x_ref, self.phi_ref = grid.bounds(cloud.n)
            params.append([1.0 / grid.cell, grid.lipschitz, grid.round_off])   # p[N_PARAMS + 3 d:], as sdf_wall reads
        params = np.concatenate(params)
        self.p = ti.ndarray(cloud.ti_real, shape=len(params))
        self.p.from_numpy(params.astype(cloud.real))

    @property
    def kernel_args(self) -> tuple:
        """(gamma, p, phi, origin, x_ref, phi_ref, field, use_g, wall): the arguments every stage kernel passes on
        to :func:`f_node`, in that order."""
        return (self.gamma, self.p, self.phi, self.origin, self.x_ref, self.phi_ref, self.field.func, self.use_g,
                self.wall)

    def max_speed(self) -> float:
        """sup |v| of the velocity field (before the ALE term)."""
        return float(self.field.max_speed(self.amplitude))

    def gradient_scale(self) -> float:
        """A bound of |df/dx| without the ALE term: the velocity's scale (pi U for Taylor-Green)."""
        return math.pi * self.max_speed()

    def sign(self, t_start: float) -> float:
        """+1 before the reversal, -1 after it; every step lies on one side (steps land on reverse_at)."""
        ra = self.reverse_at
        return -1.0 if (ra is not None and t_start >= ra) else 1.0

    def prepare_point(self, context: str) -> None:
        """Rebuild the neighbour list and evaluate grad*1 at cloud.x into ``g`` (gamma > 0 only)."""
        if not self.use_g:
            return
        try:
            self.cloud.rebuild()
            self.ops.dual_one(self.gradient, out=self.g)
        except CloudError as exc:   # a node lost its neighbours or R1 went singular mid-run: a blow-up
            raise RunError(f"advect: blow-up at {context}: {exc}") from None

    def evaluate(self, out, t: float, sign: float, context: str) -> None:
        """out = f(cloud.x, t)."""
        self.prepare_point(context)
        _rhs(self.cloud.x, self.cloud.fixed, self.g, out, t, sign, *self.kernel_args)
