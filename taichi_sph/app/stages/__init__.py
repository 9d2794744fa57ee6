"""Scene stages, an explicit registry: each module has ``run(ctx, cfg) -> dict`` (the stage's metrics section)
and may have ``check(ctx, cfg)``, called before any stage computes, raising SceneError subclasses for bad input.

A new stage is a module here, an entry in :data:`STAGES` and its section in taichi_sph.config (its memory
term, if it allocates much, in taichi_sph.app.budget).
"""

from taichi_sph.app.stages import advect, diffusion, relax, stokes
from taichi_sph.config import STAGES as ORDER

STAGES = {"relax": relax, "stokes": stokes, "diffusion": diffusion, "advect": advect}   # name -> module
assert tuple(STAGES) == ORDER, "taichi_sph.config.STAGES and this registry list the same stages in the same order"
