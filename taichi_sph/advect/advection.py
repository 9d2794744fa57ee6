"""Advection of a cloud with the ALE correction: dx_i/dt = v(x_i) - gamma grad*_i 1 (paper eq. 23-24).

:class:`Advection` puts the pieces together and runs: the right-hand side
(:mod:`~taichi_sph.advect.rhs`), the state (:mod:`~taichi_sph.advect.state`), a stepper from the
registry (:data:`~taichi_sph.advect.steppers.STEPPERS`: ``rk4``, ``dopri5``, ``rkc``), the controller
(:mod:`~taichi_sph.advect.controller`: dt auto, fixed or adaptive steps landing on ``reverse_at`` and
``t_end``), the monitor (:mod:`~taichi_sph.advect.monitor`: blow-ups) and the spectral radius
(:mod:`~taichi_sph.advect.spectral`). This module schedules the outputs: Stokes samples, frames
and snapshots. Only scalars come back to the host per step, and positions only for outputs.
"""

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

from taichi_sph.advect.controller import Controller, Plan, make_plan
from taichi_sph.advect.monitor import Monitor, StepChecks
from taichi_sph.advect.rhs import RightHandSide
from taichi_sph.advect.spectral import RHO_MARGIN, SpectralRadius
from taichi_sph.advect.state import AdvectState
from taichi_sph.advect.steppers import STEPPERS
from taichi_sph.config import AdvectConfig
from taichi_sph.core.device import max_distance, norm_stats, norm_sums
from taichi_sph.errors import BudgetError, CloudError, RunError
from taichi_sph.operators.gradients import check_pair

__all__ = ["RHO_MARGIN", "Advection", "AdvectResult", "Plan"]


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


def check_plan_steps(cfg: AdvectConfig, key: str, integrator: str, plan: Plan, log: Callable | None = None,
                auto: bool = True) -> None:
    """A fixed step with more steps to t_end than advect.max_steps is refused (BudgetError); adaptive steps are
    estimated from the first step and logged (a fixed dt given in a scene is checked earlier by app.budget)."""
    steps = cfg.t_end / plan.dt
    if not plan.fixed_step and integrator == "dopri5":   # explicit: however it adapts, stability bounds its step
        least = cfg.t_end / (plan.dt_stable * RHO_MARGIN)   # dt <= beta / rho with rho as estimated, no margin
        if not least <= cfg.max_steps:
            raise BudgetError(f"{key}: {integrator} (adaptive) is held by its stability bound dt <= "
                              f"{plan.dt_stable * RHO_MARGIN:.3g} (rho = {plan.rho:.4g}): at least {least:.3g} steps "
                              f"to advect.t_end {cfg.t_end:g}, more than advect.max_steps {cfg.max_steps:.3g}; use "
                              "integrator: rkc (stabilised), a smaller advect.gamma or t_end, or raise "
                              "advect.max_steps")
    if not plan.fixed_step:
        if log is not None:
            log(f"advect: {key} auto ({integrator}, adaptive): about {steps:.3g} steps from the first step "
                f"{plan.dt:.3g} (advect.max_steps {cfg.max_steps:.3g})")
    elif not steps <= cfg.max_steps:
        # where the CFL step binds, another integrator takes as many steps: only the stability bound is theirs
        fix = "use integrator: rkc (stabilised) or dopri5 (adaptive), " if plan.dt_stable < plan.dt_cfl else \
            "the CFL step binds (advect.cfl), not stability: use "
        raise BudgetError(f"{key}: {'auto chose dt' if auto else 'dt'} = {plan.dt:.4g} for {integrator} (CFL {plan.dt_cfl:.3g}, stability "
                          f"bound {plan.dt_stable:.3g}), which takes {steps:.3g} steps to advect.t_end "
                          f"{cfg.t_end:g}, more than advect.max_steps {cfg.max_steps:.3g}; {fix}a smaller advect.t_end, "
                          "or raise advect.max_steps")



def _next_time(due: float, now: float, every: float) -> float:
    """The first of due, due + every, due + 2 every, ... after now (a loop of additions took 1e11 steps for a tiny
    every, and never ended below the round-off of t)."""
    if due > now:
        return due
    return max(due + (math.floor((now - due) / every) + 1) * every, math.nextafter(now, math.inf))


