"""The stokes stage: |grad*1| per gradient over the moving nodes, and the figure-1 picture."""

from __future__ import annotations

import numpy as np

from ..errors import RunError
from ..operators import stokes_stats
from ..output import save_fields
from ..render import plot_cloud


def run(ctx, cfg) -> dict:
    """Mean/RMS/max Stokes default (DESIGN.md §2) of each requested gradient; images when outputs.image."""
    cloud, ops = ctx.cloud, ctx.ops
    out, fields = {}, {}
    x = cloud.positions() if (ctx.outputs.image or ctx.outputs.fields) else None
    for g in cfg.gradients:
        vec = ops.stokes_default(g)
        if not np.all(np.isfinite(vec)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(vec), axis=1))[0])
            raise RunError(f"stokes: grad*1 ({g}) is not finite at node {bad}")
        out[g] = stokes_stats(vec, cloud.moving)
        norm = np.linalg.norm(vec, axis=1)
        fields[f"stokes_{g}"] = norm
        if ctx.outputs.image:
            s = out[g]
            plot_cloud(x, cloud.arrays.fixed, norm, ctx.folder / f"stokes_{g}.png",
                       title=f"{ctx.scene.name}: |grad*1| ({g}); mean {s['mean']:.3g}, max {s['max']:.3g}",
                       label=f"|grad*1| ({g})")
    if ctx.outputs.fields:
        save_fields(ctx.folder, x=x, fixed=cloud.arrays.fixed, volume=cloud.arrays.volume, **fields)
    return out
