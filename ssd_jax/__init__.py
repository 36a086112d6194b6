"""ssd-jax: Marigold-SSD (zero-shot depth completion by single-step diffusion) in JAX/Flax.

    from ssd_jax import Pipeline
    depth = Pipeline.from_checkpoint("ckpt/")(image, sparse)   # [H, W, 3] uint8, [H, W] metres -> [H, W] metres

Convention: arrays are NHWC (``[B, H, W, C]``) at every public boundary.

Layout: ``configs`` (every model config), ``params`` (the inference params tree), ``checkpoint``,
``model`` (the pure forward), ``pipeline`` (the user API), ``infer`` (its CLI); ``methods/`` (one
class per inference method) and ``variants/`` (one class per model variant), each registered by
name; ``models/`` (the Flax networks, named as in diffusers), ``ops/`` (convolution backends), ``depth/`` (normalisation,
the least-squares fit, interpolation, metrics, colour maps), ``training/`` (loss, train step,
optimizer), ``runtime/`` (compile cache, CPU process settings, logging); ``synthetic`` renders the
demo's scenes.
"""

from importlib import metadata as _metadata

try:
    __version__ = _metadata.version("ssd-jax")
except _metadata.PackageNotFoundError:  # run from a source tree that pip has not installed
    __version__ = "0+unknown"

from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .configs import ConfigError, SchedulerConfig, SSDConfig, UNetConfig, VAEConfig, config_from_dict, load_config
from .model import SSDModel
from .models.unet import UNet2DConditionModel
from .models.vae import AutoencoderKL
from .pipeline import InputError, Pipeline, Prediction

__all__ = ["__version__", "AutoencoderKL", "CheckpointError", "ConfigError", "InputError", "Pipeline", "Prediction", "SSDConfig",
           "SSDModel", "SchedulerConfig", "UNet2DConditionModel", "UNetConfig", "VAEConfig", "config_from_dict",
           "load_checkpoint", "load_config", "save_checkpoint"]
