"""The same random-weight Marigold-SSD in torch (diffusers + torch D_C) and in Flax, in memory.

For the timing benchmark (and anyone comparing the two): no download, no disk round trip.
"""

from __future__ import annotations

import gc
from collections.abc import Mapping

import numpy as np
import torch

from ssd_jax.configs import SSDConfig, config_from_dict
from ssd_jax.models.build import param_shapes
from ssd_jax.models.conditional_decoder import condition_channels, conditional_decoder_shapes
from ssd_jax.params import inference_params

from .torch_conditional_decoder import TorchConditionalDecoder
from .torch_models import build_diffusers_model, randomize_vectors_, state_dict_numpy
from .torch_pipeline import TorchSSD
from .weights import torch_to_flax


def reference_torch(vae_config: Mapping, unet_config: Mapping, seed: int = 0,
                    condition_mask: bool = False) -> tuple[TorchSSD, SSDConfig]:
    """The torch side of ``reference_pair`` alone (the same weights for the same ``seed``; no Flax
    copy in memory): ``(torch model in eval mode, SSDConfig)``."""
    vae_t = build_diffusers_model(dict(vae_config), seed)
    unet_t = build_diffusers_model(dict(unet_config), seed + 1)
    torch.manual_seed(seed + 2)
    dc_t = TorchConditionalDecoder(dict(vae_config), condition_channels(condition_mask)).eval()
    randomize_vectors_(dc_t, seed + 2)
    with torch.no_grad():
        for f in dc_t.fusion:
            f.weight.normal_(0, 0.05)
    config = SSDConfig(config_from_dict(dict(vae_config)), config_from_dict(dict(unet_config)),
                       condition_mask=condition_mask)
    emb = np.random.default_rng(seed).standard_normal((77, config.text_embedding_dim)).astype(np.float32)
    ref = TorchSSD(vae_t, unet_t, dc_t, torch.from_numpy(emb), config.scheduler.alpha_bar(config.timestep)).eval()
    return ref, config


def flax_params_of(ref: TorchSSD, config: SSDConfig) -> dict:
    """The Flax params (numpy) holding ``ref``'s weights."""
    vae_p = torch_to_flax(state_dict_numpy(ref.vae), param_shapes(config.vae), what="VAE")
    unet_p = torch_to_flax(state_dict_numpy(ref.unet), param_shapes(config.unet), what="UNet")
    gc.collect()
    dc_p = torch_to_flax(state_dict_numpy(ref.decoder), conditional_decoder_shapes(config.vae, config.condition_mask),
                         what="conditional decoder")
    emb = ref.text_embedding[0].detach().cpu().numpy().copy()
    return inference_params(vae_p, unet_p, dc_p, emb)


def reference_pair(vae_config: Mapping, unet_config: Mapping, seed: int = 0,
                   condition_mask: bool = False) -> tuple[TorchSSD, dict, SSDConfig]:
    """``(torch model in eval mode, Flax params (numpy), SSDConfig)`` holding the same weights; D_C has
    random (non-zero) fusion weights so the condition path does real work."""
    ref, config = reference_torch(vae_config, unet_config, seed, condition_mask)
    return ref, flax_params_of(ref, config), config
