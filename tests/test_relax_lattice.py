"""The lattice start (taichi_sph/relax/lattice.py, relax.start: lattice; docs/relax.md "A lattice start"): its sites,
its one-to-one assignment, the placed cloud's Stokes default, and the relax stage's contracts around it."""

import copy
import json
from dataclasses import replace

import numpy as np
import pytest
import yaml

from taichi_sph import reference
from taichi_sph.app.cli import main
from taichi_sph.config import RelaxConfig
from taichi_sph.core.cloud import Cloud
from taichi_sph.core.layouts import make_cloud
from taichi_sph.errors import CloudError
from taichi_sph.operators.gradients import Operators
from taichi_sph.relax import lattice, relax_cloud

CONFIG = RelaxConfig(gradient="class", threshold=0.3, method="fire", start="lattice", history_every=1)


def _fresh(dim=2, n=3000, box=None):
    box = box if box is not None else [[0.0] * dim, [1.0] * dim]
    c = Cloud(make_cloud("halton", dim, n, box, layers=2, seed=0))
    c.rebuild()
    return c, Operators(c)


@pytest.mark.parametrize("dim, n, box", [(2, 3000, [[0, 0], [1, 1]]), (2, 5001, [[-1, 0], [2, 0.5]]),
                                         (3, 4000, [[0, 0, 0], [1, 1, 1]])])
def test_sites_fill_the_box_one_per_node(dim, n, box):
    lo, hi = np.array(box, float)
    s, m, removed = lattice.sites(n, lo, hi)
    assert len(s) == n == int(np.prod(m)) - removed and 0 <= removed < np.prod(m[:-1])   # less than one layer
    assert np.all((s > lo) & (s < hi))
    assert len(np.unique(np.round(s, 12), axis=0)) == n                                 # distinct sites
    spacing = (hi - lo) / np.array(m) / lattice.ratios(dim)
    assert np.max(np.abs(spacing / spacing.mean() - 1)) <= lattice.ASPECT_TOLERANCE


@pytest.mark.parametrize("dim", [2, 3])
def test_the_sorted_transport_of_a_shuffled_lattice_is_the_identity(dim):
    """Nodes on the sites themselves, in any order, are each given their own site: the ranks deal every layer
    (row, plane) its own nodes, and each row its nodes in order."""
    s, _, _ = lattice.sites(2000, np.zeros(dim), np.ones(dim))
    perm = np.random.default_rng(4).permutation(len(s))
    got = lattice.assign(s[perm], s)
    np.testing.assert_array_equal(got, perm)
    x = np.random.default_rng(5).random((len(s), dim))
    assert np.array_equal(np.sort(lattice.assign(x, s)), np.arange(len(s)))   # one to one on any cloud


def test_placed_interior_nodes_have_no_stokes_default():
    """A Bravais lattice's supports are centrosymmetric: grad*_i 1 = 0 at nodes whose support holds only lattice
    sites (farther than R from the walls' rows), to round-off; checked with the independent NumPy reference."""
    c, ops = _fresh(n=4000)
    x, info = lattice.place(c.to_arrays())
    g = reference.stokes_default(x, c.arrays.volume, "class", "wendland_c2", c.h)
    moving = ~c.arrays.fixed
    inner = moving & np.all((x > 2 * c.radius + 2 * c.dx) & (x < 1 - 2 * c.radius - 2 * c.dx), axis=1)
    assert inner.sum() > 1000
    assert np.abs(g[inner]).max() < 1e-9 / c.dx                  # round-off of a sum of O(1 / dx) terms
    assert np.linalg.norm(g[moving], axis=1).max() > 1.0        # the rows at the walls are left to relax
    np.testing.assert_array_equal(x[~moving], c.arrays.x[~moving])   # fixed nodes bit for bit
    assert info["sites"][0] * info["sites"][1] - info["removed"] == moving.sum()
    assert info["max_move"] < 10 and 0.5 < info["mean_move"] < 2   # about a spacing (in dx)


