"""Weight porting: variants, shards, dtypes, the round trip, and clear errors on bad checkpoints."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from flax import traverse_util
from helpers import rel_err
from safetensors.numpy import load_file, save_file

from convert import reference_configs as rc
from convert.diffusers_models import load_model, save_model
from convert.safetensors_io import CheckpointFormatError
from convert.torch_models import (
    build_diffusers_model,
    state_dict_numpy,
    to_nchw,
    to_nhwc,
)
from convert.weights import CheckpointMismatchError, flax_to_torch, torch_to_flax
from ssd_jax.configs import ConfigError
from ssd_jax.models.build import build_module, param_shapes

WEIGHTS = "diffusion_pytorch_model.safetensors"


@pytest.fixture(scope="module")
def tiny_unet_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny_unet")
    build_diffusers_model(rc.TINY_UNET, seed=3).save_pretrained(d)
    return d


@pytest.fixture(scope="module")
def tiny_vae_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny_vae")
    build_diffusers_model(rc.TINY_VAE, seed=4).save_pretrained(d)
    return d


def flat(params):
    return traverse_util.flatten_dict(params)


def assert_trees_equal(a, b):
    fa, fb = flat(a), flat(b)
    assert fa.keys() == fb.keys()
    for k in fa:
        np.testing.assert_array_equal(np.asarray(fa[k]), np.asarray(fb[k]), err_msg=str(k))


def test_every_tensor_used_once_and_layouts(tiny_unet_dir):
    state = load_file(tiny_unet_dir / WEIGHTS)
    cfg, params = load_model(tiny_unet_dir)
    f = flat(params)
    assert len(f) == len(state)
    k = f[("conv_in", "kernel")]
    np.testing.assert_array_equal(k, state["conv_in.weight"].transpose(2, 3, 1, 0))
    q = f[("down_blocks.0", "attentions.0", "transformer_blocks.0", "attn1", "to_q", "kernel")]
    np.testing.assert_array_equal(q, state["down_blocks.0.attentions.0.transformer_blocks.0.attn1.to_q.weight"].T)
    np.testing.assert_array_equal(f[("conv_norm_out", "scale")], state["conv_norm_out.weight"])
    assert all(v.dtype == np.float32 for v in f.values())


@pytest.mark.parametrize("torch_dtype,variant", [(torch.float16, "fp16"), (torch.bfloat16, "bf16")])
def test_half_precision_variants_upcast(tmp_path, torch_dtype, variant):
    model = build_diffusers_model(rc.TINY_VAE, seed=5).to(torch_dtype)
    model.save_pretrained(tmp_path, variant=variant)
    assert (tmp_path / f"diffusion_pytorch_model.{variant}.safetensors").is_file()
    ref = {k: v.float().numpy() for k, v in model.state_dict().items()}
    for v in (variant, None):  # explicit, and found as the only variant present
        cfg, params = load_model(tmp_path, variant=v)
        back = flax_to_torch(params)
        assert all(a.dtype == np.float32 for a in back.values())
        for key, arr in ref.items():
            np.testing.assert_array_equal(back[key], arr)
    _, kept = load_model(tmp_path, variant=variant, dtype=None)
    assert {np.dtype(a.dtype).name for a in flat(kept).values()} == {"float16" if variant == "fp16" else "bfloat16"}


@pytest.mark.parametrize("variant", [None, "fp16"])
def test_sharded_checkpoint(tmp_path, variant):
    model = build_diffusers_model(rc.TINY_UNET, seed=6)
    if variant:
        model = model.half()
    model.save_pretrained(tmp_path, max_shard_size="300KB", variant=variant)
    indexes = list(tmp_path.glob("*.index*.json"))
    assert len(indexes) == 1 and len(list(tmp_path.glob("*.safetensors"))) > 2
    cfg, params = load_model(tmp_path, variant=variant)
    back = flax_to_torch(params)
    for key, arr in model.state_dict().items():
        np.testing.assert_array_equal(back[key], arr.float().numpy())


def test_sharded_checkpoint_missing_shard(tmp_path):
    build_diffusers_model(rc.TINY_UNET, seed=6).save_pretrained(tmp_path, max_shard_size="300KB")
    shard = sorted(tmp_path.glob("*-of-*.safetensors"))[1]
    shard.unlink()
    with pytest.raises(CheckpointFormatError, match=shard.name):
        load_model(tmp_path)


def test_round_trip_flax_torch_flax_exact(tmp_path, tiny_unet_dir):
    cfg, params = load_model(tiny_unet_dir)
    # Change every param so the round trip is not a no-op copy of the source file.
    params = jax.tree_util.tree_map(lambda a: np.asarray(a) * 1.5 + 0.25, params)
    save_model(tmp_path / "out", cfg, params)
    cfg2, params2 = load_model(tmp_path / "out")
    assert cfg2 == cfg
    assert_trees_equal(params, params2)
    # In memory too.
    assert_trees_equal(params, torch_to_flax(flax_to_torch(params), param_shapes(cfg)))


def test_saved_folder_loads_in_diffusers(tmp_path, tiny_vae_dir):
    """Flax -> torch: diffusers' from_pretrained reads what save_model writes, and computes the same."""
    from diffusers import AutoencoderKL as TorchVAE

    cfg, params = load_model(tiny_vae_dir)
    params = jax.tree_util.tree_map(lambda a: np.asarray(a) * 0.9, params)
    save_model(tmp_path, cfg, params)
    model = TorchVAE.from_pretrained(tmp_path).eval()
    x = np.random.default_rng(0).uniform(-1, 1, (1, 16, 16, 3)).astype(np.float32)
    with torch.no_grad():
        ref = to_nhwc(model.decode(model.encode(to_nchw(x)).latent_dist.mean).sample)
    vae = build_module(cfg)
    got = vae.apply({"params": params}, jnp.asarray(x))
    assert rel_err(got, ref) < 1e-4


