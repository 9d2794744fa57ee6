"""Gradients, duals, the Stokes default and the functional (eq. 5-10, 19-20): exactness, identities, reference.

Round-off scale: a gradient at a node is a sum of ~20-60 terms of size V |gradW| ~ 1/dx, so f64 round-off is
~1e-15/dx; tolerances below are 1e-10 or 1e-11 times the natural scale, far below any O(1) modelling error.
"""

import re

import numpy as np
import pytest

from taichi_sph import reference
from taichi_sph.core.cloud import Cloud
from taichi_sph.core.kernels import SUPPORT
from taichi_sph.core.layouts import CloudArrays, auto_layers, make_cloud
from taichi_sph.operators.gradients import GRADIENTS, Operators, SingularBError

UNIT = [[0.0, 0.0], [1.0, 1.0]]


def build(layout="halton", dim=2, n=400, layers=2, kernel="wendland_c2", seed=0):
    arrays = make_cloud(layout, dim, n, [[0.0] * dim, [1.0] * dim], layers=layers, seed=seed)
    cloud = Cloud(arrays, kernel=kernel)
    cloud.rebuild()
    return cloud, Operators(cloud)


@pytest.fixture(scope="module")
def halton2d():
    return build("halton", 2, 900)


def test_r0_exact_on_constants(halton2d):
    """grad^R0 c = 0 at every node, boundary included (the f_j - f_i differences vanish exactly)."""
    cloud, ops = halton2d
    g = ops.gradient("r0", np.full(cloud.n, 3.7))
    assert np.abs(g).max() < 1e-12
    # the class gradient is not zeroth-order consistent: the same test fails for it (the test can fail)
    assert np.abs(ops.gradient("class", np.full(cloud.n, 3.7))).max() > 1.0


@pytest.mark.parametrize("dim", [2, 3])
def test_r1_exact_on_linear_fields(dim):
    """grad^R1 (a.x + b) = a at every node, fixed (one-sided) boundary nodes included."""
    cloud, ops = build("halton", dim, 600 if dim == 2 else 1000)
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=dim), 0.7
    f = cloud.positions() @ a + b
    g = ops.gradient("r1", f)
    # f_j - f_i carries an absolute error ~eps |f| ~ 1e-16, amplified by |B gradW| V ~ 1/dx (x cond B ~ 10):
    # ~1e-13 |a|; 1e-10 |a| leaves room and still catches any first-order inconsistency (O(1) errors)
    assert np.abs(g - a).max() < 1e-10 * np.linalg.norm(a)
    assert np.abs(ops.gradient("r0", f) - a).max() > 1e-2 * np.linalg.norm(a)   # r0 is not exact: can fail


@pytest.mark.parametrize("gradient", GRADIENTS)
@pytest.mark.parametrize("dim", [2, 3])
def test_dual_identity(gradient, dim):
    """(grad f, g) + (f, grad* g) = 0 componentwise for f zero on fixed nodes (eq. 3), grad* from eq. 5, 7, 10."""
    cloud, ops = build("halton", dim, 500 if dim == 2 else 800, seed=3)
    rng = np.random.default_rng(11)
    volume = cloud.arrays.volume
    for _ in range(2):
        f = rng.normal(size=cloud.n)
        f[cloud.arrays.fixed] = 0.0
        g = rng.normal(size=cloud.n)
        grad_f = ops.gradient(gradient, f)
        dual_g = ops.dual_gradient(gradient, g)
        lhs = (volume * g) @ grad_f + (volume * f) @ dual_g                 # (d,)
        scale = (volume * np.abs(g)) @ np.abs(grad_f) + (volume * np.abs(f)) @ np.abs(dual_g)
        # sums of ~N*K terms with cancellation: round-off ~1e-15 * sqrt(N K) of the absolute sum; 1e-11
        assert np.all(np.abs(lhs) < 1e-11 * scale), (gradient, lhs, scale)
        # the dual is a different operator from the primal (except class): the identity is not trivial
        if gradient != "class":
            assert np.abs(dual_g - grad_f).max() > 1e-3 * np.abs(dual_g).max()


