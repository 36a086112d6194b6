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
from ssd_jax.configs import config_from_dict
from ssd_jax.models.build import build_module, param_shapes
from ssd_jax.models.conditional_decoder import (
    ConditionalDecoder,
    condition_channels,
    condition_input,
    conditional_decoder_from_vae,
    has_condition_mask,
    with_condition_mask,
)

pytestmark = pytest.mark.parity


def dc_shapes(cfg, h, w, mask=False):
    dc = ConditionalDecoder(cfg, condition_mask=mask)
    z = jnp.zeros((1, h, w, cfg.latent_channels))
    f = 2 ** (len(cfg.block_out_channels) - 1)
    c = jnp.zeros((1, h * f, w * f, condition_channels(mask)))
    return dc, jax.eval_shape(lambda: dc.init(jax.random.PRNGKey(0), z, c))["params"]


def random_condition(rng, b, h, w, density=0.05, mask=False):
    valid = rng.uniform(size=(b, h, w)) < density
    norm = rng.uniform(-1, 1, (b, h, w)).astype(np.float32)
    return np.asarray(condition_input(jnp.asarray(norm), jnp.asarray(valid), mask))


def test_condition_input_channels():
    """The paper's condition is C replicated x3 (0 where missing); the variant adds the mask."""
    norm = jnp.asarray([[[0.5, -0.25], [1.0, 0.75]]])
    valid = jnp.asarray([[[True, False], [True, True]]])
    three = np.asarray(condition_input(norm, valid))
    assert three.shape == (1, 2, 2, 3)
    np.testing.assert_array_equal(three[..., 0], [[[0.5, 0.0], [1.0, 0.75]]])
    assert np.array_equal(three[..., 0], three[..., 2])
    four = np.asarray(condition_input(norm, valid, True))
    assert four.shape == (1, 2, 2, 4)
    np.testing.assert_array_equal(four[..., 3], [[[1, 0], [1, 1]]])
    np.testing.assert_array_equal(four[..., :3], three)


def vae_and_params(raw, seed):
    model = build_diffusers_model(raw, seed=seed)
    cfg = config_from_dict(raw)
    params = torch_to_flax(state_dict_numpy(model), param_shapes(cfg))
    return model, cfg, params


@pytest.mark.parametrize("raw, mask", [(rc.TINY_VAE, False), (rc.TINY_VAE, True),
                                       pytest.param(rc.SD2_VAE, False, marks=pytest.mark.slow)],
                         ids=["tiny-3ch", "tiny-mask", "sd2-3ch"])
def test_dc_at_init_equals_d(raw, mask):
    _, cfg, vae_params = vae_and_params(raw, seed=11)
    dc_params = conditional_decoder_from_vae(vae_params, cfg, mask)
    dc, shapes = dc_shapes(cfg, 6, 5, mask)
    assert jax.tree_util.tree_map(np.shape, dc_params) == jax.tree_util.tree_map(lambda s: s.shape, shapes)
    # F's conv_in is E's own (Sec. 3.2); the mask channel, if any, starts at zero.
    k = dc_params["condition_encoder"]["conv_in"]["kernel"]
    np.testing.assert_array_equal(k[:, :, :3], vae_params["encoder"]["conv_in"]["kernel"])
    assert k.shape[2] == condition_channels(mask) and not np.any(k[:, :, 3:])
    rng = np.random.default_rng(0)
    z = rng.standard_normal((2, 6, 5, 4)).astype(np.float32)
    f = 2 ** (len(cfg.block_out_channels) - 1)
    vae = build_module(cfg)
    plain = np.asarray(vae.apply({"params": vae_params}, jnp.asarray(z), method=vae.decode))
    for _ in range(2):
        cond = random_condition(rng, 2, 6 * f, 5 * f, mask=mask)
        got = np.asarray(dc.apply({"params": dc_params}, jnp.asarray(z), jnp.asarray(cond)))
        assert np.abs(got - plain).max() <= 1e-6


def test_dc_zero_init_in_flax_init_too():
    cfg = config_from_dict(rc.TINY_VAE)
    dc, _ = dc_shapes(cfg, 4, 4)
    params = dc.init(jax.random.PRNGKey(1), jnp.zeros((1, 4, 4, 4)), jnp.zeros((1, 16, 16, 3)))["params"]
    for level in range(4):
        assert not np.any(np.asarray(params[f"fusion.{level}"]["kernel"]))


def test_dc_uses_the_condition_once_fusion_is_trained():
    """With non-zero fusion weights the output depends on C, and in the mask variant on the mask
    alone; without the mask a missing pixel and a measured 0 are the same input."""
    _, cfg, vae_params = vae_and_params(rc.TINY_VAE, seed=12)
    p = conditional_decoder_from_vae(vae_params, cfg, True)
    rng = np.random.default_rng(1)
    for k in [k for k in p if k.startswith("fusion.")]:
        p[k]["kernel"] = 0.05 * rng.standard_normal(p[k]["kernel"].shape).astype(np.float32)
    p["condition_encoder"]["conv_in"]["kernel"][:, :, 3] = 0.1 * rng.standard_normal((3, 3, 32))
    dc, _ = dc_shapes(cfg, 4, 4, mask=True)
    z = jnp.asarray(rng.standard_normal((1, 4, 4, 4)).astype(np.float32))
    norm = jnp.zeros((1, 16, 16))
    none, every = jnp.zeros((1, 16, 16), bool), jnp.ones((1, 16, 16), bool)
    empty = dc.apply({"params": p}, z, condition_input(norm, none, True))
    measured_zero = dc.apply({"params": p}, z, condition_input(norm, every, True))
    assert float(jnp.abs(empty - measured_zero).max()) > 1e-3
    p["condition_encoder"]["conv_in"]["kernel"][:, :, 3] = 0
    p3 = with_condition_mask(p, False)
    dc3, _ = dc_shapes(cfg, 4, 4)
    a = dc3.apply({"params": p3}, z, condition_input(norm, none))
    b = dc3.apply({"params": p3}, z, condition_input(norm, every))
    assert float(jnp.abs(a - b).max()) == 0.0
    c = dc3.apply({"params": p3}, z, condition_input(norm + 0.5, every))
    assert float(jnp.abs(a - c).max()) > 1e-3


