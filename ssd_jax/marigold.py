"""Marigold's multi-step baselines on the same networks: Marigold + LS, Marigold + optim and
Marigold-DC (the paper's Table 2, whose rows for them are Marigold-DC's).

Marigold (the paper's Sec. 3) samples the depth latent from ``x_T ~ N(0, I)`` with DDIM, the UNet
seeing ``concat(E(rgb) * s, x_t)`` and the empty-prompt embedding at each timestep, and decodes
the final latent with the plain VAE decoder D (channel mean, clipped to [-1, 1]).

``+ LS`` and ``+ optim`` (Marigold-DC's Sec. 4.3: "vanilla Marigold ... with ensemble size 10,
followed by (i) a least-squares estimate and (ii) a L1 + L2 optimization for scale and shift
based on the sparse depth"): the members are ensembled as Marigold does, aligned to each other
with no points (``ssd_jax.depth.ensemble``, on the host), and the ensembled map is fitted to the
sparse points: least squares (``ssd_jax.depth.align``) or :func:`fit_optim`. ``ensembling="points"``
instead fits each member to the points and takes the members' median (the lower middle one for an
even count, as ``torch.median``), as Marigold-DC combines its own members.

Pure functions of params; the DDIM schedule (``ssd_jax.sampling.ddim``) is fixed per step count,
so a jitted forward is compiled once per (shape, steps).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from .depth.align import align
from .model import SSDModel
from .sampling.ddim import DDIMSchedule, ddim_schedule, ddim_step, x0_and_eps


def schedule_for(model: SSDModel, steps: int, timestep_spacing: str | None = None) -> DDIMSchedule:
    """The checkpoint's DDIM schedule for ``steps``, its spacing replaced by ``timestep_spacing`` if
    given (Marigold-DC's ``"trailing"``: ``DDIMScheduler.from_config(..., timestep_spacing="trailing")``
    in its code)."""
    config = model.config.scheduler
    if timestep_spacing is not None:
        config = dataclasses.replace(config, timestep_spacing=timestep_spacing)
    return ddim_schedule(config, steps)


def latent_size(model: SSDModel, hw: tuple[int, int]) -> tuple[int, int]:
    """The latent's (h, w) for a processing grid (H, W): the VAE downsamples 2x per block but the last."""
    return hw[0] // model.latent_factor, hw[1] // model.latent_factor


def sample_latent(model: SSDModel, params: Mapping, rgb_latent: jax.Array, noise: jax.Array,
                  schedule: DDIMSchedule) -> jax.Array:
    """DDIM from ``x_T = noise`` ``[B, h, w, 4]`` given the scaled image latent ``[B, h, w, 4]``:
    the final scaled depth latent ``[B, h, w, 4]`` (float32)."""
    cfg = model.config.scheduler
    timesteps = jnp.asarray(schedule.timesteps, jnp.int32)
    abar, abar_prev = jnp.asarray(schedule.alpha_bar), jnp.asarray(schedule.alpha_bar_prev)

    def step(i, x):
        out = model.unet_output(params, rgb_latent, x, jnp.full((x.shape[0],), timesteps[i]))
        return ddim_step(cfg, out, x, abar[i], abar_prev[i])[0]

    return jax.lax.fori_loop(0, len(schedule), step, noise.astype(jnp.float32))


