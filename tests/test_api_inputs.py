"""The Python API's refusals of bad input (docs/bad_input.md, "From Python"): each call below gave a bare NumPy,
SciPy or Taichi traceback, read past an array's end, or returned wrong numbers without a word, before 2026-12-25
(a hostile round of the library API). Each now raises the package's error naming the argument."""

import subprocess
import sys
import textwrap

import numpy as np
import pytest
import scipy.sparse as sp

from taichi_sph.core.cloud import Cloud
from taichi_sph.core.layouts import CloudArrays, CloudError, make_cloud
from taichi_sph.diffusion import laplacians as D, solutions as U, solvers as S
from taichi_sph.operators.gradients import Operators


@pytest.fixture(scope="module")
def small():
    cloud = Cloud(make_cloud("halton", 2, 400, [[0, 0], [1, 1]], layers=2, seed=0))
    cloud.rebuild()
    return cloud, Operators(cloud)


def test_duplicate_nodes_are_refused_by_the_cloud():
    """Accepted from Python (the scene's check ran only in the runner): the Fatehi-Manzari matrix then held NaN
    and the solve stopped in pyamg with "array must not contain infs or NaNs"."""
    a = make_cloud("halton", 2, 400, [[0, 0], [1, 1]], layers=2, seed=0)
    m = np.flatnonzero(~a.fixed)
    a.x[m[6]] = a.x[m[5]]
    with pytest.raises(CloudError, match=r"cloud: nodes \d+ and \d+ coincide at .* \(1 duplicate pairs\)"):
        Cloud(a)


@pytest.mark.parametrize("kwargs, match", [
    ({"h": "0.1"}, r"kernel.h: expected a number, got '0.1'"),              # was: Unknown format code 'g'
    ({"h_factor": None}, r"kernel.h_factor: expected a number, got None"),
    ({"cells_per_radius": 0}, r"cells_per_radius: expected a whole number .* got 0"),   # was: ZeroDivisionError
    ({"cells_per_radius": -1}, r"cells_per_radius: expected a whole number .* got -1"),  # was: accepted
])
def test_cloud_arguments_are_checked(kwargs, match):
    with pytest.raises(CloudError, match=match):
        Cloud(make_cloud("halton", 2, 100, [[0, 0], [1, 1]], layers=1), **kwargs)


def test_wrong_objects_are_named():
    a = make_cloud("halton", 2, 100, [[0, 0], [1, 1]], layers=1)
    with pytest.raises(CloudError, match="Cloud: expected the CloudArrays of make_cloud or read_cloud, got ndarray"):
        Cloud(a.x)
    with pytest.raises(TypeError, match="Operators: expected a Cloud .* got CloudArrays"):
        Operators(a)
    cloud = Cloud(a)
    with pytest.raises(ValueError, match="b_tolerance: expected a number in"):
        Operators(cloud, b_tolerance=float("nan"))   # was: a SingularBError blaming collinear neighbours


def test_fields_and_positions_of_the_wrong_shape_are_refused(small):
    """Taichi's "Mismatch shape" before; a NaN row of set_positions was called "no neighbour ... h too small"."""
    cloud, ops = small
    with pytest.raises(ValueError, match=rf"f: expected a real field of one value per node, shape \({cloud.n},\)"):
        ops.gradient("r1", np.ones(cloud.n - 1))
    with pytest.raises(ValueError, match=r"g: expected a real field .* got shape \(\d+, 2\)"):
        ops.dual_gradient("class", np.ones((cloud.n, 2)))
    x = cloud.positions()
    with pytest.raises(CloudError, match=r"positions: expected finite real .* got shape \(10, 2\)"):
        cloud.set_positions(x[:10])
    x[3] = np.nan
    with pytest.raises(CloudError, match="positions: expected finite real .* non-finite"):
        cloud.set_positions(x)
    assert np.all(np.isfinite(cloud.positions()))   # refused before the write


def _system(n=400, layers=2):
    cloud = Cloud(make_cloud("halton", 2, n, [[0, 0], [1, 1]], layers=layers, seed=0))
    cloud.rebuild()
    sol = U.solution("trig", 2)
    return cloud, Operators(cloud), sol