def test_with_condition_mask_is_exact_and_refuses_a_trained_mask():
    _, cfg, vae_params = vae_and_params(rc.TINY_VAE, seed=15)
    rng = np.random.default_rng(2)
    p = conditional_decoder_from_vae(vae_params, cfg)
    for k in [k for k in p if k.startswith("fusion.")]:
        p[k]["kernel"] = 0.05 * rng.standard_normal(p[k]["kernel"].shape).astype(np.float32)
    p4 = with_condition_mask(p, True)
    assert not has_condition_mask(p) and has_condition_mask(p4)
    z = jnp.asarray(rng.standard_normal((1, 4, 4, 4)).astype(np.float32))
    norm = jnp.asarray(rng.uniform(-1, 1, (1, 16, 16)).astype(np.float32))
    valid = jnp.asarray(rng.uniform(size=(1, 16, 16)) < 0.3)
    out3 = dc_shapes(cfg, 4, 4)[0].apply({"params": p}, z, condition_input(norm, valid))
    out4 = dc_shapes(cfg, 4, 4, True)[0].apply({"params": p4}, z, condition_input(norm, valid, True))
    assert rel_err(out4, out3) <= 1e-5  # the same function (the conv sums 4 input channels instead of 3)
    back = with_condition_mask(p4, False)
    np.testing.assert_array_equal(back["condition_encoder"]["conv_in"]["kernel"], p["condition_encoder"]["conv_in"]["kernel"])
    p4["condition_encoder"]["conv_in"]["kernel"][0, 0, 3, 0] = 0.1
    with pytest.raises(ValueError, match="trained validity-mask"):
        with_condition_mask(p4, False)


def check_dc_vs_torch(raw, sizes, seed, mask=False):
    torch.manual_seed(seed)
    model = TorchConditionalDecoder(raw, condition_channels(mask)).eval()
    randomize_vectors_(model, seed)
    with torch.no_grad():  # random, non-zero fusion weights
        for f in model.fusion:
            f.weight.normal_(0, 0.05)
            f.bias.normal_(0, 0.05)
    cfg = config_from_dict(raw)
    dc, shapes = dc_shapes(cfg, *sizes[0], mask)
    params = torch_to_flax(state_dict_numpy(model), shapes)
    rng = np.random.default_rng(seed)
    f = 2 ** (len(cfg.block_out_channels) - 1)
    errs = []
    for h, w in sizes:
        z = rng.standard_normal((1, h, w, 4)).astype(np.float32)
        cond = random_condition(rng, 1, h * f, w * f, mask=mask)
        with torch.no_grad():
            ref = to_nhwc(model(to_nchw(z), to_nchw(cond)))
        got = jax.jit(dc.apply)({"params": params}, jnp.asarray(z), jnp.asarray(cond))
        errs.append(rel_err(got, ref))
    return errs


@pytest.mark.parametrize("mask", [False, True], ids=["3ch", "mask"])
def test_dc_matches_torch_reference_tiny(mask):
    errs = check_dc_vs_torch(rc.TINY_VAE, [(4, 4), (3, 5)], seed=13, mask=mask)
    print("D_C tiny rel err", errs)
    assert max(errs) <= 1e-5


@pytest.mark.slow
def test_dc_matches_torch_reference_full():
    """The paper's 3-channel D_C at the full SD2 config. With direct convolutions (torch's algorithm)
    <= 1e-5; with the CPU default (Winograd F(4x4, 3x3), im2col) its fp32 rounding adds up to ~1.2e-5
    (measured), bounded at 2e-5."""
    from ssd_jax.ops import conv_dispatch

    with conv_dispatch.conv_algorithm_scope("direct"):  # one size: each is a full-config compile
        direct = check_dc_vs_torch(rc.SD2_VAE, [(8, 12)], seed=14)
    auto = check_dc_vs_torch(rc.SD2_VAE, [(8, 8), (8, 12)], seed=14)
    print("D_C full SD2 rel err (3-channel condition): direct", direct, "auto", auto)
    assert max(direct) <= 1e-5
    assert max(auto) <= 2e-5


@pytest.mark.parametrize("channels", [3, 4])
def test_torch_reference_save_load_round_trip(tmp_path, channels):
    model = TorchConditionalDecoder(rc.TINY_VAE, channels)
    randomize_vectors_(model)
    model.save_pretrained(tmp_path)
    again = TorchConditionalDecoder.from_pretrained(tmp_path)
    assert again.condition_channels == channels
    for (k, a), (_, b) in zip(model.state_dict().items(), again.state_dict().items()):
        assert torch.equal(a, b), k
