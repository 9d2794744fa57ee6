"""Scene files: typed defaults, validation with messages naming the key, sweeps (docs/conventions.md §6).

No Taichi here: ``taichi-sph validate`` runs these checks without starting it. Every model
refuses unknown keys; :func:`load_scene` turns pydantic's errors into one message per key,
"cloud.nn: unknown key; did you mean cloud.n?".
"""

from __future__ import annotations

import copy
import difflib
import functools
import hashlib
import itertools
import json
import math
import os
import re
from pathlib import Path
from typing import Any, Literal, Optional, Union

import yaml
from pydantic import BaseModel, Field, PrivateAttr, ValidationError, field_validator, model_validator

from taichi_sph.errors import SceneError
from taichi_sph.files import not_a_file, sha256_of

from taichi_sph.config import (LATTICE_MIN_PER_AXIS, STAGES, VELOCITY_DIMS, AdvectConfig, CloudConfig,
                               DiffusionConfig, FitConfig, KernelConfig, OutputsConfig, RelaxConfig, RuntimeConfig,
                               Section, StokesConfig)


MAX_NAME = 100
MIN_ASPECT = 1e-6   # shortest side of cloud.domain relative to its longest (beyond it the lattice overflows)
_PLAIN = re.compile(r"[A-Za-z0-9_.-]+")


def plain_name(name: str) -> bool:
    """A name usable as one folder name: letters, digits, -_. only, not . or .., not too long."""
    return isinstance(name, str) and 0 < len(name) <= MAX_NAME and bool(_PLAIN.fullmatch(name)) \
        and name not in (".", "..")


def name_from_file(stem: str) -> str:
    """The default name: the scene file's stem, made plain."""
    name = re.sub(r"[^A-Za-z0-9_.-]", "_", stem)[:MAX_NAME]
    return name if plain_name(name) else "scene"


