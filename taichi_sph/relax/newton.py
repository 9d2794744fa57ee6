"""Newton-Krylov relaxation: root-finding of grad*_i 1 = 0 on the moving nodes (issue 9, docs/relax.md).

Every stationary point of V (eq. 19) has grad*1 = 0 (eq. 20), so the task is a root, not a minimum.
Each step solves J d = -grad*1 inexactly, J = d(grad*1)/dx over the moving nodes, by a Krylov method
preconditioned by smoothed-aggregation AMG on |J|: the class Jacobian with each pair's kernel Hessian
replaced by its absolute value (symmetric positive definite once scaled by the volumes).

- class / r0: J is assembled from the kernel Hessians by :func:`_hessian_blocks` (a Taichi kernel over the
  skin list); D J (D = diag V) is symmetric, the Hessian of V up to a factor, so MINRES solves it.
- r1: J d by finite differences of grad^R1*1 (one evaluation each, counted), GMRES.

``max_move`` is the trust radius: the step is scaled as a whole so that no node moves more than
max_move dx, then halved (up to BACKTRACK times) until the RMS Stokes default falls; when no trial
helps, the preconditioned descent direction -|J|^-1 grad*1 is tried the same way, and if that fails
too the run has stagnated. ``step`` is not used (Newton steps carry their own length); the history's
step column is the largest move of the accepted step, in dx.
"""

import numpy as np
import pyamg
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import taichi as ti

from taichi_sph.config import RelaxConfig
from taichi_sph.core.device import clamp_to_box, copy, copy_moving, perturb
from taichi_sph.core.kernels import shape_dq_over_q
from taichi_sph.operators.gradients import CLASS, R0
from taichi_sph.relax.problem import RelaxProblem
from taichi_sph.relax.step import Step

KRYLOV_TOL = 0.1        # relative residual of each linear solve (inexact Newton)
KRYLOV_MAX = 2         # Krylov iterations per step
BACKTRACK = 6           # halvings of a step before the next direction is tried
DQ = 1e-5               # step of the central difference of f'(q)/q in q (the radial curvature)
FD_EPS = 1e-7           # r1: |eps d| ~ FD_EPS h per node in the finite-difference products


@ti.func
def _pair_hessian(kid: ti.template(), dim: ti.template(), r, h, sig, absolute: ti.template()):
    """Hessian of W at r, s I + s' r r^T/|r| (s = sigma/h^(d+2) f'(q)/q); ``absolute``: |H| (eigenvalues s, s + s'|r|)."""
    q = r.norm() / h
    c = sig / h ** (dim + 2)
    s = c * shape_dq_over_q(kid, q)
    lo = ti.max(q - DQ, 0.0)
    ds = c * (shape_dq_over_q(kid, q + DQ) - shape_dq_over_q(kid, lo)) / ((q + DQ - lo) * h)   # d s / d|r|
    rr = ti.Matrix.zero(float, dim, dim)
    lam_r = s
    if q > 1e-12:
        u = r / r.norm()
        rr = u.outer_product(u)
        lam_r = s + ds * r.norm()
    hm = s * ti.Matrix.identity(float, dim) + (lam_r - s) * rr
    if ti.static(absolute):
        hm = ti.abs(s) * ti.Matrix.identity(float, dim) + (ti.abs(lam_r) - ti.abs(s)) * rr
    return hm


@ti.kernel
def _hessian_blocks(x: ti.types.ndarray(), volume: ti.types.ndarray(), nbr: ti.types.ndarray(),
                    nbr_count: ti.types.ndarray(), fixed: ti.types.ndarray(), off: ti.types.ndarray(),
                    blocks: ti.types.ndarray(), absblocks: ti.types.ndarray(), h: float, sig: float,
                    kid: ti.template(), dim: ti.template()):
    """Blocks of J = d(grad^CLASS*_i 1)/dx_j for moving i in rows off[i] .. off[i+1]-1: its neighbours, then
    the diagonal: J_ij = -V_j H(x_i - x_j), J_ii = sum_j V_j H(x_i - x_j); ``absblocks`` the same with |H|."""
    for i in range(x.shape[0]):
        if fixed[i] == 0:
            xi = x[i]
            diag = ti.Matrix.zero(float, dim, dim)
            adiag = ti.Matrix.zero(float, dim, dim)
            for k in range(nbr_count[i]):
                j = nbr[i, k]
                r = xi - x[j]
                hm = volume[j] * _pair_hessian(kid, dim, r, h, sig, False)
                am = volume[j] * _pair_hessian(kid, dim, r, h, sig, True)
                blocks[off[i] + k] = -hm
                absblocks[off[i] + k] = -am
                diag += hm
                adiag += am
            blocks[off[i + 1] - 1] = diag
            absblocks[off[i + 1] - 1] = adiag


