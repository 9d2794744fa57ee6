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


FAR = 10_000.0   # a box this far from the origin is held on the device less an offset (tests/test_offset.py)


def _fresh(layout, lo: float = 0.0):
    box = [[lo, lo], [lo + 1, lo + 1]]
    c = Cloud(make_cloud(layout, 2, 400, box, layers=2, seed=0), kernel="wendland_c2", h_factor=1.2)
    c.rebuild()
    return c, Operators(c)


def _old_checkpoint_converts(state: dict, keys, layout: str, resume, final: np.ndarray) -> None:
    """A checkpoint as the code before device offsets wrote it (positions in the cloud's coordinates, no offset) is
    taken back exactly to those positions (Sterbenz), and the run resumed from it ends where the uninterrupted one
    does up to the rounding of those positions to the grid of |x| = 10^4 (about 2e-12)."""
    c, ops = _fresh(layout, FAR)
    old = copy.deepcopy(state)
    for k in keys:
        old["arrays"][k] = c.to_host(state["arrays"][k])
        np.testing.assert_array_equal(c.to_host(c.rebase(old["arrays"][k], None)), old["arrays"][k])
    del old["meta"]["offset"]
    resume(c, ops, old)
    assert np.abs(c.positions() - final).max() < 1e-9


@pytest.mark.parametrize("integrator, lo", [("dopri5", 0.0), ("rkc", 0.0), ("dopri5", FAR)])
def test_adaptive_advection_resumes_bitwise(integrator, lo):
    cfg = AdvectConfig(t_end=0.6, gamma=0.05, integrator=integrator, dt="auto", tol=1e-6, frames_every=0.0,
                       velocity={"name": "taylor_green", "reverse_at": 0.3})
    c, ops = _fresh("cartesian", lo)
    full = Advection(c, ops, cfg).run()
    saved = {}

    def checkpoint(t, step, state, force=False):
        if step >= 10 and not saved:
            saved["state"], saved["t"] = copy.deepcopy(state()), t

    c2, ops2 = _fresh("cartesian", lo)
    Advection(c2, ops2, cfg).run(checkpoint=checkpoint)
    assert 0 < saved["t"] < cfg.t_end
    c3, ops3 = _fresh("cartesian", lo)
    assert (c3.offset != 0).all() == (lo != 0)
    resumed = Advection(c3, ops3, cfg).run(resume=saved["state"])
    np.testing.assert_array_equal(c3.positions(), c.positions())
    assert resumed.steps == full.steps
    if lo:
        _old_checkpoint_converts(saved["state"], ("x", "x0"), "cartesian",
                                 lambda c4, ops4, st: Advection(c4, ops4, cfg).run(resume=st), c.positions())


def _relax_state_at(cfg, at: int, lo: float = 0.0) -> dict:
    """The checkpoint state a relaxation of the halton cloud saves at iteration ``at`` (the run stopped after it)."""
    saved = {}

    def checkpoint(it, step, state, force=False):
        if step == at and not saved:
            saved["state"] = copy.deepcopy(state())

    c, ops = _fresh("halton", lo)
    relax_cloud(c, ops, cfg.model_copy(update={"max_iterations": at + 1}), checkpoint=checkpoint)
    return saved["state"]


@pytest.mark.parametrize("lo", [0.0, FAR])
def test_fire_resumes_bitwise(lo):
    cfg = RelaxConfig(gradient="class", threshold=0.05, method="fire", max_iterations=400)
    c, ops = _fresh("halton", lo)
    full = relax_cloud(c, ops, cfg)
    state = _relax_state_at(cfg, 40, lo)
    c3, ops3 = _fresh("halton", lo)
    resumed = relax_cloud(c3, ops3, cfg, resume=state)
    assert full.converged and resumed.iterations == full.iterations > 40
    np.testing.assert_array_equal(c3.positions(), c.positions())
    if lo:
        _old_checkpoint_converts(state, ("x", "x_build"), "halton",
                                 lambda c4, ops4, st: relax_cloud(c4, ops4, cfg, resume=st), c.positions())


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
