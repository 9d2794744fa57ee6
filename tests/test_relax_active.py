"""FIRE on an active set (taichi_sph/relax/active.py): the threshold on the whole cloud, its invariants, reproducibility."""

import copy

import numpy as np
import pydantic
import pytest

from taichi_sph import reference
from taichi_sph.config import RelaxConfig
from taichi_sph.core.cloud import Cloud
from taichi_sph.core.layouts import make_cloud
from taichi_sph.operators.gradients import Operators
from taichi_sph.config import RELAX_SKIN as SKIN
from taichi_sph.relax import RelaxProblem, relax_cloud
from taichi_sph.relax.active import ACTIVE, Active


def _setup(n=1500, seed=0):
    arrays = make_cloud("halton", 2, n, [[0.0, 0.0], [1.0, 1.0]], layers=2, seed=seed)
    cloud = Cloud(arrays)
    cloud.rebuild()
    return arrays, cloud, Operators(cloud)


def _stokes(cloud, arrays, gradient):
    """|grad*_i 1| of the moving nodes by the independent NumPy reference, at the cloud's current positions."""
    s = reference.stokes_default(cloud.x.to_numpy(), arrays.volume, gradient, "wendland_c2", cloud.h)
    return np.linalg.norm(s, axis=1)[~arrays.fixed]


@pytest.mark.parametrize("gradient, threshold", [("class", 0.3), ("r1", 1.0)])
def test_reaches_the_threshold_on_the_whole_cloud_like_fire(gradient, threshold):
    """Converged by the NumPy reference on every moving node, the reported max is that max, FIRE reaches the same
    threshold from the same cloud; frozen nodes existed (some evaluations covered part of the cloud only)."""
    arrays, cloud, ops = _setup()
    x0 = cloud.x.to_numpy()
    res = relax_cloud(cloud, ops, RelaxConfig(gradient=gradient, threshold=threshold, method="active",
                                              max_iterations=2000), track_functional=False)
    assert res.converged, res.message
    s = _stokes(cloud, arrays, gradient)
    assert s.max() <= threshold * (1 + 1e-12)
    assert abs(res.final["max"] - s.max()) <= 1e-10 * s.max()
    assert res.equivalent_evaluations < res.gradient_evaluations     # some evaluations were partial
    assert res.details["drift"] <= 1e-12 * res.initial["max"]         # kept values = re-evaluated ones
    out = cloud.x.to_numpy()
    assert np.array_equal(out[arrays.fixed].view(np.int64), x0[arrays.fixed].view(np.int64))   # bit for bit
    arrays2, cloud2, ops2 = _setup()
    fire = relax_cloud(cloud2, ops2, RelaxConfig(gradient=gradient, threshold=threshold, method="fire",
                                                 max_iterations=2000), track_functional=False)
    assert fire.converged and fire.final["max"] <= threshold and res.final["max"] <= threshold


@pytest.mark.parametrize("gradient, threshold, n, share", [("class", 0.3, 800, 0.5), ("class", 0.3, 800, 0.0),
                                                            ("r1", 0.3, 2500, 0.975), ("r1", 0.3, 2500, 0.0),
                                                            ("r1", 0.3, 2500, 2.0)])
