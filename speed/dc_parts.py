"""Where Marigold-DC's guided step spends its time: its parts in JAX and in torch, one process.

    python -m speed.dc_parts                     # full SD2 VAE + Marigold UNet, 256x192, fp32
    python -m speed.dc_parts --size 640x480 --repeats 2

On the same random weights (``convert.reference_pair``; D is D_C's D on both sides), each part of
the step is timed alone, the median of ``--repeats`` calls after one untimed call: the UNet forward,
the UNet forward + backward to its input latent (what the guidance differentiates), D forward,
D forward + backward to its latent (JAX with D's activations kept, as ``predict_dc`` runs where
they fit, and rematerialised block by block, as where they do not), torch in NCHW and
channels_last. Parts run one after another, not interleaved: this says where the time goes;
``speed.timing --methods ssd,marigold-dc`` gives the ratio of the whole step. On CPU the run
re-executes itself with the kept heap and XLA's default fusions, as Marigold-DC runs
(``ssd_jax.runtime.xla_cpu_flags``: a backward runs faster with them). The host
(``speed.host``) is printed first and written to the JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from ssd_jax.runtime import cpu_process
from ssd_jax.runtime.cli_logging import setup_logging
from ssd_jax.sizes import format_size, size_arg

from . import host


def _median_time(call, repeats: int) -> float:
    call()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        call()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def time_parts(unet: str, size: tuple[int, int], repeats: int) -> dict[str, float]:
    """``{part: median seconds}`` for the JAX and torch parts (see the module doc)."""
    import jax
    import jax.numpy as jnp
    import torch

    from convert.reference_pair import reference_pair
    from convert.torch_marigold import marigold_of
    from ssd_jax import marigold
    from ssd_jax.model import SSDModel

    from .runners import dc_scheduler, model_configs

    ref, params, config = reference_pair(*model_configs(unet), 0)
    config = dataclasses.replace(config, scheduler=dc_scheduler())
    dc = marigold_of(ref, config.scheduler, "marigold-dc")
    del ref
    params = jax.device_put(params)
    model = SSDModel(config)
    h, w = marigold.latent_size(model, size)
    rng = np.random.default_rng(0)
    latent, image = (rng.standard_normal((1, h, w, 4)).astype(np.float32) for _ in range(2))
    x, img, t = jnp.asarray(latent), jnp.asarray(image), jnp.full((1,), 999)

    def unet_sum(p, z):  # the UNet's output summed: its gradient is the backward pass to the input latent
        return model.unet_output(p, img, z, t).sum()

    jax_parts = {
        "unet forward": jax.jit(lambda p, z: model.unet_output(p, img, z, t)),
        "unet forward+backward": jax.jit(lambda p, z: jax.grad(lambda z: unet_sum(p, z))(z)),
        "D forward": jax.jit(lambda p, z: model.decode_plain(p, z)),
        "D forward+backward, remat": jax.jit(lambda p, z: jax.grad(lambda z: model.decode_plain(p, z, True).sum())(z)),
        "D forward+backward, no remat": jax.jit(lambda p, z: jax.grad(lambda z: model.decode_plain(p, z).sum())(z)),
    }
    out = {}
    for name, fn in jax_parts.items():
        out[f"jax {name}"] = _median_time(lambda fn=fn: jax.block_until_ready(fn(params, x)), repeats)
        print(f"jax {name}: {out[f'jax {name}']:.3f} s", flush=True)

    tl = torch.from_numpy(latent.transpose(0, 3, 1, 2).copy())
    ti = torch.from_numpy(image.transpose(0, 3, 1, 2).copy())
    emb = dc.text_embedding

    def unet_fwd():
        with torch.no_grad():
            dc.unet(torch.cat([ti, tl], 1), 999, emb)

    def unet_bwd():
        z = tl.clone().requires_grad_(True)
        dc.unet(torch.cat([ti, z], 1), 999, emb).sample.sum().backward()

    def d_fwd():
        with torch.no_grad():
            dc.relative_depth(tl)

    def d_bwd():
        z = tl.clone().requires_grad_(True)
        dc.relative_depth(z).sum().backward()

    for layout in ("nchw", "channels_last"):
        dc.to(memory_format=torch.channels_last if layout == "channels_last" else torch.contiguous_format)
        for name, fn in (("unet forward", unet_fwd), ("unet forward+backward", unet_bwd), ("D forward", d_fwd),
                         ("D forward+backward", d_bwd)):
            key = f"torch {layout} {name}"
            out[key] = _median_time(fn, repeats)
            print(f"{key}: {out[key]:.3f} s", flush=True)
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m speed.dc_parts", description=__doc__.split("\n")[0])
    ap.add_argument("--unet", choices=["full", "half", "tiny"], default="full",
                    help="the model configs (tiny: a smoke run; default: %(default)s)")
    ap.add_argument("--size", type=size_arg(8), default="256x192", help="image WxH, multiples of 8 (default: %(default)s)")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls per part (default: %(default)s)")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    ap.add_argument("--verbose", action="store_true", help="also each CPU setting applied, and third-party INFO logs")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    size = args.size
    if args.repeats < 1:
        raise SystemExit("error: --repeats must be >= 1")
    record = host.cpu_record()
    print(host.describe(record), flush=True)
    parts = time_parts(args.unet, size, args.repeats)
    if args.json:
        args.json.write_text(json.dumps({"size": format_size(size), "unet": args.unet, "median_s": parts, "host": record},
                                        indent=2))
    return 0


if __name__ == "__main__":
    verbose = build_parser().parse_known_args()[0].verbose  # --help has answered by now, before any re-run
    cpu_process.reexec_with_cpu_settings(differentiates=True, verbose=verbose)  # as Marigold-DC: XLA's defaults
    sys.exit(main())
