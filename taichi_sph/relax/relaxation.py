"""Compatibility relaxation (paper section 2.6): move the moving nodes until |grad*_i 1| is small.

:func:`relax_cloud` is one loop over a method's ``step`` (:data:`METHODS`: ``descent`` in
:mod:`~taichi_sph.relax.descent`, ``fire`` in :mod:`~taichi_sph.relax.fire`, ``newton`` in
:mod:`~taichi_sph.relax.newton`, ``active`` (FIRE on an active set) in :mod:`~taichi_sph.relax.active`) on a
:class:`~taichi_sph.relax.problem.RelaxProblem`, stopped by a
:class:`~taichi_sph.relax.stopping.StoppingRule`; it records the history and reports progress.
A new method is one module with a class (``min_skin``, ``__init__(problem, config, lam, red)``,
``step(it, stats) -> Step``, ``step_value``, ``start_value``, ``rejected``, and ``state_dict()`` /
``load_state_dict(d)`` with the JSON-able state of its own that a checkpoint keeps) and one entry in
:data:`METHODS` (and in ``RelaxConfig.method``).

``step: auto`` estimates the stiffness lambda of the Jacobian of grad*1 with respect to the
positions, its spectral radius, by 20 power iterations on finite-difference products (their
evaluations are counted); a number is alpha (descent) or dt_max / h (FIRE). Nodes are kept in the
domain by projection: after each step a moving node's coordinates are clamped onto the box [lo, hi];
the fixed nodes are never written.
"""

import math
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Callable, Optional

import numpy as np

from taichi_sph import runtime
from taichi_sph.config import RelaxConfig, choose_method, choose_start, whole_until
from taichi_sph.core.cloud import Cloud
from taichi_sph.core.build import refuse_without_walls
from taichi_sph.core.layouts import check_inside
from taichi_sph.errors import CloudError, RunError
from taichi_sph.operators.gradients import Operators, check_pair, smooth_part
from taichi_sph.relax.active import Active
from taichi_sph.relax.descent import ROUNDOFF, Descent
from taichi_sph.relax.fire import Fire
from taichi_sph.relax.lattice import place, refusal
from taichi_sph.relax.newton import Newton
from taichi_sph.relax.problem import RelaxProblem
from taichi_sph.relax.smooth import MIN_PER_AXIS, MODES, applies, smooth_correction
from taichi_sph.relax.stopping import StoppingRule

METHODS = {"descent": Descent, "fire": Fire, "newton": Newton, "active": Active}
def choose_prelude(config: RelaxConfig) -> Optional[str]:
    """The gradient relaxed first (docs/relax.md, "The class prelude of r1"): ``class`` for r1 with
    ``prelude: class``, None otherwise."""
    return "class" if config.gradient == "r1" and config.prelude == "class" else None


@dataclass
class RelaxResult:
    """Outcome of :func:`relax_cloud` (the keys of docs/conventions.md §7 ``relax``, plus diagnostics)."""

    iterations: int                 # accepted steps
    gradient_evaluations: int       # evaluations of grad*1 (power iterations of step: auto included)
    converged: bool                 # the chosen norm reached the threshold
    message: str
    initial: dict                   # {mean, rms, max} of |grad*_i 1| over moving nodes, before
    final: dict                     # the same, after
    history: list = field(default_factory=list)   # [[iteration, mean, rms, max, V or None, step], ...]
    gradient: str = "class"
    method: str = "descent"
    norm: str = "max"
    threshold: float = 0.0
    step: float = 0.0               # alpha (descent) or dt_max / h (fire) actually used at the start
    stiffness: Optional[float] = None   # lambda_max h^2 estimated for step: auto
    rejected: int = 0               # rejected trial steps (descent) or FIRE restarts
    functional_evaluations: int = 0  # V or V-change evaluations (descent on class/r0, history)
    rebuilds: int = 0               # neighbour-list builds
    wall_time: float = 0.0          # seconds inside relax_cloud
    rebuild_time: float = 0.0       # seconds of it spent building neighbour lists
    equivalent_evaluations: float = 0.0   # the evaluations' work in full evaluations (sum of nodes evaluated / N)
    details: dict = field(default_factory=dict)   # a method's own diagnostics (active: checks, drift, set sizes)
    start: str = "given"            # the start that ran (relax.start, auto resolved): given or lattice

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class RunControl:
    """What the caller asks of every stage beyond its section (:func:`relax_cloud`'s keywords): reports, limits,
    checkpoints, and when the run started."""

    progress: Optional[Callable[[int, dict], None]]
    stiffness_iterations: int
    track_functional: bool
    time_limit: Optional[float]
    checkpoint: Optional[Callable]
    t_start: float


