"""Advection with the ALE correction (paper eq. 22-24): reversibility, order, stiffness, checks, outputs."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
import taichi as ti

from taichi_sph.advect import tableaux as itg
from taichi_sph import reference as ref
from taichi_sph.advect import velocity as vel
from taichi_sph.advect.advection import RHO_MARGIN, Advection
from taichi_sph.config import AdvectConfig
from taichi_sph.core.cloud import Cloud
from taichi_sph.errors import RunError, StabilityError
from taichi_sph.core.layouts import make_cloud
from taichi_sph.operators.gradients import Operators


def lattice(n=100, layout="cartesian", dim=2, layers=2, seed=0):
    arrays = make_cloud(layout, dim, n, [[0.0] * dim, [1.0] * dim], layers=layers, seed=seed)
    cloud = Cloud(arrays)
    cloud.rebuild()
    return cloud, Operators(cloud)


def settings(**kw):
    """The advect section from flat keys (velocity, amplitude and reverse_at go into its velocity section)."""
    velocity = {key: kw.pop(key) for key in ("amplitude", "reverse_at") if key in kw}
    if "velocity" in kw:
        velocity["name"] = kw.pop("velocity")
    return AdvectConfig(velocity=velocity, **kw)


def advect(cloud, ops, **kw):
    adv = Advection(cloud, ops, settings(**kw))
    return adv, adv.run()


# ---------------------------------------------------------------- coefficients


def test_stability_boundaries_match_the_stability_polynomials():
    # BETA is stored (computing it at import is slow); recompute it from the tableaux: rk4 2.7853, dopri5 3.3066
    for name, tab in itg.TABLEAUX.items():
        assert itg.real_stability_boundary(tab) == pytest.approx(itg.BETA[name], abs=2e-6)


@pytest.mark.parametrize("s", [2, 3, 7, 40])
def test_rkc_is_second_order_and_stable_on_its_interval(s):
    co = itg.rkc_coefficients(s)

    def amplification(z):
        y = [1.0, 1.0 + co.mu_t[1] * z]
        for j in range(2, s + 1):
            y.append((1 - co.mu[j] - co.nu[j]) + co.mu[j] * y[-1] + co.nu[j] * y[-2]
                     + co.mu_t[j] * z * y[-1] + co.gamma_t[j] * z)
        return y[-1]

    # second order: R(z) - e^z = O(z^3), so halving z divides the defect by 8 (7.5-8.5 allows the z^4 term)
    d1, d2 = abs(amplification(1e-2) - math.exp(1e-2)), abs(amplification(5e-3) - math.exp(5e-3))
    assert 7.5 < d1 / d2 < 8.5
    ys = np.linspace(0.0, co.beta, 4001)
    assert max(abs(amplification(-y)) for y in ys) <= 1 + 1e-9
    assert co.beta == pytest.approx(0.653 * s * s, rel=0.25)   # ~0.65 s^2 (s = 2: 1.96)


# ---------------------------------------------------------------- velocity fields


@ti.kernel
def _eval_field(x: ti.types.ndarray(), out: ti.types.ndarray(), p: ti.types.ndarray(), field: ti.template()):
    for i in range(x.shape[0]):
        out[i] = field(x[i], 0.0, ti.Vector([p[a] for a in ti.static(range(vel.N_PARAMS))]))


def _field_values(name, pts):
    dim = pts.shape[1]
    x = ti.ndarray(ti.types.vector(dim, ti.f64), shape=len(pts))
    x.from_numpy(pts)
    out = ti.ndarray(ti.types.vector(dim, ti.f64), shape=len(pts))
    p = ti.ndarray(ti.f64, shape=vel.N_PARAMS)
    p.from_numpy(np.array([1.3] + [0] * (vel.N_PARAMS - 1), float))
    _eval_field(x, out, p, vel.get(name, dim).func)
    return out.to_numpy()


@pytest.mark.parametrize("name,dim", [("taylor_green", 2), ("taylor_green_3d", 3), ("deformation_3d", 3)])
def test_fields_are_divergence_free_with_zero_normal_velocity_on_the_walls(name, dim):
    rng = np.random.default_rng(1)
    pts = rng.random((200, dim))
    eps = 1e-5
    div = np.zeros(len(pts))
    for a in range(dim):
        e = np.zeros(dim)
        e[a] = eps
        div += (_field_values(name, pts + e)[:, a] - _field_values(name, pts - e)[:, a]) / (2 * eps)
    # central differences: error ~ eps^2 |v'''| ~ 1e-10 * pi^3 * 8: far below 1e-6
    assert np.abs(div).max() < 1e-6
    for a in range(dim):
        for wall in (0.0, 1.0):
            q = pts.copy()
            q[:, a] = wall
            assert np.abs(_field_values(name, q)[:, a]).max() < 1e-12
    speed = np.linalg.norm(_field_values(name, rng.random((2000, dim))), axis=1).max()
    assert speed <= vel.get(name, dim).max_speed(1.3) + 1e-12


def test_solid_rotation_in_3d_is_tangent_to_the_sphere():
    # about the z axis through c: v . (x - c) = 0 on every sphere about c, speed U at the radius R of the axis
    c, radius = np.array([0.5, 0.4, 0.6]), 0.3
    rng = np.random.default_rng(2)
    n = rng.normal(size=(500, 3))
    on_sphere = c + radius * n / np.linalg.norm(n, axis=1, keepdims=True)
    x = ti.ndarray(ti.types.vector(3, ti.f64), shape=len(on_sphere))
    x.from_numpy(on_sphere)
    out = ti.ndarray(ti.types.vector(3, ti.f64), shape=len(on_sphere))
    p = ti.ndarray(ti.f64, shape=vel.N_PARAMS)
    p.from_numpy(np.concatenate([[1.3], vel.field_params(SimpleNamespace(centre=list(c), radius=radius),
                                                         np.array([np.zeros(3), np.ones(3)]))]))
    field = vel.get("solid_rotation", 3)
    _eval_field(x, out, p, field.func)
    v = out.to_numpy()
    assert np.abs(np.einsum("nk,nk->n", v, on_sphere - c)).max() < 1e-14   # no normal component on the sphere
    assert np.abs(v[:, 2]).max() == 0.0
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.3 / radius * np.linalg.norm((on_sphere - c)[:, :2], axis=1),
                               rtol=1e-12)
    assert np.linalg.norm(v, axis=1).max() <= field.max_speed(1.3) + 1e-12


def test_registry_takes_a_new_field_in_a_few_lines():
    @vel.register("test_uniform_shear", dims=(2,), max_speed=lambda u: abs(u))
    @ti.func
    def shear(x, t, p):
        return p[0] * ti.Vector([x[1] - 0.5, 0.0])

    try:
        cloud, ops = lattice(100)
        x0 = cloud.positions()
        _, res = advect(cloud, ops, velocity="test_uniform_shear", amplitude=0.5, reverse_at=None, t_end=0.2,
                        dt=0.05, stokes_every=0.1)
        # u = 0.5 (y - 1/2) is constant along each trajectory: x(t) = x0 + 0.5 (y0 - 1/2) t exactly (RK4 is exact)
        mov = cloud.moving
        expect = x0.copy()
        expect[mov, 0] += 0.5 * (x0[mov, 1] - 0.5) * 0.2
        assert np.abs(cloud.positions() - expect).max() < 1e-13
        with pytest.raises(ValueError, match="dim"):
            vel.get("test_uniform_shear", 3)
    finally:
        vel.FIELDS.pop("test_uniform_shear", None)


# ---------------------------------------------------------------- gamma = 0: Lagrangian motion


def test_rk4_forward_then_reversed_returns_every_node_to_its_start():
    cloud, ops = lattice(400)
    x0 = cloud.positions()
    _, res = advect(cloud, ops, t_end=2.0, reverse_at=1.0, dt=0.01, stokes_every=0.5)
    # RK4's global error at dt = 0.01 over t = 2 is ~1e-10 here (order test below); the backward run retraces
    # the forward one up to that error, so 1e-6 dx leaves four orders of margin yet fails for a step that
    # straddles the reversal (first order there: ~1e-4 dx) or a wrong sign
    assert res.return_error < 1e-6 * cloud.dx
    assert np.abs(cloud.positions() - x0).max() < 1e-6 * cloud.dx
    assert res.steps == 200 and res.t_end == 2.0
    # the motion was real: mid-way the cloud was far from its start, and the Stokes default rose from ~0
    assert max(row[1] for row in res.series["class"]) > 1.0
    assert res.series["class"][0][1] < 1e-10 and res.series["class"][-1][1] < 1e-4


@pytest.mark.parametrize("integrator", ["dopri5", "rkc"])
def test_adaptive_integrators_land_on_the_reversal(integrator):
    # the reversal at t = 0.37 falls inside a step unless the integrator lands on it; stepping across it
    # leaves an O(dt) error in the return (~1e-3 dx here), far above the tolerance-level error
    cloud, ops = lattice(100)
    _, res = advect(cloud, ops, t_end=0.74, reverse_at=0.37, integrator=integrator, tol=1e-7, stokes_every=0.37)
    assert res.return_error < 2e-5 * cloud.dx
    assert res.t_end == 0.74


def test_rk4_converges_at_order_four():
    errors = []
    cloud, ops = lattice(100)
    x_start = cloud.positions()
    finals = {}
    for dt in (0.1, 0.05, 0.025, 0.003125):
        cloud.set_positions(x_start)
        advect(cloud, ops, t_end=1.0, reverse_at=None, dt=dt, stokes_every=1.0)
        finals[dt] = cloud.positions()
    for dt in (0.1, 0.05, 0.025):
        errors.append(np.abs(finals[dt] - finals[0.003125]).max())
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    # order 4: each halving divides the error by 2^4 = 16 (measured 15.5, 15.7); 13-19 allows the next term
    # of the expansion, while order 3 or 5 (8, 32) fails
    assert all(13 < r < 19 for r in ratios), ratios


def test_rk4_order_four_with_the_ale_term():
    # gamma > 0: every stage rebuilds the neighbours and evaluates grad*1; the right-hand side is smooth
    # enough (Wendland C2: pairs enter the support with zero force and zero slope) for order 4
    cloud, ops = lattice(100, layout="halton")
    x_start = cloud.positions()
    finals = {}
    for dt in (0.02, 0.01, 0.005, 0.000625):
        cloud.set_positions(x_start)
        advect(cloud, ops, t_end=0.2, reverse_at=None, dt=dt, gamma=0.01, stokes_every=1.0)
        finals[dt] = cloud.positions()
    e = [np.abs(finals[dt] - finals[0.000625]).max() for dt in (0.02, 0.01, 0.005)]
    ratios = [e[0] / e[1], e[1] / e[2]]
    # measured 18.8, 14.8 (the neighbour changes perturb the asymptotic regime); orders 3 and 5 give 8 and 32
    assert all(11 < r < 22 for r in ratios), ratios


# ---------------------------------------------------------------- the ALE term


def test_ale_lowers_the_time_averaged_stokes_default():
    cloud, ops = lattice(144)
    x_start = cloud.positions()
    levels = {}
    for gamma in (0.0, 0.03):
        cloud.set_positions(x_start)
        _, res = advect(cloud, ops, t_end=3.0, reverse_at=None, gamma=gamma, stokes_every=0.1)
        s = np.array(res.series["class"])
        window = (s[:, 0] >= 0.3) & (s[:, 0] <= 2.7)
        levels[gamma] = s[window, 1].mean()
    # gamma = 0: the advected 144-node lattice averages 4.3 over this window; gamma = 0.03 keeps it at 0.9
    # (paper figures 16-17: several times lower); a factor 2 leaves margin on both sides
    assert levels[0.03] < 0.5 * levels[0.0], levels


def test_spectral_radius_matches_the_dense_jacobian():
    cloud, ops = lattice(64, layout="halton")
    gamma = 0.1
    adv = Advection(cloud, ops, settings(gamma=gamma, velocity="rotation", amplitude=0.0))
    rho = adv.spectral_radius(60)
    x, mov = cloud.positions(), np.flatnonzero(cloud.moving)
    vol = cloud.arrays.volume

    def f(y):
        return -gamma * ref.dual_one(ref.Pairs(y, vol, "wendland_c2", cloud.h), "class")[mov].ravel()

    eps = 1e-6 * cloud.dx
    jac = np.zeros((2 * len(mov), 2 * len(mov)))
    for col, (i, a) in enumerate((i, a) for i in mov for a in range(2)):
        xp, xm = x.copy(), x.copy()
        xp[i, a] += eps
        xm[i, a] -= eps
        jac[:, col] = (f(xp) - f(xm)) / (2 * eps)
    exact = np.abs(np.linalg.eigvals(jac)).max()
    # 60 power iterations on this small spectrum converge to ~1% (they approach from below)
    assert rho == pytest.approx(exact, rel=0.03)
    assert np.abs(cloud.positions() - x).max() == 0.0   # the estimate leaves the cloud as it was


def test_lattice_spectral_radius_is_about_three_gamma_over_h2():
    cloud, ops = lattice(400)
    adv = Advection(cloud, ops, settings(gamma=0.2))
    rho = adv.spectral_radius(40)
    # Hessian of eq. 19 on the h = 1.2 dx lattice: 2.98 gamma/h^2 (dense check on 144 nodes); + pi U from v
    assert 2.85 < rho * cloud.h**2 / 0.2 < 3.1


def test_fixed_step_beyond_the_bound_is_refused_before_the_run():
    cloud, ops = lattice(144)
    x0 = cloud.positions()
    adv = Advection(cloud, ops, settings(gamma=1.0, dt=0.02, t_end=1.0))
    with pytest.raises(StabilityError) as info:
        adv.make_plan()
    bound = itg.BETA["rk4"] / (RHO_MARGIN * adv.rho)
    assert f"{bound:.4g}" in str(info.value) and "rk4" in str(info.value)
    assert np.array_equal(cloud.positions(), x0)   # nothing moved
    # the same step is fine for the stabilised integrator, and auto picks a step below the bound
    assert Advection(cloud, ops, settings(gamma=1.0, dt=0.02, integrator="rkc")).make_plan().fixed_step
    plan = Advection(cloud, ops, settings(gamma=1.0)).make_plan()
    assert plan.dt <= bound


def test_stiff_integrator_stays_bounded_where_rk4_blows_up():
    # gamma = 1 on 144 nodes: rho ~ 300, RK4 stable for dt < 2.785/rho ~ 0.009; dt = 0.02 is below the
    # CFL step (0.025) but twice the RK4 bound
    cloud, ops = lattice(144)
    x0 = cloud.positions()
    with pytest.raises(RunError, match=r"step \d+, t = .*node \d+"):
        advect(cloud, ops, gamma=1.0, dt=0.02, t_end=2.0, reverse_at=None, stability_check=False)
    cloud.set_positions(x0)
    _, res = advect(cloud, ops, gamma=1.0, dt=0.02, t_end=2.0, reverse_at=None, integrator="rkc")
    assert res.steps == 100 and res.stages_max >= 4       # dt rho ~ 6: RKC took more stages than 2
    x = cloud.positions()
    assert np.all(np.isfinite(x))
    inside = (x[cloud.moving] >= 0) & (x[cloud.moving] <= 1)
    assert inside.all()
    means = np.array(res.series["class"])[:, 1]
    # measured max 0.10; gamma = 0 averages 4.3 on this cloud by t = 3, and an RK4-like blow-up saturates far above
    assert np.all(np.isfinite(means)) and means.max() < 1.0


def test_saturated_instability_is_caught_by_the_spectral_monitor():
    # dt = 1.2 x the RK4 bound: the unstable mode grows, then saturates (the kernel gradient is bounded), so no
    # node escapes and nothing overflows; the warm-started power iteration every 100 steps proves dt rho > 2.785
    cloud, ops = lattice(400)
    with pytest.raises(RunError, match=r"unstable step at step 100, t = .*node \d+.*exceeds rk4's stability"):
        advect(cloud, ops, gamma=0.1, dt=0.04, t_end=10.0, reverse_at=None, stability_check=False, stokes_every=1.0)


def test_a_node_pushed_past_a_wall_meets_the_wall_velocity():
    # below the wall y = 0 and right of x = 1/2, Taylor-Green carries a node further down (the mirror cell):
    # unclamped, a node that the ALE term pushed 0.3 dx past the wall leaves through the fixed layers. The
    # field is evaluated at the position clamped to the box, so the node only feels the ALE repulsion of the
    # fixed layer and comes back
    cloud, ops = lattice(144)
    x = cloud.positions()
    mov = np.flatnonzero(cloud.moving)
    i = mov[np.argmin(np.abs(x[mov, 0] - 0.8) + np.abs(x[mov, 1]))]   # the moving node nearest (0.8, 0)
    x[i, 1] = -0.3 * cloud.dx
    cloud.set_positions(x)
    advect(cloud, ops, gamma=0.01, t_end=1.0, reverse_at=None, stokes_every=0.5)
    assert cloud.positions()[i, 1] > -0.3 * cloud.dx


@pytest.mark.parametrize("gradient", ["class", "r0", "r1"])
def test_ale_term_alone_relaxes_a_halton_cloud_for_every_gradient(gradient):
    # amplitude 0: dx/dt = -gamma grad*1, the paper's relaxation as an ODE (a descent on eq. 19 for class/r0,
    # a pseudo-gradient flow for r1); over t = 1 with gamma/h^2 = 2.8 the mean defect of the 400-node Halton
    # cloud (class 5.4, r0 10.8, r1 12.5) falls to 0.33-0.40 (measured); a factor 5 leaves margin
    cloud, ops = lattice(400, layout="halton")
    _, res = advect(cloud, ops, velocity="taylor_green", amplitude=0.0, gamma=0.01, gradient=gradient, t_end=1.0,
                    reverse_at=None, integrator="rkc", tol=1e-3, stokes_every=0.5)
    s = np.array(res.series[gradient])
    assert s[-1, 1] < 0.2 * s[0, 1], s[:, 1]
    assert res.stages_max >= 2 and np.array_equal(cloud.positions()[cloud.arrays.fixed],
                                                  cloud.arrays.x[cloud.arrays.fixed])


def test_fixed_nodes_never_move():
    for integrator in ("rk4", "dopri5", "rkc"):
        cloud, ops = lattice(100, layout="halton")
        x0 = cloud.positions()
        _, res = advect(cloud, ops, gamma=0.05, t_end=0.5, reverse_at=0.25, integrator=integrator, tol=1e-4)
        x = cloud.positions()
        fixed = cloud.arrays.fixed
        assert np.array_equal(x[fixed], x0[fixed]), integrator
        assert np.abs(x[~fixed] - x0[~fixed]).max() > 1e-3   # the moving ones did move


def test_three_dimensional_advection_with_ale():
    cloud, ops = lattice(216, dim=3)
    x0 = cloud.positions()
    _, res = advect(cloud, ops, velocity="taylor_green_3d", gamma=0.02, t_end=0.3, reverse_at=0.15,
                    integrator="dopri5", tol=1e-5, stokes_every=0.1)
    x = cloud.positions()
    assert np.array_equal(x[cloud.arrays.fixed], x0[cloud.arrays.fixed])
    assert np.all(np.isfinite(x)) and res.return_error < 0.5 * cloud.dx


# ---------------------------------------------------------------- the stage (scene -> files)


def _scene(tmp_path, advect, outputs, n=100, name="adv"):
    import yaml

    data = {"name": name, "dim": 2, "runtime": {"arch": "cpu", "precision": "f64"},
            "cloud": {"layout": "cartesian", "n": n, "boundary_layers": 2}, "advect": advect, "outputs": outputs}
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_stage_writes_metrics_frames_gif_and_plot(tmp_path):
    import json

    import imageio.v3 as iio

    from taichi_sph.app.cli import main

    advect = {"velocity": {"name": "taylor_green", "reverse_at": 0.5}, "t_end": 1.0, "gamma": 0.02,
              "frames_every": 0.25, "stokes_every": 0.1, "reference": {"dt": 0.005}}
    path = _scene(tmp_path, advect, {"image": True, "plots": True, "frames": True, "gif": True})
    out = tmp_path / "run"
    assert main(["run", str(path), "--out", str(out), "--quiet"]) == 0
    m = json.loads((out / "metrics.json").read_text())["advect"]
    for key in ("integrator", "gamma", "gradient", "dt", "steps", "gradient_evaluations", "t_end", "return_error",
                "stokes_time_average", "stokes_series", "position_error"):
        assert key in m, key
    assert m["t_end"] == 1.0 and m["steps"] > 0 and m["gradient_evaluations"] >= 4 * m["steps"]
    series = np.array(m["stokes_series"])
    assert series.shape[1] == 3 and np.all(np.isfinite(series)) and series[0, 0] == 0.0 and series[-1, 0] == 1.0
    # the average over [0.1, 0.9] t_end lies between the extremes of the sampled curve there
    inside = series[(series[:, 0] >= 0.1) & (series[:, 0] <= 0.9), 1]
    assert inside.min() <= m["stokes_time_average"] <= inside.max()
    # position error against the dt = 0.005 reference: RK4 at the auto step (dt ~ 0.03) is accurate to << dx
    assert 0 < m["position_error"] < 0.01 * (1.0 / 10)
    frames = sorted((out / "frames").glob("frame_*.png"))
    assert len(frames) == 5   # t = 0, 0.25, 0.5, 0.75, 1
    for f in (frames[0], frames[-1]):
        img = iio.imread(f)
        assert img.ndim == 3 and len(np.unique(img.reshape(-1, img.shape[-1]), axis=0)) > 10
    gif = iio.imread(out / "advect.gif")
    assert gif.ndim == 4 and gif.shape[0] == 5 and len(np.unique(gif[-1].reshape(-1, gif.shape[-1]), axis=0)) > 10
    assert (out / "plots" / "stokes_vs_time.png").is_file() and (out / "advect.png").is_file()


def test_stage_refuses_a_step_beyond_the_bound_with_exit_2(tmp_path, capsys):
    from taichi_sph.app.cli import main

    path = _scene(tmp_path, {"gamma": 1.0, "dt": 0.05, "t_end": 1.0}, {"image": False, "plots": False})
    assert main(["run", str(path), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "advect.dt" in err and "stability bound" in err
    assert not (tmp_path / "o").exists()


def test_stage_blow_up_fails_with_a_message_and_no_nan(tmp_path, capsys):
    import json

    from taichi_sph.app.cli import main

    advect = {"gamma": 1.0, "dt": 0.05, "t_end": 1.0, "stability_check": False, "velocity": {"reverse_at": None}}
    path = _scene(tmp_path, advect, {"image": True, "plots": False, "frames": True}, n=144)
    assert main(["run", str(path), "--out", str(tmp_path / "o"), "--quiet"]) == 1
    assert "blow-up at step" in capsys.readouterr().err
    staged = tmp_path / "o.staging" / "metrics.json"
    text = staged.read_text()
    assert json.loads(text)["status"] == "failed" and "NaN" not in text and "Infinity" not in text
    assert not (tmp_path / "o").exists()


def test_gamma_sweep_study_fits_exponents_and_plots(tmp_path):
    import json

    import yaml

    from taichi_sph.app.cli import main

    data = yaml.safe_load(open("scenes/gamma_sweep.yaml"))
    data["advect"].update({"t_end": 1.0, "velocity": {"name": "taylor_green", "reverse_at": 0.5},
                           "stokes_every": 0.1, "tol": 1e-2})
    data["sweep"] = {"advect.gamma": [0.1, 0.01, 0.0], "cloud.n": [64, 144]}
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(data))
    out = tmp_path / "run"
    assert main(["run", str(path), "--out", str(out), "--quiet"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert len(m["runs"]) == 6 and all(r["status"] == "ok" for r in m["runs"])
    fits = m["study"]["fits"]
    # the ALE term lowers the defect more the larger gamma: a < 0, and gamma * s grows slower than gamma
    assert fits["stokes"]["a_gamma"] < 0 and fits["stokes"]["points"] == 4
    assert fits["ale_speed"]["a_gamma"] == pytest.approx(fits["stokes"]["a_gamma"] + 1, abs=1e-9)
    assert "stokes_r1" in fits
    names = {f["what"] for f in m["fits"]}
    assert {"stokes_gamma_h", "ale_speed_gamma_h", "r1_stokes_gamma_h", "stokes_h", "stokes_gamma"} <= names
    for fig in ("fig18_stokes_vs_h.png", "fig19_r1_stokes_vs_h.png", "fig20_stokes_vs_gamma.png"):
        assert (out / "plots" / fig).is_file()
    assert "gamma sweep" in (out / "report.md").read_text()


@pytest.mark.slow
def test_taylor_green_2500_nodes_full_horizon():
    # figures 10 and 15: t = 0 -> 100, reversed at 50, gamma = 0. An independent NumPy integration (RK4,
    # dt = 0.01) gave a return error ~2e-7 and a mean Stokes default averaging ~27; here dt = 0.005 (RK4
    # error ~16x smaller than at 0.01): return within 1e-6 dx, plateau 27.8 (measured; 25-31 allows the
    # averaging window and sampling)
    cloud, ops = lattice(2500)
    _, res = advect(cloud, ops, t_end=100.0, reverse_at=50.0, dt=0.005, stokes_every=0.5)
    assert res.return_error < 1e-6 * cloud.dx
    s = np.array(res.series["class"])
    window = (s[:, 0] >= 10) & (s[:, 0] <= 90)
    assert 25 < s[window, 1].mean() < 31
    # time-reversal symmetry of the curve about t = 50 (figure 15): samples at t and 100 - t agree
    mid = len(s) // 2
    assert np.allclose(s[1:mid, 1], s[-2:mid:-1, 1], rtol=1e-3)


def test_stage_without_reversal_writes_its_image(tmp_path):
    from taichi_sph.app.cli import main

    path = _scene(tmp_path, {"t_end": 0.2, "velocity": {"reverse_at": None}, "stokes_every": 0.1},
                  {"image": True, "plots": False})
    assert main(["run", str(path), "--out", str(tmp_path / "o"), "--quiet"]) == 0
    assert (tmp_path / "o" / "advect.png").is_file()


def test_stage_refuses_an_unknown_velocity_field_with_exit_2(tmp_path, capsys):
    from taichi_sph.app.cli import main

    path = _scene(tmp_path, {"t_end": 0.1, "velocity": {"name": "nope"}}, {"image": False, "plots": False})
    assert main(["run", str(path), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "advect.velocity.name" in err and "taylor_green" in err


@pytest.mark.parametrize("integrator", ["rk4", "rkc", "dopri5"])
def test_a_still_field_leaves_every_node_where_it_was(tmp_path, integrator):
    """A hostile user's find: `velocity: {amplitude: 0}` (gamma 0) failed mid-run with a ZeroDivisionError (rho = 0
    made the stability bound 1/0). With no velocity nothing moves (bit for bit but for rkc's round-off), and the CFL
    step and the stability bound are recorded as no bound (None)."""
    import json

    import yaml

    from taichi_sph.app.cli import main

    scene = tmp_path / "still.yaml"
    scene.write_text(yaml.safe_dump({"name": "still", "runtime": {"arch": "cpu", "precision": "f64"},
                                     "cloud": {"n": 400}, "outputs": {"image": False, "vtk": True},
                                     "advect": {"velocity": {"amplitude": 0}, "t_end": 0.5,
                                                "integrator": integrator}}))
    assert main(["run", str(scene), "--out", str(tmp_path / "o"), "--quiet"]) == 0
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())["advect"]
    assert m["dt_cfl"] is None and m["dt_stable"] is None and m["steps"] >= 1
    # rk4 and dopri5 add dt * 0; rkc's stages are affine combinations of earlier ones: round-off only
    assert m["return_error"] == 0.0 if integrator != "rkc" else m["return_error"] < 1e-12


def test_cloud_vtu_after_advection_at_gamma_0_holds_the_reported_gradient(tmp_path):
    """A hostile user's find: at gamma = 0 metrics.json reports the class series (advect.gradient), but cloud.vtu
    had only the stokes_gradients' fields."""
    import meshio
    import yaml

    from taichi_sph.app.cli import main

    scene = tmp_path / "tg.yaml"
    scene.write_text(yaml.safe_dump({"name": "tg", "cloud": {"layout": "cartesian", "n": 400},
                                     "advect": {"velocity": {"name": "taylor_green"}, "t_end": 0.1, "gamma": 0.0,
                                                "stokes_gradients": ["r1"]},
                                     "outputs": {"image": False, "vtk": True}}))
    assert main(["run", str(scene), "--out", str(tmp_path / "o"), "--quiet"]) == 0
    data = meshio.read(tmp_path / "o" / "cloud.vtu").point_data
    assert {"stokes_class", "stokes_r1"} <= set(data) and np.all(np.isfinite(data["stokes_class"]))


def test_the_stability_refusal_at_gamma_0_names_the_velocity_field(tmp_path, capsys):
    """A hostile user's find: at gamma 0 the refusal printed rho h^2 / 1e-300 gamma/h^2, a number of 300 digits."""
    import yaml

    from taichi_sph.app.cli import main

    scene = tmp_path / "s.yaml"
    scene.write_text(yaml.safe_dump({"name": "s", "cloud": {"layout": "cartesian", "n": 400},
                                     "advect": {"velocity": {"name": "taylor_green", "reverse_at": 1.0},
                                                "t_end": 2.0, "gamma": 0.0, "dt": 1.0},
                                     "outputs": {"image": False}}))
    assert main(["run", str(scene), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "(the velocity field: gamma 0) was estimated" in err and "gamma/h^2" not in err and len(err) < 600


def test_a_reversal_never_met_and_a_gif_without_frames_are_said(tmp_path, capsys):
    """A hostile user's finds: `reverse_at` at or after t_end ran with no reversal and no word (return_error is then
    a displacement), and `gif: true` with `frames_every: 0` wrote no GIF without a word."""
    import yaml

    from taichi_sph.app.cli import main

    scene = tmp_path / "s.yaml"
    scene.write_text(yaml.safe_dump({"name": "s", "cloud": {"layout": "cartesian", "n": 400},
                                     "advect": {"velocity": {"name": "taylor_green", "reverse_at": 5.0},
                                                "t_end": 0.1, "frames_every": 0.0},
                                     "outputs": {"image": False, "gif": True}}))
    assert main(["run", str(scene), "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    assert "warning: advect.velocity.reverse_at 5 is at or after t_end 0.1: the field is never reversed" in err
    assert "warning: outputs.gif is on but advect.frames_every is 0 (no frames): no advect.gif is written" in err
    assert not (tmp_path / "o" / "advect.gif").exists()
    # outputs.frames alone was silent (a hostile user's find, 2026-12-25)
    data = yaml.safe_load(scene.read_text())
    data["outputs"] = {"image": False, "frames": True}
    scene.write_text(yaml.safe_dump(data))
    assert main(["run", str(scene), "--out", str(tmp_path / "f")]) == 0
    err = capsys.readouterr().err
    assert "warning: outputs.frames is on but advect.frames_every is 0 (no frames): no frames/ is written" in err
    assert not (tmp_path / "f" / "frames").exists()


@pytest.mark.parametrize("t_end, dt, want", [(0.001, 0.015, 0.001), (0.1, 0.03, 0.025)])
def test_stage_reports_the_step_taken(tmp_path, t_end, dt, want):
    """metrics.json's dt is the fixed step taken: t_end / ceil(t_end / dt), not the planned dt (a run shorter
    than one step reported the step it never took)."""
    import json

    from taichi_sph.app.cli import main

    advect = {"velocity": {"name": "taylor_green"}, "t_end": t_end, "dt": dt, "gamma": 0.0}
    path = _scene(tmp_path, advect, {"image": False, "plots": False, "frames": False, "gif": False})
    out = tmp_path / "run"
    assert main(["run", str(path), "--out", str(out), "--quiet"]) == 0
    m = json.loads((out / "metrics.json").read_text())["advect"]
    assert m["dt_fixed"] and m["steps"] == round(t_end / want)
    assert m["dt"] == pytest.approx(want, rel=1e-12)


def _gamma_study(tmp_path, sweep, **advect):
    import json

    import yaml

    from taichi_sph.app.cli import main

    data = yaml.safe_load(open("scenes/gamma_sweep.yaml"))
    data["advect"].update({"t_end": 0.4, "velocity": {"name": "taylor_green", "reverse_at": 0.2},
                           "stokes_every": 0.1, "tol": 1e-2, "stokes_gradients": [], **advect})
    data["sweep"] = sweep
    data["fits"] = []
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(data))
    out = tmp_path / "run"
    rc = main(["run", str(path), "--out", str(out), "--quiet"])
    return rc, (json.loads((out / "metrics.json").read_text()) if rc == 0 else None), out


def test_gamma_study_without_a_positive_gamma_draws_what_it_can(tmp_path):
    """A hostile user's find: every gamma 0 left figure 20 with no point, and its log axis stopped the sweep after
    its runs (exit 1, nothing committed). Now figure 18 is drawn, figure 20 is said not drawn, and the label is the
    ALE gradient's (r0 here), where every label said class."""
    rc, m, out = _gamma_study(tmp_path, {"advect.gamma": [0.0], "cloud.n": [64, 144]}, gradient="r0")
    assert rc == 0
    assert (out / "plots" / "fig18_stokes_vs_h.png").is_file()
    assert not (out / "plots" / "fig20_stokes_vs_gamma.png").exists()
    assert m["study"]["not_drawn"] == ["fig20_stokes_vs_gamma.png (no run with gamma > 0)"]
    md = (out / "report.md").read_text()
    assert "time-averaged mean Stokes default (r0):" in md and "(class)" not in md


def test_gamma_study_with_gamma_tied_to_h_fits_nothing_it_cannot_determine(tmp_path):
    """gamma zipped with N so that gamma h^-2 is constant: log gamma and log h are collinear, and the study reported
    gamma^-0.747 h^0.907 (least squares' minimum-norm answer) beside the paper's exponents. Now: not fitted."""
    rc, m, out = _gamma_study(tmp_path, {"advect.gamma,cloud.n": [[10 / n, n] for n in (64, 144, 256, 576)]})
    assert rc == 0
    assert "stokes" not in m["study"]["fits"]
    assert "collinear in log" in m["study"]["fits"]["not_made"]["stokes"]
    assert "- stokes: not fitted: the x values are collinear in log" in (out / "report.md").read_text()


def test_gamma_study_says_why_a_fit_is_not_made():
    """A hostile user's find: with kernel.h fixed (h constant) the study printed no fit line and no reason."""
    from taichi_sph.studies.advect import _fit

    rows = [{"gamma": g, "h": 0.05, "s": g ** -0.6} for g in (0.3, 0.1, 0.03, 0.01)]
    assert _fit(rows, "s") == {"not_made": "h (cloud.n, kernel.h) does not vary over the runs with gamma > 0"}
    assert _fit(rows[:3], "s") == {"not_made": "3 runs with gamma > 0 and a positive value; expected at least 4"}
    assert _fit([dict(r, gamma=0.1, h=0.05 * (k + 1)) for k, r in enumerate(rows)], "s") == \
        {"not_made": "advect.gamma does not vary over the runs with gamma > 0"}
    assert _fit([dict(r, s_r1=None) for r in rows], "s_r1") is None   # not sampled: no line at all


@pytest.mark.parametrize("study, sweep, differ", [
    ("gamma_sweep", {"advect.gamma": [0.1], "cloud.n": [64], "advect.integrator": ["rkc", "rk4"]},
     "advect.integrator (rkc / rk4)"),
    ("diffusion_convergence", {"cloud.n": [100], "kernel.name": ["wendland_c2", "quintic_spline"]},
     "kernel.name (wendland_c2 / quintic_spline)"),
])
def test_a_study_refuses_runs_it_cannot_tell_apart(tmp_path, capsys, study, sweep, differ):
    """The gamma table kept one run per (gamma, N) and hid the other integrator's; the diffusion study fitted one
    order over two kernels (0.38, where each kernel's was 0.23 and 0.53). Now validate refuses such a sweep."""
    import yaml

    from taichi_sph.app.cli import main

    data = {"cloud": {"n": 100}, "sweep": sweep, "study": study,
            "advect" if study == "gamma_sweep" else "diffusion": {}}
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(data))
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"study: {study} keeps one run per" in err and f"runs 0 and 1 share" in err and differ in err


def test_f32_rkc_with_a_tol_below_the_rounding_is_refused_before_it_runs(tmp_path, capsys):
    """A hostile user's find: f32 with rkc and the default tol (1e-6 dx) passed validate and failed at t = 0 ("the
    step size collapsed to 6.29e-13"): rkc's estimate is a difference of positions, round-off below about 3e-6 dx
    here. Now refused before any stage computes, naming the key and the floor; f64 takes the same scene."""
    from taichi_sph.app.cli import main

    advect = {"velocity": {"name": "taylor_green", "reverse_at": 0.05}, "t_end": 0.1, "gamma": 0.05,
              "integrator": "rkc", "stokes_every": 0.05}
    path = _scene(tmp_path, advect, {"image": False, "plots": False}, n=2500)
    path.write_text(path.read_text().replace("precision: f64", "precision: f32"))
    out = tmp_path / "run"
    assert main(["run", str(path), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "advect.tol: 1e-06 dx is below what rkc's error estimate resolves in f32: positions are rounded by up " \
           "to" in err and "expected advect.tol >= 3" in err
    assert not out.exists() and not out.with_name("run.staging").exists()
    path.write_text(path.read_text().replace("precision: f32", "precision: f64"))
    assert main(["run", str(path), "--out", str(out), "--quiet"]) == 0


def test_an_advection_run_twice_measures_each_run_from_its_own_start():
    """A hostile user's find: a second run() of one Advection measured return_error from the first run's start
    (22.4 dx for 13.8) and counted both runs' evaluations. Each run now starts from the cloud as it is."""
    from taichi_sph.advect.advection import Advection

    cloud, ops = lattice(100, layout="halton")
    adv = Advection(cloud, ops, settings(gamma=0.0, t_end=0.2, reverse_at=None, stokes_every=0.1, dt=0.01))
    first = adv.run()
    start = cloud.positions()
    second = adv.run()
    moved = np.linalg.norm(cloud.positions() - start, axis=1)[cloud.moving].max()
    assert second.return_error == pytest.approx(moved, rel=1e-12, abs=1e-15)
    assert second.evaluations == first.evaluations and second.steps == first.steps == 20


def test_a_short_first_segment_does_not_set_the_step_of_the_rest(tmp_path):
    """With a fixed step, reverse_at 0.001 cut the first segment in one step of 0.001 and the controller took that
    as the step of the second: 1000 steps where the plan's dt needs 68 (reverse_at 1e-300 then never ended; a hostile
    user's find, 2026-12-25)."""
    import math

    from taichi_sph.app.runner import run_scene
    from taichi_sph.app.scene import parse_scene

    data = {"name": "rev", "dim": 2, "runtime": {"arch": "cpu"}, "cloud": {"layout": "cartesian", "n": 400},
            "advect": {"t_end": 1.0, "velocity": {"reverse_at": 0.001}}, "outputs": {"image": False, "plots": False}}
    a = run_scene(parse_scene(data), out=tmp_path / "o", quiet=True)["advect"]
    assert a["steps"] == 1 + math.ceil((1.0 - 0.001) / a["dt"] - 1e-9)


def test_dopri5_held_by_its_stability_bound_beyond_max_steps_is_refused(tmp_path, capsys):
    """dopri5 with gamma 1e6 passed validate and stepped for weeks (t = 3.2e-5 after 140 s), where rk4 was refused
    (a hostile user's find, 2026-12-25): an explicit pair adapts, but stability bounds its step by beta / rho."""
    from taichi_sph.app.cli import main

    path = tmp_path / "s.yaml"
    path.write_text("cloud: {layout: cartesian, n: 400}\nadvect: {gamma: 1.0e+6, integrator: dopri5, t_end: 1.0}\n"
                    "outputs: {image: false, plots: false}\n")
    assert main(["run", str(path), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "dopri5 (adaptive) is held by its stability bound" in err and "more than advect.max_steps" in err


@pytest.mark.parametrize("relax, starts", [(None, 1), ({"gradient": "class", "threshold": 5.0}, 2)],
                         ids=["advect-only", "after-relax"])
def test_the_stage_estimates_rho_once_unless_a_stage_moves_the_nodes_first(tmp_path, monkeypatch, relax, starts):
    """A hostile user's profile (3D 10^6 nodes): the check before the stages and the run each estimated rho at
    t = 0, 13 s each. The run now takes the check's plan when no stage moved the nodes since; after a relaxation
    it plans again, on the relaxed cloud. The two give the same metrics (rho, dt) as a plan made at the run."""
    import json

    import yaml

    from taichi_sph.advect.spectral import SpectralRadius
    from taichi_sph.app.cli import main

    calls = []
    estimate = SpectralRadius.estimate

    def counted(self, iterations, t=0.0, sign=1.0, context="start"):
        calls.append(context)
        return estimate(self, iterations, t, sign, context)

    monkeypatch.setattr(SpectralRadius, "estimate", counted)
    advect = {"velocity": {"name": "taylor_green", "reverse_at": 0.05}, "t_end": 0.1, "gamma": 0.02,
              "frames_every": 0.0, "stokes_every": 0.05}
    path = _scene(tmp_path, advect, {"image": False})
    if relax is not None:
        data = yaml.safe_load(path.read_text())
        data["relax"] = relax
        path.write_text(yaml.safe_dump(data))
    out = tmp_path / "run"
    assert main(["run", str(path), "--out", str(out), "--quiet"]) == 0
    assert calls.count("start") == starts, calls
    m = json.loads((out / "metrics.json").read_text())["advect"]
    assert m["rho_initial"] > 0 and m["dt"] > 0 and m["wall_plan"] > 0
