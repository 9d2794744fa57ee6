"""Budgets before work: the memory a scene will need and the steps a fixed dt will take, estimated from the
scene alone (no Taichi, so ``validate`` runs the same checks) and refused with exit 2 when over budget.

The estimate is a sum of terms: the cloud (nodes including boundary layers, operator arrays, and the cloud's
neighbour table where a stage builds it: diffusion, :func:`table_columns`; relax builds a skin list) and one term
per stage (:data:`STAGE_TERMS`; a new stage that allocates much adds its own). It is an upper estimate on
uniform clouds: clustered clouds may need more, and the run checks again as it goes.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

from taichi_sph.config import KERNEL_SUPPORT, MAX_NEIGHBOUR_BYTES, MAX_NEIGHBOURS, choose_method
from taichi_sph.errors import BudgetError

GIB = 2**30
# Python, NumPy, Taichi: fitted to measured peaks (docs/bad_input.md "Budgets"): 0.19-0.20 GiB for a cloud alone at 1e4
BASE_BYTES = 0.25 * GIB
STAGE_BYTES = 0.05 * GIB   # a stage's compiled kernels and imports: peaks 0.03-0.07 GiB above its per-node fit at 1e5
MAX_NODES = 10**15    # interior nodes beyond any machine (about a petabyte at 1 kB a node): refused before counting
MAX_H_RATIO = 1e6     # h beyond this many dx: a node's neighbours are more than can be counted or stored
MIN_H_RATIO = 0.01    # h below this many dx: nearly every node is alone in its support (run refuses them all)


@dataclass(frozen=True)
class Size:
    """What the terms are computed from."""

    dim: int
    n_interior: int
    n_total: int
    neighbours: float   # expected neighbours per node (uniform cloud)
    reach: float = 0.0  # the support R in node spacings dx
    sides: tuple = ()   # the domain's (bounding) box sides in dx: none for a file cloud without a domain


@dataclass
class Estimate:
    terms: dict[str, float] = field(default_factory=dict)   # name -> bytes

    @property
    def total(self) -> float:
        return BASE_BYTES + sum(self.terms.values())

    def summary(self) -> str:
        parts = ", ".join(f"{k} {v / GIB:.2g}" for k, v in self.terms.items() if v >= 0.01 * GIB)
        return f"about {self.total / GIB:.2g} GiB" + (f" ({parts} GiB)" if parts else "")


def _ball(dim: int, r: float) -> float:
    return math.pi * r * r if dim == 2 else 4.0 / 3.0 * math.pi * r**3


def _check_h(scene, dx: float | None, prefix: str = "") -> None:
    """Refuse h more than MAX_H_RATIO or less than MIN_H_RATIO node spacings, or beyond float32's range in an f32 run
    (dx None: a file cloud without a domain, h_factor alone)."""
    from taichi_sph.core.layouts import check_precision

    k = scene.kernel
    if dx is None or k.h is None:
        h, ratio, key = (k.h_factor * dx if dx is not None else None), k.h_factor, "kernel.h_factor"
    else:
        h, ratio, key = k.h, k.h / dx, "kernel.h"
    if ratio < MIN_H_RATIO:
        what = f"h = {h:.3g} is {ratio:.3g} times the node spacing dx = {dx:.3g}" if dx is not None else \
            f"h = {ratio:.3g} dx"
        raise BudgetError(f"{prefix}{key}: {what}, less than {MIN_H_RATIO:g}: nearly every node would be alone in its "
                          "support; expected h of a few dx (kernel.h_factor about 1 to 3)")
    if ratio <= MAX_H_RATIO:
        if h is not None:
            check_precision(h, scene.dim, scene.runtime.precision, key)
        return
    times = f"{ratio:.3g} times" if math.isfinite(ratio) else "more than 1e308 times"
    what = f"h = {h:.3g} is {times} the node spacing dx = {dx:.3g}" if dx is not None else \
        f"h = {ratio:.3g} dx"
    raise BudgetError(f"{prefix}{key}: {what}, more than {MAX_H_RATIO:g}: each node would have more neighbours "
                      "than can be counted or stored; expected h of a few dx (kernel.h_factor about 1 to 3)")


def size_of(scene, prefix: str = "") -> Size:
    """Node counts and neighbours per node of the scene's cloud, without building it; refuses a domain float64
    cannot carry (:func:`~taichi_sph.core.layouts.check_scale`) and h beyond MAX_H_RATIO dx first."""
    import numpy as np

    from taichi_sph.core.build import domain_box
    from taichi_sph.core.layouts import auto_layers, check_scale, lattice

    c, d = scene.cloud, scene.dim
    kappa = KERNEL_SUPPORT[scene.kernel.name]
    if c.layout == "file":
        from taichi_sph.core.readers import cloud_file_counts

        n_total, n_moving, spacing = cloud_file_counts(c.path)
        dx = check_scale(domain_box(c.domain, d), n_total, f"{prefix}cloud.domain") if c.domain is not None else None
        if dx is None and math.isfinite(spacing) and spacing > 0:   # the file's own spacing, as the run takes it
            dx = spacing
        _check_h(scene, dx, prefix)
        reach = kappa * scene.kernel.h_factor   # R / dx, h = h_factor dx
        if scene.kernel.h is not None and dx is not None:
            reach = kappa * scene.kernel.h / dx   # h / dx: the volume's product may underflow
        return Size(d, n_moving, n_total, _ball(d, reach), reach)   # the diffusion's unknowns: the moving nodes
    n = c.n_interior
    if n > MAX_NODES:
        shown = f"{float(n):.3g}" if n < 10**300 else f"10^{len(str(n)) - 1}"
        raise BudgetError(f"{prefix}cloud.n: {shown} interior nodes are more than {MAX_NODES:.0e}, beyond the memory "
                          "of any machine (about 1 kB a node); use fewer nodes")
    dom = domain_box(c.domain, d)   # a non-box domain: its bounding box (an upper bound)
    check_scale(dom, n, f"{prefix}cloud.domain")
    m, dxa = lattice(dom, n)
    n_int = math.prod(int(v) for v in m) if c.layout == "cartesian" else n   # Python ints: no int64 wrap
    dx = float((np.prod(dom[1] - dom[0]) / n_int) ** (1.0 / d))
    _check_h(scene, dx, prefix)
    h = scene.kernel.h if scene.kernel.h is not None else scene.kernel.h_factor * dx
    if c.layout == "cartesian" and kappa * h <= float(dxa.max()):
        a = int(np.argmax(dxa))   # a box thinner than dx/2: one cell across it, the others wider than dx
        key = "kernel.h" if scene.kernel.h is not None else "kernel.h_factor"
        raise BudgetError(f"{prefix}{key}: the support R = {kappa * h:.3g} does not reach the next node along axis "
                          f"{'xyz'[a]}: the lattice's cells there are {float(dxa[a]):.3g} wide ({list(map(int, m))} "
                          f"cells; h is taken from dx = (|box| / n)^(1/d) = {dx:.3g}, which the thin box makes small), "
                          "so every node would see only its neighbours across the box; expected a larger h, a thicker "
                          "box, or fewer nodes")
    layers = c.boundary_layers
    if layers == "auto":
        layers = auto_layers(kappa, h, float(dxa.max()), scene.gradients_used())
    n_total = n_int + math.prod(int(v) + 2 * layers for v in m) - math.prod(int(v) for v in m)
    sides = tuple(float(v) for v in (dom[1] - dom[0]) / dx)
    return Size(d, n_int, n_total, _ball(d, kappa * h / dx), kappa * h / dx, sides)


# bytes per node of the cloud's arrays (positions, volumes, flags, the cell list's sorted copies: no neighbour
# table), fitted to measured peaks of runs that build none (docs/bad_input.md "Budgets"): the cloud alone and stokes,
# 2D 184 B a node (h = 1.2 and 3 dx alike), 3D 230; NODE_REALS_PER_DIM reals a dimension of them are floats that an
# f32 run halves (2D 1e6 f32: 38 B a node less)
NODE_BYTES_PER_DIM, NODE_BYTES, NODE_REALS_PER_DIM = 50, 110, 3
R1_MATRICES = 2   # r1's B matrices and their walk's copy (prepare makes them for any stage that uses r1), d x d reals


def real_bytes(scene) -> int:
    """Bytes of one real of the device's arrays: 4 in an f32 run, else 8."""
    return 4 if scene.runtime.precision == "f32" else 8


