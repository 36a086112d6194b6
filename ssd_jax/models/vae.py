"""The Stable Diffusion VAE (diffusers ``AutoencoderKL``): encoder E and decoder D, NHWC.

Public boundary: images ``[B, H, W, 3]`` float in [-1, 1] (H, W multiples of 8 for an exact
round trip), latents ``[B, H/8, W/8, latent_channels]``, unscaled (multiply by
``config.scaling_factor`` for the diffusion latent space).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from ..configs import VAEConfig
from .attention import Attention
from .layers import Downsample2D, Dtype, GroupNorm, ResnetBlock2D, Upsample2D, conv, default_conv_algorithm, remat_if

VAE_EPS = 1e-6


class VAEMidBlock(nn.Module):
    """diffusers ``UNetMidBlock2D`` without time embedding: resnet, single-head attention, resnet."""

    channels: int
    groups: int
    add_attention: bool = True
    dtype: Dtype = jnp.float32
    remat: bool = False
    conv_algorithm: str = default_conv_algorithm()

    @nn.compact
    def __call__(self, x):
        x = remat_if(ResnetBlock2D, self.remat)(self.channels, self.groups, VAE_EPS, dtype=self.dtype, name="resnets.0",
                                                conv_algorithm=self.conv_algorithm)(x)
        if self.add_attention:
            b, h, w, c = x.shape
            attn = Attention(heads=1, dim_head=c, qkv_bias=True, norm_groups=self.groups, norm_eps=VAE_EPS,
                             residual=True, dtype=self.dtype, name="attentions.0")
            x = attn(x.reshape(b, h * w, c)).reshape(b, h, w, c)
        return remat_if(ResnetBlock2D, self.remat)(self.channels, self.groups, VAE_EPS, dtype=self.dtype, name="resnets.1",
                                                   conv_algorithm=self.conv_algorithm)(x)


class DownEncoderBlock2D(nn.Module):
    out_channels: int
    num_layers: int
    groups: int
    add_downsample: bool
    dtype: Dtype = jnp.float32
    remat: bool = False
    conv_algorithm: str = default_conv_algorithm()

    @nn.compact
    def __call__(self, x):
        for j in range(self.num_layers):
            block = remat_if(ResnetBlock2D, self.remat)
            x = block(self.out_channels, self.groups, VAE_EPS, dtype=self.dtype, name=f"resnets.{j}",
                      conv_algorithm=self.conv_algorithm)(x)
        if self.add_downsample:
            x = Downsample2D(self.out_channels, padding=0, dtype=self.dtype, name="downsamplers.0",
                             conv_algorithm=self.conv_algorithm)(x)
        return x


class UpDecoderBlock2D(nn.Module):
    out_channels: int
    num_layers: int
    groups: int
    add_upsample: bool
    dtype: Dtype = jnp.float32
    remat: bool = False
    conv_algorithm: str = default_conv_algorithm()

    @nn.compact
    def __call__(self, x):
        for j in range(self.num_layers):
            block = remat_if(ResnetBlock2D, self.remat)
            x = block(self.out_channels, self.groups, VAE_EPS, dtype=self.dtype, name=f"resnets.{j}",
                      conv_algorithm=self.conv_algorithm)(x)
        if self.add_upsample:
            x = Upsample2D(self.out_channels, dtype=self.dtype, name="upsamplers.0", conv_algorithm=self.conv_algorithm)(x)
        return x


class Encoder(nn.Module):
    """E: ``[B, H, W, 3]`` -> moments ``[B, H/8, W/8, 2 * latent_channels]`` (before quant_conv)."""

    config: VAEConfig
    dtype: Dtype = jnp.float32
    conv_algorithm: str = default_conv_algorithm()

    @nn.compact
    def __call__(self, x):
        cfg = self.config
        widths = cfg.block_out_channels
        x = conv(widths[0], 3, dtype=self.dtype, name="conv_in", algorithm=self.conv_algorithm)(x.astype(self.dtype))
        for i, width in enumerate(widths):
            x = DownEncoderBlock2D(width, cfg.layers_per_block, cfg.norm_num_groups,
                                   add_downsample=i < len(widths) - 1, dtype=self.dtype, name=f"down_blocks.{i}",
                                   conv_algorithm=self.conv_algorithm)(x)
        x = VAEMidBlock(widths[-1], cfg.norm_num_groups, cfg.mid_block_add_attention, self.dtype, name="mid_block",
                        conv_algorithm=self.conv_algorithm)(x)
        x = GroupNorm(cfg.norm_num_groups, VAE_EPS, self.dtype, name="conv_norm_out")(x, silu=True)
        return conv(2 * cfg.latent_channels, 3, dtype=self.dtype, name="conv_out", algorithm=self.conv_algorithm)(x)


class Decoder(nn.Module):
    """D: latent ``[B, h, w, latent_channels]`` (after post_quant_conv) -> ``[B, 8h, 8w, 3]``.

    ``fusers``: optional callables ``x -> x``, one per fusion point (after the mid block, then
    after each up block), through which D_C injects condition features; plain D passes None.
    """

    config: VAEConfig
    dtype: Dtype = jnp.float32
    remat: bool = False
    conv_algorithm: str = default_conv_algorithm()

    @nn.compact
    def __call__(self, z, fusers=None):
        cfg = self.config
        widths = tuple(reversed(cfg.block_out_channels))
        if fusers is not None and len(fusers) != len(widths) + 1:
            raise ValueError(f"decoder has {len(widths) + 1} fusion points, got {len(fusers)} fusers")
        fuse = (lambda level, x: fusers[level](x)) if fusers is not None else (lambda level, x: x)
        x = conv(widths[0], 3, dtype=self.dtype, name="conv_in", algorithm=self.conv_algorithm)(z.astype(self.dtype))
        x = VAEMidBlock(widths[0], cfg.norm_num_groups, cfg.mid_block_add_attention, self.dtype, self.remat,
                        name="mid_block", conv_algorithm=self.conv_algorithm)(x)
        x = fuse(0, x)
        for i, width in enumerate(widths):
            x = UpDecoderBlock2D(width, cfg.layers_per_block + 1, cfg.norm_num_groups,
                                 add_upsample=i < len(widths) - 1, dtype=self.dtype, remat=self.remat,
                                 name=f"up_blocks.{i}", conv_algorithm=self.conv_algorithm)(x)
            x = fuse(i + 1, x)
        x = GroupNorm(cfg.norm_num_groups, VAE_EPS, self.dtype, name="conv_norm_out")(x, silu=True)
        return conv(cfg.out_channels, 3, dtype=self.dtype, name="conv_out", algorithm=self.conv_algorithm)(x)


class AutoencoderKL(nn.Module):
    """The VAE. ``encode``: image -> latent mean (unscaled); ``decode``: latent (unscaled) -> image.
    ``remat_decoder``: D's blocks recompute their activations in a backward pass through D (Marigold-DC
    differentiates it at full resolution), one block at a time; the forward alone is unchanged."""

    config: VAEConfig
    dtype: Dtype = jnp.float32
    conv_algorithm: str = default_conv_algorithm()
    remat_decoder: bool = False

    def setup(self):
        cfg = self.config
        self.encoder = Encoder(cfg, self.dtype, conv_algorithm=self.conv_algorithm)
        self.decoder = Decoder(cfg, self.dtype, self.remat_decoder, conv_algorithm=self.conv_algorithm)
        if cfg.use_quant_conv:
            self.quant_conv = conv(2 * cfg.latent_channels, 1, dtype=self.dtype, algorithm=self.conv_algorithm)
        if cfg.use_post_quant_conv:
            self.post_quant_conv = conv(cfg.latent_channels, 1, dtype=self.dtype, algorithm=self.conv_algorithm)

    def moments(self, x: jax.Array) -> jax.Array:
        """``[B, H, W, 3]`` -> ``[B, H/8, W/8, 2 * latent]`` (mean, logvar) after quant_conv."""
        _check_channels(x, self.config.in_channels, "VAE image")
        m = self.encoder(x)
        return self.quant_conv(m) if self.config.use_quant_conv else m

    def encode(self, x: jax.Array) -> jax.Array:
        """Latent mean ``[B, H/8, W/8, latent_channels]`` (the mode of the posterior)."""
        return self.moments(x)[..., : self.config.latent_channels]

    def decode(self, z: jax.Array) -> jax.Array:
        """Unscaled latent ``[B, h, w, latent_channels]`` -> image ``[B, 8h, 8w, out_channels]``."""
        _check_channels(z, self.config.latent_channels, "VAE latent")
        if self.config.use_post_quant_conv:
            z = self.post_quant_conv(z.astype(self.dtype))
        return self.decoder(z)

    def __call__(self, x):
        """Reconstruction through the posterior mean (used to initialise all params)."""
        return self.decode(self.encode(x))


def _check_channels(x: jax.Array, expected: int, what: str) -> None:
    if x.ndim != 4 or x.shape[-1] != expected:
        raise ValueError(f"{what} must be [B, H, W, {expected}] (NHWC), got shape {tuple(x.shape)}")
