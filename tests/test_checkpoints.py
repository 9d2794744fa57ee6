"""Checkpoints inside long runs: a run killed with SIGKILL during its relaxation, resumed, killed again during
its advection and resumed once more ends exactly where an uninterrupted run ends (real processes, real
signals), and recomputes less than one checkpoint interval of each; SIGTERM inside a loop writes a
checkpoint at the end of the step and then lets the runner's handler act (docs/studies.md)."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from taichi_sph.app.checkpoint import Checkpoints

RELAX_ITERATIONS, RELAX_EVERY, ADVECT_EVERY = 80, 20, 0.2
SCENE = f"""
name: ck
cloud: {{layout: jittered, n: 200}}
relax: {{gradient: class, threshold: 0.0, max_iterations: {RELAX_ITERATIONS}, checkpoint_every: {RELAX_EVERY}}}
advect:
  t_end: 0.8
  gamma: 0.05
  integrator: rk4
  velocity: {{reverse_at: 0.4}}
  stokes_every: 0.2
  checkpoint_every: {ADVECT_EVERY}
outputs: {{image: false, plots: false, fields: true}}
"""
ENV = dict(os.environ, TI_CPU_MAX_NUM_THREADS="1")   # one thread: the same summation order in every run


def _cmd(scene: Path, out: Path, *extra) -> list:
    return [sys.executable, "-m", "taichi_sph", "run", str(scene), "--out", str(out), "--arch", "cpu", "--quiet",
            *extra]


def _kill_after_checkpoint(cmd: list, ckpt: Path, timeout: float = 600.0) -> dict:
    """Start the run, SIGKILL it once ``ckpt`` exists, return the checkpoint then on disk (its step)."""
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.monotonic()
    while not ckpt.is_file():
        assert proc.poll() is None, f"the run ended before its checkpoint: {proc.stderr.read().decode()[-2000:]}"
        assert time.monotonic() - t0 < timeout
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    with np.load(ckpt) as z:   # read after the kill: the last checkpoint the run wrote
        return json.loads(str(z["__meta__"]))


def test_kill_9_during_relax_and_advect_then_resume(tmp_path):
    scene = tmp_path / "ck.yaml"
    scene.write_text(SCENE)
    ref, out = tmp_path / "ref", tmp_path / "out"
    with open(tmp_path / "ref.log", "wb") as log:   # the uninterrupted run, beside the interrupted ones
        ref_proc = subprocess.Popen(_cmd(scene, ref), env=ENV, stdout=subprocess.DEVNULL, stderr=log)
    staging = out.with_name("out.staging")

    relax_ck = _kill_after_checkpoint(_cmd(scene, out), staging / "checkpoint" / "relax.npz")
    advect_ck = _kill_after_checkpoint(_cmd(scene, out, "--resume"), staging / "checkpoint" / "advect.npz")
    done = subprocess.run(_cmd(scene, out, "--resume"), env=ENV, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    assert ref_proc.wait(timeout=120) == 0, (tmp_path / "ref.log").read_text()[-2000:]

    a, b = (json.loads((d / "metrics.json").read_text()) for d in (ref, out))
    # each kill came once a checkpoint was on disk and the next one was not: less than one interval was lost,
    # and each resume went on from the last checkpoint (step counts, not times)
    assert relax_ck["step"] > 0 and relax_ck["step"] % RELAX_EVERY == 0
    assert advect_ck["step"] > 0 and advect_ck["at"] > 0
    assert b["advect"]["checkpoints"]["resumed_from"] == {"at": advect_ck["at"], "step": advect_ck["step"]}
    assert b["relax"]["checkpoints"]["resumed_from"] == {"at": RELAX_ITERATIONS, "step": RELAX_ITERATIONS}   # its end state: not relaxed again
    assert b["relax"]["iterations"] == a["relax"]["iterations"] == RELAX_ITERATIONS
    assert b["advect"]["steps"] == a["advect"]["steps"]
    for key in ("rhs_evaluations", "gradient_evaluations", "stokes_time_average", "return_error", "stokes_series"):
        assert b["advect"][key] == a["advect"][key], key
    assert b["relax"]["final"] == a["relax"]["final"] and b["relax"]["history"] == a["relax"]["history"]
    xa, xb = (np.load(d / "fields.npz")["x"] for d in (ref, out))
    assert np.array_equal(xa, xb)   # rk4, fixed step, same arch: bitwise
    assert not (out / "checkpoint").exists()   # a finished stage leaves no checkpoint in the results


def test_sigterm_in_a_loop_checkpoints_then_raises(tmp_path):
    ck = Checkpoints(tmp_path, "relax", 1000, "hash")
    saved = []

    def state():
        saved.append(len(saved))
        return {"arrays": {"x": np.arange(3.0)}, "meta": {"i": len(saved)}}

    old = signal.getsignal(signal.SIGTERM)

    def on_term(signum, frame):
        raise KeyboardInterrupt("SIGTERM")

    signal.signal(signal.SIGTERM, on_term)
    try:
        with pytest.raises(KeyboardInterrupt, match="SIGTERM"), ck.guard():
            for it in range(1, 100):
                if it == 7:
                    os.kill(os.getpid(), signal.SIGTERM)   # deferred: this step ends first
                ck(it, it, state)
        assert saved == [0]
        assert signal.getsignal(signal.SIGTERM) is on_term
    finally:
        signal.signal(signal.SIGTERM, old)
    again = Checkpoints(tmp_path, "relax", 1000, "hash")
    st = again.load()
    assert again.resumed == {"at": 7, "step": 7} and st["meta"] == {"i": 1}
    assert Checkpoints(tmp_path, "relax", 1000, "another scene").load() is None


def test_a_changed_interval_counts_from_the_resumed_point(tmp_path):
    """checkpoint_every is not in the scene hash: a run checkpointed only on a signal (every = None) and resumed
    with an interval gets its next checkpoint one interval after the resumed point; the same interval keeps its
    schedule."""
    state = {"arrays": {"x": np.zeros(3)}, "meta": {}}
    Checkpoints(tmp_path, "advect", None, "h").save(3.25, 40, state)   # written on a SIGTERM, no interval
    ck = Checkpoints(tmp_path, "advect", 5.0, "h")
    assert ck.load() is not None and ck.next_at == 8.25
    ck.save(9.0, 50, state)   # due at 8.25: the schedule then goes on in steps of 5
    again = Checkpoints(tmp_path, "advect", 5.0, "h")
    again.load()
    assert again.next_at == ck.next_at == 13.25
    assert Checkpoints(tmp_path, "advect", None, "h").load() is not None


# A damaged checkpoint (docs/studies.md): every kind of damage is a one-line note naming the file and the problem,
# then the stage starts over, and the run ends exactly where an uninterrupted one ends.

DAMAGED = {
    "name": "dmg",
    "cloud": {"layout": "jittered", "n": 200},
    "relax": {"gradient": "class", "threshold": 0.0, "max_iterations": 30, "checkpoint_every": 10},
    "advect": {"t_end": 0.4, "gamma": 0.05, "integrator": "rk4", "velocity": {"reverse_at": 0.2},
               "stokes_every": 0.1, "checkpoint_every": 0.1},
    "outputs": {"image": False, "plots": False, "fields": True},
}
TIMINGS = ("wall", "wall_plan", "wall_time", "cpu_time", "rebuild_time", "checkpoints")


def stop_after_the_advection_loop(scene: dict, out: Path) -> None:
    """Run ``scene`` into ``out`` and stop it (a KeyboardInterrupt, as a signal would) as its advect stage begins
    writing its outputs (``time_average``, the first thing the stage does after its loop)."""
    import taichi_sph.app.stages.advect as stage
    from taichi_sph.app.runner import run_scene
    from taichi_sph.app.scene import parse_scene

    def stop(*a, **k):
        raise KeyboardInterrupt("SIGTERM")

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(stage, "time_average", stop)
        with pytest.raises(KeyboardInterrupt):
            run_scene(parse_scene(scene), out=out, quiet=True)


def stop_in_advection(scene: dict, out: Path, at: float = 0.2, stage: str = "advect") -> None:
    """Run ``scene`` into ``out`` and stop it (a KeyboardInterrupt, as a signal would) after the checkpoint at ``at``
    of its advection (``stage``: advect_reference_run, of its reference run): the staging folder holds what it had
    then."""
    from taichi_sph.app.runner import run_scene
    from taichi_sph.app.scene import parse_scene

    save = Checkpoints.save

    def save_then_stop(self, t, step, state):
        save(self, t, step, state)
        if self.stage == stage and t >= at:
            raise KeyboardInterrupt("SIGTERM")

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Checkpoints, "save", save_then_stop)
        with pytest.raises(KeyboardInterrupt):
            run_scene(parse_scene(scene), out=out, quiet=True)


@pytest.fixture(scope="module")
def stopped(tmp_path_factory):
    """An uninterrupted run, and the staging folder of the same run stopped in its advection (a KeyboardInterrupt
    after the checkpoint at t = 0.2, as a signal would): relax.npz holds the finished relaxation, advect.npz t = 0.2."""
    from taichi_sph.app.runner import run_scene
    from taichi_sph.app.scene import parse_scene

    base = tmp_path_factory.mktemp("damaged")
    ref = run_scene(parse_scene(DAMAGED), out=base / "ref", quiet=True)
    stop_in_advection(DAMAGED, base / "stopped")
    staging = base / "stopped.staging"
    assert {p.name for p in (staging / "checkpoint").iterdir()} == {"relax.npz", "advect.npz"}
    return base, ref, staging


def _damage(path: Path, kind: str) -> None:
    """Rewrite the checkpoint with numpy, its __meta__ (and so its scene hash) kept, damaged as ``kind`` says."""
    with np.load(path) as z:
        d = {k: z[k] for k in z.files}
    meta = json.loads(str(d["__meta__"]))
    state, g = meta["state"], "k" if "k" in d else "g"
    if kind == "saved removed":
        del meta["saved"]
    elif kind == "state emptied":
        meta["state"] = {}
    elif kind == "x cut":
        d["x"] = d["x"][:100]
    elif kind == "x float32":
        d["x"] = d["x"].astype(np.float32)
    elif kind == "x removed":
        del d["x"]
    elif kind == "nan position":
        d["x"][5, 0] = np.nan
    elif kind == "inf state":
        d[g].reshape(-1)[3] = np.inf
    elif kind == "nan in meta":
        (state["cursor"] if "cursor" in state else state["stats"])["max" if "stats" in state else "t"] = float("nan")
    elif kind == "nested key removed":
        del (state["cursor"] if "cursor" in state else state["stats"])["max" if "stats" in state else "t"]
    elif kind == "wrong type":
        state["evaluations"] = "many"
    elif kind == "moved a little":   # finite, right shape: only the checksum tells
        d["x"][7, 1] += 1e-3
    elif kind == "method emptied, no checksum":   # passes the checks; the restore fails (KeyError)
        state["method"] = {}
        del d["__digest__"]
    d["__meta__"] = np.array(json.dumps(meta))
    np.savez(path, **d)


NOTES = {
    "saved removed": "damaged: __meta__ lacks 'saved'",
    "state emptied": "damaged: state lacks",
    "x cut": "damaged: the array x has shape (100, 2), expected (",
    "x float32": "damaged: the array x holds float32, expected float64",
    "x removed": "damaged: it lacks the array x",
    "nan position": "damaged: the array x holds 1 non-finite value (the first at (5, 0): nan)",
    "inf state": "non-finite value",
    "nan in meta": "is NaN, expected a finite number",
    "nested key removed": "lacks",
    "wrong type": "damaged: state.evaluations is \"many\", expected an integer",
    "moved a little": "damaged: its contents no longer match the checksum written with them",
    "method emptied, no checksum": "cannot be restored (KeyError: ",
}
CASES = [("advect", kind) for kind in NOTES if kind != "method emptied, no checksum"] + \
    [("relax", kind) for kind in ("saved removed", "state emptied", "x cut", "nan position", "inf state",
                                  "nested key removed", "moved a little", "method emptied, no checksum")]


@pytest.mark.parametrize("stage, kind", CASES)
def test_a_damaged_checkpoint_is_noted_and_the_stage_starts_over(stopped, tmp_path, capsys, stage, kind):
    import shutil

    from taichi_sph.app.runner import run_scene
    from taichi_sph.app.scene import parse_scene

    base, ref, staging = stopped
    out = tmp_path / "out"
    shutil.copytree(staging, out.with_name("out.staging"))
    _damage(out.with_name("out.staging") / "checkpoint" / f"{stage}.npz", kind)
    capsys.readouterr()
    got = run_scene(parse_scene(DAMAGED), out=out, resume=True)
    err = capsys.readouterr().err
    notes = [line for line in err.splitlines() if f"checkpoint {stage}.npz" in line]
    assert len(notes) == 1 and notes[0].startswith(f"[dmg] {stage}: checkpoint {stage}.npz ") and \
        notes[0].endswith("; starting over") and NOTES[kind] in notes[0], err[-3000:]
    assert got[stage]["checkpoints"]["resumed_from"] is None   # started over
    assert NOTES[kind] in got[stage]["checkpoints"]["discarded"]
    other = {"advect": "relax", "relax": "advect"}[stage]
    assert got[other]["checkpoints"]["resumed_from"] is not None   # the sound one was used
    for name in ("relax", "advect"):
        assert {k: v for k, v in got[name].items() if k not in TIMINGS} == \
            {k: v for k, v in ref[name].items() if k not in TIMINGS}, name
    xa, xb = (np.load(d / "fields.npz")["x"] for d in (base / "ref", out))
    assert np.array_equal(xa, xb)


def test_a_checkpoint_that_does_not_restore_is_a_fresh_start_and_a_later_failure_is_not(tmp_path):
    """Checkpoints.resume: an exception before the loop's first report (the restore) starts over from reset(); one
    after it is the stage's own failure; a KeyboardInterrupt is never swallowed."""
    notes = []
    ck = Checkpoints(tmp_path, "advect", 1.0, "h", notes.append)
    ck.save(2.0, 20, {"arrays": {"x": np.zeros(3)}, "meta": {}})
    saved = ck.load()
    assert saved is not None and ck.resumed == {"at": 2.0, "step": 20}
    calls, resets = [], []

    def go(resume):
        calls.append(resume)
        if resume is not None:
            raise KeyError("cursor")   # as a restore reading a key the file lacks
        ck.watch(None)()
        return "fresh"

    assert ck.resume(go, saved, lambda: resets.append(1)) == "fresh"
    assert calls == [saved, None] and resets == [1]
    assert notes[-1] == "advect: checkpoint advect.npz cannot be restored (KeyError: 'cursor'); starting over"
    assert ck.resumed is None and ck.saved == 0 and ck.next_at == 1.0
    assert ck.summary()["discarded"] == "cannot be restored (KeyError: 'cursor')"

    def fails_later(resume):
        ck(3.0, 30, lambda: {"arrays": {}, "meta": {}})   # the first step reported: restored
        raise RuntimeError("a genuine failure")

    with pytest.raises(RuntimeError, match="genuine"):
        ck.resume(fails_later, ck.load(), lambda: resets.append(2))
    with pytest.raises(KeyboardInterrupt):
        ck.resume(lambda resume: (_ for _ in ()).throw(KeyboardInterrupt()), ck.load(), lambda: resets.append(3))
    assert resets == [1]


