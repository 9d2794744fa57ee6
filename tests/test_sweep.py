"""Sweep expansion (product and zipped keys) and the power-law fits of gathered runs."""

import json
import re

import numpy as np
import pytest
import yaml

from taichi_sph.app.cli import main
from taichi_sph.errors import SceneError
from taichi_sph.app.scene import expand_sweep, parse_scene
from taichi_sph.config import FitConfig
from taichi_sph.app.sweep import compute_fits
from taichi_sph.studies.fits import fit_power_law


def test_product_and_zipped_keys():
    scene = parse_scene({"relax": {}, "diffusion": {}, "sweep": {
        "cloud.n": [100, 400],
        "relax.threshold": [None, 1.0, 0.3],
        "relax.gradient,diffusion.gradient": [["class", "class"], ["r1", "r1"]]}})
    combos = list(expand_sweep(scene))
    assert len(combos) == 2 * 3 * 2
    for params, sub in combos:
        assert sub.cloud.n == params["cloud.n"]
        assert sub.relax.gradient == sub.diffusion.gradient == params["diffusion.gradient"]
        assert ("relax" in sub.stages()) == (params["relax.threshold"] is not None)
    assert len({json.dumps(p, sort_keys=True) for p, _ in combos}) == 12


@pytest.mark.parametrize("sweep, needle", [
    ({"cloud.nx": [1, 2]}, "sweep.cloud.nx: no such scene key; did you mean cloud.n?"),
    ({"cloud.n": []}, "sweep.cloud.n: expected a non-empty list"),
    ({"relax.gradient,diffusion.gradient": [["class"]]}, "each value must be a list of 2 values"),
    ({"cloud.n": [100, -1]}, "cloud.n=-1]: cloud.n: Input should be greater than or equal to 1"),
    # a hostile user's finds: a key swept twice lost one of its values without a word (0.3 here, 0.1 in the zip);
    # a swept section replaced all of it, a relax's other keys back to their defaults
    ({"relax.threshold": [0.3], "relax.threshold,cloud.n": [[0.1, 400]]},
     "sweep.relax.threshold,cloud.n: relax.threshold is swept here and in sweep.relax.threshold"),
    ({"relax.threshold,relax.threshold": [[0.1, 0.2]]}, "relax.threshold is swept twice in it"),
    ({"cloud.domain": [{"disc": {"centre": [0, 0], "radius": 1}}], "cloud.domain.disc.radius": [1, 2]},
     "cloud.domain.disc.radius is swept here and in sweep.cloud.domain (as cloud.domain)"),
    ({"relax": [{"threshold": 0.1}]}, "sweep.relax: relax is a section, and a swept mapping would replace all of it"),
    ({"kernel": [{"h_factor": 1.5}]}, "sweep its keys instead, such as kernel.name"),
    ({None: [1]}, "sweep: expected dotted keys such as cloud.n, got the key None"),   # was "sweep.None.[key]"
    ({5: [1]}, "sweep: expected dotted keys such as cloud.n, got the key 5"),
    ({"relax.threshold,": [[0.1]]}, "sweep.relax.threshold,: an empty key between commas"),   # was "sweep.: no ..."
])
def test_bad_sweeps_are_refused_naming_the_key(sweep, needle):
    with pytest.raises(SceneError) as err:
        parse_scene({"relax": {}, "diffusion": {}, "sweep": sweep})
    assert needle in str(err.value)


def test_fit_recovers_known_exponents():
    rng = np.random.default_rng(0)
    g, h = rng.uniform(1e-3, 0.3, 30), rng.uniform(0.01, 0.1, 30)
    s = 2.5 * g**-0.65 * h**0.35
    exps, c = fit_power_law(np.vstack([g, h]), s)
    assert exps == pytest.approx([-0.65, 0.35], abs=1e-10)   # exact data: least squares is exact to round-off
    assert c == pytest.approx(np.log(2.5), abs=1e-10)


