"""Files: the one atomic writer every layer uses (app outputs, images, checkpoints), the one wording of an input
path that is not a file, and the one hash of a file's contents; no Taichi, no NumPy."""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import stat
from pathlib import Path
from typing import Iterator


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """The one atomic writer: yields a temporary name beside ``path`` to write (by hand or by a library:
    savefig, imageio, np.savez, meshio); on success it is renamed into place, on failure removed. It makes the
    file's own folder when missing, not the folders above it: a run whose folder was removed under it must not
    make it, and the user's folders above it, again."""
    path = Path(path)
    path.parent.mkdir(exist_ok=True)
    tmp = path.with_name(f".tmp{os.getpid()}.{path.name}")   # app.ownership skips ".tmp*" names
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as exc:
        if exc.filename is None:   # EFBIG (ulimit -f), ENOSPC of a library's write: say which file
            raise OSError(exc.errno, exc.strerror, str(path)) from exc
        raise
    finally:
        if tmp.exists():
            tmp.unlink()


def write_atomic(path: Path, data: bytes | str) -> Path:
    """Write bytes or text through :func:`atomic_path` (flushed to disk before the rename)."""
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data.encode() if isinstance(data, str) else data)
        fh.flush()
        os.fsync(fh.fileno())
    return Path(path)


def sha256_of(path: str | Path) -> str:
    """The SHA-256 of a file's bytes (hex): what the scene hash, the relax cache key and the mesh cache read, so
    that an edited input is a new one and a renamed one is not."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def not_a_file(path: str | Path) -> str | None:
    """None when ``path`` is a file to read; else what it is instead, for an error message ("no such file 'p'",
    "'p' is a folder, not a file", a device, a pipe, a dangling link, a loop of links, a name too long)."""
    path = Path(path)
    shown = repr(str(path)) if len(str(path)) <= 200 else f"{str(path)[:100]!r}... ({len(str(path))} characters)"
    try:
        mode = os.stat(path).st_mode
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            return f"{shown} is a link in a loop (its links lead back to themselves)"
        if exc.errno == errno.ENAMETOOLONG:
            return f"{shown} is a name too long for the file system (each part at most 255 bytes)"
        if os.path.islink(path):
            return f"{shown} is a link to nothing (no such file {os.readlink(path)!r})"
        if exc.errno in (errno.ENOENT, errno.ENOTDIR):
            return f"no such file {shown}"
        return f"{shown} cannot be read ({exc.strerror})"
    if stat.S_ISREG(mode):
        return None
    if stat.S_ISDIR(mode):
        return f"{shown} is a folder, not a file"
    return f"{shown} is not a regular file (a device, a pipe or a socket)"   # a pipe waits, /dev/zero never ends