def test_dual_is_not_minus_transpose_shortcut(halton2d):
    """The kernel dual (eq. 7, 10) equals -A^T/V built from the exported primal coefficients (eq. 4)."""
    cloud, ops = halton2d
    volume = cloud.arrays.volume
    g = np.random.default_rng(2).normal(size=cloud.n)
    for name in GRADIENTS:
        a = ops.coefficient_matrices(name)
        dual = ops.dual_gradient(name, g)
        for k in range(cloud.dim):
            via_transpose = -(a[k].T @ g) / volume
            assert np.abs(dual[:, k] - via_transpose).max() < 1e-11 * np.abs(dual).max()


def test_r0_dual_of_one_is_twice_class(halton2d):
    """grad^R0* 1 = 2 grad^CLASS 1 at every node (eq. 7)."""
    _, ops = halton2d
    r0 = ops.stokes_default("r0")
    cls = ops.stokes_default("class")
    assert np.abs(r0 - 2 * cls).max() < 1e-12 * np.abs(r0).max()
    assert np.abs(cls).max() > 1.0      # a Halton cloud is far from compatible: the check is not 0 = 0


def test_functional_derivative_is_r0_dual_one():
    """dV/dx_k = V_k grad^R0*_k 1 (eq. 20) against central finite differences of Operators.functional()."""
    cloud, ops = build("halton", 2, 300, seed=5)
    x0 = cloud.positions()
    want = cloud.arrays.volume[:, None] * ops.stokes_default("r0")
    delta = 1e-4 * cloud.dx
    nodes = np.flatnonzero(cloud.moving)[[0, 7, 50, 151, 299]]
    for k in nodes:
        for a in range(2):
            x = x0.copy()
            x[k, a] += delta
            cloud.set_positions(x)
            vp = ops.functional()
            x[k, a] -= 2 * delta
            cloud.set_positions(x)
            vm = ops.functional()
            fd = (vp - vm) / (2 * delta)
            # truncation (delta/h)^2 ~ 1e-8 relative; round-off of V (~1, summed in parallel) ~1e-15 / delta ~ 1e-10
            # absolute against derivatives ~V_k/dx ~ 1e-2: 1e-5 relative to the largest component is ample
            assert abs(fd - want[k, a]) < 1e-5 * np.abs(want[k]).max() + 1e-9, (k, a, fd, want[k, a])
    cloud.set_positions(x0)


def test_functional_against_reference(halton2d):
    """V of eq. 19 (self terms included) equals the NumPy sum."""
    cloud, ops = halton2d
    p = reference.Pairs(cloud.positions(), cloud.arrays.volume, cloud.kernel, cloud.h)
    assert abs(ops.functional() - reference.functional(p)) < 1e-12 * reference.functional(p)


@pytest.mark.parametrize("dim", [2, 3])
def test_cartesian_stokes_default_round_off(dim):
    """On a lattice whose layers cover the support, class and r0 defaults are round-off at every moving node;
    r1 needs layers covering twice the support (the B_j of fixed nodes enter eq. 10) and is not round-off with two."""
    n = 400 if dim == 2 else 1000
    arrays = make_cloud("cartesian", dim, n, [[0.0] * dim, [1.0] * dim], layers=2)
    dx = arrays.dx
    h = 1.2 * dx
    tiny = 1e-11 / dx                                  # round-off of sums of terms ~1/dx
    layers_1 = auto_layers(SUPPORT["wendland_c2"], h, dx, ["class", "r0"])
    layers_2 = auto_layers(SUPPORT["wendland_c2"], h, dx, ["r1"])
    assert layers_1 == 2 and layers_2 == 5
    for layers, expect_r1_exact in ((layers_1, False), (layers_2, True)):
        cloud, ops = build("cartesian", dim, n, layers=layers)
        for name in ("class", "r0"):
            s = np.linalg.norm(ops.stokes_default(name)[cloud.moving], axis=1)
            assert s.max() < tiny, (layers, name, s.max())
        s = np.linalg.norm(ops.stokes_default("r1")[cloud.moving], axis=1)
        if expect_r1_exact:
            assert s.max() < tiny
        else:
            assert s.max() > 1e-3 / dx * 1e-2, s.max()    # about 0.8 in 2D, 0.35 in 3D: nowhere near round-off
    # one layer does not cover the support: even class is off
    cloud, ops = build("cartesian", dim, n, layers=1)
    assert ops.stokes_stats("class")["max"] > 0.1