def test_nearly_collinear_x_are_not_fitted_and_a_fit_gives_its_standard_errors():
    """A hostile user's find: gamma proportional to h^2 typed to 3 digits (0.3, 0.153, 0.075, 0.0383 against n =
    100, 196, 400, 784) gave gamma^-22.809 h^44.668, reported as measured (standard errors about 43 and 87)."""
    from taichi_sph.studies.fits import FIT_MIN_SEPARATION

    h = 1.0 / np.sqrt([100, 196, 400, 784])
    g = np.array([0.3, 0.153, 0.075, 0.0383])
    s = np.array([0.11, 0.16, 0.25, 0.37])
    with pytest.raises(ValueError, match="nearly collinear in log"):
        fit_power_law(np.vstack([g, h]), s)
    rng = np.random.default_rng(1)   # a grid is far from collinear, and noisy data give the noise's standard error
    gg, hh = np.meshgrid([0.3, 0.1, 0.03, 0.01], h)
    gg, hh = gg.ravel(), hh.ravel()
    noise = rng.normal(0.0, 0.05, gg.size)
    exps, c, err = fit_power_law(np.vstack([gg, hh]), 2.0 * gg**-0.65 * hh**0.35 * np.exp(noise), stderr=True)
    design = np.column_stack([np.log(gg), np.log(hh), np.ones(gg.size)])   # the textbook formula, independently
    resid = np.log(2.0 * gg**-0.65 * hh**0.35 * np.exp(noise)) - design @ np.array([*exps, c])
    want = np.sqrt(np.diag(resid @ resid / (gg.size - 3) * np.linalg.inv(design.T @ design)))[:2]
    assert err == pytest.approx(want, rel=1e-10) and abs(exps[0] + 0.65) < 4 * err[0]
    assert fit_power_law(np.array([[1.0, 2.0]]), np.array([1.0, 2.0]), stderr=True)[2] is None   # no residual
    assert 0 < FIT_MIN_SEPARATION < 0.1


def test_compute_fits_groups_and_skips_unusable_runs():
    runs = []
    for grad, order in (("class", 1.0), ("r1", 2.0)):
        for dx in (0.1, 0.05, 0.025):
            runs.append({"status": "ok", "params": {"diffusion.gradient": grad}, "cloud": {"dx": dx},
                         "diffusion": {"error_l2": 3.0 * dx**order}})
    runs.append({"status": "failed", "params": {"diffusion.gradient": "r1"}})
    runs.append({"status": "ok", "params": {"diffusion.gradient": "r1"}, "cloud": {"dx": 0.01},
                 "diffusion": {"error_l2": 0.0}})   # log of 0: skipped, not -inf
    fits, not_made = compute_fits([FitConfig(name="order", y="diffusion.error_l2", x="cloud.dx",
                                             by=["diffusion.gradient"])], runs)
    assert not_made == []
    got = {f["by"]["diffusion.gradient"]: f["value"] for f in fits}
    assert got == pytest.approx({"class": 1.0, "r1": 2.0}, abs=1e-10)
    assert all(len(f["data"]["y"]) == 3 for f in fits)


