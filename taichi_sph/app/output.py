"""Run folders that never leave a half-written result (docs/conventions.md §5 "Contracts").

A run writes into ``<DIR>.staging`` beside its folder DIR and renames it over DIR only when it
has finished. A failed or interrupted run leaves DIR as it was and the staging folder with a
``metrics.json`` whose status is "failed". Every file is written to a temporary name and then
renamed, so no reader ever sees a truncated file.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import threading
from pathlib import Path
from typing import Any

import numpy as np

from taichi_sph.errors import OutputError, RunError
from taichi_sph.files import atomic_path, write_atomic


def _plain(obj: Any):
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON-serialisable: {type(obj).__name__}")


def find_non_finite(obj: Any, path: str = "") -> str | None:
    """Dotted path of the first NaN/inf in a nested structure, or None."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return path or "."
    if isinstance(obj, dict):
        for k, v in obj.items():
            hit = find_non_finite(v, f"{path}.{k}" if path else str(k))
            if hit:
                return hit
    if isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            hit = find_non_finite(v, f"{path}[{i}]")
            if hit:
                return hit
    return None


def write_json(path: Path, obj: Any) -> Path:
    """Atomic JSON; NaN or inf is refused (never written as a result)."""
    bad = find_non_finite(obj)
    if bad:
        raise ValueError(f"refusing to write a non-finite value at {bad} into {Path(path).name}")
    return write_atomic(path, json.dumps(obj, indent=2, default=_plain, allow_nan=False) + "\n")


def describe_failure(exc: BaseException) -> str:
    """The ``error`` of a failure record: "interrupted (SIGTERM)" or "Type: message"."""
    if isinstance(exc, KeyboardInterrupt):
        return f"interrupted ({exc.args[0] if exc.args else 'Ctrl-C'})"
    return f"{type(exc).__name__}: {exc}"


def write_failure(path: Path, metrics: dict) -> None:
    """Write a failure record even if some result is not serialisable (it is dropped, and said so)."""
    try:
        write_json(path, metrics)
    except (TypeError, ValueError) as exc:
        keep = {k: metrics[k] for k in ("name", "status", "error", "timings") if k in metrics}
        keep["error"] = f"{metrics.get('error')} (partial results dropped: {exc})"
        write_json(path, keep)


class RunFolder:
    """A staging folder ``DIR.staging`` that replaces the destination DIR only on :meth:`commit`.

    Both DIR and an existing DIR.staging must be run folders of this package (taichi_sph.app.ownership),
    unless ``force``; the run holds the target's lock from before the checks to after the rename.
    """

    def __init__(self, dest: str | Path, protected: list, resume: bool = False, force: bool = False,
                 scene_hash: str | None = None, words=None):
        from taichi_sph.app import ownership

        self.words = words if words is not None else ownership.RUN_WORDS   # how the command names --out

        self.dest = ownership.absolute(dest)
        self.staging = ownership.staging_path(self.dest)
        self.protected = protected
        if self.dest.name.endswith(".staging"):   # another target's staging folder: its run holds that lock
            raise OutputError(f"--out {self.dest} is the staging folder of {self.dest.name.removesuffix('.staging')}; "
                              "choose another --out")
        self.force = force
        ownership.check_target(self.dest, protected, force, self.words)
        self.created = not os.path.lexists(self.staging)
        if not self.created and not resume:
            ownership.remove(self.staging, protected)
            self.created = True
        elif not self.created and (self.staging.is_symlink() or not self.staging.is_dir()):
            ownership.remove(self.staging, protected)   # --resume --force over a file: start afresh
            self.created = True
        try:
            self.staging.mkdir(parents=True, exist_ok=True)
            ownership.write_marker(self.staging, scene_hash)
        except OSError as exc:   # read-only, immutable, a full disk: an output path that cannot be written (exit 2)
            if self.created:
                with contextlib.suppress(OSError):
                    self.staging.rmdir()   # the empty folder this run made: a refusal leaves nothing behind
            raise OutputError(f"the staging folder {self.staging}: cannot write there ({exc.strerror}: "
                              f"{exc.filename or self.staging}); make it writable or choose another --out") from None

    @property
    def path(self) -> Path:
        return self.staging

    def discard(self) -> None:
        """Remove a staging folder this run made (a refusal leaves nothing behind)."""
        from taichi_sph.app import ownership

        if self.created and self.staging.is_dir():
            ownership.remove(self.staging, self.protected)

    def commit(self) -> Path:
        """Move the finished staging folder over the destination (the old one is removed only afterwards); SIGTERM
        and Ctrl-C wait until it is done. RunError, the results kept in the staging folder, if the staging folder
        was removed during the run or the destination became a folder that is not a run folder (another run's
        output, a user's files)."""
        from taichi_sph.app import ownership

        ownership.check_staging(self.staging, "before its commit: what the folder holds may be incomplete")
        try:
            ownership.check_replaceable(self.dest, "--out", self.protected, self.force, self.words)
        except OutputError as exc:
            raise RunError(f"{exc} (it changed during the run; the results stay in {self.staging}: move what "
                           "--out holds now away and commit them with --resume)") from None
        ownership.remove_temporaries(self.staging)
        with held_signals():
            return self._replace()

    def _replace(self) -> Path:
        from taichi_sph.app import ownership

        old = None
        if os.path.lexists(self.dest):
            old = ownership.old_path(self.dest)
            k = 0
            while os.path.lexists(old):   # never over something that is already there
                k += 1
                old = ownership.old_path(self.dest, k)
            os.replace(self.dest, old)
        try:
            os.replace(self.staging, self.dest)
        except OSError:
            if old is not None:   # put the earlier output back where it was
                os.replace(old, self.dest)
            raise
        if old is not None:
            ownership.remove(old, self.protected)
        return self.dest


