"""relax.method: auto (the default): which method it runs, that it runs exactly that method, what metrics.json says;
and the study relax_methods (each method's diffusion error against FIRE's)."""

import json
import math

import numpy as np
import pytest

from taichi_sph.config import AUTO_ACTIVE_MIN, RelaxConfig, choose_method
from taichi_sph.core.cloud import Cloud
from taichi_sph.core.layouts import make_cloud
from taichi_sph.operators.gradients import Operators
from taichi_sph.relax import relax_cloud
from taichi_sph.studies.relax_methods import compare


def test_auto_is_the_default():
    assert RelaxConfig().method == "auto"


@pytest.mark.parametrize("settings, n, dim, expected", [
    ({}, AUTO_ACTIVE_MIN[2]["class"], 2, "active"),
    ({}, AUTO_ACTIVE_MIN[2]["class"] - 1, 2, "fire"),
    ({"gradient": "r1"}, AUTO_ACTIVE_MIN[2]["r1"] - 1, 2, "fire"),
    ({"gradient": "r1"}, AUTO_ACTIVE_MIN[2]["r1"], 2, "active"),
    ({}, 10**7, 3, "fire"),                                     # in 3D FIRE is the faster for every gradient
    ({"gradient": "r0"}, 10**7, 3, "fire"),
    ({"gradient": "r1"}, 10**7, 3, "fire"),
    ({"norm": "rms"}, 10**7, 2, "fire"),                        # the active set needs a max-norm threshold
    ({"threshold": 0.0}, 10**7, 2, "fire"),                     # no node is ever below a zero threshold
    ({"method": "descent"}, 10**7, 2, "descent"),
    ({"method": "active"}, 10, 2, "active"),
])
def test_choose_method(settings, n, dim, expected):
    assert choose_method(RelaxConfig(**settings), n, dim) == expected
    if expected == "active" and "method" not in settings:   # on a GPU auto runs FIRE (active's upkeep is serial)
        assert choose_method(RelaxConfig(**settings), n, dim, "cuda") == "fire"


@pytest.mark.parametrize("gradient, start, asked, expected", [
    ("r1", "lattice", None, 2.0), ("class", "lattice", None, None), ("r0", "lattice", None, None),
    ("r1", "given", None, None), ("r1", "given", 2.5, 2.5), ("class", "lattice", 0.7, 0.7)])
def test_active_moves_the_whole_cloud_to_max_2_after_the_lattice_start_for_r1(gradient, start, asked, expected):
    from taichi_sph.config import whole_until

    config = RelaxConfig(gradient=gradient, threshold=0.3, active_whole_until=asked)
    assert whole_until(config, start) == expected


def _rows(method, factor, order, ns=(400, 1600, 6400), threshold=0.5):
    """Synthetic convergence rows: error_l2 = factor * dx^order."""
    rows = []
    for n in ns:
        dx = 1.0 / math.sqrt(n)
        rows.append({"laplacian": "weak", "gradient": "r1", "threshold": threshold, "n": n, "dx": dx,
                     "error_l2": factor * dx ** order, "relax_time": 1.0, "method": method})
    return rows


def test_compare_gives_the_error_ratio_and_the_order_difference():
    """error = 1.2 dx^2.3 against dx^2 on the same N: ratios 1.2 dx^0.3, geometric mean 1.2 (gmean dx)^0.3,
    orders 2.3 and 2.0."""
    (e,) = compare({"fire": _rows("fire", 1.0, 2.0), "active": _rows("active", 1.2, 2.3)})
    dxs = [1.0 / math.sqrt(n) for n in (400, 1600, 6400)]
    gm_dx = math.exp(sum(map(math.log, dxs)) / 3)
    assert (e["method"], e["reference"], e["n"]) == ("active", "fire", [400, 1600, 6400])
    assert e["error_ratio_gmean"] == pytest.approx(1.2 * gm_dx ** 0.3, rel=1e-12)
    assert e["order"] == pytest.approx(2.3, abs=1e-12) and e["order_reference"] == pytest.approx(2.0, abs=1e-12)
    assert e["order_difference"] == pytest.approx(0.3, abs=1e-12)
    assert e["within"] is False and e["no_worse"] is True   # 0.40 of the error at a higher order: no loss
    for factor, order, no_worse in ((1.12, 2.0, False), (1.08, 2.0, True), (0.5, 1.8, False), (0.5, 1.9, True)):
        (e,) = compare({"fire": _rows("fire", 1.0, 2.0), "m": _rows("m", factor, order)})
        assert e["no_worse"] is no_worse, (factor, order)


