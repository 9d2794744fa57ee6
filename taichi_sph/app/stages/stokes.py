"""The stokes stage: |grad*1| per gradient over the moving nodes, and the figure-1 picture."""

from __future__ import annotations

import numpy as np

from taichi_sph.errors import RunError
from taichi_sph.operators.gradients import stokes_stats
from taichi_sph.app.output import save_fields


def run(ctx, cfg) -> dict:
    """Mean/RMS/max Stokes default (docs/conventions.md §2) of each requested gradient; images when outputs.image."""
    cloud, ops = ctx.cloud, ctx.ops
    out, fields = {}, {}
    x = cloud.positions()
    for g in cfg.gradients:
        vec = ops.stokes_default(g)
        if not np.all(np.isfinite(vec)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(vec), axis=1))[0])
            raise RunError(f"stokes: grad*1 ({g}) is not finite at node {bad}")
        out[g] = stokes_stats(vec, cloud.moving, x, cloud.arrays.domain)
        norm = np.linalg.norm(vec, axis=1)
        fields[f"stokes_{g}"] = norm
    if ctx.outputs.image:
        panels = [(f"{g}: mean {out[g]['mean']:.3g}, max {out[g]['max']:.3g}", fields[f"stokes_{g}"], "|grad*1|")
                  for g in cfg.gradients]
        from taichi_sph.viz.render import plot_cloud_panels   # matplotlib only when an image is asked for

        plot_cloud_panels(x, cloud.arrays.fixed, panels, ctx.folder / "stokes.png",
                          suptitle=f"{ctx.scene.name}: Stokes default |grad*1| ({cloud.arrays.n_interior} moving nodes, grey x: fixed)")
    if ctx.outputs.fields:
        save_fields(ctx.folder, x=x, fixed=cloud.arrays.fixed, volume=cloud.arrays.volume, **fields)
    ctx.stokes = (cloud.x.to_numpy(), fields)   # cloud.vtu's, unless a later stage moves the nodes
    return out
