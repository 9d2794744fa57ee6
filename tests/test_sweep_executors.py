"""Sweeps on the executors: serial and Dask (a LocalCluster of 2 worker processes) give the same gathered
runs, fits and failures; a bad cloud in one run fails that run only, reported with its index; --resume skips
the finished runs of a Dask sweep; --scheduler is refused with serial/processes (docs/studies.md)."""

import json
import os

import pytest

from taichi_sph.app.cli import main
from taichi_sph.app.scene import load_scene
from taichi_sph.errors import RunError

SCENE = """
name: sw
cloud: {{layout: jittered, n: 100}}
stokes: {{gradients: [class, r1]}}
sweep:
  executor: {executor}
  cloud.n: [100, 200]
  kernel.h_factor: [1.2, 0.2]   # h_factor 0.2: nodes without neighbours, a bad cloud
fits:
  - {{name: order, y: stokes.class.mean, x: cloud.h}}
outputs: {{image: false, plots: false}}
"""
VOLATILE = ("time", "wall", "timings", "folder", "host")   # timings, host names and paths differ by design


def _strip(obj):
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if not any(w in k for w in VOLATILE)}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def _sweep(tmp_path, executor: str, out: str, resume: bool = False) -> dict:
    from taichi_sph.app.runner import run_scene

    path = tmp_path / f"{executor}.yaml"
    path.write_text(SCENE.format(executor=executor))
    with pytest.raises(RunError, match="2 of 4 runs failed"):
        run_scene(load_scene(path), out=tmp_path / out, arch="cpu", quiet=True, resume=resume)
    return json.loads((tmp_path / f"{out}.staging" / "metrics.json").read_text())


def test_serial_and_dask_gather_the_same(tmp_path, monkeypatch):
    pytest.importorskip("dask.distributed")
    monkeypatch.setenv("TI_CPU_MAX_NUM_THREADS", "1")
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)   # 2 workers on any machine
    serial = _sweep(tmp_path, "serial", "s")
    dask = _sweep(tmp_path, "dask", "d")
    assert dask["executor"]["executor"] == "dask" and dask["executor"]["workers"] == 2
    assert _strip(serial["runs"]) == _strip(dask["runs"])
    assert serial["fits"] == dask["fits"] and len(serial["fits"]) == 1
    assert serial["failures"] == dask["failures"]
    assert [f["index"] for f in dask["failures"]] == [1, 3]
    assert all("no neighbour" in f["error"] for f in dask["failures"])
    assert [r["status"] for r in dask["runs"]] == ["ok", "failed", "ok", "failed"]
    for k in (0, 2):   # the good runs finished, each in its own folder
        assert json.loads((tmp_path / "d.staging" / "runs" / f"{k:03d}" / "metrics.json").read_text())["status"] == "ok"
    again = _sweep(tmp_path, "serial", "d", resume=True)   # finished runs are reused before any executor starts
    assert again["resume"]["reused"] == [0, 2]
    assert [r["index"] for r in again["resume"]["recomputed"]] == [1, 3]
    assert _strip(again["runs"]) == _strip(dask["runs"])


def test_scheduler_refused_with_serial_or_processes(tmp_path, capsys):
    for executor in ("serial", "processes"):
        path = tmp_path / f"{executor}.yaml"
        path.write_text(SCENE.format(executor=executor))
        assert main(["run", str(path), "--scheduler", "tcp://127.0.0.1:1", "--out", str(tmp_path / "o")]) == 2
        assert f"sweep.executor: {executor}" in capsys.readouterr().err
    assert not (tmp_path / "o.staging").exists()


