"""Each tricky part of the port on its own, against the diffusers torch module (fp32)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from diffusers.models.attention_processor import Attention as TorchAttention
from diffusers.models.downsampling import Downsample2D as TorchDownsample
from diffusers.models.embeddings import get_timestep_embedding
from diffusers.models.resnet import ResnetBlock2D as TorchResnet
from diffusers.models.transformers.transformer_2d import (
    Transformer2DModel as TorchTransformer2D,
)
from diffusers.models.upsampling import Upsample2D as TorchUpsample
from flax import traverse_util
from helpers import port, rel_err

from convert.torch_models import randomize_vectors_, to_nchw, to_nhwc
from ssd_jax.models.attention import Attention, Transformer2DModel, dot_product_attention
from ssd_jax.models.embeddings import timestep_embedding
from ssd_jax.models.layers import Downsample2D, GroupNorm, ResnetBlock2D, Upsample2D, nearest_resize

pytestmark = pytest.mark.parity

TOL = 1e-5
rng = np.random.default_rng(0)


def randn(*shape):
    return rng.standard_normal(shape).astype(np.float32)


def run_both(torch_module, flax_module, x_nhwc, *extra_torch, extra_flax=()):
    torch.manual_seed(0)
    randomize_vectors_(torch_module)
    params = port(torch_module, flax_module, jnp.asarray(x_nhwc), *extra_flax)
    with torch.no_grad():
        ref = torch_module(to_nchw(x_nhwc), *extra_torch)
    got = flax_module.apply({"params": params}, jnp.asarray(x_nhwc), *extra_flax)
    return np.asarray(got), ref, params


@pytest.mark.parametrize("padding", [0, 1])
@pytest.mark.parametrize("hw", [(8, 8), (7, 9), (6, 11)])
def test_downsample_padding(padding, hw):
    """VAE: (0,1,0,1) pad then VALID stride-2 conv; UNet: symmetric pad 1. Odd sizes included."""
    x = randn(2, *hw, 8)
    t = TorchDownsample(8, use_conv=True, out_channels=8, padding=padding, name="op")
    got, ref, _ = run_both(t, Downsample2D(8, padding=padding), x)
    assert got.shape == to_nhwc(ref).shape
    assert rel_err(got, to_nhwc(ref)) < TOL


def test_vae_and_unet_downsample_differ():
    """The two paddings really are different computations (so the tests above can fail)."""
    x = randn(1, 8, 8, 4)
    params = Downsample2D(4, padding=1).init(jax.random.PRNGKey(0), x)
    a = Downsample2D(4, padding=1).apply(params, x)
    b = Downsample2D(4, padding=0).apply(params, x)
    assert float(jnp.abs(a - b).max()) > 1e-2


@pytest.mark.parametrize("out_size", [None, (9, 13), (16, 10)])
def test_upsample_nearest(out_size):
    x = randn(2, 5, 7, 8)
    t = TorchUpsample(8, use_conv=True, out_channels=8)
    got, ref, _ = run_both(t, Upsample2D(8), x, out_size, extra_flax=(out_size,))
    assert rel_err(got, to_nhwc(ref)) < TOL


def test_nearest_resize_matches_torch_interpolate():
    x = randn(1, 11, 6, 3)
    for size in [(22, 12), (21, 12), (31, 16), (12, 7)]:
        ref = torch.nn.functional.interpolate(to_nchw(x), size=size, mode="nearest")
        np.testing.assert_array_equal(np.asarray(nearest_resize(jnp.asarray(x), size)), to_nhwc(ref))


@pytest.mark.parametrize("flip", [True, False])
@pytest.mark.parametrize("shift", [0, 1])
@pytest.mark.parametrize("dim", [320, 33])
def test_timestep_embedding(flip, shift, dim):
    t = np.array([0, 1, 17, 500, 999], np.float32)
    ref = get_timestep_embedding(torch.from_numpy(t), dim, flip_sin_to_cos=flip, downscale_freq_shift=shift).numpy()
    got = np.asarray(timestep_embedding(jnp.asarray(t), dim, flip, shift))
    # Frequencies agree to an fp32 ulp (torch's exp is not always correctly rounded), and the
    # phase t * f carries that ulp times t: the bound grows with t.
    bound = 2e-6 + t[:, None] * 1.2e-7
    assert np.all(np.abs(got - ref) <= bound)
    assert np.abs(got - ref)[:3].max() < 2e-6


def test_timestep_embedding_order_is_cos_then_sin():
    emb = np.asarray(timestep_embedding(jnp.zeros((1,)), 8, flip_sin_to_cos=True))
    np.testing.assert_array_equal(emb[0], [1, 1, 1, 1, 0, 0, 0, 0])


def test_group_norm():
    x = 3 + 2 * randn(2, 5, 6, 64)
    ref_mod = torch.nn.GroupNorm(8, 64, eps=1e-6)
    got, ref, _ = run_both(ref_mod, GroupNorm(8, 1e-6), x)
    assert rel_err(got, to_nhwc(ref)) < TOL


@pytest.mark.parametrize("in_ch,out_ch", [(16, 16), (16, 32)])
def test_resnet_block_with_time_embedding(in_ch, out_ch):
    x, temb = randn(2, 6, 5, in_ch), randn(2, 24)
    t = TorchResnet(in_channels=in_ch, out_channels=out_ch, temb_channels=24, groups=8, eps=1e-5)
    got, ref, params = run_both(t, ResnetBlock2D(out_ch, 8, 1e-5), x, torch.from_numpy(temb),
                                extra_flax=(jnp.asarray(temb),))
    assert ("conv_shortcut" in params) == (in_ch != out_ch)
    assert rel_err(got, to_nhwc(ref)) < TOL


@pytest.mark.parametrize("heads,dim_head", [(1, 32), (4, 8)])
@pytest.mark.parametrize("cross", [False, True])
def test_attention_head_split(heads, dim_head, cross):
    x = randn(2, 13, 32)
    ctx = randn(2, 7, 24) if cross else None
    t = TorchAttention(query_dim=32, heads=heads, dim_head=dim_head, cross_attention_dim=24 if cross else None)
    f = Attention(heads, dim_head)
    extra_t = (torch.from_numpy(ctx),) if cross else ()
    extra_f = (jnp.asarray(ctx),) if cross else ()
    got, ref, _ = run_both_tokens(t, f, x, extra_t, extra_f)
    assert rel_err(got, ref) < TOL


def run_both_tokens(t, f, x, extra_t=(), extra_f=()):
    randomize_vectors_(t)
    params = port(t, f, jnp.asarray(x), *extra_f)
    with torch.no_grad():
        ref = t(torch.from_numpy(x), *extra_t).numpy()
    return np.asarray(f.apply({"params": params}, jnp.asarray(x), *extra_f)), ref, params


def test_untransposed_square_weight_is_caught():
    """A square Linear weight loaded without its transpose must break parity."""
    x = randn(2, 13, 32)
    t = TorchAttention(query_dim=32, heads=4, dim_head=8)
    f = Attention(4, 8)
    got, ref, params = run_both_tokens(t, f, x)
    assert rel_err(got, ref) < TOL
    flat = traverse_util.flatten_dict(params)
    flat[("to_q", "kernel")] = flat[("to_q", "kernel")].T
    bad = f.apply({"params": traverse_util.unflatten_dict(flat)}, jnp.asarray(x))
    assert rel_err(bad, ref) > 1e-2


def test_vae_style_attention_block():
    """Single head with head dim = channels, group_norm on the input and a residual."""
    c = 64
    x = randn(2, 4, 5, c)
    t = TorchAttention(query_dim=c, heads=1, dim_head=c, rescale_output_factor=1.0, eps=1e-6, norm_num_groups=32,
                       residual_connection=True, bias=True, upcast_softmax=True, _from_deprecated_attn_block=True)
    f = Attention(1, c, qkv_bias=True, norm_groups=32, norm_eps=1e-6, residual=True)
    randomize_vectors_(t)
    tokens = x.reshape(2, 20, c)
    params = port(t, f, jnp.asarray(tokens))
    with torch.no_grad():
        ref = to_nhwc(t(to_nchw(x)))
    got = np.asarray(f.apply({"params": params}, jnp.asarray(tokens))).reshape(x.shape)
    assert rel_err(got, ref) < TOL


@pytest.mark.parametrize("linear", [True, False])
def test_transformer2d_linear_vs_conv_projection(linear):
    x, ctx = randn(2, 5, 6, 32), randn(2, 7, 16)
    t = TorchTransformer2D(num_attention_heads=4, attention_head_dim=8, in_channels=32, norm_num_groups=8,
                           cross_attention_dim=16, use_linear_projection=linear)
    f = Transformer2DModel(4, 8, 1, norm_groups=8, use_linear_projection=linear)
    randomize_vectors_(t)
    params = port(t, f, jnp.asarray(x), jnp.asarray(ctx))
    assert params["proj_in"]["kernel"].ndim == (2 if linear else 4)
    with torch.no_grad():
        ref = to_nhwc(t(to_nchw(x), encoder_hidden_states=torch.from_numpy(ctx)).sample)
    got = np.asarray(f.apply({"params": params}, jnp.asarray(x), jnp.asarray(ctx)))
    assert rel_err(got, ref) < TOL


def test_chunked_attention_equals_unchunked():
    q, k, v = randn(1, 300, 2, 16), randn(1, 77, 2, 16), randn(1, 77, 2, 16)
    full = dot_product_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), query_chunk=1024)
    chunked = dot_product_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), query_chunk=64)
    ref = torch.nn.functional.scaled_dot_product_attention(
        *(torch.from_numpy(a).transpose(1, 2) for a in (q, k, v))).transpose(1, 2).numpy()
    assert rel_err(full, ref) < TOL
    assert rel_err(chunked, ref) < TOL


def test_chunked_attention_backward_keeps_one_block_of_logits():
    """The gradient through query-chunked attention equals the unchunked one, and its backward
    recomputes each block's logits rather than keeping all blocks' (each block is rematerialised):
    XLA's temporaries stay far below the full ``[H, Nq, Nk]`` logits."""
    q, k, v = (jnp.asarray(randn(1, n, 2, 16)) for n in (2048, 2048, 2048))
    loss = lambda chunk: lambda q, k, v: jnp.sum(dot_product_attention(q, k, v, query_chunk=chunk) ** 2)  # noqa: E731
    want = jax.grad(loss(4096), (0, 1, 2))(q, k, v)
    got = jax.jit(jax.grad(loss(256), (0, 1, 2)))(q, k, v)
    assert all(rel_err(np.asarray(g), np.asarray(w)) < TOL for g, w in zip(got, want))
    temps = jax.jit(jax.grad(loss(256), (0, 1, 2))).lower(q, k, v).compile().memory_analysis().temp_size_in_bytes
    full_logits = 2 * 2048 * 2048 * 4  # heads x queries x keys, f32: 32 MiB
    assert temps < full_logits / 2, temps
