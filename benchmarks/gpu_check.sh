#!/usr/bin/env bash
# GPU check (issue 12): on a machine with CUDA and no network, install taichi_sph's missing dependencies from the
# wheels carried in .whl/ (git-ignored) and run benchmarks/gpu_check.py: Stokes grad*1 (pairs/s, 2D at 10^7),
# relaxation, weak diffusion assembly and advection on one arch, in one table. docs/benchmarks.md says how.
#
#   benchmarks/gpu_check.sh                      # --arch cuda, full sizes (about 2-3 minutes on an H100)
#   benchmarks/gpu_check.sh --arch cpu --scale 0.001 --repeat 2    # a CPU dry run of the same path
#
# Wheels (Python 3.12, manylinux x86-64), fetched once where pip has a network (see docs/benchmarks.md):
#   taichi 1.7.4, pyamg, pydantic, pydantic-core, annotated-types, typing-inspection, dill; then
#   benchmarks/slim_wheel.py drops taichi's C API from its wheel (41 MB of wheels in all instead of 61).
# Everything else taichi_sph imports on this path (numpy, scipy, pyyaml, rich, colorama, matplotlib) the
# device image already has. GPU_CHECK_SITE overrides the install folder (default /tmp/site);
# GPU_CHECK_NO_INSTALL=1 skips the install (the packages are already importable, e.g. the CPU dry run here).
set -euo pipefail
cd "$(dirname "$0")/.."
site="${GPU_CHECK_SITE:-/tmp/site}"
if [ "${GPU_CHECK_NO_INSTALL:-0}" != 1 ]; then
    shopt -s nullglob
    wheels=(.whl/*.whl)
    if [ ${#wheels[@]} -eq 0 ]; then
        echo "gpu_check: no wheels in .whl/ (see docs/benchmarks.md, 'GPU check')" >&2
        exit 2
    fi
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$site" "${wheels[@]}"
    export PYTHONPATH="$site${PYTHONPATH:+:$PYTHONPATH}"
fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"      # the package from the tree itself, not installed
export PYTHONUNBUFFERED=1
python3 -c "import taichi, pyamg, pydantic, taichi_sph; print('gpu_check: taichi', taichi.__version__, 'pyamg', pyamg.__version__, 'pydantic', pydantic.__version__)"
if command -v nvidia-smi >/dev/null; then
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
fi
args=("$@")
case " ${args[*]-} " in *" --arch "*) ;; *) args=(--arch cuda "${args[@]}") ;; esac
exec timeout 290 python3 benchmarks/gpu_check.py "${args[@]}"
