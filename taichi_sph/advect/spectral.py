"""The spectral radius rho of df/dx (eq. 23-24) by power iteration on finite-difference Jacobian products."""

import math

import numpy as np
import taichi as ti

from taichi_sph.core.device import copy, power_iteration, random_unit

RHO_MARGIN = 1.5          # rho grows from ~3.0 gamma/h^2 (lattice) to ~4.2 gamma/h^2 (measured on advected clouds)


class SpectralRadius:
    """Warm-started estimates of rho at cloud.x; each product is one rebuild and one grad*1.

    ``rho`` is the current estimate (set by the planner, the steppers and the monitor) and ``rho_max``
    the largest since :meth:`reset_max`; ``v`` the last iterate (where the fastest mode lives).
    """

    def __init__(self, rhs, seed: int = 0):
        c = rhs.cloud
        vec = ti.types.vector(c.dim, c.ti_real)
        self.rhs, self.seed = rhs, seed
        self.v = ti.ndarray(vec, shape=c.n)       # power-iteration vector (kept for warm restarts)
        self._xb = ti.ndarray(vec, shape=c.n)     # base point
        self._fb = ti.ndarray(vec, shape=c.n)     # f(base point)
        self._fp = ti.ndarray(vec, shape=c.n)     # f(base point + delta v)
        self._v_ready = False
        self.n_moving = int(np.count_nonzero(c.moving))
        self.evaluations = 0
        self._rho = 0.0
        self.rho_max = 0.0

    @property
    def rho(self) -> float:
        return self._rho

    @rho.setter
    def rho(self, value: float) -> None:
        self._rho = value
        self.rho_max = max(self.rho_max, value)

    def state_dict(self) -> dict:
        """The estimator's state for a checkpoint: the iterate (a warm start) and the estimates."""
        return {"arrays": {"v": self.v.to_numpy()},
                "meta": {"v_ready": self._v_ready, "rho": self._rho, "rho_max": self.rho_max,
                         "evaluations": self.evaluations}}

    def load_state_dict(self, d: dict) -> None:
        self.v.from_numpy(d["arrays"]["v"])
        m = d["meta"]
        self._v_ready, self._rho = bool(m["v_ready"]), float(m["rho"])
        self.rho_max, self.evaluations = float(m["rho_max"]), int(m["evaluations"])

    def reset_max(self) -> None:
        self.rho_max = self._rho

    def estimate(self, iterations: int, t: float = 0.0, sign: float = 1.0, context: str = "start") -> float:
        """rho at cloud.x: power iteration on J v = (f(x + delta v) - f(x)) / delta, warm-started.

        cloud.x is restored (and its neighbour list rebuilt). The start vector is random (seeded) the first
        time, the last iterate afterwards. Without the ALE term: the velocity's scale. ``context`` names the
        point in errors.
        """
        rhs, c = self.rhs, self.rhs.cloud
        if not rhs.use_g:
            return rhs.gradient_scale()
        copy(self._xb, c.x)
        rhs.evaluate(self._fb, t, sign, context)
        if not self._v_ready:
            self.v.from_numpy(random_unit(c.n, c.dim, c.moving, self.seed, c.real))
            self._v_ready = True
        eps = math.sqrt(float(np.finfo(c.real).eps))
        delta = eps * c.dx * math.sqrt(self.n_moving)   # |v| = 1: node displacements ~ eps^(1/2) dx
        counted = [1]

        def evaluate():
            counted[0] += 1
            rhs.evaluate(self._fp, t, sign, context)

        est = power_iteration(c.x, self._xb, self.v, self._fp, self._fb, c.fixed, delta, evaluate,
                              max(1, iterations), divide=True)
        rho = est.last
        if est.broke:
            self._v_ready = False
            rho = rhs.gradient_scale()
        copy(c.x, self._xb)
        c.rebuild()
        self.evaluations += counted[0]
        return float(rho)
