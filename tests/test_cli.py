"""End-to-end: the command line runs a scene, writes metrics.json/report.md/PNG, and maps errors to exit codes."""

import json
import subprocess
import sys

import imageio.v3 as iio
import numpy as np
import pytest
import yaml

from taichi_sph.app.cli import main
from taichi_sph.core.layouts import make_cloud
from taichi_sph.core.cloud import Cloud
from taichi_sph.operators.gradients import Operators

EXTREME_CLOUDS = __import__("pathlib").Path(__file__).parents[1] / "scenes" / "extreme" / "clouds"
SCENE = {"name": "small", "dim": 2, "runtime": {"arch": "cpu", "precision": "f64", "seed": 3},
         "cloud": {"layout": "halton", "n": 400, "boundary_layers": 2},
         "kernel": {"name": "wendland_c2", "h_factor": 1.2}, "stokes": {"gradients": ["class", "r0", "r1"]},
         "outputs": {"image": True, "fields": True}}


def write_scene(tmp_path, data, name="scene.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def test_run_writes_metrics_report_and_a_real_image(tmp_path):
    out = tmp_path / "run"
    assert main(["run", str(write_scene(tmp_path, SCENE)), "--out", str(out), "--quiet"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "ok" and m["error"] is None and m["arch"] == "cpu" and m["precision"] == "f64"
    assert {"cloud", "stokes", "total"} <= set(m["timings"])
    assert m["cloud"]["n_interior"] == 400 and m["cloud"]["h"] == pytest.approx(1.2 * 0.05)
    # the reported Stokes defaults are those of the same cloud recomputed independently of the run
    arrays = make_cloud("halton", 2, 400, [[0, 0], [1, 1]], layers=2, seed=3)
    ops = Operators(Cloud(arrays))
    ops.cloud.rebuild()
    for g in ("class", "r0", "r1"):
        s = np.linalg.norm(ops.stokes_default(g)[~arrays.fixed], axis=1)
        assert m["stokes"][g]["mean"] == pytest.approx(s.mean(), rel=1e-12)   # same sums, same order: round-off
        assert m["stokes"][g]["max"] == pytest.approx(s.max(), rel=1e-12)
        assert m["stokes"][g]["rms"] == pytest.approx(np.sqrt(np.mean(s**2)), rel=1e-12)
    # r0* 1 = 2 class* 1 holds through the whole pipeline
    assert m["stokes"]["r0"]["mean"] == pytest.approx(2 * m["stokes"]["class"]["mean"], rel=1e-12)
    img = iio.imread(out / "stokes.png")
    assert img.ndim == 3 and len(np.unique(img.reshape(-1, img.shape[-1]), axis=0)) > 10
    fields = np.load(out / "fields.npz")
    assert fields["x"].shape == (arrays.n_total, 2) and fields["stokes_class"].shape == (arrays.n_total,)
    assert "| class |" in (out / "report.md").read_text()
    assert not (tmp_path / "run.staging").exists()


def test_bad_scene_exits_2_naming_the_key(tmp_path, capsys):
    bad = dict(SCENE, cloud={"layout": "halton", "nn": 400})
    assert main(["run", str(write_scene(tmp_path, bad)), "--out", str(tmp_path / "o")]) == 2
    assert "cloud.nn: unknown key; did you mean cloud.n?" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_validate_runs_without_taichi(tmp_path):
    path = write_scene(tmp_path, SCENE)
    code = ("import sys; from taichi_sph.app.cli import main; rc = main(['validate', sys.argv[1]]); "
            "assert 'taichi' not in sys.modules, 'validate imported taichi'; sys.exit(rc)")
    res = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "stages stokes" in res.stdout


def test_console_script_exit_codes(tmp_path):
    bad = write_scene(tmp_path, dict(SCENE, kernel={"name": "gauss"}), "bad.yaml")
    res = subprocess.run(["taichi-sph", "validate", str(bad)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "kernel.name" in res.stderr


def test_vtk_output_holds_the_cloud_and_its_fields(tmp_path, monkeypatch):
    """cloud.vtu holds the stokes stage's own values: each gradient's Stokes default is computed once (before
    2026-12-25 cloud.vtu computed them again at the same positions: 2.8 s of 28 at 3D 10^6 nodes)."""
    import meshio

    from taichi_sph.operators.gradients import Operators

    calls = []
    stokes_default = Operators.stokes_default
    monkeypatch.setattr(Operators, "stokes_default", lambda self, g: calls.append(g) or stokes_default(self, g))
    out = tmp_path / "vtk"
    scene = dict(SCENE, outputs={"image": False, "fields": True, "vtk": True})
    assert main(["run", str(write_scene(tmp_path, scene)), "--out", str(out), "--quiet"]) == 0
    assert sorted(calls) == sorted(set(calls)), calls
    mesh = meshio.read(out / "cloud.vtu")
    fields = np.load(out / "fields.npz")
    assert np.array_equal(mesh.points[:, :2], fields["x"])
    assert np.array_equal(mesh.point_data["stokes_r1"], fields["stokes_r1"])
    assert mesh.point_data["fixed"].sum() == fields["fixed"].sum() > 0


def test_fields_of_an_advected_run_name_the_positions_they_were_computed_at(tmp_path):
    """A review's find: after an advection, fields.npz's x is the final positions while stokes_class beside it was
    computed before the advection, and cloud.vtu placed it on the final positions. Now the earlier arrays belong to
    x_initial (docs/conventions.md §8): cloud_initial.vtu holds them there, cloud.vtu the final Stokes default."""
    import meshio

    out = tmp_path / "adv"
    scene = dict(SCENE, stokes={"gradients": ["class"]}, outputs={"image": False, "plots": False, "fields": True,
                                                                  "vtk": True},
                 advect={"t_end": 0.3, "gamma": 0.0, "integrator": "rk4", "velocity": {"name": "taylor_green"}})
    assert main(["run", str(write_scene(tmp_path, scene)), "--out", str(out), "--quiet"]) == 0
    fields = np.load(out / "fields.npz")
    x0, x1 = fields["x_initial"], fields["x"]
    assert np.abs(x1 - x0).max() > 0.01   # the nodes moved

    def stokes_at(x):   # |grad*1| (class) recomputed independently of the run at positions x
        arrays = make_cloud("halton", 2, 400, [[0, 0], [1, 1]], layers=2, seed=3)
        arrays.x[:] = x
        ops = Operators(Cloud(arrays))
        ops.cloud.rebuild()
        return np.linalg.norm(ops.stokes_default("class"), axis=1)

    before, after = stokes_at(x0), stokes_at(x1)
    assert np.abs(after - before).max() > 0.1 * before.max()   # a mix-up would show
    np.testing.assert_allclose(fields["stokes_class"], before, rtol=1e-10, atol=1e-12)
    initial = meshio.read(out / "cloud_initial.vtu")
    assert np.array_equal(initial.points[:, :2], x0)
    np.testing.assert_allclose(initial.point_data["stokes_class"], before, rtol=1e-10, atol=1e-12)
    final = meshio.read(out / "cloud.vtu")
    assert np.array_equal(final.points[:, :2], x1)
    np.testing.assert_allclose(final.point_data["stokes_class"], after, rtol=1e-10, atol=1e-12)
    assert np.array_equal(final.point_data["displacement"][:, :2], x1 - x0)
    assert not final.point_data["displacement"][:, 2].any()
    # without outputs.fields (a hostile user's find: the displacement was taken from fields.npz only)
    scene["outputs"] = dict(scene["outputs"], fields=False)
    assert main(["run", str(write_scene(tmp_path, scene)), "--out", str(tmp_path / "nf"), "--quiet"]) == 0
    alone = meshio.read(tmp_path / "nf" / "cloud.vtu")
    assert np.array_equal(alone.points, final.points)
    assert np.array_equal(alone.point_data["displacement"], final.point_data["displacement"])
    assert not (tmp_path / "nf" / "cloud_initial.vtu").exists() and not (tmp_path / "nf" / "fields.npz").exists()


def test_the_advection_gradient_gets_its_layers_and_its_b_check_at_gamma_0(tmp_path, capsys):
    """A hostile user's find: the advect stage samples advect.gradient's Stokes series at gamma 0 too, but the scene
    left it out of the gradients it uses at gamma 0. r1 on a Cartesian lattice got 2 layers, not r1's 5: its series
    began at mean 0.115 where a lattice's is round-off, and the time average was twice the true one. On a collinear
    cloud the run failed at t = 0 (exit 1) where a singular B is refused before any stage (exit 2)."""
    scene = {"name": "g0", "dim": 2, "runtime": {"arch": "cpu"},
             "cloud": {"layout": "cartesian", "n": 900, "boundary_layers": "auto"},
             "advect": {"t_end": 0.1, "gamma": 0.0, "gradient": "r1", "velocity": {"reverse_at": None},
                        "stokes_every": 0.05}, "outputs": {"image": False, "plots": False}}
    out = tmp_path / "g0"
    assert main(["run", str(write_scene(tmp_path, scene)), "--out", str(out), "--quiet"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["cloud"]["boundary_layers"] == 5
    assert m["advect"]["stokes_series"][0][1] < 1e-12   # t = 0: the lattice, r1's support inside the layers
    collinear = dict(scene, cloud={"layout": "file", "path": str(EXTREME_CLOUDS / "collinear.npz")})
    out = tmp_path / "col"
    assert main(["run", str(write_scene(tmp_path, collinear)), "--out", str(out), "--quiet"]) == 2
    assert "r1: the matrix B^-1 of eq. 9 is singular" in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / "col.staging").exists()


def test_the_fatehi_manzari_laplacian_does_not_depend_on_diffusion_gradient(tmp_path):
    """A hostile user's find: diffusion.gradient only labels the Fatehi-Manzari Laplacian (docs/conventions.md §3),
    yet r1 there gave the cloud r1's 5 layers and B matrices: another cloud and another error (0.034516 against
    0.035040 for class). Its patch test is r0's, which is what the scene now uses."""
    base = {"dim": 2, "runtime": {"arch": "cpu"}, "cloud": {"layout": "halton", "n": 900, "boundary_layers": "auto"},
            "outputs": {"image": False, "plots": False}}
    got = []
    for g in ("r1", "class"):
        scene = dict(base, name=g, diffusion={"laplacian": "fatehi_manzari", "gradient": g})
        out = tmp_path / g
        assert main(["run", str(write_scene(tmp_path, scene, f"{g}.yaml")), "--out", str(out), "--quiet"]) == 0
        m = json.loads((out / "metrics.json").read_text())
        got.append((m["cloud"]["boundary_layers"], m["diffusion"]["error_l2"], m["diffusion"]["stokes"]))
    assert got[0] == got[1]


def test_a_relaxation_alone_writes_the_fields_it_was_asked_for(tmp_path):
    """A hostile user's find: a relax-only scene with outputs.fields wrote no fields.npz (docs/conventions.md §8)."""
    from taichi_sph.core.build import load_cloud

    scene = {"name": "r", "dim": 2, "runtime": {"arch": "cpu"}, "cloud": {"layout": "halton", "n": 400},
             "relax": {"gradient": "class", "threshold": 0.5, "method": "fire"},
             "outputs": {"image": False, "plots": False, "fields": True}}
    out = tmp_path / "r"
    assert main(["run", str(write_scene(tmp_path, scene)), "--out", str(out), "--quiet"]) == 0
    fields = np.load(out / "fields.npz")
    relaxed = load_cloud(out / "relaxed_cloud.npz")
    assert np.array_equal(fields["x"], relaxed.x) and np.array_equal(fields["fixed"], relaxed.fixed)
    ops = Operators(Cloud(relaxed))
    ops.cloud.rebuild()
    np.testing.assert_allclose(fields["stokes_class"], np.linalg.norm(ops.stokes_default("class"), axis=1),
                               rtol=1e-10, atol=1e-12)
    m = json.loads((out / "metrics.json").read_text())
    assert fields["stokes_class"][~relaxed.fixed].max() == pytest.approx(m["relax"]["final"]["max"], rel=1e-10)


def test_output_into_a_pipe_closed_early_ends_quietly():
    """A hostile user's find: `taichi-sph validate scenes/*.yaml | head -1` ended in a BrokenPipeError traceback,
    exit 1. It now stops quietly with 141 (128 + SIGPIPE), as tools do."""
    import glob
    from pathlib import Path

    scenes = sorted(glob.glob(str(Path(__file__).parents[1] / "scenes" / "*.yaml")))
    proc = subprocess.Popen([sys.executable, "-m", "taichi_sph", "validate", *scenes], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    proc.stdout.readline()
    proc.stdout.close()   # `head -1` has what it wants
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 141 and "Traceback" not in err, err


def test_the_total_time_holds_every_phase(tmp_path):
    """A hostile user's find: with the cloud's checks moved before the folder, timings.total (and `ok in X s`) left
    them out: 2.14 s against cloud 1.74 + stokes 1.81."""
    scene = tmp_path / "t.yaml"
    scene.write_text("name: t\ncloud: {n: 400}\nstokes: {gradients: [class]}\noutputs: {image: false}\n")
    assert main(["run", str(scene), "--out", str(tmp_path / "o"), "--quiet"]) == 0
    t = json.loads((tmp_path / "o" / "metrics.json").read_text())["timings"]
    assert t["total"] >= t["cloud"] + t["stokes"] > 0


def test_validate_refuses_an_unknown_study(tmp_path, capsys):
    """A hostile user's find: `validate` said ok for `study: nosuch`, which `run` refused."""
    scene = tmp_path / "s.yaml"
    scene.write_text("name: s\ncloud: {n: 100}\nstudy: nosuch\nsweep: {cloud.n: [100, 200]}\n")
    assert main(["validate", str(scene)]) == 2
    assert "study: unknown study 'nosuch'; known: diffusion_convergence, gamma_sweep, relax_methods" in \
        capsys.readouterr().err


def test_progress_in_a_log_says_the_time_left(capsys, monkeypatch):
    """A hostile user's find: a 1e6-node advection of about 11 days passed validate, and its log said nothing until
    10 % (a day in). Into a log the progress is now a line every 10 % and at least every LOG_EVERY seconds, with
    the time left at the pace so far."""
    from taichi_sph.app import console

    monkeypatch.setattr(console, "LOG_EVERY", 0.0)
    clock = iter(float(t) for t in range(1000))
    monkeypatch.setattr(console.time, "perf_counter", lambda: next(clock))
    with console.progress("s", 100.0, "advect") as advance:   # the clock ticks 1 s a call
        for _ in range(3):
            advance(1.0)
    lines = capsys.readouterr().err.splitlines()
    assert lines == ["[s] advect: 1% (1.0 s, about 99 s left)", "[s] advect: 2% (2.0 s, about 98 s left)",
                     "[s] advect: 3% (3.0 s, about 97 s left)"]   # 1 s a percent: 100 - k s left
    assert console._duration(11 * 86400) == "11 days" and console._duration(3.1 * 3600) == "3.1 h"
    assert console._duration(600) == "10 min" and console._duration(45) == "45 s"