@pytest.mark.parametrize("content, note", [
    (b"", "unreadable (BadZipFile)"),   # a checkpoint cut short
    (None, "damaged: it has no __meta__"),
    ("[1, 2]", "damaged: its __meta__ is list, not a mapping"),
])
def test_an_unreadable_checkpoint_is_noted(tmp_path, content, note):
    path = tmp_path / "checkpoint" / "relax.npz"
    path.parent.mkdir()
    if isinstance(content, bytes):
        Checkpoints(tmp_path, "relax", 10, "h").save(10, 10, {"arrays": {"x": np.zeros(300)}, "meta": {}})
        path.write_bytes(path.read_bytes()[:-100])
    elif content is None:
        np.savez(path, x=np.zeros(3))
    else:
        np.savez(path, __meta__=np.array(content))
    notes = []
    ck = Checkpoints(tmp_path, "relax", 10, "h", notes.append)
    assert ck.load() is None and ck.resumed is None
    assert notes == [f"relax: checkpoint relax.npz {note}; starting over"]


def test_a_signal_the_process_ignores_writes_no_checkpoint(tmp_path):
    """A review's find: a SIGINT that the process ignores (a background job's, SIG_IGN inherited) was taken by the
    guard, which wrote a checkpoint and logged it, though the run went on. It is now left ignored."""
    import os
    import signal

    notes, saved = [], []
    ck = Checkpoints(tmp_path, "relax", 1000, "hash", notes.append)
    old = signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with ck.guard():
            assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN   # not taken over
            for it in range(1, 20):
                if it == 7:
                    os.kill(os.getpid(), signal.SIGINT)
                ck(it, it, lambda: saved.append(it) or {"arrays": {"x": np.arange(3.0)}, "meta": {}})
        assert saved == [] and notes == []
    finally:
        signal.signal(signal.SIGINT, old)