def _cloud(scene, s: Size) -> dict:
    real = real_bytes(scene)
    per_node = NODE_BYTES_PER_DIM * s.dim + NODE_BYTES - NODE_REALS_PER_DIM * s.dim * (8 - real)
    if "r1" in scene.gradients_used():
        per_node += R1_MATRICES * s.dim * s.dim * real
    out = {"nodes": s.n_total * per_node}
    if "diffusion" in table_columns(scene, s):   # the cloud's table (core.cloud.Cloud.nbr): the Laplacians' only
        out["neighbour table"] = s.n_total * cloud_columns(s) * 4
    return out


# relax: the skin list (int32, table_columns' relax columns) and RELAX_ARRAYS float64 vectors a node, times
# RELAX_SCALE, plus r1's B matrices (RELAX_R1_MATRICES dim x dim float64 a node); the cloud's own table is not
# built (core.grid.SkinList is sized by Cloud.table_width); fitted to measured
# peaks (docs/bad_input.md "Budgets"): 2D 460 B a node above the cloud alone (class), 620 (r1), 3D 940 (class) at
# h = 1.2 dx; 2D 1e6 at h = 3 dx 1.85 GiB above it (class), 3D 1e5 1.46
RELAX_ARRAYS, RELAX_SCALE, RELAX_R1_MATRICES = 12, 1.5, 6
# ... and for FIRE on an active set (method active, and auto where config.choose_method picks it) its sets, marks and
# partial rebuilds, bytes a node in f64: 2D 1e6 peaked 250 B a node above FIRE (0.98 against 0.74 GiB, 2026-12-25),
# 3e5 the same; the lattice start's placement 0.02 GiB more at 1e6; f32 0.86 GiB
ACTIVE_BYTES = 320


