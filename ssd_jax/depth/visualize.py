"""Colour-mapped depth: a bare colour map (:func:`colorize_depth`) and a readable PNG figure with a
colour bar in metres and, optionally, the sparse points overlaid (:func:`save_depth_png`).

Figures are drawn with ``matplotlib.figure.Figure`` on an Agg canvas directly, never through
pyplot: a user's (or notebook's) global matplotlib backend is left as it is.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

DEPTH_CMAP = "Spectral"  # near = red end
MISSING_GREY = "0.6"  # non-finite pixels
POINT_EDGE = (0.08, 0.08, 0.08, 0.9)  # thin dark edge around the sparse points
MIN_SHORT_SIDE_PX = 256  # smaller maps are upscaled (nearest) to at least this on their short side
MAX_UPSCALED_LONG_SIDE_PX = 2048  # ... unless that would make the long side longer than this
FONT_PT = 10
DPI = 100


def depth_value_range(depth: np.ndarray, value_range: tuple[float, float] | None = None, *,
                      valid: np.ndarray | None = None, percentiles: tuple[float, float] = (2, 98)) -> tuple[float, float]:
    """The colour range ``(lo, hi)`` in metres, ``lo < hi``: ``value_range`` as given (two finite
    numbers, ``lo < hi``; images drawn with the same one compare), else the ``percentiles`` of the
    finite values of ``depth`` (and ``valid``); ``(0, 1)`` when there are none. A constant map is
    widened to 1 cm (or 1 %) around its value."""
    if value_range is not None:
        try:
            lo, hi = (float(v) for v in value_range)
        except (TypeError, ValueError):
            raise ValueError(f"value_range must be two numbers (lo, hi) in metres, got {value_range!r}") from None
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"value_range must be finite with lo < hi, got ({lo}, {hi})")
        return lo, hi
    d = np.asarray(depth, np.float64)
    m = np.isfinite(d)
    if valid is not None:
        m &= np.asarray(valid, bool)
    if not m.any():
        return 0.0, 1.0
    lo, hi = (float(v) for v in np.percentile(d[m], percentiles))
    if hi <= lo:
        half = 0.5 * max(0.01, 0.01 * abs(lo))
        lo, hi = lo - half, hi + half
    return lo, hi


def depth_cmap(name: str = DEPTH_CMAP):
    """The colour map with non-finite (masked) values in a neutral grey."""
    import matplotlib

    return matplotlib.colormaps[name].with_extremes(bad=MISSING_GREY)


def colorize_depth(depth: np.ndarray, cmap: str = DEPTH_CMAP, value_range: tuple[float, float] | None = None) -> np.ndarray:
    """``[H, W]`` metres -> ``[H, W, 3]`` uint8, near = red end, 2nd..98th percentile range (or
    ``value_range``); no colour bar (see :func:`save_depth_png`)."""
    import matplotlib

    d = np.asarray(depth, np.float64)
    finite = np.isfinite(d)
    lo, hi = depth_value_range(d, value_range)
    t = np.clip((d - lo) / (hi - lo), 0, 1)
    rgb = matplotlib.colormaps[cmap](np.where(finite, t, 0.0))[..., :3]
    return (rgb * 255 + 0.5).astype(np.uint8)


def new_figure(width_in: float, height_in: float, dpi: int = DPI):
    """A pyplot-free figure on an Agg canvas (``fig.savefig`` writes PNG without touching the
    global backend)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def show_depth(ax, depth: np.ndarray, norm, cmap):
    """``depth`` on ``ax`` (non-finite pixels grey), nearest interpolation, no axis decorations."""
    im = ax.imshow(np.ma.masked_invalid(np.asarray(depth, np.float64)), cmap=cmap, norm=norm, interpolation="nearest")
    ax.set_axis_off()
    return im


