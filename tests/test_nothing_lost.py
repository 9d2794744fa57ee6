"""Nothing lost (docs/conventions.md §5 "staged outputs"): a failed or interrupted run never touches the earlier output folder.

A run works in DIR.staging and renames it over DIR only when it has finished. An exception, Ctrl-C
(SIGINT) or SIGTERM leaves DIR byte for byte as it was and a staging folder whose metrics.json says
``status: failed`` with the error and what finished; SIGKILL leaves DIR intact. A sweep keeps its
finished runs, lists its failures, exits 1, and ``--resume`` reuses the finished runs.

The subprocess tests make one stage slow with a small driver (below) that wraps the stokes stage:
it writes a marker file when it starts and then sleeps, so the signal always lands mid-run.
"""

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from taichi_sph.app.cli import main

SCENE = {"name": "lost", "dim": 2, "runtime": {"arch": "cpu", "precision": "f64", "seed": 1},
         "cloud": {"layout": "halton", "n": 100, "boundary_layers": 2}, "stokes": {"gradients": ["class"]},
         "outputs": {"image": False, "plots": False}}

# wraps the stokes stage: its SLOW_AT-th call writes MARKER (the staging folder) and file "partial.png"
# into the run folder, then raises (RAISE set) or sleeps until a signal arrives
DRIVER = r"""
import os, sys, time
from pathlib import Path
import taichi_sph.app.stages.stokes as stokes
orig, calls = stokes.run, [0]
def slow(ctx, cfg):
    calls[0] += 1
    if calls[0] == int(os.environ.get("SLOW_AT", "1")):
        (ctx.folder / "partial.png").write_text("written before the failure")
        Path(os.environ["MARKER"]).write_text(str(ctx.folder))
        if os.environ.get("RAISE"):
            raise RuntimeError("boom from the stokes stage")
        time.sleep(300)
    return orig(ctx, cfg)
stokes.run = slow
from taichi_sph.app.cli import main
sys.exit(main(sys.argv[1:]))
"""


def write_scene(folder: Path, data: dict, name: str = "scene.yaml") -> Path:
    path = folder / name
    path.write_text(yaml.safe_dump(data))
    return path


def earlier_output(folder: Path) -> dict:
    """A finished earlier run in DIR: its files and their bytes (to compare after the failed run)."""
    folder.mkdir(parents=True)
    (folder / "metrics.json").write_text(json.dumps({"name": "earlier", "status": "ok", "stokes": {"class": 1.0}}))
    (folder / "stokes_class.png").write_bytes(b"\x89PNG earlier image")
    return snapshot(folder)


def snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def strict_json(path: Path) -> dict:
    """metrics.json parsed with NaN/Infinity refused: a result file never holds a non-finite value."""
    def refuse(token):
        raise AssertionError(f"{path} holds {token}")
    return json.loads(path.read_text(), parse_constant=refuse)