def _relax(scene, cfg, s: Size) -> dict:
    per_node = RELAX_SCALE * (table_columns(scene, s)["relax"] * 4 + s.dim * 8 * RELAX_ARRAYS)
    if cfg.gradient == "r1":
        per_node += RELAX_R1_MATRICES * s.dim * s.dim * 8
    if choose_method(cfg, s.n_interior, s.dim) == "active":   # as a CPU run chooses (a GPU's auto runs FIRE)
        per_node += ACTIVE_BYTES * (1 + real_bytes(scene) / 8) / 2   # about half of them reals
    return {"relax": STAGE_BYTES + s.n_total * per_node}


# stokes: this many float64 vectors a node and gradient (r1's B matrices are the cloud's), fitted to measured peaks
# (docs/bad_input.md "Budgets"): class, r0 and r1 together 116 B a node above the cloud alone in 2D, 270-320 in 3D
STOKES_ARRAYS = 2


def _stokes(scene, cfg, s: Size) -> dict:
    return {"stokes": STAGE_BYTES + s.n_total * s.dim * 8 * STOKES_ARRAYS * len(cfg.gradients)}


# SuperLU's factors hold about this many times the matrix's nonzeros, times log2(N) in 2D and N^(1/3) in 3D (nested
# dissection's fill; fitted to measured peaks, docs/bad_input.md "Budgets"): 2D 1e5 2.27 GiB in all, 3D 1e4 0.955
DIRECT_FILL = {2: 1.6, 3: 0.65}
DIRECT_FILL_UNSYMMETRIC = 1.95   # ... and this many times more for the strong Laplacian's LU (2D 1e5: 4.28 GiB in all)


