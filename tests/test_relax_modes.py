"""The measures of benchmarks/relax_modes.py (docs/relax.md, "Smooth or local?") on fields with known answers."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import relax_modes  # noqa: E402


def lattice(m: int) -> tuple[np.ndarray, float]:
    """An m x m lattice of cell centres in the unit square, and its spacing."""
    dx = 1.0 / m
    t = (np.arange(m) + 0.5) * dx
    return np.stack(np.meshgrid(t, t, indexing="ij"), axis=-1).reshape(-1, 2), dx


def test_block_means_carry_all_of_a_constant_field_and_none_of_a_checkerboard():
    x, dx = lattice(64)
    constant = np.tile([0.3, -1.2], (len(x), 1))
    assert relax_modes.block_share(x, constant, 8 * dx) == pytest.approx(1.0, rel=1e-12)
    ij = np.floor(x / dx).astype(int)
    sign = np.where((ij[:, 0] + ij[:, 1]) % 2 == 0, 1.0, -1.0)[:, None]
    assert relax_modes.block_share(x, sign * constant, 8 * dx) == pytest.approx(0.0, abs=1e-12)


def test_white_noise_block_share_is_about_one_over_the_block_side():
    x, dx = lattice(256)
    f = np.random.default_rng(1).standard_normal((len(x), 2))
    for b in (4, 8, 16):
        assert relax_modes.block_share(x, f, b * dx) == pytest.approx(1.0 / b, rel=0.15)


@pytest.mark.parametrize("field, expect", [("rotation", "curl"), ("expansion", "div")])
def test_the_smoothing_keeps_a_linear_field_and_the_ratio_tells_rotation_from_expansion(field, expect):
    x, dx = lattice(128)
    y = x - 0.5
    d = np.stack([-y[:, 1], y[:, 0]], 1) if field == "rotation" else y.copy()
    grid, at_nodes, inner = relax_modes.smoothed(x, 1e-2 * d, 4 * dx, dx)
    centre = np.max(np.abs(y), axis=1) < 0.25
    assert np.abs(at_nodes[centre] - 1e-2 * d[centre]).max() < 1e-3 * 1e-2 * 0.25 * 2   # linear: kept (interior)
    _, ratio = relax_modes.curl_over_div(grid, inner)
    assert (ratio > 1e3) if expect == "curl" else (ratio < 1e-3)
