"""Signed distances of primitives and CSG against analytic values, measures, filling and boundary layers."""

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from taichi_sph.core.domains import Ball, Box, Csg, Polygon, boundary_layers, domain_from_spec, fill, \
    quadrature_measure
from taichi_sph.errors import CloudError


def test_box_sdf():
    b = Box([0, 0], [2, 1])
    x = np.array([[1, 0.5], [1, 0.9], [3, 0.5], [3, 2], [-1, -1]])
    np.testing.assert_allclose(b.phi(x), [-0.5, -0.1, 1.0, math.hypot(1, 1), math.hypot(1, 1)])


def test_ball_sdf_and_measure():
    d = Ball([0.5, 0.5], 0.5)
    x = np.array([[0.5, 0.5], [1.5, 0.5], [0.5, 0.8]])
    np.testing.assert_allclose(d.phi(x), [-0.5, 0.5, -0.2])
    assert d.measure() == pytest.approx(math.pi / 4, rel=1e-15)
    s = Ball([0, 0, 0], 2.0)
    assert s.measure() == pytest.approx(32 * math.pi / 3)
    assert quadrature_measure(d) == pytest.approx(math.pi / 4, rel=2e-6)
    assert quadrature_measure(s) == pytest.approx(32 * math.pi / 3, rel=1e-4)


def test_polygon_sdf_matches_box():
    sq = Polygon([[0, 0], [1, 0], [1, 1], [0, 1]])
    box = Box([0, 0], [1, 1])
    x = np.random.default_rng(0).uniform(-0.5, 1.5, (500, 2))
    np.testing.assert_allclose(sq.phi(x), box.phi(x), atol=1e-14)
    tri = Polygon([[0, 0], [2, 0], [0, 2]])
    assert tri.measure() == pytest.approx(2.0)
    np.testing.assert_allclose(tri.phi(np.array([[1.0, 1.0], [0.5, 0.5]])), [0.0, -0.5])


def test_csg_difference_plate_with_hole():
    plate = domain_from_spec({"difference": [{"box": {"min": [0, 0], "max": [1, 1]}},
                                             {"disc": {"centre": [0.5, 0.5], "radius": 0.2}}]}, 2)
    x = np.array([[0.5, 0.5], [0.5, 0.75], [0.5, 0.95], [0.05, 0.5]])
    np.testing.assert_allclose(plate.phi(x), [0.2, -0.05, -0.05, -0.05], atol=1e-15)
    assert plate.measure() == pytest.approx(1 - math.pi * 0.04, rel=2e-5)
    u = Csg("union", [Ball([0, 0], 1.0), Ball([1.5, 0], 1.0)])
    np.testing.assert_allclose(u.phi(np.array([[0.0, 0.0], [1.5, 0.0], [0.75, 0.0]])), [-1, -1, -0.25])
    i = Csg("intersection", [Ball([0, 0], 1.0), Ball([1.5, 0], 1.0)])
    np.testing.assert_allclose(i.phi(np.array([[0.75, 0.0]])), [-0.25])
    lens = 2 * (math.acos(0.75) - 0.75 * math.sqrt(1 - 0.75**2))   # two circular segments
    assert i.measure() == pytest.approx(lens, rel=1e-4)


@pytest.mark.parametrize("spec,match", [
    ({"disc": {"centre": [0.5], "radius": 1}}, "centre: expected 2 finite numbers"),
    ({"disc": {"centre": [0, 0], "radius": -1}}, "radius: expected a positive number"),
    ({"sphere": {"centre": [0, 0], "radius": 1}}, "sphere is 3D"),
    ({"torus": {}}, "unknown domain 'torus'"),
    ({"union": [{"disc": {"centre": [0, 0], "radius": 1}}]}, "at least two"),
    ({"polygon": {"vertices": [[0, 0], [1, 1], [2, 2]]}}, "zero area"),
])
def test_bad_specs(spec, match):
    with pytest.raises(CloudError, match=match):
        domain_from_spec(spec, 2)


