"""ssd-jax: Marigold-SSD (zero-shot depth completion by single-step diffusion) in JAX/Flax.

    from ssd_jax import Pipeline
    depth = Pipeline.from_checkpoint("ckpt/")(image, sparse)   # [H, W, 3] uint8, [H, W] metres -> [H, W] metres

Convention: arrays are NHWC (``[B, H, W, C]``) at every public boundary.
"""

from .checkpoint import CheckpointError, SSDConfig, load_checkpoint, save_checkpoint
from .configs import ConfigError, UNetConfig, VAEConfig, config_from_dict, load_config
from .pipeline import InputError, Pipeline, Prediction, SSDModel
from .unet import UNet2DConditionModel
from .vae import AutoencoderKL

__all__ = ["AutoencoderKL", "CheckpointError", "ConfigError", "InputError", "Pipeline", "Prediction", "SSDConfig",
           "SSDModel", "UNet2DConditionModel", "UNetConfig", "VAEConfig", "config_from_dict", "load_checkpoint",
           "load_config", "save_checkpoint"]
