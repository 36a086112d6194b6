"""The paper's fusion variants (Sec. 5, "Late vs Early fusion"), one class each: what each model
holds, what it trains, and how C enters (:class:`Variant`), registered by name.

- ``late_fusion`` (the paper's method, :mod:`.late_fusion`): D_C, the conditional decoder, takes C
  at 5 levels.
- ``frozen_vae_sparse``, ``frozen_vae_interpolated`` (:mod:`.early_fusion`) and
  ``conditional_encoder`` (:mod:`.conditional_encoder`): C is encoded into a latent that enters
  the UNet through 4 extra input channels; the plain VAE decoder D decodes.

:mod:`.trees` builds an early variant's params from a late-fusion tree (a converted Marigold-E2E
checkpoint). Param groups (top level of the tree, as :mod:`ssd_jax.params`):

==========================  ==========================================================  ===================================
variant                     groups                                                      trained
==========================  ==========================================================  ===================================
late_fusion                 vae_encoder, unet, conditional_decoder, text_embedding     unet, conditional_decoder
frozen_vae_*                vae_encoder, unet, vae_decoder, text_embedding             unet
conditional_encoder         vae_encoder, conditional_encoder, unet, vae_decoder, ...   unet, conditional_encoder
==========================  ==========================================================  ===================================

A new variant is one module with a registered :class:`Variant` subclass, imported below, and its
name in ``ssd_jax.configs.VARIANTS`` (which checks configs without importing the networks).
"""

from ..configs import VARIANTS
from . import conditional_encoder, early_fusion, late_fusion  # noqa: F401  (registration)
from .base import REGISTRY, Variant, check_variant, condition_encoder_group, frozen_groups, get, groups, register, trained_groups
from .trees import (
                    LATE_FUSION,
                    decoder_of,
                    early_params,
                    encoder_of,
                    from_late_fusion,
                    parse_variants,
                    variants_arg,
                    widen_conv_in,
)

EARLY_FUSION = tuple(name for name in VARIANTS if name != LATE_FUSION)
INTERPOLATED = tuple(name for name in VARIANTS if get(name).pre_completes)  # C is pre-completed before it is encoded

__all__ = ["EARLY_FUSION", "INTERPOLATED", "LATE_FUSION", "REGISTRY", "Variant", "check_variant",
           "condition_encoder_group", "decoder_of", "early_params", "encoder_of", "frozen_groups", "from_late_fusion",
           "get", "groups", "parse_variants", "register", "trained_groups", "variants_arg", "widen_conv_in"]
