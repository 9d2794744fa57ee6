"""``run --runs`` computes only the named runs of a sweep (the others listed as skipped, the fits over what
finished), and ``--resume`` then reuses the finished runs of the committed folder as well as of the staging
folder, computing only the rest (docs/studies.md)."""

import json
import shutil

import pytest

from taichi_sph.app.cli import main

SCENE = """
name: sel
cloud: {layout: jittered, n: 100}
stokes: {gradients: [class]}
sweep:
  executor: serial
  cloud.n: [100, 200, 400]
fits:
  - {name: order, y: stokes.class.mean, x: cloud.h}
outputs: {image: false, plots: false}
"""


def _metrics(folder):
    return json.loads((folder / "metrics.json").read_text())


def test_runs_then_resume_adds_the_rest(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("TI_CPU_MAX_NUM_THREADS", "1")
    scene, out = tmp_path / "sel.yaml", tmp_path / "o"
    scene.write_text(SCENE)
    assert main(["run", str(scene), "--out", str(out), "--arch", "cpu", "--quiet", "--runs", "0,2"]) == 0
    part = _metrics(out)
    assert part["skipped"] == [1]
    assert [r["params"]["cloud.n"] for r in part["runs"]] == [100, 400]
    assert not (out / "runs" / "001").exists()
    assert len(part["fits"][0]["data"]["y"]) == 2   # a fit over the finished runs only
    assert "left out by --runs" in (out / "report.md").read_text()
    stamp = (out / "runs" / "000" / "metrics.json").read_bytes()

    assert main(["run", str(scene), "--out", str(out), "--arch", "cpu", "--quiet", "--resume"]) == 0
    full = _metrics(out)
    assert full["resume"]["reused"] == [0, 2] and full["resume"]["recomputed"] == []
    assert "skipped" not in full
    assert [r["params"]["cloud.n"] for r in full["runs"]] == [100, 200, 400]
    assert (out / "runs" / "000" / "metrics.json").read_bytes() == stamp   # reused, not recomputed
    assert full["runs"][0]["stokes"] == part["runs"][0]["stokes"]
    assert len(full["fits"][0]["data"]["y"]) == 3

    plain = tmp_path / "plain"   # the same sweep in one go gives the same results
    assert main(["run", str(scene), "--out", str(plain), "--arch", "cpu", "--quiet"]) == 0
    assert [r["stokes"] for r in _metrics(plain)["runs"]] == [r["stokes"] for r in full["runs"]]


@pytest.mark.parametrize("spec, says", [("0-9", "outside the sweep's runs 0-2"), ("a", "expected run indices"),
                                        ("2-1", "'2-1' ends before it starts; expected a range low-high such as 1-2"),
                                        ("3-1", "'3-1' ends before it starts"),   # its end past the runs too
                                        ("-1", "expected run indices")])
def test_bad_runs_refused(tmp_path, capsys, spec, says):
    scene, out = tmp_path / "sel.yaml", tmp_path / "o"
    scene.write_text(SCENE)
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["run", str(scene), "--out", str(out), "--arch", "cpu", "--quiet", f"--runs={spec}"]) == 2
    err = capsys.readouterr().err
    assert "--runs" in err and says in err
    assert (out / "keep.txt").read_text() == "mine" and not (tmp_path / "o.staging").exists()


def test_runs_refused_for_a_single_run(tmp_path, capsys):
    scene = tmp_path / "one.yaml"
    scene.write_text("name: one\ncloud: {layout: jittered, n: 100}\nstokes: {}\n")
    assert main(["run", str(scene), "--out", str(tmp_path / "o"), "--runs", "0"]) == 2
    assert "not a sweep" in capsys.readouterr().err


