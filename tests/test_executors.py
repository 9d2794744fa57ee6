"""The executors give the same results in any order of completion, and a failed task loses nothing else."""

import math

import pytest

from taichi_sph.app.executors import map_tasks, plan

ITEMS = [5, 3, -1, 10, 0]   # math.factorial(-1) raises ValueError


def _collect(p):
    out = {}
    for k, result, error in map_tasks(math.factorial, ITEMS, p):
        out[k] = ("error", type(error).__name__) if error is not None else ("ok", result)
    return out


EXPECTED = {0: ("ok", 120), 1: ("ok", 6), 2: ("error", "ValueError"), 3: ("ok", 3628800), 4: ("ok", 1)}


def test_plan_defaults():
    assert plan(None, 10, cores=1).executor == "serial"
    assert plan(None, 1, cores=8).executor == "serial"
    p = plan(None, 10, cores=8)
    assert (p.executor, p.workers, p.threads) == ("processes", 8, 1)
    p = plan("dask", 3, cores=8)
    assert (p.workers, p.threads) == (3, 2)
    assert plan("processes", 5, scheduler="tcp://127.0.0.1:8786").executor == "dask"


@pytest.mark.parametrize("executor", ["serial", "processes"])
def test_serial_and_processes(executor):
    assert _collect(plan(executor, len(ITEMS), cores=2)) == EXPECTED


def test_dask_local_cluster():
    pytest.importorskip("dask.distributed")
    assert _collect(plan("dask", len(ITEMS), cores=2)) == EXPECTED


def _sigint_disposition(_item):
    import signal

    return signal.getsignal(signal.SIGINT) == signal.SIG_IGN


def test_dask_workers_ignore_ctrl_c_and_this_process_keeps_its_handler():
    """Ctrl-C reaches the whole process group: the LocalCluster's workers ignore it (no traceback from each), while
    this process keeps its own handler, which stops the sweep and closes the cluster."""
    pytest.importorskip("dask.distributed")
    import signal

    before = signal.getsignal(signal.SIGINT)
    results = [r for _, r, e in map_tasks(_sigint_disposition, [0, 1], plan("dask", 2, cores=2))]
    assert results == [True, True]
    assert signal.getsignal(signal.SIGINT) is before


def test_a_ctrl_c_while_the_local_cluster_starts_stops_the_sweep_once_it_is_up(tmp_path, monkeypatch):
    """A Ctrl-C during the 2-5 s of the cluster's start is held, then the cluster is closed and the interrupt raised:
    no run starts (it was lost before: the start ignored SIGINT)."""
    pytest.importorskip("dask.distributed")
    import functools
    import os
    import signal
    from pathlib import Path

    import dask.distributed

    real = dask.distributed.LocalCluster

    def interrupted_start(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGINT)   # delivered while the cluster starts
        return real(*args, **kwargs)

    monkeypatch.setattr(dask.distributed, "LocalCluster", interrupted_start)
    before = signal.signal(signal.SIGINT, signal.default_int_handler)   # as in a terminal, whatever runs the tests
    try:
        with pytest.raises(KeyboardInterrupt):
            list(map_tasks(functools.partial(Path.touch, tmp_path / "ran"), [0], plan("dask", 2, cores=2)))
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, before)
    assert not (tmp_path / "ran").exists()


def test_an_interrupted_worker_starts_no_queued_task(tmp_path):
    """After a run in a worker is stopped by a signal (a KeyboardInterrupt there: the run's own SIGTERM handler
    raises one, as Ctrl-C does; raised directly here, since SIGINT may be ignored where the tests run), the
    tasks the pool had already queued to that worker do not start: a stopping sweep begins no new runs."""
    import functools
    import operator
    from pathlib import Path

    items = [functools.partial(exec, "raise KeyboardInterrupt('SIGTERM')")] + \
        [functools.partial(Path.touch, tmp_path / f"ran{k}") for k in range(3)]
    out = {k: error for k, _, error in map_tasks(operator.call, items, plan("processes", 1, cores=1))}
    assert isinstance(out[0], KeyboardInterrupt)
    assert all(isinstance(out[k], RuntimeError) and "not started" in str(out[k]) for k in (1, 2, 3))
    assert not list(tmp_path.iterdir())


def _fragile(item):
    """A task for the dead-worker tests (a plain function: pickled by name into the spawned workers): ``once`` kills
    its worker (SIGKILL) the first time it runs, ``exits`` ends its worker with os._exit(1) the first time, ``always``
    kills it every time, ``ok`` sleeps a little, so that it is in progress when another breaks the pool."""
    import os
    import signal
    import time
    from pathlib import Path

    kind, marker = item
    first = not Path(marker).exists()
    Path(marker).touch()
    time.sleep(0.3)
    if kind == "always" or (kind == "once" and first):
        os.kill(os.getpid(), signal.SIGKILL)
    if kind == "exits" and first:
        os._exit(1)
    time.sleep(0.2)
    return kind, os.getpid()


@pytest.mark.parametrize("kinds", [["ok", "once", "ok", "ok"], ["exits", "ok", "always", "ok", "ok"]])
def test_a_dead_worker_costs_its_pool_not_the_other_tasks(tmp_path, kinds):
    """kill -9 of a worker breaks the whole pool (every unfinished task gets BrokenProcessPool, the healthy ones in
    progress included): the unfinished tasks go on in a fresh pool; a task whose worker dies in a second pool too
    fails with WorkerDied, and the others still finish."""
    from taichi_sph.app.executors import WorkerDied

    items = [(kind, str(tmp_path / f"ran{k}")) for k, kind in enumerate(kinds)]
    logs = []
    out = {k: (result, error) for k, result, error in map_tasks(_fragile, items, plan("processes", len(items), cores=2),
                                                                logs.append)}
    assert sorted(out) == list(range(len(kinds)))
    for k, kind in enumerate(kinds):
        result, error = out[k]
        if kind == "always":
            assert isinstance(error, WorkerDied) and result is None
            assert str(error).startswith("its worker process died (killed by SIGKILL) while it ran")
        else:
            assert error is None and result[0] == kind, (k, error)
    assert logs and all("a worker process died" in m and "a fresh one goes on" in m for m in logs)
    assert any("killed by SIGKILL" in m for m in logs)
    assert ("exits" not in kinds) or any("exit status 1" in m for m in logs)
