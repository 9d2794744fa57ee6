"""Scene files: typed defaults, validation with messages naming the key, sweeps (DESIGN.md §5).

No Taichi here: ``taichi-sph validate`` runs these checks without starting it. Every model
refuses unknown keys; :func:`load_scene` turns pydantic's errors into one message per key,
"cloud.nn: unknown key; did you mean cloud.n?".
"""

from __future__ import annotations

import copy
import difflib
import itertools
import re
from pathlib import Path
from typing import Any, Literal, Optional, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .errors import SceneError

Gradient = Literal["class", "r0", "r1"]
STAGES = ("relax", "stokes", "diffusion", "advect")   # the order in which present stages run


class Section(BaseModel):
    # allow_inf_nan=False: inf/nan are refused for every float key (a NaN must never enter a run)
    model_config = ConfigDict(extra="forbid", validate_default=True, allow_inf_nan=False)


class RuntimeConfig(Section):
    arch: Literal["auto", "cpu", "cuda", "vulkan"] = "auto"   # auto: a GPU if there is one, else the CPU
    precision: Literal["f32", "f64"] = "f64"                  # real type of every Taichi array
    seed: int = 0                                             # seeds cloud generation and Taichi's RNG


class CloudConfig(Section):
    layout: Literal["cartesian", "halton", "jittered", "random", "file"] = "halton"
    n: Optional[int] = Field(None, ge=1)            # interior nodes (cartesian: nearest full lattice); default 2500
    boundary_layers: Union[Literal["auto"], int] = 2   # fixed lattice layers around the domain, or auto
    domain: Optional[list[list[float]]] = None      # [[lo...], [hi...]]; default the unit box
    path: Optional[str] = None                      # layout: file -> .npz with x, volume, fixed (domain optional)
    scramble: bool = True                           # halton: scrambled (seeded) or the plain sequence
    jitter: float = Field(0.5, ge=0.0, le=1.0)      # jittered: displacement amplitude, in lattice spacings

    @field_validator("boundary_layers")
    @classmethod
    def _layers(cls, v):
        if isinstance(v, int) and not isinstance(v, bool) and v < 0:
            raise ValueError("expected a non-negative number of layers or 'auto'")
        return v

    @model_validator(mode="after")
    def _file(self):
        if self.layout == "file":
            if not self.path:
                raise ValueError("cloud.path: required for layout: file (an .npz with x, volume, fixed); got none")
            for key in ("n", "boundary_layers"):
                if key in self.model_fields_set:
                    raise ValueError(f"cloud.{key}: set by the file for layout: file (got {getattr(self, key)!r}); "
                                     "remove it")
        elif self.path is not None:
            raise ValueError(f"cloud.path: only used with layout: file (got {self.path!r} with layout: {self.layout})")
        return self


class KernelConfig(Section):
    name: Literal["wendland_c2", "cubic_spline", "quintic_spline"] = "wendland_c2"
    h_factor: float = Field(1.2, gt=0.0)            # h = h_factor * dx, dx = (|domain| / n_interior)^(1/d)
    h: Optional[float] = Field(None, gt=0.0)        # an absolute smoothing length (overrides h_factor)


class RelaxConfig(Section):
    gradient: Gradient = "class"                    # whose dual grad*1 is driven down
    threshold: Optional[float] = Field(1.0, ge=0.0)   # stop when norm(|grad*1|) <= threshold; null skips the stage
    norm: Literal["mean", "rms", "max"] = "max"     # which norm of the Stokes default the threshold refers to
    max_iterations: int = Field(20000, ge=0)
    method: Literal["descent", "fire"] = "descent"  # the paper's gradient descent, or an accelerated method
    step: Union[Literal["auto"], float] = "auto"    # descent: alpha of x -= alpha h^2 grad*1; fire: dt_max/h; or auto
    history_every: int = Field(1, ge=1)             # record the history every this many iterations (and the last)
    max_move: float = Field(0.1, gt=0.0, le=0.5)    # largest move of a node in one step, in units of dx
    skin: Optional[float] = Field(None, ge=0.0)     # neighbour-list skin in dx (null: max(0.3, 2 max_move); 0: none)
    patience: int = Field(2000, ge=1)               # stop after max(patience, iterations/4) iterations, no 1% gain
    cache: bool = False                             # reuse a relaxed cloud of the same cloud + relax settings (sweeps)
    cache_dir: str = "outputs/.cache"               # where cached relaxed clouds live (relative to the cwd)

    @field_validator("step")
    @classmethod
    def _step(cls, v):
        if not isinstance(v, str) and not v > 0:
            raise ValueError("expected 'auto' or a positive number")
        return v