def test_assemble_refuses_non_finite_values_and_a_cloud_without_fixed_nodes(small):
    """A NaN source gave u all NaN with no note; no fixed nodes gave a singular system solved to an error of 1e15
    (direct: converged false, note None); an unknown gradient was accepted for fatehi_manzari."""
    cloud, ops = small
    x = cloud.positions()
    sol = U.solution("trig", 2)
    s = sol.source(x)
    s[7] = np.nan
    with pytest.raises(ValueError, match="s: expected finite real values at the nodes, got non-finite values"):
        D.assemble(ops, "weak", "r1", s, sol.u(x))
    with pytest.raises(ValueError, match="gradient: expected one of class, r0, r1, got 'nonsense'"):
        D.assemble(ops, "fatehi_manzari", "nonsense", sol.source(x), sol.u(x))
    free, free_ops, _ = _system(layers=0)
    xf = free.positions()
    with pytest.raises(ValueError, match="cloud: has no fixed nodes, so the Dirichlet problem has no boundary"):
        D.assemble(free_ops, "weak", "r1", sol.source(xf), sol.u(xf))


@pytest.fixture(scope="module")
def tridiagonal():
    n = 3000
    a = sp.diags([-np.ones(n - 1), 2.5 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1]).tocsr()
    return a, np.ones(n)


@pytest.mark.parametrize("kwargs, match", [
    ({"x0": np.zeros(3)}, r"x0: expected a vector of the matrix's 3000 rows, got shape \(3,\)"),   # read past its end
    ({"maxiter": 0}, "diffusion.maxiter: expected a whole number of iterations >= 1, got 0"),   # "recursive residual"
    ({"maxiter": 2.5}, "diffusion.maxiter: expected a whole number of iterations >= 1, got 2.5"),   # TypeError
    ({"tol": "1e-8"}, r"diffusion.tol: expected a relative residual from 1e-15 \(float64's round-off\) to 1, got '1e-8'"),
    ({"symmetric": "no"}, "symmetric: expected True, False or None"),   # was read as True
])
@pytest.mark.parametrize("backend", ["taichi", "pyamg"])
def test_solve_refuses_bad_arguments(tridiagonal, kwargs, match, backend):
    a, b = tridiagonal
    with pytest.raises(ValueError, match=match):
        S.solve(a, b, "cg", backend=backend, **{"symmetric": True, **kwargs})


def test_solve_refuses_bad_systems(tridiagonal):
    a, b = tridiagonal
    bad = a.copy()
    bad.data[5] = np.nan   # was: SciPy's bare "array must not contain infs or NaNs"
    with pytest.raises(ValueError, match="a: expected finite real entries, got non-finite ones"):
        S.solve(bad, b, "cg", symmetric=True)
    with pytest.raises(ValueError, match="a: expected a SciPy sparse matrix .* got ndarray"):
        S.solve(a[:5, :5].toarray(), b[:5])
    with pytest.raises(ValueError, match=r"a: expected a square matrix .* got shape \(3000, 2999\)"):
        S.solve(a[:, :-1], b, "cg", symmetric=True)   # was: 2000 iterations, "residual 1e3"
    with pytest.raises(ValueError, match=r"b: expected a vector of the matrix's 3000 rows, got shape \(5,\)"):
        S.solve(a, b[:5])
    ai = (2 * a).astype(np.int64)   # 5 and -2: an integer matrix is solved as floats
    x, info = S.solve(ai, b, "cg", symmetric=True)
    assert info["converged"] and np.abs(ai @ x - b).max() < 1e-8


def test_an_integer_0_1_mask_is_not_read_as_indices():
    """errors(..., interior=np.array([1, 1, 0, 0, 0])) took nodes 1, 1, 0, 0, 0: l2_abs 1.414 where the mask's
    is 1.0."""
    u, ue, v = np.array([1.0, 2, 3, 4, 5]), np.ones(5), np.ones(5)
    with pytest.raises(ValueError, match=r"interior: an integer array of 0 and 1, one per node"):
        U.errors(u, ue, v, np.array([1, 1, 0, 0, 0]))
    assert U.errors(u, ue, v, np.array([True, True, False, False, False]))["l2_abs"] == pytest.approx(1.0)
    assert U.errors(u, ue, v, np.array([0, 1]))["l2_abs"] == pytest.approx(1.0)   # indices
    with pytest.raises(ValueError, match="errors: expected u, u_exact and volume of one value per node"):
        U.errors(u, ue[:3], v, np.array([0, 1]))


