"""Newton-Krylov relaxation (taichi_sph/relax/newton.py): its Jacobian, its promises and the stage's contracts."""

import numpy as np
import pytest

from taichi_sph.config import RelaxConfig
from taichi_sph.core.cloud import Cloud
from taichi_sph.core.layouts import make_cloud
from taichi_sph.operators.gradients import Operators
from taichi_sph.relax import RelaxProblem, relax_cloud
from taichi_sph.relax.newton import JacobianArrays, jacobian


def _setup(layout="halton", n=300):
    arrays = make_cloud(layout, 2, n, [[0.0, 0.0], [1.0, 1.0]], layers=2, seed=0)
    cloud = Cloud(arrays)
    cloud.rebuild()
    return arrays, cloud, Operators(cloud)


def test_jacobian_matches_finite_differences_and_is_symmetric():
    """J = d(grad^CLASS*1)/dx against central differences of grad*1; D J symmetric (the Hessian of V, eq. 19-20);
    D |J| symmetric positive definite (the AMG preconditioner)."""
    arrays, cloud, _ = _setup()
    p = RelaxProblem(cloud, "class", 0.3 * cloud.dx)
    p.evaluate()
    jm, am = jacobian(p)
    moving = np.flatnonzero(~arrays.fixed)
    x0 = cloud.x.to_numpy()
    v = np.random.default_rng(1).standard_normal((len(moving), 2))
    eps = 1e-6 * cloud.h

    def g_at(x):
        cloud.x.from_numpy(x)
        p.evaluate(p.g_alt)
        return p.g_alt.to_numpy()[moving].ravel()

    xp, xm = x0.copy(), x0.copy()
    xp[moving] += eps * v
    xm[moving] -= eps * v
    fd = (g_at(xp) - g_at(xm)) / (2 * eps)
    cloud.x.from_numpy(x0)
    assert np.abs(jm @ v.ravel() - fd).max() <= 1e-6 * np.abs(fd).max()
    vol = np.repeat(arrays.volume[moving], 2)
    dj = jm.multiply(vol[:, None]).toarray()
    assert np.abs(dj - dj.T).max() <= 1e-12 * np.abs(dj).max()
    da = am.multiply(vol[:, None]).toarray()
    assert np.abs(da - da.T).max() <= 1e-12 * np.abs(da).max()
    assert np.linalg.eigvalsh(da).min() > 0
    assert np.linalg.eigvalsh(dj).min() < 0      # a Halton cloud is not at a minimum of V: J is indefinite


def test_jacobian_arrays_kept_across_steps_give_the_same_matrices():
    """Arrays reused after a move (stale blocks beyond the new count, a larger count that grows them) give the
    matrices of arrays made for the call, entry for entry."""
    arrays, cloud, _ = _setup()
    p = RelaxProblem(cloud, "class", 0.3 * cloud.dx)
    p.evaluate()
    kept = JacobianArrays(cloud)
    jacobian(p, kept)
    kept.reserve(kept.capacity + 1)   # held blocks from this step, then a grown array
    rng = np.random.default_rng(2)
    for _ in range(3):
        x = cloud.x.to_numpy()
        x[~arrays.fixed] += 0.05 * cloud.dx * rng.standard_normal((int((~arrays.fixed).sum()), 2))
        cloud.x.from_numpy(x)
        p.ensure_list(float("inf"))   # a rebuild: the counts change
        p.evaluate()
        for a, b in zip(jacobian(p, kept), jacobian(p)):
            assert (a != b).nnz == 0 and a.shape == b.shape


@pytest.mark.parametrize("gradient, threshold", [("class", 0.3), ("r1", 1.0)])
def test_converges_fixed_nodes_untouched_rms_falls(gradient, threshold):
    """Converges on a small Halton cloud; fixed nodes bit for bit, moving ones in the box, every accepted step lowers
    the RMS Stokes default (the backtracking's promise)."""
    arrays, cloud, ops = _setup()
    res = relax_cloud(cloud, ops, RelaxConfig(gradient=gradient, threshold=threshold, method="newton",
                                              max_iterations=300))
    assert res.converged, res.message
    assert res.method == "newton"
    x = cloud.x.to_numpy()
    assert np.array_equal(x[arrays.fixed], arrays.x[arrays.fixed])
    assert x[~arrays.fixed].min() >= 0.0 and x[~arrays.fixed].max() <= 1.0
    rms = np.array([row[2] for row in res.history])
    assert np.all(np.diff(rms) < 0)
    moves = np.array([row[5] for row in res.history[1:]])
    assert moves.max() <= 0.1 * (1 + 1e-9)      # max_move (dx) is the trust radius


def test_lattice_stagnates_not_converged():
    """A lattice is at grad*1 = 0 up to round-off: no step lowers the RMS, so the run reports converged False."""
    arrays, cloud, ops = _setup("cartesian", 256)
    res = relax_cloud(cloud, ops, RelaxConfig(gradient="class", threshold=0.0, method="newton", max_iterations=20))
    assert not res.converged
    assert "stagnated" in res.message
    x = cloud.x.to_numpy()
    assert np.array_equal(x, arrays.x)


def test_bitwise_reproducible():
    """Two runs give the same positions bit for bit (the AMG hierarchy has no random spectral estimate in it)."""
    out = []
    for _ in range(2):
        arrays, cloud, ops = _setup(n=1000)
        relax_cloud(cloud, ops, RelaxConfig(threshold=1.0, method="newton", max_iterations=50))
        out.append(cloud.x.to_numpy())
    assert np.array_equal(out[0], out[1])
