"""The memory budget against measured peaks (taichi_sph.app.budget; docs/bad_input.md, "Budgets").

The peaks below are independent reference numbers: the ru_maxrss of whole ``taichi-sph run`` processes, measured by
``python benchmarks/bench_memory.py`` (AMD EPYC, 2 cores, taichi on the CPU, f64; Halton clouds with two fixed
layers, Wendland C2, h = 1.2 dx unless MEASURED_WIDE says, outputs at their defaults). The estimate must stay an
upper bound of each, and within about 1.5 times it: a hostile-user round found estimates 1.5-3.5 times the peaks, so
that runtime.memory_limit refused runs that fit (2D 1e6 cg: 1.95 GiB used, 4.7 GiB estimated), and another found a
table-free run at h_factor 3 estimated at 4 times its peak. No test here runs a stage.
"""

from pathlib import Path

import numpy as np
import pytest
import yaml

from taichi_sph.app import budget
from taichi_sph.app.cli import main
from taichi_sph.app.scene import load_scene

ADVECT = {"t_end": 0.003, "frames_every": 0.001, "stokes_every": 0.001}
RELAX = {"gradient": "class", "threshold": 1e-9, "max_iterations": 20}
STAGES = {
    "cloud": {},
    "relax_class": {"relax": RELAX},
    "relax_r1": {"relax": dict(RELAX, gradient="r1")},
    "relax_fire": {"relax": dict(RELAX, method="fire")},
    "relax_lattice": {"relax": dict(RELAX, start="lattice")},
    "stokes": {"stokes": {"gradients": ["class", "r0", "r1"]}},
    "diffusion_cg": {"diffusion": {"solver": "cg", "maxiter": 50}},
    "diffusion_strong": {"diffusion": {"laplacian": "strong", "solver": "gmres", "maxiter": 50}},
    "diffusion_fm": {"diffusion": {"laplacian": "fatehi_manzari", "solver": "cg", "maxiter": 50}},
    "diffusion_direct": {"diffusion": {"solver": "direct"}},
    "diffusion_strong_direct": {"diffusion": {"laplacian": "strong", "solver": "direct"}},
    "advect": {"advect": ADVECT},
    "advect_gif": {"advect": ADVECT, "outputs": {"gif": True}},
    "advect_dopri5": {"advect": dict(ADVECT, t_end=0.001, integrator="dopri5", gamma=0.05)},
    "advect_rkc": {"advect": dict(ADVECT, integrator="rkc", gamma=0.05)},
    "all": {"relax": RELAX, "stokes": {"gradients": ["class", "r0", "r1"]},
            "diffusion": {"solver": "cg", "maxiter": 50}, "advect": ADVECT},
}
# (stage, dim, interior nodes, measured peak GiB): benchmarks/bench_memory.py, 2026-12-24
MEASURED = [
    ("cloud", 2, 10**5, 0.203), ("cloud", 2, 10**6, 0.357), ("cloud", 3, 10**4, 0.201), ("cloud", 3, 10**5, 0.216),
    ("stokes", 2, 10**5, 0.276), ("stokes", 2, 10**6, 0.516), ("stokes", 3, 10**5, 0.304),
    ("diffusion_cg", 2, 10**5, 0.398), ("diffusion_cg", 2, 10**6, 1.947), ("diffusion_cg", 3, 10**4, 0.321),
    ("diffusion_cg", 3, 10**5, 1.103),
    ("diffusion_strong", 2, 3 * 10**5, 1.322), ("diffusion_strong", 2, 10**6, 3.907),
    ("diffusion_strong", 3, 10**4, 0.467),
    ("diffusion_fm", 2, 10**5, 0.326), ("diffusion_fm", 2, 10**6, 1.492), ("diffusion_fm", 3, 10**4, 0.270),
    ("diffusion_direct", 2, 10**5, 2.274), ("diffusion_direct", 3, 10**4, 0.955),
    ("diffusion_strong_direct", 2, 10**5, 4.281),
    ("advect", 2, 10**5, 0.309), ("advect", 2, 10**6, 0.795), ("advect_gif", 2, 10**6, 0.799),
    ("advect", 3, 10**5, 0.355),
    # taichi-sph run of the case's scene under /usr/bin/time -v, 2026-12-24 (dopri5's 7 stages: 103 B a node more)
    ("advect_dopri5", 2, 3 * 10**5, 0.460), ("advect_dopri5", 2, 10**6, 0.889), ("advect_rkc", 2, 3 * 10**5, 0.421),
    # all: `python benchmarks/bench_memory.py --cases all --sizes 2:1e5,2:1e6`, 2026-12-25 13:40 UTC (relax builds no
    # cloud table since; 0.538 and 2.562 GiB on 2026-12-24)
    ("all", 2, 10**5, 0.546), ("all", 2, 10**6, 2.703),
    # benchmarks/bench_memory.py, 2026-12-25 (3D 3e5; the 3D strong and Fatehi-Manzari Laplacians at 1e5)
    ("cloud", 3, 3 * 10**5, 0.265), ("stokes", 3, 3 * 10**5, 0.406), ("diffusion_cg", 3, 3 * 10**5, 2.624),
    ("diffusion_strong", 3, 10**5, 2.225), ("diffusion_fm", 3, 10**5, 0.593),
]


