"""ssd-jax: Marigold-SSD (zero-shot depth completion by single-step diffusion) in JAX/Flax.

Convention: arrays are NHWC (``[B, H, W, C]``) at every public boundary.
"""

from .configs import ConfigError, UNetConfig, VAEConfig, config_from_dict, load_config
from .unet import UNet2DConditionModel
from .vae import AutoencoderKL

__all__ = ["AutoencoderKL", "ConfigError", "UNet2DConditionModel", "UNetConfig", "VAEConfig",
           "config_from_dict", "load_config"]
