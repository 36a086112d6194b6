"""Params trees of the variants: an early variant's tree from a late-fusion one (a converted
Marigold-E2E checkpoint), and its pieces.

The early variants' UNet input is ``concat(E(rgb) s, x_t, E'(C) s)`` (12 channels): the first 8
keep Marigold's order, the condition is appended. The paper does not say how the 4 new ``conv_in``
channels start; as Marigold widens the UNet for its RGB latent (its trainer repeats the pretrained
``conv_in`` weights along the input channels and halves them, so the layer's response to equal
inputs is unchanged), the condition channels get a copy of the depth latent's weights and both
copies are halved. With the single step's ``x_t = 0``, the UNet at init sees half the depth
weights applied to the condition latent.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Mapping

import numpy as np

from ..configs import VARIANTS, SSDConfig
from .base import check_variant

LATE_FUSION = "late_fusion"


def encoder_of(vae: Mapping) -> dict:
    """E's part of a whole VAE's params (``encoder``, ``quant_conv`` if it has one)."""
    return {k: vae[k] for k in ("encoder", "quant_conv") if k in vae}


def decoder_of(vae: Mapping) -> dict:
    """D's part of a whole VAE's (or D_C's) params (``decoder``, ``post_quant_conv`` if it has one)."""
    return {k: vae[k] for k in ("decoder", "post_quant_conv") if k in vae}


def early_params(variant: str, vae: Mapping, unet: Mapping, text_embedding, conditional_encoder=None) -> dict:
    """An early variant's tree from a whole VAE's params (E and D), the 12-channel UNet's, the
    embedding and, for ``conditional_encoder``, the encoder copy's (arrays or shapes alike)."""
    tree = {"vae_encoder": encoder_of(vae), "unet": unet, "vae_decoder": decoder_of(vae), "text_embedding": text_embedding}
    if variant == "conditional_encoder":
        if conditional_encoder is None:
            raise ValueError("the conditional_encoder variant needs its encoder's params")
        tree["conditional_encoder"] = conditional_encoder
    return tree


def parse_variants(text: str, allowed: tuple[str, ...] = VARIANTS) -> list[str]:
    """``"a,b"`` -> ``["a", "b"]``, each one of ``allowed``; ``ValueError`` naming the others."""
    names = [v.strip() for v in text.split(",") if v.strip()]
    unknown = [v for v in names if v not in allowed]
    if unknown or not names:
        raise ValueError(f"{', '.join(unknown) or 'none given'}: each must be one of {', '.join(allowed)}")
    return names


def variants_arg(allowed: tuple[str, ...] = VARIANTS):
    """An argparse ``type=`` for a comma-separated list of variants (:func:`parse_variants`): a bad
    one is argparse's one-line usage error (exit 2) naming the option."""
    def variants(text: str) -> list[str]:
        try:
            return parse_variants(text, allowed)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    return variants


def widen_conv_in(unet: Mapping, latent_channels: int) -> dict:
    """A late-fusion UNet's params with ``conv_in`` taking ``latent_channels`` more input channels
    (the condition latent, appended): the depth latent's kernel copied for them, both halved
    (Marigold's widening, see the module docstring). Flax kernel ``[3, 3, in, out]``."""
    conv = unet["conv_in"]
    kernel = np.asarray(conv["kernel"], np.float32)
    if kernel.shape[2] != 2 * latent_channels:
        raise ValueError(f"conv_in takes {kernel.shape[2]} channels, not the late-fusion UNet's {2 * latent_channels}")
    depth = kernel[:, :, latent_channels:] * 0.5
    widened = np.concatenate([kernel[:, :, :latent_channels], depth, depth.copy()], axis=2)
    return {**unet, "conv_in": {**conv, "kernel": widened, "bias": np.array(conv["bias"], np.float32)}}


def from_late_fusion(params: Mapping, config: SSDConfig, variant: str) -> tuple[dict, SSDConfig]:
    """A ``variant`` model initialised from a late-fusion tree whose D_C decoder is still D (a fresh
    conversion, or the demo's random init): E and the text embedding kept, the UNet widened, D
    taken from D_C, the conditional encoder (if any) a copy of E. Late fusion: returned as is."""
    check_variant(variant)
    if config.variant != LATE_FUSION:
        raise ValueError(f"the model is already the {config.variant} variant")
    if variant == LATE_FUSION:
        return dict(params), config

    def copy(tree):
        return {k: copy(v) if isinstance(v, Mapping) else np.array(v, np.float32) for k, v in tree.items()}

    latent = config.vae.latent_channels
    vae = {**params["vae_encoder"], **copy(decoder_of(params["conditional_decoder"]))}
    out = early_params(variant, vae, widen_conv_in(params["unet"], latent), params["text_embedding"],
                       copy(params["vae_encoder"]))
    unet = dataclasses.replace(config.unet, in_channels=3 * latent)
    return out, dataclasses.replace(config, unet=unet, condition_mask=False, variant=variant)