# (stage, dim, interior nodes, kernel.h_factor, runtime.precision, measured peak GiB): a wide kernel, where the cloud's
# neighbour table is 178 columns in 2D and 1365 in 3D but only relax and diffusion build it, and f32 runs; measured
# 2026-12-25 by `python benchmarks/bench_memory.py --cases CASES --sizes SIZES --h-factor 3` (resp. `--precision f32`)
# with CASES cloud,stokes,advect,relax_class,relax_r1,diffusion_cg --sizes 2:1e5; cloud,stokes,advect 2:1e6,3:1e5;
# relax_class,relax_r1 2:1e6,3:1e5; relax_class,relax_r1,diffusion_cg 3:1e4,3:3e4; diffusion_fm,diffusion_strong
# 2:1e5,2:3e5; diffusion_cg 2:1e6; f32: cloud,stokes,advect,relax_class 2:1e6 (docs/bad_input.md "Budgets")
# the peak GiB of test_a_run_that_builds_no_neighbour_table...'s scene, `taichi-sph run` under os.wait4, 2026-12-25
# 13:08 UTC (73 s; 2.8 GiB under /usr/bin/time in the hostile user's run)
PEAK14 = 3.01
MEASURED_WIDE = [
    ("cloud", 2, 10**5, 3, "f64", 0.205), ("stokes", 2, 10**5, 3, "f64", 0.276),
    ("advect", 2, 10**5, 3, "f64", 0.294), ("diffusion_cg", 2, 10**5, 3, "f64", 1.183),
    ("cloud", 2, 10**6, 3, "f64", 0.356), ("stokes", 2, 10**6, 3, "f64", 0.522),
    ("advect", 2, 10**6, 3, "f64", 0.692), ("cloud", 3, 10**5, 3, "f64", 0.219),
    ("stokes", 3, 10**5, 3, "f64", 0.306), ("advect", 3, 10**5, 3, "f64", 0.328),
    ("diffusion_cg", 3, 10**4, 3, "f64", 1.107), ("diffusion_fm", 2, 10**5, 3, "f64", 0.84),
    ("diffusion_strong", 2, 10**5, 3, "f64", 2.611), ("diffusion_cg", 3, 3 * 10**4, 3, "f64", 3.121),
    ("diffusion_fm", 2, 3 * 10**5, 3, "f64", 2.129), ("diffusion_strong", 2, 3 * 10**5, 3, "f64", 7.479),
    ("diffusion_cg", 2, 10**6, 3, "f64", 9.317), ("cloud", 2, 10**6, 1.2, "f32", 0.323),
    ("stokes", 2, 10**6, 1.2, "f32", 0.456), ("advect", 2, 10**6, 1.2, "f32", 0.513),
    ]
