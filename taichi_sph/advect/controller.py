"""Step control: the plan (dt auto, the stability refusal) and the steps from 0 to t_end.

Every integrator lands a step exactly on ``reverse_at`` (the velocity changes sign there) and on
``t_end``: the run is cut into segments at those times. Fixed steps divide each segment evenly;
adaptive steps follow the stepper's error control (tolerance ``tol`` dx on the local position error)
and the last step of a segment is cut to end on it.
"""

import math
from dataclasses import dataclass
from typing import Callable, Optional

from taichi_sph.advect import tableaux as itg
from taichi_sph.advect.spectral import RHO_MARGIN
from taichi_sph.config import AdvectConfig
from taichi_sph.errors import RunError, StabilityError

POWER_ITERATIONS = 30     # iterations of the first spectral-radius estimate


@dataclass
class Plan:
    """What ``dt: auto`` and the stability check found on the initial cloud."""

    rho: float                 # estimated spectral radius of the Jacobian of the right-hand side
    dt_cfl: float              # cfl h / max|v|
    dt_stable: float           # the integrator's stability bound beta / (RHO_MARGIN rho) (inf for rkc)
    dt: float                  # the step taken (fixed) or the first step (adaptive)
    fixed_step: bool
    evaluations: int           # right-hand-side evaluations spent on the estimate


def make_plan(config: AdvectConfig, rhs, spectral, stepper, dt: Optional[float] = None,
              context: str = "start") -> Plan:
    """Estimate rho on the current cloud and choose dt (``dt``: a step instead of config.dt); StabilityError for a
    fixed step beyond the bound."""
    c, n0 = rhs.cloud, spectral.evaluations
    spectral.rho = rho = spectral.estimate(POWER_ITERATIONS, 0.0, rhs.sign(0.0), context)
    vmax = rhs.max_speed()
    dt_cfl = config.cfl * c.h / vmax if vmax > 0 else math.inf
    beta = stepper.beta
    dt_stable = beta / (RHO_MARGIN * rho) if rho > 0 else math.inf   # a still field (amplitude 0, gamma 0)
    if dt is None and config.dt != "auto":
        dt = float(config.dt)
    # a stabilised stepper takes any step: a given dt is its fixed step; an embedded pair adapts from its first
    fixed_step = not stepper.embedded or (stepper.stabilised and dt is not None)
    if dt is None:
        # rk4: the step; dopri5: the first step (then error control); rkc: the first step (stages follow rho)
        dt = dt_cfl if stepper.stabilised else min(dt_cfl, config.safety * dt_stable)
    elif fixed_step and config.stability_check and dt > dt_stable:
        name = stepper.name
        what = (f"{name} with at most {itg.RKC_MAX_STAGES} stages is stable for dt <= {beta:.4g}/rho"
                if stepper.stabilised else f"{name} is stable for dt <= {beta:.4g}/rho on the negative real axis")
        raise StabilityError(
            f"advect.dt: {dt:.4g} is beyond the stability bound dt <= {dt_stable:.4g} of {name}: "
            f"{what}, and rho = {rho:.4g}"
            f"{f' (~ {rho * c.h**2 / config.gamma:.2f} gamma/h^2)' if config.gamma > 0 else ' (the velocity field: gamma 0)'}"
            " was estimated "
            f"on the initial cloud by power iteration, times {RHO_MARGIN} for its growth as the cloud is "
            f"advected. Use dt <= {dt_stable:.4g}, dt: auto, or integrator: rkc (stabilised) / dopri5 (adaptive)")
    if not math.isfinite(dt) or dt <= 0:
        dt = config.t_end / 100
    return Plan(rho=rho, dt_cfl=dt_cfl, dt_stable=dt_stable, dt=dt, fixed_step=fixed_step,
                evaluations=spectral.evaluations - n0)


def segments(t_end: float, reverse_at: Optional[float]) -> list[tuple[float, float]]:
    """[0, reverse_at], [reverse_at, t_end] (or [0, t_end]): every step lies inside one."""
    bounds = [0.0]
    if reverse_at is not None and 0.0 < reverse_at < t_end:
        bounds.append(float(reverse_at))
    bounds.append(float(t_end))
    return list(zip(bounds[:-1], bounds[1:]))


