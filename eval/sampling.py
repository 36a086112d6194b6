"""Deterministic sparse-point sampling, as Marigold-DC does it.

``np.argwhere(valid)``, a shuffle seeded with 2024, the first ``k``: the same points come out on
every run and every machine (numpy's legacy ``RandomState`` stream is frozen).
"""

from __future__ import annotations

import numpy as np

SEED = 2024


def select_points(valid: np.ndarray, k: int, seed: int = SEED) -> np.ndarray:
    """``[H, W]`` bool -> ``[H, W]`` bool with ``min(k, valid.sum())`` of the valid pixels set.

    Same draw as ``np.random.seed(seed); np.random.shuffle(np.argwhere(valid))[:k]``, through a
    private ``RandomState`` so the global numpy state is left alone.
    """
    valid = np.asarray(valid, bool)
    if valid.ndim != 2:
        raise ValueError(f"valid mask must be [H, W], got shape {valid.shape}")
    if k < 0:
        raise ValueError(f"number of points must be >= 0, got {k}")
    idx = np.argwhere(valid)
    np.random.RandomState(seed).shuffle(idx)
    out = np.zeros_like(valid)
    take = idx[:k]
    out[take[:, 0], take[:, 1]] = True
    return out


def sparse_from_gt(gt: np.ndarray, k: int, seed: int = SEED) -> np.ndarray:
    """``k`` points of the valid (``> 0``) GT in metres, 0 elsewhere; float32 ``[H, W]``."""
    gt = np.asarray(gt, np.float32)
    mask = select_points(np.isfinite(gt) & (gt > 0), k, seed)
    return np.where(mask, gt, 0.0).astype(np.float32)