# the sparse matrices: bytes a row (vectors) and a nonzero (assembly, the CSR copies, the Dirichlet elimination and
# the AMG hierarchy, whose coarse levels fill in with the stencil) per dimension and Laplacian; fitted to measured
# peaks at h = 1.2 and 3 dx (docs/bad_input.md "Budgets"): above the cloud alone, weak 2D 1e5 at 3 dx 25 B a
# nonzero (414 a row), 3D 1e4 at 3 dx 25 (3339 a row); fatehi_manzari 2D 3e5 at 3 dx 55; strong 2D 1e5 at 3 dx 58
SPARSE_ROW_BYTES = 100
SPARSE_NNZ_BYTES = {2: {"weak": 23, "fatehi_manzari": 58, "strong": 62},
                    3: {"weak": 26, "fatehi_manzari": 54, "strong": 64}}


def _pairs(s: Size, r: float) -> float:
    """Expected nodes within r dx of an interior node, itself apart, on a uniform cloud of the box ``s.sides``: the
    ball's volume less what lies beyond the box, the mean over the box of |B(x, r) ∩ box| (the integral of
    prod_i (1 - |z_i| / L_i) over the ball); the whole ball where r exceeds a side or no box is known."""
    if not s.sides or r >= min(s.sides):
        return _ball(s.dim, r)
    inv = [1.0 / side for side in s.sides]
    if s.dim == 2:
        return math.pi * r**2 - 4.0 / 3.0 * r**3 * sum(inv) + 0.5 * r**4 * inv[0] * inv[1]
    pair = inv[0] * inv[1] + inv[0] * inv[2] + inv[1] * inv[2]
    return (4.0 / 3.0 * math.pi * r**3 - math.pi / 2.0 * r**4 * sum(inv) + 8.0 / 15.0 * r**5 * pair
            - r**6 / 6.0 * inv[0] * inv[1] * inv[2])


def _diffusion(scene, cfg, s: Size) -> dict:
    # nonzeros per row: the weak and strong Laplacians couple neighbours of neighbours (radius 2R), fewer near the
    # box's sides (_pairs: 3D 1e4 at h = 3 dx has 3339 a row, not the ball's 7238); the bytes per row and per nonzero
    # cover assembly, the CSR copies, the Dirichlet elimination and the AMG hierarchy
    from taichi_sph.diffusion.solvers import choose

    wide = cfg.laplacian != "fatehi_manzari"
    per_row = s.neighbours * (2**s.dim if wide else 1) + 1   # the uniform cloud's: the solver's choice and SuperLU
    nnz = s.n_interior * per_row
    coupled = min(_pairs(s, s.reach * (2 if wide else 1)), s.neighbours * (2**s.dim if wide else 1))
    stored = s.n_interior * (min(coupled, s.n_interior) + 1)
    out = {"sparse matrices": STAGE_BYTES + s.n_interior * SPARSE_ROW_BYTES
           + stored * SPARSE_NNZ_BYTES[s.dim][cfg.laplacian]}
    if choose(s.n_interior, cfg.laplacian != "strong", cfg.solver, int(min(nnz, 2**62)), s.dim) == "direct":
        growth = math.log2(max(s.n_interior, 2)) if s.dim == 2 else s.n_interior ** (1.0 / 3.0)
        fill = DIRECT_FILL[s.dim] * growth * (DIRECT_FILL_UNSYMMETRIC if cfg.laplacian == "strong" else 1.0)
        out["direct factorisation"] = nnz * fill * 12   # a value and an index per entry
    return out