def draw_points(ax, points: np.ndarray, norm, cmap, pixel_px: float) -> int:
    """The sparse points of ``points`` (``[H, W]`` metres, 0 / non-finite = missing) as dots coloured
    by ``cmap`` with a thin dark edge, sized for one image pixel drawn ``pixel_px`` wide. Returns how
    many were drawn."""
    p = np.asarray(points, np.float64)
    ys, xs = np.nonzero(np.isfinite(p) & (p > 0))
    if len(ys):
        diameter_px = max(4.0, 1.5 * pixel_px)
        size_pt2 = (diameter_px * 72.0 / ax.figure.dpi) ** 2
        ax.scatter(xs, ys, c=p[ys, xs], cmap=cmap, norm=norm, s=size_pt2, edgecolors=[POINT_EDGE],
                   linewidths=0.5, marker="o")
    h, w = p.shape
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    return len(ys)


def upscale(h: int, w: int) -> int:
    """The integer factor an ``h x w`` map is drawn at: 1 (native) unless its short side is under
    :data:`MIN_SHORT_SIDE_PX`, and never so much that the long side passes
    :data:`MAX_UPSCALED_LONG_SIDE_PX`."""
    want = math.ceil(MIN_SHORT_SIDE_PX / max(1, min(h, w)))
    return max(1, min(want, MAX_UPSCALED_LONG_SIDE_PX // max(1, max(h, w))))


def depth_figure(depth: np.ndarray, *, value_range: tuple[float, float] | None = None, points: np.ndarray | None = None,
                 cmap: str = DEPTH_CMAP):
    """The figure :func:`save_depth_png` writes: the map at its native pixel size (small maps
    upscaled, see :func:`upscale`) with a colour bar labelled ``depth [m]`` beside it."""
    from matplotlib.colors import Normalize

    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"depth must be [H, W], got shape {d.shape}")
    if points is not None and np.shape(points) != d.shape:
        raise ValueError(f"points {np.shape(points)} and depth {d.shape} differ in shape")
    h, w = d.shape
    k = upscale(h, w)
    pw, ph = w * k, h * k  # the map's panel, pixels
    pad, gap, bar_w, labels_w = 8, 10, 16, 62  # pixels: margins, map -> bar, bar, its ticks and label
    bar_h = max(ph, 160)  # a bar stays readable beside a very flat map
    fw, fh = pad + pw + gap + bar_w + labels_w, 2 * pad + bar_h
    fig = new_figure(fw / DPI, fh / DPI)
    ax = fig.add_axes([pad / fw, (pad + (bar_h - ph) / 2) / fh, pw / fw, ph / fh])
    cax = fig.add_axes([(pad + pw + gap) / fw, pad / fh, bar_w / fw, bar_h / fh])
    cm = depth_cmap(cmap)
    norm = Normalize(*depth_value_range(d, value_range))
    im = show_depth(ax, d, norm, cm)
    if points is not None:
        draw_points(ax, points, norm, cm, k)
    bar = fig.colorbar(im, cax=cax)
    bar.set_label("depth [m]", fontsize=FONT_PT)
    bar.ax.tick_params(labelsize=FONT_PT - 1)
    return fig


def save_depth_png(path: str | Path, depth: np.ndarray, *, value_range: tuple[float, float] | None = None,
                   points: np.ndarray | None = None):
    """``depth`` (``[H, W]`` metres) as a PNG figure: the map (Spectral, near = red end,
    non-finite pixels grey) at about its native pixel size, small maps upscaled to at least
    :data:`MIN_SHORT_SIDE_PX` on the short side, and a colour bar ``depth [m]``. The colour range
    is ``value_range=(lo, hi)`` metres (fixed: images compare) or the 2nd..98th percentile of the
    finite values. ``points``: an ``[H, W]`` sparse depth map in metres (0 / NaN = missing), drawn
    as dots in the same colours. Returns the figure (two axes: the map and the bar)."""
    fig = depth_figure(depth, value_range=value_range, points=points)
    fig.savefig(path, format="png", dpi=DPI)
    return fig
