"""``late_fusion``, the paper's method: the conditional decoder D_C takes C at 5 levels."""

from __future__ import annotations

from .base import Variant, register


@register
class LateFusion(Variant):
    name = "late_fusion"
    groups = ("vae_encoder", "unet", "conditional_decoder", "text_embedding")
    trained = ("unet", "conditional_decoder")

    def relative(self, model, params, rgb_latent, cond):
        return model.decode(params, model.denoise(params, rgb_latent), cond)
