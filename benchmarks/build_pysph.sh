#!/usr/bin/env bash
# Build PySPH (the peer of benchmarks/bench_peer.py) in a venv of its own.
#
# PySPH 1.0b2 needs numpy < 2 while taichi_sph needs numpy >= 2, so the two never share an environment:
# bench_peer.py runs bench_pysph.py with this venv's python and exchanges clouds and results as .npz.
# PySPH builds from source (Cython extensions, 15-25 minutes on a loaded 2-core machine): numpy < 2,
# Cython >= 3, cyarray and compyle go in first, then pysph without build isolation so that it compiles
# against them. The compiler runs under nice.
#
# Usage: benchmarks/build_pysph.sh [VENV]       (default /work/.pysph-venv; keep it outside the repo tree)
#        PYTHON=python3.11 benchmarks/build_pysph.sh
set -euo pipefail

VENV="${1:-/work/.pysph-venv}"
PYTHON="${PYTHON:-python3}"
NICE="nice -n 10"

check() {   # the compiled extensions load; which numpy, and whether OpenMP was compiled in
    "$VENV/bin/python" - <<'PY'
import numpy, pysph
from pysph.base.nnps import LinkedListNNPS  # noqa: F401
try:
    from pysph.base.omp_threads import get_number_of_threads   # built only when the compiler has OpenMP
    omp = f"OpenMP, {get_number_of_threads()} threads"
except ImportError:
    omp = "no OpenMP (serial)"
print("pysph", pysph.__version__, "| numpy", numpy.__version__, "|", omp)
PY
}

if [[ -x "$VENV/bin/python" ]] && check 2>/dev/null; then
    echo "PySPH already built in $VENV"
    exit 0
fi

"$PYTHON" -m venv "$VENV"
PIP="$VENV/bin/python -m pip"
$NICE $PIP install --upgrade pip setuptools wheel
$NICE $PIP install "numpy<2" "Cython>=3" mako
$NICE $PIP install --no-build-isolation cyarray compyle
# pysph's setup compiles with -fopenmp when the compiler supports it
$NICE $PIP install --no-build-isolation pysph

check
echo "PySPH built in $VENV"
