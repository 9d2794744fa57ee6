"""Signed distances on the device: any domain sampled once onto a grid, read by (bi/tri)linear interpolation.

Relaxation keeps moving nodes inside with :func:`keep_inside` (projection along grad phi onto
phi = -margin), advection's wall rule takes the normal from :func:`phi_and_normal` and its escape check
counts the nodes beyond a margin (:meth:`SdfGrid.beyond`); no Python call per node per iteration. The
grid covers the domain's bounds plus a few cells and holds max(phi, -BAND_CELLS cells), which is all that is read
(docs/domains.md, "Polygons with many vertices"; a mesh stores an upper bound of phi beyond the band outside,
:meth:`Domain.phi_on_grid`); beyond the grid phi grows with the distance to it (an upper bound, so a node there is
always moved back). The interpolant is ``lipschitz``-Lipschitz, so each node's
last evaluated phi bounds phi near it (:func:`may_exceed`): nodes far from the wall are not evaluated at all
(docs/domains.md, "Keeping nodes inside").
"""


from dataclasses import dataclass, field

import numpy as np
import taichi as ti

from taichi_sph import runtime
from taichi_sph.core.device import NONE_FOUND
from taichi_sph.core.domains import Domain

PAD_CELLS = 4          # cells of grid beyond the domain's bounds on every side
MAX_GRID_NODES = 2**25  # a finer grid is coarsened to this many nodes (memory: 8 bytes a node in f64)
UNKNOWN = 1e30         # the recorded phi of a node not evaluated since it moved: no bound holds
BAND_CELLS = 8         # the grid holds max(phi, -this many cells), 2 dx (Domain.phi_on_grid): above ESCAPE_MARGIN


