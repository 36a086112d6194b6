"""Marigold's sampling in ssd-jax against diffusers' MarigoldDepthPipeline at the full configs.

    python -m convert.verify_diffusers_marigold [--workdir DIR] [--tiny]

Writes a random-weight Marigold folder (the full SD2 VAE and Marigold UNet, a small CLIP text
encoder of the UNet's width and a tokenizer; ``model_index.json`` names ``MarigoldDepthPipeline``),
converts it (so the 2-token empty-prompt embedding), and runs both pipelines from the same x_T,
each embedding the prompt itself, fp32: native size and through a processing resolution
(diffusers' antialiased resize and replicate padding), 1 and 3 members, 2-4 DDIM steps. Prints
``max |ours - diffusers|`` of the affine-invariant prediction in [0, 1] before any fit, and of
each member before the ensembling. Goal: <= 1e-4. Needs ~14 GB of memory and ~5 GB of disk.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from ssd_jax.runtime.cli_logging import setup_logging

CASES = (  # (H, W, processing resolution, members, steps)
    (48, 64, 0, 1, 2),
    (76, 100, 64, 1, 3),
    (76, 100, 64, 3, 4),
)


def run(workdir: Path, tiny: bool = False) -> list[tuple]:
    import jax
    import torch
    from diffusers import AutoencoderKL, DDIMScheduler, MarigoldDepthPipeline, UNet2DConditionModel
    from PIL import Image
    from transformers import CLIPTextModel, CLIPTokenizer

    from ssd_jax import marigold
    from ssd_jax.pipeline import Pipeline, Sampling, padded, prepare_image, processing_size, resize_and_pad

    from .make_random import make_random_pipeline
    from .pipeline_folder import import_pipeline

    src, ckpt = workdir / "src", workdir / "ckpt"
    if not (src / "unet").is_dir():
        make_random_pipeline(src, tiny=tiny, kind="marigold")
    if not ckpt.exists():
        import_pipeline(src, ckpt)
    pipe = MarigoldDepthPipeline(unet=UNet2DConditionModel.from_pretrained(src / "unet").eval(),
                                 vae=AutoencoderKL.from_pretrained(src / "vae").eval(),
                                 scheduler=DDIMScheduler.from_pretrained(src / "scheduler"),
                                 text_encoder=CLIPTextModel.from_pretrained(src / "text_encoder").eval(),
                                 tokenizer=CLIPTokenizer.from_pretrained(src / "tokenizer"), prediction_type="depth")
    pipe.set_progress_bar_config(disable=True)
    captured = {}
    ensemble = pipe.ensemble_depth

    def capture(depth, *args, **kwargs):
        captured["members"] = depth[:, 0].numpy().copy()
        return ensemble(depth, *args, **kwargs)

    pipe.ensemble_depth = capture
    rows = []
    rng = np.random.default_rng(0)
    with jax.default_matmul_precision("highest"):
        for h, w, res, members, steps in CASES:
            rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
            ours = Pipeline.from_checkpoint(ckpt, processing_resolution=res, method="marigold-ls",
                                            sampling=Sampling(steps, members, 2024, "points"))
            size = processing_size(h, w, res)
            psize = tuple(padded(n, ours.model.latent_factor) for n in size)
            x_t = np.asarray(ours.initial_noise(psize))[0]  # [E, h, w, 4]
            with torch.no_grad():
                out = pipe(Image.fromarray(rgb), num_inference_steps=steps, ensemble_size=members,
                           processing_resolution=res, output_type="np",
                           latents=torch.from_numpy(x_t.transpose(0, 3, 1, 2).copy()))
            proc = resize_and_pad(jax.numpy.asarray(prepare_image(rgb)[None]), size, psize)
            rel = marigold.sample_relative(ours.model, ours.params, proc, ours.initial_noise(psize),
                                           marigold.schedule_for(ours.model, steps), size)
            mine = (np.asarray(rel[0]) + 1.0) / 2.0  # [E, H', W'] at the processing size
            if members == 1:
                got = (np.asarray(marigold.to_input_size(rel[0], (h, w)))[0] + 1.0) / 2.0
                err = float(np.abs(got - out.prediction[0, :, :, 0]).max())
            else:
                err = float(np.abs(mine - captured["members"]).max())
            rows.append((f"{w}x{h}", res or "native", members, steps, err))
            print(f"{w}x{h} at {res or 'native'}, {members} member(s), {steps} steps: "
                  f"max |ours - diffusers| = {err:.2e}", flush=True)
            del ours
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m convert.verify_diffusers_marigold", description=__doc__.split("\n\n")[0])
    ap.add_argument("--workdir", type=Path, help="keep the folder and checkpoint here (default: a temporary folder)")
    ap.add_argument("--tiny", action="store_true", help="the tiny configs instead (seconds, for a quick check)")
    ap.add_argument("--verbose", action="store_true", help="also third-party INFO logs (Orbax, JAX)")
    args = ap.parse_args(argv)
    setup_logging(args.verbose)
    tmp = None if args.workdir else Path(tempfile.mkdtemp(prefix="verify_diffusers_marigold_"))
    try:
        rows = run(args.workdir or tmp, args.tiny)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    worst = max(r[-1] for r in rows)
    print(f"worst: {worst:.2e} (goal <= 1e-4)")
    return 0 if worst <= 1e-4 else 1


if __name__ == "__main__":
    sys.exit(main())
