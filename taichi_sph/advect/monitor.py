"""Blow-up policing of an advection: every accepted step is checked; a run that goes unstable stops with RunError.

A step is a blow-up if a moving node's position is not finite, if it left the domain by more than
ESCAPE_MARGIN dx (its box, or phi > ESCAPE_MARGIN dx for a non-box domain: a node in a hole or beyond a
curved wall inside the bounding box counts), or if it jumped farther than any stable step moves it (MAX_JUMP h beyond
dt (max|v| + gamma max|grad*1|)). For the fixed-stage methods (rk4, dopri5) with the ALE term the
spectral radius is re-estimated every 4 SPECTRAL_EVERY steps: a fixed step with dt rho > beta is
an amplified mode even when it saturates before anything overflows.
"""

import numpy as np
import taichi as ti

from taichi_sph.core.device import NONE_FOUND, is_finite
from taichi_sph.errors import CloudError, RunError

ESCAPE_MARGIN = 1.0       # a moving node farther than this many dx outside the domain is a blow-up
MAX_JUMP = 1.0            # a step moving a node by more than this many h beyond dt (max|v| + gamma s_max) is one
MONITOR_EVERY = 100       # accepted steps between the rk4/dopri5 spectral checks (4 SPECTRAL_EVERY)


@ti.kernel
def _step_checks(x: ti.types.ndarray(), x0: ti.types.ndarray(), fixed: ti.types.ndarray(), lo: ti.types.ndarray(),
                 hi: ti.types.ndarray(), dim: ti.template()) -> (float, float, float, float, float):
    """(max |x - x0| over finite moving nodes, non-finite nodes, first one, nodes outside [lo, hi], first one), in
    the precision of ti.init (a ti.types.vector return type would be built at import, in f32)."""
    disp, nbad, fbad, nout, fout = 0.0, 0.0, NONE_FOUND, 0.0, NONE_FOUND
    for i in range(x.shape[0]):
        if fixed[i] == 0:
            xi = x[i]
            finite = True
            outside = False
            for a in ti.static(range(dim)):
                if not is_finite(xi[a]):
                    finite = False
                if xi[a] < lo[a] or xi[a] > hi[a]:
                    outside = True
            if not finite:
                nbad += 1.0
                ti.atomic_min(fbad, ti.cast(i, float))
            else:
                ti.atomic_max(disp, (xi - x0[i]).norm())
                if outside:
                    nout += 1.0
                    ti.atomic_min(fout, ti.cast(i, float))
    return disp, nbad, fbad, nout, fout


class StepChecks:
    """The checks of a step's end point (cloud.x against the step's start state.x0), on the device."""

    def __init__(self, cloud):
        dom, margin = cloud.box, ESCAPE_MARGIN * cloud.dx
        self._lo = ti.ndarray(cloud.ti_real, shape=cloud.dim)
        self._lo.from_numpy((dom[0] - margin).astype(cloud.real))
        self._hi = ti.ndarray(cloud.ti_real, shape=cloud.dim)
        self._hi.from_numpy((dom[1] + margin).astype(cloud.real))
        self._sdf, self._margin = cloud.sdf, margin

    def __call__(self, state) -> np.ndarray:
        return self._checks(state.cloud, state.x0)

    def _checks(self, c, x0) -> np.ndarray:
        checks = np.array(_step_checks(c.x, x0, c.fixed, self._lo, self._hi, c.dim))
        if self._sdf is not None:   # the signed distance is tighter than the bounding box
            checks[3:] = self._sdf.beyond(c.x, c.fixed, self._margin)
        return checks

    def refuse_outside(self, cloud) -> None:
        """CloudError naming the first moving node already beyond the margin of the domain before an advection,
        which its first step would take for a blow-up."""
        nout, first = self._checks(cloud, cloud.x)[3:]
        if nout:
            i = int(first)
            raise CloudError(f"advect: moving node {i} at {cloud.positions()[i].tolist()} is more than "
                             f"{ESCAPE_MARGIN:g} dx outside the domain before the advection starts ({int(nout)} such "
                             "nodes); expected the moving nodes inside it (relax_cloud refuses such a cloud too)")


class Monitor:
    """Checks of each accepted step; ``s_max`` (the largest sampled max|grad*1|) is kept up by the run's samples."""

    def __init__(self, rhs, spectral, stepper, fixed_step: bool):
        self.rhs, self.spectral, self.stepper, self.fixed_step = rhs, spectral, stepper, fixed_step
        self.s_max = 0.0

    def accepted(self, state, checks, step: int, t: float, dt: float) -> None:
        """RunError for a non-finite position, a node outside the domain, a jump no stable step makes, or a
        fixed step proven beyond the stability bound."""
        c, rho = self.rhs.cloud, self.spectral.rho
        disp, nbad, fbad, nout, fout = (float(v) for v in checks)
        where = f"step {step}, t = {t:.6g} (dt = {dt:.4g}, dt rho ~ {dt * rho:.3g})"
        hint = "reduce dt, use dt: auto, or integrator: rkc"
        if nbad:
            raise RunError(f"advect: blow-up at {where}: node {int(fbad)} has a non-finite position "
                           f"({int(nbad)} such nodes); {hint}")
        if nout:
            i = int(fout)
            raise RunError(f"advect: blow-up at {where}: moving node {i} at {c.positions()[i].tolist()} left the "
                           f"domain by more than {ESCAPE_MARGIN:g} dx ({int(nout)} such nodes); {hint}")
        limit = dt * (self.rhs.max_speed() + self.rhs.gamma * self.s_max) + MAX_JUMP * c.h
        if disp > limit:
            d = np.linalg.norm(c.x.to_numpy() - state.x0.to_numpy(), axis=1)
            d[~c.moving] = 0.0
            i = int(np.argmax(d))
            raise RunError(f"advect: blow-up at {where}: node {i} jumped {disp:.4g} in one step, more than "
                           f"dt (max|v| + gamma max|grad*1|) + {MAX_JUMP:g} h = {limit:.4g}: an unstable "
                           f"mode is growing; {hint}")
        if self.rhs.use_g and not self.stepper.stabilised and step % MONITOR_EVERY == 0:
            self._spectral(state, step, t, dt)

    def _spectral(self, state, step: int, t: float, dt: float) -> None:
        sp, beta, name = self.spectral, self.stepper.beta, self.stepper.name
        rho = sp.estimate(3, t, self.rhs.sign(t - 0.5 * dt), state.context)
        sp.rho = max(sp.rho, rho)
        if self.fixed_step and dt * rho > beta:
            # the power iteration converges from below: dt rho > beta proves an amplified mode
            node = int(np.argmax(np.linalg.norm(sp.v.to_numpy(), axis=1)))   # where the fastest mode lives
            raise RunError(f"advect: unstable step at step {step}, t = {t:.6g} (fastest mode largest at node "
                           f"{node}): rho grew to {rho:.4g} "
                           f"({rho * self.rhs.cloud.h**2 / self.rhs.gamma:.2f} gamma/h^2) and dt rho = {dt * rho:.3g} "
                           f"exceeds {name}'s stability boundary {beta:.4g} (bound dt <= "
                           f"{beta / rho:.4g}); use a smaller dt, dt: auto, or integrator: rkc")
