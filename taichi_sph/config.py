"""The one defaults tree: every scene section as a typed pydantic model with its defaults (docs/conventions.md §6).

Methods take their section (``RelaxConfig``, ``AdvectConfig``, ...) as it is; no default is declared
anywhere else. No Taichi here: ``taichi-sph validate`` and the scene parser import this module alone.
"""

from __future__ import annotations

from typing import Annotated, Any, Callable, Literal, Optional, Union

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, field_validator, model_validator

Gradient = Literal["class", "r0", "r1"]


def _auto_or_positive(v):
    if not isinstance(v, str) and not v > 0:
        raise ValueError("expected 'auto' or a positive number")
    return v


def _whole(v):
    if isinstance(v, float) and v.is_integer():   # 1e5, 2.0: YAML floats that are integers (inf and nan are not)
        return int(v)
    return v


Count = Annotated[int, BeforeValidator(_whole)]   # an integer key; 1e5 is 100000, 2500.5 and true are refused
AutoOrPositive = Annotated[Union[Literal["auto"], float], AfterValidator(_auto_or_positive)]   # a step: auto or > 0
STAGES = ("relax", "stokes", "diffusion", "advect")   # the order in which present stages run


def _plain(v):
    """A NumPy scalar as the Python number it holds, a tuple as a list: what strict validation takes."""
    if type(v).__module__ == "numpy" and hasattr(v, "item") and getattr(v, "ndim", None) == 0:
        return v.item()
    return list(v) if isinstance(v, tuple) else v


class Section(BaseModel):
    # allow_inf_nan=False: inf/nan are refused for every float key (a NaN must never enter a run)
    # validate_assignment: a Python caller's cfg.threshold = -5 is checked as the constructor checks it
    # strict: a Python caller's True or "100" is refused as a scene's is (NumPy scalars and tuples are taken)
    model_config = ConfigDict(extra="forbid", validate_default=True, allow_inf_nan=False, validate_assignment=True,
                              strict=True)

    @model_validator(mode="before")
    @classmethod
    def _numpy_scalars(cls, data):
        return {k: _plain(v) for k, v in data.items()} if isinstance(data, dict) else data

    def __setattr__(self, name, value):
        super().__setattr__(name, _plain(value))


class RuntimeConfig(Section):
    arch: Literal["auto", "cpu", "cuda", "vulkan"] = "auto"   # auto: a GPU if there is one, else the CPU
    precision: Literal["f32", "f64"] = "f64"                  # real type of every Taichi array
    seed: Count = Field(0, ge=0, le=2**31 - 1)                # seeds cloud generation and Taichi's RNG (an int32)
    memory_limit: Optional[float] = Field(None, gt=0.0)       # GiB a run may use (estimated before it starts);
    #                                                           null: the memory the machine has available


DEFAULT_N = 2500   # interior nodes of a generated cloud whose cloud.n is null
KERNEL_SUPPORT = {"wendland_c2": 2.0, "cubic_spline": 2.0, "quintic_spline": 3.0}   # kappa of each kernel: R = kappa h
MAX_NEIGHBOURS = 4096   # an h that gives more neighbours per node (expected) than this is refused: nearly O(N^2)
MAX_NEIGHBOUR_BYTES = 4 * 2**30   # one neighbour table at most: 2^30 int32 entries, half of the 2^31 elements
#                                   Taichi indexes in one array (docs/bad_input.md, section 2)
RELAX_SKIN = 0.3   # the smallest default neighbour-list skin, in dx (docs/relax.md, "On the device": its table)
LATTICE_MIN_PER_AXIS = 4   # relax.start: lattice needs this many sites along each axis (relax.lattice)
MIN_TOL = 1e-15   # a relative residual below float64's round-off: CG ran into p.Ap <= 0 and gave no solution


class CloudConfig(Section):
    layout: Literal["cartesian", "halton", "jittered", "random", "file"] = "halton"   # how the nodes are made (file: read)
    n: Optional[Count] = Field(None, ge=1)          # interior nodes (cartesian: nearest full lattice); default 2500
    boundary_layers: Union[Literal["auto"], Count] = 2   # fixed layers around the domain, or auto
    domain: Optional[Union[list[list[float]], dict[str, Any]]] = None   # [[lo...], [hi...]] or a mapping
    #                                                 {disc: {...}}, {difference: [...]}, ... (docs/domains.md);
    #                                                 default the unit box
    path: Optional[str] = None                      # layout: file -> a cloud file (.npz, .csv, .vtu, .hdf5, ...)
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
                if key in self.model_fields_set and not (key == "boundary_layers" and self.domain is not None):
                    raise ValueError(f"cloud.{key}: set by the file for layout: file (got {getattr(self, key)!r}); "
                                     "remove it")
        elif self.path is not None:
            raise ValueError(f"cloud.path: only used with layout: file (got {self.path!r} with layout: {self.layout})")
        return self

    @property
    def n_interior(self) -> int:
        """The interior nodes asked for: ``n``, or DEFAULT_N when it is null."""
        return self.n if self.n is not None else DEFAULT_N


