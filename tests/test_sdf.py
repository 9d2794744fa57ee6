"""The device-side signed distance grid: interpolation against the exact SDF, projection keeps nodes inside."""

import math

import numpy as np
import pytest
import taichi as ti

from taichi_sph import runtime
from taichi_sph.core.domain_spec import domain_from_spec
from taichi_sph.core.domains import Ball
from taichi_sph.core.sdf import BAND_CELLS, SdfGrid, lipschitz


def _device(x):
    arr = ti.ndarray(ti.types.vector(x.shape[1], ti.f64), shape=len(x))
    arr.from_numpy(x)
    return arr


@pytest.mark.parametrize("dim", [2, 3])
def test_interpolated_phi_and_normal(dim):
    runtime.current()
    ball = Ball(np.full(dim, 0.5), 0.4)
    cell = 0.01
    grid = SdfGrid.sample(ball, cell)
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.2, 1.2, (2000, dim))            # some points beyond the grid too
    phi, nrm = grid.evaluate(_device(x))
    band = BAND_CELLS * cell
    exact = np.maximum(ball.phi(x), -band)              # the grid holds phi clipped to the band inside
    r = x - 0.5
    inside_grid = np.all((x >= grid.lo) & (x <= grid.lo + (np.array(grid.shape) - 1) * cell), axis=1)
    # linear interpolation of a function with curvature 1/|r|: error <= cell^2 / (8 |r|) away from the centre and
    # from the clip's kink at phi = -band
    far = (np.linalg.norm(r, axis=1) > 0.1) & (np.abs(ball.phi(x) + band) > 2 * cell)
    assert np.abs(phi - exact)[inside_grid & far].max() < cell**2 / (8 * 0.1) * dim
    assert np.all(phi[~inside_grid] >= exact[~inside_grid] - 1e-9)   # an upper bound beyond the grid
    deep, _ = grid.evaluate(_device(0.5 + rng.uniform(-0.03, 0.03, (50, dim))))   # phi < -band - 2 cells
    np.testing.assert_allclose(deep, -band, rtol=0, atol=1e-12)
    unit = r / np.linalg.norm(r, axis=1, keepdims=True)
    sloped = inside_grid & far & (ball.phi(x) > -band)     # deeper, the clipped grid is flat: no normal
    assert np.min(np.sum(nrm[sloped] * unit[sloped], axis=1)) > 0.99


def test_projection_onto_the_margin():
    plate = domain_from_spec({"difference": [{"box": {"min": [0, 0], "max": [1, 1]}},
                                             {"disc": {"centre": [0.5, 0.5], "radius": 0.2}}]}, 2)
    grid = SdfGrid.sample(plate, 0.005)
    rng = np.random.default_rng(1)
    x = rng.uniform(-0.1, 1.1, (3000, 2))
    fixed = np.zeros(len(x), np.int32)
    fixed[:100] = 1
    xd = _device(x)
    fd = ti.ndarray(ti.i32, shape=len(x))
    fd.from_numpy(fixed)
    margin = 1e-3
    moved = grid.project_inside(xd, fd, margin)
    y = xd.to_numpy()
    was_out = plate.phi(x) > -margin
    assert moved == np.count_nonzero(was_out[100:])
    np.testing.assert_array_equal(y[:100], x[:100])                  # fixed nodes untouched
    np.testing.assert_array_equal(y[~was_out], x[~was_out])          # inside nodes untouched
    assert plate.phi(y[100:]).max() < 0                               # every moving node is inside now
    # a node just outside the hole lands on the hole's circle at the margin (projection along the normal)
    z = _device(np.array([[0.5, 0.65]]))
    grid.project_inside(z, ti.ndarray(ti.i32, shape=1), margin)
    assert math.hypot(*(z.to_numpy()[0] - 0.5)) == pytest.approx(0.2 + margin, abs=2e-5)


