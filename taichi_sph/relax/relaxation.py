"""Compatibility relaxation (paper section 2.6): move the moving nodes until |grad*_i 1| is small.

Two methods, both on the device (a few scalars read by the host per iteration):

``descent``
    The paper's gradient descent x_i <- x_i - alpha h^2 grad*_i 1 over the moving nodes. For
    ``class`` and ``r0`` it is a descent on the functional V of eq. 19 (dV/dx_k = V_k grad^R0*_k 1,
    eq. 20): a trial step is accepted only if V decreases by at least 0.1 of its first-order
    prediction (Armijo; the change of V is summed pair by pair, free of the cancellation of
    V_new - V_old), otherwise alpha is halved and the step retried; after each accepted step alpha
    grows back by 5% up to its initial value. ``r1`` has no such functional: grad^R1* 1 is a
    pseudo-gradient, and a step whose RMS Stokes default exceeds 1.5 times the previous one is
    rejected the same way (20 rises in a row also halve alpha). A step that would move some node
    more than ``max_move`` dx is scaled down as a whole, so that its direction is kept.
``fire``
    FIRE 2.0 (Bitzek et al. 2006; Guenole et al. 2020): damped inertial dynamics x'' = -grad*1 with
    semi-implicit Euler, velocity mixing towards the force, an adaptive time step and a restart
    (half step back, velocity zeroed) whenever the power P = F.v turns negative. It only uses the
    force, so it serves all three gradients; each node's move per step is cut to ``max_move`` dx.

``step: auto`` estimates the stiffness lambda of the Jacobian of grad*1 with respect to the
positions, its spectral radius, by 20 power iterations on finite-difference products (their
evaluations are counted), and takes alpha = 1.5 / (lambda h^2) for descent (the iteration is
linearly stable below 2/lambda_max, lambda_max the largest positive eigenvalue <= lambda),
dt_max = 1.4 / sqrt(lambda) for FIRE. A number is alpha (descent) or dt_max / h (FIRE).

Nodes are kept in the domain by projection: after each step a moving node's coordinates are
clamped onto the box [lo, hi] (for FIRE its velocity component into the wall is zeroed); the fixed
nodes are never written. The neighbour list used here has a skin: radius R + skin, rebuilt only
when some node has moved more than skin/2 since the last build (kernel sums over the extra pairs
add exact zeros, so the results equal those of an exact list up to summation order).
"""

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Callable, Optional, Union

import numpy as np
import taichi as ti

from taichi_sph.core.cloud import Cloud
from taichi_sph.errors import CloudError, RunError
from taichi_sph.relax.skin import SkinList
from taichi_sph.core.kernels import w
from taichi_sph.operators.gradients import B_TOLERANCE, CLASS, GRADIENTS, R0, R1, Operators, _b_matrices, _dual_gradient, _functional, \
    gradient_id

METHODS = ("descent", "fire")
NORMS = ("mean", "rms", "max")

# FIRE 2.0 parameters (Guenole et al. 2020, table 1), dt scaled by 1/sqrt(lambda_max)
FIRE_N_DELAY = 20       # steps with P > 0 before dt may grow and the mixing decay
FIRE_F_INC = 1.1
FIRE_F_DEC = 0.5
FIRE_ALPHA_START = 0.25
FIRE_F_ALPHA = 0.99
FIRE_DT_START = 0.3     # dt_0 / dt_max
FIRE_DT_MIN = 0.02      # dt_min / dt_max
FIRE_DT_MAX = 1.4       # dt_max sqrt(lambda_max): fewest iterations on Halton clouds (0.7, 1.0, 1.9 were slower)
ARMIJO = 0.1            # descent on V: accept a step if dV <= ARMIJO * (first-order change of V)
ROUNDOFF = {True: 1e-10, False: 1e-4}   # max |grad*1| h below which descent accepts any step (f64, f32)
SKIN = 0.3              # default neighbour-list skin, in dx (CPU time at N = 1e4: 0.3 <= 0.6 < 1.0 << 0, docs/relax.md)


# ---------------------------------------------------------------------------------------------
# Kernels