class Scene(Section):
    name: Optional[str] = None                      # output folder name (default: the file's stem)
    dim: Literal[2, 3] = 2                          # the space dimension
    runtime: RuntimeConfig = Field(default_factory=RuntimeConfig)   # where and in what precision Taichi runs
    cloud: CloudConfig = Field(default_factory=CloudConfig)   # the nodes: generated in a domain or read
    kernel: KernelConfig = Field(default_factory=KernelConfig)   # the kernel and the smoothing length h
    relax: Optional[RelaxConfig] = None             # stage: move the nodes until grad*1 is small (section 2.6)
    stokes: Optional[StokesConfig] = None           # stage: the Stokes default grad*1 of each gradient
    diffusion: Optional[DiffusionConfig] = None     # stage: a manufactured Poisson problem and its error
    advect: Optional[AdvectConfig] = None           # stage: Lagrangian advection with the ALE velocity (eq. 24)
    sweep: Optional[dict[str, list[Any]]] = None    # dotted key (or comma-joined zipped keys) -> values
    fits: list[FitConfig] = Field(default_factory=list)   # power laws fitted to a sweep's gathered metrics
    study: Optional[str] = None                     # a post-processing of the sweep (taichi_sph.studies.registry)
    outputs: OutputsConfig = Field(default_factory=OutputsConfig)   # which files a run writes
    # where the scene came from (set by parse_scene / load_scene; not scene keys)
    _raw: Optional[dict] = PrivateAttr(None)     # the mapping as read (sweeps expand it, the scene echo)
    _path: Optional[Path] = PrivateAttr(None)    # the scene file
    _base: Optional[Path] = PrivateAttr(None)    # the folder a relative cloud.path is read from
    _executor: Optional[str] = PrivateAttr(None)   # sweep.executor (a reserved key of sweep:, not a swept path)

    @property
    def source(self) -> Path | None:
        """The scene file this scene was read from (None for a mapping)."""
        return self._path

    @property
    def base(self) -> Path | None:
        """The folder a relative cloud.path is read from (the scene file's)."""
        return self._base

    @property
    def executor(self) -> str | None:
        """``sweep.executor``: where the runs of a sweep execute (taichi_sph.app.executors); None: not set."""
        return self._executor

    def use_executor(self, executor: str) -> None:
        """Override ``sweep.executor`` (``run --executor``): where the runs execute, not what they compute, so it
        stays out of the scene hash."""
        from taichi_sph.app.executors import EXECUTORS

        if executor not in EXECUTORS:
            raise SceneError(f"--executor: expected one of {', '.join(EXECUTORS)}, got {executor!r}")
        self._executor = executor

    @field_validator("name")
    @classmethod
    def _plain_name(cls, v):
        if v is not None and not plain_name(v):
            raise ValueError(f"expected a plain folder name (letters, digits, '-', '_', '.'; at most {MAX_NAME} "
                             "characters; not '.' or '..'; no path separators)")
        return v

    @model_validator(mode="after")
    def _cross(self):
        if self.cloud.domain is not None and not isinstance(self.cloud.domain, dict):   # mappings: parse_scene
            dom = self.cloud.domain
            if len(dom) != 2 or any(len(r) != self.dim for r in dom):
                raise ValueError(f"cloud.domain: expected [[lo x {self.dim}], [hi x {self.dim}]], got {dom}")
            if any(hi <= lo for lo, hi in zip(*dom)):
                raise ValueError(f"cloud.domain: every upper bound must exceed its lower bound, got {dom}")
            sides = [hi - lo for lo, hi in zip(*dom)]
            if not 0.0 < math.prod(sides) < math.inf or min(sides) < MIN_ASPECT * max(sides):
                raise ValueError(f"cloud.domain: its volume must be a positive float and no side shorter than "
                                 f"{MIN_ASPECT:g} of the longest, got {_short(dom)}")
            if self.cloud.layout not in ("cartesian", "file"):   # as make_cloud refuses it
                from taichi_sph.core.layouts import check_box_thickness

                check_box_thickness(dom, self.cloud.n_interior, self.cloud.layout)
        dom = self.cloud.domain
        lattice = self.relax is not None and self.relax.start == "lattice"
        if lattice and isinstance(dom, dict) and set(dom) != {"box"}:
            raise ValueError(f"relax.start: lattice fills a box with one lattice, and cloud.domain is "
                             f"{'a ' + next(iter(dom)) if len(dom) == 1 else 'not a box'} "
                             "(its sites would fall outside it); use start: given, or a box domain")
        if lattice and self.cloud.layout != "file":
            if self.cloud.n_interior < LATTICE_MIN_PER_AXIS ** self.dim:
                raise ValueError(f"relax.start: lattice needs at least {LATTICE_MIN_PER_AXIS}^{self.dim} moving nodes "
                                 f"(a lattice of {LATTICE_MIN_PER_AXIS} sites along each axis), got cloud.n = "
                                 f"{self.cloud.n_interior}; use start: given")
        v = self.advect.velocity if self.advect is not None else None
        if v is not None and v.name in VELOCITY_DIMS and self.dim not in VELOCITY_DIMS[v.name]:
            others = sorted(k for k, dims in VELOCITY_DIMS.items() if self.dim in dims)
            raise ValueError(f"advect.velocity.name: {v.name} is a {'/'.join(map(str, VELOCITY_DIMS[v.name]))}D "
                             f"field (got dim: {self.dim}); use one of {', '.join(others)} for dim: {self.dim}")
        if v is not None and v.centre is not None and len(v.centre) != self.dim:
            raise ValueError(f"advect.velocity.centre: expected {self.dim} numbers for dim: {self.dim}, got "
                             f"{_short(v.centre)}")
        if not self.sweep and self.fits:
            raise ValueError(f"fits: need a sweep (got {len(self.fits)} fits and no sweep)")
        names = [f.name for f in self.fits]
        for i, name in enumerate(names):
            if name in names[:i]:
                raise ValueError(f"fits[{i}].name: {name!r} is the name of fits[{names.index(name)}] too; expected "
                                 "distinct names (metrics.json and report.md tell the fits apart by them)")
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
        if self.diffusion is not None:   # Fatehi-Manzari's gradient only labels it: its patch test is r0's
            used.append(self.diffusion.stokes_gradient)
        if self.advect is not None:   # its Stokes series samples advect.gradient at gamma 0 too
            used += [self.advect.gradient, *self.advect.stokes_gradients]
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


