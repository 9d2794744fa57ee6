"""Where the runs of a sweep execute: in this process, in a pool of processes, or on Dask (docs/studies.md).

:func:`map_tasks` runs ``task(item)`` for every item and yields ``(index, result, error)`` as tasks
finish, whatever the executor; a task that raises is yielded with its error and the others go on. With
``processes``, a worker process that dies breaks its pool: the unfinished tasks go on in a fresh one, and a task
whose worker dies in two pools is yielded with a :class:`WorkerDied` error.
Each worker process gets its share of the cores for Taichi's threads (``TI_CPU_MAX_NUM_THREADS``,
set before Taichi starts in it) and initialises Taichi once, on its first task.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing
import multiprocessing.forkserver
import os
import signal
import sys
import threading
import uuid
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Iterator

EXECUTORS = ("serial", "processes", "dask")


@dataclass(frozen=True)
class ExecutorPlan:
    """How a sweep runs: the executor, its worker count and the Taichi threads of each worker."""

    executor: str
    workers: int | None   # None: the workers of a scheduler given (its own count)
    threads: int | None   # None: a scheduler's worker sets its own (TI_CPU_MAX_NUM_THREADS there, else its cores)
    scheduler: str | None = None   # a dask.distributed scheduler address; None: a LocalCluster of our own
    reason: str = ""


def plan(executor: str | None, n_tasks: int, scheduler: str | None = None, cores: int | None = None) -> ExecutorPlan:
    """The default is ``processes`` with one worker per core, or ``serial`` when there is one core or one task
    (a single run then keeps every core for its own kernels)."""
    if cores is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if scheduler is not None:   # its workers are on other machines: neither their count nor their cores are ours
        return ExecutorPlan("dask", None, None, scheduler,
                            reason=f"the workers of the scheduler {scheduler}, each with the Taichi threads it sets")
    if executor is None:
        if cores < 2 or n_tasks < 2:
            return ExecutorPlan("serial", 1, cores, reason="one core or one run: the run keeps every core")
        executor = "processes"
    if executor == "serial":
        return ExecutorPlan("serial", 1, cores, reason="asked for")
    workers = max(1, min(cores, n_tasks))
    threads = max(1, cores // workers)
    return ExecutorPlan(executor, workers, threads, scheduler,
                        reason=f"{workers} workers x {threads} Taichi threads on {cores} cores")


_INTERRUPTED = False   # in a worker process: a run there was stopped by SIGTERM/SIGINT
_REPORTS = None        # in a worker process: where it says which task it starts and ends (a pipe to map_tasks)
_PARENT = None         # in a worker process: the pid of the sweep's process that started it


class WorkerDied(RuntimeError):
    """A task whose worker process died while it ran, in two process pools one after the other."""


PR_SET_PDEATHSIG = 1   # prctl(2): the signal a process gets when its parent dies (Linux)


def _die_with_parent() -> None:
    """A worker ends when the sweep's process dies (SIGKILL, the out-of-memory killer): left alone it ran its run to
    the end, its pool's resource tracker with it (docs/studies.md, "The sweep's own process killed")."""
    import ctypes

    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def _init_worker(threads: int, reports=None, parent: int | None = None) -> None:
    global _REPORTS, _PARENT
    os.environ["TI_CPU_MAX_NUM_THREADS"] = str(threads)
    _REPORTS = reports
    if sys.platform.startswith("linux") and parent is not None:
        _PARENT = parent
        _die_with_parent()
        if os.getppid() != parent:   # the sweep's process died before the request: no signal will come
            os._exit(128 + signal.SIGTERM)


def _report(*words) -> None:
    """One short message to map_tasks: a single write on a pipe (atomic, no lock a killed worker could hold)."""
    if _REPORTS is not None:
        with contextlib.suppress(OSError):
            _REPORTS.send_bytes(" ".join(map(str, words)).encode())


