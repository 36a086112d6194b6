"""The conditional decoder D_C of Marigold-SSD (late fusion), NHWC.

D_C = the VAE decoder D + a condition feature extractor F built from the VAE encoder's blocks.

Condition input, as in the paper (Sec. 3.2): the sparse depth C normalised to [-1, 1] and
replicated to 3 channels, ``[B, H, W, 3]``, so F's ``conv_in`` is E's own. A missing pixel is
C = 0 (the paper does not say; 0 is the middle of the range, and training and inference build C
with the same :func:`condition_input`). Opt-in variant (``condition_mask=True``): a 4th channel,
the validity mask (1 measured, 0 missing), which tells a missing pixel from a measured depth that
normalises to 0; its ``conv_in`` weights start at zero, so at init it is the paper's D_C.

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

from ..configs import VAEConfig
from ..ops import conv_dispatch
from .layers import Downsample2D, Dtype, conv, default_conv_algorithm
from .vae import Decoder, DownEncoderBlock2D, VAEMidBlock


def condition_channels(condition_mask: bool) -> int:
    """3 (C replicated, the paper) or 4 (C replicated + validity mask)."""
    return 4 if condition_mask else 3


class ConditionEncoder(nn.Module):
    """F: condition ``[B, H, W, 3 or 4]`` -> 5 feature maps, ordered by fusion level 0..n_blocks."""

    config: VAEConfig
    dtype: Dtype = jnp.float32
    remat: bool = False
    conv_algorithm: str = default_conv_algorithm()

    @nn.compact
    def __call__(self, cond: jax.Array) -> list[jax.Array]:
        cfg = self.config
        widths = cfg.block_out_channels
        x = conv(widths[0], 3, dtype=self.dtype, name="conv_in", algorithm=self.conv_algorithm)(cond.astype(self.dtype))
        by_level = {}
        for i, width in enumerate(widths):
            block = DownEncoderBlock2D(width, cfg.layers_per_block, cfg.norm_num_groups, add_downsample=False,
                                       dtype=self.dtype, remat=self.remat, name=f"down_blocks.{i}",
                                       conv_algorithm=self.conv_algorithm)
            x = block(x)
            by_level[len(widths) - i] = x
            if i >= 1:
                # Named as diffusers would name the downsampler of block i.
                x = Downsample2D(width, padding=0, dtype=self.dtype, name=f"down_blocks.{i}.downsamplers.0",
                                 conv_algorithm=self.conv_algorithm)(x)
        by_level[0] = VAEMidBlock(widths[-1], cfg.norm_num_groups, cfg.mid_block_add_attention, self.dtype,
                                  self.remat, name="mid_block", conv_algorithm=self.conv_algorithm)(x)
        return [by_level[k] for k in range(len(widths) + 1)]


class ConditionalDecoder(nn.Module):
    """D_C: unscaled latent ``[B, h, w, 4]`` + condition ``[B, 8h, 8w, 3]`` (``[..., 4]`` with
    ``condition_mask``) -> image ``[B, 8h, 8w, 3]``.

    Includes the VAE's ``post_quant_conv``, so it replaces ``AutoencoderKL.decode``.
    """

    config: VAEConfig
    dtype: Dtype = jnp.float32
    remat: bool = False
    condition_mask: bool = False
    conv_algorithm: str = default_conv_algorithm()

    @nn.compact
    def __call__(self, z: jax.Array, cond: jax.Array) -> jax.Array:
        cfg = self.config
        if z.ndim != 4 or z.shape[-1] != cfg.latent_channels:
            raise ValueError(f"latent must be [B, h, w, {cfg.latent_channels}], got {tuple(z.shape)}")
        factor = 2 ** (len(cfg.block_out_channels) - 1)
        want = (z.shape[0], z.shape[1] * factor, z.shape[2] * factor, condition_channels(self.condition_mask))
        if tuple(cond.shape) != want:
            raise ValueError(f"condition must be {list(want)} for a latent of shape {tuple(z.shape)}, "
                             f"got {tuple(cond.shape)}")
        features = ConditionEncoder(cfg, self.dtype, self.remat, name="condition_encoder",
                                    conv_algorithm=self.conv_algorithm)(cond)
        fusers = []
        for level, feat in enumerate(features):
            fusion = nn.Conv(feat.shape[-1], (1, 1), dtype=self.dtype, param_dtype=jnp.float32,
                             kernel_init=nn.initializers.zeros, bias_init=nn.initializers.zeros,
                             conv_general_dilated_cls=conv_dispatch.dispatch_class(self.conv_algorithm),
                             name=f"fusion.{level}")
            fusers.append(_Fuser(fusion, feat))
        if cfg.use_post_quant_conv:
            z = conv(cfg.latent_channels, 1, dtype=self.dtype, name="post_quant_conv",
                     algorithm=self.conv_algorithm)(z.astype(self.dtype))
        return Decoder(cfg, self.dtype, self.remat, name="decoder", conv_algorithm=self.conv_algorithm)(z, fusers)


class _Fuser:
    """``x -> x + fusion(concat(x, feature))``; the conv belongs to (is bound in) D_C's scope."""

    def __init__(self, fusion, feature):
        self.fusion, self.feature = fusion, feature

    def __call__(self, x):
        if x.shape[:3] != self.feature.shape[:3] or x.shape[-1] != self.feature.shape[-1]:
            raise ValueError(f"fusion point {tuple(x.shape)} does not match condition features {tuple(self.feature.shape)}")
        return x + self.fusion(jnp.concatenate([x, self.feature.astype(x.dtype)], axis=-1))


