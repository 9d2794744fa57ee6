"""Advection of a cloud with the ALE correction: dx_i/dt = v(x_i) - gamma grad*_i 1 (paper eq. 23-24).

Moving nodes follow the prescribed velocity v (``taichi_sph.advect.velocity``) minus the ALE velocity
c_i = gamma grad*_i 1 of the chosen dual gradient; fixed nodes never move. Every right-hand-side
evaluation with gamma > 0 rebuilds the neighbour list and evaluates grad*1 in Taichi kernels on
the device; only scalars (error norms, checks, Stokes statistics) come back to the host per step,
and positions only for output frames.

Integrators (coefficients in :mod:`taichi_sph.advect.tableaux`): ``rk4`` (fixed step), ``dopri5``
(adaptive Dormand-Prince 5(4)), ``rkc`` (stabilised explicit Runge-Kutta-Chebyshev, stages from an
estimated spectral radius, adaptive or fixed step). The spectral radius rho of the Jacobian of the
right-hand side is estimated by power iteration on Jacobian-vector products taken by finite
differences (each one a rebuild and a grad*1). Every integrator lands a step exactly on
``reverse_at`` (the velocity changes sign there) and on ``t_end``.
"""

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np
import taichi as ti

from taichi_sph.advect import tableaux as itg
from taichi_sph.advect import velocity as vel
from taichi_sph.errors import CloudError, RunError, StabilityError
from taichi_sph.operators.gradients import GRADIENTS

RHO_MARGIN = 1.5          # rho grows from ~3.0 gamma/h^2 (lattice) to ~4.2 gamma/h^2 (measured on advected clouds)
SPECTRAL_EVERY = 25       # steps between warm-started re-estimates of rho (rkc; and the rk4/dopri5 monitor)


# ------------------------------------------------------------------------------------------ kernels


@ti.func
def _f(xi, fixed_i, gi, t, sign, gamma, p: ti.template(), field: ti.template(), use_g: ti.template()):
    """f_i = sign v(x_i, t) - gamma grad*_i 1 for a moving node (eq. 23-24), 0 for a fixed one.

    Walls (the domain box, p[N_PARAMS:] = lo, hi): v is evaluated at x_i clamped to the box, and a node
    outside the box keeps only the components of f that point back in. Inside the box this is eq. 23-24
    unchanged; a node that the ALE term pushed past a wall meets the wall's velocity (zero normal
    component) instead of the Taylor-Green mirror cell beyond it, and cannot drift out through the gaps
    of the fixed layers.
    """
    pv = ti.Vector([p[a] for a in ti.static(range(vel.N_PARAMS))])
    xc = xi
    for a in ti.static(range(xi.n)):
        xc[a] = ti.min(ti.max(xi[a], p[vel.N_PARAMS + a]), p[vel.N_PARAMS + xi.n + a])
    f = sign * field(xc, t, pv)
    if ti.static(use_g):
        f -= gamma * gi
    for a in ti.static(range(xi.n)):
        if xi[a] < p[vel.N_PARAMS + a]:
            f[a] = ti.max(f[a], 0.0)
        elif xi[a] > p[vel.N_PARAMS + xi.n + a]:
            f[a] = ti.min(f[a], 0.0)
    if fixed_i != 0:
        f *= 0.0
    return f


@ti.kernel
def _rhs(x: ti.types.ndarray(), fixed: ti.types.ndarray(), g: ti.types.ndarray(), k: ti.types.ndarray(),
         slot: ti.i32, t: float, sign: float, gamma: float, p: ti.types.ndarray(), field: ti.template(),
         use_g: ti.template()):
    """k[slot, i] = f_i(x) (eq. 23-24)."""
    for i in range(x.shape[0]):
        k[slot, i] = _f(x[i], fixed[i], g[i], t, sign, gamma, p, field, use_g)


@ti.kernel
def _rk_stage(x: ti.types.ndarray(), x0: ti.types.ndarray(), fixed: ti.types.ndarray(), g: ti.types.ndarray(),
              k: ti.types.ndarray(), a: ti.types.ndarray(), slot: ti.i32, t: float, sign: float, gamma: float,
              dt: float, p: ti.types.ndarray(), field: ti.template(), use_g: ti.template(),
              evaluate: ti.template(), first: ti.template()):
    """Runge-Kutta stage `slot` at x, then x <- x0 + dt sum_{j <= slot} A[slot + 1, j] k_j (the next stage's point).

    ``evaluate``: compute k[slot] = f(x) (False when FSAL already holds it); ``first``: x0 <- x first.
    """
    for i in range(x.shape[0]):
        xi = x[i]
        if ti.static(first):
            x0[i] = xi
        if ti.static(evaluate):
            k[slot, i] = _f(xi, fixed[i], g[i], t, sign, gamma, p, field, use_g)
        if fixed[i] == 0:
            acc = 0.0 * xi
            for j in range(slot + 1):
                acc += a[slot + 1, j] * k[j, i]
            x[i] = x0[i] + dt * acc