# relax, after the skin list stopped building the cloud's table (core.grid.SkinList sized by Cloud.table_width),
# which every relax peak above had held: `python benchmarks/bench_memory.py --cases relax_class,relax_r1,relax_fire
# --sizes 2:1e5,2:3e5,2:1e6,3:1e4,3:1e5`, the same with `--cases relax_class,relax_r1 --sizes 2:1e5,2:1e6,3:1e4,3:3e4,
# 3:1e5 --h-factor 3`, `--cases relax_class --sizes 2:1e6 --precision f32`, `--cases relax_fire --sizes 3:3e5` and
# `--cases relax_lattice --sizes 2:1e5,2:1e6,3:1e5`, 2026-12-25 13:20-13:40 UTC, load 2-4 (docs/bad_input.md "Budgets")
MEASURED_RELAX = [
    ("relax_class", 2, 10**5, 1.2, "f64", 0.291), ("relax_r1", 2, 10**5, 1.2, "f64", 0.308),
    ("relax_fire", 2, 10**5, 1.2, "f64", 0.288), ("relax_class", 2, 3 * 10**5, 1.2, "f64", 0.442),
    ("relax_r1", 2, 3 * 10**5, 1.2, "f64", 0.498), ("relax_fire", 2, 3 * 10**5, 1.2, "f64", 0.365),
    ("relax_class", 2, 10**6, 1.2, "f64", 0.98), ("relax_r1", 2, 10**6, 1.2, "f64", 1.159),
    ("relax_fire", 2, 10**6, 1.2, "f64", 0.738), ("relax_class", 3, 10**4, 1.2, "f64", 0.263),
    ("relax_r1", 3, 10**4, 1.2, "f64", 0.267), ("relax_fire", 3, 10**4, 1.2, "f64", 0.263),
    ("relax_class", 3, 10**5, 1.2, "f64", 0.341), ("relax_r1", 3, 10**5, 1.2, "f64", 0.397),
    ("relax_fire", 3, 10**5, 1.2, "f64", 0.341), ("relax_fire", 3, 3 * 10**5, 1.2, "f64", 0.571),
    ("relax_class", 2, 10**5, 3, "f64", 0.343), ("relax_r1", 2, 10**5, 3, "f64", 0.365),
    ("relax_class", 2, 10**6, 3, "f64", 1.54), ("relax_r1", 2, 10**6, 3, "f64", 1.719),
    ("relax_class", 3, 10**4, 3, "f64", 0.329), ("relax_r1", 3, 10**4, 3, "f64", 0.338),
    ("relax_class", 3, 3 * 10**4, 3, "f64", 0.496), ("relax_r1", 3, 3 * 10**4, 3, "f64", 0.51),
    ("relax_class", 3, 10**5, 3, "f64", 1.028), ("relax_r1", 3, 10**5, 3, "f64", 1.085),
    ("relax_class", 2, 10**6, 1.2, "f32", 0.861),
    ("relax_lattice", 2, 10**5, 1.2, "f64", 0.297), ("relax_lattice", 2, 10**6, 1.2, "f64", 1.004),
    ("relax_lattice", 3, 10**5, 1.2, "f64", 0.344),
]
CASES = [(s, d, n, 1.2, "f64", p) for s, d, n, p in MEASURED] + MEASURED_WIDE + MEASURED_RELAX


def scene_data(stage: str, dim: int, n: int, h_factor: float = 1.2, precision: str = "f64", **runtime) -> dict:
    data = {"dim": dim, "runtime": {"arch": "cpu", "precision": precision, "seed": 0, **runtime},
            "cloud": {"layout": "halton", "n": n, "boundary_layers": 2},
            "kernel": {"name": "wendland_c2", "h_factor": h_factor}, **STAGES[stage]}
    if "advect" in data and dim == 3:
        data["advect"] = dict(data["advect"], velocity={"name": "taylor_green_3d"})
    return data


def write(tmp_path, data, name="scene.yaml") -> Path:
    path = Path(tmp_path) / name
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize("stage, dim, n, h_factor, precision, peak", CASES,
                         ids=[f"{s}-{d}d-{n:.0e}-h{h:g}-{p}" for s, d, n, h, p, _ in CASES])
