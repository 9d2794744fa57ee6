"""Cloud layouts (docs/conventions.md §4): counts, volumes, lattice, boundary layers, save/load."""

import numpy as np
import pytest

from taichi_sph.core.build import load_cloud
from taichi_sph.core.layouts import auto_layers, lattice, make_cloud

DOMAINS = {2: [[0.0, 0.0], [2.0, 1.0]], 3: [[0.0, 0.0, 0.0], [1.0, 1.0, 0.5]]}


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("layout", ["cartesian", "halton", "jittered", "random"])
def test_counts_volumes_and_domain(layout, dim):
    dom = np.array(DOMAINS[dim])
    n = 1000 if dim == 2 else 500
    c = make_cloud(layout, dim, n, dom, layers=2, seed=1)
    moving = ~c.fixed
    if layout != "cartesian":
        assert c.n_interior == n
    # equal volumes, and the interior ones sum to |domain| (to round-off)
    assert np.ptp(c.volume) == 0
    assert c.volume[moving].sum() == pytest.approx(np.prod(dom[1] - dom[0]), rel=1e-12)
    assert np.all(c.x[moving] >= dom[0]) and np.all(c.x[moving] <= dom[1])
    # fixed nodes lie outside the domain, within two lattice spacings of it
    outside = np.any((c.x[c.fixed] < dom[0]) | (c.x[c.fixed] > dom[1]), axis=1)
    assert outside.all()
    m = np.rint((dom[1] - dom[0]) / (np.prod(dom[1] - dom[0]) / n) ** (1 / dim)).astype(int)
    # boundary = (m + 4)^d lattice sites minus the m^d inside
    assert c.fixed.sum() == np.prod(m + 4) - np.prod(m)


def test_cartesian_is_cell_centred():
    c = make_cloud("cartesian", 2, 100, [[0, 0], [1, 1]], layers=1)
    xs = np.unique(np.round(c.x[~c.fixed, 0], 12))
    assert np.allclose(xs, (np.arange(10) + 0.5) / 10)
    assert np.allclose(np.unique(np.round(c.x[c.fixed, 0], 12)), (np.arange(-1, 11) + 0.5) / 10)


def test_halton_is_seeded_and_reproducible():
    a = make_cloud("halton", 2, 300, [[0, 0], [1, 1]], seed=4)
    b = make_cloud("halton", 2, 300, [[0, 0], [1, 1]], seed=4)
    c = make_cloud("halton", 2, 300, [[0, 0], [1, 1]], seed=5)
    assert np.array_equal(a.x, b.x) and not np.array_equal(a.x, c.x)


def test_auto_layers_cover_the_support():
    # wendland: support 2h = 2.4 dx -> ceil(2.4 - 0.5) = 2 layers; r1 needs twice: ceil(4.8 - 0.5) = 5
    assert auto_layers(2.0, 1.2, 1.0, ["class"]) == 2
    assert auto_layers(2.0, 1.2, 1.0, ["class", "r1"]) == 5
    assert auto_layers(3.0, 1.2, 1.0, ["r0"]) == 4   # quintic: ceil(3.6 - 0.5)


def test_save_and_load_round_trip(tmp_path):
    c = make_cloud("jittered", 3, 200, DOMAINS[3], layers=1, seed=2)
    path = c.save(tmp_path / "c.npz")
    d = load_cloud(path)
    assert np.array_equal(c.x, d.x) and np.array_equal(c.volume, d.volume) and np.array_equal(c.fixed, d.fixed)
    assert np.array_equal(c.domain, d.domain) and d.dx == pytest.approx(c.dx)


def test_jittered_sites_are_distinct_when_the_nearest_lattice_is_short():
    """n = 2550 rounds to a 50 x 50 lattice (2500 sites): the sites come from a refined lattice, never twice."""
    from scipy.spatial import cKDTree

    c = make_cloud("jittered", 2, 2550, [[0, 0], [1, 1]], layers=2, seed=0, jitter=0.35)
    x = c.x[~c.fixed]
    assert len(x) == 2550
    d, _ = cKDTree(x).query(x, k=2)
    # distinct sites at spacing >= 1/51 moved by at most 0.35/2 of it each way: at least 0.65 of a site apart
    assert d[:, 1].min() > 0.6 * c.dx


@pytest.mark.parametrize("domain, n, cells", [
    ([[0, 0, 0], [1, 1, 1e-4]], 1000, [32, 32, 1]),      # dx over the plate: sqrt(1 / 1000)
    ([[0, 0], [1, 1e-5]], 100, [100, 1]),
    ([[0, 0, 0], [1, 1e-4, 1e-4]], 100, [100, 1, 1]),   # a rod: both thin axes one cell
    ([[0, 0, 0], [1, 1, 0.01]], 3000, [67, 67, 1]),     # 0.01 is 0.67 dx: rounded to one cell, dx unchanged
    ([[0, 0, 0], [1, 1, 0.1]], 3000, [31, 31, 3]),
])
def test_a_lattice_in_a_box_thinner_than_its_spacing_holds_about_n_nodes(domain, n, cells):
    """A hostile user's Cartesian cloud in a 1 x 1 x 1e-4 slab: dx = (|box| / n)^(1/3) = 0.0046 made a 215 x 215 x 1
    lattice of 46 225 nodes for n = 1000. An axis shorter than dx/2 takes one cell and dx is that of the others:
    (1 / 1000)^(1/2), a 32 x 32 x 1 lattice."""
    m, dxa = lattice(np.array(domain, float), n)
    assert m.tolist() == cells
    np.testing.assert_allclose(dxa * m, np.subtract(*np.array(domain, float)[::-1]))
    cloud = make_cloud("cartesian", len(cells), n, domain, layers=1)
    assert cloud.n_interior == int(np.prod(cells))