def test_a_signal_while_the_advection_writes_its_outputs_keeps_its_checkpoint(tmp_path):
    """A hostile user's find: the advect stage deleted its checkpoint as soon as its loop ended, so a SIGTERM
    while it wrote its outputs (the GIF) lost the whole advection, and --resume started again from t = 0. Now the
    checkpoint stays until the run has finished, and holds the end state: the resume takes no step again."""
    from taichi_sph.app.runner import run_scene
    from taichi_sph.app.scene import parse_scene

    scene = {k: v for k, v in DAMAGED.items() if k != "relax"}

    stop_after_the_advection_loop(scene, tmp_path / "o")
    assert (tmp_path / "o.staging" / "checkpoint" / "advect.npz").is_file()
    m = run_scene(parse_scene(scene), out=tmp_path / "o", resume=True, quiet=True)
    ref = run_scene(parse_scene(scene), out=tmp_path / "ref", quiet=True)
    # from its end state (t_end 0.4; until 2026-12-25 from the last checkpoint before it, 0.3): no step again
    assert m["advect"]["checkpoints"]["resumed_from"]["at"] == pytest.approx(0.4)
    assert m["advect"]["steps"] == ref["advect"]["steps"] and m["advect"]["return_error"] == ref["advect"]["return_error"]
    assert not (tmp_path / "o" / "checkpoint").exists()