def test_resume_carries_an_unfinished_runs_checkpoint(tmp_path, monkeypatch):
    """A run left unfinished in a committed sweep (skipped by --runs, its checkpoint kept) is carried into the
    new staging folder by --resume, so it goes on from its checkpoint instead of starting over."""
    from taichi_sph.app import sweep
    from taichi_sph.app.scene import expand_sweep, load_scene

    path = tmp_path / "sel.yaml"
    path.write_text(SCENE)
    combos = list(expand_sweep(load_scene(path)))
    prev, staging = tmp_path / "o", tmp_path / "o.staging"
    ck = prev / "runs" / "001" / "checkpoint"
    ck.mkdir(parents=True)
    (ck / "advect.npz").write_bytes(b"state")
    info = {"arch": "x64", "precision": "f64"}
    task = sweep.RunTask(1, 3, combos[1][0], combos[1][1], staging, info, True, None)
    assert sweep._from_previous(task, prev, {}) is None   # not finished: not reused ...
    assert (staging / "runs" / "001" / "checkpoint" / "advect.npz").read_bytes() == b"state"   # ... but carried
    (staging / "runs" / "001" / "checkpoint" / "advect.npz").write_bytes(b"newer")
    sweep._from_previous(task, prev, {})   # what the staging folder already holds of a run is never overwritten
    assert (staging / "runs" / "001" / "checkpoint" / "advect.npz").read_bytes() == b"newer"


def test_a_grown_sweep_reuses_its_runs_by_scene_hash(tmp_path, monkeypatch):
    """A value added to a sweep's list moves the indices; --resume over the committed folder finds each
    finished run by its scene hash, wherever it was, and computes only the new combination."""
    monkeypatch.setenv("TI_CPU_MAX_NUM_THREADS", "1")
    scene, out = tmp_path / "sel.yaml", tmp_path / "o"
    scene.write_text(SCENE.replace("[100, 200, 400]", "[100, 400]"))
    assert main(["run", str(scene), "--out", str(out), "--arch", "cpu", "--quiet"]) == 0
    before = _metrics(out)
    scene.write_text(SCENE)
    assert main(["run", str(scene), "--out", str(out), "--arch", "cpu", "--quiet", "--resume"]) == 0
    after = _metrics(out)
    assert after["resume"]["reused"] == [0, 2]
    assert [r["params"]["cloud.n"] for r in after["runs"]] == [100, 200, 400]
    assert after["runs"][2]["stokes"] == before["runs"][1]["stokes"]
    assert after["runs"][2]["timings"] == before["runs"][1]["timings"]   # reused: the first computation's
    assert after["runs"][2]["folder"] == "runs/002"
    assert json.loads((out / "runs" / "002" / "metrics.json").read_text())["folder"] == "runs/002"


def test_a_run_is_copied_whole_or_not_at_all(tmp_path):
    """A finished run carried from the committed folder appears under its name only once copied whole; a
    half copy left by an interrupted resume (runs/<i>.part) is replaced, never taken for the run."""
    from taichi_sph.app import sweep

    src, dst = tmp_path / "o" / "runs" / "001", tmp_path / "o.staging" / "runs" / "001"
    (src / "plots").mkdir(parents=True)
    (src / "metrics.json").write_text('{"status": "ok"}')
    (src / "plots" / "a.png").write_bytes(b"png")
    half = dst.with_name("001.part")
    half.mkdir(parents=True)
    (half / "metrics.json").write_text('{"status": "ok"}')   # an interrupted copy: no plots
    sweep._copy_run(src, dst)
    assert (dst / "plots" / "a.png").read_bytes() == b"png" and not half.exists()


def test_resume_reuses_the_finished_runs_of_a_folder_that_lost_its_metrics(tmp_path, monkeypatch):
    """A hostile user's find: with DIR/metrics.json deleted, --resume recomputed every run although each
    runs/*/metrics.json was intact (for the gamma-h study, hours)."""
    monkeypatch.setenv("TI_CPU_MAX_NUM_THREADS", "1")
    scene, out = tmp_path / "sel.yaml", tmp_path / "o"
    scene.write_text(SCENE)
    assert main(["run", str(scene), "--out", str(out), "--arch", "cpu", "--quiet"]) == 0
    (out / "metrics.json").unlink()
    assert main(["run", str(scene), "--out", str(out), "--arch", "cpu", "--quiet", "--resume"]) == 0
    assert _metrics(out)["resume"] == {"reused": [0, 1, 2], "recomputed": []}


