#!/usr/bin/env bash
# Build PySPH (the peer of benchmarks/bench_peer.py) in a venv of its own.
#
# PySPH 1.0b2 needs numpy < 2 while taichi_sph needs numpy >= 2, so the two never share an environment:
# bench_peer.py runs bench_pysph.py with this venv's python and exchanges clouds and results as .npz.
# PySPH builds from source (Cython extensions, several minutes): numpy < 2, Cython >= 3, cyarray and
# compyle go in first, then pysph without build isolation so that it compiles against them.
#
# Usage: benchmarks/build_pysph.sh [VENV]       (default /work/.pysph-venv; keep it outside the repo tree)
#        PYTHON=python3.11 benchmarks/build_pysph.sh
set -euo pipefail

VENV="${1:-/work/.pysph-venv}"
PYTHON="${PYTHON:-python3}"
NICE="nice -n 10"

if [[ -x "$VENV/bin/python" ]] && "$VENV/bin/python" -c "import pysph, pysph.base.nnps" 2>/dev/null; then
    echo "PySPH already built in $VENV:"
    "$VENV/bin/python" -c "import numpy, pysph; print('  pysph', pysph.__version__, '| numpy', numpy.__version__)"
    exit 0
fi

"$PYTHON" -m venv "$VENV"
PIP="$VENV/bin/python -m pip"
$NICE $PIP install --upgrade pip setuptools wheel
$NICE $PIP install "numpy<2" "Cython>=3" mako
$NICE $PIP install --no-build-isolation cyarray compyle
# OpenMP: compyle/pysph compile with -fopenmp when the compiler supports it (USE_OPENMP is on by default).
$NICE $PIP install --no-build-isolation pysph

"$VENV/bin/python" - <<'EOF'
import numpy, pysph
from pysph.base.nnps import LinkedListNNPS  # noqa: F401  (the compiled extension loads)
from compyle.api import get_config
print("pysph", pysph.__version__, "| numpy", numpy.__version__, "| openmp available:", get_config().use_openmp is not None)
EOF
echo "PySPH built in $VENV"