@pytest.mark.parametrize("dim", [2, 3])
def test_lipschitz_bound_holds_for_the_interpolant(dim):
    """|phi(a) - phi(b)| <= L |a - b| for the interpolated phi, pairs inside and beyond the grid; L = sqrt(d) for a
    sampled distance function (each axis slope at most 1)."""
    runtime.current()
    hole = {"disc" if dim == 2 else "sphere": {"centre": [0.5] * dim, "radius": 0.2}}
    plate = domain_from_spec({"difference": [{"box": {"min": [0] * dim, "max": [1] * dim}}, hole]}, dim)
    grid = SdfGrid.sample(plate, 0.02)
    assert grid.lipschitz == pytest.approx(math.sqrt(dim), rel=1e-12)
    rng = np.random.default_rng(2)
    a = rng.uniform(-0.3, 1.3, (4000, dim))
    b = a + rng.normal(0, 0.03, a.shape)
    pa, _ = grid.evaluate(_device(a))
    pb, _ = grid.evaluate(_device(b))
    ratio = np.abs(pa - pb) / np.linalg.norm(a - b, axis=1)
    assert ratio.max() <= grid.lipschitz * (1 + 1e-9)
    assert ratio.max() > 0.9          # the bound is not loose: nearly attained along the normal
    steep = np.array([[0.0, 0.0], [0.0, 3.0]])   # slopes 3 along both axes: the bound follows them
    assert lipschitz(steep, 1.0) == pytest.approx(math.hypot(3.0, 3.0))


@pytest.mark.parametrize("offset", [0.0, 1e4])
def test_lazy_projection_is_the_full_one(offset):
    """RelaxProblem.keep_inside skips the nodes its Lipschitz bound proves inside: after each of many random moves
    the positions equal, bit for bit, those of the same kernel with every record forgotten (every moving node
    evaluated); also far from the origin, where the position's rounding dominates that of the interpolation. (Not
    against SdfGrid.project_inside: another kernel, whose arithmetic LLVM may contract differently by an ulp.)"""
    from taichi_sph.app.scene import parse_scene
    from taichi_sph.core.build import build_cloud
    from taichi_sph.core.cloud import Cloud
    from taichi_sph.core.sdf import UNKNOWN
    from taichi_sph.relax.problem import RelaxProblem

    scene = parse_scene({"cloud": {"layout": "halton", "n": 2000, "boundary_layers": 2,
                                   "domain": {"difference": [
                                       {"box": {"min": [offset, offset], "max": [offset + 1, offset + 1]}},
                                       {"disc": {"centre": [offset + 0.5, offset + 0.5], "radius": 0.2}}]}}})
    arrays = build_cloud(scene.cloud, scene.dim, scene.kernel, scene.gradients_used(), scene.runtime.seed)
    cloud, ref = Cloud(arrays), Cloud(arrays)
    cloud.rebuild()
    ref.rebuild()
    prob, prob_ref = RelaxProblem(cloud, "class", 0.3 * cloud.dx), RelaxProblem(ref, "class", 0.3 * cloud.dx)
    forget = ref.sdf.bounds(ref.n)[1]
    rng = np.random.default_rng(3)
    moved = skipped = 0
    for step in range(40):   # small moves (most nodes skipped), now and then a large one (most evaluated)
        scale = 0.5 if step % 10 == 9 else 0.02
        x = cloud.x.to_numpy()
        dx = np.where(arrays.fixed[:, None], 0.0, rng.normal(0, scale * cloud.dx, x.shape))
        cloud.x.from_numpy(x + dx)
        ref.x.from_numpy(x + dx)
        skipped += np.count_nonzero(cloud.sdf.bounds(cloud.n)[1].to_numpy()[~arrays.fixed] < 0)
        prob.keep_inside()
        forget.fill(UNKNOWN)
        prob_ref.keep_inside()
        moved += np.count_nonzero(np.any(ref.x.to_numpy() != x + dx, axis=1))
        np.testing.assert_array_equal(cloud.x.to_numpy(), ref.x.to_numpy())
    assert moved > 100   # the walls were met
    assert skipped > 20 * arrays.n_interior   # ... and most nodes had a record inside: the lazy path skipped


def test_escape_count_with_kept_records():
    """SdfGrid.beyond skips the nodes its records prove inside: after moves in and out, its count and first node
    are those of evaluating every node."""
    runtime.current()
    ball = Ball(np.array([0.5, 0.5]), 0.4)
    grid = SdfGrid.sample(ball, 0.01)
    rng = np.random.default_rng(4)
    x = rng.uniform(0.0, 1.0, (3000, 2))
    xd = _device(x)
    fixed = ti.ndarray(ti.i32, shape=len(x))
    fixed.fill(0)
    margin = 0.02
    for step in range(6):
        count, first = grid.beyond(xd, fixed, margin)
        phi, _ = grid.evaluate(xd)
        out = np.flatnonzero(phi > margin)
        assert count == len(out) and first == (out[0] if len(out) else 1e30)
        x = x + rng.normal(0, 0.003 if step % 2 else 0.1, x.shape)
        xd.from_numpy(x)
