"""Extreme scales: a domain too small, too large or too far from the origin for float64, h far beyond the node
spacing, a budget that overflows. Each is refused with exit 2 by ``validate`` and by ``run`` before anything is
computed, the message naming the key and the numbers; never a traceback, exit 1, or "nan GiB" / "inf GiB"
(docs/bad_input.md)."""

from pathlib import Path

import numpy as np
import pytest
import yaml

from taichi_sph.app.cli import main
from taichi_sph.errors import CloudError

SPACING = "cloud.domain: its node spacing dx = (|box| / n)^(1/d) would be about"


def write(tmp_path, data, name="scene.yaml"):
    path = Path(tmp_path) / name
    path.write_text(yaml.safe_dump(data))
    return path


def refused(capsys, argv) -> str:
    """The refusal of ``taichi-sph ARGV``: exit 2 and no traceback; returns stderr."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "error during the run" not in err, err
    return err


@pytest.mark.parametrize("dim, domain, line", [
    (2, {"disc": {"centre": [0, 0], "radius": 1e-200}},
     f"{SPACING} 2e-201 (100 nodes in the bounding box [[-1e-200, -1e-200], [1e-200, 1e-200]]), less than 1e-30"),
    (3, {"sphere": {"centre": [0, 0, 0], "radius": 1e-120}},
     f"{SPACING} 4.31e-121 (100 nodes in the bounding box [[-1e-120, -1e-120, -1e-120], [1e-120, 1e-120, 1e-120]]), "
     "less than 1e-30"),
    (2, {"disc": {"centre": [1e20, 0], "radius": 1}},
     "cloud.domain: its bounding box [[1e+20, -1], [1e+20, 1]] (100 nodes) lies 1e+20 from the origin, where float64 "
     "resolves only steps of 2.2e+04 (eps |x|), more than 0.001 of the node spacing dx = 0 (the domain's width is "
     "lost to rounding)"),
], ids=["disc 1e-200", "sphere 1e-120", "disc at 1e20"])
def test_validate_refuses_a_tiny_or_far_domain_instead_of_dividing_by_zero(tmp_path, capsys, dim, domain, line):
    path = write(tmp_path, {"dim": dim, "cloud": {"n": 100, "domain": domain}})
    err = refused(capsys, ["validate", str(path)])
    assert f"{path}: invalid\n{line}" in err, err
    assert "RuntimeWarning" not in err and "ZeroDivisionError" not in err


def test_a_multi_file_validate_reports_each_file_past_a_tiny_domain(tmp_path, capsys):
    tiny = write(tmp_path, {"cloud": {"n": 100, "domain": {"disc": {"centre": [0, 0], "radius": 1e-200}}}}, "a.yaml")
    good = write(tmp_path, {"cloud": {"n": 100}}, "b.yaml")
    far = write(tmp_path, {"cloud": {"n": 100, "domain": {"disc": {"centre": [1e20, 0], "radius": 1}}}}, "c.yaml")
    assert main(["validate", str(tiny), str(good), str(far)]) == 2
    out, err = capsys.readouterr()
    assert f"{good}: ok (b: stages cloud only" in out
    assert f"{tiny}: invalid\n{SPACING}" in err and f"{far}: invalid\ncloud.domain: its bounding box" in err


@pytest.mark.parametrize("domain, line", [
    ([[0, 0], [1e-150, 1e-150]], f"{SPACING} 1e-151 (100 nodes in the bounding box [[0, 0], [1e-150, 1e-150]]), "
                                 "less than 1e-30: float64 cannot hold the kernels' powers h^(d+2)"),
    ([[-1e150, -1e150], [1e150, 1e150]],
     "cloud.domain: its bounding box [[-1e+150, -1e+150], [1e+150, 1e+150]] spans 2e+150; expected a domain at most "
     "1e+30 across"),
    ({"disc": {"centre": [1e16, 0], "radius": 1}},
     "cloud.domain: its bounding box [[1e+16, -1], [1e+16, 1]] (100 nodes) lies 1e+16 from the origin, where float64 "
     "resolves only steps of 2.2 (eps |x|)"),
], ids=["box 1e-150", "box 1e150", "disc at 1e16"])
def test_run_refuses_an_extreme_box_before_computing(tmp_path, capsys, domain, line):
    """These passed validate and then failed mid-run (ZeroDivisionError, OverflowError: exit 1)."""
    path = write(tmp_path, {"cloud": {"n": 100, "domain": domain}, "stokes": {}})
    assert line in refused(capsys, ["validate", str(path)])
    out = tmp_path / "out"
    err = refused(capsys, ["run", str(path), "--out", str(out), "--quiet"])
    assert err.startswith("error: ") and line in err, err   # a disc: at load_scene, after the scene's path
    assert not out.exists() and not Path(f"{out}.staging").exists()


@pytest.mark.parametrize("data, line", [
    ({"cloud": {"n": 100, "domain": {"disc": {"centre": [0, 0], "radius": 1e200}}}},
     "cloud.domain: its bounding box [[-1e+200, -1e+200], [1e+200, 1e+200]] spans 2e+200; expected a domain at most "
     "1e+30 across"),
    ({"cloud": {"n": 100}, "kernel": {"h_factor": 1e300}},
     "kernel.h_factor: h = 1e+299 is 1e+300 times the node spacing dx = 0.1, more than 1e+06: each node would have "
     "more neighbours than can be counted or stored; expected h of a few dx"),
    ({"cloud": {"n": 100}, "kernel": {"h": 1e300}}, "kernel.h: h = 1e+300 is 1e+301 times the node spacing dx = 0.1"),
    ({"cloud": {"n": 100, "boundary_layers": "auto"}, "kernel": {"h_factor": 1e300}},   # was an OverflowError
     "kernel.h_factor: h = 1e+299 is 1e+300 times the node spacing dx = 0.1"),
    ({"dim": 3, "cloud": {"n": 10**60, "layout": "cartesian"}},   # was "about nan GiB for 64 nodes"
     "cloud.n: 1e+60 interior nodes are more than 1e+15, beyond the memory of any machine"),
    ({"advect": {"t_end": 1e300, "frames_every": 1e-300}, "outputs": {"gif": True}},   # was an OverflowError
     "advect.frames_every: the frames of the run are more than float64 can count (its memory estimate overflows); "
     "keep fewer frames"),
], ids=["disc 1e200", "h_factor 1e300", "h 1e300", "auto layers", "n 1e60", "frames"])
def test_a_budget_that_overflows_names_its_cause_not_nan_or_inf_gib(tmp_path, capsys, data, line):
    err = refused(capsys, ["validate", str(write(tmp_path, data))])
    assert line in err, err
    assert "nan GiB" not in err and "inf GiB" not in err


def test_a_far_disc_names_float64_resolution_not_duplicates(tmp_path, capsys):
    """A generated disc at 1e14 was refused as "nodes coincide ... remove duplicates" though no node was given."""
    path = write(tmp_path, {"cloud": {"n": 100, "domain": {"disc": {"centre": [1e14, 0], "radius": 1}}},
                            "stokes": {}})
    line = ("cloud.domain: its bounding box [[1e+14, -1], [1e+14, 1]] (100 nodes) lies 1e+14 from the origin, where "
            "float64 resolves only steps of 0.022 (eps |x|), more than 0.001 of the node spacing dx = 0.2: the nodes' "
            "positions would round onto each other; expected coordinates nearer the origin, at most 9e+11 from it")
    for argv in (["validate", str(path)], ["run", str(path), "--out", str(tmp_path / "out"), "--quiet"]):
        err = refused(capsys, argv)
        assert line in err and "duplicate" not in err, err


def test_the_cloud_builders_refuse_a_far_domain_too():
    """Without validate (the Python API): the builders and check_cloud name the resolution as well."""
    from taichi_sph.config import CloudConfig, KernelConfig
    from taichi_sph.core.build import build_cloud
    from taichi_sph.core.layouts import CloudArrays, check_cloud, make_cloud

    cfg = CloudConfig(n=100, domain={"disc": {"centre": [1e14, 0], "radius": 1}})
    with pytest.raises(CloudError, match=r"^cloud.domain: its bounding box .* lies 1e\+14 from the origin"):
        build_cloud(cfg, 2, KernelConfig(), ["class"], 0)
    with pytest.raises(CloudError, match=r"^cloud.domain: its node spacing dx .* about 1e-151"):
        make_cloud("halton", 2, 100, [[0, 0], [1e-150, 1e-150]])
    x = np.array([[1e14, 0.0], [1e14, 0.0], [1e14 + 0.5, 0.0]])   # generated nodes rounded onto each other
    c = CloudArrays(x=x, volume=np.full(3, 0.01), fixed=np.zeros(3, bool), domain=np.array([[1e14 - 1, -1],
                    [1e14 + 1, 1]]), layout="halton")
    with pytest.raises(CloudError, match=r"^cloud: its bounding box .* lies 1e\+14 from the origin, where float64 "
                                         r"resolves only steps of 0.022"):   # check_cloud checks any cloud's scale
        check_cloud(c)


@pytest.mark.parametrize("dim, domain", [
    (2, [[0, 0], [4e-29, 4e-29]]), (3, [[0, 0, 0], [2e-29, 2e-29, 2e-29]]),
    (2, [[-5e29, -5e29], [5e29, 5e29]]), (3, [[0, 0, 0], [1e30, 1e30, 1e30]]),
    (2, {"disc": {"centre": [1e8, 0], "radius": 1}}),
], ids=["2D dx 2e-30", "3D dx 2e-30", "2D 1e30", "3D 1e30", "disc at 1e8"])
def test_scales_inside_the_limits_still_validate(tmp_path, capsys, dim, domain):
    """The limits (dx >= 1e-30, extent <= 1e30, eps |x| <= 1e-3 dx) leave these, which run (docs/bad_input.md)."""
    path = write(tmp_path, {"dim": dim, "cloud": {"n": 1000 if dim == 3 else 400, "domain": domain}, "stokes": {}})
    assert main(["validate", str(path)]) == 0, capsys.readouterr().err
    assert f"{path}: ok" in capsys.readouterr().out


def test_a_file_cloud_of_tiny_coordinates_is_named_by_its_spacing(tmp_path, capsys):
    """A hostile user's find: `diagnose` of a lattice at 1e-160 said `kernel.h: expected a positive smoothing
    length, got 0.0`, though no --h was given; check_cloud now checks the scale of any cloud."""
    g = np.linspace(0.025, 0.975, 20)
    x = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2) * 1e-160
    path = tmp_path / "tiny.csv"
    np.savetxt(path, x, delimiter=",", header="x,y", comments="")
    assert main(["diagnose", str(path), "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert "cloud: its node spacing dx = (|box| / n)^(1/d) would be about 4.75e-162" in err and "kernel.h" not in err


def test_a_file_cloud_on_a_line_is_named_flat_not_far(tmp_path, capsys):
    """Collinear file nodes have a bounding box of zero width: named as a line, not as coordinates lost to rounding
    (the scale check's first wording of it)."""
    x = np.stack([np.linspace(0, 1, 50), np.full(50, 0.5)], axis=1)
    path = tmp_path / "line.csv"
    np.savetxt(path, x, delimiter=",", header="x,y", comments="")
    assert main(["diagnose", str(path), "--out", str(tmp_path / "d")]) == 2
    assert "has no extent along y: the nodes lie on a line; expected a 2D cloud" in capsys.readouterr().err


F32 = "is too {} for runtime.precision f32: the kernels' powers 1/h^{} would be"


@pytest.mark.parametrize("dim, side, which", [(2, 5e-8, "small"), (2, 7e9, "large"), (3, 1e-6, "small"),
                                              (3, 1e8, "large")])
def test_f32_refuses_an_h_whose_kernel_powers_float32_cannot_hold(tmp_path, capsys, dim, side, which):
    """An f32 run of a box of side 1e-12 said "B^-1 of eq. 9 is singular" and one of 1e-20 "no neighbour within the
    support" (1/h^(d+2) overflowed or flushed to 0); both are in float64's range. Now validate and run name h and
    the range, before any folder is made."""
    n = 400 if dim == 2 else 1000
    path = write(tmp_path, {"dim": dim, "runtime": {"precision": "f32", "arch": "cpu"},
                            "cloud": {"n": n, "domain": [[0] * dim, [side] * dim]}, "stokes": {"gradients": ["r1"]}})
    err = refused(capsys, ["validate", str(path)])
    assert F32.format(which, dim + 2) in err and "or runtime.precision f64" in err
    assert f"kernel.h_factor: h = {1.2 * side / n ** (1 / dim):.3g}" in err
    out = tmp_path / "out"
    err = refused(capsys, ["run", str(path), "--out", str(out)])
    assert F32.format(which, dim + 2) in err and not out.exists()
    # the same box in f64 is inside its limits
    path.write_text(path.read_text().replace("f32", "f64"))
    assert main(["validate", str(path)]) == 0, capsys.readouterr().err


def test_f32_range_at_its_edges():
    """The range is 1e34^(-1/(d+2)) <= h <= 1e34^(1/(d+2)); a run just inside gives finite r1 sums (measured:
    2D box sides 6.7e-8 and 5e9 ran relax, stokes and diffusion in f32)."""
    from taichi_sph.core.layouts import check_precision, f32_h_range

    lo, hi = f32_h_range(2)
    assert lo == pytest.approx(10 ** -8.5) and hi == pytest.approx(10 ** 8.5)
    assert f32_h_range(3) == pytest.approx((10 ** -6.8, 10 ** 6.8))
    check_precision(lo * 1.01, 2, "f32", "kernel.h")
    check_precision(1e-100, 2, "f64", "kernel.h")       # f64's range is check_scale's
    with pytest.raises(CloudError, match=r"^kernel.h: h = 3e-09 is too small for runtime.precision f32"):
        check_precision(3e-9, 2, "f32", "kernel.h")


def test_f32_run_just_inside_the_range_gives_finite_r1(tmp_path):
    """A box of side 1e-7 (h = 6e-9 in 2D, inside [3.2e-9, 3.2e8]) runs r1 in f32 with a finite Stokes default."""
    import json

    path = write(tmp_path, {"runtime": {"precision": "f32", "arch": "cpu"}, "cloud": {"n": 400,
                            "domain": [[0, 0], [1e-7, 1e-7]]}, "stokes": {"gradients": ["class", "r1"]},
                            "outputs": {"image": False, "plots": False}})
    assert main(["run", str(path), "--out", str(tmp_path / "o"), "--quiet"]) == 0
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())["stokes"]
    # the Stokes default scales as 1/dx: the values times dx are those of the unit box's cloud (round-off in f32)
    assert all(np.isfinite(m[g]["max"]) and 0 < m[g]["max"] * 5e-9 < 100 for g in ("class", "r1"))


@pytest.mark.parametrize("side, warned", [(1e3, True), (1.0, False), (1e-3, True)])
def test_relax_warns_that_its_threshold_is_absolute_on_a_domain_far_from_unit_size(tmp_path, capsys, side, warned):
    """grad*1 scales as 1/L on clouds of one shape: a box of side 1000 starts below the unit square's levels (max
    about 0.1 on the raw cloud here: 'converged' at iteration 0 without a word), one of side 1e-3 far above."""
    import json

    path = write(tmp_path, {"runtime": {"arch": "cpu"}, "cloud": {"n": 200, "domain": [[0, 0], [side, side]]},
                            "relax": {"threshold": 1.0, "max_iterations": 5}, "outputs": {"image": False,
                                                                                            "plots": False}})
    assert main(["run", str(path), "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    line = (f"warning: relax.threshold 1 is absolute (grad*1 has units 1/length): this domain is L = {side:.3g} "
            f"across, where it means {side:.3g} on the unit square")
    assert (line in err) == warned, err
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())["relax"]
    # the premise: the raw cloud's max is the unit box's over L (the same Halton nodes, scaled), the unit box's from
    # the NumPy reference
    from taichi_sph.core.layouts import make_cloud
    from taichi_sph.reference import stokes_default

    c = make_cloud("halton", 2, 200, [[0, 0], [1, 1]], layers=2)
    unit = np.linalg.norm(stokes_default(c.x, c.volume, "class", h=1.2 * c.dx)[~c.fixed], axis=1).max()
    assert m["initial"]["max"] * side == pytest.approx(unit, rel=1e-6)


@pytest.mark.parametrize("kernel, says", [
    ({"h": 1e-300}, "kernel.h: h = 1e-300 is 1e-299 times the node spacing"),
    ({"h_factor": 0.001}, "kernel.h_factor: h = 0.0001 is 0.001 times the node")])
def test_an_h_far_below_the_spacing_is_refused_by_validate(tmp_path, capsys, kernel, says):
    """validate said ok for kernel.h 5e-324 or 1e-300 (run then refused every node as without a neighbour)."""
    path = write(tmp_path, {"cloud": {"n": 100}, "kernel": kernel, "stokes": {}})
    err = refused(capsys, ["validate", str(path)])
    assert says in err and "nearly every node would be alone in its support" in err


def test_a_direct_solve_is_budgeted_with_its_factorisation(tmp_path, capsys):
    """A hostile user's find: solver direct at 1e5 2D nodes was estimated at 0.92 GiB and used 2.3 GB (SuperLU's
    fill); at 1e6 it was estimated at 4.7 GiB and killed past 12 GB. The estimate now holds the factorisation
    (nnz x 1.6 log2 N x 12 bytes in 2D), refused under a budget, naming diffusion.solver; cg is not charged it."""
    from taichi_sph.app import budget
    from taichi_sph.app.scene import load_scene

    data = {"cloud": {"n": 100000}, "diffusion": {"solver": "direct"}, "runtime": {"memory_limit": 2.0}}
    path = write(tmp_path, data)
    err = refused(capsys, ["validate", str(path)])
    assert "diffusion.solver: the run needs about 2.7 GiB" in err and "direct factorisation 2.2 GiB" in err
    assert "use solver: cg (gmres for the strong Laplacian) at this size" in err
    data["diffusion"]["solver"] = "cg"
    terms = budget.estimate(load_scene(write(tmp_path, data))).terms
    assert "direct factorisation" not in terms and terms["sparse matrices"] > 0
    data["diffusion"]["solver"] = "auto"   # auto: direct up to 25000 SPD unknowns only
    assert "direct factorisation" not in budget.estimate(load_scene(write(tmp_path, data))).terms
    data["cloud"]["n"] = 20000
    assert "direct factorisation" in budget.estimate(load_scene(write(tmp_path, data))).terms
