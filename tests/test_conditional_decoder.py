"""D_C: equals D at initialisation; with random fusion weights matches the torch reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from helpers import rel_err

from convert import reference_configs as rc
from convert.torch_conditional_decoder import TorchConditionalDecoder
from convert.torch_models import (
    build_diffusers_model,
    randomize_vectors_,
    state_dict_numpy,
    to_nchw,
    to_nhwc,
)
from convert.weights import torch_to_flax
from ssd_jax.conditional_decoder import (
    ConditionalDecoder,
    condition_input,
    conditional_decoder_from_vae,
)
from ssd_jax.configs import config_from_dict
from ssd_jax.modeling import build_module, param_shapes


def dc_shapes(cfg, h, w):
    dc = ConditionalDecoder(cfg)
    z = jnp.zeros((1, h, w, cfg.latent_channels))
    f = 2 ** (len(cfg.block_out_channels) - 1)
    c = jnp.zeros((1, h * f, w * f, 4))
    return dc, jax.eval_shape(lambda: dc.init(jax.random.PRNGKey(0), z, c))["params"]


def random_condition(rng, b, h, w, density=0.05):
    valid = rng.uniform(size=(b, h, w)) < density
    norm = rng.uniform(-1, 1, (b, h, w)).astype(np.float32)
    return np.asarray(condition_input(jnp.asarray(norm), jnp.asarray(valid)))


def vae_and_params(raw, seed):
    model = build_diffusers_model(raw, seed=seed)
    cfg = config_from_dict(raw)
    params = torch_to_flax(state_dict_numpy(model), param_shapes(cfg))
    return model, cfg, params


@pytest.mark.parametrize("raw", [rc.TINY_VAE, pytest.param(rc.SD2_VAE, marks=pytest.mark.slow)])
def test_dc_at_init_equals_d(raw):
    _, cfg, vae_params = vae_and_params(raw, seed=11)
    dc_params = conditional_decoder_from_vae(vae_params, cfg)
    dc, shapes = dc_shapes(cfg, 6, 5)
    assert jax.tree_util.tree_map(np.shape, dc_params) == jax.tree_util.tree_map(lambda s: s.shape, shapes)
    rng = np.random.default_rng(0)
    z = rng.standard_normal((2, 6, 5, 4)).astype(np.float32)
    f = 2 ** (len(cfg.block_out_channels) - 1)
    vae = build_module(cfg)
    plain = np.asarray(vae.apply({"params": vae_params}, jnp.asarray(z), method=vae.decode))
    for _ in range(2):
        cond = random_condition(rng, 2, 6 * f, 5 * f)
        got = np.asarray(dc.apply({"params": dc_params}, jnp.asarray(z), jnp.asarray(cond)))
        assert np.abs(got - plain).max() <= 1e-6


def test_dc_zero_init_in_flax_init_too():
    cfg = config_from_dict(rc.TINY_VAE)
    dc, _ = dc_shapes(cfg, 4, 4)
    params = dc.init(jax.random.PRNGKey(1), jnp.zeros((1, 4, 4, 4)), jnp.zeros((1, 16, 16, 4)))["params"]
    for level in range(4):
        assert not np.any(np.asarray(params[f"fusion.{level}"]["kernel"]))


def test_dc_uses_the_condition_once_fusion_is_trained():
    """With non-zero fusion weights the output depends on C, including on the mask alone."""
    _, cfg, vae_params = vae_and_params(rc.TINY_VAE, seed=12)
    p = conditional_decoder_from_vae(vae_params, cfg)
    rng = np.random.default_rng(1)
    for k in [k for k in p if k.startswith("fusion.")]:
        p[k]["kernel"] = 0.05 * rng.standard_normal(p[k]["kernel"].shape).astype(np.float32)
    p["condition_encoder"]["conv_in"]["kernel"][:, :, 3] = 0.1 * rng.standard_normal((3, 3, 32))
    dc, _ = dc_shapes(cfg, 4, 4)
    z = jnp.asarray(rng.standard_normal((1, 4, 4, 4)).astype(np.float32))
    norm = jnp.zeros((1, 16, 16))
    empty = dc.apply({"params": p}, z, condition_input(norm, jnp.zeros((1, 16, 16), bool)))
    measured_zero = dc.apply({"params": p}, z, condition_input(norm, jnp.ones((1, 16, 16), bool)))
    assert float(jnp.abs(empty - measured_zero).max()) > 1e-3


def check_dc_vs_torch(raw, sizes, seed):
    torch.manual_seed(seed)
    model = TorchConditionalDecoder(raw).eval()
    randomize_vectors_(model, seed)
    with torch.no_grad():  # random, non-zero fusion weights
        for f in model.fusion:
            f.weight.normal_(0, 0.05)
            f.bias.normal_(0, 0.05)
    cfg = config_from_dict(raw)
    dc, shapes = dc_shapes(cfg, *sizes[0])
    params = torch_to_flax(state_dict_numpy(model), shapes)
    rng = np.random.default_rng(seed)
    f = 2 ** (len(cfg.block_out_channels) - 1)
    errs = []
    for h, w in sizes:
        z = rng.standard_normal((1, h, w, 4)).astype(np.float32)
        cond = random_condition(rng, 1, h * f, w * f)
        with torch.no_grad():
            ref = to_nhwc(model(to_nchw(z), to_nchw(cond)))
        got = jax.jit(dc.apply)({"params": params}, jnp.asarray(z), jnp.asarray(cond))
        errs.append(rel_err(got, ref))
    return errs


def test_dc_matches_torch_reference_tiny():
    errs = check_dc_vs_torch(rc.TINY_VAE, [(4, 4), (3, 5)], seed=13)
    print("D_C tiny rel err", errs)
    assert max(errs) <= 1e-4


@pytest.mark.slow
def test_dc_matches_torch_reference_full():
    errs = check_dc_vs_torch(rc.SD2_VAE, [(8, 8), (8, 12)], seed=14)
    print("D_C full SD2 rel err", errs)
    assert max(errs) <= 1e-4


def test_torch_reference_save_load_round_trip(tmp_path):
    model = TorchConditionalDecoder(rc.TINY_VAE)
    randomize_vectors_(model)
    model.save_pretrained(tmp_path)
    again = TorchConditionalDecoder.from_pretrained(tmp_path)
    for (k, a), (_, b) in zip(model.state_dict().items(), again.state_dict().items()):
        assert torch.equal(a, b), k
