"""r1's class prelude (docs/relax.md, "The class prelude of r1"): class relaxed to the same threshold first, then r1
from there (opt-in, relax.prelude: class); what the result reports, and a resumed run in either stage ending bitwise
where the uninterrupted one ends."""

import copy

import numpy as np
import pytest
from pydantic import ValidationError

from taichi_sph import reference
from taichi_sph.config import RelaxConfig
from taichi_sph.core.cloud import Cloud
from taichi_sph.core.layouts import make_cloud
from taichi_sph.operators import Operators
from taichi_sph.relax import relax_cloud
from taichi_sph.relax.relaxation import choose_prelude

CONFIG = RelaxConfig(gradient="r1", threshold=0.5, method="fire", prelude="class")


def _fresh():
    c = Cloud(make_cloud("halton", 2, 900, [[0, 0], [1, 1]], layers=3, seed=0), kernel="wendland_c2", h_factor=1.2)
    c.rebuild()
    return c, Operators(c)


@pytest.mark.parametrize("settings, expected", [
    ({"method": "auto"}, None),                       # opt-in: auto never adds it (its clouds lose accuracy at 9e4)
    ({"method": "active"}, None),
    ({"method": "fire", "prelude": "class"}, "class"),
    ({"method": "auto", "prelude": "class"}, "class"),
    ({"method": "auto", "prelude": "none"}, None),
])
def test_when_the_prelude_runs(settings, expected):
    config = RelaxConfig(**{"gradient": "r1", "threshold": 0.3, **settings})
    assert choose_prelude(config) == expected


def test_a_prelude_of_class_needs_r1():
    with pytest.raises(ValidationError, match="relax.prelude"):
        RelaxConfig(gradient="class", threshold=0.3, prelude="class")


def test_the_result_is_r1s_after_the_prelude():
    c, ops = _fresh()
    raw = c.positions()
    fixed = c.arrays.fixed
    res = relax_cloud(c, ops, CONFIG)
    x = c.positions()
    pre = res.details["prelude"]
    assert pre["gradient"] == "class" and pre["converged"] and pre["final"]["max"] <= CONFIG.threshold
    assert res.converged and res.history[-1][0] == res.iterations
    assert 0 < pre["iterations"] < res.iterations
    np.testing.assert_array_equal(x[fixed], raw[fixed])                       # fixed nodes bit for bit
    # the r1 Stokes default of the raw and of the relaxed cloud, from the independent NumPy reference
    s_raw = np.linalg.norm(reference.stokes_default(raw, c.arrays.volume, "r1", "wendland_c2", c.h), axis=1)[~fixed]
    s_end = np.linalg.norm(reference.stokes_default(x, c.arrays.volume, "r1", "wendland_c2", c.h), axis=1)[~fixed]
    assert res.initial["max"] == pytest.approx(s_raw.max(), rel=1e-10)
    assert res.history[0][:4] == [0, res.initial["mean"], res.initial["rms"], res.initial["max"]]
    assert res.history[1][0] == pre["iterations"]                            # r1's rows go on from the prelude's
    assert s_end.max() <= CONFIG.threshold and res.final["max"] == pytest.approx(s_end.max(), rel=1e-10)
    # the prelude did most of the moving: r1 alone from the raw cloud needs more of its own iterations
    c2, ops2 = _fresh()
    alone = relax_cloud(c2, ops2, CONFIG.model_copy(update={"prelude": "none"}))
    assert alone.converged and alone.iterations > res.iterations - pre["iterations"]


@pytest.mark.parametrize("stage", ["prelude", "main"])
def test_a_run_resumed_in_either_stage_ends_bitwise(stage):
    c, ops = _fresh()
    full = relax_cloud(c, ops, CONFIG)
    at = 5 if stage == "prelude" else full.details["prelude"]["iterations"] + 5
    saved = {}

    def checkpoint(it, step, state, force=False):
        if step == at and not saved:
            saved["state"] = copy.deepcopy(state())

    c2, ops2 = _fresh()
    relax_cloud(c2, ops2, CONFIG, checkpoint=checkpoint)
    assert saved["state"]["meta"]["stage"] == stage
    c3, ops3 = _fresh()
    resumed = relax_cloud(c3, ops3, CONFIG, resume=saved["state"])
    np.testing.assert_array_equal(c3.positions(), c.positions())
    assert resumed.iterations == full.iterations and resumed.history == full.history
    assert resumed.details["prelude"]["iterations"] == full.details["prelude"]["iterations"]


def test_max_iterations_counts_both_stages():
    c, ops = _fresh()
    full = relax_cloud(c, ops, CONFIG)
    cap = full.details["prelude"]["iterations"] + 3
    c2, ops2 = _fresh()
    capped = relax_cloud(c2, ops2, CONFIG.model_copy(update={"max_iterations": cap}))
    assert capped.iterations == cap and not capped.converged and "max_iterations" in capped.message
