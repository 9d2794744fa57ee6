"""Compatibility relaxation (section 2.6): descent on V, FIRE, domain and fixed nodes, the relax stage."""

import json
import time

import numpy as np
import pytest

from taichi_sph.core.cloud import Cloud
from taichi_sph.errors import RunError
from taichi_sph.core.kernels import SUPPORT
from taichi_sph.core.build import load_cloud
from taichi_sph.core.layouts import CloudArrays, auto_layers, make_cloud
from taichi_sph.operators.gradients import Operators
from taichi_sph.config import RelaxConfig
from taichi_sph.relax import RelaxProblem, relax_cloud

UNIT2 = [[0.0, 0.0], [1.0, 1.0]]


def _setup(arrays: CloudArrays):
    cloud = Cloud(arrays)
    cloud.rebuild()
    return cloud, Operators(cloud)


def _halton(n=400, dim=2, layers=2, seed=0):
    return make_cloud("halton", dim, n, [[0.0] * dim, [1.0] * dim], layers=layers, seed=seed)


@pytest.mark.parametrize("gradient", ["class", "r0"])
def test_descent_never_increases_functional(gradient):
    """Descent on V (eq. 19-20): V of every accepted iterate is <= the previous one, even from a too-large step."""
    cloud, ops = _setup(_halton())
    # step 2.0 is ~4x the linear stability bound 2/(lambda h^2) (lambda h^2 ~ 3.9 class, 7.8 r0): without the
    # backtracking V would grow; with it some trials must be rejected and V must still never increase
    res = relax_cloud(cloud, ops, RelaxConfig(gradient=gradient, threshold=0.5, method="descent", step=2.0,
                                           history_every=1))
    assert res.converged, res.message
    assert res.rejected > 0
    v = np.array([row[4] for row in res.history])
    assert len(v) == res.iterations + 1
    # V ~ 1.3 summed over ~1e4 pairs: its rounding is ~1e-15 V; 1e-13 V leaves room for summation order
    assert np.all(np.diff(v) <= 1e-13 * v[0]), np.diff(v).max()
    assert v[-1] < v[0] - 1e-3 * v[0]
    assert ops.functional() == pytest.approx(v[-1], rel=1e-12)   # the recorded V is that of the final cloud


@pytest.mark.parametrize("gradient", ["class", "r0", "r1"])
def test_stage_reaches_threshold_and_saved_cloud_agrees(gradient, tmp_path):
    """400 Halton nodes reach max-norm 0.5; metrics.json's final value is the Stokes default of the saved cloud."""
    from taichi_sph.app.runner import build_cloud, run_scene
    from taichi_sph.app.scene import parse_scene

    scene = parse_scene({"name": "r", "dim": 2, "runtime": {"arch": "cpu"},
                         "cloud": {"layout": "halton", "n": 400, "boundary_layers": 2},
                         "relax": {"gradient": gradient, "threshold": 0.5, "method": "descent"},
                         "outputs": {"image": False, "plots": False}})
    run_scene(scene, out=tmp_path / "run", quiet=True)
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())["relax"]
    assert metrics["converged"] and metrics["final"]["max"] <= 0.5
    assert metrics["initial"]["max"] > 10.0                  # Halton: a real relaxation took place
    assert metrics["history"][-1][3] == metrics["final"]["max"]
    path = tmp_path / "run" / metrics["cloud_file"]
    again = build_cloud(parse_scene({"dim": 2, "cloud": {"layout": "file", "path": str(path)}}))
    cloud, ops = _setup(again)
    stats = ops.stokes_stats(gradient)
    # a fresh neighbour list sums in another order: agreement to rounding (~1e-15 relative), 1e-10 to spare
    for key in ("mean", "rms", "max", "smooth"):
        assert stats[key] == pytest.approx(metrics["final"][key], rel=1e-10)
    # the smooth part (docs/conventions.md §2) of the raw cloud's defect, recomputed, and its bound by the RMS
    raw = build_cloud(scene)
    _, raw_ops = _setup(raw)
    assert metrics["initial"]["smooth"] == pytest.approx(raw_ops.stokes_stats(gradient)["smooth"], rel=1e-10)
    for when in ("initial", "final"):
        assert metrics[when]["smooth"] <= metrics[when]["rms"]