# Kernels that give several scalars write them into a small ndarray of the runtime's real type (a vector
# return type would be fixed at import, before ti.init chooses the precision).


@ti.kernel
def _reduce(g: ti.types.ndarray(), x: ti.types.ndarray(), v: ti.types.ndarray(), fixed: ti.types.ndarray(),
            bad: ti.types.ndarray(), out: ti.types.ndarray(), dim: ti.template()):
    """out = [sum |g|, sum |g|^2, max |g|, sum g.v, sum |v|^2, first node with a non-finite g or x, #B singular,
    first] over the moving nodes."""
    s1, s2, smax, gv, vv, first = 0.0, 0.0, 0.0, 0.0, 0.0, 1e30
    for i in range(g.shape[0]):
        if fixed[i] == 0:
            gi = g[i]
            q = gi.norm_sqr()
            if not (q < 1e300 and x[i].norm_sqr() < 1e300):   # NaN or inf (a comparison that fast-math keeps)
                ti.atomic_min(first, float(i))
            else:
                s = ti.sqrt(q)
                s1 += s
                s2 += q
                ti.atomic_max(smax, s)
                gv += gi.dot(v[i])
                vv += v[i].norm_sqr()
    out[0], out[1], out[2], out[3] = s1, s2, smax, gv
    out[4], out[5], out[6], out[7] = vv, first, float(bad[0]), float(bad[1])


@ti.kernel
def _reset_flags(bad: ti.types.ndarray(), n: int):
    bad[0] = 0
    bad[1] = n


@ti.kernel
def _copy_moving(src: ti.types.ndarray(), dst: ti.types.ndarray(), fixed: ti.types.ndarray()):
    for i in range(src.shape[0]):
        if fixed[i] == 0:
            dst[i] = src[i]


@ti.kernel
def _copy_all(src: ti.types.ndarray(), dst: ti.types.ndarray()):
    for i in range(src.shape[0]):
        dst[i] = src[i]


@ti.func
def _clamp(p, box: ti.template(), dim: ti.template()):
    for a in ti.static(range(dim)):
        p[a] = ti.min(ti.max(p[a], box[0, a]), box[1, a])
    return p


@ti.kernel
def _descent_step(x: ti.types.ndarray(), x_old: ti.types.ndarray(), g: ti.types.ndarray(),
                  fixed: ti.types.ndarray(), volume: ti.types.ndarray(), box: ti.types.ndarray(),
                  x_build: ti.types.ndarray(), tau: float, out: ti.types.ndarray(), dim: ti.template()):
    """x_old = x; x = clamp(x - tau grad*1) on moving nodes; out = [max |x - x_build|^2, sum V_k g_k.(x_k - x_old_k)].

    The second entry times dV/dx_k / (V_k g_k) (2 for class, 1 for r0, eq. 20) is the first-order change of V.
    """
    d2 = 0.0
    lin = 0.0
    for i in range(x.shape[0]):
        if fixed[i] == 0:
            x_old[i] = x[i]
            p = _clamp(x[i] - tau * g[i], box, dim)
            lin += volume[i] * g[i].dot(p - x_old[i])
            x[i] = p
            ti.atomic_max(d2, (p - x_build[i]).norm_sqr())
    out[0], out[1] = d2, lin


@ti.kernel
def _fire_step(x: ti.types.ndarray(), v: ti.types.ndarray(), g: ti.types.ndarray(), fixed: ti.types.ndarray(),
               box: ti.types.ndarray(), x_build: ti.types.ndarray(), dt: float, mix: float, ratio: float,
               back: float, max_move: float, dim: ti.template()) -> float:
    """One FIRE step on moving nodes (back > 0: restart, x -= back v and v = 0 first); returns max |x - x_build|^2.

    v += dt F; v = (1 - mix) v + mix ratio F (ratio = |v|/|F|, global); a node's move dt v is cut to max_move;
    x += dt v, clamped onto the box (the velocity component into the wall is zeroed).
    """
    d2 = 0.0
    for i in range(x.shape[0]):
        if fixed[i] == 0:
            vi = v[i]
            p = x[i]
            if back > 0:
                p -= back * vi
                vi = ti.Vector.zero(float, dim)
            f = -g[i]
            vi += dt * f
            vi = (1.0 - mix) * vi + (mix * ratio) * f
            s = dt * vi.norm()
            if s > max_move:
                vi *= max_move / s
            p += dt * vi
            for a in ti.static(range(dim)):
                if p[a] < box[0, a]:
                    p[a] = box[0, a]
                    vi[a] = ti.max(vi[a], 0.0)
                elif p[a] > box[1, a]:
                    p[a] = box[1, a]
                    vi[a] = ti.min(vi[a], 0.0)
            x[i] = p
            v[i] = vi
            ti.atomic_max(d2, (p - x_build[i]).norm_sqr())
    return d2


