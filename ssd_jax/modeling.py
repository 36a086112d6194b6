"""Build a Flax module from a typed config, and its param shapes without allocating them."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from .configs import UNetConfig, VAEConfig
from .unet import UNet2DConditionModel
from .vae import AutoencoderKL


def build_module(config: VAEConfig | UNetConfig, dtype: Any = jnp.float32):
    if isinstance(config, VAEConfig):
        return AutoencoderKL(config, dtype)
    if isinstance(config, UNetConfig):
        return UNet2DConditionModel(config, dtype)
    raise TypeError(f"no module for config type {type(config).__name__}")


def _example_inputs(config: VAEConfig | UNetConfig) -> tuple:
    if isinstance(config, VAEConfig):
        side = 2 ** len(config.block_out_channels)
        return (jnp.zeros((1, side, side, config.in_channels)),)
    side = 2 ** len(config.block_out_channels)
    return (jnp.zeros((1, side, side, config.in_channels)), jnp.zeros((1,)),
            jnp.zeros((1, 1, config.cross_attention_dim_tuple[0])))


def init_params(config: VAEConfig | UNetConfig, rng: jax.Array) -> dict:
    """Randomly initialised params (Flax default initialisers), the inner ``params`` tree."""
    return build_module(config).init(rng, *_example_inputs(config))["params"]


def param_shapes(config: VAEConfig | UNetConfig) -> dict:
    """The params tree as ``jax.ShapeDtypeStruct`` leaves (nothing allocated)."""
    return jax.eval_shape(lambda: init_params(config, jax.random.PRNGKey(0)))