def _type_mismatch(err: dict) -> bool:
    """An error of a scalar branch that only says the input is not of its type (string_type, int_type, ...)."""
    return err["type"] in ("string_type", "int_type", "float_type", "bool_type", "literal_error")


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
        # a union of a scalar and a list or mapping, given the list or mapping: only that branch's problem
        shaped = [e for e in errs if not _type_mismatch(e)]
        if len(shaped) < len(errs) and shaped and isinstance(errs[0].get("input"), (list, dict)):
            errs = shaped
        msgs = list(dict.fromkeys(e["msg"] for e in errs))
        if len(msgs) > 1 and all(m.startswith("Input should be ") for m in msgs):   # the branches of a union
            msgs = ["Input should be " + " or ".join(m.removeprefix("Input should be ") for m in msgs)]
        err = errs[0]
        given = f" (got {_short(err['input'])})" if "input" in err and not isinstance(err["input"], dict) else ""
        for msg in msgs:
            lines.append(f"{key}: {msg}{given}" if key else f"{msg}{given}")
    return "\n".join(dict.fromkeys(lines))


def _resolve_path(scene: Scene, base: Path | None, prefix: str) -> None:
    """A relative cloud.path (or mesh path of cloud.domain) is read from the scene file's folder (else the current
    folder); it must exist."""
    from taichi_sph.core.spec_files import resolve_domain_paths   # NumPy only: no Taichi

    resolve_domain_paths(scene.cloud.domain, base)
    if scene.cloud.layout != "file" or not scene.cloud.path:
        return
    given = Path(scene.cloud.path).expanduser()
    candidates = [given] if given.is_absolute() else ([base / given] if base is not None else []) + [given]
    for c in candidates:
        if not_a_file(c) is None:
            scene.cloud.path = str(c)
            from taichi_sph.core.readers import check_cloud_file

            check_cloud_file(c, prefix, scene.dim, domain=scene.cloud.domain is not None)
            return
    other = next((c for c in candidates if not (not_a_file(c) or "").startswith("no such file")), None)
    if other is not None:   # a folder, a pipe, a dead link, a loop, a name too long
        given = scene.cloud.path if len(scene.cloud.path) <= 200 else f"{scene.cloud.path[:100]}..."
        raise SceneError(f"{prefix}cloud.path: {not_a_file(other)} (got {given!r})")
    where = " or ".join(dict.fromkeys(str(c.parent) for c in candidates))
    raise SceneError(f"{prefix}cloud.path: no such file (got {scene.cloud.path!r}; looked in {where})")


def _check_fits(scene: Scene) -> None:
    """What the run checks of the cloud in its domain, as validate can without placing nodes: a domain too thin for
    cloud.n; a cloud file's moving nodes outside the domain given for it. Once per process for each domain, n and
    file (every combination of a sweep asks again)."""
    c = scene.cloud
    spec = json.dumps(c.domain, sort_keys=True)
    if c.layout != "file":
        _thin_checked(spec, scene.dim, c.n_interior)
    else:
        st = os.stat(c.path)
        _inside_checked(spec, scene.dim, os.path.abspath(c.path), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=64)
def _thin_checked(spec: str, dim: int, n: int) -> None:
    from taichi_sph.core.build import check_thin
    from taichi_sph.core.domain_spec import domain_from_spec

    check_thin(domain_from_spec(json.loads(spec), dim), n)


@functools.lru_cache(maxsize=8)
def _inside_checked(spec: str, dim: int, path: str, mtime_ns: int, size: int) -> None:
    import numpy as np

    from taichi_sph.core.build import check_file_in_domain
    from taichi_sph.core.domain_spec import domain_from_spec
    from taichi_sph.core.readers import read_cloud

    f = read_cloud(path, dim)   # read once per process (readers.read_cloud remembers the last file)
    if f.volume is not None:   # without volumes the run gives them |Omega| / N: these are then checked by the run
        fixed = f.fixed if f.fixed is not None else np.zeros(len(f.x), bool)   # no flags: every node moves
        check_file_in_domain(path, f.x, f.volume, fixed, domain_from_spec(json.loads(spec), dim))


def _check_stored_domain(path: str, dim: int, prefix: str) -> None:
    """The domain a cloud file stores (this package's relaxed_cloud.npz) is checked as the run will build it: its
    meshes found (beside the file, for a relative path), so that validate refuses what run would."""
    import copy

    from taichi_sph.core.domain_spec import domain_from_spec
    from taichi_sph.core.spec_files import resolve_domain_paths
    from taichi_sph.core.readers import read_cloud

    spec = getattr(read_cloud(path, dim), "spec", None)
    if spec is None:
        return
    spec = copy.deepcopy(spec)
    resolve_domain_paths(spec, os.path.dirname(os.path.abspath(path)))
    try:
        domain_from_spec(spec, dim, where=f"{path}: domain_spec")
    except SceneError as exc:
        raise SceneError(f"{prefix}cloud.path: {exc}") from None
    st = os.stat(path)
    try:
        _inside_checked(json.dumps(spec, sort_keys=True), dim, os.path.abspath(path), st.st_mtime_ns, st.st_size)
    except SceneError as exc:
        raise SceneError(f"{prefix}{exc}") from None