class KernelConfig(Section):
    name: Literal["wendland_c2", "cubic_spline", "quintic_spline"] = "wendland_c2"   # the kernel W of every sum
    h_factor: float = Field(1.2, gt=0.0)            # h = h_factor * dx, dx = (|domain| / n_interior)^(1/d)
    h: Optional[float] = Field(None, gt=0.0)        # an absolute smoothing length (overrides h_factor)


class RelaxConfig(Section):
    gradient: Gradient = "class"                    # whose dual grad*1 is driven down
    threshold: Optional[float] = Field(1.0, ge=0.0)   # stop when norm(|grad*1|) <= threshold; null skips the stage
    #                                                 (absolute, in 1/length: the paper's levels are the unit square's)
    norm: Literal["mean", "rms", "max"] = "max"     # which norm of the Stokes default the threshold refers to
    max_iterations: Count = Field(20000, ge=0)      # stop (converged: false) after this many accepted steps
    method: Literal["auto", "descent", "fire", "newton", "active"] = "auto"   # auto: active on large clouds (norm
    #                                                 max; config.AUTO_ACTIVE_MIN), else fire; descent: the
    #                                                 paper's; newton: Newton-Krylov; active: FIRE on an active set
    step: AutoOrPositive = "auto"                   # descent: alpha of x -= alpha h^2 grad*1; fire: dt_max/h; or auto
    history_every: Count = Field(1, ge=1)           # record the history every this many iterations (and the last)
    max_move: float = Field(0.1, gt=0.0, le=0.5)    # largest move of a node in one step, in units of dx
    skin: Optional[float] = Field(None, ge=0.0, le=10.0)   # neighbour-list skin in dx (null: max(0.3, 2 max_move);
    #                                                 0: none; at most 10: the list grows like (1 + skin / support)^d)
    patience: Count = Field(2000, ge=1)             # stop after max(patience, iterations/4) iterations, no 1% gain
    cache: bool = False                             # reuse a relaxed cloud of the same cloud + relax settings (sweeps)
    cache_dir: str = "outputs/.cache"               # where cached relaxed clouds live (relative to the cwd)
    checkpoint_every: Optional[Count] = Field(None, ge=1)  # iterations between checkpoints (--resume); null: none
    active_fraction: Optional[float] = Field(None, gt=0.0, le=1.0)   # active: nodes with |grad*1| > this x
    #                                                 threshold move (null: 1 for class/r0, 0.2 for r1, whose
    #                                                 level is at most 0.1: relax.active.LEVEL_MAX) ...
    active_rings: Optional[Count] = Field(None, ge=0, le=8)  # ... with this many rings of skin-list neighbours
    #                                                 around them (null: 1 for class/r0, 0 for r1)
    active_every: Count = Field(50, ge=1)           # active: iterations between global checks (all nodes, new set)
    active_whole_until: Optional[float] = Field(None, gt=0.0)   # active: the whole cloud moves while the max norm
    #                                                 is above this (null: 2 for r1 after the lattice start,
    #                                                 config.AUTO_WHOLE_UNTIL_LATTICE; else only the active set)
    start: Literal["auto", "given", "lattice"] = "auto"   # lattice: the moving nodes beyond lattice_band of the walls
    #                                                 placed one to one on the sites of one lattice of their density
    #                                                 first (box domains, equal volumes; an iteration that moves them
    #                                                 about a spacing, beyond max_move); given: relaxed as they are;
    #                                                 auto: lattice under method auto where it can and pays
    #                                                 (config.choose_start), else given (docs/relax.md, "A lattice
    #                                                 start")
    lattice_band: float = Field(2.0, ge=0.0, le=10.0)   # the lattice start keeps the nodes within this many kernel
    #                                                 supports of the box's walls where they are (at most a quarter
    #                                                 of the box; 0: all placed)
    prelude: Literal["none", "class"] = "none"      # r1: relax class to the same threshold first (1.4x faster on
    #                                                 the active set; then the smooth correction from 3e4 nodes;
    #                                                 opt-in: docs/relax.md, "The class prelude of r1", "The smooth
    #                                                 correction")

    @model_validator(mode="after")
    def _active(self):
        if self.prelude == "class" and self.gradient != "r1":
            raise ValueError(f"relax.prelude: class relaxes class before r1; with gradient {self.gradient!r} use "
                             "none")
        if self.start == "lattice" and self.prelude != "none":
            raise ValueError("relax.prelude: the lattice start takes the place of a class prelude; with start: "
                             "lattice use prelude: none")
        if self.method == "active" and self.norm != "max":
            raise ValueError(f"relax.norm: method active needs norm: max (its active set is the nodes above a "
                             f"fraction of the threshold), got {self.norm!r}")
        return self

    @property
    def skin_dx(self) -> float:
        """The neighbour-list skin in dx: ``skin``, or max(RELAX_SKIN, 2 max_move) when it is null."""
        return max(RELAX_SKIN, 2.0 * self.max_move) if self.skin is None else float(self.skin)


