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


def _relax_threshold(s):
    return s.relax.threshold if s.relax is not None else None


# what each study reads and tells runs apart by (its tables, plots and fits hold one run per cell): the stage it
# reads, the keys, and the cell of a resolved run scene
CELLS: dict[str, tuple[str, tuple[str, ...], Callable]] = {
    "diffusion_convergence": ("diffusion", ("diffusion.laplacian", "diffusion.gradient", "relax.threshold", "cloud.n"),
                              lambda s: (s.diffusion.laplacian, s.diffusion.gradient, _relax_threshold(s), s.cloud.n)),
    "gamma_sweep": ("advect", ("advect.gamma", "cloud.n"), lambda s: (s.advect.gamma, s.cloud.n)),
    "relax_methods": ("diffusion", ("relax.method", "relax.start", "diffusion.laplacian", "diffusion.gradient",
                                    "relax.threshold", "cloud.n"),
                      lambda s: (s.relax.method if s.relax is not None else None,
                                 s.relax.start if s.relax is not None else None, s.diffusion.laplacian,
                                 s.diffusion.gradient, _relax_threshold(s), s.cloud.n)),
}


def check_study(name: str, combos=()) -> None:
    """Refuse an unknown study name, or a sweep two of whose runs the study cannot tell apart (they would share a
    cell of its table: one hidden, or both mixed in one fit), with SceneError (exit 2) before any run computes;
    ``combos``: the sweep's (params, resolved scene) pairs (app.scene.expand_sweep)."""
    if name not in STUDIES:
        raise SceneError(f"study: unknown study {name!r}; known: {', '.join(sorted(STUDIES))}")
    if name not in CELLS:   # a study without cells takes any sweep
        return
    need, keys, cell_of = CELLS[name]
    seen: dict = {}
    for index, (params, sub) in enumerate(combos):
        if getattr(sub, need) is None:
            raise SceneError(f"study: {name} reads each run's {need} stage, and the scene has no {need} section")
        cell = cell_of(sub)
        if cell in seen:
            first, before = seen[cell]
            differ = [k for k in params if params[k] != before.get(k)]
            what = ", ".join(f"{k} ({before.get(k)} / {params[k]})" for k in differ)
            raise SceneError(f"study: {name} keeps one run per {', '.join(keys)}; runs {first} and {index} share "
                             f"{', '.join(f'{k} {v}' for k, v in zip(keys, cell))} and differ in {what}, which it "
                             "would mix or hide; give each value its own scene (or zip it with one of those keys)")
        seen[cell] = (index, params)


def run_study(name: str, scene, runs: list[dict], folder: Path) -> dict:
    """Run the named study on a sweep's gathered runs."""
    check_study(name)
    return STUDIES[name](scene, runs, folder)
