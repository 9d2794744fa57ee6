"""Rewrite taichi's wheel without its C API (taichi/_lib/c_api, the C headers): 56 MB -> about 36 MB.

    python benchmarks/slim_wheel.py .whl/taichi-1.7.4-cp312-cp312-manylinux_2_27_x86_64.whl

The Python package never loads libtaichi_c_api.so (it is the library of Taichi's C AOT runtime): taichi 1.7.4
initialises and runs kernels without it (checked on CPU). The wheel's RECORD loses the same entries, so pip
installs the slim wheel as it would the full one. Used so that the tree plus the wheels of
benchmarks/gpu_check.sh stay well under the 64 MiB a device call carries (docs/benchmarks.md, GPU check).
"""

from __future__ import annotations

import argparse
import sys
import zipfile
from pathlib import Path

DROP = ("taichi/_lib/c_api/", ".data/data/include/", ".data/data/lib/", ".data/data/c_api/")


def dropped(name: str) -> bool:
    return any(part in name for part in DROP)


def slim(path: Path) -> tuple[int, int]:
    """Rewrite the wheel in place; (bytes before, after)."""
    before = path.stat().st_size
    tmp = path.with_name(path.name + ".tmp")
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            if dropped(info.filename):
                continue
            data = src.read(info)
            if info.filename.endswith(".dist-info/RECORD"):
                lines = data.decode().splitlines()
                data = ("\n".join(line for line in lines if not dropped(line.split(",")[0])) + "\n").encode()
            dst.writestr(info, data, compress_type=zipfile.ZIP_DEFLATED)
    tmp.replace(path)
    return before, path.stat().st_size


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("wheels", nargs="+", help="taichi wheels to rewrite in place")
    for name in p.parse_args(argv).wheels:
        if not Path(name).is_file():
            p.error(f"{name}: no such wheel file")
        before, after = slim(Path(name))
        print(f"{name}: {before / 2**20:.1f} MiB -> {after / 2**20:.1f} MiB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
