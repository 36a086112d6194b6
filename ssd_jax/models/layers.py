"""Building blocks shared by the VAE and the UNet (Flax Linen, NHWC).

Parameter names mirror diffusers (``conv1``, ``norm1``, ``time_emb_proj``, ``conv_shortcut`` ...)
so that a torch ``state_dict`` maps onto them 1:1. Params are float32; ``dtype`` is the compute
dtype. Normalisation statistics are always computed in float32.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from ..ops import conv_dispatch

Dtype = Any


class GroupNorm(nn.Module):
    """torch.nn.GroupNorm over the last axis of ``[B, ..., C]``, optionally fused with SiLU.

    Statistics are per-channel sums reduced to groups (this fuses better in XLA than a reshape
    of the activations into groups), in float32 with a two-pass variance.
    """

    num_groups: int
    epsilon: float
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, silu: bool = False) -> jax.Array:
        c = x.shape[-1]
        if c % self.num_groups:
            raise ValueError(f"GroupNorm: {c} channels not divisible by {self.num_groups} groups")
        scale = self.param("scale", nn.initializers.ones, (c,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (c,), jnp.float32)
        b, per_group = x.shape[0], c // self.num_groups
        axes = tuple(range(1, x.ndim - 1))
        xf = x.astype(jnp.float32)

        def group_mean(per_channel):  # [B, C] -> [B, C], each channel holding its group's mean
            g = per_channel.reshape(b, self.num_groups, per_group).mean(-1)
            return jnp.repeat(g, per_group, axis=-1)

        mean = group_mean(jnp.mean(xf, axis=axes))
        bshape = (b,) + (1,) * len(axes) + (c,)
        centred = xf - mean.reshape(bshape)
        var = group_mean(jnp.mean(jnp.square(centred), axis=axes))
        mult = jax.lax.rsqrt(var + self.epsilon) * scale
        y = centred * mult.reshape(bshape) + bias
        if silu:
            y = nn.silu(y)
        return y.astype(self.dtype)


def remat_if(cls, flag: bool):
    """``nn.remat(cls)`` (recompute the block's activations in the backward pass) when ``flag``."""
    return nn.remat(cls) if flag else cls


def conv(features: int, kernel: int = 3, stride: int = 1, padding: int | str | None = None,
         dtype: Dtype = jnp.float32, name: str | None = None, algorithm: str | None = None) -> nn.Conv:
    """A torch-style Conv2d (symmetric zero padding ``kernel // 2`` unless given) that convolves
    with ``algorithm`` (``ssd_jax.conv_dispatch.ALGORITHMS``; None: the default when this is called)."""
    if padding is None:
        padding = kernel // 2
    if isinstance(padding, int):
        padding = ((padding, padding), (padding, padding))
    return nn.Conv(features, (kernel, kernel), strides=(stride, stride), padding=padding,
                   dtype=dtype, param_dtype=jnp.float32, name=name,
                   conv_general_dilated_cls=conv_dispatch.dispatch_class(algorithm or conv_dispatch.conv_algorithm()))


def default_conv_algorithm():
    """A module field holding the conv algorithm: the default at the module's construction."""
    return dataclasses.field(default_factory=conv_dispatch.conv_algorithm)


def dense(features: int, use_bias: bool = True, dtype: Dtype = jnp.float32, name: str | None = None) -> nn.Dense:
    return nn.Dense(features, use_bias=use_bias, dtype=dtype, param_dtype=jnp.float32, name=name)


def nearest_resize(x: jax.Array, size: Sequence[int] | None = None) -> jax.Array:
    """Nearest-neighbour upsampling of ``[B, H, W, C]`` as torch's ``F.interpolate(mode="nearest")``.

    ``size=None`` doubles H and W. For another size, source index = floor(dst * in / out) in
    float32, as torch computes it.
    """
    b, h, w, c = x.shape
    if size is None or tuple(size) == (2 * h, 2 * w):
        x = jnp.broadcast_to(x[:, :, None, :, None, :], (b, h, 2, w, 2, c))
        return x.reshape(b, 2 * h, 2 * w, c)
    out_h, out_w = (int(s) for s in size)

    def index(n_in, n_out):
        scale = np.float32(n_in) / np.float32(n_out)
        idx = np.floor(np.arange(n_out, dtype=np.float32) * scale).astype(np.int64)
        return np.minimum(idx, n_in - 1)

    return x[:, index(h, out_h)][:, :, index(w, out_w)]


class Downsample2D(nn.Module):
    """Stride-2 3x3 conv, param ``conv``. ``padding=0`` is the VAE's (0,1,0,1) pad then VALID
    conv; ``padding=1`` is the UNet's symmetric padding."""

    channels: int
    padding: int = 1
    dtype: Dtype = jnp.float32
    conv_algorithm: str = default_conv_algorithm()

    @nn.compact
    def __call__(self, x):
        if self.padding == 0:
            x = jnp.pad(x, ((0, 0), (0, 1), (0, 1), (0, 0)))
            return conv(self.channels, 3, stride=2, padding="VALID", dtype=self.dtype, name="conv",
                        algorithm=self.conv_algorithm)(x)
        return conv(self.channels, 3, stride=2, padding=self.padding, dtype=self.dtype, name="conv",
                    algorithm=self.conv_algorithm)(x)


class Upsample2D(nn.Module):
    """Nearest upsampling (x2, or to ``output_size``) then a 3x3 conv, param ``conv``."""

    channels: int
    dtype: Dtype = jnp.float32
    conv_algorithm: str = default_conv_algorithm()

    @nn.compact
    def __call__(self, x, output_size: Sequence[int] | None = None):
        x = nearest_resize(x, output_size)
        return conv(self.channels, 3, dtype=self.dtype, name="conv", algorithm=self.conv_algorithm)(x)


class ResnetBlock2D(nn.Module):
    """diffusers ``ResnetBlock2D`` (time_embedding_norm="default"): GN-SiLU-conv, + time
    embedding, GN-SiLU-conv, shortcut (1x1 ``conv_shortcut`` when widths differ), / scale."""

    out_channels: int
    groups: int
    eps: float
    output_scale_factor: float = 1.0
    dtype: Dtype = jnp.float32
    conv_algorithm: str = default_conv_algorithm()

    @nn.compact
    def __call__(self, x, temb=None):
        h = GroupNorm(self.groups, self.eps, self.dtype, name="norm1")(x, silu=True)
        h = conv(self.out_channels, 3, dtype=self.dtype, name="conv1", algorithm=self.conv_algorithm)(h)
        if temb is not None:
            t = dense(self.out_channels, dtype=self.dtype, name="time_emb_proj")(nn.silu(temb))
            h = h + t[:, None, None, :]
        h = GroupNorm(self.groups, self.eps, self.dtype, name="norm2")(h, silu=True)
        h = conv(self.out_channels, 3, dtype=self.dtype, name="conv2", algorithm=self.conv_algorithm)(h)
        if x.shape[-1] != self.out_channels:
            x = conv(self.out_channels, 1, dtype=self.dtype, name="conv_shortcut", algorithm=self.conv_algorithm)(x)
        out = x.astype(h.dtype) + h
        if self.output_scale_factor != 1.0:
            out = out / self.output_scale_factor
        return out