def test_without_fire_the_reference_is_the_sweep_s_first_method_and_auto_is_its_own():
    """A hostile user's finds: without fire the reference was the alphabetically first method (active before
    descent, every ratio inverted against the docstring's "first method of the sweep"), and auto's runs were filed
    under the method it picked, so that fire's cells held every N twice."""
    from taichi_sph.studies.relax_methods import _by_method

    (e,) = compare({"descent": _rows("descent", 1.0, 2.0), "active": _rows("active", 1.2, 2.0)})
    assert (e["method"], e["reference"]) == ("active", "descent")
    runs = []
    for asked, ran in (("auto", "fire"), ("fire", "fire")):
        for r in _rows(ran, 1.0, 2.0):
            runs.append({"status": "ok", "params": {}, "cloud": {"n_interior": r["n"], "dx": r["dx"]},
                         "relax": {"threshold": 0.5, "method": ran, "method_requested": asked, "gradient": "r1"},
                         "diffusion": {"laplacian": "weak", "gradient": "r1", "error_l2": r["error_l2"],
                                       "error_max": r["error_l2"]}})
    by = _by_method(runs)
    assert list(by) == ["auto", "fire"] and [len(v) for v in by.values()] == [3, 3]
    assert {r["method_ran"] for r in by["auto"]} == {"fire"} and {r["method"] for r in by["auto"]} == {"auto"}


def test_runs_from_the_lattice_start_are_their_own_method_in_the_study():
    """relax.start: lattice (the run's relax.details.start) is filed as <method>_lattice, compared with the method
    from the given cloud: a sweep over relax.start alone compares the two starts."""
    from taichi_sph.studies.relax_methods import LATTICE_SUFFIX, _by_method

    runs = []
    for start, scale in (("given", 1.0), ("lattice", 0.5), ("recorded", 0.5)):
        for r in _rows("fire", scale, 2.0):
            relax = {"threshold": 0.3, "method": "fire", "gradient": "r1", "details": {}}
            if start == "lattice":   # a record from before relax.start was written
                relax["details"] = {"start": {"lattice": "hexagonal"}}
            elif start == "recorded":   # as relax.start: auto records a lattice start it chose
                relax.update(method="active", method_requested="auto", start="lattice", start_requested="auto",
                             details={"start": {"lattice": "hexagonal"}})
            else:
                relax.update(start="given", start_requested="auto")
            runs.append({"status": "ok", "params": {}, "cloud": {"n_interior": r["n"], "dx": r["dx"]}, "relax": relax,
                         "diffusion": {"laplacian": "weak", "gradient": "r1", "error_l2": r["error_l2"],
                                       "error_max": r["error_l2"]}})
    by = _by_method(runs)
    assert list(by) == ["fire", "fire" + LATTICE_SUFFIX, "auto" + LATTICE_SUFFIX]
    auto, e = compare(by)   # methods in sorted order
    assert (e["method"], e["reference"]) == ("fire_lattice", "fire") and auto["method"] == "auto_lattice"
    assert e["error_ratio_gmean"] == pytest.approx(0.5, rel=1e-12) and not e["within"] and e["no_worse"]


def test_compare_accepts_equal_results_and_pairs_only_common_sizes():
    (e,) = compare({"fire": _rows("fire", 1.0, 2.0), "active": _rows("active", 1.05, 2.0, ns=(400, 1600))})
    assert e["n"] == [400, 1600] and e["error_ratio_gmean"] == pytest.approx(1.05, rel=1e-12)
    assert e["order_difference"] == pytest.approx(0.0, abs=1e-12) and e["within"] is True


