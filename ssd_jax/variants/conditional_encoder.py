"""``conditional_encoder``: a trainable copy of E (``conditional_encoder``, initialised from E)
encodes C into the UNet's extra channels; UNet and this encoder train, D stays frozen."""

from __future__ import annotations

from .base import register
from .early_fusion import EarlyFusion


@register
class ConditionalEncoder(EarlyFusion):
    name = "conditional_encoder"
    groups = ("vae_encoder", "conditional_encoder", "unet", "vae_decoder", "text_embedding")
    trained = ("unet", "conditional_encoder")
    condition_group = "conditional_encoder"
