"""Images of large clouds: each pixel holds the value of largest magnitude among its nodes."""

import numpy as np
import pytest

from taichi_sph.viz import render


def test_pixel_extremes_against_a_loop_over_the_pixels():
    rng = np.random.default_rng(0)
    x = rng.random((5000, 2)) * [2.0, 1.0]
    v = rng.normal(size=5000)
    img = render.pixel_extremes(x, v, (8, 4), (0.0, 2.0, 0.0, 1.0))
    assert img.shape == (4, 8)
    for j in range(4):
        for i in range(8):
            inside = (x[:, 0] >= i * 0.25) & (x[:, 0] < (i + 1) * 0.25) & (x[:, 1] >= j * 0.25) & \
                     (x[:, 1] < (j + 1) * 0.25)
            assert img[j, i] == v[inside][np.argmax(np.abs(v[inside]))]   # the sign of the extreme kept
    empty = render.pixel_extremes(np.array([[0.1, 0.1]]), np.array([3.0]), (2, 2), (0.0, 1.0, 0.0, 1.0))
    assert empty[0, 0] == 3.0 and np.isnan(empty).sum() == 3


@pytest.mark.parametrize("values", [None, "field"])
def test_a_large_cloud_is_drawn_as_its_pixels(tmp_path, monkeypatch, values):
    import matplotlib.pyplot as plt

    monkeypatch.setattr(render, "RASTER_NODES", 1000)
    rng = np.random.default_rng(1)
    x = rng.random((3000, 2))
    fixed = np.zeros(3000, bool)
    fixed[:100] = True
    v = None if values is None else np.hypot(*(x - 0.5).T)
    fig, ax = plt.subplots()
    render.draw_cloud(ax, fig, x, fixed, v)
    (image,) = ax.images
    data = np.asarray(image.get_array(), float)
    if v is None:
        assert set(np.unique(data[~np.isnan(data)])) == {0.0}
    else:   # the corner pixels hold nodes far from the centre, the centre's pixels nodes near it
        assert np.nanmax(data) == pytest.approx(v[~fixed].max()) and np.nanmin(data) < 0.05
    assert len(ax.collections) == 1           # the fixed nodes are still a scatter, above the image
    plt.close(fig)