def _run_in_worker(task: Callable, item: Any, k: int | None = None):
    """A task in a process-pool worker; once one was interrupted (the sweep is stopping), the tasks the pool had
    already queued to this worker do not start (the pool cannot cancel those). Says when task ``k`` starts and
    when it ends, however it ends (a start without an end: the worker died while it ran)."""
    global _INTERRUPTED
    if _INTERRUPTED:
        raise RuntimeError("not started: the sweep was interrupted")
    _report("start", k, os.getpid())
    try:
        return task(item)
    except KeyboardInterrupt:
        _INTERRUPTED = True
        if _PARENT is not None and os.getppid() != _PARENT:   # the sweep's process died (_die_with_parent): the run
            os._exit(128 + signal.SIGTERM)                     # has its checkpoint, and no pool is left to serve
        raise
    finally:
        _report("end", k)


def _call(task: Callable, item: Any, threads: int | None):
    """Run one task in a worker (the thread limit, unless the worker's own, is set before the task first starts
    Taichi there)."""
    if threads is not None:
        os.environ.setdefault("TI_CPU_MAX_NUM_THREADS", str(threads))
    return task(item)


def map_tasks(task: Callable, items: Iterable, p: ExecutorPlan, log: Callable[[str], None] | None = None
              ) -> Iterator[tuple[int, Any, BaseException | None]]:
    """Yield (index, result, None) or (index, None, error) for each item, in completion order."""
    items = list(items)
    if p.executor == "serial":
        for k, item in enumerate(items):
            try:
                yield k, task(item), None
            except (KeyboardInterrupt, SystemExit):
                raise
            except Exception as exc:  # noqa: BLE001 - one failed task must not lose the others
                yield k, None, exc
        return
    if p.executor == "processes":
        yield from _map_processes(task, items, p, log)
        return
    yield from _map_dask(task, items, p, log)


def _map_processes(task, items: list, p: ExecutorPlan, log):
    """:func:`map_tasks` on a pool of spawned processes that outlives a dead worker.

    A worker that dies (SIGKILL, out of memory, a crash) breaks the whole pool: every task not finished gets
    BrokenProcessPool, the runs in progress on the other workers included (the pool sends them SIGTERM: they write a
    checkpoint and stop). The tasks not finished then go on in a fresh pool (a run from its checkpoint); the one
    whose worker died, known by the start it reported without an end, counts a strike, and a task that breaks a
    second pool is yielded with a :class:`WorkerDied` error while the others go on.
    """
    ctx = multiprocessing.get_context("spawn")   # a fresh interpreter per worker: no inherited Taichi state
    todo = list(range(len(items)))   # the tasks not finished, in order
    strikes: dict[int, int] = {}     # pool breaks in which a task's worker died while it ran
    idle_breaks = 0                  # breaks in a row with no task to blame (a worker died at its start?)
    while todo:
        reader, writer = ctx.Pipe(duplex=False)
        running: dict[int, int] = {}   # task -> pid of its worker: started, not ended
        broken: BaseException | None = None
        try:
            with cf.ProcessPoolExecutor(max_workers=max(1, min(p.workers, len(todo))), mp_context=ctx,
                                        initializer=_init_worker, initargs=(p.threads, writer, os.getpid())) as pool:
                try:
                    futures = {pool.submit(_run_in_worker, task, items[k], k): k for k in todo}
                    for fut in cf.as_completed(futures):
                        k, exc = futures[fut], fut.exception()
                        _read_reports(reader, running)
                        if isinstance(exc, BrokenProcessPool):
                            broken = exc   # the pool is lost: what became of each task is decided below
                            continue
                        todo.remove(k)
                        yield k, (None if exc else fut.result()), exc
                except BaseException:
                    pool.shutdown(wait=False, cancel_futures=True)
                    for child in multiprocessing.active_children():   # the runs in progress checkpoint and stop
                        child.terminate()
                    raise
                workers = dict(getattr(pool, "_processes", None) or {})   # pid -> Process (exit codes once joined)
            if broken is None:
                return
            _read_reports(reader, running)
        finally:
            reader.close()
            writer.close()
        died = {k: _exit_status(workers.get(pid)) for k, pid in running.items() if k in todo}
        # a worker the pool itself stopped (SIGTERM) is not the one that broke it, when the exit status tells
        blamed = {k: how for k, how in died.items() if how != "killed by SIGTERM"} or died
        if not blamed:
            idle_breaks += 1
            if idle_breaks >= 2:
                for k in list(todo):
                    todo.remove(k)
                    yield k, None, WorkerDied(f"not run: the process pool broke twice with no task running "
                                              f"(a worker process died as it started?): {broken}")
                return
        else:
            idle_breaks = 0
        for k, how in blamed.items():
            strikes[k] = strikes.get(k, 0) + 1
            if strikes[k] >= 2:
                todo.remove(k)
                yield k, None, WorkerDied(f"its worker process died ({how}) while it ran, in two process pools one "
                                          "after the other (out of memory, or a crash?)")
        if log is not None and todo:
            hows = ", ".join(sorted(set(blamed.values()))) or "with no task running"
            log(f"a worker process died ({hows}): the process pool is lost; a fresh one goes on with the {len(todo)} "
                "unfinished task(s)")


