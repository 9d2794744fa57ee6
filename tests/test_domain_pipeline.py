"""Non-box domains through the pipeline: clouds, the patch identities on a disc, relaxation and advection walls,
file clouds, scene keys and the diagnose command (docs/domains.md)."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from taichi_sph.app.scene import expand_sweep, parse_scene
from taichi_sph.core.build import build_cloud, load_cloud
from taichi_sph.core.cloud import Cloud
from taichi_sph.core.domains import Ball
from taichi_sph.core.layouts import check_cloud
from taichi_sph.errors import CloudError, SceneError
from taichi_sph.operators.gradients import Operators

DISC = {"disc": {"centre": [0.5, 0.5], "radius": 0.5}}
ROUND_OFF = 1e-11


def _scene(cloud, **stages):
    return parse_scene({"cloud": cloud, **stages})


def _arrays(scene):
    return build_cloud(scene.cloud, scene.dim, scene.kernel, scene.gradients_used(), scene.runtime.seed)


@pytest.fixture(scope="module")
def disc():
    scene = _scene({"layout": "halton", "n": 400, "boundary_layers": "auto", "domain": DISC},
                   diffusion={"gradient": "r1"})
    arrays = _arrays(scene)
    cloud = Cloud(arrays)
    cloud.rebuild()
    return arrays, cloud, Operators(cloud)


def test_disc_cloud_exact_count_inside_and_covered(disc):
    arrays, cloud, _ = disc
    ball = Ball([0.5, 0.5], 0.5)
    check_cloud(arrays)
    assert arrays.n_interior == 400 and np.all(ball.phi(arrays.x[~arrays.fixed]) < 0)
    np.testing.assert_allclose(arrays.volume[~arrays.fixed].sum(), math.pi / 4, rtol=1e-12)
    # auto layers for r1: twice the support beyond the circle is covered by fixed nodes within about dx
    reach = 2 * cloud.radius
    rng = np.random.default_rng(0)
    r = 0.5 + rng.uniform(0, reach - cloud.dx, 2000)
    t = rng.uniform(0, 2 * np.pi, 2000)
    probe = np.column_stack([0.5 + r * np.cos(t), 0.5 + r * np.sin(t)])
    dist, _ = cKDTree(arrays.x[arrays.fixed]).query(probe)
    assert dist.max() < 0.9 * cloud.dx


def test_linear_identities_on_a_disc(disc):
    """(K u)_i = -V_i a.grad^R1*_i 1 for the weak R1 Laplacian; the strong R1 Laplacian annihilates linear u."""
    from taichi_sph.diffusion import laplacians as D
    from taichi_sph.diffusion import solutions as U

    arrays, cloud, ops = disc
    u = U.solution("linear", 2).u(cloud.positions())
    a = U.LINEAR_SLOPE[:2]
    res = (D.laplacian_matrix(ops, "weak", "r1") @ u)[cloud.moving]
    oracle = -(arrays.volume[:, None] * ops.stokes_default("r1"))[cloud.moving] @ a
    assert np.abs(oracle).max() > 1e-3
    assert np.abs(res - oracle).max() <= ROUND_OFF * np.abs(oracle).max()
    k = D.strong_matrix(ops, "r1")
    assert np.abs((k @ u)[cloud.moving]).max() <= 1e-12 * abs(k).max()


def test_relaxation_keeps_nodes_in_the_disc_and_the_file_reloads_it(tmp_path):
    from taichi_sph.config import RelaxConfig
    from taichi_sph.relax import relax_cloud

    scene = _scene({"layout": "random", "n": 300, "boundary_layers": 2, "domain": DISC})
    arrays = _arrays(scene)
    cloud = Cloud(arrays)
    cloud.rebuild()
    ops = Operators(cloud)
    before = ops.stokes_stats("class")
    result = relax_cloud(cloud, ops, RelaxConfig(threshold=0.0, max_iterations=150, method="fire"))
    after = cloud.to_arrays()
    ball = Ball([0.5, 0.5], 0.5)
    assert ball.phi(after.x[~after.fixed]).max() < 0          # projected back along the SDF, not clamped to a box
    assert result.final["mean"] < 0.2 * before["mean"]
    back = load_cloud(after.save(tmp_path / "relaxed.npz"))
    assert back.region.describe() == ball.describe()          # the file carries its domain
    assert back.meta["domain"] == ball.describe()             # and says so in metrics.json's cloud.domain
    check_cloud(back)


@pytest.mark.slow
def test_r1_relaxation_reaches_the_threshold_at_a_curved_wall():
    """R1 to max-norm 0.3 on a disc of 10^4 Halton nodes (auto layers: five): with the layers only evened
    (neighbours 0.75-1.35 dx apart) FIRE stagnated at max 1.46 after 4877 iterations; with resampled layers
    it takes 464 (docs/domains.md, "R1 at curved walls")."""
    from taichi_sph.config import RelaxConfig
    from taichi_sph.relax import relax_cloud

    scene = _scene({"layout": "halton", "n": 10000, "boundary_layers": "auto", "domain": DISC},
                   relax={"gradient": "r1"})
    cloud = Cloud(_arrays(scene))
    cloud.rebuild()
    result = relax_cloud(cloud, Operators(cloud), RelaxConfig(gradient="r1", threshold=0.3, method="fire",
                                                              max_iterations=1500), track_functional=False)
    assert result.converged and result.final["max"] <= 0.3


def test_advection_wall_removes_the_outward_velocity(disc):
    from dataclasses import replace

    import taichi as ti

    from taichi_sph.advect.rhs import RightHandSide
    from taichi_sph.config import AdvectConfig
    from taichi_sph.core.sdf import UNKNOWN

    arrays, _, _ = disc
    centre = np.array([0.5, 0.5])
    moving = np.flatnonzero(~arrays.fixed)
    out_k, in_k = moving[:40], moving[40:]
    moved = arrays.x.copy()
    radial = (moved[out_k] - centre) / np.linalg.norm(moved[out_k] - centre, axis=1, keepdims=True)
    moved[out_k] = centre + 0.52 * radial                       # pushed just outside the circle
    cloud = Cloud(replace(arrays, x=moved))
    cloud.rebuild(require_neighbours=False)
    out = ti.ndarray(ti.types.vector(2, ti.f64), shape=cloud.n)
    _, normal = cloud.sdf.evaluate(cloud.x)                     # the device grid's outward normals
    for name in ("taylor_green", "solid_rotation", "disc_stream"):
        rhs = RightHandSide(cloud, Operators(cloud), AdvectConfig(velocity={"name": name}))
        rhs.evaluate(out, 0.0, 1.0, "test")
        f = out.to_numpy()
        assert np.all(np.einsum("nk,nk->n", f[out_k], normal[out_k]) <= 1e-12)   # nothing points out of the disc
        assert np.abs(f[out_k]).max() > 0
        if name == "solid_rotation":                                       # tangent to every circle about c
            assert np.abs(np.einsum("nk,nk->n", f[in_k], moved[in_k] - centre)).max() <= 1e-14
    # the rule keeps each node's last phi and skips the nodes it proves inside: with nodes recorded inside now
    # outside and the reverse, the same f bit for bit as a right-hand side with no records, and nothing points out
    rhs = RightHandSide(cloud, Operators(cloud), AdvectConfig(velocity={"name": "taylor_green"}))
    rhs.evaluate(out, 0.0, 1.0, "test")                          # records phi at every node
    later = moved.copy()
    now_out, back_in = in_k[:60], out_k
    radial = (later[now_out] - centre) / np.linalg.norm(later[now_out] - centre, axis=1, keepdims=True)
    later[now_out] = centre + 0.51 * radial
    toward = (later[back_in] - centre) / np.linalg.norm(later[back_in] - centre, axis=1, keepdims=True)
    later[back_in] = centre + 0.3 * toward
    cloud.x.from_numpy(later)
    rhs.evaluate(out, 0.0, 1.0, "test")
    f = out.to_numpy()
    cloud.sdf.bounds(cloud.n)[1].fill(UNKNOWN)                  # the cloud's records (shared) forgotten
    fresh = RightHandSide(cloud, Operators(cloud), AdvectConfig(velocity={"name": "taylor_green"}))
    fresh.evaluate(out, 0.0, 1.0, "test")
    np.testing.assert_array_equal(f, out.to_numpy())
    _, normal = cloud.sdf.evaluate(cloud.x)
    assert np.all(np.einsum("nk,nk->n", f[now_out], normal[now_out]) <= 1e-12)


def test_domain_keys_validate_and_sweep(tmp_path):
    with pytest.raises(SceneError, match=r"cloud.domain.disc.radius: expected a positive number"):
        _scene({"domain": {"disc": {"centre": [0.5, 0.5], "radius": 0}}})
    with pytest.raises(SceneError, match=r"cloud.domain.mesh.path: no such file"):
        parse_scene({"dim": 3, "cloud": {"domain": {"mesh": {"path": "none.stl"}}}}, base=tmp_path)
    scene = parse_scene({"cloud": {"domain": DISC}, "stokes": {}, "sweep": {"cloud.domain.disc.radius": [0.3, 0.4]}})
    radii = [s.cloud.domain["disc"]["radius"] for _, s in expand_sweep(scene)]
    assert radii == [0.3, 0.4]


def test_advection_escape_check_reads_the_signed_distance():
    from dataclasses import replace
    from types import SimpleNamespace

    from taichi_sph.advect.monitor import StepChecks

    ring = {"difference": [DISC, {"disc": {"centre": [0.5, 0.5], "radius": 0.2}}]}
    arrays = _arrays(_scene({"layout": "halton", "n": 300, "boundary_layers": 2, "domain": ring}, stokes={}))
    k = np.flatnonzero(~arrays.fixed)[[3, 7, 11]]
    x = arrays.x.copy()
    x[k] = [[0.5, 0.5], [0.45, 0.5], [0.5, 0.55]]   # in the hole: inside the bounding box, ~0.2 outside the ring
    for moved, count in ((arrays.x, 0), (x, 3)):
        cloud = Cloud(replace(arrays, x=moved))
        cloud.rebuild(require_neighbours=False)
        checks = StepChecks(cloud)(SimpleNamespace(cloud=cloud, x0=cloud.x))
        assert checks[3] == count and (count == 0 or checks[4] == k.min())


def _csv(path, x, fixed=None):
    head = "x,y" + (",fixed" if fixed is not None else "")
    rows = [f"{float(p[0])!r},{float(p[1])!r}" + (f",{int(f)}" if fixed is not None else "")
            for p, f in zip(x, fixed if fixed is not None else [None] * len(x))]
    path.write_text(head + "\n" + "\n".join(rows))
    return path


def test_file_clouds_volumes_layers_and_refusals(tmp_path, disc):
    from taichi_sph.app.runner import build_cloud as runner_build

    arrays, _, _ = disc
    path = _csv(tmp_path / "c.csv", arrays.x[~arrays.fixed])
    bare = _scene({"layout": "file", "path": str(path)}, stokes={})
    a = _arrays(bare)
    assert not a.fixed.any() and any("bounding box" in n for n in a.meta["notes"])
    with pytest.raises(CloudError, match="no fixed nodes .*: relax and diffusion cannot run"):
        runner_build(_scene({"layout": "file", "path": str(path)}, relax={}, diffusion={}))
    walled = _scene({"layout": "file", "path": str(path), "domain": DISC, "boundary_layers": 2}, diffusion={})
    b = runner_build(walled)
    assert b.n_interior == 400 and b.fixed.sum() > 0 and b.meta["layers"] == 2
    np.testing.assert_allclose(b.volume, math.pi / 4 / 400, rtol=1e-12)   # V = |Omega| / N with the domain given


def test_validate_refuses_relax_and_diffusion_on_a_file_cloud_without_fixed_flags(tmp_path, disc, capsys):
    from taichi_sph.app.cli import main

    arrays, _, _ = disc
    path = _csv(tmp_path / "c.csv", arrays.x[~arrays.fixed])
    flagged = _csv(tmp_path / "f.csv", arrays.x, arrays.fixed)
    scenes = {"bare": {"cloud": {"layout": "file", "path": str(path)}, "relax": {}},
              "stokes": {"cloud": {"layout": "file", "path": str(path)}, "stokes": {}},
              "layers": {"cloud": {"layout": "file", "path": str(path), "domain": DISC, "boundary_layers": 2},
                         "diffusion": {}},
              "flags": {"cloud": {"layout": "file", "path": str(flagged)}, "diffusion": {}},
              "sweep": {"cloud": {"layout": "file", "path": str(flagged)}, "diffusion": {},
                        "sweep": {"cloud.path": [str(flagged), str(path)]}}}
    for name, data in scenes.items():
        (tmp_path / f"{name}.yaml").write_text(json.dumps(data))
    capsys.readouterr()
    assert main(["validate", str(tmp_path / "bare.yaml")]) == 2
    with pytest.raises(CloudError) as run:   # the run's own refusal: validate prints the same message
        _run_build(parse_scene(scenes["bare"]))
    assert str(run.value) in capsys.readouterr().err
    for name in ("stokes", "layers", "flags"):
        assert main(["validate", str(tmp_path / f"{name}.yaml")]) == 0, name
    assert main(["validate", str(tmp_path / "sweep.yaml")]) == 2
    assert f"sweep[cloud.path={path}]: cloud: no fixed nodes" in capsys.readouterr().err


def _run_build(scene):
    from taichi_sph.app.runner import build_cloud as runner_build

    return runner_build(scene)


def test_scene_hash_and_relax_cache_key_read_the_mesh_contents(tmp_path):
    import shutil

    import trimesh

    from taichi_sph.app.scene import scene_hash
    from taichi_sph.app.stages.relax import cache_key

    src = Path(__file__).resolve().parents[1] / "scenes" / "meshes" / "capsule.stl"
    a, b = tmp_path / "a.stl", tmp_path / "b.stl"
    shutil.copy(src, a)
    shutil.copy(src, b)

    def scene(mesh):
        hole = {"sphere": {"centre": [0, 0, 0], "radius": 0.1}}
        return parse_scene({"dim": 3, "cloud": {"domain": {"difference": [{"mesh": {"path": str(mesh)}}, hole]}},
                            "relax": {}})

    def keys(s):
        return scene_hash(s, "cpu", "f64"), cache_key(s, s.relax)

    before = keys(scene(a))
    assert keys(scene(b)) == before   # the same contents under another name
    mesh = trimesh.load_mesh(a)
    mesh.apply_scale(1.1)
    mesh.export(a)
    after = keys(scene(a))
    assert after[0] != before[0] and after[1] != before[1]


def test_diagnose_command(tmp_path, disc, capsys):
    from taichi_sph.app.cli import main

    arrays, _, _ = disc
    path = _csv(tmp_path / "c.csv", arrays.x, arrays.fixed)
    out = tmp_path / "diag"
    assert main(["diagnose", str(path), "--out", str(out), "--gradient", "class,r1", "--quiet"]) == 0
    table = capsys.readouterr().out
    assert "class" in table and "interior" in table
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["stokes"]) == {"class", "r1"} and m["cloud"]["n_fixed"] == int(arrays.fixed.sum())
    for g in ("class", "r1"):   # the smooth part is at most the RMS of the same nodes (a block mean's norm)
        for part in ("all", "interior"):
            assert 0 < m["stokes"][g][part]["smooth"] <= m["stokes"][g][part]["rms"]
    assert (out / "stokes_map.png").is_file() and (out / "cloud.vtu").is_file()
    assert main(["diagnose", str(path), "--out", str(tmp_path), "--quiet"]) == 2   # not a run folder: refused


def test_a_relaxed_cloud_reloads_into_its_own_mesh_from_any_folder(tmp_path, monkeypatch):
    """A hostile user's find: relaxed_cloud.npz stored a relative mesh path (as the scene gave it, run from the
    scene's folder), so a reload from another folder was refused, or, with another mesh of that name there, ran in
    the wrong domain. Now the stored path is absolute, and a relative one of an older file is read beside it."""
    import shutil

    import trimesh
    import yaml

    from taichi_sph.app.cli import main

    src = Path(__file__).resolve().parents[1] / "scenes" / "meshes" / "capsule.stl"
    a, b = tmp_path / "a", tmp_path / "b"
    (a / "meshes").mkdir(parents=True)
    (b / "meshes").mkdir(parents=True)
    shutil.copy(src, a / "meshes" / "capsule.stl")
    trimesh.creation.icosphere(subdivisions=2, radius=0.3).export(b / "meshes" / "capsule.stl")   # a decoy
    (a / "cap.yaml").write_text(yaml.safe_dump({"dim": 3, "runtime": {"arch": "cpu"}, "cloud": {
        "n": 300, "domain": {"mesh": {"path": "meshes/capsule.stl"}}}, "relax": {"max_iterations": 2},
        "outputs": {"image": False, "plots": False}}))
    monkeypatch.chdir(a)
    assert main(["run", "cap.yaml", "--out", "../out_a", "--quiet"]) == 0
    relaxed = tmp_path / "out_a" / "relaxed_cloud.npz"
    with np.load(relaxed) as f:
        spec = json.loads(str(f["domain_spec"]))
    assert spec == {"mesh": {"path": str(a / "meshes" / "capsule.stl")}}
    monkeypatch.chdir(b)
    (b / "reload.yaml").write_text(yaml.safe_dump({"dim": 3, "runtime": {"arch": "cpu"}, "cloud": {
        "layout": "file", "path": "../out_a/relaxed_cloud.npz"},
        "stokes": {"gradients": ["class"]}, "outputs": {"image": False, "plots": False}}))
    assert main(["run", "reload.yaml", "--out", "../out_b", "--quiet"]) == 0
    m = json.loads((tmp_path / "out_b" / "metrics.json").read_text())
    assert m["cloud"]["domain"] == {"mesh": {"path": str(a / "meshes" / "capsule.stl")}}
    # an older file with a relative path: read beside the file, not in the current folder (where the decoy is)
    old = np.load(relaxed)
    data = {k: old[k] for k in old.files}
    data["domain_spec"] = np.array(json.dumps({"mesh": {"path": "meshes/capsule.stl"}}))
    np.savez(a / "old.npz", **data)
    from taichi_sph.app.scene import load_scene

    scene = load_scene(_write(b / "old.yaml", {"dim": 3, "cloud": {"layout": "file", "path": str(a / "old.npz")},
                                               "stokes": {}}))
    arrays = _arrays(scene)
    assert arrays.region.describe() == {"mesh": {"path": str(a / "meshes" / "capsule.stl")}}
    # the mesh gone: validate refuses the reload, as run does (it said ok)
    (a / "meshes" / "capsule.stl").rename(a / "moved.stl")
    assert main(["validate", "reload.yaml"]) == 2


def _write(path, data):
    import yaml

    path.write_text(yaml.safe_dump(data))
    return path


def test_a_file_node_outside_its_domain_is_named_in_file_order(tmp_path):
    """A hostile user's find: such a node was named by its index after the added layers and the spatial reordering
    (node 3205 of a 1500-row file) and the domain by its bounding box, which contained the node. Now the index is
    the file's and the domain is the mapping given."""
    rng = np.random.default_rng(3)
    r, t = 0.45 * np.sqrt(rng.random(200)), 2 * np.pi * rng.random(200)
    x = np.stack([0.5 + r * np.cos(t), 0.5 + r * np.sin(t)], axis=1)
    x[57] = [0.9, 0.9]   # inside the disc's bounding box, outside the disc
    path = tmp_path / "c.csv"
    np.savetxt(path, x, delimiter=",", header="x,y", comments="")
    scene = _scene({"layout": "file", "path": str(path), "domain": DISC, "boundary_layers": 2}, stokes={})
    with pytest.raises(CloudError, match=r"moving node 57 \(0-based, in file order\) at \[0.9, 0.9\] is outside the "
                                         r'domain \{"disc": \{"centre": \[0.5, 0.5\], "radius": 0.5\}\} \(1 such'):
        _arrays(scene)


