"""Marigold's multi-step baselines on the same networks: Marigold + LS and Marigold-DC (Table 2).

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

import dataclasses
from collections.abc import Mapping

import jax
import jax.numpy as jnp

from .depth.align import align
from .model import SSDModel
from .sampling.ddim import DDIMSchedule, ddim_schedule, ddim_step, x0_and_eps

DEFAULT_STEPS = 50  # the paper's Sec. 3: "DDIM sampler for 50 denoising steps"


def schedule_for(model: SSDModel, steps: int, method: str = "marigold-ls") -> DDIMSchedule:
    """The checkpoint's DDIM schedule for ``steps``; Marigold-DC replaces its spacing by ``trailing``
    (``DDIMScheduler.from_config(..., timestep_spacing="trailing")`` in its code)."""
    config = model.config.scheduler
    if method == "marigold-dc":
        config = dataclasses.replace(config, timestep_spacing="trailing")
    return ddim_schedule(config, steps)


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


# --------------------------------------------------------------------------------------------
# Marigold-DC (Viola et al.): the same DDIM loop, steered at each step by the sparse points.

DC_LR_LATENT, DC_LR_AFFINE = 0.05, 0.005  # Marigold-DC's Adam learning rates (its default: 50 steps, trailing)


def predict_dc(model: SSDModel, params: Mapping, rgb: jax.Array, noise: jax.Array, sparse: jax.Array,
               valid: jax.Array, schedule: DDIMSchedule, crop: tuple[int, int] | None = None,
               lr_latent: float = DC_LR_LATENT, lr_affine: float = DC_LR_AFFINE):
    """Marigold-DC, as its authors' ``marigold_dc.py`` runs it, all members at once.

    Per member: ``scale = shift = 1``; metric ``= scale^2 (c_max - c_min) d + shift^2 c_min`` with d the
    decoded depth in [0, 1] (unpadded, bilinear to the input size) and c the image's sparse points.
    Per step: the UNet's output v at ``x_t``; x0 by the scheduler; the L1 + MSE loss of x0's metric
    map on the points, back-propagated through the decoder and the UNet to ``x_t``, scale and
    shift; the latent's gradient rescaled to the norm of the predicted epsilon; one Adam step (lr
    ``lr_latent`` on the latent, ``lr_affine`` on scale and shift); then the DDIM step from the
    updated latent with the same v. Arguments and returns as :func:`predict_ls`.
    """
    import optax

    cfg = model.config.scheduler
    b, e = noise.shape[:2]
    latent = jnp.repeat(model.encode_rgb(params, rgb), e, axis=0)
    sp, vd = jnp.repeat(sparse, e, axis=0), jnp.repeat(valid, e, axis=0)  # [B*E, H, W]
    lower = jnp.min(jnp.where(vd, sp, jnp.inf), axis=(1, 2))
    span = jnp.max(jnp.where(vd, sp, -jnp.inf), axis=(1, 2)) - lower
    n = jnp.maximum(vd.sum(axis=(1, 2)), 1).astype(jnp.float32)
    emb = jnp.asarray(params["text_embedding"]).reshape((1,) + tuple(params["text_embedding"].shape[-2:]))
    emb = jnp.broadcast_to(emb, (latent.shape[0],) + emb.shape[1:])
    timesteps = jnp.asarray(schedule.timesteps, jnp.int32)
    abar, abar_prev = jnp.asarray(schedule.alpha_bar), jnp.asarray(schedule.alpha_bar_prev)
    decode = jax.checkpoint(model.decode_plain)  # its activations recomputed in the backward pass

    def unit_depth(z):  # scaled latent -> [B*E, H, W] in [0, 1] at the input resolution
        d = (decode(params, z) + 1.0) / 2.0
        if crop is not None:
            d = d[:, : crop[0], : crop[1]]
        if d.shape[1:] != sp.shape[1:]:
            d = jax.image.resize(d, (d.shape[0],) + tuple(sp.shape[1:]), "linear", antialias=False)
        return d

    def metric(z, scale, shift):
        return (scale ** 2 * span)[:, None, None] * unit_depth(z) + (shift ** 2 * lower)[:, None, None]

    def loss(variables, t, a):
        x, scale, shift = variables
        v = model.unet.apply({"params": params["unet"]}, jnp.concatenate([latent, x], axis=-1), t, emb)
        v = v.astype(jnp.float32)
        _, x0 = ddim_step(cfg, v, x, a, a)
        err = jnp.where(vd, metric(x0, scale, shift) - sp, 0.0)
        per_member = (jnp.abs(err).sum(axis=(1, 2)) + (err ** 2).sum(axis=(1, 2))) / n
        return per_member.sum(), v  # members are independent: each one's gradient is its own loss's

    opt_latent, opt_affine = optax.adam(lr_latent), optax.adam(lr_affine)
    ones = jnp.ones((latent.shape[0],), jnp.float32)
    x = noise.reshape((b * e,) + noise.shape[2:]).astype(jnp.float32)

    def step(i, carry):
        x, scale, shift, s_latent, s_affine = carry
        t = jnp.full((x.shape[0],), timesteps[i])
        (_, v), (gx, gscale, gshift) = jax.value_and_grad(loss, has_aux=True)((x, scale, shift), t, abar[i])
        _, eps = x0_and_eps(v, x, abar[i], cfg.prediction_type)
        ratio = jnp.sqrt((eps ** 2).sum(axis=(1, 2, 3))) / jnp.maximum(jnp.sqrt((gx ** 2).sum(axis=(1, 2, 3))), 1e-8)
        update, s_latent = opt_latent.update(gx * ratio[:, None, None, None], s_latent)
        x = x + update
        (du, dv), s_affine = opt_affine.update((gscale, gshift), s_affine)
        x, _ = ddim_step(cfg, v, x, abar[i], abar_prev[i])
        return x, scale + du, shift + dv, s_latent, s_affine

    carry = (x, ones, ones, opt_latent.init(x), opt_affine.init((ones, ones)))
    x, scale, shift, _, _ = jax.lax.fori_loop(0, len(schedule), step, carry)
    unit = unit_depth(x)
    members = (scale ** 2 * span)[:, None, None] * unit + (shift ** 2 * lower)[:, None, None]
    members = members.reshape((b, e) + members.shape[1:])
    median = jnp.sort(members, axis=1)[:, (e - 1) // 2]
    rel = unit * 2.0 - 1.0
    return median, rel.reshape((b, e) + rel.shape[1:]), jnp.zeros((b,), bool)