@pytest.mark.parametrize("kernel", ["wendland_c2", "cubic_spline", "quintic_spline"])
@pytest.mark.parametrize("dim", [2, 3])
def test_against_reference(dim, kernel):
    """gradient, dual gradient, grad* 1 and B of every gradient equal the NumPy/SciPy reference on a random cloud."""
    cloud, ops = build("random", dim, 250 if dim == 2 else 400, layers=2, kernel=kernel, seed=9)
    x, volume = cloud.positions(), cloud.arrays.volume
    p = reference.Pairs(x, volume, kernel, cloud.h)
    rng = np.random.default_rng(4)
    f, g = rng.normal(size=cloud.n), rng.normal(size=cloud.n)
    b_ref = reference.b_matrices(p)
    b_ours = ops.b_matrices().to_numpy()
    assert np.abs(b_ours - b_ref).max() < 1e-10 * np.abs(b_ref).max()

    def close(ours, ref, what):
        # different summation orders of the same terms: agreement to ~1e-14 relative; conditioning of B
        # (random clouds: up to ~1e3) multiplies it for r1; 1e-10 relative to the field's largest value
        assert np.abs(ours - ref).max() < 1e-10 * np.abs(ref).max(), what

    for name in GRADIENTS:
        close(ops.gradient(name, f), reference.gradient(p, name, f, b_ref), f"grad {name}")
        close(ops.dual_gradient(name, g), reference.dual_gradient(p, name, g, b_ref), f"dual {name}")
        close(ops.stokes_default(name), reference.dual_one(p, name), f"dual one {name}")


def test_reference_dual_one_is_dual_gradient_of_one():
    """Inside the oracle: the shortcut dual_one equals dual_gradient(1) (so the baseline computes the same sum)."""
    cloud, _ = build("random", 2, 200, seed=2)
    p = reference.Pairs(cloud.positions(), cloud.arrays.volume, cloud.kernel, cloud.h)
    for name in GRADIENTS:
        assert np.allclose(reference.dual_one(p, name), reference.dual_gradient(p, name, np.ones(cloud.n)),
                           rtol=0, atol=1e-12 / cloud.dx)


@pytest.mark.parametrize("dim", [2, 3])
def test_sparse_coefficients_reproduce_gradient(dim):
    """A_a f / V equals the kernel-computed gradient, for every gradient (eq. 2)."""
    cloud, ops = build("halton", dim, 300 if dim == 2 else 500, seed=6)
    f = np.sin(3 * cloud.positions()).sum(axis=1)
    volume = cloud.arrays.volume
    for name in GRADIENTS:
        a = ops.coefficient_matrices(name)
        assert len(a) == dim and a[0].shape == (cloud.n, cloud.n)
        grad = ops.gradient(name, f)
        via_a = np.stack([a[k] @ f for k in range(dim)], axis=1) / volume[:, None]
        assert np.abs(via_a - grad).max() < 1e-11 * np.abs(grad).max(), name


def test_singular_b_names_the_node():
    """A node whose neighbours are collinear has a singular B^-1 (eq. 9): SingularBError names it."""
    base = make_cloud("cartesian", 2, 100, UNIT, layers=2)
    line = np.stack([0.5 + 0.1 * np.arange(-2, 3), np.full(5, 3.0)], axis=1)   # 5 nodes on y = 3, 0.1 apart
    x = np.concatenate([base.x, line])
    arrays = CloudArrays(x=x, volume=np.full(len(x), base.volume[0]),
                         fixed=np.concatenate([base.fixed, np.ones(5, bool)]),
                         domain=base.domain, layout="file")
    cloud = Cloud(arrays)
    cloud.rebuild()
    ops = Operators(cloud)
    first = len(base.x)
    with pytest.raises(SingularBError, match=rf"node {first} ") as err:
        ops.stokes_default("r1")
    assert err.value.node == first and "collinear" in str(err.value)
    assert cloud._nbr is None   # the message counted the node's neighbours without building the table
    assert f"{cloud.neighbour_count(first)} neighbours;" in str(err.value)
    counts = cloud.nbr_count.to_numpy()
    nodes = (0, 37, first, len(x) - 1)
    assert [cloud.neighbour_count(i) for i in nodes] == [counts[i] for i in nodes]
    ops.stokes_default("class")                      # the other gradients do not need B
    with pytest.raises(ValueError, match=f"node {first}"):     # and the oracle agrees on which node
        reference.b_matrices(reference.Pairs(x, arrays.volume, "wendland_c2", cloud.h))