def test_a_resumed_advection_keeps_its_finished_reference_run(tmp_path, capsys):
    """A hostile user's find: every --resume computed the reference run again before going on (22.5 of 27 s
    there). Its end is now kept as a checkpoint of its own; the resumed run ends as an uninterrupted one."""
    from taichi_sph.app.runner import run_scene
    from taichi_sph.app.scene import parse_scene

    scene = {k: v for k, v in DAMAGED.items() if k != "relax"}
    scene["advect"] = dict(scene["advect"], reference={"dt": 0.004})
    whole = run_scene(parse_scene(scene), out=tmp_path / "whole", quiet=True)
    stop_in_advection(scene, tmp_path / "o")
    kept = tmp_path / "o.staging" / "checkpoint" / "advect_reference.npz"
    assert kept.is_file()
    capsys.readouterr()
    m = run_scene(parse_scene(scene), out=tmp_path / "o", resume=True, quiet=False)
    err = capsys.readouterr().err
    assert "advect_reference: resuming from the checkpoint" in err and "advect: reference run (" not in err
    assert m["advect"]["position_error"] == whole["advect"]["position_error"]
    assert m["advect"]["reference"]["steps"] == whole["advect"]["reference"]["steps"] == 100


def test_an_interrupted_reference_run_goes_on_from_its_checkpoint(tmp_path, capsys):
    """The reference run of an advection checkpoints as the main run does: a SIGTERM in it lost it whole (a tight
    dopri5 reference can be most of a run's time). The resumed run ends as an uninterrupted one."""
    from taichi_sph.app.runner import run_scene
    from taichi_sph.app.scene import parse_scene

    scene = {k: v for k, v in DAMAGED.items() if k != "relax"}
    scene["advect"] = dict(scene["advect"], reference={"dt": 0.004})
    whole = run_scene(parse_scene(scene), out=tmp_path / "whole", quiet=True)
    stop_in_advection(scene, tmp_path / "o", at=0.2, stage="advect_reference_run")
    going = tmp_path / "o.staging" / "checkpoint" / "advect_reference_run.npz"
    assert going.is_file() and not going.with_name("advect_reference.npz").exists()
    capsys.readouterr()
    m = run_scene(parse_scene(scene), out=tmp_path / "o", resume=True, quiet=False)
    err = capsys.readouterr().err
    assert "advect_reference_run: resuming from the checkpoint at 0.2" in err
    assert m["advect"]["position_error"] == whole["advect"]["position_error"]
    assert m["advect"]["reference"]["steps"] == whole["advect"]["reference"]["steps"] == 100
    assert not (tmp_path / "o" / "checkpoint").exists()