def test_only_the_active_set_moves_and_kept_values_are_exact(monkeypatch, gradient, threshold, n, share):
    """At every step only the nodes in A at its start move (frozen and fixed ones bit for bit), and the kept grad*1
    on every moving node, hence the statistics the stopping rule sees, equal the NumPy reference at the new point;
    A grew between selections (class) or was re-selected (r1, its B set and E with it: a node missed there would keep
    a stale value). E evaluated by the cell walk (share 0), on the skin list (share 2) or by either as its size
    says (class 0.5, r1 0.975: both used, r1's kept B and s1 handed from one to the other, both ways)."""
    from taichi_sph.relax import active

    monkeypatch.setattr(active, "WALK_SHARE", {gradient: share})
    used = {"walk": 0, "table": 0}
    nodes = {"b": 0, "dual": 0}   # the nodes each kernel sums, against the run's count of its work
    table, table_b = active._dual_one_on, active._b_on

    def counted(*a):
        used["table"] += 1
        nodes["dual"] += a[1]
        return table(*a)

    def counted_b(*a):
        nodes["b"] += a[1]
        return table_b(*a)

    monkeypatch.setattr(active, "_dual_one_on", counted)
    monkeypatch.setattr(active, "_b_on", counted_b)
    arrays, cloud, _ = _setup(n=n)
    config = RelaxConfig(gradient=gradient, threshold=threshold, method="active", active_every=15)
    p = RelaxProblem(cloud, gradient, SKIN * cloud.dx)
    red = p.evaluate()
    stats = p.stats(red)
    m = Active(p, config, p.step_stiffness(), red)
    walk_dual, walk_b = p.walk.dual_one, p.walk.b_matrices
    equivalent0 = p.equivalent

    def walked(out, ids=None, n_ids=0):
        used["walk"] += ids is not None
        nodes["dual"] += cloud.n if ids is None else n_ids
        return walk_dual(out, ids, n_ids)

    def walked_b(ids=None, n_ids=0):
        nodes["b"] += cloud.n if ids is None else n_ids
        return walk_b(ids, n_ids)

    p.walk.dual_one, p.walk.b_matrices = walked, walked_b
    moving = ~arrays.fixed
    frozen_steps = 0
    for it in range(150):
        x_before, active_before = cloud.x.to_numpy(), m.mark.to_numpy() == ACTIVE
        stats = m.step(it, stats).stats
        x_after = cloud.x.to_numpy()
        still = ~active_before
        assert np.array_equal(x_after[still].view(np.int64), x_before[still].view(np.int64)), it
        frozen_steps += int((still & moving).any())
        ref = reference.stokes_default(x_after, arrays.volume, gradient, "wendland_c2", cloud.h)
        kept = p.g.to_numpy()
        scale = np.abs(ref).max()
        assert np.abs(kept[moving] - ref[moving]).max() <= 1e-11 * scale, it
        assert abs(stats["max"] - np.linalg.norm(ref[moving], axis=1).max()) <= 1e-11 * scale, it
        if stats["max"] <= threshold:
            break
    assert stats["max"] <= threshold
    assert frozen_steps > 5          # the invariant was exercised on steps with frozen moving nodes
    if gradient == "class":
        assert m.added > 0                       # ... on growths of A
    else:
        assert len(m.active_sizes) > m.checks    # ... on selections between global checks
    assert used["walk"] > 0 if share != 2.0 else used["walk"] == 0
    assert used["table"] > 0 if share != 0.0 else used["table"] == 0
    # the equivalent evaluations are the nodes summed (r1: B and the dual, each half an evaluation's work) over N
    work = 0.5 * (nodes["b"] + nodes["dual"]) if gradient == "r1" else nodes["dual"]
    assert p.equivalent - equivalent0 == pytest.approx(work / cloud.n, rel=1e-12)


@pytest.mark.parametrize("gradient", ["class", "r1"])
def test_while_most_of_the_cloud_is_above_the_level_active_is_fire(gradient):
    """A raw Halton cloud has every moving node above the level: the sets are the whole cloud (active.WHOLE: A = E =
    the moving nodes, no rings), so the first steps are FIRE's up to summation order, and kept grad*1 is exact."""
    runs = []
    for method in ("active", "fire"):
        arrays, cloud, ops = _setup(n=900, seed=4)
        res = relax_cloud(cloud, ops, RelaxConfig(gradient=gradient, threshold=0.3, method=method,
                                                  max_iterations=8), track_functional=False)
        runs.append((cloud.x.to_numpy(), res))
    (xa, ra), (xf, rf) = runs
    moving = ~arrays.fixed
    assert ra.details["active_sizes"][0][1:] == [int(moving.sum())] * 2
    assert ra.iterations == rf.iterations == 8
    assert np.abs(xa - xf).max() <= 1e-12 * cloud.dx
    assert np.abs(xa - arrays.x)[moving].max() > 0.1 * cloud.dx          # the nodes did move
    ref = np.linalg.norm(reference.stokes_default(xa, arrays.volume, gradient, "wendland_c2", cloud.h), axis=1)
    assert abs(ra.final["max"] - ref[moving].max()) <= 1e-11 * ref[moving].max()