def test_sweep_run_end_to_end(tmp_path):
    scene = {"name": "sw", "runtime": {"arch": "cpu"}, "cloud": {"layout": "cartesian", "boundary_layers": 2},
             "stokes": {"gradients": ["class"]}, "outputs": {"image": False, "plots": False},
             "sweep": {"cloud.layout,cloud.n": [["halton", 100], ["halton", 400], ["halton", 1600]]},
             "fits": [{"name": "growth", "y": "stokes.class.mean", "x": "cloud.dx"}]}
    path = tmp_path / "sw.yaml"
    path.write_text(yaml.safe_dump(scene))
    assert main(["run", str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert [r["params"]["cloud.n"] for r in m["runs"]] == [100, 400, 1600]
    for r in m["runs"]:
        sub = json.loads((tmp_path / "out" / r["folder"] / "metrics.json").read_text())
        assert sub["stokes"] == r["stokes"]
    # on Halton clouds the class Stokes default grows as dx shrinks (worst case O(1/h), paper §2.4)
    (fit,) = m["fits"]
    assert fit["value"] < -0.5


def test_a_fit_that_cannot_be_made_is_said_and_its_key_named():
    """A hostile user's find: a fit whose y or x path is in no run's metrics gave "fits": [] and status ok, without
    a word; now each such fit is listed under fits_not_made with the nearest path."""
    runs = [{"status": "ok", "params": {"cloud.n": n}, "cloud": {"h": 1.2 / n ** 0.5},
             "stokes": {"class": {"mean": 3.0 / n ** 0.5}}} for n in (100, 400, 1600)]
    fits = [FitConfig(name="typo", y="stokes.class.mena", x="cloud.h"),
            FitConfig(name="nox", y="stokes.class.mean", x="nope.x"),
            FitConfig(name="good", y="stokes.class.mean", x="cloud.h"),
            FitConfig(name="flat", y="stokes.class.mean", x="cloud.h", by=["cloud.n"])]
    made, not_made = compute_fits(fits, runs)
    assert [f["what"] for f in made] == ["good"] and made[0]["value"] == pytest.approx(1.0)
    one = "1 finished run with positive values of stokes.class.mean and cloud.h in the group cloud.n = {}; expected " \
        "at least 2"
    assert not_made == [
        {"what": "typo", "why": "y: stokes.class.mena is in no run's metrics; did you mean stokes.class.mean?"},
        {"what": "nox", "why": "x: nope.x is in no run's metrics"}] + [
        {"what": "flat", "by": {"cloud.n": n}, "why": one.format(n)} for n in (100, 400, 1600)]


def test_fits_the_data_do_not_determine_are_said_not_made():
    """A hostile user's finds: x keys collinear in log (h = 1.2 dx) gave least squares' minimum-norm exponents
    [-0.51, -0.37] as if measured; a name as y or x stopped the sweep with a TypeError after its runs; a misspelt
    by made one group None; a group of one run vanished. Each is now a fits_not_made entry with its reason."""
    runs = [{"status": "ok", "params": {"cloud.n": n, "kernel.name": k}, "cloud": {"h": 1.2 / n ** 0.5,
             "dx": 1 / n ** 0.5, "layout": "halton"}, "stokes": {"class": {"mean": 3.0 / n ** 0.5}}}
            for n, k in ((100, "w"), (400, "w"), (1600, "w"), (400, "c"))]
    fits = [FitConfig(name="both", y="stokes.class.mean", x=["cloud.h", "cloud.dx"]),
            FitConfig(name="name", y="cloud.layout", x="cloud.h"),
            FitConfig(name="namex", y="stokes.class.mean", x="kernel.name"),
            FitConfig(name="typo", y="stokes.class.mean", x="cloud.h", by=["kernel.nmae"]),
            FitConfig(name="per", y="stokes.class.mean", x="cloud.h", by=["kernel.name"])]
    made, not_made = compute_fits(fits, runs)
    assert [(f["what"], f["by"]) for f in made] == [("per", {"kernel.name": "w"})]
    assert made[0]["value"] == pytest.approx(1.0)   # mean = 2.5 h
    why = {(f["what"], json.dumps(f.get("by"))): f["why"] for f in not_made}
    assert why == {
        ("both", "null"): "x: cloud.h, cloud.dx: the x values are collinear in log (or too few): only a combination "
                          "of the exponents is determined",
        ("name", "null"): 'y: cloud.layout is not a number (got "halton"); a power law needs positive numbers (a key '
                          "of names can split the runs: by)",
        ("namex", "null"): 'x: kernel.name is not a number (got "w"); a power law needs positive numbers (a key of '
                           "names can split the runs: by)",
        ("typo", "null"): "by: kernel.nmae is in no run's metrics; did you mean kernel.name?",
        ("per", '{"kernel.name": "c"}'): "1 finished run with positive values of stokes.class.mean and cloud.h in "
                                         "the group kernel.name = c; expected at least 2"}
    assert compute_fits(fits[:1], [dict(r, status="failed") for r in runs]) == \
        ([], [{"what": "both", "why": "no run of the sweep finished"}])
    with pytest.raises(ValueError, match="collinear in log"):
        fit_power_law(np.array([[1.0, 2.0, 4.0], [2.0, 4.0, 8.0]]), np.array([1.0, 2.0, 3.0]))


@pytest.mark.parametrize("sweep, fits, says", [
    ({"cloud.n": [200, 200.0, 400]}, [], "sweep.cloud.n: 200.0 is listed twice (value 2 of 3)"),
    ({"cloud.n,kernel.h_factor": [[200, 2], [200, 2.0]]}, [], "sweep.cloud.n,kernel.h_factor: [200, 2.0] is listed "
                                                               "twice"),
    ({"cloud.n": [200, 400]}, [{"name": "f", "y": "a", "x": "b"}, {"name": "f", "y": "a", "x": "c"}],
     "fits[1].name: 'f' is the name of fits[0] too"),
    ({"cloud.n": [200, 400]}, [{"name": "f", "y": "a", "x": []}], "fits[0].x: List should have at least 1 item"),
    ({"cloud.n,kernel.name": [[200, "wendland_c2"], [400, "cubic_spline"]]},
     [{"name": "f", "y": "stokes.class.mean", "x": ["cloud.n", "kernel.name"]}],
     "fits[0].x: kernel.name is swept over values that are not numbers (such as 'wendland_c2')"),
])
def test_repeated_sweep_values_and_fit_names_refused(tmp_path, capsys, sweep, fits, says):
    """A value listed twice ran the same scene twice and weighed twice in every fit (2 and 2.0 were two groups);
    two fits of one name hid the second's failure; `x: []` made a 'fit' of an intercept alone."""
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump({"cloud": {"n": 100}, "stokes": {}, "sweep": sweep, "fits": fits}))
    assert main(["validate", str(path)]) == 2
    assert says in capsys.readouterr().err


@pytest.mark.parametrize("data, says", [
    ({"cloud": {"layout": "cartesian"}, "advect": {"t_end": 0.1}, "sweep": {"cloud.n": [100, 105, 400]}},
     "sweep: runs 0 and 1 are the same run (cloud.n 100 / 105: a Cartesian cloud.n is rounded to the nearest full "
     "lattice)"),
    ({"kernel": {"h": 0.1}, "stokes": {}, "sweep": {"kernel.h_factor": [1.2, 1.5]}},
     "sweep: runs 0 and 1 are the same run (kernel.h_factor 1.2 / 1.5: kernel.h_factor is unused while kernel.h is "
     "set)"),
])
def test_a_sweep_whose_values_make_the_same_run_is_refused(data, says):
    """A hostile user's finds: cartesian cloud.n 100 and 105 make one 10 x 10 lattice, and validate said ok; the
    gamma study then said "9 runs" over 6 cells and fitted -0.558 where the distinct runs give -0.592, and a user fit
    over the two gave an exponent of 4.6e-15. A kernel.h_factor swept under a set kernel.h changed nothing."""
    with pytest.raises(SceneError, match=re.escape(says)):
        parse_scene(data)


def test_the_swept_values_are_the_scene_s_so_that_1e2_and_100_are_one_group():
    """A hostile user's find: by: [cloud.n] split the runs of cloud.n 100 and 1e2 into two groups of one run each,
    so that no fit was made (the params kept the YAML value 100.0)."""
    scene = parse_scene({"stokes": {}, "sweep": {"cloud.n,kernel.h_factor": [[100, 1.2], [1e2, 1.5], [400, 1.2]]}})
    params = [p for p, _ in expand_sweep(scene)]
    assert params == [{"cloud.n": 100, "kernel.h_factor": 1.2}, {"cloud.n": 100, "kernel.h_factor": 1.5},
                      {"cloud.n": 400, "kernel.h_factor": 1.2}]
    assert all(type(p["cloud.n"]) is int for p in params)


def test_a_fit_over_cloud_n_says_when_the_clouds_have_another_count():
    """A hostile user's find: x: cloud.n is the requested n (200) where the Cartesian run has 196 nodes: the fit
    (-0.2673 against -0.2678 with n_interior) gave no hint. It now says so, and names the key that fits the clouds."""
    fit = FitConfig(name="f", y="stokes.class.mean", x="cloud.n")
    runs = [{"status": "ok", "params": {"cloud.n": n}, "cloud": {"n_interior": m}, "stokes": {"class": {"mean": m ** -0.5}}}
            for n, m in ((100, 100), (200, 196), (400, 400))]
    (made,), _ = compute_fits([fit], runs)
    assert made["note"].startswith("x cloud.n is the swept (requested) value; 1 runs have another n_interior "
                                   "(cloud.n 200: 196 nodes)")
    exact = [dict(r, cloud={"n_interior": r["params"]["cloud.n"]}) for r in runs]
    (made,), _ = compute_fits([fit], exact)
    assert "note" not in made
