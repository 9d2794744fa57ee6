"""Signed distances of primitives and CSG against analytic values, measures, filling and boundary layers."""

import math
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from taichi_sph.core.domain_spec import domain_from_spec
from taichi_sph.core.domains import Ball, Box, Csg, Domain, Polygon, quadrature_measure
from taichi_sph.core.sampling import boundary_layers, fill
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
    closed = Polygon([[0, 0], [1, 0], [1, 0], [1, 1], [0, 1], [0, 0]])   # a repeated vertex, the ring closed
    np.testing.assert_array_equal(closed.vertices, [[1, 0], [1, 1], [0, 1], [0, 0]])
    np.testing.assert_allclose(closed.phi(x), box.phi(x), atol=1e-14)
    tri = Polygon([[0, 0], [2, 0], [0, 2]])
    assert tri.measure() == pytest.approx(2.0)
    np.testing.assert_allclose(tri.phi(np.array([[1.0, 1.0], [0.5, 0.5]])), [0.0, -0.5])


def _polygon_phi_brute_force(vertices, x):
    """Every edge's distance and the even-odd rule, in NumPy: the reference for the GEOS-backed Polygon."""
    v = np.asarray(vertices, float)
    w = np.roll(v, -1, axis=0)
    e = w - v
    d = x[:, None, :] - v[None]
    t = np.clip(np.einsum("nmk,mk->nm", d, e) / np.einsum("mk,mk->m", e, e), 0.0, 1.0)
    dist = np.linalg.norm(d - t[..., None] * e[None], axis=2).min(axis=1)
    y, vy, wy = x[:, 1:2], v[None, :, 1], w[None, :, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = v[None, :, 0] + (y - vy) * (w[None, :, 0] - v[None, :, 0]) / (wy - vy)
    inside = np.count_nonzero(((vy > y) != (wy > y)) & (x[:, 0:1] < xc), axis=1) % 2 == 1
    return np.where(inside, -dist, dist)


def test_polygon_phi_and_normal_against_brute_force():
    """A concave 24-point star and a 400-gon: phi equals every edge's distance with the even-odd sign, and the
    normal equals central differences of that reference away from the medial axis (where phi has a kink)."""
    a = np.arange(48) * np.pi / 24
    star = np.c_[0.5 + np.where(np.arange(48) % 2, 0.3, 0.45) * np.cos(a), 0.5 + np.where(np.arange(48) % 2, 0.3, 0.45)
                 * np.sin(a)]
    b = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    ellipse = np.c_[0.5 + 0.5 * np.cos(b), 0.5 + 0.3 * np.sin(b)]
    x = np.random.default_rng(4).uniform(-0.2, 1.2, (3000, 2))
    for vertices in (star, ellipse, ellipse[::-1]):
        poly = Polygon(vertices)
        ref = _polygon_phi_brute_force(vertices, x)
        np.testing.assert_allclose(poly.phi(x), ref, rtol=0, atol=1e-14)
        eps = 1e-7
        ref_phi = lambda y: _polygon_phi_brute_force(vertices, y)
        steps = (np.array([eps, 0.0]), np.array([0.0, eps]))
        g = np.stack([(ref_phi(x + e) - ref_phi(x - e)) / (2 * eps) for e in steps], axis=1)
        smooth = np.abs(np.linalg.norm(g, axis=1) - 1) < 1e-6          # not on the medial axis
        assert smooth.mean() > 0.95
        np.testing.assert_allclose(poly.normal(x)[smooth], g[smooth], atol=1e-6)
        phi, normal = poly.phi_and_normal(x)                           # one search for both
        np.testing.assert_allclose(phi, ref, rtol=0, atol=1e-14)
        np.testing.assert_array_equal(normal, poly.normal(x))
        np.testing.assert_array_equal(poly.inside(x), ref < 0)
    on = np.array([[0.5 + 0.5 * np.cos(b[3]), 0.5 + 0.3 * np.sin(b[3])]])   # a vertex: central differences
    assert np.linalg.norm(Polygon(ellipse).normal(on), axis=1) == pytest.approx(1.0)


def _test_polygons():
    """A concave 24-point star, a 400-gon, a square whose bottom side is 500 edges, a 20 000-gon and a 400-gon with
    every vertex twice (vertices, name)."""
    a = np.arange(48) * np.pi / 24
    r = np.where(np.arange(48) % 2, 0.3, 0.45)
    b = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    c = np.linspace(0, 2 * np.pi, 20_000, endpoint=False)
    return [(np.c_[0.5 + r * np.cos(a), 0.5 + r * np.sin(a)], "star"),
            (np.c_[0.5 + 0.5 * np.cos(b), 0.5 + 0.3 * np.sin(b)], "ellipse"),
            (np.r_[np.c_[np.linspace(0, 1, 500, endpoint=False), np.zeros(500)], [[1, 0], [1, 1], [0, 1]]], "square"),
            (np.c_[0.5 + 0.4 * np.cos(c), 0.5 + 0.4 * np.sin(c)], "circle"),
            (np.repeat(np.c_[0.5 + 0.45 * np.cos(b), 0.5 + 0.35 * np.sin(b)], 2, axis=0), "doubled")]   # 0-length edges


def test_ring_nearest_points_against_geos():
    """Ring (a k-d tree of the pieces' midpoints) against GEOS: the distance and a nearest point exact, the band's
    certificate never clips a point nearer than the band, and what the certificates leave open (the centre of the
    20 000-gon, where every piece is about as near, and its far points) the pieces' R-tree settles exactly."""
    import shapely

    from taichi_sph.core.domains import Ring

    rng = np.random.default_rng(5)
    for vertices, name in _test_polygons():
        ring = shapely.LinearRing(vertices)
        every = max(1, len(vertices) // 400)
        x = np.r_[rng.uniform(-0.2, 1.2, (4000, 2)), vertices[::every],
                  (0.5 * (vertices + np.roll(vertices, -1, axis=0)))[::every], 0.5 + rng.uniform(-1e-3, 1e-3, (20, 2))]
        ref = shapely.distance(ring, shapely.points(x))
        dist, near, open_ = Ring(vertices).nearest(x)
        done = ~open_
        np.testing.assert_allclose(dist[done], ref[done], rtol=0, atol=1e-15, err_msg=name)
        np.testing.assert_allclose(np.linalg.norm(x - near, axis=1)[done], dist[done], rtol=0, atol=1e-15)
        assert shapely.distance(ring, shapely.points(near[done])).max() < 1e-15
        if name != "circle":                              # a fine ring's far points need more than 64 pieces
            assert open_[:-20].mean() < 0.05
        else:
            assert open_[-20:].all()
        ring_ = Ring(vertices)
        d_open, n_open = ring_.settle(x[open_])           # the R-tree of the pieces settles the rest, exactly
        np.testing.assert_allclose(d_open, ref[open_], rtol=0, atol=1e-15, err_msg=name)
        np.testing.assert_allclose(np.linalg.norm(x[open_] - n_open, axis=1), d_open, rtol=0, atol=1e-15)
        band = 0.05
        d2, n2, o2 = Ring(vertices).nearest(x, band)
        assert not o2[ref >= band + 1e-12].any()                          # a far point is never left open
        near_band = ~o2 & (ref < band - 1e-12)
        np.testing.assert_allclose(d2[near_band], ref[near_band], rtol=0, atol=1e-15)
        assert np.all(d2[ref >= band + 1e-12] == band) and np.isnan(n2[ref >= band + 1e-12]).all()
        poly = Polygon(vertices)                                          # the open points through the R-tree
        np.testing.assert_allclose(np.abs(poly.phi_and_normal(x)[0]), ref, rtol=0, atol=1e-15)


def test_ring_results_do_not_depend_on_its_chunks(monkeypatch):
    """The ring's search in chunks of 100 points and 64 point-piece pairs (every round split) gives what one chunk
    gives, bit for bit, bands given a point included."""
    from taichi_sph.core import domains

    vertices = _test_polygons()[1][0]
    x = np.random.default_rng(8).uniform(-0.2, 1.2, (1500, 2))
    band = np.random.default_rng(9).uniform(0.0, 0.1, len(x))
    whole = [domains.Ring(vertices).nearest(x, b) for b in (math.inf, 0.03, band)]
    monkeypatch.setattr(domains, "RING_CHUNK", 100)
    monkeypatch.setattr(domains, "RING_PAIRS", 64)
    for b, ref in zip((math.inf, 0.03, band), whole):
        for got, want in zip(domains.Ring(vertices).nearest(x, b), ref):
            np.testing.assert_array_equal(got, want)


def test_polygon_through_the_r_tree_alone(monkeypatch):
    """With every point with no band sent to the pieces' R-tree (RING_RTREE_PIECES = 0, as a long ring does), a
    polygon's phi and nearest points are GEOS's, and a band's values those of the rounds."""
    import shapely

    from taichi_sph.core import domains

    rng = np.random.default_rng(10)
    for vertices, name in _test_polygons():
        x = np.r_[rng.uniform(-0.2, 1.2, (2000, 2)), vertices[:: max(1, len(vertices) // 200)]]
        ref = shapely.distance(shapely.LinearRing(vertices), shapely.points(x))
        rounds = Polygon(vertices).phi_clip(x, -0.05, 0.05)
        monkeypatch.setattr(domains, "RING_RTREE_PIECES", 0)
        poly = Polygon(vertices)
        phi, n = poly.phi_and_normal(x)
        np.testing.assert_allclose(np.abs(phi), ref, rtol=0, atol=1e-15, err_msg=name)
        np.testing.assert_array_equal(poly.phi_clip(x, -0.05, 0.05), rounds)
        monkeypatch.undo()


def test_phi_clip_is_phi_clipped():
    """phi_clip(x, lo, hi) = clip(phi(x), lo, hi) for polygons (the ring's band) and CSG with polygon parts, where a
    difference clips the parts it subtracts to [-hi, -lo]; inside and outside (the parts' own tests combined) are
    phi < 0 and phi > 0, on the boundaries too."""
    rng = np.random.default_rng(6)
    x = rng.uniform(-0.2, 1.2, (4000, 2))
    polys = {name: Polygon(v) for v, name in _test_polygons() if name != "circle"}   # the ring test covers it
    hole = Polygon(0.5 + 0.5 * (polys["ellipse"].vertices - 0.5))
    shapes = [*polys.values(), Csg("difference", [Box([0, 0], [1, 1]), hole]),
              Csg("union", [polys["star"], Ball([0.9, 0.9], 0.2)]),
              Csg("intersection", [polys["ellipse"], Csg("difference", [polys["square"], Ball([0.5, 0.5], 0.1)])])]
    # points on each shape's boundary, exactly: its own vertices (phi = 0 there, neither inside nor outside)
    on = [v.vertices for v in polys.values()] + [hole.vertices, np.r_[polys["star"].vertices, [[0.9, 0.7]]],
                                                  polys["ellipse"].vertices]
    for shape, y in zip(shapes, on):
        phi = shape.phi(x)
        y = np.r_[x, y]
        np.testing.assert_array_equal(shape.inside(y), shape.phi(y) < 0)
        np.testing.assert_array_equal(shape.outside(y), shape.phi(y) > 0)
        for lo, hi in ((-math.inf, 0.05), (-0.03, math.inf), (-0.02, 0.02), (-0.1, 0.01), (-math.inf, math.inf)):
            np.testing.assert_allclose(shape.phi_clip(x, lo, hi), np.clip(phi, lo, hi), rtol=0, atol=1e-15)


def test_host_projection_moves_the_outside_points_only():
    """Domain.project_inside (the jittered fill's): points beyond phi = -margin land on it, the others stay put, for
    a disc, a polygon of the ring and a plate with a polygon hole."""
    rng = np.random.default_rng(7)
    x = rng.uniform(-0.2, 1.2, (3000, 2))
    t = np.linspace(0, 2 * np.pi, 300, endpoint=False)
    ring = Polygon(np.c_[0.5 + 0.45 * np.cos(t), 0.5 + 0.3 * np.sin(t)])
    hole = Polygon(np.c_[0.5 + 0.2 * np.cos(t), 0.5 + 0.1 * np.sin(t)])
    # four Newton steps: exact for the disc and the polygon, within 1e-8 beyond the box's corners (the CSG creases)
    for shape, tol in ((Ball([0.5, 0.5], 0.4), 1e-15), (ring, 1e-15), (Csg("difference", [Box([0, 0], [1, 1]), hole]),
                                                                        1e-8)):
        margin = 1e-3
        y = shape.project_inside(x, margin)
        out = shape.phi(x) > -margin
        np.testing.assert_array_equal(y[~out], x[~out])
        np.testing.assert_allclose(shape.phi(y[out]), -margin, rtol=0, atol=tol)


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


def _uniform_quadrature(domain, cells):
    """The midpoint sum over every cell of quadrature_measure's grid: the reference its adaptive blocks must equal."""
    from taichi_sph.core.domains import on_grid

    b = domain.bounds()
    extent = b[1] - b[0]
    n = np.maximum(1, np.rint(extent / (np.prod(extent) ** (1 / domain.dim) / cells))).astype(int)
    h = extent / n
    axes = [b[0][a] + (np.arange(n[a]) + 0.5) * h[a] for a in range(domain.dim)]
    phi = on_grid(axes, lambda p: domain.phi(p))
    return float(np.sum(np.clip(0.5 - phi / h.min(), 0.0, 1.0))) * float(np.prod(h))


def test_adaptive_quadrature_is_the_uniform_sum(tmp_path):
    """The blocks counted whole hold cells of fraction 0 or 1 only: the adaptive measure is the uniform grid's sum,
    for square and elongated boxes, 2D and 3D, with a mesh part, while evaluating phi at a few of the cells."""
    from taichi_sph.core import domains

    _l_prism().export(tmp_path / "l.stl")
    shapes = [({"difference": [{"box": {"min": [0, 0], "max": [1, 1]}}, {"disc": {"centre": [0.5, 0.5], "radius": 0.2}}]},
               2, 256),
              ({"difference": [{"box": {"min": [0, 0], "max": [3, 1]}}, {"disc": {"centre": [1.3, 0.4], "radius": 0.3}}]},
               2, 256),
              ({"union": [{"disc": {"centre": [0, 0], "radius": 0.4}}, {"disc": {"centre": [0.5, 0.1], "radius": 0.3}}]},
               2, 128),
              ({"difference": [{"box": {"min": [0, 0, 0], "max": [2, 1, 1]}},
                               {"sphere": {"centre": [0.7, 0.5, 0.5], "radius": 0.3}}]}, 3, 32),
              ({"difference": [{"box": {"min": [-0.1, -0.1, -0.1], "max": [1.1, 1.1, 0.6]}},
                               {"mesh": {"path": str(tmp_path / "l.stl")}}]}, 3, 48)]
    for spec, dim, cells in shapes:
        shape = domain_from_spec(spec, dim)
        counted = []
        real = shape.phi_clip
        shape.phi_clip = lambda x, lo=-math.inf, hi=math.inf: counted.append(len(x)) or real(x, lo, hi)
        uniform = _uniform_quadrature(shape, cells)
        counted.clear()
        assert quadrature_measure(shape, cells) == pytest.approx(uniform, rel=1e-13, abs=0)
        assert sum(counted) < 0.6 * cells**dim
    # the repository's plate with a hole: its measure as before the blocks (2026-12-24), to round-off
    plate = domain_from_spec(shapes[0][0], 2)
    assert quadrature_measure(plate) == pytest.approx(0.8743367489533652, rel=1e-14)
    assert domains.QUADRATURE_CELLS == {2: 2048, 3: 192}


def test_csg_measure_at_any_aspect_ratio():
    """|Omega| of CSG shapes in elongated boxes against their analytic measures: near cubic cells whose ramp is as
    wide as their shortest side, and a union's parts apart measured each over its own box (before 2026-12-24 one
    width over elongated cells: -0.53 %, +13.7 %, +71 %)."""
    ball = 4 / 3 * math.pi * 0.3**3
    pipe = domain_from_spec({"difference": [{"box": {"min": [0, 0, 0], "max": [8, 1, 1]}},
                                            {"sphere": {"centre": [4, 0.5, 0.5], "radius": 0.3}}]}, 3)
    assert quadrature_measure(pipe, 96) == pytest.approx(8 - ball, rel=5e-5)
    balls = {"union": [{"sphere": {"centre": [0, 0, 0], "radius": 0.05}}, {"sphere": {"centre": [10, 0, 0], "radius": 0.05}}]}
    assert domain_from_spec(balls, 3).measure() == pytest.approx(2 * 4 / 3 * math.pi * 0.05**3, rel=1e-14)
    discs = {"union": [{"disc": {"centre": [0, 0], "radius": 0.05}}, {"disc": {"centre": [100, 0], "radius": 0.05}},
                       {"disc": {"centre": [100.04, 0], "radius": 0.05}}]}        # the last two overlap: one group
    lens = 2 * 0.05**2 * (math.acos(0.4) - 0.4 * math.sqrt(1 - 0.4**2))
    assert domain_from_spec(discs, 2).measure() == pytest.approx(3 * math.pi * 0.05**2 - lens, rel=1e-5)
    strip = {"union": [{"box": {"min": [0, 0], "max": [1, 1]}}, {"box": {"min": [0.5, 0], "max": [1000, 0.001]}}]}
    assert domain_from_spec(strip, 2).measure() == pytest.approx(1 + 999.5 * 0.001, rel=5e-4)


def test_csg_of_meshes_is_measured_near_their_surfaces(tmp_path):
    """A union of two copies of a mesh is the mesh: its quadrature against the exact volume, with phi evaluated at
    fewer than 10^6 points (before 2026-12-24 at all 192^3 cells, each mesh: 26 s for the capsule)."""
    from taichi_sph.core.meshes import Mesh

    _l_prism().export(tmp_path / "l.stl")
    counted = []
    real = Mesh.phi_clip
    mesh = {"mesh": {"path": str(tmp_path / "l.stl")}}
    shape = domain_from_spec({"intersection": [mesh, mesh]}, 3)
    for part in shape.parts:
        part.phi_clip = lambda x, lo=-math.inf, hi=math.inf, part=part: counted.append(len(x)) or real(part, x, lo, hi)
    assert quadrature_measure(shape) == pytest.approx(0.5 * 0.64, rel=2e-5)
    assert 0 < sum(counted) < 1e6


@pytest.mark.parametrize("op", ["union", "intersection", "difference"])
def test_csg_normal_is_its_owning_part_s_own(op):
    """grad phi of a combination from the part that gives phi there (a polygon's exact normal, reversed where it is
    subtracted), one evaluation per part: against the parts' analytic normals and central differences of phi."""
    square = Polygon(np.array([[0.3, 0.3], [0.9, 0.3], [0.9, 0.9], [0.3, 0.9]]))
    disc = Ball(np.array([0.35, 0.4]), 0.3)
    csg = Csg(op, [disc, square])
    rng = np.random.default_rng(4)
    x = rng.random((4000, 2)) * 1.4 - 0.2
    phi, n = csg.phi_and_normal(x)
    np.testing.assert_array_equal(phi, csg.phi(x))
    pd, ps = disc.phi(x), square.phi(x)
    sq = -ps if op == "difference" else ps
    by_square = {"union": ps < pd, "intersection": ps > pd, "difference": -ps > pd}[op]
    gap = np.abs(pd - sq) > 1e-3                       # away from the crease where both give phi
    centre = (x - disc.centre) / np.linalg.norm(x - disc.centre, axis=1, keepdims=True)
    owned_by_disc = ~by_square & gap & (np.linalg.norm(x - disc.centre, axis=1) > 1e-3)
    np.testing.assert_allclose(n[owned_by_disc], centre[owned_by_disc], atol=1e-8)
    exact = square.phi_and_normal(x)[1] * (-1.0 if op == "difference" else 1.0)
    np.testing.assert_array_equal(n[by_square & gap], exact[by_square & gap])
    smooth = gap & (ps > 1e-3) | gap & (ps < -1e-3)   # off the square's own corners' diagonals central differences hold
    diff = Domain.normal(csg, x[smooth])
    corner = np.abs(np.abs(x[smooth] - 0.6).max(axis=1) - np.abs(x[smooth] - 0.6).min(axis=1)) < 1e-3
    np.testing.assert_allclose(n[smooth][~corner], diff[~corner], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)


@pytest.mark.parametrize("spec,match", [
    ({"disc": {"centre": [0.5], "radius": 1}}, "centre: expected 2 finite numbers"),
    ({"disc": {"centre": ["a", 0], "radius": 1}}, r"centre: expected 2 finite numbers, got \['a', 0\]"),
    ({"disc": {"centre": [0, 0], "radius": -1}}, "radius: expected a positive number"),
    ({"sphere": {"centre": [0, 0], "radius": 1}}, "sphere is 3D"),
    ({"torus": {}}, "unknown domain 'torus'"),
    ({"union": [{"disc": {"centre": [0, 0], "radius": 1}}]}, "at least two"),
    ({"polygon": {"vertices": [[0, 0], [1, 1], [2, 2]]}}, r"area is 0; expected a positive finite area"),
    ({"polygon": {"vertices": [[0, 0], [1e308, 0], [0, 1e308]]}}, r"area is inf; expected a positive finite area"),
    ({"polygon": {"vertices": [[0, 0], [1, "x"], [0, 1]]}}, r"finite numbers \(got \[\[0, 0\], \[1, 'x'\]"),
    ({"polygon": {"vertices": "abc"}}, r"vertices: no such file 'abc' \(a string names a file of vertices, .npy or "
                                       r"text x, y; expected that, or at least 3 points \[x, y\] of finite numbers\)"),
    ({"polygon": {"vertices": [[0, 0], [3, 2], [3, 0], [0, 1]]}}, r"simple polygon.*Self-intersection\[1 0.66"),
    # before 2026-12-25: "the polygon's area is 0" (the lobes cancel), and a list that left out mesh
    ({"polygon": {"vertices": [[0, 0], [1, 1], [1, 0], [0, 1]]}}, r"simple polygon.*Self-intersection\[0.5 0.5"),
    ({"disc": {"centre": [0, 0], "radius": 1}, "box": {"min": [0, 0], "max": [1, 1]}},
     r"cloud.domain: expected a mapping of exactly one key, one of box, disc, sphere, polygon, mesh, union, "
     r"intersection, difference \(got the keys disc, box\)"),
    # empty combinations: the run's sampling of the first looped forever, the second was "about nan GiB"
    ({"difference": [{"disc": {"centre": [0, 0], "radius": 1}}, {"disc": {"centre": [0, 0], "radius": 2}}]},
     r"cloud.domain.difference: the domain is empty \(\|Omega\| = 0 by quadrature"),
    ({"intersection": [{"disc": {"centre": [0, 0], "radius": 1}}, {"disc": {"centre": [5, 0], "radius": 1}}]},
     r"cloud.domain.intersection: the domain is empty .*expected parts that overlap"),
    # a disc minus the same disc: phi = |phi_disc| >= 0, zero on the circle, which the ramp counted half inside
    # (|Omega| = 3.8e-4 of 0.785; validate said ok and the run's sampling found no point, "too thin")
    ({"difference": [{"disc": {"centre": [0.5, 0.5], "radius": 0.5}}, {"disc": {"centre": [0.5, 0.5], "radius": 0.5}}]},
     r"cloud.domain.difference: the domain is empty \(\|Omega\| = 0 by quadrature"),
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


CAPSULE = Path(__file__).resolve().parents[1] / "scenes" / "meshes" / "capsule.stl"


def _brute_distance(mesh, p):
    """The distance from each point to the nearest of all the mesh's triangles (trimesh's exact point-triangle
    projection, every triangle tried): the oracle of the mesh domain's distance."""
    tri = mesh.triangles
    out = np.empty(len(p))
    for k, q in enumerate(p):
        out[k] = np.linalg.norm(trimesh.triangles.closest_point(tri, np.repeat(q[None], len(tri), 0)) - q, axis=1).min()
    return out


def _capsule_phi(p):
    z = np.clip(p[:, 2] - 0.5, -0.25, 0.25)
    return np.sqrt((p[:, 0] - 0.5) ** 2 + (p[:, 1] - 0.5) ** 2 + (p[:, 2] - 0.5 - z) ** 2) - 0.25


def _near_surface(rng, n):
    """Points of the capsule's padded box and points within 1e-14..1e-2 of its surface."""
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    centre = np.array([0.5, 0.5, 0.5]) + np.column_stack([np.zeros((n, 2)), rng.uniform(-0.25, 0.25, n)])
    on = centre + u * 0.25
    off = rng.choice([-1.0, 1.0], n) * np.logspace(-14, -2, n)
    box = rng.uniform(0.1, 0.9, (n, 3))
    return np.vstack([box, on + off[:, None] * u])


def test_mesh_domain_distance_is_exact():
    """phi of the capsule's mesh: its magnitude that of the nearest triangle (all tried), within the faceting
    (2.2e-3) of the capsule's own distance, its sign the capsule's wherever the facets cannot change it."""
    from taichi_sph.core.meshes import Mesh

    m = domain_from_spec({"mesh": {"path": str(CAPSULE)}}, 3)
    assert isinstance(m, Mesh)
    tm = trimesh.load_mesh(CAPSULE)
    p = _near_surface(np.random.default_rng(0), 300)
    phi = m.phi(p)
    np.testing.assert_allclose(np.abs(phi), _brute_distance(tm, p), rtol=1e-12, atol=1e-15)
    exact = _capsule_phi(p)
    assert np.abs(phi - exact).max() < 3e-3
    clear = np.abs(exact) > 3e-3
    assert np.all(np.sign(phi[clear]) == np.sign(exact[clear]))
    capsule = math.pi * 0.25**2 * 0.5 + 4 / 3 * math.pi * 0.25**3
    assert m.measure() == pytest.approx(capsule, rel=0.02)     # the faceted surface encloses slightly less
    np.testing.assert_array_equal(m.bounds(), tm.bounds)


def test_mesh_domain_clip_inside_and_normals():
    """phi_clip = clip(phi) (the bounded search and the winding number beyond it); inside / outside are phi < 0
    / phi > 0, the mesh's own vertices neither; the normal is grad phi (central differences) and unit."""
    m = domain_from_spec({"mesh": {"path": str(CAPSULE)}}, 3)
    rng = np.random.default_rng(1)
    p = np.vstack([_near_surface(rng, 2000), m.vertices])
    phi = m.phi(p)
    for lo, hi in [(-0.05, 0.05), (-0.02, math.inf), (-math.inf, 0.03), (-0.3, 0.01), (-1e-3, 1e-3), (0.0, 0.0)]:
        np.testing.assert_array_equal(m.phi_clip(p, lo, hi), np.clip(phi, lo, hi))
    np.testing.assert_array_equal(m.inside(p), phi < 0)
    np.testing.assert_array_equal(m.outside(p), phi > 0)
    k = len(p) - len(m.vertices)
    assert not m.inside(p[k:]).any() and not m.outside(p[k:]).any()
    q = p[(np.abs(phi) > 1e-3) & (np.abs(phi) < 0.1)]
    value, n = m.phi_and_normal(q)
    np.testing.assert_array_equal(value, m.phi(q))
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1, atol=1e-14)
    eps = 1e-7
    fd = np.stack([(m.phi(q + eps * e) - m.phi(q - eps * e)) / (2 * eps) for e in np.eye(3)], axis=1)
    assert np.percentile(np.abs(n - fd).max(axis=1), 99) < 1e-6    # a few points sit on a ridge of phi
    small = p[::5][:500]       # fewer points than half the triangles: the prebuilt tree, the winding number's sign
    assert 2 * len(small) < len(m.faces) < len(p)
    for a, b in zip(m.phi_and_normal(small), m.phi_and_normal(np.vstack([small, p]))):
        np.testing.assert_array_equal(a, b[:len(small)])
    on = m.vertices[:50]
    value, n = m.phi_and_normal(on)
    assert np.all(value == 0) and np.all(np.einsum("nd,nd->n", n, on - 0.5) > 0)   # outward on the surface


def _l_prism(height=0.5, flip=False):
    """A closed L-shaped prism (the L of [0,1]^2 minus [0.4,1]^2, z in [0, height]): a concave edge at x = y = 0.4."""
    xy = np.array([[0, 0], [1, 0], [1, 0.4], [0.4, 0.4], [0.4, 1], [0, 1]], float)
    v = np.vstack([np.column_stack([xy, np.zeros(6)]), np.column_stack([xy, np.full(6, height)])])
    fan = [(3, 4, 5), (3, 5, 0), (3, 0, 1), (3, 1, 2)]         # the L is star-shaped about its reflex vertex 3
    faces = [(a, c, b) for a, b, c in fan] + [(a + 6, b + 6, c + 6) for a, b, c in fan]
    for i in range(6):
        j = (i + 1) % 6
        faces += [(i, j, j + 6), (i, j + 6, i + 6)]
    f = np.array(faces)
    return trimesh.Trimesh(vertices=v, faces=f[:, ::-1] if flip else f, process=True)


def test_mesh_domain_concave_edge(tmp_path):
    """Near the L prism's concave edge the sign is containment in the L (shapely) and the height range, the
    magnitude the nearest triangle's; the same surface with its triangles reversed is the same domain."""
    import shapely

    prism = _l_prism()
    assert prism.is_watertight and prism.volume == pytest.approx(0.5 * 0.64)
    prism.export(tmp_path / "l.stl")
    _l_prism(flip=True).export(tmp_path / "l_flipped.stl")
    m = domain_from_spec({"mesh": {"path": str(tmp_path / "l.stl")}}, 3)
    rng = np.random.default_rng(2)
    p = np.column_stack([0.4 + rng.normal(0, 0.02, 400) * np.logspace(-10, 0, 400), 0.4 + rng.normal(0, 0.02, 400),
                         rng.uniform(-0.05, 0.55, 400)])
    phi = m.phi(p)
    stored = trimesh.load_mesh(tmp_path / "l.stl")      # STL holds f32 vertices: 0.4 is 0.4 + 6e-9
    np.testing.assert_allclose(np.abs(phi), _brute_distance(stored, p), rtol=1e-12, atol=1e-15)
    L = shapely.Polygon([[0, 0], [1, 0], [1, 0.4], [0.4, 0.4], [0.4, 1], [0, 1]])
    inside = shapely.contains_xy(L, p[:, 0], p[:, 1]) & (p[:, 2] > 0) & (p[:, 2] < 0.5)
    clear = np.abs(phi) > 1e-7
    np.testing.assert_array_equal((phi < 0)[clear], inside[clear])
    box = rng.uniform(-0.2, 1.2, (20000, 3))        # the voxel table's signs, and the winding number's between
    inside = shapely.contains_xy(L, box[:, 0], box[:, 1]) & (box[:, 2] > 0) & (box[:, 2] < 0.5)
    np.testing.assert_array_equal(m.inside(box), inside)
    np.testing.assert_array_equal(m.outside(box), ~inside)
    flipped = domain_from_spec({"mesh": {"path": str(tmp_path / "l_flipped.stl")}}, 3)
    np.testing.assert_array_equal(flipped.phi(p), phi)
    assert flipped.measure() == pytest.approx(0.32)


def test_mesh_domain_refusals(tmp_path):
    bad = tmp_path / "open.stl"
    trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [0, 1, 0]], faces=[[0, 1, 2]]).export(bad)
    with pytest.raises(CloudError, match="not a closed surface"):
        domain_from_spec({"mesh": {"path": str(bad)}}, 3)
    with pytest.raises(CloudError, match="no such file"):
        domain_from_spec({"mesh": {"path": str(tmp_path / "none.stl")}}, 3)
    with pytest.raises(CloudError, match=r"cloud.domain.mesh.cell: unknown key \(a mesh's distance is exact"):
        domain_from_spec({"mesh": {"path": str(CAPSULE), "cell": 0.01}}, 3)
    with pytest.raises(CloudError, match=r"cloud.domain.disc.raduis: unknown key; did you mean cloud.domain.disc.rad"):
        domain_from_spec({"disc": {"centre": [0, 0], "raduis": 1}}, 2)
    with pytest.raises(CloudError, match=r"cloud.domain.union\[1\].box.zzz: unknown key; known keys: min, max"):
        domain_from_spec({"union": [{"disc": {"centre": [0, 0], "radius": 1}}, {"box": {"min": [0, 0], "zzz": 1}}]}, 2)
    a = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    b = a.copy()
    a.apply_translation([0.4, 0.5, 0.5])
    b.apply_translation([0.6, 0.5, 0.5])
    trimesh.util.concatenate([a, b]).export(tmp_path / "two.ply")     # closed, oriented, but overlapping
    with pytest.raises(CloudError, match=r"intersects itself \(triangles \d+ and \d+ cross, the first near .*union or"):
        domain_from_spec({"mesh": {"path": str(tmp_path / "two.ply")}}, 3)
    inner = a.copy()
    inner.apply_scale(0.5)                                            # inside a, the same orientation: no crossing
    inner.apply_translation(0.5 * np.asarray(a.centroid))
    trimesh.util.concatenate([a, inner]).export(tmp_path / "nested.ply")
    with pytest.raises(CloudError, match=r"encloses a region more than once \(winding number 2 at .*union or diff"):
        domain_from_spec({"mesh": {"path": str(tmp_path / "nested.ply")}}, 3)
    spike = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    v = spike.vertices.copy()
    v[np.argmax(v[:, 2])] = [0.0, 0.0, -0.4]                         # the top vertex pushed out through the bottom
    trimesh.Trimesh(v, spike.faces, process=False).export(tmp_path / "spike.stl")
    with pytest.raises(CloudError, match=r"spike.stl intersects itself \(triangles \d+ and \d+ cross"):
        domain_from_spec({"mesh": {"path": str(tmp_path / "spike.stl")}}, 3)
    text = tmp_path / "text.stl"
    text.write_text("not a mesh")
    with pytest.raises(CloudError, match="cloud.domain.mesh.path"):
        domain_from_spec({"mesh": {"path": str(text)}}, 3)


def test_mesh_files_without_triangles(tmp_path):
    """trimesh reads an empty, garbled, truncated or facet-less file as an empty mesh: each is named for what it is
    (before 2026-12-24 all were 'not a closed surface (not watertight)')."""
    binary = trimesh.load(CAPSULE).export(file_type="stl")
    files = {"empty.stl": (b"", r"empty.stl is an empty file \(0 bytes\); expected a closed surface mesh"),
             "garbage.stl": (b"hello world\nnot an stl\n", r"cannot read as STL \(neither ASCII, which begins with "
                             r"'solid', nor binary: 23 bytes, fewer than a binary STL's 84-byte header\)"),
             "noise.stl": (bytes(range(256)), r"cannot read as STL \(not ASCII, .* header says \d+ triangles"),
             "solid0.stl": (b"solid x\nendsolid x\n", r"has no triangles \(an ASCII STL with no facet\)"),
             "zero.stl": (bytes(84), r"has no triangles \(a binary STL of 0 facets\)"),
             "trunc.stl": (binary[:30000], r"header says 1152 triangles, which take 84 \+ 50 x 1152 = 57684 bytes, and "
                           r"the file has 30000: truncated\?\)"),
             # before 2026-12-25: "(Not a ply file!)", "('x')" and a bare AxisError traceback
             "empty.ply": (b"", r"empty.ply is an empty file \(0 bytes\); expected a closed surface mesh"),
             "garbage.ply": (b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n0 0\n",
                             r"cannot read as PLY \(its header gives the vertices no properties; expected x, y and z"),
             "text.ply": (b"hello\n", r"cannot read as PLY \(it does not begin with 'ply'"),
             "open.ply": (b"ply\nformat ascii 1.0\nelement vertex 3\n", r"no 'end_header' line closes its header"),
             "flat2d.obj": (b"v 0 0\nv 1 0\nv 0 1\nv 1 1\nf 1 2 3\nf 2 4 3\n",
                            r"flat2d.obj has 2D vertices \(4 of them\); expected a closed 3D surface")}
    for name, (data, match) in files.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(CloudError, match="cloud.domain.mesh.path: .*" + match):
            domain_from_spec({"mesh": {"path": str(tmp_path / name)}}, 3)
    trimesh.PointCloud(np.random.default_rng(0).random((100, 3))).export(tmp_path / "points.ply")
    with pytest.raises(CloudError, match=r"points.ply has no triangles: a point cloud is not a surface \(100 points\)"):
        domain_from_spec({"mesh": {"path": str(tmp_path / "points.ply")}}, 3)


_SLIVER_CUBE = ([[0, 0, 0], [0, 0, 1], [0, 1, 0], [0, 1, 1], [1, 0, 0], [1, 0, 1], [1, 1, 0], [1, 1, 1], [0.5, 0, 1]],
                [[1, 3, 0], [4, 1, 0], [0, 3, 2], [2, 4, 0], [5, 1, 4], [3, 7, 2], [6, 4, 2], [2, 7, 6], [6, 5, 4],
                 [7, 5, 6], [1, 8, 3], [8, 5, 7], [8, 7, 3], [5, 8, 1]])   # the top has a vertex mid-edge, closed by
                                                                           # the zero-area triangle 13


def test_mesh_with_a_zero_area_sliver(tmp_path):
    """A T-junction closed by a zero-area triangle (as STL exporters do) is mended: the sliver dropped and the
    triangle across its long edge split at its middle vertex, the same cube (before 2026-12-24 refused: 'intersects
    itself (triangles 10 and 4 cross'); a sliver with no single triangle across its long edge is named."""
    v, f = _SLIVER_CUBE
    trimesh.Trimesh(v, f, process=False).export(tmp_path / "sliver.stl")
    cube = domain_from_spec({"mesh": {"path": str(tmp_path / "sliver.stl")}}, 3)
    assert cube.measure() == pytest.approx(1.0, rel=1e-14) and len(cube.faces) == 14
    p = np.random.default_rng(5).uniform(-0.3, 1.3, (2000, 3))
    p[:500, 2] = 1.0 + np.random.default_rng(6).uniform(-0.05, 0.05, 500)   # near the mended top
    np.testing.assert_allclose(cube.phi(p), Box(np.zeros(3), np.ones(3)).phi(p), atol=1e-14)
    loose = trimesh.creation.box(bounds=[[0, 0, 0], [1, 1, 1]])
    stray = trimesh.Trimesh(np.vstack([loose.vertices, [[2, 0, 0], [3, 0, 0], [4, 0, 0]]]),
                            np.vstack([loose.faces, [[8, 9, 10]]]), process=False)
    stray.export(tmp_path / "stray.stl")
    with pytest.raises(CloudError, match=r"triangle 12 \(0-based, in file order\) of .*stray.stl has zero area and no "
                                         r"single triangle across its long edge"):
        domain_from_spec({"mesh": {"path": str(tmp_path / "stray.stl")}}, 3)


def test_a_mesh_with_many_t_junctions_is_mended_into_the_same_closed_surface():
    """Hundreds of T-junctions, each closed by a zero-area triangle: the mended mesh is watertight and encloses the
    original icosphere's volume, with one triangle more for each one split and one less for each sliver dropped.
    (Each sliver searched every triangle before 2026-12-25: 4.7 s for 1000 in 83 920 triangles, quadratic.)"""
    from taichi_sph.core.meshes import _mend_slivers

    sphere = trimesh.creation.icosphere(4, radius=0.5)
    v, f = [*sphere.vertices], sphere.faces.tolist()
    rng, used, split = np.random.default_rng(0), set(), 0
    for k in rng.permutation(len(f)):
        a, b, c = f[k]
        if split == 300 or used & {a, b, c}:
            continue
        used |= {a, b, c}
        v.append((sphere.vertices[a] + sphere.vertices[b]) / 2)   # a vertex on the edge (a, b) ...
        f[k] = [a, len(v) - 1, c]
        f += [[len(v) - 1, b, c], [b, a, len(v) - 1]]              # ... and the exporter's sliver closing it
        split += 1
    faces, origin, left = _mend_slivers(np.array(v), np.array(f))
    mended = trimesh.Trimesh(np.array(v), faces, process=False)
    assert split == 300 and left == [] and len(faces) == len(f)
    assert mended.is_watertight and mended.volume == pytest.approx(sphere.volume, rel=1e-12)
    assert np.all(origin < len(f)) and len(np.unique(origin)) == len(faces) - split   # each split half's origin


@pytest.mark.parametrize("swapped", [False, True])
def test_a_t_junction_of_two_vertices_closed_by_a_chain_of_slivers_is_mended_in_either_order(swapped):
    """A hostile user's cube: the triangle across an edge split at 0.3 and 0.6 of it, the split closed by the chain of
    slivers (a, p1, p2), (a, p2, b). In this file order the first sliver split the second's triangle across, and the
    second, popped from the queue already split, came back to life and was refused; swapped, it was mended."""
    from taichi_sph.core.meshes import _mend_slivers

    box = trimesh.creation.box((1, 1, 1))
    v, f = [list(p) for p in box.vertices], [list(t) for t in box.faces]
    a, b = f[0][0], f[0][1]
    k, d = next((k, t[(i + 2) % 3]) for k, t in enumerate(f) for i in range(3) if t[i] == b and t[(i + 1) % 3] == a)
    p1, p2 = len(v), len(v) + 1
    v += [list(0.7 * box.vertices[a] + 0.3 * box.vertices[b]), list(0.4 * box.vertices[a] + 0.6 * box.vertices[b])]
    del f[k]
    f += [[b, p2, d], [p2, p1, d], [p1, a, d]]
    slivers = [[a, p1, p2], [a, p2, b]]
    f += slivers[::-1] if swapped else slivers
    faces, origin, left = _mend_slivers(np.array(v, float), np.array(f))
    mended = trimesh.Trimesh(np.array(v, float), faces, process=False)
    assert left == [] and mended.is_watertight and mended.volume == pytest.approx(1.0, rel=1e-14)


def test_mesh_domain_checked_once_per_contents(tmp_path, monkeypatch):
    """The same bytes at the same path are read and checked once per process (validate, the run and each sweep case
    build the domain again); an edited file is checked again, and a refused one is never remembered as good."""
    from taichi_sph.core import meshes

    calls = []
    real = meshes._self_intersection
    monkeypatch.setattr(meshes, "_self_intersection", lambda v, f: calls.append(len(f)) or real(v, f))
    path = tmp_path / "l.stl"
    _l_prism().export(path)
    spec = {"mesh": {"path": str(path)}}
    first = domain_from_spec(spec, 3)
    assert domain_from_spec(spec, 3) is first and len(calls) == 1
    _l_prism(height=0.7).export(path)              # edited in place: new bytes, the same name
    second = domain_from_spec(spec, 3)
    assert second is not first and len(calls) == 2
    assert second.bounds()[1][2] == pytest.approx(0.7) and first.bounds()[1][2] == pytest.approx(0.5)
    trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [0, 1, 0]], faces=[[0, 1, 2]]).export(path)
    for _ in range(2):
        with pytest.raises(CloudError, match="not a closed surface"):
            domain_from_spec(spec, 3)
    _l_prism().export(path)                        # mended: the first contents again
    assert domain_from_spec(spec, 3) is first and len(calls) == 2


def test_csg_measure_once_per_shape(tmp_path, monkeypatch):
    """The quadrature runs once per shape in a process (0.9 s for a plate with a hole, 3.7 s for a box less a mesh):
    the same mapping built again reuses it, another shape or an edited mesh does not."""
    from taichi_sph.core import domains

    calls = []
    real = domains.quadrature_measure
    monkeypatch.setattr(domains, "_MEASURES", {})
    monkeypatch.setattr(domains, "quadrature_measure", lambda d, cells=None: calls.append(d) or real(d, 256 if d.dim == 2 else 48))
    plate = {"difference": [{"box": {"min": [0, 0], "max": [1, 1]}}, {"disc": {"centre": [0.5, 0.5], "radius": 0.2}}]}
    first = domain_from_spec(plate, 2).measure()
    assert domain_from_spec(plate, 2).measure() == first and len(calls) == 1
    assert first == pytest.approx(1 - math.pi * 0.04, rel=1e-4)
    other = {"difference": [plate["difference"][0], {"disc": {"centre": [0.5, 0.5], "radius": 0.3}}]}
    assert domain_from_spec(other, 2).measure() == pytest.approx(1 - math.pi * 0.09, rel=1e-4) and len(calls) == 2
    path = tmp_path / "l.stl"
    _l_prism().export(path)
    cut = {"difference": [{"box": {"min": [-1, -1, -1], "max": [2, 2, 2]}}, {"mesh": {"path": str(path)}}]}
    assert domain_from_spec(cut, 3).measure() == pytest.approx(27 - 0.64 * 0.5, abs=0.02) and len(calls) == 3
    domain_from_spec(cut, 3).measure()
    _l_prism(height=0.7).export(path)               # the same mapping, another surface
    assert domain_from_spec(cut, 3).measure() == pytest.approx(27 - 0.64 * 0.7, abs=0.02) and len(calls) == 4


def _layer_of(region, p, dx):
    return np.rint(np.ceil(region.phi(p) / dx - 1e-9)).astype(int)


def test_resampled_layers_are_even_on_a_disc():
    """Each layer of a disc: round(2 pi r_k / dx) nodes on its circle, all chords equal (the repulsion leaves
    0.75-1.35 dx and about 4 % too few nodes)."""
    from taichi_sph.core.build import fixed_layers

    disc = Ball([0.5, 0.5], 0.5)
    dx = math.sqrt(disc.measure() / 10000)
    p = fixed_layers(disc, dx, 5)
    k = _layer_of(disc, p, dx)
    for layer in range(1, 6):
        q = p[k == layer] - 0.5
        r_k = 0.5 + (layer - 0.5) * dx
        np.testing.assert_allclose(np.hypot(q[:, 0], q[:, 1]), r_k, rtol=1e-12)
        assert len(q) == round(2 * math.pi * r_k / dx)
        a = np.sort(np.arctan2(q[:, 1], q[:, 0]))
        gaps = np.diff(np.r_[a, a[0] + 2 * math.pi])
        np.testing.assert_allclose(gaps, 2 * math.pi / len(q), rtol=1e-6)


@pytest.mark.parametrize("spec", [
    {"difference": [{"disc": {"centre": [0.5, 0.5], "radius": 0.5}}, {"disc": {"centre": [0.6, 0.5], "radius": 0.15}}]},
    {"polygon": {"vertices": [[0, 0], [1, 0.1], [0.2, 0.9]]}},
    {"union": [{"disc": {"centre": [0.3, 0.5], "radius": 0.25}}, {"disc": {"centre": [0.7, 0.5], "radius": 0.25}}]},
    {"polygon": {"vertices": [[0, 0], [0.866, 0.5], [0.841, 0.543], [-0.025, 0.043]]}},   # 30 degrees, 13 % short
])
def test_resampled_layers_follow_corners_holes_and_kinks(spec):
    """Convex corners (layer 1 is an arc of radius dx/2), a hole (two curves a layer) and the concave kinks of
    a union: every layer's nodes on its level set, neighbours along it dx apart within 2 % for 95 % of the
    nodes (a curve of length l has round(l / dx) of them) and within 10 % next to a kink (the level set's
    projection bends the chords there)."""
    from taichi_sph.core.build import fixed_layers

    region = domain_from_spec(spec, 2)
    dx = math.sqrt(region.measure() / 4000)
    p = fixed_layers(region, dx, 4)
    k = _layer_of(region, p, dx)
    np.testing.assert_allclose(region.phi(p), (k - 0.5) * dx, atol=1e-9 * dx)
    for layer in range(1, 5):
        q = p[k == layer]
        near = cKDTree(q).query(q, k=3)[0][:, 1:]
        assert near.min() > 0.9 * dx and near.max() < 1.1 * dx, (layer, near.min() / dx, near.max() / dx)
        assert np.mean(np.abs(near / dx - 1) < 0.02) > 0.95


def test_lattice_rows_along_straight_edges_stay():
    """An L whose edges lie on lattice lines: its layers are lattice rows already (the repulsion moves only
    the nodes near its corners) and are kept as they are; the plate's hole is resampled, its box is not."""
    from taichi_sph.core.build import even_layers, fixed_layers

    for spec, kept in (({"polygon": {"vertices": [[0, 0], [1, 0], [1, 0.5], [0.5, 0.5], [0.5, 1], [0, 1]]}}, 5),
                       ({"difference": [{"box": {"min": [0, 0], "max": [1, 1]}},
                                        {"disc": {"centre": [0.5, 0.5], "radius": 0.2}}]}, 0)):
        region = domain_from_spec(spec, 2)
        dx = math.sqrt(region.measure() / 10000)
        evened = even_layers(region, boundary_layers(region, dx, 5), dx)
        p = fixed_layers(region, dx, 5)
        k, k0 = _layer_of(region, p, dx), _layer_of(region, evened, dx)
        same = [layer for layer in range(1, 6) if np.array_equal(p[k == layer], evened[k0 == layer])]
        assert len(same) == kept
        if not kept:   # the outer curve of each layer kept node for node, the hole's resampled
            outer = lambda a: a[np.abs(a - 0.5).max(axis=1) > 0.45]
            for layer in range(1, 6):
                np.testing.assert_array_equal(np.sort(outer(p[k == layer]), axis=0),
                                              np.sort(outer(evened[k0 == layer]), axis=0))


def test_layers_that_cannot_be_followed_stay_evened():
    """Two discs 1.5 dx apart: the layers of the gap touch themselves; those keep the repulsion's nodes, and no
    two fixed nodes come closer than dx/2."""
    from taichi_sph.core.build import even_layers, fixed_layers, resample_layers

    region = domain_from_spec({"union": [{"disc": {"centre": [0.25, 0.5], "radius": 0.24}},
                                         {"disc": {"centre": [0.75, 0.5], "radius": 0.24}}]}, 2)
    dx = math.sqrt(region.measure() / 2000)
    evened = even_layers(region, boundary_layers(region, dx, 5), dx)
    p = resample_layers(region, evened, dx)
    np.testing.assert_array_equal(p, fixed_layers(region, dx, 5))
    k, k0 = _layer_of(region, p, dx), _layer_of(region, evened, dx)
    kept = [layer for layer in range(1, 6) if np.array_equal(p[k == layer], evened[k0 == layer])]
    assert 1 in kept and len(kept) < 5      # layer 1 is two circles dx/2 apart in the gap; the outer ones merge
    assert cKDTree(p).query(p, k=2)[0][:, 1].min() > dx / 2


def test_cycle_order_matches_a_walk():
    """The list ranking of the cycles of a permutation against following it node by node."""
    from taichi_sph.core.build import _cycle_order

    rng = np.random.default_rng(3)
    succ = np.empty(500, np.int64)
    perm = rng.permutation(500)
    cuts = np.sort(rng.choice(np.arange(1, 500), 7, replace=False))
    for cyc in np.split(perm, cuts):          # eight cycles of random lengths
        succ[cyc] = np.roll(cyc, -1)
    walked = []
    seen = np.zeros(500, bool)
    for start in range(500):
        if not seen[start]:
            c, i = [], start
            while not seen[i]:
                seen[i] = True
                c.append(i)
                i = succ[i]
            walked.append(c)
    got = _cycle_order(succ)
    assert sorted(map(tuple, walked)) == sorted(tuple(c.tolist()) for c in got)


def test_mesh_domain_on_a_grid(tmp_path):
    """The device grid's samples of a mesh (one winding number a region beyond the band) are max(phi, lo) at every
    node up to the band outside; beyond it an upper bound of phi within a cell's diagonal; on a grid too coarse for
    the regions (the plain path) max(phi, lo) everywhere."""
    from taichi_sph.core.sdf import lipschitz

    _l_prism().export(tmp_path / "l.stl")
    for path in (CAPSULE, tmp_path / "l.stl"):
        m = domain_from_spec({"mesh": {"path": str(path)}}, 3)
        b = m.bounds()
        for cell, lo in [(0.02, -0.1), (0.05, -0.01)]:
            axes = [b[0][a] - 0.2 + cell * np.arange(int(np.ceil((b[1][a] - b[0][a] + 0.4) / cell))) for a in range(3)]
            grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
            values = m.phi_on_grid(axes, lo).ravel()
            phi = m.phi(grid)
            exact = phi < -lo
            if cell < -lo:
                assert (~exact).sum() > 100
                np.testing.assert_array_equal(values[exact], np.maximum(phi, lo)[exact])
                assert np.all(values[~exact] >= phi[~exact]) and np.all(values[~exact] > -lo)
                assert np.all(values[~exact] <= phi[~exact] + math.sqrt(3) * cell)
                # a slope of at most 2 per axis where the bound meets the band (its nodes within a cell of it)
                assert lipschitz(values.reshape(tuple(len(a) for a in axes)), cell) <= 2 * math.sqrt(3) * (1 + 1e-12)
            else:
                np.testing.assert_array_equal(values, m.phi_clip(grid, lo))


def test_csg_with_a_mesh_part():
    """A box with a capsule-shaped cavity (difference with a mesh part): phi_clip, inside and the device grid's
    samples are those of max(phi_box, -phi_mesh), part by part."""
    spec = {"difference": [{"box": {"min": [0, 0, 0], "max": [1, 1, 1]}}, {"mesh": {"path": str(CAPSULE)}}]}
    shape = domain_from_spec(spec, 3)
    box, mesh = Box(np.zeros(3), np.ones(3)), domain_from_spec(spec["difference"][1], 3)
    p = np.vstack([_near_surface(np.random.default_rng(3), 1500), np.random.default_rng(4).uniform(-0.1, 1.1, (2000, 3))])
    phi = np.maximum(box.phi(p), -mesh.phi(p))
    np.testing.assert_array_equal(shape.phi(p), phi)
    for lo, hi in [(-0.05, 0.05), (-0.02, math.inf), (-math.inf, 0.03)]:
        np.testing.assert_array_equal(shape.phi_clip(p, lo, hi), np.clip(phi, lo, hi))
    np.testing.assert_array_equal(shape.inside(p), phi < 0)
    axes = [np.linspace(-0.1, 1.1, 25)] * 3
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    np.testing.assert_array_equal(shape.phi_on_grid(axes, -0.1).ravel(),
                                  np.maximum(np.maximum(box.phi(grid), -mesh.phi(grid)), -0.1))


def test_mesh_domain_hollow_shell(tmp_path):
    """A sphere with a spherical cavity in one file (the inner surface facing inward): the domain between them, its
    volume and phi those of the shell."""
    outer = trimesh.creation.icosphere(subdivisions=4, radius=0.4)
    inner = trimesh.creation.icosphere(subdivisions=4, radius=0.2)
    inner.invert()
    shell = trimesh.util.concatenate([outer, inner])
    shell.apply_translation([0.5, 0.5, 0.5])
    shell.export(tmp_path / "shell.ply")
    m = domain_from_spec({"mesh": {"path": str(tmp_path / "shell.ply")}}, 3)
    assert m.measure() == pytest.approx(shell.volume) and shell.volume == pytest.approx(4 / 3 * math.pi * (0.4**3 - 0.2**3),
                                                                                      rel=0.02)
    p = np.random.default_rng(5).uniform(0, 1, (5000, 3))
    r = np.linalg.norm(p - 0.5, axis=1)
    exact = np.maximum(r - 0.4, 0.2 - r)
    clear = np.abs(exact) > 0.01                      # beyond the faceting
    np.testing.assert_array_equal(m.inside(p)[clear], (exact < 0)[clear])
    assert np.abs(m.phi(p) - exact).max() < 0.01


@pytest.mark.parametrize("scale", [1e-8, 1e8])
def test_mesh_domain_at_any_scale(tmp_path, scale):
    """The L prism scaled by 1e-8 or 1e8 (its vertices joined to 10 digits of its size, not trimesh's absolute
    1e-8): phi(s x) = s phi(x); a vertex that is not a finite number is refused."""
    _l_prism().export(tmp_path / "l.ply")
    big = _l_prism()
    big.apply_scale(scale)
    big.export(tmp_path / "scaled.ply")
    m = domain_from_spec({"mesh": {"path": str(tmp_path / "l.ply")}}, 3)
    s = domain_from_spec({"mesh": {"path": str(tmp_path / "scaled.ply")}}, 3)
    x = np.random.default_rng(6).uniform(-0.2, 1.2, (3000, 3))
    # both files hold f32 vertices, rounded at their own scale: 0.4 is 0.4 (1 + 1.5e-8) in one, other digits in the other
    np.testing.assert_allclose(s.phi(scale * x), scale * m.phi(x), rtol=1e-6, atol=1e-7 * scale)
    assert s.measure() == pytest.approx(scale**3 * 0.32)
    v = _l_prism().vertices.copy()
    v[3, 0] = np.nan
    trimesh.Trimesh(v, _l_prism().faces, process=False).export(tmp_path / "nan.ply")
    with pytest.raises(CloudError, match="vertices that are not finite numbers"):
        domain_from_spec({"mesh": {"path": str(tmp_path / "nan.ply")}}, 3)


def test_mesh_domain_below_1e19_once_taichi_has_started(tmp_path):
    """A box mesh of side 1e-20 (dx ~1e-21, above the 1e-30 limit) after runtime.init, which sets flush-to-zero for
    the process: libigl's winding number summed in f32 gave 0 at its centre, so no point was inside (before
    2026-12-25); libigl now reads the mesh centred and of size 1, and the cloud is the unit one's scaled."""
    from taichi_sph import runtime
    from taichi_sph.core.sampling import boundary_layers, fill

    runtime.current()                                  # the session's Taichi: denormals flushed to zero
    s = 1e-20
    for name, scale in (("unit.stl", 1.0), ("tiny.stl", s)):
        box = trimesh.creation.box(extents=[1, 1, 1])
        box.apply_translation([0.5, 0.5, 0.5])
        box.apply_scale(scale)
        box.export(tmp_path / name)
    unit = domain_from_spec({"mesh": {"path": str(tmp_path / "unit.stl")}}, 3)
    tiny = domain_from_spec({"mesh": {"path": str(tmp_path / "tiny.stl")}}, 3)
    x = np.random.default_rng(3).uniform(-0.2, 1.2, (2000, 3))
    np.testing.assert_allclose(tiny.phi(s * x) / s, unit.phi(x), rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(tiny.inside(s * x), unit.inside(x))
    axes = [np.linspace(-0.2, 1.2, 15)] * 3
    np.testing.assert_allclose(tiny.phi_on_grid([a * s for a in axes], -0.1 * s) / s, unit.phi_on_grid(axes, -0.1),
                               rtol=1e-6, atol=1e-7)
    a, dx_a = fill(unit, "halton", 300, np.random.default_rng(0))
    b, dx_b = fill(tiny, "halton", 300, np.random.default_rng(0))
    assert dx_b / s == pytest.approx(dx_a, rel=1e-6)    # the STL's f32 vertices round at their own scale
    np.testing.assert_allclose(b / s, a, rtol=0, atol=1e-6)
    np.testing.assert_allclose(boundary_layers(tiny, dx_b, 1) / s, boundary_layers(unit, dx_a, 1), rtol=0, atol=1e-6)


def test_fill_and_layers_of_parts_far_apart_cost_what_their_nodes_do(monkeypatch):
    """Two discs of radius 0.05 ten apart fill 1.6e-4 of their bounding box: each is sampled in its own box and the
    layers' lattice is built near the boundary only, so the points evaluated follow n (before 2026-12-25 fill drew
    n / 1.6e-4 samples and the layers a lattice of the whole box: 1.3e6 points for n = 200, 3.5 GB and a hang at
    larger n)."""
    seen = [0]
    phi, inside = Ball.phi, Ball.inside
    monkeypatch.setattr(Ball, "phi", lambda self, x: (seen.__setitem__(0, seen[0] + len(x)), phi(self, x))[1])
    monkeypatch.setattr(Ball, "inside", lambda self, x: (seen.__setitem__(0, seen[0] + len(x)), inside(self, x))[1])
    far = Csg("union", [Ball([0.0, 0.0], 0.05), Ball([10.0, 10.0], 0.05)])
    for layout in ("halton", "random", "cartesian"):
        seen[0] = 0
        x, dx = fill(far, layout, 200, np.random.default_rng(0))
        assert abs(len(x) - 200) <= (0 if layout != "cartesian" else 20) and np.all(far.phi(x) < 0)
        assert abs(np.sum(x[:, 0] > 5) - 100) <= 10                  # each disc its half of n
        assert seen[0] < 20_000, layout
    seen[0] = 0
    layers = boundary_layers(far, dx, 2)
    assert seen[0] < 60 * len(layers)
    assert np.all((far.phi(layers) > 0) & (far.phi(layers) < 2 * dx))


@pytest.mark.parametrize("spec", [{"difference": [{"box": {"min": [0, 0], "max": [1, 0.7]}},
                                                  {"disc": {"centre": [0.4, 0.3], "radius": 0.2}}]},
                                  {"polygon": {"vertices": [[0, 0], [1, 0], [1, 1], [0.5, 0.4], [0, 1]]}}])
def test_near_lattice_is_the_full_lattice_s_band(spec):
    """The blocks' lattice keeps every point of the band lo < phi <= hi that the full meshgrid has, in its order."""
    from taichi_sph.core.sampling import near_lattice

    region = domain_from_spec(spec, 2)
    b, dx = region.bounds(), 0.0137
    m = np.ceil((b[1] - b[0] + 0.1) / dx).astype(np.int64)          # no power of two: blocks cut at the edge
    base = b[0] - 0.05
    axes = [base[a] + (np.arange(m[a]) + 0.5) * dx for a in range(2)]
    full = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 2)
    for lo, hi in ((0.0, 3 * dx), (-math.inf, 0.0)):
        phi = region.phi(full)
        want = full[(phi > lo) & (phi <= hi)]
        got = near_lattice(region, base, np.zeros(2, np.int64), m, dx, lo, hi)
        got = got[(region.phi(got) > lo) & (region.phi(got) <= hi)]
        np.testing.assert_array_equal(got, want)
        assert len(near_lattice(region, base, np.zeros(2, np.int64), m, dx, lo, hi)) < 0.8 * len(full) or hi <= 0


def test_fill_refuses_a_domain_that_fills_almost_none_of_its_box():
    """A sliver triangle fills 1e-6 of its box: 500 nodes would take 5e8 samples; refused at once by name."""
    sliver = domain_from_spec({"polygon": {"vertices": [[0, 0], [1, 1], [1, 1 - 2e-6]]}}, 2)
    with pytest.raises(CloudError, match=r"cloud.domain: the domain fills 1e-06 of its bounding box .* about 5e\+08 "
                                         r"samples, more than 1e\+08"):
        fill(sliver, "halton", 500, np.random.default_rng(0))


def test_a_polygon_reads_its_vertices_from_a_file(tmp_path):
    """A polygon of more than about 33 000 vertices could not be written in a scene (more than 100 000 values) and the
    message did not say why (a hostile user's find, 2026-12-25): `vertices: FILE` reads .npy or text x, y."""
    from taichi_sph.core.spec_files import content_spec, domain_files, resolve_domain_paths

    t = np.linspace(0, 2 * np.pi, 500, endpoint=False)
    v = np.c_[0.5 + 0.4 * np.cos(t), 0.5 + 0.3 * np.sin(t)]
    np.save(tmp_path / "o.npy", v)
    np.savetxt(tmp_path / "o.csv", v, delimiter=",", header="x,y", comments="")
    np.savetxt(tmp_path / "o.txt", v)
    inline = domain_from_spec({"polygon": {"vertices": v.tolist()}}, 2)
    p = np.random.default_rng(0).random((200, 2))
    for name in ("o.npy", "o.csv", "o.txt"):
        spec = {"difference": [{"box": {"min": [0, 0], "max": [1, 1]}}, {"polygon": {"vertices": name}}]}
        resolve_domain_paths(spec, str(tmp_path))   # as the scene's folder
        assert domain_files(spec) == [("polygon", str(tmp_path / name))]
        hole = domain_from_spec(spec["difference"][1], 2)
        assert np.array_equal(hole.phi(p), inline.phi(p))
        assert content_spec(spec)["difference"][1]["polygon"]["vertices"].startswith("sha256:")
    (tmp_path / "bad.csv").write_text("x,y\n0,0\n1,oops\n")
    with pytest.raises(CloudError, match=r"cloud.domain.polygon.vertices: cannot read .*bad.csv as vertices"):
        domain_from_spec({"polygon": {"vertices": str(tmp_path / "bad.csv")}}, 2)
    np.save(tmp_path / "three.npy", np.zeros((4, 3)))
    with pytest.raises(CloudError, match=r"holds an array of float64 of shape \(4, 3\); expected \(N, 2\)"):
        domain_from_spec({"polygon": {"vertices": str(tmp_path / "three.npy")}}, 2)
    with pytest.raises(CloudError, match=r"cloud.domain.polygon.vertices: no such file"):
        domain_from_spec({"polygon": {"vertices": str(tmp_path / "missing.csv")}}, 2)


@pytest.mark.parametrize("dim", [2, 3])
def test_box_and_ball_normals_in_closed_form_are_the_central_differences_of_phi(dim):
    """Box and Ball give grad phi in closed form (the fixed layers' evening calls it 120 times: a 3D box's layers at
    dx = 0.01 took 23 s with central differences, 2D phi evaluations a call); it is the central difference of their
    own phi away from the ties (the box's medial set, the ball's centre), and phi is phi."""
    from taichi_sph.core.domains import Domain

    rng = np.random.default_rng(dim)
    for domain in (Box(np.zeros(dim), np.array([1.0, 2.0, 0.5][:dim])), Ball(np.full(dim, 0.3), 0.7)):
        x = rng.uniform(-1.0, 2.5, (5000, dim))
        phi, n = domain.phi_and_normal(x)
        np.testing.assert_array_equal(phi, domain.phi(x))
        np.testing.assert_allclose(n, Domain.normal(domain, x), atol=1e-7)
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, rtol=1e-14)
    ball = Ball(np.zeros(dim), 0.5)   # |r| of 1e-200 underflows when squared: the normal stays a unit vector
    _, n = ball.phi_and_normal(np.array([[1e-200] + [0.0] * (dim - 1), [0.0] * dim]))
    assert n[0].tolist() == [1.0] + [0.0] * (dim - 1) and n[1].tolist() == [0.0] * dim
