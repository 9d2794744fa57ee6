"""The defect measures of benchmarks/relax_defects.py (docs/relax.md, "The maximum sits at the defects") on
triangular lattices with known defects."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import relax_defects  # noqa: E402


def triangular(m: int) -> tuple[np.ndarray, float]:
    """A triangular lattice of about m x m nodes in the unit square (rows a sqrt(3)/2 apart, every other shifted by
    a/2), and its spacing a."""
    a = 1.0 / m
    rows = int(1.0 / (a * np.sqrt(3) / 2))
    pts = [((i + 0.5 * (r % 2) + 0.25) * a, (r + 0.5) * a * np.sqrt(3) / 2) for r in range(rows) for i in range(m)]
    return np.array(pts), a


def test_a_perfect_lattice_has_no_defect():
    x, a = triangular(40)
    defect, hops = relax_defects.hops_to_defect(x, np.ones(len(x), bool) & np.all((x > 4 * a) & (x < 1 - 4 * a), 1))
    assert not defect.any() and np.isinf(hops).all()


def test_an_interstitial_makes_three_defects_and_holds_the_largest_values():
    # In lattice triangle (c0, c1, c2) a node at the centroid lies on the circumcircles of the three triangles across
    # its edges; moved a little away from c0 it lies inside the one across edge c1 c2 alone, so that edge flips: the
    # new node has degree 4, c0 and f = c1 + c2 - c0 (the far corner across c1 c2) degree 7, c1 and c2 stay at 6.
    x, a = triangular(40)
    c0 = x[np.argmin(np.linalg.norm(x - 0.5, axis=1))]
    corners = c0 + a * np.array([[0.0, 0.0], [1.0, 0.0], [0.5, np.sqrt(3) / 2]])
    centroid = corners.mean(axis=0)
    x = np.vstack([x, centroid + 0.1 * (centroid - c0)])
    at = [int(np.argmin(np.linalg.norm(x - p, axis=1))) for p in (*corners, corners[1] + corners[2] - c0)]
    moving = np.ones(len(x), bool)
    defect, hops = relax_defects.hops_to_defect(x, moving & np.all((x > 4 * a) & (x < 1 - 4 * a), 1))
    assert set(np.flatnonzero(defect)) == {len(x) - 1, at[0], at[3]}
    assert hops[at[1]] == hops[at[2]] == 1 and hops[len(x) - 1] == 0
    r = np.linalg.norm(x - c0, axis=1)          # largest at c0, then the new node (0.64 a), then c1 (a)
    out = relax_defects.analyse(x, np.stack([np.exp(-r / a), 0 * r], axis=1), moving, a)
    inner = out["inner"]
    assert out["defects"] == pytest.approx(3 / inner)
    hop0 = out["rows"][0]
    assert hop0[1] == pytest.approx(3 / inner) and hop0[2] == pytest.approx(np.exp(-r[defect] / a).mean())
    assert hop0[4] == 1.0          # the 0.1 % largest (two nodes of about 1300) are defects
    assert sum(row[1] for row in out["rows"]) == pytest.approx(1.0)
