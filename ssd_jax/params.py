"""The inference params tree: its groups, how it is assembled from the ported networks, its shapes.

One tree holds a whole Marigold-SSD model (float32 leaves, Flax names mirroring diffusers')::

    {"vae_encoder": {"encoder": ..., "quant_conv": ...},  # E, frozen in training
     "unet": ...,                                        # the Marigold UNet, trained
     "conditional_decoder": {...},                       # D_C (F, the fusion convs, D), trained
     "text_embedding": [77, D]}                          # the empty prompt's CLIP embedding, frozen

Checkpoints, conversion, training, evaluation and the timing harness all build it here.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp

from .configs import SSDConfig
from .models.build import param_shapes
from .models.conditional_decoder import conditional_decoder_shapes

GROUPS = ("vae_encoder", "unet", "conditional_decoder", "text_embedding")
TRAINABLE = ("unet", "conditional_decoder")
FROZEN = ("vae_encoder", "text_embedding")
TEXT_TOKENS = 77  # CLIP's padded prompt length


def inference_params(vae: Mapping, unet: Mapping, conditional_decoder: Mapping, text_embedding) -> dict:
    """The tree from a whole VAE's params (its encoder and ``quant_conv`` are kept), the UNet's,
    D_C's and the ``[77, D]`` embedding."""
    encoder = {"encoder": vae["encoder"], **({"quant_conv": vae["quant_conv"]} if "quant_conv" in vae else {})}
    return {"vae_encoder": encoder, "unet": unet, "conditional_decoder": conditional_decoder,
            "text_embedding": text_embedding}


def inference_param_shapes(config: SSDConfig) -> dict:
    """The tree as ``jax.ShapeDtypeStruct`` leaves (nothing allocated), D_C in ``config``'s variant."""
    return inference_params(param_shapes(config.vae), param_shapes(config.unet),
                            conditional_decoder_shapes(config.vae, config.condition_mask),
                            jax.ShapeDtypeStruct((TEXT_TOKENS, config.text_embedding_dim), jnp.float32))


def plain_vae_decoder_params(params: Mapping) -> dict:
    """The plain VAE decoder D's params (``decoder``, ``post_quant_conv``) held inside D_C: D itself
    while D_C is untrained (a fresh conversion)."""
    dc = params["conditional_decoder"]
    return {k: dc[k] for k in ("decoder", "post_quant_conv") if k in dc}


def vae_params(params: Mapping) -> dict:
    """A whole VAE's params: E from ``vae_encoder``, D from D_C (for export in diffusers format)."""
    return {**params["vae_encoder"], **plain_vae_decoder_params(params)}


def split_params(params: Mapping) -> tuple[dict, dict]:
    """The tree -> (trainable {unet, conditional_decoder}, frozen {vae_encoder, text_embedding})."""
    return {k: params[k] for k in TRAINABLE}, {k: params[k] for k in FROZEN}


def missing_groups(params: Mapping) -> list[str]:
    return [g for g in GROUPS if g not in params]