def test_the_estimate_is_an_upper_bound_within_about_1_5_times_the_measured_peak(tmp_path, stage, dim, n, h_factor,
                                                                                 precision, peak):
    scene = load_scene(write(tmp_path, scene_data(stage, dim, n, h_factor, precision)))
    est = budget.estimate(scene).total / budget.GIB
    assert peak * 1.05 <= est <= peak * 1.5, \
        f"{stage} {dim}D {n} h_factor {h_factor} {precision}: estimate {est:.3f} GiB, measured {peak} GiB"


def test_a_run_that_builds_no_neighbour_table_is_not_estimated_as_if_it_did(tmp_path):
    """A hostile user's 2D cloud of 14e6 nodes at h_factor 3 with a stokes stage (class) alone: estimated at 11 GiB,
    it peaked at 2.8-3.0 GiB (the stokes stage walks the cells: no neighbour table), so that a smaller machine's
    validate refused a run that fits. Only the stages that build a table (relax, diffusion: budget.table_columns)
    count it; the estimate is now 3.5 GiB."""
    data = {"dim": 2, "runtime": {"arch": "cpu", "seed": 0}, "cloud": {"layout": "halton", "n": 14 * 10**6,
            "boundary_layers": 2}, "kernel": {"name": "wendland_c2", "h_factor": 3}, "stokes": {"gradients": ["class"]}}
    est = budget.estimate(load_scene(write(tmp_path, data)))
    assert "neighbour table" not in est.terms, est.terms
    assert PEAK14 * 1.05 <= est.total / budget.GIB <= PEAK14 * 1.5, est.summary()
    data["diffusion"] = {"solver": "cg"}
    assert "neighbour table" in budget.estimate(load_scene(write(tmp_path, data))).terms


def test_a_scene_that_fits_is_not_refused_and_one_that_does_not_is(tmp_path, capsys):
    """The hostile user's case: 2D 1e6 weak Laplacian with cg peaked at 1.95 GiB, estimated at 4.7 GiB and refused
    under runtime.memory_limit 3. It fits: validate says ok. Under 1.5 GiB it does not, and the refusal names
    cloud.n (the sparse matrices' driver) with what to change."""
    data = scene_data("diffusion_cg", 2, 10**6, memory_limit=3.0)
    assert main(["validate", str(write(tmp_path, data))]) == 0
    out = capsys.readouterr().out
    assert ": ok" in out and "sparse matrices" in out, out
    data["runtime"]["memory_limit"] = 1.5
    assert main(["validate", str(write(tmp_path, data))]) == 2
    err = capsys.readouterr().err
    assert err.splitlines()[-1].startswith("cloud.n: the run needs about 2.3 GiB"), err
    assert "sparse matrices 1.7 GiB" in err and "more than runtime.memory_limit 1.5 GiB" in err
    assert "use fewer nodes or a smaller kernel.h_factor" in err and "laplacian: fatehi_manzari" in err


