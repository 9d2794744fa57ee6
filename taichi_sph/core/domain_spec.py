"""The scene's ``cloud.domain`` mapping to a Domain, every key checked (docs/domains.md), e.g.
``{disc: {centre: [0.5, 0.5], radius: 0.5}}`` or
``{difference: [{box: {min: [0, 0], max: [1, 1]}}, {disc: {centre: [0.5, 0.5], radius: 0.2}}]}``.
"""

from __future__ import annotations

import functools
import math
import os

import numpy as np

from taichi_sph.core.domains import Ball, Box, Csg, Domain, Polygon
from taichi_sph.core.meshes import Mesh
from taichi_sph.errors import CloudError
from taichi_sph.files import not_a_file, sha256_of

MESH_CACHE = 4         # checked meshes a process keeps (by path and contents): validate, the run and each case of a
                       # sweep build the domain again, and a large surface's checks take seconds (docs/domains.md)


def _vec(spec: dict, key: str, where: str, dim: int) -> np.ndarray:
    if key not in spec:
        raise CloudError(f"{where}.{key}: required")
    try:
        v = np.asarray(spec[key], float)
    except (TypeError, ValueError):
        v = np.zeros(0)   # not numbers: refused below
    if v.shape != (dim,) or not np.all(np.isfinite(v)):
        raise CloudError(f"{where}.{key}: expected {dim} finite numbers, got {spec[key]!r}")
    return v


def _positive(spec: dict, key: str, where: str) -> float:
    v = spec.get(key)
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not (v > 0 and math.isfinite(v)):
        raise CloudError(f"{where}.{key}: expected a positive number, got {v!r}")
    return float(v)


DOMAIN_KEYS = {"box": ("min", "max"), "disc": ("centre", "radius"), "sphere": ("centre", "radius"),
               "polygon": ("vertices",), "mesh": ("path",)}   # a primitive's parameters: any other key is refused


