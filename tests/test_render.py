"""Images of large clouds: each pixel holds the value of largest magnitude among its nodes (an advection frame: their
mean)."""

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


def test_pixel_means_against_a_loop_over_the_pixels():
    rng = np.random.default_rng(2)
    x = rng.random((3000, 2)) * [1.0, 3.0] - [0.5, 0.0]
    v = rng.random(3000)
    img = render.pixel_means(x, v, (2, 6), (-0.5, 0.5, 0.0, 3.0))
    assert img.shape == (6, 2)
    for j in range(6):
        for i in range(2):
            inside = (x[:, 0] >= i * 0.5 - 0.5) & (x[:, 0] < i * 0.5) & (x[:, 1] >= j * 0.5) & (x[:, 1] < (j + 1) * 0.5)
            assert img[j, i] == pytest.approx(v[inside].mean(), rel=1e-12)
    empty = render.pixel_means(np.array([[0.9, 0.9]]), np.array([0.25]), (2, 2), (0.0, 1.0, 0.0, 1.0))
    assert empty[1, 1] == 0.25 and np.isnan(empty).sum() == 3


def test_fill_holes_fills_a_lonely_empty_pixel_and_keeps_an_empty_region():
    img = np.arange(36, dtype=float).reshape(6, 6)
    img[2, 2] = np.nan                          # a hole: all 8 neighbours filled
    img[:, 5] = np.nan                          # the outside: an empty column (its pixels see 3 or 5 filled ones)
    img[0, 4] = np.nan                          # a corner pixel next to it: 3 of its 5 neighbours filled
    out = render.fill_holes(img)
    assert out[2, 2] == pytest.approx(np.mean([7, 8, 9, 13, 15, 19, 20, 21]))
    assert np.isnan(out[:, 5]).all() and np.isnan(out[0, 4])
    keep = ~np.isnan(img)
    assert (out[keep] == img[keep]).all()


def test_a_large_advection_frame_is_the_image_of_its_pixel_means(monkeypatch):
    monkeypatch.setattr(render, "RASTER_NODES", 1000)
    rng = np.random.default_rng(3)
    x = rng.random((4000, 2))
    fixed = np.zeros(4000, bool)
    fixed[:50] = True
    colour = x[:, 1].copy()                   # the initial y: each pixel row's mean is near its height
    fig = render._frame_figure(x, fixed, colour, "", [[0, 0], [1, 1]], 200)
    (ax,) = fig.axes
    (image,) = ax.images
    data = np.asarray(image.get_array(), float)
    y = x[~fixed, 1]
    edges = y.min() + (y.max() - y.min()) * np.arange(data.shape[0] + 1) / data.shape[0]   # the image's pixel rows
    row = np.clip(((y - y.min()) / (y.max() - y.min()) * data.shape[0]).astype(int), 0, data.shape[0] - 1)
    col = np.clip(((x[~fixed, 0] - x[~fixed, 0].min()) / np.ptp(x[~fixed, 0]) * data.shape[1]).astype(int), 0,
                  data.shape[1] - 1)
    held = np.zeros(data.shape, bool)
    held[row, col] = True                     # the pixels a node falls in hold its row's colours; the others
    filled = ~np.isnan(data)                  # (fill_holes) their neighbours', a row away at most
    low, high = np.broadcast_to(edges[:-1, None], data.shape), np.broadcast_to(edges[1:, None], data.shape)
    assert (data[held] >= low[held] - 1e-12).all() and (data[held] <= high[held] + 1e-12).all()
    step = edges[1] - edges[0]
    assert (data[filled] >= low[filled] - step - 1e-12).all() and (data[filled] <= high[filled] + step + 1e-12).all()
    assert 0.0 < data[filled].min() and data[filled].max() < 1.0       # means, not extremes of the colour map's ends
    assert len(ax.collections) == 1           # the fixed nodes are a scatter, above the image
    monkeypatch.setattr(render, "RASTER_NODES", 10_000)
    small = render._frame_figure(x, fixed, colour, "", [[0, 0], [1, 1]], 200)
    assert not small.axes[0].images and len(small.axes[0].collections) == 2
    import matplotlib.pyplot as plt
    plt.close(fig)
    plt.close(small)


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


