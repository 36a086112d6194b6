"""Marigold + LS (multi-step DDIM, the plain decoder, lstsq per member, median) against the torch
reference on the same weights: max |depth error| / max depth."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from diffusers import AutoencoderKL as TorchVAE
from diffusers import DDIMScheduler
from diffusers import UNet2DConditionModel as TorchUNet

from convert.make_random import make_random_pipeline
from convert.pipeline_folder import import_pipeline
from convert.torch_marigold import TorchMarigoldLS
from convert.torch_models import to_nchw
from ssd_jax import marigold
from ssd_jax.checkpoint import load_checkpoint
from ssd_jax.methods.marigold_dc import MarigoldDC
from ssd_jax.model import SSDModel

pytestmark = pytest.mark.parity


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny_marigold")
    make_random_pipeline(d / "src", tiny=True)  # a Marigold-style folder: vae, unet, scheduler, text encoder
    import_pipeline(d / "src", d / "ckpt")
    return d


def _inputs(h, w, members, latent_hw, seed=0):
    rng = np.random.default_rng(seed)
    rgb = rng.uniform(-1, 1, (1, h, w, 3)).astype(np.float32)
    sparse = np.where(rng.uniform(size=(1, h, w)) < 0.05, rng.uniform(0.5, 20, (1, h, w)), 0).astype(np.float32)
    noise = rng.standard_normal((1, members, *latent_hw, 4)).astype(np.float32)
    return rgb, sparse, noise


@pytest.mark.parametrize("steps,members", [(3, 3)])
def test_tiny_marigold_ls_matches_torch(tiny, steps, members):
    params, config = load_checkpoint(tiny / "ckpt")
    assert config.scheduler.timestep_spacing == "trailing" and not config.scheduler.clip_sample  # from the folder
    # Marigold v1-0's own spacing: leading, steps_offset 1 (the folder's trailing is Marigold-DC's).
    config = dataclasses.replace(config, scheduler=dataclasses.replace(config.scheduler, timestep_spacing="leading",
                                                                       steps_offset=1))
    scheduler = DDIMScheduler.from_pretrained(tiny / "src" / "scheduler")
    scheduler = DDIMScheduler.from_config(scheduler.config, timestep_spacing="leading", steps_offset=1)
    ref = TorchMarigoldLS(TorchVAE.from_pretrained(tiny / "src" / "vae").eval(),
                          TorchUNet.from_pretrained(tiny / "src" / "unet").eval(),
                          torch.from_numpy(np.asarray(params["text_embedding"])), scheduler).eval()
    model = SSDModel(config)
    rgb, sparse, noise = _inputs(32, 40, members, marigold.latent_size(model, (32, 40)))
    with torch.no_grad():
        want = ref(to_nchw(rgb), torch.from_numpy(sparse[0]), to_nchw(noise[0]), steps).numpy()
    fwd = jax.jit(lambda p, r, n, s, v: marigold.predict_ls(model, p, r, n, s, v, marigold.schedule_for(model, steps)))
    depth, rel, degenerate = fwd(params, jnp.asarray(rgb), jnp.asarray(noise), jnp.asarray(sparse),
                                         jnp.asarray(sparse > 0))
    err = float(np.abs(np.asarray(depth[0]) - want).max() / np.abs(want).max())
    print(f"marigold-ls tiny 40x32, {steps} step(s), {members} member(s): max|depth err|/max depth = {err:.2e}")
    assert err <= 1e-4 and not bool(degenerate[0])
    assert rel.shape == (1, members, 32, 40)
    if members > 1:  # the members differ (their x_T do)
        assert float(jnp.abs(rel[0, 0] - rel[0, 1]).max()) > 1e-3


@pytest.mark.parametrize("steps,members", [(2, 2)])
def test_tiny_marigold_dc_matches_torch(tiny, steps, members):
    from convert.torch_marigold import TorchMarigoldDC

    params, config = load_checkpoint(tiny / "ckpt")
    # A leading-spacing checkpoint: Marigold-DC replaces the spacing by trailing, on both sides.
    config = dataclasses.replace(config, scheduler=dataclasses.replace(config.scheduler, timestep_spacing="leading"))
    scheduler = DDIMScheduler.from_pretrained(tiny / "src" / "scheduler")
    ref = TorchMarigoldDC(TorchVAE.from_pretrained(tiny / "src" / "vae").eval(),
                          TorchUNet.from_pretrained(tiny / "src" / "unet").eval(),
                          torch.from_numpy(np.asarray(params["text_embedding"])),
                          DDIMScheduler.from_config(scheduler.config, timestep_spacing="trailing")).eval()
    for p in ref.parameters():
        p.requires_grad_(False)
    model = SSDModel(config)
    rgb, sparse, noise = _inputs(32, 40, members, marigold.latent_size(model, (32, 40)))
    want = ref(to_nchw(rgb), torch.from_numpy(sparse[0]), to_nchw(noise[0]), steps).detach().numpy()
    schedule = marigold.schedule_for(model, steps, MarigoldDC.timestep_spacing)
    assert schedule.timesteps[0] == 999  # trailing (leading would start at 500 for 2 steps)
    fwd = jax.jit(lambda p, r, n, s, v: marigold.predict_dc(model, p, r, n, s, v, schedule))
    depth, rel, _ = fwd(params, jnp.asarray(rgb), jnp.asarray(noise), jnp.asarray(sparse), jnp.asarray(sparse > 0))
    err = float(np.abs(np.asarray(depth[0]) - want).max() / np.abs(want).max())
    print(f"marigold-dc tiny 40x32, {steps} step(s), {members} member(s): max|depth err|/max depth = {err:.2e}")
    assert err <= 1e-4 and rel.shape == (1, members, 32, 40)
    kept = jax.jit(lambda p, r, n, s, v: marigold.predict_dc(model, p, r, n, s, v, schedule, remat=False))
    kept_depth = kept(params, jnp.asarray(rgb), jnp.asarray(noise), jnp.asarray(sparse), jnp.asarray(sparse > 0))[0]
    assert float(np.abs(np.asarray(kept_depth[0]) - want).max() / np.abs(want).max()) <= 1e-4  # D's activations kept
    # The guidance does work: without its updates the reference's map is another one (and JAX's
    # equals the guided reference's above).
    unguided = ref(to_nchw(rgb), torch.from_numpy(sparse[0]), to_nchw(noise[0]), steps, lr_latent=0.0,
                   lr_affine=0.0).detach().numpy()
    assert float(np.abs(unguided - want).max() / np.abs(want).max()) > 1e-3