CARTESIAN_CASES = [("class", 2), ("r0", 2), ("r1", "auto")]


@pytest.mark.parametrize("method", ["descent", "fire"])
@pytest.mark.parametrize("gradient,layers", CARTESIAN_CASES)
def test_cartesian_cloud_is_a_fixed_point(gradient, layers, method):
    """A lattice is compatible: with threshold 0 the run stops at round-off (max |grad*1| h <= 1e-10) within its 30
    iterations, every node having moved by round-off only."""
    n = 400
    dx = 1.0 / 20
    if layers == "auto":
        layers = auto_layers(SUPPORT["wendland_c2"], 1.2 * dx, dx, [gradient])
    arrays = make_cloud("cartesian", 2, n, UNIT2, layers=layers)
    cloud, ops = _setup(arrays)
    x0 = cloud.positions()
    res = relax_cloud(cloud, ops, RelaxConfig(gradient=gradient, threshold=0.0, method=method, max_iterations=30))
    assert res.iterations <= 30 and not res.converged and res.message.startswith("round-off: max = ")
    # grad*1 on the lattice is ~1e-13 (rounding of ~20 terms of size 1/h ~ 17): moves are ~1e-15 dx;
    # 1e-11 dx is far below any real motion (a Halton node moves ~0.1-1 dx)
    assert np.abs(cloud.positions() - x0).max() <= 1e-11 * dx
    assert res.initial["max"] < 1e-11 and res.final["max"] < 1e-11


@pytest.mark.parametrize("method", ["descent", "fire"])
@pytest.mark.parametrize("gradient", ["class", "r1"])
def test_fixed_nodes_untouched_and_moving_nodes_stay_in_domain(gradient, method):
    """No boundary layers (nodes are pushed out of the box) and fixed nodes inside: the clamp and the fixed mask."""
    inner = make_cloud("halton", 2, 400, UNIT2, layers=0, seed=1)
    extra = 0.1 + 0.8 * make_cloud("halton", 2, 16, UNIT2, layers=0, seed=7).x   # 16 fixed nodes inside
    x = np.concatenate([inner.x, extra])
    fixed = np.concatenate([np.zeros(400, bool), np.ones(16, bool)])
    arrays = CloudArrays(x=x, volume=np.full(len(x), inner.volume[0]), fixed=fixed, domain=np.array(UNIT2))
    cloud, ops = _setup(arrays)
    res = relax_cloud(cloud, ops, RelaxConfig(gradient=gradient, threshold=0.0, method=method, max_iterations=150,
                                           max_move=0.3))
    out = cloud.positions()
    assert np.array_equal(out[fixed].view(np.int64), x[fixed].view(np.int64))    # bit for bit
    moving = out[~fixed]
    assert np.all(moving >= 0.0) and np.all(moving <= 1.0)
    # without layers V pushes edge nodes outwards: some end on the walls (the clamp did act)
    on_wall = np.any((moving == 0.0) | (moving == 1.0), axis=1)
    assert on_wall.sum() >= 5
    assert res.final["mean"] < res.initial["mean"]


def _timed(cloud_arrays, gradient, method, threshold, step="auto"):
    cloud, ops = _setup(cloud_arrays)
    t0 = time.perf_counter()
    res = relax_cloud(cloud, ops, RelaxConfig(gradient=gradient, threshold=threshold, method=method, step=step,
                                           history_every=1000))
    return res, time.perf_counter() - t0


def test_fire_beats_descent_at_its_largest_stable_step():
    """Same cloud, same threshold: FIRE needs fewer evaluations and less time than descent at 1.9/lambda_max."""
    arrays = _halton(2500)
    small = _halton(100)
    for method in ("descent", "fire"):   # compile every kernel first so that neither timing includes the JIT
        _timed(small, "class", method, 1.0)
    fire, t_fire = _timed(arrays, "class", "fire", 0.1)
    stiffness = fire.stiffness                       # lambda_max h^2 of this cloud (power iteration)
    # 2/lambda is the linear stability bound of x -= alpha h^2 grad*1; 1.9/lambda is just inside it
    descent, t_descent = _timed(arrays, "class", "descent", 0.1, step=1.9 / stiffness)
    assert fire.converged and descent.converged
    # measured: ~1000 descent iterations against ~250 for FIRE; the factor 2 asked here leaves room for chaos
    assert 2 * fire.gradient_evaluations < descent.gradient_evaluations
    assert t_fire < t_descent
    # and the step is indeed the largest usable one: 1.5 x larger, V rises and trials get rejected
    beyond, _ = _timed(arrays, "class", "descent", 0.1, step=2.9 / stiffness)
    assert beyond.rejected > 0