@pytest.mark.parametrize("inner,n,refused", [(0.4999, 500, True), (0.3, 500, False), (0.49, 4000, False)])
def test_a_domain_thinner_than_a_node_spacing_is_refused(inner, n, refused):
    """An annulus 1e-4 wide (0.05 dx half-width at 500 nodes) is refused naming cloud.domain and cloud.n: before
    2026-12-25 it was built, and relaxation left 133 of its 500 moving nodes outside (the grid of phi, of cells dx/4,
    cannot resolve it). An annulus 0.01 wide with dx = 0.0025 (half-width 2 dx) is built, as is a wide one."""
    from taichi_sph.core.build import check_thickness
    from taichi_sph.core.domain_spec import domain_from_spec
    from taichi_sph.core.sampling import fill

    domain = {"difference": [DISC, {"disc": {"centre": [0.5, 0.5], "radius": inner}}]}
    says = (r"cloud.domain: the domain is too thin for cloud.n = 500: its largest inscribed half-width max\(-phi\) is "
            r"about 5e-05 \(0.0\d+ dx\), less than dx/2 .* more nodes \(about cloud.n >= ")
    if refused:
        with pytest.raises(SceneError, match=says):   # validate (app.scene), before any node is placed
            _scene({"layout": "halton", "n": n, "boundary_layers": 1, "domain": domain})
        region = domain_from_spec(domain, 2)
        interior, dx = fill(region, "halton", n, np.random.default_rng(0))
        with pytest.raises(CloudError, match=says):   # and where the run builds the cloud
            check_thickness(region, interior, dx, n)
    else:
        assert _arrays(_scene({"layout": "halton", "n": n, "boundary_layers": 1, "domain": domain})).n_interior == n


