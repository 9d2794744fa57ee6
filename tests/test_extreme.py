"""Extreme clouds (scenes/extreme/): each gives a clear error naming the node or key, or a documented result.

The clouds are the committed .npz files written by scenes/extreme/make_clouds.py (checked to be
reproducible). Refusals are checked through the command line (exit 2, the message, no output folder);
accepted cases against an independent oracle (taichi_sph.reference, exact identities, round-off on lattices).
"""

import json
import re
import resource
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from taichi_sph import reference
from taichi_sph.app.cli import main
from taichi_sph.core.cloud import Cloud
from taichi_sph.errors import CloudError
from taichi_sph.core.build import load_cloud
from taichi_sph.core.layouts import CloudArrays, check_cloud, make_cloud
from taichi_sph.operators.gradients import Operators, SingularBError

ROOT = Path(__file__).resolve().parents[1]
EXTREME = ROOT / "scenes" / "extreme"
sys.path.insert(0, str(EXTREME))
import make_clouds  # noqa: E402

GRADIENTS = ("class", "r0", "r1")


def run(name: str, tmp_path: Path, capsys, *args: str) -> tuple[int, str, dict | None]:
    """Run scenes/extreme/<name>.yaml in-process; (exit status, stderr, metrics or None)."""
    out = tmp_path / name
    rc = main(["run", str(EXTREME / f"{name}.yaml"), "--out", str(out), "--quiet", *args])
    err = capsys.readouterr().err
    metrics = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").is_file() else None
    return rc, err, metrics


def refused(name: str, tmp_path: Path, capsys) -> str:
    """A scene refused before any stage computes: exit 2, no output folder, no staging folder; returns the message."""
    rc, err, metrics = run(name, tmp_path, capsys)
    assert rc == 2, err
    assert metrics is None and not (tmp_path / name).exists() and not (tmp_path / f"{name}.staging").exists()
    assert "Traceback" not in err
    return err


def ops_of(arrays: CloudArrays, **kw) -> Operators:
    cloud = Cloud(arrays, **kw)
    cloud.rebuild()
    return Operators(cloud)


def arrays_of(d: dict) -> CloudArrays:
    return CloudArrays(x=d["x"], volume=d["volume"], fixed=d["fixed"], domain=d["domain"])


def test_committed_clouds_are_reproduced_by_make_clouds(tmp_path):
    built = make_clouds.build(tmp_path)
    total = 0
    for name, path in built.items():
        committed = EXTREME / "clouds" / f"{name}.npz"
        total += committed.stat().st_size
        a, b = np.load(committed), np.load(path)
        assert sorted(a.files) == sorted(b.files) == ["domain", "fixed", "volume", "x"]
        for key in a.files:
            np.testing.assert_array_equal(a[key], b[key], err_msg=f"{name}.{key}")
    assert total < 100 * 1024


# ---------------------------------------------------------------------------------------------
# refused at the start of `run` (exit 2), naming the node or the key


def test_duplicate_nodes_are_refused_naming_both(tmp_path, capsys):
    err = refused("duplicates", tmp_path, capsys)
    x = np.load(EXTREME / "clouds" / "duplicates.npz")["x"]
    assert f"node 196 (0-based, in file order) coincides with node 7 at {x[7].tolist()} (1 of 197 nodes" in err
    # a near-duplicate (1e-12 dx apart) is the same zero-distance problem; so is a pair of fixed nodes
    base = make_clouds.base()
    for i in (7, int(np.flatnonzero(base.fixed)[0])):
        x2 = np.vstack([base.x, base.x[i] + 1e-13])
        c = CloudArrays(x=x2, volume=np.append(base.volume, base.volume[i]), fixed=np.append(base.fixed, base.fixed[i]),
                        domain=base.domain)
        with pytest.raises(CloudError, match=rf"nodes {i} and {len(base.x)} coincide"):
            check_cloud(c)


def test_nodes_that_float64_rounded_together_are_named_as_such(tmp_path):
    # 400 distinct nodes of the unit square at 1e15 (f64 resolves 0.125 there) are written as repeats; at 1e9 a real
    # repeat gets no such hint (1.2e-7 is 2e-6 of the spacing 0.05)
    from taichi_sph.core.readers import read_cloud
    u = np.random.default_rng(0).random((400, 2))
    for far, hinted in ((1e15, True), (1e9, False)):
        x = u + far
        x[5] = x[4]
        path = tmp_path / f"far{far:.0e}.csv"
        np.savetxt(path, x, delimiter=",", header="x,y", comments="")
        with pytest.raises(CloudError, match="coincides with node") as info:
            read_cloud(path, 2)
        assert ("where float64 resolves only 0.125, 2.5 of the mean node spacing 0.05" in str(info.value)) == hinted
        assert ("float64 resolves" in str(info.value)) == hinted