class Controller:
    """Fixed or adaptive steps over the segments; ``on_step(report, step, t_next, dt, final)`` after each
    accepted step. Counts ``steps``, ``rejected`` and the stepper's stages."""

    def __init__(self, stepper, rhs, plan: Plan, config: AdvectConfig):
        self.stepper, self.rhs, self.plan = stepper, rhs, plan
        self.tol, self.t_end = config.tol, config.t_end
        self.max_steps = config.max_steps   # accepted + rejected steps before giving up with RunError
        self.reverse_at = config.velocity.reverse_at
        self.steps = self.rejected = self.stages_max = self.stages_total = 0
        self.cursor: dict = {"segment": 0, "k": 0, "t": 0.0, "dt": plan.dt, "started": False}

    COUNTERS = ("steps", "rejected", "stages_max", "stages_total")   # what a checkpoint keeps besides the cursor

    def counters(self) -> dict:
        return {name: getattr(self, name) for name in self.COUNTERS}

    def load_counters(self, d: dict) -> None:
        for name in self.COUNTERS:
            setattr(self, name, int(d[name]))

    def _take(self, state, t: float, dt: float):
        report = self.stepper.step(state, t, dt)
        if report.stages:
            self.stages_max = max(self.stages_max, report.stages)
            self.stages_total += report.stages
        return report

    def run(self, state, on_step: Callable, start: Optional[dict] = None) -> float:
        """Step from 0 (or from a checkpoint's ``start``, a former :attr:`cursor`) to t_end; returns the final time.

        ``cursor`` says where the next step begins: {segment, k (fixed: steps done in it), t, dt (fixed: the
        step the segment was cut with), started (its first step was taken)}, kept up before each ``on_step``.
        """
        dt, t = self.plan.dt, 0.0
        seg0 = 0
        if start is not None:
            seg0, dt, t = int(start["segment"]), float(start["dt"]), float(start["t"])
            if not start["started"]:
                start = None
        parts = segments(self.t_end, self.reverse_at)
        for seg in range(seg0, len(parts)):
            t0, t1 = parts[seg]
            last_seg = seg == len(parts) - 1
            state.sign = self.rhs.sign(t0)
            if start is None:
                state.f0_valid = False   # the velocity changed sign: f at the segment's start is new
            if self.plan.fixed_step:
                t, dt = self._fixed(state, seg, t0, t1, dt, last_seg, on_step, 0 if start is None else start["k"])
            else:
                t, dt = self._adaptive(state, seg, t if start is not None else t0, t1, dt, last_seg, on_step)
            start = None
        return t

    def _mark(self, seg: int, done: bool, k: int, t: float, dt: float) -> None:
        """The cursor after a step: the next segment's start once this one is done."""
        if done:
            self.cursor = {"segment": seg + 1, "k": 0, "t": t, "dt": dt, "started": False}
        else:
            self.cursor = {"segment": seg, "k": k, "t": t, "dt": dt, "started": True}

    def _fixed(self, state, seg, t0, t1, dt, last_seg, on_step, k0=0):
        nsteps = max(1, math.ceil((t1 - t0) / dt - 1e-9))
        h_step = (t1 - t0) / nsteps
        t = t0
        for k in range(k0, nsteps):
            t = t0 + k * h_step
            t_next = t1 if k == nsteps - 1 else t0 + (k + 1) * h_step
            self.steps += 1
            state.context = f"step {self.steps}, t = {t:.6g}"
            report = self._take(state, t, t_next - t)
            if report.refused:
                raise RunError(f"advect: {state.context}: {report.refused}")
            self.stepper.accept(state)
            done = k == nsteps - 1
            self._mark(seg, done, k + 1, t_next, dt)
            on_step(report, self.steps, t_next, t_next - t, last_seg and done)
            t = t_next
        return t, dt   # the plan's step for the next segment: a short one (reverse_at 1e-3) set it for the rest

    def _adaptive(self, state, seg, t0, t1, dt, last_seg, on_step):
        control, dx, t = self.stepper.control, self.rhs.cloud.dx, t0
        while t < t1:
            if self.steps + self.rejected >= self.max_steps:
                raise RunError(f"advect: advect.max_steps {self.max_steps} steps reached at t = {t:.6g} "
                               f"(dt = {dt:.3g})")
            last = t + dt >= t1 - 1e-12 * max(1.0, abs(t1))
            h_try = t1 - t if last else dt
            state.context = f"step {self.steps + 1}, t = {t:.6g}"
            report = self._take(state, t, h_try)
            if report.refused:
                ok, dt_new = False, report.dt_limit
            else:
                ratio = report.error / (self.tol * dx) if report.checks[1] == 0 else math.inf
                fac = control.factor(ratio)
                ok = not ratio > 1.0
                if ok:
                    self.stepper.accept(state)
                    dt_new = h_try * min(control.grow, max(control.shrink, fac))
                else:
                    self.stepper.reject(state)
                    dt_new = h_try * min(1.0, max(control.shrink, fac))
            if not ok:
                self.rejected += 1
                dt = dt_new
                if dt < 1e-12 * max(1.0, self.t_end):
                    raise RunError(f"advect: the step size collapsed to {dt:.3g} at t = {t:.6g} "
                                   f"(rho ~ {self.stepper.spectral.rho:.4g})")
                continue
            self.steps += 1
            t_next = t1 if last else t + h_try
            dt_next = dt_new if not last else max(dt, dt_new)
            self._mark(seg, t_next >= t1, 0, t_next, dt_next)
            on_step(report, self.steps, t_next, h_try, last_seg and t_next >= t1)
            t = t_next
            dt = dt_next
        return t, dt
