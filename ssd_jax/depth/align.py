"""Vectorised least-squares scale and shift: metric = scale * pred + shift over valid points."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def fit_scale_shift(pred: jax.Array, target: jax.Array, valid: jax.Array):
    """Closed-form least squares per sample, no loop over the batch.

    pred, target ``[B, ...]``; valid ``[B, ...]`` bool. Minimises
    ``sum_valid (scale * pred + shift - target)^2``; computed on centred sums (stable when
    pred has a large offset). Returns ``(scale [B], shift [B], degenerate [B] bool)``.
    Degenerate samples never give NaN: no valid point -> (1, 0); one point or a constant
    prediction over the valid points -> (0, mean target), the best constant fit.
    """
    b = pred.shape[0]
    p = pred.reshape(b, -1).astype(jnp.float32)
    t = target.reshape(b, -1).astype(jnp.float32)
    m = valid.reshape(b, -1).astype(jnp.float32)
    t = jnp.where(m > 0, t, 0.0)  # NaN/inf at invalid pixels must not leak into the sums
    p = jnp.where(m > 0, p, 0.0)
    n = m.sum(1)
    n_safe = jnp.maximum(n, 1.0)
    mp = (m * p).sum(1) / n_safe
    mt = (m * t).sum(1) / n_safe
    dp = m * (p - mp[:, None])
    dt = m * (t - mt[:, None])
    var = (dp * dp).sum(1)
    cov = (dp * dt).sum(1)
    scale_of_p = (m * p * p).sum(1) + 1.0
    degenerate = (n < 2) | (var <= 1e-12 * scale_of_p)
    scale = jnp.where(degenerate, 0.0, cov / jnp.where(degenerate, 1.0, var))
    shift = mt - scale * mp
    scale = jnp.where(n == 0, 1.0, scale)
    shift = jnp.where(n == 0, 0.0, shift)
    return scale, shift, degenerate


def align(pred: jax.Array, target: jax.Array, valid: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``scale * pred + shift`` with the least-squares fit; also returns the degenerate flags."""
    scale, shift, degenerate = fit_scale_shift(pred, target, valid)
    shape = (pred.shape[0],) + (1,) * (pred.ndim - 1)
    return scale.reshape(shape) * pred + shift.reshape(shape), degenerate
