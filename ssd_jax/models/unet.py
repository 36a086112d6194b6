"""diffusers ``UNet2DConditionModel`` for the Stable Diffusion 2 / Marigold options, NHWC.

``UNet2DConditionModel(config)(sample [B, h, w, in_channels], timesteps [B] or scalar,
encoder_hidden_states [B, M, cross_attention_dim]) -> [B, h, w, out_channels]``. Any h, w:
like diffusers, when they are not multiples of 2^(number of upsamplers) each upsampler is
told the size of the skip connection it meets.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from ..configs import UNetConfig
from .attention import Transformer2DModel
from .embeddings import TimestepEmbedding, timestep_embedding
from .layers import Downsample2D, Dtype, GroupNorm, ResnetBlock2D, Upsample2D, conv, default_conv_algorithm, remat_if


class DownBlock(nn.Module):
    """``DownBlock2D`` (no attention) or ``CrossAttnDownBlock2D``: returns (x, skip outputs)."""

    out_channels: int
    num_layers: int
    heads: int | None  # None: no attention
    transformer_layers: int
    groups: int
    eps: float
    add_downsample: bool
    downsample_padding: int
    use_linear_projection: bool
    output_scale_factor: float = 1.0
    dtype: Dtype = jnp.float32
    remat: bool = False
    conv_algorithm: str = default_conv_algorithm()

    @nn.compact
    def __call__(self, x, temb, context):
        skips = []
        for j in range(self.num_layers):
            x = remat_if(ResnetBlock2D, self.remat)(self.out_channels, self.groups, self.eps, self.output_scale_factor,
                              self.dtype, name=f"resnets.{j}", conv_algorithm=self.conv_algorithm)(x, temb)
            if self.heads is not None:
                x = remat_if(Transformer2DModel, self.remat)(self.heads, self.out_channels // self.heads, self.transformer_layers,
                                       self.groups, self.use_linear_projection, self.dtype,
                                       name=f"attentions.{j}", conv_algorithm=self.conv_algorithm)(x, context)
            skips.append(x)
        if self.add_downsample:
            x = Downsample2D(self.out_channels, self.downsample_padding, self.dtype, name="downsamplers.0",
                             conv_algorithm=self.conv_algorithm)(x)
            skips.append(x)
        return x, skips


class UpBlock(nn.Module):
    """``UpBlock2D`` or ``CrossAttnUpBlock2D``: each resnet eats one skip (popped from the end)."""

    out_channels: int
    num_layers: int
    heads: int | None
    transformer_layers: int
    groups: int
    eps: float
    add_upsample: bool
    use_linear_projection: bool
    output_scale_factor: float = 1.0
    dtype: Dtype = jnp.float32
    remat: bool = False
    conv_algorithm: str = default_conv_algorithm()

    @nn.compact
    def __call__(self, x, skips: Sequence[jax.Array], temb, context, upsample_size=None):
        skips = list(skips)
        for j in range(self.num_layers):
            x = jnp.concatenate([x, skips.pop().astype(x.dtype)], axis=-1)
            x = remat_if(ResnetBlock2D, self.remat)(self.out_channels, self.groups, self.eps, self.output_scale_factor,
                              self.dtype, name=f"resnets.{j}", conv_algorithm=self.conv_algorithm)(x, temb)
            if self.heads is not None:
                x = remat_if(Transformer2DModel, self.remat)(self.heads, self.out_channels // self.heads, self.transformer_layers,
                                       self.groups, self.use_linear_projection, self.dtype,
                                       name=f"attentions.{j}", conv_algorithm=self.conv_algorithm)(x, context)
        if self.add_upsample:
            x = Upsample2D(self.out_channels, self.dtype, name="upsamplers.0",
                           conv_algorithm=self.conv_algorithm)(x, upsample_size)
        return x


class MidBlockCrossAttn(nn.Module):
    """``UNetMidBlock2DCrossAttn``: resnet, then (transformer, resnet) once."""

    channels: int
    heads: int
    transformer_layers: int
    groups: int
    eps: float
    use_linear_projection: bool
    output_scale_factor: float = 1.0
    dtype: Dtype = jnp.float32
    remat: bool = False
    conv_algorithm: str = default_conv_algorithm()

    @nn.compact
    def __call__(self, x, temb, context):
        resnet = remat_if(ResnetBlock2D, self.remat)
        x = resnet(self.channels, self.groups, self.eps, self.output_scale_factor, self.dtype, name="resnets.0",
                   conv_algorithm=self.conv_algorithm)(x, temb)
        attention = remat_if(Transformer2DModel, self.remat)
        x = attention(self.heads, self.channels // self.heads, self.transformer_layers, self.groups,
                      self.use_linear_projection, self.dtype, name="attentions.0", conv_algorithm=self.conv_algorithm)(x, context)
        return resnet(self.channels, self.groups, self.eps, self.output_scale_factor, self.dtype, name="resnets.1",
                      conv_algorithm=self.conv_algorithm)(x, temb)


class UNet2DConditionModel(nn.Module):
    config: UNetConfig
    dtype: Dtype = jnp.float32
    remat: bool = False  # rematerialise each resnet / transformer block in the backward pass
    conv_algorithm: str = default_conv_algorithm()

    @nn.compact
    def __call__(self, sample: jax.Array, timesteps: jax.Array, encoder_hidden_states: jax.Array) -> jax.Array:
        cfg = self.config
        if sample.ndim != 4 or sample.shape[-1] != cfg.in_channels:
            raise ValueError(f"UNet sample must be [B, h, w, {cfg.in_channels}] (NHWC), got {tuple(sample.shape)}")
        ctx_dims = set(cfg.cross_attention_dim_tuple)
        if encoder_hidden_states.ndim != 3 or encoder_hidden_states.shape[-1] not in ctx_dims:
            raise ValueError(f"encoder_hidden_states must be [B, M, {cfg.cross_attention_dim}], "
                             f"got {tuple(encoder_hidden_states.shape)}")
        b = sample.shape[0]
        widths = cfg.block_out_channels
        n_blocks = len(widths)
        heads = cfg.heads_per_block
        layers = cfg.layers_per_block_tuple
        t_layers = cfg.transformer_layers_tuple
        groups, eps = cfg.norm_num_groups, cfg.norm_eps
        context = encoder_hidden_states.astype(self.dtype)

        timesteps = jnp.broadcast_to(jnp.asarray(timesteps, jnp.float32).reshape(-1), (b,))
        t_emb = timestep_embedding(timesteps, widths[0], cfg.flip_sin_to_cos, cfg.freq_shift)
        temb = TimestepEmbedding(4 * widths[0], self.dtype, name="time_embedding")(t_emb.astype(self.dtype))

        x = sample.astype(self.dtype)
        if cfg.center_input_sample:
            x = 2 * x - 1.0
        x = conv(widths[0], cfg.conv_in_kernel, dtype=self.dtype, name="conv_in", algorithm=self.conv_algorithm)(x)

        skips = [x]
        for i, block_type in enumerate(cfg.down_block_types):
            x, block_skips = DownBlock(
                widths[i], layers[i], heads[i] if block_type == "CrossAttnDownBlock2D" else None, t_layers[i],
                groups, eps, add_downsample=i < n_blocks - 1, downsample_padding=cfg.downsample_padding,
                use_linear_projection=cfg.use_linear_projection, output_scale_factor=cfg.resnet_out_scale_factor,
                dtype=self.dtype, remat=self.remat, name=f"down_blocks.{i}", conv_algorithm=self.conv_algorithm)(x, temb, context)
            skips.extend(block_skips)

        x = MidBlockCrossAttn(widths[-1], heads[-1], t_layers[-1], groups, eps, cfg.use_linear_projection,
                              cfg.mid_block_scale_factor, self.dtype, self.remat, name="mid_block",
                              conv_algorithm=self.conv_algorithm)(x, temb, context)

        # diffusers forwards the skip's size to each upsampler when the input size is not a
        # multiple of the overall up factor.
        forward_size = any(s % 2 ** (n_blocks - 1) for s in sample.shape[1:3])
        r_widths, r_heads = widths[::-1], heads[::-1]
        r_layers, r_t_layers = layers[::-1], t_layers[::-1]
        for i, block_type in enumerate(cfg.up_block_types):
            n = r_layers[i] + 1
            block_skips, skips = skips[-n:], skips[:-n]
            is_final = i == n_blocks - 1
            size = skips[-1].shape[1:3] if (forward_size and not is_final) else None
            x = UpBlock(
                r_widths[i], n, r_heads[i] if block_type == "CrossAttnUpBlock2D" else None, r_t_layers[i],
                groups, eps, add_upsample=not is_final, use_linear_projection=cfg.use_linear_projection,
                output_scale_factor=cfg.resnet_out_scale_factor, dtype=self.dtype, remat=self.remat,
                name=f"up_blocks.{i}", conv_algorithm=self.conv_algorithm)(x, block_skips, temb, context, size)

        x = GroupNorm(groups, eps, self.dtype, name="conv_norm_out")(x, silu=True)
        return conv(cfg.out_channels, cfg.conv_out_kernel, dtype=self.dtype, name="conv_out", algorithm=self.conv_algorithm)(x)