# advect: the stepper's stages, the ALE velocity and the rebuilt cloud, this many vectors of reals a node (an f32
# run's at half: 2D 1e6 rk4 peaked at 0.513 GiB in f32, 0.795 in f64); fitted to measured peaks (docs/bad_input.md
# "Budgets"): rk4 2D 390 B a node above the cloud alone; dopri5 (7 stages) 103 B a node more at 1e6 (0.889 GiB
# against rk4's 0.793), rkc 3e5 below rk4
ADVECT_ARRAYS = {"rk4": 30, "rkc": 30, "dopri5": 37}
# a GIF frame kept in memory (360 x 360 RGBA) and the copies imageio makes when it writes them: 601 frames peaked
# at 1.0 GB, 0.7 GB above the run without them (docs/bad_input.md "Budgets")
FRAME_BYTES = 3 * 360 * 360 * 4


def _advect(scene, cfg, s: Size) -> dict:
    steppers = [cfg.integrator] + ([cfg.reference.integrator] if cfg.reference is not None else [])   # one at a time
    real = real_bytes(scene)
    out = {"advect": STAGE_BYTES + s.n_total * s.dim * real * max(ADVECT_ARRAYS[k] for k in steppers)}
    samples = cfg.t_end / cfg.stokes_every + 1   # rows [t, mean, max, rms] of Python floats, per gradient
    out["stokes samples"] = samples * (1 + len(cfg.stokes_gradients)) * 4 * 40
    if cfg.frames_every > 0 and scene.outputs.gif:
        ratio = cfg.t_end / cfg.frames_every   # may overflow to inf: refused by check_memory
        frames = float(math.floor(ratio) + 1) if math.isfinite(ratio) else math.inf   # a float: may overflow too
        out["frames"] = frames * FRAME_BYTES   # the GIF's frames are kept in memory until it is written
    return out


# the key that drives each term, and what to do about it (the refusal names the largest term's key; term_key)
TERM_KEYS = {
    "nodes": ("cloud.n", "use fewer nodes"),
    "direct factorisation": ("diffusion.solver", "use solver: cg (gmres for the strong Laplacian) at this size"),
    "neighbour table": ("kernel.h_factor", "use a smaller smoothing length (h of a few dx) or fewer nodes"),
    "frames": ("advect.frames_every", "keep fewer frames (a larger frames_every) or turn outputs.gif off"),
    "stokes samples": ("advect.stokes_every", "sample the Stokes default less often (a larger stokes_every)"),
    "sparse matrices": ("cloud.n", "use fewer nodes or a smaller kernel.h_factor: the diffusion stage's sparse "
                        "matrices grow with the nodes times their neighbours"),
    "relax": ("cloud.n", "use fewer nodes: the relax stage's skin list and step arrays grow with them (a smaller "
              "relax.skin shrinks the list)"),
    "stokes": ("cloud.n", "use fewer nodes"),
    "advect": ("cloud.n", "use fewer nodes: the advection's stepper arrays grow with them"),
    "domain mesh": ("cloud.domain.mesh.path", "use a mesh of fewer triangles (decimate it: a node spacing or two "
                    "per triangle edge is enough, e.g. trimesh's simplify_quadric_decimation)"),
}


TYPICAL_H = 3.0   # h up to this many dx is a usual smoothing length: a table that large asks for fewer nodes