class StokesConfig(Section):
    gradients: list[Gradient] = Field(default_factory=lambda: ["class", "r0", "r1"], min_length=1)


class DiffusionConfig(Section):
    gradient: Gradient = "r1"                       # the gradient of the weak (eq. 16) or strong (eq. 13) Laplacian
    laplacian: Literal["weak", "fatehi_manzari", "strong"] = "weak"   # fatehi_manzari (eq. 17) uses no gradient
    solution: Literal["linear", "quadratic", "trig"] = "trig"         # manufactured u* (taichi_sph.solutions)
    solver: Literal["auto", "direct", "cg", "gmres", "bicgstab"] = "auto"   # auto: direct up to 25000 unknowns
    #                                                 (strong: 1e5), else AMG-preconditioned CG (or GMRES: strong)
    tol: float = Field(1e-10, gt=0.0, lt=1.0)       # relative residual of the iterative solvers
    maxiter: int = Field(2000, ge=1)                # iteration cap of the iterative solvers (not converged: reported)
    preconditioner: Literal["amg", "amg64", "none"] = "amg"   # one V-cycle of smoothed-aggregation AMG (pyamg) per
    #                                                 iteration, hierarchy in float32 (amg64: float64)

    @model_validator(mode="after")
    def _solver(self):
        if self.laplacian == "strong" and self.solver == "cg":
            raise ValueError("diffusion.solver: cg needs a symmetric matrix and the strong Laplacian is not; "
                             "use gmres, bicgstab, direct or auto")
        return self


class VelocityConfig(Section):
    name: str = "taylor_green"                      # a field of taichi_sph.velocity.FIELDS (checked at run start)
    amplitude: float = 1.0                          # U
    reverse_at: Optional[float] = Field(50.0, gt=0.0)   # the velocity changes sign after this time; null: never


class ReferenceRunConfig(Section):
    integrator: Literal["rk4", "dopri5", "rkc"] = "rk4"   # the reference run's integrator (same cloud, same t_end)
    dt: Union[Literal["auto"], float] = "auto"      # its step (rk4/rkc fixed; dopri5 first step); auto: dt auto / 10
    tol: float = Field(1e-9, gt=0.0)                # its tolerance (adaptive), in units of dx

    @field_validator("dt")
    @classmethod
    def _dt(cls, v):
        if not isinstance(v, str) and not v > 0:
            raise ValueError("expected 'auto' or a positive number")
        return v


class AdvectConfig(Section):
    velocity: VelocityConfig = Field(default_factory=VelocityConfig)
    t_end: float = Field(100.0, gt=0.0)
    gamma: float = Field(0.0, ge=0.0)               # ALE coefficient of eq. 24
    gradient: Gradient = "class"                    # the dual gradient in c = gamma grad*1
    integrator: Literal["rk4", "dopri5", "rkc"] = "rk4"   # rk4 fixed step; dopri5 adaptive 5(4); rkc stabilised (stiff)
    dt: Union[Literal["auto"], float] = "auto"      # auto: from the CFL and ALE stability bounds; rk4/rkc: fixed step
    cfl: float = Field(0.25, gt=0.0)                # dt auto: dt <= cfl h / max|v|
    safety: float = Field(0.9, gt=0.0, le=1.0)      # dt auto: this fraction of the integrator's stability bound
    tol: float = Field(1e-6, gt=0.0)                # dopri5/rkc with dt auto: max local position error per step, in dx
    stability_check: bool = True                    # refuse a fixed dt beyond the bound (false: run and detect blow-up)
    stokes_gradients: list[Gradient] = Field(default_factory=list)   # also sample these (figure 19: [r1])
    frames_every: float = Field(0.5, ge=0.0)        # time between frames (outputs.frames / gif); 0 = none
    stokes_every: float = Field(0.5, gt=0.0)        # time between samples of the Stokes default
    average_window: list[float] = Field(default_factory=lambda: [0.1, 0.9], min_length=2, max_length=2)
    #                                                 stokes_time_average over t in [a, b] * t_end
    gif_fps: float = Field(12.0, gt=0.0)            # frames per second of the GIF
    reference: Optional[ReferenceRunConfig] = None  # a small-step run of the same cloud: position_error at t_end

    @field_validator("dt")
    @classmethod
    def _dt(cls, v):
        if not isinstance(v, str) and not v > 0:
            raise ValueError("expected 'auto' or a positive number")
        return v

    @field_validator("average_window")
    @classmethod
    def _window(cls, v):
        if not 0.0 <= v[0] < v[1] <= 1.0:
            raise ValueError("expected [a, b] with 0 <= a < b <= 1 (fractions of t_end)")
        return v