def relax_cloud(cloud: Cloud, ops: Operators, config: RelaxConfig, *,
                progress: Optional[Callable[[int, dict], None]] = None, stiffness_iterations: int = 20,
                track_functional: bool = True, time_limit: Optional[float] = None,
                checkpoint: Optional[Callable] = None, resume: Optional[dict] = None) -> RelaxResult:
    """Move the moving nodes of ``cloud`` until norm(|grad*_i 1|) <= config.threshold (section 2.6).

    Updates ``cloud.x`` in place (fixed nodes untouched) and rebuilds the cloud's neighbour list at the end.
    ``config``: the scene's relax section (gradient, threshold, norm, method, step, max_move, skin, patience, ...).
    ``progress(iteration, stats)``: called every ``history_every`` iterations and at the end with the
    {mean, rms, max} of |grad*1|. ``track_functional``: record V (eq. 19, an extra evaluation per history row)
    for class/r0; False leaves None in the history (benchmarks). ``time_limit``: seconds after which the run
    stops with converged False (checked once per iteration). ``checkpoint(it, it, state, force=False)`` after
    each iteration (and forced at the end), ``state()`` giving everything the loop needs to go on; ``resume``:
    such a state, the loop continues from it exactly (the skin list rebuilt at its saved build positions).

    With a prelude (:func:`choose_prelude`) class is relaxed to the same threshold first, by the same method, then
    r1 from there: the result is r1's, its ``initial`` the r1 statistics before the prelude, its history that row
    and then r1's rows at iterations counted on from the prelude's; ``details["prelude"]`` has the prelude's
    numbers; ``max_iterations`` counts both stages. A checkpoint names its stage, so a resumed run goes on in the
    stage it was in.
    """
    check_pair(cloud, ops)
    if not isinstance(config, RelaxConfig):
        raise TypeError(f"config: expected a RelaxConfig (taichi_sph.config), got {type(config).__name__}")
    if progress is not None and not callable(progress):
        raise TypeError(f"progress: expected a callable progress(iteration, stats) or None, got {progress!r}")
    if isinstance(stiffness_iterations, bool) or not isinstance(stiffness_iterations, (int, np.integer)) \
            or stiffness_iterations < 1:
        raise ValueError(f"stiffness_iterations: expected a whole number >= 1 of power iterations, got "
                         f"{stiffness_iterations!r}")
    if not isinstance(track_functional, bool):
        raise TypeError(f"track_functional: expected True or False, got {track_functional!r}")
    if time_limit is not None and (isinstance(time_limit, bool) or not isinstance(time_limit, (int, float))
                                   or not 0 < time_limit < math.inf):
        raise ValueError(f"time_limit: expected a positive finite number of seconds or None, got {time_limit!r}")
    if config.threshold is None:
        raise ValueError("relax.threshold: expected a finite number >= 0, got None "
                         "(threshold null skips the stage: do not call relax_cloud)")
    check_inside(cloud.to_arrays())   # a clamp would move such a node further than max_move
    refuse_without_walls(cloud.arrays, ["relax"])   # no fixed node: supports cut at the edge, it only stagnates
    t_start = time.perf_counter()
    run = RunControl(progress, stiffness_iterations, track_functional, time_limit, checkpoint, t_start)
    start = choose_start(config, int(cloud.arrays.n_interior), cloud.dim, lambda: refusal(cloud.arrays) is None)
    chosen = choose_method(config, int(cloud.arrays.n_interior), cloud.dim, runtime.current().arch)
    if whole_until(config, start) != config.active_whole_until:   # the run's rule, resolved once (checkpoints too)
        config = config.model_copy(update={"active_whole_until": whole_until(config, start)})
    prelude = choose_prelude(config)
    stage = None if resume is None else resume["meta"].get("stage")
    if start == "lattice":
        return _lattice_start(cloud, ops, config, chosen, run, resume, stage)
    if prelude is None or (resume is not None and stage is None):   # no prelude (or a checkpoint from before them)
        return _relax_stage(cloud, ops, config, chosen, run, resume)
    # r1's statistics before the prelude (and, once it has run, its numbers): from the checkpoint when resumed
    before = {"initial": ops.stokes_stats(config.gradient)} if resume is None else dict(resume["meta"]["prelude"])
    if stage not in ("main", "smooth"):
        def tag_prelude(at, step, state, force=False):
            checkpoint(at, step, lambda: _tagged(state(), "prelude", before), force)

        pre = _relax_stage(cloud, ops, config.model_copy(update={"gradient": prelude}), chosen,
                           replace(run, checkpoint=checkpoint and tag_prelude), resume if stage == "prelude" else None)
        before = dict(before, gradient=prelude, iterations=pre.iterations, converged=pre.converged,
                      message=pre.message, final=pre.final, gradient_evaluations=pre.gradient_evaluations,
                      equivalent_evaluations=pre.equivalent_evaluations, rebuilds=pre.rebuilds,
                      wall_time=pre.wall_time, rejected=pre.rejected)
    offset = int(before["iterations"])
    if stage == "smooth":   # resumed after the correction: the main stage's result from the checkpoint
        result = RelaxResult(**resume["meta"]["main"])
    else:
        result = _next_stage(cloud, ops, config, chosen, run, lambda st: _tagged(st, "main", before),
                             resume if stage == "main" else None, offset)
        _after_earlier(result, before, offset)
        result.message = f"{result.message} ({config.gradient}; after the {prelude} prelude's {offset} iterations)"
        result.details = dict(result.details, prelude={k: v for k, v in before.items() if k != "initial"})
    if result.converged:
        result = _smooth_stage(cloud, ops, config, chosen, result, before, run, resume if stage == "smooth" else None)
    result.wall_time = time.perf_counter() - t_start
    return result


