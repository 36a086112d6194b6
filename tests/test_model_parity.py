"""Whole VAE and UNet against diffusers, loaded through the real path: a torch model saved with
``save_pretrained``, read back from disk by ``convert.load_model``. Tolerance: max |jax - torch| /
max |torch| <= 1e-4 (fp32, highest matmul precision)."""

import gc

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from helpers import rel_err

from convert import reference_configs as rc
from convert.diffusers_models import load_model
from convert.torch_models import build_diffusers_model, to_nchw, to_nhwc
from ssd_jax.models.build import build_module

pytestmark = pytest.mark.parity

TOL = 1e-4


def vae_outputs_torch(model, images):
    with torch.no_grad():
        out = []
        for x in images:
            lat = model.encode(to_nchw(x)).latent_dist.mean
            out.append((to_nhwc(lat), to_nhwc(model.decode(lat).sample)))
    return out


def vae_outputs_jax(folder, images):
    config, params = load_model(folder)
    vae = build_module(config)
    enc = jax.jit(lambda p, x: vae.apply({"params": p}, x, method=vae.encode))
    dec = jax.jit(lambda p, z: vae.apply({"params": p}, z, method=vae.decode))
    out = []
    for x in images:
        lat = enc(params, jnp.asarray(x))
        out.append((np.asarray(lat), np.asarray(dec(params, lat))))
    return out


def check_vae(config, tmp_path, sizes, name):
    model = build_diffusers_model(config, seed=1)
    rng = np.random.default_rng(0)
    images = [rng.uniform(-1, 1, (1, h, w, 3)).astype(np.float32) for h, w in sizes]
    ref = vae_outputs_torch(model, images)
    model.save_pretrained(tmp_path)
    del model
    gc.collect()
    got = vae_outputs_jax(tmp_path, images)
    for (h, w), (lat_j, dec_j), (lat_t, dec_t) in zip(sizes, got, ref):
        e_lat, e_dec = rel_err(lat_j, lat_t), rel_err(dec_j, dec_t)
        print(f"{name} {w}x{h}: latent rel err {e_lat:.2e}, decode rel err {e_dec:.2e}")
        assert e_lat <= TOL and e_dec <= TOL


def unet_inputs(config, sizes, batch, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for h, w in sizes:
        sample = rng.standard_normal((batch, h, w, config["in_channels"])).astype(np.float32)
        t = np.array([999, 500, 1, 0][:batch], np.int64)
        ctx = rng.standard_normal((batch, 77, config["cross_attention_dim"])).astype(np.float32)
        out.append((sample, t, ctx))
    return out


def check_unet(config, tmp_path, sizes, name, batch=1):
    model = build_diffusers_model(config, seed=2)
    inputs = unet_inputs(config, sizes, batch)
    with torch.no_grad():
        ref = [to_nhwc(model(to_nchw(s), torch.from_numpy(t), torch.from_numpy(c)).sample) for s, t, c in inputs]
    model.save_pretrained(tmp_path)
    del model
    gc.collect()
    cfg, params = load_model(tmp_path)
    unet = build_module(cfg)
    fwd = jax.jit(lambda p, s, t, c: unet.apply({"params": p}, s, t, c))
    for (h, w), (s, t, c), r in zip(sizes, inputs, ref):
        got = np.asarray(fwd(params, s, t, c))
        err = rel_err(got, r)
        print(f"{name} latent {w}x{h}: rel err {err:.2e}")
        assert err <= TOL


def test_tiny_vae(tmp_path):
    check_vae(rc.TINY_VAE, tmp_path, [(16, 16), (16, 24), (24, 8)], "tiny VAE")


def test_tiny_unet(tmp_path):
    # 6x10 and 7x5 are not multiples of the up factor 4: the upsample size is forwarded.
    check_unet(rc.TINY_UNET, tmp_path, [(8, 8), (6, 10), (7, 5)], "tiny UNet", batch=2)


def test_tiny_unet_conv_projection(tmp_path):
    cfg = dict(rc.TINY_UNET, use_linear_projection=False, flip_sin_to_cos=False, freq_shift=1)
    check_unet(cfg, tmp_path, [(8, 8)], "tiny UNet conv proj", batch=2)


@pytest.mark.slow
def test_full_sd2_vae(tmp_path):
    check_vae(rc.SD2_VAE, tmp_path, [(64, 64), (64, 96)], "SD2 VAE")


@pytest.mark.slow
def test_full_marigold_unet(tmp_path):
    # Latents of 64x64 and 64x96 images; 8x12 is not a multiple of 8 (upsample size forwarded).
    check_unet(rc.MARIGOLD_UNET, tmp_path, [(8, 8), (8, 12)], "Marigold UNet")