# method: auto runs FIRE on an active set from this many moving nodes on (None: never), per dimension and gradient:
# where active took less CPU than FIRE in bench_relax (docs/relax.md, "auto"); r0 as class (its dual is twice class's)
AUTO_ACTIVE_MIN = {2: {"class": 8000, "r0": 8000, "r1": 20000}, 3: {"class": None, "r0": None, "r1": None}}
# active after the lattice start (relax.start) moves the whole cloud while the max norm is above this (per gradient;
# relax.active_whole_until null): r1's sets alone left a coherent defect at the lattice's edge, whose diffusion error
# grew to 1.2-1.3x FIRE's at 9e4 nodes; whole to max 2, 0.4-0.5x (to max 1 as good and twice the cost at 1e6, to max
# 5 1.1x: docs/relax.md, "A lattice start")
AUTO_WHOLE_UNTIL_LATTICE = {"class": None, "r0": None, "r1": 2.0}


def choose_method(config: RelaxConfig, n_moving: int, dim: int = 2, arch: str = "cpu") -> str:
    """The method ``relax.method: auto`` runs for a cloud of ``n_moving`` moving nodes (docs/relax.md, "auto"):
    ``active`` for a positive max-norm threshold and at least AUTO_ACTIVE_MIN moving nodes on a CPU, else ``fire``
    (on a GPU active's set upkeep runs serially, on one thread); a named method is returned as it is."""
    if config.method != "auto":
        return config.method
    least = AUTO_ACTIVE_MIN[dim][config.gradient]
    if arch == "cpu" and config.norm == "max" and config.threshold and least is not None and n_moving >= least:
        return "active"
    return "fire"


# relax.start: auto places the cloud on a lattice (under method: auto, without a prelude) from this many moving nodes
# on (None: never), per dimension: where the lattice start took less time than the given cloud in bench_relax and its
# clouds gave FIRE's diffusion error (docs/relax.md, "A lattice start"); in 3D it gains nothing
AUTO_LATTICE_MIN = {2: 10000, 3: None}


def whole_until(config: RelaxConfig, start: str) -> Optional[float]:
    """``relax.active_whole_until`` as the run takes it: the scene's, or (null) AUTO_WHOLE_UNTIL_LATTICE after the
    lattice start, else None."""
    if config.active_whole_until is not None or start != "lattice":
        return config.active_whole_until
    return AUTO_WHOLE_UNTIL_LATTICE[config.gradient]


def choose_start(config: RelaxConfig, n_moving: int, dim: int, can_place: Callable[[], bool]) -> str:
    """The start ``relax.start: auto`` takes for a cloud of ``n_moving`` moving nodes (``can_place()``: the lattice
    start would take it, relax.lattice.refusal; asked last): ``lattice`` under method auto, without a prelude, for a
    positive threshold and at least AUTO_LATTICE_MIN moving nodes, else ``given``; a named start is returned as it
    is."""
    if config.start != "auto":
        return config.start
    least = AUTO_LATTICE_MIN[dim]
    if config.method == "auto" and config.prelude == "none" and config.threshold and least is not None \
            and n_moving >= least and can_place():
        return "lattice"
    return "given"


class StokesConfig(Section):
    gradients: list[Gradient] = Field(default_factory=lambda: ["class", "r0", "r1"], min_length=1)   # reported


class DiffusionConfig(Section):
    gradient: Gradient = "r1"                       # the gradient of the weak (eq. 16) or strong (eq. 13) Laplacian
    laplacian: Literal["weak", "fatehi_manzari", "strong"] = "weak"   # fatehi_manzari (eq. 17) uses no gradient
    solution: Literal["linear", "quadratic", "trig"] = "trig"         # manufactured u* (taichi_sph.diffusion.solutions)
    solver: Literal["auto", "direct", "cg", "gmres", "bicgstab"] = "auto"   # auto: direct up to 25000 unknowns
    #                                                 (strong: 1e5), else AMG-preconditioned CG (or GMRES: strong)
    tol: float = Field(1e-10, ge=MIN_TOL, lt=1.0)   # relative residual of the iterative solvers
    maxiter: Count = Field(2000, ge=1)              # iteration cap of the iterative solvers (not converged: reported)
    preconditioner: Literal["amg", "amg64", "amg_parity", "none"] = "amg"   # one V-cycle of smoothed-aggregation
    #                                                 AMG (pyamg) per iteration, hierarchy in float32 (amg64: float64;
    #                                                 amg_parity: on the constant and the lattice parity modes)

    @property
    def stokes_gradient(self) -> str:
        """The gradient whose dual grad*1 is this Laplacian's patch-test residual (docs/conventions.md §3): its own,
        r0 for Fatehi-Manzari (-V a.grad^R0*1)."""
        return "r0" if self.laplacian == "fatehi_manzari" else self.gradient

    @model_validator(mode="after")
    def _solver(self):
        if self.laplacian == "strong" and self.solver == "cg":
            raise ValueError("diffusion.solver: cg needs a symmetric matrix and the strong Laplacian is not; "
                             "use gmres, bicgstab, direct or auto")
        return self


