"""Check that a ported model computes what diffusers computes.

    python -m convert.verify --src DIR [--size 96x64] [--tol 1e-4]
    python -m convert.verify --make-random DIR [--tiny]   # write random-weight models, then check

DIR is a diffusers model folder (``AutoencoderKL`` or ``UNet2DConditionModel``) or a pipeline
folder holding ``vae/`` and/or ``unet/``. Each model is loaded by diffusers (torch, fp32) and by
``convert.load_model`` (Flax), run on the same random input, and
``max |jax - torch| / max |torch|`` is printed. Exit status 1 if any error exceeds ``--tol``.
"""

from __future__ import annotations

import argparse
import gc
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ssd_jax.runtime.cli_logging import setup_logging
from ssd_jax.sizes import format_size, size_arg


def _rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.abs(a - b).max() / np.abs(b).max())


def verify_vae(folder: Path, size: tuple[int, int]) -> dict[str, float]:
    import torch
    from diffusers import AutoencoderKL as TorchVAE

    from ssd_jax.models.build import build_module

    from .diffusers_models import load_model
    from .torch_models import to_nchw, to_nhwc

    x = np.random.default_rng(0).uniform(-1, 1, (1, *size, 3)).astype(np.float32)
    model = TorchVAE.from_pretrained(folder, torch_dtype=torch.float32).eval()
    with torch.no_grad():
        lat_t = model.encode(to_nchw(x)).latent_dist.mean
        dec_t = to_nhwc(model.decode(lat_t).sample)
        lat_t = to_nhwc(lat_t)
    del model
    gc.collect()
    cfg, params = load_model(folder)
    vae = build_module(cfg)
    lat = jax.jit(lambda p, x: vae.apply({"params": p}, x, method=vae.encode))(params, jnp.asarray(x))
    dec = jax.jit(lambda p, z: vae.apply({"params": p}, z, method=vae.decode))(params, lat)
    return {"latent": _rel(lat, lat_t), "decode": _rel(dec, dec_t)}


def verify_unet(folder: Path, size: tuple[int, int]) -> dict[str, float]:
    import torch
    from diffusers import UNet2DConditionModel as TorchUNet

    from ssd_jax.models.build import build_module

    from .diffusers_models import load_model
    from .torch_models import to_nchw, to_nhwc

    model = TorchUNet.from_pretrained(folder, torch_dtype=torch.float32).eval()
    cfg_t = model.config
    rng = np.random.default_rng(0)
    h, w = size[0] // 8, size[1] // 8
    sample = rng.standard_normal((1, h, w, cfg_t.in_channels)).astype(np.float32)
    ctx_dim = cfg_t.cross_attention_dim if isinstance(cfg_t.cross_attention_dim, int) else cfg_t.cross_attention_dim[0]
    ctx = rng.standard_normal((1, 77, ctx_dim)).astype(np.float32)
    t = np.array([999])
    with torch.no_grad():
        ref = to_nhwc(model(to_nchw(sample), torch.from_numpy(t), torch.from_numpy(ctx)).sample)
    del model
    gc.collect()
    cfg, params = load_model(folder)
    unet = build_module(cfg)
    out = jax.jit(lambda p, s, t, c: unet.apply({"params": p}, s, t, c))(params, sample, t, ctx)
    return {"output": _rel(out, ref)}


def make_random(folder: Path, tiny: bool) -> None:
    from . import reference_configs as rc
    from .torch_models import build_diffusers_model

    for sub, cfg in (("vae", rc.TINY_VAE if tiny else rc.SD2_VAE), ("unet", rc.TINY_UNET if tiny else rc.MARIGOLD_UNET)):
        t0 = time.perf_counter()
        model = build_diffusers_model(cfg, seed=len(sub))
        model.save_pretrained(folder / sub)
        del model
        gc.collect()
        print(f"wrote random-weight {cfg['_class_name']} to {folder / sub} ({time.perf_counter() - t0:.0f} s)")


def _models_in(folder: Path) -> list[tuple[str, Path]]:
    from .safetensors_io import read_config

    if (folder / "config.json").is_file():
        return [(read_config(folder).get("_class_name", "?"), folder)]
    found = [(read_config(folder / s).get("_class_name", "?"), folder / s) for s in ("vae", "unet")
             if (folder / s / "config.json").is_file()]
    if not found:
        raise SystemExit(f"error: {folder} is neither a diffusers model folder nor a pipeline folder with vae/ or unet/")
    return found


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m convert.verify", description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--src", type=Path, help="diffusers model or pipeline folder")
    src.add_argument("--make-random", type=Path, metavar="DIR", help="write random-weight SD2 VAE + Marigold UNet here first")
    p.add_argument("--tiny", action="store_true", help="with --make-random: tiny configs instead of the full ones")
    p.add_argument("--size", type=size_arg(8), default="96x64", help="image size WxH, multiples of 8 (default: %(default)s)")
    p.add_argument("--tol", type=float, default=1e-4, help="max |jax - torch| / max |torch| allowed (default: %(default)s)")
    p.add_argument("--verbose", action="store_true", help="also third-party INFO logs (Orbax, JAX)")
    return p


def main(argv=None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    setup_logging(args.verbose)
    size = args.size
    jax.config.update("jax_default_matmul_precision", "highest")
    folder = args.src
    if args.make_random:
        folder = args.make_random
        make_random(folder, args.tiny)
    worst = 0.0
    for name, path in _models_in(folder):
        t0 = time.perf_counter()
        if name == "AutoencoderKL":
            errs = verify_vae(path, size)
        elif name == "UNet2DConditionModel":
            errs = verify_unet(path, size)
        else:
            print(f"skip {path}: {name} is not a model ssd_jax ports")
            continue
        for k, v in errs.items():
            print(f"{name} {path.name} {format_size(size)} {k}: max|jax-torch|/max|torch| = {v:.2e}")
        print(f"  ({time.perf_counter() - t0:.0f} s)")
        worst = max([worst, *errs.values()])
    ok = worst <= args.tol
    print(f"{'PASS' if ok else 'FAIL'}: worst relative error {worst:.2e} (tolerance {args.tol:.0e})")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
