"""``taichi-sph diagnose FILE``: any cloud in, its Stokes default out (docs/domains.md, "Diagnosing a cloud").

A file without fixed flags has no boundary layers, so the supports of the nodes near its edge are
incomplete and their |grad*1| measures the edge, not the cloud. Such nodes (within one support R of a
boundary node) are reported apart: ``interior`` holds the statistics of the others. Boundary nodes are
those whose neighbours within EDGE_RADIUS dx lie on one side: the mean offset to them exceeds EDGE_OFFSET dx.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from taichi_sph.core.layouts import CloudArrays
from taichi_sph.core.readers import ImportedCloud, read_cloud
from taichi_sph.errors import CloudError

EDGE_RADIUS = 4.0    # neighbours within this many dx decide whether a node is on the cloud's edge
EDGE_OFFSET = 0.9    # ... it is when their mean offset exceeds this many dx (a half disc of radius 4 dx: 1.7)


@dataclass
class Diagnosis:
    """The cloud as read, the nodes reported apart (near_edge), and the notes the report shows."""

    arrays: CloudArrays
    near_edge: np.ndarray
    notes: list


def edge_nodes(x: np.ndarray, dx: float) -> np.ndarray:
    """Nodes on the cloud's edge: the mean offset to their neighbours within EDGE_RADIUS dx is large."""
    from scipy.spatial import cKDTree

    tree = cKDTree(x)
    r = EDGE_RADIUS * dx
    pairs = tree.query_pairs(r, output_type="ndarray")
    n, d = x.shape
    offset = np.zeros((n, d))
    count = np.zeros(n)
    if len(pairs):
        diff = x[pairs[:, 1]] - x[pairs[:, 0]]
        np.add.at(offset, pairs[:, 0], diff)
        np.add.at(offset, pairs[:, 1], -diff)
        np.add.at(count, pairs.ravel(), 1)
    mean = np.linalg.norm(offset, axis=1) / np.maximum(count, 1)
    return (mean > EDGE_OFFSET * dx) | (count == 0)


def prepare(path, dim: int | None, support_radius_factor: float, h_factor: float | None, h: float | None) -> Diagnosis:
    """Read the file and decide volumes, fixed flags and the nodes reported apart.

    ``support_radius_factor`` is the kernel's kappa (R = kappa h).
    """
    c: ImportedCloud = read_cloud(path, dim)
    notes = list(c.notes)
    n, d = c.x.shape
    lo, hi = c.x.min(axis=0), c.x.max(axis=0)
    domain = c.domain if c.domain is not None else np.array([lo, hi])
    if c.volume is None:
        box = float(np.prod(hi - lo))
        if not box > 0:
            raise CloudError(f"cloud.path: {path}: the nodes span no {d}D box; cannot give them volumes")
        volume = np.full(n, box / n)
        notes.append(f"no volumes in the file: V = |bounding box| / N = {box / n:.4g}")
    else:
        volume = np.asarray(c.volume, float)
    if c.fixed is None:
        fixed = np.zeros(n, bool)
        notes.append("no fixed flags: every node moves; nodes within one support of the cloud's edge reported apart")
    else:
        fixed = c.fixed
    arrays = CloudArrays(x=c.x, volume=volume, fixed=fixed, domain=domain, layout="file",
                         meta={"path": str(path), "format": c.format})
    dx = arrays.dx
    hh = h if h is not None else (h_factor or 1.2) * dx
    if c.fixed is None:
        from scipy.spatial import cKDTree

        edge = edge_nodes(c.x, dx)
        near = np.zeros(n, bool)
        if edge.any():
            dist, _ = cKDTree(c.x[edge]).query(c.x)
            near = dist < support_radius_factor * hh
    else:
        near = np.zeros(n, bool)
    return Diagnosis(arrays=arrays, near_edge=near, notes=notes)
