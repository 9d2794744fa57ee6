"""Steppers of the node motion dx/dt = f(x, t) (eq. 23-24): explicit Runge-Kutta from a tableau, and RKC.

Each stepper takes one step from ``state.x`` with ``step(state, t, dt) -> StepReport`` (stages,
checks and, for the embedded pairs, the local error), and is told by the controller whether the step
stands (``accept``) or is redone smaller (``reject``). :data:`STEPPERS` is the registry: an explicit
pair is a :class:`~taichi_sph.advect.tableaux.Tableau` in ``tableaux.TABLEAUX`` (and a name in
``AdvectConfig.integrator``); another family is a class with the same four members.
"""

import functools
from dataclasses import dataclass
from typing import Optional

import numpy as np
import taichi as ti

from taichi_sph.advect import tableaux as itg
from taichi_sph.advect.rhs import f_node
from taichi_sph.advect.spectral import RHO_MARGIN
from taichi_sph.core.device import copy

SPECTRAL_EVERY = 25       # steps between warm-started re-estimates of rho (rkc; and the rk4/dopri5 monitor)


@dataclass(frozen=True)
class ErrorControl:
    """dt_new = dt clip(safety ratio^(-1/order), shrink, grow) (at most 1 after a rejection)."""

    safety: float
    order: int        # the error estimate's order + 1
    grow: float
    shrink: float

    def factor(self, ratio: float) -> float:
        return self.safety * ratio ** (-1.0 / self.order) if 0 < ratio < np.inf else (
            self.grow if ratio == 0 else self.shrink)


@dataclass
class StepReport:
    error: float = 0.0                  # max_i of the local error estimate (adaptive steps)
    checks: Optional[np.ndarray] = None  # [max |x - x0|, non-finite, first, outside, first] (monitor.step_checks)
    stages: int = 0                     # rkc: stages taken
    refused: str = ""                   # the step was not taken (x unchanged): why
    dt_limit: float = 0.0               # with refused: a step that can be taken


@ti.func
def _stage_point(x: ti.template(), x0: ti.template(), fixed: ti.template(), g: ti.template(), k: ti.template(), slot,
                 i, t, sign, gamma, p: ti.template(), phi: ti.template(), origin: ti.template(),
                 x_ref: ti.template(), phi_ref: ti.template(), field: ti.template(), use_g: ti.template(),
                 wall: ti.template(), evaluate: ti.template(), first: ti.template()):
    """x_i at a stage: x0_i <- x_i first (``first``), and k[slot, i] = f_i(x) (``evaluate``)."""
    xi = x[i]
    if ti.static(first):
        x0[i] = xi
    if ti.static(evaluate):
        k[slot, i] = f_node(i, xi, fixed[i], g[i], t, sign, gamma, p, phi, origin, x_ref, phi_ref, field, use_g,
                            wall)
    return xi


# ------------------------------------------------------------------------------------------ explicit Runge-Kutta


@ti.kernel
def _rk_stage(x: ti.types.ndarray(), x0: ti.types.ndarray(), fixed: ti.types.ndarray(), g: ti.types.ndarray(),
              k: ti.types.ndarray(), a: ti.types.ndarray(), slot: ti.i32, t: float, sign: float, dt: float,
              gamma: float, p: ti.types.ndarray(), phi: ti.types.ndarray(), origin: ti.types.ndarray(),
              x_ref: ti.types.ndarray(), phi_ref: ti.types.ndarray(), field: ti.template(), use_g: ti.template(),
              wall: ti.template(), evaluate: ti.template(), first: ti.template()):
    """Runge-Kutta stage `slot` at x, then x <- x0 + dt sum_{j <= slot} A[slot + 1, j] k_j (the next stage's point).

    ``evaluate``: compute k[slot] = f(x) (False when FSAL already holds it); ``first``: x0 <- x first.
    """
    for i in range(x.shape[0]):
        xi = _stage_point(x, x0, fixed, g, k, slot, i, t, sign, gamma, p, phi, origin, x_ref, phi_ref, field, use_g,
                          wall, evaluate, first)
        if fixed[i] == 0:
            acc = 0.0 * xi
            for j in range(slot + 1):
                acc += a[slot + 1, j] * k[j, i]
            x[i] = x0[i] + dt * acc


