"""Never destroy what the user owns (issue 10): output ownership, one run per target, resume by scene hash,
budgets before work, refusals that speak, exit-code and stream conventions.

Every refusal test asserts the exit code and that every file that existed before is byte-identical
afterwards (``tree`` snapshots the whole test folder); refusals leave no staging folder and no lock.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from taichi_sph.app import ownership
from taichi_sph.app.cli import main

SCENE = {"name": "safe", "dim": 2, "runtime": {"arch": "cpu", "precision": "f64", "seed": 1},
         "cloud": {"layout": "halton", "n": 100, "boundary_layers": 2}, "stokes": {"gradients": ["class"]},
         "outputs": {"image": False, "plots": False}}


def write_scene(folder: Path, data, name: str = "scene.yaml") -> Path:
    path = folder / name
    path.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return path


def tree(folder: Path) -> dict:
    """Every file, link and folder under folder: relative path -> bytes (the link's target; "folder"), so that a
    refusal that leaves an empty folder behind shows too."""
    out = {}
    for p in sorted(folder.rglob("*")):
        rel = str(p.relative_to(folder))
        if p.is_symlink():
            out[rel] = ("link", os.readlink(p))
        elif p.is_file():
            out[rel] = p.read_bytes()
        elif p.is_dir():
            out[rel] = "folder"
    return out


def user_folder(folder: Path) -> Path:
    """A folder of the user's own files (a thesis, measurements)."""
    folder.mkdir(parents=True)
    (folder / "thesis.tex").write_text("\\chapter{Results}")
    (folder / "data").mkdir()
    (folder / "data" / "measurements.csv").write_text("t,x\n0,1\n")
    return folder


def refused(capsys, argv: list[str], root: Path, *needles: str) -> str:
    """Run the command, assert exit 2, nothing changed under root, no staging or lock left, the message."""
    before, staged = tree(root), sorted(root.rglob("*.staging"))
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert tree(root) == before, "a refusal changed files"
    assert sorted(root.rglob("*.staging")) == staged and not list(root.rglob("*taichi_sph-lock"))
    for needle in needles:
        assert needle in err, err
    assert "Traceback" not in err and "pickle" not in err and len(err) < 1200
    return err


# ------------------------------------------------------------------ output ownership


def test_out_holding_user_files_is_refused_and_force_replaces_it(tmp_path, capsys):
    scene = write_scene(tmp_path, SCENE)
    out = user_folder(tmp_path / "mine")
    err = refused(capsys, ["run", str(scene), "--out", str(out), "--quiet"], tmp_path,
                  str(out), "not a run folder", "thesis.tex", "--force")
    assert "a folder holding 2 entries that no run writes (data/, thesis.tex)" in err
    assert main(["run", str(scene), "--out", str(out), "--quiet", "--force"]) == 0
    assert json.loads((out / "metrics.json").read_text())["status"] == "ok" and not (out / "thesis.tex").exists()
    assert (out / ".taichi_sph-run").is_file()   # now a run folder: the next run replaces it without --force
    assert main(["run", str(scene), "--out", str(out), "--quiet"]) == 0
    assert not list(tmp_path.glob(".mine.taichi_sph-old*")) and not list(tmp_path.glob("*taichi_sph-lock"))


@pytest.mark.parametrize("kind", ["file", "symlink", "legacy_with_extra", "marked_with_extra"])
def test_out_that_is_a_file_a_link_or_a_mixed_folder_is_refused(tmp_path, capsys, kind):
    scene = write_scene(tmp_path, SCENE)
    out = tmp_path / "target"
    if kind == "file":
        out.write_text("my notes")
        needle = "a regular file"
    elif kind == "symlink":
        outside = user_folder(tmp_path / "elsewhere")
        out.symlink_to(outside)
        needle = "a symbolic link to"
    else:   # a run folder (old, or marked by this package) into which the user put a file of their own
        out.mkdir()
        (out / "metrics.json").write_text(json.dumps({"name": "old", "status": "ok"}))
        if kind == "marked_with_extra":
            (out / ".taichi_sph-run").write_text("{}")
        (out / "notes.txt").write_text("keep me")
        needle = "notes.txt"
    refused(capsys, ["run", str(scene), "--out", str(out), "--quiet"], tmp_path, str(out), needle)


def test_cwd_its_parents_and_home_are_never_replaced_even_with_force(tmp_path, capsys, monkeypatch):
    work = tmp_path / "home" / "work"
    work.mkdir(parents=True)
    scene = write_scene(work, SCENE)
    monkeypatch.chdir(work)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    for out, why in [(".", "the current folder"), (str(work), "the current folder"), ("..", "the current folder"),
                     (str(tmp_path), "the current folder"), ("/", "the current folder")]:
        refused(capsys, ["run", str(scene), "--out", out, "--quiet", "--force"], tmp_path, "never replaces it", why)
    other = tmp_path / "elsewhere"
    other.mkdir()
    monkeypatch.chdir(other)
    refused(capsys, ["run", str(scene), "--out", str(tmp_path / "home"), "--quiet", "--force"], tmp_path,
            "the home folder")


def test_a_pipe_or_a_device_as_out_is_never_replaced(tmp_path, capsys):
    """--out /dev/null --force removed the device and put a run folder in its place (as root)."""
    pipe = tmp_path / "pipe"
    os.mkfifo(pipe)
    scene = write_scene(tmp_path, SCENE)
    for argv in (["run", str(scene)], ["diagnose", str(tmp_path / "c.csv")]):
        (tmp_path / "c.csv").write_text("x,y\n0.2,0.3\n0.6,0.5\n0.4,0.8\n")
        refused(capsys, [*argv, "--out", str(pipe), "--quiet", "--force"], tmp_path,
                "is a device, a pipe or a socket", "never replaces it, --force or not")
        assert pipe.is_fifo()


def test_force_never_removes_a_folder_holding_a_mount_point(tmp_path, capsys, monkeypatch):
    """rmtree crosses mount points: --force over a folder with a network drive mounted inside emptied the drive."""
    out = tmp_path / "work"
    (out / "drive" / "inner").mkdir(parents=True)
    (out / "drive" / "inner" / "precious.txt").write_text("theirs")
    real = os.path.ismount
    monkeypatch.setattr(os.path, "ismount", lambda p: str(p) == str(out / "drive") or real(p))
    scene = write_scene(tmp_path, SCENE)
    refused(capsys, ["run", str(scene), "--out", str(out), "--quiet", "--force"], tmp_path,
            f"holds a mount point ({out / 'drive'})", "never replaces it, --force or not")
    assert (out / "drive" / "inner" / "precious.txt").read_text() == "theirs"


@pytest.mark.parametrize("path, what", [("/dev/null", "a device, a pipe or a socket"), ("/proc", "a mount point"),
                                        ("/etc", "(a folder at the top of the file system|a mount point)")])
def test_devices_mount_points_and_top_folders_are_never_replaced(path, what):
    """Checked only (check_replaceable removes nothing): a failure here cannot touch the system's files."""
    from taichi_sph.app import ownership
    from taichi_sph.errors import OutputError

    if not os.path.lexists(path) or (path == "/proc" and not os.path.ismount(path)):
        pytest.skip(f"{path} is not here")
    with pytest.raises(OutputError, match=f"{path} is {what}.*never replaces it, --force or not"):
        ownership.check_replaceable(path, "--out", [], force=True)


def test_a_folder_holding_the_scene_or_its_cloud_file_is_never_replaced(tmp_path, capsys):
    from taichi_sph.core.layouts import make_cloud

    run_like = tmp_path / "r"
    run_like.mkdir()
    (run_like / "metrics.json").write_text(json.dumps({"name": "old", "status": "ok"}))
    inputs = tmp_path / "inputs"
    inputs.mkdir()
    make_cloud("halton", 2, 100, [[0, 0], [1, 1]], layers=2, seed=1).save(inputs / "c.npz")
    scene = write_scene(run_like, dict(SCENE, cloud={"layout": "file", "path": str(inputs / "c.npz")}))
    refused(capsys, ["run", str(scene), "--out", str(run_like), "--quiet", "--force"], tmp_path,
            "the scene file", "never")
    refused(capsys, ["run", str(scene), "--out", str(inputs), "--quiet", "--force"], tmp_path,
            "an input file of the scene (cloud.path)")


def test_every_swept_cloud_file_and_every_mesh_is_an_input_no_run_replaces(tmp_path, capsys):
    """A hostile user's finds: a swept cloud.path inside --out (the earlier run's relaxed_cloud.npz, without --force),
    and a mesh of cloud.domain inside --out or as --out (with --force), were deleted with the folder."""
    import shutil

    from taichi_sph.core.layouts import make_cloud

    prev = tmp_path / "prev"
    prev.mkdir()
    (prev / "metrics.json").write_text(json.dumps({"name": "old", "status": "ok"}))
    make_cloud("halton", 2, 100, [[0, 0], [1, 1]], layers=2, seed=1).save(prev / "relaxed_cloud.npz")
    make_cloud("halton", 2, 100, [[0, 0], [1, 1]], layers=2, seed=2).save(tmp_path / "a.npz")
    swept = write_scene(tmp_path, dict(SCENE, cloud={"layout": "file", "path": str(tmp_path / "a.npz")},
                                       sweep={"cloud.path": [str(tmp_path / "a.npz"), str(prev / "relaxed_cloud.npz")]}),
                        "swept.yaml")
    refused(capsys, ["run", str(swept), "--out", str(prev), "--quiet"], tmp_path,
            "contains an input file of the scene (cloud.path)", "relaxed_cloud.npz", "never")
    meshes = tmp_path / "mdata"
    meshes.mkdir()
    shutil.copy(Path(__file__).parents[1] / "scenes" / "meshes" / "capsule.stl", meshes / "capsule.stl")
    mesh = {"difference": [{"box": {"min": [-1, -1, -1], "max": [1, 1, 1]}},
                           {"mesh": {"path": str(meshes / "capsule.stl")}}]}
    scene = write_scene(tmp_path, dict(SCENE, dim=3, cloud={"n": 500, "domain": mesh}), "mesh.yaml")
    refused(capsys, ["run", str(scene), "--out", str(meshes), "--quiet", "--force"], tmp_path,
            "contains an input file of the scene (a mesh of cloud.domain)", "capsule.stl")
    refused(capsys, ["run", str(scene), "--out", str(meshes / "capsule.stl"), "--quiet", "--force"], tmp_path,
            "is an input file of the scene (a mesh of cloud.domain)")


@pytest.mark.parametrize("resume", [False, True])
def test_a_refused_run_leaves_an_interrupted_run_s_staging_folder_as_it_was(tmp_path, capsys, resume):
    """A hostile user's find: after an interrupted run, a run refused for its cloud (h of 0.05 dx: no neighbour;
    exit 2) removed the staging folder and its checkpoint (with --resume it rewrote its metrics.json and marker),
    so the corrected scene had nothing to go on from. The cloud's checks now come before the folder is touched."""
    from taichi_sph.app import ownership

    staging = tmp_path / "o.staging"
    (staging / "checkpoint").mkdir(parents=True)
    ownership.write_marker(staging, "0" * 16)
    (staging / "metrics.json").write_text(json.dumps({"name": "safe", "status": "failed",
                                                      "error": "interrupted (Ctrl-C)"}))
    (staging / "checkpoint" / "advect.npz").write_bytes(b"the state of an interrupted run")
    bad = write_scene(tmp_path, dict(SCENE, kernel={"h_factor": 0.05}))
    refused(capsys, ["run", str(bad), "--out", str(tmp_path / "o"), "--quiet"] + (["--resume"] if resume else []),
            tmp_path, "has no neighbour within the support")


def test_staging_cache_and_old_names_follow_the_same_rule(tmp_path, capsys):
    scene = write_scene(tmp_path, SCENE)
    user_folder(tmp_path / "o.staging")
    refused(capsys, ["run", str(scene), "--out", str(tmp_path / "o"), "--quiet"], tmp_path,
            "the staging folder", "o.staging", "thesis.tex")
    refused(capsys, ["run", str(scene), "--out", str(tmp_path / "x.staging"), "--quiet"], tmp_path,
            "is the staging folder of x")
    cache = user_folder(tmp_path / "cache")
    relax = write_scene(tmp_path, dict(SCENE, relax={"threshold": 1.0, "cache": True, "cache_dir": str(cache)}),
                        "relax.yaml")
    refused(capsys, ["run", str(relax), "--out", str(tmp_path / "p"), "--quiet"], tmp_path,
            "relax.cache_dir", "not a cache folder")
    # .DIR.taichi_sph-old<pid> (the name the old run folder is renamed to) already taken: it is left alone, and so
    # is a user's backup DIR.old3 (a name the recovery of a killed commit must never take for its own)
    out = tmp_path / "q"
    assert main(["run", str(scene), "--out", str(out), "--quiet"]) == 0
    taken = user_folder(tmp_path / f".q.taichi_sph-old{os.getpid()}")
    backup = tmp_path / "q.old3"
    import shutil
    shutil.copytree(out, backup)
    before, kept = tree(taken), tree(backup)
    assert main(["run", str(scene), "--out", str(out), "--quiet"]) == 0
    assert tree(taken) == before and tree(backup) == kept and not list(tmp_path.glob(".q.taichi_sph-old*.*"))


@pytest.mark.parametrize("name", ["../x", "/tmp/abs", "", ".", "..", "a/b", "sp ace", "x" * 101])
def test_name_must_be_a_plain_name(tmp_path, capsys, name):
    scene = write_scene(tmp_path, dict(SCENE, name=name))
    refused(capsys, ["validate", str(scene)], tmp_path, "name: expected a plain folder name")


# ------------------------------------------------------------------ one run at a time

SLOW = r"""
import contextlib, os, sys, time
from pathlib import Path
with contextlib.redirect_stdout(sys.stderr):   # importing the stage imports Taichi, which prints its banner
    import taichi_sph.app.stages.stokes as stokes
orig = stokes.run
def slow(ctx, cfg):   # tell the test the run is working, then wait until it says go on
    Path(os.environ["MARKER"]).write_text("started")
    t0 = time.monotonic()
    while not Path(os.environ["GO"]).exists() and time.monotonic() - t0 < 120:
        time.sleep(0.05)
    return orig(ctx, cfg)
stokes.run = slow
from taichi_sph.app.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_a_second_run_into_the_same_target_refuses_at_once_and_streams_stay_apart(tmp_path):
    scene = write_scene(tmp_path, SCENE)
    out, marker, go = tmp_path / "out", tmp_path / "marker", tmp_path / "go"
    env = dict(os.environ, MARKER=str(marker), GO=str(go))
    for k in ("ENABLE_TAICHI_HEADER_PRINT", "TI_LOG_LEVEL"):
        env.pop(k, None)
    first = subprocess.Popen([sys.executable, "-c", SLOW, "run", str(scene), "--out", str(out)], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    while not marker.exists():
        assert first.poll() is None, first.communicate()
        assert time.monotonic() - t0 < 120
        time.sleep(0.05)
    before = tree(tmp_path)
    second = subprocess.run([sys.executable, "-m", "taichi_sph", "run", str(scene), "--out", str(out), "--quiet"],
                            env=env, capture_output=True, text=True, timeout=60)
    assert second.returncode == 2 and "being written by another run" in second.stderr, second.stderr
    assert first.poll() is None and tree(tmp_path) == before   # at once, while the first works; nothing touched
    assert second.stdout == "" and "[Taichi]" not in second.stderr   # --quiet: no banner anywhere
    go.write_text("go")
    stdout, stderr = first.communicate(timeout=120)
    assert first.returncode == 0, stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "ok" and m["stokes"]["class"]["max"] > 0
    assert not list(tmp_path.glob("*.staging")) and not list(tmp_path.glob("*taichi_sph-lock"))
    # stdout holds the result line alone; Taichi's banner and the progress lines went to stderr
    assert stdout.splitlines() == [stdout.strip()] and stdout.startswith("safe: ok in ")
    assert "[Taichi]" in stderr and "[safe] stage stokes" in stderr


# ------------------------------------------------------------------ resume that cannot mix


def test_scene_hash_covers_what_changes_results_only(tmp_path):
    from taichi_sph.app.scene import load_scene, scene_hash
    from taichi_sph.core.layouts import make_cloud

    make_cloud("halton", 2, 50, [[0, 0], [1, 1]], layers=2, seed=1).save(tmp_path / "c.npz")
    base = dict(SCENE, cloud={"layout": "file", "path": "c.npz"})

    def h(data, arch="cpu", precision="f64"):
        return scene_hash(load_scene(write_scene(tmp_path, data, "h.yaml")), arch, precision)

    ref = h(base)
    assert h(dict(base, name="other")) == ref                                    # bookkeeping: not in the hash
    assert h(dict(base, runtime=dict(SCENE["runtime"], memory_limit=4.0))) == ref
    assert h(dict(base, kernel={"h_factor": 1.3})) != ref
    assert h(base, precision="f32") != ref and h(base, arch="cuda") != ref
    make_cloud("halton", 2, 50, [[0, 0], [1, 1]], layers=2, seed=2).save(tmp_path / "c.npz")
    assert h(base) != ref                                                        # same name, other contents


def test_resume_recomputes_a_run_whose_scene_changed_and_says_so(tmp_path, monkeypatch, capsys):
    import taichi_sph.app.stages.stokes as stokes

    orig, calls, failing = stokes.run, [], [True]

    def fail_second(ctx, cfg):
        calls.append(ctx.folder.name)
        if failing[0] and ctx.folder.name == "001":
            raise RuntimeError("boom")
        return orig(ctx, cfg)

    monkeypatch.setattr(stokes, "run", fail_second)
    data = dict(SCENE, name="sw", sweep={"kernel.h_factor": [1.2, 1.3, 1.4]})
    scene = write_scene(tmp_path, data)
    out = tmp_path / "out"
    assert main(["run", str(scene), "--out", str(out), "--quiet"]) == 1
    staging = tmp_path / "out.staging"
    runs = json.loads((staging / "metrics.json").read_text())["runs"]
    assert [r["status"] for r in runs] == ["ok", "failed", "ok"]
    (staging / "runs" / "000" / "old.png").write_bytes(b"an image of the other scene")
    # cloud.n edited (not swept) and one value fewer: the finished run 0 is recomputed (report.md says why),
    # nothing of the other scene's runs is left
    write_scene(tmp_path, dict(data, cloud=dict(SCENE["cloud"], n=120), sweep={"kernel.h_factor": [1.2, 1.3]}))
    calls.clear()
    failing[0] = False
    assert main(["run", str(scene), "--out", str(out), "--quiet", "--resume"]) == 0
    assert calls == ["000", "001"]
    m = json.loads((out / "metrics.json").read_text())
    assert m["resume"]["reused"] == [] and [r["index"] for r in m["resume"]["recomputed"]] == [0, 1]
    assert "its scene differs" in m["resume"]["recomputed"][0]["reason"]
    assert all(r["cloud"]["n_interior"] == 120 for r in m["runs"])   # no run of the other scene mixed in
    assert "recomputed because" in (out / "report.md").read_text()
    assert sorted(p.name for p in (out / "runs").iterdir()) == ["000", "001"]
    assert not (out / "runs" / "000" / "old.png").exists()


def test_help_says_what_resume_does(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "hashes the same" in text and "last checkpoint" in text and "--force" in text


# ------------------------------------------------------------------ budgets before work


@pytest.mark.parametrize("change, needles", ids=["n_1e9", "memory_limit", "dt_1e-9", "max_steps", "tiny_domain", "steps_overflow"], argvalues=[
    ({"cloud": {"layout": "halton", "n": 1_000_000_000}}, ["cloud.n", "GiB", "available"]),
    ({"runtime": {"arch": "cpu", "memory_limit": 0.001}}, ["runtime.memory_limit: 0.001 GiB is less than Python, "
                                                           "NumPy and Taichi take before the first node (about 0.3 GiB"]),
    ({"advect": {"dt": 1e-9, "t_end": 100.0}}, ["advect.dt", "1e+11 steps", "advect.max_steps"]),
    ({"advect": {"dt": 0.01, "t_end": 1.0, "max_steps": 10}}, ["advect.max_steps 10"]),
    ({"cloud": {"domain": [[0, 0], [1e-200, 1e-200]]}}, ["cloud.domain: its volume must be a positive float"]),
    ({"advect": {"dt": 1e-300, "t_end": 1e308}}, ["advect.dt", "inf steps"]),
])
def test_budgets_are_refused_before_work_by_run_and_validate(tmp_path, capsys, change, needles):
    scene = write_scene(tmp_path, dict(SCENE, **change))
    refused(capsys, ["validate", str(scene)], tmp_path, *needles)
    refused(capsys, ["run", str(scene), "--out", str(tmp_path / "o"), "--quiet"], tmp_path, *needles)


def test_dt_auto_beyond_max_steps_is_refused_and_adaptive_runs_stop_at_it(tmp_path, capsys):
    advect = {"t_end": 1.0, "max_steps": 3, "gamma": 0.1, "stokes_every": 0.5, "frames_every": 0.0}
    scene = write_scene(tmp_path, dict(SCENE, advect=advect), "fixed.yaml")
    refused(capsys, ["run", str(scene), "--out", str(tmp_path / "o"), "--quiet"], tmp_path,
            "advect.dt: auto chose dt", "steps to advect.t_end 1, more than advect.max_steps 3")
    # gamma 0: dopri5's stability bound asks for fewer than 3 steps (it is refused when it asks for more), its error
    # control for more
    scene = write_scene(tmp_path, dict(SCENE, advect=dict(advect, integrator="dopri5", gamma=0.0)), "adaptive.yaml")
    assert main(["run", str(scene), "--out", str(tmp_path / "a")]) == 1   # the controller stops at max_steps
    err = capsys.readouterr().err
    assert "advect.dt auto (dopri5, adaptive): about" in err and "(advect.max_steps 3)" in err, err
    assert "advect.max_steps 3 steps reached" in err, err


def test_the_package_own_long_refusals_are_not_cut():
    from taichi_sph.app.cli import capped

    # the stability refusal (~380 characters on one line) ends with the remedy
    text = "advect.dt: 0.05 is beyond the stability bound " + "x" * 300 + " or integrator: rkc / dopri5 (adaptive)"
    assert capped(text) == text
    assert len(capped("y" * 5000)) < 800


def test_kernel_names_are_the_kernel_table():
    """The scene's kernel.name choices, the support table the budget reads and the kernels' table name the same
    kernels."""
    import typing

    from taichi_sph.config import KERNEL_SUPPORT, KernelConfig
    from taichi_sph.core.kernels import KERNELS, SUPPORT

    assert set(typing.get_args(KernelConfig.model_fields["name"].annotation)) == set(KERNEL_SUPPORT) == set(KERNELS)
    assert SUPPORT == KERNEL_SUPPORT


# ------------------------------------------------------------------ every refusal speaks

BOMB = "a: &a [1,1,1,1,1,1,1,1,1]\n" + "".join(
    f"{c}: &{c} [{', '.join(['*' + p] * 9)}]\n" for p, c in zip("abcdef", "bcdefg")) + "stokes: {gradients: *g}\n"


@pytest.mark.parametrize("text, needles", ids=["seed_negative", "seed_huge", "duplicate_section", "duplicate_key",
                                                 "empty", "alias_bomb", "deep", "many_keys", "long_name"], argvalues=[
    ("runtime: {seed: -1}\n", ["runtime.seed", "greater than or equal to 0"]),
    ("runtime: {seed: 1099511627776}\n", ["runtime.seed", "less than or equal to 2147483647"]),
    ("stokes: {}\nstokes: {gradients: [r1]}\n", ["duplicate key 'stokes'", "line 1"]),
    ("cloud: {n: 100, n: 200}\n", ["duplicate key 'n'"]),
    ("", ["the scene file is empty"]),
    (BOMB, ["more than 100000 values"]),
    ("a: " + "[" * 1200 + "]" * 1200 + "\n", ["nested too deeply"]),
    ("cloud: {" + ", ".join(f"k{i}: {i}" for i in range(3000)) + "}\n", ["unknown key", "message cut"]),
    ("name: " + "x" * 5000 + "\n", ["name: expected a plain folder name"]),
])
def test_hostile_scene_files_are_refused_with_a_short_message(tmp_path, capsys, text, needles):
    scene = write_scene(tmp_path, text)
    refused(capsys, ["validate", str(scene)], tmp_path, *needles)
    if len(text) < 200:   # run reads the scene the same way (the long ones are slow to parse twice)
        refused(capsys, ["run", str(scene), "--out", str(tmp_path / "o"), "--quiet"], tmp_path, *needles)


@pytest.mark.parametrize("content, why", [
    (b"x,y,volume\n0.1,0.2,0.01\n", "not an .npz archive"),
    (b"PK\x03\x04 truncated zip", "not an .npz archive"),
    ("object", "cannot be read as numbers"),
    ("missing", "lacks array 'volume'"),
    ("shape", "x has shape (5,)"),
    ("npy", "holds a single array"),
])
def test_unreadable_cloud_files_are_refused_as_clouds(tmp_path, capsys, content, why):
    path = tmp_path / "cloud.npz"
    if content == "object":
        np.savez(path, x=np.array([{"a": 1}], dtype=object), volume=np.ones(1), fixed=np.zeros(1, bool))
    elif content == "missing":
        np.savez(path, x=np.zeros((3, 2)))
    elif content == "shape":
        np.savez(path, x=np.zeros(5), volume=np.ones(5), fixed=np.zeros(5, bool))
    elif content == "npy":
        with open(path, "wb") as fh:
            np.save(fh, np.zeros((3, 2)))
    else:
        path.write_bytes(content)
    scene = write_scene(tmp_path, dict(SCENE, cloud={"layout": "file", "path": "cloud.npz"}))
    for argv in (["validate", str(scene)], ["run", str(scene), "--out", str(tmp_path / "o"), "--quiet"]):
        refused(capsys, argv, tmp_path, f"cannot read {path} as a cloud: expected an .npz file with arrays x", why)


def test_a_cloud_refused_after_taichi_started_leaves_no_staging_folder(tmp_path, capsys):
    # two nodes 1e-13 apart: the file is read (its rows differ), the cloud's own check refuses them after Taichi began
    x = np.array([[0.5, 0.5], [0.5, 0.5 + 1e-13], [0.2, 0.2], [0.8, 0.2]])   # not on a line (readers.check_span)
    np.savez(tmp_path / "dup.npz", x=x, volume=np.full(4, 0.1), fixed=np.zeros(4, bool))
    scene = write_scene(tmp_path, dict(SCENE, cloud={"layout": "file", "path": "dup.npz"}))
    refused(capsys, ["run", str(scene), "--out", str(tmp_path / "o"), "--quiet"], tmp_path, "error:", "coincide at")


# ------------------------------------------------------------------ conventions


def test_version():
    from taichi_sph import __version__

    res = subprocess.run(["taichi-sph", "--version"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and res.stdout.strip() == f"taichi-sph {__version__}"


def test_a_full_disk_is_named_as_such(tmp_path, capsys, monkeypatch):
    import errno

    from taichi_sph.app import runner

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(runner, "run_scene", full)
    assert main(["run", str(write_scene(tmp_path, SCENE)), "--out", str(tmp_path / "o"), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "No space left on device" in err and "the disk of --out is full: free space there" in err


# ------------------------------------------------------------------ nested targets and the commit (a hostile round)


def test_an_out_inside_a_run_folder_is_refused(tmp_path, capsys):
    """Runs into DIR and DIR/sub at once: DIR's commit deleted DIR/sub, a finished sweep, or the staging folder of
    a sweep still running (which then committed without its first run, exit 0)."""
    scene = write_scene(tmp_path, SCENE)
    out = tmp_path / "X"
    assert main(["run", str(scene), "--out", str(out), "--quiet"]) == 0
    refused(capsys, ["run", str(scene), "--out", str(out / "sub"), "--quiet"], tmp_path,
            f"--out {out / 'sub'} is inside the run folder {out}", "--force writes there anyway")
    staging = tmp_path / "Y.staging"   # an interrupted run's staging folder holds a marker too
    staging.mkdir()
    (staging / ".taichi_sph-run").write_text("{}")
    refused(capsys, ["run", str(scene), "--out", str(staging / "runs" / "sub"), "--quiet"], tmp_path,
            f"is inside the run folder {staging}")


def test_a_commit_refuses_an_out_that_changed_during_the_run(tmp_path):
    """The target checked at the start may be something else at the commit (another run's output, a user's
    folder): the commit refuses with RunError and the results stay in the staging folder."""
    from taichi_sph.app.output import RunFolder
    from taichi_sph.errors import RunError

    run = RunFolder(tmp_path / "o", [])
    (run.path / "metrics.json").write_text('{"status": "ok"}')
    user_folder(tmp_path / "o")   # appears while the run computes
    before = tree(tmp_path / "o")
    with pytest.raises(RunError, match="it changed during the run; the results stay in"):
        run.commit()
    assert tree(tmp_path / "o") == before and (run.path / "metrics.json").is_file()


def test_a_commit_refuses_a_staging_folder_that_was_removed_during_the_run(tmp_path):
    """rm -rf of the staging folder during a run: its next writes made the folder again and the run committed
    what they wrote as ok, exit 0."""
    import shutil

    from taichi_sph.app.output import RunFolder
    from taichi_sph.errors import RunError

    run = RunFolder(tmp_path / "o", [])
    shutil.rmtree(run.path)
    (run.path / "plots").mkdir(parents=True)   # a later write remakes the folder
    with pytest.raises(RunError, match=r"was removed during the run \(its marker .taichi_sph-run is gone\): the run "
                                         "stops before its commit"):
        run.commit()
    assert not (tmp_path / "o").exists()


def test_the_atomic_writer_does_not_make_the_folders_above_its_file_again(tmp_path):
    """A run whose folder was removed (rm -rf of the current folder of a relative --out) made it, and the user's
    folders above it, again with its next write."""
    from taichi_sph.files import write_atomic

    write_atomic(tmp_path / "run" / "a.json", "{}")   # the file's own folder is made
    with pytest.raises(FileNotFoundError):
        write_atomic(tmp_path / "gone" / "run" / "a.json", "{}")
    assert not (tmp_path / "gone").exists()


def _run_while_removing(tmp_path, scene_text: str, wait_for: str):
    """Run a scene with a relative --out from a folder of its own and remove that folder once ``wait_for`` is in the
    log: (exit status, stderr)."""
    import shutil
    import subprocess
    import sys
    import time

    work = tmp_path / "work"
    work.mkdir()
    (work / "s.yaml").write_text(scene_text)
    log = tmp_path / "log"
    with open(log, "w") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "taichi_sph", "run", "s.yaml", "--out", "out"], cwd=work,
                                stdout=subprocess.DEVNULL, stderr=fh)
        deadline = time.time() + 120
        while wait_for not in log.read_text() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.05)
        shutil.rmtree(work)
        rc = proc.wait(timeout=300)
    return rc, log.read_text()


def test_a_command_from_a_removed_current_folder_is_refused(tmp_path):
    """From a current folder already removed, a run (even with an absolute --out) failed at exit 1 with a bare
    "FileNotFoundError: [Errno 2] No such file or directory"."""
    gone = tmp_path / "gone"
    script = ("import os, sys; os.chdir(sys.argv[1]); os.rmdir(sys.argv[1]); from taichi_sph.app.cli import main; "
              "sys.exit(main(sys.argv[2:]))")
    for args in (["run", str(Path(__file__).parents[1] / "scenes" / "relax_halton_2500.yaml"), "--out", str(tmp_path / "o")], ["validate", "x.yaml"]):
        gone.mkdir()
        proc = subprocess.run([sys.executable, "-c", script, str(gone), *args], capture_output=True, text=True)
        assert proc.returncode == 2, proc.stderr
        assert "error: the current folder was removed: change to a folder that exists" in proc.stderr
    assert not (tmp_path / "o").exists() and not (tmp_path / "o.staging").exists()


@pytest.mark.parametrize("sweep", [False, True])
def test_a_run_whose_folder_is_removed_stops_and_makes_nothing_again(tmp_path, sweep):
    """The current folder of a relative --out removed during a run: the run went on, its writes made the folder
    (and the user's folder above it) again, a sweep ran every remaining run into it, and the message said "the run
    left no staging folder with a record". Now the run stops with StagingLost (exit 1) and makes nothing again."""
    grid = "sweep: {relax.threshold: [0.5, 0.4, 0.3]}\n" if sweep else ""
    text = ("name: gone\ncloud: {layout: halton, n: 3000}\n"
            "relax: {gradient: class, threshold: 0.3, method: descent, max_iterations: 1500}\n"
            "stokes: {gradients: [class]}\n" + grid)
    rc, err = _run_while_removing(tmp_path, text, "stage relax")
    assert rc == 1, err
    assert "StagingLost: " in err and "was removed during the run" in err, err
    assert "left no staging folder" not in err
    if sweep:
        assert "the run stops after run 1 of 3" in err and "run 2/3" not in err, err
        assert "run 1/3 failed: FileNotFoundError" in err, err
    assert not (tmp_path / "work").exists()


def test_a_commit_leaves_no_temporary_file_of_a_killed_writer(tmp_path):
    """A SIGKILL while a file was written left .tmp<pid>.name in the staging folder; --resume carried it into DIR."""
    from taichi_sph.app.output import RunFolder

    run = RunFolder(tmp_path / "o", [])
    (run.path / "plots").mkdir()
    (run.path / "plots" / ".tmp99999.relax_after.png").write_bytes(b"")
    (run.path / ".tmp99999.metrics.json").write_text("{")
    (run.path / "metrics.json").write_text('{"status": "ok"}')
    run.commit()
    assert sorted(p.name for p in (tmp_path / "o").rglob("*")) == [".taichi_sph-run", "metrics.json", "plots"]


def test_signals_wait_for_a_commit(tmp_path, monkeypatch):
    """SIGTERM between the commit's two renames left DIR missing (the earlier one in DIR.old<pid>) with exit 143, and
    'the earlier output folder is untouched'. The commit now ends first; the signal is dropped, the run is done."""
    from taichi_sph.app import output
    from taichi_sph.app.output import RunFolder

    out = tmp_path / "o"
    first = RunFolder(out, [])
    (first.path / "metrics.json").write_text('{"status": "ok", "run": 1}')
    first.commit()
    run = RunFolder(out, [])
    (run.path / "metrics.json").write_text('{"status": "ok", "run": 2}')
    real = os.replace

    def replace_then_signal(a, b):
        real(a, b)
        os.kill(os.getpid(), signal.SIGTERM)   # after DIR moved away, before the staging folder moves in

    def raise_on_term(signum, frame):
        raise KeyboardInterrupt("SIGTERM")

    old = signal.signal(signal.SIGTERM, raise_on_term)
    try:
        monkeypatch.setattr(output.os, "replace", replace_then_signal)
        assert run.commit() == out
    finally:
        signal.signal(signal.SIGTERM, old)
    assert json.loads((out / "metrics.json").read_text())["run"] == 2 and not list(tmp_path.glob(".o.*"))


@pytest.mark.parametrize("killed", ["between the renames", "while removing the old folder"])
def test_a_commit_killed_midway_is_finished_by_the_next_run(tmp_path, capsys, killed):
    """SIGKILL in a commit left DIR missing and the earlier DIR in DIR.old<pid> for good (between the renames), or a
    full copy of it there (while removing it). The next run into DIR puts it back or removes it."""
    scene = write_scene(tmp_path, SCENE)
    out = tmp_path / "o"
    assert main(["run", str(scene), "--out", str(out), "--quiet"]) == 0
    before = tree(out)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()   # a pid no process has now
    old = tmp_path / f".o.taichi_sph-old{dead}"
    if killed == "between the renames":
        out.rename(old)
        bad = write_scene(tmp_path, dict(SCENE, kernel={"h_factor": 0.05}), "bad.yaml")   # refused at its cloud
        assert main(["run", str(bad), "--out", str(out)]) == 2
        assert tree(out) == before and not old.exists()
        assert f"put back from .o.taichi_sph-old{dead}" in capsys.readouterr().err
    else:
        import shutil

        shutil.copytree(out, old)
        assert main(["run", str(scene), "--out", str(out), "--quiet"]) == 0
        assert not old.exists()


def test_a_write_that_fails_names_its_file(tmp_path):
    """ulimit -f: 'OSError: [Errno 27] File too large', no file named (a library's write raises without one)."""
    import errno

    from taichi_sph.files import atomic_path

    with pytest.raises(OSError) as err, atomic_path(tmp_path / "stokes.png"):
        raise OSError(errno.EFBIG, "File too large")
    assert err.value.errno == errno.EFBIG and err.value.filename == str(tmp_path / "stokes.png")
    assert list(tmp_path.iterdir()) == []


def test_a_lock_that_cannot_be_written_is_not_left_behind(tmp_path, monkeypatch):
    """A full disk: the lock's pid line failed to write, and the empty lock file stayed (before any run)."""
    import errno

    from taichi_sph.app import ownership

    def full(fd, data, offset):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(ownership.os, "pwrite", full)
    with pytest.raises(OSError, match="No space left"), ownership.target_lock(tmp_path / "o"):
        pass
    assert not list(tmp_path.glob("*taichi_sph-lock"))


def test_a_staging_folder_that_cannot_be_written_is_refused_as_an_output_path(tmp_path, capsys, monkeypatch):
    """An immutable or read-only staging folder left by an interrupted run: --resume failed with exit 1 and a
    PermissionError traceback line (conventions §5: an output path that cannot be written is exit 2)."""
    import errno

    from taichi_sph.app import ownership

    def denied(folder, scene_hash):
        raise PermissionError(errno.EPERM, "Operation not permitted", str(folder / ".tmp1.x"))

    monkeypatch.setattr(ownership, "write_marker", denied)
    scene = write_scene(tmp_path, SCENE)
    err = refused(capsys, ["run", str(scene), "--out", str(tmp_path / "o"), "--quiet"], tmp_path,
                  f"the staging folder {tmp_path / 'o.staging'}: cannot write there (Operation not permitted",
                  "make it writable or choose another --out")
    assert "Traceback" not in err


def test_a_refused_run_leaves_no_folder_it_made_for_its_output(tmp_path, capsys, monkeypatch):
    """The lock's folder was made, with its parents, before the scene's cloud was read: a refused run left zz/
    behind (a hostile user's find, 2026-12-25); a folder that was there before stays."""
    x = np.array([[0.5, 0.5], [0.5, 0.5 + 1e-13], [0.2, 0.2], [0.8, 0.2]])   # refused under the lock
    np.savez(tmp_path / "dup.npz", x=x, volume=np.full(4, 0.1), fixed=np.zeros(4, bool))
    scene = write_scene(tmp_path, dict(SCENE, cloud={"layout": "file", "path": "dup.npz"}))
    monkeypatch.chdir(tmp_path)
    refused(capsys, ["run", str(scene), "--out", "zz/yy/xx", "--quiet"], tmp_path, "coincide at")
    refused(capsys, ["run", str(scene), "--quiet"], tmp_path, "coincide at")   # no outputs/ left
    (tmp_path / "zz").mkdir()
    refused(capsys, ["run", str(scene), "--out", "zz/yy/xx", "--quiet"], tmp_path, "coincide at")


def test_an_out_name_too_long_for_the_lock_is_named_as_such(tmp_path, capsys):
    """A 240-byte name (a file name holds 255) failed as 'cannot write there (File name too long: .../.ccc...)', the
    lock's name being 17 bytes longer."""
    scene = write_scene(tmp_path, SCENE)
    refused(capsys, ["run", str(scene), "--out", str(tmp_path / ("c" * 240)), "--quiet"], tmp_path,
            "its name is 240 bytes long, more than 229")


def test_resume_into_the_staging_folder_of_another_kind_of_run_starts_afresh(tmp_path, capsys):
    """--resume of a single run into a sweep's staging folder committed the sweep's runs/ beside it, and a sweep
    resumed into a single run's committed its checkpoint/ (a hostile user's find, 2026-12-25)."""
    single = write_scene(tmp_path, SCENE)
    sweep = write_scene(tmp_path, dict(SCENE, sweep={"cloud.n": [100, 144]}), "sweep.yaml")
    staging = tmp_path / "o.staging"
    staging.mkdir()
    ownership.write_marker(staging, "somehash")
    (staging / "runs" / "000").mkdir(parents=True)
    (staging / "runs" / "000" / "metrics.json").write_text('{"status": "ok", "scene_hash": "x"}')
    assert main(["run", str(single), "--out", str(tmp_path / "o"), "--resume", "--quiet"]) == 0
    assert not (tmp_path / "o" / "runs").exists() and (tmp_path / "o" / "metrics.json").is_file()
    staging.mkdir()
    ownership.write_marker(staging, "somehash")
    (staging / "checkpoint").mkdir()
    (staging / "checkpoint" / "advect.npz").write_bytes(b"not this sweep's")
    assert main(["run", str(sweep), "--out", str(tmp_path / "o"), "--resume", "--quiet"]) == 0
    assert not (tmp_path / "o" / "checkpoint").exists() and len(list((tmp_path / "o" / "runs").iterdir())) == 2


def test_a_sweep_stopped_before_its_record_says_what_its_staging_folder_holds(tmp_path):
    """On a full disk a sweep's message said 'the run left no staging folder with a record' where two finished runs
    were there for --resume."""
    from taichi_sph.app.cli import _what_is_kept

    staging = tmp_path / "o.staging"
    for k in range(2):
        (staging / "runs" / f"{k:03d}").mkdir(parents=True)
        (staging / "runs" / f"{k:03d}" / "metrics.json").write_text('{"status": "ok"}')
    assert _what_is_kept(staging, "kept") == (f"the staging folder {staging} holds the records of 2 runs, which "
                                              "--resume reuses where they finished")
    assert _what_is_kept(tmp_path / "none.staging", "kept").startswith("the run left no staging folder")


def test_a_polygon_s_vertices_file_is_an_input_no_run_removes(tmp_path, capsys):
    t = np.linspace(0, 2 * np.pi, 50, endpoint=False)
    (tmp_path / "o").mkdir()
    np.savetxt(tmp_path / "o" / "outline.csv", np.c_[0.5 + 0.4 * np.cos(t), 0.5 + 0.4 * np.sin(t)], delimiter=",")
    scene = write_scene(tmp_path, dict(SCENE, cloud={"layout": "halton", "n": 200,
                                                     "domain": {"polygon": {"vertices": "o/outline.csv"}}}))
    refused(capsys, ["run", str(scene), "--out", str(tmp_path / "o"), "--force", "--quiet"], tmp_path,
            "contains an input file of the scene (a polygon's vertices file of cloud.domain)")


# ------------------------------------------------------------------ a hostile user's round of 2026-12-25 (h53c)


@pytest.mark.parametrize("where", ["a", "deep/a"])
def test_a_folder_holding_a_live_run_is_never_replaced_even_with_force(tmp_path, capsys, where):
    """`run --out P --force` while a sweep into P/a ran: P was replaced, the sweep's staging folder and its lock
    deleted under it (StagingLost, its finished runs gone); without --force the refusal listed .a.taichi_sph-lock and
    a.staging/ as "entries that no run writes". Now a target holding (at any depth) the lock of a live run is refused,
    --force or not, naming that run's target; so is an --out inside the live run's folder or staging folder."""
    scene = write_scene(tmp_path, SCENE)
    par = tmp_path / "par"
    live = par / where
    live.parent.mkdir(parents=True)
    with ownership.target_lock(live):   # the other run (its flock, as a second process holds it)
        staging = ownership.staging_path(live)
        (staging / "runs" / "000").mkdir(parents=True)
        ownership.write_marker(staging, "0" * 16)
        (staging / "runs" / "000" / "metrics.json").write_text('{"status": "ok"}')
        before = tree(tmp_path)
        for extra in ([], ["--force"]):
            assert main(["run", str(scene), "--out", str(par), "--quiet", *extra]) == 2
            err = capsys.readouterr().err
            assert f"{par} holds {live}, which another run is writing now (taichi_sph lock: pid {os.getpid()}" in err
            assert "--force or not" in err and "Traceback" not in err
            assert tree(tmp_path) == before
        for inside in (staging / "runs", live / "sub"):
            assert main(["run", str(scene), "--out", str(inside), "--quiet", "--force"]) == 2
            err = capsys.readouterr().err
            assert f"is inside {inside.parent}, which another run is writing now" in err and "--force or not" in err
            assert tree(tmp_path) == before
    # once that run is over (its lock free), --force replaces the folder as before
    assert main(["run", str(scene), "--out", str(par), "--quiet", "--force"]) == 0
    assert (par / "metrics.json").is_file() and not staging.exists()


def test_a_user_folder_whose_metrics_json_has_a_status_is_not_a_run_folder(tmp_path, capsys):
    """A user's folder (their metrics.json with a "status" key, report.md, PNGs) was taken for a run folder from
    before the marker and replaced without --force. Only a metrics.json as the package writes it (a name and a
    status ok, failed or running) makes an unmarked folder a run folder now."""
    scene = write_scene(tmp_path, SCENE)
    mine = tmp_path / "uf"
    (mine / "plots").mkdir(parents=True)
    (mine / "metrics.json").write_text('{"status": "draft", "author": "me"}')
    (mine / "report.md").write_text("# my thesis notes")
    (mine / "figure_from_my_paper.png").write_bytes(b"\x89PNG mine")
    (mine / "plots" / "fig2.png").write_bytes(b"\x89PNG mine too")
    refused(capsys, ["run", str(scene), "--out", str(mine), "--quiet"], tmp_path, str(mine),
            "not a run folder", "a metrics.json that taichi_sph did not write", "--force")
    (mine / "metrics.json").write_text('{"name": "thesis", "status": 3}')   # a name, but no status of a run
    refused(capsys, ["run", str(scene), "--out", str(mine), "--quiet"], tmp_path, "not a run folder")
    old = tmp_path / "old"   # a run folder from before the marker (every version writes name and status)
    (old / "plots").mkdir(parents=True)
    (old / "metrics.json").write_text(json.dumps({"name": "old", "status": "failed", "error": "x"}))
    (old / "plots" / "a.png").write_bytes(b"png")
    assert main(["run", str(scene), "--out", str(old), "--quiet"]) == 0
    assert json.loads((old / "metrics.json").read_text())["status"] == "ok"


def _chattr(path: Path, flag: str) -> bool:
    try:
        return subprocess.run(["chattr", flag, str(path)], capture_output=True).returncode == 0
    except OSError:
        return False


@pytest.mark.parametrize("which", ["out", "staging"])
def test_an_out_that_cannot_be_renamed_is_refused_before_the_run(tmp_path, capsys, which):
    """An immutable --out (chattr +i: even root cannot rename it): the whole run computed, then exit 1 with a bare
    PermissionError at the commit. Now exit 2 before anything is computed ("cannot write there"), as for a staging
    folder that cannot be written; nothing is touched."""
    scene = write_scene(tmp_path, SCENE)
    out = tmp_path / "ro"
    target = out if which == "out" else ownership.staging_path(out)
    target.mkdir()
    if which == "staging":
        ownership.write_marker(target, "0" * 16)
    if not _chattr(target, "+i"):
        pytest.skip("chattr +i needs root and a file system that supports it")
    try:
        if os.access(target, os.W_OK):
            pytest.skip("this file system does not report an immutable folder as read-only")
        refused(capsys, ["run", str(scene), "--out", str(out), "--quiet"], tmp_path,
                f"--out (or the folder of name:) {out}: cannot write there ({target} is read-only or immutable",
                "make it writable or choose another --out")
    finally:
        _chattr(target, "-i")


def test_dotdot_after_a_symbolic_link_is_read_as_the_os_reads_it(tmp_path, capsys, monkeypatch):
    """`--out D/S/..` with S a link to the current folder was read lexically (os.path.abspath): the package wrote to
    D where the shell means the current folder's parent, and with --force replaced D and the user's files in it."""
    work = tmp_path / "real" / "work"
    work.mkdir(parents=True)
    scene = write_scene(work, SCENE)
    monkeypatch.chdir(work)
    d = user_folder(tmp_path / "D")
    (d / "S").symlink_to(work)
    refused(capsys, ["run", str(scene), "--out", f"{d}/S/..", "--quiet", "--force"], tmp_path,
            f"--out (or the folder of name:) {tmp_path / 'real'} contains the current folder", "never")
    before = tree(d)
    assert main(["run", str(scene), "--out", f"{d}/S/../res", "--quiet"]) == 0
    assert (tmp_path / "real" / "res" / "metrics.json").is_file() and tree(d) == before
    assert ownership.absolute(f"{d}/S/../res") == tmp_path / "real" / "res"
    assert ownership.absolute(f"{d}/T/../res") == d / "res"   # no link: as lexically