@dataclass
class SdfGrid:
    """phi sampled at lo + k * cell, k in [0, m) per axis, as a Taichi ndarray of shape m."""

    lo: np.ndarray
    cell: float
    shape: tuple
    values: object          # ti.ndarray (m_0, ..., m_{d-1})
    origin: object          # ti.ndarray (d,) of lo
    dim: int
    lipschitz: float = 1.0  # a bound on |grad phi| of the interpolant, beyond the grid too (:func:`lipschitz`)
    round_off: float = 0.0  # a bound on the rounding error of one interpolated phi (values and position)
    _bounds: tuple = field(default=None, repr=False)   # (x_ref, phi_ref) of :meth:`bounds`

    @classmethod
    def sample(cls, domain: Domain, cell: float, offset=None):
        """Evaluate phi (NumPy) once on the grid, inside no lower than -:data:`BAND_CELLS` cells (the projection
        reads phi near the wall and outside only), and copy it to the device; ``offset``: that of the device
        positions it is read at (Cloud.offset), subtracted from the device's ``origin``."""
        rt = runtime.current()
        b = domain.bounds()
        d = domain.dim
        extent = b[1] - b[0] + 2 * PAD_CELLS * cell
        cell = max(cell, float((np.prod(extent) / MAX_GRID_NODES) ** (1.0 / d)))
        lo = b[0] - PAD_CELLS * cell
        m = np.ceil((b[1] + PAD_CELLS * cell - lo) / cell).astype(np.int64) + 1
        axes = [lo[a] + np.arange(m[a]) * cell for a in range(d)]
        values = domain.phi_on_grid(axes, -BAND_CELLS * cell)
        real = ti.f64 if rt.precision == "f64" else ti.f32
        arr = ti.ndarray(real, shape=tuple(int(v) for v in m))
        arr.from_numpy(values.astype(rt.real))
        origin = ti.ndarray(real, shape=d)
        local = lo - (0.0 if offset is None else np.asarray(offset, float))
        origin.from_numpy(local.astype(rt.real))
        stored = values.astype(rt.real)
        lip = lipschitz(stored, cell)
        # one interpolation rounds the values' sums and the position in cells (p - lo) / cell, whose error moves phi
        # by up to lip times eps times the larger of the grid's extent and its largest device coordinate
        largest = float(np.max(np.maximum(np.abs(local), np.abs(local + (m - 1) * cell))))
        extent = max(float(np.max(m - 1)) * cell, largest)
        round_off = 64 * float(np.finfo(rt.real).eps) * (float(np.abs(stored).max()) + lip * extent)
        return cls(lo=lo, cell=float(cell), shape=tuple(int(v) for v in m), values=arr, origin=origin, dim=d,
                   lipschitz=lip, round_off=round_off)

    def bounds(self, n: int) -> tuple:
        """(x_ref (n, d), phi_ref (n,)) ndarrays: node i's phi was at most phi_ref_i at x_ref_i (UNKNOWN until a
        kernel records one; :func:`may_exceed`). A fact about phi alone, so any kernel of a cloud of n nodes may
        read and record it."""
        if self._bounds is None or self._bounds[1].shape[0] != n:
            rt = runtime.current()
            real = ti.f64 if rt.precision == "f64" else ti.f32
            x_ref = ti.ndarray(ti.types.vector(self.dim, real), shape=n)
            x_ref.fill(0)
            phi_ref = ti.ndarray(real, shape=n)
            phi_ref.fill(UNKNOWN)
            self._bounds = (x_ref, phi_ref)
        return self._bounds

    def project_inside(self, x, fixed, margin: float) -> int:
        """Move every moving node with phi > -margin back onto phi = -margin; returns how many were moved."""
        return int(_project(x, fixed, self.values, self.origin, 1.0 / self.cell, margin, self.dim))

    def beyond(self, x, fixed, margin: float) -> np.ndarray:
        """[how many moving nodes have phi > margin, the first of them (NONE_FOUND if none)], on the device."""
        x_ref, phi_ref = self.bounds(x.shape[0])
        return np.array(_beyond(x, fixed, self.values, self.origin, 1.0 / self.cell, margin, x_ref,
                                phi_ref, self.lipschitz, self.round_off, self.dim))

    def evaluate(self, x) -> np.ndarray:
        """(phi, normal) at the device positions x, on the host: (N,), (N, d)."""
        n = x.shape[0]
        out = ti.ndarray(ti.f64, shape=(n, self.dim + 1))
        _evaluate(x, self.values, self.origin, 1.0 / self.cell, out, self.dim)
        a = out.to_numpy()
        return a[:, 0], a[:, 1:]


def lipschitz(values: np.ndarray, cell: float) -> float:
    """|grad phi| <= sqrt(sum_a L_a^2) for the multilinear interpolant of ``values``: its derivative along axis a is
    a convex combination of the grid's differences along a, at most L_a = max |dv| / cell; beyond the grid phi
    grows by the distance to it (slope 1 per axis), hence L_a >= 1."""
    slopes = [max(float(np.abs(np.diff(values, axis=a)).max(initial=0.0)) / cell, 1.0) for a in range(values.ndim)]
    return float(np.sqrt(np.sum(np.square(slopes))))


@ti.func
def phi_and_normal(p, values: ti.template(), origin: ti.template(), inv_cell, dim: ti.template()):
    """phi at p by multilinear interpolation, and its normalised gradient (the outward normal); the grid's nodes
    per axis are the shape of ``values``."""
    dims = values.shape
    u = ti.Vector.zero(float, dim)
    k = ti.Vector.zero(ti.i32, dim)
    q = p * 0.0
    for a in ti.static(range(dim)):
        s = (p[a] - origin[a]) * inv_cell
        c = ti.min(ti.max(s, 0.0), ti.cast(dims[a] - 1, float))
        q[a] = (s - c) / inv_cell                                # offset beyond the grid (zero inside it)
        k[a] = ti.min(ti.cast(ti.floor(c), ti.i32), dims[a] - 2)
        u[a] = c - k[a]
    phi = 0.0
    grad = ti.Vector.zero(float, dim)
    for corner in ti.static(ti.grouped(ti.ndrange(*([2] * dim)))):
        wgt = 1.0
        for a in ti.static(range(dim)):
            wgt *= u[a] if corner[a] == 1 else 1.0 - u[a]
        v = 0.0
        if ti.static(dim == 2):
            v = values[k[0] + corner[0], k[1] + corner[1]]
        else:
            v = values[k[0] + corner[0], k[1] + corner[1], k[2] + corner[2]]
        phi += wgt * v
        for b in ti.static(range(dim)):
            dw = inv_cell
            for a in ti.static(range(dim)):
                if ti.static(a == b):
                    dw *= 1.0 if corner[a] == 1 else -1.0
                else:
                    dw *= u[a] if corner[a] == 1 else 1.0 - u[a]
            grad[b] += dw * v
    beyond = q.norm()
    if beyond > 0:
        phi += beyond
        grad = q / beyond
    return phi, grad / ti.max(grad.norm(), 1e-300)