@pytest.mark.parametrize("inner,refused", [(0.4999, True), (0.45, False)])
def test_a_cloud_file_in_a_domain_thinner_than_its_spacing_is_refused(tmp_path, inner, refused):
    """A review's find: a generated cloud in a thin domain was refused, a cloud file given the same domain was not
    checked. 500 moving nodes on the mid-line of the annulus, V = |Omega| / 500: 1e-4 wide, a half-width of 0.06 dx,
    refused by validate and by the run, naming the file; 0.05 wide (1.6 dx) accepted."""
    from taichi_sph.app.scene import load_scene

    domain = {"difference": [DISC, {"disc": {"centre": [0.5, 0.5], "radius": inner}}]}
    t = np.linspace(0, 2 * np.pi, 500, endpoint=False)
    r = 0.5 * (0.5 + inner)
    x = np.stack([0.5 + r * np.cos(t), 0.5 + r * np.sin(t)], axis=1)
    np.savez(tmp_path / "c.npz", x=x, volume=np.full(500, np.pi * (0.25 - inner**2) / 500), fixed=np.zeros(500, bool))
    (tmp_path / "s.yaml").write_text(f"cloud: {{layout: file, path: c.npz, domain: {json.dumps(domain)}, "
                                     "boundary_layers: 1}\nstokes: {}\n")
    says = (r"cloud.domain: the domain is too thin for the 500 moving nodes of cloud.path .*c.npz: its largest "
            r"inscribed half-width max\(-phi\) is about 5e-05 \(0.06\d* dx\).* a finer cloud \(about ")
    if not refused:
        scene = load_scene(tmp_path / "s.yaml")
        assert _arrays(scene).n_interior == 500
        return
    with pytest.raises(SceneError, match=says):   # validate
        load_scene(tmp_path / "s.yaml")
    from taichi_sph.config import CloudConfig, KernelConfig

    cfg = CloudConfig(layout="file", path=str(tmp_path / "c.npz"), domain=domain, boundary_layers=1)
    with pytest.raises(CloudError, match=says):   # the run's build of the cloud
        build_cloud(cfg, 2, KernelConfig(), ["class"], 0)


def test_validate_refuses_a_cloud_file_outside_its_domain_as_run_does(tmp_path):
    """validate read the file and said ok; run refused its moving nodes outside the domain given for it, or stored
    in it (a relaxed_cloud.npz whose nodes had left a thin mesh: a hostile user's find, 2026-12-25)."""
    from taichi_sph.app.scene import load_scene
    from taichi_sph.core.sampling import fill

    x, dx = fill(Ball([0.5, 0.5], 0.5), "halton", 400, np.random.default_rng(0))
    x[7] = [0.95, 0.95]   # outside the disc, not fixed
    np.savez(tmp_path / "c.npz", x=x, volume=np.full(400, dx * dx), fixed=np.zeros(400, bool))
    (tmp_path / "s.yaml").write_text(f"cloud: {{layout: file, path: c.npz, domain: {json.dumps(DISC)}}}\nstokes: {{}}\n")
    with pytest.raises(SceneError, match=r"moving node 7 \(0-based, in file order\) at \[0.95, 0.95\] is outside the "
                                         r'domain \{"disc"'):
        load_scene(tmp_path / "s.yaml")
