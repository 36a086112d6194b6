"""Typed configs: the real configs parse, every diffusers key is handled, nothing is ignored."""

import dataclasses

import pytest

from convert import reference_configs as rc
from convert.torch_models import build_diffusers_model
from ssd_jax.configs import ConfigError, UNetConfig, VAEConfig, config_from_dict


def test_real_configs_parse():
    unet = config_from_dict(rc.MARIGOLD_UNET)
    assert isinstance(unet, UNetConfig)
    assert unet.in_channels == 8 and unet.heads_per_block == (5, 10, 20, 20)
    assert [c // h for c, h in zip(unet.block_out_channels, unet.heads_per_block)] == [64] * 4
    vae = config_from_dict(rc.SD2_VAE)
    assert isinstance(vae, VAEConfig) and vae.scaling_factor == 0.18215 and vae.block_out_channels == (128, 256, 512, 512)


@pytest.mark.parametrize("raw", [rc.TINY_UNET, rc.TINY_VAE])
def test_every_key_diffusers_writes_is_understood(raw):
    """``model.config`` as diffusers saves it (every __init__ argument) parses and round-trips."""
    model = build_diffusers_model(raw)
    saved = dict(model.config)
    saved["_class_name"] = raw["_class_name"]
    cfg = config_from_dict(saved)
    assert config_from_dict(cfg.to_diffusers()) == cfg
    # diffusers builds the same architecture from what we write back.
    again = type(model).from_config({k: v for k, v in cfg.to_diffusers().items() if k != "_class_name"})
    assert sum(p.numel() for p in again.parameters()) == sum(p.numel() for p in model.parameters())


@pytest.mark.parametrize("key,value", [
    ("resnet_time_scale_shift", "scale_shift"), ("attention_type", "gated"), ("class_embed_type", "timestep"),
    ("only_cross_attention", True), ("dropout", 0.1), ("time_embedding_type", "fourier"), ("act_fn", "gelu"),
    ("mid_block_type", "UNetMidBlock2DSimpleCrossAttn"), ("addition_embed_type", "text_time"),
])
def test_unimplemented_unet_option_is_refused_by_name(key, value):
    with pytest.raises(ConfigError, match=key):
        config_from_dict(dict(rc.MARIGOLD_UNET, **{key: value}))


def test_unknown_keys_and_classes_refused():
    with pytest.raises(ConfigError, match="'made_up'"):
        config_from_dict(dict(rc.SD2_VAE, made_up=1))
    with pytest.raises(ConfigError, match="shift_factor"):
        config_from_dict(dict(rc.SD2_VAE, shift_factor=0.1))
    with pytest.raises(ConfigError, match="AutoencoderTiny"):
        config_from_dict(dict(rc.SD2_VAE, _class_name="AutoencoderTiny"))
    with pytest.raises(ConfigError, match="down block type"):
        config_from_dict(dict(rc.MARIGOLD_UNET, down_block_types=["SimpleCrossAttnDownBlock2D"] * 4))


def test_impossible_sizes_are_named_not_a_division_by_zero():
    for raw, key in ((dict(rc.SD2_VAE, norm_num_groups=0), "norm_num_groups=0"),
                     (dict(rc.SD2_VAE, block_out_channels=[128, 0]), "block_out_channels="),
                     (dict(rc.MARIGOLD_UNET, attention_head_dim=0), "attention_head_dim=0"),
                     (dict(rc.MARIGOLD_UNET, layers_per_block=-1), "layers_per_block=-1")):
        with pytest.raises(ConfigError, match=f"{key}.*every value must be >= 1"):
            config_from_dict(raw)


def test_configs_are_frozen():
    cfg = config_from_dict(rc.SD2_VAE)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.latent_channels = 8
