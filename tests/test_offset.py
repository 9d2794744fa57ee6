"""Device coordinates: a cloud far from the origin is kept on the device less an offset (docs/conventions.md §4,
"Device coordinates"), exactly reversible in f64, so f32 keeps the digits of the node spacing."""

import json
import subprocess
import sys

import numpy as np
import pytest
import yaml

from taichi_sph.app.cli import main
from taichi_sph.core.cloud import Cloud, device_offset
from taichi_sph.core.layouts import make_cloud

FAR = 10_000.0


def matched(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """For each row of a, the index of the nearest row of b (the layers of the two clouds are listed in other
    orders)."""
    from scipy.spatial import cKDTree

    dist, idx = cKDTree(b).query(a)
    assert dist.max() < 1e-9 and len(set(idx)) == len(a)
    return idx


def test_the_offset_is_zero_near_the_origin_and_the_near_corner_far_from_it():
    rng = np.random.default_rng(0)
    unit = rng.random((100, 2))
    assert (device_offset(unit) == 0).all() and (device_offset(unit * 2 - 1) == 0).all()
    far = unit + [FAR, -FAR]
    o = device_offset(far)
    assert o[0] == far[:, 0].min() and o[1] == far[:, 1].max()       # the corner nearest to 0 on each side
    assert (device_offset(unit + [FAR, 0.5]) == [far[:, 0].min(), 0.0]).all()   # per axis
    near = unit * 0.5 + [3.0, 3.0]                                    # 6 spans from 0: too near
    assert (device_offset(near) == 0).all()
    stray = np.vstack([far, [[FAR / 3, -FAR]]])                      # a node that breaks the factor 2 on x
    assert device_offset(stray)[0] == 0
    local = far - o                                                   # Sterbenz: exact both ways
    assert np.array_equal(local + o, far)
    assert np.array_equal((far - o) - local, np.zeros_like(far))


def test_a_far_cloud_keeps_its_positions_bit_for_bit_and_its_stokes_default():
    near = make_cloud("halton", 2, 900, [[0, 0], [1, 1]], layers=2, seed=0)
    far = make_cloud("halton", 2, 900, [[FAR, FAR], [FAR + 1, FAR + 1]], layers=2, seed=0)
    c_near, c_far = Cloud(near), Cloud(far)
    assert (c_far.offset == far.x.min(axis=0)).all() and (c_near.offset == 0).all()
    assert np.array_equal(c_far.positions(), far.x)                   # the input back exactly
    assert np.array_equal(c_far.rebase(c_far.x.to_numpy(), c_far.offset.tolist()), c_far.x.to_numpy())
    moved = c_near.rebase(c_far.x.to_numpy(), c_far.offset.tolist())  # a checkpoint of another offset: converted
    assert np.allclose(moved, far.x, rtol=0, atol=0)
    from taichi_sph.operators import Operators

    for c in (c_near, c_far):
        c.rebuild()
    g_near = Operators(c_near).stokes_default("r1")
    g_far = Operators(c_far).stokes_default("r1")[matched(near.x, far.x - FAR)]
    assert np.abs(g_far - g_near).max() < 1e-9 * np.abs(g_near).max()


def _scene(tmp_path, name, lo, precision, **sections):
    box = [[lo, lo], [lo + 1, lo + 1]]
    data = {"name": name, "runtime": {"arch": "cpu", "precision": precision},
            "cloud": {"layout": "halton", "n": 900, "domain": box}, **sections}
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_f32_relaxes_a_cloud_far_from_the_origin_as_one_near_it(tmp_path):
    # before the offset, f32 at 10^4 could not get below max 2.8 (the spacing's digits were lost); now both converge
    results = {}
    for lo in (0.0, FAR):
        scene = _scene(tmp_path, f"r{int(lo)}", lo, "f32", relax={"threshold": 0.3, "gradient": "class"},
                       stokes={"gradients": ["r1"]})
        out = tmp_path / f"o{int(lo)}"
        res = subprocess.run([sys.executable, "-m", "taichi_sph", "run", str(scene), "--out", str(out), "--quiet"],
                             capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stderr
        results[lo] = json.loads((out / "metrics.json").read_text())
    for lo, m in results.items():
        assert m["relax"]["converged"], (lo, m["relax"]["message"])
    a, b = results[0.0]["relax"], results[FAR]["relax"]
    assert a["initial"]["max"] == pytest.approx(b["initial"]["max"], rel=1e-4)
    assert abs(a["iterations"] - b["iterations"]) <= 0.2 * a["iterations"]


def test_advection_in_a_far_box_is_the_near_one_translated(tmp_path, capsys):
    fields = {}
    for lo in (0.0, FAR):
        scene = _scene(tmp_path, f"a{int(lo)}", lo, "f64",
                       advect={"velocity": {"name": "solid_rotation"}, "t_end": 0.2, "dt": 0.01, "gamma": 0.05},
                       outputs={"fields": True, "image": False, "plots": False})
        assert main(["run", str(scene), "--out", str(tmp_path / f"o{int(lo)}"), "--quiet"]) == 0
        fields[lo] = np.load(tmp_path / f"o{int(lo)}" / "fields.npz")
    near, far = fields[0.0], fields[FAR]
    idx = matched(near["x_initial"], far["x_initial"] - FAR)
    moved = np.abs(near["x"] - near["x_initial"]).max()
    assert moved > 0.01 and np.abs(far["x"][idx] - FAR - near["x"]).max() < 1e-9


def test_rounding_is_eps_times_the_largest_device_coordinate_over_dx():
    for lo, scale in ((0.0, None), (FAR, None)):
        arrays = make_cloud("halton", 2, 900, [[lo, lo], [lo + 1, lo + 1]], layers=2, seed=0)
        c = Cloud(arrays)
        largest = max(np.abs(arrays.x - c.offset).max(), np.abs(c.box).max())
        assert c.rounding == pytest.approx(np.finfo(np.float64).eps * largest / c.dx, rel=1e-12)
        assert largest < 1.2                       # far from the origin too: the offset keeps it near the spacing


def test_a_run_whose_positions_round_coarsely_says_so(tmp_path, capsys, monkeypatch):
    import taichi_sph.core.cloud as cloud_module
    from taichi_sph.app.runner import run_scene
    from taichi_sph.app.scene import parse_scene

    data = {"name": "w", "cloud": {"layout": "halton", "n": 400}, "stokes": {"gradients": ["class"]},
            "outputs": {"image": False, "plots": False}}
    quiet = run_scene(parse_scene(data), out=tmp_path / "a", quiet=False)
    assert "rounded by up to" not in capsys.readouterr().err
    assert quiet["cloud"]["rounding_dx"] < 1e-12 and quiet["cloud"]["offset"] == [0.0, 0.0]
    monkeypatch.setattr(cloud_module, "ROUNDING_WARN", 0.0)   # any rounding is reported
    run_scene(parse_scene(data), out=tmp_path / "b", quiet=False)
    err = capsys.readouterr().err
    assert "warning: in f64 a device position is rounded by up to" in err and "too large for f64" in err