def _lattice_start(cloud: Cloud, ops: Operators, config: RelaxConfig, chosen: str, run: RunControl, resume,
                   stage) -> RelaxResult:
    """``start: lattice``: the moving nodes placed on one lattice (:mod:`~taichi_sph.relax.lattice`) as iteration 1,
    then the relaxation from there; ``initial`` and the history's first row are the given cloud's,
    ``details["start"]`` what the placement did and the statistics it left (the stage's own initial ones)."""
    if stage == "main":   # resumed after the placement: its numbers from the checkpoint
        before = dict(resume["meta"]["prelude"])
    else:
        initial = ops.stokes_stats(config.gradient)
        if initial[config.norm] <= config.threshold or config.max_iterations == 0:
            # a cloud that meets the threshold already (a relaxed file, a lattice) or no iteration allowed: kept (a
            # checkpoint of such a run has no stage, and goes on as the kept run)
            result = _relax_stage(cloud, ops, config, chosen, run, resume)
            result.details = dict(result.details, start={"placed": False, "reason": "the given cloud meets the "
                                                        "threshold" if config.max_iterations else "max_iterations 0"})
            result.start = "lattice"
            return result
        x, info = place(cloud.to_arrays(), config.lattice_band * cloud.radius)
        cloud.set_positions(x)
        before = {"initial": initial, "iterations": 1, "gradient_evaluations": 1, "equivalent_evaluations": 1.0,
                  "rebuilds": 0, "start": info}
    result = _next_stage(cloud, ops, config, chosen, run, lambda st: _tagged(st, "main", before),
                         resume if stage == "main" else None, 1)
    placed = dict(before["start"], placed=result.initial)   # the stage's initial statistics: the placed cloud's
    _after_earlier(result, before, 1)
    result.message = f"{result.message}, after the lattice start (iteration 1 of {result.iterations})"
    result.details = dict(result.details, start=placed)
    result.start = "lattice"
    result.wall_time = time.perf_counter() - run.t_start
    return result


def _next_stage(cloud: Cloud, ops: Operators, config: RelaxConfig, chosen: str, run: RunControl, tag_state, resume,
                offset: int, stiffness: Optional[float] = None) -> RelaxResult:
    """A stage after ``offset`` iterations of earlier ones: its iterations counted on in progress and checkpoints
    (tagged by ``tag_state(state)``), max_iterations and the time limit shared with the earlier stages."""
    def tag(at, step, state, force=False):
        run.checkpoint(offset + at, offset + step, lambda: tag_state(state()), force)

    def shifted(it, stats):
        run.progress(offset + it, stats)

    rest = config.model_copy(update={"max_iterations": max(config.max_iterations - offset, 0)})
    left = None if run.time_limit is None else run.time_limit - (time.perf_counter() - run.t_start)
    stage = replace(run, progress=run.progress and shifted, time_limit=left, checkpoint=run.checkpoint and tag,
                    t_start=time.perf_counter())
    result = _relax_stage(cloud, ops, rest, chosen, stage, resume, stiffness)
    # the cap the caller gave (StoppingRule.final_message names the one this stage had: what the earlier ones left)
    result.message = result.message.replace(f"max_iterations ({rest.max_iterations}) reached",
                                            f"max_iterations ({config.max_iterations}) reached", 1)
    return result


