"""Checkpoints inside long runs (docs/studies.md): one file per stage in the run's staging folder.

A stage's loop calls a :class:`Checkpoints` after each step with the step's time (advect) or iteration
(relax) and a function giving the loop's whole state; every ``checkpoint_every`` it is written,
atomically, to ``<staging>/checkpoint/<stage>.npz`` (arrays, and the scalars as JSON). ```--resume``
keeps the staging folder, and the stage continues from the file when its scene hash matches (a finished
relaxation keeps its end state until the whole run has finished: the runner calls :func:`clear_all`). Inside
:meth:`Checkpoints.guard` a SIGTERM or SIGINT only raises a flag: the loop writes a checkpoint at the
end of the step it is in and then the signal's own handler runs (the runner's exit 143 / 130).

A checkpoint that cannot be trusted is a fresh start, never a failure: an unreadable file, one that lacks a key,
holds an array of another shape or dtype or a non-finite number, or whose contents differ from the checksum saved
with them (:meth:`Checkpoints.load`, with the stage's own ``check``), and one whose state the stage cannot restore
(:meth:`Checkpoints.resume`) give a one-line note naming the file and the problem, and the stage starts over.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import threading
import time
import zlib
from pathlib import Path
from typing import Any, Callable, Iterator, TypeVar

import numpy as np

from taichi_sph.files import atomic_path

SIGNALS = (signal.SIGTERM, signal.SIGINT)
META = "__meta__"
GIF_FRAME = "gif_frame_{:05d}.npz"   # an advection's GIF frames, beside its checkpoint until the run ends
DIGEST = "__digest__"   # CRC-32 of __meta__ and every array, as written (a file edited since no longer matches it)
T = TypeVar("T")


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
        self.discarded: str | None = None   # why a checkpoint found was not used (damaged, unreadable, not restored)
        self.extra: dict = {}               # the stage's own scalars (e.g. the frame counter), saved alongside
        self._pending: tuple | None = None  # (signum, the handler it had) of a deferred signal
        self._restored = True               # False while resume() waits for the loop's first report
        self.earlier = 0.0                  # wall seconds of the earlier attempts, to their last checkpoint
        self._since = time.perf_counter()   # this attempt's start

    def load(self, check: Callable[[dict, dict], str | None] | None = None) -> dict | None:
        """The saved state ({"arrays", "meta"}) if a sound checkpoint of this scene exists, else None.

        ``check(arrays, meta)``: the stage's own checks (the arrays' shapes and dtypes, its state's keys), returning
        what is wrong or None. A damaged checkpoint is noted (naming the file and the problem) and ignored.
        """
        self.discarded = None
        if not self.path.is_file():
            return None
        try:
            with np.load(self.path, allow_pickle=False) as z:
                names = list(z.files)
                if META not in names:
                    return self._ignore(f"damaged: it has no {META}")
                text = str(z[META])
                digest = str(z[DIGEST]) if DIGEST in names else None
                arrays = {k: z[k] for k in names if k not in (META, DIGEST)}
            meta = json.loads(text)
        except Exception as exc:  # noqa: BLE001 - a damaged checkpoint is a fresh start, not a failure
            return self._ignore(f"unreadable ({type(exc).__name__})")
        if not isinstance(meta, dict):
            return self._ignore(f"damaged: its {META} is {type(meta).__name__}, not a mapping")
        if meta.get("scene_hash") != self.scene_hash:
            self.log(f"{self.stage}: checkpoint of another scene (hash {meta.get('scene_hash')}); starting over")
            return None
        problem = self._problem(meta, arrays)
        if problem is None and check is not None:
            problem = check(arrays, meta)
        if problem is None and digest is not None and digest != _digest(text, arrays):
            problem = "its contents no longer match the checksum written with them"
        if problem is not None:
            return self._ignore(f"damaged: {problem}")
        self.saved = int(meta["saved"])
        if "every" in meta and meta["every"] == self.every:   # the same schedule goes on
            self.next_at = float(meta["next_at"])
        else:   # the interval is not in the scene hash: a new one counts from the point resumed at
            self.next_at = float(meta["at"]) + self.every if self.every is not None else float("inf")
        self.resumed = {"at": meta["at"], "step": meta["step"]}
        self.extra = dict(meta.get("extra", {}))
        self.earlier = float(meta.get("elapsed", 0.0))
        self.log(f"{self.stage}: resuming from the checkpoint at {meta['at']:.6g} (step {meta['step']})")
        return {"arrays": arrays, "meta": meta["state"]}

    def _problem(self, meta: dict, arrays: dict) -> str | None:
        """What is wrong with the parts of a checkpoint that every stage has (None: nothing)."""
        if meta.get("stage", self.stage) != self.stage:
            return f"it is the {meta['stage']!r} stage's checkpoint"
        problem = meta_problem(meta, {"at": float, "step": int, "saved": int, "every?": (float, None),
                                      "extra?": dict, "state": dict, "elapsed?": float}, META)
        if problem is None and not meta.get("elapsed", 0.0) >= 0:
            problem = f"its {META}.elapsed is {meta['elapsed']!r}, not a time >= 0"
        if problem is None and "every" in meta and meta["every"] == self.every:   # next_at is then read
            problem = meta_problem(meta, {"next_at": float if self.every is not None else (float, math.inf)}, META)
        if problem is None:
            problem = meta_problem(meta.get("extra", {}), {}, f"{META}.extra", scalars=True)
        for name, a in arrays.items():
            problem = problem or array_problem(arrays, name)
        return problem

    def _ignore(self, why: str) -> None:
        """A checkpoint not used: the note (and in :meth:`summary`), then the stage starts over."""
        self.discarded = why[:600]
        self.log(f"{self.stage}: checkpoint {self.path.name} {self.discarded}; starting over")
        return None

    def resume(self, go: Callable[[dict | None], T], saved: dict | None, reset: Callable[[], None]) -> T:
        """``go(saved)``: the stage's loop, resumed from ``saved`` (a :meth:`load`). If it raises before its first
        step has reported (this object called as its checkpoint, or a function of :meth:`watch`), the saved state
        could not be restored: the note, then ``reset()`` (the cloud back to where the stage began) and ``go(None)``,
        the stage from its start, with this object as if no checkpoint had been found."""
        self._restored = saved is None
        if saved is None:
            return go(None)
        try:
            return go(saved)
        except Exception as exc:  # noqa: BLE001 - a state that cannot be restored is a fresh start, not a failure
            if self._restored:
                raise
            what = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
            self._ignore(f"cannot be restored ({what[:300]})")
        self.saved, self.resumed, self.extra, self.earlier = 0, None, {}, 0.0
        self.next_at = self.every if self.every is not None else float("inf")
        self._restored = True
        reset()
        return go(None)

    def watch(self, fn: Callable | None) -> Callable:
        """``fn`` (None: nothing), and a sign for :meth:`resume` that the loop has restored its state and stepped."""
        def watched(*args, **kwargs):
            self._restored = True
            return fn(*args, **kwargs) if fn is not None else None

        return watched

    def save(self, at: float, step: int, state: dict) -> None:
        """Write the state atomically (a reader or a SIGKILL never sees half a checkpoint)."""
        if self.every is not None:
            eps = 1e-9 * max(abs(self.every), 1.0)
            if self.next_at <= at + eps:   # the next multiple past at, computed: a loop of 1e10 additions never ended
                self.next_at += (math.floor((at + eps - self.next_at) / self.every) + 1) * self.every
                self.next_at = max(self.next_at, math.nextafter(at, math.inf))
        self.saved += 1
        meta = {"scene_hash": self.scene_hash, "stage": self.stage, "at": at, "step": step, "next_at": self.next_at,
                "every": self.every, "saved": self.saved, "extra": self.extra, "state": state["meta"],
                "elapsed": self.earlier + (time.perf_counter() - self._since)}
        text = json.dumps(meta)
        arrays = {k: np.asarray(v) for k, v in state["arrays"].items()}
        with atomic_path(self.path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **{META: np.array(text), DIGEST: np.array(_digest(text, arrays))}, **arrays)
            fh.flush()
            os.fsync(fh.fileno())

    def __call__(self, at: float, step: int, state: Callable[[], dict], force: bool = False) -> None:
        """After a step: save if one is due, or ``force`` (a finished stage's end state, checkpoints on or not), or a
        signal came; then let a deferred signal act."""
        self._restored = True
        eps = 1e-9 * max(abs(self.every or 1.0), 1.0)
        if force or self._pending is not None or at >= self.next_at - eps:   # force: a stage's end state, always
            self.save(at, step, state())
        if self._pending is not None:
            self._deliver()

    def clear(self) -> None:
        """The stage finished: its checkpoint is not part of the results."""
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        with contextlib.suppress(OSError):
            self.path.parent.rmdir()

    def keep_frame(self, k: int, image: np.ndarray) -> None:
        """GIF frame ``k`` beside the checkpoint (removed with it when the run has finished): a resumed run's GIF
        then has every frame."""
        path = self.path.parent / GIF_FRAME.format(k)
        path.parent.mkdir(exist_ok=True)
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            np.savez_compressed(fh, image=image)

    def kept_frames(self, count: int) -> list:
        """The GIF frames 0 .. count-1 a stopped run kept, or none (with a note) if one is missing or damaged: the
        GIF then starts at the checkpoint."""
        frames = []
        for k in range(count):
            try:
                with np.load(self.path.parent / GIF_FRAME.format(k)) as z:
                    image = z["image"]
            except (OSError, ValueError, KeyError) as exc:
                self.log(f"{self.stage}: GIF frame {k} of the stopped run cannot be read ({type(exc).__name__}): the "
                         f"GIF starts at the checkpoint (frame {count})")
                return []
            if image.dtype != np.uint8 or image.ndim != 3 or (frames and image.shape != frames[0].shape):
                self.log(f"{self.stage}: GIF frame {k} of the stopped run is not an image of the others' size: the "
                         f"GIF starts at the checkpoint (frame {count})")
                return []
            frames.append(image)
        return frames

    def summary(self) -> dict:
        out = {"every": self.every, "saved": self.saved, "resumed_from": self.resumed}
        if self.resumed is not None:   # the stage's time includes theirs (wall_time, wall)
            out["earlier_wall"] = self.earlier
        if self.discarded is not None:
            out["discarded"] = self.discarded
        return out

    @contextlib.contextmanager
    def guard(self) -> Iterator[None]:
        """SIGTERM / SIGINT wait for the end of the current step (main thread only; elsewhere nothing changes)."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        # a signal the process ignores (SIGINT of a background job) stays ignored: no checkpoint, no note
        old = {s: h for s in SIGNALS if (h := signal.getsignal(s)) != signal.SIG_IGN}

        def defer(signum, frame):
            if self._pending is None:
                self._pending = (signum, old[signum])

        for s in old:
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


def _digest(text: str, arrays: dict) -> str:
    """CRC-32 of the meta text and of every array (name, dtype, shape, bytes), in name order."""
    crc = zlib.crc32(text.encode())
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        crc = zlib.crc32(f"{name}:{a.dtype.str}:{a.shape}".encode(), crc)
        crc = zlib.crc32(a.reshape(-1).view(np.uint8) if a.size else b"", crc)
    return f"{crc:08x}"


def array_problem(arrays: dict, name: str, shape: tuple | None = None, dtype=None, required: bool = True) -> str | None:
    """What is wrong with ``arrays[name]`` (None: nothing): absent (when ``required``), not numbers, another shape or
    dtype than expected (None: any), or a non-finite value."""
    if name not in arrays:
        return f"it lacks the array {name}" if required else None
    a = arrays[name]
    if a.dtype.kind not in "biuf":
        return f"the array {name} holds {a.dtype} values, not real numbers"
    if shape is not None and tuple(a.shape) != tuple(shape):
        return f"the array {name} has shape {tuple(a.shape)}, expected {tuple(shape)}"
    if dtype is not None and a.dtype != np.dtype(dtype):
        return f"the array {name} holds {a.dtype}, expected {np.dtype(dtype)}"
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        bad = ~np.isfinite(a)
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        count = int(bad.sum())
        return f"the array {name} holds {count} non-finite value{'s' if count > 1 else ''} (the first at {first}: " \
               f"{a[first]})"
    return None


def meta_problem(value: Any, spec: Any, where: str, scalars: bool = False) -> str | None:
    """What in ``value`` does not fit ``spec`` (None: nothing), named from ``where``. A spec is a mapping of keys (a
    trailing '?': optional) to specs, a type (``float``: a finite number, ``int``: an integer, not a bool; ``bool``,
    ``str``, ``list``, ``dict``; ``object``: anything), None (null), another value it must equal, or a tuple of
    alternatives. ``scalars``: every value of the mapping ``value`` must also be a finite number, a bool, a string or
    None."""
    if isinstance(spec, dict):
        if not isinstance(value, dict):
            return f"{where} is {_show(value)}, expected a mapping"
        for key, sub in spec.items():
            name = key.rstrip("?")
            if name not in value:
                if key.endswith("?"):
                    continue
                return f"{where} lacks {name!r}"
            problem = meta_problem(value[name], sub, f"{where}.{name}")
            if problem is not None:
                return problem
        for key, v in value.items() if scalars else ():
            if not (v is None or isinstance(v, (bool, str)) or _fits(v, float)):
                return f"{where}.{key} is {_show(v)}, expected a finite number, a bool or a string"
        return None
    if any(_fits(value, alt) for alt in (spec if isinstance(spec, tuple) else (spec,))):
        return None
    names = {float: "a finite number", int: "an integer", bool: "true or false", str: "a string", list: "a list",
             dict: "a mapping", None: "null"}
    expected = " or ".join(names.get(alt, repr(alt)) for alt in (spec if isinstance(spec, tuple) else (spec,)))
    return f"{where} is {_show(value)}, expected {expected}"


def _fits(value: Any, spec: Any) -> bool:
    if spec is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if spec is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if isinstance(spec, type):
        return isinstance(value, spec)
    return type(value) is type(spec) and value == spec


def _show(value: Any) -> str:
    text = json.dumps(value) if isinstance(value, (int, float, str, bool, type(None))) else type(value).__name__
    return text if len(text) <= 60 else text[:57] + "..."


def clear_all(folder: Path) -> None:
    """A run that finished keeps no checkpoints (they are not results)."""
    import shutil

    shutil.rmtree(Path(folder) / "checkpoint", ignore_errors=True)
