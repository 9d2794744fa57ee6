"""Bad input: every malformed scene is refused with a message naming the key, the value and what was expected.

Static checks (``taichi-sph validate``) never start Taichi; cross-key rules; every shipped scene
validates; a property-based test throws random malformed scenes at the command line.
"""

import math
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from taichi_sph.app.cli import main
from taichi_sph.errors import SceneError
from taichi_sph.app.scene import MAX_SWEEP_RUNS, load_scene, parse_scene

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted((ROOT / "scenes").rglob("*.yaml"))
REFUSED = [ROOT / "scenes" / "extreme" / "duplicates.yaml"]   # shipped to be refused by validate too (its cloud file)
VALID = [p for p in SHIPPED if p not in REFUSED]
BUDGET_REFUSED = [ROOT / "scenes" / "extreme" / "huge_h.yaml"]   # valid keys; its h refused by validate's budget


def write(tmp_path, data, name="scene.yaml"):
    path = Path(tmp_path) / name
    path.write_text(yaml.safe_dump(data) if not isinstance(data, str) else data)
    return path


# (scene, the exact line the user reads): the key path, the value given, what was expected
CASES = [
    ({"cloud": {"nn": 3}}, "cloud.nn: unknown key; did you mean cloud.n?"),
    ({"kernal": {}}, "kernal: unknown key; did you mean kernel?"),
    ({"advect": {"velocity": {"nam": "x"}}}, "advect.velocity.nam: unknown key; did you mean advect.velocity.name?"),
    ({"relax": {"zzz": 1}}, "relax.zzz: unknown key; known keys: gradient, threshold"),
    ({"relax": {"gradient": "class", "prelude": "class"}},
     "relax.prelude: class relaxes class before r1; with gradient 'class' use none"),
    ({"relax": {"gradient": "r1", "prelude": "maybe"}}, "relax.prelude: Input should be 'none' or 'class' (got 'maybe')"),
    ({"cloud": {"n": -5}}, "cloud.n: Input should be greater than or equal to 1 (got -5)"),
    ({"cloud": {"n": "many"}}, "cloud.n: Input should be a valid integer (got 'many')"),
    ({"cloud": {"n": True}}, "cloud.n: Input should be a valid integer (got True)"),
    ({"cloud": {"n": 2.5}}, "cloud.n: Input should be a valid integer (got 2.5)"),
    ({"cloud": {"layout": "hex"}},
     "cloud.layout: Input should be 'cartesian', 'halton', 'jittered', 'random' or 'file' (got 'hex')"),
    ({"cloud": {"boundary_layers": -1}},
     "cloud.boundary_layers: expected a non-negative number of layers or 'auto' (got -1)"),
    ({"cloud": {"boundary_layers": "lots"}}, "cloud.boundary_layers: Input should be 'auto' or a valid integer (got 'lots')"),
    ({"cloud": {"jitter": 2}}, "cloud.jitter: Input should be less than or equal to 1 (got 2)"),
    ({"cloud": {"domain": [[0, 0], [1]]}}, "cloud.domain: expected [[lo x 2], [hi x 2]], got [[0.0, 0.0], [1.0]]"),
    ({"cloud": {"domain": [[0, 0], [0, 1]]}}, "cloud.domain: every upper bound must exceed its lower bound"),
    ({"cloud": {"domain": {"polygon": {"vertices": [[0, 0], [3, 2], [3, 0], [0, 1]]}}}},
     "cloud.domain.polygon.vertices: expected a simple polygon, its vertices in order; this one is not "
     "(Self-intersection[1 0.666666666666667])"),
    ({"cloud": 5}, "cloud: Input should be a valid dictionary or instance of CloudConfig (got 5)"),
    ({"dim": 4}, "dim: Input should be 2 or 3 (got 4)"),
    ({"kernel": {"name": "gauss"}},
     "kernel.name: Input should be 'wendland_c2', 'cubic_spline' or 'quintic_spline' (got 'gauss')"),
    ({"kernel": {"h": -1}}, "kernel.h: Input should be greater than 0 (got -1)"),
    ({"kernel": {"h_factor": math.nan}}, "kernel.h_factor: Input should be a finite number (got nan)"),
    ({"kernel": {"h_factor": math.inf}}, "kernel.h_factor: Input should be a finite number (got inf)"),
    ({"runtime": {"precision": "f16"}}, "runtime.precision: Input should be 'f32' or 'f64' (got 'f16')"),
    ({"runtime": {"arch": "tpu"}}, "runtime.arch: Input should be 'auto', 'cpu', 'cuda' or 'vulkan' (got 'tpu')"),
    ({"relax": {"step": -1}}, "relax.step: expected 'auto' or a positive number (got -1)"),
    ({"relax": {"step": "big"}}, "relax.step: Input should be 'auto' or a valid number (got 'big')"),
    ({"relax": {"gradient": "r2"}}, "relax.gradient: Input should be 'class', 'r0' or 'r1' (got 'r2')"),
    ({"advect": {"dt": 0}}, "advect.dt: expected 'auto' or a positive number (got 0)"),
    ({"advect": {"t_end": math.inf}}, "advect.t_end: Input should be a finite number (got inf)"),
    ({"stokes": {"gradients": []}}, "stokes.gradients: List should have at least 1 item after validation, not 0"),
    ({"stokes": {"gradients": "class"}}, "stokes.gradients: Input should be a valid list (got 'class')"),
    ({"stokes": {"gradients": ["class", "r3"]}}, "stokes.gradients[1]: Input should be 'class', 'r0' or 'r1' (got 'r3')"),
    ({"outputs": {"image": 1}}, "outputs.image: Input should be a valid boolean (got 1)"),
    ({"outputs": {"vtk": "yes"}}, "outputs.vtk: Input should be a valid boolean (got 'yes')"),
    ({"name": 5}, "name: Input should be a valid string (got 5)"),
    # cross-key rules
    ({"cloud": {"layout": "file"}}, "cloud.path: required for layout: file (an .npz with x, volume, fixed); got none"),
    ({"cloud": {"layout": "halton", "path": "a.npz"}},
     "cloud.path: only used with layout: file (got 'a.npz' with layout: halton)"),
    ({"fits": [{"name": "a", "y": "b", "x": "c"}]}, "fits: need a sweep (got 1 fits and no sweep)"),
    ({"dim": 3, "advect": {}}, "advect.velocity.name: taylor_green is a 2D field (got dim: 3)"),
    # sweeps: keys must exist, values must be lists, every combination must validate
    ({"sweep": {"cloud.nn": [1, 2]}}, "sweep.cloud.nn: no such scene key; did you mean cloud.n?"),
    ({"sweep": {"cloud.n": 5}}, "sweep.cloud.n: expected a non-empty list of values (got 5)"),
    ({"sweep": {"cloud.n": []}}, "sweep.cloud.n: expected a non-empty list of values (got [])"),
    ({"sweep": {"workers": 2}}, "sweep.workers: no such scene key; did you mean stokes? (a swept key is a scene key "
                                "such as cloud.n; sweep's one reserved key is executor)"),
    ({"sweep": {"cloud.nn": 5}}, "sweep.cloud.nn: no such scene key; did you mean cloud.n?"),
    ({"sweep": {"cloud.n": [10, -1]}}, "sweep[cloud.n=-1]: cloud.n: Input should be greater than or equal to 1 (got -1)"),
    ({"sweep": {"cloud.n.x": [1]}}, "sweep.cloud.n.x: cloud.n has no sub-keys"),
    ({"sweep": {"outputs.image": [True]}}, "sweep.outputs.image: outputs cannot be swept"),
    ({"sweep": {"cloud.n,relax.gradient": [[4, "class", 3]]}},
     "sweep.cloud.n,relax.gradient: each value must be a list of 2 values, got [4, 'class', 3]"),
    ({"sweep": {k: list(range(1, 12)) for k in ("cloud.n", "kernel.h_factor", "cloud.jitter", "dim", "kernel.h")}},
     "sweep: 161051 combinations (got 5 keys); expected at most 10000 runs"),
    ([1, 2], "scene: expected a mapping of sections, got list [1, 2]"),
]


