"""Post-processing of sweeps into study tables and plots (convergence, work-precision, gamma-h fits).

A scene names its study with ``study: <name>``; each study is a function (scene, runs, folder) -> dict
registered in STUDIES.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from taichi_sph.errors import SceneError

STUDIES: dict[str, Callable] = {}


def study(name: str):
    """Register a study function under ``name``."""
    def deco(fn):
        STUDIES[name] = fn
        return fn
    return deco


STUDY_MODULES = ["taichi_sph.studies.advect", "taichi_sph.studies.diffusion"]   # modules that register studies (imported on first use)


def _load_studies() -> None:
    import importlib

    for mod in STUDY_MODULES:
        importlib.import_module(mod)


def run_study(name: str, scene, runs: list[dict], folder: Path) -> dict:
    """Run the named study on a sweep's gathered runs."""
    _load_studies()
    if name not in STUDIES:
        raise SceneError(f"study: unknown study {name!r}; known: {', '.join(sorted(STUDIES)) or 'none'}")
    return STUDIES[name](scene, runs, folder)
