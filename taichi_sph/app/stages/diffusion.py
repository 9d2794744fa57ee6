"""The diffusion stage (paper sections 2.3-2.6, figures 5-6): -Δu = s with a manufactured solution, errors, solver report.

The Laplacian (weak eq. 16, Fatehi-Manzari eq. 17, strong eq. 13) is assembled on the current cloud
(relaxed, if a relax stage ran), the fixed nodes carry g = u*, and the system on the interior unknowns
is solved by ``diffusion.solver``. Metrics: docs/conventions.md §7 ``diffusion`` keys, plus the size of the system,
the solver's note and the Stokes default of the dual gradient that decides the patch test (the weak
Laplacian's own gradient; r0 for Fatehi-Manzari, whose patch-test residual is -V a.grad^R0*1).
"""

from __future__ import annotations

import time

import numpy as np

from taichi_sph.errors import RunError

MID_SLICE = 0.5   # 3D images show the nodes within dx/2 of the mid-plane z = (lo + hi)/2


def _first_bad(values: np.ndarray) -> int:
    return int(np.flatnonzero(~np.isfinite(values))[0])


def run(ctx, cfg) -> dict:
    """Assemble, solve, measure (docs/conventions.md §7 ``diffusion``); solution/error image and fields on request."""
    from taichi_sph.diffusion.laplacians import assemble
    from taichi_sph.diffusion.solutions import errors, solution
    from taichi_sph.diffusion.solvers import solve

    cloud, ops = ctx.cloud, ctx.ops
    arrays = cloud.arrays
    x = cloud.positions()
    fixed = arrays.fixed
    exact = solution(cfg.solution, cloud.dim, arrays.domain)   # in the domain's box coordinates (§3)
    u_exact, source = exact.u(x), exact.source(x)

    t0 = time.perf_counter()
    system = assemble(ops, cfg.laplacian, cfg.gradient, source, u_exact)
    t_assemble = time.perf_counter() - t0
    k = system.matrix
    if not np.all(np.isfinite(k.data)):
        row = int(np.searchsorted(k.indptr, _first_bad(k.data), side="right") - 1)
        raise RunError(f"diffusion: the {cfg.laplacian} Laplacian has a non-finite coefficient in the row of node "
                       f"{int(system.interior[row])}")
    if not np.all(np.isfinite(system.rhs)):
        raise RunError(f"diffusion: non-finite right-hand side at node {int(system.interior[_first_bad(system.rhs)])}")
    ctx.log(f"diffusion: {cfg.laplacian} Laplacian ({cfg.gradient}), {k.shape[0]} unknowns, "
            f"{k.nnz / max(k.shape[0], 1):.1f} nonzeros per row, assembled in {t_assemble:.2f} s")

    u_i, info = solve(k, system.rhs, cfg.solver, tol=cfg.tol, symmetric=system.symmetric, maxiter=cfg.maxiter,
                      preconditioner=cfg.preconditioner, coordinates=(x[system.interior], cloud.dx), dim=cloud.dim)
    if not np.all(np.isfinite(u_i)):
        raise RunError(f"diffusion: the {info['method']} solve gave a non-finite value at node "
                       f"{int(system.interior[_first_bad(u_i)])} ({info.get('note') or 'diverged'})")
    if not np.isfinite(info["residual"]):
        raise RunError(f"diffusion: the {info['method']} solve ended with a non-finite residual")
    if not info["converged"]:
        ctx.log(f"diffusion: WARNING {info.get('note') or 'the solver did not converge'}")
    u = system.expand(u_i, u_exact)
    err = errors(u, u_exact, arrays.volume, ~fixed)
    compat = cfg.stokes_gradient
    stokes = ops.stokes_stats(compat)
    ctx.log(f"diffusion: error L2 {err['l2']:.3e}, max {err['max']:.3e}; {info['method']} "
            f"{info['iterations']} iterations, residual {info['residual']:.2e}, {info['time']:.2f} s")

    if ctx.outputs.image:
        from taichi_sph.viz.render import plot_solution_error

        show = np.ones(len(x), bool)
        if cloud.dim == 3:
            mid = (1 - MID_SLICE) * arrays.domain[0, 2] + MID_SLICE * arrays.domain[1, 2]
            show = np.abs(x[:, 2] - mid) <= 0.5 * cloud.dx
        plot_solution_error(x[show], fixed[show], u[show], (u - u_exact)[show], ctx.folder / "diffusion.png",
                            title=f"{ctx.scene.name}: {cfg.laplacian} Laplacian ({cfg.gradient}), {cfg.solution} "
                                  f"solution, relative L2 error {err['l2']:.3g}"
                                  + (" (slice z = mid)" if cloud.dim == 3 else ""))
    if ctx.outputs.fields:
        from taichi_sph.app.output import save_fields

        save_fields(ctx.folder, x=x, fixed=fixed, volume=arrays.volume, u=u, u_exact=u_exact, error=u - u_exact,
                    source=source)

    return {
        "gradient": cfg.gradient, "laplacian": cfg.laplacian, "solution": cfg.solution,
        "error_l2": err["l2"], "error_max": err["max"], "error_l2_abs": err["l2_abs"], "error_max_abs": err["max_abs"],
        "solver": info["method"], "solver_requested": cfg.solver, "preconditioner": info.get("preconditioner"),
        "converged": bool(info["converged"]), "iterations": int(info["iterations"]),
        "residual": float(info["residual"]), "tol": cfg.tol, "note": info.get("note"),
        "times": {"assemble": t_assemble, "solve": info["time"], "setup": info["setup_time"],
                  "iterate": info["solve_time"], "assemble_parts": system.times},
        "n_unknowns": int(k.shape[0]), "nnz": int(k.nnz), "nnz_per_row": float(k.nnz / max(k.shape[0], 1)),
        "stokes_gradient": compat, "stokes": stokes,
    }