@pytest.mark.parametrize("gradient, fraction, rings, n", [("class", 1.0, 1, 900), ("r1", 0.2, 0, 2500)])
def test_the_default_active_fraction_and_rings_are_the_gradients(gradient, fraction, rings, n):
    """active_fraction and active_rings: null run the documented per-gradient values, bit for bit; others differ
    (r1 on a cloud whose sets are not the whole cloud throughout, where rings change them)."""
    runs = {}
    for f, r in ((None, None), (fraction, rings), (0.6, None), (None, rings + 1)):
        arrays = make_cloud("halton", 2, n, [[0.0, 0.0], [1.0, 1.0]], layers=2)
        cloud = Cloud(arrays)
        cloud.rebuild()
        relax_cloud(cloud, Operators(cloud), RelaxConfig(gradient=gradient, threshold=0.5, method="active",
                                                         active_fraction=f, active_rings=r), track_functional=False)
        runs[f, r] = cloud.x.to_numpy()
    assert np.array_equal(runs[None, None], runs[fraction, rings])
    assert not np.array_equal(runs[None, None], runs[0.6, None])
    assert not np.array_equal(runs[None, None], runs[None, rings + 1])


def test_r1s_default_level_is_capped():
    """r1's default level is 0.2 x threshold up to active.LEVEL_MAX (0.1): at threshold 1 the default runs as
    active_fraction 0.1, bit for bit, and not as 0.2."""
    runs = {}
    for f in (None, 0.1, 0.2):   # 4900 nodes: the smallest Halton cloud whose sets are not the whole cloud at the end
        cloud = Cloud(make_cloud("halton", 2, 4900, [[0.0, 0.0], [1.0, 1.0]], layers=2))
        cloud.rebuild()
        relax_cloud(cloud, Operators(cloud), RelaxConfig(gradient="r1", threshold=1.0, method="active",
                                                         active_fraction=f), track_functional=False)
        runs[f] = cloud.x.to_numpy()
    assert np.array_equal(runs[None], runs[0.1]) and not np.array_equal(runs[None], runs[0.2])


