"""Which paths a run may replace or remove (docs/conventions.md §5): its own run folders, nothing else.

A run folder carries :data:`MARKER` (written when its staging folder is made, with the scene hash) or,
from before the marker, a metrics.json as this package writes it (:func:`_has_run_metrics`), and it holds only
what a run writes; a folder that holds a run writing now (its lock, :func:`held_lock`) is never replaced. Any
other existing path (a folder with other content, a regular file, a symlink) is refused unless the user
passes --force; a path that contains the current folder, the home folder, the scene file or an input file
of the scene is never removed, --force or not. One run at a time per target: :func:`target_lock`.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import shutil
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from taichi_sph.errors import OutputError, StagingLost
from taichi_sph.studies.registry import OUTPUT_FILES

MARKER = ".taichi_sph-run"
LOCK_HEADER = "taichi_sph lock"
RUN_FILES = {"metrics.json", "report.md", "fields.npz", "cloud.vtu", "cloud_initial.vtu", "relaxed_cloud.npz",
             "advect.gif", MARKER} | OUTPUT_FILES   # what a run (or a sweep's study) writes at the top of its folder (and *.png)
OUTPUT_DIRS = {"plots": ".png", "frames": ".png", "checkpoint": ".npz"}   # folders a run writes: file suffix
SWEEP_DIRS = ("runs", "runs.held")   # a sweep's run folders: by index, and those of values no longer swept


@dataclass(frozen=True)
class OutWords:
    """How a command names its output folder in messages: run's --out (or a scene's name:), diagnose's --out."""

    out: str = "--out (or the folder of name:)"
    other: str = "another --out (or name:)"

    @property
    def force_hint(self) -> str:
        return f"choose {self.other}, move it away yourself, or pass --force to replace it"

    @property
    def never(self) -> str:   # the never-rule's refusals
        return f"taichi_sph never replaces it, --force or not: choose {self.other}"


RUN_WORDS = OutWords()


def absolute(path: str | Path) -> Path:
    """``path`` made absolute as the OS reads it: ``..`` after a symbolic link goes up from where the link points
    (``D/S/..`` with S a link to ``/work/x`` is ``/work``, not D, which os.path.abspath would say); a path without
    ``..`` keeps its links (a link as --out is itself the target)."""
    path = os.path.expanduser(str(path))
    parts = Path(path).parts
    if ".." in parts:
        last = len(parts) - 1 - parts[::-1].index("..")
        head = os.path.realpath(os.path.join(*parts[:last + 1]))   # resolves the links before each ..
        path = os.path.join(head, *parts[last + 1:])
    return Path(os.path.abspath(path))


def _is_tmp(name: str) -> bool:
    # taichi_sph.files.atomic_path's temporary names, and CloudArrays.save's
    return name.startswith(".tmp") or name.endswith(".tmp.npz")


def _contains(outer: Path, inner: Path) -> bool:
    """Whether ``inner`` is ``outer`` or lies under it (lexically and after resolving links)."""
    for a, b in ((outer, inner), (Path(os.path.realpath(outer)), Path(os.path.realpath(inner)))):
        if b == a or a in b.parents:
            return True
    return False


def _is_output(entry: Path, nested: bool) -> bool:
    """Whether one entry of a run folder is something a run writes."""
    if entry.is_symlink():
        return False
    if entry.is_dir():
        if entry.name in OUTPUT_DIRS:
            return all(p.is_file() and not p.is_symlink() and (p.suffix == OUTPUT_DIRS[entry.name] or _is_tmp(p.name))
                       for p in entry.iterdir())
        if entry.name in SWEEP_DIRS and not nested:   # a sweep's runs (an interrupted one may lack its metrics.json)
            return all(p.is_dir() and not p.is_symlink() and _only_outputs(p, True) for p in entry.iterdir())
        return False
    return entry.name in RUN_FILES or entry.suffix == ".png" or _is_tmp(entry.name)