def absolute_paths(scene: Scene) -> Scene:
    """A copy of ``scene`` whose files (cloud.path, relax.cache_dir, the meshes of cloud.domain) are named by absolute
    paths of this process's current folder: a Dask worker runs in its own (it read ../c.npz there, and wrote its
    cache where the ownership check had not looked)."""
    from taichi_sph.core.spec_files import resolve_domain_paths

    out = scene.model_copy(deep=True)
    if out.cloud.path:
        out.cloud.path = os.path.abspath(os.path.expanduser(out.cloud.path))
    if out.relax is not None:
        out.relax.cache_dir = os.path.abspath(os.path.expanduser(out.relax.cache_dir))
    resolve_domain_paths(out.cloud.domain, os.getcwd())
    return out


def _pop_executor(data: dict, prefix: str) -> str | None:
    """Take the reserved scalar ``sweep.executor`` out of ``data`` (a copy of its sweep mapping); None if absent."""
    from taichi_sph.app.executors import EXECUTORS

    sweep = data.get("sweep")
    odd = next((k for k in sweep if not isinstance(k, str)), None) if isinstance(sweep, dict) else None
    if odd is not None or (isinstance(sweep, dict) and None in sweep):   # YAML reads `~:` or `5:` as None or 5
        raise SceneError(f"{prefix}sweep: expected dotted keys such as cloud.n, got the key {_short(odd)}")
    if isinstance(sweep, dict) and not sweep:   # read as a single run before: a sweep the user meant is lost
        raise SceneError(f"{prefix}sweep: empty; a sweep needs a swept key (such as cloud.n: [100, 400]); "
                         "leave the key out for a single run")
    if not isinstance(sweep, dict) or "executor" not in sweep:
        return None
    sweep = dict(sweep)
    executor = sweep.pop("executor")
    if not isinstance(executor, str) or executor not in EXECUTORS:
        raise SceneError(f"{prefix}sweep.executor: expected one of {', '.join(EXECUTORS)} (where the runs "
                         f"execute; not a swept key), got {_short(executor)}")
    if not sweep:
        raise SceneError(f"{prefix}sweep: only executor: {executor} is given; a sweep needs a swept key")
    data["sweep"] = sweep
    return executor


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
    executor = _pop_executor(data, prefix)
    sweep = data.get("sweep")
    if isinstance(sweep, dict):   # a scalar where a list of values is swept: say so, and check its key first
        scalars = {k: v for k, v in sweep.items() if not isinstance(v, list)}
        try:
            sweep_axes(scalars)
        except SceneError as exc:
            raise SceneError(f"{prefix}{exc}") from None
    try:
        scene = Scene.model_validate(data, strict=True)
    except ValidationError as exc:
        raise SceneError(format_errors(exc, prefix)) from None
    scene._executor = executor
    if scene.name is None:
        scene.name = name_from_file(name)
    _resolve_path(scene, base, prefix)
    if isinstance(scene.cloud.domain, dict):
        from taichi_sph.app.budget import check_meshes
        from taichi_sph.core.domain_spec import domain_from_spec   # NumPy only: no Taichi

        try:
            check_meshes(scene)   # before they are read
            domain_from_spec(scene.cloud.domain, scene.dim)
            _check_fits(scene)
        except SceneError as exc:   # the message names the key (cloud.domain.disc.radius: ...)
            raise SceneError(f"{prefix}{exc}") from None
    elif scene.cloud.layout == "file" and scene.cloud.domain is None and scene.cloud.path:
        _check_stored_domain(scene.cloud.path, scene.dim, prefix)
    scene._base = base
    if scene.sweep:
        count, axes = 1, sweep_axes(scene.sweep)
        for keys, rows in axes:
            count *= len(rows)
        _check_fits_over(scene.fits, axes, prefix)
        if count > MAX_SWEEP_RUNS:
            raise SceneError(f"sweep: {count} combinations (got {len(scene.sweep)} keys); "
                             f"expected at most {MAX_SWEEP_RUNS} runs")
        _check_distinct_runs(expand_sweep(scene, data), prefix)   # every combination must validate too
    return scene