class OutputsConfig(Section):
    image: bool = True     # PNG of the cloud coloured by the Stokes default (and each stage's images)
    plots: bool = True     # plots/*.png (histories, series, studies)
    frames: bool = False   # frames/*.png of an advection
    gif: bool = False      # an animated GIF of the frames
    fields: bool = False   # fields.npz: positions and per-node results
    vtk: bool = False      # cloud.vtu (meshio): final positions, fixed flags, volumes and the saved per-node fields


class FitConfig(Section):
    name: str                                       # what is fitted, e.g. "order"
    y: str                                          # dotted path in each run's metrics, e.g. diffusion.error_l2
    x: Union[str, list[str]]                        # one or several dotted paths (log y = sum_k a_k log x_k + c)
    by: list[str] = Field(default_factory=list)     # sweep keys that split the runs into groups


class Scene(Section):
    name: Optional[str] = None                      # output folder name (default: the file's stem)
    dim: Literal[2, 3] = 2
    runtime: RuntimeConfig = Field(default_factory=RuntimeConfig)
    cloud: CloudConfig = Field(default_factory=CloudConfig)
    kernel: KernelConfig = Field(default_factory=KernelConfig)
    relax: Optional[RelaxConfig] = None
    stokes: Optional[StokesConfig] = None
    diffusion: Optional[DiffusionConfig] = None
    advect: Optional[AdvectConfig] = None
    sweep: Optional[dict[str, list[Any]]] = None    # dotted key (or comma-joined zipped keys) -> values
    fits: list[FitConfig] = Field(default_factory=list)
    study: Optional[str] = None                     # a post-processing of the sweep (taichi_sph.studies)
    outputs: OutputsConfig = Field(default_factory=OutputsConfig)

    @model_validator(mode="after")
    def _cross(self):
        if self.cloud.domain is not None:
            dom = self.cloud.domain
            if len(dom) != 2 or any(len(r) != self.dim for r in dom):
                raise ValueError(f"cloud.domain: expected [[lo x {self.dim}], [hi x {self.dim}]], got {dom}")
            if any(hi <= lo for lo, hi in zip(*dom)):
                raise ValueError(f"cloud.domain: every upper bound must exceed its lower bound, got {dom}")
        if self.advect is not None and self.dim != 2 and self.advect.velocity.name == "taylor_green":
            raise ValueError(f"advect.velocity.name: taylor_green is a 2D field (got dim: {self.dim}); "
                             "use a 3D field for dim: 3")
        if not self.sweep and self.fits:
            raise ValueError(f"fits: need a sweep (got {len(self.fits)} fits and no sweep)")
        return self

    def stages(self) -> list[str]:
        """The stages this scene runs, in order (relax with threshold null is skipped)."""
        out = []
        for s in STAGES:
            cfg = getattr(self, s)
            if cfg is not None and not (s == "relax" and cfg.threshold is None):
                out.append(s)
        return out

    def gradients_used(self) -> list[str]:
        """Every gradient some stage of this scene uses (decides auto layers and whether R1 matrices are needed)."""
        used = []
        if "relax" in self.stages():
            used.append(self.relax.gradient)
        if self.stokes is not None:
            used += self.stokes.gradients
        if self.diffusion is not None:
            used.append(self.diffusion.gradient)
        if self.advect is not None and self.advect.gamma > 0:
            used.append(self.advect.gradient)
        if self.advect is not None:
            used += self.advect.stokes_gradients
        return sorted(set(used))


# ---------------------------------------------------------------------------------------------
# Loading and error messages


def _known_keys(model: type[BaseModel], loc: tuple) -> list[str]:
    """Field names of the model reached by following loc (all but its last element)."""
    for part in loc[:-1]:
        if isinstance(part, int) or model is None:
            continue
        field = model.model_fields.get(part)
        if field is None:
            return []
        ann = field.annotation
        model = next((a for a in getattr(ann, "__args__", (ann,)) if isinstance(a, type) and issubclass(a, BaseModel)),
                     ann if isinstance(ann, type) and issubclass(ann, BaseModel) else None)
        if model is None:
            return []
    return list(model.model_fields) if model is not None else []


