"""benchmarks/bench_relax.py's repeats (--rounds): the best run, every repeat's times, converged repeats that
disagree refused, capped ones kept at the furthest."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_relax  # noqa: E402


def _run(wall, cpu, iterations=542, tag="", converged=True):
    return {"n": 100000, "gradient": "class", "method": "active", "iterations": iterations, "evaluations": 564,
            "equivalent": 383.0, "converged": converged, "wall": wall, "cpu": cpu, "tag": tag}


def test_best_run_keeps_the_least_wall_and_every_repeat():
    best = bench_relax.best_run([_run(7.3, 9.9, tag="a"), _run(6.6, 10.2, tag="b"), _run(7.0, 9.4, tag="c")])
    assert best["tag"] == "b" and best["wall"] == 6.6
    assert best["cpu"] == 9.4                       # the least CPU time of the repeats, not the fastest run's
    assert best["walls"] == [7.3, 6.6, 7.0] and best["cpus"] == [9.9, 10.2, 9.4]
    assert bench_relax._time(best, "wall") == "6.6 [7]"
    assert bench_relax._time(_run(6.6, 9.4), "wall") == "6.6"   # one run: no median


def test_repeats_with_other_counts_are_refused():
    with pytest.raises(RuntimeError, match="differ"):
        bench_relax.best_run([_run(7.3, 9.9), _run(6.6, 10.2, iterations=543)])


def test_capped_repeats_keep_the_one_that_got_furthest():
    """A run stopped by the time budget has machine-dependent counts: no refusal, the furthest repeat kept."""
    best = bench_relax.best_run([_run(900.0, 1500.0, iterations=9000, converged=False, tag="a"),
                                 _run(900.0, 1450.0, iterations=9500, converged=False, tag="b")])
    assert best["tag"] == "b" and best["iterations"] == 9500 and best["walls"] == [900.0, 900.0]
