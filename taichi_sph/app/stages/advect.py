"""The advect stage: Taylor-Green advection with the ALE correction (paper section 3, figures 10-20)."""

from __future__ import annotations

import math
import time

import numpy as np

from taichi_sph.errors import RunError, SceneError


def _advection(ctx, cfg):
    from taichi_sph.advect.advection import Advection

    try:
        return Advection(ctx.cloud, ctx.ops, cfg, seed=ctx.scene.runtime.seed)
    except ValueError as exc:   # unknown velocity field, or one not defined in this dimension
        raise SceneError(str(exc)) from None


def _reference(ctx, cfg):
    """The reference run's Advection, planned (dt auto with a fixed step: a tenth of the planned step)."""
    r = cfg.reference
    ref = _advection(ctx, cfg.model_copy(update={
        "integrator": r.integrator, "tol": r.tol, "dt": r.dt, "stability_check": True, "stokes_gradients": [],
        "stokes_every": cfg.t_end, "frames_every": 0.0}))
    plan = ref.make_plan()
    if r.dt == "auto" and plan.fixed_step:
        ref.make_plan(dt=plan.dt / 10.0)
    return ref


def _checkpoint_problem(adv, cfg, arrays: dict, meta: dict) -> str | None:
    """What is wrong with an advect checkpoint for this run (None: nothing; ``Checkpoints.load``): its arrays' shapes
    and dtypes, and the keys and numbers of its state (those ``Advection._restore`` reads)."""
    from taichi_sph.advect.controller import Controller
    from taichi_sph.app.checkpoint import array_problem, meta_problem

    c = adv.cloud

    def layout(nd) -> tuple:   # the shape of a Taichi ndarray's to_numpy()
        return tuple(nd.shape) + tuple(getattr(nd, "element_shape", ()) or ())

    for name, nd in (("x", c.x), ("x0", adv.state.x0), ("k", adv.state.k), ("spectral_v", adv.spectral.v)):
        problem = array_problem(arrays, name, layout(nd), c.real)
        if problem is not None:
            return problem
    state = meta["state"]
    spec = {"offset?": list, "cursor": {"segment": int, "k": int, "t": float, "dt": float, "started": bool},
            "control": {name: int for name in Controller.COUNTERS}, "f0_valid": bool, "evaluations": int,
            "stepper": dict, "spectral": {"v_ready": bool, "rho": float, "rho_max": float, "evaluations": int},
            "dt_min": float, "dt_max": float, "sample_evaluations": int, "series": dict, "snapshots": list,
            "outputs": {"pending": list, "next_sample": float, "next_frame": float, "s_max": float}}
    problem = meta_problem(state, spec, "state") or meta_problem(meta.get("extra", {}), {"frame_no?": int}, "extra")
    if problem is not None:
        return problem

    def numbers(value, n: int | None, where: str) -> str | None:   # a list of (n) finite numbers
        if not isinstance(value, list) or (n is not None and len(value) != n) or \
                any(meta_problem(v, float, where) for v in value):
            return f"{where} is not a list of {n or 'some'} finite numbers"
        return None

    if "offset" in state and (problem := numbers(state["offset"], c.dim, "state.offset")):
        return problem
    if problem := numbers(state["outputs"]["pending"], None, "state.outputs.pending"):
        return problem
    for g in cfg.sampled_gradients:
        rows = state["series"].get(g)
        if not isinstance(rows, list):
            return f"state.series lacks the gradient {g!r}"
        for i, row in enumerate(rows):
            if problem := numbers(row, 4, f"state.series.{g}[{i}]"):
                return problem
    for i, entry in enumerate(state["snapshots"]):
        problem = numbers(entry, 2, f"state.snapshots[{i}]") or \
            array_problem(arrays, f"snapshot_{i}", (c.n, c.dim), np.float64)
        if problem is not None:
            return problem
    return None


TOL_ROUNDING = 5.0    # rkc's tol must be this many times the positions' rounding (in dx): its estimate is a
#                      difference of positions, round-off below that (f32: the step collapsed at t = 0)


