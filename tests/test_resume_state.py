"""A run continued from its own checkpoint state ends bitwise where the uninterrupted run ends: the adaptive
integrators (dopri5, rkc) and FIRE, in process (tests/test_checkpoints.py kills real processes for rk4 and
descent)."""

import copy

import numpy as np
import pytest

from taichi_sph.advect.advection import Advection
from taichi_sph.config import AdvectConfig, RelaxConfig
from taichi_sph.core.cloud import Cloud
from taichi_sph.core.layouts import make_cloud
from taichi_sph.operators import Operators
from taichi_sph.relax import relax_cloud


def _fresh(layout):
    c = Cloud(make_cloud(layout, 2, 400, [[0, 0], [1, 1]], layers=2, seed=0), kernel="wendland_c2", h_factor=1.2)
    c.rebuild()
    return c, Operators(c)


@pytest.mark.parametrize("integrator", ["dopri5", "rkc"])
def test_adaptive_advection_resumes_bitwise(integrator):
    cfg = AdvectConfig(t_end=0.6, gamma=0.05, integrator=integrator, dt="auto", tol=1e-6, frames_every=0.0,
                       velocity={"name": "taylor_green", "reverse_at": 0.3})
    c, ops = _fresh("cartesian")
    full = Advection(c, ops, cfg).run()
    saved = {}

    def checkpoint(t, step, state):
        if step >= 10 and not saved:
            saved["state"], saved["t"] = copy.deepcopy(state()), t

    c2, ops2 = _fresh("cartesian")
    Advection(c2, ops2, cfg).run(checkpoint=checkpoint)
    assert 0 < saved["t"] < cfg.t_end
    c3, ops3 = _fresh("cartesian")
    resumed = Advection(c3, ops3, cfg).run(resume=saved["state"])
    np.testing.assert_array_equal(c3.positions(), c.positions())
    assert resumed.steps == full.steps


def _relax_state_at(cfg, at: int) -> dict:
    """The checkpoint state a relaxation of the halton cloud saves at iteration ``at`` (the run stopped after it)."""
    saved = {}

    def checkpoint(it, step, state, force=False):
        if step == at and not saved:
            saved["state"] = copy.deepcopy(state())

    c, ops = _fresh("halton")
    relax_cloud(c, ops, cfg.model_copy(update={"max_iterations": at + 1}), checkpoint=checkpoint)
    return saved["state"]


def test_fire_resumes_bitwise():
    cfg = RelaxConfig(gradient="class", threshold=0.05, method="fire", max_iterations=400)
    c, ops = _fresh("halton")
    full = relax_cloud(c, ops, cfg)
    state = _relax_state_at(cfg, 40)
    c3, ops3 = _fresh("halton")
    resumed = relax_cloud(c3, ops3, cfg, resume=state)
    assert full.converged and resumed.iterations == full.iterations > 40
    np.testing.assert_array_equal(c3.positions(), c.positions())


@pytest.mark.parametrize("method", ["fire", "descent"])
def test_a_resumed_run_keeps_the_stiffness_estimate(monkeypatch, method):
    """The step of step: auto comes from the stiffness estimated at the start; a resumed run takes it from the
    checkpoint (an estimate at the resumed positions would give FIRE another dt_max, descent another alpha, and the
    runs would part once the step reaches its cap: seen on 4e4-node r1 runs)."""
    from taichi_sph.relax.problem import RelaxProblem

    cfg = RelaxConfig(gradient="class", threshold=0.05, method=method, max_iterations=400)
    c, ops = _fresh("halton")
    full = relax_cloud(c, ops, cfg)
    state = _relax_state_at(cfg, 20)

    def no_estimate(self, iterations):
        raise AssertionError("a resumed run estimated the stiffness again")

    monkeypatch.setattr(RelaxProblem, "step_stiffness", no_estimate)
    c3, ops3 = _fresh("halton")
    resumed = relax_cloud(c3, ops3, cfg, resume=state)
    assert resumed.stiffness == full.stiffness and resumed.step == full.step
    assert resumed.iterations == full.iterations and resumed.gradient_evaluations == full.gradient_evaluations
    np.testing.assert_array_equal(c3.positions(), c.positions())
