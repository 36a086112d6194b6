"""Check that Marigold-DC in JAX computes what the torch reference computes, step by step.

    python -m convert.verify_marigold                       # full SD2 VAE + Marigold UNet, 64x64, 3 steps
    python -m convert.verify_marigold --configs tiny --size 40x32

Both sides hold the same random weights (``convert.reference_pair``; D is D_C's, as
``SSDModel.decode_plain`` runs it) and Marigold-E2E's scheduler at Marigold-DC's trailing spacing,
fp32. The JAX side runs :func:`ssd_jax.marigold.dc_start` and then :func:`ssd_jax.marigold.dc_step`
one step at a time (one compiled step); the torch side is ``convert.torch_marigold.TorchMarigoldDC``
with its per-step trace. After the first and the last step it prints ``max |jax - torch| / max
|torch|`` of the latent and ``|jax - torch| / |torch|`` of scale and shift, then the same for the
final metric depth. Exit status 1 when the first step exceeds ``--tol-step`` or the last step or
the depth exceeds ``--tol-run``.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import torch

from ssd_jax import marigold
from ssd_jax.configs import SchedulerConfig
from ssd_jax.methods.marigold_dc import MarigoldDC
from ssd_jax.model import SSDModel
from ssd_jax.runtime.cli_logging import setup_logging
from ssd_jax.sizes import size_arg

from . import reference_configs as rc
from .reference_pair import reference_pair
from .torch_marigold import marigold_of
from .torch_models import to_nchw
from .verify import _rel


def dc_inputs(h: int, w: int, latent_hw: tuple[int, int], seed: int = 0, density: float = 0.05):
    """``(rgb [1, H, W, 3] in [-1, 1], sparse [1, H, W] metres, noise [1, 1, h, w, 4])`` float32."""
    rng = np.random.default_rng(seed)
    rgb = rng.uniform(-1, 1, (1, h, w, 3)).astype(np.float32)
    sparse = np.where(rng.uniform(size=(1, h, w)) < density, rng.uniform(0.5, 20, (1, h, w)), 0).astype(np.float32)
    noise = rng.standard_normal((1, 1, *latent_hw, 4)).astype(np.float32)
    return rgb, sparse, noise


def verify_dc(configs: str = "full", size: tuple[int, int] = (64, 64), steps: int = 3, seed: int = 0) -> dict:
    """The errors after step 1 and step ``steps``, and of the final depth (see the module doc)."""
    vae_cfg, unet_cfg = (rc.TINY_VAE, rc.TINY_UNET) if configs == "tiny" else (rc.SD2_VAE, rc.MARIGOLD_UNET)
    ref, params, config = reference_pair(vae_cfg, unet_cfg, seed)
    config = dataclasses.replace(config, scheduler=SchedulerConfig.from_diffusers(rc.MARIGOLD_SCHEDULER))
    torch_dc = marigold_of(ref, config.scheduler, "marigold-dc")
    del ref
    gc.collect()
    model = SSDModel(config)
    h, w = size
    rgb, sparse, noise = dc_inputs(h, w, marigold.latent_size(model, size), seed)

    t0 = time.perf_counter()
    trace: list = []
    want = torch_dc(to_nchw(rgb), torch.from_numpy(sparse[0]), to_nchw(noise[0]), steps, trace=trace).detach().numpy()
    torch_s = time.perf_counter() - t0

    params = jax.device_put(params)
    schedule = marigold.schedule_for(model, steps, MarigoldDC.timestep_spacing)
    t0 = time.perf_counter()
    problem, state = jax.jit(lambda p, r, n, s, v: marigold.dc_start(model, p, r, n, s, v))(
        params, jnp.asarray(rgb), jnp.asarray(noise), jnp.asarray(sparse), jnp.asarray(sparse > 0))
    step = jax.jit(lambda p, prob, st, i: marigold.dc_step(model, p, prob, st, schedule, i))
    states = []
    for i in range(steps):
        state = step(params, problem, state, jnp.int32(i))
        states.append(jax.device_get((state.latent, state.scale, state.shift)))
    depth = jax.jit(lambda p, prob, st: marigold.dc_metric(prob, marigold.dc_unit_depth(model, p, prob, st.latent),
                                                           st.scale, st.shift))(params, problem, state)
    depth = np.asarray(depth[0])
    jax_s = time.perf_counter() - t0

    def errors(k: int) -> dict:
        latent, scale, shift = states[k]
        t_latent, t_scale, t_shift = trace[k]
        return {"step": k + 1, "latent": _rel(latent[0], t_latent.numpy()[0].transpose(1, 2, 0)),
                "scale": _rel(scale[0], t_scale), "shift": _rel(shift[0], t_shift),
                "scale_value": float(scale[0]), "shift_value": float(shift[0])}

    return {"configs": configs, "size": f"{w}x{h}", "steps": steps, "first": errors(0), "last": errors(steps - 1),
            "depth": _rel(depth, want), "timesteps": [int(t) for t in schedule.timesteps],
            "torch_s": torch_s, "jax_with_compile_s": jax_s}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m convert.verify_marigold", description=__doc__.split("\n")[0])
    ap.add_argument("--configs", choices=["full", "tiny"], default="full",
                    help="full: the SD2 VAE + Marigold UNet; tiny: the test configs (default: %(default)s)")
    ap.add_argument("--size", type=size_arg(8), default="64x64", help="image WxH, multiples of 8 (default: %(default)s)")
    ap.add_argument("--steps", type=int, default=3, help="guided DDIM steps (default: %(default)s)")
    ap.add_argument("--tol-step", type=float, default=1e-5, help="bound after one step (default: %(default)s)")
    ap.add_argument("--tol-run", type=float, default=1e-4, help="bound after the last step and on the depth "
                    "(default: %(default)s)")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    ap.add_argument("--verbose", action="store_true", help="also third-party INFO logs (Orbax, JAX)")
    args = ap.parse_args(argv)
    setup_logging(args.verbose)
    size = args.size
    if args.steps < 1:
        raise SystemExit("error: --steps must be >= 1")
    res = verify_dc(args.configs, size, args.steps)
    for key in ("first", "last"):
        e = res[key]
        print(f"marigold-dc {res['configs']} {res['size']}, after step {e['step']} of {res['steps']} "
              f"(timesteps {res['timesteps']}): latent {e['latent']:.2e}, scale {e['scale']:.2e}, shift {e['shift']:.2e} "
              f"(scale {e['scale_value']:.6f}, shift {e['shift_value']:.6f})")
    print(f"marigold-dc {res['configs']} {res['size']}, final metric depth after {res['steps']} steps: {res['depth']:.2e}")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    first, last = res["first"], res["last"]
    ok = (max(first["latent"], first["scale"], first["shift"]) <= args.tol_step
          and max(last["latent"], last["scale"], last["shift"], res["depth"]) <= args.tol_run)
    print("OK" if ok else f"FAILED (tolerances: one step {args.tol_step:g}, {args.steps} steps {args.tol_run:g})")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