def condition_input(normalised: jax.Array, valid: jax.Array, condition_mask: bool = False) -> jax.Array:
    """``[B, H, W]`` normalised sparse depth and validity -> D_C's condition ``[B, H, W, 3]``
    (C replicated, 0 where missing), or ``[B, H, W, 4]`` with the mask channel."""
    valid = valid.astype(normalised.dtype)
    c = normalised * valid
    return jnp.stack([c, c, c, valid] if condition_mask else [c, c, c], axis=-1)


def conditional_decoder_shapes(config: VAEConfig, condition_mask: bool = False) -> dict:
    """D_C's params tree as ``jax.ShapeDtypeStruct`` leaves (nothing allocated)."""
    dc = ConditionalDecoder(config, condition_mask=condition_mask)
    f = 2 ** (len(config.block_out_channels) - 1)
    z = jnp.zeros((1, 2, 2, config.latent_channels))
    c = jnp.zeros((1, 2 * f, 2 * f, condition_channels(condition_mask)))
    return jax.eval_shape(lambda: dc.init(jax.random.PRNGKey(0), z, c))["params"]


def has_condition_mask(dc_params: Mapping) -> bool:
    """Whether D_C params take the 4-channel condition (F's ``conv_in`` has 4 input channels)."""
    return int(np.shape(dc_params["condition_encoder"]["conv_in"]["kernel"])[2]) == 4


def with_condition_mask(dc_params: Mapping, condition_mask: bool) -> dict:
    """D_C params for the other condition variant, computing exactly the same function: adds
    the mask channel with zero ``conv_in`` weights, or drops it when its weights are all zero
    (a trained mask channel cannot be dropped: ``ValueError``)."""
    if has_condition_mask(dc_params) == condition_mask:
        return dict(dc_params)
    conv_in = dict(dc_params["condition_encoder"]["conv_in"])
    k = np.asarray(conv_in["kernel"], np.float32)
    if condition_mask:
        k = np.concatenate([k, np.zeros(k.shape[:2] + (1, k.shape[3]), np.float32)], axis=2)
    else:
        if np.any(k[:, :, 3]):
            raise ValueError("this conditional decoder has trained validity-mask weights: it cannot be used "
                             "without the mask channel (condition_mask=true)")
        k = k[:, :, :3]
    return {**dc_params, "condition_encoder": {**dc_params["condition_encoder"],
                                               "conv_in": {**conv_in, "kernel": k}}}


def conditional_decoder_from_vae(vae_params: Mapping, config: VAEConfig, condition_mask: bool = False) -> dict:
    """D_C params initialised from a VAE's params (``AutoencoderKL`` tree): D from the decoder,
    F from the encoder (see the module docstring for the block mapping; F's ``conv_in`` is E's),
    the mask channel (if any) and the fusion convs zero. Arrays are copied (numpy)."""
    def copy(tree):
        return jax.tree_util.tree_map(lambda a: np.array(a, np.float32), dict(tree))
    enc = vae_params["encoder"]
    n = len(config.block_out_channels)
    f: dict = {"conv_in": copy(enc["conv_in"])}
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
    return with_condition_mask(out, True) if condition_mask else out
