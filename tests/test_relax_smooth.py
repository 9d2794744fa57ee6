"""The smooth correction after r1's class prelude (docs/relax.md, "The smooth correction"): the modes' algebra, the
linear response it relies on, and the contracts of the stage (threshold, fixed nodes, max_move, resume)."""

import copy
import json

import numpy as np
import pytest

from taichi_sph.config import RelaxConfig
from taichi_sph.core.cloud import Cloud
from taichi_sph.core.layouts import CloudArrays, make_cloud
from taichi_sph.operators import Operators
from taichi_sph.operators.gradients import smooth_part
from taichi_sph.relax import relax_cloud
from taichi_sph.relax.smooth import smooth_correction


def _grad_phi(x, box, k):
    """∇φ for φ = Π_a cos(k_a π u_a) on the box, and |k|² (in the box's units)."""
    box = np.asarray(box, float)
    lo, length = box[0], box[1] - box[0]
    u = (x - lo) / length
    waves = np.pi * np.asarray(k) / length
    cos, sin = np.cos(waves * (x - lo)), np.sin(waves * (x - lo))
    g = np.empty_like(x)
    for a in range(x.shape[1]):
        g[:, a] = -waves[a] * sin[:, a] * np.prod(np.delete(cos, a, axis=1), axis=1)
    assert np.all(u >= 0)
    return g, float(np.sum(waves ** 2))


@pytest.mark.parametrize("dim, m, k", [(2, 32, (2, 3)), (2, 20, (1, 0)), (3, 12, (1, 2, 1))])
def test_a_single_modes_response_is_undone_exactly(dim, m, k):
    """On cell centres with equal volumes the modes are orthogonal (DCT/DST on midpoints): a defect that is the
    response |k|² ∇φ_k of the displacement ∇φ_k gives back −∇φ_k, to round-off, on any box."""
    box = np.array([[0.5] * dim, [0.5 + 2.0 * (a + 1) for a in range(dim)]])
    axes = [box[0, a] + (np.arange(m) + 0.5) * (box[1, a] - box[0, a]) / m for a in range(dim)]
    x = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, dim)
    volume = np.full(len(x), np.prod(box[1] - box[0]) / len(x))
    moving = np.ones(len(x), bool)
    g_phi, k2 = _grad_phi(x, box, k)
    delta = smooth_correction(x, 0.01 * k2 * g_phi, volume, moving, box)
    np.testing.assert_allclose(delta, -0.01 * g_phi, atol=1e-12 * np.abs(g_phi).max())


@pytest.mark.parametrize("gradient", ["class", "r1"])
def test_a_smooth_compression_of_a_lattice_is_undone(gradient):
    """The linear response the correction assumes (−∇(div δ) for class, and for r1 at long wavelengths): a lattice
    displaced by a small ∇φ comes back towards the lattice, the displacement's mode removed to within 25 %."""
    base = make_cloud("cartesian", 2, 64 * 64, [[0, 0], [1, 1]], layers=3)
    moving = ~base.fixed
    x = base.x.copy()
    g_phi, _ = _grad_phi(x[moving], base.domain, (1, 2))
    shift = 0.2 * (1.0 / 64) * g_phi / np.abs(g_phi).max()       # at most 0.2 dx
    x[moving] += shift
    cloud = Cloud(CloudArrays(x=x, volume=base.volume, fixed=base.fixed, domain=base.domain, layout="file"))
    cloud.rebuild()
    delta = smooth_correction(x, Operators(cloud).stokes_default(gradient), base.volume, moving, base.domain)
    along = float(np.sum(delta * shift) / np.sum(shift * shift))
    assert -1.25 < along < -0.75, along


def _fresh():
    c = Cloud(make_cloud("halton", 2, 2500, [[0, 0], [1, 1]], layers=2, seed=1))
    c.rebuild()
    return c, Operators(c)


CONFIG = RelaxConfig(gradient="r1", threshold=0.3, method="active", prelude="class")