def _after_earlier(result: RelaxResult, before: dict, offset: int) -> None:
    """A stage's ``result`` as the whole run's, after ``offset`` iterations of earlier stages (a prelude, the lattice
    start) whose numbers are ``before``: the history starts with the given cloud's row, the stage's rows counted on,
    ``initial`` is the given cloud's, and the earlier stages' counts are added."""
    first = before["initial"]
    result.history = [[0, first["mean"], first["rms"], first["max"], None,
                       result.history[0][5] if result.history else None]] + \
        [[offset + row[0], *row[1:]] for row in result.history]
    result.initial = first
    _add_counts(result, before)


def _add_counts(result: RelaxResult, other: dict) -> None:
    """Another stage's iterations, evaluations and rebuilds added to ``result``."""
    result.iterations += int(other["iterations"])
    result.gradient_evaluations += int(other["gradient_evaluations"])
    result.equivalent_evaluations += float(other["equivalent_evaluations"])
    result.rebuilds += int(other["rebuilds"])


def _smooth_stage(cloud: Cloud, ops: Operators, config: RelaxConfig, chosen: str, done: RelaxResult, before: dict,
                  run: RunControl, resume) -> RelaxResult:
    """After the prelude and r1: the smooth correction (:mod:`~taichi_sph.relax.smooth`; box domains), then r1 again
    from the corrected cloud, with the stiffness of the main stage, until the threshold holds again."""
    c = cloud
    if c.arrays.region is not None:   # the modes are those of a box (docs/relax.md, "The smooth correction")
        done.details = dict(done.details, smooth={"applied": False, "reason": "not a box domain"})
        return done
    if not applies(int(c.arrays.n_interior), c.dim):
        reason = f"fewer than {MIN_PER_AXIS:.0f}^{c.dim} moving nodes"
        done.details = dict(done.details, smooth={"applied": False, "reason": reason})
        return done
    moving, box = c.moving, c.arrays.domain
    if resume is None:
        x, g = c.positions(), ops.stokes_default(config.gradient)
        info = {"applied": True, "modes": MODES, "smooth_before": smooth_part(g, x, moving, box)}
        delta = smooth_correction(x, g, c.arrays.volume, moving, box)
        biggest = float(np.sqrt((delta * delta).sum(axis=1).max()))
        if biggest > config.max_move * c.dx:   # max_move holds for this move too (its direction kept)
            delta *= config.max_move * c.dx / biggest
        x[moving] = np.clip(x[moving] + delta, box[0], box[1])
        c.set_positions(x)
        info["displacement"] = min(biggest, config.max_move * c.dx) / c.dx
    else:
        info = dict(resume["meta"]["smooth"])
    offset = done.iterations
    kept = done.to_dict()

    def tag(st):
        return _tagged(st, "smooth", before, main=kept, smooth=info)

    lam = None if done.stiffness is None else done.stiffness / c.h ** 2
    touch = _next_stage(cloud, ops, config, chosen, run, tag, resume, offset, stiffness=lam)
    info.update(smooth_after=smooth_part(ops.stokes_default(config.gradient), c.positions(), moving, box),
                corrected=touch.initial, iterations=touch.iterations,
                gradient_evaluations=touch.gradient_evaluations)
    done.history = done.history + [[offset + row[0], *row[1:]] for row in touch.history[1:]]
    _add_counts(done, vars(touch))
    done.converged, done.final = touch.converged, touch.final
    done.message = f"{touch.message} ({config.gradient}; after the class prelude's " \
                   f"{int(before['iterations'])} iterations, r1's {offset - int(before['iterations'])} and the " \
                   f"smooth correction)"
    done.details = dict(done.details, smooth=info)
    return done


def _tagged(state: dict, stage: str, prelude: dict, **more) -> dict:
    """A checkpoint state with its stage and the earlier stages' numbers so far (relax_cloud)."""
    state["meta"].update(stage=stage, prelude=prelude, **more)
    return state


def _relax_stage(cloud: Cloud, ops: Operators, config: RelaxConfig, *args, **kwargs) -> RelaxResult:
    """:func:`_relax_loop`; a divergence under a step the scene gave names relax.step."""
    try:
        return _relax_loop(cloud, ops, config, *args, **kwargs)
    except RunError as exc:
        if config.step == "auto" or "non-finite value" not in str(exc):
            raise
        raise RunError(f"{exc}; relax.step = {config.step:g} was given, and a step beyond the stable one diverges "
                       "(step: auto estimates it from the stiffness)") from None


