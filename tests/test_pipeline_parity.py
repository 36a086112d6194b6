"""The whole single-step pipeline against an independent torch implementation of the same step
(diffusers UNet + VAE, the torch reference D_C, torch.linalg.lstsq): max |depth error| / max depth."""

import gc

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from diffusers import AutoencoderKL as TorchVAE
from diffusers import UNet2DConditionModel as TorchUNet

from convert.make_random import make_random_pipeline
from convert.pipeline_folder import import_pipeline
from convert.torch_conditional_decoder import TorchConditionalDecoder
from convert.torch_models import to_nchw
from convert.torch_pipeline import TorchSSD
from ssd_jax.checkpoint import load_checkpoint
from ssd_jax.model import SSDModel
from ssd_jax.pipeline import Pipeline

pytestmark = pytest.mark.parity


def inputs(sizes, seed=0, density=0.05):
    rng = np.random.default_rng(seed)
    out = []
    for h, w in sizes:
        rgb = rng.uniform(-1, 1, (2, h, w, 3)).astype(np.float32)
        valid = rng.uniform(size=(2, h, w)) < density
        sparse = np.where(valid, rng.uniform(0.5, 20, (2, h, w)), 0).astype(np.float32)
        out.append((rgb, sparse))
    return out


def torch_reference(folder, emb, alpha_bar):
    vae = TorchVAE.from_pretrained(folder / "vae").eval()
    unet = TorchUNet.from_pretrained(folder / "unet").eval()
    dc = TorchConditionalDecoder.from_pretrained(folder / "conditional_decoder")
    return TorchSSD(vae, unet, dc, torch.from_numpy(np.asarray(emb)), alpha_bar).eval()


def check(folder, ckpt, sizes, name, bf16=False):
    params, config = load_checkpoint(ckpt)
    ref_model = torch_reference(folder, params["text_embedding"], config.scheduler.alpha_bar(999))
    data = inputs(sizes)
    with torch.no_grad():
        refs = [ref_model(to_nchw(rgb), torch.from_numpy(sp)).numpy() for rgb, sp in data]
    del ref_model
    gc.collect()
    errs = []
    for dtype in ["float32"] + (["bfloat16"] if bf16 else []):
        model = SSDModel(config, dtype)
        fwd = jax.jit(model.predict)
        for (h, w), (rgb, sp), ref in zip(sizes, data, refs):
            valid = sp > 0
            depth, _rel, deg = fwd(params, jnp.asarray(rgb), jnp.asarray(sp), jnp.asarray(valid),
                                  jnp.asarray(sp), jnp.asarray(valid))
            err = float(np.abs(np.asarray(depth) - ref).max() / np.abs(ref).max())
            print(f"{name} {dtype} {w}x{h}: max|depth err|/max depth = {err:.2e}")
            errs.append((dtype, err))
            assert not np.any(np.asarray(deg))
    return errs


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny_pipe")
    make_random_pipeline(d / "src", tiny=True, conditional_decoder=True)
    import_pipeline(d / "src", d / "ckpt")
    return d


def test_tiny_pipeline_matches_torch(tiny):
    errs = check(tiny / "src", tiny / "ckpt", [(32, 32), (24, 40)], "tiny", bf16=True)
    assert max(e for d, e in errs if d == "float32") <= 1e-4
    # bf16 compute with fp32 params: a coarser but bounded error.
    assert max(e for d, e in errs if d == "bfloat16") <= 5e-2


def test_tiny_pipeline_mask_variant_matches_torch(tmp_path):
    """The opt-in 4-channel condition (C x3 + validity mask, random mask weights) end to end."""
    make_random_pipeline(tmp_path / "src", tiny=True, conditional_decoder=True, condition_mask=True, seed=3)
    import_pipeline(tmp_path / "src", tmp_path / "ckpt")
    assert load_checkpoint(tmp_path / "ckpt")[1].condition_mask
    errs = check(tmp_path / "src", tmp_path / "ckpt", [(32, 32)], "tiny mask variant")
    assert max(e for _, e in errs) <= 1e-4


def test_pipeline_api_equals_model_at_native_resolution(tiny):
    """Pipeline (processing resolution 0, size a multiple of 8) == SSDModel.predict on the same input."""
    params, config = load_checkpoint(tiny / "ckpt")
    pipe = Pipeline(params, config, processing_resolution=0)
    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    sp = np.where(rng.uniform(size=(24, 32)) < 0.1, rng.uniform(1, 9, (24, 32)), 0).astype(np.float32)
    got = pipe(img, sp)
    rgb = img.astype(np.float32)[None] / 127.5 - 1
    v = sp[None] > 0
    ref, _, _ = SSDModel(config).predict(params, jnp.asarray(rgb), jnp.asarray(sp[None]), jnp.asarray(v),
                                         jnp.asarray(sp[None]), jnp.asarray(v))
    np.testing.assert_allclose(got, np.asarray(ref)[0], rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_full_pipeline_matches_torch(tmp_path):
    make_random_pipeline(tmp_path / "src", tiny=False, text_encoder=False, conditional_decoder=True)
    import_pipeline(tmp_path / "src", tmp_path / "ckpt", text_embedding=tmp_path / "src" / "text_embedding.npy")
    # One non-square size (each size and dtype is a separate full-model compile, ~1 min on CI's CPU);
    # the tiny test above covers a second size.
    errs = check(tmp_path / "src", tmp_path / "ckpt", [(64, 96)], "full", bf16=True)
    assert max(e for d, e in errs if d == "float32") <= 1e-4
    assert max(e for d, e in errs if d == "bfloat16") <= 5e-2
