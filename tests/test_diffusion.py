"""The diffusion problem (paper 2.3-2.6): manufactured solutions, the three Laplacians, their Dirichlet systems,
the solvers, the patch-test oracles of docs/conventions.md §3 and second-order convergence on relaxed clouds."""

import json

import numpy as np
import pytest
import scipy.sparse as sp

from taichi_sph.diffusion import laplacians as D
from taichi_sph.diffusion import solutions as U
from taichi_sph.diffusion import solvers as S
from taichi_sph.studies.fits import fit_order
from taichi_sph.core.cloud import Cloud
from taichi_sph.core.kernels import SUPPORT
from taichi_sph.core.layouts import auto_layers, make_cloud
from taichi_sph.operators.gradients import Operators

UNIT2 = [[0.0, 0.0], [1.0, 1.0]]
ROUND_OFF = 1e-11   # relative round-off of a K u or a direct solve on these small, well-conditioned (kappa < 1e4) systems


def _cloud(layout="halton", n=400, dim=2, layers=2, seed=0):
    arrays = make_cloud(layout, dim, n, [[0.0] * dim, [1.0] * dim], layers=layers, seed=seed)
    cloud = Cloud(arrays)
    cloud.rebuild()
    return cloud, Operators(cloud)


@pytest.fixture(scope="module")
def halton():
    return _cloud("halton", 400)


# ------------------------------------------------------------------------------------------ solutions


@pytest.mark.parametrize("box", [None, "far"])
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("name", U.SOLUTIONS)
def test_source_is_minus_laplacian(name, dim, box):
    """s = -Δu* and the gradient, against central differences (step 1e-3 of the box: truncation ~1e-6 |u''''|,
    tol 1e-4), on the unit box and on a box of other sides, far from the origin."""
    lo, side = (np.zeros(dim), np.ones(dim)) if box is None else (np.array([40.0, -7.0, 3.0][:dim]),
                                                                   np.array([2.0, 0.5, 4.0][:dim]))
    sol = U.solution(name, dim, None if box is None else [lo, lo + side])
    x = lo + (np.random.default_rng(1).random((50, dim)) * 1.4 - 0.2) * side   # also outside the box (layers)
    e = 1e-3 * side.min()
    lap = np.zeros(len(x))
    grad = np.zeros_like(x)
    for a in range(dim):
        step = np.zeros(dim)
        step[a] = e
        up, um = sol.u(x + step), sol.u(x - step)
        lap += (up - 2 * sol.u(x) + um) / e**2
        grad[:, a] = (up - um) / (2 * e)
    scale = 1.0 + np.abs(sol.source(x)).max()
    assert np.abs(-lap - sol.source(x)).max() <= 1e-4 * scale
    assert np.abs(grad - sol.gradient(x)).max() <= 1e-4 * (1.0 + np.abs(grad).max())