def _effective(sub: Scene) -> str:
    """A combination's scene as its run sees it: a Cartesian box cloud by its lattice's node count (cloud.n 100 and
    105 make one 10 x 10 lattice), kernel.h_factor left out while kernel.h is set (it is then unused)."""
    d = sub.model_dump(mode="json")
    d.pop("name", None)
    c = sub.cloud
    if c.layout == "cartesian" and not isinstance(c.domain, dict):
        from taichi_sph.core.build import domain_box
        from taichi_sph.core.layouts import lattice

        m, _ = lattice(domain_box(c.domain, sub.dim), c.n_interior)
        d["cloud"]["n"] = [int(v) for v in m]
    if sub.kernel.h is not None:
        d["kernel"].pop("h_factor", None)
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()   # a digest: a domain may be long


def _check_distinct_runs(combos, prefix: str = "") -> None:
    """Refuse a sweep two of whose combinations make the same run (its result counted twice by every fit and
    study), naming the keys and why they do not change it."""
    seen: dict[str, tuple[int, dict]] = {}
    for index, (params, sub) in enumerate(combos):
        key = _effective(sub)
        if key in seen:
            first, before = seen[key]
            differ = ", ".join(f"{k} {before.get(k)} / {params[k]}" for k in params if params[k] != before.get(k))
            why = ("a Cartesian cloud.n is rounded to the nearest full lattice" if "cloud.n" in params and
                   sub.cloud.layout == "cartesian" else "kernel.h_factor is unused while kernel.h is set"
                   if "kernel.h_factor" in params and sub.kernel.h is not None else "they do not change the run")
            raise SceneError(f"{prefix}sweep: runs {first} and {index} are the same run ({differ}: {why}); its result "
                             "would weigh twice in every fit and study; expected values that make distinct runs")
        seen[key] = (index, params)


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


def _no_duplicate_keys(loader: SceneLoader, node: yaml.MappingNode, deep: bool = False):
    """A mapping with a key given twice is refused (PyYAML would keep the last one silently)."""
    seen: dict = {}
    for key_node, _ in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge" or not isinstance(key_node, yaml.ScalarNode):
            continue
        key = key_node.value
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {_short(key, 40)} (first given on line {seen[key] + 1})", key_node.start_mark)
        seen[key] = key_node.start_mark.line
    return yaml.SafeLoader.construct_mapping(loader, node, deep=deep)


SceneLoader.add_constructor("tag:yaml.org,2002:map", _no_duplicate_keys)
MAX_VALUES = 100_000   # a scene with more values (after YAML aliases are expanded) is refused


def _count_values(data: Any, limit: int = MAX_VALUES) -> int:
    """Values in a nested structure, aliases counted each time they are used; stops past ``limit``."""
    count, stack = 0, [data]
    while stack and count <= limit:
        node = stack.pop()
        count += 1
        if isinstance(node, dict):
            stack.extend(node.keys())
            stack.extend(node.values())
        elif isinstance(node, (list, tuple)):
            stack.extend(node)
    return count


def read_yaml(text: str) -> Any:
    """Parse scene YAML (safe; YAML 1.2 floats; duplicate keys refused)."""
    return yaml.load(text, Loader=SceneLoader)