def _check_tol(ctx, key: str, integrator: str, tol: float) -> None:
    """An adaptive rkc whose tol (in dx) its error estimate cannot resolve in this precision is refused."""
    floor = TOL_ROUNDING * ctx.cloud.rounding
    if integrator == "rkc" and tol < floor:
        from taichi_sph import runtime

        raise SceneError(f"{key}: {tol:g} dx is below what rkc's error estimate resolves in "
                         f"{runtime.current().precision}: positions are rounded by up to {ctx.cloud.rounding:.2g} "
                         f"dx, and the estimate (a difference of positions) is round-off there; expected {key} >= "
                         f"{floor:.2g}, integrator dopri5, or runtime.precision f64")


def check(ctx, cfg) -> None:
    """Before any stage computes: the field exists, a fixed dt is within the stability bound (StabilityError),
    dt auto's fixed step reaches t_end within advect.max_steps (BudgetError), and an adaptive rkc's tol is above
    the positions' rounding (SceneError)."""
    from taichi_sph.advect.advection import check_plan_steps

    adv = _advection(ctx, cfg)
    if cfg.dt == "auto":
        _check_tol(ctx, "advect.tol", cfg.integrator, cfg.tol)
    if cfg.reference is not None and cfg.reference.dt == "auto":
        _check_tol(ctx, "advect.reference.tol", cfg.reference.integrator, cfg.reference.tol)
    t0 = time.perf_counter()
    if cfg.dt == "auto":
        check_plan_steps(cfg, "advect.dt", cfg.integrator, adv.make_plan(), ctx.log)
    elif cfg.stability_check:
        adv.make_plan()   # estimates rho on the initial cloud; raises StabilityError naming the bound
    relaxes = ctx.scene.relax is not None and ctx.scene.relax.threshold is not None
    if adv.plan is not None and not relaxes:   # no stage moves the nodes before the run: it takes this plan
        ctx.planned = (ctx.cloud.x.to_numpy(), adv, time.perf_counter() - t0)
    if cfg.reference is not None and cfg.reference.dt == "auto":
        check_plan_steps(cfg, "advect.reference.dt", cfg.reference.integrator, _reference(ctx, cfg).plan, ctx.log)


def time_average(series: list, t_end: float, window=(0.1, 0.9)) -> float:
    """Mean of a sampled curve over t in [a, b] t_end (trapezoids on the actual sample times)."""
    d = np.asarray(series, float)
    a, b = window[0] * t_end, window[1] * t_end
    grid = np.linspace(a, b, 2001)
    return float(np.mean(np.interp(grid, d[:, 0], d[:, 1])))


def _reference_positions(ctx, cfg, x_initial: np.ndarray) -> tuple[np.ndarray, dict]:
    """The reference run's end (advect.reference) from the same initial cloud, and its record; the cloud is left at
    ``x_initial``. Its end is kept as a checkpoint of its own: a resumed run does not compute it again."""
    from taichi_sph.app.checkpoint import Checkpoints, array_problem

    cloud, r = ctx.cloud, cfg.reference
    kept = Checkpoints(ctx.folder, "advect_reference", None, ctx.metrics.get("scene_hash"), ctx.log)
    done = kept.load(check=lambda arrays, meta: array_problem(arrays, "x", x_initial.shape, np.float64))
    if done is not None:
        x_ref, ref_info = done["arrays"]["x"], dict(done["meta"])
    else:
        ref = _reference(ctx, cfg)
        # while it runs, it checkpoints as the main run does (advect.checkpoint_every, and on a signal)
        going = Checkpoints(ctx.folder, "advect_reference_run", cfg.checkpoint_every, ctx.metrics.get("scene_hash"),
                            ctx.log)
        saved = going.load(check=lambda arrays, meta: _checkpoint_problem(ref, ref.config, arrays, meta))

        def start_over_reference() -> None:   # its checkpoint did not restore: from the initial cloud
            nonlocal ref
            cloud.set_positions(x_initial)
            ref = _reference(ctx, cfg)

        ctx.log(f"advect: reference run ({r.integrator}, dt {ref.plan.dt:.3g})")
        with ctx.progress(cfg.t_end, "advect reference") as advance, going.guard():
            rres = going.resume(lambda resume: ref.run(advance=going.watch(advance), checkpoint=going,
                                                       resume=resume), saved, start_over_reference)
        x_ref = cloud.positions()
        ref_info = {"integrator": r.integrator, "dt": ref.plan.dt if ref.plan.fixed_step else None,
                    "tol": r.tol, "steps": rres.steps, "wall": rres.wall}
        kept.save(cfg.t_end, rres.steps, {"arrays": {"x": x_ref}, "meta": ref_info})
        going.clear()
        cloud.set_positions(x_initial)
    return x_ref, ref_info