def test_solutions_live_in_the_domain_box():
    """u*(lo + xi L) is the unit box's u*(xi): trig vanishes on the box's sides and keeps half a period across
    each (a domain of side 1000 got sin(pi x) sin(pi y), 500 periods unresolved: relative errors of 4e5)."""
    xi = np.random.default_rng(2).random((200, 2))
    lo, side = np.array([1e3, -5.0]), np.array([1e3, 1e3])
    for name in U.SOLUTIONS:
        unit, far = U.solution(name, 2), U.solution(name, 2, [lo, lo + side])
        np.testing.assert_allclose(far.u(lo + xi * side), unit.u(xi), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(far.source(lo + xi * side), unit.source(xi) / 1e6, rtol=1e-12, atol=1e-18)
    edge = np.array([[1e3, 0.0], [1.5e3, -5.0], [2e3, 100.0], [1.3e3, 995.0]])
    assert np.abs(U.solution("trig", 2, [lo, lo + side]).u(edge)).max() < 1e-12
    with pytest.raises(ValueError, match="expected a box with positive sides"):
        U.solution("trig", 2, [[0, 0], [1, 0]])


def test_diffusion_error_does_not_depend_on_the_domain_size(tmp_path):
    """The same lattice scaled by 1000 and moved: the relative errors of the weak R1 diffusion are the unit box's
    (the Laplacian and the source both scale as 1/L^2), where they were 4e5 with the solution in absolute x."""
    import json

    import yaml

    from taichi_sph.app.cli import main

    errs = []
    for k, dom in enumerate(([[0, 0], [1, 1]], [[1e3, -500.0], [2e3, 500.0]])):
        path = tmp_path / f"s{k}.yaml"
        path.write_text(yaml.safe_dump({"runtime": {"arch": "cpu"},
                                        "cloud": {"layout": "cartesian", "n": 400, "domain": dom},
                                        "diffusion": {"solution": "trig"},
                                        "outputs": {"image": False, "plots": False}}))
        assert main(["run", str(path), "--out", str(tmp_path / f"o{k}"), "--quiet"]) == 0
        errs.append(json.loads((tmp_path / f"o{k}" / "metrics.json").read_text())["diffusion"])
    assert errs[0]["error_l2"] < 0.5
    assert errs[1]["error_l2"] == pytest.approx(errs[0]["error_l2"], rel=1e-6)
    assert errs[1]["error_max"] == pytest.approx(errs[0]["error_max"], rel=1e-6)


def test_errors_and_fit_order():
    """The relative norms of docs/conventions.md §3 on a hand-made case, and the slope of an exact power law."""
    volume = np.array([1.0, 1.0, 2.0, 5.0])
    interior = np.array([True, True, True, False])
    exact = np.array([1.0, 2.0, 2.0, 100.0])
    u = exact + np.array([0.1, 0.0, -0.2, 50.0])           # the fixed node's error is ignored
    err = U.errors(u, exact, volume, interior)
    assert err["l2"] == pytest.approx(np.sqrt(0.01 + 2 * 0.04) / np.sqrt(1 + 4 + 8), rel=1e-14)
    assert err["max"] == pytest.approx(0.2 / 2.0, rel=1e-14)
    dx = np.array([0.1, 0.05, 0.02, 0.01])
    assert fit_order(dx, 3.0 * dx**2.07) == pytest.approx(2.07, abs=1e-12)
    with pytest.raises(ValueError):
        fit_order([0.1], [1.0])


# ------------------------------------------------------------------------------------------ matrices


@pytest.mark.parametrize("laplacian,gradient", [("weak", "class"), ("weak", "r0"), ("weak", "r1"),
                                                ("fatehi_manzari", "r1")])
def test_symmetric_positive_definite(halton, laplacian, gradient):
    """K = K^T to round-off and K_II > 0: its smallest eigenvalue is positive, far above round-off."""
    cloud, ops = halton
    k = D.laplacian_matrix(ops, laplacian, gradient)
    assert abs(k - k.T).max() <= 1e-14 * abs(k).max()
    interior = np.flatnonzero(cloud.moving)
    k_ii = k[interior][:, interior].toarray()
    lam = np.linalg.eigvalsh(0.5 * (k_ii + k_ii.T))
    # round-off in the eigenvalues is ~ n eps lam_max ~ 1e-13 lam_max; the smallest is orders above that
    assert lam[0] > 1e-6 * lam[-1]


def test_fatehi_manzari_is_an_m_matrix(halton):
    """Eq. 17 with the paper's sign: negative off the diagonal, zero row sums, positive diagonal."""
    _, ops = halton
    k = D.fatehi_manzari_matrix(ops.cloud).tocoo()
    off = k.row != k.col
    assert np.all(k.data[off] < 0) and np.all(k.data[~off] > 0)
    assert np.abs(np.asarray(k.sum(axis=1)).ravel()).max() <= 1e-14 * k.data.max()


@pytest.mark.parametrize("dim,n", [(2, 400), (3, 512)])
@pytest.mark.parametrize("gradient", ["class", "r0", "r1"])
def test_fast_weak_system_matches_scipy_product(dim, n, gradient):
    """The Taichi assembly of K_II and V_I s_I - K_IB g_B equals the SciPy product sum_a A_a^T V^-1 A_a, eliminated."""
    cloud, ops = _cloud("halton", n, dim)
    x = cloud.positions()
    s, g = np.sin(3 * x[:, 0]), np.cos(x.sum(axis=1))
    fast = D.weak_system(ops, gradient, s, g)
    ref, b, _ = D.dirichlet(D.weak_matrix(ops, gradient), cloud.arrays.fixed, cloud.arrays.volume * s, g,
                            interior=fast.interior)
    assert sorted(fast.interior.tolist()) == np.flatnonzero(cloud.moving).tolist()
    assert fast.matrix.nnz == ref.nnz           # the same pattern: no explicit zeros, nothing missing
    assert abs(fast.matrix - ref).max() <= 1e-13 * abs(ref).max()
    assert np.abs(fast.rhs - b).max() <= 1e-13 * np.abs(b).max()


def test_fast_weak_system_wide_windows():
    """Rows read out of bitmaps wider than one summary word (4096 columns): canonical CSR, equal to the SciPy
    product to round-off, and bitwise the same for any split of the rows into chunks."""
    cloud, ops = _cloud("halton", 6400, 2)
    x = cloud.positions()
    s, g = np.sin(3 * x[:, 0]), np.cos(x.sum(axis=1))
    one = D.weak_system(ops, "r1", s, g, max_chunks=1)
    assert one.matrix.shape[0] > 4096
    many = D.weak_system(ops, "r1", s, g, max_chunks=7)
    for name in ("data", "indices", "indptr"):
        assert np.array_equal(getattr(one.matrix, name), getattr(many.matrix, name))
    assert np.array_equal(one.rhs, many.rhs)
    k = one.matrix
    rows = np.repeat(np.arange(k.shape[0]), np.diff(k.indptr))
    assert np.all((np.diff(k.indices) > 0) | (np.diff(rows) > 0))       # strictly increasing within each row
    ref, b, _ = D.dirichlet(D.weak_matrix(ops, "r1"), cloud.arrays.fixed, cloud.arrays.volume * s, g,
                            interior=one.interior)
    assert k.nnz == ref.nnz
    assert abs(k - ref).max() <= 1e-13 * abs(ref).max()
    assert np.abs(one.rhs - b).max() <= 1e-13 * np.abs(b).max()


def test_dirichlet_elimination_matches_dense(halton):
    """dirichlet() against the dense block formula K_II, rhs_I - K_IB g_B."""
    cloud, ops = halton
    k = D.fatehi_manzari_matrix(cloud)
    rng = np.random.default_rng(0)
    rhs, g = rng.random(cloud.n), rng.random(cloud.n)
    k_ii, b, interior = D.dirichlet(k, cloud.arrays.fixed, rhs, g)
    dense = k.toarray()
    bnd = np.flatnonzero(cloud.arrays.fixed)
    assert np.allclose(k_ii.toarray(), dense[np.ix_(interior, interior)], rtol=0, atol=0)
    assert np.abs(b - (rhs[interior] - dense[np.ix_(interior, bnd)] @ g[bnd])).max() <= 1e-13 * np.abs(b).max()


# ------------------------------------------------------------------------------------------ patch tests


def _linear_residual(ops, laplacian, gradient):
    """(K u)_i over the interior rows for u = 1 + a.x, and a."""
    cloud = ops.cloud
    sol = U.solution("linear", cloud.dim)
    k = D.laplacian_matrix(ops, laplacian, gradient)
    return (k @ sol.u(cloud.positions()))[cloud.moving], U.LINEAR_SLOPE[:cloud.dim]


@pytest.mark.parametrize("laplacian,gradient,dual", [("weak", "r1", "r1"), ("fatehi_manzari", "r1", "r0")])
def test_patch_residual_is_stokes_default(halton, laplacian, gradient, dual):
    """(K u)_i = -V_i a.grad*_i 1 for linear u on a Halton cloud (|grad*1| up to ~40 here), to round-off."""
    cloud, ops = halton
    res, a = _linear_residual(ops, laplacian, gradient)
    oracle = -(cloud.arrays.volume[:, None] * ops.stokes_default(dual))[cloud.moving] @ a
    assert np.abs(oracle).max() > 1e-3                      # a non-trivial check: this cloud is far from compatible
    assert np.abs(res - oracle).max() <= ROUND_OFF * np.abs(oracle).max()


def test_strong_r1_annihilates_linear_fields(halton):
    """First-order consistency makes the strong R1 Laplacian exact on linear fields on any cloud (section 2.3)."""
    _, ops = halton
    res, _ = _linear_residual(ops, "strong", "r1")
    k = D.strong_matrix(ops, "r1")
    assert np.abs(res).max() <= 1e-12 * abs(k).max()


def _solve_linear(ops, laplacian, gradient):
    cloud = ops.cloud
    sol = U.solution("linear", cloud.dim)
    x = cloud.positions()
    system = D.assemble(ops, laplacian, gradient, sol.source(x), sol.u(x))
    u, info = S.solve(system.matrix, system.rhs, "direct", symmetric=system.symmetric)
    assert info["converged"]
    return U.errors(system.expand(u, sol.u(x)), sol.u(x), cloud.arrays.volume, cloud.moving)


@pytest.mark.parametrize("laplacian", ["weak", "fatehi_manzari"])
def test_patch_test_cartesian_auto_layers(laplacian):
    """With layers covering twice the support (auto, r1) a lattice is compatible: linear u recovered to round-off."""
    n, h_factor = 400, 1.2
    layers = auto_layers(SUPPORT["wendland_c2"], h_factor * 0.05, 0.05, ["r1"])
    assert layers == 5
    _, ops = _cloud("cartesian", n, layers=layers)
    err = _solve_linear(ops, laplacian, "r1")
    assert err["max"] <= ROUND_OFF and err["l2"] <= ROUND_OFF


def test_patch_test_fails_with_two_layers():
    """With two layers the boundary nodes' B_j lack neighbours: the residual is -V a.grad^R1*1, O(1) next to the
    boundary (|a.grad^R1*1| up to ~1.8 here) and round-off deep inside, and the patch test fails."""
    cloud, ops = _cloud("cartesian", 400, layers=2)
    res, a = _linear_residual(ops, "weak", "r1")
    dual = ops.stokes_default("r1")[cloud.moving] @ a
    v = cloud.arrays.volume[cloud.moving]
    assert np.abs(res + v * dual).max() <= ROUND_OFF * np.abs(v * dual).max()
    assert 1.0 < np.abs(dual).max() < 5.0
    x = cloud.positions()[cloud.moving]
    deep = np.all((x > 3 * cloud.radius) & (x < 1 - 3 * cloud.radius), axis=1)   # B_j complete for all j near i
    assert deep.any() and np.abs(dual[deep]).max() < 1e-10
    err = _solve_linear(ops, "weak", "r1")
    assert err["max"] > 1e-3


# ------------------------------------------------------------------------------------------ solvers


@pytest.fixture(scope="module")
def weak_900():
    cloud, ops = _cloud("halton", 900, seed=3)
    sol = U.solution("trig", 2)
    x = cloud.positions()
    return D.weak_system(ops, "r1", sol.source(x), sol.u(x))


def test_amg_cg_agrees_with_direct(weak_900):
    """||x_cg - x_lu|| / ||x_lu|| <= kappa(K_II) ||r|| / ||b|| (the a-posteriori bound), kappa from the eigenvalues."""
    k, b = weak_900.matrix, weak_900.rhs
    x_lu, info_lu = S.solve(k, b, "direct", symmetric=True)
    x_cg, info = S.solve(k, b, "cg", tol=1e-10, symmetric=True)
    assert info["converged"] and info["residual"] <= 1e-10 * S.ACCURACY_SLACK and info["iterations"] < 100
    assert info_lu["residual"] < 1e-13
    lam = np.linalg.eigvalsh(k.toarray())
    kappa = lam[-1] / lam[0]
    bound = kappa * (info["residual"] + info_lu["residual"])
    assert np.linalg.norm(x_cg - x_lu) / np.linalg.norm(x_lu) <= bound
    assert bound < 1e-4                      # and the bound itself is tight enough to mean something


@pytest.mark.parametrize("layout, laplacian", [("cartesian", "weak"), ("halton", "weak"), ("halton", "strong")])
def test_amg_hierarchy_equals_pyamg_default_strength(layout, laplacian):
    """amg_preconditioner passes A as its own strength matrix: the hierarchy equals pyamg's default
    (symmetric strength, theta = 0) entry for entry, level by level."""
    import pyamg

    cloud, ops = _cloud(layout, 900)
    x = cloud.positions()
    system = D.assemble(ops, laplacian, "r1", np.ones(cloud.n), np.sin(x[:, 0]))
    k = system.matrix
    _, ml = S.amg_preconditioner(k, system.symmetric, np.float32)
    ref = pyamg.smoothed_aggregation_solver(sp.csr_matrix(k, dtype=np.float32),
                                            symmetry="hermitian" if system.symmetric else "nonsymmetric",
                                            improve_candidates=None, smooth=("jacobi", {"weighting": "local"}))
    assert len(ml.levels) == len(ref.levels) > 1
    for ours, theirs in zip(ml.levels, ref.levels):
        assert ours.A.shape == theirs.A.shape and np.array_equal(ours.A.indices, theirs.A.indices)
        assert np.array_equal(ours.A.data, theirs.A.data)


def test_parity_modes_are_even_and_constant_first():
    x = np.array([[0.0, 0.0], [0.1, 0.0], [0.0, 0.1], [0.1, 0.1], [0.2, 0.1]]) + 0.3
    modes = S.parity_modes(x, 0.1)
    assert modes.shape == (5, 4)
    assert np.array_equal(modes[:, 0], np.ones(5))
    assert np.array_equal(modes[:, 3], modes[:, 1] * modes[:, 2])
    assert np.array_equal(modes[:, 1], [1, -1, 1, -1, 1]) and np.array_equal(modes[:, 2], [1, 1, -1, -1, -1])


def test_amg_parity_same_solution_fewer_iterations_on_a_lattice():
    """On the Cartesian lattice the parity candidates capture K's near-null modes: the same solution to the
    tolerance in fewer CG iterations than the constant-vector hierarchy (both deterministic)."""
    cloud, ops = _cloud("cartesian", 2500)
    sol = U.solution("trig", 2)
    x = cloud.positions()
    system = D.weak_system(ops, "r1", sol.source(x), sol.u(x))
    k, b = system.matrix, system.rhs
    coords = (x[system.interior], cloud.dx)
    x_amg, info_amg = S.solve(k, b, "cg", tol=1e-10, symmetric=True, preconditioner="amg")
    x_par, info_par = S.solve(k, b, "cg", tol=1e-10, symmetric=True, preconditioner="amg_parity", coordinates=coords)
    x_again, info_again = S.solve(k, b, "cg", tol=1e-10, symmetric=True, preconditioner="amg_parity",
                                  coordinates=coords)
    assert info_amg["converged"] and info_par["converged"]
    assert info_par["iterations"] < 0.75 * info_amg["iterations"]
    assert np.linalg.norm(x_par - x_amg) / np.linalg.norm(x_amg) < 1e-6
    assert np.array_equal(x_par, x_again) and info_par["iterations"] == info_again["iterations"]
    with pytest.raises(ValueError, match="coordinates"):
        S.solve(k, b, "cg", symmetric=True, preconditioner="amg_parity")


@pytest.fixture(scope="module")
def strong_relaxed():
    """The strong R1 system on 400 Halton nodes relaxed to max |grad^R1*1| <= 0.5 (all eigenvalues in Re > 0)."""
    from taichi_sph.config import RelaxConfig
    from taichi_sph.relax import relax_cloud

    cloud, ops = _cloud("halton", 400)
    assert relax_cloud(cloud, ops, RelaxConfig(gradient="r1", threshold=0.5, norm="max", method="fire")).converged
    sol = U.solution("trig", 2)
    x = cloud.positions()
    return D.assemble(ops, "strong", "r1", sol.source(x), sol.u(x))


@pytest.mark.parametrize("method", ["gmres", "bicgstab"])
def test_nonsymmetric_solvers_on_strong(strong_relaxed, method):
    """GMRES and BiCGStab (+AMG) on the strong R1 system agree with LU within kappa * residual."""
    system = strong_relaxed
    assert not system.symmetric and not S.is_symmetric(system.matrix)
    x_lu, _ = S.solve(system.matrix, system.rhs, "direct", symmetric=False)
    x_it, info = S.solve(system.matrix, system.rhs, method, tol=1e-10, symmetric=False)
    assert info["converged"], info["note"]
    kappa = np.linalg.cond(system.matrix.toarray())
    assert np.linalg.norm(x_it - x_lu) / np.linalg.norm(x_lu) <= kappa * 2 * info["residual"]


def test_strong_on_raw_halton_is_indefinite_and_reported(halton):
    """Section 2.3's warning: on the raw Halton cloud the strong R1 matrix has eigenvalues with Re < 0, GMRES(50)
    stalls, and the solver says so (converged False, the residual reached) instead of raising."""
    cloud, ops = halton
    sol = U.solution("trig", 2)
    x = cloud.positions()
    system = D.assemble(ops, "strong", "r1", sol.source(x), sol.u(x))
    assert np.linalg.eigvals(system.matrix.toarray()).real.min() < 0
    u, info = S.solve(system.matrix, system.rhs, "gmres", tol=1e-10, symmetric=False, maxiter=300)
    assert info["converged"] is False and info["residual"] > 1e-10 and info["note"]
    assert np.all(np.isfinite(u))


def test_a_diverging_amg_cycle_is_not_used_and_the_solve_stays_finite():
    """On a raw Halton cloud the strong R1 matrix is far from diagonal dominance: the V-cycle's Gauss-Seidel
    multiplies a random vector by 1e15-1e34, and AMG-GMRES ended in inf (3D 1e5 and 2D 1e4 scenes failed with
    "the gmres solve gave a non-finite value"). The solve now drops the cycle, says so, and reports its stall."""
    cloud = Cloud(make_cloud("halton", 2, 2000, [[0, 0], [1, 1]], layers=2, seed=0))
    cloud.rebuild()
    ops = Operators(cloud)
    sol = U.solution("trig", 2)
    x = cloud.positions()
    system = D.assemble(ops, "strong", "r1", sol.source(x), sol.u(x))
    m, _ = S.amg_preconditioner(system.matrix, False)
    assert not S.cycle_growth(system.matrix, m, system.matrix.shape[0]) <= S.CYCLE_GROWTH_LIMIT
    u, info = S.solve(system.matrix, system.rhs, "gmres", tol=1e-10, symmetric=False, maxiter=100)
    assert np.all(np.isfinite(u)) and info["converged"] is False
    assert info["preconditioner"] == "none" and info["note"].startswith("the AMG V-cycle diverges on this matrix")
    assert "gmres did not converge in 100 iterations" in info["note"]


def test_a_working_amg_cycle_is_kept(strong_relaxed):
    """On the relaxed cloud the same check keeps AMG (|A M r| / |r| near 1) and GMRES converges with it."""
    system = strong_relaxed
    m, _ = S.amg_preconditioner(system.matrix, False)
    assert 0.1 < S.cycle_growth(system.matrix, m, system.matrix.shape[0]) < 10
    _, info = S.solve(system.matrix, system.rhs, "gmres", tol=1e-10, symmetric=False)
    assert info["converged"] and info["preconditioner"] == "amg" and info["note"] is None


def test_auto_picks_by_size_and_symmetry():
    assert S.choose(1000, True, nnz=70_000) == "direct"
    assert S.choose(S.DIRECT_LIMIT_SPD + 1, True) == "cg"
    assert S.choose(S.DIRECT_LIMIT_SPD + 1, False) == "direct"
    assert S.choose(S.DIRECT_LIMIT + 1, False) == "gmres"
    assert S.choose(50_000, True, nnz=S.DIRECT_NNZ_LIMIT + 1) == "cg"      # 3D-like fill: no LU
    # 3D: LU up to DIRECT_LIMIT_3D unknowns only (3D weak 1e4: LU 9.4 s against AMG-CG 0.54 s, auto took LU)
    assert S.choose(S.DIRECT_LIMIT_3D, True, nnz=700_000, dim=3) == "direct"
    assert S.choose(10_000, True, nnz=2_700_000, dim=3) == "cg" and S.choose(10_000, False, dim=3) == "gmres"
    assert S.choose(10_000, True, nnz=2_700_000, dim=2) == "direct"
    with pytest.raises(ValueError, match="symmetric"):
        S.solve(sp.csr_matrix(np.array([[2.0, 1.0], [0.0, 2.0]])), np.ones(2), "cg", symmetric=False)


def test_float32_hierarchy_leaves_an_unsorted_matrix_intact(weak_900):
    """The float32 AMG copy shares index arrays with K; pyamg sorts them in place. A K with unsorted rows must
    come out as the same operator (regression: it was scrambled and CG broke down), and CG still reaches 1e-11
    (the hierarchy's precision does not limit the float64 residual)."""
    k = weak_900.matrix.tocsr(copy=True)
    rng = np.random.default_rng(0)
    for r in range(k.shape[0]):                       # shuffle each row's (index, value) pairs
        lo, hi = k.indptr[r], k.indptr[r + 1]
        perm = lo + rng.permutation(hi - lo)
        k.indices[lo:hi], k.data[lo:hi] = k.indices[perm], k.data[perm]
    k.has_sorted_indices = False
    v = rng.random(k.shape[0])
    before = k @ v
    x, info = S.solve(k, weak_900.rhs, "cg", tol=1e-11, symmetric=True, preconditioner="amg")
    assert np.abs(k @ v - before).max() <= 1e-14 * np.abs(before).max()
    assert info["converged"] and info["residual"] <= 1e-11 * S.ACCURACY_SLACK
    x64, info64 = S.solve(k, weak_900.rhs, "cg", tol=1e-11, symmetric=True, preconditioner="amg64")
    assert info64["converged"] and abs(info64["iterations"] - info["iterations"]) <= 3


def test_pcg_agrees_with_scipy_and_pyamg_cg(weak_900):
    """pcg against SciPy's and pyamg's CG on the same SPD system, unpreconditioned and with the float32 V-cycle:
    the same solution to the tolerance and about the same number of iterations; pyamg's info codes for a
    breakdown (-1) and for an iteration cap (maxiter)."""
    import pyamg
    import scipy.sparse.linalg as spla

    k, b = weak_900.matrix, weak_900.rhs
    exact = spla.spsolve(k.tocsc(), b)
    tol = 1e-10
    vcycle, _ = S.amg_preconditioner(k, True)
    for m in (None, vcycle):
        op = None if m is None else spla.LinearOperator(k.shape, matvec=m, dtype=np.float64)
        runs = {}
        for name, cg in (("pcg", lambda cb: S.pcg(k, b, tol=tol, M=m, callback=cb)),
                         ("scipy", lambda cb: spla.cg(k, b, rtol=tol, atol=0.0, maxiter=S.MAX_ITERATIONS, M=op,
                                                      callback=cb)),
                         ("pyamg", lambda cb: pyamg.krylov.cg(k, b, tol=tol, maxiter=S.MAX_ITERATIONS, M=op,
                                                              callback=cb))):
            count = [0]
            x, info = cg(lambda _x: count.__setitem__(0, count[0] + 1))
            assert info == 0, name
            assert np.linalg.norm(x - exact) <= 1e3 * tol * np.linalg.norm(exact), name
            runs[name] = count[0]
        assert abs(runs["pcg"] - runs["scipy"]) <= max(2, 0.1 * runs["scipy"]), runs
        assert abs(runs["pcg"] - runs["pyamg"]) <= max(2, 0.1 * runs["pyamg"]), runs
    x, info = S.pcg(k, b, tol=tol, maxiter=3)
    assert info == 3 and np.all(np.isfinite(x))
    x, info = S.pcg(-k, b, tol=tol)
    assert info == -1


def test_not_converged_is_reported_not_raised(weak_900):
    """Two unpreconditioned CG steps cannot reach 1e-10: converged False, with the finite residual reached."""
    x, info = S.solve(weak_900.matrix, weak_900.rhs, "cg", tol=1e-10, symmetric=True, maxiter=2,
                      preconditioner="none")
    assert info["converged"] is False and info["iterations"] == 2
    assert info["residual"] > 1e-10 and np.isfinite(info["residual"]) and "did not converge" in info["note"]
    assert np.all(np.isfinite(x))


# ------------------------------------------------------------------------------------------ stage and convergence


@pytest.mark.parametrize("laplacian,solver", [("weak", "auto"), ("fatehi_manzari", "cg"), ("strong", "gmres")])
def test_stage_metrics_and_outputs(tmp_path, laplacian, solver):
    """A tiny relaxed scene through the runner: docs/conventions.md §7 keys, JSON-clean, image and fields written."""
    from taichi_sph.app.runner import run_scene
    from taichi_sph.app.scene import parse_scene

    scene = parse_scene({"name": "d", "cloud": {"layout": "halton", "n": 400},
                         "relax": {"gradient": "r1", "threshold": 0.5, "method": "fire"},
                         "diffusion": {"gradient": "r1", "laplacian": laplacian, "solver": solver},
                         "outputs": {"image": True, "fields": True, "plots": False}})
    out = tmp_path / "run"
    run_scene(scene, out, arch="cpu", precision="f64", quiet=True)
    m = json.loads((out / "metrics.json").read_text())["diffusion"]
    for key in ("gradient", "laplacian", "solution", "error_l2", "error_max", "solver", "converged", "iterations",
                "residual", "times"):
        assert key in m
    assert set(m["times"]) >= {"assemble", "solve"}
    assert m["converged"] and 0 < m["error_l2"] < 0.1 and m["laplacian"] == laplacian   # 2-5 % measured
    assert (out / "diffusion.png").is_file()
    fields = np.load(out / "fields.npz")
    assert np.allclose(fields["error"], fields["u"] - fields["u_exact"])


def test_stage_3d_slice_image(tmp_path):
    """A 3D run (512 Halton nodes, weak R1, raw cloud): metrics finite and the mid-plane image written."""
    from taichi_sph.app.runner import run_scene
    from taichi_sph.app.scene import parse_scene

    scene = parse_scene({"name": "d3", "dim": 3, "cloud": {"layout": "halton", "n": 512},
                         "diffusion": {"gradient": "r1", "laplacian": "weak", "solution": "quadratic"},
                         "outputs": {"image": True, "plots": False}})
    run_scene(scene, tmp_path / "run", arch="cpu", precision="f64", quiet=True)
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())["diffusion"]
    assert m["converged"] and np.isfinite(m["error_l2"]) and m["n_unknowns"] == 512
    assert (tmp_path / "run" / "diffusion.png").is_file()


