"""``taichi-sph diagnose FILE``: any cloud in, its Stokes default out (docs/domains.md, "`taichi-sph diagnose`").

A file without fixed flags has no boundary layers, so the supports of the nodes near its edge are
incomplete and their |grad*1| measures the edge, not the cloud. Such nodes (within one support R of a
boundary node) are reported apart: ``interior`` holds the statistics of the others. Boundary nodes are
those whose neighbours within EDGE_RADIUS dx lie on one side: the mean offset to them exceeds EDGE_OFFSET dx.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from taichi_sph.config import KernelConfig, StokesConfig
from taichi_sph.core.layouts import CloudArrays, check_cloud, check_scale
from taichi_sph.core.readers import AUTO, ImportedCloud, read_cloud
from taichi_sph.errors import CloudError
from taichi_sph.files import not_a_file

EDGE_RADIUS = 4.0    # neighbours within this many dx decide whether a node is on the cloud's edge
EDGE_OFFSET = 0.9    # ... it is when their mean offset exceeds this many dx (a half disc of radius 4 dx: 1.7)

KERNEL, STOKES = KernelConfig(), StokesConfig()   # the scene's defaults, which diagnose's are


@dataclass
class Diagnosis:
    """The cloud as read, the nodes reported apart (near_edge), and the notes the report shows."""

    arrays: CloudArrays
    near_edge: np.ndarray
    notes: list


EDGE_CHUNK = 8192    # nodes whose pairs the edge search holds at once (about 270 a node in 3D: 50 MB)


def edge_nodes(x: np.ndarray, dx: float) -> np.ndarray:
    """Nodes on the cloud's edge: the mean offset to their neighbours within EDGE_RADIUS dx is large. Searched
    EDGE_CHUNK nodes at a time, so memory does not grow with the pairs of the whole cloud (8 kB a node in 3D)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(x)
    r = EDGE_RADIUS * dx
    n, d = x.shape
    mean = np.zeros(n)
    count = np.zeros(n, np.int64)
    for lo in range(0, n, EDGE_CHUNK):
        part = x[lo:lo + EDGE_CHUNK]
        m = len(part)
        pairs = cKDTree(part).sparse_distance_matrix(tree, r, output_type="ndarray")   # i in part, j in x
        i, j = pairs["i"], pairs["j"]
        count[lo:lo + m] = np.bincount(i, minlength=m) - 1   # less the node itself (distance 0)
        offset = np.stack([np.bincount(i, weights=x[j, a], minlength=m) for a in range(d)], axis=1)
        offset -= (count[lo:lo + m] + 1)[:, None] * part    # sum over neighbours of x_j - x_i
        mean[lo:lo + m] = np.linalg.norm(offset, axis=1) / np.maximum(count[lo:lo + m], 1)
    return (mean > EDGE_OFFSET * dx) | (count == 0)


def prepare(path, dim: int | None, support_radius_factor: float, h_factor: float | None, h: float | None) -> Diagnosis:
    """Read the file and decide volumes, fixed flags and the nodes reported apart.

    ``support_radius_factor`` is the kernel's kappa (R = kappa h).
    """
    from taichi_sph.app.budget import check_diagnose

    c: ImportedCloud = read_cloud(path, dim)
    notes = list(c.notes)
    n, d = c.x.shape
    check_diagnose(n, d, str(path))   # before the edge search and Taichi's arrays
    lo, hi = c.x.min(axis=0), c.x.max(axis=0)
    domain = c.domain if c.domain is not None else np.array([lo, hi])
    if c.domain is None and c.format == "npz" and lo.min() >= 0 and hi.max() <= 1:   # as a run reads it: the unit box
        domain = np.array([np.zeros(d), np.ones(d)])
    check_scale(domain, n, "cloud")   # before a volume |box| / N underflows (to 0 once Taichi flushes denormals)
    if c.volume is None:
        box = float(np.prod(hi - lo))
        if not box > 0:
            raise CloudError(f"cloud.path: {path}: the nodes span no {d}D box; cannot give them volumes")
        volume = np.full(n, box / n)
        notes.append(f"no volumes in the file: V = |bounding box| / N = {box / n:.4g}")
    else:
        volume = np.asarray(c.volume, float)
    flagged = c.fixed is not None and bool(c.fixed.any())   # a column of zeros says no more than none
    if not flagged:
        fixed = np.zeros(n, bool)
        notes.append(("no fixed flags" if c.fixed is None else "a fixed column with no fixed node")
                     + ": every node moves; nodes within one support of the cloud's edge reported apart")
    else:
        fixed = c.fixed
    arrays = CloudArrays(x=c.x, volume=volume, fixed=fixed, domain=domain, layout="file",
                         meta={"path": str(path), "format": c.format})
    check_cloud(arrays)   # finite positions and positive volumes before dx is taken from them
    dx = arrays.dx
    hh = h if h is not None else (h_factor or KERNEL.h_factor) * dx
    if not flagged:
        from scipy.spatial import cKDTree

        edge = edge_nodes(c.x, dx)
        near = np.zeros(n, bool)
        if edge.any():   # bounded by R: an unbounded query seeks a nearest edge node for every far node
            reach = support_radius_factor * hh
            dist, _ = cKDTree(c.x[edge]).query(c.x, distance_upper_bound=reach)
            near = dist < reach
    else:
        near = np.zeros(n, bool)
    return Diagnosis(arrays=arrays, near_edge=near, notes=notes)