def _metrics(cfg, res, plan, t_plan: float, earlier: float, cloud) -> dict:
    """metrics.json ``advect`` of a finished advection (docs/conventions.md §7), but for its checkpoints and
    reference: ``earlier``, the time of a resumed run's earlier attempts."""
    series = [row[:3] for row in res.series[cfg.gradient]]   # [t, mean, max] (docs/conventions.md §7)
    window = tuple(cfg.average_window)
    avg = {g: time_average(s, cfg.t_end, window) for g, s in res.series.items()}
    avg_rms = time_average([[row[0], row[3]] for row in res.series[cfg.gradient]], cfg.t_end, window)
    avg_max = {g: float(np.mean([v[2] for v in s if window[0] * cfg.t_end <= v[0] <= window[1] * cfg.t_end]
                                or [s[-1][2]])) for g, s in res.series.items()}
    total_grad = (res.evaluations if cfg.gamma > 0 else 0) + res.spectral_evaluations + res.sample_evaluations
    result = {
        "integrator": cfg.integrator, "gamma": cfg.gamma, "gradient": cfg.gradient,
        "velocity": cfg.velocity.name, "amplitude": cfg.velocity.amplitude, "reverse_at": cfg.velocity.reverse_at,
        # fixed: the step taken, each segment cut evenly (at most the planned dt); adaptive: the mean step
        "dt": res.dt_max if plan.fixed_step else (cfg.t_end / max(res.steps, 1)),
        "dt_fixed": plan.fixed_step, "dt_min": res.dt_min, "dt_max": res.dt_max,
        "dt_cfl": plan.dt_cfl if math.isfinite(plan.dt_cfl) else None,   # None: no bound (a still field)
        "dt_stable": plan.dt_stable if math.isfinite(plan.dt_stable) else None,
        "rho_initial": res.rho_initial, "rho_max": res.rho_max,
        "rho_h2_over_gamma": res.rho_initial * cloud.h**2 / cfg.gamma if cfg.gamma > 0 else None,
        "steps": res.steps, "rejected": res.rejected,
        "rhs_evaluations": res.evaluations, "gradient_evaluations": total_grad,
        "spectral_evaluations": res.spectral_evaluations, "sample_evaluations": res.sample_evaluations,
        "rkc_stages_max": res.stages_max if cfg.integrator == "rkc" else None,
        "rkc_stages_mean": res.stages_total / max(res.steps + res.rejected, 1) if cfg.integrator == "rkc" else None,
        "t_end": res.t_end, "wall": res.wall + earlier, "wall_plan": t_plan,   # a resumed run: its attempts
        "return_error": res.return_error, "return_error_dx": res.return_error / cloud.dx,
        "stokes_time_average": avg[cfg.gradient],
        "stokes_time_average_max": avg_max[cfg.gradient],
        "stokes_time_average_rms": avg_rms,
        "ale_speed_time_average": cfg.gamma * avg[cfg.gradient],
        "average_window": [window[0] * cfg.t_end, window[1] * cfg.t_end],
        "stokes_series": series,
    }
    if len(res.series) > 1:
        result["stokes_time_average_by_gradient"] = avg
        result["stokes_series_by_gradient"] = {g: [row[:3] for row in s] for g, s in res.series.items()
                                               if g != cfg.gradient}
    return result