def test_scene_refuses_cg_for_strong():
    from taichi_sph.errors import SceneError
    from taichi_sph.app.scene import parse_scene

    with pytest.raises(SceneError, match="cg needs a symmetric"):
        parse_scene({"diffusion": {"laplacian": "strong", "solver": "cg"}})


def _relaxed_errors(ns, threshold, gradient="r1", laplacian="weak"):
    from taichi_sph.config import RelaxConfig
    from taichi_sph.relax import relax_cloud

    sol = U.solution("trig", 2)
    dx, err = [], []
    for n in ns:
        cloud, ops = _cloud("halton", n)
        result = relax_cloud(cloud, ops, RelaxConfig(gradient=gradient, threshold=threshold, norm="max", method="fire"))
        assert result.converged, result.message
        x = cloud.positions()
        system = D.assemble(ops, laplacian, gradient, sol.source(x), sol.u(x))
        u, info = S.solve(system.matrix, system.rhs, "direct", symmetric=system.symmetric)
        err.append(U.errors(system.expand(u, sol.u(x)), sol.u(x), cloud.arrays.volume, cloud.moving)["l2"])
        dx.append(cloud.dx)
    return np.array(dx), np.array(err)


def test_second_order_on_relaxed_halton_fast():
    """Weak R1 on Halton clouds relaxed to max |grad^R1*1| <= 0.5: order >= 1.8 over N = 1600..10000
    (measured 2.1 here; 2.07 over 1600..22500; the paper's 2.08), and 100 times below the raw cloud's error."""
    dx, err = _relaxed_errors([1600, 4900, 10000], 0.5)
    assert fit_order(dx, err) >= 1.8
    assert err[-1] < 3e-3