def test_resume_of_an_interrupted_sweep_keeps_finished_runs_whose_index_moved(tmp_path, monkeypatch, capsys):
    """A hostile user's find: a sweep left in staging (some runs failed), its list then grown at the front and
    resumed. The finished n = 200 run sat in runs/000 of the staging folder, was deleted at index 0 ("its scene
    differs") and computed again as run 1. Now it is found by its hash and moved, not recomputed."""
    monkeypatch.setenv("TI_CPU_MAX_NUM_THREADS", "1")
    scene, out = tmp_path / "sel.yaml", tmp_path / "o"
    scene.write_text(SCENE.replace("cloud.n: [100, 200, 400]", "cloud.n: [200, 400]\n  kernel.h_factor: [1.2, 0.4]"))
    assert main(["run", str(scene), "--out", str(out), "--arch", "cpu", "--quiet"]) == 1   # h 0.4 dx: no neighbours
    staging = out.with_name("o.staging")
    stamp = (staging / "runs" / "000" / "metrics.json").read_text()
    assert json.loads(stamp)["params"] == {"cloud.n": 200, "kernel.h_factor": 1.2}
    scene.write_text(SCENE.replace("cloud.n: [100, 200, 400]", "cloud.n: [100, 200, 400]\n  kernel.h_factor: [1.2]"))
    assert main(["run", str(scene), "--out", str(out), "--arch", "cpu", "--quiet", "--resume"]) == 0
    m = _metrics(out)
    assert m["resume"]["reused"] == [1, 2] and m["resume"]["recomputed"] == []
    moved = json.loads((out / "runs" / "001" / "metrics.json").read_text())
    assert moved["stokes"] == json.loads(stamp)["stokes"] and moved["timings"] == json.loads(stamp)["timings"]
    assert moved["folder"] == "runs/001"
    assert not (out / "runs.held").exists() and not list(out.glob("runs.*"))   # no held run left


def test_runs_without_resume_keeps_the_finished_runs_it_leaves_out(tmp_path, monkeypatch):
    """`--runs 0` on a finished sweep without --resume: the docs say a run left out keeps what its folder holds,
    but runs 1 and 2 were deleted with the old folder (no copy). Now they are kept (listed under `kept`); the run
    named is computed again."""
    monkeypatch.setenv("TI_CPU_MAX_NUM_THREADS", "1")
    scene, out = tmp_path / "sel.yaml", tmp_path / "o"
    scene.write_text(SCENE)
    assert main(["run", str(scene), "--out", str(out), "--arch", "cpu", "--quiet"]) == 0
    before = {i: (out / "runs" / f"{i:03d}" / "metrics.json").read_text() for i in range(3)}
    assert main(["run", str(scene), "--out", str(out), "--arch", "cpu", "--quiet", "--runs", "0"]) == 0
    m = _metrics(out)
    assert m["kept"] == [1, 2] and m["skipped"] == [] and len(m["runs"]) == 3
    for i in (1, 2):
        assert (out / "runs" / f"{i:03d}" / "metrics.json").read_text() == before[i]
    again = json.loads((out / "runs" / "000" / "metrics.json").read_text())
    assert again["timings"] != json.loads(before[0])["timings"]   # computed again
    assert len(m["fits"][0]["data"]["y"]) == 3