def test_a_relaxation_from_the_lattice_keeps_the_stage_contracts():
    c, ops = _fresh()
    given = c.to_arrays()
    initial = ops.stokes_stats("class")
    res = relax_cloud(c, ops, CONFIG)
    assert res.converged and res.final["max"] <= 0.3
    x = c.positions()
    np.testing.assert_array_equal(x[given.fixed], given.x[given.fixed])      # fixed nodes bit for bit
    assert np.all((x[~given.fixed] >= 0) & (x[~given.fixed] <= 1))          # in the box
    assert res.initial == initial and res.history[0][:4] == [0, initial["mean"], initial["rms"], initial["max"]]
    placed = res.details["start"]["placed"]
    assert res.history[1][0] == 1                                          # the placement: iteration 1
    assert res.history[1][1:4] == pytest.approx([placed["mean"], placed["rms"], placed["max"]], rel=1e-12)
    assert res.history[-1][0] == res.iterations
    s = np.linalg.norm(reference.stokes_default(x, given.volume, "class", "wendland_c2", c.h), axis=1)
    assert s[~given.fixed].max() == pytest.approx(res.final["max"], rel=1e-10)
    c2, ops2 = _fresh()
    alone = relax_cloud(c2, ops2, CONFIG.model_copy(update={"start": "given"}))
    assert alone.converged and res.iterations < alone.iterations   # 3000 nodes: 61 against 85 (a third in the band)
    c3, ops3 = _fresh()
    whole = relax_cloud(c3, ops3, CONFIG.model_copy(update={"lattice_band": 0.0}))
    assert whole.converged and whole.iterations < alone.iterations / 4   # all placed: 14


@pytest.mark.parametrize("update, at", [({}, 6), ({"gradient": "r1", "method": "active"}, 8)])
def test_a_run_resumed_after_the_placement_ends_bitwise(update, at):
    """FIRE, and r1 on the active set taken while its whole cloud moves (active_whole_until, resolved from the start
    again on resuming): the resumed run ends at the same positions, bit for bit."""
    config = CONFIG.model_copy(update=update)
    c, ops = _fresh()
    full = relax_cloud(c, ops, config)
    saved = {}

    def checkpoint(it, step, state, force=False):
        if step == at and not saved:
            saved["state"] = copy.deepcopy(state())

    c2, ops2 = _fresh()
    relax_cloud(c2, ops2, config, checkpoint=checkpoint)
    state = saved["state"]
    assert state["meta"]["stage"] == "main"
    if update:
        assert state["meta"]["method"]["whole"] is True   # taken while the whole cloud moves
    c3, ops3 = _fresh()
    state["meta"] = json.loads(json.dumps(state["meta"]))   # as the checkpoint's file gives it back
    resumed = relax_cloud(c3, ops3, config, resume=state)
    np.testing.assert_array_equal(c3.positions(), c.positions())
    assert resumed.iterations == full.iterations and resumed.history == full.history
    assert resumed.details["start"] == full.details["start"]


def test_max_iterations_counts_the_placement():
    c, ops = _fresh()
    capped = relax_cloud(c, ops, CONFIG.model_copy(update={"max_iterations": 4}))
    assert capped.iterations == 4 and not capped.converged and "max_iterations (4) reached" in capped.message