@pytest.mark.parametrize("gradient", ["class", "r1"])
def test_3d_cloud_relaxes(gradient):
    """512 Halton nodes in the unit cube: max-norm below 0.3 (from 5 / 15), fixed nodes bit for bit."""
    arrays = _halton(512, dim=3)
    cloud, ops = _setup(arrays)
    res = relax_cloud(cloud, ops, RelaxConfig(gradient=gradient, threshold=0.3, method="fire"))
    assert res.converged and res.final["max"] <= 0.3 and res.initial["max"] > 5.0
    out = cloud.positions()
    assert np.array_equal(out[arrays.fixed], arrays.x[arrays.fixed])
    assert np.all((out[~arrays.fixed] >= 0) & (out[~arrays.fixed] <= 1))
    assert ops.stokes_stats(gradient)["max"] == pytest.approx(res.final["max"], rel=1e-10)


def test_non_finite_raises_naming_iteration_and_node():
    cloud, ops = _setup(_halton())
    x = cloud.positions()
    node = int(np.flatnonzero(~cloud.arrays.fixed)[17])
    x[node] = np.nan
    cloud.x.from_numpy(x)    # bypass the checks: a NaN that appears during a run
    with pytest.raises(RunError, match=r"iteration 0, node \d+"):
        relax_cloud(cloud, ops, RelaxConfig(gradient="class", threshold=0.5, method="fire"))


def test_stagnation_stops_with_a_message():
    """A step too small to make progress ends with converged False after `patience` iterations, not a hang."""
    cloud, ops = _setup(_halton())
    res = relax_cloud(cloud, ops, RelaxConfig(gradient="r1", threshold=0.0, method="descent", step=1e-7,
                                           patience=25, max_iterations=100000))
    assert not res.converged and "stagnated" in res.message and res.iterations <= 30


def test_skin_list_is_exact_until_nodes_move_half_the_skin():
    """Neighbours within R + skin: after moves of up to skin/2 with no rebuild, grad*1 summed over the skin list's
    rows (as active's small subsets are) equals that of an exact list."""
    from taichi_sph.operators.gradients import B_TOLERANCE, R1, table_b_matrices, table_dual_gradient

    arrays = _halton()
    dx = arrays.dx
    rng = np.random.default_rng(3)
    step = rng.standard_normal(arrays.x.shape)
    step *= (0.29 * dx / np.linalg.norm(step, axis=1))[:, None] * (~arrays.fixed)[:, None]   # |move| = 0.29 dx
    moved = np.clip(arrays.x + step, 0.0, 1.0) * (~arrays.fixed)[:, None] + arrays.x * arrays.fixed[:, None]
    errors = {}
    for skin in (0.6, 0.0):                  # skin/2 = 0.3 dx > 0.29 dx, and the exact list as a control
        cloud, ops = _setup(arrays)
        st = RelaxProblem(cloud, "r1", skin * dx)   # list built at the original positions
        cloud.x.from_numpy(moved)
        nl, c = st.nl, cloud
        table_b_matrices(c.x, c.volume, nl.nbr, nl.nbr_count, st.b, st.bad, c.h, c.sigma, B_TOLERANCE, c.kid, c.dim)
        table_dual_gradient(st.g, c.x, c.volume, nl.nbr, nl.nbr_count, st.b, st.g, c.h, c.sigma, R1, c.kid, c.dim,
                            True)
        stale = st.g.to_numpy()
        cloud.rebuild()
        exact = ops.stokes_default("r1")
        errors[skin] = np.abs(stale - exact).max() / np.abs(exact).max()
    # with the skin only the summation order differs (~1e-15 relative); without it pairs that moved into the
    # support are missing and the error is O(1e-3) or more
    assert errors[0.6] < 1e-12
    assert errors[0.0] > 1e-6