def _read_reports(reader, running: dict) -> None:
    """The workers' start and end messages so far (_run_in_worker) into ``running`` (task -> pid)."""
    with contextlib.suppress(OSError, EOFError):
        while reader.poll():
            words = reader.recv_bytes().decode().split()
            if words[0] == "start":
                running[int(words[1])] = int(words[2])
            elif words[0] == "end":
                running.pop(int(words[1]), None)


def _exit_status(process) -> str:
    """How a worker process ended, in words (after it was joined)."""
    code = getattr(process, "exitcode", None)
    if code is None:
        return "its exit status unknown"
    if code < 0:
        with contextlib.suppress(ValueError):
            return f"killed by {signal.Signals(-code).name}"
        return f"killed by signal {-code}"
    return f"exit status {code}"


def _map_dask(task, items, p: ExecutorPlan, log):
    try:
        import dask
        from dask.distributed import Client, as_completed
    except ImportError:
        raise RuntimeError("sweep.executor: dask needs the dask extra: pip install 'taichi_sph[dask]'") from None
    cluster = None
    with dask.config.set({"distributed.worker.multiprocessing-method": "forkserver"}):
        if p.scheduler is None:
            cluster, client = _local_cluster(p)
        else:
            client = Client(p.scheduler, timeout="20s")
            if log is not None:
                log(f"dask scheduler {p.scheduler}: {len(client.scheduler_info().get('workers', {}))} workers now")
        try:
            if log is not None and client.dashboard_link:
                log(f"dask dashboard: {client.dashboard_link}")
            # keys unique to this call: Dask takes equal keys for one task, so two sweeps on one scheduler got
            # each other's results
            token = uuid.uuid4().hex
            futures = {client.submit(_call, task, item, p.threads, pure=False, key=f"taichi-sph-run-{k}-{token}"): k
                       for k, item in enumerate(items)}
            for fut in as_completed(list(futures)):
                k = futures[fut]
                if fut.status == "error":
                    yield k, None, fut.exception()
                else:
                    yield k, fut.result(), None
        finally:
            client.close()
            if cluster is not None:
                cluster.close()


def _local_cluster(p: ExecutorPlan):
    """A LocalCluster of p.workers processes that ignore SIGINT, a Ctrl-C while it starts acted on once it is up.

    A terminal's Ctrl-C reaches every process of its group. The workers are forked by multiprocessing's fork server,
    started here with SIGINT ignored, which its children inherit; this process holds a Ctrl-C during the start and
    then closes the cluster and raises it (docs/studies.md, "Signals"): cut short, Dask's start would leave workers
    starting, and a close that waits for them (10 s and asyncio tracebacks, measured).
    """
    from dask.distributed import Client, LocalCluster
    from distributed.utils import get_mp_context

    get_mp_context()   # Dask's modules preloaded into the fork server, before it starts
    held: list[int] = []
    main = threading.current_thread() is threading.main_thread()
    old = signal.getsignal(signal.SIGINT) if main else None
    if main:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            multiprocessing.forkserver.ensure_running()
        finally:
            signal.signal(signal.SIGINT, old if old in (signal.SIG_IGN, signal.SIG_DFL, None)
                          else lambda signum, _frame: held.append(signum))
    try:
        cluster = LocalCluster(n_workers=p.workers, threads_per_worker=1, processes=True, dashboard_address=":0",
                               env={"TI_CPU_MAX_NUM_THREADS": str(p.threads)})
    finally:
        if main:
            signal.signal(signal.SIGINT, old)
    if held:
        cluster.close()
        old(signal.SIGINT, None)   # the default handler raises KeyboardInterrupt
    return cluster, Client(cluster)