@pytest.mark.parametrize("data, term, key, fix", [
    # a cloud alone builds no neighbour table (2026-12-25): its nodes are the largest term, and at h = 10 or
    # h_factor 40 it is refused by the neighbour cap (test_validate_refuses_an_h_of_too_many_neighbours...)
    ({"cloud": {"n": 10**8}}, "nodes", "cloud.n", "use fewer nodes"),
    ({"kernel": {"h": 10}, "relax": {"gradient": "class"}}, "relax", "kernel.h", "use a smaller smoothing length"),
    # 400 unknowns each coupled to all the others: the table of 1.5 x 20 106 columns is the largest term
    ({"kernel": {"h_factor": 40}, "diffusion": {"solver": "cg"}}, "neighbour table", "kernel.h_factor",
     "use a smaller smoothing length"),
    # the disc of a hostile user's scene: relax the largest term, named cloud.n before 2026-12-25
    ({"kernel": {"h": 10}, "cloud": {"n": 3000, "boundary_layers": "auto",
                                     "domain": {"disc": {"centre": [0.5, 0.5], "radius": 0.5}}},
      "relax": {"gradient": "class"}}, "relax", "kernel.h", "use a smaller smoothing length"),
    ({"cloud": {"n": 10**7}, "diffusion": {"solver": "cg"}}, "sparse matrices", "cloud.n",
     "couples only neighbours, its matrices about 1.5 times smaller"),
    ({"cloud": {"n": 10**7}, "diffusion": {"laplacian": "fatehi_manzari"}}, "sparse matrices", "cloud.n",
     "use fewer nodes or a smaller kernel.h_factor: the diffusion stage's sparse matrices grow"),
    ({"cloud": {"n": 10**6}, "diffusion": {"solver": "direct"}}, "direct factorisation", "diffusion.solver",
     "use solver: cg"),
    ({"cloud": {"n": 10**7}, "relax": {"gradient": "r1"}}, "relax", "cloud.n", "relax.skin"),
    ({"cloud": {"n": 10**7}, "advect": {"t_end": 1.0}}, "advect", "cloud.n", "the advection's stepper arrays"),
    ({"advect": {"t_end": 1.0, "frames_every": 1e-6}, "outputs": {"gif": True}}, "frames", "advect.frames_every",
     "keep fewer frames"),
    ({"advect": {"t_end": 100.0, "stokes_every": 1e-9}}, "stokes samples", "advect.stokes_every",
     "sample the Stokes default less often"),
], ids=["nodes", "h", "h_factor", "h-relax", "sparse-weak", "sparse-fm", "direct", "relax", "advect", "frames", "samples"])
def test_the_refusal_names_the_key_of_its_largest_term(tmp_path, capsys, data, term, key, fix):
    data = {"dim": 2, "runtime": {"arch": "cpu", "memory_limit": 0.3}, **data}
    path = write(tmp_path, data)
    terms = budget.estimate(load_scene(path)).terms
    assert max(terms, key=terms.get) == term, terms
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"\n{key}: the run needs about" in "\n" + err and fix in err, err
    assert "Traceback" not in err


def test_a_stokes_term_names_the_gradients_when_it_reports_several(tmp_path):
    """The Stokes default's arrays are rarely the largest term (the nodes' are larger); when they are, the
    key is stokes.gradients if there are several (one run per gradient divides them), else cloud.n."""
    scene = load_scene(write(tmp_path, {"dim": 2, "stokes": {"gradients": ["class", "r0", "r1"]}}))
    s = budget.size_of(scene)
    key, fix = budget.term_key(scene, "stokes", s)
    assert key == "stokes.gradients" and "each of the 3 holds its own arrays" in fix
    scene = load_scene(write(tmp_path, {"dim": 2, "stokes": {"gradients": ["r1"]}}))
    assert budget.term_key(scene, "stokes", s) == ("cloud.n", "use fewer nodes")


def test_every_stage_term_has_a_key():
    """A new stage's term falls back to cloud.n silently: each term a stage returns has its entry."""
    assert {"nodes", "neighbour table", "relax", "stokes", "sparse matrices", "direct factorisation", "advect",
            "stokes samples", "frames"} <= set(budget.TERM_KEYS)


def _icosphere(path: Path, subdivisions: int, file_type: str | None = None) -> Path:
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.5)
    mesh.apply_translation([0.5, 0.5, 0.5])
    mesh.export(path, file_type=file_type)
    return path


# (icosphere subdivisions, measured peak GiB): `taichi-sph run` of 2000 Halton nodes in the sphere, stokes (class),
# under /usr/bin/time, 2026-12-25 (docs/bad_input.md "Budgets"); the same run in the unit box peaked at 0.207
MESH_PEAKS = [(5, 0.248), (6, 0.293)]


