"""The files a ``cloud.domain`` mapping names, a mesh's path or a polygon's vertices file (docs/domains.md): made
absolute, listed, and replaced by the hash of their bytes. No NumPy.
"""

from __future__ import annotations

import os

from taichi_sph.files import sha256_of

FILE_KEYS = {"mesh": "path", "polygon": "vertices"}   # a primitive's key that may name a file (polygon: a string)


def resolve_domain_paths(spec, base) -> None:
    """Make every relative file of a domain mapping (``mesh: {path: ...}``, ``polygon: {vertices: FILE}``) absolute
    where it names a file under ``base`` (the scene's folder, or a cloud file's for the domain it stores), in place; a
    path found nowhere stays as given, for the message that names it."""
    if isinstance(spec, list):
        for part in spec:
            resolve_domain_paths(part, base)
    elif isinstance(spec, dict):
        for kind, body in spec.items():
            key = FILE_KEYS.get(kind)
            if key is not None and isinstance(body, dict) and isinstance(body.get(key), str) and base is not None:
                given = os.path.expanduser(body[key])
                if not os.path.isabs(given) and os.path.lexists(os.path.join(base, given)):
                    body[key] = os.path.abspath(os.path.join(base, given))
            elif kind in ("union", "intersection", "difference"):
                resolve_domain_paths(body, base)


def domain_files(spec) -> list[tuple[str, str]]:
    """(kind, path) of every file in a ``cloud.domain`` mapping (meshes, polygons' vertices files), nested ones
    included (inputs no run may remove)."""
    if isinstance(spec, list):
        return [p for part in spec for p in domain_files(part)]
    if not isinstance(spec, dict):
        return []
    out = []
    for kind, body in spec.items():
        key = FILE_KEYS.get(kind)
        if key is not None and isinstance(body, dict) and isinstance(body.get(key), str):
            out.append((kind, body[key]))
        elif kind in ("union", "intersection", "difference"):
            out += domain_files(body)
    return out


def content_spec(spec):
    """A copy of a ``cloud.domain`` mapping with each file (a mesh's path, a polygon's vertices file) replaced by
    ``sha256:`` of its bytes: what the scene hash and the relax cache key read, so that an edited mesh is a different
    domain, a renamed one not."""
    if isinstance(spec, list):
        return [content_spec(part) for part in spec]
    if not isinstance(spec, dict):
        return spec
    out = {}
    for kind, body in spec.items():
        key = FILE_KEYS.get(kind)
        if key is not None and isinstance(body, dict) and isinstance(body.get(key), str):
            body = dict(body, **{key: "sha256:" + sha256_of(body[key])})
        out[kind] = content_spec(body) if kind in ("union", "intersection", "difference") else body
    return out

