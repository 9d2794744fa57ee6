"""The Taichi cell-list neighbour search (core/grid.py, cloud.py) against cKDTree: after moves, clustered clouds,
refusals, the skin list."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial import cKDTree

from taichi_sph.core.cloud import Cloud
from taichi_sph.errors import CloudError
from taichi_sph.core.layouts import CloudArrays, make_cloud


def pair_sets(cloud: Cloud) -> tuple[set, set, np.ndarray]:
    """(pairs from the cell list, pairs from cKDTree, positions); pairs within 1e-9 R of the support edge are dropped.

    Both sides decide |x_j - x_i| < R in floating point with different roundings; a pair that close to the
    edge has W = gradW = 0 to 1e-18 relative, so it may be on either side without changing any sum.
    """
    x = cloud.positions()
    count, nbr = cloud.neighbour_lists()
    i = np.repeat(np.arange(cloud.n), count)
    j = np.concatenate([nbr[k, :count[k]] for k in range(cloud.n)]) if cloud.n else np.zeros(0, int)
    ours = np.stack([i, j], axis=1)
    tree = cKDTree(x).query_pairs(cloud.radius * (1 + 1e-9), output_type="ndarray")
    tree = np.concatenate([tree, tree[:, ::-1]])

    def keep(p):
        d = np.linalg.norm(x[p[:, 1]] - x[p[:, 0]], axis=1)
        return p[np.abs(d - cloud.radius) > 1e-9 * cloud.radius]

    return set(map(tuple, keep(ours))), set(map(tuple, keep(tree))), x


def assert_exact(cloud: Cloud) -> None:
    count, nbr = cloud.neighbour_lists()
    assert count.max() <= cloud.capacity
    for k in range(0, cloud.n, max(1, cloud.n // 50)):     # no node listed twice, never itself
        row = nbr[k, :count[k]]
        assert len(set(row.tolist())) == len(row) and k not in row
    ours, tree, _ = pair_sets(cloud)
    assert ours == tree, f"{len(ours - tree)} extra, {len(tree - ours)} missing pairs"


@pytest.mark.parametrize("dim,n", [(2, 900), (3, 1000)])
@pytest.mark.parametrize("layout", ["halton", "random"])
def test_cell_list_matches_kdtree(dim, n, layout):
    """Every pair within R, and only those, in 2D and 3D."""
    cloud = Cloud(make_cloud(layout, dim, n, [[0.0] * dim, [1.0] * dim], layers=2, seed=1))
    cloud.rebuild()
    assert_exact(cloud)
    assert cloud.max_neighbours > 10


@pytest.mark.parametrize("dim", [2, 3])
def test_brute_force_small(dim):
    """A tiny cloud against the O(N^2) distance matrix, with a kernel of larger support (quintic, kappa = 3)."""
    cloud = Cloud(make_cloud("random", dim, 60, [[0.0] * dim, [1.0] * dim], layers=1, seed=4), kernel="quintic_spline")
    cloud.rebuild()
    x = cloud.positions()
    d = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=2)
    want = (d < cloud.radius) & ~np.eye(cloud.n, dtype=bool)
    count, nbr = cloud.neighbour_lists()
    got = np.zeros_like(want)
    for k in range(cloud.n):
        got[k, nbr[k, :count[k]]] = True
    assert np.array_equal(got, want)


@pytest.mark.parametrize("dim", [2, 3])
def test_rebuild_after_moving(dim):
    """Move the interior nodes (some beyond the initial bounding box) and rebuild: still exact."""
    arrays = make_cloud("halton", dim, 700, [[0.0] * dim, [1.0] * dim], layers=2, seed=2)
    cloud = Cloud(arrays)
    cloud.rebuild()
    version = cloud.version
    rng = np.random.default_rng(0)
    x = cloud.positions()
    moving = cloud.moving
    x[moving] += rng.normal(scale=0.5 * cloud.dx, size=(moving.sum(), dim))
    x[np.flatnonzero(moving)[:5]] += 0.2      # well outside the grid built at construction: clamped cells
    cloud.set_positions(x)
    assert cloud.version > version
    assert np.allclose(cloud.positions(), x)
    assert_exact(cloud)


@pytest.mark.parametrize("dim", [2, 3])
def test_clustered_cloud_grows_table(dim):
    """A dense cluster (hundreds of nodes inside one support) forces the table to grow; the result stays exact."""
    base = make_cloud("halton", dim, 400 if dim == 2 else 1000, [[0.0] * dim, [1.0] * dim], layers=2)
    probe = Cloud(base)
    initial_capacity = probe.capacity
    rng = np.random.default_rng(7)
    cluster = 0.5 + rng.uniform(-0.15, 0.15, size=(300, dim)) * probe.radius
    x = np.concatenate([base.x, cluster])
    arrays = CloudArrays(x=x, volume=np.full(len(x), base.volume[0]),
                         fixed=np.concatenate([base.fixed, np.zeros(300, bool)]),
                         domain=base.domain, layout="file")
    cloud = Cloud(arrays, h=probe.h)
    cloud.rebuild()
    assert cloud.max_neighbours >= 300 > initial_capacity      # the cluster alone exceeds the first capacity
    assert cloud.capacity >= cloud.max_neighbours
    assert_exact(cloud)


def test_too_small_h_names_the_lonely_node():
    """A node with no neighbour within R is reported with its index (h too small for this cloud)."""
    base = make_cloud("cartesian", 2, 100, [[0.0, 0.0], [1.0, 1.0]], layers=1)    # lattice spacing 0.1
    cloud = Cloud(base, h=0.02)                             # R = 0.04: no node has a neighbour
    with pytest.raises(CloudError, match=r"node 0 .*no neighbour"):
        cloud.rebuild()
    lonely = len(base.x)
    x2 = np.concatenate([base.x, [[0.5, 2.0]]])             # one node far from everything, the rest a lattice
    arrays2 = CloudArrays(x=x2, volume=np.full(len(x2), base.volume[0]), fixed=np.append(base.fixed, True),
                          domain=base.domain, layout="file")
    cloud2 = Cloud(arrays2)
    with pytest.raises(CloudError, match=rf"node {lonely} ") as err:
        cloud2.rebuild()
    assert "(1 such nodes)" in str(err.value) and "h is too small" in str(err.value)   # 0.95 away: 3.96 R
    x3 = np.concatenate([base.x, [[0.5, 10.0]]])            # 8.95 away, 37 R: an isolated node, not a small h
    cloud3 = Cloud(replace(arrays2, x=x3))
    with pytest.raises(CloudError, match=rf"node {lonely} ") as err:
        cloud3.rebuild()
    gap = np.min(np.linalg.norm(base.x - [0.5, 10.0], axis=1))
    assert f"it lies {gap:.4g} from its nearest other node, {gap / cloud3.radius:.3g} times R" in str(err.value)
    assert "an isolated node, not too small an h" in str(err.value) and "h is too small" not in str(err.value)
    cloud2.rebuild(require_neighbours=False)                # the check can be skipped explicitly
    assert cloud2.lonely == 1
    cloud2.rebuild(require_neighbours=False, count_lonely=False)   # and the count too (relax's rebins)
    assert cloud2.lonely is None
    assert cloud2.grid.lonely(cloud2.x) == (1, lonely)      # the rebin itself is the same


def test_too_large_h_refused():
    """An h whose neighbour table would be O(N^2) in memory is refused at construction, naming h."""
    arrays = make_cloud("halton", 2, 2500, [[0.0, 0.0], [1.0, 1.0]], layers=2)
    with pytest.raises(CloudError, match=r"O\(N\^2\)"):
        Cloud(arrays, h=0.5)
    with pytest.raises(CloudError, match="h"):
        Cloud(arrays, h=0.0)


def test_table_follows_rebuilds():
    """The (N, K) table is built on first use after each rebuild: it always describes the last rebuilt positions."""
    arrays = make_cloud("halton", 2, 400, [[0.0, 0.0], [1.0, 1.0]], layers=2, seed=3)
    cloud = Cloud(arrays)
    assert cloud.neighbour_lists()[0].max() == 0            # before any rebuild: an empty table
    cloud.rebuild()
    first = cloud.neighbour_lists()
    x = cloud.positions()
    x[~arrays.fixed] = x[~arrays.fixed][::-1]                # permute the moving nodes: other neighbourhoods
    cloud.set_positions(x)
    assert_exact(cloud)
    assert not np.array_equal(first[0], cloud.neighbour_lists()[0])


@pytest.mark.parametrize("dim", [2, 3])
def test_skin_list_holds_every_pair_within_r_plus_skin(dim):
    """SkinList (a CellGrid of radius R + skin): its table is the cKDTree pair set within R + skin, also after
    moves beyond the grid built at construction and a table too small for the first build."""
    from taichi_sph.core.grid import SkinList

    arrays = make_cloud("halton", dim, 400 if dim == 2 else 600, [[0.0] * dim, [1.0] * dim], layers=2, seed=3)
    cloud = Cloud(arrays)
    cloud.rebuild()
    skin = SkinList(cloud, 0.6 * cloud.dx)
    x = arrays.x.copy()
    moving = np.flatnonzero(~arrays.fixed)
    capacity = skin.nbr.shape[1]
    for step in range(2):
        if step:
            clump = moving[np.argsort(np.linalg.norm(x[moving] - 0.5, axis=1))[:capacity + 10]]
            x[clump] = x[clump] * 0.05 + 0.5          # a dense clump: neighbourhoods beyond the table's capacity
            x[moving[:5]] += 0.8                       # and nodes outside the original grid
            cloud.x.from_numpy(x)
            cloud.rebuild(require_neighbours=False)
        skin.build()
        count, nbr = skin.nbr_count.to_numpy(), skin.nbr.to_numpy()
        assert count.max() < nbr.shape[1]
        xs = cloud.positions()
        ours = {(i, int(j)) for i in range(cloud.n) for j in nbr[i, :count[i]]}
        r = skin.radius
        tree = cKDTree(xs).query_pairs(r * (1 + 1e-9), output_type="ndarray")
        tree = {(int(a), int(b)) for a, b in np.concatenate([tree, tree[:, ::-1]])
                if abs(np.linalg.norm(xs[b] - xs[a]) - r) > 1e-9 * r}
        ours = {p for p in ours if abs(np.linalg.norm(xs[p[1]] - xs[p[0]]) - r) > 1e-9 * r}
        assert ours == tree, f"{len(ours - tree)} extra, {len(tree - ours)} missing pairs"
        assert np.array_equal(skin.x_build.to_numpy(), cloud.x.to_numpy())
    assert skin.builds == 2 and skin.nbr.shape[1] > capacity


def test_lonely_count_and_first_node_against_kdtree():
    """The no-neighbour check (walked in cell order) counts the nodes without a neighbour within R and names the
    smallest id among them, as a brute-force cKDTree count does."""
    rng = np.random.default_rng(5)
    base = make_cloud("halton", 2, 400, [[0.0, 0.0], [1.0, 1.0]], layers=1)
    far = rng.random((6, 2)) * 0.2 + np.array([[3.0, 3.0]]) + 0.5 * np.arange(6)[:, None]   # 6 isolated nodes
    x = base.x.copy()
    at = np.sort(rng.choice(len(x), size=6, replace=False))
    x = np.insert(x, at, far, axis=0)
    arrays = CloudArrays(x=x, volume=np.full(len(x), base.volume[0]), fixed=np.zeros(len(x), bool),
                         domain=base.domain, layout="file")
    cloud = Cloud(arrays)
    cloud.rebuild(require_neighbours=False)
    counts = np.array([len(v) - 1 for v in cKDTree(x).query_ball_point(x, cloud.radius * (1 - 1e-9))])
    alone = np.flatnonzero(counts == 0)
    assert cloud.lonely == len(alone) == 6
    assert cloud.grid.lonely(cloud.x) == (6, int(alone[0]))


@pytest.mark.parametrize("dim", [2, 3])
def test_table_fill_in_blocks_is_masked_and_in_cell_order(dim):
    """search_row reads each row in blocks of ROW_BLOCK candidates: on a grid of 4 cells of R per axis a row's
    last block runs on into the next row's nodes, some within R. They must not be listed (no node twice, the
    cKDTree pairs exactly), and each list keeps the cell order of the sorted arrays (strictly increasing rank)."""
    arrays = make_cloud("halton", dim, 4**dim, [[0.0] * dim, [1.0] * dim], layers=1, seed=3)
    cloud = Cloud(arrays, h=0.5)                    # R = 1 against the cloud's extent of 1.25
    cloud.rebuild()
    assert list(cloud.grid.dims[1:]) == [4] * (dim - 1)
    assert_exact(cloud)
    count, nbr = cloud.neighbour_lists()
    rank = cloud.grid.rank.to_numpy()
    assert all((np.diff(rank[nbr[i, :count[i]]]) > 0).all() for i in range(cloud.n))
    assert (count > 0).all()


@pytest.mark.parametrize("dim, cluster", [(2, False), (3, False), (2, True)])
def test_fill_styles_give_the_same_table(dim, cluster):
    """The two fill styles (blocks of predicated stores, a branch a candidate) give the same counts and the same
    entries in the same order, the cloud's own table, also when the table must grow (8 columns to start; a dense
    cluster of 300 nodes in one support)."""
    import taichi as ti

    from taichi_sph.core import grid

    arrays = make_cloud("halton", dim, 3000 if dim == 2 else 2000, [[0.0] * dim, [1.0] * dim], layers=2, seed=4)
    if cluster:
        probe = Cloud(arrays)
        x = np.concatenate([arrays.x, 0.5 + np.random.default_rng(7).uniform(-0.15, 0.15, (300, dim)) * probe.radius])
        arrays = CloudArrays(x=x, volume=np.full(len(x), arrays.volume[0]),
                             fixed=np.concatenate([arrays.fixed, np.zeros(300, bool)]), domain=arrays.domain)
    cloud = Cloud(arrays)
    cloud.rebuild()
    tables = {}
    for name, style in grid.FILL_STYLES.items():
        nbr, count = ti.ndarray(ti.i32, shape=(cloud.n, 8)), ti.ndarray(ti.i32, shape=cloud.n)
        nbr, most = cloud.grid.fill_table(cloud.x, nbr, count, AssertionError, style=style)
        c, t = count.to_numpy(), nbr.to_numpy()
        tables[name] = (most, c.tolist(), [t[i, :c[i]].tolist() for i in range(cloud.n)])
    assert tables["blocks"] == tables["branch"]
    count, nbr = cloud.neighbour_lists()
    assert tables["branch"][0] == cloud.max_neighbours >= (300 if cluster else 9)
    assert tables["branch"][1] == count.tolist()
    assert tables["branch"][2] == [nbr[i, :count[i]].tolist() for i in range(cloud.n)]
    assert_exact(cloud)


def test_fill_trial_chooses_once_per_dimension(monkeypatch):
    """From FILL_TRIAL_MIN nodes the first fill times both styles and keeps one for its dimension; below, the
    blocks; the choice is the style every later fill of that dimension uses."""
    from taichi_sph.core import grid

    monkeypatch.setattr(grid, "_fill_choice", {})
    small = Cloud(make_cloud("halton", 2, 500, [[0.0, 0.0], [1.0, 1.0]], layers=2, seed=0))
    small.rebuild()
    small.neighbour_lists()
    assert grid._fill_choice == {} and small.grid.style == grid.BLOCKS
    monkeypatch.setattr(grid, "FILL_TRIAL_MIN", 400)
    calls = []
    trial = grid.CellGrid.fill_trial
    monkeypatch.setattr(grid.CellGrid, "fill_trial", lambda self, *a: calls.append(self.dim) or trial(self, *a))
    for _ in range(2):
        cloud = Cloud(make_cloud("halton", 2, 500, [[0.0, 0.0], [1.0, 1.0]], layers=2, seed=0))
        cloud.rebuild()
        cloud.neighbour_lists()
    assert calls == [2] and grid._fill_choice[2] in grid.FILL_STYLES.values()
    assert cloud.grid.style == grid._fill_choice[2] and 3 not in grid._fill_choice


@pytest.mark.parametrize("dim", [2, 3])
def test_parallel_cell_sort_is_the_serial_one(dim):
    """The GPU's cell sort (atomic counts and scatter, each cell's ids then sorted) gives the serial sort's order and
    cell starts, hence the same grad*1 bit for bit; run here on the CPU, also on a clustered cloud (full cells)."""
    from taichi_sph.operators import Operators

    rng = np.random.default_rng(5)
    arrays = make_cloud("halton", dim, 20000 if dim == 2 else 8000, [[0] * dim, [1] * dim], layers=2)
    x = arrays.x.copy()
    x[:500] = 0.3 + 1e-3 * rng.random((500, dim))      # a cluster: hundreds of nodes in one cell
    clustered = replace(arrays, x=x)
    for a in (arrays, clustered):
        out = []
        for parallel in (False, True):
            cloud = Cloud(a)
            cloud.grid.parallel_sort = parallel
            cloud.rebuild(require_neighbours=False, count_lonely=False)
            g = cloud.grid
            out.append((g.sorted.to_numpy(), g.cell_start.to_numpy(), g.xs.to_numpy(),
                        Operators(cloud).dual_one("class").to_numpy()))
        for serial, parallel in zip(*out):
            np.testing.assert_array_equal(serial, parallel)
    assert np.diff(out[1][1]).max() > 100   # the cluster filled one cell


@pytest.mark.parametrize("dim", [2, 3])
def test_max_neighbours_without_a_table_is_the_kdtree_count(dim):
    """A run that needs no table (the Stokes default walks the cells) counts its metrics' max_neighbours by a walk,
    without building the table (3.5 s and 120 MB at 10^6 nodes): cKDTree's count, on a cloud with a dense cluster."""
    arrays = make_cloud("halton", dim, 3000 if dim == 2 else 2000, [[0.0] * dim, [1.0] * dim], layers=2, seed=4)
    probe = Cloud(arrays)
    x = np.concatenate([arrays.x, 0.5 + np.random.default_rng(7).uniform(-0.15, 0.15, (300, dim)) * probe.radius])
    cloud = Cloud(CloudArrays(x=x, volume=np.full(len(x), arrays.volume[0]),
                              fixed=np.concatenate([arrays.fixed, np.zeros(300, bool)]), domain=arrays.domain))
    cloud.rebuild()
    tree = cKDTree(cloud.positions())
    counts = np.array([len(r) for r in tree.query_ball_point(cloud.positions(), cloud.radius * (1 - 1e-9))]) - 1
    most = cloud.max_neighbours
    assert cloud._table_version != cloud.version          # no table was filled for it
    assert most == counts.max() >= 300
    assert cloud.neighbour_lists()[0].max() == most == cloud.max_neighbours   # and the table agrees