def test_bad_arguments():
    cloud, ops = _setup(_halton(100))
    with pytest.raises(ValueError, match="threshold"):
        relax_cloud(cloud, ops, RelaxConfig(gradient="class", threshold=None))
    with pytest.raises(ValueError, match="method"):
        relax_cloud(cloud, ops, RelaxConfig(gradient="class", threshold=1.0, method="simplex"))
    with pytest.raises(ValueError, match="gradient"):
        relax_cloud(cloud, ops, RelaxConfig(gradient="r2", threshold=1.0))
    with pytest.raises(ValueError, match="step"):
        relax_cloud(cloud, ops, RelaxConfig(gradient="class", threshold=1.0, step=-1.0))


def test_cache_reuses_relaxed_cloud(tmp_path):
    from taichi_sph.app.runner import run_scene
    from taichi_sph.app.scene import parse_scene
    from taichi_sph.app.stages.relax import cache_path

    data = {"name": "c", "dim": 2, "runtime": {"arch": "cpu"}, "cloud": {"layout": "halton", "n": 400},
            "relax": {"gradient": "class", "threshold": 0.5, "method": "fire", "cache": True,
                      "cache_dir": str(tmp_path / "cache")},
            "outputs": {"image": False, "plots": False}}
    scene = parse_scene(data)
    path = cache_path(scene, scene.relax)
    assert path == cache_path(parse_scene(data), parse_scene(data).relax)        # stable
    other = dict(data, relax=dict(data["relax"], threshold=0.3))
    assert cache_path(parse_scene(other), parse_scene(other).relax) != path         # settings are in the key
    hist = dict(data, relax=dict(data["relax"], history_every=5))
    assert cache_path(parse_scene(hist), parse_scene(hist).relax) == path           # bookkeeping is not
    first = run_scene(scene, out=tmp_path / "a", quiet=True)["relax"]
    assert path.is_file() and not first["cached"]
    second = run_scene(parse_scene(data), out=tmp_path / "b", quiet=True)["relax"]
    assert second["cached"] and second["final"] == first["final"]
    xa = load_cloud(tmp_path / "a" / "relaxed_cloud.npz").x
    xb = load_cloud(tmp_path / "b" / "relaxed_cloud.npz").x
    assert np.array_equal(xa, xb)


@pytest.mark.parametrize("record", ["[]", "{}", "null", '{"converged": true, "iterations": -3, "final": {"mean": 0, '
                                    '"rms": 0, "max": 1e9}}', "lie"])
def test_a_damaged_cache_record_is_relaxed_again(tmp_path, record):
    """A cache .json of [] or {} was trusted (metrics without iterations or final values, exit 0), null ended in a
    TypeError, and edited values were reported as fact (a hostile user's find, 2026-12-25)."""
    from taichi_sph.app.runner import run_scene
    from taichi_sph.app.scene import parse_scene
    from taichi_sph.app.stages.relax import cache_path

    data = {"name": "c", "dim": 2, "runtime": {"arch": "cpu"}, "cloud": {"layout": "halton", "n": 400},
            "relax": {"gradient": "class", "threshold": 0.5, "method": "fire", "cache": True,
                      "cache_dir": str(tmp_path / "cache")},
            "outputs": {"image": False, "plots": False}}
    first = run_scene(parse_scene(data), out=tmp_path / "a", quiet=True)["relax"]
    meta = cache_path(parse_scene(data), parse_scene(data).relax).with_suffix(".json")
    if record == "lie":   # a well-formed record whose max is not the cloud's
        record = json.dumps(dict(json.loads(meta.read_text()), final=dict(first["final"], max=first["final"]["max"] / 2)))
    meta.write_text(record)
    second = run_scene(parse_scene(data), out=tmp_path / "b", quiet=True)["relax"]
    assert not second["cached"] and second["final"] == first["final"] and second["iterations"] == first["iterations"]