@ti.kernel
def _rk_finish(x: ti.types.ndarray(), x0: ti.types.ndarray(), fixed: ti.types.ndarray(), g: ti.types.ndarray(),
               k: ti.types.ndarray(), b: ti.types.ndarray(), e: ti.types.ndarray(), slot: ti.i32, t: float,
               sign: float, dt: float, gamma: float, p: ti.types.ndarray(), phi: ti.types.ndarray(),
               origin: ti.types.ndarray(), x_ref: ti.types.ndarray(), phi_ref: ti.types.ndarray(),
               field: ti.template(), use_g: ti.template(), wall: ti.template(), want_error: ti.template()) -> float:
    """Last stage k[slot] = f(x), then x <- x0 + dt sum_j b_j k_j; returns max |dt sum_j e_j k_j| (the local
    error, e = b - b_hat)."""
    err = 0.0
    for i in range(x.shape[0]):
        xi = x[i]
        k[slot, i] = f_node(i, xi, fixed[i], g[i], t, sign, gamma, p, phi, origin, x_ref, phi_ref, field, use_g,
                            wall)
        if fixed[i] == 0:
            acc = 0.0 * xi
            est = 0.0 * xi
            for j in range(slot + 1):
                acc += b[j] * k[j, i]
                if ti.static(want_error):
                    est += e[j] * k[j, i]
            x[i] = x0[i] + dt * acc
            if ti.static(want_error):
                ti.atomic_max(err, dt * est.norm())
    return err


@ti.kernel
def _copy_slot(k: ti.types.ndarray(), dst: ti.i32, src: ti.i32):
    for i in range(k.shape[1]):
        k[dst, i] = k[src, i]


class ExplicitRK:
    """An explicit Runge-Kutta pair from its tableau (rk4 fixed step; dopri5 adaptive, first same as last)."""

    stabilised = False    # stable for dt <= beta / rho only

    def __init__(self, tab: itg.Tableau, rhs, spectral, checks):
        self.tab, self.rhs, self.spectral, self.checks = tab, rhs, spectral, checks
        self.name = tab.name
        self.slots = tab.stages
        self.embedded = tab.b_hat is not None
        self.control = ErrorControl(safety=0.9, order=tab.order, grow=5.0, shrink=0.2)
        self.beta = itg.BETA[tab.name] if tab.name in itg.BETA else itg.real_stability_boundary(tab)
        c = rhs.cloud
        a = np.zeros((tab.stages + 1, tab.stages))
        a[:tab.stages] = tab.A
        self._a = ti.ndarray(c.ti_real, shape=a.shape)
        self._a.from_numpy(a.astype(c.real))
        self._b = ti.ndarray(c.ti_real, shape=tab.stages)
        self._b.from_numpy(tab.b.astype(c.real))
        self._e = ti.ndarray(c.ti_real, shape=tab.stages)
        self._e.from_numpy((tab.b - tab.b_hat if self.embedded else 0 * tab.b).astype(c.real))

    def step(self, state, t: float, dt: float) -> StepReport:
        """One explicit Runge-Kutta step from state.x."""
        tab, rhs, c = self.tab, self.rhs, self.rhs.cloud
        last = tab.stages - 1
        for st in range(last):
            evaluate = not (st == 0 and tab.fsal and state.f0_valid)
            if evaluate:
                rhs.prepare_point(state.context)
                state.evaluations += 1
            _rk_stage(c.x, state.x0, c.fixed, rhs.g, state.k, self._a, st, t + tab.c[st] * dt, state.sign, dt,
                      *rhs.kernel_args, evaluate, st == 0)
        rhs.prepare_point(state.context)
        state.evaluations += 1
        err = _rk_finish(c.x, state.x0, c.fixed, rhs.g, state.k, self._b, self._e, last, t + tab.c[last] * dt,
                         state.sign, dt, *rhs.kernel_args, self.embedded)
        if tab.fsal:
            state.f0_valid = True         # slot 0 holds f(x0) whatever happens next (no stage writes it)
        return StepReport(error=float(err), checks=self.checks(state))

    def state_dict(self) -> dict:
        return {}   # the stage slots live in the state

    def load_state_dict(self, d: dict) -> None:
        pass

    def accept(self, state) -> None:
        if self.tab.fsal:
            _copy_slot(state.k, 0, self.tab.stages - 1)      # the last stage is f(x_{n+1})

    def reject(self, state) -> None:
        copy(state.cloud.x, state.x0)