# the dimensions each velocity field is defined in (taichi_sph.advect.velocity registers the fields, with the same
# dims: a test keeps them equal), for validate, which runs without Taichi
VELOCITY_DIMS = {"taylor_green": (2,), "taylor_green_3d": (3,), "deformation_3d": (3,),
                 "rotation": (2,), "solid_rotation": (2, 3), "disc_stream": (2,)}


class VelocityConfig(Section):
    name: str = "taylor_green"                      # a field of taichi_sph.advect.velocity.FIELDS (checked at run start)
    amplitude: float = 1.0                          # U
    reverse_at: Optional[float] = Field(50.0, gt=0.0)   # the velocity changes sign after this time; null: never
    centre: Optional[list[float]] = None            # solid_rotation, disc_stream: the centre (default: the domain's)
    radius: Optional[float] = Field(None, gt=0.0)   # disc_stream: the disc's radius (default: the domain's)


class ReferenceRunConfig(Section):
    integrator: Literal["rk4", "dopri5", "rkc"] = "rk4"   # the reference run's integrator (same cloud, same t_end)
    dt: AutoOrPositive = "auto"                     # its step (rk4/rkc fixed; dopri5 first step); auto: dt auto / 10
    tol: float = Field(1e-9, gt=0.0)                # its tolerance (adaptive), in units of dx


class AdvectConfig(Section):
    velocity: VelocityConfig = Field(default_factory=VelocityConfig)   # the prescribed velocity field v(x, t)
    t_end: float = Field(100.0, gt=0.0)             # the final time
    gamma: float = Field(0.0, ge=0.0)               # ALE coefficient of eq. 24
    gradient: Gradient = "class"                    # the dual gradient in c = gamma grad*1
    integrator: Literal["rk4", "dopri5", "rkc"] = "rk4"   # rk4 fixed step; dopri5 adaptive 5(4); rkc stabilised (stiff)
    dt: AutoOrPositive = "auto"                     # auto: from the CFL and ALE stability bounds; rk4/rkc: fixed step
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
    max_steps: Count = Field(50_000_000, ge=1)      # steps (accepted + rejected) before giving up; a fixed dt with
    #                                                 more than this many steps to t_end is refused before the run
    reference: Optional[ReferenceRunConfig] = None  # a small-step run of the same cloud: position_error at t_end
    checkpoint_every: Optional[float] = Field(None, gt=0.0)   # time between checkpoints (--resume); null: none

    @field_validator("average_window")
    @classmethod
    def _window(cls, v):
        if not 0.0 <= v[0] < v[1] <= 1.0:
            raise ValueError("expected [a, b] with 0 <= a < b <= 1 (fractions of t_end)")
        return v

    @property
    def sampled_gradients(self) -> list[str]:
        """The gradients whose Stokes default the advection samples: ``gradient`` first, then ``stokes_gradients``."""
        return [self.gradient] + [g for g in self.stokes_gradients if g != self.gradient]


class OutputsConfig(Section):
    image: bool = True     # PNG of the cloud coloured by the Stokes default (and each stage's images)
    plots: bool = True     # plots/*.png (histories, series, studies)
    frames: bool = False   # frames/*.png of an advection
    gif: bool = False      # an animated GIF of the frames
    fields: bool = False   # fields.npz: positions and per-node results (after an advection the stages' arrays
    #                        belong to x_initial; docs/conventions.md §8)
    vtk: bool = False      # cloud.vtu (meshio): final positions, fixed flags, volumes, the Stokes default there
    #                        and the saved per-node fields computed there; after an advection its displacement,
    #                        and cloud_initial.vtu with the earlier fields (docs/conventions.md §8)


class FitConfig(Section):
    name: str                                       # what is fitted, e.g. "order"
    y: str                                          # dotted path in each run's metrics, e.g. diffusion.error_l2
    x: Union[str, Annotated[list[str], Field(min_length=1)]]   # one or several dotted paths (log y = sum_k a_k
    #                                                 log x_k + c)
    by: list[str] = Field(default_factory=list)     # sweep keys that split the runs into groups