def test_a_table_too_large_for_one_array_is_refused_when_built_not_at_construction(monkeypatch):
    """A hostile user's 14e6 nodes at h_factor 3 (113 neighbours, a 5.9 GiB table on a 23 GiB machine) were refused
    as "O(N^2)" at construction, though the Stokes default builds no table. The cap (one array's int32 indices)
    now holds where the table is built, and the Stokes default without a table equals the one with the cap off."""
    import taichi_sph.core.cloud as cloud_module

    arrays = make_cloud("halton", 2, 2500, [[0.0, 0.0], [1.0, 1.0]], layers=2, seed=5)
    plain = Cloud(arrays)
    plain.rebuild()
    from taichi_sph.operators.gradients import Operators

    expected = Operators(plain).stokes_default("class")
    cap = plain.n * plain.capacity * 4 // 2   # half the table this cloud builds
    monkeypatch.setattr(cloud_module, "MAX_NEIGHBOUR_BYTES", cap)
    capped = Cloud(arrays)                    # no refusal: nothing is allocated yet
    capped.rebuild(require_neighbours=False)
    np.testing.assert_array_equal(Operators(capped).stokes_default("class"), expected)
    with pytest.raises(CloudError, match=r"kernel.h_factor = 1.2, h = .*: the neighbour table of \d+ nodes .* more "
                                         r"than the .* GiB one table can hold \(Taichi indexes") as exc:
        capped.nbr
    assert "O(N^2)" not in str(exc.value)


def test_a_relaxation_builds_its_skin_list_without_the_clouds_table():
    """The skin list is sized from Cloud.table_width, which does not build the cloud's (N, K) table: a relax stage
    held both before (0.13 GiB of a 2D 10^6 run's peak), and only the Laplacians read the cloud's."""
    from taichi_sph.config import RelaxConfig
    from taichi_sph.operators.gradients import Operators
    from taichi_sph.relax import relax_cloud

    arrays = make_cloud("halton", 2, 2000, [[0.0, 0.0], [1.0, 1.0]], layers=2, seed=0)
    cloud = Cloud(arrays)
    cloud.rebuild()
    width = cloud.table_width
    relax_cloud(cloud, Operators(cloud), RelaxConfig(gradient="class", threshold=0.3, method="fire"))
    assert cloud._nbr is None
    assert cloud.table_width == width == cloud.capacity   # the table built now has the width the list was sized by
