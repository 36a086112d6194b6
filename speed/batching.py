"""Seconds per image against the batch size: the Pipeline and the exported forward, one run.

    python -m speed.batching                                  # CPU: full architecture, 256x256, fp32, B = 1, 2, 4
    python -m speed.batching --size 640x480 --batch-sizes 1,4,8,16 --dtype bfloat16   # on a GPU

Random weights of the full SD2 VAE + Marigold UNet + D_C (no download) are saved as a checkpoint
and exported (``ssd_jax.export``, symbolic batch, this machine's platform). A timed call is the
user's whole call at the image's own size as the processing size: ``Pipeline(images, sparse)`` with
its host work (checks, the points onto the grid, the copy back), and ``serving.load(...)(images,
sparse)``. The batch sizes run in turn, ``--repeats`` rounds after a warm-up round (which compiles),
so that machine drift cancels; the table gives the median seconds per image and each batch
size's ratio to batch 1's, measured in the same run. ``--json`` keeps the figures.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ssd_jax.runtime import cpu_process
from ssd_jax.runtime.cli_logging import setup_logging
from ssd_jax.sizes import format_size, size_arg

from . import host


def samples(b: int, h: int, w: int, seed: int = 0, density: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """``b`` random images ``[b, h, w, 3]`` uint8 and sparse maps ``[b, h, w]`` metres (``density`` of points)."""
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, (b, h, w, 3), dtype=np.uint8)
    sparse = np.where(rng.uniform(size=(b, h, w)) < density, rng.uniform(0.5, 20, (b, h, w)), 0).astype(np.float32)
    return images, sparse


def run(size: tuple[int, int], batch_sizes: list[int], dtype: str, repeats: int, unet: str) -> dict:
    import jax
    from jax import export as jax_export

    from ssd_jax import export, serving
    from ssd_jax.checkpoint import save_checkpoint
    from ssd_jax.pipeline import Pipeline
    from ssd_jax.runtime import compile_cache

    from .variants import late_fusion_params

    compile_cache.enable()
    h, w = size
    resolution = max(h, w)  # the image's own size: no resize, as the timing harness's forward
    platform = jax_export.default_export_platform()
    with tempfile.TemporaryDirectory() as tmp:
        params, config = late_fusion_params(unet)
        ckpt = save_checkpoint(Path(tmp) / "ckpt", params, config, decoder_is_vae=False)
        del params
        pipe = Pipeline.from_checkpoint(ckpt, dtype=dtype, processing_resolution=resolution)
        t0 = time.perf_counter()
        export.write(Path(tmp) / "artefact", *export.export(ckpt, size, (platform,), dtype, resolution))
        export_s = time.perf_counter() - t0
        forward = serving.load(Path(tmp) / "artefact")
        systems = {"Pipeline": pipe, "exported": forward}
        data = {b: samples(b, h, w, seed=b) for b in batch_sizes}
        times: dict = {(s, b): [] for s in systems for b in batch_sizes}
        first: dict = {}
        for round_ in range(1 + repeats):  # round 0 compiles each shape
            for b in batch_sizes:
                for name, system in systems.items():
                    t0 = time.perf_counter()
                    out = np.asarray(system(*data[b]))
                    seconds = time.perf_counter() - t0
                    assert out.shape == (b, h, w) and np.isfinite(out).all()
                    if round_:
                        times[(name, b)].append(seconds / b)
                    else:
                        first[(name, b)] = seconds
    rows = []
    for name in systems:
        base = statistics.median(times[(name, batch_sizes[0])])
        for b in batch_sizes:
            med = statistics.median(times[(name, b)])
            rows.append({"system": name, "batch": b, "s_per_image": med, "min": min(times[(name, b)]),
                         "max": max(times[(name, b)]), "ratio_to_first": med / base, "first_call_s": first[(name, b)]})
    return {"size": format_size(size), "dtype": dtype, "unet": unet, "platform": platform, "repeats": repeats,
            "export_s": export_s, "rows": rows, "machine": host.cpu_record(), "device": str(jax.devices()[0])}


def print_table(result: dict) -> None:
    first = result["rows"][0]["batch"]
    print(f"\nSeconds per image, {result['unet']} architecture at {result['size']}, {result['dtype']}, "
          f"{result['platform']}; median of {result['repeats']} rounds (min-max); ratio to batch {first} in this run")
    print(host.describe(result["machine"]) + ("" if result["platform"] == "cpu" else f"; device: {result['device']}"))
    print(f"| system | batch | s / image | min-max | vs batch {first} | first call (compiles), s |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for r in result["rows"]:
        print(f"| {r['system']} | {r['batch']} | {r['s_per_image']:.3f} | {r['min']:.3f}-{r['max']:.3f} | "
              f"{r['ratio_to_first']:.2f} | {r['first_call_s']:.1f} |")
    print(f"export (trace, lower, serialise, write): {result['export_s']:.1f} s")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m speed.batching", description=__doc__.split("\n\n")[0])
    p.add_argument("--size", type=size_arg(8), default=(256, 256), metavar="WxH",
                   help="the images' size, also the processing size (default: 256x256)")
    p.add_argument("--batch-sizes", default="1,2,4", help="comma-separated (default: %(default)s)")
    p.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32")
    p.add_argument("--repeats", type=int, default=3, help="timed rounds after the warm-up (default: %(default)s)")
    p.add_argument("--unet", choices=("full", "half", "tiny"), default="full",
                   help="full: SD2 VAE + Marigold UNet (default); tiny: a smoke run, not a benchmark")
    p.add_argument("--json", type=Path, help="also write the figures here")
    p.add_argument("--verbose", action="store_true")
    return p


def main(argv=None, *, restart_for_cpu: bool = False) -> int:
    """``restart_for_cpu``: the command line's (``ssd_jax.runtime.cpu_process``), once the arguments are checked."""
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose, "%(levelname)s: %(message)s")
    try:
        batch_sizes = [int(b) for b in args.batch_sizes.split(",")]
    except ValueError:
        batch_sizes = []
    if not batch_sizes or min(batch_sizes) < 1 or args.repeats < 1:
        print(f"error: --batch-sizes takes positive integers (got {args.batch_sizes!r}) and --repeats >= 1",
              file=sys.stderr)
        return 2
    if restart_for_cpu:
        cpu_process.reexec_with_cpu_settings(differentiates=False, verbose=args.verbose)
    result = run(args.size, batch_sizes, args.dtype, args.repeats, args.unet)
    print_table(result)
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main(restart_for_cpu=True))
