"""The early-fusion ablations (Sec. 5, "Late vs Early fusion"): C is encoded into a latent that
enters the UNet through 4 extra input channels, and the plain VAE decoder D decodes.

- ``frozen_vae_sparse``: C (0 where missing, replicated to 3 channels) encoded by the frozen E.
  Only the UNet trains.
- ``frozen_vae_interpolated``: the same with C pre-completed by the barycentric interpolation
  (:mod:`ssd_jax.depth.interpolation`; 0 outside the points' convex hull, missing there).
"""

from __future__ import annotations

from ..depth.normalize import apply_range, normalize_depth
from .base import Variant, register


class EarlyFusion(Variant):
    """C's latent is the UNet's extra input; D (``vae_decoder``) decodes."""

    groups = ("vae_encoder", "unet", "vae_decoder", "text_embedding")
    trained = ("unet",)
    condition_group = "vae_encoder"

    def relative(self, model, params, rgb_latent, cond):
        x0 = model.denoise(params, rgb_latent, model.condition_latent(params, cond))
        return model.decode_plain(params, x0, remat=model.remat)


@register
class FrozenVAESparse(EarlyFusion):
    name = "frozen_vae_sparse"


@register
class FrozenVAEInterpolated(EarlyFusion):
    name = "frozen_vae_interpolated"
    pre_completes = True

    def condition_depth(self, sparse, valid, dense=None):
        """C is ``dense``, the points' completion (metres, 0 where not), normalised by the points' range."""
        if dense is None:
            raise ValueError("the frozen_vae_interpolated model takes dense_proc, the interpolated condition")
        _, lo, hi = normalize_depth(sparse, valid)
        return apply_range(dense, dense > 0, lo, hi), dense > 0