@pytest.mark.slow
@pytest.mark.parametrize("threshold", [1.0, 0.5, 0.3])
def test_second_order_on_relaxed_halton(threshold):
    """The paper's three last curves of figure 9 (Stokes default 1, 0.5, 0.3): orders 2.03, 2.08, 2.10 there;
    2.19, 2.07, 1.97 measured here over N = 1600..22500."""
    dx, err = _relaxed_errors([1600, 4900, 10000, 22500], threshold)
    assert fit_order(dx, err) >= 1.8


def test_study_orders_table_and_plots(tmp_path):
    """The convergence study on synthetic runs: exact power laws give their orders back; files are written."""
    from taichi_sph.studies.diffusion import diffusion_study

    runs = []
    for grad, th, p in [("r1", None, 0.2), ("r1", 0.5, 2.0), ("class", 1.0, 1.0)]:
        for n in (400, 1600, 6400):
            dx = n ** -0.5
            runs.append({"status": "ok", "params": {"relax.threshold": th, "cloud.n": n}, "folder": f"runs/{n}",
                         "cloud": {"n_interior": n, "dx": dx, "h": 1.2 * dx},
                         "relax": None if th is None else {"gradient": grad, "threshold": th, "wall_time": 0.1,
                                                           "iterations": 10},
                         "diffusion": {"laplacian": "weak", "gradient": grad, "error_l2": 3 * dx**p,
                                       "error_max": 5 * dx**p, "times": {"assemble": 0.01, "solve": 0.02},
                                       "stokes": {"max": 0.4, "mean": 0.1}, "solver": "direct", "iterations": 0,
                                       "converged": True}})
    runs.append({"status": "failed", "params": {}, "error": "boom"})          # ignored
    out = diffusion_study(runs, tmp_path)
    orders = {(e["gradient"], e["threshold"]): e["order_l2"] for e in out["orders"]}
    assert orders == pytest.approx({("r1", None): 0.2, ("r1", 0.5): 2.0, ("class", 1.0): 1.0}, abs=1e-10)
    paper = {(e["gradient"], e["threshold"]): e["paper"] for e in out["orders"]}
    assert paper[("r1", 0.5)] == 2.08 and paper[("class", 1.0)] is None
    assert len(out["table"]) == 9 and "| weak | r1 | 0.5 | 3 | 2.00 |" in out["markdown"]
    for f in out["files"]:
        assert (tmp_path / f).is_file()
    assert (tmp_path / "plots" / "diffusion_error_dx_weak_r1.png").is_file()
    assert (tmp_path / "plots" / "diffusion_work_precision.png").is_file()
    json.dumps(out)                                                          # JSON-clean for metrics.json