def test_every_call_on_a_cloud_after_taichi_is_initialised_again_names_it():
    """docs/bad_input.md said so; only stokes_stats, positions and rebuild did: ops.gradient read a size from
    freed memory ("Mismatch shape: (-621687584,)"), functional and the matrices gave "argument not found"."""
    script = textwrap.dedent("""
        import numpy as np
        from taichi_sph import runtime
        runtime.init("cpu", "f64", quiet=True)
        from taichi_sph.core.cloud import Cloud
        from taichi_sph.core.layouts import make_cloud
        from taichi_sph.diffusion import laplacians as D
        from taichi_sph.operators.gradients import Operators
        c = Cloud(make_cloud("halton", 2, 400, [[0, 0], [1, 1]], layers=2)); c.rebuild(); ops = Operators(c)
        runtime.init("cpu", "f32", quiet=True)
        calls = {"gradient": lambda: ops.gradient("r1", np.ones(c.n)),
                 "dual_gradient": lambda: ops.dual_gradient("class", np.ones(c.n)),
                 "functional": ops.functional, "b_matrices": ops.b_matrices,
                 "coefficient_matrices": lambda: ops.coefficient_matrices("class"),
                 "fatehi_manzari": lambda: D.fatehi_manzari_matrix(c),
                 "neighbour_lists": c.neighbour_lists, "Operators": lambda: Operators(c),
                 "set_positions": lambda: c.set_positions(np.zeros((c.n, 2)))}
        for name, call in calls.items():
            try:
                call()
                print(name, "accepted")
            except RuntimeError as exc:
                print(name, "initialised again" in str(exc))
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    lines = [line for line in out.stdout.splitlines() if not line.startswith("[Taichi]")]
    assert lines and all(line.endswith(" True") for line in lines), out.stdout + out.stderr
    assert len(lines) == 9


def test_complex_positions_and_a_jitter_beyond_a_cell_are_refused():
    """Complex positions lost their imaginary part with only a ComplexWarning; jitter -3 and 5 were accepted."""
    a = make_cloud("halton", 2, 100, [[0, 0], [1, 1]], layers=1)
    with pytest.raises(CloudError, match=r"x: expected positions as real numbers .* \(complex128\)"):
        CloudArrays(x=a.x.astype(complex), volume=a.volume, fixed=a.fixed, domain=a.domain)
    with pytest.raises(CloudError, match=r"volume: expected numbers"):
        CloudArrays(x=a.x, volume=a.volume.astype(complex), fixed=a.fixed, domain=a.domain)
    for jitter in (-3, 5, float("nan")):
        with pytest.raises(CloudError, match=r"cloud.jitter: expected a number between 0 and 1"):
            make_cloud("jittered", 2, 100, [[0, 0], [1, 1]], jitter=jitter)


def _pair(n):
    cloud = Cloud(make_cloud("halton", 2, n, [[0, 0], [1, 1]], layers=2, seed=0))
    cloud.rebuild()
    return cloud, Operators(cloud)


def test_relax_cloud_checks_its_arguments_before_it_moves_a_node():
    """Another cloud's Operators were used without a word (a prelude reported that cloud's initial max, 124.8 for
    63.4); a dict config or progress=5 gave AttributeError / TypeError, the latter after the first iteration."""
    from taichi_sph.config import RelaxConfig
    from taichi_sph.relax import relax_cloud

    cloud, ops = _pair(400)
    other, other_ops = _pair(900)
    x0 = cloud.positions()
    cfg = RelaxConfig(threshold=1.0, method="fire")
    cases = [((cloud, other_ops, cfg), {}, ValueError, "ops: the Operators of another cloud"),
             ((cloud, None, cfg), {}, TypeError, "ops: expected the cloud's Operators"),
             ((cloud.arrays, ops, cfg), {}, TypeError, "cloud: expected a Cloud"),
             ((cloud, ops, {"threshold": 1}), {}, TypeError, "config: expected a RelaxConfig"),
             ((cloud, ops, cfg), {"progress": 5}, TypeError, "progress: expected a callable"),
             ((cloud, ops, cfg), {"stiffness_iterations": 0}, ValueError, "stiffness_iterations: expected a whole"),
             ((cloud, ops, cfg), {"time_limit": float("nan")}, ValueError, "time_limit: expected a positive finite"),
             ((cloud, ops, cfg), {"track_functional": "no"}, TypeError, "track_functional: expected True or False")]
    for args, kwargs, kind, match in cases:
        with pytest.raises(kind, match=match):
            relax_cloud(*args, **kwargs)
    assert np.array_equal(cloud.positions(), x0)


def test_relax_refuses_a_moving_node_outside_the_domain_and_set_positions_undoes_a_refusal():
    """A moving node at x = -0.01 was clamped onto the box in the first iteration, a move of 0.85 dx against
    max_move 0.1; a set_positions refused by rebuild (no neighbour) left the bad position in the cloud."""
    from taichi_sph.config import RelaxConfig
    from taichi_sph.relax import relax_cloud

    cloud, ops = _pair(400)
    x = cloud.positions()
    first = int(np.flatnonzero(cloud.moving)[0])
    y = x.copy()
    y[first] = [-0.01, 0.5]
    cloud.set_positions(y)
    with pytest.raises(CloudError, match=rf"moving node {first} at \[-0.01, 0.5\] is outside the domain"):
        relax_cloud(cloud, Operators(cloud), RelaxConfig(threshold=1.0, method="fire"))
    y[first] = [-0.5, 0.5]   # far from every node
    with pytest.raises(CloudError, match="no neighbour"):
        cloud.set_positions(y)
    assert np.array_equal(cloud.positions()[first], [-0.01, 0.5])


def test_a_config_changed_after_it_was_made_is_checked():
    from pydantic import ValidationError

    from taichi_sph.config import AdvectConfig, RelaxConfig

    cfg = RelaxConfig(threshold=1.0)
    with pytest.raises(ValidationError, match="threshold"):
        cfg.threshold = -5           # ran 4280 iterations to a meaningless stagnation
    with pytest.raises(ValidationError, match="method"):
        cfg.method = "bogus"         # a bare KeyError at the relaxation
    with pytest.raises(ValidationError, match="skin"):
        RelaxConfig(skin=1e6)        # Taichi: "(1156, 6076418055594) is not a valid shape for ndarray"
    with pytest.raises(ValidationError, match="t_end"):
        AdvectConfig().t_end = -1    # "blow-up at step 1, t = -1"


def test_advection_checks_its_arguments_and_its_step_and_sample_counts():
    """Another cloud's Operators were accepted; dt 1e-9 (and a tiny stokes_every, by a loop of 1e11 additions) ran
    for hours where the scene refuses more than advect.max_steps."""
    from taichi_sph.advect.advection import Advection, _next_time
    from taichi_sph.config import AdvectConfig
    from taichi_sph.errors import BudgetError

    cloud, ops = _pair(400)
    _, other_ops = _pair(900)
    with pytest.raises(ValueError, match="ops: the Operators of another cloud"):
        Advection(cloud, other_ops, AdvectConfig(t_end=0.2))
    with pytest.raises(TypeError, match="config: expected an AdvectConfig"):
        Advection(cloud, ops, {"t_end": 1})
    x0 = cloud.positions()
    with pytest.raises(BudgetError, match=r"advect.dt: dt = 1e-09 for rk4 .* more than advect.max_steps"):
        Advection(cloud, ops, AdvectConfig(t_end=1.0, dt=1e-9)).run()
    with pytest.raises(BudgetError, match=r"advect.stokes_every: 1e-12 gives 5e\+11 samples"):
        Advection(cloud, ops, AdvectConfig(t_end=0.5, stokes_every=1e-12)).run()
    assert np.array_equal(cloud.positions(), x0)
    assert _next_time(0.3, 0.1, 0.5) == 0.3 and _next_time(0.0, 1.2, 0.5) == 1.5
    assert _next_time(0.0, 1e6, 1e-12) > 1e6   # one step, not 1e18 additions


def test_threshold_zero_stops_at_round_off():
    """FIRE with threshold 0 ran its 20000 iterations at max ~7e-14: round-off kept making "1 % gains", so the
    stagnation rule never fired. It now stops once max |grad*1| h is at descent's round-off level (1e-10 in f64)."""
    from taichi_sph.config import RelaxConfig
    from taichi_sph.relax import relax_cloud
    from taichi_sph.relax.descent import ROUNDOFF

    cloud, ops = _pair(400)
    r = relax_cloud(cloud, ops, RelaxConfig(threshold=0, method="fire", max_iterations=20000))
    assert not r.converged and r.message.startswith("round-off: max = ") and r.iterations < 5000
    assert r.final["max"] <= ROUNDOFF[True] / cloud.h


