"""The benchmarks' results files and folders (docs/benchmarks.md, "Results files"): a path that holds anything the
benchmark did not write is refused with exit 2 before anything runs, and left as it was; a results file of an
earlier run of the same benchmark is replaced, atomically."""

import argparse
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_diffusion  # noqa: E402
import bench_peer  # noqa: E402
import bench_relax  # noqa: E402
import bench_stokes  # noqa: E402
import harness  # noqa: E402
import work_precision_advect  # noqa: E402


def _refused(main, argv, capsys, *words):
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    for word in words:
        assert word in err
    return err


@pytest.mark.parametrize("main, option, name", [(bench_relax.main, "--json", "r.json"),
                                                (bench_stokes.main, "--json", "s.json"),
                                                (bench_diffusion.main, "--markdown", "d.md")])
def test_a_foreign_file_is_refused_and_untouched(tmp_path, capsys, main, option, name):
    path = tmp_path / name
    path.write_text('{"results": []}')            # valid JSON, but no benchmark wrote it
    _refused(main, [option, str(path)], capsys, option, str(path), "not a results file")
    assert path.read_text() == '{"results": []}'


def test_directories_symlinks_and_missing_folders_are_refused(tmp_path, capsys):
    (tmp_path / "real.json").write_text("x")
    (tmp_path / "link.json").symlink_to(tmp_path / "real.json")
    _refused(bench_relax.main, ["--json", str(tmp_path)], capsys, "is a directory")
    _refused(bench_relax.main, ["--json", str(tmp_path / "link.json")], capsys, "symlink")
    _refused(bench_relax.main, ["--json", str(tmp_path / "no" / "r.json")], capsys, "does not exist")
    assert (tmp_path / "real.json").read_text() == "x"


def test_an_earlier_results_file_of_the_same_benchmark_is_replaced(tmp_path):
    path = tmp_path / "r.json"
    harness.write_results(path, "bench_relax", {"results": [1]})
    assert harness.written_by(path) == "bench_relax"
    ap = argparse.ArgumentParser()
    assert harness.output_file(ap, "--json", path, "bench_relax") == path
    harness.write_results(path, "bench_relax", {"results": [2]})
    assert json.loads(path.read_text())["results"] == [2]
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]     # no temporary left beside it
    with pytest.raises(SystemExit):                                 # bench_relax's file is not bench_stokes's
        harness.output_file(ap, "--json", path, "bench_stokes")


def test_markdown_results_carry_their_marker(tmp_path):
    path = tmp_path / "d.md"
    harness.write_results(path, "bench_diffusion", "## table\n")
    assert path.read_text().splitlines()[1] == "## table"
    assert harness.written_by(path) == "bench_diffusion"
    path.write_text("## my notes\n")
    assert harness.written_by(path) is None


def test_output_folders_take_only_what_the_benchmark_writes(tmp_path, capsys):
    work = tmp_path / "work"
    work.mkdir()
    (work / "cloud_100.npz").write_bytes(b"old")
    ap = argparse.ArgumentParser()
    assert harness.output_folder(ap, "--workdir", work, bench_peer.WORKDIR_FILES) == work
    (work / "notes.txt").write_text("mine")
    with pytest.raises(SystemExit):
        harness.output_folder(ap, "--workdir", work, bench_peer.WORKDIR_FILES)
    out = tmp_path / "out"
    out.mkdir()
    (out / "table.md").write_text("t")
    (out / "thesis.png").write_bytes(b"png")
    _refused(work_precision_advect.main, ["--out", str(out)], capsys, "--out", "thesis.png")
    assert (work / "notes.txt").read_text() == "mine" and (out / "thesis.png").read_bytes() == b"png"


def test_bench_relax_keeps_every_finished_case(tmp_path, monkeypatch):
    """--json is rewritten after every case, so an interrupted run leaves the cases it finished (--from-json)."""
    path = tmp_path / "r.json"
    calls = []

    def run_one(n, g, m, budget, cap, dim, seed=0, report_every=0.0):
        calls.append(m)
        if len(calls) == 3:                                        # the first case after the two warm-ups
            return {"n": n, "gradient": g, "method": m, "iterations": 10, "evaluations": 10, "equivalent": 10.0,
                    "converged": True, "wall": 1.0, "cpu": 1.0, "peak_rss_gb": 0.1, "message": "ok",
                    "crossings": {}, "dim": dim, "seed": seed}
        if len(calls) > 3:
            raise KeyboardInterrupt
        return {}

    monkeypatch.setattr(bench_relax, "run_one", run_one)
    with pytest.raises(KeyboardInterrupt):
        bench_relax.main(["--sizes", "100", "--gradients", "class", "--methods", "fire", "active", "--skip-evals",
                          "--json", str(path)])
    saved = json.loads(path.read_text())
    assert saved["written_by"] == "bench_relax" and saved["complete"] is False
    assert [(r["n"], r["method"]) for r in saved["results"]] == [(100, "fire")]
    assert [r["method"] for r in bench_relax.merged([str(path)])] == ["fire"]