@pytest.mark.parametrize("relax, note", [
    ({"converged": False}, "1 of 3 clouds stopped above the threshold (relax converged: false)"),
    ({"norm": "mean"}, "relax.norm mean (the paper's thresholds are max-norm)"),
    ({"gradient": "class"}, "relaxed with class, not r1"),
])
def test_the_study_says_where_its_clouds_are_not_what_their_label_says(tmp_path, relax, note):
    """A hostile user's finds: a relaxation that stopped at max 0.656 (max_iterations) was labelled "Stokes <= 0.3"
    with the paper's 2.10 beside its order; so were clouds relaxed to a mean-norm threshold or with class for an r1
    Laplacian. Such a group now says why, and no paper order stands beside it."""
    from taichi_sph.studies.diffusion import diffusion_study

    runs = []
    for k, n in enumerate((400, 1600, 6400)):
        dx = n ** -0.5
        r = {"gradient": "r1", "threshold": 0.3, "wall_time": 0.1, "iterations": 10, "norm": "max", "converged": True}
        if k == 1 or "converged" not in relax:
            r.update(relax)
        runs.append({"status": "ok", "params": {"relax.threshold": 0.3, "cloud.n": n}, "folder": f"runs/{n}",
                     "cloud": {"n_interior": n, "dx": dx, "h": 1.2 * dx}, "relax": r,
                     "diffusion": {"laplacian": "weak", "gradient": "r1", "error_l2": 3 * dx**2, "error_max": 5 * dx**2,
                                   "times": {"assemble": 0.01, "solve": 0.02}, "stokes": {"max": 0.2, "mean": 0.1},
                                   "solver": "direct", "iterations": 0, "converged": True}})
    (e,) = diffusion_study(runs, tmp_path)["orders"]
    assert e["note"] == note and e["paper"] is None
    clean = [dict(run, relax=dict(run["relax"], converged=True, norm="max", gradient="r1")) for run in runs]
    (e,) = diffusion_study(clean, tmp_path / "clean")["orders"]
    assert e["note"] is None and e["paper"] == 2.10