def test_a_tiny_interval_moves_the_next_checkpoint_past_now_at_once(tmp_path):
    """checkpoint_every 1e-12 to t = 1 advanced the next time by 1e12 additions (about 1e10 turns under a signal's
    deferral: SIGTERM could not stop it; a hostile user's find, 2026-12-25)."""
    ck = Checkpoints(tmp_path, "advect", 1e-12, "hash")
    ck.save(1.0, 10, {"meta": {}, "arrays": {"x": np.zeros(3)}})
    assert 1.0 < ck.next_at <= 1.0 + 2e-9   # past at and its tolerance (1e-9), as the loop put it
    ck.save(5.0, 20, {"meta": {}, "arrays": {"x": np.zeros(3)}})
    assert 5.0 < ck.next_at <= 5.0 + 2e-9
    ck = Checkpoints(tmp_path, "advect", 0.3, "hash")
    ck.save(1.0, 10, {"meta": {}, "arrays": {"x": np.zeros(3)}})
    assert ck.next_at == pytest.approx(1.2)   # the next multiple of every after at, as the loop gave


def test_more_checkpoints_than_steps_are_refused_by_name(tmp_path):
    from taichi_sph.app.budget import check_steps
    from taichi_sph.app.scene import parse_scene
    from taichi_sph.errors import BudgetError

    scene = parse_scene({"advect": {"t_end": 1.0, "checkpoint_every": 1e-12}})
    with pytest.raises(BudgetError, match=r"advect.checkpoint_every: 1e-12 writes 1e\+12 checkpoints"):
        check_steps(scene)


