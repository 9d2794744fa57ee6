"""diagnose: the nodes reported apart are those within one support of the cloud's edge."""

import numpy as np
import pytest

from taichi_sph.app.diagnose import edge_nodes, prepare
from taichi_sph.core.layouts import make_cloud


@pytest.mark.parametrize("layout", ["halton", "jittered", "cartesian"])
def test_near_edge_is_within_one_support_of_the_box(tmp_path, layout):
    c = make_cloud(layout, 2, 2500, [[0, 0], [1, 1]], layers=0, seed=2)
    path = tmp_path / "c.csv"
    path.write_text("x,y\n" + "\n".join(f"{float(p[0])!r},{float(p[1])!r}" for p in c.x))
    d = prepare(path, 2, support_radius_factor=2.0, h_factor=1.2, h=None)
    assert not d.arrays.fixed.any() and any("reported apart" in n for n in d.notes)
    dx = d.arrays.dx
    r = 2.0 * 1.2 * dx
    to_edge = np.minimum(d.arrays.x, 1 - d.arrays.x).min(axis=1)
    assert d.near_edge[to_edge < r - 1.5 * dx].all()              # every incomplete support is reported apart
    assert np.mean(d.near_edge[to_edge > r + 1.5 * dx]) < 0.01     # and almost no complete one


def test_edge_nodes_of_a_disc():
    from taichi_sph.core.domains import Ball
    from taichi_sph.core.sampling import fill

    pts, dx = fill(Ball([0.0, 0.0], 1.0), "halton", 8000, np.random.default_rng(0))
    e = edge_nodes(pts, dx)
    rad = np.linalg.norm(pts, axis=1)
    assert np.all(rad[e] > 1 - 4 * dx)                   # flagged nodes lie at the rim
    assert np.mean(e[rad > 1 - 0.3 * dx]) > 0.9          # and the rim is flagged


@pytest.mark.filterwarnings("error")   # a bad volume must be named before any spacing is computed from it
def test_a_negative_volume_is_named_before_anything_is_computed(tmp_path):
    from taichi_sph.errors import CloudError

    path = tmp_path / "c.npz"
    x = np.random.default_rng(0).random((50, 2))
    np.savez(path, x=x, volume=np.full(50, -0.02), fixed=np.zeros(50, bool))
    with pytest.raises(CloudError, match=r"node 0 has volume -0.02, expected a positive finite volume"):
        prepare(path, 2, support_radius_factor=2.0, h_factor=1.2, h=None)


@pytest.mark.parametrize("flags, why", [
    (["--h", "-1"], "--h: expected a positive finite number (got -1)"),
    (["--h", "inf"], "--h: expected a positive finite number (got inf)"),
    (["--h-factor", "nan"], "--h-factor: expected a positive finite number (got nan)"),
    (["--gradient", "class,r2"], "--gradient: expected comma-separated gradients of class, r0, r1 (got 'class,r2')"),
])
def test_diagnose_names_the_flag_it_refuses(tmp_path, capsys, flags, why):
    from taichi_sph.app.cli import main

    np.savez(tmp_path / "c.npz", x=np.array([[0.1, 0.2], [0.5, 0.5], [0.8, 0.3]]), volume=np.full(3, 0.1),
             fixed=np.zeros(3, bool))
    assert main(["diagnose", str(tmp_path / "c.npz"), "--out", str(tmp_path / "d"), *flags]) == 2
    assert capsys.readouterr().err.strip() == f"error: {why}" and not (tmp_path / "d").exists()


@pytest.mark.parametrize("signal_name, status", [("SIGTERM", 143), ("Ctrl-C", 130)])
def test_an_interrupted_diagnose_leaves_no_staging_folder_or_lock(tmp_path, capsys, monkeypatch, signal_name, status):
    """A hostile user's find: SIGTERM killed diagnose without a word, leaving a staging folder whose metrics.json
    said ok and a stale lock; SIGTERM now raises as in `run`, and an interrupted diagnose (nothing to resume)
    removes what it made."""
    import json
    import signal

    from taichi_sph.app import diagnose
    from taichi_sph.app.cli import main

    path = tmp_path / "c.npz"
    make_cloud("halton", 2, 400, [[0, 0], [1, 1]], layers=2, seed=1).save(path)

    def interrupted(path, folder, *args, **kwargs):
        (folder / "metrics.json").write_text(json.dumps({"status": "ok"}))   # written before the commit
        if signal_name == "SIGTERM":
            assert signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL   # the handler that raises
            signal.raise_signal(signal.SIGTERM)
        raise KeyboardInterrupt

    monkeypatch.setattr(diagnose, "diagnose", interrupted)
    assert main(["diagnose", str(path), "--out", str(tmp_path / "d")]) == status
    assert f"interrupted ({signal_name})" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.npz"]   # no d, d.staging, lock