def load_scene(path: str | Path) -> Scene:
    """Read and validate a YAML scene file (a relative cloud.path is read from the file's folder)."""
    path = Path(path)
    why = not_a_file(path)
    shown = str(path) if len(str(path)) <= 200 else f"{str(path)[:100]}..."
    if why is not None and why.endswith("is a folder, not a file"):
        raise SceneError(f"{shown}: a folder, not a scene file (expected a .yaml file)")
    if why is not None and why.startswith("no such file"):
        raise SceneError(f"{shown}: no such scene file")
    if why is not None:   # a pipe, a device, a dead link, a loop of links, a name too long
        raise SceneError(f"{shown}: {why}; expected a scene file (.yaml)")
    try:
        data = read_yaml(path.read_text())
    except yaml.YAMLError as exc:
        raise SceneError(f"{path}: not valid YAML ({exc})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"{path}: cannot read the scene file ({exc})") from None
    except RecursionError:
        raise SceneError(f"{path}: nested too deeply to be a scene") from None
    if data is None:
        raise SceneError(f"{path}: the scene file is empty; expected a mapping of sections (write {{}} for the "
                         "default scene, e.g. stokes: {} to run a stage)")
    if _count_values(data) > MAX_VALUES:
        raise SceneError(f"{path}: more than {MAX_VALUES} values (YAML aliases, if any, expanded); not a scene (a "
                         "polygon of many vertices reads them from a file: polygon: {vertices: outline.csv})")
    try:
        scene = parse_scene(data, name=path.stem, base=path.parent)
    except RecursionError:
        raise SceneError(f"{path}: nested too deeply to be a scene") from None
    scene._raw = data
    scene._path = path
    return scene


# keys that do not change a run's results, left out of :func:`scene_hash` (docs/bad_input.md lists them)
NOT_IN_HASH = ("name", "relax.cache", "relax.cache_dir", "runtime.memory_limit", "advect.max_steps",
               "relax.checkpoint_every", "advect.checkpoint_every")


def _drop_nulls(data: Any) -> Any:
    """``data`` without its null-valued mapping keys, at every depth (list items keep their places)."""
    if isinstance(data, dict):
        return {k: _drop_nulls(v) for k, v in data.items() if v is not None}
    if isinstance(data, list):
        return [_drop_nulls(v) for v in data]
    return data


def without_unhashed(dump: dict) -> dict:
    """A copy of a scene's JSON dump without the keys of NOT_IN_HASH (those that do not change results)."""
    data = json.loads(json.dumps(dump))
    for key in NOT_IN_HASH:
        *parents, last = key.split(".")
        node = data
        for part in parents:
            node = node.get(part) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.pop(last, None)
    return data


def scene_hash(scene: Scene, arch: str, precision: str) -> str:
    """A hash of everything that decides a run's results: the whole resolved scene, the contents of the cloud file
    and of every mesh of cloud.domain (not their names), the arch and precision the run actually uses and the
    package version. Null-valued keys are left out: a key added later with a null default (the old behaviour)
    keeps the hashes of the runs made before it."""
    from taichi_sph import __version__
    from taichi_sph.core.spec_files import content_spec

    data = without_unhashed(scene.model_dump(mode="json"))
    data["runtime"].update(arch=arch, precision=precision)
    if scene.cloud.layout == "file":
        data["cloud"]["path"] = "sha256:" + sha256_of(scene.cloud.path)
    if data["cloud"].get("domain") is not None:   # a mesh's contents, not its path
        data["cloud"]["domain"] = content_spec(data["cloud"]["domain"])
    data["taichi_sph"] = __version__
    return hashlib.sha256(json.dumps(_drop_nulls(data), sort_keys=True).encode()).hexdigest()[:20]


def raw_of(scene: Scene) -> dict:
    """The mapping a scene was read from (for sweeps and the scene echo)."""
    return scene._raw or scene.model_dump(exclude_none=True)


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
            hint = f"; did you mean {where}?" if where else ""
            if len(parts) == 1:   # e.g. sweep.workers: an option of the sweep, which has only one
                hint += " (a swept key is a scene key such as cloud.n; sweep's one reserved key is executor)"
            raise SceneError(f"sweep.{key}: no such scene key{hint}")
        ann = fields[p].annotation
        model = next((a for a in getattr(ann, "__args__", (ann,)) if isinstance(a, type) and issubclass(a, BaseModel)),
                     None)
        if parts[:i + 1] == ["cloud", "domain"]:   # a free-form mapping (e.g. cloud.domain.disc.radius): checked
            break                                  # when each combination validates
        if i < len(parts) - 1 and model is None:
            raise SceneError(f"sweep.{key}: {'.'.join(parts[:i + 1])} has no sub-keys")
    if parts[0] in ("sweep", "fits", "name", "study", "outputs", "runtime"):
        raise SceneError(f"sweep.{key}: {parts[0]} cannot be swept")
    if model is not None and parts[:2] != ["cloud", "domain"]:   # a value would replace the whole section
        first = next(iter(model.model_fields))
        raise SceneError(f"sweep.{key}: {key} is a section, and a swept mapping would replace all of it (its other "
                         f"keys back to their defaults); sweep its keys instead, such as {key}.{first}")


def sweep_axes(sweep: dict[str, list]) -> list[tuple[list[str], list[tuple]]]:
    """[(keys, values as tuples)] for each sweep entry; a comma-joined key zips its keys."""
    axes, seen = [], {}
    for key, values in sweep.items():
        if not isinstance(key, str):   # YAML reads `0:` or `true:` as a number or a bool
            raise SceneError(f"sweep: expected dotted keys such as cloud.n, got the key {_short(key)}")
        keys = [k.strip() for k in key.split(",")]
        for k in keys:
            if not k:
                raise SceneError(f"sweep.{key}: an empty key between commas (a stray comma?); expected dotted keys "
                                 "such as cloud.n, or \"a,b\" to zip two")
            _check_sweep_key(k)
            for other, entry in seen.items():   # one value would silently win over the other
                if other == k or other.startswith(k + ".") or k.startswith(other + "."):
                    where = "twice in it" if entry == key else f"here and in sweep.{entry}"
                    raise SceneError(f"sweep.{key}: {k} is swept {where}" + ("" if other == k else f" (as {other})")
                                     + "; sweep each key once (zip keys that change together: \"a,b\": [[...], ...])")
            seen[k] = key
        if not isinstance(values, list) or not values:
            raise SceneError(f"sweep.{key}: expected a non-empty list of values (got {_short(values)})")
        rows = []
        for v in values:
            if len(keys) > 1:
                if not isinstance(v, (list, tuple)) or len(v) != len(keys):
                    raise SceneError(f"sweep.{key}: each value must be a list of {len(keys)} values, got {v!r}")
                rows.append(tuple(v))
            else:
                rows.append((v,))
        seen_rows: set = set()
        for i, row in enumerate(rows):   # the same run twice: counted twice by every fit (2 and 2.0 alike)
            text = _value_key(row)
            if text in seen_rows:
                raise SceneError(f"sweep.{key}: {_short(list(row) if len(keys) > 1 else row[0])} is listed twice "
                                 f"(value {i + 1} of {len(rows)}); expected distinct values: a repeated run gives the "
                                 "same result and weighs twice in the fits")
            seen_rows.add(text)
        axes.append((keys, rows))
    return axes


def real_number(v) -> bool:
    """A number a fit can take (bools are not: YAML's true is 1 to Python)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_fits_over(fits, axes, prefix: str = "") -> None:
    """A fit whose x or y is a key swept over values that are not numbers is refused before any run (a power law
    needs positive numbers)."""
    swept = {k: [row[j] for row in rows] for keys, rows in axes for j, k in enumerate(keys)}
    for i, fit in enumerate(fits):
        for which, k in [("y", fit.y)] + [("x", x) for x in ([fit.x] if isinstance(fit.x, str) else fit.x)]:
            odd = [v for v in swept.get(k, []) if not real_number(v)]
            if odd:
                raise SceneError(f"{prefix}fits[{i}].{which}: {k} is swept over values that are not numbers (such as "
                                 f"{_short(odd[0])}); a power law needs positive numbers (a key of names can split "
                                 "the runs: by)")


def _value_key(v) -> str:
    """A sweep value as text, numbers by value (2 and 2.0 alike): equal keys resolve to the same scene."""
    def norm(v):
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            return float(v) if abs(v) < 1e300 else v
        if isinstance(v, (list, tuple)):
            return [norm(x) for x in v]
        return {str(k): norm(x) for k, x in v.items()} if isinstance(v, dict) else v

    try:
        return json.dumps(norm(v), sort_keys=True)
    except (TypeError, ValueError):
        return repr(v)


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
        sub = parse_scene(data, name=scene.name, prefix=f"sweep[{label}]: ", base=scene.base)
        yield _as_validated(params, sub), sub


def _as_validated(params: dict, sub: Scene) -> dict:
    """The swept values as the validated scene holds them (cloud.n: 1e2 is 100), so that fits group 100 and 1e2 as
    one; a value the scene does not hold as it was given (a mapping's path) stays as given."""
    dump = sub.model_dump(mode="json")
    out = {}
    for k, v in params.items():
        node = dump
        for part in k.split("."):
            node = node.get(part) if isinstance(node, dict) else None
        out[k] = node if isinstance(v, (int, float)) and not isinstance(v, bool) and real_number(node) else v
    return out