def test_a_cloud_the_lattice_cannot_hold_is_refused():
    from taichi_sph.core.build import build_cloud
    from taichi_sph.config import CloudConfig, KernelConfig

    disc = build_cloud(CloudConfig(layout="halton", n=800, boundary_layers="auto",
                                   domain={"disc": {"centre": [0.5, 0.5], "radius": 0.5}}),
                       2, KernelConfig(), ["class"], 0)
    with pytest.raises(CloudError, match=r"relax.start: lattice needs a box domain .* the domain is not a box"):
        lattice.place(disc)
    a = make_cloud("halton", 2, 800, [[0, 0], [1, 1]], layers=2, seed=0)
    a.volume[np.flatnonzero(~a.fixed)[0]] *= 1.5
    with pytest.raises(CloudError, match="volumes differ"):
        lattice.place(a)
    a = make_cloud("halton", 2, 800, [[0, 0], [1, 1]], layers=2, seed=0)
    a.volume[~a.fixed] *= 0.5   # equal, but the nodes would fill half the box
    with pytest.raises(CloudError, match="volumes add up to 0.5, not the box's 1"):
        lattice.place(a)
    with pytest.raises(ValueError, match="relax.prelude: the lattice start takes the place of a class prelude"):
        RelaxConfig(gradient="r1", start="lattice", prelude="class")