@pytest.mark.parametrize("data, line", CASES, ids=[c[1][:40] for c in CASES])
def test_each_bad_scene_names_key_value_and_expectation(data, line):
    with pytest.raises(SceneError) as err:
        parse_scene(data)
    assert line in str(err.value).splitlines()[0] or line in str(err.value), str(err.value)


def test_sweep_limit_is_the_documented_one():
    assert MAX_SWEEP_RUNS == 10000


def test_cli_validate_prints_every_bad_key_and_exits_2(tmp_path, capsys):
    path = write(tmp_path, {"cloud": {"nn": 3, "layout": "hex"}, "kernel": {"h": -1}})
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}: invalid" in err
    for line in ("cloud.nn: unknown key; did you mean cloud.n?", "cloud.layout: Input should be 'cartesian'",
                 "kernel.h: Input should be greater than 0 (got -1)"):
        assert line in err


@pytest.mark.parametrize("text, needle", [
    ("cloud: {n: 3\n", "not valid YAML"),
    ("- 1\n- 2\n", "scene: expected a mapping of sections, got list"),
    ("just a string\n", "scene: expected a mapping of sections, got str"),
])
def test_unparseable_files_exit_2(tmp_path, capsys, text, needle):
    path = write(tmp_path, text)
    assert main(["validate", str(path)]) == 2
    assert needle in capsys.readouterr().err