@pytest.mark.parametrize("cells_per_radius", [1, 2])
@pytest.mark.parametrize("dim", [2, 3])
def test_cell_walk_matches_neighbour_table(dim, cells_per_radius):
    """dual_one and b_matrices walk the cell rows (no table); they equal the table-based kernels to round-off,
    also for nodes moved outside the grid built at construction (clamped cells) and with finer cells (reach 2)."""
    from taichi_sph.operators.gradients import table_b_matrices

    arrays = make_cloud("halton", dim, 300 if dim == 2 else 500, [[0.0] * dim, [1.0] * dim], layers=2, seed=8)
    cloud = Cloud(arrays, cells_per_radius=cells_per_radius)
    x = arrays.x.copy()
    moving = np.flatnonzero(~arrays.fixed)
    for centre, shift in ((0.5, 0.9), (0.3, -0.75)):
        # a clump of 8 nodes moved together beyond the grid built at construction: binned into clamped edge
        # cells, where rows are not skipped; they stay one another's neighbours
        clump = moving[np.argsort(np.linalg.norm(x[moving] - centre, axis=1))[:8]]
        x[clump] += shift
    cloud.set_positions(x)
    ops = Operators(cloud)
    scale = 1.0 / cloud.dx
    for name in GRADIENTS:
        walk = ops.stokes_default(name)
        table = ops.dual_gradient(name, np.ones(cloud.n))       # the table kernel of eq. 5, 7, 10 with g = 1
        assert np.abs(walk - table).max() < 1e-11 * scale, name
    b_walk = ops.b_matrices().to_numpy()
    import taichi as ti

    ti_b = ti.ndarray(ti.types.matrix(dim, dim, cloud.ti_real), shape=cloud.n)
    bad = ti.ndarray(ti.i32, shape=2)
    bad.from_numpy(np.array([0, cloud.n], np.int32))
    table_b_matrices(cloud.x, cloud.volume, cloud.nbr, cloud.nbr_count, ti_b, bad, cloud.h, cloud.sigma, 1e-8,
                     cloud.kid, dim)
    b_table = ti_b.to_numpy()
    assert np.abs(b_walk - b_table).max() < 1e-11 * np.abs(b_table).max()
    p = reference.Pairs(x, arrays.volume, cloud.kernel, cloud.h)
    assert np.abs(ops.stokes_default("r1") - reference.dual_one(p, "r1")).max() < 1e-10 * scale


@pytest.mark.parametrize("dim", [2, 3])
def test_x_split_cells_change_only_the_order(dim):
    """Cells split along x (grid.X_SPLIT, the cloud's default) walk the same pairs as cubic cells (x_split = 1, as
    the skin list keeps): grad*1 and B agree to round-off, the neighbour table holds the same sets."""
    from taichi_sph.core.grid import X_SPLIT, CellGrid

    arrays = make_cloud("halton", dim, 400 if dim == 2 else 600, [[0.0] * dim, [1.0] * dim], layers=2, seed=5)
    results = {}
    for split in (1, 2, X_SPLIT):
        cloud = Cloud(arrays)
        cloud.grid = CellGrid(arrays.x, arrays.domain, cloud.radius, cloud.ti_real, x_split=split)
        assert cloud.grid.dims[0] >= split * (cloud.grid.dims[1] - 2) and cloud.grid.x_reach == split
        cloud.rebuild()
        ops = Operators(cloud)
        count, nbr = cloud.neighbour_lists()
        sets = [frozenset(nbr[i, :count[i]]) for i in range(cloud.n)]
        results[split] = ({g: ops.stokes_default(g) for g in GRADIENTS}, ops.b_matrices().to_numpy(), sets)
    (d1, b1, s1) = results[1]
    for split, (d, b, sets) in results.items():
        assert sets == s1, split
        for g in GRADIENTS:
            assert np.abs(d[g] - d1[g]).max() < 1e-13 * np.abs(d1[g]).max(), (split, g)
        assert np.abs(b - b1).max() < 1e-13 * np.abs(b1).max(), split


