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