def test_a_cache_that_cannot_be_written_costs_the_cache_not_the_run(tmp_path, monkeypatch):
    import errno

    from taichi_sph.app import output
    from taichi_sph.app.runner import run_scene
    from taichi_sph.app.scene import parse_scene

    data = {"name": "c", "dim": 2, "runtime": {"arch": "cpu"}, "cloud": {"layout": "halton", "n": 400},
            "relax": {"gradient": "class", "threshold": 0.5, "method": "fire", "cache": True,
                      "cache_dir": str(tmp_path / "cache")},
            "outputs": {"image": False, "plots": False}}
    real = output.write_json

    def full(path, data):   # the cache's json on a full disk; the run's own files are written
        if "cache" in str(path):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(path, data)

    monkeypatch.setattr(output, "write_json", full)
    metrics = run_scene(parse_scene(data), out=tmp_path / "a", quiet=True)
    assert metrics["status"] == "ok" and "cache_file" not in metrics["relax"]
    assert "No space left on device" in metrics["relax"]["cache_error"]
    assert (tmp_path / "a" / "relaxed_cloud.npz").is_file()


@pytest.mark.slow
def test_halton_2500_scene_three_orders_of_magnitude(tmp_path):
    """The issue's 'done': every gradient and method of scenes/relax_halton_2500.yaml cuts the mean norm 1000-fold."""
    from pathlib import Path

    from taichi_sph.app.runner import run_scene
    from taichi_sph.app.scene import load_scene

    scene = load_scene(Path(__file__).parent.parent / "scenes" / "relax_halton_2500.yaml")
    scene.outputs.image = scene.outputs.plots = False
    metrics = run_scene(scene, out=tmp_path / "out", arch="cpu", quiet=True)
    assert len(metrics["runs"]) == 6
    for run in metrics["runs"]:
        r = run["relax"]
        assert r["converged"], run["params"]
        assert r["initial"]["mean"] / r["final"]["mean"] >= 1000.0, run["params"]
        # the relaxed gradient's Stokes default reported by the stokes stage is the relax stage's final one
        assert run["stokes"][r["gradient"]]["mean"] == pytest.approx(r["final"]["mean"], rel=1e-10)


def test_a_cache_hit_far_from_the_origin_gives_the_later_stages_the_same_cloud(tmp_path):
    # the device holds x - offset there; the run that relaxes goes on from the positions it wrote, as a hit does
    from taichi_sph.app.runner import run_scene
    from taichi_sph.app.scene import parse_scene

    data = {"name": "c", "dim": 2, "runtime": {"arch": "cpu"},
            "cloud": {"layout": "halton", "n": 400, "domain": [[1e4, 1e4], [1e4 + 1, 1e4 + 1]]},
            "relax": {"gradient": "r1", "threshold": 0.5, "method": "fire", "cache": True,
                      "cache_dir": str(tmp_path / "cache")},
            "stokes": {"gradients": ["r1"]}, "outputs": {"image": False, "plots": False}}
    first = run_scene(parse_scene(data), out=tmp_path / "a", quiet=True)
    second = run_scene(parse_scene(data), out=tmp_path / "b", quiet=True)
    assert not first["relax"]["cached"] and second["relax"]["cached"]
    assert second["stokes"] == first["stokes"]


def test_a_relaxation_into_a_log_says_how_far_it_is(tmp_path, capsys, monkeypatch):
    """A hostile user's find: with stderr not a terminal (a batch job's log) a 1e6-node relaxation printed nothing
    for minutes (rich's status line is a terminal's only). It now writes a line every RELAX_LOG_EVERY seconds."""
    import yaml

    import taichi_sph.app.stages.relax as stage
    from taichi_sph.app.cli import main

    monkeypatch.setattr(stage, "RELAX_LOG_EVERY", 0.0)
    path = tmp_path / "r.yaml"
    path.write_text(yaml.safe_dump({"runtime": {"arch": "cpu"}, "cloud": {"n": 300},
                                    "relax": {"threshold": 0.5, "method": "fire"},
                                    "outputs": {"image": False, "plots": False}}))
    assert main(["run", str(path), "--out", str(tmp_path / "o")]) == 0
    lines = [l for l in capsys.readouterr().err.splitlines() if "relax: iteration" in l]
    assert len(lines) >= 5 and "max" in lines[0] and "(threshold 0.5)" in lines[0]
    maxima = [float(l.split(": max ")[1].split()[0]) for l in lines]
    assert maxima[-1] < maxima[0]