@pytest.mark.parametrize("dim", [2, 3])
def test_row_padding_is_masked(dim):
    """The walks run each row to a multiple of ROW_BLOCK candidates; the extra ones are masked, not merely far:
    on a grid of 4 cells of R per axis, a row that ends at the grid's edge runs on into the next row's nodes,
    some within R (and counted by that row)."""
    from taichi_sph.core.grid import ROW_BLOCK

    arrays = make_cloud("halton", dim, 4**dim, [[0.0] * dim, [1.0] * dim], layers=1, seed=3)
    cloud = Cloud(arrays, h=0.5)                    # R = 1 against the cloud's extent of 1.25
    cloud.rebuild()
    assert list(cloud.grid.dims[1:]) == [4] * (dim - 1)           # transverse cells of R (x cells are finer)
    n = cloud.n
    assert not cloud.grid.xs.to_numpy()[:, n:].any() and not cloud.grid.vs.to_numpy()[n:].any()
    assert cloud.grid.xs.shape == (dim, n + ROW_BLOCK)
    ops = Operators(cloud)
    p = reference.Pairs(arrays.x, arrays.volume, cloud.kernel, cloud.h)
    scale = np.abs(reference.dual_one(p, "class")).max() + 1.0 / cloud.h
    for name in GRADIENTS:
        assert np.abs(ops.stokes_default(name) - reference.dual_one(p, name)).max() < 1e-12 * scale, name