_TAG = re.compile(r"(literal|list|dict|tuple|set|union|nullable|function-\w+)\[.*\]|int|float|str|bool|none")
_KEYED = re.compile(r"^[A-Za-z_][\w.\[\]]*: ")   # a message that starts with its own key path
MAX_SWEEP_RUNS = 10000   # a sweep with more combinations is refused (a typo would otherwise hang validate)


def _short(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _dotted(loc: tuple) -> str:
    out = ""
    for p in loc:
        out += f"[{p}]" if isinstance(p, int) and out else (f".{p}" if out else str(p))
    return out


def format_errors(exc: ValidationError, prefix: str = "") -> str:
    """One line per problem: the dotted key, what was given, what was expected."""
    grouped: dict[str, list[dict]] = {}
    lines: list[str] = []
    for err in exc.errors():
        raw_loc = tuple(err["loc"])
        extra = err["type"] == "extra_forbidden"
        # drop pydantic's union-branch tags, but never the unknown key itself (a user may call a key "none")
        loc = tuple(p for p in (raw_loc[:-1] if extra else raw_loc)
                    if not (isinstance(p, str) and _TAG.fullmatch(p))) + (raw_loc[-1:] if extra else ())
        key = prefix + _dotted(loc)
        if extra:
            known = _known_keys(Scene, loc)
            near = difflib.get_close_matches(str(loc[-1]), known, n=1, cutoff=0.5)
            parent = _dotted(loc[:-1])
            hint = f"; did you mean {prefix}{parent + '.' if parent else ''}{near[0]}?" if near else \
                (f"; known keys: {', '.join(known)}" if known else "")
            lines.append(f"{key}: unknown key{hint}")
            continue
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "value_error" and _KEYED.match(msg):   # a cross-key rule names its own key
            lines.append(prefix + msg)
            continue
        grouped.setdefault(key, []).append(dict(err, msg=msg))
    for key, errs in grouped.items():
        msgs = list(dict.fromkeys(e["msg"] for e in errs))
        if len(msgs) > 1 and all(m.startswith("Input should be ") for m in msgs):   # the branches of a union
            msgs = ["Input should be " + " or ".join(m.removeprefix("Input should be ") for m in msgs)]
        err = errs[0]
        given = f" (got {_short(err['input'])})" if "input" in err and not isinstance(err["input"], dict) else ""
        for msg in msgs:
            lines.append(f"{key}: {msg}{given}" if key else f"{msg}{given}")
    return "\n".join(dict.fromkeys(lines))


def _resolve_path(scene: Scene, base: Path | None, prefix: str) -> None:
    """A relative cloud.path is read from the scene file's folder (else the current folder); it must exist."""
    if scene.cloud.layout != "file" or not scene.cloud.path:
        return
    given = Path(scene.cloud.path).expanduser()
    candidates = [given] if given.is_absolute() else ([base / given] if base is not None else []) + [given]
    for c in candidates:
        if c.is_file():
            scene.cloud.path = str(c)
            return
    where = " or ".join(str(c.parent) for c in candidates)
    raise SceneError(f"{prefix}cloud.path: no such file (got {scene.cloud.path!r}; looked in {where})")


def parse_scene(data: Any, name: str = "scene", prefix: str = "", base: Path | None = None) -> Scene:
    """Validate a scene mapping; raise SceneError naming every bad key.

    Validation is strict (a bool is not a number, "5" is not an int, inf/nan are refused); ``base`` is
    the folder a relative ``cloud.path`` is read from (the scene file's).
    """
    if not isinstance(data, dict):
        raise SceneError(f"{prefix or 'scene'}: expected a mapping of sections, got {type(data).__name__} "
                         f"{_short(data)}")
    data = dict(data)
    for stage in STAGES:   # a section given without a value runs with its defaults
        if stage in data and data[stage] is None:
            data[stage] = {}
    try:
        scene = Scene.model_validate(data, strict=True)
    except ValidationError as exc:
        raise SceneError(format_errors(exc, prefix)) from None
    if scene.name is None:
        scene.name = name
    _resolve_path(scene, base, prefix)
    scene._base = base
    if scene.sweep:
        count = 1
        for keys, rows in sweep_axes(scene.sweep):
            count *= len(rows)
        if count > MAX_SWEEP_RUNS:
            raise SceneError(f"sweep: {count} combinations (got {len(scene.sweep)} keys); "
                             f"expected at most {MAX_SWEEP_RUNS} runs")
        for _ in expand_sweep(scene, data):   # every combination must validate too
            pass
    return scene


class SceneLoader(yaml.SafeLoader):
    """PyYAML's safe loader reading floats as YAML 1.2 does: ``1e6`` and ``1.0e6`` are numbers, not strings."""


SceneLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?[0-9][0-9_]*\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                  |[-+]?[0-9][0-9_]*[eE][-+]?[0-9]+
                  |[-+]?\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                  |[-+]?\.(?:inf|Inf|INF)
                  |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."))


def read_yaml(text: str) -> Any:
    """Parse scene YAML (safe; YAML 1.2 floats)."""
    return yaml.load(text, Loader=SceneLoader)


def load_scene(path: str | Path) -> Scene:
    """Read and validate a YAML scene file (a relative cloud.path is read from the file's folder)."""
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"{path}: no such scene file")
    try:
        data = read_yaml(path.read_text())
    except yaml.YAMLError as exc:
        raise SceneError(f"{path}: not valid YAML ({exc})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"{path}: cannot read the scene file ({exc})") from None
    scene = parse_scene(data if data is not None else {}, name=path.stem, base=path.parent)
    scene._raw = data if data is not None else {}
    scene._path = path
    return scene


def raw_of(scene: Scene) -> dict:
    """The mapping a scene was read from (for sweeps and the scene echo)."""
    return getattr(scene, "_raw", None) or scene.model_dump(exclude_none=True)


# ---------------------------------------------------------------------------------------------
# Sweeps


def _set_dotted(data: dict, key: str, value: Any) -> None:
    parts = key.split(".")
    node = data
    for p in parts[:-1]:
        if node.get(p) is None:
            node[p] = {}
        node = node[p]
    node[parts[-1]] = value


def _check_sweep_key(key: str) -> None:
    parts = key.split(".")
    model: Any = Scene
    for i, p in enumerate(parts):
        fields = model.model_fields if model is not None else {}
        if p not in fields:
            near = difflib.get_close_matches(p, list(fields), n=1, cutoff=0.5)
            where = ".".join(parts[:i] + [near[0]]) if near else None
            raise SceneError(f"sweep.{key}: no such scene key" + (f"; did you mean {where}?" if where else ""))
        ann = fields[p].annotation
        model = next((a for a in getattr(ann, "__args__", (ann,)) if isinstance(a, type) and issubclass(a, BaseModel)),
                     None)
        if i < len(parts) - 1 and model is None:
            raise SceneError(f"sweep.{key}: {'.'.join(parts[:i + 1])} has no sub-keys")
    if parts[0] in ("sweep", "fits", "name", "study", "outputs", "runtime"):
        raise SceneError(f"sweep.{key}: {parts[0]} cannot be swept")


def sweep_axes(sweep: dict[str, list]) -> list[tuple[list[str], list[tuple]]]:
    """[(keys, values as tuples)] for each sweep entry; a comma-joined key zips its keys."""
    axes = []
    for key, values in sweep.items():
        keys = [k.strip() for k in key.split(",")]
        for k in keys:
            _check_sweep_key(k)
        if not isinstance(values, list) or not values:
            raise SceneError(f"sweep.{key}: expected a non-empty list of values")
        rows = []
        for v in values:
            if len(keys) > 1:
                if not isinstance(v, (list, tuple)) or len(v) != len(keys):
                    raise SceneError(f"sweep.{key}: each value must be a list of {len(keys)} values, got {v!r}")
                rows.append(tuple(v))
            else:
                rows.append((v,))
        axes.append((keys, rows))
    return axes


def expand_sweep(scene: Scene, raw: dict | None = None):
    """Yield (params {dotted key: value}, Scene) for every combination of the sweep (Cartesian product)."""
    raw = copy.deepcopy(raw if raw is not None else raw_of(scene))
    raw.pop("sweep", None)
    raw.pop("fits", None)
    raw.pop("study", None)
    axes = sweep_axes(scene.sweep or {})
    for combo in itertools.product(*[rows for _, rows in axes]):
        params, data = {}, copy.deepcopy(raw)
        for (keys, _), values in zip(axes, combo):
            for k, v in zip(keys, values):
                params[k] = v
                _set_dotted(data, k, v)
        data["name"] = scene.name
        label = ", ".join(f"{k}={v}" for k, v in params.items())
        yield params, parse_scene(data, name=scene.name, prefix=f"sweep[{label}]: ",
                                  base=getattr(scene, "_base", None))