def test_a_file_cloud_of_unequal_volumes_is_refused_before_the_run_computes(tmp_path, capsys):
    a = make_cloud("halton", 2, 1500, [[0, 0], [1, 1]], layers=2, seed=0)
    a.volume[np.flatnonzero(~a.fixed)[:5]] *= 1.3
    a.save(tmp_path / "c.npz")
    scene = {"name": "f", "dim": 2, "cloud": {"layout": "file", "path": "c.npz"},
             "relax": {"gradient": "class", "threshold": 0.3, "start": "lattice"}}
    (tmp_path / "f.yaml").write_text(yaml.safe_dump(scene))
    assert main(["run", str(tmp_path / "f.yaml"), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert "relax.start: lattice needs a box domain and equal volumes" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("n", [16, 17, 50])
def test_a_small_cloud_takes_the_least_distorted_lattice(n):
    """Where no count of sites is within ASPECT_TOLERANCE (4 x 4 sites for 16 nodes), the least distorted lattice is
    taken: one site per node, inside the box."""
    s, m, removed = lattice.sites(n, np.zeros(2), np.ones(2))
    assert len(s) == n and np.all((s > 0) & (s < 1)) and min(m) >= lattice.MIN_PER_AXIS


def test_a_scene_runs_from_the_lattice_and_a_disc_is_refused(tmp_path, capsys):
    scene = {"name": "lat", "dim": 2, "runtime": {"arch": "cpu", "precision": "f64", "seed": 0},
             "cloud": {"layout": "halton", "n": 1500, "boundary_layers": 2},
             "relax": {"gradient": "class", "threshold": 0.3, "start": "lattice"},
             "outputs": {"image": False, "plots": False}}
    path = tmp_path / "lat.yaml"
    path.write_text(yaml.safe_dump(scene))
    assert main(["run", str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["relax"]["converged"] and m["relax"]["details"]["start"]["lattice"] == "hexagonal"
    scene["cloud"]["domain"] = {"disc": {"centre": [0.5, 0.5], "radius": 0.5}}
    path.write_text(yaml.safe_dump(scene))
    assert main(["validate", str(path)]) == 2
    assert "relax.start: lattice fills a box with one lattice, and cloud.domain is a disc" in capsys.readouterr().err


def test_fixed_nodes_inside_the_box_are_refused():
    """A file whose box is the bounding box of all its nodes (no cloud.domain, no volumes) has its fixed layers
    inside: the sites would fall on them (a hostile user's run placed moving nodes 0 dx from fixed ones)."""
    a = make_cloud("halton", 2, 900, [[0, 0], [1, 1]], layers=2, seed=0)
    around = replace(a, domain=np.array([a.x.min(axis=0), a.x.max(axis=0)]))
    with pytest.raises(CloudError, match=r"fixed nodes lie inside the box .* where the lattice's sites go"):
        lattice.place(around)


@pytest.mark.parametrize("layout, update", [("cartesian", {}), ("halton", {"max_iterations": 0})])
def test_a_cloud_that_meets_the_threshold_or_may_not_move_is_kept(layout, update):
    """A lattice (max 1e-13) or an already relaxed cloud is not placed again, nor any cloud under max_iterations 0:
    the result is the given cloud, bit for bit, after 0 iterations."""
    c = Cloud(make_cloud(layout, 2, 900, [[0, 0], [1, 1]], layers=2, seed=0))
    c.rebuild()
    ops = Operators(c)
    x0 = c.positions()
    res = relax_cloud(c, ops, CONFIG.model_copy(update=update))
    np.testing.assert_array_equal(c.positions(), x0)
    assert res.iterations == 0 and res.details["start"]["placed"] is False


def test_the_transport_does_not_depend_on_the_box_s_scale():
    """Rows are told apart relative to their span: a box of 1e-9 merged them at an absolute 1e-9 rounding."""
    rng = np.random.default_rng(6)
    x = rng.random((900, 2))
    s, _, _ = lattice.sites(900, np.zeros(2), np.ones(2))
    ref = lattice.assign(x, s)
    for scale in (1e-9, 1e-12, 1e6):
        np.testing.assert_array_equal(lattice.assign(x * scale, s * scale), ref)


def test_validate_refuses_a_cloud_too_small_for_a_lattice(tmp_path, capsys):
    scene = {"name": "s", "dim": 2, "cloud": {"layout": "halton", "n": 15},
             "relax": {"gradient": "class", "threshold": 0.3, "start": "lattice"}}
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(scene))
    assert main(["validate", str(tmp_path / "s.yaml")]) == 2
    assert "relax.start: lattice needs at least 4^2 moving nodes" in capsys.readouterr().err


def test_the_band_at_the_walls_keeps_its_nodes_and_the_inner_box_is_one_lattice():
    """relax.lattice_band: the moving nodes within the band (per axis) keep their given positions bit for bit, the
    others sit one to one on one lattice of the inner box, whose nodes farther than R from its edges have
    grad*_i 1 = 0 to round-off (the NumPy reference)."""
    c, ops = _fresh(n=6000)
    a = c.to_arrays()
    band = 2 * c.radius
    x, info = lattice.place(a, band)
    moving = ~a.fixed
    inner = moving & np.all((a.x > band) & (a.x < 1 - band), axis=1)
    np.testing.assert_array_equal(x[~inner], a.x[~inner])                  # fixed and band nodes bit for bit
    assert info["band"] == [band, band] and info["band_nodes"] == int(moving.sum() - inner.sum()) > 0
    s, m, removed = lattice.sites(int(inner.sum()), np.full(2, band), np.full(2, 1 - band))
    assert list(m) == info["sites"] and removed == info["removed"]
    np.testing.assert_array_equal(np.sort(x[inner], axis=0), np.sort(s, axis=0))   # on the inner box's sites
    g = reference.stokes_default(x, a.volume, "class", "wendland_c2", c.h)
    deep = inner & np.all((x > band + 2 * c.radius) & (x < 1 - band - 2 * c.radius), axis=1)
    assert deep.sum() > 500 and np.abs(g[deep]).max() < 1e-9 / c.dx


def test_the_band_is_at_most_a_quarter_of_the_box_and_dropped_where_the_inner_box_is_too_small():
    c, _ = _fresh(n=3000, box=[[0, 0], [2, 1]])
    x, info = lattice.place(c.to_arrays(), 10.0)            # wider than the box: a quarter of each side
    assert info["band"] == [0.5, 0.25]
    small = make_cloud("halton", 2, 40, [[0, 0], [1, 1]], layers=2, seed=0)
    x, info = lattice.place(small, 0.2)                     # 40 nodes: too few in the middle for 4 x 4 sites
    assert info["band"] == [0.0, 0.0] and info["band_nodes"] == 0
    assert np.all((x[~small.fixed] > 0) & (x[~small.fixed] < 1))


@pytest.mark.parametrize("update, n, can, expected", [
    ({}, 10000, True, "lattice"), ({}, 9999, True, "given"), ({}, 10000, False, "given"),
    ({"method": "fire"}, 10000, True, "given"), ({"gradient": "r1", "prelude": "class"}, 10000, True, "given"),
    ({"threshold": 0.0}, 10000, True, "given"), ({"start": "lattice", "method": "fire"}, 10, False, "lattice"),
    ({"start": "given"}, 10 ** 6, True, "given")])
def test_auto_takes_the_lattice_start_under_method_auto_on_large_clouds_that_can_take_it(update, n, can, expected):
    from taichi_sph.config import AUTO_LATTICE_MIN, choose_start

    assert AUTO_LATTICE_MIN[2] == 10000 and AUTO_LATTICE_MIN[3] is None
    asked = []
    config = RelaxConfig(**{"gradient": "class", "threshold": 0.3, **update})
    got = choose_start(config, n, 2, lambda: asked.append(1) or can)
    assert got == expected
    assert choose_start(config, n, 3, lambda: can) == ("lattice" if config.start == "lattice" else "given")
    if n < AUTO_LATTICE_MIN[2] or config.start != "auto":
        assert not asked                                    # the cloud is looked at only when the rest holds


def test_an_auto_scene_records_the_start_it_chose(tmp_path, monkeypatch):
    """metrics.json: relax.start is the start that ran, start_requested the scene's; a disc under auto relaxes the
    given cloud where start: lattice is refused."""
    from taichi_sph import config

    monkeypatch.setitem(config.AUTO_LATTICE_MIN, 2, 1000)   # the rule at a test's size
    scene = {"name": "auto", "dim": 2, "runtime": {"arch": "cpu", "precision": "f64", "seed": 0},
             "cloud": {"layout": "halton", "n": 1500, "boundary_layers": 2},
             "relax": {"gradient": "class", "threshold": 0.3},
             "outputs": {"image": False, "plots": False}}
    path = tmp_path / "auto.yaml"
    for domain, start in ((None, "lattice"), ({"disc": {"centre": [0.5, 0.5], "radius": 0.5}}, "given")):
        if domain is not None:
            scene["cloud"]["domain"] = domain
            scene["cloud"]["boundary_layers"] = "auto"
        path.write_text(yaml.safe_dump(scene))
        out = tmp_path / start
        assert main(["run", str(path), "--out", str(out), "--quiet"]) == 0
        relax = json.loads((out / "metrics.json").read_text())["relax"]
        assert relax["converged"] and (relax["start"], relax["start_requested"]) == (start, "auto")
        assert ("start" in relax.get("details", {})) == (start == "lattice")


def test_after_the_lattice_start_r1_s_active_set_is_the_whole_cloud_until_max_2():
    """relax.active_whole_until (null: 2 for r1 after the lattice start, config.AUTO_WHOLE_UNTIL_LATTICE): every
    selection made while the cloud's max is above it takes the whole cloud; a selection below it may take a set
    (active's own rule, a set here: few nodes are above the level after the placement). With the rule off (a bound
    above any max) the first sets are not the whole cloud."""
    from taichi_sph.config import AUTO_WHOLE_UNTIL_LATTICE

    bound = AUTO_WHOLE_UNTIL_LATTICE["r1"]

    def sizes(update):
        c, ops = _fresh(n=6000)
        res = relax_cloud(c, ops, CONFIG.model_copy(update={"gradient": "r1", "method": "active", **update}))
        top = {row[0]: row[3] for row in res.history}
        seen = [(top[it], n_a) for it, n_a, _ in res.details["active_sizes"] if it in top]   # the max it saw
        return res, int((~c.arrays.fixed).sum()), seen

    res, n_moving, seen = sizes({})
    assert res.converged and res.final["max"] <= 0.3
    above = [n_a for m, n_a in seen if m > bound]
    assert bound == 2.0 and above and all(n_a == n_moving for n_a in above)   # whole while the max was above 2
    assert any(n_a < n_moving for m, n_a in seen if m <= bound)               # sets once below it
    _, _, seen = sizes({"active_whole_until": 1e6})
    assert any(n_a < n_moving for m, n_a in seen if m > bound)                # without the rule: sets above 2 too