@pytest.mark.parametrize("subdivisions, peak", MESH_PEAKS)
def test_a_mesh_domain_is_in_the_estimate(tmp_path, subdivisions, peak):
    """A hostile user's find: a 1.31-million-triangle mesh peaked at 1.56 GB against an estimate of 0.32 GiB, which
    left the mesh out. Larger meshes (3.3e5 and 1.3e6 triangles: 0.520 and 1.433 GiB) are in docs/bad_input.md."""
    mesh = _icosphere(tmp_path / "sphere.stl", subdivisions)
    data = scene_data("stokes", 3, 2000)
    data["stokes"] = {"gradients": ["class"]}
    data["cloud"]["domain"] = {"mesh": {"path": str(mesh)}}
    terms = budget.estimate(load_scene(write(tmp_path, data))).terms
    assert terms["domain mesh"] == 20 * 4**subdivisions * budget.MESH_FACE_BYTES
    est = budget.estimate(load_scene(write(tmp_path, data))).total / budget.GIB
    assert peak * 1.05 <= est <= peak * 1.55, (est, peak)


def test_a_mesh_too_large_for_the_budget_is_refused_before_it_is_read(tmp_path, capsys, monkeypatch):
    import trimesh

    mesh = _icosphere(tmp_path / "sphere.stl", 6)   # 81 920 triangles: about 0.33 GiB with the base
    data = {"dim": 3, "runtime": {"arch": "cpu", "memory_limit": 0.3}, "cloud": {"n": 2000, "domain":
                                                                                 {"mesh": {"path": str(mesh)}}}}

    def no_reading(*args, **kwargs):
        raise AssertionError("the mesh was read")

    monkeypatch.setattr(trimesh, "load_mesh", no_reading)
    assert main(["validate", str(write(tmp_path, data))]) == 2
    err = capsys.readouterr().err
    assert ("cloud.domain.mesh.path: reading and checking its 81920 triangles needs about 0.33 GiB, more than "
            "runtime.memory_limit 0.3 GiB; use a mesh of fewer triangles") in err, err


def test_the_triangles_of_a_mesh_file_are_counted_as_trimesh_reads_them(tmp_path):
    import trimesh

    from taichi_sph.core.meshes import mesh_faces

    files = [_icosphere(tmp_path / "a.stl", 3), _icosphere(tmp_path / "b.stl", 3, "stl_ascii"),
             _icosphere(tmp_path / "c.obj", 3), _icosphere(tmp_path / "d.ply", 3),
             _icosphere(tmp_path / "e.ply", 2, "ply"), _icosphere(tmp_path / "f.off", 2)]
    quads = tmp_path / "cube.obj"   # 6 quads, one pentagon-free: trimesh cuts each into 2 triangles
    corners = [(x, y, z) for x in (0, 1) for y in (0, 1) for z in (0, 1)]
    sides = [(1, 3, 4, 2), (5, 6, 8, 7), (1, 2, 6, 5), (3, 7, 8, 4), (1, 5, 7, 3), (2, 4, 8, 6)]
    quads.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in corners) +
                     "".join("f " + " ".join(f"{i}//{i}" for i in s) + "\n" for s in sides))
    for path in files + [quads]:
        expected = len(trimesh.load_mesh(path, force="mesh", process=False).faces)
        got = mesh_faces(str(path))
        if path.suffix == ".off":   # another format: its size at 16 bytes a triangle, an upper bound here
            assert got >= expected, (path, got, expected)
        else:
            assert got == expected, (path, got, expected)
    assert mesh_faces(str(tmp_path / "missing.stl")) == 0


@pytest.mark.parametrize("stages, refused", [
    ({"stokes": {"gradients": ["class"]}}, None),
    ({"advect": {"t_end": 0.01}}, None),
    ({"diffusion": {"solver": "cg"}}, "the diffusion stage's neighbour table"),
    ({"relax": {"gradient": "class"}}, "the relax stage's neighbour table"),
], ids=["stokes", "advect", "diffusion", "relax"])
def test_a_neighbour_table_beyond_one_array_is_refused_by_validate_for_the_stages_that_build_one(
        tmp_path, capsys, monkeypatch, stages, refused):
    """The cap on one table (config.MAX_NEIGHBOUR_BYTES: 2^30 int32 entries) is known before the run: a stage that
    builds a table larger is refused by validate, naming cloud.n, whatever the memory; one that walks the cells
    (stokes, advect) is not. Before 2026-12-25 validate said ok and the run was refused after its cloud was built
    (37 s at 1.4e7 nodes), for the stokes stage too. Here the cap is lowered to 1 MB (2500 nodes take about 0.3)."""
    monkeypatch.setattr(budget, "MAX_NEIGHBOUR_BYTES", 2**20)
    data = {"dim": 2, "runtime": {"arch": "cpu"}, "cloud": {"layout": "halton", "n": 10**4}, **stages}
    code = main(["validate", str(write(tmp_path, data))])
    err = capsys.readouterr().err
    if refused is None:
        assert code == 0, err
        return
    assert code == 2
    assert err.splitlines()[-1].startswith(f"cloud.n: {refused} of 10816 nodes"), err   # with the two layers
    assert "more than the 0.000976562 GiB one table can hold" in err and "whatever the memory" in err