def test_gmres_stops_at_maxiter_and_a_breakdown_is_noted():
    """A hostile user's finds: GMRES's maxiter counted restart cycles of 50 (maxiter 1 and 2 both ran 50
    iterations), and a BiCGStab breakdown (tol 1e-300) was reported converged: False with no note."""
    rng = np.random.default_rng(0)
    n = 400
    a = sp.random(n, n, density=0.02, random_state=1, format="csr") + sp.identity(n) * 4.0   # non-symmetric
    b = rng.random(n)
    for cap in (1, 2, 7):
        _, info = S.krylov(a, b, "gmres", tol=1e-14, symmetric=False, maxiter=cap, preconditioner="none")
        assert info["iterations"] == cap and not info["converged"]
        assert f"did not converge in {cap} iterations" in info["note"]
    _, info = S.krylov(a, b, "bicgstab", tol=1e-300, symmetric=False, preconditioner="none")
    assert not info["converged"] and info["note"] is not None


def test_assemble_refuses_arrays_that_are_not_one_value_per_node(halton):
    """A hostile user's find: a g of 10 values for 400 nodes was read past its end by the kernel (a rhs of NaN, or
    of the parent array's values for a slice); the source likewise. Now a ValueError names the array."""
    from taichi_sph.diffusion import laplacians

    cloud, ops = halton
    sol = U.solution("trig", 2)
    x = cloud.positions()
    for name, s, g in (("g", sol.source(x), sol.u(x)[:10]), ("s", sol.source(x)[:10].copy(), sol.u(x))):
        for lap in ("weak", "strong"):
            with pytest.raises(ValueError, match=rf"^{name}: expected one value per node, shape \({cloud.n},\)"):
                laplacians.assemble(ops, lap, "r1", s, g)


def test_a_solver_tolerance_outside_0_1_is_refused():
    """tol = 0 ran CG into round-off until p.Ap <= 0, then reported u = 0 after 0 iterations."""
    from scipy import sparse

    from taichi_sph.diffusion.solvers import solve

    a = sparse.diags([2.0] * 5).tocsr()
    for tol in (0.0, 1.0, -1e-3):
        with pytest.raises(ValueError, match=r"diffusion.tol: expected a relative residual from 1e-15 \(float64's"):
            solve(a, np.ones(5), "cg", tol=tol)
