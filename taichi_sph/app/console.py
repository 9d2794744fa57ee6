"""What a run tells a person: every progress and log line goes to stderr (stdout carries results only)."""

from __future__ import annotations

import contextlib
import sys
import time
from typing import Callable, Iterator


def log(name: str, msg: str, quiet: bool = False) -> None:
    """One line ``[name] msg`` on stderr (nothing under --quiet)."""
    if not quiet:
        print(f"[{name}] {msg}", file=sys.stderr, flush=True)


@contextlib.contextmanager
def progress(name: str, total: float, description: str, quiet: bool = False) -> Iterator[Callable[..., None]]:
    """A progress bar on a terminal (rich); otherwise (a log) a line every 10 % and at least every LOG_EVERY seconds,
    with the time left at the pace so far; yields advance(n=1)."""
    if quiet:
        yield lambda n=1: None
        return
    if sys.stderr.isatty():
        from rich.console import Console
        from rich.progress import Progress

        with Progress(transient=True, console=Console(stderr=True)) as bar:
            task = bar.add_task(f"[{name}] {description}", total=total)
            yield lambda n=1: bar.advance(task, n)
        return
    start = time.perf_counter()
    state = {"done": 0.0, "next": 0.1 * total, "t0": start, "said": start}

    def advance(n=1):
        state["done"] += n
        now = time.perf_counter()
        # every 10 %, and at least every LOG_EVERY seconds with the time left at this pace (a run of days says so)
        if state["done"] >= state["next"] or now - state["said"] >= LOG_EVERY:
            while 0 < total and state["next"] <= state["done"]:
                state["next"] += 0.1 * total
            state["said"], spent = now, now - state["t0"]
            left = spent * (total - state["done"]) / state["done"] if 0 < state["done"] < total else 0.0
            log(name, f"{description}: {100 * state['done'] / total:.0f}% ({spent:.1f} s"
                + (f", about {_duration(left)} left)" if left > 0 else ")"))
    yield advance


LOG_EVERY = 60.0   # seconds between the progress lines of a log (stderr not a terminal), at least


def _duration(seconds: float) -> str:
    """A time span as a person reads it: 45 s, 12 min, 3.1 h, 11 days."""
    for unit, size in (("days", 86400.0), ("h", 3600.0), ("min", 60.0)):
        if seconds >= 2 * size:
            return f"{seconds / size:.2g} {unit}" if unit != "min" else f"{seconds / size:.0f} min"
    return f"{seconds:.0f} s"