def test_a_cloud_file_too_large_names_cloud_path(tmp_path, capsys):
    """A file cloud's size comes from the file: the refusal names cloud.path, not a cloud.n the scene has not."""
    from taichi_sph.core.layouts import make_cloud

    make_cloud("halton", 2, 40000, [[0, 0], [1, 1]], layers=2, seed=0).save(tmp_path / "c.npz")
    data = {"dim": 2, "runtime": {"arch": "cpu"}, "cloud": {"layout": "file", "path": str(tmp_path / "c.npz")},
            "stokes": {"gradients": ["class"]}}
    need = budget.estimate(load_scene(write(tmp_path, data))).total
    data["runtime"]["memory_limit"] = (need - 2**20) / budget.GIB   # a MB short
    assert main(["validate", str(write(tmp_path, data))]) == 2
    err = capsys.readouterr().err
    assert err.splitlines()[-1].startswith("cloud.path: the run needs about"), err
    assert "use a cloud file of fewer nodes" in err


def test_a_cloud_file_counts_its_moving_nodes_as_the_diffusion_unknowns(tmp_path):
    """A hostile user's 3D relaxed cloud of 1e5 moving nodes: the diffusion estimate took all 127 664 nodes as
    unknowns (1.65 x its peak, against 1.25 x for the same cloud generated). The file's fixed nodes are not
    unknowns: its sparse-matrix term is the generated cloud's."""
    from taichi_sph.core.layouts import make_cloud

    make_cloud("halton", 2, 40000, [[0, 0], [1, 1]], layers=2, seed=0).save(tmp_path / "c.npz")
    diffusion = {"solver": "cg"}
    read = {"dim": 2, "runtime": {"arch": "cpu"}, "cloud": {"layout": "file", "path": str(tmp_path / "c.npz")},
            "diffusion": diffusion}
    made = {"dim": 2, "runtime": {"arch": "cpu"}, "cloud": {"layout": "halton", "n": 40000}, "diffusion": diffusion}
    terms = [budget.estimate(load_scene(write(tmp_path, d, f"{k}.yaml"))).terms for k, d in (("r", read), ("m", made))]
    # within the box's sides, which a file without a domain does not give (budget._pairs: 1% fewer pairs at 4e4)
    assert terms[1]["sparse matrices"] <= terms[0]["sparse matrices"] == pytest.approx(terms[1]["sparse matrices"],
                                                                                         rel=0.02)
    assert terms[0]["nodes"] == pytest.approx(terms[1]["nodes"], rel=1e-9)   # all nodes, fixed ones too