# A second hostile round of the library API (2026-12-25)

def test_stokes_stats_refuses_a_mask_that_is_not_one_flag_a_node(small):
    """An integer 0/1 mask was read as indices: mean 9.75, max 10.57 where the mask's are 6.63 and 15.73."""
    from taichi_sph.operators.gradients import stokes_stats

    cloud, ops = small
    g = ops.stokes_default("class")
    want = stokes_stats(g, cloud.moving)
    s = np.linalg.norm(g[cloud.moving], axis=1)
    assert want["mean"] == pytest.approx(s.mean(), rel=1e-14) and want["max"] == s.max()
    for bad in (cloud.moving.astype(int), cloud.moving[:5]):
        with pytest.raises(ValueError, match=r"moving: expected a boolean mask of shape \(\d+,\)"):
            stokes_stats(g, bad)
    with pytest.raises(ValueError, match="moving: the mask selects no node"):
        stokes_stats(g, np.zeros(len(g), bool))
    x = cloud.positions()   # the smooth part without a box: the positions' bounds
    assert stokes_stats(g, cloud.moving, x)["smooth"] == \
        stokes_stats(g, cloud.moving, x, np.array([x.min(axis=0), x.max(axis=0)]))["smooth"]


def test_dual_one_checks_the_array_it_writes_into(small):
    """A short ti.ndarray segfaulted (exit 139), a scalar one aborted in LLVM (134), an f32 one rounded silently."""
    import taichi as ti

    cloud, ops = small
    for out in (ti.ndarray(ti.types.vector(2, ti.f64), shape=10), ti.ndarray(ti.f64, shape=cloud.n),
                ti.ndarray(ti.types.vector(2, ti.f32), shape=cloud.n), np.zeros((cloud.n, 2))):
        with pytest.raises(ValueError, match=rf"out: expected a Taichi vector ndarray of shape \({cloud.n},\), 2 "
                                             "components, f64"):
            ops.dual_one("class", out=out)
    mine = ti.ndarray(ti.types.vector(2, ti.f64), shape=cloud.n)
    assert np.array_equal(ops.dual_one("r1", out=mine).to_numpy(), ops.stokes_default("r1"))