@pytest.mark.parametrize("layout", ["halton", "random", "cartesian", "jittered"])
def test_fill_disc(layout):
    disc = Ball([0.5, 0.5], 0.5)
    x, dx = fill(disc, layout, 2000, np.random.default_rng(0))
    assert np.all(disc.phi(x) < 0)
    if layout in ("halton", "random"):
        assert len(x) == 2000
    else:
        assert abs(len(x) - 2000) < 0.05 * 2000
    assert dx == pytest.approx(math.sqrt(math.pi / 4 / 2000))


def test_boundary_layers_follow_and_cover():
    disc = Ball([0.5, 0.5], 0.5)
    _, dx = fill(disc, "halton", 4000, np.random.default_rng(0))
    fixed = boundary_layers(disc, dx, 3)
    phi = disc.phi(fixed)
    assert phi.min() > 0 and phi.max() <= 3 * dx + 1e-12
    # each node sits on a level set (k - 1/2) dx: the layers follow the circle
    k = np.rint(phi / dx + 0.5)
    np.testing.assert_allclose(phi, (k - 0.5) * dx, atol=1e-9)
    # every point of the band [0, 3 dx] has a fixed node within about dx: the supports are complete
    rng = np.random.default_rng(1)
    r = 0.5 + rng.uniform(0, 2.5 * dx, 3000)
    t = rng.uniform(0, 2 * np.pi, 3000)
    probe = np.column_stack([0.5 + r * np.cos(t), 0.5 + r * np.sin(t)])
    dist, _ = cKDTree(fixed).query(probe)
    assert dist.max() < 0.9 * dx
    # spacing along a layer close to dx: node count per layer ~ its perimeter / dx
    for layer in (1, 2, 3):
        count = np.count_nonzero(k == layer)
        perimeter = 2 * math.pi * (0.5 + (layer - 0.5) * dx)
        assert 0.8 < count * dx / perimeter < 1.5


def test_mesh_domain_matches_the_capsule(tmp_path):
    pytest.importorskip("trimesh")
    from pathlib import Path

    from taichi_sph.core.domains import Mesh

    stl = Path(__file__).resolve().parents[1] / "scenes" / "meshes" / "capsule.stl"
    m = domain_from_spec({"mesh": {"path": str(stl), "cell": 1 / 32}}, 3)
    assert isinstance(m, Mesh)
    rng = np.random.default_rng(0)
    b = m.bounds()
    p = b[0] + rng.random((4000, 3)) * (b[1] - b[0])
    z = np.clip(p[:, 2] - 0.5, -0.25, 0.25)
    exact = np.sqrt((p[:, 0] - 0.5) ** 2 + (p[:, 1] - 0.5) ** 2 + (p[:, 2] - 0.5 - z) ** 2) - 0.25
    err = np.abs(m.phi(p) - exact)
    assert err.max() < 0.015                        # faceting (~0.002) plus trilinear interpolation on cells of 1/32
    assert np.all(np.sign(m.phi(p)) == np.sign(exact)) or np.all(np.abs(exact[np.sign(m.phi(p)) != np.sign(exact)])
                                                                 < err.max())
    capsule = math.pi * 0.25**2 * 0.5 + 4 / 3 * math.pi * 0.25**3
    assert m.measure() == pytest.approx(capsule, rel=0.02)     # the faceted surface encloses slightly less
    bad = tmp_path / "open.stl"
    import trimesh
    trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [0, 1, 0]], faces=[[0, 1, 2]]).export(bad)
    with pytest.raises(CloudError, match="not a closed surface"):
        domain_from_spec({"mesh": {"path": str(bad)}}, 3)
    with pytest.raises(CloudError, match="no such file"):
        domain_from_spec({"mesh": {"path": str(tmp_path / "none.stl")}}, 3)