def start(tmp_path: Path, scene: Path, out: Path, env_extra: dict, *args: str) -> tuple[subprocess.Popen, Path]:
    marker = tmp_path / "marker"
    env = dict(os.environ, MARKER=str(marker), **env_extra)
    proc = subprocess.Popen(
        [sys.executable, "-c", DRIVER, "run", str(scene), "--out", str(out), "--quiet", *args],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        # Python turns SIGINT into KeyboardInterrupt only if SIGINT is not ignored when it starts
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    return proc, marker


def wait_for(marker: Path, proc: subprocess.Popen, timeout: float = 180.0) -> None:
    t0 = time.monotonic()
    while not marker.exists():
        if proc.poll() is not None:
            raise AssertionError(f"the run ended before the marker: {proc.communicate()}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            raise AssertionError("the slow stage never started")
        time.sleep(0.05)


def test_exception_mid_run_keeps_earlier_output_and_records_the_failure(tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    before = earlier_output(out)
    import taichi_sph.app.stages.stokes as stokes

    def boom(ctx, cfg):
        (ctx.folder / "partial.png").write_text("written before the failure")
        raise RuntimeError("boom from the stokes stage")

    monkeypatch.setattr(stokes, "run", boom)
    assert main(["run", str(write_scene(tmp_path, SCENE)), "--out", str(out), "--quiet"]) == 1
    assert "error during the run: RuntimeError: boom from the stokes stage" in capsys.readouterr().err
    assert snapshot(out) == before                                  # DIR byte for byte as it was
    staged = strict_json(tmp_path / "out.staging" / "metrics.json")
    assert staged["status"] == "failed" and staged["error"] == "RuntimeError: boom from the stokes stage"
    assert staged["cloud"]["n_interior"] == 100 and "cloud" in staged["timings"]   # what finished
    assert "stokes" not in staged                                    # what did not
    assert (tmp_path / "out.staging" / "partial.png").is_file()     # files written before the failure are kept


def test_a_non_finite_result_is_never_written(tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    before = earlier_output(out)
    import taichi_sph.app.stages.stokes as stokes

    monkeypatch.setattr(stokes, "run", lambda ctx, cfg: {"class": {"mean": math.nan, "rms": 1.0, "max": 1.0}})
    assert main(["run", str(write_scene(tmp_path, SCENE)), "--out", str(out), "--quiet"]) == 1
    assert "refusing to write a non-finite value at stokes.class.mean" in capsys.readouterr().err
    assert snapshot(out) == before
    staged = strict_json(tmp_path / "out.staging" / "metrics.json")   # no NaN in the file
    assert staged["status"] == "failed" and "stokes.class.mean" in staged["error"]


@pytest.mark.parametrize("sig, rc, error", [
    (signal.SIGINT, 130, "interrupted (Ctrl-C)"),
    (signal.SIGTERM, 143, "interrupted (SIGTERM)"),
])
def test_signal_mid_run_keeps_earlier_output_and_records_the_failure(tmp_path, sig, rc, error):
    out = tmp_path / "out"
    before = earlier_output(out)
    proc, marker = start(tmp_path, write_scene(tmp_path, SCENE), out, {})
    wait_for(marker, proc)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == rc, err
    assert "Traceback" not in err and "the earlier output folder is untouched" in err
    assert snapshot(out) == before
    staged = strict_json(tmp_path / "out.staging" / "metrics.json")
    assert staged["status"] == "failed" and staged["error"] == error
    assert staged["cloud"]["n_interior"] == 100                      # what finished
    assert (tmp_path / "out.staging" / "partial.png").is_file()


def test_sigkill_mid_run_leaves_earlier_output_intact(tmp_path):
    out = tmp_path / "out"
    before = earlier_output(out)
    proc, marker = start(tmp_path, write_scene(tmp_path, SCENE), out, {})
    wait_for(marker, proc)
    proc.kill()
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert snapshot(out) == before
    staged = tmp_path / "out.staging" / "metrics.json"
    assert not staged.exists() or strict_json(staged)["status"] != "ok"   # nothing that looks finished
    assert not list(tmp_path.glob("out/.*tmp*"))                         # no temporary file inside DIR


def sweep_scene(n_runs: int, bad_index: int | None = None) -> dict:
    """A sweep over cloud sizes 100, 101, ...; run bad_index gets an h so small that its nodes have no neighbour."""
    rows = [[100 + i, 0.01 if i == bad_index else 1.2] for i in range(n_runs)]
    return dict(SCENE, name="sw", sweep={"cloud.n,kernel.h_factor": rows})


def test_sweep_with_a_failing_run_keeps_the_others_and_exits_1(tmp_path, capsys):
    out = tmp_path / "out"
    before = earlier_output(out)
    assert main(["run", str(write_scene(tmp_path, sweep_scene(3, bad_index=1))), "--out", str(out), "--quiet"]) == 1
    assert "1 of 3 runs failed" in capsys.readouterr().err
    assert snapshot(out) == before
    staging = tmp_path / "out.staging"
    m = strict_json(staging / "metrics.json")
    assert m["status"] == "failed" and m["error"] == "1 of 3 runs failed"
    assert [r["status"] for r in m["runs"]] == ["ok", "failed", "ok"]
    (failure,) = m["failures"]
    assert failure["index"] == 1 and failure["params"] == {"cloud.n": 101, "kernel.h_factor": 0.01}
    assert "has no neighbour within the support" in failure["error"] and "CloudError" in failure["error"]
    for i in (0, 2):   # the other runs are whole, in their own folders
        run = strict_json(staging / "runs" / f"{i:03d}" / "metrics.json")
        assert run["status"] == "ok" and run["stokes"]["class"]["max"] > 0
    assert "## failures" in (staging / "report.md").read_text()


def test_interrupted_sweep_records_finished_runs_and_resume_reuses_them(tmp_path, monkeypatch):
    out = tmp_path / "out"
    scene = write_scene(tmp_path, sweep_scene(3))
    proc, marker = start(tmp_path, scene, out, {"SLOW_AT": "3"})   # runs 0 and 1 finish, run 2 hangs
    wait_for(marker, proc)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    staging = tmp_path / "out.staging"
    m = strict_json(staging / "metrics.json")
    assert m["status"] == "failed" and m["error"] == "interrupted (SIGTERM) at run 3/3"
    assert [r["status"] for r in m["runs"]] == ["ok", "ok"]
    assert strict_json(staging / "runs" / "002" / "metrics.json")["status"] == "failed"
    assert not out.exists()
    finished = {i: (staging / "runs" / f"{i:03d}" / "metrics.json") for i in (0, 1)}
    stamps = {i: (p.stat().st_mtime_ns, p.read_bytes()) for i, p in finished.items()}

    import taichi_sph.app.runner as runner

    calls = []
    real = runner.run_single
    monkeypatch.setattr(runner, "run_single", lambda sub, folder, *a, **k: calls.append(folder) or real(sub, folder, *a, **k))
    assert main(["run", str(scene), "--out", str(out), "--quiet", "--resume"]) == 0
    assert [Path(c).name for c in calls] == ["002"]                 # only the unfinished run was computed
    for i in (0, 1):   # the finished runs were reused as they were: same bytes, never rewritten
        p = out / "runs" / f"{i:03d}" / "metrics.json"
        assert (p.stat().st_mtime_ns, p.read_bytes()) == stamps[i]
    final = strict_json(out / "metrics.json")
    assert final["status"] == "ok" and [r["status"] for r in final["runs"]] == ["ok"] * 3
    assert not staging.exists()


@pytest.mark.parametrize("runs", [None, "0"])
def test_a_failing_study_keeps_the_runs_and_records_the_failure(tmp_path, monkeypatch, capsys, runs):
    """With --runs 0 too, where the record said "at run 2/2" though run 2 was never asked for."""
    from taichi_sph.studies import registry as studies

    def broken(scene, runs, folder):
        raise RuntimeError("study exploded")

    monkeypatch.setitem(studies.STUDIES, "broken_for_test", broken)
    out = tmp_path / "out"
    before = earlier_output(out)
    scene = dict(sweep_scene(2), study="broken_for_test")
    argv = ["run", str(write_scene(tmp_path, scene)), "--out", str(out), "--quiet"] + (["--runs", runs] if runs else [])
    assert main(argv) == 1
    assert "study exploded" in capsys.readouterr().err
    assert snapshot(out) == before
    m = strict_json(tmp_path / "out.staging" / "metrics.json")
    assert m["status"] == "failed" and m["error"] == "RuntimeError: study exploded after the runs"
    assert [r["status"] for r in m["runs"]] == (["ok", "ok"] if runs is None else ["ok"])


def test_a_second_sigterm_while_the_first_unwinds_is_ignored():
    """A hostile user's find: `timeout -s TERM` signals the process, then its group, and the second SIGTERM,
    arriving while the failure record was being written, lost it (3 of 8 tries on a sweep). The first SIGTERM
    raises; another one before the context ends is ignored; the earlier handler is back afterwards."""
    from taichi_sph.app.runner import Interrupted, terminate_raises

    before = signal.getsignal(signal.SIGTERM)
    recorded = []
    with pytest.raises(Interrupted):
        with terminate_raises():
            try:
                signal.raise_signal(signal.SIGTERM)
            except Interrupted:
                signal.raise_signal(signal.SIGTERM)   # the group's copy, while the record is written
                recorded.append("the failure record")
                raise
    assert recorded == ["the failure record"] and signal.getsignal(signal.SIGTERM) is before


def test_a_signal_after_the_ok_line_leaves_the_status_ok(tmp_path):
    """A hostile user's find: a Ctrl-C just after `ok in ... ->` (while Taichi shuts down, about a second) gave exit
    130 for a committed run. The console script ignores SIGINT and SIGTERM once the folder is in place."""
    scene = write_scene(tmp_path, SCENE)
    proc = subprocess.Popen([sys.executable, "-m", "taichi_sph", "run", str(scene), "--out", str(tmp_path / "o")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    for line in proc.stdout:
        if " ok in " in line:
            proc.send_signal(signal.SIGINT)
            proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=120) == 0, proc.stderr.read()
    assert strict_json(tmp_path / "o" / "metrics.json")["status"] == "ok"