# ------------------------------------------------------------------------------------------ Runge-Kutta-Chebyshev


@ti.kernel
def _rkc_stage(x: ti.types.ndarray(), x0: ti.types.ndarray(), y2: ti.types.ndarray(), fixed: ti.types.ndarray(),
               g: ti.types.ndarray(), k: ti.types.ndarray(), f0: ti.i32, fj: ti.i32, t: float, sign: float,
               c0: float, c1: float, c2: float, d0: float, d1: float, gamma: float, p: ti.types.ndarray(),
               phi: ti.types.ndarray(), origin: ti.types.ndarray(), x_ref: ti.types.ndarray(),
               phi_ref: ti.types.ndarray(), field: ti.template(), use_g: ti.template(), wall: ti.template(),
               evaluate: ti.template(), first: ti.template()):
    """RKC stage: k[fj] = F(Y_{j-1}) (Y_{j-1} = x), then Y_j = c0 Y_0 + c1 Y_{j-1} + c2 Y_{j-2} + d0 F_0 + d1 F(Y_{j-1}).

    x <- Y_j and y2 <- Y_{j-1} (y2 held Y_{j-2}). ``first``: x0 <- x and, with ``evaluate``, F_0 into k[f0].
    """
    for i in range(x.shape[0]):
        yj1 = _stage_point(x, x0, fixed, g, k, fj, i, t, sign, gamma, p, phi, origin, x_ref, phi_ref, field, use_g,
                           wall, evaluate, first)
        if fixed[i] == 0:
            yj2 = y2[i]
            if ti.static(first):
                yj2 = yj1
            x[i] = c0 * x0[i] + c1 * yj1 + c2 * yj2 + d0 * k[f0, i] + d1 * k[fj, i]
        y2[i] = yj1


@ti.kernel
def _rkc_finish(x: ti.types.ndarray(), x0: ti.types.ndarray(), fixed: ti.types.ndarray(), g: ti.types.ndarray(),
                k: ti.types.ndarray(), f0: ti.i32, fj: ti.i32, t: float, sign: float, dt: float, gamma: float,
                p: ti.types.ndarray(), phi: ti.types.ndarray(), origin: ti.types.ndarray(),
                x_ref: ti.types.ndarray(), phi_ref: ti.types.ndarray(), field: ti.template(), use_g: ti.template(),
                wall: ti.template()) -> float:
    """k[fj] = F(y_{n+1}) (y_{n+1} = x); returns RKC's error estimate
    max_i |0.8 (y_n - y_{n+1}) + 0.4 dt (F(y_n) + F(y_{n+1}))|."""
    err = 0.0
    for i in range(x.shape[0]):
        y = x[i]
        f = f_node(i, y, fixed[i], g[i], t, sign, gamma, p, phi, origin, x_ref, phi_ref, field, use_g, wall)
        k[fj, i] = f
        if fixed[i] == 0:
            ti.atomic_max(err, (0.8 * (x0[i] - y) + 0.4 * dt * (k[f0, i] + f)).norm())
    return err


@functools.lru_cache(maxsize=None)
def _rkc_coefficients(s: int) -> itg.RKCCoefficients:
    return itg.rkc_coefficients(s)


