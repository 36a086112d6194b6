"""Load a diffusers model folder (VAE or UNet) into Flax params, and save Flax params back.

``load_model(folder) -> (config, params)`` reads ``config.json`` (typed, strict) and the
safetensors weights (plain, variant, sharded), maps them strictly onto the Flax modules and
upcasts fp16/bf16 to fp32 unless ``dtype=None``. ``save_model(folder, config, params)`` writes a
folder that diffusers' ``from_pretrained`` loads.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from ssd_jax.configs import ConfigError, UNetConfig, VAEConfig, config_from_dict
from ssd_jax.models.build import param_shapes

from .safetensors_io import find_weights, read_config, write_model_folder
from .weights import check_params, flax_to_torch, torch_to_flax


def load_model(folder: str | Path, variant: str | None = None,
               dtype: np.dtype | None = np.float32) -> tuple[VAEConfig | UNetConfig, dict]:
    folder = Path(folder)
    try:
        config = config_from_dict(read_config(folder))
    except ConfigError as e:
        raise ConfigError(f"{folder / 'config.json'}: {e}") from None
    state = find_weights(folder, variant)
    params = torch_to_flax(state, param_shapes(config), what=f"checkpoint {folder}", dtype=dtype,
                           loader=state.__getitem__)
    return config, params


def save_model(folder: str | Path, config: VAEConfig | UNetConfig, params: Mapping,
               dtype: np.dtype | None = None) -> Path:
    """Write Flax ``params`` as a diffusers model folder (torch layout, safetensors)."""
    # Check the params fit the config before writing anything.
    check_params(params, param_shapes(config), what="params to save")
    return write_model_folder(folder, config.to_diffusers(), flax_to_torch(params, dtype))
