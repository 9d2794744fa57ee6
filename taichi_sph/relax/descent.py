"""The paper's gradient descent x_i <- x_i - alpha h^2 grad*_i 1 over the moving nodes (section 2.6).

For ``class`` and ``r0`` it is a descent on the functional V of eq. 19 (dV/dx_k = V_k grad^R0*_k 1,
eq. 20): a trial step is accepted only if V decreases by at least ARMIJO of its first-order
prediction (the change of V is summed pair by pair, free of the cancellation of V_new - V_old),
otherwise alpha is halved and the step retried; after each accepted step alpha grows back by 5% up
to its initial value. ``r1`` has no such functional: grad^R1* 1 is a pseudo-gradient, and a step
whose RMS Stokes default exceeds 1.5 times the previous one is rejected the same way (20 rises in a
row also halve alpha). A step that would move some node more than ``max_move`` dx is scaled down
as a whole, so that its direction is kept. ``step: auto``: alpha = 1.5 / (lambda h^2), inside the
linear stability bound 2 / lambda_max.
"""

import math

import numpy as np
import taichi as ti

from taichi_sph.config import RelaxConfig
from taichi_sph.core.device import clamp_to_box, copy_moving
from taichi_sph.errors import RunError
from taichi_sph.operators.gradients import CLASS
from taichi_sph.relax.problem import RelaxProblem
from taichi_sph.relax.step import Step

ARMIJO = 0.1            # descent on V: accept a step if dV <= ARMIJO * (first-order change of V)
ROUNDOFF = {True: 1e-10, False: 1e-4}   # max |grad*1| h below which descent accepts any step (f64, f32)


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
            p = clamp_to_box(x[i] - tau * g[i], box, dim)
            lin += volume[i] * g[i].dot(p - x_old[i])
            x[i] = p
            ti.atomic_max(d2, (p - x_build[i]).norm_sqr())
    out[0], out[1] = d2, lin


class Descent:
    """Gradient descent with backtracking; ``step`` retries until a trial is accepted or no step helps."""

    @staticmethod
    def min_skin(config: RelaxConfig) -> float:
        """V(x_old) and V(x) must both see every pair within R: skin >= 2 max_move (in dx) on V."""
        return 2.0 * config.max_move if config.gradient != "r1" else 0.0

    def __init__(self, problem: RelaxProblem, config: RelaxConfig, lam, red: np.ndarray):
        self.p = problem
        self.h2 = problem.cloud.h ** 2
        self.alpha0 = float(config.step) if config.step != "auto" else 1.5 / (lam * self.h2)
        self.alpha = self.alpha0
        self.cap = config.max_move * problem.cloud.dx
        self.step_value = self.alpha0     # RelaxResult.step
        self.start_value = self.alpha0    # history row 0
        self.rejected = 0
        self._rejects_in_row = 0
        self._rises = 0

    def state_dict(self) -> dict:
        return {"alpha": self.alpha, "rejected": self.rejected, "rejects_in_row": self._rejects_in_row,
                "rises": self._rises}

    def load_state_dict(self, d: dict) -> None:
        self.alpha, self.rejected = float(d["alpha"]), int(d["rejected"])
        self._rejects_in_row, self._rises = int(d["rejects_in_row"]), int(d["rises"])

    def step(self, it: int, stats: dict) -> Step:
        p, c = self.p, self.p.cloud
        has_v = p.has_functional
        while True:
            gmax = stats["max"]
            tau = self.alpha * self.h2
            if tau * gmax > self.cap:
                tau = self.cap / gmax
            _descent_step(c.x, p.x_old, p.g, c.fixed, c.volume, p.box, p.nl.x_build, tau, p.scalars, c.dim)
            d2, lin = p.scalars[:2].astype(np.float64)
            if c.sdf is not None:
                d2, lin = p.keep_inside()
            p.ensure_list(float(d2))
            if has_v:
                dv = p.functional_change()
                if not math.isfinite(dv):
                    raise RunError(f"relax: the functional V is not finite at iteration {it + 1}")
                # Armijo: V must fall by at least ARMIJO of its first-order prediction (dV/dx_k = c V_k g_k, eq. 20);
                # at round-off level (|grad*1| ~ 1e-10/h) there is nothing left to decrease: any step is accepted
                predicted = (2.0 if p.gid == CLASS else 1.0) * float(lin)
                accept = dv <= ARMIJO * predicted or gmax * c.h < ROUNDOFF[c.real == np.float64]
                if accept:
                    red = p.evaluate(p.g_alt)
            else:
                red = p.evaluate(p.g_alt)
                p.check(red, it + 1)
                accept = p.stats(red)["rms"] <= 1.5 * stats["rms"]
            if accept:
                break
            copy_moving(c.x, p.x_old, c.fixed)
            self.alpha *= 0.5
            self.rejected += 1
            self._rejects_in_row += 1
            if self.alpha < 1e-12 * self.alpha0 or self._rejects_in_row > 60:
                return Step(stats, self.alpha, stalled=f"no step decreases {'V' if has_v else 'the RMS Stokes default'}"
                                                       f" any more (step {self.alpha:.3g})")
        self._rejects_in_row = 0
        p.check(red, it + 1)
        p.g, p.g_alt = p.g_alt, p.g
        new = p.stats(red)
        if not has_v:
            # a slow rise of the pseudo-gradient's norm means alpha is past the stable step: halve it
            self._rises = self._rises + 1 if new["rms"] > stats["rms"] else 0
            if self._rises >= 20:
                self.alpha *= 0.5
                self._rises = 0
        self.alpha = min(self.alpha0, self.alpha * 1.05)
        return Step(new, tau / self.h2)