def lower_median(members: jax.Array) -> jax.Array:
    """``[B, E, ...]`` -> ``[B, ...]``: the pixel-wise median over E, the lower middle one for an even E
    (as ``torch.median``, which Marigold and Marigold-DC use)."""
    return jnp.sort(members, axis=1)[:, (members.shape[1] - 1) // 2]


def sample_relative(model: SSDModel, params: Mapping, rgb: jax.Array, noise: jax.Array, schedule: DDIMSchedule,
                    crop: tuple[int, int] | None = None) -> jax.Array:
    """Marigold's prediction of each member: rgb ``[B, Hp, Wp, 3]`` in [-1, 1] (the processing grid,
    padded to a multiple of the VAE's factor), noise ``[B, E, h, w, 4]`` (:func:`latent_size`; the x_T of E members)
    -> relative depth ``[B, E, H', W']`` in [-1, 1], unpadded to ``crop`` (the processing size)."""
    b, e = noise.shape[:2]
    latent = jnp.repeat(model.encode_rgb(params, rgb), e, axis=0)  # [B*E, h, w, 4], member-major per image
    x0 = sample_latent(model, params, latent, noise.reshape((b * e,) + noise.shape[2:]), schedule)
    rel = model.decode_plain(params, x0)
    if crop is not None:
        rel = rel[:, : crop[0], : crop[1]]
    return rel.reshape((b, e) + rel.shape[1:])


def to_input_size(maps: jax.Array, hw: tuple[int, int]) -> jax.Array:
    """``[N, H', W']`` -> ``[N, H, W]``, bilinear without antialiasing (Marigold's output resize)."""
    if maps.shape[1:] == tuple(hw):
        return maps
    return jax.image.resize(maps, (maps.shape[0],) + tuple(hw), "linear", antialias=False)


# Marigold + optim: the paper names only "a L1 + L2 optimization for scale and shift". Its
# predecessor's own optimiser of scale and shift is Marigold-DC's: ``scale^2 * span * d + shift^2 *
# lower`` (d in [0, 1], lower/span from the points), both 1 at the start, Adam at lr 0.005, one
# update per step of its 50. Here that optimiser runs alone on the ensembled map, 50 updates.
OPTIM_STEPS, OPTIM_LR = 50, 0.005


def point_range(sparse: jax.Array, valid: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``[N, H, W]`` points -> per map ``(lower, span, count)`` ``[N]``: the smallest depth, largest
    minus smallest (metres) and the float32 number of points (at least 1)."""
    lower = jnp.min(jnp.where(valid, sparse, jnp.inf), axis=(1, 2))
    span = jnp.max(jnp.where(valid, sparse, -jnp.inf), axis=(1, 2)) - lower
    return lower, span, jnp.maximum(valid.sum(axis=(1, 2)), 1).astype(jnp.float32)


def affine_metric(unit: jax.Array, scale: jax.Array, shift: jax.Array, lower: jax.Array, span: jax.Array) -> jax.Array:
    """Marigold-DC's metric map ``scale^2 * span * d + shift^2 * lower`` ``[N, H, W]`` metres of
    ``unit`` ``[N, H, W]`` in [0, 1]; the others ``[N]``."""
    return (scale ** 2 * span)[:, None, None] * unit + (shift ** 2 * lower)[:, None, None]


def points_loss(metric: jax.Array, sparse: jax.Array, valid: jax.Array, count: jax.Array) -> jax.Array:
    """Marigold-DC's loss per map ``[N]``: the mean L1 plus the mean squared error on the points."""
    err = jnp.where(valid, metric - sparse, 0.0)
    return (jnp.abs(err).sum(axis=(1, 2)) + (err ** 2).sum(axis=(1, 2))) / count


def fit_optim(unit: jax.Array, sparse: jax.Array, valid: jax.Array, steps: int = OPTIM_STEPS,
              lr: float = OPTIM_LR) -> jax.Array:
    """Scale and shift of ``unit`` ``[N, H, W]`` in [0, 1] fitted to the points by ``steps`` Adam
    updates of the mean L1 + mean squared error (Marigold-DC's loss and parameterisation) ->
    metric ``[N, H, W]`` metres."""
    lower, span, count = point_range(sparse, valid)

    def metric(scale, shift):
        return affine_metric(unit, scale, shift, lower, span)

    def loss(variables):
        return points_loss(metric(*variables), sparse, valid, count).sum()  # each map its own

    opt = optax.adam(lr)
    ones = jnp.ones((unit.shape[0],), jnp.float32)

    def step(_, state):
        variables, opt_state = state
        update, opt_state = opt.update(jax.grad(loss)(variables), opt_state)
        return optax.apply_updates(variables, update), opt_state

    (scale, shift), _ = jax.lax.fori_loop(0, steps, step, ((ones, ones), opt.init((ones, ones))))
    return metric(scale, shift)


def fit_to_points(unit: jax.Array, sparse: jax.Array, valid: jax.Array, fit: str = "ls"):
    """``unit`` ``[N, H', W']`` in [0, 1] at the processing size -> ``(metric [N, H, W] metres at the
    points' size, degenerate [N] bool)``; ``fit``: ``"ls"`` (least squares) or ``"optim"``
    (:func:`fit_optim`, never degenerate)."""
    unit = to_input_size(unit.astype(jnp.float32), sparse.shape[1:])
    if fit == "optim":
        return fit_optim(unit, sparse, valid), jnp.zeros((unit.shape[0],), bool)
    return align(unit, sparse, valid)


def predict_ls(model: SSDModel, params: Mapping, rgb: jax.Array, noise: jax.Array, sparse: jax.Array,
               valid: jax.Array, schedule: DDIMSchedule, crop: tuple[int, int] | None = None, fit: str = "ls"):
    """Marigold + LS (``fit="optim"``: + optim) with ``ensembling="points"``: each member fitted to
    the points, then their median; with one member, the same as Marigold's ensembling.

    rgb, noise, crop as :func:`sample_relative`; sparse/valid ``[B, H, W]`` metres at the input
    resolution. Returns ``(depth [B, H, W] metres, relative [B, E, H', W'] in [-1, 1] per member,
    degenerate [B] bool)``.
    """
    b, e = noise.shape[:2]
    rel = sample_relative(model, params, rgb, noise, schedule, crop)
    members, degenerate = fit_to_points((rel.reshape((b * e,) + rel.shape[2:]) + 1.0) / 2.0,
                                        jnp.repeat(sparse, e, axis=0), jnp.repeat(valid, e, axis=0), fit)
    median = lower_median(members.reshape((b, e) + members.shape[1:]))
    return median, rel, degenerate.reshape(b, e).any(axis=1)


# --------------------------------------------------------------------------------------------
# Marigold-DC (Viola et al.): the same DDIM loop, steered at each step by the sparse points.

DC_LR_LATENT, DC_LR_AFFINE = 0.05, 0.005  # Marigold-DC's Adam learning rates (its default: 50 steps, trailing)


class DCProblem(NamedTuple):
    """What stays fixed through Marigold-DC's loop, per member (N = B * E, member-major per image)."""

    rgb_latent: jax.Array  # [N, h, w, 4] the scaled image latent
    sparse: jax.Array  # [N, H, W] metres at the input resolution
    valid: jax.Array  # [N, H, W] bool
    lower: jax.Array  # [N] the smallest sparse depth (metres)
    span: jax.Array  # [N] largest minus smallest (metres)
    count: jax.Array  # [N] float32 number of points (at least 1)


class DCState(NamedTuple):
    """Marigold-DC's optimisation variables and their Adam states, per member."""

    latent: jax.Array  # [N, h, w, 4] x_t (scaled latent space)
    scale: jax.Array  # [N]
    shift: jax.Array  # [N]
    opt_latent: Any
    opt_affine: Any


def _adams(lr_latent: float, lr_affine: float):
    return optax.adam(lr_latent), optax.adam(lr_affine)


def dc_start(model: SSDModel, params: Mapping, rgb: jax.Array, noise: jax.Array, sparse: jax.Array, valid: jax.Array,
             lr_latent: float = DC_LR_LATENT, lr_affine: float = DC_LR_AFFINE) -> tuple[DCProblem, DCState]:
    """The problem and the starting state (``x_T = noise``, ``scale = shift = 1``); arguments as
    :func:`predict_dc`."""
    b, e = noise.shape[:2]
    sp, vd = jnp.repeat(sparse, e, axis=0), jnp.repeat(valid, e, axis=0)
    lower, span, count = point_range(sp, vd)
    problem = DCProblem(jnp.repeat(model.encode_rgb(params, rgb), e, axis=0), sp, vd, lower, span, count)
    x = noise.reshape((b * e,) + noise.shape[2:]).astype(jnp.float32)
    ones = jnp.ones((b * e,), jnp.float32)
    opt_latent, opt_affine = _adams(lr_latent, lr_affine)
    return problem, DCState(x, ones, ones, opt_latent.init(x), opt_affine.init((ones, ones)))


def dc_unit_depth(model: SSDModel, params: Mapping, problem: DCProblem, latent: jax.Array,
                  crop: tuple[int, int] | None = None, remat: bool = True) -> jax.Array:
    """Scaled latent ``[N, h, w, 4]`` -> D's depth ``[N, H, W]`` in [0, 1], unpadded (``crop``) and
    bilinear to the input resolution. ``remat``: when differentiated, D recomputes its activations
    block by block (less memory, one more D forward per step; the values are the same)."""
    d = (model.decode_plain(params, latent, remat=remat) + 1.0) / 2.0
    if crop is not None:
        d = d[:, : crop[0], : crop[1]]
    return to_input_size(d, problem.sparse.shape[1:])


def dc_metric(problem: DCProblem, unit: jax.Array, scale: jax.Array, shift: jax.Array) -> jax.Array:
    """Marigold-DC's metric map ``scale^2 * span * d + shift^2 * lower`` ``[N, H, W]`` metres."""
    return affine_metric(unit, scale, shift, problem.lower, problem.span)


def dc_step(model: SSDModel, params: Mapping, problem: DCProblem, state: DCState, schedule: DDIMSchedule, i,
            crop: tuple[int, int] | None = None, lr_latent: float = DC_LR_LATENT,
            lr_affine: float = DC_LR_AFFINE, remat: bool = True) -> DCState:
    """Guided step ``i`` (an int or a traced index into ``schedule``): the UNet's v at ``x_t``; x0 by
    the scheduler; the L1 + MSE loss of x0's metric map on the points, back-propagated through D
    and the UNet to ``x_t``, scale and shift; the latent's gradient rescaled to the predicted
    epsilon's norm; one Adam step; then the DDIM step from the updated latent with the same v.
    ``remat``: D's backward recomputes its activations (:func:`dc_unit_depth`)."""
    cfg = model.config.scheduler
    t = jnp.full((state.latent.shape[0],), jnp.asarray(schedule.timesteps, jnp.int32)[i])
    abar, abar_prev = jnp.asarray(schedule.alpha_bar)[i], jnp.asarray(schedule.alpha_bar_prev)[i]

    def loss(variables):
        x, scale, shift = variables
        v = model.unet_output(params, problem.rgb_latent, x, t)
        x0 = ddim_step(cfg, v, x, abar, abar)[1]
        metric = dc_metric(problem, dc_unit_depth(model, params, problem, x0, crop, remat), scale, shift)
        per_member = points_loss(metric, problem.sparse, problem.valid, problem.count)
        return per_member.sum(), v  # members are independent: each one's gradient is its own loss's

    (_, v), (gx, gscale, gshift) = jax.value_and_grad(loss, has_aux=True)((state.latent, state.scale, state.shift))
    eps = x0_and_eps(v, state.latent, abar, cfg.prediction_type)[1]
    norm = lambda a: jnp.sqrt((a ** 2).sum(axis=(1, 2, 3)))  # noqa: E731
    ratio = norm(eps) / jnp.maximum(norm(gx), 1e-8)
    opt_latent, opt_affine = _adams(lr_latent, lr_affine)
    update, s_latent = opt_latent.update(gx * ratio[:, None, None, None], state.opt_latent)
    (du, dv), s_affine = opt_affine.update((gscale, gshift), state.opt_affine)
    x = ddim_step(cfg, v, state.latent + update, abar, abar_prev)[0]
    return DCState(x, state.scale + du, state.shift + dv, s_latent, s_affine)


def predict_dc(model: SSDModel, params: Mapping, rgb: jax.Array, noise: jax.Array, sparse: jax.Array,
               valid: jax.Array, schedule: DDIMSchedule, crop: tuple[int, int] | None = None,
               lr_latent: float = DC_LR_LATENT, lr_affine: float = DC_LR_AFFINE, remat: bool = True):
    """Marigold-DC, as its authors' ``marigold_dc.py`` runs it, all members at once: :func:`dc_start`,
    :func:`dc_step` for each of the schedule's timesteps (one ``fori_loop``), then the metric map
    of the final latent. Per member ``scale = shift = 1`` at the start; the metric map is
    :func:`dc_metric` of D's depth in [0, 1] with lower/span from the image's sparse points.
    Arguments and returns as :func:`predict_ls` (``relative``: D's depth mapped to [-1, 1], at the input size; never
    degenerate: the fit is the optimisation itself). ``remat=False`` keeps D's activations for
    its backward: D's forward + backward ~13% faster where they fit (``ssd_jax.pipeline`` tries it first)."""
    b, e = noise.shape[:2]
    problem, state = dc_start(model, params, rgb, noise, sparse, valid, lr_latent, lr_affine)
    state = jax.lax.fori_loop(0, len(schedule), lambda i, st: dc_step(model, params, problem, st, schedule, i, crop,
                                                                     lr_latent, lr_affine, remat), state)
    unit = dc_unit_depth(model, params, problem, state.latent, crop)
    members = dc_metric(problem, unit, state.scale, state.shift)
    rel = unit * 2.0 - 1.0
    return (lower_median(members.reshape((b, e) + members.shape[1:])), rel.reshape((b, e) + rel.shape[1:]),
            jnp.zeros((b,), bool))