@ti.kernel
def _functional_change(x_old: ti.types.ndarray(), x: ti.types.ndarray(), volume: ti.types.ndarray(),
                       nbr: ti.types.ndarray(), nbr_count: ti.types.ndarray(), h: float, sig: float,
                       kid: ti.template(), dim: ti.template()) -> float:
    """V(x) - V(x_old) of eq. 19, summed pair by pair (no cancellation of two totals)."""
    total = 0.0
    for i in range(x.shape[0]):
        s = 0.0
        for k in range(nbr_count[i]):
            j = nbr[i, k]
            s += volume[j] * (w(kid, dim, x[j] - x[i], h, sig) - w(kid, dim, x_old[j] - x_old[i], h, sig))
        total += volume[i] * s
    return total


@ti.kernel
def _perturb(x: ti.types.ndarray(), x0: ti.types.ndarray(), d: ti.types.ndarray(), fixed: ti.types.ndarray(),
             eps: float):
    """x = x0 + eps d on moving nodes."""
    for i in range(x.shape[0]):
        if fixed[i] == 0:
            x[i] = x0[i] + eps * d[i]


@ti.kernel
def _difference(g1: ti.types.ndarray(), g0: ti.types.ndarray(), d: ti.types.ndarray(), fixed: ti.types.ndarray(),
                scale: float) -> float:
    """d = scale (g1 - g0) on moving nodes (zero elsewhere); returns |d|^2."""
    total = 0.0
    for i in range(d.shape[0]):
        if fixed[i] == 0:
            d[i] = scale * (g1[i] - g0[i])
            total += d[i].norm_sqr()
        else:
            d[i] = 0.0 * g0[i]
    return total


@ti.kernel
def _scale(d: ti.types.ndarray(), s: float):
    for i in range(d.shape[0]):
        d[i] = s * d[i]


# ---------------------------------------------------------------------------------------------
# Results


@dataclass
class RelaxResult:
    """Outcome of :func:`relax_cloud` (the keys of DESIGN.md §6 ``relax``, plus diagnostics)."""

    iterations: int                 # accepted steps
    gradient_evaluations: int       # evaluations of grad*1 (power iterations of step: auto included)
    converged: bool                 # the chosen norm reached the threshold
    message: str
    initial: dict                   # {mean, rms, max} of |grad*_i 1| over moving nodes, before
    final: dict                     # the same, after
    history: list = field(default_factory=list)   # [[iteration, mean, rms, max, V or None, step], ...]
    gradient: str = "class"
    method: str = "fire"
    norm: str = "max"
    threshold: float = 0.0
    step: float = 0.0               # alpha (descent) or dt_max / h (fire) actually used at the start
    stiffness: Optional[float] = None   # lambda_max h^2 estimated for step: auto
    rejected: int = 0               # rejected trial steps (descent) or FIRE restarts
    functional_evaluations: int = 0  # V or V-change evaluations (descent on class/r0, history)
    rebuilds: int = 0               # neighbour-list builds
    wall_time: float = 0.0          # seconds inside relax_cloud
    rebuild_time: float = 0.0       # seconds of it spent building neighbour lists

    def to_dict(self) -> dict:
        return asdict(self)


# ---------------------------------------------------------------------------------------------
# The relaxation


