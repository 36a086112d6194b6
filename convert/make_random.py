"""Write a Marigold-E2E-style (or Marigold-style) diffusers pipeline folder with random weights (no download).

Used by the tests, the README's end-to-end command and the timing benchmarks: ``vae/`` and
``unet/`` saved by diffusers' ``save_pretrained``, ``scheduler/`` (DDIM, scaled_linear,
v_prediction), ``model_index.json`` naming the pipeline class the real folders name
(``StableDiffusionPipeline`` as Marigold-E2E's trainer saves it, ``MarigoldDepthPipeline`` with
``kind="marigold"``), and either a tiny CLIP ``text_encoder/`` + ``tokenizer/`` or a random
``text_embedding.npy`` ([77, D], or [2, D] for a Marigold folder).
"""

from __future__ import annotations

import gc
import json
from pathlib import Path

import numpy as np
from safetensors import SafetensorError

from ssd_jax.runtime.cli_logging import setup_logging
from ssd_jax.runtime.errors import os_error_line

from . import reference_configs as rc
from .torch_models import build_diffusers_model, randomize_vectors_


def write_scheduler(folder: Path) -> None:
    from diffusers import DDIMScheduler

    DDIMScheduler.from_config(rc.MARIGOLD_SCHEDULER).save_pretrained(folder)


def write_tiny_clip(folder: Path, hidden: int, seed: int = 0) -> None:
    """A 2-layer random CLIP text encoder and a minimal CLIP tokenizer (pad token '!', as SD2)."""
    import torch
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer

    vocab = {"!": 0, "a</w>": 1, "b</w>": 2, "<|startoftext|>": 3, "<|endoftext|>": 4}
    tmp = folder / "_vocab"
    tmp.mkdir(parents=True, exist_ok=True)
    (tmp / "vocab.json").write_text(json.dumps(vocab))
    (tmp / "merges.txt").write_text("#version: 0.2\n")
    CLIPTokenizer(str(tmp / "vocab.json"), str(tmp / "merges.txt"), pad_token="!",
                  model_max_length=77).save_pretrained(folder / "tokenizer")
    for f in tmp.iterdir():
        f.unlink()
    tmp.rmdir()
    torch.manual_seed(seed)
    cfg = CLIPTextConfig(vocab_size=len(vocab), hidden_size=hidden, intermediate_size=2 * hidden, num_attention_heads=4,
                         num_hidden_layers=2, max_position_embeddings=77, bos_token_id=3, eos_token_id=4, pad_token_id=0)
    CLIPTextModel(cfg).eval().save_pretrained(folder / "text_encoder")