@ti.func
def _check_node(xi, x0i, i, lo: ti.template(), hi: ti.template(), dim: ti.template()):
    """(finite, outside [lo, hi], |x_i - x0_i|) of one moving node."""
    finite = True
    outside = False
    for a in ti.static(range(dim)):
        if not (ti.abs(xi[a]) < 1e300):   # false for NaN and inf
            finite = False
        if xi[a] < lo[a] or xi[a] > hi[a]:
            outside = True
    return finite, outside, (xi - x0i).norm()


@ti.kernel
def _rk_finish(x: ti.types.ndarray(), x0: ti.types.ndarray(), fixed: ti.types.ndarray(), g: ti.types.ndarray(),
               k: ti.types.ndarray(), b: ti.types.ndarray(), e: ti.types.ndarray(), slot: ti.i32, t: float,
               sign: float, gamma: float, dt: float, p: ti.types.ndarray(), lo: ti.types.ndarray(),
               hi: ti.types.ndarray(), field: ti.template(), use_g: ti.template(), want_error: ti.template(),
               dim: ti.template()) -> ti.types.vector(6, float):
    """Last stage k[slot] = f(x), then x <- x0 + dt sum_j b_j k_j; returns the step's checks.

    [max |dt sum_j e_j k_j| (local error, e = b - b_hat), max |x - x0|, non-finite nodes, first one,
    nodes outside [lo, hi], first one].
    """
    err, disp, nbad, fbad, nout, fout = 0.0, 0.0, 0.0, 1e30, 0.0, 1e30
    for i in range(x.shape[0]):
        xi = x[i]
        k[slot, i] = _f(xi, fixed[i], g[i], t, sign, gamma, p, field, use_g)
        if fixed[i] == 0:
            acc = 0.0 * xi
            est = 0.0 * xi
            for j in range(slot + 1):
                acc += b[j] * k[j, i]
                if ti.static(want_error):
                    est += e[j] * k[j, i]
            y = x0[i] + dt * acc
            x[i] = y
            finite, outside, d = _check_node(y, x0[i], i, lo, hi, dim)
            if not finite:
                nbad += 1.0
                ti.atomic_min(fbad, ti.cast(i, float))
            else:
                ti.atomic_max(disp, d)
                if outside:
                    nout += 1.0
                    ti.atomic_min(fout, ti.cast(i, float))
                if ti.static(want_error):
                    ti.atomic_max(err, dt * est.norm())
    return ti.Vector([err, disp, nbad, fbad, nout, fout])


@ti.kernel
def _rkc_stage(x: ti.types.ndarray(), x0: ti.types.ndarray(), y2: ti.types.ndarray(), fixed: ti.types.ndarray(),
               g: ti.types.ndarray(), k: ti.types.ndarray(), f0: ti.i32, fj: ti.i32, t: float, sign: float,
               gamma: float, c0: float, c1: float, c2: float, d0: float, d1: float, p: ti.types.ndarray(),
               field: ti.template(), use_g: ti.template(), evaluate: ti.template(), first: ti.template()):
    """RKC stage: k[fj] = F(Y_{j-1}) (Y_{j-1} = x), then Y_j = c0 Y_0 + c1 Y_{j-1} + c2 Y_{j-2} + d0 F_0 + d1 F(Y_{j-1}).

    x <- Y_j and y2 <- Y_{j-1} (y2 held Y_{j-2}). ``first``: x0 <- x and, with ``evaluate``, F_0 into k[f0].
    """
    for i in range(x.shape[0]):
        yj1 = x[i]
        if ti.static(first):
            x0[i] = yj1
        if ti.static(evaluate):
            k[fj, i] = _f(yj1, fixed[i], g[i], t, sign, gamma, p, field, use_g)
        if fixed[i] == 0:
            yj2 = y2[i]
            if ti.static(first):
                yj2 = yj1
            x[i] = c0 * x0[i] + c1 * yj1 + c2 * yj2 + d0 * k[f0, i] + d1 * k[fj, i]
        y2[i] = yj1


@ti.kernel
def _rkc_finish(x: ti.types.ndarray(), x0: ti.types.ndarray(), fixed: ti.types.ndarray(), g: ti.types.ndarray(),
                k: ti.types.ndarray(), f0: ti.i32, fj: ti.i32, t: float, sign: float, gamma: float, dt: float,
                p: ti.types.ndarray(), lo: ti.types.ndarray(), hi: ti.types.ndarray(), field: ti.template(),
                use_g: ti.template(), dim: ti.template()) -> ti.types.vector(6, float):
    """k[fj] = F(y_{n+1}) (y_{n+1} = x) and the checks of :func:`_rk_finish`, with RKC's error estimate
    max_i |0.8 (y_n - y_{n+1}) + 0.4 dt (F(y_n) + F(y_{n+1}))|."""
    err, disp, nbad, fbad, nout, fout = 0.0, 0.0, 0.0, 1e30, 0.0, 1e30
    for i in range(x.shape[0]):
        y = x[i]
        f = _f(y, fixed[i], g[i], t, sign, gamma, p, field, use_g)
        k[fj, i] = f
        if fixed[i] == 0:
            finite, outside, d = _check_node(y, x0[i], i, lo, hi, dim)
            if not finite:
                nbad += 1.0
                ti.atomic_min(fbad, ti.cast(i, float))
            else:
                ti.atomic_max(disp, d)
                if outside:
                    nout += 1.0
                    ti.atomic_min(fout, ti.cast(i, float))
                ti.atomic_max(err, (0.8 * (x0[i] - y) + 0.4 * dt * (k[f0, i] + f)).norm())
    return ti.Vector([err, disp, nbad, fbad, nout, fout])