def _relax_loop(cloud: Cloud, ops: Operators, config: RelaxConfig, chosen: str, run: RunControl, resume,
                stiffness: Optional[float] = None) -> RelaxResult:
    """One gradient's relaxation by the method ``chosen`` (:func:`relax_cloud`'s loop); ``stiffness``: λ of an earlier
    stage on the same cloud, used instead of a new estimate."""
    if chosen != config.method:
        config = config.model_copy(update={"method": chosen})
    method_class = METHODS[chosen]
    skin_dx = config.skin_dx
    problem = RelaxProblem(cloud, config.gradient, max(skin_dx, method_class.min_skin(config)) * cloud.dx)
    red = problem.evaluate()
    problem.check(red, 0)
    stats = initial = problem.stats(red)
    # the power iteration only serves methods whose step length comes from it (Newton steps carry their own); a
    # resumed run takes the estimate of the run it continues (one made at its positions would give other steps)
    lam = None
    if config.step == "auto" and getattr(method_class, "uses_stiffness", True):
        saved = stiffness if resume is None else resume["meta"].get("stiffness")
        lam = float(saved) if saved is not None else problem.step_stiffness(run.stiffness_iterations)
    method = method_class(problem, config, lam, red)
    floor = ROUNDOFF[cloud.real == np.float64] / cloud.h
    rule = StoppingRule(config, initial, run.time_limit, run.t_start, floor=floor)
    history: list = []

    def record(it, stats, step_value, force=False):
        if (force or it % config.history_every == 0) and not (history and history[-1][0] == it):
            fval = problem.functional() if problem.has_functional and run.track_functional else None
            history.append([it, stats["mean"], stats["rms"], stats["max"], fval, step_value])

    def state() -> dict:
        st = problem.state_dict()
        st["meta"].update(it=it, stats=stats, initial=initial, history=history, method=method.state_dict(),
                          best=rule.best, best_at=rule.best_at, finished=finished, reason=reason, stiffness=lam)
        return st

    it, reason, finished = 0, "", False
    if resume is None:
        converged = rule.converged(stats)
        record(0, stats, method.start_value, force=True)
    else:
        m = resume["meta"]
        problem.load_state_dict(resume)
        method.load_state_dict(m["method"])
        rule.best, rule.best_at = dict(m["best"]), int(m["best_at"])
        it, stats, initial = int(m["it"]), dict(m["stats"]), dict(m["initial"])
        history[:] = [list(row) for row in m["history"]]
        converged = rule.converged(stats)
        finished, reason = bool(m["finished"]), str(m["reason"])
    while not finished and not converged and it < config.max_iterations:
        step = method.step(it, stats)
        if step.stalled:
            reason = f"stagnated at iteration {it}: {step.stalled}; {rule.where(stats)}"
            break
        it, stats = it + 1, step.stats
        converged = rule.converged(stats)
        record(it, stats, step.value, force=converged)
        if run.progress is not None and it % config.history_every == 0:
            run.progress(it, stats)
        reason = "" if converged else rule.reason(it, stats)
        if reason:
            break
        if run.checkpoint is not None and not converged and it < config.max_iterations:
            run.checkpoint(it, it, state)
    record(it, stats, history[-1][5], force=True)
    if run.checkpoint is not None and not finished:   # the end state: a resumed run need not relax again
        finished = True
        run.checkpoint(it, it, state, force=True)
    if run.progress is not None:
        run.progress(it, stats)
    try:
        cloud.rebuild()
    except CloudError as exc:   # a relaxed cloud that the later stages cannot use is a failure of the run
        raise RunError(f"relax: after {it} iterations: {exc}") from None
    return RelaxResult(
        iterations=it, gradient_evaluations=problem.evaluations, converged=bool(converged),
        message=rule.final_message(it, stats, converged, reason), initial=initial, final=stats, history=history,
        gradient=config.gradient, method=config.method, norm=config.norm, threshold=float(config.threshold),
        step=method.step_value, stiffness=None if lam is None else lam * cloud.h ** 2, rejected=method.rejected,
        functional_evaluations=problem.functionals, rebuilds=problem.nl.builds, rebuild_time=problem.nl.time,
        equivalent_evaluations=problem.equivalent, details=getattr(method, "details", dict)(),
        wall_time=time.perf_counter() - run.t_start)