# --------------------------------------------------------------------------------------------- the command

MID_SLICE_DX = 0.5   # 3D maps show the nodes within this many dx of the slice planes


def _stats(s: np.ndarray) -> dict:
    """:func:`norm_stats` of the values ``s`` and their count; None for none."""
    from taichi_sph.core.device import norm_stats

    if len(s) == 0:
        return {"mean": None, "rms": None, "max": None, "n": 0}
    return dict(norm_stats(s.sum(), np.dot(s, s), s.max(), len(s)), n=int(len(s)))


def _support(kernel: str) -> float:
    """The kernel's kappa (R = kappa h)."""
    from taichi_sph.core.kernels import SUPPORT

    return SUPPORT[kernel]


def diagnose(path, folder, kernel: str = KERNEL.name, h_factor: float | None = None, h: float | None = None,
             gradients: tuple = tuple(STOKES.gradients), prepared: Diagnosis | None = None, vtk: bool = True) -> dict:
    """Stokes default of every gradient over all moving nodes and over the interior (not near_edge); writes
    folder/metrics.json, stokes_map.png (2D; slices z = mid, y = mid in 3D) and, with ``vtk``, cloud.vtu. Taichi
    must be initialised; ``prepared``: :func:`prepare`'s result for these settings, when the file was read already
    (a file whose z column is all zero is a 2D cloud)."""
    from taichi_sph.app.output import write_json, write_vtk
    from taichi_sph.core.cloud import Cloud, Keys
    from taichi_sph.operators.gradients import Operators, smooth_part

    d = prepared if prepared is not None else prepare(path, AUTO, _support(kernel), h_factor, h)
    a = d.arrays
    keys = Keys(h="--h", h_factor="--h-factor",
                singular_b="Use a larger --h-factor (or --h), or --gradient class,r0")   # its options' words
    cloud = Cloud(a, kernel=kernel, h=h, h_factor=h_factor or KERNEL.h_factor, checked=True, keys=keys)
    cloud.rebuild()
    ops = Operators(cloud)
    moving = ~a.fixed
    interior = moving & ~d.near_edge
    result, norms = {}, {}
    for g in gradients:
        vec = ops.stokes_default(g)   # SingularBError (exit 2) names a node without a B^-1
        s = np.linalg.norm(vec, axis=1)
        norms[f"stokes_{g}"] = s
        result[g] = {"all": dict(_stats(s[moving]), smooth=smooth_part(vec, a.x, moving, a.domain)),
                     "interior": dict(_stats(s[interior]),
                                      smooth=smooth_part(vec, a.x, interior, a.domain) if interior.any() else None)}
    metrics = {"name": f"diagnose {Path(path).name}", "status": "ok", "file": str(path), "format": a.meta["format"],
               "notes": d.notes, "cloud": {"dim": cloud.dim, "n_total": cloud.n, "n_moving": int(moving.sum()),
                                           "n_fixed": int(a.fixed.sum()), "n_near_edge": int(d.near_edge.sum()),
                                           "dx": cloud.dx, "h": cloud.h, "kernel": kernel},
               "stokes": result}
    folder = Path(folder)
    write_json(folder / "metrics.json", metrics)
    if vtk:
        write_vtk(folder, a.x, a.fixed, a.volume, extra=dict(norms, near_edge=d.near_edge.astype(np.int8)))
    _plot(a, d.near_edge, norms, result, folder / "stokes_map.png", Path(path).name, cloud.dx)
    return metrics