@pytest.mark.parametrize("h_factor, skin", [(1.2, None), (0.9, 3.0), (2.0, 1.0)])
def test_the_tables_the_budget_counts_are_the_ones_the_run_allocates(tmp_path, h_factor, skin):
    """check_tables sized the skin list as (1 + skin / kappa)^d, as if R were kappa dx: a hostile user's 3D cloud at
    h_factor 0.9 and skin 10 passed validate with 7923 columns where the skin list took 12 399 (5.4 GiB, over the
    cap), and one at h_factor 3 was refused at 2072 columns where it took 1584. The budget's columns are now the
    allocated ones (core.cloud.Cloud's table, core.grid.SkinList), within the rounding of their expected counts."""
    from taichi_sph import runtime
    from taichi_sph.core.build import build_cloud
    from taichi_sph.core.cloud import Cloud
    from taichi_sph.core.grid import SkinList

    relax = {"gradient": "class", "method": "fire"} | ({"skin": skin} if skin is not None else {})
    data = {"dim": 2, "runtime": {"arch": "cpu"}, "cloud": {"layout": "halton", "n": 4000},
            "kernel": {"h_factor": h_factor}, "relax": relax, "diffusion": {}}
    scene = load_scene(write(tmp_path, data))
    columns = budget.table_columns(scene, budget.size_of(scene))
    runtime.init("cpu", "f64", quiet=True)
    cloud = Cloud(build_cloud(scene.cloud, 2, scene.kernel, ["class"], 0), h_factor=h_factor)
    skin_list = SkinList(cloud, scene.relax.skin_dx * cloud.dx)
    assert columns["diffusion"] == pytest.approx(cloud.capacity, rel=0.02)
    assert columns["relax"] == pytest.approx(skin_list.nbr.shape[1], rel=0.02)


def test_validate_refuses_an_h_of_too_many_neighbours_as_the_run_does(tmp_path, capsys):
    """A stokes-only 3D scene at h_factor 5 (4189 expected neighbours) passed validate and was refused by the run's
    Cloud; validate names kernel.h_factor now. A file cloud's kernel.h is measured against the file's own spacing:
    without a domain it was taken as h_factor 1.2, and a 4.1 GiB table passed validate to fail the run (exit 1)."""
    data = {"dim": 3, "runtime": {"arch": "cpu"}, "cloud": {"layout": "halton", "n": 2000},
            "kernel": {"h_factor": 5}, "stokes": {"gradients": ["class"]}}
    assert main(["validate", str(write(tmp_path, data))]) == 2
    err = capsys.readouterr().err
    assert err.splitlines()[-1].startswith("kernel.h_factor: the support R = 10 dx gives about 4189 neighbours"), err
    from taichi_sph.core.layouts import make_cloud

    cloud = make_cloud("halton", 3, 8000, [[0, 0, 0], [1, 1, 1]], layers=1, seed=0)   # dx 0.05
    np.savez(tmp_path / "c.npz", x=cloud.x, volume=cloud.volume, fixed=cloud.fixed)   # no domain in the file
    data = {"dim": 3, "runtime": {"arch": "cpu"}, "cloud": {"layout": "file", "path": str(tmp_path / "c.npz")},
            "kernel": {"h": 0.5}, "stokes": {"gradients": ["class"]}}           # 10 dx: 33 510 neighbours
    assert main(["validate", str(write(tmp_path, data))]) == 2
    assert "kernel.h: the support R = 20 dx gives about" in capsys.readouterr().err


def test_a_cartesian_box_so_thin_its_support_misses_the_next_node_is_refused(tmp_path, capsys):
    """A hostile user's 1 x 1 x 1e-4 slab of n = 1000 Cartesian nodes ran 'ok': h from dx = (|box| / n)^(1/3) = 0.0046
    gave R = 0.011 across cells 0.031 wide, every node saw only its column, and the Stokes default was 5e-16 for no
    reason a user could see. validate refuses it, naming the axis; a slab of three cells across runs."""
    slab = {"dim": 3, "runtime": {"arch": "cpu"}, "stokes": {"gradients": ["class"]},
            "cloud": {"layout": "cartesian", "n": 1000, "domain": [[0, 0, 0], [1, 1, 1e-4]]}}
    assert main(["validate", str(write(tmp_path, slab))]) == 2
    err = capsys.readouterr().err
    assert "kernel.h_factor: the support R = 0.0111 does not reach the next node along axis x" in err, err
    assert "[32, 32, 1] cells" in err
    slab["cloud"].update(n=3000, domain=[[0, 0, 0], [1, 1, 0.1]])   # scenes/extreme/thin_slab.yaml: 31 x 31 x 3
    assert main(["validate", str(write(tmp_path, slab))]) == 0
