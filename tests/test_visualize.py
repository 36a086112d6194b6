"""ssd_jax.depth.visualize: the colour range, and save_depth_png's figure (map, colour bar, points)."""

import subprocess
import sys
from pathlib import Path

import matplotlib
import numpy as np
import pytest
from PIL import Image

from ssd_jax.depth.visualize import colorize_depth, depth_value_range, save_depth_png, upscale

pytestmark = pytest.mark.core

ROOT = Path(__file__).resolve().parents[1]


def _rgb(x) -> np.ndarray:
    return np.round(np.asarray(matplotlib.colormaps["Spectral"](x))[:3] * 255)


def test_value_range_percentile_fixed_and_degenerate():
    d = np.arange(101, dtype=np.float64)  # 0..100: the 2nd..98th percentiles are 2 and 98
    assert depth_value_range(d) == pytest.approx((2.0, 98.0))
    assert depth_value_range(d, percentiles=(0, 100)) == pytest.approx((0.0, 100.0))
    assert depth_value_range(d, (1, 5)) == (1.0, 5.0)  # fixed: the values do not matter
    with_nan = np.append(d, [np.nan, np.inf, -np.inf])
    assert depth_value_range(with_nan) == pytest.approx((2.0, 98.0))  # non-finite values left out
    assert depth_value_range(d, valid=d >= 50) == pytest.approx((51.0, 99.0))
    assert depth_value_range(np.full(5, np.nan)) == (0.0, 1.0)
    assert depth_value_range(np.full(5, 0.5)) == pytest.approx((0.495, 0.505))  # widened to 1 cm
    assert depth_value_range(np.full(5, 40.0)) == pytest.approx((39.8, 40.2))  # ... or 1 %, the wider
    for bad in [(5, 1), (2, 2), (0, np.nan), (1,), "ab"]:
        with pytest.raises(ValueError, match="value_range"):
            depth_value_range(d, bad)


def test_colorize_depth_is_the_bare_map():
    d = np.linspace(0, 100, 101).reshape(1, 101)
    rgb = colorize_depth(d)
    assert rgb.shape == (1, 101, 3) and rgb.dtype == np.uint8
    np.testing.assert_allclose(rgb[0, 2], _rgb(0.0), atol=1)  # 2nd percentile: red end
    np.testing.assert_allclose(rgb[0, 98], _rgb(1.0), atol=1)
    np.testing.assert_allclose(colorize_depth(d, value_range=(0, 100))[0, 50], _rgb(0.5), atol=1)


def test_upscale_small_maps_only():
    assert upscale(64, 64) == 4 and upscale(30, 45) == 9 and upscale(192, 256) == 2
    assert upscale(480, 640) == 1 and upscale(1024, 2048) == 1
    assert upscale(8, 2048) == 1  # the long side would pass 2048 px


def test_save_depth_png_map_colour_bar_points_and_grey(tmp_path):
    h, w = 64, 64
    d = np.full((h, w), 1.0)
    d[:, 32:] = 5.0
    d[:8, :8] = np.nan
    pts = np.zeros((h, w))
    pts[40, 48] = 1.0  # a near point on the far half
    pts[10, 10] = np.nan  # missing
    fig = save_depth_png(tmp_path / "d.png", d, value_range=(1, 5), points=pts)
    assert len(fig.axes) == 2  # the map and its colour bar
    bar = fig.axes[1]
    assert bar.get_ylabel() == "depth [m]" and bar.get_ylim() == pytest.approx((1.0, 5.0))
    img = np.asarray(Image.open(tmp_path / "d.png").convert("RGB")).astype(int)
    k, pad = 4, 8  # 64 px upscaled 4x; the map 8 px from the top left corner
    assert img.shape == (2 * pad + h * k, pad + w * k + 10 + 16 + 62, 3)

    def at(i, j):  # the centre of map pixel (i, j)
        return img[pad + k * i + k // 2, pad + k * j + k // 2]

    np.testing.assert_allclose(at(20, 10), _rgb(0.0), atol=2)  # 1 m: red end
    np.testing.assert_allclose(at(20, 50), _rgb(1.0), atol=2)  # 5 m: blue end
    np.testing.assert_allclose(at(2, 2), [153, 153, 153], atol=2)  # NaN: grey
    np.testing.assert_allclose(at(40, 48), _rgb(0.0), atol=12)  # the point, in its own colour
    np.testing.assert_allclose(at(10, 10), _rgb(0.0), atol=2)  # a NaN point is not drawn
    # The colour bar: the far end at its top, the near end at its bottom.
    x = pad + w * k + 10 + 8
    np.testing.assert_allclose(img[pad + 3, x], _rgb(1.0), atol=12)
    np.testing.assert_allclose(img[pad + h * k - 4, x], _rgb(0.0), atol=12)


def test_save_depth_png_grows_with_the_image_and_defaults_to_percentiles(tmp_path):
    rng = np.random.default_rng(0)
    sizes = {}
    for h, w in [(32, 48), (300, 400), (600, 800)]:
        fig = save_depth_png(tmp_path / f"{h}.png", rng.uniform(2, 9, (h, w)))
        sizes[h] = Image.open(tmp_path / f"{h}.png").size
        lo, hi = fig.axes[1].get_ylim()
        assert 2 < lo < 2.3 and 8.7 < hi < 9  # ~ the 2nd..98th percentile of U(2, 9)
    assert sizes[32] == (8 + 48 * 8 + 88, 16 + 32 * 8)  # upscaled 8x to 256 px on the short side
    assert sizes[300] == (8 + 400 + 88, 16 + 300) and sizes[600] == (8 + 800 + 88, 16 + 600)  # native
    flat = save_depth_png(tmp_path / "flat.png", np.ones((8, 2048)))
    assert Image.open(tmp_path / "flat.png").size == (8 + 2048 + 88, 16 + 160)  # the bar stays 160 px tall
    assert flat.axes[1].get_window_extent().height == pytest.approx(160, abs=1)
    with pytest.raises(ValueError, match="differ in shape"):
        save_depth_png(tmp_path / "x.png", np.ones((8, 8)), points=np.ones((4, 4)))


def test_save_depth_png_leaves_the_global_backend_alone(tmp_path):
    code = ("import sys, numpy as np, matplotlib; matplotlib.use('svg'); "
            "from ssd_jax.depth.visualize import save_depth_png; "
            f"save_depth_png({str(tmp_path / 'a.png')!r}, np.ones((16, 16))); "
            "assert matplotlib.get_backend() == 'svg', matplotlib.get_backend(); "
            "assert 'matplotlib.pyplot' not in sys.modules")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "a.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