def test_whole_cloud_share_is_per_gradient(monkeypatch):
    """active.WHOLE is read for the run's gradient: another gradient's share leaves a class run bit for bit as it
    was, class's own share changes it (5 % by default for class and r0, half for r1)."""
    from taichi_sph.relax import active

    assert active.WHOLE == {"class": 0.05, "r0": 0.05, "r1": 0.5}
    runs = []
    for whole in ({"class": 0.05, "r0": 0.05, "r1": 0.5}, {"class": 0.05, "r0": 0.9, "r1": 0.0},
                  {"class": 0.5, "r0": 0.05, "r1": 0.5}):
        monkeypatch.setattr(active, "WHOLE", whole)
        arrays, cloud, ops = _setup(n=2500, seed=1)
        res = relax_cloud(cloud, ops, RelaxConfig(gradient="class", threshold=0.3, method="active"),
                          track_functional=False)
        runs.append((cloud.x.to_numpy(), res.details["active_sizes"]))
    assert np.array_equal(runs[0][0].view(np.int64), runs[1][0].view(np.int64)) and runs[0][1] == runs[1][1]
    assert runs[0][1] != runs[2][1] and not np.array_equal(runs[0][0], runs[2][0])


@pytest.mark.parametrize("gradient, threshold", [("class", 0.3), ("r1", 0.5)])
def test_bitwise_reproducible_and_resumable(gradient, threshold):
    """Two runs give the same positions and history bit for bit; a run resumed from its state at iteration 25 (the
    sets still the whole cloud) or at the first later iteration whose sets are not, ends where the uninterrupted
    run ends."""
    config = RelaxConfig(gradient=gradient, threshold=threshold, method="active", active_every=20)
    saved = {}

    def checkpoint(it, _, state, force=False):
        if it >= 25:
            st = state()
            whole = st["meta"]["method"]["whole"]
            if whole not in saved:
                saved[whole] = copy.deepcopy(st)

    outs = []
    for k in range(2):
        arrays, cloud, ops = _setup(n=1200, seed=3)
        res = relax_cloud(cloud, ops, config, checkpoint=checkpoint if k == 0 else None)
        outs.append((cloud.x.to_numpy(), res))
    (xa, ra), (xb, rb) = outs
    assert ra.converged and ra.iterations > 25
    assert np.array_equal(xa.view(np.int64), xb.view(np.int64))
    assert ra.history == rb.history and ra.equivalent_evaluations == rb.equivalent_evaluations
    assert set(saved) == {True, False}
    assert saved[True]["meta"]["it"] == 25 < saved[False]["meta"]["it"]
    for state in saved.values():
        arrays, cloud, ops = _setup(n=1200, seed=3)
        rc = relax_cloud(cloud, ops, config, resume=state)
        assert np.array_equal(cloud.x.to_numpy().view(np.int64), xa.view(np.int64))
        assert rc.iterations == ra.iterations and rc.history == ra.history


@pytest.mark.parametrize("gradient, threshold", [("class", 0.3), ("r1", 1.0)])
def test_selections_from_the_previous_set_are_those_from_all_nodes(monkeypatch, gradient, threshold):
    """New sets walked from the previous E alone (active.SUBSET = 1) move the nodes bit for bit as the O(N)
    selections (SUBSET = 0): the same sets in the same order; the mean and RMS (frozen sums updated, not
    recounted) agree to round-off, the max exactly."""
    from taichi_sph.relax import active

    runs = []
    for subset in (0.0, 1.0):
        monkeypatch.setattr(active, "SUBSET", subset)
        arrays, cloud, ops = _setup(n=1200, seed=2)
        res = relax_cloud(cloud, ops, RelaxConfig(gradient=gradient, threshold=threshold, method="active",
                                                  max_iterations=2000), track_functional=False)
        runs.append((cloud.x.to_numpy(), res))
    (xa, ra), (xb, rb) = runs
    assert ra.converged and rb.converged and ra.iterations == rb.iterations
    assert np.array_equal(xa.view(np.int64), xb.view(np.int64))
    assert ra.details["active_sizes"] == rb.details["active_sizes"]
    ha, hb = np.asarray(ra.history, dtype=float), np.asarray(rb.history, dtype=float)
    assert np.array_equal(ha[:, 3], hb[:, 3])
    assert np.allclose(ha, hb, rtol=1e-12, atol=0, equal_nan=True)