def test_volumes_larger_than_the_cloud_are_named_not_called_duplicates():
    """A hostile user's find: volumes of 1e300 in a file made dx = 1e150, and every pair of nodes 0.05 apart was
    refused as coinciding within 1e-9 dx (79800 duplicate pairs)."""
    base = make_clouds.base()
    c = CloudArrays(x=base.x, volume=np.full(len(base.x), 1e300), fixed=base.fixed, domain=base.domain,
                    layout="file")
    with pytest.raises(CloudError, match=r"cloud: the volumes \(mean 1e\+300 over the \d+ moving nodes\) give a node "
                                         r"spacing \(mean V\)\^\(1/d\) = 1e\+150, more than ten times what the "
                                         r"whole cloud spans"):
        check_cloud(c)
    check_cloud(base)   # the same nodes with their own volumes pass


def test_node_with_no_neighbour_is_refused_naming_it(tmp_path, capsys):
    err = refused("lonely", tmp_path, capsys)
    assert ("cloud: node 0 at [0.5, 0.5] has no neighbour within the support R = 0.24 (1 such nodes): "
            "h is too small for this cloud (kernel.h_factor = 1.2, h = 0.12), or the node is isolated") in err


def test_moving_node_outside_the_domain_is_refused_naming_it(tmp_path, capsys):
    err = refused("outside", tmp_path, capsys)
    assert ('outside.npz: moving node 3 (0-based, in file order) at [1.5, 0.5] is outside the domain {"box": {"min": '
            '[0.0, 0.0], "max": [1.0, 1.0]}} (1 such nodes)') in err
    # fixed nodes outside the domain are normal (boundary layers): the base cloud passes
    check_cloud(make_clouds.base())


def test_h_so_small_that_no_node_has_a_neighbour(tmp_path, capsys):
    err = refused("tiny_h", tmp_path, capsys)
    assert "has no neighbour within the support R = 0.004 (196 such nodes)" in err   # all 100 + 96 nodes
    assert "(kernel.h = 0.002)" in err


