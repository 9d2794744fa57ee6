"""FIRE 2.0 (Bitzek et al. 2006; Guenole et al. 2020) on the moving nodes.

Damped inertial dynamics x'' = -grad*1 with semi-implicit Euler, velocity mixing towards the force,
an adaptive time step and a restart (half step back, velocity zeroed) whenever the power P = F.v
turns negative. It only uses the force, so it serves all three gradients; each node's move per step
is cut to ``max_move`` dx. ``step: auto``: dt_max = FIRE_DT_MAX / sqrt(lambda_max) (r1: at least R1_DT_FLOOR h).
"""

import math

import numpy as np
import taichi as ti

from taichi_sph.config import RelaxConfig
from taichi_sph.operators.gradients import R1
from taichi_sph.relax.problem import Red, RelaxProblem
from taichi_sph.relax.step import Step

# FIRE 2.0 parameters (Guenole et al. 2020, table 1), dt scaled by 1/sqrt(lambda_max)
FIRE_N_DELAY = 20       # steps with P > 0 before dt may grow and the mixing decay
FIRE_F_INC = 1.1
FIRE_F_DEC = 0.5
FIRE_ALPHA_START = 0.25
FIRE_F_ALPHA = 0.99
FIRE_DT_START = 0.3     # dt_0 / dt_max
FIRE_DT_MIN = 0.02      # dt_min / dt_max
FIRE_DT_MAX = 1.4       # dt_max sqrt(lambda_max): fewest iterations on Halton clouds (0.7, 1.0, 1.9 were slower)
# r1, step auto: dt_max >= this times h, because r1's estimated lambda_max is an extreme over the nodes that grows
# with N while the best step does not (docs/relax.md, "The step of r1")
R1_DT_FLOOR = 0.45


@ti.func
def fire_node(i, x: ti.template(), v: ti.template(), g: ti.template(), box: ti.template(), x_build: ti.template(),
              dt, mix, ratio, back, max_move, dim: ti.template()):
    """FIRE's update of node i (restart, force, mixing, move cut, box clamp); returns |x_i - x_build_i|^2."""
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
    return (p - x_build[i]).norm_sqr()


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
            ti.atomic_max(d2, fire_node(i, x, v, g, box, x_build, dt, mix, ratio, back, max_move, dim))
    return d2


class Fire:
    """FIRE 2.0; ``step`` is one accepted move (a restart counts in ``rejected``)."""

    @staticmethod
    def min_skin(config: RelaxConfig) -> float:
        return 0.0

    def __init__(self, problem: RelaxProblem, config: RelaxConfig, lam, red: np.ndarray):
        self.p = problem
        h = problem.cloud.h
        if config.step != "auto":
            self.dt_max = float(config.step) * h
        else:
            self.dt_max = FIRE_DT_MAX / math.sqrt(lam)
            if problem.gid == R1:
                self.dt_max = max(self.dt_max, R1_DT_FLOOR * h)
        self.dt = FIRE_DT_START * self.dt_max
        self.dt_min = FIRE_DT_MIN * self.dt_max
        self.dt_prev = self.dt
        self.mix = FIRE_ALPHA_START
        self.cap = config.max_move * problem.cloud.dx
        self.n_pos = 0
        self.red = red                    # sum g.v and sum |v|^2 at the current state (v = 0 at the start)
        self.step_value = self.dt_max / h  # RelaxResult.step
        self.start_value = self.dt / h     # history row 0
        self.rejected = 0

    def state_dict(self) -> dict:
        return {"dt": self.dt, "dt_prev": self.dt_prev, "mix": self.mix, "n_pos": self.n_pos,
                "red": [float(v) for v in self.red], "rejected": self.rejected}

    def load_state_dict(self, d: dict) -> None:
        self.dt, self.dt_prev, self.mix = float(d["dt"]), float(d["dt_prev"]), float(d["mix"])
        self.n_pos, self.rejected = int(d["n_pos"]), int(d["rejected"])
        self.red = np.asarray(d["red"], dtype=np.float64)

    def control(self, it: int, power: float, vv: float, ff: float) -> tuple[float, float]:
        """FIRE 2.0's step control from the power P = F.v, |v|^2 and |F|^2 of the last state: dt and the mixing
        grow after N_delay steps with P > 0, a restart when P <= 0; returns (the step back, |v + dt F| / |F|)."""
        back = 0.0
        if it > 0 and power > 0:
            self.n_pos += 1
            if self.n_pos > FIRE_N_DELAY:
                self.dt = min(self.dt * FIRE_F_INC, self.dt_max)
                self.mix *= FIRE_F_ALPHA
        elif it > 0:
            self.n_pos = 0
            if it >= FIRE_N_DELAY:   # FIRE 2.0's initial delay: no dt decrease in the first steps
                self.dt = max(self.dt * FIRE_F_DEC, self.dt_min)
            self.mix = FIRE_ALPHA_START
            back = 0.5 * self.dt_prev
            self.rejected += 1
            vv, power = 0.0, 0.0
        dt = self.dt
        # |v + dt F|^2 from the reductions: the global ratio |v|/|F| of the mixing step
        vnew2 = vv + 2.0 * dt * power + dt * dt * ff
        ratio = math.sqrt(max(vnew2, 0.0) / ff) if ff > 0 else 0.0
        return back, ratio

    def step(self, it: int, stats: dict) -> Step:
        p, c, red = self.p, self.p.cloud, self.red
        power = -red[Red.GV]
        vv, ff = red[Red.VV], red[Red.SQUARES]
        back, ratio = self.control(it, power, vv, ff)
        dt = self.dt
        d2 = _fire_step(c.x, p.v, p.g, c.fixed, p.box, p.nl.x_build, dt, self.mix, ratio, back, self.cap, c.dim)
        if c.sdf is not None:
            d2 = p.keep_inside()[0]
        self.dt_prev = dt
        p.ensure_list(d2)
        self.red = red = p.evaluate()
        p.check(red, it + 1)
        return Step(p.stats(red), dt / c.h)