@ti.kernel
def _copy(dst: ti.types.ndarray(), src: ti.types.ndarray()):
    for i in range(src.shape[0]):
        dst[i] = src[i]


@ti.kernel
def _perturb(out: ti.types.ndarray(), xb: ti.types.ndarray(), v: ti.types.ndarray(), delta: float):
    """out = xb + delta v."""
    for i in range(xb.shape[0]):
        out[i] = xb[i] + delta * v[i]


@ti.kernel
def _jacobian_vector(v: ti.types.ndarray(), k: ti.types.ndarray(), sp: ti.i32, sb: ti.i32, delta: float,
                     fixed: ti.types.ndarray()) -> float:
    """v = (k[sp] - k[sb]) / delta (J v by finite differences), fixed components zeroed; returns |v|^2."""
    total = 0.0
    for i in range(v.shape[0]):
        w = (k[sp, i] - k[sb, i]) / delta
        if fixed[i] != 0:
            w *= 0.0
        v[i] = w
        total += w.norm_sqr()
    return total


@ti.kernel
def _scale(v: ti.types.ndarray(), factor: float):
    for i in range(v.shape[0]):
        v[i] = factor * v[i]


@ti.kernel
def _norm_stats(g: ti.types.ndarray(), fixed: ti.types.ndarray()) -> ti.types.vector(4, float):
    """[sum |g_i|, sum |g_i|^2, max |g_i|, non-finite count] over moving nodes."""
    total, sq, mx, bad = 0.0, 0.0, 0.0, 0.0
    for i in range(g.shape[0]):
        if fixed[i] == 0:
            s = g[i].norm()
            if ti.abs(s) < 1e300:
                total += s
                sq += s * s
                ti.atomic_max(mx, s)
            else:
                bad += 1.0
    return ti.Vector([total, sq, mx, bad])


@ti.kernel
def _max_distance(x: ti.types.ndarray(), x0: ti.types.ndarray(), fixed: ti.types.ndarray()) -> float:
    """max over moving nodes of |x_i - x0_i|."""
    d = 0.0
    for i in range(x.shape[0]):
        if fixed[i] == 0:
            ti.atomic_max(d, (x[i] - x0[i]).norm())
    return d


# ------------------------------------------------------------------------------------------ settings


@dataclass
class AdvectSettings:
    """Plain parameters of an advection (the scene's ``advect`` section maps onto these)."""

    velocity: str = "taylor_green"
    amplitude: float = 1.0                 # U
    reverse_at: Optional[float] = 50.0     # v -> -v for t > reverse_at; None: never
    t_end: float = 100.0
    gamma: float = 0.0                     # ALE coefficient of eq. 24
    gradient: str = "class"                # dual gradient of c = gamma grad*1
    integrator: str = "rk4"                # rk4 | dopri5 | rkc
    dt: Optional[float] = None             # None: auto (CFL and stability bounds); rk4/rkc: the fixed step; dopri5: first step
    cfl: float = 0.25                      # dt auto: dt <= cfl h / max|v|
    safety: float = 0.9                    # dt auto: this fraction of the stability bound
    tol: float = 1e-6                      # adaptive: max local position error per step, in units of dx
    stokes_every: float = 0.5              # time between samples of the Stokes default
    frames_every: float = 0.0              # time between frames (0: none)
    stokes_gradients: tuple = ()           # more gradients to sample besides the ALE one (figure 19: r1)
    power_iterations: int = 30             # iterations of the first spectral-radius estimate
    stability_check: bool = True           # refuse a fixed step beyond the bound (False: run anyway, for studies)
    escape_margin: float = 1.0             # a moving node farther than this many dx outside the domain is a blow-up
    max_jump: float = 1.0                  # a step moving a node by more than this many h beyond dt (max|v| + gamma s_max) is a blow-up
    max_steps: int = 50_000_000            # steps (accepted + rejected) before giving up with RunError
    seed: int = 0                          # start vector of the power iteration


@dataclass
class Plan:
    """What ``dt: auto`` and the stability check found on the initial cloud."""

    rho: float                 # estimated spectral radius of the Jacobian of the right-hand side
    dt_cfl: float              # cfl h / max|v|
    dt_stable: float           # the integrator's stability bound beta / (RHO_MARGIN rho) (inf for rkc)
    dt: float                  # the step taken (fixed) or the first step (adaptive)
    fixed_step: bool
    evaluations: int           # right-hand-side evaluations spent on the estimate