@ti.kernel
def _trial(x: ti.types.ndarray(), x0: ti.types.ndarray(), d: ti.types.ndarray(), fixed: ti.types.ndarray(),
           box: ti.types.ndarray(), x_build: ti.types.ndarray(), alpha: float, dim: ti.template()) -> float:
    """x = clamp(x0 + alpha d) onto the box on the moving nodes; returns max |x - x_build|^2."""
    d2 = 0.0
    for i in range(x.shape[0]):
        if fixed[i] == 0:
            p = clamp_to_box(x0[i] + alpha * d[i], box, dim)
            x[i] = p
            ti.atomic_max(d2, (p - x_build[i]).norm_sqr())
    return d2


class JacobianArrays:
    """The device arrays of :func:`jacobian`, kept across Newton steps: the block arrays grow (by GROWTH) only when
    a step's neighbour lists need more blocks than they hold, so a run allocates them a few times, not every step."""

    GROWTH = 1.25

    def __init__(self, cloud):
        self.mat = ti.types.matrix(cloud.dim, cloud.dim, cloud.ti_real)
        self.off = ti.ndarray(ti.i32, shape=cloud.n + 1)
        self.blocks = self.absblocks = None
        self.capacity = 0

    def reserve(self, n_blocks: int) -> None:
        if n_blocks > self.capacity:
            self.capacity = max(n_blocks, int(self.GROWTH * self.capacity), 1)
            self.blocks = ti.ndarray(self.mat, shape=self.capacity)
            self.absblocks = ti.ndarray(self.mat, shape=self.capacity)


def jacobian(problem: RelaxProblem, arrays: JacobianArrays | None = None) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """(J, |J|) of grad^CLASS*1 over the moving coordinates (node-major, dim per node) as SciPy CSR, float64
    (``arrays``: the device arrays to fill, kept by the caller across steps; None: made for this call)."""
    c, nl = problem.cloud, problem.neighbours()
    fixed = c.arrays.fixed
    counts = nl.nbr_count.to_numpy().astype(np.int64)
    counts[fixed] = 0
    sizes = np.where(fixed, 0, counts + 1)
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    total = int(offsets[-1])
    arrays = arrays if arrays is not None else JacobianArrays(c)
    arrays.reserve(total)
    arrays.off.from_numpy(offsets.astype(np.int32))
    _hessian_blocks(c.x, c.volume, nl.nbr, nl.nbr_count, c.fixed, arrays.off, arrays.blocks, arrays.absblocks, c.h,
                    c.sigma, c.kid, c.dim)
    nbr = nl.nbr.to_numpy()
    moving = np.flatnonzero(~fixed)
    index = -np.ones(c.n, np.int64)
    index[moving] = np.arange(len(moving))
    # block (row node, column node) of every slot: the neighbours of each moving node, then itself
    row_node = np.repeat(np.arange(c.n), sizes)
    slot = np.arange(total) - offsets[row_node]
    is_diag = slot == counts[row_node]
    col_node = np.where(is_diag, row_node, nbr[row_node, np.minimum(slot, nbr.shape[1] - 1)])
    keep = index[col_node] >= 0
    bi, bj = index[row_node[keep]], index[col_node[keep]]
    m, d = len(moving), c.dim
    out = []
    for b in (arrays.blocks, arrays.absblocks):
        vals = b.to_numpy()[:total].astype(np.float64)[keep]
        rows = (bi[:, None, None] * d + np.arange(d)[None, :, None]).repeat(d, axis=2)
        cols = (bj[:, None, None] * d + np.arange(d)[None, None, :]).repeat(d, axis=1)
        out.append(sp.csr_matrix((vals.ravel(), (rows.ravel(), cols.ravel())), shape=(m * d, m * d)))
    return out[0], out[1]