def test_set_positions_refuses_coincident_nodes(small):
    """Cloud(arrays) refused them; set_positions took them, and the Fatehi-Manzari matrix then held 4 NaN."""
    cloud, _ = small
    x = cloud.positions()
    m = np.flatnonzero(cloud.moving)
    y = x.copy()
    y[m[9]] = y[m[4]]
    with pytest.raises(CloudError, match=r"nodes \d+ and \d+ coincide"):
        cloud.set_positions(y)
    assert np.array_equal(cloud.positions(), x)


def test_an_advection_of_a_cloud_already_outside_its_domain_is_refused_up_front():
    """It ran and stopped at step 1 with "blow-up ... left the domain by more than 1 dx; reduce dt, use dt: auto",
    advice that could not help: the node was outside before the first step."""
    from taichi_sph.advect.advection import Advection
    from taichi_sph.config import AdvectConfig

    cloud, ops = _pair(400)
    y = cloud.positions()
    first = int(np.flatnonzero(cloud.moving)[3])
    y[first] = [1.07, 0.5]   # 1.4 dx beyond the wall, among the fixed layers
    cloud.set_positions(y)
    with pytest.raises(CloudError, match=rf"advect: moving node {first} at \[1.07, 0.5\] is more than 1 dx outside "
                                         "the domain before the advection starts"):
        Advection(cloud, Operators(cloud), AdvectConfig(t_end=0.1, gamma=0.0))