class _State:
    """Device buffers and evaluation of grad*1 for one relaxation."""

    def __init__(self, cloud: Cloud, gradient: str, skin: float):
        self.cloud = cloud
        self.gid = gradient_id(gradient)
        vec = ti.types.vector(cloud.dim, cloud.ti_real)
        n = cloud.n
        self.g = ti.ndarray(vec, shape=n)
        self.g_alt = ti.ndarray(vec, shape=n)
        self.v = ti.ndarray(vec, shape=n)
        self.v.fill(0)
        self.x_old = ti.ndarray(vec, shape=n)
        _copy_all(cloud.x, self.x_old)   # fixed entries are read by the V change and never written again
        self.box = ti.ndarray(cloud.ti_real, shape=(2, cloud.dim))
        self.box.from_numpy(cloud.arrays.domain.astype(cloud.real))
        self._one = ti.ndarray(cloud.ti_real, shape=1)
        self.b = ti.ndarray(ti.types.matrix(cloud.dim, cloud.dim, cloud.ti_real), shape=n if self.gid == R1 else 1)
        self.scalars = ti.ndarray(cloud.ti_real, shape=8)
        self.bad = ti.ndarray(ti.i32, shape=2)
        _reset_flags(self.bad, n)
        self.nl = SkinList(cloud, skin)
        self.nl.build()
        self.evaluations = 0
        self.functionals = 0
        self.n_moving = int(cloud.arrays.n_interior)

    def ensure_list(self, d2: float) -> None:
        """Rebuild the neighbour list if some node moved more than skin/2 since its build."""
        if d2 > (0.5 * self.nl.skin) ** 2:
            self.nl.build()

    def evaluate(self, out=None) -> np.ndarray:
        """grad*_i 1 into ``out`` (default self.g) and the reductions (host vector of 8, see _reduce)."""
        c, nl = self.cloud, self.nl
        out = self.g if out is None else out
        if self.gid == R1:
            _reset_flags(self.bad, c.n)
            _b_matrices(c.x, c.volume, nl.nbr, nl.nbr_count, self.b, self.bad, c.h, c.sigma, B_TOLERANCE, c.kid,
                        c.dim)
        _dual_gradient(self._one, c.x, c.volume, nl.nbr, nl.nbr_count, self.b, out, c.h, c.sigma, self.gid, c.kid,
                       c.dim, True)
        self.evaluations += 1
        _reduce(out, c.x, self.v, c.fixed, self.bad, self.scalars, c.dim)
        return self.scalars.to_numpy().astype(np.float64)

    def stats(self, red: np.ndarray) -> dict:
        m = self.n_moving
        return {"mean": float(red[0] / m), "rms": float(math.sqrt(red[1] / m)), "max": float(red[2])}

    def check(self, red: np.ndarray, iteration: int) -> None:
        """Raise RunError naming the iteration and node on a non-finite value or a singular R1 matrix."""
        if red[5] < 1e29:
            node = int(red[5])
            x = self.cloud.x.to_numpy()[node].tolist()
            raise RunError(f"relax: non-finite value at iteration {iteration}, node {node} (x = {x}, "
                           f"grad*1 = {self.g.to_numpy()[node].tolist()})")
        if self.gid == R1 and red[6] > 0:
            node = int(red[7])
            raise RunError(f"relax: the R1 matrix B^-1 (eq. 9) became singular at iteration {iteration}, node {node} "
                           f"({int(red[6])} such nodes)")

    def functional(self) -> float:
        c, nl = self.cloud, self.nl
        self.functionals += 1
        return float(_functional(c.x, c.volume, nl.nbr, nl.nbr_count, c.h, c.sigma, c.kid, c.dim))

    def functional_change(self) -> float:
        c, nl = self.cloud, self.nl
        self.functionals += 1
        return float(_functional_change(self.x_old, c.x, c.volume, nl.nbr, nl.nbr_count, c.h, c.sigma, c.kid, c.dim))

    def stiffness(self, iterations: int = 20, seed: int = 0) -> float:
        """lambda_max of d(grad*1)/dx (power iteration on finite differences about x, self.g = grad*1(x) given).

        Leaves x and self.g as they were (x restored bit for bit)."""
        c = self.cloud
        x0 = self.x_old
        _copy_all(c.x, x0)
        rng = np.random.default_rng(seed)
        d = rng.standard_normal((c.n, c.dim)) * (~c.arrays.fixed)[:, None]
        d /= np.linalg.norm(d)
        self.v.from_numpy(d.astype(c.real))
        eps = (1e-7 if c.real == np.float64 else 3e-3) * c.h * math.sqrt(self.n_moving)   # |eps d_i| ~ 1e-7 h
        lam = 0.0
        for _ in range(iterations):
            _perturb(c.x, x0, self.v, c.fixed, eps)
            self.evaluate(self.g_alt)
            norm2 = _difference(self.g_alt, self.g, self.v, c.fixed, 1.0 / eps)
            est = math.sqrt(max(norm2, 0.0))
            if not math.isfinite(est) or est == 0.0:
                break
            lam = max(lam, est)
            _scale(self.v, 1.0 / est)
        _copy_moving(x0, c.x, c.fixed)
        self.v.fill(0)
        return lam