class Newton:
    """Inexact Newton-Krylov with an AMG(|J|) preconditioner, a max_move trust radius and backtracking on the RMS."""

    uses_stiffness = False   # step: auto needs no power iteration (see relaxation.relax_cloud)

    @staticmethod
    def min_skin(config: RelaxConfig) -> float:
        """No extra skin: every trial point is evaluated on a list that ensure_list keeps valid."""
        return 0.0

    def __init__(self, problem: RelaxProblem, config: RelaxConfig, lam, red: np.ndarray):
        c = problem.cloud
        self.p = problem
        self.cap = config.max_move * c.dx
        self.moving = np.flatnonzero(~c.arrays.fixed)
        self.scale = 2.0 if problem.gid == R0 else 1.0     # grad^R0*1 = 2 grad^CLASS*1
        self.vol = np.repeat(c.arrays.volume[self.moving].astype(np.float64), c.dim)
        self.d = ti.ndarray(ti.types.vector(c.dim, c.ti_real), shape=c.n)
        self.jacobian_arrays = JacobianArrays(c)
        self.step_value = config.max_move
        self.start_value = 0.0
        self.rejected = 0                 # halved trials
        self.linear_iterations = 0        # Krylov iterations (r1: each one evaluation of grad*1)
        self.setups = 0                   # Jacobian assemblies and AMG hierarchies

    def state_dict(self) -> dict:
        return {"rejected": self.rejected, "linear_iterations": self.linear_iterations, "setups": self.setups}

    def details(self) -> dict:
        """metrics.json ``relax.details``: the raw Krylov iterations and the set-ups behind the evaluations."""
        return self.state_dict()

    def load_state_dict(self, d: dict) -> None:
        self.rejected, self.linear_iterations = int(d["rejected"]), int(d["linear_iterations"])
        self.setups = int(d["setups"])

    def _g(self) -> np.ndarray:
        return self.p.g.to_numpy()[self.moving].astype(np.float64).ravel()

    def _product(self, g0: np.ndarray):
        """v -> J v by finite differences of grad*1 about x (r1); x and p.g are left as they were."""
        p, c = self.p, self.p.cloud
        full = np.zeros((c.n, c.dim), dtype=c.real)
        h = c.h

        def apply(v):
            v = np.asarray(v, dtype=np.float64).ravel()
            vmax = np.abs(v).max()
            if vmax == 0:
                return np.zeros_like(v)
            eps = FD_EPS * h / vmax
            full[self.moving] = v.reshape(-1, c.dim)
            self.d.from_numpy(full)
            perturb(c.x, p.x_old, self.d, eps, c.fixed)
            p.evaluate(p.g_alt)
            copy_moving(c.x, p.x_old, c.fixed)
            ga = p.g_alt.to_numpy()[self.moving].astype(np.float64).ravel()
            return (ga - g0) / eps
        return spla.LinearOperator((len(g0), len(g0)), matvec=apply, dtype=np.float64)

    def _direction(self, g0: np.ndarray):
        """Newton direction (inexact) and the preconditioned descent direction, both (m d,)."""
        p = self.p
        jm, am = jacobian(p, self.jacobian_arrays)
        self.setups += 1
        dm = sp.diags(self.vol)
        a_spd = (dm @ am).tocsr()
        b_modes = np.kron(np.ones((len(self.moving), 1)), np.eye(p.cloud.dim))
        # local Jacobi weights: pyamg's default estimates a spectral radius from an unseeded random vector
        ml = pyamg.smoothed_aggregation_solver(a_spd.tobsr(blocksize=(p.cloud.dim,) * 2), B=b_modes, max_coarse=500,
                                           coarse_solver="splu", smooth=("jacobi", {"weighting": "local"}))
        vcycle = ml.aspreconditioner(cycle="V")
        count = [0]

        def tick(_):
            count[0] += 1
        if p.gid in (CLASS, R0):
            d, _ = spla.minres((dm @ jm).tocsr() * self.scale, -(self.vol * g0), M=vcycle, rtol=KRYLOV_TOL,
                               maxiter=KRYLOV_MAX, callback=tick)
        else:
            pre = spla.LinearOperator(a_spd.shape, matvec=lambda r: vcycle @ (self.vol * r), dtype=np.float64)
            d, _ = spla.gmres(self._product(g0), -g0, M=pre, rtol=KRYLOV_TOL, restart=KRYLOV_MAX, maxiter=1,
                              callback=tick, callback_type="pr_norm")
        self.linear_iterations += count[0]
        descent = -(vcycle @ (self.vol * g0)) / self.scale
        return d, descent

    def _try(self, direction: np.ndarray, stats: dict, it: int):
        """Backtracking along ``direction`` from x_old: the reductions of the first trial whose RMS falls, or None."""
        p, c = self.p, self.p.cloud
        step = direction.reshape(-1, c.dim)
        move = np.sqrt((step * step).sum(axis=1)).max() if len(step) else 0.0
        alpha = 1.0 if move <= self.cap else self.cap / move
        full = np.zeros((c.n, c.dim), dtype=c.real)
        full[self.moving] = step
        self.d.from_numpy(full)
        for _ in range(BACKTRACK + 1):
            d2 = _trial(c.x, p.x_old, self.d, c.fixed, p.box, p.nl.x_build, alpha, c.dim)
            if c.sdf is not None:
                d2, _ = p.keep_inside()
            p.ensure_list(float(d2))
            red = p.evaluate(p.g_alt)
            p.check(red, it + 1)
            if p.stats(red)["rms"] < stats["rms"]:
                return red, alpha * move / c.dx
            alpha *= 0.5
            self.rejected += 1
        copy_moving(c.x, p.x_old, c.fixed)
        return None, 0.0

    def step(self, it: int, stats: dict) -> Step:
        p, c = self.p, self.p.cloud
        copy(p.x_old, c.x)
        g0 = self._g()
        newton, descent = self._direction(g0)
        for direction in (newton, descent):
            red, moved = self._try(direction, stats, it)
            if red is not None:
                p.g, p.g_alt = p.g_alt, p.g
                return Step(p.stats(red), moved)
        return Step(stats, 0.0, stalled="neither the Newton nor the preconditioned descent direction lowers the "
                                         "RMS Stokes default")