@pytest.mark.parametrize("address, why", [
    ("nonsense", "missing port number in address 'nonsense'"),
    ("", "missing port number in address ''"),
    ("http://127.0.0.1:8786", "the scheme http:// is not one taichi_sph sends runs over"),
    # a hostile user's finds of 2026-12-25: past the check, exit 1 after 20 s or a ValueError/TypeError, a staging
    # folder left
    ("tcp://127.0.0.1:99999", "port 99999 is not a TCP port (1 to 65535)"),
    ("inproc://x", "the scheme inproc:// is not one taichi_sph sends runs over"),
    ("ucx://127.0.0.1:8786", "the scheme ucx:// is not one taichi_sph sends runs over"),
])
def test_a_scheduler_address_dask_cannot_parse_is_refused_before_any_folder(tmp_path, capsys, address, why):
    """A hostile user's find: exit 1 ('error during the run: ValueError ...') and a staging folder left; now exit 2,
    naming --scheduler, and an earlier staging folder kept as it was."""
    pytest.importorskip("dask.distributed")
    path = tmp_path / "d.yaml"
    path.write_text(SCENE.format(executor="dask"))
    earlier = tmp_path / "o.staging"
    earlier.mkdir()
    (earlier / "metrics.json").write_text('{"name": "x", "status": "failed"}')
    assert main(["run", str(path), "--scheduler", address, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert f"--scheduler {address!r}: {why}" in err and "tcp://127.0.0.1:8786" in err
    assert sorted(p.name for p in earlier.iterdir()) == ["metrics.json"] and not (tmp_path / "o").exists()


def test_executor_override_from_the_command_line(tmp_path, capsys):
    """``run --executor`` places a sweep's runs (not in the scene hash); refused (exit 2) for a single run and
    together with --scheduler unless it is dask."""
    from taichi_sph.app.cli import main as cli_main
    from taichi_sph.app.scene import parse_scene, scene_hash
    from taichi_sph.app.sweep import executor_plan

    data = {"name": "s", "cloud": {"layout": "jittered", "n": 100}, "stokes": {"gradients": ["class"]},
            "sweep": {"cloud.n": [100, 144]}}
    scene = parse_scene(data)
    before = scene_hash(scene, "cpu", "f64")
    scene.use_executor("processes")
    assert executor_plan(scene, 2).executor == "processes" and scene_hash(scene, "cpu", "f64") == before
    single = tmp_path / "single.yaml"
    single.write_text("name: single\ncloud: {layout: jittered, n: 100}\nstokes: {gradients: [class]}\n")
    sweep = tmp_path / "sweep.yaml"
    sweep.write_text("name: sw\ncloud: {layout: jittered, n: 100}\nstokes: {gradients: [class]}\n"
                     "sweep: {cloud.n: [100, 144]}\n")
    out = tmp_path / "out"
    assert cli_main(["run", str(single), "--executor", "processes", "--out", str(out), "--quiet"]) == 2
    assert cli_main(["run", str(sweep), "--executor", "serial", "--scheduler", "tcp://127.0.0.1:1",
                     "--out", str(out), "--quiet"]) == 2
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["single.yaml", "sweep.yaml"]
    # the flag said serial, not the scene (the message blamed sweep.executor before 2026-12-25)
    assert "--scheduler sends the runs of a sweep to Dask, but --executor serial says otherwise" in \
        capsys.readouterr().err


def test_quiet_processes_sweep_prints_nothing_and_a_reused_one_starts_no_worker(tmp_path, capfd):
    """A hostile user's finds: under --quiet each worker still printed "[Taichi] Starting on arch=x64"; a --resume
    that reused every run said "0 runs on processes: 1 workers x 2 Taichi threads" and recorded them."""
    path = tmp_path / "q.yaml"
    path.write_text(SCENE.format(executor="processes").replace("[1.2, 0.2]", "[1.2]"))
    out = tmp_path / "o"
    argv = ["run", str(path), "--out", str(out), "--arch", "cpu", "--quiet"]
    assert main(argv) == 0
    captured = capfd.readouterr()
    assert captured.err == "" and "[Taichi]" not in captured.out, captured
    assert main(argv + ["--resume"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["resume"]["reused"] == [0, 1]
    assert m["executor"]["workers"] == 0 and m["executor"]["threads"] == 0


def test_a_scheduler_s_workers_keep_their_own_threads(tmp_path, monkeypatch):
    """With --scheduler the workers are other machines: metrics.json said workers 2, threads 1 (this machine's plan),
    and every run was held to that many Taichi threads on nodes of 16 cores unless their environment said otherwise."""
    pytest.importorskip("dask.distributed")
    from dask.distributed import LocalCluster

    from taichi_sph.app import executors
    from taichi_sph.app.runner import run_scene

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    p = executors.plan(None, 4, scheduler="tcp://head:8786")
    assert (p.executor, p.workers, p.threads) == ("dask", None, None)
    monkeypatch.delenv("TI_CPU_MAX_NUM_THREADS", raising=False)
    assert executors._call(lambda item: os.environ.get("TI_CPU_MAX_NUM_THREADS"), 0, None) is None
    path = tmp_path / "sw.yaml"
    path.write_text(SCENE.format(executor="dask").replace("kernel.h_factor: [1.2, 0.2]", "kernel.h_factor: [1.2]"))
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=":0",
                      env={"TI_CPU_MAX_NUM_THREADS": "1"}) as cluster:
        m = run_scene(load_scene(path), out=tmp_path / "o", arch="cpu", quiet=True, scheduler=cluster.scheduler_address)
    assert m["executor"] == {"executor": "dask", "workers": None, "threads": None, "scheduler": cluster.scheduler_address}
    assert [r["status"] for r in m["runs"]] == ["ok", "ok"]


def _children(pid: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as fh:
                    if int(fh.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(entry))
            except (OSError, ValueError, IndexError):
                continue
    return out


def _descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        kids = _children(todo.pop())
        out += kids
        todo += kids
    return out


def _running(pids: list[int]) -> list[int]:
    alive = []
    for p in pids:
        try:
            with open(f"/proc/{p}/stat") as fh:
                if fh.read().rsplit(")", 1)[1].split()[0] != "Z":
                    alive.append(p)
        except (OSError, IndexError):
            continue
    return alive


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads /proc (Linux)")
@pytest.mark.parametrize("executor", ["processes", "dask"])
def test_the_workers_of_a_killed_sweep_stop(tmp_path, executor):
    """SIGKILL of a processes sweep's own process (the out-of-memory killer): its workers ran on, their runs to the
    end, with the pool's resource tracker (a hostile user's find: alive 49 s later). They now end within seconds."""
    import signal
    import subprocess
    import sys
    import time

    path = tmp_path / "sw.yaml"
    if executor == "dask":
        pytest.importorskip("dask.distributed")
    path.write_text("cloud: {layout: halton, n: 400}\nrelax: {gradient: class, threshold: 0.0, max_iterations: "
                    f"10000000, patience: 10000000}}\nsweep: {{executor: {executor}, cloud.n: [400, 410]}}\n"
                    "outputs: {image: false, plots: false}\n")
    env = dict(os.environ, TI_CPU_MAX_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "taichi_sph", "run", str(path), "--out", str(tmp_path / "o"),
                             "--arch", "cpu", "--quiet"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    staging = tmp_path / "o.staging" / "runs"
    t0 = time.monotonic()
    while not (staging / "000").is_dir() or not (staging / "001").is_dir():   # both runs started, in two workers
        assert proc.poll() is None and time.monotonic() - t0 < 120
        time.sleep(0.1)
    time.sleep(1.0)
    workers = _descendants(proc.pid)
    assert len(workers) >= 2   # two workers (with their nannies or the pool's resource tracker)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    t0 = time.monotonic()
    while (alive := _running(workers)) and time.monotonic() - t0 < 30:
        time.sleep(0.2)
    assert not alive, f"{len(alive)} of the {len(workers)} processes still run 30 s after the sweep was killed"


def test_two_sweeps_on_one_scheduler_never_share_a_task(monkeypatch):
    """Dask takes equal keys for one task: two sweeps at once on one scheduler submitted run-0, run-1, ... both, and
    the second got the first's results (exit 0, another scene's runs committed; a hostile user's find, 2026-12-25)."""
    pytest.importorskip("dask.distributed")
    import dask.distributed

    from taichi_sph.app import executors

    keys = []

    class Future:
        status = "finished"

        def result(self):
            return "r"

    class FakeClient:
        dashboard_link = None

        def __init__(self, *args, **kwargs):
            pass

        def scheduler_info(self):
            return {"workers": {}}

        def submit(self, fn, *args, key=None, **kwargs):
            keys.append(key)
            return Future()

        def close(self):
            pass

    monkeypatch.setattr(dask.distributed, "Client", FakeClient)
    monkeypatch.setattr(dask.distributed, "as_completed", lambda futures: futures)
    p = executors.ExecutorPlan("dask", None, None, "tcp://head:8786")
    first = list(executors._map_dask(str, [0, 1, 2], p, None))
    second = list(executors._map_dask(str, [0, 1, 2], p, None))
    assert [k for k, _, _ in first] == [k for k, _, _ in second] == [0, 1, 2]
    assert len(set(keys)) == 6


def test_a_result_whose_folder_holds_no_record_is_not_adopted(tmp_path, monkeypatch):
    """A result that came back for a run whose folder has no metrics.json (another sweep's) fails that run."""
    from taichi_sph.app import sweep
    from taichi_sph.app.runner import run_scene

    def foreign(task, tasks, ex, log):
        for k, t in enumerate(tasks):
            yield k, {"status": "ok", "params": t.params, "folder": "runs/999"}, None

    monkeypatch.setattr(sweep, "map_tasks", foreign)
    path = tmp_path / "sw.yaml"
    path.write_text(SCENE.format(executor="serial").replace("kernel.h_factor: [1.2, 0.2]", "kernel.h_factor: [1.2]"))
    with pytest.raises(RunError, match="2 of 2 runs failed"):
        run_scene(load_scene(path), out=tmp_path / "o", arch="cpu", quiet=True)
    m = json.loads((tmp_path / "o.staging" / "metrics.json").read_text())
    assert all("holds no metrics.json: not this sweep's run" in f["error"] for f in m["failures"])


def test_a_dask_worker_reads_relative_paths_as_the_caller_meant_them(tmp_path, monkeypatch):
    """A worker runs in its own current folder: a relative cloud.path (a scene run as ../sub/f.yaml) and
    relax.cache_dir were read and written there (FileNotFoundError: '../sub/c.npz'; a cache where the ownership
    check had not looked). The tasks carry absolute paths."""
    from taichi_sph.app import sweep
    from taichi_sph.core.layouts import make_cloud

    sub, elsewhere = tmp_path / "sub", tmp_path / "elsewhere"
    sub.mkdir()
    elsewhere.mkdir()
    make_cloud("halton", 2, 100, [[0, 0], [1, 1]], layers=2, seed=1).save(sub / "c.npz")
    (sub / "f.yaml").write_text("cloud: {layout: file, path: c.npz}\nrelax: {gradient: class, cache: true, "
                                "cache_dir: zz_cache}\nsweep: {kernel.h_factor: [1.2, 1.3]}\n")
    monkeypatch.chdir(tmp_path / "elsewhere")
    sent = []

    def record(task, tasks, ex, log):
        sent.extend(tasks)
        return iter(())

    monkeypatch.setattr(sweep, "map_tasks", record)
    from taichi_sph.app.runner import run_scene

    run_scene(load_scene("../sub/f.yaml"), out=tmp_path / "o", arch="cpu", quiet=True)   # the tasks as sent
    assert len(sent) == 2
    for t in sent:
        assert t.scene.cloud.path == str(sub / "c.npz")
        assert t.scene.relax.cache_dir == str(elsewhere / "zz_cache")


def test_a_checkpoint_follows_its_run_when_a_list_edit_moves_its_index(tmp_path, monkeypatch):
    """An unfinished run's checkpoint was deleted when a value added to a list moved its index: the run started again
    from t = 0 (a hostile user's find, 2026-12-25). It is held by its scene hash, as finished runs are, and moved
    back to the index that wants it."""
    from taichi_sph import runtime
    from taichi_sph.app import sweep
    from taichi_sph.app.runner import run_scene
    from taichi_sph.app.scene import expand_sweep, scene_hash

    base = "name: mv\ncloud: {layout: jittered, n: 100}\nstokes: {gradients: [class]}\noutputs: {image: false}\n"
    first, edited = tmp_path / "a.yaml", tmp_path / "b.yaml"
    first.write_text(base + "sweep: {cloud.n: [100, 144, 196]}\n")
    edited.write_text(base + "sweep: {cloud.n: [64, 100, 144, 196]}\n")
    seen = {}

    def fake(task, tasks, ex, log):   # records whether each run starts from a checkpoint, and finishes it
        for k, t in enumerate(tasks):
            seen[t.index] = (t.run_dir / "checkpoint" / "advect.npz").is_file()
            t.run_dir.mkdir(parents=True, exist_ok=True)
            m = {"status": "ok", "params": t.params, "folder": str(t.run_dir.relative_to(t.folder)),
                 "scene_hash": scene_hash(t.scene, t.info["arch"], t.info["precision"])}
            (t.run_dir / "metrics.json").write_text(json.dumps(m))
            yield k, m, None

    monkeypatch.setattr(sweep, "map_tasks", fake)
    run_scene(load_scene(first), out=tmp_path / "o", arch="cpu", quiet=True, runs="0-1")   # 196 left out
    rt = runtime.current()
    h196 = scene_hash(list(expand_sweep(load_scene(first)))[2][1], rt.arch, rt.precision)
    run = tmp_path / "o.staging" / "runs" / "002"   # as a SIGTERM leaves it: a failure record and a checkpoint
    (tmp_path / "o").rename(tmp_path / "o.staging")
    (run / "checkpoint").mkdir(parents=True)
    (run / "checkpoint" / "advect.npz").write_bytes(b"t = 0.4 of 1")
    (run / "metrics.json").write_text(json.dumps({"status": "failed", "scene_hash": h196, "error": "interrupted"}))
    run_scene(load_scene(edited), out=tmp_path / "o", arch="cpu", quiet=True, resume=True, runs="0")
    assert (tmp_path / "o" / "runs" / "003" / "checkpoint" / "advect.npz").is_file()   # at its new index, left out
    (tmp_path / "o").rename(tmp_path / "o.staging")
    seen.clear()
    run_scene(load_scene(edited), out=tmp_path / "o", arch="cpu", quiet=True, resume=True, runs="3")
    assert seen == {3: True}   # n = 196, now at index 3, went on from its checkpoint
    assert not (tmp_path / "o" / "runs.held").exists()