@pytest.fixture(scope="module")
def small_clouds_corrected():
    """The correction on 2500 nodes (it applies from 30 000 in 2D: smooth.applies), for the contracts' tests."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("taichi_sph.relax.smooth.MIN_PER_AXIS", 0.0)
        yield


@pytest.fixture(scope="module")
def corrected(small_clouds_corrected):
    c, ops = _fresh()
    raw = c.positions()
    return raw, c, ops, relax_cloud(c, ops, CONFIG)


def test_the_correction_applies_from_30000_moving_nodes_in_2d():
    from taichi_sph.relax.smooth import applies

    assert not applies(29_999, 2) and applies(30_000, 2)
    assert not applies(10 ** 6, 3) and applies(6 * 10 ** 6, 3)          # about the same nodes per axis in 3D
    c, ops = _fresh()
    res = relax_cloud(c, ops, CONFIG)
    assert res.details["smooth"] == {"applied": False, "reason": "fewer than 173^2 moving nodes"}


def test_the_correction_keeps_the_contracts_and_lowers_the_smooth_part(corrected):
    raw, c, ops, res = corrected
    info = res.details["smooth"]
    x = c.positions()
    fixed = c.arrays.fixed
    np.testing.assert_array_equal(x[fixed], raw[fixed])                     # fixed nodes bit for bit
    assert info["applied"] and res.converged and res.final["max"] <= CONFIG.threshold
    g = ops.stokes_default("r1")
    assert info["smooth_after"] == pytest.approx(smooth_part(g, x, ~fixed, c.arrays.domain), rel=1e-12)
    # what the modes still hold: the displacement a second correction would make, against the first one's (at this
    # size the block means are mostly node-scale noise, so smooth_part itself falls only a little)
    again = smooth_correction(x, g, c.arrays.volume, ~fixed, c.arrays.domain)
    assert np.sqrt((again ** 2).sum(axis=1).max()) / c.dx < 0.5 * info["displacement"]
    assert info["smooth_after"] < info["smooth_before"]
    assert 0 < info["displacement"] <= CONFIG.max_move                     # max_move holds for the correction too
    assert res.history[-1][0] == res.iterations and "smooth correction" in res.message
    assert res.iterations == (res.details["prelude"]["iterations"] + info["iterations"]
                              + int(res.message.split("r1's ")[1].split()[0]))


def test_a_run_resumed_in_the_smooth_stage_ends_bitwise(corrected, small_clouds_corrected):
    _, c, _, full = corrected
    saved = {}

    def checkpoint(it, step, state, force=False):
        st = state()
        if st["meta"].get("stage") == "smooth" and not saved:   # through JSON, as the run folder's checkpoint file
            saved["state"] = {"arrays": copy.deepcopy(st["arrays"]), "meta": json.loads(json.dumps(st["meta"]))}

    c2, ops2 = _fresh()
    relax_cloud(c2, ops2, CONFIG, checkpoint=checkpoint)
    assert saved, "no checkpoint of the smooth stage"
    c3, ops3 = _fresh()
    stages = set()
    resumed = relax_cloud(c3, ops3, CONFIG, resume=saved["state"],
                          checkpoint=lambda it, step, state, force=False: stages.add(state()["meta"]["stage"]))
    np.testing.assert_array_equal(c3.positions(), c.positions())
    assert resumed.iterations == full.iterations and resumed.history == full.history
    assert resumed.details["smooth"] == full.details["smooth"]
    assert stages <= {"smooth"}                                            # the earlier stages are not run again


def test_no_correction_without_the_prelude_or_on_a_non_box_domain(small_clouds_corrected):
    from taichi_sph.app.scene import parse_scene
    from taichi_sph.core.build import build_cloud

    c, ops = _fresh()
    res = relax_cloud(c, ops, CONFIG.model_copy(update={"prelude": "none"}))
    assert "smooth" not in res.details
    scene = parse_scene({"cloud": {"layout": "halton", "n": 900, "boundary_layers": "auto",
                                   "domain": {"disc": {"centre": [0.5, 0.5], "radius": 0.5}}},
                         "diffusion": {"gradient": "r1"}})
    disc = Cloud(build_cloud(scene.cloud, scene.dim, scene.kernel, scene.gradients_used(), scene.runtime.seed))
    disc.rebuild()
    res = relax_cloud(disc, Operators(disc), CONFIG.model_copy(update={"threshold": 1.0}))
    assert res.converged and res.details["smooth"] == {"applied": False, "reason": "not a box domain"}
