"""The Marigold-SSD forward pass as pure functions of params (jittable).

- :meth:`SSDModel.relative_depth` ``(params, rgb [B,H,W,3] in [-1,1], cond [B,H,W,3|4]) -> [B,H,W]``
  in [-1, 1]: ``m = E(rgb) * s``; UNet on ``concat(m, 0)`` at t = 999 with the empty-prompt
  embedding; ``x0 = sqrt(abar) x_t - sqrt(1 - abar) v``; ``D_C(x0 / s, cond)``; channel mean; clip.
- :meth:`SSDModel.predict` adds the condition normalisation, the resize back to the input
  resolution and the least-squares metric fit.
- How C enters is the model's variant's (:mod:`ssd_jax.variants`): D_C takes it (late fusion), or
  E (or its trainable copy) encodes it into 4 more UNet input channels and the plain D decodes.
- The inference methods built on these functions (Marigold-SSD, the E2E + LS and Marigold
  baselines) are :mod:`ssd_jax.methods`'.

The params tree is :mod:`ssd_jax.params`'s.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp

from .configs import ConfigError, SSDConfig
from .depth.align import align
from .models.conditional_decoder import ConditionalDecoder, condition_input
from .models.unet import UNet2DConditionModel
from .models.vae import AutoencoderKL
from .ops import conv_dispatch
from .params import plain_vae_decoder_params
from .variants import LATE_FUSION, condition_encoder_group, get


def predicted_x0(model_output, x_t, alpha_bar: float, prediction_type: str):
    """x0 from the UNet output at one timestep (any array type)."""
    a, s = alpha_bar ** 0.5, (1.0 - alpha_bar) ** 0.5
    if prediction_type == "v_prediction":
        return a * x_t - s * model_output
    if prediction_type == "epsilon":
        return (x_t - s * model_output) / a
    if prediction_type == "sample":
        return model_output
    raise ConfigError(f"prediction_type {prediction_type!r} is not supported")


class SSDModel:
    """The three networks and the single-step constants; methods are pure functions of params."""

    def __init__(self, config: SSDConfig, dtype: Any = jnp.float32, remat: bool = False,
                 conv_algorithm: str | None = None):
        """``remat``: rematerialise UNet and D_C blocks (an early variant's frozen D: its blocks) in
        the backward pass (training memory); an early variant's condition encoder keeps its activations.
        ``conv_algorithm``: ``ssd_jax.ops.conv_dispatch.ALGORITHMS``; None: the default now
        (``SSD_JAX_CONV`` or ``set_conv_algorithm``). It is fixed for this model's functions."""
        self.config = config
        self.dtype = jnp.dtype(dtype)
        self.conv_algorithm = conv_dispatch.check_algorithm(conv_algorithm or conv_dispatch.conv_algorithm())
        conv = self.conv_algorithm
        self.vae = AutoencoderKL(config.vae, self.dtype, conv_algorithm=conv)
        self.vae_remat = AutoencoderKL(config.vae, self.dtype, conv_algorithm=conv, remat_decoder=True)
        self.unet = UNet2DConditionModel(config.unet, self.dtype, remat, conv_algorithm=conv)
        self.decoder = ConditionalDecoder(config.vae, self.dtype, remat, config.condition_mask, conv_algorithm=conv)
        self.alpha_bar = config.scheduler.alpha_bar(config.timestep)
        self.scaling = config.vae.scaling_factor
        self.variant = get(config.variant)  # a ssd_jax.variants.Variant (how C enters); str() is its name
        self.late_fusion = config.variant == LATE_FUSION
        self.interpolates = self.variant.pre_completes  # C pre-completed on the host (see predict)
        self.remat = remat

    @property
    def latent_factor(self) -> int:
        """How much the VAE downsamples: 2 per block but the last (8 for SD2's)."""
        return 2 ** (len(self.config.vae.block_out_channels) - 1)

    def condition(self, normalised: jax.Array, valid: jax.Array) -> jax.Array:
        """``[B, H, W]`` normalised sparse depth + validity -> the condition image ``[B, H, W, 3|4]``:
        D_C's in its condition variant, or (early fusion) C x3, the input of E."""
        return condition_input(normalised, valid, self.config.condition_mask).astype(self.dtype)

    def condition_latent(self, params: Mapping, cond: jax.Array) -> jax.Array:
        """Early fusion: condition image ``[B, H, W, 3]`` -> scaled latent ``[B, H/8, W/8, 4]`` by
        the frozen E or the trainable conditional encoder."""
        group = condition_encoder_group(self.variant.name)
        return self.vae.apply({"params": params[group]}, cond, method=AutoencoderKL.encode) * self.scaling

    def encode_rgb(self, params: Mapping, rgb: jax.Array) -> jax.Array:
        """``[B, H, W, 3]`` in [-1, 1] -> scaled latent ``[B, H/8, W/8, 4]`` (posterior mean * s)."""
        return self.vae.apply({"params": params["vae_encoder"]}, rgb, method=AutoencoderKL.encode) * self.scaling

    def denoise(self, params: Mapping, rgb_latent: jax.Array, cond_latent: jax.Array | None = None) -> jax.Array:
        """Single step from x_T = 0: scaled depth latent x0 ``[B, h, w, 4]``; ``cond_latent``: an
        early variant's condition latent, the UNet's extra input."""
        x_t = jnp.zeros_like(rgb_latent)
        out = self.unet_output(params, rgb_latent, x_t, jnp.full((rgb_latent.shape[0],), self.config.timestep),
                               cond_latent)
        return predicted_x0(out, x_t.astype(jnp.float32), self.alpha_bar, self.config.scheduler.prediction_type)

    def unet_output(self, params: Mapping, rgb_latent: jax.Array, x_t: jax.Array, t: jax.Array,
                    cond_latent: jax.Array | None = None) -> jax.Array:
        """The UNet's output (v for Marigold) ``[B, h, w, 4]`` float32 on ``concat(rgb_latent, x_t)``
        (``+ cond_latent`` in an early variant) at timesteps ``t [B]``, with the empty-prompt embedding."""
        emb = jnp.asarray(params["text_embedding"]).reshape((1,) + tuple(params["text_embedding"].shape[-2:]))
        emb = jnp.broadcast_to(emb, (rgb_latent.shape[0],) + emb.shape[1:])
        parts = [rgb_latent, x_t] + ([] if cond_latent is None else [cond_latent])
        out = self.unet.apply({"params": params["unet"]}, jnp.concatenate(parts, axis=-1), t, emb)
        return out.astype(jnp.float32)

    def decode(self, params: Mapping, x0: jax.Array, cond: jax.Array) -> jax.Array:
        """Scaled depth latent + condition ``[B, H, W, 3|4]`` -> relative depth ``[B, H, W]`` in [-1, 1]."""
        img = self.decoder.apply({"params": params["conditional_decoder"]}, x0 / self.scaling, cond)
        return jnp.clip(jnp.mean(img.astype(jnp.float32), axis=-1), -1.0, 1.0)

    def decode_plain(self, params: Mapping, x0: jax.Array, remat: bool = False) -> jax.Array:
        """Scaled depth latent -> relative depth ``[B, H, W]`` through the plain VAE decoder D: an early
        variant's ``vae_decoder``, or D_C's ``post_quant_conv`` + ``decoder`` (D itself when D_C is untrained).
        ``remat``: a backward pass through it recomputes D's activations block by block."""
        vae = self.vae_remat if remat else self.vae
        img = vae.apply({"params": plain_vae_decoder_params(params)}, x0 / self.scaling, method=AutoencoderKL.decode)
        return jnp.clip(jnp.mean(img.astype(jnp.float32), axis=-1), -1.0, 1.0)

    def relative_depth(self, params: Mapping, rgb: jax.Array, cond: jax.Array) -> jax.Array:
        """``rgb [B, H, W, 3]`` in [-1, 1], condition image ``[B, H, W, 3|4]`` -> ``[B, H, W]`` in [-1, 1]."""
        return self.relative_from_latent(params, self.encode_rgb(params, rgb), cond)

    def relative_from_latent(self, params: Mapping, rgb_latent: jax.Array, cond: jax.Array) -> jax.Array:
        """As :meth:`relative_depth` from the scaled RGB latent (training holds it frozen)."""
        return self.variant.relative(self, params, rgb_latent, cond)

    def relative_plain(self, params: Mapping, rgb: jax.Array) -> jax.Array:
        """The late-fusion model without C: its UNet's single step decoded by the plain D
        (Marigold-E2E's own prediction; D_C's ``decoder`` is D in a fresh conversion)."""
        if not self.late_fusion:
            raise ValueError(f"the plain decoder runs the late-fusion UNet; this is a {self.variant} model")
        return self.decode_plain(params, self.denoise(params, self.encode_rgb(params, rgb)))

    def condition_from_points(self, sparse_proc: jax.Array, valid_proc: jax.Array,
                              dense_proc: jax.Array | None = None) -> jax.Array:
        """The points on the processing grid ``[B, Hp, Wp]`` metres (and a pre-completing
        variant's completion ``dense_proc``) -> the condition image ``[B, Hp, Wp, 3|4]``."""
        return self.condition(*self.variant.condition_depth(sparse_proc, valid_proc, dense_proc))

    def predict(self, params: Mapping, rgb: jax.Array, sparse_proc: jax.Array, valid_proc: jax.Array,
                sparse: jax.Array, valid: jax.Array, crop: tuple[int, int] | None = None,
                dense_proc: jax.Array | None = None):
        """Full forward.

        rgb ``[B, Hp, Wp, 3]`` in [-1, 1] (processing grid, padded to a multiple of 8);
        sparse_proc/valid_proc ``[B, Hp, Wp]`` the sparse metres moved onto that grid;
        sparse/valid ``[B, H, W]`` the original sparse metres (the fit happens there);
        crop: the unpadded processing size;
        dense_proc ``[B, Hp, Wp]``: the ``frozen_vae_interpolated`` variant's C, the sparse grid
        pre-completed by the barycentric interpolation (metres, 0 where not), made on the host.
        The condition is normalised by the sparse points' own 2nd/98th percentiles.
        Returns ``(depth [B, H, W] metres, relative [B, H, W] in [-1, 1], degenerate [B] bool)``.
        """
        rel = self.relative_depth(params, rgb, self.condition_from_points(sparse_proc, valid_proc, dense_proc))
        return fit_relative(rel, sparse, valid, crop)


def fit_relative(rel: jax.Array, sparse: jax.Array, valid: jax.Array, crop: tuple[int, int] | None = None):
    """Relative depth ``[B, Hp, Wp]`` on the padded processing grid -> unpadded to ``crop``, resized
    to the points' ``[B, H, W]`` (bilinear) and fitted to them by least squares:
    ``(depth [B, H, W] metres, relative [B, H, W], degenerate [B] bool)``."""
    if crop is not None:
        rel = rel[:, : crop[0], : crop[1]]
    if rel.shape[1:] != sparse.shape[1:]:
        rel = jax.image.resize(rel, (rel.shape[0],) + tuple(sparse.shape[1:]), "linear", antialias=False)
    depth, degenerate = align(rel, sparse, valid)
    return depth, rel, degenerate