def test_a_finished_relaxation_keeps_its_end_state_without_checkpoint_every(tmp_path):
    """Without relax.checkpoint_every the end state was not saved (the forced save asked for checkpoints on), and a
    run stopped in its advection relaxed again on --resume, against the docs (a hostile user's find, 2026-12-25)."""
    from taichi_sph.app.runner import run_scene
    from taichi_sph.app.scene import parse_scene

    scene = dict(DAMAGED, relax={k: v for k, v in DAMAGED["relax"].items() if k != "checkpoint_every"},
                 advect={k: v for k, v in DAMAGED["advect"].items() if k != "checkpoint_every"})
    stop_after_the_advection_loop(scene, tmp_path / "o")
    assert (tmp_path / "o.staging" / "checkpoint" / "relax.npz").is_file()
    m = run_scene(parse_scene(scene), out=tmp_path / "o", resume=True, quiet=True)
    ref = run_scene(parse_scene(scene), out=tmp_path / "ref", quiet=True)
    assert m["relax"]["checkpoints"]["resumed_from"]["at"] == ref["relax"]["iterations"]   # not relaxed again
    assert m["relax"]["final"] == ref["relax"]["final"] and not (tmp_path / "o" / "checkpoint").exists()


def test_a_resume_with_an_edited_scene_keeps_none_of_the_old_outputs(tmp_path):
    """--resume after an edit (another scene hash) dropped the stale checkpoints but committed the old scene's frames
    and its fields.npz arrays (stokes_r1) beside the new run's (a hostile user's find, 2026-12-25)."""
    from taichi_sph.app.runner import run_scene
    from taichi_sph.app.scene import parse_scene

    old = dict(DAMAGED, relax=None, stokes={"gradients": ["class", "r1"]},
               advect=dict(DAMAGED["advect"], frames_every=0.05),
               outputs=dict(DAMAGED["outputs"], frames=True))
    old = {k: v for k, v in old.items() if v is not None}
    new = dict(old, stokes={"gradients": ["class"]}, advect=dict(old["advect"], frames_every=0.2))

    stop_after_the_advection_loop(old, tmp_path / "o")
    assert len(list((tmp_path / "o.staging" / "frames").iterdir())) > 3
    run_scene(parse_scene(new), out=tmp_path / "o", resume=True, quiet=True)
    run_scene(parse_scene(new), out=tmp_path / "ref", quiet=True)
    assert sorted(p.name for p in (tmp_path / "o" / "frames").iterdir()) == \
        sorted(p.name for p in (tmp_path / "ref" / "frames").iterdir())
    with np.load(tmp_path / "o" / "fields.npz") as a, np.load(tmp_path / "ref" / "fields.npz") as b:
        assert sorted(a.files) == sorted(b.files) and "stokes_r1" not in a.files