def make_random_pipeline(folder: str | Path, tiny: bool = True, text_encoder: bool = True,
                         conditional_decoder: bool = False, seed: int = 0, condition_mask: bool = False,
                         variant: str = "late_fusion", kind: str = "marigold-e2e") -> Path:
    """Write the folder and return it. ``conditional_decoder=True`` adds a torch reference D_C
    with random (non-zero) fusion weights (3-channel condition, or 4 with ``condition_mask``, its
    mask weights random too); ``text_encoder=False`` writes ``text_embedding.npy``. An early-fusion
    ``variant`` (``ssd_jax.variants``): a 12-channel UNet, ``ssd_variant`` in ``model_index.json``
    and, for ``conditional_encoder``, a random ``conditional_encoder/`` (weights of its own, not E's).
    ``kind``: ``marigold-e2e`` or ``marigold`` (a late-fusion folder's ``model_index.json``, and so
    the empty prompt's padding ``convert`` gives it)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    vae_cfg, unet_cfg = (rc.TINY_VAE, rc.TINY_UNET) if tiny else (rc.SD2_VAE, rc.MARIGOLD_UNET)
    if variant != "late_fusion":
        unet_cfg = {**unet_cfg, "in_channels": 3 * vae_cfg.get("latent_channels", 4)}
        (folder / "model_index.json").write_text(json.dumps({"_class_name": "MarigoldSSDPipeline", "ssd_variant": variant}))
    else:
        name = {"marigold-e2e": "StableDiffusionPipeline", "marigold": "MarigoldDepthPipeline"}[kind]
        (folder / "model_index.json").write_text(json.dumps({"_class_name": name}))
    if variant == "conditional_encoder":
        from .torch_early_fusion import TorchConditionalEncoder

        enc = TorchConditionalEncoder.from_vae(build_diffusers_model(vae_cfg, seed=seed + 3))
        enc.save_pretrained(folder / "conditional_encoder")
    for sub, cfg, s in (("vae", vae_cfg, seed), ("unet", unet_cfg, seed + 1)):
        model = build_diffusers_model(cfg, seed=s)
        model.save_pretrained(folder / sub)
        del model
        gc.collect()
    write_scheduler(folder / "scheduler")
    dim = unet_cfg["cross_attention_dim"]
    if text_encoder:
        write_tiny_clip(folder, dim, seed)
    else:
        tokens = 2 if kind == "marigold" and variant == "late_fusion" else 77
        emb = np.random.default_rng(seed).standard_normal((tokens, dim)).astype(np.float32)
        np.save(folder / "text_embedding.npy", emb)
    if conditional_decoder:
        import torch

        from .torch_conditional_decoder import TorchConditionalDecoder

        torch.manual_seed(seed + 2)
        dc = TorchConditionalDecoder(vae_cfg, 4 if condition_mask else 3).eval()
        randomize_vectors_(dc, seed + 2)
        with torch.no_grad():
            for f in dc.fusion:
                f.weight.normal_(0, 0.05)
                f.bias.normal_(0, 0.05)
            if condition_mask:
                dc.condition_encoder.conv_in.weight[:, 3].normal_(0, 0.1)
        dc.save_pretrained(folder / "conditional_decoder")
    return folder


def write_demo_inputs(folder: Path, h: int = 240, w: int = 320, n_points: int = 500, seed: int = 0) -> None:
    """A smooth synthetic RGB image and a sparse depth map of ``n_points`` points (metres):
    ``folder/image.png`` and ``folder/sparse.npy``, for trying the CLIs without any download."""
    from PIL import Image

    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    depth = 2.0 + 6.0 * yy / h + 1.5 * np.sin(xx / 25.0)  # a tilted, rippled floor
    shade = (np.stack([np.sin(xx / 17.0), np.cos(yy / 11.0), np.sin((xx + yy) / 23.0)], -1) + 1) / 2
    rgb = (255 * shade / (1 + 0.1 * depth[..., None])).astype(np.uint8)
    folder.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rgb).save(folder / "image.png")
    idx = rng.choice(h * w, n_points, replace=False)
    sparse = np.zeros(h * w, np.float32)
    sparse[idx] = depth.reshape(-1)[idx]
    np.save(folder / "sparse.npy", sparse.reshape(h, w))


def build_parser():
    import argparse

    p = argparse.ArgumentParser(prog="python -m convert.make_random", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, type=Path, help="pipeline folder to write")
    p.add_argument("--tiny", action="store_true", help="tiny configs instead of the full SD2 VAE + Marigold UNet")
    p.add_argument("--text-encoder", action="store_true",
                   help="write a tiny random CLIP text_encoder/ + tokenizer/ (else text_embedding.npy)")
    p.add_argument("--conditional-decoder", action="store_true",
                   help="also write a random torch conditional decoder (conditional_decoder/)")
    p.add_argument("--marigold", action="store_true",
                   help="a Marigold (v1-0-like) folder: model_index.json names MarigoldDepthPipeline, so convert "
                        "embeds the empty prompt unpadded (2 tokens), as Marigold was trained (else a Marigold-E2E one)")
    p.add_argument("--condition-mask", action="store_true",
                   help="that conditional decoder takes 4 condition channels (sparse depth x3 + validity mask) "
                        "instead of the paper's 3")
    p.add_argument("--verbose", action="store_true", help="also third-party INFO logs (Orbax, JAX)")
    return p


def main(argv=None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    setup_logging(args.verbose)
    if args.out.exists() and (not args.out.is_dir() or any(args.out.iterdir())):
        raise SystemExit(f"error: {args.out} exists and is not an empty folder")
    existed = args.out.exists()
    try:
        make_random_pipeline(args.out, tiny=args.tiny, text_encoder=args.text_encoder,
                             conditional_decoder=args.conditional_decoder, condition_mask=args.condition_mask,
                             kind="marigold" if args.marigold else "marigold-e2e")
        write_demo_inputs(args.out / "demo")
    except (OSError, SafetensorError) as e:  # an unwritable or full --out: what was written is removed
        import shutil

        for entry in (args.out.iterdir() if existed and args.out.is_dir() else ()):
            shutil.rmtree(entry, ignore_errors=True) if entry.is_dir() else entry.unlink(missing_ok=True)
        if not existed:
            shutil.rmtree(args.out, ignore_errors=True)
        reason = os_error_line(e) if isinstance(e, OSError) else str(e).splitlines()[0][:200]
        raise SystemExit(f"error: {args.out}: {reason}") from None
    print(f"wrote random-weight pipeline folder {args.out} and demo inputs {args.out / 'demo'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
