"""The one benchmark harness: timing, the machine and its load, markdown tables, cases in their own process.

Every ``bench_*.py`` times with :func:`measure` (wall and process CPU time of each call; best and median
reported, the best being the least disturbed on a shared machine), prints :func:`machine_line` next to its
tables, renders them with :func:`markdown_table`, and takes its baseline from :mod:`taichi_sph.reference`
(the independent NumPy/SciPy implementation that is also the test oracle). A size whose peak memory must be
its own runs through :func:`run_case` in a fresh process. Run a benchmark as ``python benchmarks/bench_X.py``.
"""

from __future__ import annotations

import json
import os
import platform
import resource
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

ROOT = Path(__file__).resolve().parents[1]
RESULT = "RESULT "          # the line prefix a case process prints its JSON result after
WRITTEN_BY = "written_by"   # the key naming the benchmark in every results file it writes (output_file)


@dataclass
class Timing:
    """Seconds of repeated calls: wall (perf_counter) and process CPU time (all threads) of each."""

    wall: list[float] = field(default_factory=list)
    cpu: list[float] = field(default_factory=list)

    @property
    def best(self) -> float:
        return min(self.wall)

    @property
    def median(self) -> float:
        return sorted(self.wall)[len(self.wall) // 2]

    @property
    def best_cpu(self) -> float:
        return min(self.cpu)

    def ms(self, digits: int = 1) -> str:
        """'best [median]' in milliseconds."""
        return f"{1e3 * self.best:.{digits}f} [{1e3 * self.median:.{digits}f}]"


def clock() -> tuple[float, float]:
    """(wall, process CPU) now: the start of a phase timed once (see :func:`since`)."""
    return time.perf_counter(), time.process_time()


def since(start: tuple[float, float]) -> tuple[float, float]:
    """(wall, process CPU) seconds since ``start = clock()``."""
    wall, cpu = clock()
    return wall - start[0], cpu - start[1]


def device_sync() -> None:
    """Wait for queued Taichi kernels (a no-op before ti.init or without Taichi loaded)."""
    ti = sys.modules.get("taichi")
    if ti is not None:
        try:
            ti.sync()
        except RuntimeError:   # Taichi not initialised: nothing is queued
            pass


def measure(fn: Callable[[], object], repeat: int, sync: bool = True, timing: Optional[Timing] = None) -> Timing:
    """Call ``fn`` ``repeat`` times; each call's wall and CPU time, the device synchronised around it."""
    timing = timing if timing is not None else Timing()
    for _ in range(repeat):
        if sync:
            device_sync()
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        if sync:
            device_sync()
        timing.wall.append(time.perf_counter() - w0)
        timing.cpu.append(time.process_time() - c0)
    return timing


def peak_rss_mib() -> float:
    """Peak resident set size of this process so far, MiB (Linux reports KiB; Taichi's allocations included)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def machine() -> dict:
    """CPU model, core count and load average now."""
    model = platform.processor() or "unknown"
    try:
        for line in subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout.splitlines():
            if line.lower().startswith("model name"):
                model = line.split(":", 1)[1].strip()
    except (OSError, subprocess.CalledProcessError):
        pass
    return {"cpu": model, "cores": os.cpu_count(), "load": [round(v, 2) for v in os.getloadavg()]}


def versions() -> str:
    import numpy
    import scipy

    ti = sys.modules.get("taichi")
    taichi = f"taichi {'.'.join(map(str, ti.__version__))}, " if ti is not None else ""
    return f"{taichi}numpy {numpy.__version__}, scipy {scipy.__version__}, python {platform.python_version()}"


def machine_line(before: dict, after: Optional[dict] = None) -> str:
    """'machine: <cpu>, <cores> cores; load average [...] before, [...] after; versions'."""
    load = f"load average {before['load']}" + (f" before, {after['load']} after" if after else "")
    return f"machine: {before['cpu']}, {before['cores']} cores; {load}; {versions()}"


def markdown_row(cells: list) -> str:
    """One row of a markdown table."""
    return "| " + " | ".join(str(c) for c in cells) + " |"


def markdown_header(header: list[str], align: Optional[list[str]] = None) -> str:
    """The header and rule of a markdown table (for tables printed a row at a time as results come)."""
    return markdown_row(header) + "\n|" + "|".join(align or ["---"] * len(header)) + "|"


def markdown_table(header: list[str], rows: list[list], align: Optional[list[str]] = None) -> str:
    """A markdown table; ``align`` is one '---' / '---:' per column (default left)."""
    return "\n".join([markdown_header(header, align)] + [markdown_row(r) for r in rows])


def written_by(path: Path) -> str | None:
    """The benchmark that wrote the results file ``path`` (the marker line of a text file, the ``written_by`` key of
    a JSON one: :func:`write_results`), or None for any other file."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError):
        return None
    first, prefix = text.split("\n", 1)[0], f"<!-- {WRITTEN_BY} "
    if first.startswith(prefix) and first.endswith(" -->"):
        return first[len(prefix):-len(" -->")]
    try:
        data = json.loads(text)
    except ValueError:
        return None
    return data.get(WRITTEN_BY) if isinstance(data, dict) else None


def output_file(ap, option: str, path: str | Path | None, benchmark: str) -> Path | None:
    """Check a results-file option before anything runs (docs/benchmarks.md, "Results files"): the path may be
    absent (its folder must exist) or a results file an earlier run of the same benchmark wrote; a directory, a
    symlink or any other file is refused with ``ap.error`` (exit 2), untouched."""
    if path is None:
        return None
    path = Path(path)
    if path.is_symlink():
        ap.error(f"{option}: {path} is a symlink; give the path of a new results file")
    if path.is_dir():
        ap.error(f"{option}: {path} is a directory; give the path of a results file")
    if not path.parent.is_dir():
        ap.error(f"{option}: the folder {path.parent} does not exist")
    if path.exists() and written_by(path) != benchmark:
        ap.error(f"{option}: {path} exists and is not a results file of {benchmark} (it would be overwritten); "
                 "choose another path or remove it")
    return path


def output_folder(ap, option: str, path: str | Path, patterns: tuple[str, ...]) -> Path:
    """Check an output-folder option before anything runs: the folder may be absent, empty, or hold only files
    whose names match ``patterns`` (those the benchmark writes there, which a run replaces); anything else is
    refused with ``ap.error`` (exit 2), untouched."""
    path = Path(path)
    if path.is_symlink() or (path.exists() and not path.is_dir()):
        ap.error(f"{option}: {path} is not a folder")
    if path.is_dir():
        other = sorted(p.name for p in path.iterdir() if not p.is_file() or not any(p.match(pat) for pat in patterns))
        if other:
            ap.error(f"{option}: {path} holds files this benchmark does not write ({', '.join(other[:4])}"
                     f"{', ...' if len(other) > 4 else ''}); give an absent or empty folder")
    return path


def write_results(path: Path, benchmark: str, data: dict | str) -> None:
    """Write a results file checked by :func:`output_file`, atomically and marked as ``benchmark``'s: a dict as
    JSON (with a ``written_by`` key), text as markdown (with a first marker line)."""
    from taichi_sph.files import write_atomic

    if isinstance(data, dict):
        text = json.dumps({WRITTEN_BY: benchmark, **data}, indent=1)
    else:
        text = f"<!-- {WRITTEN_BY} {benchmark} -->\n{data}"
    write_atomic(path, text)


def emit_result(result: dict) -> None:
    """What a case process prints last: its result as one JSON line (read back by :func:`run_case`)."""
    print(RESULT + json.dumps(result), flush=True)


def run_case(script: str | Path, args: list[str], timeout: Optional[float] = None) -> dict:
    """Run ``script args`` in a fresh Python process and return the result it emitted.

    A case that fails, emits nothing or times out gives ``{"failed": <why>, "output": <its output>}``.
    """
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, str(script), *args]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"failed": f"timeout after {timeout:.0f} s", "output": ""}
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith(RESULT)]
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:]
        return {"failed": f"exit {proc.returncode}: {' '.join(tail)}", "output": proc.stdout + proc.stderr}
    return json.loads(lines[-1][len(RESULT):])
