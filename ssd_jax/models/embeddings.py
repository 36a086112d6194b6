"""Sinusoidal timestep embedding and the UNet's ``time_embedding`` MLP."""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from .layers import Dtype, dense


def timestep_embedding(timesteps: jax.Array, dim: int, flip_sin_to_cos: bool = True,
                       freq_shift: float = 0.0, max_period: float = 10000.0) -> jax.Array:
    """diffusers ``get_timestep_embedding``: ``[B]`` timesteps -> ``[B, dim]`` float32.

    Frequencies ``exp(-log(max_period) * i / (half - freq_shift))``; order [sin, cos], or
    [cos, sin] with ``flip_sin_to_cos`` (SD2). Odd ``dim`` is zero-padded at the end.
    """
    half = dim // 2
    # Static frequency table: float32 exponents as torch forms them, exp in float64 rounded once
    # (at t = 999 an ulp of frequency moves the phase by ~1e-4, so the table must be exact).
    exponent = (np.float32(-math.log(max_period)) * np.arange(half, dtype=np.float32)) / np.float32(half - freq_shift)
    freqs = np.exp(exponent.astype(np.float64)).astype(np.float32)
    args = timesteps.astype(jnp.float32)[:, None] * jnp.asarray(freqs)[None, :]
    sin, cos = jnp.sin(args), jnp.cos(args)
    emb = jnp.concatenate([cos, sin] if flip_sin_to_cos else [sin, cos], axis=-1)
    if dim % 2:
        emb = jnp.pad(emb, ((0, 0), (0, 1)))
    return emb


class TimestepEmbedding(nn.Module):
    """``linear_1`` -> SiLU -> ``linear_2``."""

    time_embed_dim: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        x = dense(self.time_embed_dim, True, self.dtype, "linear_1")(x)
        return dense(self.time_embed_dim, True, self.dtype, "linear_2")(nn.silu(x))
