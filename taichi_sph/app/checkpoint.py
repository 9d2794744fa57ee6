"""Checkpoints inside long runs (docs/studies.md): one file per stage in the run's staging folder.

A stage's loop calls a :class:`Checkpoints` after each step with the step's time (advect) or iteration
(relax) and a function giving the loop's whole state; every ``checkpoint_every`` it is written,
atomically, to ``<staging>/checkpoint/<stage>.npz`` (arrays, and the scalars as JSON). ```--resume``
keeps the staging folder, and the stage continues from the file when its scene hash matches (a finished
relaxation keeps its end state until the whole run has finished: the runner calls :func:`clear_all`). Inside
:meth:`Checkpoints.guard` a SIGTERM or SIGINT only raises a flag: the loop writes a checkpoint at the
end of the step it is in and then the signal's own handler runs (the runner's exit 143 / 130).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import threading
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from taichi_sph.files import atomic_path

SIGNALS = (signal.SIGTERM, signal.SIGINT)
META = "__meta__"


class Checkpoints:
    """The checkpoints of one stage of one run; ``every`` in the loop's units (None: only on a signal)."""

    def __init__(self, folder: Path, stage: str, every: float | None, scene_hash: str | None,
                 log: Callable[[str], None] | None = None):
        self.path = Path(folder) / "checkpoint" / f"{stage}.npz"
        self.stage, self.every, self.scene_hash = stage, every, scene_hash
        self.log = log or (lambda msg: None)
        self.next_at = every if every is not None else float("inf")
        self.saved = 0
        self.resumed: dict | None = None    # {"at", "step"} of the checkpoint this run went on from
        self.extra: dict = {}               # the stage's own scalars (e.g. the frame counter), saved alongside
        self._pending: tuple | None = None  # (signum, the handler it had) of a deferred signal

    def load(self) -> dict | None:
        """The saved state ({"arrays", "meta"}) if a checkpoint of this scene exists, else None."""
        if not self.path.is_file():
            return None
        try:
            with np.load(self.path, allow_pickle=False) as z:
                meta = json.loads(str(z[META]))
                arrays = {k: z[k] for k in z.files if k != META}
        except Exception as exc:  # noqa: BLE001 - a damaged checkpoint is a fresh start, not a failure
            self.log(f"{self.stage}: checkpoint {self.path.name} unreadable ({type(exc).__name__}); starting over")
            return None
        if meta.get("scene_hash") != self.scene_hash:
            self.log(f"{self.stage}: checkpoint of another scene (hash {meta.get('scene_hash')}); starting over")
            return None
        self.saved = int(meta["saved"])
        if "every" in meta and meta["every"] == self.every:   # the same schedule goes on
            self.next_at = float(meta["next_at"])
        else:   # the interval is not in the scene hash: a new one counts from the point resumed at
            self.next_at = float(meta["at"]) + self.every if self.every is not None else float("inf")
        self.resumed = {"at": meta["at"], "step": meta["step"]}
        self.extra = dict(meta.get("extra", {}))
        self.log(f"{self.stage}: resuming from the checkpoint at {meta['at']:.6g} (step {meta['step']})")
        return {"arrays": arrays, "meta": meta["state"]}

    def save(self, at: float, step: int, state: dict) -> None:
        """Write the state atomically (a reader or a SIGKILL never sees half a checkpoint)."""
        if self.every is not None:
            eps = 1e-9 * max(abs(self.every), 1.0)
            while self.next_at <= at + eps:
                self.next_at += self.every
        self.saved += 1
        meta = {"scene_hash": self.scene_hash, "stage": self.stage, "at": at, "step": step, "next_at": self.next_at,
                "every": self.every, "saved": self.saved, "extra": self.extra, "state": state["meta"]}
        with atomic_path(self.path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **{META: np.array(json.dumps(meta))}, **state["arrays"])
            fh.flush()
            os.fsync(fh.fileno())

    def __call__(self, at: float, step: int, state: Callable[[], dict], force: bool = False) -> None:
        """After a step: save if one is due (or ``force``, with checkpoints on) or a signal came, then let a deferred
        signal act."""
        eps = 1e-9 * max(abs(self.every or 1.0), 1.0)
        if (force and self.every is not None) or self._pending is not None or at >= self.next_at - eps:
            self.save(at, step, state())
        if self._pending is not None:
            self._deliver()

    def clear(self) -> None:
        """The stage finished: its checkpoint is not part of the results."""
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        with contextlib.suppress(OSError):
            self.path.parent.rmdir()

    def summary(self) -> dict:
        return {"every": self.every, "saved": self.saved, "resumed_from": self.resumed}

    @contextlib.contextmanager
    def guard(self) -> Iterator[None]:
        """SIGTERM / SIGINT wait for the end of the current step (main thread only; elsewhere nothing changes)."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        old = {s: signal.getsignal(s) for s in SIGNALS}

        def defer(signum, frame):
            if self._pending is None:
                self._pending = (signum, old[signum])

        for s in SIGNALS:
            signal.signal(s, defer)
        try:
            yield
        finally:
            for s, handler in old.items():
                signal.signal(s, handler)
            if self._pending is not None:   # a signal after the last step: act on it now
                self._deliver()

    def _deliver(self) -> None:
        signum, handler = self._pending
        self._pending = None
        self.log(f"{self.stage}: checkpoint written on {signal.Signals(signum).name}")
        if callable(handler):
            handler(signum, None)
        elif handler != signal.SIG_IGN:
            raise KeyboardInterrupt("SIGTERM" if signum == signal.SIGTERM else "Ctrl-C")


def clear_all(folder: Path) -> None:
    """A run that finished keeps no checkpoints (they are not results)."""
    import shutil

    shutil.rmtree(Path(folder) / "checkpoint", ignore_errors=True)
