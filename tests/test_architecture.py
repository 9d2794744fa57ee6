"""The layering of docs/architecture.md: imports point down only, no cycle, no private names across modules."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "taichi_sph"
# a package may import from packages of a lower rank only (and from itself)
RANK = {"errors": 0, "config": 0, "files": 0, "runtime": 0, "reference": 0, "": 0,
        "core": 1, "operators": 2, "relax": 3, "diffusion": 3, "advect": 3, "viz": 3, "studies": 4,
        "app": 5, "__main__": 6}


def _module(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports():
    """(importer, imported module, imported names) for every import of taichi_sph, function-level ones included."""
    out = []
    for path in sorted(ROOT.rglob("*.py")):
        mod = _module(path)
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "taichi_sph":
                out.append((mod, node.module, [a.name for a in node.names]))
            elif isinstance(node, ast.Import):
                out += [(mod, a.name, []) for a in node.names if a.name.split(".")[0] == "taichi_sph"]
    return out


def _package(mod: str) -> str:
    parts = mod.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_every_package_has_a_rank():
    packages = {_package(_module(p)) for p in ROOT.rglob("*.py")}
    assert packages <= set(RANK), f"add {sorted(packages - set(RANK))} to RANK and docs/architecture.md"


@pytest.mark.parametrize("importer,imported,names", _imports())
def test_imports_point_down(importer, imported, names):
    a, b = _package(importer), _package(imported)
    if a == b:
        return
    # "from taichi_sph import runtime" names a bottom module through the package root
    targets = [n for n in names if n in RANK] if b == "" and names else [b]
    for t in targets:
        assert RANK[t] < RANK[a], f"{importer} imports {imported} ({t}): a package of rank {RANK[t]} >= {RANK[a]}"


def test_no_private_names_across_modules():
    bad = [(i, m, n) for i, m, names in _imports() for n in names if n.startswith("_") and not n.startswith("__")
           and m != i]
    assert not bad


def test_no_import_cycle():
    graph: dict[str, set] = {}
    for importer, imported, names in _imports():
        graph.setdefault(importer, set()).add(imported)
        # "from pkg import module" depends on the module
        graph[importer].update(f"{imported}.{n}" for n in names if (ROOT.parent / imported.replace(".", "/") /
                                                                     f"{n}.py").exists())
    state: dict[str, int] = {}

    def visit(node, stack):
        state[node] = 1
        for nxt in graph.get(node, ()):
            if nxt == node or nxt.startswith(node + ".") or node.startswith(nxt + "."):
                continue   # a package and its own submodules (re-exports)
            if state.get(nxt) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack + [node, nxt]))
            if nxt not in state:
                visit(nxt, stack + [node])
        state[node] = 2

    for node in list(graph):
        if node not in state:
            visit(node, [])


def test_every_import_of_the_package_names_what_it_has():
    """Every `from taichi_sph.X import Y` in the package, tools/ and benchmarks/, inside functions too, names a module
    and an attribute that exist: tools/figures_1_4.py imported load_cloud from core.layouts, where it no longer was,
    and failed only when run (found 2026-12-25)."""
    import importlib
    import importlib.util

    root = Path(__file__).resolve().parent.parent
    missing = []
    for path in sorted([*root.glob("taichi_sph/**/*.py"), *root.glob("tools/*.py"), *root.glob("benchmarks/*.py")]):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("taichi_sph"):
                module = importlib.import_module(node.module)
                missing += [f"{path.relative_to(root)}:{node.lineno}: {node.module}.{a.name}" for a in node.names
                            if not hasattr(module, a.name) and importlib.util.find_spec(f"{node.module}.{a.name}") is None]
    assert not missing, missing


SCRIPTS = sorted(p for d in ("tools", "benchmarks") for p in (ROOT.parent / d).glob("*.py") if p.name != "harness.py")


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_every_script_parses_its_arguments_with_argparse(script):
    """`--help` works and a wrong argument exits 2 with a usage line: each script builds an ArgumentParser."""
    calls = {node.func.attr for node in ast.walk(ast.parse(script.read_text()))
             if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)}
    assert "ArgumentParser" in calls and ("parse_args" in calls or "parse_known_args" in calls), script