class RKC:
    """Damped Runge-Kutta-Chebyshev (Sommeijer, Shampine, Verwer 1997) with as many stages as dt * rho needs.

    The stages follow rho, re-estimated (warm-started) every SPECTRAL_EVERY steps; F_0 lives in one of two
    slots, swapped instead of copied.
    """

    stabilised = True     # any step: the stages follow rho
    control = ErrorControl(safety=0.8, order=3, grow=10.0, shrink=0.1)
    name = "rkc"
    slots = 2
    embedded = True

    def __init__(self, rhs, spectral, checks):
        self.rhs, self.spectral, self.checks = rhs, spectral, checks
        self.beta = float(_rkc_coefficients(itg.RKC_MAX_STAGES).beta)
        c = rhs.cloud
        self._y2 = ti.ndarray(ti.types.vector(c.dim, c.ti_real), shape=c.n)   # Y_{j-2}
        self._since = 0
        self._f0 = 0

    def step(self, state, t: float, dt: float) -> StepReport:
        rhs, c, sp = self.rhs, self.rhs.cloud, self.spectral
        if rhs.use_g and self._since >= SPECTRAL_EVERY:
            sp.rho = sp.estimate(3, t, state.sign, state.context)   # warm-started: a few iterations follow the drift
            self._since = 0
        self._since += 1
        rho_m = RHO_MARGIN * sp.rho
        try:
            ns = itg.rkc_stages(dt * rho_m)
        except ValueError:
            return StepReport(refused=f"rho grew to {sp.rho:.4g}; dt = {dt:.4g} needs more than "
                                      f"{itg.RKC_MAX_STAGES} RKC stages (bound {itg.rkc_max_step(rho_m):.4g})",
                              dt_limit=0.9 * itg.rkc_max_step(rho_m))
        co = _rkc_coefficients(ns)
        f0, fj = self._f0, 1 - self._f0
        sign = state.sign
        # Y_1 = Y_0 + mu_t_1 dt F_0 (F_0 evaluated here unless the last step left it)
        evaluate = not state.f0_valid
        if evaluate:
            rhs.prepare_point(state.context)
            state.evaluations += 1
        _rkc_stage(c.x, state.x0, self._y2, c.fixed, rhs.g, state.k, f0, f0, t, sign, 1.0, 0.0, 0.0,
                   co.mu_t[1] * dt, 0.0, *rhs.kernel_args, evaluate, True)
        state.f0_valid = True
        for j in range(2, ns + 1):
            rhs.prepare_point(state.context)
            state.evaluations += 1
            mu, nu = co.mu[j], co.nu[j]
            _rkc_stage(c.x, state.x0, self._y2, c.fixed, rhs.g, state.k, f0, fj, t + co.c[j - 1] * dt, sign,
                       1.0 - mu - nu, mu, nu, co.gamma_t[j] * dt, co.mu_t[j] * dt, *rhs.kernel_args, True, False)
        rhs.prepare_point(state.context)
        state.evaluations += 1
        err = _rkc_finish(c.x, state.x0, c.fixed, rhs.g, state.k, f0, fj, t + dt, sign, dt, *rhs.kernel_args)
        return StepReport(error=float(err), checks=self.checks(state), stages=ns)

    def state_dict(self) -> dict:
        """Which slot holds F_0 and the steps since rho was re-estimated (for a checkpoint)."""
        return {"f0": self._f0, "since": self._since}

    def load_state_dict(self, d: dict) -> None:
        self._f0, self._since = int(d["f0"]), int(d["since"])

    def accept(self, state) -> None:
        self._f0 = 1 - self._f0           # F(y_{n+1}) is the next step's F_0

    def reject(self, state) -> None:
        copy(state.cloud.x, state.x0)     # k[f0] still holds F(y_n)


STEPPERS = {**{name: functools.partial(ExplicitRK, tab) for name, tab in itg.TABLEAUX.items()}, "rkc": RKC}
