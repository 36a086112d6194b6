"""Dense metric depth from an RGB image and a sparse depth map.

    python -m ssd_jax.infer --checkpoint CKPT --image IMG.png --sparse SPARSE.npy --out DEPTH.npy
        [--processing-resolution N] [--vis DEPTH.png] [--dtype float32|bfloat16] [--method ssd|e2e-ls]

Folder mode: ``--image DIR --sparse DIR --out DIR [--vis DIR]`` pairs ``DIR/name.png`` (or
.jpg) with ``SPARSE_DIR/name.npy`` and writes ``OUT/name.npy`` (and ``VIS/name.png``).
SPARSE is ``[H, W]`` float metres, 0 where missing; the output is float32 ``[H, W]`` metres at
the image's resolution.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from . import cpu_process
from .cli_logging import setup_logging

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def _pairs(image: Path, sparse: Path, out: Path, vis: Path | None):
    if image.is_dir():
        if not sparse.is_dir():
            raise SystemExit(f"error: --image is a folder, so --sparse must be one too ({sparse} is not)")
        images = sorted(p for p in image.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not images:
            raise SystemExit(f"error: no .png/.jpg images in {image}")
        missing = [p.name for p in images if not (sparse / f"{p.stem}.npy").is_file()]
        if missing:
            raise SystemExit(f"error: no sparse map {sparse}/<name>.npy for {len(missing)} image(s), e.g. {missing[:3]}")
        out.mkdir(parents=True, exist_ok=True)
        if vis:
            vis.mkdir(parents=True, exist_ok=True)
        return [(p, sparse / f"{p.stem}.npy", out / f"{p.stem}.npy", vis / f"{p.stem}.png" if vis else None)
                for p in images]
    return [(image, sparse, out, vis)]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m ssd_jax.infer", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, type=Path, help="an ssd-jax inference checkpoint (python -m convert)")
    p.add_argument("--image", required=True, type=Path, help="image file or folder")
    p.add_argument("--sparse", required=True, type=Path, help=".npy [H, W] metres (0 = missing), or folder")
    p.add_argument("--out", required=True, type=Path, help="output .npy, or folder")
    p.add_argument("--processing-resolution", type=int, default=768, help="longer side (0 = native); default 768")
    p.add_argument("--vis", type=Path, help="colour-mapped depth PNG (or folder)")
    p.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32",
                   help="compute dtype; params stay float32 (default: %(default)s; bfloat16 belongs to GPUs)")
    p.add_argument("--method", choices=("ssd", "e2e-ls"), default="ssd",
                   help="ssd: Marigold-SSD (default); e2e-ls: the plain VAE decoder without the condition, then "
                        "least squares (Marigold-E2E + LS; needs a freshly converted, not fine-tuned, checkpoint)")
    p.add_argument("--verbose", action="store_true", help="also third-party INFO logs (Orbax, JAX)")
    args = p.parse_args(argv)
    setup_logging(args.verbose, "%(levelname)s: %(message)s")

    from . import compile_cache
    from .checkpoint import CheckpointError

    compile_cache.enable()
    from .pipeline import InputError, Pipeline
    from .visualize import save_depth_png

    try:
        pipe = Pipeline.from_checkpoint(args.checkpoint, dtype=args.dtype,
                                        processing_resolution=args.processing_resolution, method=args.method)
    except CheckpointError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    pairs = _pairs(args.image, args.sparse, args.out, args.vis)
    failures = 0
    for image, sparse, out, vis in pairs:
        t0 = time.perf_counter()
        try:
            depth = pipe(image, sparse)
        except InputError as e:
            print(f"error: {image.name}: {e}", file=sys.stderr)
            failures += 1
            continue
        out.parent.mkdir(parents=True, exist_ok=True)
        np.save(out, depth)
        if vis:
            save_depth_png(vis, depth)
        print(f"{image.name}: {depth.shape[0]}x{depth.shape[1]} depth {np.nanmin(depth):.3f}..{np.nanmax(depth):.3f} m "
              f"-> {out} ({time.perf_counter() - t0:.2f} s)")
    return 1 if failures else 0


if __name__ == "__main__":
    cpu_process.reexec_with_cpu_settings()
    sys.exit(main())