class Advection:
    """One advection of ``cloud`` as the scene's ``advect`` section ``config`` says; arrays allocated once.

    ``seed``: the start vector of the power iteration (the scene's runtime seed).
    """

    def __init__(self, cloud, ops, config: AdvectConfig, seed: int = 0):
        check_pair(cloud, ops)
        if not isinstance(config, AdvectConfig):
            raise TypeError(f"config: expected an AdvectConfig (taichi_sph.config), got {type(config).__name__}")
        self.cloud, self.ops, self.config = cloud, ops, config
        checks = StepChecks(cloud)
        checks.refuse_outside(cloud)
        self.rhs = RightHandSide(cloud, ops, config)   # ValueError for an unknown field or dimension
        self.spectral = SpectralRadius(self.rhs, seed)
        self.stepper = STEPPERS[config.integrator](self.rhs, self.spectral, checks)
        self.state = AdvectState(cloud, self.stepper.slots)
        self.plan: Optional[Plan] = None
        self._plan_used = False

    @property
    def rho(self) -> float:
        return self.spectral.rho

    def spectral_radius(self, iterations: int) -> float:
        """rho of df/dx at cloud.x (t = 0, forward velocity), by ``iterations`` warm-started power iterations."""
        return self.spectral.estimate(iterations)

    def make_plan(self, dt: Optional[float] = None) -> Plan:
        """Estimate rho and choose dt (``dt``: this step instead of config.dt, e.g. a reference run's)."""
        self.plan = make_plan(self.config, self.rhs, self.spectral, self.stepper, dt, self.state.context)
        self._plan_used = False
        return self.plan

    def stokes_sample(self, gradient: str) -> tuple[float, float, float]:
        """(mean, rms, max) of |grad*1| over the moving nodes at cloud.x, reduced on the device."""
        c, g = self.cloud, self.rhs.g
        try:
            c.rebuild()
            self.ops.dual_one(gradient, out=g)
        except CloudError as exc:
            raise RunError(f"advect: at {self.state.context}: {exc}") from None
        total, sq, mx, bad = (float(v) for v in norm_sums(g, c.fixed))
        if bad:
            raise RunError(f"advect: at {self.state.context}: grad*1 ({gradient}) is not finite at {int(bad)} nodes")
        s = norm_stats(total, sq, mx, self.spectral.n_moving)
        return s["mean"], s["rms"], s["max"]

    def run(self, on_frame: Callable | None = None, advance: Callable | None = None,
            snapshots: tuple = (), checkpoint: Callable | None = None, resume: dict | None = None) -> AdvectResult:
        """Integrate from t = 0 to t_end: ``on_frame(t, x_host)`` at frame times, ``advance(dt)`` for progress.

        Stokes samples every ``stokes_every`` and frames every ``frames_every`` (each at the first step
        end at or after its time, with its actual t), both also at t = 0 and t_end. ``snapshots``:
        times whose positions are kept on the host in ``result.snapshots`` {t_requested: (t, x)}.
        ``checkpoint(t, step, state, force=False)`` after each accepted step (``force`` at the last: its end
        state, as ``relax_cloud`` passes it), ``state()`` giving everything the run needs to go on ({"arrays": ...,
        "meta": ...}); ``resume``: such a state, the run continues from it exactly.
        """
        cfg, c, state = self.config, self.cloud, self.state
        t_wall = time.perf_counter()
        if self.plan is None or self._plan_used:   # a plan serves one run: it was made for the cloud it began with
            self.make_plan()
        plan, self._plan_used = self.plan, True
        check_plan_steps(cfg, "advect.dt", cfg.integrator, plan, auto=cfg.dt == "auto")   # a Python caller's: 1e-9 ran for hours
        for key, every in (("advect.stokes_every", cfg.stokes_every), ("advect.frames_every", cfg.frames_every)):
            if every > 0 and not cfg.t_end / every <= cfg.max_steps:
                raise BudgetError(f"{key}: {every:g} gives {cfg.t_end / every:.3g} samples to advect.t_end {cfg.t_end:g}, "
                                  f"more than advect.max_steps {cfg.max_steps:.3g}; use a larger {key.split('.')[1]}")
        self.spectral.reset_max()
        res = AdvectResult(rho_initial=plan.rho)
        outputs = _Outputs(self, res, on_frame, snapshots)
        monitor = Monitor(self.rhs, self.spectral, self.stepper, plan.fixed_step)
        control = Controller(self.stepper, self.rhs, plan, cfg)

        def on_step(report, step: int, t: float, dt: float, final: bool) -> None:
            res.dt_min, res.dt_max = min(res.dt_min, dt), max(res.dt_max, dt)
            monitor.accepted(state, report.checks, step, t, dt)
            if advance:
                advance(dt)
            monitor.s_max = outputs(t, final)
            if checkpoint is not None:   # the end state too: a signal while the outputs are written costs no steps
                checkpoint(t, step, lambda: self._state(control, outputs, res), force=final)

        if resume is None:
            state.restart()
            state.context = "t = 0"
            monitor.s_max = outputs(0.0)
            t = control.run(state, on_step)
        else:
            monitor.s_max = self._restore(resume, control, outputs, res)
            if advance:
                advance(control.cursor["t"])
            t = control.run(state, on_step, start=control.cursor)
        res.steps, res.rejected, res.t_end = control.steps, control.rejected, float(t)
        res.stages_max, res.stages_total = control.stages_max, control.stages_total
        res.evaluations = state.evaluations
        res.spectral_evaluations = self.spectral.evaluations
        res.rho_max = self.spectral.rho_max
        res.return_error = float(max_distance(c.x, state.x_start, c.fixed))
        if not math.isfinite(res.return_error):
            raise RunError("advect: the final positions are not finite")
        c.rebuild()
        res.wall = time.perf_counter() - t_wall
        return res


    def _state(self, control: Controller, outputs: "_Outputs", res: AdvectResult) -> dict:
        """Everything the run needs to go on from this step end exactly (host copies)."""
        st, sp = self.state, self.spectral
        arrays = {"x": self.cloud.x.to_numpy(), "x0": st.x0.to_numpy(), "k": st.k.to_numpy(),
                  **{f"spectral_{k}": v for k, v in sp.state_dict()["arrays"].items()}}
        snaps = []
        for i, (t_req, (t_got, x)) in enumerate(res.snapshots.items()):
            arrays[f"snapshot_{i}"] = x
            snaps.append([t_req, t_got])
        # x and x0 in device coordinates, with their offset
        meta = {"offset": self.cloud.offset.tolist(), "cursor": control.cursor, "control": control.counters(),
                "f0_valid": st.f0_valid, "evaluations": st.evaluations, "stepper": self.stepper.state_dict(),
                "spectral": sp.state_dict()["meta"],
                "dt_min": res.dt_min, "dt_max": res.dt_max, "sample_evaluations": res.sample_evaluations,
                "series": res.series, "snapshots": snaps, "outputs": outputs.state_dict()}
        return {"arrays": arrays, "meta": meta}

    def _restore(self, saved: dict, control: Controller, outputs: "_Outputs", res: AdvectResult) -> float:
        """Put the run back where :meth:`_state` found it; returns the outputs' s_max."""
        a, m, st = saved["arrays"], saved["meta"], self.state
        c = self.cloud
        c.x.from_numpy(c.rebase(a["x"], m.get("offset")))
        c.rebuild()
        st.x0.from_numpy(c.rebase(a["x0"], m.get("offset")))
        st.k.from_numpy(a["k"])
        st.f0_valid, st.evaluations = bool(m["f0_valid"]), int(m["evaluations"])
        self.stepper.load_state_dict(m["stepper"])
        self.spectral.load_state_dict({"arrays": {k[len("spectral_"):]: v for k, v in a.items()
                                                  if k.startswith("spectral_")}, "meta": m["spectral"]})
        control.cursor = dict(m["cursor"])
        control.load_counters(m["control"])
        res.dt_min, res.dt_max = float(m["dt_min"]), float(m["dt_max"])
        res.sample_evaluations = int(m["sample_evaluations"])
        res.series = {g: [list(row) for row in rows] for g, rows in m["series"].items()}
        res.snapshots = {float(t_req): (float(t_got), a[f"snapshot_{i}"]) for i, (t_req, t_got) in
                         enumerate(m["snapshots"])}
        return outputs.load_state_dict(m["outputs"])