def read_vertices(path: str, at: str) -> np.ndarray:
    """A polygon's vertices from a file: ``.npy`` (an (N, 2) array) or text of two columns x, y (comma or whitespace
    separated, one header line allowed), for outlines too long for a scene (docs/domains.md)."""
    if (why := not_a_file(path)) is not None:
        raise CloudError(f"{at}.vertices: {why} (a string names a file of vertices, .npy or text x, y; expected that, "
                         "or at least 3 points [x, y] of finite numbers)")
    try:
        if path.lower().endswith(".npy"):
            v = np.load(path, allow_pickle=False)
        else:
            with open(path, encoding="utf-8-sig") as fh:
                lines = [ln for ln in fh.read().splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
            sep = "," if lines and "," in lines[0] else None
            try:
                float(lines[0].split(sep)[0]) if lines else None
            except ValueError:
                lines = lines[1:]   # a header line (x, y)
            v = np.loadtxt(lines, delimiter=sep, ndmin=2) if lines else np.zeros((0, 2))
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise CloudError(f"{at}.vertices: cannot read {path} as vertices ({str(exc)[:100]}); expected a .npy array "
                         "(N, 2) or text of two columns x, y") from None
    if v.dtype.kind not in "iuf" or v.ndim != 2 or v.shape[1] != 2:
        raise CloudError(f"{at}.vertices: {path} holds an array of {v.dtype} of shape {v.shape}; expected (N, 2) "
                         "numbers x, y")
    return v.astype(np.float64)


def domain_from_spec(spec, dim: int, where: str = "cloud.domain", top: bool = True) -> Domain:
    """A Domain from the scene's mapping (or the legacy box list [[lo...], [hi...]]); a combination (``top``: not a
    part of another) must enclose a region: CloudError if its bounds or quadrature measure say it is empty."""
    if spec is None:
        return Box(np.zeros(dim), np.ones(dim))
    if isinstance(spec, (list, tuple)):
        b = np.asarray(spec, float)
        if b.shape != (2, dim) or not np.all(b[1] > b[0]):
            raise CloudError(f"{where}: expected [[lo...], [hi...]] with hi > lo in {dim}D, got {spec!r}")
        return Box(b[0], b[1])
    if not isinstance(spec, dict) or len(spec) != 1:
        got = f"got the keys {', '.join(map(str, spec))}" if isinstance(spec, dict) and spec else f"got {spec!r:.80}"
        raise CloudError(f"{where}: expected a mapping of exactly one key, one of box, disc, sphere, polygon, mesh, "
                         f"union, intersection, difference ({got})")
    (kind, body), = spec.items()
    at = f"{where}.{kind}"
    if kind in ("union", "intersection", "difference"):
        if not isinstance(body, list) or len(body) < 2:
            raise CloudError(f"{at}: expected a list of at least two domains")
        region = Csg(kind, [domain_from_spec(p, dim, f"{at}[{k}]", top=False) for k, p in enumerate(body)])
        if top:
            b = region.bounds()
            with np.errstate(all="ignore"):   # a box beyond float64's range: named below, not warned about
                measure = region.measure() if np.all(np.isfinite(b)) and np.all(b[1] > b[0]) else 0.0
            if not math.isfinite(measure):
                raise CloudError(f"{at}: float64 cannot measure the domain (|Omega| = {measure:g} over its bounding "
                                 f"box {b.tolist()}); expected a domain at most 1e30 across (give its lengths in "
                                 "other units)")
            if not measure > 0:
                expected = {"intersection": "parts that overlap", "union": "parts that enclose a region",
                            "difference": "a first part that the others do not cover"}[kind]
                raise CloudError(f"{at}: the domain is empty (|Omega| = {measure:g} by quadrature over its bounding "
                                 f"box {np.round(b, 12).tolist()}): its parts leave no region; expected {expected}")
        return region
    if not isinstance(body, dict):
        keys = DOMAIN_KEYS.get(kind)
        form = f" {{{kind}: {{{', '.join(f'{k}: ...' for k in keys)}}}}}" if keys else ""
        raise CloudError(f"{at}: expected a mapping of its parameters{form} (got {str(body)[:80]})"
                         + (" (a box as a list is cloud.domain: [[lo...], [hi...]], without the key)"
                            if kind == "box" and isinstance(body, list) else ""))
    unknown = sorted(set(map(str, body)) - set(DOMAIN_KEYS.get(kind, body)))
    if unknown:   # worded as the scene's own unknown keys (app/scene.py)
        import difflib

        near = difflib.get_close_matches(unknown[0], DOMAIN_KEYS[kind], n=1, cutoff=0.5)
        hint = (f"; did you mean {at}.{near[0]}?" if near else f"; known keys: {', '.join(DOMAIN_KEYS[kind])}")
        if kind == "mesh" and unknown[0] == "cell":
            hint = " (a mesh's distance is exact now: there is no grid to size); remove it"
        raise CloudError(f"{at}.{unknown[0]}: unknown key{hint}")
    if kind == "box":
        lo, hi = _vec(body, "min", at, dim), _vec(body, "max", at, dim)
        if not np.all(hi > lo):
            raise CloudError(f"{at}: expected max > min on every axis")
        return Box(lo, hi)
    if kind in ("disc", "sphere"):
        if (kind == "disc") != (dim == 2):
            raise CloudError(f"{at}: a {kind} is {'2' if kind == 'disc' else '3'}D but the scene says dim: {dim}")
        return Ball(_vec(body, "centre", at, dim), _positive(body, "radius", at))
    if kind == "mesh":
        if dim != 3:
            raise CloudError(f"{at}: a mesh domain is 3D but the scene says dim: {dim}")
        path = body.get("path")
        if not isinstance(path, str) or not path:
            raise CloudError(f"{at}.path: expected the path of a closed surface mesh (.stl, .obj, .ply)")
        if (why := not_a_file(path)) is not None:
            raise CloudError(f"{at}.path: {why}")
        return _checked_mesh(path, os.path.abspath(path), sha256_of(path))
    if kind == "polygon":
        if dim != 2:
            raise CloudError(f"{at}: a polygon is 2D but the scene says dim: {dim}")
        given = body.get("vertices", [])
        try:
            v = np.asarray(given, float) if not isinstance(given, str) else None
        except (TypeError, ValueError):
            v = np.zeros((0, 2))   # not numbers: refused below
        if v is None:
            v = read_vertices(given, at)
        if v.ndim != 2 or v.shape[1] != 2 or len(v) < 3 or not np.all(np.isfinite(v)):
            raise CloudError(f"{at}.vertices: expected at least 3 points [x, y] of finite numbers "
                             f"(got {body.get('vertices')!r:.120})")
        return Polygon.checked(v, at)
    raise CloudError(f"{where}: unknown domain {kind!r}; expected box, disc, sphere, polygon, mesh, union, "
                     "intersection, difference")


@functools.lru_cache(maxsize=MESH_CACHE)
def _checked_mesh(path: str, where: str, digest: str) -> Mesh:
    """The Mesh of the file ``path`` (``where`` in full) whose bytes have SHA-256 ``digest``, read and checked once
    per process; a refused one is not kept (lru_cache keeps no exception): it is checked, and refused, again."""
    return Mesh(path)

