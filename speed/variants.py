"""The train step of each fusion variant against late fusion's, JAX, one process.

    python -m speed.variants                          # SD2 VAE + half-width Marigold UNet, 128x128, fp32
    python -m speed.variants --unet full --size 128x128 --repeats 3

One optimizer step of the paper's recipe per variant (AdamW over its trained groups, the fused
clip, accumulation 1, batch 1) on random weights of the same architecture. The full UNet's
trainable params and Adam moments take ~11 GB, so the variants cannot all be held at once on a
24 GB machine: each is built, compiled and timed in turn (median of ``--repeats`` steps after
``--warmup``), and late fusion is timed again at the end to show the drift. Ratios are to the first
late-fusion block. On CPU the run re-executes itself with XLA's default fusions (a backward runs
faster with them, as ``train.run``'s).
"""

from __future__ import annotations

import argparse
import gc
import json
import statistics
import sys
from pathlib import Path

import numpy as np

from ssd_jax.runtime import cpu_process
from ssd_jax.runtime.cli_logging import setup_logging
from ssd_jax.sizes import format_size, size_arg
from ssd_jax.variants import variants_arg

from . import host


def late_fusion_params(unet: str, seed: int = 0):
    """Random late-fusion params (numpy; D_C from the random VAE) and config of the timing harness's architecture."""
    from ssd_jax.configs import SSDConfig, config_from_dict
    from ssd_jax.models.build import init_params
    from ssd_jax.models.conditional_decoder import conditional_decoder_from_vae
    from ssd_jax.params import TEXT_TOKENS, inference_params

    from .runners import model_configs

    vae_raw, unet_raw = model_configs(unet)
    vae_cfg, unet_cfg = config_from_dict(vae_raw), config_from_dict(unet_raw)
    vae, unet_p = init_params(vae_cfg, seed), init_params(unet_cfg, seed + 1)
    emb = np.random.default_rng(seed).standard_normal((TEXT_TOKENS, unet_cfg.cross_attention_dim_tuple[0])).astype(np.float32)
    return inference_params(vae, unet_p, conditional_decoder_from_vae(vae, vae_cfg), emb), SSDConfig(vae_cfg, unet_cfg)


def time_variants(unet: str, size: tuple[int, int], repeats: int, warmup: int, names: list[str]) -> list[dict]:
    import jax

    from ssd_jax.variants import INTERPOLATED, LATE_FUSION, from_late_fusion

    from .runners import jax_train, train_batch

    base, config0 = late_fusion_params(unet)
    rows = []
    for variant in names:
        params, config = from_late_fusion(base, config0, variant)
        batch = train_batch(1, *size, interpolated=variant in INTERPOLATED)
        runner, info = jax_train(jax.device_put(params), config, "float32", False, batch, keep_params=False)
        for _ in range(warmup):
            runner.once(cpu=True, record=False)
        for _ in range(repeats):
            runner.once(cpu=True)
        median = statistics.median(runner.times)
        rows.append({"variant": variant, "median_s": median, "times_s": list(runner.times),
                     "compile_s": info["compile_s"], "xla_memory_bytes": info["xla_memory_bytes"]})
        print(f"{variant}: {median:.3f} s per step (compile {info['compile_s']:.0f} s)", flush=True)
        del runner, params
        gc.collect()
    late = next((r["median_s"] for r in rows if r["variant"] == LATE_FUSION), None)
    for r in rows:
        r["over_late_fusion"] = r["median_s"] / late if late else None
    return rows


def build_parser() -> argparse.ArgumentParser:
    from ssd_jax.configs import VARIANTS

    p = argparse.ArgumentParser(prog="python -m speed.variants", description=__doc__.split("\n\n")[0])
    p.add_argument("--unet", choices=("full", "half", "tiny"), default="half",
                   help="UNet width with the SD2 VAE; tiny: the test configs, a smoke run (default: %(default)s)")
    p.add_argument("--size", type=size_arg(8), default="128x128", help="image size WxH (default: %(default)s)")
    p.add_argument("--repeats", type=int, default=3, help="timed steps per variant (default: %(default)s)")
    p.add_argument("--warmup", type=int, default=1, help="untimed steps per variant first (default: %(default)s)")
    p.add_argument("--variants", type=variants_arg(), default=",".join(VARIANTS),
                   help="comma-separated; late fusion is timed first and last (default: all of them)")
    p.add_argument("--json", type=Path, help="write the rows here")
    p.add_argument("--verbose", action="store_true", help="also each CPU setting applied, and third-party INFO logs")
    return p


def main(argv=None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    setup_logging(args.verbose)

    size = args.size
    names = args.variants
    if args.repeats < 1 or args.warmup < 0:
        p.error("--repeats must be >= 1 and --warmup >= 0")
    names = ["late_fusion", *[v for v in names if v != "late_fusion"], "late_fusion"]
    rows = time_variants(args.unet, size, args.repeats, args.warmup, names)
    rows[-1]["variant"] = "late_fusion (again, last)"
    record = host.cpu_record()
    print(f"\ntrain step, {format_size(size)}, batch 1, fp32, UNet {args.unet}, median of {args.repeats}\n"
          f"{host.describe(record)}")
    print("| variant | s per step | / late fusion | compile s |\n| --- | ---: | ---: | ---: |")
    for r in rows:
        print(f"| {r['variant']} | {r['median_s']:.3f} | {r['over_late_fusion']:.2f} | {r['compile_s']:.0f} |")
    if args.json:
        args.json.write_text(json.dumps({"unet": args.unet, "size": format_size(size), "rows": rows, "host": record},
                                        indent=2))
    return 0


if __name__ == "__main__":
    verbose = build_parser().parse_known_args()[0].verbose  # --help has answered by now, before any re-run
    cpu_process.reexec_with_cpu_settings(differentiates=True, verbose=verbose)  # training steps: XLA's defaults
    sys.exit(main())