def _plot(a: CloudArrays, near: np.ndarray, norms: dict, result: dict, out: Path, name: str, dx: float) -> None:
    from taichi_sph.viz.render import plain, plot_cloud_panels

    grey = a.fixed | near
    title = f"{plain(name)}: |grad*1| (grey x: fixed or within one support of the edge)"
    if a.dim == 2:
        panels = [(f"{k[7:]}: interior mean {result[k[7:]]['interior']['mean'] or 0:.3g}", v, "|grad*1|")
                  for k, v in norms.items()]
        plot_cloud_panels(a.x, grey, panels, out, suptitle=title)
        return
    import matplotlib.pyplot as plt

    from taichi_sph.viz.render import draw_cloud, save_figure

    mid = 0.5 * (a.x.min(axis=0) + a.x.max(axis=0))
    fig, axes = plt.subplots(2, len(norms), figsize=(5.2 * len(norms), 9.0), squeeze=False)
    for row, (axis, keep) in enumerate(((2, [0, 1]), (1, [0, 2]))):   # slices z = mid and y = mid
        sl = np.abs(a.x[:, axis] - mid[axis]) <= MID_SLICE_DX * dx
        for ax, (k, v) in zip(axes[row], norms.items()):
            draw_cloud(ax, fig, a.x[sl][:, keep], grey[sl], v[sl], f"{k[7:]}: slice {'xyz'[axis]} = {mid[axis]:.3g}",
                       label="|grad*1|")
            ax.set_ylabel("xyz"[keep[1]])
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, out)


def format_table(metrics: dict) -> str:
    """The Stokes default per gradient as a text table (all moving nodes, and the interior apart)."""
    rows = [f"{'gradient':<9} {'nodes':<9} {'n':>8} {'mean':>11} {'rms':>11} {'max':>11} {'smooth':>11}"]
    for g, parts in metrics["stokes"].items():
        for which, s in parts.items():
            vals = " ".join(f"{s[k]:>11.4g}" if s.get(k) is not None else f"{'-':>11}"
                            for k in ("mean", "rms", "max", "smooth"))
            rows.append(f"{g:<9} {which:<9} {s['n']:>8} {vals}")
    return "\n".join(rows)


def run(path, out=None, kernel: str = KERNEL.name, h_factor: float | None = None, h: float | None = None,
        gradients: tuple = tuple(STOKES.gradients), arch: str | None = None, precision: str | None = None,
        force: bool = False, quiet: bool = False, vtk: bool = True) -> dict:
    """``taichi-sph diagnose``: :func:`diagnose` into a run folder (default outputs/diagnose_<stem>/), under the
    ownership rules of ``run`` (a staging folder committed at the end; the cloud file is never replaced)."""
    import os

    from taichi_sph import runtime
    from taichi_sph.app import ownership
    from taichi_sph.app.output import RunFolder
    from taichi_sph.app.runner import terminate_raises
    from taichi_sph.errors import SceneError

    path = Path(path)
    if (why := not_a_file(path)) is not None:
        raise CloudError(f"diagnose: {why}")
    # --out read as run reads it (ownership.absolute: D/link/.. as the OS reads it)
    dest = ownership.absolute(out if out is not None else Path("outputs") / f"diagnose_{path.stem}")
    protected = ownership.protected_paths() + [(Path(os.path.abspath(path)), "the cloud file")]
    words = ownership.OutWords(out="--out", other="another --out")   # diagnose has no scene, so no name:
    ownership.check_target(dest, protected, force, words)   # before the lock: --out / is refused by name
    with terminate_raises(), ownership.target_lock(dest, words=words):
        folder = RunFolder(dest, protected, force=force, words=words)
        try:
            prepared = prepare(path, AUTO, _support(kernel), h_factor, h)   # a bad file refused before Taichi starts
            try:
                runtime.init(arch=arch or "auto", precision=precision or "f64", seed=0, quiet=quiet)
            except (RuntimeError, ValueError) as exc:
                raise SceneError(f"--arch: {exc}") from None
            metrics = diagnose(path, folder.path, kernel, h_factor, h, gradients, prepared, vtk=vtk)
            folder.commit()
        except SceneError:
            folder.discard()
            raise
        except BaseException:   # SIGTERM, Ctrl-C, a failure: nothing to resume, so no staging folder that looks whole
            folder.discard()
            raise
    metrics["folder"] = str(dest)
    return metrics