def _write_outputs(ctx, cfg, res, frames: list, x_initial: np.ndarray, x_final: np.ndarray, colour: np.ndarray,
                   limits: list) -> None:
    """advect.gif, plots/stokes_vs_time.png, advect.png and fields.npz, as the outputs section asks."""
    from taichi_sph.viz.render import advect_strip, plot_stokes_series, write_gif

    cloud, out, fixed = ctx.cloud, ctx.outputs, ctx.cloud.arrays.fixed
    if out.gif and frames:
        write_gif(frames, ctx.folder / "advect.gif", fps=cfg.gif_fps)
    if out.plots:
        title = (f"{ctx.scene.name}: Stokes default ({cfg.gradient}), gamma = {cfg.gamma:g}, "
                 f"{cloud.arrays.n_interior} nodes")
        plot_stokes_series(res.series, ctx.folder / "plots" / "stokes_vs_time.png", title,
                           reverse_at=cfg.velocity.reverse_at)
    if out.image:
        panels = [("t = 0", x_initial)]
        if res.snapshots:
            t_mid, x_mid = next(iter(res.snapshots.values()))
            panels.append((f"t = {t_mid:.3g}", x_mid))
        moved = "return error" if cfg.velocity.reverse_at is not None else "displacement"   # none without a return
        panels.append((f"t = {res.t_end:.3g} ({moved} {res.return_error / cloud.dx:.2g} dx)", x_final))
        advect_strip(panels, fixed, colour, ctx.folder / "advect.png", limits,
                     f"{ctx.scene.name}: coloured by initial y, gamma = {cfg.gamma:g}")
    if out.fields:
        from taichi_sph.app.output import save_fields

        save_fields(ctx.folder, x=x_final, x_initial=x_initial, fixed=fixed, volume=cloud.arrays.volume)


def planned_advection(ctx, cfg) -> tuple:
    """(Advection, its plan, seconds the plan took): the check's when the nodes are where it planned them (its
    estimate of rho, the stage's largest cost before the first step, is then not made twice), else a new one."""
    planned, ctx.planned = ctx.planned, None
    if planned is not None and np.array_equal(planned[0], ctx.cloud.x.to_numpy()):
        return planned[1], planned[1].plan, planned[2]
    adv = _advection(ctx, cfg)
    t0 = time.perf_counter()
    plan = adv.make_plan()
    return adv, plan, time.perf_counter() - t0