def term_key(scene, term: str, s: Size) -> tuple[str, str]:
    """(key, fix) of the refusal whose largest term is ``term``: the key a user changes to shrink it."""
    key, fix = TERM_KEYS.get(term, TERM_KEYS["nodes"])
    wide = s.neighbours > _ball(s.dim, KERNEL_SUPPORT[scene.kernel.name] * TYPICAL_H)
    if term == "neighbour table" and not wide:
        key, fix = "cloud.n", "use fewer nodes (the neighbour table holds each node's neighbours)"
    elif wide and term in ("neighbour table", "relax", "sparse matrices", "nodes", "stokes", "advect"):
        # an h of many dx: every per-node term grows with its neighbours (and auto layers with h), not with n
        key, fix = TERM_KEYS["neighbour table"]
    if key == TERM_KEYS["neighbour table"][0]:
        key = "kernel.h" if scene.kernel.h is not None else "kernel.h_factor"
    if term == "sparse matrices" and scene.diffusion is not None and scene.diffusion.laplacian != "fatehi_manzari":
        fm = _diffusion(scene, scene.diffusion.model_copy(update={"laplacian": "fatehi_manzari"}), s)
        ratio = _diffusion(scene, scene.diffusion, s)[term] / fm[term]
        fix += (f" (of neighbours: the {scene.diffusion.laplacian} Laplacian couples nodes 2R apart; laplacian: "
                f"fatehi_manzari couples only neighbours, its matrices about {ratio:.2g} times smaller)")
    if key == "cloud.n" and scene.cloud.layout == "file":   # the file sets the nodes
        key, fix = "cloud.path", fix.replace("use fewer nodes", "use a cloud file of fewer nodes", 1)
    if term == "stokes" and scene.stokes is not None and len(scene.stokes.gradients) > 1:
        key, fix = "stokes.gradients", (f"report fewer gradients in one run (each of the {len(scene.stokes.gradients)} "
                                        "holds its own arrays: one run per gradient) or use fewer nodes")
    return key, fix


STAGE_TERMS = {"relax": _relax, "stokes": _stokes, "diffusion": _diffusion, "advect": _advect}


def estimate(scene, prefix: str = "") -> Estimate:
    """The memory estimate of one (non-sweep) scene."""
    s = size_of(scene, prefix)
    est = Estimate(_cloud(scene, s))
    faces = mesh_faces(scene)
    if faces:
        est.terms["domain mesh"] = faces * MESH_FACE_BYTES
    for name in scene.stages():
        est.terms.update(STAGE_TERMS[name](scene, getattr(scene, name), s))
    return est


def available_bytes() -> float:
    """Memory the machine has available now (MemAvailable), or its physical memory."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return float(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (OSError, ValueError):
        return math.inf


def check_steps(scene, prefix: str = "") -> None:
    """A fixed dt (rk4, rkc; also of the reference run) with more steps to t_end than advect.max_steps is refused, and
    so are more checkpoints than that."""
    a = scene.advect
    if a is None:
        return
    if a.checkpoint_every is not None and not a.t_end / a.checkpoint_every <= a.max_steps:
        raise BudgetError(f"{prefix}advect.checkpoint_every: {a.checkpoint_every:g} writes "
                          f"{a.t_end / a.checkpoint_every:.3g} checkpoints to advect.t_end {a.t_end:g}, more than "
                          f"advect.max_steps {a.max_steps:.3g} steps can take; expected a checkpoint every few "
                          "minutes of the run (a larger checkpoint_every)")
    runs = [("advect.dt", a.integrator, a.dt)]
    if a.reference is not None:
        runs.append(("advect.reference.dt", a.reference.integrator, a.reference.dt))
    for key, integrator, dt in runs:
        if dt == "auto" or integrator == "dopri5":   # adaptive steps: estimated during the run
            continue
        steps = a.t_end / dt   # may overflow to inf: still more than max_steps
        if not steps <= a.max_steps:
            raise BudgetError(f"{prefix}{key}: {dt:g} takes {steps:.3g} steps to advect.t_end {a.t_end:g}, more than "
                              f"advect.max_steps {a.max_steps:.3g}; use a larger dt (or auto) or raise "
                              "advect.max_steps")


def cloud_columns(s: Size) -> float:
    """Columns a node of the cloud's neighbour table: 1.5 x its expected neighbours + 8 (core.cloud.Cloud)."""
    return 1.5 * s.neighbours + 8