class _Outputs:
    """The output schedule: Stokes samples, frames and snapshots at the first step end at or after their times."""

    def __init__(self, adv: Advection, res: AdvectResult, on_frame, snapshots):
        cfg = adv.config
        self.adv, self.res, self.on_frame = adv, res, on_frame
        self.grads = cfg.sampled_gradients
        res.series = {g: [] for g in self.grads}
        self.pending = sorted(float(v) for v in snapshots)
        self.next_sample, self.next_frame = 0.0, 0.0
        self.eps_t = 1e-9 * max(cfg.t_end, 1.0)
        self.frames_on = cfg.frames_every > 0 and on_frame is not None
        self.s_max = 0.0    # the largest sampled max|grad*1| of the ALE gradient (the monitor's jump bound)

    def state_dict(self) -> dict:
        return {"pending": self.pending, "next_sample": self.next_sample, "next_frame": self.next_frame,
                "s_max": self.s_max}

    def load_state_dict(self, d: dict) -> float:
        self.pending = [float(v) for v in d["pending"]]
        self.next_sample, self.next_frame = float(d["next_sample"]), float(d["next_frame"])
        self.s_max = float(d["s_max"])
        return self.s_max

    def __call__(self, t: float, final: bool = False) -> float:
        """Whatever is due at step end t (everything at the final one); returns s_max."""
        adv, res, cfg, eps_t = self.adv, self.res, self.adv.config, self.eps_t
        while self.pending and (t >= self.pending[0] - eps_t or final):
            res.snapshots[self.pending.pop(0)] = (float(t), adv.cloud.positions())
        if t >= self.next_sample - eps_t or final:
            for g in self.grads:
                mean, rms, mx = adv.stokes_sample(g)
                res.series[g].append([float(t), mean, mx, rms])
                if g == cfg.gradient:
                    self.s_max = max(self.s_max, mx)
            res.sample_evaluations += len(self.grads)
            self.next_sample = _next_time(self.next_sample, t + eps_t, cfg.stokes_every)
        if self.frames_on and (t >= self.next_frame - eps_t or final):
            self.on_frame(t, adv.cloud.positions())
            self.next_frame = _next_time(self.next_frame, t + eps_t, cfg.frames_every)
        return self.s_max
