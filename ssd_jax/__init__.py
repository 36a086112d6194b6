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

# The public names load on first use (PEP 562), so that ``ssd_jax.serving`` runs an exported
# forward without importing Flax or the networks.
_PUBLIC = {
    "CheckpointError": "checkpoint", "load_checkpoint": "checkpoint", "save_checkpoint": "checkpoint",
    "ConfigError": "configs", "SchedulerConfig": "configs", "SSDConfig": "configs", "UNetConfig": "configs",
    "VAEConfig": "configs", "config_from_dict": "configs", "load_config": "configs",
    "SSDModel": "model", "UNet2DConditionModel": "models.unet", "AutoencoderKL": "models.vae",
    "InputError": "pipeline", "Pipeline": "pipeline", "Prediction": "pipeline",
}
__all__ = ["__version__", *sorted(_PUBLIC)]


def __getattr__(name: str):
    if name in _PUBLIC:
        import importlib

        return getattr(importlib.import_module(f".{_PUBLIC[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_PUBLIC])