def test_binary_and_missing_files_exit_2(tmp_path, capsys):
    binary = tmp_path / "bin.yaml"
    binary.write_bytes(b"\xff\xfe\x00\x81garbage")
    assert main(["validate", str(binary)]) == 2
    assert main(["validate", str(tmp_path / "nope.yaml")]) == 2
    assert main(["run", str(tmp_path / "nope.yaml"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "cannot read the scene file" in err or "not valid YAML" in err
    assert "nope.yaml: no such scene file" in err


def test_empty_file_is_refused_and_braces_are_the_default_scene(tmp_path, capsys):
    path = write(tmp_path, "# nothing but a comment\n", "empty.yaml")
    assert main(["validate", str(path)]) == 2
    assert "the scene file is empty" in capsys.readouterr().err
    path = write(tmp_path, "{}\n", "braces.yaml")
    assert main(["validate", str(path)]) == 0
    assert "braces: stages cloud only" in capsys.readouterr().out


def test_relative_cloud_path_is_read_from_the_scene_folder(tmp_path, monkeypatch):
    sub = tmp_path / "scenes"
    sub.mkdir()
    np.savez(sub / "c.npz", x=np.eye(3, 2), volume=np.ones(3), fixed=np.zeros(3, bool))
    path = write(sub, {"cloud": {"layout": "file", "path": "c.npz"}})
    monkeypatch.chdir(tmp_path)   # the current folder does not hold c.npz: the scene's folder does
    assert Path(load_scene(path).cloud.path) == sub / "c.npz"
    bad = write(sub, {"cloud": {"layout": "file", "path": "missing.npz"}}, "bad.yaml")
    with pytest.raises(SceneError, match=r"cloud.path: no such file \(got 'missing.npz'; looked in .*scenes or \.\)"):
        load_scene(bad)


def test_file_layout_refuses_n_and_boundary_layers(tmp_path):
    np.savez(tmp_path / "c.npz", x=np.eye(3, 2), volume=np.ones(3), fixed=np.zeros(3, bool))
    for key, value in (("n", 100), ("boundary_layers", 2)):
        with pytest.raises(SceneError, match=rf"cloud.{key}: set by the file for layout: file \(got {value}\)"):
            parse_scene({"cloud": {"layout": "file", "path": str(tmp_path / "c.npz"), key: value}})


@pytest.mark.parametrize("cloud, line", [
    ({"layout": "file", "path": "sub"}, "cloud.path: 'SUB' is a folder, not a file (got 'sub')"),
    ({"layout": "halton", "n": 100, "domain": {"mesh": {"path": "sub"}}},
     "cloud.domain.mesh.path: 'SUB' is a folder, not a file"),
])
def test_a_folder_given_as_a_file_is_named_as_a_folder(tmp_path, capsys, cloud, line):
    (tmp_path / "sub").mkdir()
    path = write(tmp_path, {"dim": 3, "cloud": cloud})
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert line.replace("SUB", str(tmp_path / "sub")) in err, err


@pytest.mark.parametrize("kind", ["pipe", "dead link", "loop", "long"])
def test_a_pipe_or_a_dead_link_is_named_and_never_read(tmp_path, capsys, kind):
    """A named pipe would block the read until a writer comes; a link to nothing is no 'missing file'; a loop of
    links was called a dead link, and a name over 255 bytes was an OSError traceback (a hostile user's finds)."""
    import os

    names = {k: ("x" * 300 + k if kind == "long" else k) for k in ("c.npz", "m.stl", "s.yaml")}
    for name in names.values():
        if kind == "pipe":
            os.mkfifo(tmp_path / name)
        elif kind == "dead link":
            os.symlink(tmp_path / "gone" / name, tmp_path / name)
        elif kind == "loop":
            os.symlink(tmp_path / f"{name}.2", tmp_path / name)
            os.symlink(tmp_path / name, tmp_path / f"{name}.2")
    what = {"pipe": "is not a regular file (a device, a pipe or a socket)", "dead link": "is a link to nothing",
            "loop": "is a link in a loop", "long": "is a name too long for the file system"}[kind]
    for cloud, key in (({"layout": "file", "path": names["c.npz"]}, "cloud.path"),
                       ({"layout": "halton", "n": 100, "domain": {"mesh": {"path": names["m.stl"]}}},
                        "cloud.domain.mesh.path")):
        path = write(tmp_path, {"dim": 3, "cloud": cloud})
        assert main(["validate", str(path)]) == 2
        err = capsys.readouterr().err
        assert f"{key}: '" in err and what in err, err
    assert main(["validate", str(tmp_path / names["s.yaml"])]) == 2
    assert what in capsys.readouterr().err
    assert main(["diagnose", str(tmp_path / names["c.npz"]), "--out", str(tmp_path / "d")]) == 2
    assert what in capsys.readouterr().err and not (tmp_path / "d").exists()


@pytest.mark.parametrize("name", ["c.npz", "c.csv"])
def test_validate_refuses_non_finite_positions(tmp_path, capsys, name):
    """validate reads the cloud file's positions: a NaN is refused (exit 2, the node named) before any run."""
    x = np.array([[0.1, 0.2], [np.nan, 0.3], [0.5, 0.5]])
    if name == "c.npz":
        np.savez(tmp_path / name, x=x, volume=np.ones(3), fixed=np.zeros(3, bool))
    else:
        np.savetxt(tmp_path / name, x, delimiter=",", header="x,y", comments="")
    path = write(tmp_path, {"cloud": {"layout": "file", "path": name}})
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert "node 1" in err and "non-finite position [nan, 0.3]" in err, err


@pytest.mark.parametrize("path", VALID, ids=[str(p.relative_to(ROOT)) for p in VALID])
def test_every_shipped_scene_validates(path):
    scene = load_scene(path)   # raises SceneError naming the key if a shipped scene rots
    assert scene.name


@pytest.mark.parametrize("path", REFUSED, ids=[str(p.relative_to(ROOT)) for p in REFUSED])
def test_the_shipped_scenes_made_to_be_refused_are_refused_by_validate(path):
    with pytest.raises(SceneError, match="coincides with node"):
        load_scene(path)


def test_validate_never_imports_taichi():
    """validate (all shipped scenes plus a bad one) runs the static checks without importing Taichi."""
    bad = ROOT / "tests" / "_no_such_scene_.yaml"
    code = ("import sys; from taichi_sph.app.cli import main; rc = main(['validate', *sys.argv[1:]]); "
            "bad = [m for m in sys.modules if m == 'taichi' or m.startswith('taichi.')]; "
            "assert not bad, bad; sys.exit(rc)")
    res = subprocess.run([sys.executable, "-c", code, *map(str, SHIPPED), str(bad)], capture_output=True,
                         text=True, timeout=120, cwd=ROOT)
    assert res.returncode == 2, res.stderr   # 2: the missing file; no AssertionError from the import check
    assert "AssertionError" not in res.stderr and "Traceback" not in res.stderr
    assert res.stdout.count(": ok (") == len(VALID) - len(BUDGET_REFUSED)
    assert "kernel.h_factor: the support R = 100 dx gives about 31416 neighbours" in res.stdout + res.stderr


# ---------------------------------------------------------------------------------------------
# Property-based: random malformed scenes never produce a traceback

KNOWN = {
    "name": None, "dim": None, "study": None,
    "runtime": ["arch", "precision", "seed"],
    "cloud": ["layout", "n", "boundary_layers", "domain", "path", "scramble", "jitter"],
    "kernel": ["name", "h_factor", "h"],
    "relax": ["gradient", "threshold", "norm", "max_iterations", "method", "step"],
    "stokes": ["gradients"],
    "diffusion": ["gradient", "laplacian", "solution", "solver", "tol"],
    "advect": ["velocity", "t_end", "gamma", "gradient", "integrator", "dt", "frames_every", "stokes_every"],
    "outputs": ["image", "plots", "frames", "gif", "fields", "vtk"],
    "sweep": None, "fits": None,
}
words = st.sampled_from(["auto", "class", "r1", "halton", "file", "cartesian", "f32", "max", "rk4", "weak",
                         "wendland_c2", "taylor_green", "", "nan", "-1", "1e3", "x" * 300])
scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.integers(),
                    st.floats(allow_nan=True, allow_infinity=True), words,
                    st.text(st.characters(codec="utf-8", exclude_categories=("Cs", "Cc")), max_size=8))
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=3) |
                      st.dictionaries(st.one_of(words, st.text(max_size=5), st.integers(0, 9)), inner, max_size=3),
                      max_leaves=10)
