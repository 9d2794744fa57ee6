"""The device-side signed distance grid: interpolation against the exact SDF, projection keeps nodes inside."""

import math

import numpy as np
import pytest
import taichi as ti

from taichi_sph import runtime
from taichi_sph.core.domains import Ball, domain_from_spec
from taichi_sph.core.sdf import SdfGrid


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
    exact = ball.phi(x)
    r = x - 0.5
    inside_grid = np.all((x >= grid.lo) & (x <= grid.lo + (np.array(grid.shape) - 1) * cell), axis=1)
    # linear interpolation of a function with curvature 1/|r|: error <= cell^2 / (8 |r|) away from the centre
    far = np.linalg.norm(r, axis=1) > 0.1
    assert np.abs(phi - exact)[inside_grid & far].max() < cell**2 / (8 * 0.1) * dim
    assert np.all(phi[~inside_grid] >= exact[~inside_grid] - 1e-9)   # an upper bound beyond the grid
    unit = r / np.linalg.norm(r, axis=1, keepdims=True)
    assert np.min(np.sum(nrm[inside_grid & far] * unit[inside_grid & far], axis=1)) > 0.99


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