def table_columns(scene, s: Size) -> dict:
    """{stage: columns a node} of the neighbour tables the scene's stages build: diffusion the cloud's (1.5 x its
    expected neighbours + 8, core.cloud), relax its skin list (those times ((R + skin) / R)^d, + 4, core.grid
    .SkinList, of the skin the method takes: relax.skin_dx, at least 2 max_move for descent on class or r0)."""
    columns = cloud_columns(s)
    out = {"diffusion": columns} if scene.diffusion is not None else {}
    r = scene.relax
    if r is not None and r.threshold is not None:
        skin = max(r.skin_dx, 2.0 * r.max_move if r.method == "descent" and r.gradient != "r1" else 0.0)
        out["relax"] = columns * ((s.reach + skin) / s.reach) ** s.dim + 4
    return out


def check_tables(scene, prefix: str = "") -> None:
    """Refuse an h of more than MAX_NEIGHBOURS expected neighbours (as the cloud does), and a neighbour table larger
    than MAX_NEIGHBOUR_BYTES, whatever the memory: the diffusion stage's (the cloud's, 1.5 x its expected neighbours
    + 8 columns) and the relax stage's skin list (those columns times ((R + skin) / R)^d, + 4: core.grid.SkinList).
    A stokes or advect stage walks the cells and builds none."""
    s = size_of(scene, prefix)
    if s.neighbours > MAX_NEIGHBOURS:
        key = "kernel.h" if scene.kernel.h is not None else "kernel.h_factor"
        raise BudgetError(f"{prefix}{key}: the support R = {s.reach:.3g} dx gives about {s.neighbours:.0f} neighbours "
                          f"per node, more than {MAX_NEIGHBOURS}: the neighbour search would be nearly O(N^2); use a "
                          "smaller smoothing length (h of a few dx)")
    for stage, columns in table_columns(scene, s).items():
        need = s.n_total * columns * 4
        if need > MAX_NEIGHBOUR_BYTES:
            key, fix = term_key(scene, "neighbour table", s)
            raise BudgetError(f"{prefix}{key}: the {stage} stage's neighbour table of {s.n_total} nodes (about "
                              f"{columns:.0f} columns a node) would take {need / GIB:.2g} GiB, more than the "
                              f"{MAX_NEIGHBOUR_BYTES / GIB:g} GiB one table can hold (Taichi indexes an array's "
                              f"elements with 32-bit integers), whatever the memory; {fix}"
                              + (" (or a smaller relax.skin: the list holds the neighbours within R + skin)"
                                 if stage == "relax" else ""))


def check_memory(scene, prefix: str = "", available: float | None = None) -> Estimate:
    """Refuse a scene whose estimate exceeds runtime.memory_limit (GiB) or the available memory, or one of whose
    neighbour tables is too large for one array (:func:`check_tables`, after the memory)."""
    est = estimate(scene, prefix)
    limit = scene.runtime.memory_limit
    budget = limit * GIB if limit is not None else (available if available is not None else available_bytes())
    if not math.isfinite(est.total):   # a term that overflows (frames or samples to t_end): name it, not "inf GiB"
        term = next((k for k, v in est.terms.items() if not math.isfinite(v)), max(est.terms, key=est.terms.get))
        key, fix = term_key(scene, term, size_of(scene, prefix))
        raise BudgetError(f"{prefix}{key}: the {term} of the run are more than float64 can count (its memory "
                          f"estimate overflows); {fix}")
    if limit is not None and not BASE_BYTES + STAGE_BYTES * len(scene.stages()) <= budget:   # no size fits under it
        raise BudgetError(f"{prefix}runtime.memory_limit: {limit:g} GiB is less than Python, NumPy and Taichi take "
                          f"before the first node (about {(BASE_BYTES + STAGE_BYTES * len(scene.stages())) / GIB:.2g} "
                          "GiB with this scene's stages); expected a limit of at least that plus the cloud's share")
    if not est.total <= budget:
        what = f"runtime.memory_limit {limit:g} GiB" if limit is not None else \
            f"the {budget / GIB:.3g} GiB this machine has available (runtime.memory_limit sets a budget)"
        term = max(est.terms, key=lambda k: est.terms[k])
        key, fix = term_key(scene, term, size_of(scene, prefix))
        raise BudgetError(f"{prefix}{key}: the run needs {est.summary()} for {size_of(scene).n_total} nodes, more than "
                          f"{what}; {fix}")
    check_tables(scene, prefix)
    return est


