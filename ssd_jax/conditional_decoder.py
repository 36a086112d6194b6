"""The conditional decoder D_C of Marigold-SSD (late fusion), NHWC.

D_C = the VAE decoder D + a condition feature extractor F built from the VAE encoder's blocks.

Condition input ``[B, H, W, 4]``: the sparse depth C normalised to [-1, 1] repeated on 3
channels (as Marigold feeds depth to the VAE), and a validity mask (1 measured, 0 missing; C is 0
where missing). The mask is what tells a missing pixel from a measured mid-range depth; its
``conv_in`` weights start at zero, so F initialised from E first sees the depth alone.

F is E's layout with the down-sampling moved one block later, so that its 5 outputs match, in
resolution and width, the 5 fusion points of D (SD2 widths; H = image height):

| level | D fusion point        | D features   | F output                       |
| ----- | --------------------- | ------------ | ------------------------------ |
| 0     | after ``mid_block``   | H/8, 512     | after F ``mid_block``          |
| 1     | after ``up_blocks.0`` | H/4, 512     | after F ``down_blocks.3``      |
| 2     | after ``up_blocks.1`` | H/2, 512     | after F ``down_blocks.2``      |
| 3     | after ``up_blocks.2`` | H,   256     | after F ``down_blocks.1``      |
| 4     | after ``up_blocks.3`` | H,   128     | after F ``down_blocks.0``      |

F ``down_blocks.i`` downsamples at its end for i >= 1 (E: for i < 3). In general, F block i has
E block i's width and resolution H / 2^max(i - 1, 0) before its downsampler; the fusion level
of F block i is ``n_blocks - i``.

At each level ``f = f_D + fusion.{level}(concat(f_D, f_F))`` with a zero-initialised 1x1 conv
(ControlNet style), so at initialisation D_C(z, C) == D(z) exactly.
"""

from __future__ import annotations

from collections.abc import Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from . import winograd
from .configs import VAEConfig
from .layers import Downsample2D, Dtype, conv
from .vae import Decoder, DownEncoderBlock2D, VAEMidBlock

CONDITION_CHANNELS = 4  # C repeated x3 + validity mask


class ConditionEncoder(nn.Module):
    """F: condition ``[B, H, W, 4]`` -> 5 feature maps, ordered by fusion level 0..n_blocks."""

    config: VAEConfig
    dtype: Dtype = jnp.float32
    remat: bool = False

    @nn.compact
    def __call__(self, cond: jax.Array) -> list[jax.Array]:
        cfg = self.config
        widths = cfg.block_out_channels
        x = conv(widths[0], 3, dtype=self.dtype, name="conv_in")(cond.astype(self.dtype))
        by_level = {}
        for i, width in enumerate(widths):
            block = DownEncoderBlock2D(width, cfg.layers_per_block, cfg.norm_num_groups, add_downsample=False,
                                       dtype=self.dtype, remat=self.remat, name=f"down_blocks.{i}")
            x = block(x)
            by_level[len(widths) - i] = x
            if i >= 1:
                # Named as diffusers would name the downsampler of block i.
                x = Downsample2D(width, padding=0, dtype=self.dtype, name=f"down_blocks.{i}.downsamplers.0")(x)
        by_level[0] = VAEMidBlock(widths[-1], cfg.norm_num_groups, cfg.mid_block_add_attention, self.dtype,
                                  self.remat, name="mid_block")(x)
        return [by_level[k] for k in range(len(widths) + 1)]