@pytest.mark.filterwarnings("error")
def test_a_plot_of_one_point_has_a_range_around_it():
    """A study of one run (--runs 0) warned 'Attempting to set identical low and high xlims' through --quiet."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot([0.05], [0.1], "o")
    render._axes(ax, "dx", "error", "")
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    assert x0 < 0.05 < x1 and y0 < 0.1 < y1 and x1 / x0 == pytest.approx(4.0)
    plt.close(fig)


@pytest.mark.parametrize("fps, delay_ms", [(12, 80), (2, 500), (0.5, 2000)])
def test_a_gif_plays_at_its_frames_per_second(tmp_path, fps, delay_ms):
    """A hostile user's find: every frame had delay 0 whatever advect.gif_fps said (imageio's duration is in
    milliseconds, and 1/fps was given). A GIF stores hundredths of a second: 1000/12 ms is kept as 80."""
    from PIL import Image

    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (30, 40, 3), dtype=np.uint8) for _ in range(4)]
    with Image.open(render.write_gif(frames, tmp_path / "a.gif", fps=fps)) as im:
        assert im.n_frames == 4 and im.size == (40, 30) and im.info["loop"] == 0
        delays = []
        for k in range(im.n_frames):
            im.seek(k)
            delays.append(im.info["duration"])
            assert np.array_equal(np.asarray(im.convert("RGB")).shape, frames[k].shape)
    assert delays == [delay_ms] * 4


def test_a_3d_cloud_shows_only_the_fixed_nodes_outside_its_moving_nodes_projection():
    """A hostile user's 3D picture at 10^6 nodes: the fixed layers below and above the cloud projected a grid of
    grey crosses over the whole (x, y) picture. Only the layers beside it are drawn now: on a 3D lattice box those
    whose x or y lies outside the moving nodes' range."""
    import matplotlib.pyplot as plt

    from taichi_sph.core.layouts import make_cloud

    a = make_cloud("cartesian", 3, 1000, [[0, 0, 0], [1, 1, 1]], layers=2)
    fig, ax = plt.subplots()
    render.draw_cloud(ax, fig, a.x, a.fixed, None)
    crosses = ax.collections[0].get_offsets()
    moving = a.x[~a.fixed, :2]
    inside = np.all((crosses >= moving.min(axis=0)) & (crosses <= moving.max(axis=0)), axis=1)
    beside = a.fixed & ((a.x[:, :2] < moving.min(axis=0)) | (a.x[:, :2] > moving.max(axis=0))).any(axis=1)
    assert not inside.any() and len(crosses) == beside.sum() > 0
    assert beside.sum() < a.fixed.sum()            # the layers below and above are left out
    plt.close(fig)


def test_a_3d_lattice_is_rastered_at_the_resolution_of_its_columns():
    """A 3D lattice of m^3 nodes projects onto m^2 columns: at 480^2 pixels 96 % of a 100^3 frame was white (a
    hostile user's 3D advection). The image is halved until its held pixels lie beside each other: here at most
    2 m^2 pixels, where twice the side would be more. A dense 2D cloud, a thin annulus and a circle of points keep
    RASTER_PIXELS (the first rule, half the pixels of 8 x 8 blocks held, drew a 0.01-wide annulus at 15^2)."""
    from taichi_sph.core.layouts import make_cloud

    m = 60
    x = make_cloud("cartesian", 3, m**3, [[0, 0, 0], [1, 1, 1]], layers=0).x
    extent = (x[:, 0].min(), x[:, 0].max(), x[:, 1].min(), x[:, 1].max())
    nx, ny = render.raster_shape(x, extent)
    assert nx == ny and nx * ny <= 2 * m * m < 4 * nx * ny
    rng = np.random.default_rng(0)
    full = (render.RASTER_PIXELS, render.RASTER_PIXELS)
    assert render.raster_shape(rng.random((400_000, 2)), (0, 1, 0, 1)) == full
    t = rng.uniform(0, 2 * np.pi, 300_000)
    for width in (0.01, 0.0):   # a thin annulus, and points on a circle
        r = np.sqrt(rng.uniform((0.5 - width) ** 2, 0.25, len(t)))
        assert render.raster_shape(np.c_[r * np.cos(t), r * np.sin(t)], (-0.5, 0.5, -0.5, 0.5)) == full


@pytest.mark.parametrize("raster", [False, True])
def test_a_thin_cloud_is_drawn_with_its_short_axis_stretched(monkeypatch, raster):
    """A 1000:1 box drawn to scale was a line, its y ticks printed over each other (a hostile user's picture). Beyond
    MAX_ASPECT the short axis is stretched so that the picture is MAX_ASPECT to 1, and its label says by how much;
    a raster counts its pixels on the stretched picture (a scatter and an image alike)."""
    import matplotlib.pyplot as plt

    if raster:
        monkeypatch.setattr(render, "RASTER_NODES", 1000)
    rng = np.random.default_rng(3)
    x = rng.random((4000, 2)) * [100.0, 0.1]
    ratio = np.ptp(x[:, 0]) / np.ptp(x[:, 1])
    assert render.stretch_of(x) == (1, pytest.approx(ratio / render.MAX_ASPECT))
    assert render.stretch_of(x[:, ::-1]) == (0, pytest.approx(ratio / render.MAX_ASPECT))
    assert render.stretch_of(np.array([[0.0, 0.0], [8.0, 1.0]]))[1] == 1.0     # 8:1 or less: to scale
    assert render.stretch_of(np.array([[0.0, 0.0], [16.0, 1.0]])) == (1, 2.0)
    fig, ax = plt.subplots()
    render.draw_cloud(ax, fig, x, np.zeros(len(x), bool), x[:, 0])
    assert ax.get_box_aspect() == pytest.approx(1 / render.MAX_ASPECT)
    factor = render.stretch_of(x)[1]
    assert ax.get_ylabel() == f"y (stretched {factor:.3g}x)" and ax.get_xlabel() == "x"
    if raster:
        ny, nx = np.asarray(ax.images[0].get_array()).shape
        assert nx / ny == pytest.approx(render.MAX_ASPECT, rel=0.1)   # to scale it was 1000 x 1 pixels
    fig2, ax2 = plt.subplots()
    render.draw_cloud(ax2, fig2, x[:, ::-1], np.zeros(len(x), bool), None)   # tall: x stretched
    assert ax2.get_box_aspect() == pytest.approx(render.MAX_ASPECT) and ax2.get_xlabel().startswith("x (stretched")
    plt.close(fig)
    plt.close(fig2)