@contextlib.contextmanager
def held_signals():
    """SIGTERM and SIGINT wait until the block is done (main thread only), then are dropped: what the block does
    (a commit's renames) is then whole, and the run has finished."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    for s in old:
        signal.signal(s, signal.SIG_IGN)
    try:
        yield
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)


def save_fields(folder: str | Path, **arrays: np.ndarray) -> Path:
    """Add arrays to ``folder/fields.npz`` (merging with what earlier stages wrote), atomically."""
    path = Path(folder) / "fields.npz"
    merged = dict(np.load(path)) if path.is_file() else {}
    merged.update({k: np.asarray(v) for k, v in arrays.items()})
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **merged)
    return path


def write_vtk(folder: str | Path, x: np.ndarray, fixed: np.ndarray, volume: np.ndarray,
              extra: dict | None = None, start: np.ndarray | None = None) -> Path:
    """``folder/cloud.vtu`` (meshio, vertex cells): the final positions, fixed, volume, fields.npz's per-node arrays
    computed there and those of ``extra`` (the final positions' own: they win). After an advection from ``start``
    the earlier stages' arrays go to ``cloud_initial.vtu`` at ``start`` instead, and cloud.vtu gets the
    ``displacement`` (docs/conventions.md §8)."""
    folder = Path(folder)
    n = len(x)
    base = {"fixed": np.asarray(fixed, np.int8), "volume": np.asarray(volume, np.float64)}
    saved, fields = {}, folder / "fields.npz"
    if fields.is_file():
        with np.load(fields) as npz:
            saved = {k: npz[k] for k in npz.files}
    per_node = {k: (a.astype(np.int8) if a.dtype == bool else a)   # VTK has no boolean arrays
                for k, a in saved.items() if k not in POSITION_KEYS and a.shape[:1] == (n,)}
    if start is not None:
        if set(per_node) - set(base):
            _vtu(folder / "cloud_initial.vtu", start, {**per_node, **base})
        per_node = {"displacement": np.asarray(x, np.float64) - start}
    return _vtu(folder / "cloud.vtu", x, {**per_node, **base, **(extra or {})})


POSITION_KEYS = ("x", "x_initial")   # fields.npz's positions: every other per-node array belongs to one of them


def _vtu(path: Path, x: np.ndarray, data: dict) -> Path:
    import meshio

    n = len(x)
    points = np.zeros((n, 3))
    points[:, : x.shape[1]] = x
    data = {k: (np.pad(a, ((0, 0), (0, 3 - a.shape[1]))) if a.ndim == 2 and a.shape[1] < 3 else a)
            for k, a in data.items()}   # ParaView reads 3-component vectors
    mesh = meshio.Mesh(points, [("vertex", np.arange(n).reshape(-1, 1))], point_data=data)
    with atomic_path(path) as tmp:
        meshio.write(tmp, mesh, file_format="vtu")
    return path