@ti.func
def may_exceed(i, p, level, x_ref: ti.template(), phi_ref: ti.template(), lip):
    """False when phi(p) <= level is proven by node i's record: phi(p) <= phi_ref_i + lip |p - x_ref_i|."""
    return phi_ref[i] + lip * (p - x_ref[i]).norm() > level


@ti.func
def record(i, p, phi, tol, x_ref: ti.template(), phi_ref: ti.template()):
    """Node i's phi at p, plus ``tol`` for the rounding of the interpolation (a bound, as :func:`may_exceed` reads
    it)."""
    x_ref[i] = p
    phi_ref[i] = phi + tol


@ti.func
def pull_inside(p, values: ti.template(), origin: ti.template(), inv_cell, margin, dim: ti.template()):
    """p moved along the normal onto phi = -margin if it lies beyond (Newton, at most 3 steps), the last normal used
    (zero if p was inside) and phi at the p given."""
    nrm = p * 0.0
    first = 0.0
    for k in range(3):
        phi, n = phi_and_normal(p, values, origin, inv_cell, dim)
        if k == 0:
            first = phi
        if phi <= -margin:   # inside: the later steps would change nothing
            break
        p -= (phi + margin) * n
        nrm = n
    return p, nrm, first


@ti.kernel
def _project(x: ti.types.ndarray(), fixed: ti.types.ndarray(), values: ti.types.ndarray(),
             origin: ti.types.ndarray(), inv_cell: float, margin: float,
             dim: ti.template()) -> ti.i32:
    moved = 0
    for i in range(x.shape[0]):
        if fixed[i] == 0:
            p, _, _ = pull_inside(x[i], values, origin, inv_cell, margin, dim)
            if (p - x[i]).norm_sqr() > 0:
                moved += 1
            x[i] = p
    return moved


@ti.kernel
def _beyond(x: ti.types.ndarray(), fixed: ti.types.ndarray(), values: ti.types.ndarray(),
            origin: ti.types.ndarray(), inv_cell: float, margin: float,
            x_ref: ti.types.ndarray(), phi_ref: ti.types.ndarray(), lip: float, tol: float,
            dim: ti.template()) -> (float, float):
    # a tuple of float (the precision of ti.init), not a vector type built at import in f32
    count, first = 0.0, NONE_FOUND
    for i in range(x.shape[0]):
        if fixed[i] == 0 and may_exceed(i, x[i], margin, x_ref, phi_ref, lip):
            phi, _ = phi_and_normal(x[i], values, origin, inv_cell, dim)
            record(i, x[i], phi, tol, x_ref, phi_ref)
            if phi > margin:
                count += 1.0
                ti.atomic_min(first, ti.cast(i, float))
    return count, first


@ti.kernel
def _evaluate(x: ti.types.ndarray(), values: ti.types.ndarray(), origin: ti.types.ndarray(),
              inv_cell: float, out: ti.types.ndarray(), dim: ti.template()):
    for i in range(x.shape[0]):
        phi, nrm = phi_and_normal(x[i], values, origin, inv_cell, dim)
        out[i, 0] = phi
        for a in ti.static(range(dim)):
            out[i, a + 1] = nrm[a]