def test_h_so_large_the_search_is_quadratic_is_refused_before_allocating(tmp_path):
    # in a subprocess, so that its peak memory can be read: the 4.9 GiB table is never allocated
    res = subprocess.run([sys.executable, "-m", "taichi_sph", "run", str(EXTREME / "huge_h.yaml"), "--out",
                          str(tmp_path / "huge"), "--quiet"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 2, res.stderr
    assert ("kernel.h_factor: the support R = 100 dx gives about 31416 neighbours per node, more than 4096: the "
            "neighbour search would be nearly O(N^2)") in res.stderr   # by the budget, before the cloud is built
    peak_kib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    assert peak_kib < 1.5 * 2**20, f"peak {peak_kib / 2**20:.2f} GiB"   # far below the table's 4.9 GiB
    assert not (tmp_path / "huge").exists()


def test_collinear_r1_neighbourhood_is_refused_naming_the_node(tmp_path, capsys):
    err = refused("collinear_r1", tmp_path, capsys)
    assert ("r1: the matrix B^-1 of eq. 9 is singular or nearly so at fixed node 196 (x = [0.2, -0.6], "
            "2 neighbours; 4 such nodes)") in err


def test_coplanar_slab_without_layers_is_refused_for_r1():
    """A slab one lattice layer thick with no fixed layers: every neighbourhood is planar, B is singular."""
    a = make_cloud("cartesian", 3, 3000, [[0, 0, 0], [1, 1, 0.01]], layers=0)
    ops = ops_of(a)
    with pytest.raises(SingularBError, match=r"moving node 0 .* 4489 such nodes\): its neighbours are collinear/coplanar"):
        ops.b_matrices()
    assert ops.stokes_stats("class")["max"] > 0   # class needs no B: it still runs


# ---------------------------------------------------------------------------------------------
# accepted, with a documented result


def test_collinear_line_without_r1_runs_and_changes_nothing(tmp_path, capsys):
    rc, err, m = run("collinear_class", tmp_path, capsys)
    assert rc == 0, err
    ref = ops_of(make_clouds.base())   # the same cloud without the line: nobody sees the line
    for g in ("class", "r0"):
        assert m["stokes"][g]["max"] == pytest.approx(ref.stokes_stats(g)["max"], rel=1e-12)


def test_ill_conditioned_r1_neighbourhood_is_accepted_and_still_exact(tmp_path, capsys):
    rc, err, m = run("ill_conditioned", tmp_path, capsys)
    assert rc == 0, err
    arrays = arrays_of(make_clouds.antenna(make_clouds.ILL_EPS))
    ops = ops_of(arrays)
    b = ops.b_matrices().to_numpy()
    line = slice(len(arrays.x) - make_clouds.ANTENNA, None)
    cond = np.linalg.cond(b[line])
    assert cond.max() > 3e7 and cond.min() > 1e6 and np.all(np.isfinite(b))   # badly conditioned (3.6e7, 2.9e6), accepted
    f = 2.0 * arrays.x[:, 0] - 3.0 * arrays.x[:, 1] + 0.5
    err_lin = np.abs(ops.gradient("r1", f)[line] - [2.0, -3.0]).max()
    assert err_lin < 1e-9   # R1 is exact on linear fields there; measured 7e-12 (cond 3.6e7 x 1e-16 x |f|)
    ref = ops_of(make_clouds.base())
    for g in GRADIENTS:   # the moving nodes do not see the line: their defaults are the plain cloud's
        assert m["stokes"][g]["mean"] == pytest.approx(ref.stokes_stats(g)["mean"], rel=1e-12)
    # three times closer to collinear (cond ~3e8, beyond the 1e-8 relative-determinant limit): refused
    with pytest.raises(SingularBError, match="fixed node 196"):
        ops_of(arrays_of(make_clouds.antenna(make_clouds.ILL_EPS / 3))).b_matrices()


def test_nine_node_cloud(tmp_path, capsys):
    rc, err, m = run("nine_nodes", tmp_path, capsys)
    assert rc == 0, err
    assert m["cloud"]["n_interior"] == 9 and m["cloud"]["n_total"] == 49
    assert m["stokes"]["class"]["max"] < 1e-13 and m["stokes"]["r0"]["max"] < 1e-13   # complete lattice: round-off
    assert 0.05 < m["stokes"]["r1"]["max"] < 0.2                                       # measured 0.1227
    # enough layers for r1 (auto: twice the support) bring r1 to round-off as well
    auto = make_cloud("cartesian", 2, 9, [[0, 0], [1, 1]], layers=5)
    assert ops_of(auto).stokes_stats("r1")["max"] < 1e-13
    # 9 Halton nodes: finite, ordinary values
    s = ops_of(make_cloud("halton", 2, 9, [[0, 0], [1, 1]], layers=2)).stokes_stats("r1")
    assert np.isfinite(s["max"]) and s["max"] < 10


def test_whole_cloud_one_neighbourhood_equals_brute_force(tmp_path, capsys):
    rc, err, m = run("one_neighbourhood", tmp_path, capsys)
    assert rc == 0, err
    assert m["cloud"]["max_neighbours"] == m["cloud"]["n_total"] - 1 == 121
    a = make_cloud("halton", 2, 50, [[0, 0], [1, 1]], layers=2, seed=0)
    pairs = reference.Pairs(a.x, a.volume, "wendland_c2", m["cloud"]["h"])
    for g in GRADIENTS:
        s = np.linalg.norm(reference.dual_one(pairs, g)[~a.fixed], axis=1)
        assert m["stokes"][g]["max"] == pytest.approx(s.max(), rel=1e-10)   # different summation order only


def test_clustered_cloud_grows_the_table_and_stays_exact(tmp_path, capsys):
    arrays = load_cloud(EXTREME / "clouds" / "clustered.npz")
    cloud = Cloud(arrays)
    initial = cloud.capacity
    cloud.rebuild()
    assert cloud.max_neighbours > 20 * initial / 1.5 and cloud.capacity >= cloud.max_neighbours
    count, nbr = cloud.neighbour_lists()
    tree = cKDTree(arrays.x)
    want = tree.query_ball_point(arrays.x, cloud.radius * (1 - 1e-12))   # strict < R, as the cell list
    for i in range(0, arrays.n_total, 7):   # every 7th node: the same neighbour set, none lost
        assert set(nbr[i, :count[i]].tolist()) == set(want[i]) - {i}
    assert np.array_equal(count, np.array([len(w) - 1 for w in want]))
    ops = Operators(cloud)
    pairs = reference.Pairs(arrays.x, arrays.volume, "wendland_c2", cloud.h)
    for g in GRADIENTS:
        got, ref = ops.stokes_default(g), reference.dual_one(pairs, g)
        scale = np.abs(ref).max()
        assert np.abs(got - ref).max() < 1e-11 * scale   # same terms, other order: round-off of the largest sums
    rc, err, m = run("clustered", tmp_path, capsys)
    assert rc == 0, err
    assert m["cloud"]["max_neighbours"] == cloud.max_neighbours


def test_unequal_volumes_keep_every_identity(tmp_path, capsys):
    rc, err, m = run("unequal_volumes", tmp_path, capsys)
    assert rc == 0, err
    a = load_cloud(EXTREME / "clouds" / "unequal_volumes.npz")
    assert np.ptp(a.volume) > 0.9 * a.volume.mean()                      # really unequal (+-50%)
    assert m["cloud"]["dx"] == pytest.approx(np.mean(a.volume[~a.fixed]) ** 0.5, rel=1e-14)
    ops = ops_of(a)
    pairs = reference.Pairs(a.x, a.volume, "wendland_c2", ops.cloud.h)
    for g in GRADIENTS:   # the actual volumes enter every sum: the reference with the same V agrees
        s = np.linalg.norm(reference.dual_one(pairs, g)[~a.fixed], axis=1)
        assert m["stokes"][g]["mean"] == pytest.approx(s.mean(), rel=1e-12)
    d_class, d_r0 = ops.stokes_default("class"), ops.stokes_default("r0")
    assert np.abs(d_r0 - 2 * d_class).max() < 1e-12 * np.abs(d_class).max()   # r0* 1 = 2 class* 1
    f = 2.0 * a.x[:, 0] - 3.0 * a.x[:, 1] + 0.5
    assert np.abs(ops.gradient("r1", f) - [2.0, -3.0]).max() < 1e-11          # R1 exact on linear fields
    rng = np.random.default_rng(3)
    f, gfield = rng.standard_normal(a.n_total), rng.standard_normal(a.n_total)
    for g in GRADIENTS:   # summation by parts (eq. 3): sum_i V_i (g_i grad_i f + f_i grad*_i g) = 0
        lhs = a.volume[:, None] * (gfield[:, None] * ops.gradient(g, f) + f[:, None] * ops.dual_gradient(g, gfield))
        scale = np.abs(a.volume[:, None] * gfield[:, None] * ops.gradient(g, f)).sum()
        assert np.abs(lhs.sum(axis=0)).max() < 1e-12 * scale, g
    # the same positions with equal volumes give another default: volumes are data, not decoration
    eq = CloudArrays(x=a.x, volume=np.full(a.n_total, a.volume.mean()), fixed=a.fixed, domain=a.domain)
    assert abs(ops_of(eq).stokes_stats("class")["mean"] - m["stokes"]["class"]["mean"]) > 0.05


def test_thin_3d_slab(tmp_path, capsys):
    rc, err, m = run("thin_slab", tmp_path, capsys)
    assert rc == 0, err
    assert m["cloud"]["dim"] == 3 and m["cloud"]["n_interior"] == 31 * 31 * 3
    assert m["stokes"]["class"]["max"] < 1e-12 and m["stokes"]["r0"]["max"] < 1e-12   # lattice: round-off
    assert np.isfinite(m["stokes"]["r1"]["max"]) and m["stokes"]["r1"]["max"] < 5       # measured 1.11
    # one lattice layer thick (m_z = 1), two fixed layers: still runs, class at round-off
    a = make_cloud("cartesian", 3, 3000, [[0, 0, 0], [1, 1, 0.01]], layers=2)
    ops = ops_of(a)
    assert a.n_interior == 67 * 67 and ops.stokes_stats("class")["max"] < 1e-11


def test_f32_against_f64_on_the_same_scene(tmp_path, capsys):
    """The figure-1 cloud in both precisions: f64 in this process, f32 in a subprocess (one precision per process)."""
    fields = {}
    rc, err, m = run("f32_vs_f64", tmp_path, capsys, "--precision", "f64")
    assert rc == 0, err
    fields["f64"] = (m, np.load(tmp_path / "f32_vs_f64" / "fields.npz"))
    out = tmp_path / "f32"
    res = subprocess.run([sys.executable, "-m", "taichi_sph", "run", str(EXTREME / "f32_vs_f64.yaml"), "--out",
                          str(out), "--precision", "f32", "--quiet"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    fields["f32"] = (json.loads((out / "metrics.json").read_text()), np.load(out / "fields.npz"))
    assert fields["f64"][0]["precision"] == "f64" and fields["f32"][0]["precision"] == "f32"
    (m64, f64), (m32, f32) = fields["f64"], fields["f32"]
    moving = ~f64["fixed"].astype(bool)
    for g in GRADIENTS:
        rel = abs(m32["stokes"][g]["mean"] - m64["stokes"][g]["mean"]) / m64["stokes"][g]["mean"]
        assert 0 < rel < 1e-5            # measured 0.9-1.6e-7: f32 round-off, averaged over 2500 nodes
        per_node = np.abs(f32[f"stokes_{g}"] - f64[f"stokes_{g}"])[moving].max() / m64["stokes"][g]["mean"]
        assert 1e-8 < per_node < 1e-3    # measured ~9e-6 of the mean (|grad*1| sums ~100 terms of size ~1/h)


# ---------------------------------------------------------------------------------------------
# stiff cases: a step beyond the stability bound is refused (exit 2) or, once running, stopped (exit 1);
# never a NaN written


def failed_run(name: str, tmp_path: Path, capsys) -> tuple[str, dict]:
    """A run that starts and is stopped: exit 1, DIR not created, the staging record says failed (strict JSON)."""
    rc, err, _ = run(name, tmp_path, capsys)
    assert rc == 1, err
    assert not (tmp_path / name).exists() and "Traceback" not in err

    def refuse(token):
        raise AssertionError(f"non-finite {token} written")
    staged = json.loads((tmp_path / f"{name}.staging" / "metrics.json").read_text(), parse_constant=refuse)
    assert staged["status"] == "failed" and "advect" not in staged   # no result section from the failed stage
    return err, staged


def test_fixed_advect_step_beyond_the_bound_is_refused_with_the_bound(tmp_path, capsys):
    err = refused("advect_dt_beyond_bound", tmp_path, capsys)
    assert "advect.dt: 0.05 is beyond the stability bound dt <= 0.002268 of rk4" in err
    # the bound is the estimated one: about 2.785 / (1.5 rho) with rho ~ 3 gamma / h^2 (docs/conventions.md §2)
    h = 0.06
    assert 0.6 * 2.785 / (1.5 * 3.0 / h**2) < 0.002268 < 1.2 * 2.785 / (1.5 * 3.0 / h**2)


def test_unchecked_fixed_step_blows_up_and_is_stopped(tmp_path, capsys):
    err, staged = failed_run("advect_unchecked_blowup", tmp_path, capsys)
    # the step, the time and the node (measured: step 1, t = 0, node 98 escaping the support of all others)
    assert re.search(r"error during the run: RunError: advect: blow-up at step \d+, t = [-+.e\d]+.*node \d+ at \[",
                     err), err
    assert staged["error"].startswith("RunError: advect: blow-up at step")


def test_adaptive_run_that_diverges_is_stopped(tmp_path, capsys):
    err, staged = failed_run("advect_adaptive_diverges", tmp_path, capsys)
    # measured: stopped at step 2, t = 0.00183506 (the controller grew dt fivefold), node 98 named
    assert re.search(r"RunError: advect: blow-up at step \d+, t = [-+.e\d]+.*node \d+ at \[", err), err
    assert "cloud" in staged and "cloud" in staged["timings"]            # what finished is recorded


def test_relax_step_far_too_large_is_cut_by_the_step_rule(tmp_path, capsys):
    rc, err, m = run("relax_step_huge", tmp_path, capsys)
    assert rc == 0, err
    r = m["relax"]
    assert r["step"] == 1e6 and r["converged"] and r["rejected"] > 0     # asked 1e6, backtracked
    steps = [row[5] for row in r["history"][1:]]
    assert steps and max(steps) <= 2.0                                    # the steps taken: O(1) h^2, not 1e6 h^2
    v = [row[4] for row in r["history"]]
    assert all(b < a for a, b in zip(v, v[1:]))                           # V falls at every accepted step (eq. 19)
    assert r["final"]["max"] <= 1.0 < r["initial"]["max"]
    assert m["stokes"]["class"]["max"] == pytest.approx(r["final"]["max"], rel=1e-12)


def test_relax_fire_step_far_too_large_stops_with_a_message(tmp_path, capsys):
    """FIRE cannot adapt from dt_max = 1e6 h: it stops (never loops to max_iterations or writes a NaN)."""
    rc, err, m = run("relax_fire_step_huge", tmp_path, capsys)
    if rc == 0:   # measured: stopped after `patience` (50) iterations, converged false, "stagnated: ..."
        r = m["relax"]
        assert r["converged"] or (r["message"].startswith("stagnated") and r["iterations"] < 2000)
        assert all(np.isfinite(v) for v in r["final"].values())
    else:         # a stricter step rule may refuse it (exit 2) or stop it (exit 1): the message names the step
        assert rc in (1, 2) and "relax" in err and "Traceback" not in err, err
