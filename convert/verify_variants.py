"""Check that each early-fusion ablation variant in JAX computes what its torch reference computes.

    python -m convert.verify_variants                        # full SD2 VAE + Marigold UNet (12 channels), 96x64
    python -m convert.verify_variants --configs tiny --size 40x32 --variants conditional_encoder

Both sides hold the same random weights: a diffusers VAE (E and D), a 12-channel Marigold UNet
and, for ``conditional_encoder``, a second VAE's encoder as the trainable copy (weights of its own,
so using E by mistake shows). Per module it prints ``max |jax - torch| / max |torch|`` of the
condition latent (E or the copy, scaled), the UNet's output and D's output; end to end, of the
metric depth of :class:`convert.torch_early_fusion.TorchEarlyFusion` against
``SSDModel.predict``. fp32, highest matmul precision. Exit status 1 when a module exceeds
``--tol-module`` or the depth ``--tol-run``.
"""

from __future__ import annotations

import argparse
import gc
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import torch

from ssd_jax.configs import SSDConfig, config_from_dict
from ssd_jax.depth.interpolation import interpolate_batch
from ssd_jax.model import SSDModel
from ssd_jax.models.build import param_shapes
from ssd_jax.runtime.cli_logging import setup_logging
from ssd_jax.sizes import format_size, size_arg
from ssd_jax.variants import EARLY_FUSION, INTERPOLATED, early_params, encoder_of, variants_arg

from . import reference_configs as rc
from .torch_early_fusion import TorchConditionalEncoder, TorchEarlyFusion
from .torch_models import build_diffusers_model, state_dict_numpy, to_nchw, to_nhwc
from .verify import _rel
from .weights import torch_to_flax


def build(configs: str, seed: int = 0):
    """torch modules and the Flax params of the same random weights."""
    vae_cfg, unet_cfg = (rc.TINY_VAE, rc.TINY_UNET) if configs == "tiny" else (rc.SD2_VAE, rc.MARIGOLD_UNET)
    unet_cfg = {**unet_cfg, "in_channels": 3 * vae_cfg.get("latent_channels", 4)}
    vae_t = build_diffusers_model(vae_cfg, seed)
    enc_t = TorchConditionalEncoder.from_vae(build_diffusers_model(vae_cfg, seed + 3))
    unet_t = build_diffusers_model(unet_cfg, seed + 1)
    vae_c, unet_c = config_from_dict(vae_cfg), config_from_dict(unet_cfg)
    vae = torch_to_flax(state_dict_numpy(vae_t), param_shapes(vae_c), what="VAE")
    enc = torch_to_flax(state_dict_numpy(enc_t), encoder_of(param_shapes(vae_c)), what="conditional encoder")
    unet = torch_to_flax(state_dict_numpy(unet_t), param_shapes(unet_c), what="UNet")
    gc.collect()
    emb = np.random.default_rng(seed).standard_normal((77, unet_c.cross_attention_dim_tuple[0])).astype(np.float32)
    params = early_params("conditional_encoder", vae, unet, emb, enc)  # each variant takes its groups
    return (vae_t, unet_t, enc_t, torch.from_numpy(emb)), params, (vae_c, unet_c)


def inputs(size, seed=0, density=0.05):
    h, w = size
    rng = np.random.default_rng(seed)
    rgb = rng.uniform(-1, 1, (1, h, w, 3)).astype(np.float32)
    valid = rng.uniform(size=(1, h, w)) < density
    sparse = np.where(valid, rng.uniform(0.5, 20, (1, h, w)), 0).astype(np.float32)
    return rgb, sparse, valid