@pytest.mark.parametrize("gradient", GRADIENTS)
@pytest.mark.parametrize("dim", [2, 3])
def test_cell_walk_over_a_list_is_the_whole_walk_on_it(dim, gradient):
    """A walk over listed nodes (relax's subsets) gives those nodes' values of the whole walk bit for bit and leaves
    the others untouched; r1's B walk over a list, after the nodes moved and the cloud was rebinned, leaves the
    unlisted B_i as they were and packs every node's V_i B_i into the new cell order as the whole walk does."""
    import taichi as ti

    from taichi_sph.operators.gradients import CellWalk, gradient_id

    cloud, _ = build("halton", dim, 600 if dim == 2 else 500, seed=1)
    gid = gradient_id(gradient)
    b = ti.ndarray(ti.types.matrix(dim, dim, cloud.ti_real), shape=cloud.n)
    bad = ti.ndarray(ti.i32, shape=2)
    walk = CellWalk(cloud, gid, b, bad)
    ids_host = np.sort(np.random.default_rng(0).choice(cloud.n, cloud.n // 3, replace=False)).astype(np.int32)
    ids = ti.ndarray(ti.i32, shape=cloud.n)
    ids.from_numpy(np.concatenate([ids_host, np.zeros(cloud.n - len(ids_host), np.int32)]))
    vec = ti.types.vector(dim, cloud.ti_real)
    full, part = ti.ndarray(vec, shape=cloud.n), ti.ndarray(vec, shape=cloud.n)
    if gid == 2:
        walk.b_matrices()
    walk.dual_one(full)
    part.from_numpy(np.full((cloud.n, dim), 7.0))
    walk.dual_one(part, ids, len(ids_host))
    f, p = full.to_numpy(), part.to_numpy()
    assert np.array_equal(p[ids_host].view(np.int64), f[ids_host].view(np.int64))
    rest = np.setdiff1d(np.arange(cloud.n), ids_host)
    assert np.all(p[rest] == 7.0)
    if gid == 2:   # move the listed nodes a little, rebin: listed B walk against the whole one
        b_old = b.to_numpy()
        x = cloud.x.to_numpy()
        x[ids_host] += 0.05 * cloud.dx * np.random.default_rng(1).standard_normal((len(ids_host), dim))
        cloud.x.from_numpy(x)
        cloud.rebuild(require_neighbours=False)
        walk.b_matrices(ids, len(ids_host))
        b_part, vbs_part = b.to_numpy(), walk.vbs.to_numpy()
        assert np.array_equal(b_part[rest].view(np.int64), b_old[rest].view(np.int64))
        walk.b_matrices()
        b_full, vbs_full = b.to_numpy(), walk.vbs.to_numpy()
        assert np.array_equal(b_part[ids_host].view(np.int64), b_full[ids_host].view(np.int64))
        # every node's packed V_i B_i (the unlisted ones from their kept B) where the whole walk puts it
        rank = cloud.grid.rank.to_numpy()
        vol = cloud.volume.to_numpy()
        for u, (a, c) in enumerate([(a, c) for a in range(dim) for c in range(a, dim)]):
            assert np.array_equal(vbs_part[u, rank], vol * b_part[:, a, c])
            assert np.array_equal(vbs_part[u, rank[ids_host]], vbs_full[u, rank[ids_host]])


# ---- the smooth part of the Stokes default (docs/conventions.md §2, "Smooth part")

def test_smooth_part_of_a_constant_field_is_its_norm_and_of_a_blockwise_zero_mean_field_zero():
    from taichi_sph.operators.gradients import smooth_part

    for dim in (2, 3):
        m = 16 if dim == 2 else 8                     # lattice nodes per axis: 2 per block and axis in 3D, 2 in 2D
        axes = [(np.arange(m) + 0.5) / m] * dim
        x = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, dim)
        moving = np.ones(len(x), bool)
        box = [[0.0] * dim, [1.0] * dim]
        c = np.arange(1.0, dim + 1.0)
        constant = np.tile(c, (len(x), 1))
        assert smooth_part(constant, x, moving, box, blocks=m // 2) == pytest.approx(np.linalg.norm(c), rel=1e-14)
        sign = (-1.0) ** np.sum(np.rint(x * m - 0.5).astype(int), axis=1)    # a checkerboard: zero on every 2^d block
        assert smooth_part(sign[:, None] * c, x, moving, box, blocks=m // 2) == pytest.approx(0.0, abs=1e-15)
        # the nodes that do not move are left out, also of the counts
        moving[: len(x) // 2] = False
        g = np.tile(c, (len(x), 1))
        g[~moving] = 1e6
        assert smooth_part(g, x, moving, box, blocks=m // 2) == pytest.approx(np.linalg.norm(c), rel=1e-14)


def test_a_smooth_displacement_gives_a_smooth_defect_a_random_one_does_not():
    """class* 1 = grad rho: a long-wave compression of a lattice changes rho smoothly, a node-scale jitter does not."""
    from taichi_sph.operators.gradients import smooth_part, stokes_stats

    base = make_cloud("cartesian", 2, 48 * 48, UNIT, layers=3)
    moving = ~base.fixed
    dx = 1.0 / 48
    xm = base.x[moving]
    ratios = {}
    for kind in ("smooth", "random"):
        x = base.x.copy()
        if kind == "smooth":
            d = 0.15 * dx * np.stack([np.sin(np.pi * xm[:, 0]) * np.sin(2 * np.pi * xm[:, 1]),
                                      np.sin(2 * np.pi * xm[:, 0]) * np.sin(np.pi * xm[:, 1])], axis=1)
        else:
            d = 0.15 * dx * (2 * np.random.default_rng(1).random(xm.shape) - 1)
        x[moving] = xm + d
        cloud = Cloud(CloudArrays(x=x, volume=base.volume, fixed=base.fixed, domain=base.domain, layout="file"))
        cloud.rebuild()
        ops = Operators(cloud)
        st = ops.stokes_stats("class")
        g = ops.stokes_default("class")
        assert st["smooth"] == pytest.approx(smooth_part(g, x, moving, base.domain), rel=1e-14)
        assert st["smooth"] <= st["rms"]              # a block mean's norm is at most the RMS of its norms
        assert stokes_stats(g, moving)["rms"] == st["rms"] and "smooth" not in stokes_stats(g, moving)
        ratios[kind] = st["smooth"] / st["rms"]
    assert ratios["smooth"] > 0.5 and ratios["random"] < 0.2


# ---------------------------------------------------------------- the Python API, as a script uses it


def test_integer_fixed_flags_are_flags():
    """A hostile user's find: 0/1 int64 flags made ~fixed -1/-2, so n_interior was N and stokes_stats averaged over
    the wrong nodes (mean 15.59 for 9.48). CloudArrays makes them booleans; the statistics are the boolean cloud's."""
    from taichi_sph.core.layouts import CloudArrays

    base = make_cloud("cartesian", 2, 900, UNIT, layers=2)
    ints = CloudArrays(x=base.x, volume=base.volume, fixed=base.fixed.astype(np.int64), domain=base.domain)
    assert ints.fixed.dtype == bool and ints.n_interior == base.n_interior == 900
    a, b = Cloud(base), Cloud(ints)
    a.rebuild()
    b.rebuild()
    assert Operators(b).stokes_stats("class") == Operators(a).stokes_stats("class")
    assert b.moving.dtype == bool and int(b.moving.sum()) == 900


@pytest.mark.parametrize("change, says", [
    (dict(fixed=np.zeros(10, bool)), "fixed: expected flags of shape (1156,) for 1156 nodes in 2D, got shape (10,)"),
    (dict(volume=np.ones(3)), "volume: expected numbers of shape (1156,)"),
    (dict(x=np.zeros((1156, 4))), "x: expected positions as real numbers of shape (N, 2) or (N, 3), got shape (1156, 4)"),
    (dict(fixed=np.full(1156, 2)), "fixed: expected flags 0 or 1 (or booleans), got values such as 2"),
    (dict(domain=np.array([[1.0, 1.0], [0.0, 0.0]])), "domain: expected [[lo...], [hi...]] with no hi below its lo"),
])
def test_arrays_of_the_wrong_shape_are_named(change, says):
    """A fixed array too short was an IndexError, x of 4 columns a KeyError: 4."""
    from taichi_sph.core.layouts import CloudArrays
    from taichi_sph.errors import CloudError

    base = make_cloud("cartesian", 2, 900, UNIT, layers=2)
    fields = dict(x=base.x, volume=base.volume, fixed=base.fixed, domain=base.domain) | change
    with pytest.raises(CloudError, match=re.escape(says)):
        CloudArrays(**fields)


@pytest.mark.parametrize("change, says", [
    ("all fixed", "cloud: no moving (interior) node"), ("negative volume", "cloud: node 0 has volume -"),
    ("nan position", "cloud: node 5 has a non-finite position [nan, nan]")])
def test_a_cloud_of_bad_values_is_refused_for_what_it_is(change, says):
    """These were all "kernel.h: expected a positive smoothing length, got nan", or "no neighbour ... h is too
    small" (a NaN position): Cloud now makes the O(N) checks of check_values first."""
    from taichi_sph.errors import CloudError

    a = make_cloud("cartesian", 2, 900, UNIT, layers=2)
    if change == "all fixed":
        a.fixed[:] = True
    elif change == "negative volume":
        a.volume[0] = -a.volume[0]
    else:
        a.x[5] = np.nan
    with pytest.raises(CloudError, match=re.escape(says)):
        Cloud(a)


@pytest.mark.parametrize("args, says", [
    (("halton", 2, 1.5, UNIT), "cloud.n: expected a positive whole number of interior nodes, got 1.5"),
    (("halton", 4, 100, [[0] * 4, [1] * 4]), "dim: expected 2 or 3, got 4"),
    (("halton", 2, 100, [[1, 1], [0, 0]]), "cloud.domain: expected [[lo x 2], [hi x 2]] with every hi above its lo"),
])
def test_make_cloud_refuses_what_it_cannot_make(args, says):
    from taichi_sph.errors import CloudError

    with pytest.raises(CloudError, match=re.escape(says)):
        make_cloud(*args)
    with pytest.raises(CloudError, match="cloud.boundary_layers: expected a whole number >= 0, got -1"):
        make_cloud("halton", 2, 100, UNIT, layers=-1)


def test_operators_of_a_cloud_never_searched_search_it():
    """Operators made before the first rebuild gave zeros (stokes_stats, gradients), a diagonal matrix and a
    'singular' B at every node. They now rebuild the cloud first: the same numbers as after a rebuild."""
    arrays = make_cloud("halton", 2, 400, UNIT, layers=2)
    fresh = Cloud(arrays)
    early = Operators(fresh).stokes_stats("r1")
    cloud, ops = build("halton", 2, 400)
    assert early == ops.stokes_stats("r1") and early["mean"] > 1.0


def test_a_cloud_kept_across_a_new_runtime_says_so():
    """After runtime.init with another precision (Taichi reset, its arrays freed), the old cloud failed with
    'argument not found' or read garbage; now a RuntimeError says what happened."""
    from taichi_sph import runtime

    cloud, ops = build("halton", 2, 100)
    prec = runtime.current().precision
    try:
        runtime.init("cpu", "f32" if prec == "f64" else "f64")
        for call in (cloud.positions, cloud.rebuild, lambda: ops.stokes_stats("class")):
            with pytest.raises(RuntimeError, match=r"Taichi has been initialised again since"):
                call()
    finally:
        runtime.init("cpu", prec)