def rewrite(folder, edit_state=None, edit_config=None):
    if edit_state:
        state = load_file(folder / WEIGHTS)
        edit_state(state)
        save_file(state, folder / WEIGHTS)
    if edit_config:
        cfg = json.loads((folder / "config.json").read_text())
        edit_config(cfg)
        (folder / "config.json").write_text(json.dumps(cfg))


@pytest.fixture
def unet_copy(tmp_path, tiny_unet_dir):
    for f in tiny_unet_dir.iterdir():
        (tmp_path / f.name).write_bytes(f.read_bytes())
    return tmp_path


def test_missing_key_error(unet_copy):
    rewrite(unet_copy, edit_state=lambda s: s.pop("mid_block.attentions.0.proj_in.weight"))
    with pytest.raises(CheckpointMismatchError) as e:
        load_model(unet_copy)
    assert "1 missing" in str(e.value) and "mid_block.attentions.0.proj_in.weight" in str(e.value)
    assert e.value.missing == ["mid_block.attentions.0.proj_in.weight"]


def test_wrong_shape_and_unexpected_keys_listed_together(unet_copy):
    def edit(s):
        s["conv_out.bias"] = np.zeros(7, np.float32)
        s["extra.weight"] = np.zeros(3, np.float32)
        s.pop("time_embedding.linear_1.bias")
    rewrite(unet_copy, edit_state=edit)
    with pytest.raises(CheckpointMismatchError) as e:
        load_model(unet_copy)
    msg = str(e.value)
    assert "conv_out.bias: checkpoint (7,), model (4,)" in msg
    assert "extra.weight" in msg and "time_embedding.linear_1.bias" in msg
    assert e.value.unexpected == ["extra.weight"] and len(e.value.misshaped) == 1 and len(e.value.missing) == 1


def test_wrong_in_channels_in_config(unet_copy):
    rewrite(unet_copy, edit_config=lambda c: c.update(in_channels=4))
    with pytest.raises(CheckpointMismatchError, match=r"conv_in.weight: checkpoint \(32, 8, 3, 3\), model \(32, 4, 3, 3\)"):
        load_model(unet_copy)


def test_unsupported_config_option(unet_copy):
    rewrite(unet_copy, edit_config=lambda c: c.update(resnet_time_scale_shift="scale_shift"))
    with pytest.raises(ConfigError, match="resnet_time_scale_shift='scale_shift'"):
        load_model(unet_copy)
    rewrite(unet_copy, edit_config=lambda c: c.update(resnet_time_scale_shift="default", my_new_option=3))
    with pytest.raises(ConfigError, match="my_new_option"):
        load_model(unet_copy)


def test_missing_folder_config_and_weights(tmp_path, unet_copy):
    with pytest.raises(CheckpointFormatError, match="does not exist"):
        load_model(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointFormatError, match="no config.json"):
        load_model(tmp_path / "empty")
    (unet_copy / WEIGHTS).unlink()
    with pytest.raises(CheckpointFormatError, match="no diffusion_pytorch_model.safetensors"):
        load_model(unet_copy)


def test_corrupt_safetensors(unet_copy):
    (unet_copy / WEIGHTS).write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json")
    with pytest.raises(CheckpointFormatError, match="not a readable safetensors file"):
        load_model(unet_copy)


def test_legacy_vae_attention_names(tmp_path, tiny_vae_dir):
    """Old checkpoints name the VAE attention query/key/value/proj_attn; diffusers renames them on load."""
    state = load_file(tiny_vae_dir / WEIGHTS)
    legacy = {}
    for k, v in state.items():
        for new, old in (("to_q", "query"), ("to_k", "key"), ("to_v", "value"), ("to_out.0", "proj_attn")):
            k = k.replace(f"attentions.0.{new}.", f"attentions.0.{old}.")
        legacy[k] = v
    assert any(".proj_attn." in k for k in legacy)
    (tmp_path / "config.json").write_bytes((tiny_vae_dir / "config.json").read_bytes())
    save_file(legacy, tmp_path / WEIGHTS)
    _, p_new = load_model(tiny_vae_dir)
    _, p_old = load_model(tmp_path)
    assert_trees_equal(p_new, p_old)


def test_save_refuses_params_that_do_not_fit(tmp_path, tiny_vae_dir):
    cfg, params = load_model(tiny_vae_dir)
    f = flat(params)
    f.pop(("quant_conv", "bias"))
    with pytest.raises(CheckpointMismatchError, match="quant_conv.bias"):
        save_model(tmp_path / "x", cfg, traverse_util.unflatten_dict(f))
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_full_vae_round_trip_through_disk(tmp_path):
    model = build_diffusers_model(rc.SD2_VAE, seed=7)
    model.save_pretrained(tmp_path / "src")
    ref = state_dict_numpy(model)
    cfg, params = load_model(tmp_path / "src")
    save_model(tmp_path / "dst", cfg, params)
    back = load_file(tmp_path / "dst" / WEIGHTS)
    assert back.keys() == ref.keys()
    for k in ref:
        np.testing.assert_array_equal(back[k], ref[k])
    _, params2 = load_model(tmp_path / "dst")
    assert_trees_equal(params, params2)