@pytest.mark.parametrize("style", ["blocks", "branch"])
@pytest.mark.parametrize("dim, n", [(2, 1500), (3, 1200)])
def test_partial_rebuild_gives_the_full_rebuilds_table(dim, n, style, monkeypatch):
    """After some nodes of a ball moved (some across cells, some near others), the partial rebuild's rows are a full
    rebuild's entry for entry, hold every node within R + skin (cKDTree), and its build positions are x; with
    either fill style."""
    from scipy.spatial import cKDTree

    from taichi_sph.core import grid
    from taichi_sph.relax.rebuild import PartialRebuild

    monkeypatch.setattr(grid, "_fill_choice", {dim: grid.FILL_STYLES[style]})

    arrays = make_cloud("halton", dim, n, [[0.0] * dim, [1.0] * dim], layers=2, seed=1)
    cloud = Cloud(arrays)
    cloud.rebuild()
    p = RelaxProblem(cloud, "class", SKIN * cloud.dx)
    part = PartialRebuild(p.nl)
    rng = np.random.default_rng(0)
    for rnd in range(3):
        x = cloud.x.to_numpy()
        moving = np.flatnonzero(~arrays.fixed)
        near = moving[np.linalg.norm(x[moving] - rng.uniform(0.2, 0.8, dim), axis=1) < 0.1]   # like an active set
        pick = rng.choice(near, size=len(near) // 2, replace=False)
        x[pick] += rng.uniform(-1.0, 1.0, size=(len(pick), dim)) * cloud.dx * (0.3 + rnd)
        x[pick] = np.clip(x[pick], 0.0, 1.0)
        cloud.x.from_numpy(x)
        part.build()
        assert part.partial == rnd + 1
        rows, counts = p.nl.nbr.to_numpy(), p.nl.nbr_count.to_numpy()
        assert np.array_equal(p.nl.x_build.to_numpy().view(np.int64), x.view(np.int64))
        p.nl.build()
        full, full_counts = p.nl.nbr.to_numpy(), p.nl.nbr_count.to_numpy()
        assert np.array_equal(counts, full_counts)
        k = np.arange(rows.shape[1])[None, :] < counts[:, None]
        assert np.array_equal(rows[k], full[k])
        pairs = cKDTree(x).query_pairs(p.nl.radius * (1 - 1e-12), output_type="ndarray")
        want = np.bincount(pairs.ravel(), minlength=len(x))
        assert np.all(counts >= want)


@pytest.mark.parametrize("key, value", [("active_fraction", 0.0), ("active_fraction", 1.5), ("active_rings", -1),
                                        ("active_rings", 9), ("active_every", 0)])
def test_bad_values_refused_naming_the_key(key, value):
    with pytest.raises(pydantic.ValidationError, match=key):
        RelaxConfig(method="active", **{key: value})


def test_active_needs_the_max_norm():
    with pytest.raises(pydantic.ValidationError, match="relax.norm"):
        RelaxConfig(method="active", norm="rms")
    assert RelaxConfig(method="fire", norm="rms").norm == "rms"


def test_the_run_reports_the_work_in_full_evaluations(tmp_path):
    """metrics.json of a relaxing scene: FIRE's equivalent evaluations equal its evaluations (every one is
    full); active's are fewer than its evaluations and it reports its global checks."""
    import json

    from taichi_sph.app.cli import main

    scene = tmp_path / "a.yaml"
    scene.write_text("name: a\ncloud: {layout: halton, n: 1500, boundary_layers: 2}\n"
                     "relax: {gradient: class, threshold: 0.3, norm: max}\n"
                     "sweep: {executor: serial, relax.method: [fire, active]}\noutputs: {image: false, plots: false}\n")
    assert main(["run", str(scene), "--out", str(tmp_path / "o"), "--arch", "cpu", "--quiet"]) == 0
    fire, active = (json.loads((tmp_path / "o" / "runs" / f"00{k}" / "metrics.json").read_text())["relax"]
                    for k in (0, 1))
    assert fire["equivalent_evaluations"] == fire["gradient_evaluations"] and "details" not in fire
    assert active["equivalent_evaluations"] < active["gradient_evaluations"]
    assert active["details"]["global_checks"] >= 1
    assert fire["final"]["max"] <= 0.3 and active["final"]["max"] <= 0.3


def test_a_checkpoint_without_the_r1_matrices_resumes_with_current_ones():
    """An r1 state saved before B and s1 were part of it (the arrays dropped) resumes with B at the resumed
    positions: the kept grad*1 stays the NumPy reference's at every later step."""
    config = RelaxConfig(gradient="r1", threshold=0.3, method="active", active_every=1000)
    saved = {}

    def checkpoint(it, _, state, force=False):   # sets not the whole cloud, B and s1 kept from earlier walks
        st = state()
        if it >= 40 and not saved and not st["meta"]["method"]["whole"] and st["meta"]["method"]["kept"]:
            saved.update(copy.deepcopy(st))

    arrays, cloud, ops = _setup(n=1500, seed=5)
    relax_cloud(cloud, ops, config, checkpoint=checkpoint)
    assert saved
    del saved["arrays"]["b"], saved["arrays"]["s1"]
    arrays, cloud, _ = _setup(n=1500, seed=5)
    p = RelaxProblem(cloud, "r1", SKIN * cloud.dx)
    red = p.evaluate()
    m = Active(p, config, p.step_stiffness(), red)
    p.load_state_dict(saved)
    m.load_state_dict(saved["meta"]["method"])
    stats = dict(saved["meta"]["stats"])
    moving = ~arrays.fixed
    start = int(saved["meta"]["it"])
    for it in range(start, start + 30):
        stats = m.step(it, stats).stats
        ref = reference.stokes_default(cloud.x.to_numpy(), arrays.volume, "r1", "wendland_c2", cloud.h)
        assert np.abs(p.g.to_numpy()[moving] - ref[moving]).max() <= 1e-11 * np.abs(ref).max(), it


@pytest.mark.parametrize("size", [5000, 1 << 23])
def test_set_lists_are_sorted_like_numpy(size):
    """active._sort_ids (the radix sort of the sets walked from the previous E) against numpy's sort: distinct ids
    below ``size`` (one pass of 11-bit digits for 5000, three for 2^23), prefixes of 0, 1, 2 and many entries, the
    entries beyond the prefix untouched."""
    import taichi as ti

    from taichi_sph.relax import active

    @ti.kernel
    def sort(ids: ti.types.ndarray(), n: int, tmp: ti.types.ndarray(), counts: ti.types.ndarray()):
        ti.loop_config(serialize=True)
        for _ in range(1):
            active._sort_ids(ids, n, tmp, counts)

    rng = np.random.default_rng(3)
    counts = ti.ndarray(ti.i32, shape=1 << active.RADIX_BITS)
    tmp = ti.ndarray(ti.i32, shape=size)
    for n in (0, 1, 2, 3000):
        values = np.full(size, -7, dtype=np.int32)
        values[:n] = rng.choice(size, n, replace=False)
        values[n:n + 5] = [9, 3, 1, 4, 1][:max(0, min(5, size - n))]
        ids = ti.ndarray(ti.i32, shape=size)
        ids.from_numpy(values)
        sort(ids, n, tmp, counts)
        out = ids.to_numpy()
        assert np.array_equal(out[:n], np.sort(values[:n]))
        assert np.array_equal(out[n:], values[n:])
