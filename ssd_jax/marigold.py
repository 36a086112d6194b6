"""Marigold's multi-step baseline on the same networks: Marigold + LS (the paper's Table 2 row).

Marigold (the paper's Sec. 3) samples the depth latent from ``x_T ~ N(0, I)`` with DDIM, the UNet
seeing ``concat(E(rgb) * s, x_t)`` and the empty-prompt embedding at each timestep, and decodes
the final latent with the plain VAE decoder D (channel mean, clipped to [-1, 1]). ``+ LS``: the
sparse points fit a scale and shift per ensemble member (``ssd_jax.depth.align``), and the
members' metric maps are combined by their pixel-wise median (the lower middle one for an even
count, as ``torch.median`` in Marigold and Marigold-DC). Marigold aligns its members to each
other without metric points; with sparse points at hand each is aligned to them instead, as
Marigold-DC's ensemble takes the median of metric predictions.

Pure functions of params; the DDIM schedule (``ssd_jax.sampling.ddim``) is fixed per step count,
so a jitted forward is compiled once per (shape, steps).
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp

from .depth.align import align
from .model import SSDModel
from .sampling.ddim import DDIMSchedule, ddim_schedule, ddim_step

DEFAULT_STEPS = 50  # the paper's Sec. 3: "DDIM sampler for 50 denoising steps"


def schedule_for(model: SSDModel, steps: int) -> DDIMSchedule:
    return ddim_schedule(model.config.scheduler, steps)


def latent_size(model: SSDModel, hw: tuple[int, int]) -> tuple[int, int]:
    """The latent's (h, w) for a processing grid (H, W): the VAE downsamples 2x per block but the last."""
    f = 2 ** (len(model.config.vae.block_out_channels) - 1)
    return hw[0] // f, hw[1] // f


def sample_latent(model: SSDModel, params: Mapping, rgb_latent: jax.Array, noise: jax.Array,
                  schedule: DDIMSchedule) -> jax.Array:
    """DDIM from ``x_T = noise`` ``[B, h, w, 4]`` given the scaled image latent ``[B, h, w, 4]``:
    the final scaled depth latent ``[B, h, w, 4]`` (float32)."""
    cfg = model.config.scheduler
    emb = jnp.asarray(params["text_embedding"]).reshape((1,) + tuple(params["text_embedding"].shape[-2:]))
    emb = jnp.broadcast_to(emb, (rgb_latent.shape[0],) + emb.shape[1:])
    timesteps = jnp.asarray(schedule.timesteps, jnp.int32)
    abar, abar_prev = jnp.asarray(schedule.alpha_bar), jnp.asarray(schedule.alpha_bar_prev)

    def step(i, x):
        t = jnp.full((x.shape[0],), timesteps[i])
        out = model.unet.apply({"params": params["unet"]}, jnp.concatenate([rgb_latent, x], axis=-1), t, emb)
        x_prev, _ = ddim_step(cfg, out.astype(jnp.float32), x, abar[i], abar_prev[i])
        return x_prev

    return jax.lax.fori_loop(0, len(schedule), step, noise.astype(jnp.float32))


def predict_ls(model: SSDModel, params: Mapping, rgb: jax.Array, noise: jax.Array, sparse: jax.Array,
               valid: jax.Array, schedule: DDIMSchedule, crop: tuple[int, int] | None = None):
    """Marigold + LS.

    rgb ``[B, Hp, Wp, 3]`` in [-1, 1] (processing grid, padded to a multiple of 8); noise
    ``[B, E, h, w, 4]`` (:func:`latent_size`) (x_T of each of E ensemble members); sparse/valid ``[B, H, W]``
    metres at the input resolution; crop: the unpadded processing size.
    Returns ``(depth [B, H, W] metres, relative [B, E, H, W] in [-1, 1] per member, degenerate [B] bool)``.
    """
    b, e = noise.shape[:2]
    latent = jnp.repeat(model.encode_rgb(params, rgb), e, axis=0)  # [B*E, h, w, 4], member-major per image
    x0 = sample_latent(model, params, latent, noise.reshape((b * e,) + noise.shape[2:]), schedule)
    rel = model.decode_plain(params, x0)
    if crop is not None:
        rel = rel[:, : crop[0], : crop[1]]
    if rel.shape[1:] != sparse.shape[1:]:
        rel = jax.image.resize(rel, (rel.shape[0],) + tuple(sparse.shape[1:]), "linear", antialias=False)
    members, degenerate = align(rel, jnp.repeat(sparse, e, axis=0), jnp.repeat(valid, e, axis=0))
    members = members.reshape((b, e) + members.shape[1:])
    median = jnp.sort(members, axis=1)[:, (e - 1) // 2]  # the lower middle for even E, as torch.median
    return median, rel.reshape((b, e) + rel.shape[1:]), degenerate.reshape(b, e).any(axis=1)