def test_reused_runs_take_the_params_of_the_grown_sweep(tmp_path, monkeypatch):
    """A sweep over n, grown with --resume by a second key whose first value is the default: the reused runs kept
    params without kernel.h_factor, so the fit `by: [kernel.h_factor]` made a group None of the old runs and lost
    the group 1.2's new point. Now every run has the sweep's params and the groups are those of a sweep run in
    one go."""
    monkeypatch.setenv("TI_CPU_MAX_NUM_THREADS", "1")
    scene, out = tmp_path / "sel.yaml", tmp_path / "o"
    scene.write_text(SCENE.replace("cloud.n: [100, 200, 400]", "cloud.n: [100, 200]"))
    assert main(["run", str(scene), "--out", str(out), "--arch", "cpu", "--quiet"]) == 0
    grown = SCENE.replace("cloud.n: [100, 200, 400]", "cloud.n: [100, 200, 400]\n  kernel.h_factor: [1.2, 1.5]")
    grown = grown.replace("x: cloud.h}", "x: cloud.h, by: [kernel.h_factor]}")
    scene.write_text(grown)
    assert main(["run", str(scene), "--out", str(out), "--arch", "cpu", "--quiet", "--resume"]) == 0
    m = _metrics(out)
    assert m["resume"]["reused"] == [0, 2]
    assert all(set(r["params"]) == {"cloud.n", "kernel.h_factor"} for r in m["runs"])
    assert json.loads((out / "runs" / "000" / "metrics.json").read_text())["params"] == \
        {"cloud.n": 100, "kernel.h_factor": 1.2}
    groups = {f["by"]["kernel.h_factor"]: len(f["data"]["y"]) for f in m["fits"]}
    assert groups == {1.2: 3, 1.5: 3}
    assert "| folder | cloud.n | kernel.h_factor |" in (out / "report.md").read_text()


def test_a_value_removed_from_a_sweep_keeps_its_finished_run_until_it_comes_back(tmp_path, monkeypatch):
    """Outputs never destroy user data: a --resume with a shortened list deleted the finished runs of the values
    left out (with the old folder). They are now kept in runs.held/<hash>, and reused when the value returns."""
    monkeypatch.setenv("TI_CPU_MAX_NUM_THREADS", "1")
    scene, out = tmp_path / "sel.yaml", tmp_path / "o"
    scene.write_text(SCENE)
    run = ["run", str(scene), "--out", str(out), "--arch", "cpu", "--quiet", "--resume"]
    assert main(run[:-1]) == 0
    first = (out / "runs" / "002" / "metrics.json").read_text()
    scene.write_text(SCENE.replace("cloud.n: [100, 200, 400]", "cloud.n: [100, 200]"))
    assert main(run) == 0
    m = _metrics(out)
    assert m["resume"]["reused"] == [0, 1] and len(m["resume"]["held"]) == 1 and len(m["runs"]) == 2
    h = m["resume"]["held"][0]
    assert json.loads((out / "runs.held" / h / "metrics.json").read_text())["stokes"] == json.loads(first)["stokes"]
    assert not (out / "runs" / "002").exists()
    scene.write_text(SCENE)
    assert main(run) == 0
    m = _metrics(out)
    assert m["resume"] == {"reused": [0, 1, 2], "recomputed": []}
    again = json.loads((out / "runs" / "002" / "metrics.json").read_text())
    assert again["timings"] == json.loads(first)["timings"] and again["folder"] == "runs/002"
    assert not (out / "runs.held").exists()


def test_a_held_copy_cut_short_is_never_taken_for_a_finished_run(tmp_path, monkeypatch):
    """A Ctrl-C while a finished run is copied into runs.held/ leaves <hash>.part, whose metrics.json may already
    say ok while its other files are missing. It was found by its hash and reused when the value came back."""
    monkeypatch.setenv("TI_CPU_MAX_NUM_THREADS", "1")
    scene, out = tmp_path / "sel.yaml", tmp_path / "o"
    scene.write_text(SCENE)
    run = ["run", str(scene), "--out", str(out), "--arch", "cpu", "--quiet", "--resume"]
    assert main(run[:-1]) == 0
    scene.write_text(SCENE.replace("cloud.n: [100, 200, 400]", "cloud.n: [100, 200]"))
    assert main(run) == 0
    h = _metrics(out)["resume"]["held"][0]
    whole = out / "runs.held" / h
    cut = whole.with_name(h + ".part")
    whole.rename(cut)
    kept = [p for p in cut.iterdir() if p.name != "metrics.json"]
    assert kept   # the run wrote more than its metrics
    for p in kept:
        p.unlink() if p.is_file() else shutil.rmtree(p)
    scene.write_text(SCENE)
    assert main(run) == 0
    m = _metrics(out)
    assert m["resume"]["reused"] == [0, 1] and [r["index"] for r in m["resume"]["recomputed"]] == []
    assert sorted(p.name for p in (out / "runs" / "002").iterdir()) == sorted(
        p.name for p in (out / "runs" / "001").iterdir())
    assert not list(out.glob("runs.held*"))


