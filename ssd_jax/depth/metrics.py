"""Depth-completion metrics in metres over ``gt > 0`` (Marigold-DC's convention)."""

from __future__ import annotations

import numpy as np


def mae_rmse(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> tuple[float, float, int]:
    """Per-image ``(MAE, RMSE, n_pixels)`` over ``gt > 0`` (and ``mask``). No valid pixel:
    ``(nan, nan, 0)`` -- reported, never silently dropped. A non-finite prediction on a valid
    pixel makes the image's metrics NaN."""
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction {pred.shape} and GT {gt.shape} differ in shape")
    m = np.isfinite(gt) & (gt > 0)
    if mask is not None:
        m &= np.asarray(mask, bool)
    n = int(m.sum())
    if n == 0:
        return float("nan"), float("nan"), 0
    err = pred[m] - gt[m]
    return float(np.mean(np.abs(err))), float(np.sqrt(np.mean(err ** 2))), n
