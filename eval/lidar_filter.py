"""LiDAR outlier filter of Conti et al. (2022), as VPP4DC and Marigold-DC apply it to KITTI-DC and DDAD.

For each valid point p (depth > 0) take the ``window x window`` neighbourhood around it and the
minimum depth in it (over depths > 1e-3); every pixel q of that neighbourhood gets
``delta(q) = max(delta(q), D(q) - that minimum)``. Valid pixels with ``delta > threshold`` metres
are dropped: background returns seen through a foreground edge, where the LiDAR and the camera
see past each other.

Both maxima are minimum filters: the minimum over p of (the minimum around p) is a second
minimum filter of the first one, restricted to valid p. That is exact, and vectorised.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import minimum_filter

MIN_DEPTH = 1e-3


def filter_lidar_outliers(depth: np.ndarray, window: int = 7, threshold: float = 1.5) -> np.ndarray:
    """``[H, W]`` sparse metres (0 = missing) -> the same map with outliers set to 0."""
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"sparse depth must be [H, W], got shape {depth.shape}")
    if window < 1 or window % 2 != 1:
        raise ValueError(f"window must be odd and positive, got {window}")
    d = depth.astype(np.float64)
    valid = d > 0
    local_min = minimum_filter(np.where(d > MIN_DEPTH, d, np.inf), size=window, mode="constant", cval=np.inf)
    reach_min = minimum_filter(np.where(valid, local_min, np.inf), size=window, mode="constant", cval=np.inf)
    with np.errstate(invalid="ignore"):
        delta = np.maximum(d - reach_min, 0.0)
    keep = valid & ~(delta > threshold)
    return np.where(keep, depth, 0).astype(depth.dtype)