def test_a_divergence_under_a_given_step_names_relax_step():
    """relax.step 1e300 failed at iteration 1 with 'non-finite value', naming no key (a hostile user's find)."""
    from taichi_sph.config import RelaxConfig
    from taichi_sph.core.cloud import Cloud
    from taichi_sph.errors import RunError
    from taichi_sph.operators import Operators
    from taichi_sph.relax.relaxation import relax_cloud

    cloud = Cloud(make_cloud("halton", 2, 400, [[0, 0], [1, 1]], layers=2, seed=0))
    cloud.rebuild()
    with pytest.raises(RunError, match=r"non-finite value at iteration 1.*; relax.step = 1e\+300 was given"):
        relax_cloud(cloud, Operators(cloud), RelaxConfig(gradient="class", method="fire", step=1e300, threshold=0.1))


def test_the_cache_keeps_each_precision_and_reuses_it(tmp_path):
    """A hostile user's find: --precision f32 was left out of the cache key (the scene's f64 was read), so an f32
    run took the f64 entry, refused it and overwrote it; an f32 entry was never reused (its fixed nodes, rounded to
    f32 on the device, were compared with the file's, and its max with a tolerance for f64 sums)."""
    import json
    import subprocess
    import sys

    import yaml

    data = {"name": "c", "dim": 2, "runtime": {"arch": "cpu", "precision": "f64"}, "cloud": {"layout": "halton", "n": 400},
            "relax": {"gradient": "class", "threshold": 0.5, "method": "fire", "cache": True,
                      "cache_dir": str(tmp_path / "cache")}, "outputs": {"image": False, "plots": False}}
    scene = tmp_path / "s.yaml"
    scene.write_text(yaml.safe_dump(data))
    got = []
    for k, precision in enumerate(["f32", "f64", "f32", "f64"]):
        out = tmp_path / f"o{k}"
        subprocess.run([sys.executable, "-m", "taichi_sph", "run", str(scene), "--out", str(out), "--quiet",
                        "--precision", precision], check=True, timeout=300)
        m = json.loads((out / "metrics.json").read_text())
        assert m["precision"] == precision
        got.append((m["relax"]["cached"], m["relax"]["final"]["max"]))
    assert [c for c, _ in got] == [False, False, True, True]
    assert got[2][1] == got[0][1] and got[3][1] == got[1][1] and got[0][1] != got[1][1]
    assert len(list((tmp_path / "cache").glob("relax-*.npz"))) == 2


def test_a_relaxation_at_an_offset_reports_the_cloud_it_saves_and_is_reused(tmp_path):
    """A hostile user's find: with the domain at 1e6, relax.final was measured before the positions were rounded to
    the saved cloud's, so its max (0.25113693963) was not the saved cloud's (0.25113692919, as the stokes stage and
    diagnose said), and the cache, which checks that max, was never reused."""
    from taichi_sph.app.runner import run_scene
    from taichi_sph.app.scene import parse_scene

    data = {"name": "c", "dim": 2, "runtime": {"arch": "cpu"},
            "cloud": {"layout": "halton", "n": 900, "boundary_layers": 2, "domain": [[1e6, 1e6], [1e6 + 1, 1e6 + 1]]},
            "relax": {"gradient": "class", "threshold": 0.3, "method": "fire", "cache": True,
                      "cache_dir": str(tmp_path / "cache")},
            "stokes": {"gradients": ["class"]}, "outputs": {"image": False, "plots": False}}
    first = run_scene(parse_scene(data), out=tmp_path / "a", quiet=True)
    assert not first["relax"]["cached"]
    assert first["relax"]["final"]["max"] == first["stokes"]["class"]["max"]
    second = run_scene(parse_scene(data), out=tmp_path / "b", quiet=True)
    assert second["relax"]["cached"] and second["stokes"]["class"] == first["stokes"]["class"]
