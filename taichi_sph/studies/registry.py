"""The studies a scene can name with ``study: <name>``: post-processings of a sweep's gathered runs.

Each study is a function (scene, runs, folder) -> dict (its metrics, with a ``markdown`` section for
report.md). Adding one: write the function in a module of this package and add it to STUDIES.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from taichi_sph.errors import SceneError
from taichi_sph.studies.advect import gamma_sweep
from taichi_sph.studies import diffusion, relax_methods as methods
from taichi_sph.studies.diffusion import diffusion_convergence
from taichi_sph.studies.relax_methods import relax_methods

STUDIES: dict[str, Callable] = {
    "diffusion_convergence": diffusion_convergence,   # paper figures 7-9
    "gamma_sweep": gamma_sweep,                       # paper figures 18-20
    "relax_methods": relax_methods,                   # figures 7-9 per relax method, each against FIRE
}

# the files a study writes at the top of a sweep folder besides report.md and plots/*.png (app/ownership.py counts
# them as run outputs, so that a folder holding them is replaced or resumed like any run folder)
OUTPUT_FILES = frozenset({diffusion.CSV_NAME, methods.CSV_NAME})


def check_study(name: str) -> None:
    """Refuse an unknown study name (SceneError, exit 2) before any run of the sweep computes."""
    if name not in STUDIES:
        raise SceneError(f"study: unknown study {name!r}; known: {', '.join(sorted(STUDIES))}")


def run_study(name: str, scene, runs: list[dict], folder: Path) -> dict:
    """Run the named study on a sweep's gathered runs."""
    check_study(name)
    return STUDIES[name](scene, runs, folder)
