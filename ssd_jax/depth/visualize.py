"""Colour-mapped depth PNGs."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def colorize_depth(depth: np.ndarray, cmap: str = "Spectral") -> np.ndarray:
    """``[H, W]`` metres -> ``[H, W, 3]`` uint8, near = red end, 2nd..98th percentile range."""
    import matplotlib

    d = np.asarray(depth, np.float64)
    finite = np.isfinite(d)
    lo, hi = (np.percentile(d[finite], [2, 98]) if finite.any() else (0.0, 1.0))
    t = np.clip((d - lo) / max(hi - lo, 1e-9), 0, 1)
    rgb = matplotlib.colormaps[cmap](np.where(finite, t, 0.0))[..., :3]
    return (rgb * 255 + 0.5).astype(np.uint8)


def save_depth_png(path: str | Path, depth: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(colorize_depth(depth)).save(path, format="PNG")