@pytest.mark.parametrize("flag, value, key", [("--h", "1e300", "--h = 1e+300"),
                                             ("--h-factor", "1e308", "--h-factor = 1e+308")])
def test_a_smoothing_length_beyond_any_table_is_refused_not_an_overflow(tmp_path, capsys, flag, value, key):
    """A hostile user's find: `diagnose --h 1e300` squared the support radius and failed with an OverflowError
    traceback (exit 1) before the check that refuses an O(N^2) table."""
    from taichi_sph.app.cli import main

    path = tmp_path / "c.npz"
    make_cloud("halton", 2, 400, [[0, 0], [1, 1]], layers=2, seed=1).save(path)
    assert main(["diagnose", str(path), flag, value, "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err   # in diagnose's words: its options, not the scene's kernel.h
    assert f"{key}" in err and "gives more than 1e100 neighbours per node" in err and "beyond any memory" in err
    assert "kernel." not in err and "a smaller --h or --h-factor" in err
    assert not (tmp_path / "d").exists()


def test_diagnose_reads_the_package_s_npz_without_a_domain_as_run_does(tmp_path):
    """A hostile user's find: for this package's .npz without a domain array, `run` takes the unit box (docs/
    conventions.md §4) but `diagnose` took the nodes' bounding box, so the smooth part differed (0.0018 / 0.0023)."""
    import json

    from taichi_sph.app.cli import main

    c = make_cloud("halton", 2, 900, [[0.1, 0.1], [0.9, 0.9]], layers=2, seed=1)
    np.savez(tmp_path / "own.npz", x=c.x, volume=c.volume, fixed=c.fixed)
    scene = tmp_path / "own.yaml"
    scene.write_text(f"name: own\ncloud: {{layout: file, path: {tmp_path / 'own.npz'}}}\n"
                     "stokes: {gradients: [class]}\noutputs: {image: false}\n")
    assert main(["run", str(scene), "--out", str(tmp_path / "r"), "--quiet"]) == 0
    assert main(["diagnose", str(tmp_path / "own.npz"), "--gradient", "class", "--out", str(tmp_path / "d"),
                 "--quiet"]) == 0
    ran = json.loads((tmp_path / "r" / "metrics.json").read_text())["stokes"]["class"]
    seen = json.loads((tmp_path / "d" / "metrics.json").read_text())["stokes"]["class"]["all"]
    assert seen["smooth"] == ran["smooth"] and seen["max"] == ran["max"]


def test_diagnose_names_no_scene_key_it_does_not_have(tmp_path, capsys):
    """A hostile user's find: diagnose's refusals began `cloud.path: ...`, a key of scenes, not of diagnose."""
    from taichi_sph.app.cli import main

    path = tmp_path / "bad.csv"
    path.write_text("x,y\n1,abc\n")
    assert main(["diagnose", str(path), "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: cannot read {path} as a cloud: expected numbers") and "cloud.path" not in err


# ------------------------------------------------------------------ a hostile user's round (2026-12-25)


def _lattice_csv(path, flags: bool):
    g = (np.arange(40) + 0.5) / 40
    x = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    path.write_text(("x,y,fixed\n" if flags else "x,y\n")
                    + "\n".join(f"{float(a)!r},{float(b)!r}" + (",0" if flags else "") for a, b in x))
    return x


def test_a_fixed_column_of_zeros_is_no_flags_and_the_edge_is_still_reported_apart(tmp_path):
    """A fixed column with no fixed node switched the edge detection off: the interior then held the edge (mean 1.8
    on a lattice where the interior's is 1e-13)."""
    _lattice_csv(tmp_path / "flags.csv", True)
    _lattice_csv(tmp_path / "plain.csv", False)
    a = prepare(tmp_path / "flags.csv", 2, support_radius_factor=2.0, h_factor=1.2, h=None)
    b = prepare(tmp_path / "plain.csv", 2, support_radius_factor=2.0, h_factor=1.2, h=None)
    assert a.near_edge.sum() > 400 and np.array_equal(a.near_edge, b.near_edge)
    assert any("a fixed column with no fixed node" in n for n in a.notes)


def test_edge_nodes_by_chunks_match_a_dense_distance_matrix(monkeypatch):
    """edge_nodes searches EDGE_CHUNK nodes at a time (8 kB a node in 3D at once before); the mean offsets are
    those of a dense distance matrix."""
    from taichi_sph.app import diagnose

    rng = np.random.default_rng(3)
    for n, d in ((1500, 2), (1200, 3)):
        x = rng.random((n, d))
        dx = (1 / n) ** (1 / d)
        diff = x[None, :, :] - x[:, None, :]
        near = np.linalg.norm(diff, axis=2) <= diagnose.EDGE_RADIUS * dx
        np.fill_diagonal(near, False)
        count = near.sum(1)
        mean = np.linalg.norm((diff * near[:, :, None]).sum(1), axis=1) / np.maximum(count, 1)
        expected = (mean > diagnose.EDGE_OFFSET * dx) | (count == 0)
        monkeypatch.setattr(diagnose, "EDGE_CHUNK", 333)   # several chunks, the last one short
        assert expected.sum() > 50 and np.array_equal(edge_nodes(x, dx), expected)


def _small_npz(path):
    make_cloud("halton", 2, 400, [[0, 0], [1, 1]], layers=2, seed=1).save(path)
    return path


@pytest.mark.parametrize("name", ["price_$5_to_$10.npz", "ok\udcfe.npz"])
def test_a_file_name_that_is_no_plain_title_is_drawn_as_written(tmp_path, capsys, name):
    """A '$' pair in the file's name was read as mathtext, a byte that is not UTF-8 could not be drawn: both a bare
    traceback after the whole computation, and no output kept."""
    from taichi_sph.app.cli import main

    path = _small_npz(tmp_path / "c.npz").rename(tmp_path / name)
    assert main(["diagnose", str(path), "--gradient", "class", "--out", str(tmp_path / "d")]) == 0
    assert (tmp_path / "d" / "stokes_map.png").stat().st_size > 10_000


def test_a_failure_while_diagnosing_is_named_exit_1_not_a_traceback(tmp_path, capsys, monkeypatch):
    from taichi_sph.app import diagnose
    from taichi_sph.app.cli import main

    path = _small_npz(tmp_path / "c.npz")

    def broken(*args, **kwargs):
        raise RuntimeError("the disk said no")

    monkeypatch.setattr(diagnose, "diagnose", broken)
    assert main(["diagnose", str(path), "--out", str(tmp_path / "d")]) == 1
    err = capsys.readouterr().err
    assert "error during the diagnosis: RuntimeError: the disk said no" in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.npz"]


@pytest.mark.parametrize("out", ["/", "//", "/."])
def test_out_of_the_root_folder_is_refused_by_name(tmp_path, capsys, out):
    from taichi_sph.app.cli import main

    path = _small_npz(tmp_path / "c.npz")
    assert main(["diagnose", str(path), "--out", out, "--force"]) == 2
    err = capsys.readouterr().err
    assert "error: --out /" in err and "contains the current folder" in err and "(or name:)" not in err


def test_a_refused_diagnosis_makes_no_folder(tmp_path, capsys, monkeypatch):
    """The lock's folder was made before the file was read: a refusal left deep/a/b (and outputs/) behind."""
    from taichi_sph.app.cli import main

    (tmp_path / "empty.csv").write_text("")
    monkeypatch.chdir(tmp_path)
    assert main(["diagnose", "empty.csv", "--out", "deep/a/b/c"]) == 2
    assert main(["diagnose", "empty.csv"]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty.csv"]
    (tmp_path / "deep").mkdir()   # a folder that was there stays, empty as it was
    assert main(["diagnose", "empty.csv", "--out", "deep/a/b/c"]) == 2
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["deep", "empty.csv"]


def test_an_r1_refusal_names_diagnose_s_options(tmp_path, capsys):
    from taichi_sph.app.cli import main

    x = np.random.default_rng(0).random((300, 2))
    x[:, 1] = np.round(x[:, 1] * 4) / 4 + 1e-3 * x[:, 0]   # rows of nodes: many B matrices nearly singular
    path = tmp_path / "rows.csv"
    path.write_text("x,y\n" + "\n".join(f"{float(a)!r},{float(b)!r}" for a, b in x))
    assert main(["diagnose", str(path), "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert "singular" in err and "--gradient class,r0" in err and "boundary layers" not in err


def test_a_diagnosis_beyond_the_memory_is_refused_before_it_starts(tmp_path, capsys, monkeypatch):
    from taichi_sph.app import budget
    from taichi_sph.app.cli import main

    # the estimate against the peaks measured with /usr/bin/time (docs/bad_input.md): an upper estimate, within 1.5x
    for n, dim, peak in ((10**6, 2, 548e6), (2 * 10**5, 3, 323e6)):
        assert peak <= budget.check_diagnose(n, dim, "c", available=1e12) <= 1.5 * peak
    path = _small_npz(tmp_path / "c.npz")
    monkeypatch.setattr(budget, "available_bytes", lambda: 0.2 * budget.GIB)
    assert main(["diagnose", str(path), "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert "c.npz: diagnosing its 576 nodes needs about 0.25 GiB, more than the 0.2 GiB" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.npz"]


def test_a_relaxed_cloud_says_what_it_was_relaxed_for(tmp_path):
    """A hostile user's find: a cloud relaxed at h = 1.5 dx to max 0.26 was reported by diagnose (h = 1.2 dx) at max
    1.04 with no hint why: relaxed_cloud.npz did not record the kernel, h or gradient. It now does, and every reader
    of the file (diagnose, a run's cloud notes) says so; a damaged record is no note."""
    import json

    import yaml

    from taichi_sph.app.cli import main
    from taichi_sph.core.readers import read_cloud, relaxed_note

    scene = {"name": "r", "dim": 2, "runtime": {"arch": "cpu"}, "cloud": {"layout": "halton", "n": 400},
             "kernel": {"h_factor": 1.5}, "relax": {"gradient": "class", "threshold": 0.5, "method": "fire"},
             "outputs": {"image": False, "plots": False}}
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(scene))
    assert main(["run", str(tmp_path / "s.yaml"), "--out", str(tmp_path / "r"), "--quiet"]) == 0
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())
    relaxed = tmp_path / "r" / "relaxed_cloud.npz"
    assert main(["diagnose", str(relaxed), "--out", str(tmp_path / "d")]) == 0
    notes = json.loads((tmp_path / "d" / "metrics.json").read_text())["notes"]
    h = m["cloud"]["h"]
    want = (f"relaxed by taichi_sph for class with wendland_c2, h = {h:.6g} (1.5 dx), to max "
            f"{m['relax']['final']['max']:.4g} (threshold 0.5)")
    assert any(n.startswith(want) for n in notes), notes
    assert read_cloud(relaxed).notes == [n for n in notes if n.startswith("relaxed by")]
    assert relaxed_note(np.array("{not json")) == [] and relaxed_note(np.array('{"gradient": "class"}')) == []
    assert relaxed_note(np.array("[1, 2]")) == []   # a file someone else wrote: not a mapping


def test_diagnose_writes_cloud_vtu_unless_told_not_to(tmp_path, capsys):
    """cloud.vtu is 55-65 MB for 10^6 nodes, written by every diagnose: --no-vtk leaves it out, and the numbers of
    metrics.json are the same either way."""
    import json

    from taichi_sph.app.cli import main

    path = tmp_path / "c.npz"
    make_cloud("halton", 2, 900, [[0, 0], [1, 1]], layers=2, seed=4).save(path)
    assert main(["diagnose", str(path), "--out", str(tmp_path / "with"), "--quiet"]) == 0
    assert main(["diagnose", str(path), "--out", str(tmp_path / "without"), "--no-vtk", "--quiet"]) == 0
    assert (tmp_path / "with" / "cloud.vtu").is_file() and not (tmp_path / "without" / "cloud.vtu").exists()
    stokes = [json.loads((tmp_path / d / "metrics.json").read_text())["stokes"] for d in ("with", "without")]
    assert stokes[0] == stokes[1] and stokes[0]["class"]["all"]["max"] > 0