def test_a_resumed_advection_s_gif_has_every_frame(tmp_path):
    """A hostile user's find (documented until 2026-12-25): the GIF of a run stopped in its advection and resumed
    started at the checkpoint, 7 frames where the uninterrupted run had 11. The frames are now kept in checkpoint/
    as they are drawn; the resumed GIF is the uninterrupted one, frame for frame. A damaged one: the GIF starts at
    the checkpoint, with a note."""
    import imageio.v3 as iio

    from taichi_sph.app.runner import run_scene
    from taichi_sph.app.scene import parse_scene

    scene = {"name": "gif", "cloud": {"layout": "cartesian", "n": 100},
             "advect": {"t_end": 0.4, "gamma": 0.05, "integrator": "rk4", "velocity": {"reverse_at": 0.2},
                        "stokes_every": 0.1, "checkpoint_every": 0.1, "frames_every": 0.04},
             "outputs": {"image": False, "plots": False, "gif": True}}
    run_scene(parse_scene(scene), out=tmp_path / "ref", quiet=True)
    want = iio.imread(tmp_path / "ref" / "advect.gif", index=None)
    assert len(want) == 11
    stop_in_advection(scene, tmp_path / "out")
    staging = tmp_path / "out.staging"
    kept = sorted(p.name for p in (staging / "checkpoint").glob("gif_frame_*.npz"))
    assert 5 <= len(kept) < 11
    run_scene(parse_scene(scene), out=tmp_path / "out", resume=True, quiet=True)
    got = iio.imread(tmp_path / "out" / "advect.gif", index=None)
    assert got.shape == want.shape and np.array_equal(got, want)
    assert not (tmp_path / "out" / "checkpoint").exists()

    stop_in_advection(scene, tmp_path / "dmg")
    (tmp_path / "dmg.staging" / "checkpoint" / "gif_frame_00002.npz").write_bytes(b"garbage")
    run_scene(parse_scene(scene), out=tmp_path / "dmg", resume=True, quiet=True)
    assert len(iio.imread(tmp_path / "dmg" / "advect.gif", index=None)) == 11 - len(kept)


def test_a_resumed_stage_counts_the_time_of_its_earlier_attempts(tmp_path):
    """A hostile user's find: a resumed relaxation's wall_time (and an advection's wall) covered only the last
    attempt, and the studies plotted errors against that. The checkpoint now carries the stage's elapsed time; the
    resumed stage reports its own plus that (checkpoints.earlier_wall)."""
    import time

    from taichi_sph.app.runner import run_scene
    from taichi_sph.app.scene import parse_scene

    ck = Checkpoints(tmp_path, "relax", 10, "h")
    time.sleep(0.05)
    ck.save(10, 10, {"arrays": {"x": np.arange(3.0)}, "meta": {}})
    again = Checkpoints(tmp_path, "relax", 10, "h")
    assert again.load() is not None and 0.05 <= again.earlier < 5
    assert again.summary()["earlier_wall"] == again.earlier

    stop_in_advection(DAMAGED, tmp_path / "out")
    with np.load(tmp_path / "out.staging" / "checkpoint" / "advect.npz") as z:
        elapsed = json.loads(str(z["__meta__"]))["elapsed"]
    m = run_scene(parse_scene(DAMAGED), out=tmp_path / "out", resume=True, quiet=True)
    assert m["advect"]["checkpoints"]["earlier_wall"] == elapsed > 0
    assert m["advect"]["wall"] > elapsed
    assert m["relax"]["checkpoints"]["earlier_wall"] > 0 and m["relax"]["wall_time"] >= \
        m["relax"]["checkpoints"]["earlier_wall"]
