"""Write docs/scene_reference.md: every scene key with its type, default and meaning, read from the one defaults
tree (taichi_sph/config.py and taichi_sph/app/scene.py: the models' fields and the comments beside them).

    python tools/scene_reference.py            # rewrite docs/scene_reference.md
    python tools/scene_reference.py --check    # exit 1 if the file is not what this would write

tests/test_scene_reference.py runs the check, so a key added, removed or re-defaulted without the page fails CI.
"""
from __future__ import annotations

import argparse
import inspect
import io
import re
import sys
import tokenize
import typing
from pathlib import Path

from pydantic import BaseModel
from pydantic_core import PydanticUndefined

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "scene_reference.md"

HEAD = """# Every scene key (written by `python tools/scene_reference.py`)

This page is generated from the models of `taichi_sph/config.py` and `taichi_sph/app/scene.py`, the one place
where each key, its type and its default are declared: the column "meaning" is the comment beside the field there.
A section whose default is "absent" is a stage that runs only when the scene has it (docs/conventions.md). `auto`
and `null` are literal YAML values. What each key does in detail is in the stage's page (docs/relax.md,
docs/diffusion.md, docs/advect.md, docs/domains.md for `cloud.domain` as a mapping, docs/studies.md for `sweep`,
`fits`, `study` and the reserved `sweep.executor`); what a bad value prints is in docs/bad_input.md.
"""


def comments(cls: type) -> dict[str, str]:
    """The comment beside each field of ``cls`` and the indented comment lines under it (its continuation)."""
    src = inspect.getsource(cls)
    said = {tok.start[0]: tok.string for tok in tokenize.generate_tokens(io.StringIO(src).readline)
            if tok.type == tokenize.COMMENT}
    out: dict[str, str] = {}
    field = None
    for row, line in enumerate(src.splitlines(), start=1):
        m = re.match(r"\s{4}(\w+)\s*:", line)
        text = said.get(row, "").lstrip("#").strip()
        if m and m.group(1) in cls.model_fields:
            field = m.group(1)
            out[field] = text
        elif field is not None and line.strip().startswith("#") and re.match(r"#\s{8,}\S", line.strip()):
            out[field] = (out[field] + " " + text).strip()
        elif line.strip():
            field = None
    return {k: " ".join(v.split()) for k, v in out.items()}


def type_name(ann) -> str:
    """A field's annotation as a YAML user reads it."""
    origin, args = typing.get_origin(ann), typing.get_args(ann)
    if ann is type(None):
        return "null"
    if origin is typing.Annotated:
        return type_name(args[0])
    if origin is typing.Literal:
        return " \\| ".join(f"`{a}`" for a in args)
    if origin is typing.Union:
        return " \\| ".join(type_name(a) for a in args)
    if origin in (list,):
        return f"list of {type_name(args[0])}" if args else "list"
    if origin in (dict,):
        return "mapping"
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return "section"
    return {int: "integer", float: "number", str: "string", bool: "true \\| false"}.get(ann, str(ann))


def constraints(info) -> str:
    """The bounds pydantic checks (ge, gt, le, lt, lengths)."""
    out = []
    for m in info.metadata:
        for name, sym in (("ge", "≥"), ("gt", ">"), ("le", "≤"), ("lt", "<"), ("min_length", "length ≥"),
                          ("max_length", "length ≤")):
            v = getattr(m, name, None)
            if v is not None:
                out.append(f"{sym} {v:g}" if isinstance(v, float) else f"{sym} {v}")
    return ", ".join(out)


def default(info) -> str:
    if info.default is PydanticUndefined and info.default_factory is None:
        return "required"
    value = info.default_factory() if info.default_factory is not None else info.default
    if isinstance(value, BaseModel):
        return "(its defaults)"
    if value is None:
        return "null" if not _is_section(info.annotation) else "absent"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, int) and value >= 10**5:
        return f"{value:.0e}".replace("e+0", "e")
    return f"{value}" if not isinstance(value, str) else value


def _is_section(ann) -> bool:
    return any(isinstance(a, type) and issubclass(a, BaseModel) for a in (ann, *typing.get_args(ann)))


def _section_of(ann):
    for a in (ann, *typing.get_args(ann)):
        if isinstance(a, type) and issubclass(a, BaseModel):
            return a
        for b in typing.get_args(a):           # list[FitConfig]
            if isinstance(b, type) and issubclass(b, BaseModel):
                return b
    return None


def rows(cls: type, prefix: str = "") -> list[tuple[str, list[list[str]]]]:
    """[(section title, [[key, type, default, meaning], ...]), ...] of ``cls`` and its sections, depth first."""
    notes = comments(cls)
    table, nested = [], []
    for name, info in cls.model_fields.items():
        key = f"{prefix}{name}"
        sub = _section_of(info.annotation)
        kind = type_name(info.annotation)
        if sub is not None and typing.get_origin(info.annotation) is list:
            kind = "list of mappings (below)"
        elif sub is not None:
            kind = "section (below)"
        bounds = constraints(info)
        table.append([f"`{key}`", kind + (f" ({bounds})" if bounds else ""), default(info), notes.get(name, "")])
        if sub is not None:
            nested += rows(sub, f"{key}[]." if typing.get_origin(info.annotation) is list else f"{key}.")
    return [(prefix.rstrip(".") or "top level", table)] + nested


def render() -> str:
    from taichi_sph.app.scene import Scene

    out = [HEAD]
    for title, table in rows(Scene):
        out.append(f"\n## `{title}`\n" if title != "top level" else "\n## The top level\n")
        out.append("| key | type | default | meaning |\n|---|---|---|---|")
        for r in table:
            out.append("| " + " | ".join(c.replace("|", "\\|") if i == 3 else c for i, c in enumerate(r)) + " |")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if docs/scene_reference.md is out of date")
    args = ap.parse_args(argv)
    text = render()
    if args.check:
        if not PAGE.exists() or PAGE.read_text() != text:
            print(f"{PAGE.relative_to(ROOT)} is out of date: run python tools/scene_reference.py", file=sys.stderr)
            return 1
        return 0
    PAGE.write_text(text)
    print(f"wrote {PAGE.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