def test_resume_of_a_finished_sweep_says_why_each_edited_run_is_recomputed(tmp_path, monkeypatch, capsys):
    """A hostile reader's find: after an edit of the scene, --resume of a committed sweep recomputed every run with
    resume.recomputed empty and no word why (the docs promise the reason, as for an interrupted sweep)."""
    monkeypatch.setenv("TI_CPU_MAX_NUM_THREADS", "1")
    scene, out = tmp_path / "sel.yaml", tmp_path / "o"
    scene.write_text(SCENE)
    run = ["run", str(scene), "--out", str(out), "--arch", "cpu", "--resume"]
    assert main(run[:-1] + ["--quiet"]) == 0
    old = [json.loads((out / "runs" / f"00{i}" / "metrics.json").read_text())["scene_hash"] for i in range(3)]
    scene.write_text(SCENE.replace("gradients: [class]", "gradients: [class, r0]"))
    capsys.readouterr()
    assert main(run) == 0
    m, err = _metrics(out), capsys.readouterr().err
    assert isinstance(m["scene_hash"], str) and m["scene_hash"] not in old   # the sweep's own (conventions §7)
    assert m["resume"]["reused"] == [] and [r["index"] for r in m["resume"]["recomputed"]] == [0, 1, 2]
    for r, h in zip(m["resume"]["recomputed"], old):
        assert r["reason"].startswith(f"its scene differs (hash {h}, this scene ")
        assert f"run {r['index']} (runs/{r['index']:03d}) recomputed: its scene differs (hash {h}" in err


def test_runs_without_resume_after_an_edit_holds_the_finished_runs_it_leaves_out(tmp_path, monkeypatch, capsys):
    """A hostile user's find: `--runs 0` without --resume after an edit of the scene (every run's hash changed)
    committed a folder of run 0 alone: the other finished runs were deleted with the old folder, although the docs
    say the runs left out keep their finished result. They are now held in runs.held/<hash> (as --resume holds
    them), listed under `held` and logged with where they went."""
    monkeypatch.setenv("TI_CPU_MAX_NUM_THREADS", "1")
    scene, out = tmp_path / "sel.yaml", tmp_path / "o"
    scene.write_text(SCENE)
    assert main(["run", str(scene), "--out", str(out), "--arch", "cpu", "--quiet"]) == 0
    before = {json.loads((out / "runs" / f"{i:03d}" / "metrics.json").read_text())["scene_hash"]:
              (out / "runs" / f"{i:03d}" / "metrics.json").read_text() for i in range(3)}
    scene.write_text(SCENE.replace("gradients: [class]", "gradients: [class, r0]"))
    capsys.readouterr()
    assert main(["run", str(scene), "--out", str(out), "--arch", "cpu", "--runs", "0"]) == 0
    m, err = _metrics(out), capsys.readouterr().err
    assert m["skipped"] == [1, 2] and m["kept"] == [] and sorted(m["held"]) == sorted(before)
    for h, text in before.items():   # every finished run of the old scene, byte for byte
        assert (out / "runs.held" / h / "metrics.json").read_text() == text
    assert f"--runs: 3 finished runs of {out} this sweep no longer asks for" in err
    assert f"kept in {out / 'runs.held'}/" in err
    # and --resume of the old scene reuses them all
    scene.write_text(SCENE)
    assert main(["run", str(scene), "--out", str(out), "--arch", "cpu", "--quiet", "--resume"]) == 0
    assert _metrics(out)["resume"]["reused"] == [0, 1, 2]