def _only_outputs(path: Path, nested: bool = False) -> bool:
    return all(_is_output(entry, nested) for entry in path.iterdir())


RUN_STATUSES = ("ok", "failed", "running")   # the statuses a run, a sweep or diagnose writes into its metrics.json


def _has_run_metrics(path: Path) -> bool:
    """Whether ``path`` holds a metrics.json as this package writes it (every run's, sweep's, diagnose's and failure
    record's, of every version: a ``name`` and a ``status`` of :data:`RUN_STATUSES`); a user's metrics.json with a
    "status" of its own does not make a folder a run folder."""
    try:
        metrics = json.loads((path / "metrics.json").read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    return (isinstance(metrics, dict) and isinstance(metrics.get("name"), str)
            and metrics.get("status") in RUN_STATUSES)


def is_run_folder(path: str | Path) -> bool:
    """A folder this package wrote: it carries the marker (or, from before the marker, a run's metrics.json)
    and holds only what a run writes, so that a file the user added is never removed with it."""
    path = Path(path)
    if path.is_symlink() or not path.is_dir():
        return False
    return ((path / MARKER).is_file() or _has_run_metrics(path)) and _only_outputs(path)


def describe(path: Path, limit: int = 4) -> str:
    """What a path holds, in a few words: "a regular file (12 bytes)", "a folder holding 2 entries that no run writes (a, b/)"."""
    if path.is_symlink():
        return f"a symbolic link to {os.readlink(path)}"
    if path.is_file():
        return f"a regular file ({path.stat().st_size} bytes)"
    if not path.is_dir():
        return "something that is neither a file nor a folder"
    try:
        entries = sorted(path.iterdir())
    except OSError as exc:
        return f"a folder that cannot be listed ({exc.strerror})"
    foreign = [p.name + ("/" if p.is_dir() else "") for p in entries if not _is_output(p, False)]
    if not foreign:
        which = "with a metrics.json that taichi_sph did not write (no run's name and status)" \
            if (path / "metrics.json").is_file() else "without a run's metrics.json"
        return f"a folder of {len(entries)} images or results {which} or {MARKER}"
    shown = ", ".join(foreign[:limit]) + (", ..." if len(foreign) > limit else "")
    return f"a folder holding {len(foreign)} {'entry' if len(foreign) == 1 else 'entries'} that no run writes " \
           f"({shown})"


def protected_paths(scene=None) -> list[tuple[Path, str]]:
    """What no run ever removes: the current folder, the home folder, /, the scene file and its input files."""
    out = [(absolute(Path.cwd()), "the current folder"), (absolute(Path.home()), "the home folder"),
           (Path(os.path.abspath(os.sep)), "/")]
    if scene is not None:
        if scene.source is not None:
            out.append((absolute(scene.source), "the scene file"))
        out += input_files(scene)
    return out


def input_files(scene) -> list[tuple[Path, str]]:
    """The files every run of the scene reads, each sweep value's included: cloud.path and the files of cloud.domain
    (meshes, polygons' vertices)."""
    from taichi_sph.app.scene import expand_sweep
    from taichi_sph.core.spec_files import domain_files

    subs = [scene] + ([sub for _, sub in expand_sweep(scene)] if scene.sweep else [])
    out: dict[Path, str] = {}
    for sub in subs:
        if sub.cloud.path:
            out.setdefault(absolute(sub.cloud.path), "an input file of the scene (cloud.path)")
        for kind, path in domain_files(sub.cloud.domain):
            what = "a mesh" if kind == "mesh" else "a polygon's vertices file"
            out.setdefault(absolute(path), f"an input file of the scene ({what} of cloud.domain)")
    return list(out.items())


def _never_replaced(path: Path) -> str | None:
    """What ``path`` is if no run may replace it: a device, a pipe or a socket (--out /dev/null --force would delete
    the device) or a mount point (/dev, /proc; a run folder is renamed into place, which a mount point refuses)."""
    mode = os.lstat(path).st_mode
    if not (stat.S_ISREG(mode) or stat.S_ISDIR(mode) or stat.S_ISLNK(mode)):
        return "a device, a pipe or a socket, not a file or folder"
    if stat.S_ISDIR(mode) and os.path.ismount(path):
        return "a mount point"
    return None


def _mount_below(path: Path) -> Path | None:
    """The first mount point inside the folder ``path`` (links not followed), or None."""
    if path.is_symlink() or not path.is_dir():
        return None
    for root, dirs, _files in os.walk(path):
        for d in dirs:
            if os.path.ismount(os.path.join(root, d)):
                return Path(root) / d
    return None


LOCK_NAME = re.compile(r"\.(.+)\.taichi_sph-lock")   # :func:`lock_path`'s names


def held_lock(path: Path) -> str | None:
    """What holds the lock file ``path`` (its text, "taichi_sph lock: pid N") if a live run holds it, else None: the
    flock that :func:`target_lock` takes, probed with a shared lock that is let go at once (a lock left by a killed
    run is free)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError:
        return None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            return None
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return os.pread(fd, 200, 0).decode(errors="replace").strip() or "a taichi_sph run"
        except OSError:
            return None
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def _live_lock_below(path: Path) -> tuple[Path, str] | None:
    """(the lock file, its holder) of the first run that is writing now inside the folder ``path`` (its lock
    ``.NAME.taichi_sph-lock`` lies there, at any depth; links not followed), or None."""
    if path.is_symlink() or not path.is_dir():
        return None
    for root, _dirs, files in os.walk(path):
        for name in files:
            if LOCK_NAME.fullmatch(name):
                holder = held_lock(Path(root) / name)
                if holder is not None:
                    return Path(root) / name, holder
    return None


def check_replaceable(path: str | Path, what: str, protected: list[tuple[Path, str]], force: bool = False,
                      words: OutWords = RUN_WORDS) -> None:
    """Refuse (OutputError) to replace or remove ``path`` unless it is absent, an empty folder or a run folder;
    --force overrides, except for a path that contains a protected one, a device, pipe, socket or mount point, a
    folder at the top of the file system and a folder that holds a mount point."""
    path = absolute(path)
    if not os.path.lexists(path):
        return
    for inner, why in protected:
        if _contains(path, inner):
            holds = "is" if inner == path or os.path.realpath(inner) == os.path.realpath(path) else "contains"
            raise OutputError(f"{what} {path} {holds} {why} ({inner}); {words.never}")
    never = _never_replaced(path)
    if never is not None:
        raise OutputError(f"{what} {path} is {never}; {words.never}")
    live = _live_lock_below(path)
    if live is not None:   # replacing the folder would delete that run's staging folder and lock while it writes
        lock, holder = live
        target = lock.parent / LOCK_NAME.fullmatch(lock.name).group(1)
        raise OutputError(f"{what} {path} holds {target}, which another run is writing now ({holder}; its lock "
                          f"{lock.name}); taichi_sph never replaces it while that run goes on, --force or not: wait "
                          f"for it to finish or choose {words.other}")
    if path.is_symlink() or not path.is_dir() or (any(path.iterdir()) and not is_run_folder(path)):
        if not path.is_symlink() and path.parent == Path(os.path.abspath(os.sep)):   # /etc, /usr, /tmp
            raise OutputError(f"{what} {path} is a folder at the top of the file system that is not a run folder of "
                              f"taichi_sph: it is {describe(path)}; {words.never}")
        if not force:
            raise OutputError(f"{what} {path} is not a run folder of taichi_sph: it is {describe(path)}; {words.force_hint}")
    mounted = _mount_below(path)
    if mounted is not None:   # removing the folder would empty another file system (a network drive, a bind mount)
        raise OutputError(f"{what} {path} holds a mount point ({mounted}); {words.never}")


def remove(path: Path, protected: list[tuple[Path, str]]) -> None:
    """Remove what :func:`check_replaceable` allowed (a link is unlinked, never followed)."""
    check_replaceable(path, "refusing to remove", protected, force=True)   # the never-rule, once more
    if path.is_symlink() or not path.is_dir():
        path.unlink(missing_ok=True)
    else:
        shutil.rmtree(path)


def check_outside_runs(dest: str | Path, force: bool = False) -> None:
    """Refuse (OutputError) an output inside a run folder (or staging folder) of this package: a run into that
    folder replaces it and deletes the output with it, even while the output's run goes on."""
    dest = absolute(dest)
    # a live run's DIR or DIR.staging: it commits over (or writes into) the folder, --force or not
    for p in dest.parents:
        target = p.with_name(p.name.removesuffix(".staging")) if p.name.endswith(".staging") else p
        holder = held_lock(lock_path(target)) if target.name else None
        if holder is not None:
            raise OutputError(f"--out {dest} is inside {p}, which another run is writing now ({holder}): its "
                              f"commit would delete what this run writes there, or this run what it writes; "
                              "taichi_sph never writes there while that run goes on, --force or not: wait for it to "
                              "finish or choose another --out")
    outer = next((p for p in dest.parents if (p / MARKER).is_file()), None)
    if outer is not None and not force:
        raise OutputError(f"--out {dest} is inside the run folder {outer}: a run into {outer.name} replaces that "
                          "folder and deletes everything in it; choose an --out outside it (--force writes there "
                          "anyway)")


NAME_ROOM = len(".") + len(".taichi_sph-old") + 7 + len(".99")   # old_path's additions: a 7-digit pid, a count
MAX_NAME = 255 - NAME_ROOM   # bytes of --out's own name (lock_path adds 17, the staging folder 8)


def staging_path(dest: Path) -> Path:
    """The staging folder DIR.staging of the target DIR (absolute): where a run writes until its commit."""
    dest = absolute(dest)
    return dest.with_name(dest.name + ".staging")


def check_target(dest: str | Path, protected: list[tuple[Path, str]], force: bool = False,
                 words: OutWords = RUN_WORDS) -> None:
    """Refuse (OutputError) a target ``dest`` that a run may not write: inside a run folder, or a DIR or DIR.staging
    it may not replace (before the lock is taken, so that ``/`` is refused by name, and again under it)."""
    dest, what = absolute(dest), words.out
    size = len(os.fsencode(dest.name))
    if size > MAX_NAME:
        raise OutputError(f"{what} {dest}: its name is {size} bytes long, more than {MAX_NAME}: the run's lock, staging "
                          f"and old-folder names add up to {NAME_ROOM} bytes to it, and a file name holds at most 255; "
                          "choose a shorter --out")
    check_outside_runs(dest, force)
    check_replaceable(dest, what, protected, force, words)
    check_replaceable(staging_path(dest), "the staging folder", protected, force, words)
    check_writable(dest, words)


def check_writable(dest: Path, words: OutWords = RUN_WORDS) -> None:
    """Refuse (OutputError) a target whose commit would fail after the whole run: a folder ``dest.parent`` in which
    the staging folder cannot be made and renamed, or a ``DIR`` (or ``DIR.staging``) that cannot be renamed or
    emptied (read-only, or immutable: ``chattr +i``, which even root cannot rename). A folder that does not exist
    yet is made by :func:`target_lock`, which reports its own failure."""
    dest = absolute(dest)
    parent = dest.parent
    if os.path.isdir(parent) and not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{words.out} {dest}: cannot write there (the folder {parent} is read-only or immutable: "
                          f"the run makes {dest.name}.staging in it and renames it to {dest.name}); make it writable "
                          f"or choose {words.other}")
    for p in (dest, staging_path(dest)):
        if not p.is_symlink() and p.is_dir() and not os.access(p, os.W_OK | os.X_OK):
            raise OutputError(f"{words.out} {dest}: cannot write there ({p} is read-only or immutable: the run "
                              "could not rename or empty it when it commits); make it writable or choose "
                              f"{words.other}")


def staging_kind(folder: Path) -> str | None:
    """What an existing staging folder holds: "sweep" (runs/ or runs.held/), "single run" (anything else besides its
    marker), or None (absent, or nothing yet)."""
    if not folder.is_dir() or folder.is_symlink():
        return None
    names = {p.name for p in folder.iterdir()} - {MARKER}
    if names & set(SWEEP_DIRS):
        return "sweep"
    return "single run" if names else None


def remove_temporaries(folder: Path) -> None:
    """Remove the temporary files a killed writer left in ``folder`` (:func:`taichi_sph.files.atomic_path`'s names):
    they are never results, and a resumed run would carry them into the committed folder."""
    for root, _dirs, files in os.walk(folder):
        for name in files:
            if _is_tmp(name):
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(os.path.join(root, name))


OLD = re.compile(r"\.(.+)\.taichi_sph-old(\d+)(\.\d+)?")   # .DIR.taichi_sph-old<pid>[.k] (:func:`old_path`)


def old_path(dest: Path, k: int = 0) -> Path:
    """Where a commit moves the earlier DIR while the staging folder takes its place: a name no user gives a folder
    (as the lock's), so that :func:`recover_commit` never takes a backup such as DIR.old3 for one."""
    return dest.with_name(f".{dest.name}.taichi_sph-old{os.getpid()}" + (f".{k}" if k else ""))


def recover_commit(dest: Path, log=None) -> None:
    """Finish what a commit killed midway left (call under the target's lock): the earlier run folder, moved to
    :func:`old_path` by a process that is gone, is put back if DIR is missing (killed between the two renames), else
    removed (killed while removing it)."""
    dest = absolute(dest)
    if not dest.parent.is_dir():
        return
    olds = sorted(p for p in dest.parent.iterdir() if (m := OLD.fullmatch(p.name)) and m.group(1) == dest.name
                  and not _alive(int(m.group(2))) and is_run_folder(p))
    for old in olds:
        if not os.path.lexists(dest):
            os.replace(old, dest)
            if log is not None:
                log(f"{dest}: put back from {old.name}, where a run killed while it replaced the folder left it")
        else:
            remove(old, protected_paths())   # the never-rules once more (the current folder inside it, a mount)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def marker_hash(folder: Path) -> str | None:
    """The scene hash of the run that made ``folder`` (its :data:`MARKER`), or None (none, unreadable, older)."""
    try:
        h = json.loads((folder / MARKER).read_text()).get("scene_hash")
    except (OSError, ValueError, AttributeError):
        return None
    return h if isinstance(h, str) else None


def write_marker(folder: Path, scene_hash: str | None) -> None:
    """Mark ``folder`` as a run folder of this package (the scene hash says which scene made it)."""
    from taichi_sph import __version__
    from taichi_sph.files import write_atomic

    write_atomic(folder / MARKER, json.dumps({"package": "taichi_sph", "version": __version__,
                                              "scene_hash": scene_hash}) + "\n")


def check_staging(folder: Path, when: str) -> None:
    """StagingLost (exit 1) if the staging folder ``folder`` lost its marker: removed (``rm -rf``, or the current
    folder of a relative --out), perhaps made again by a write; ``when`` says where the run stops."""
    if not (folder / MARKER).is_file():
        raise StagingLost(f"the staging folder {folder} was removed during the run (its marker {MARKER} is gone): "
                          f"the run stops {when}; nothing replaces --out, run again")


def lock_path(dest: Path) -> Path:
    return dest.with_name(f".{dest.name}.taichi_sph-lock")


@contextlib.contextmanager
def target_lock(dest: str | Path, log=None, words: OutWords = RUN_WORDS) -> Iterator[Path]:
    """Hold an exclusive lock for the run into ``dest`` (its staging folder and the rename); a second run into
    the same target refuses at once (OutputError). A commit killed midway is finished first (:func:`recover_commit`).
    The lock file is removed when the run ends."""
    dest = absolute(dest)
    path = lock_path(dest)
    made = []   # the folders above dest this run makes, deepest first: removed again if it leaves no output
    p = dest.parent
    while not os.path.lexists(p) and p != p.parent:
        made.append(p)
        p = p.parent
    for attempt in range(3):   # another refused run may remove a folder it made between our mkdir and open
        try:
            dest.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            break
        except FileNotFoundError:
            if attempt == 2:
                raise OutputError(f"{words.out} {dest}: its folder {dest.parent} was removed "
                                  "while this run made it; run again") from None
        except OSError as exc:
            _remove_made(made, dest)
            raise OutputError(f"{words.out} {dest}: cannot write there ({exc.strerror}: "
                              f"{exc.filename or dest.parent})") from None
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip()
            os.close(fd)
            raise OutputError(f"{dest} is being written by another run ({holder or 'a taichi_sph run'}); wait for "
                              "it to finish or choose another --out") from None
        try:   # the holder before us may have removed the file after we opened it: lock the file that is there
            same = os.path.samestat(os.fstat(fd), os.stat(path))
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    content = os.pread(fd, 200, 0).decode(errors="replace")
    if content and not content.startswith(LOCK_HEADER):
        os.close(fd)
        raise OutputError(f"{path} exists and is not a lock of taichi_sph (it is {describe(path)}); move it away")
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{LOCK_HEADER}: pid {os.getpid()}\n".encode(), 0)   # ENOSPC on a full disk: no lock left
        recover_commit(dest, log)
        yield path
    finally:
        with contextlib.suppress(OSError):
            os.unlink(path)   # while still holding the lock: a waiter re-checks the inode (above)
        os.close(fd)
        _remove_made(made, dest)


def _remove_made(made: list[Path], dest: Path) -> None:
    """Remove the folders :func:`target_lock` made above ``dest`` (deepest first) when the run left nothing in them:
    a refused run leaves no trace; a folder another run writes into is not empty and stays."""
    if os.path.lexists(dest):
        return
    for p in made:
        try:
            os.rmdir(p)
        except OSError:
            return


CACHE_ENTRY = re.compile(r"relax-[0-9a-f]+\.(npz|json)(\.tmp\.npz)?")   # taichi_sph.app.stages.relax.cache_path


def check_cache_dir(path: Path, protected: list[tuple[Path, str]], force: bool = False) -> None:
    """relax.cache_dir must be absent or a folder holding only cached relaxed clouds (unless --force)."""
    path = absolute(path)
    if not os.path.lexists(path) or force:
        return
    if path.is_symlink() or not path.is_dir():
        what = describe(path)
    else:
        foreign = [p.name for p in sorted(path.iterdir())
                   if not (p.is_file() and not p.is_symlink() and (CACHE_ENTRY.fullmatch(p.name) or _is_tmp(p.name)))]
        if not foreign:
            return
        what = f"a folder holding {len(foreign)} {'entry' if len(foreign) == 1 else 'entries'} that are not " \
               f"cached clouds ({', '.join(foreign[:4])}{', ...' if len(foreign) > 4 else ''})"
    raise OutputError(f"relax.cache_dir {path} is not a cache folder of taichi_sph: it is {what}; choose another "
                      "relax.cache_dir or pass --force to write into it")


def check_cache_dirs(scene, protected: list[tuple[Path, str]], force: bool = False) -> None:
    """:func:`check_cache_dir` for the relax.cache_dir of every run of the scene that caches."""
    from taichi_sph.app.scene import expand_sweep

    subs = [sub for _, sub in expand_sweep(scene)] if scene.sweep else [scene]
    for cache_dir in sorted({s.relax.cache_dir for s in subs if s.relax is not None and s.relax.cache}):
        check_cache_dir(Path(cache_dir), protected, force)
