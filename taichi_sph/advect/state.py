"""The changing state of an advection: positions, the step's start, the stage slots, time and bookkeeping."""

import taichi as ti

from taichi_sph.core.device import copy


class AdvectState:
    """``cloud.x`` holds the point being evaluated (a stage, or the step's end); ``x0`` the step's start;
    ``x_start`` the initial positions; ``k`` (slots, N) the stage derivatives.

    ``sign``: the velocity's sign on the current segment; ``f0_valid``: the stepper's F_0 slot holds f at
    the step's start (first same as last); ``context``: "step n, t = ..." for errors raised mid-step.
    """

    def __init__(self, cloud, slots: int):
        vec = ti.types.vector(cloud.dim, cloud.ti_real)
        self.cloud = cloud
        self.k = ti.ndarray(vec, shape=(slots, cloud.n))
        self.x0 = ti.ndarray(vec, shape=cloud.n)
        self.x_start = ti.ndarray(vec, shape=cloud.n)
        copy(self.x_start, cloud.x)
        self.sign = 1.0
        self.f0_valid = False
        self.context = "start"
        self.evaluations = 0    # right-hand sides taken by the stepper

    def restart(self) -> None:
        """A run from t = 0 at the cloud's present positions (an Advection may run again)."""
        copy(self.x_start, self.cloud.x)
        self.sign, self.f0_valid, self.context, self.evaluations = 1.0, False, "start", 0

    @property
    def x(self):
        return self.cloud.x