@dataclass
class AdvectResult:
    steps: int = 0
    rejected: int = 0
    evaluations: int = 0              # right-hand-side evaluations by the integrator
    spectral_evaluations: int = 0     # evaluations spent estimating rho
    sample_evaluations: int = 0       # grad*1 evaluations for the Stokes samples
    t_end: float = 0.0
    dt_min: float = math.inf
    dt_max: float = 0.0
    rho_initial: float = 0.0
    rho_max: float = 0.0
    stages_max: int = 0               # rkc: most stages in one step
    stages_total: int = 0
    return_error: float = 0.0         # max over moving nodes of |x(t_end) - x(0)|
    series: dict = field(default_factory=dict)      # gradient -> [[t, mean, max, rms], ...]
    snapshots: dict = field(default_factory=dict)   # requested t -> (t, host positions (N, d))
    wall: float = 0.0


# ------------------------------------------------------------------------------------------ the motion


class Advection:
    """One advection of a cloud: state arrays allocated once, reused by every step.

    ``cloud.x`` holds the point being evaluated (a stage, or the step's end); ``x0`` the step's start,
    ``x_start`` the initial positions, ``k`` (S + 2, N) the stage derivatives and two scratch slots
    of the power iteration.
    """

    def __init__(self, cloud, ops, settings: AdvectSettings):
        s = settings
        if s.integrator not in itg.INTEGRATORS:
            raise ValueError(f"advect.integrator: expected one of {', '.join(itg.INTEGRATORS)}, got {s.integrator!r}")
        for g in (s.gradient, *s.stokes_gradients):
            if g not in GRADIENTS:
                raise ValueError(f"advect.gradient: expected one of {', '.join(GRADIENTS)}, got {g!r}")
        self.cloud, self.ops, self.s = cloud, ops, s
        self.field = vel.get(s.velocity, cloud.dim)
        self.use_g = s.gamma > 0
        real, dim, n = cloud.ti_real, cloud.dim, cloud.n
        vec = ti.types.vector(dim, real)
        nk = {"rk4": 4, "dopri5": 7, "rkc": 2}[s.integrator]
        self.k = ti.ndarray(vec, shape=(nk + 2, n))
        self.slot_base, self.slot_pert = nk, nk + 1
        self.x0 = ti.ndarray(vec, shape=n)
        self.x_start = ti.ndarray(vec, shape=n)
        _copy(self.x_start, cloud.x)
        self.g = ti.ndarray(vec, shape=n)       # grad*1 of the point being evaluated
        self.v = ti.ndarray(vec, shape=n)       # power-iteration vector (kept for warm restarts)
        self._xb = ti.ndarray(vec, shape=n)     # power-iteration base point
        self._v_ready = False
        if s.integrator == "rkc":
            self.y2 = ti.ndarray(vec, shape=n)  # Y_{j-2}
        else:
            tab = self.tab = itg.TABLEAUX[s.integrator]
            a = np.zeros((tab.stages + 1, tab.stages))
            a[:tab.stages] = tab.A
            self._a = ti.ndarray(real, shape=a.shape)
            self._a.from_numpy(a.astype(cloud.real))
            self._b = ti.ndarray(real, shape=tab.stages)
            self._b.from_numpy(tab.b.astype(cloud.real))
            self._e = ti.ndarray(real, shape=tab.stages)
            self._e.from_numpy((tab.b - tab.b_hat if tab.b_hat is not None else 0 * tab.b).astype(cloud.real))
        dom = cloud.arrays.domain
        params = np.concatenate([[s.amplitude], np.zeros(vel.N_PARAMS - 1), dom[0], dom[1]])
        self._p = ti.ndarray(real, shape=len(params))
        self._p.from_numpy(params.astype(cloud.real))
        dom, margin = cloud.arrays.domain, s.escape_margin * cloud.dx
        self._lo = ti.ndarray(real, shape=dim)
        self._lo.from_numpy((dom[0] - margin).astype(cloud.real))
        self._hi = ti.ndarray(real, shape=dim)
        self._hi.from_numpy((dom[1] + margin).astype(cloud.real))
        self.n_moving = int(np.count_nonzero(cloud.moving))
        self.evaluations = 0            # right-hand sides taken by the integrator
        self.spectral_evaluations = 0   # right-hand sides taken by the power iteration
        self.plan: Optional[Plan] = None
        self.rho = 0.0
        self._rkc_cache: dict[int, itg.RKCCoefficients] = {}
        self._rkc_since = 0
        self._f0_valid = False          # k[f0] holds f at the step's start point (FSAL)
        self._f0 = 0                    # rkc: slot of F_0 (swapped with the other slot instead of copied)
        self._context = "start"         # "step n, t = ..." for errors raised inside an evaluation

    # ---------------------------------------------------------------- right-hand side

    def max_speed(self) -> float:
        """sup |v| of the velocity field (before the ALE term)."""
        return float(self.field.max_speed(self.s.amplitude))

    def sign(self, t_start: float) -> float:
        """+1 before the reversal, -1 after it; every step lies on one side (steps land on reverse_at)."""
        ra = self.s.reverse_at
        return -1.0 if (ra is not None and t_start >= ra) else 1.0

    def prepare_point(self) -> None:
        """Rebuild the neighbour list and evaluate grad*1 at cloud.x into ``g`` (gamma > 0 only)."""
        if not self.use_g:
            return
        try:
            self.cloud.rebuild()
            self.ops.dual_one(self.s.gradient, out=self.g)
        except CloudError as exc:   # a node lost its neighbours or R1 went singular mid-run: a blow-up
            raise RunError(f"advect: blow-up at {self._context}: {exc}") from None

    def rhs(self, slot: int, t: float, sign: float) -> None:
        """k[slot] = f(cloud.x, t) (eq. 23-24): rebuild + grad*1 on the device when gamma > 0."""
        self.prepare_point()
        _rhs(self.cloud.x, self.cloud.fixed, self.g, self.k, slot, t, sign, self.s.gamma, self._p,
             self.field.func, self.use_g)
        self.evaluations += 1

    # ---------------------------------------------------------------- spectral radius

    def spectral_radius(self, iterations: int, t: float = 0.0, sign: float = 1.0) -> float:
        """rho of df/dx at cloud.x: power iteration on J v = (f(x + delta v) - f(x)) / delta, warm-started.

        Each product is one rebuild and one grad*1; cloud.x is restored (and its neighbour list rebuilt).
        The start vector is random (seeded) the first time, the last iterate afterwards.
        """
        c, n0 = self.cloud, self.evaluations
        if not self.use_g:
            # no ALE term: the Jacobian is grad v, bounded by the velocity's scale (pi U for Taylor-Green)
            return math.pi * self.max_speed()
        _copy(self._xb, c.x)
        sb, sp = self.slot_base, self.slot_pert
        self.rhs(sb, t, sign)
        if not self._v_ready:
            rng = np.random.default_rng(self.s.seed)
            v = rng.standard_normal((c.n, c.dim))
            v[~c.moving] = 0.0
            v /= np.linalg.norm(v)
            self.v.from_numpy(v.astype(c.real))
            self._v_ready = True
        eps = math.sqrt(float(np.finfo(c.real).eps))
        delta = eps * c.dx * math.sqrt(self.n_moving)   # |v| = 1: node displacements ~ eps^(1/2) dx
        rho = 0.0
        for _ in range(max(1, iterations)):
            _perturb(c.x, self._xb, self.v, delta)
            self.rhs(sp, t, sign)
            rho = math.sqrt(_jacobian_vector(self.v, self.k, sp, sb, delta, c.fixed))
            if not (rho > 0 and math.isfinite(rho)):
                break
            _scale(self.v, 1.0 / rho)
        if not (rho > 0 and math.isfinite(rho)):
            self._v_ready = False
            rho = math.pi * self.max_speed()
        _copy(c.x, self._xb)
        c.rebuild()
        self.spectral_evaluations += self.evaluations - n0
        self.evaluations = n0
        return float(rho)

    # ---------------------------------------------------------------- planning (dt: auto, stability check)

    def make_plan(self) -> Plan:
        """Estimate rho on the current cloud and choose dt; StabilityError for a fixed step beyond the bound."""
        s, c = self.s, self.cloud
        n0 = self.spectral_evaluations
        rho = self.spectral_radius(s.power_iterations, 0.0, self.sign(0.0))
        self.rho = rho
        vmax = self.max_speed()
        dt_cfl = s.cfl * c.h / vmax if vmax > 0 else math.inf
        rho_m = RHO_MARGIN * rho
        if s.integrator in itg.BETA:
            beta = itg.BETA[s.integrator]
            dt_stable = beta / rho_m
        else:
            beta = float(itg.rkc_coefficients(itg.RKC_MAX_STAGES).beta)
            dt_stable = beta / rho_m
        fixed_step = s.integrator == "rk4" or (s.integrator == "rkc" and s.dt is not None)
        if s.dt is None:
            # rk4: the step; dopri5: the first step (then error control); rkc: the first step (stages follow rho)
            dt = min(dt_cfl, s.safety * dt_stable) if s.integrator != "rkc" else dt_cfl
        else:
            dt = float(s.dt)
            if fixed_step and s.stability_check and dt > dt_stable:
                what = (f"{s.integrator} is stable for dt <= {beta:.4g}/rho on the negative real axis"
                        if s.integrator != "rkc" else
                        f"rkc with at most {itg.RKC_MAX_STAGES} stages is stable for dt <= {beta:.4g}/rho")
                raise StabilityError(
                    f"advect.dt: {dt:.4g} is beyond the stability bound dt <= {dt_stable:.4g} of {s.integrator}: "
                    f"{what}, and rho = {rho:.4g} (~ {rho * c.h**2 / max(s.gamma, 1e-300):.2f} gamma/h^2) was estimated "
                    f"on the initial cloud by power iteration, times {RHO_MARGIN} for its growth as the cloud is "
                    f"advected. Use dt <= {dt_stable:.4g}, dt: auto, or integrator: rkc (stabilised) / dopri5 (adaptive)")
        if not math.isfinite(dt) or dt <= 0:
            dt = s.t_end / 100
        self.plan = Plan(rho=rho, dt_cfl=dt_cfl, dt_stable=dt_stable, dt=dt, fixed_step=fixed_step,
                         evaluations=self.spectral_evaluations - n0)
        return self.plan

    # ---------------------------------------------------------------- checks

    def _check(self, stats, step: int, t: float, dt: float) -> None:
        """RunError for a non-finite position, a node outside the domain, or a jump no stable step makes."""
        c = self.cloud
        _, disp, nbad, fbad, nout, fout = (float(v) for v in stats)
        where = f"step {step}, t = {t:.6g} (dt = {dt:.4g}, dt rho ~ {dt * self.rho:.3g})"
        hint = "reduce dt, use dt: auto, or integrator: rkc"
        if nbad:
            raise RunError(f"advect: blow-up at {where}: node {int(fbad)} has a non-finite position "
                           f"({int(nbad)} such nodes); {hint}")
        if nout:
            i = int(fout)
            raise RunError(f"advect: blow-up at {where}: moving node {i} at {c.x.to_numpy()[i].tolist()} left the "
                           f"domain by more than {self.s.escape_margin:g} dx ({int(nout)} such nodes); {hint}")
        limit = dt * (self.max_speed() + self.s.gamma * self._s_max) + self.s.max_jump * c.h
        if disp > limit:
            d = np.linalg.norm(c.x.to_numpy() - self.x0.to_numpy(), axis=1)
            d[~c.moving] = 0.0
            i = int(np.argmax(d))
            raise RunError(f"advect: blow-up at {where}: node {i} jumped {disp:.4g} in one step, more than "
                           f"dt (max|v| + gamma max|grad*1|) + {self.s.max_jump:g} h = {limit:.4g}: an unstable "
                           f"mode is growing; {hint}")

    # ---------------------------------------------------------------- Stokes samples

    def stokes_sample(self, gradient: str) -> tuple[float, float, float]:
        """(mean, rms, max) of |grad*1| over the moving nodes at cloud.x, reduced on the device."""
        c = self.cloud
        try:
            c.rebuild()
            self.ops.dual_one(gradient, out=self.g)
        except CloudError as exc:
            raise RunError(f"advect: at {self._context}: {exc}") from None
        total, sq, mx, bad = (float(v) for v in _norm_stats(self.g, c.fixed))
        if bad:
            raise RunError(f"advect: at {self._context}: grad*1 ({gradient}) is not finite at {int(bad)} nodes")
        m = self.n_moving
        return total / m, math.sqrt(sq / m), mx

    # ---------------------------------------------------------------- the run

    def run(self, on_frame: Callable | None = None, advance: Callable | None = None,
            snapshots: tuple = ()) -> AdvectResult:
        """Integrate from t = 0 to t_end: ``on_frame(t, x_host)`` at frame times, ``advance(dt)`` for progress.

        Stokes samples every ``stokes_every`` and frames every ``frames_every`` (each at the first step
        end at or after its time, with its actual t), both also at t = 0 and t_end. ``snapshots``:
        times whose positions are kept on the host in ``result.snapshots`` {t_requested: (t, x)}.
        """
        s, c = self.s, self.cloud
        t_wall = time.perf_counter()
        plan = self.plan or self.make_plan()
        res = AdvectResult(rho_initial=plan.rho, rho_max=self.rho)
        grads = [s.gradient] + [g for g in s.stokes_gradients if g != s.gradient]
        res.series = {g: [] for g in grads}
        self._s_max = 0.0
        state = {"sample": 0.0, "frame": 0.0}
        eps_t = 1e-9 * max(s.t_end, 1.0)
        frames_on = s.frames_every > 0 and on_frame is not None

        pending = sorted(float(v) for v in snapshots)

        def outputs(t: float, final: bool = False) -> None:
            while pending and (t >= pending[0] - eps_t or final):
                res.snapshots[pending.pop(0)] = (float(t), c.positions())
            if t >= state["sample"] - eps_t or final:
                for g in grads:
                    mean, rms, mx = self.stokes_sample(g)
                    res.series[g].append([float(t), mean, mx, rms])
                    if g == s.gradient:
                        self._s_max = max(self._s_max, mx)
                res.sample_evaluations += len(grads)
                while state["sample"] <= t + eps_t:
                    state["sample"] += s.stokes_every
            if frames_on and (t >= state["frame"] - eps_t or final):
                on_frame(t, c.positions())
                while state["frame"] <= t + eps_t:
                    state["frame"] += s.frames_every

        self._context = "t = 0"
        outputs(0.0)
        bounds = [0.0]
        if s.reverse_at is not None and 0.0 < s.reverse_at < s.t_end:
            bounds.append(float(s.reverse_at))
        bounds.append(float(s.t_end))
        step_fn = self._rkc_step if s.integrator == "rkc" else self._rk_step
        steps, dt, t = 0, plan.dt, 0.0
        for seg in range(len(bounds) - 1):
            t0, t1 = bounds[seg], bounds[seg + 1]
            last_seg = seg == len(bounds) - 2
            sign = self.sign(t0)
            self._f0_valid = False   # the velocity changed sign: f at the segment's start is new
            if plan.fixed_step:
                nsteps = max(1, math.ceil((t1 - t0) / dt - 1e-9))
                h_step = (t1 - t0) / nsteps
                for k in range(nsteps):
                    t = t0 + k * h_step
                    t_next = t1 if k == nsteps - 1 else t0 + (k + 1) * h_step
                    steps += 1
                    self._context = f"step {steps}, t = {t:.6g}"
                    _, _, stats = step_fn(t, t_next - t, sign, res, adaptive=False)
                    self._accepted(stats, steps, t_next, t_next - t, res)
                    if advance:
                        advance(t_next - t)
                    outputs(t_next, final=last_seg and k == nsteps - 1)
                    t = t_next
                dt = h_step
                continue
            t = t0
            while t < t1:
                if steps + res.rejected >= s.max_steps:
                    raise RunError(f"advect: {s.max_steps} steps reached at t = {t:.6g} (dt = {dt:.3g})")
                last = t + dt >= t1 - 1e-12 * max(1.0, abs(t1))
                h_try = t1 - t if last else dt
                self._context = f"step {steps + 1}, t = {t:.6g}"
                ok, dt_new, stats = step_fn(t, h_try, sign, res, adaptive=True)
                if not ok:
                    res.rejected += 1
                    dt = dt_new
                    if dt < 1e-12 * max(1.0, s.t_end):
                        raise RunError(f"advect: the step size collapsed to {dt:.3g} at t = {t:.6g} "
                                       f"(rho ~ {self.rho:.4g})")
                    continue
                steps += 1
                t_next = t1 if last else t + h_try
                self._accepted(stats, steps, t_next, h_try, res)
                if advance:
                    advance(t_next - t)
                t = t_next
                dt = dt_new if not last else max(dt, dt_new)
                outputs(t, final=last_seg and t >= t1)
        res.steps = steps
        res.t_end = float(t)
        res.evaluations = self.evaluations
        res.spectral_evaluations = self.spectral_evaluations
        res.rho_max = max(res.rho_max, self.rho)
        res.return_error = float(_max_distance(c.x, self.x_start, c.fixed))
        if not math.isfinite(res.return_error):
            raise RunError("advect: the final positions are not finite")
        c.rebuild()
        res.wall = time.perf_counter() - t_wall
        return res

    def _accepted(self, stats, step: int, t: float, dt: float, res: AdvectResult) -> None:
        """Bookkeeping and blow-up checks of an accepted step; the rho monitor of the fixed-stage methods."""
        res.dt_min, res.dt_max = min(res.dt_min, dt), max(res.dt_max, dt)
        self._check(stats, step, t, dt)
        if self.use_g and self.s.integrator != "rkc" and step % (4 * SPECTRAL_EVERY) == 0:
            rho = self.spectral_radius(3, t, self.sign(t - 0.5 * dt))
            self.rho = max(self.rho, rho)
            res.rho_max = max(res.rho_max, self.rho)
            beta = itg.BETA[self.s.integrator]
            if self.plan.fixed_step and dt * rho > beta:
                # the power iteration converges from below: dt rho > beta proves an amplified mode
                node = int(np.argmax(np.linalg.norm(self.v.to_numpy(), axis=1)))   # where the fastest mode lives
                raise RunError(f"advect: unstable step at step {step}, t = {t:.6g} (fastest mode largest at node "
                               f"{node}): rho grew to {rho:.4g} "
                               f"({rho * self.cloud.h**2 / self.s.gamma:.2f} gamma/h^2) and dt rho = {dt * rho:.3g} "
                               f"exceeds {self.s.integrator}'s stability boundary {beta:.4g} (bound dt <= "
                               f"{beta / rho:.4g}); use a smaller dt, dt: auto, or integrator: rkc")

    # ---------------------------------------------------------------- explicit Runge-Kutta (rk4, dopri5)

    def _rk_step(self, t: float, dt: float, sign: float, res: AdvectResult, adaptive: bool):
        """One explicit Runge-Kutta step from cloud.x: (accepted, next dt, checks)."""
        tab, c, s = self.tab, self.cloud, self.s
        args = (s.gamma, dt, self._p, self.field.func, self.use_g)
        last = tab.stages - 1
        for st in range(last):
            evaluate = not (st == 0 and tab.fsal and self._f0_valid)
            if evaluate:
                self.prepare_point()
                self.evaluations += 1
            _rk_stage(c.x, self.x0, c.fixed, self.g, self.k, self._a, st, t + tab.c[st] * dt, sign, *args,
                      evaluate, st == 0)
        self.prepare_point()
        self.evaluations += 1
        stats = _rk_finish(c.x, self.x0, c.fixed, self.g, self.k, self._b, self._e, last, t + tab.c[last] * dt,
                           sign, s.gamma, dt, self._p, self._lo, self._hi, self.field.func, self.use_g, adaptive,
                           c.dim)
        if not adaptive:
            return True, dt, stats
        self._f0_valid = True            # slot 0 holds f(x0) whatever happens below (no stage writes it)
        ratio = float(stats[0]) / (s.tol * c.dx) if stats[2] == 0 else math.inf
        fac = 0.9 * ratio ** (-1.0 / 5.0) if 0 < ratio < math.inf else (5.0 if ratio == 0 else 0.2)
        if ratio > 1.0:
            _copy(c.x, self.x0)
            return False, dt * min(1.0, max(0.2, fac)), stats
        _copy_slot(self.k, 0, last)      # FSAL: the last stage is f(x_{n+1})
        return True, dt * min(5.0, max(0.2, fac)), stats

    # ---------------------------------------------------------------- Runge-Kutta-Chebyshev

    def _rkc_coeffs(self, s: int) -> itg.RKCCoefficients:
        if s not in self._rkc_cache:
            self._rkc_cache[s] = itg.rkc_coefficients(s)
        return self._rkc_cache[s]

    def _rkc_step(self, t: float, dt: float, sign: float, res: AdvectResult, adaptive: bool):
        """One RKC step (Sommeijer, Shampine, Verwer 1997) with as many stages as dt * rho needs."""
        c, s = self.cloud, self.s
        if self.use_g and self._rkc_since >= SPECTRAL_EVERY:
            self.rho = self.spectral_radius(3, t, sign)   # warm-started: a few iterations follow the drift
            res.rho_max = max(res.rho_max, self.rho)
            self._rkc_since = 0
        self._rkc_since += 1
        rho_m = RHO_MARGIN * self.rho
        try:
            ns = itg.rkc_stages(dt * rho_m)
        except ValueError:
            if adaptive:
                return False, 0.9 * itg.rkc_max_step(rho_m), None
            raise RunError(f"advect: {self._context}: rho grew to {self.rho:.4g}; dt = {dt:.4g} needs more than "
                           f"{itg.RKC_MAX_STAGES} RKC stages (bound {itg.rkc_max_step(rho_m):.4g})") from None
        co = self._rkc_coeffs(ns)
        f0, fj = self._f0, 1 - self._f0
        args = (s.gamma,)
        # Y_1 = Y_0 + mu_t_1 dt F_0 (F_0 evaluated here unless the last step left it)
        evaluate = not self._f0_valid
        if evaluate:
            self.prepare_point()
            self.evaluations += 1
        _rkc_stage(c.x, self.x0, self.y2, c.fixed, self.g, self.k, f0, f0, t, sign, *args, 1.0, 0.0, 0.0,
                   co.mu_t[1] * dt, 0.0, self._p, self.field.func, self.use_g, evaluate, True)
        self._f0_valid = True
        for j in range(2, ns + 1):
            self.prepare_point()
            self.evaluations += 1
            mu, nu = co.mu[j], co.nu[j]
            _rkc_stage(c.x, self.x0, self.y2, c.fixed, self.g, self.k, f0, fj, t + co.c[j - 1] * dt, sign, *args,
                       1.0 - mu - nu, mu, nu, co.gamma_t[j] * dt, co.mu_t[j] * dt, self._p, self.field.func,
                       self.use_g, True, False)
        self.prepare_point()
        self.evaluations += 1
        stats = _rkc_finish(c.x, self.x0, c.fixed, self.g, self.k, f0, fj, t + dt, sign, s.gamma, dt, self._p,
                            self._lo, self._hi, self.field.func, self.use_g, c.dim)
        res.stages_max = max(res.stages_max, ns)
        res.stages_total += ns
        if not adaptive:
            self._f0 = fj                 # F(y_{n+1}) is the next step's F_0
            return True, dt, stats
        ratio = float(stats[0]) / (s.tol * c.dx) if stats[2] == 0 else math.inf
        fac = 0.8 * ratio ** (-1.0 / 3.0) if 0 < ratio < math.inf else (10.0 if ratio == 0 else 0.1)
        if ratio > 1.0:
            _copy(c.x, self.x0)           # k[f0] still holds F(y_n)
            return False, dt * min(1.0, max(0.1, fac)), stats
        self._f0 = fj
        return True, dt * min(10.0, max(0.1, fac)), stats


@ti.kernel
def _copy_slot(k: ti.types.ndarray(), dst: ti.i32, src: ti.i32):
    for i in range(k.shape[1]):
        k[dst, i] = k[src, i]