def test_the_taichi_solver_backend_before_taichi_names_the_init():
    code = textwrap.dedent("""
        import numpy as np, scipy.sparse as sp
        from taichi_sph.diffusion.solvers import solve
        a = sp.diags([-np.ones(99), 2.5 * np.ones(100), -np.ones(99)], [-1, 0, 1]).tocsr()
        try:
            solve(a, np.ones(100), "cg", symmetric=True, backend="taichi")
        except RuntimeError as exc:
            print(exc)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "Taichi is not initialised: call taichi_sph.runtime.init" in out.stdout, out.stdout + out.stderr


def test_the_prelude_s_message_names_the_cap_the_caller_gave():
    from taichi_sph.config import RelaxConfig
    from taichi_sph.relax import relax_cloud

    cloud, ops = _pair(400)
    res = relax_cloud(cloud, ops, RelaxConfig(gradient="r1", prelude="class", threshold=1e-6, max_iterations=7,
                                              method="fire"))
    assert res.iterations == 7 and not res.converged
    assert res.message.startswith("max_iterations (7) reached"), res.message


def test_a_negative_seed_and_h_factor_are_named():
    with pytest.raises(CloudError, match=r"runtime.seed: expected a whole number >= 0 .* got -1"):
        make_cloud("halton", 2, 100, [[0, 0], [1, 1]], seed=-1)
    with pytest.raises(CloudError, match=r"kernel.h_factor: expected a positive smoothing length, got -1"):
        Cloud(make_cloud("halton", 2, 100, [[0, 0], [1, 1]]), h_factor=-1)


@pytest.mark.parametrize("make", [
    lambda C: C.RelaxConfig(max_iterations=True), lambda C: C.RelaxConfig(max_iterations="100"),
    lambda C: C.RelaxConfig(threshold=True), lambda C: C.RelaxConfig(threshold="0.5"),
    lambda C: C.RelaxConfig(step=True), lambda C: C.CloudConfig(boundary_layers=True),
    lambda C: C.AdvectConfig(t_end="2"), lambda C: setattr(C.RelaxConfig(), "max_iterations", False),
])
def test_python_configs_refuse_booleans_and_strings_as_a_scene_does(make):
    """config.py said "2500.5 and true are refused", and docs/bad_input.md "a boolean is not a number, a quoted '5'
    is not an integer": true of scene files only. From Python, RelaxConfig(max_iterations=True) was 1, "100" 100,
    threshold=True 1.0 (a hostile user's find, 2026-12-25)."""
    from pydantic import ValidationError

    import taichi_sph.config as C

    with pytest.raises(ValidationError):
        make(C)


def test_python_configs_take_numpy_scalars_and_tuples():
    import taichi_sph.config as C

    cfg = C.RelaxConfig(max_iterations=np.int64(5), threshold=np.float32(0.5))
    assert cfg.max_iterations == 5 and type(cfg.max_iterations) is int and cfg.threshold == 0.5
    cfg.max_iterations = np.int64(7)
    assert type(cfg.max_iterations) is int
    assert C.AdvectConfig(average_window=(0.2, 0.8)).average_window == [0.2, 0.8]
    assert C.RelaxConfig(threshold=1, max_iterations=1e3).max_iterations == 1000


def test_relax_cloud_refuses_a_cloud_without_fixed_nodes():
    """A hostile user's find: make_cloud(layers=0) relaxed for 2077 (class) and 2928 (r1) iterations before
    "stagnated", with no hint that the walls were missing; a scene's run refuses such a cloud at its start."""
    from taichi_sph.config import RelaxConfig
    from taichi_sph.relax import relax_cloud

    cloud = Cloud(make_cloud("halton", 2, 400, [[0, 0], [1, 1]], layers=0, seed=0))
    cloud.rebuild()
    x = cloud.positions()
    with pytest.raises(CloudError, match="cloud: no fixed nodes .* relax cannot run"):
        relax_cloud(cloud, Operators(cloud), RelaxConfig(threshold=1.0, method="fire"))
    assert np.array_equal(cloud.positions(), x)


def test_a_thin_box_for_a_non_lattice_cloud_and_too_many_3d_cells_are_refused():
    """A hostile user's finds (3D round, 2026-12-25): a Halton plate 0.2 x 0.2 x 0.001 of 80 nodes ran, its fixed
    nodes 7.8 times too heavy (V = dx^3 against lattice cells 0.008 x 0.008 x 0.001) and the class mean 28, where
    the same plate as a mesh is refused as too thin; Cloud(3D, cells_per_radius=4) compiled for more than 500 s."""
    box = [[0, 0, 0], [0.2, 0.2, 0.001]]
    with pytest.raises(CloudError, match=r"cloud.domain: the box is too thin for cloud.n = 80 in a halton cloud: its "
                                         r"smallest side 0.001 is less than the node spacing dx = 0.00794"):
        make_cloud("halton", 3, 80, box)
    assert make_cloud("cartesian", 3, 80, box).n_interior > 0   # a lattice one cell across
    with pytest.raises(CloudError, match=r"cells_per_radius: 4 in 3D unrolls 81 cell rows"):
        Cloud(make_cloud("halton", 3, 200, [[0, 0, 0], [1, 1, 1]]), cells_per_radius=4)


def test_python_velocity_fields_are_known_without_taichi_as_the_registry_says():
    """validate checks a field's dimension from config.VELOCITY_DIMS (no Taichi); it must be the registry's."""
    from taichi_sph.advect.velocity import FIELDS
    from taichi_sph.config import VELOCITY_DIMS

    assert VELOCITY_DIMS == {name: f.dims for name, f in FIELDS.items()}