dotted = st.one_of(
    st.sampled_from([f"{s}.{k}" for s, ks in KNOWN.items() if ks for k in ks] + list(KNOWN)),
    st.text("abcdefghijklmnopqrstuvwxyz._,", min_size=0, max_size=12))


@st.composite
def malformed_scenes(draw):
    scene = {"dim": 2, "cloud": {"layout": "halton", "n": 100}, "stokes": {"gradients": ["class"]}}
    for _ in range(draw(st.integers(1, 5))):
        kind = draw(st.sampled_from(["replace", "unknown", "section", "sweep", "nest"]))
        section = draw(st.sampled_from(list(KNOWN)))
        if kind == "replace" and KNOWN[section]:
            sec = scene.setdefault(section, {})
            if isinstance(sec, dict):
                sec[draw(st.sampled_from(KNOWN[section]))] = draw(values)
        elif kind == "unknown":
            target = scene if draw(st.booleans()) else scene.setdefault(section, {})
            if isinstance(target, dict):
                target[draw(st.text("abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=10))] = draw(values)
        elif kind == "section":
            scene[section] = draw(values)
        elif kind == "sweep":
            scene["sweep"] = draw(st.dictionaries(dotted, st.one_of(st.lists(values, max_size=3), values),
                                                  max_size=3))
        else:   # random nesting: wrap a section in a list or a dict
            if section in scene:
                scene[section] = draw(st.sampled_from([[scene[section]], {"x": scene[section]}]))
    return draw(st.one_of(st.just(scene), values)) if draw(st.integers(0, 9)) == 0 else scene


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(malformed_scenes())
def test_random_malformed_scenes_never_crash(data):
    # 1. the library: only SceneError, never another exception
    try:
        parse_scene(data if data is not None else {})   # an empty file is the default scene
        valid = True
    except SceneError as exc:
        assert str(exc).strip()
        valid = False
    # 2. the command line on the YAML file: 0 or 2 and a message, never a traceback
    with tempfile.TemporaryDirectory() as tmp:
        try:
            text = yaml.safe_dump(data, allow_unicode=True)
        except yaml.YAMLError:
            return
        path = write(tmp, text)
        import contextlib
        import io

        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            rc = main(["validate", str(path)])
    assert rc in (0, 2)
    if rc == 2:
        assert "invalid" in err.getvalue() and len(err.getvalue().splitlines()) >= 2
    else:
        assert valid or yaml.safe_load(text) != data   # a YAML round trip may change a value (e.g. -0.0)


def test_unknown_study_is_refused_before_any_run(tmp_path, capsys):
    data = {"runtime": {"arch": "cpu"}, "cloud": {"layout": "halton", "n": 100}, "stokes": {"gradients": ["class"]},
            "study": "nosuch", "sweep": {"cloud.n": [100, 200]}, "outputs": {"image": False, "plots": False}}
    out = tmp_path / "o"
    assert main(["run", str(write(tmp_path, data)), "--out", str(out), "--quiet"]) == 2
    assert "study: unknown study 'nosuch'; known: " in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / "o.staging").exists()   # nothing computed


def test_exponent_floats_are_numbers(tmp_path):
    """PyYAML (YAML 1.1) reads 1e6 and 1.0e6 as strings; scenes read them as YAML 1.2 numbers."""
    path = write(tmp_path, "relax: {step: 1e6}\nkernel: {h: 1.0e-3}\nadvect: {t_end: 2.5E1}\n")
    scene = load_scene(path)
    assert scene.relax.step == 1e6 and scene.kernel.h == 1e-3 and scene.advect.t_end == 25.0
    # an integer key takes a whole float (refused until 2026-12-24, though nobody writes 10⁵ nodes as 100000)
    scene = load_scene(write(tmp_path, "cloud: {n: 1e3}\nrelax: {max_iterations: 2.0e4}\n", "n.yaml"))
    assert scene.cloud.n == 1000 and type(scene.cloud.n) is int and type(scene.relax.max_iterations) is int
    with pytest.raises(SceneError, match=r"cloud.n: Input should be a valid integer \(got 1000.5\)"):
        load_scene(write(tmp_path, "cloud: {n: 1.0005e3}\n", "m.yaml"))


def test_repeated_node_against_numpy_unique():
    from taichi_sph.core.readers import repeated_node

    rng = np.random.default_rng(5)
    for _ in range(300):   # small integer grids: many repeats, -0.0 beside 0.0
        n, d = int(rng.integers(1, 50)), int(rng.integers(2, 4))
        x = rng.integers(-2, 3, (n, d)).astype(float)
        x[x == 0] = rng.choice([0.0, -0.0], int((x == 0).sum()))
        _, first, inverse = np.unique(x + 0.0, axis=0, return_index=True, return_inverse=True)
        repeat = np.flatnonzero(first[inverse.ravel()] != np.arange(n))
        expected = None if not len(repeat) else (int(first[inverse.ravel()[repeat[0]]]), int(repeat[0]), len(repeat))
        assert repeated_node(x) == expected
    assert repeated_node(rng.random((10_000, 2))) is None
    assert repeated_node(np.array([[0.0, 1.0], [-0.0, 1.0]])) == (0, 1, 1)


def test_a_cloud_file_with_repeated_nodes_is_refused_by_validate(tmp_path, capsys):
    x = np.random.default_rng(0).random((50, 2)) * 0.8 + 0.1
    x = np.vstack([x, x[[3, 3, 9]]])          # node 3 three times, node 9 twice
    path = tmp_path / "dup.csv"
    np.savetxt(path, x, delimiter=",", header="x,y", comments="")
    scene = tmp_path / "s.yaml"
    scene.write_text("cloud: {layout: file, path: dup.csv, domain: [[0, 0], [1, 1]], boundary_layers: 2}\n"
                     "stokes: {gradients: [class]}\n")
    assert main(["validate", str(scene)]) == 2
    err = capsys.readouterr().err
    assert f"node 50 (0-based, in file order) coincides with node 3 at {x[3].tolist()} (3 of 53 nodes" in err


@pytest.mark.parametrize("key", [0, True, None])
def test_a_sweep_key_that_is_not_a_string_is_named(key):
    # found by the property-based test: `sweep: {0: null}` raised AttributeError (int has no split)
    with pytest.raises(SceneError, match="sweep"):
        parse_scene({"dim": 2, "cloud": {"layout": "halton", "n": 100}, "stokes": {"gradients": ["class"]},
                     "sweep": {key: None}})


def test_a_union_given_a_list_reports_the_list_branch_alone(tmp_path):
    """fits[0].x is a name or a list of names: `x: []` printed 'Input should be a valid string' first, a line about
    the branch the user did not write."""
    path = write(tmp_path, "cloud: {n: 100}\nstokes: {}\nsweep: {cloud.n: [100, 200]}\n"
                           "fits: [{name: f, y: stokes.class.mean, x: []}]\n")
    with pytest.raises(SceneError) as err:
        load_scene(path)
    assert str(err.value) == "fits[0].x: List should have at least 1 item after validation, not 0 (got [])"
    with pytest.raises(SceneError) as err:   # a scalar of the wrong type still names both branches
        load_scene(write(tmp_path, "cloud: {n: 100}\nstokes: {}\nsweep: {cloud.n: [100, 200]}\n"
                                   "fits: [{name: f, y: stokes.class.mean, x: 3}]\n", "g.yaml"))
    assert "fits[0].x: Input should be a valid string or a valid list (got 3)" == str(err.value)


def test_an_empty_sweep_is_refused_not_run_as_a_single_run(tmp_path):
    with pytest.raises(SceneError, match=r"sweep: empty; a sweep needs a swept key"):
        load_scene(write(tmp_path, {"stokes": {}, "sweep": {}}))


@pytest.mark.parametrize("data, says", [
    ({"dim": 2, "advect": {"velocity": {"name": "taylor_green_3d"}}},
     "advect.velocity.name: taylor_green_3d is a 3D field (got dim: 2); use one of disc_stream, rotation, "
     "solid_rotation, taylor_green for dim: 2"),
    ({"dim": 3, "advect": {"velocity": {"name": "solid_rotation", "centre": [0.5, 0.5]}}},
     "advect.velocity.centre: expected 3 numbers for dim: 3, got [0.5, 0.5]"),
    ({"dim": 3, "cloud": {"layout": "halton", "n": 80, "domain": [[0, 0, 0], [0.2, 0.2, 0.001]]}, "stokes": {}},
     "cloud.domain: the box is too thin for cloud.n = 80 in a halton cloud"),
    ({"dim": 3, "cloud": {"domain": {"box": [[0, 0], [1, 1]]}}, "stokes": {}},
     "cloud.domain.box: expected a mapping of its parameters {box: {min: ..., max: ...}} (got [[0, 0], [1, 1]])"),
])
def test_validate_refuses_what_a_3d_run_refused_only_at_its_start(data, says):
    """A hostile user's finds (3D round, 2026-12-25): validate said ok to these; run then refused them (or ran the
    thin box with wrong volumes)."""
    from taichi_sph.app.scene import parse_scene
    from taichi_sph.errors import SceneError

    with pytest.raises(SceneError) as err:
        parse_scene(data)
    assert says in str(err.value), str(err.value)