class ConditionalDecoder(nn.Module):
    """D_C: unscaled latent ``[B, h, w, 4]`` + condition ``[B, 8h, 8w, 4]`` -> image ``[B, 8h, 8w, 3]``.

    Includes the VAE's ``post_quant_conv``, so it replaces ``AutoencoderKL.decode``.
    """

    config: VAEConfig
    dtype: Dtype = jnp.float32
    remat: bool = False

    @nn.compact
    def __call__(self, z: jax.Array, cond: jax.Array) -> jax.Array:
        cfg = self.config
        if z.ndim != 4 or z.shape[-1] != cfg.latent_channels:
            raise ValueError(f"latent must be [B, h, w, {cfg.latent_channels}], got {tuple(z.shape)}")
        factor = 2 ** (len(cfg.block_out_channels) - 1)
        want = (z.shape[0], z.shape[1] * factor, z.shape[2] * factor, CONDITION_CHANNELS)
        if tuple(cond.shape) != want:
            raise ValueError(f"condition must be {list(want)} for a latent of shape {tuple(z.shape)}, "
                             f"got {tuple(cond.shape)}")
        features = ConditionEncoder(cfg, self.dtype, self.remat, name="condition_encoder")(cond)
        fusers = []
        for level, feat in enumerate(features):
            fusion = nn.Conv(feat.shape[-1], (1, 1), dtype=self.dtype, param_dtype=jnp.float32,
                             kernel_init=nn.initializers.zeros, bias_init=nn.initializers.zeros,
                             conv_general_dilated=winograd.conv_general_dilated, name=f"fusion.{level}")
            fusers.append(_Fuser(fusion, feat))
        if cfg.use_post_quant_conv:
            z = conv(cfg.latent_channels, 1, dtype=self.dtype, name="post_quant_conv")(z.astype(self.dtype))
        return Decoder(cfg, self.dtype, self.remat, name="decoder")(z, fusers)


class _Fuser:
    """``x -> x + fusion(concat(x, feature))``; the conv belongs to (is bound in) D_C's scope."""

    def __init__(self, fusion, feature):
        self.fusion, self.feature = fusion, feature

    def __call__(self, x):
        if x.shape[:3] != self.feature.shape[:3] or x.shape[-1] != self.feature.shape[-1]:
            raise ValueError(f"fusion point {tuple(x.shape)} does not match condition features {tuple(self.feature.shape)}")
        return x + self.fusion(jnp.concatenate([x, self.feature.astype(x.dtype)], axis=-1))


def condition_input(normalised: jax.Array, valid: jax.Array) -> jax.Array:
    """``[B, H, W]`` normalised sparse depth and validity -> D_C's condition ``[B, H, W, 4]``."""
    valid = valid.astype(normalised.dtype)
    c = normalised * valid
    return jnp.stack([c, c, c, valid], axis=-1)


def conditional_decoder_from_vae(vae_params: Mapping, config: VAEConfig) -> dict:
    """D_C params initialised from a VAE's params (``AutoencoderKL`` tree): D from the decoder,
    F from the encoder (see the module docstring for the block mapping), mask channel and
    fusion convs zero. Arrays are copied (numpy)."""
    copy = lambda tree: jax.tree_util.tree_map(lambda a: np.array(a, np.float32), dict(tree))
    enc = vae_params["encoder"]
    n = len(config.block_out_channels)
    f: dict = {}
    k = np.asarray(enc["conv_in"]["kernel"], np.float32)  # [3, 3, 3, C0]
    f["conv_in"] = {"kernel": np.concatenate([k, np.zeros(k.shape[:2] + (1, k.shape[3]), np.float32)], axis=2),
                    "bias": np.array(enc["conv_in"]["bias"], np.float32)}
    for i in range(n):
        block = {name: copy(p) for name, p in enc[f"down_blocks.{i}"].items() if name.startswith("resnets.")}
        f[f"down_blocks.{i}"] = block
        if i >= 1:
            # F block i downsamples a width-w_i map: take E's downsampler of that width (E block
            # i, or the last one E has when block i is E's final, non-downsampling block).
            src = min(i, n - 2)
            if config.block_out_channels[src] != config.block_out_channels[i]:
                raise ValueError(f"cannot initialise F from this VAE: its encoder has no downsampler of width "
                                 f"{config.block_out_channels[i]} for condition block {i}")
            f[f"down_blocks.{i}.downsamplers.0"] = copy(enc[f"down_blocks.{src}"]["downsamplers.0"])
    f["mid_block"] = copy(enc["mid_block"])
    out = {"condition_encoder": f, "decoder": copy(vae_params["decoder"])}
    if config.use_post_quant_conv:
        out["post_quant_conv"] = copy(vae_params["post_quant_conv"])
    widths = list(reversed(config.block_out_channels))
    fusion_widths = [widths[0]] + widths  # level 0 (mid) then each up block
    for level, c in enumerate(fusion_widths):
        out[f"fusion.{level}"] = {"kernel": np.zeros((1, 1, 2 * c, c), np.float32), "bias": np.zeros((c,), np.float32)}
    return out
