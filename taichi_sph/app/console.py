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
    """A progress bar on a terminal (rich), a line every 10% otherwise; yields advance(n=1)."""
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
    state = {"done": 0.0, "next": 0.1 * total, "t0": time.perf_counter()}

    def advance(n=1):
        state["done"] += n
        if state["done"] >= state["next"]:
            state["next"] += 0.1 * total
            log(name, f"{description}: {100 * state['done'] / total:.0f}% ({time.perf_counter() - state['t0']:.1f} s)")
    yield advance