def _check_args(gradient, threshold, norm, max_iterations, method, step):
    if gradient not in GRADIENTS:
        raise ValueError(f"relax.gradient: expected one of {', '.join(GRADIENTS)}, got {gradient!r}")
    if threshold is None or not (threshold >= 0 and math.isfinite(threshold)):
        raise ValueError(f"relax.threshold: expected a finite number >= 0, got {threshold!r} "
                         "(threshold null skips the stage: do not call relax_cloud)")
    if norm not in NORMS:
        raise ValueError(f"relax.norm: expected one of {', '.join(NORMS)}, got {norm!r}")
    if not isinstance(max_iterations, int) or max_iterations < 0:
        raise ValueError(f"relax.max_iterations: expected an integer >= 0, got {max_iterations!r}")
    if method not in METHODS:
        raise ValueError(f"relax.method: expected one of {', '.join(METHODS)}, got {method!r}")
    if step != "auto" and not (isinstance(step, (int, float)) and step > 0 and math.isfinite(step)):
        raise ValueError(f"relax.step: expected 'auto' or a positive number, got {step!r}")


def relax_cloud(cloud: Cloud, ops: Operators, gradient: str, threshold: float, norm: str = "max",
                max_iterations: int = 20000, method: str = "fire", step: Union[str, float] = "auto",
                history_every: int = 1, progress: Optional[Callable[..., None]] = None,
                max_move: float = 0.1, skin: Optional[float] = None, patience: int = 2000,
                stiffness_iterations: int = 20, track_functional: bool = True,
                time_limit: Optional[float] = None) -> RelaxResult:
    """Move the moving nodes of ``cloud`` until norm(|grad*_i 1|) <= threshold (section 2.6); returns a RelaxResult.

    Updates ``cloud.x`` in place (fixed nodes untouched) and rebuilds the cloud's neighbour list at the end.
    ``max_move``: largest move of a node in one step, in units of dx. ``skin``: neighbour-list skin in units
    of dx (default max(0.3, 2 max_move); 0 rebuilds every iteration). ``patience``: it stops (converged False) after
    max(patience, iterations/4) iterations without a 1% improvement of the mean, RMS or max. ``progress``: called as
    progress(n) with the number of iterations done since its last call. ``track_functional``: record V (eq. 19,
    an extra evaluation per history row) for class/r0; False leaves None in the history (benchmarks).
    ``time_limit``: seconds after which the run stops with converged False (checked once per iteration).
    """
    _check_args(gradient, threshold, norm, max_iterations, method, step)
    if history_every < 1:
        raise ValueError(f"history_every: expected an integer >= 1, got {history_every}")
    t_start = time.perf_counter()
    dx = cloud.dx
    skin_dx = max(SKIN, 2.0 * max_move) if skin is None else float(skin)
    if method == "descent" and gradient != "r1":
        skin_dx = max(skin_dx, 2.0 * max_move)   # V(x_old) and V(x) must both see every pair within R
    st = _State(cloud, gradient, skin_dx * dx)
    gid = st.gid
    has_v = gid in (CLASS, R0)
    cap = max_move * dx
    h2 = cloud.h ** 2

    red = st.evaluate()
    st.check(red, 0)
    initial = st.stats(red)
    lam = None
    if step == "auto":
        lam = st.stiffness(stiffness_iterations)
        if not (lam > 0 and math.isfinite(lam)):
            lam = 3.0 / h2 * (2.0 if gid != CLASS else 1.0)   # lattice value for class (DESIGN.md §2)

    history: list = []
    result = RelaxResult(iterations=0, gradient_evaluations=0, converged=False, message="", initial=initial,
                         final=initial, history=history, gradient=gradient, method=method, norm=norm,
                         threshold=float(threshold), stiffness=None if lam is None else lam * h2)

    def record(it, stats, step_value, force=False):
        if force or it % history_every == 0:
            if history and history[-1][0] == it:
                return
            fval = st.functional() if has_v and track_functional else None
            history.append([it, stats["mean"], stats["rms"], stats["max"], fval, step_value])

    best = {key: initial[key] for key in NORMS}
    best["at"] = 0

    def stagnated(it, stats) -> bool:
        """No 1% improvement of the best mean, RMS or max for max(patience, it/4) iterations.

        All three norms count (the max alone jumps about with the rearrangements), and the window grows with
        the run: late in a long descent 1% takes longer than early on, but it still comes.
        """
        for key in NORMS:
            if stats[key] < 0.99 * best[key]:
                best[key] = stats[key]
                best["at"] = it
        return it - best["at"] >= max(patience, it // 4)

    def stop_reason(it, stats) -> str:
        """Why the run stops before converging (stagnation, time limit), or ''."""
        where = f"{norm} = {stats[norm]:.4g} > threshold {threshold:.4g}"
        if stagnated(it, stats):
            return (f"stagnated: no 1% improvement of the mean, RMS or max Stokes default in "
                    f"{it - best['at']} iterations; {where}")
        if time_limit is not None and time.perf_counter() - t_start > time_limit:
            return f"time limit ({time_limit:g} s) reached after {it} iterations: {where}"
        return ""

    stats = initial
    it = 0
    done_reported = 0
    message = ""
    converged = stats[norm] <= threshold
    if method == "descent":
        alpha0 = float(step) if step != "auto" else 1.5 / (lam * h2)
        result.step = alpha0
        alpha = alpha0
        record(0, stats, alpha, force=True)
        rejects_in_row = 0
        rises = 0
        while not converged and it < max_iterations:
            gmax = stats["max"]
            tau = alpha * h2
            if tau * gmax > cap:
                tau = cap / gmax
            _descent_step(cloud.x, st.x_old, st.g, cloud.fixed, cloud.volume, st.box, st.nl.x_build, tau, st.scalars,
                          cloud.dim)
            d2, lin = st.scalars.to_numpy()[:2].astype(np.float64)
            st.ensure_list(float(d2))
            accept = True
            if has_v:
                dv = st.functional_change()
                if not math.isfinite(dv):
                    raise RunError(f"relax: the functional V is not finite at iteration {it + 1}")
                # Armijo: V must fall by at least ARMIJO of its first-order prediction (dV/dx_k = c V_k g_k, eq. 20);
                # at round-off level (|grad*1| ~ 1e-10/h) there is nothing left to decrease: any step is accepted
                predicted = (2.0 if gid == CLASS else 1.0) * float(lin)
                accept = dv <= ARMIJO * predicted or gmax * cloud.h < ROUNDOFF[cloud.real == np.float64]
                if accept:
                    red_new = st.evaluate(st.g_alt)
            else:
                red_new = st.evaluate(st.g_alt)
                st.check(red_new, it + 1)
                accept = st.stats(red_new)["rms"] <= 1.5 * stats["rms"]
            if not accept:
                _copy_moving(st.x_old, cloud.x, cloud.fixed)
                alpha *= 0.5
                result.rejected += 1
                rejects_in_row += 1
                if alpha < 1e-12 * alpha0 or rejects_in_row > 60:
                    message = (f"stagnated at iteration {it}: no step decreases "
                               f"{'V' if has_v else 'the RMS Stokes default'} any more (step {alpha:.3g}); "
                               f"{norm} = {stats[norm]:.4g} > threshold {threshold:.4g}")
                    break
                continue
            rejects_in_row = 0
            st.check(red_new, it + 1)
            st.g, st.g_alt = st.g_alt, st.g
            it += 1
            new_stats = st.stats(red_new)
            if not has_v:
                # a slow rise of the pseudo-gradient's norm means alpha is past the stable step: halve it
                rises = rises + 1 if new_stats["rms"] > stats["rms"] else 0
                if rises >= 20:
                    alpha *= 0.5
                    rises = 0
            stats = new_stats
            alpha = min(alpha0, alpha * 1.05)
            converged = stats[norm] <= threshold
            record(it, stats, tau / h2, force=converged)
            if progress is not None and it % history_every == 0:
                progress(it - done_reported)
                done_reported = it
            message = "" if converged else stop_reason(it, stats)
            if message:
                break
    else:
        dt_max = (float(step) * cloud.h) if step != "auto" else FIRE_DT_MAX / math.sqrt(lam)
        result.step = dt_max / cloud.h
        dt = FIRE_DT_START * dt_max
        dt_min = FIRE_DT_MIN * dt_max
        mix = FIRE_ALPHA_START
        n_pos = 0
        back = 0.0
        record(0, stats, dt / cloud.h, force=True)
        # red holds sum g.v and sum |v|^2 at the current state (v = 0 at the start)
        while not converged and it < max_iterations:
            power = -red[3]
            vv, ff = red[4], red[1]
            if it > 0 and power > 0:
                n_pos += 1
                if n_pos > FIRE_N_DELAY:
                    dt = min(dt * FIRE_F_INC, dt_max)
                    mix *= FIRE_F_ALPHA
                back = 0.0
            elif it > 0:
                n_pos = 0
                if it >= FIRE_N_DELAY:   # FIRE 2.0's initial delay: no dt decrease in the first steps
                    dt = max(dt * FIRE_F_DEC, dt_min)
                mix = FIRE_ALPHA_START
                back = 0.5 * dt_prev
                result.rejected += 1
                vv, power = 0.0, 0.0
            # |v + dt F|^2 from the reductions: the global ratio |v|/|F| of the mixing step
            vnew2 = vv + 2.0 * dt * power + dt * dt * ff
            ratio = math.sqrt(max(vnew2, 0.0) / ff) if ff > 0 else 0.0
            d2 = _fire_step(cloud.x, st.v, st.g, cloud.fixed, st.box, st.nl.x_build, dt, mix, ratio, back, cap,
                            cloud.dim)
            dt_prev = dt
            st.ensure_list(d2)
            red = st.evaluate()
            it += 1
            st.check(red, it)
            stats = st.stats(red)
            converged = stats[norm] <= threshold
            record(it, stats, dt / cloud.h, force=converged)
            if progress is not None and it % history_every == 0:
                progress(it - done_reported)
                done_reported = it
            message = "" if converged else stop_reason(it, stats)
            if message:
                break
    record(it, stats, history[-1][5] if history else 0.0, force=True)
    if progress is not None and it > done_reported:
        progress(it - done_reported)
    if converged:
        message = f"converged: {norm} = {stats[norm]:.4g} <= {threshold:.4g} after {it} iterations"
    elif not message:
        message = f"max_iterations ({max_iterations}) reached: {norm} = {stats[norm]:.4g} > threshold {threshold:.4g}"
    try:
        cloud.rebuild()
    except CloudError as exc:   # a relaxed cloud that the later stages cannot use is a failure of the run
        raise RunError(f"relax: after {it} iterations: {exc}") from None
    result.iterations = it
    result.gradient_evaluations = st.evaluations
    result.functional_evaluations = st.functionals
    result.converged = bool(converged)
    result.message = message
    result.final = stats
    result.rebuilds = st.nl.builds
    result.rebuild_time = st.nl.time
    result.wall_time = time.perf_counter() - t_start
    return result
