"""Build a Flax module from a typed config, and its param shapes without allocating them."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from ..configs import UNetConfig, VAEConfig
from .unet import UNet2DConditionModel
from .vae import AutoencoderKL


def build_module(config: VAEConfig | UNetConfig, dtype: Any = jnp.float32, conv_algorithm: str | None = None):
    """``conv_algorithm``: ``ssd_jax.ops.conv_dispatch.ALGORITHMS``; None: the default now."""
    kw = {} if conv_algorithm is None else {"conv_algorithm": conv_algorithm}
    if isinstance(config, VAEConfig):
        return AutoencoderKL(config, dtype, **kw)
    if isinstance(config, UNetConfig):
        return UNet2DConditionModel(config, dtype, **kw)
    raise TypeError(f"no module for config type {type(config).__name__}")


def _example_inputs(config: VAEConfig | UNetConfig) -> tuple:
    if isinstance(config, VAEConfig):
        side = 2 ** len(config.block_out_channels)
        return (jnp.zeros((1, side, side, config.in_channels)),)
    side = 2 ** len(config.block_out_channels)
    return (jnp.zeros((1, side, side, config.in_channels)), jnp.zeros((1,)),
            jnp.zeros((1, 1, config.cross_attention_dim_tuple[0])))


def init_params(config: VAEConfig | UNetConfig, rng: jax.Array | int) -> dict:
    """Random params (numpy float32): kernels LeCun-normal (Flax's default), biases 0, norm
    scales 1. Drawn from the shapes with numpy: no compilation of the init graph."""
    seed = int(jax.random.randint(rng, (), 0, 2 ** 31 - 1)) if isinstance(rng, jax.Array) else int(rng)
    gen = np.random.default_rng(seed)
    flat = traverse_util.flatten_dict(param_shapes(config))
    out = {}
    for path, s in sorted(flat.items()):
        if path[-1] == "kernel":
            fan_in = int(np.prod(s.shape[:-1]))
            out[path] = (gen.standard_normal(s.shape) / np.sqrt(fan_in)).astype(np.float32)
        elif path[-1] == "scale":
            out[path] = np.ones(s.shape, np.float32)
        else:
            out[path] = np.zeros(s.shape, np.float32)
    return traverse_util.unflatten_dict(out)


def param_shapes(config: VAEConfig | UNetConfig) -> dict:
    """The params tree as ``jax.ShapeDtypeStruct`` leaves (nothing allocated)."""
    module, inputs = build_module(config), _example_inputs(config)
    return jax.eval_shape(lambda: module.init(jax.random.PRNGKey(0), *inputs)["params"])