def verify(variant: str, torch_side, params, configs, size) -> dict[str, float]:
    vae_t, unet_t, enc_t, emb = torch_side
    config = SSDConfig(*configs, variant=variant)
    params = {k: v for k, v in params.items() if k != "conditional_encoder" or variant == "conditional_encoder"}
    ref = TorchEarlyFusion(vae_t, unet_t, enc_t if variant == "conditional_encoder" else None, emb,
                           config.scheduler.alpha_bar(config.timestep), interpolated=variant in INTERPOLATED).eval()
    model = SSDModel(config)
    rgb, sparse, valid = inputs(size)
    dense = interpolate_batch(sparse, valid) if model.interpolates else None
    errs = {}
    with torch.no_grad():
        cond_t = ref.condition_image(torch.from_numpy(sparse))
        lat_t = to_nhwc(ref.condition_encoder(cond_t) * ref.scaling)
        cond = np.ascontiguousarray(cond_t.permute(0, 2, 3, 1).numpy())
    lat = jax.jit(model.condition_latent)(params, jnp.asarray(cond))
    errs["condition latent"] = _rel(lat, lat_t)
    rng = np.random.default_rng(1)
    h, w = size[0] // 8, size[1] // 8
    x = rng.standard_normal((1, h, w, 12)).astype(np.float32)
    with torch.no_grad():
        v_t = to_nhwc(unet_t(to_nchw(x), torch.tensor([999]), emb[None]).sample)
        z = rng.standard_normal((1, h, w, 4)).astype(np.float32)
        d_t = to_nhwc(vae_t.decode(to_nchw(z)).sample)
    v = jax.jit(lambda p, a, b: model.unet_output(p, a, b, jnp.array([999]), None))(params, x[..., :4], x[..., 4:])
    errs["UNet"] = _rel(v, v_t)  # the 12 channels split as [m, x_t + c]: concat order is the same
    from ssd_jax.models.vae import AutoencoderKL
    from ssd_jax.params import plain_vae_decoder_params

    d = jax.jit(lambda p, z: model.vae.apply({"params": plain_vae_decoder_params(p)}, z, method=AutoencoderKL.decode))(
        params, jnp.asarray(z))
    errs["D"] = _rel(d, d_t)
    with torch.no_grad():
        want = ref(to_nchw(rgb), torch.from_numpy(sparse)).numpy()
    got, _, _ = jax.jit(model.predict)(params, rgb, sparse, valid, sparse, valid,
                                       dense_proc=None if dense is None else jnp.asarray(dense))
    errs["depth"] = _rel(got, want)
    return errs


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m convert.verify_variants", description=__doc__.split("\n\n")[0])
    p.add_argument("--configs", choices=("full", "tiny"), default="full",
                   help="full: SD2 VAE + Marigold UNet; tiny: the test configs (default: %(default)s)")
    p.add_argument("--size", type=size_arg(8), default="96x64", help="image size WxH, multiples of 8 (default: %(default)s)")
    p.add_argument("--variants", type=variants_arg(EARLY_FUSION), default=",".join(EARLY_FUSION),
                   help="comma-separated (default: %(default)s)")
    p.add_argument("--tol-module", type=float, default=1e-5, help="max relative error per module (default: %(default)s)")
    p.add_argument("--tol-run", type=float, default=1e-4, help="max relative error of the depth (default: %(default)s)")
    p.add_argument("--verbose", action="store_true", help="also third-party INFO logs (Orbax, JAX)")
    return p


def main(argv=None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    setup_logging(args.verbose)
    size = args.size
    names = args.variants
    jax.config.update("jax_default_matmul_precision", "highest")
    t0 = time.perf_counter()
    torch_side, params, configs = build(args.configs)
    print(f"built the {args.configs} models ({time.perf_counter() - t0:.0f} s)")
    ok = True
    for variant in names:
        t0 = time.perf_counter()
        errs = verify(variant, torch_side, params, configs, size)
        for k, v in errs.items():
            tol = args.tol_run if k == "depth" else args.tol_module
            ok &= v <= tol
            print(f"{variant} {args.configs} {format_size(size)} {k}: max|jax-torch|/max|torch| = {v:.2e} (tol {tol:.0e})")
        print(f"  ({time.perf_counter() - t0:.0f} s)")
        gc.collect()
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