def test_the_relax_methods_study_end_to_end_and_resumable(tmp_path):
    """A small sweep of the study: its comparison pairs active with FIRE on the same clouds (the error ratio is the
    ratio of the two runs' errors), its files are counted as run outputs: --resume over the finished folder
    reuses every run and succeeds."""
    from taichi_sph.app.cli import main

    scene = tmp_path / "m.yaml"
    scene.write_text("name: m\ncloud: {layout: halton, n: 400, boundary_layers: 2}\n"
                     "relax: {gradient: r1, threshold: 1.0}\ndiffusion: {gradient: r1}\n"
                     "sweep: {relax.method: [fire, active], cloud.n: [300, 600]}\nstudy: relax_methods\n"
                     "outputs: {image: false, plots: true}\n")
    out = tmp_path / "o"
    assert main(["run", str(scene), "--out", str(out), "--arch", "cpu", "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    (e,) = metrics["study"]["comparison"]
    runs = {(r["params"]["relax.method"], r["params"]["cloud.n"]): r for r in metrics["runs"]}
    errs = {k: json.loads((out / r["folder"] / "metrics.json").read_text())["diffusion"]["error_l2"]
            for k, r in runs.items()}
    ratios = [errs[("active", n)] / errs[("fire", n)] for n in (300, 600)]
    assert e["error_ratio_gmean"] == pytest.approx(math.sqrt(ratios[0] * ratios[1]), rel=1e-12)
    assert (out / "relax_methods.csv").is_file() and (out / "plots" / "active_diffusion_error_dx_weak_r1.png").is_file()
    assert main(["run", str(scene), "--out", str(out), "--arch", "cpu", "--quiet", "--resume"]) == 0


def test_active_in_3d_reaches_the_threshold_by_the_reference_and_keeps_fixed_nodes():
    from taichi_sph import reference

    arrays = make_cloud("halton", 3, 1500, [[0.0] * 3, [1.0] * 3], layers=2)
    cloud = Cloud(arrays)
    cloud.rebuild()
    x0 = cloud.x.to_numpy()
    for gradient in ("class", "r1"):
        res = relax_cloud(cloud, Operators(cloud), RelaxConfig(gradient=gradient, threshold=0.5, method="active"),
                          track_functional=False)
        x = cloud.x.to_numpy()
        s = np.linalg.norm(reference.stokes_default(x, arrays.volume, gradient, "wendland_c2", cloud.h), axis=1)
        assert res.converged and s[~arrays.fixed].max() <= 0.5
        assert res.final["max"] == pytest.approx(s[~arrays.fixed].max(), rel=1e-10)
        assert np.array_equal(x[arrays.fixed], x0[arrays.fixed])
        assert np.all((x[~arrays.fixed] >= 0.0) & (x[~arrays.fixed] <= 1.0))   # moving nodes in the box


def test_active_keeps_nodes_in_a_disc_by_its_projection():
    """A non-box domain: every moving node stays inside the disc (the SDF projection, not the box clamp)."""
    from taichi_sph.app.scene import parse_scene
    from taichi_sph.core.build import build_cloud
    from taichi_sph.core.domains import Ball

    scene = parse_scene({"cloud": {"layout": "random", "n": 300, "boundary_layers": 2,
                                   "domain": {"disc": {"centre": [0.5, 0.5], "radius": 0.5}}}})
    arrays = build_cloud(scene.cloud, scene.dim, scene.kernel, scene.gradients_used(), scene.runtime.seed)
    cloud = Cloud(arrays)
    cloud.rebuild()
    ops = Operators(cloud)
    before = ops.stokes_stats("class")
    x0 = cloud.x.to_numpy()
    res = relax_cloud(cloud, ops, RelaxConfig(threshold=0.5, max_iterations=300, method="active"))
    x = cloud.x.to_numpy()
    assert Ball([0.5, 0.5], 0.5).phi(x[~arrays.fixed]).max() < 0
    assert np.array_equal(x[arrays.fixed], x0[arrays.fixed])
    assert res.final["max"] < 0.5 * before["max"]


def test_active_with_a_step_far_too_large_stops_finite():
    """dt_max = 1e6 h: FIRE's rules (restart, max_move) keep every node finite; the run ends with a message."""
    arrays = make_cloud("halton", 2, 400, [[0.0, 0.0], [1.0, 1.0]], layers=2)
    cloud = Cloud(arrays)
    cloud.rebuild()
    res = relax_cloud(cloud, Operators(cloud), RelaxConfig(threshold=1.0, method="active", step=1e6, max_move=0.5,
                                                           max_iterations=2000, patience=50), track_functional=False)
    assert np.all(np.isfinite(cloud.x.to_numpy())) and all(np.isfinite(v) for v in res.final.values())
    assert res.converged or (res.message.startswith("stagnated") and res.iterations < 2000)


@pytest.mark.parametrize("gradient", ["class", "r1"])
def test_r1_step_auto_has_a_floor(monkeypatch, gradient):
    """step: auto gives dt_max = FIRE_DT_MAX / sqrt(lambda); for r1 never below R1_DT_FLOOR h (a stiffness estimate
    as large as a 10^6-node cloud's would otherwise shrink it): here lambda is made 100 times the estimate."""
    from taichi_sph.relax import fire
    from taichi_sph.relax.problem import RelaxProblem

    estimate = RelaxProblem.step_stiffness
    monkeypatch.setattr(RelaxProblem, "step_stiffness", lambda self, it=20: 100.0 * estimate(self, it))
    arrays = make_cloud("halton", 2, 400, [[0, 0], [1, 1]], layers=2)
    cloud = Cloud(arrays)
    cloud.rebuild()
    res = relax_cloud(cloud, Operators(cloud), RelaxConfig(gradient=gradient, threshold=1.0, method="fire",
                                                           max_iterations=5), track_functional=False)
    lam = res.stiffness / cloud.h ** 2
    expected = fire.FIRE_DT_MAX / math.sqrt(lam) / cloud.h
    if gradient == "r1":
        assert expected < fire.R1_DT_FLOOR and res.step == pytest.approx(fire.R1_DT_FLOOR, rel=1e-12)
    else:
        assert res.step == pytest.approx(expected, rel=1e-12)
