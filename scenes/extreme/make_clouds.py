"""Generate the small .npz clouds of the extreme-case scenes (scenes/extreme/*.yaml) into scenes/extreme/clouds/.

    python scenes/extreme/make_clouds.py

Each cloud is a 2D Halton cloud of 100 interior nodes with 2 fixed lattice layers (dx = 0.1), changed
in one documented way. Deterministic (fixed seeds); the files are committed (a few kB each) and
tests/test_extreme.py checks that this script reproduces them. NumPy only.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from taichi_sph.core.layouts import CloudArrays, make_cloud  # noqa: E402

UNIT = np.array([[0.0, 0.0], [1.0, 1.0]])
DUPLICATE_OF = 7          # duplicates.npz: a copy of (moving) node 7 appended as the last node
LONELY_NODE = 0           # lonely.npz: node 0 sits alone at the centre of an empty disc
LONELY_CLEAR = 0.3        #   radius of that disc (> the support 2.4 dx = 0.24)
OUTSIDE_NODE = 3          # outside.npz: moving node 3 moved to (1.5, 0.5)
ANTENNA = 4               # collinear.npz / ill_conditioned.npz: 4 fixed nodes on a line far below the cloud
ILL_EPS = 3e-4            # ill_conditioned.npz: their offsets from the line, in units of dx (cond(B^-1) ~ 1e7)
CLUSTER = 1500            # clustered.npz: nodes packed in a disc of radius CLUSTER_RADIUS around (0.3, 0.7)
CLUSTER_RADIUS = 0.01
VOLUME_SPREAD = 0.5       # unequal_volumes.npz: V_i = V (1 + 0.5 u_i), u_i uniform in [-1, 1]


def base(n: int = 100, seed: int = 0) -> CloudArrays:
    """The Halton cloud with its moving nodes first (node k < n is the k-th moving node), then the fixed ones."""
    c = make_cloud("halton", 2, n, UNIT, layers=2, seed=seed)
    order = np.argsort(c.fixed, kind="stable")
    return CloudArrays(x=c.x[order], volume=c.volume[order], fixed=c.fixed[order], domain=c.domain)


def arrays(x, volume, fixed, domain=UNIT) -> dict:
    return {"x": np.asarray(x, float), "volume": np.asarray(volume, float), "fixed": np.asarray(fixed, bool),
            "domain": np.asarray(domain, float)}


def duplicates() -> dict:
    c = base()
    i = DUPLICATE_OF
    return arrays(np.vstack([c.x, c.x[i]]), np.append(c.volume, c.volume[i]), np.append(c.fixed, c.fixed[i]))


def lonely() -> dict:
    c = base()
    centre = np.array([0.5, 0.5])
    keep = np.linalg.norm(c.x - centre, axis=1) > LONELY_CLEAR
    x = np.vstack([centre, c.x[keep]])
    return arrays(x, np.append(c.volume[0], c.volume[keep]), np.append(False, c.fixed[keep]))


def outside() -> dict:
    c = base()
    x = c.x.copy()
    assert not c.fixed[OUTSIDE_NODE]
    x[OUTSIDE_NODE] = [1.5, 0.5]
    return arrays(x, c.volume, c.fixed)


def antenna(eps: float) -> dict:
    """The base cloud plus ANTENNA fixed nodes on y = -0.6 spaced dx, offset by +-eps*dx: collinear when eps = 0."""
    c = base()
    dx = 0.1
    k = np.arange(ANTENNA)
    line = np.column_stack([0.2 + k * dx, -0.6 + eps * dx * (-1.0) ** k])
    return arrays(np.vstack([c.x, line]), np.append(c.volume, np.full(ANTENNA, c.volume[0])),
                  np.append(c.fixed, np.ones(ANTENNA, bool)))


def clustered() -> dict:
    c = base(400, seed=1)
    rng = np.random.default_rng(5)
    rad = CLUSTER_RADIUS * np.sqrt(rng.random(CLUSTER))
    ang = 2 * np.pi * rng.random(CLUSTER)
    blob = np.array([0.3, 0.7]) + np.column_stack([rad * np.cos(ang), rad * np.sin(ang)])
    return arrays(np.vstack([c.x, blob]), np.append(c.volume, np.full(CLUSTER, c.volume[0])),
                  np.append(c.fixed, np.zeros(CLUSTER, bool)))


def unequal_volumes() -> dict:
    c = base()
    rng = np.random.default_rng(7)
    return arrays(c.x, c.volume * (1.0 + VOLUME_SPREAD * rng.uniform(-1.0, 1.0, len(c.x))), c.fixed)


CLOUDS = {
    "duplicates": duplicates,
    "lonely": lonely,
    "outside": outside,
    "collinear": lambda: antenna(0.0),
    "ill_conditioned": lambda: antenna(ILL_EPS),
    "clustered": clustered,
    "unequal_volumes": unequal_volumes,
}


def build(folder: Path = HERE / "clouds") -> dict[str, Path]:
    """Write every cloud as folder/<name>.npz; returns the paths."""
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    for name, make in CLOUDS.items():
        path = folder / f"{name}.npz"
        np.savez_compressed(path, **make())
        out[name] = path
    return out


if __name__ == "__main__":
    for name, path in build().items():
        print(f"{path.relative_to(HERE.parents[1])}: {path.stat().st_size / 1024:.1f} kB")