def run(ctx, cfg) -> dict:
    """Advect the cloud; metrics as docs/conventions.md §7 ``advect``, frames/GIF/plots as the outputs ask."""
    from taichi_sph.viz.render import advect_frame

    cloud, out = ctx.cloud, ctx.outputs
    x_initial = cloud.positions()
    ctx.start = x_initial
    fixed = cloud.arrays.fixed
    colour = x_initial[:, 1].copy()
    dom = cloud.arrays.domain
    lo, hi = x_initial.min(axis=0), x_initial.max(axis=0)
    pad = 0.5 * cloud.dx
    limits = [(lo - pad)[:2], (hi + pad)[:2]]
    colour = (colour - dom[0][1]) / (dom[1][1] - dom[0][1])

    x_ref, ref_info = None, None
    if cfg.reference is not None:   # first; the main run then leaves the cloud as its result
        x_ref, ref_info = _reference_positions(ctx, cfg, x_initial)

    adv, plan, t_plan = planned_advection(ctx, cfg)
    step = "fixed, each segment cut evenly to land on its end" if plan.fixed_step else "first step"
    ctx.log(f"advect: {cfg.integrator}, gamma {cfg.gamma:g}, rho {plan.rho:.4g}, dt {plan.dt:.4g} ({step}; CFL "
            f"{plan.dt_cfl:.3g}, bound {plan.dt_stable:.3g})")

    from taichi_sph.app.checkpoint import Checkpoints

    ck = Checkpoints(ctx.folder, "advect", cfg.checkpoint_every, ctx.metrics.get("scene_hash"), ctx.log)
    x_device = cloud.x.to_numpy()   # where the stage begins, should a checkpoint fail to restore
    saved = ck.load(check=lambda arrays, meta: _checkpoint_problem(adv, cfg, arrays, meta))
    want_frames = cfg.frames_every > 0 and (out.frames or out.gif)
    frame_no = [int(ck.extra.get("frame_no", 0))]
    gif_frames: list = ck.kept_frames(frame_no[0]) if out.gif else []   # a resumed run's, to the checkpoint

    def on_frame(t, x):
        title = f"t = {t:.4g}  gamma = {cfg.gamma:g}  ({cloud.arrays.n_interior} nodes, black: fixed)"
        if out.frames:
            advect_frame(x, fixed, colour, ctx.folder / "frames" / f"frame_{frame_no[0]:04d}.png", title, limits)
        if out.gif:
            gif_frames.append(advect_frame(x, fixed, colour, None, title, limits, px=360))
            ck.keep_frame(frame_no[0], gif_frames[-1])
        frame_no[0] += 1
        ck.extra["frame_no"] = frame_no[0]

    ra = cfg.velocity.reverse_at
    mid = ra if ra is not None and 0 < ra < cfg.t_end else 0.5 * cfg.t_end   # the middle panel of advect.png
    if ra is not None and ra >= cfg.t_end and "reverse_at" in cfg.velocity.model_fields_set:   # set, and never met
        ctx.log(f"warning: advect.velocity.reverse_at {ra:g} is at or after t_end {cfg.t_end:g}: the field is never "
                "reversed, so return_error measures the displacement, not a return")
    if (out.gif or out.frames) and not cfg.frames_every > 0:
        asked = " and ".join(k for k, on in (("outputs.frames", out.frames), ("outputs.gif", out.gif)) if on)
        written = " and ".join(k for k, on in (("frames/", out.frames), ("advect.gif", out.gif)) if on)
        ctx.log(f"warning: {asked} {'are' if ' and ' in asked else 'is'} on but advect.frames_every is 0 (no "
                f"frames): no {written} is written")

    def start_over() -> None:   # a checkpoint that did not restore: the stage from its start, as if none was found
        nonlocal adv, plan
        cloud.x.from_numpy(x_device)
        cloud.rebuild()
        adv = _advection(ctx, cfg)
        plan = adv.make_plan()
        frame_no[0] = 0
        gif_frames.clear()

    with ctx.progress(cfg.t_end, "advect") as advance, ck.guard():
        res = ck.resume(lambda resume: adv.run(on_frame=on_frame if want_frames else None, advance=ck.watch(advance),
                                               snapshots=(mid,) if out.image else (), checkpoint=ck, resume=resume),
                        saved, start_over)
    # the checkpoint stays until the run has finished (runner.clear_all): a signal while the outputs are written
    # must not cost the integration
    x_final = cloud.positions()

    result = _metrics(cfg, res, plan, t_plan, ck.earlier, cloud)
    if cfg.checkpoint_every is not None or ck.resumed is not None or ck.discarded is not None:
        result["checkpoints"] = ck.summary()
    if x_ref is not None:
        d = np.linalg.norm(x_final - x_ref, axis=1)[cloud.moving]
        result["position_error"] = float(d.max())
        result["position_error_rms"] = float(np.sqrt(np.mean(d * d)))
        result["position_error_dx"] = float(d.max() / cloud.dx)
        result["reference"] = ref_info
    bad = [k for k, v in result.items() if isinstance(v, float) and not math.isfinite(v)]
    if bad:
        raise RunError(f"advect: non-finite results {bad}")

    _write_outputs(ctx, cfg, res, gif_frames, x_initial, x_final, colour, limits)
    return result