# diagnose: bytes a node above BASE_BYTES, all three gradients, fitted to measured peaks (docs/bad_input.md, the
# row "diagnose of a 3D file" of section 1): 2D 10^6 nodes 548 MB in all, 3D 2e5 323 MB; the file's reading apart
DIAGNOSE_BYTES = 450


def check_diagnose(n: int, dim: int, what: str, available: float | None = None) -> float:
    """Refuse (BudgetError) a diagnosis of ``n`` nodes whose estimate exceeds the available memory; returns it."""
    need = BASE_BYTES + n * DIAGNOSE_BYTES * (1.0 if dim == 2 else 1.2)
    budget = available if available is not None else available_bytes()
    if not need <= budget:
        raise BudgetError(f"{what}: diagnosing its {n} nodes needs about {need / GIB:.3g} GiB, more than the "
                          f"{budget / GIB:.3g} GiB this machine has available; diagnose a part of the cloud (a box "
                          "of it) or use a machine with more memory")
    return need


def check_scene(scene, runs=()) -> Estimate:
    """The static budget checks of a scene, or of each run of a sweep (``runs``: its (params, Scene) pairs,
    ``scene.expand_sweep``); returns the largest estimate."""
    if not scene.sweep:
        check_steps(scene)
        return check_memory(scene)
    worst, available = Estimate(), available_bytes()
    for params, sub in runs:
        label = ", ".join(f"{k}={v}" for k, v in params.items())
        check_steps(sub, f"sweep[{label}]: ")
        est = check_memory(sub, f"sweep[{label}]: ", available)
        worst = est if est.total > worst.total else worst
    return worst


# a mesh domain: bytes a triangle while it is read and checked (trimesh, CGAL's self-intersection test, libigl's
# trees) and kept; fitted to measured peaks (docs/bad_input.md "Budgets"): a 3D run of 2000 nodes in icospheres of
# 2e4 to 1.3e6 triangles peaked at about 1000 B a triangle above the run in a box
MESH_FACE_BYTES = 1100


def mesh_faces(scene) -> int:
    """Triangles of every mesh of ``cloud.domain``, counted from the files (core.meshes.mesh_faces)."""
    from taichi_sph.core.meshes import mesh_faces as faces_of
    from taichi_sph.core.spec_files import domain_files

    return sum(faces_of(path) for kind, path in domain_files(scene.cloud.domain) if kind == "mesh")


def check_meshes(scene, prefix: str = "", available: float | None = None) -> None:
    """Refuse, before any mesh of ``cloud.domain`` is read, meshes whose reading would exceed runtime.memory_limit
    or the available memory (the rest of the run is checked by check_memory, once they have been checked)."""
    faces = mesh_faces(scene)
    need = BASE_BYTES + faces * MESH_FACE_BYTES
    limit = scene.runtime.memory_limit
    budget = limit * GIB if limit is not None else (available if available is not None else available_bytes())
    if faces and not need <= budget:
        what = f"runtime.memory_limit {limit:g} GiB" if limit is not None else \
            f"the {budget / GIB:.3g} GiB this machine has available (runtime.memory_limit sets a budget)"
        key, fix = TERM_KEYS["domain mesh"]
        raise BudgetError(f"{prefix}{key}: reading and checking its {faces} triangles needs about {need / GIB:.2g} "
                          f"GiB, more than {what}; {fix}")
