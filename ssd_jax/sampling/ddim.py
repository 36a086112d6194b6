"""DDIM (eta = 0) as diffusers' ``DDIMScheduler`` runs it, for Marigold's multi-step sampling.

:func:`ddim_schedule` is ``set_timesteps``: the timesteps for N steps by the config's
``timestep_spacing`` (``leading`` + ``steps_offset``, ``trailing``, ``linspace``) with ``abar_t``
and ``abar_prev`` per step, where prev = t - num_train_timesteps // N (diffusers' rule for every
spacing) and a negative prev takes ``abar = 1`` (``set_alpha_to_one``) or ``abar_0``.
:func:`ddim_step` is ``step``: x0 and eps from the model output by the prediction type, x0
clipped when ``clip_sample``, then ``x_prev = sqrt(abar_prev) x0 + sqrt(1 - abar_prev) eps``.
Pure functions of arrays (jittable); the schedule is numpy, fixed per (config, N).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from ..configs import ConfigError, SchedulerConfig


@dataclasses.dataclass(frozen=True)
class DDIMSchedule:
    timesteps: np.ndarray  # [N] int64, descending
    alpha_bar: np.ndarray  # [N] float32, abar at each timestep
    alpha_bar_prev: np.ndarray  # [N] float32, abar at the step it goes to

    def __len__(self) -> int:
        return len(self.timesteps)


def ddim_timesteps(config: SchedulerConfig, steps: int) -> np.ndarray:
    """``DDIMScheduler.set_timesteps(steps).timesteps`` as int64 ``[steps]``."""
    n = config.num_train_timesteps
    if not 1 <= steps <= n:
        raise ConfigError(f"the number of sampling steps must be in [1, {n}], got {steps}")
    if config.timestep_spacing == "linspace":
        return np.linspace(0, n - 1, steps).round()[::-1].astype(np.int64)
    if config.timestep_spacing == "leading":
        return (np.arange(0, steps) * (n // steps)).round()[::-1].astype(np.int64) + config.steps_offset
    return np.round(np.arange(n, 0, -n / steps)).astype(np.int64) - 1  # trailing


def ddim_schedule(config: SchedulerConfig, steps: int) -> DDIMSchedule:
    if config.thresholding:
        raise ConfigError("scheduler thresholding=True is not implemented")
    timesteps = ddim_timesteps(config, steps)
    abar = config.alphas_cumprod()
    final = 1.0 if config.set_alpha_to_one else abar[0]
    prev = timesteps - config.num_train_timesteps // steps
    abar_prev = np.where(prev >= 0, abar[np.clip(prev, 0, None)], final)
    return DDIMSchedule(timesteps, abar[timesteps].astype(np.float32), abar_prev.astype(np.float32))


def x0_and_eps(model_output, sample, alpha_bar, prediction_type: str):
    """(x0, eps) from the UNet output at a timestep with ``abar = alpha_bar``."""
    a, s = jnp.sqrt(alpha_bar), jnp.sqrt(1.0 - alpha_bar)
    if prediction_type == "v_prediction":
        return a * sample - s * model_output, a * model_output + s * sample
    if prediction_type == "epsilon":
        return (sample - s * model_output) / a, model_output
    if prediction_type == "sample":
        return model_output, (sample - a * model_output) / s
    raise ConfigError(f"prediction_type {prediction_type!r} is not supported")


def ddim_step(config: SchedulerConfig, model_output, sample, alpha_bar, alpha_bar_prev):
    """One deterministic DDIM step: ``(x_prev, x0)``, as ``DDIMScheduler.step(..., eta=0)``."""
    x0, eps = x0_and_eps(model_output, sample, alpha_bar, config.prediction_type)
    if config.clip_sample:
        x0 = jnp.clip(x0, -config.clip_sample_range, config.clip_sample_range)
    return jnp.sqrt(alpha_bar_prev) * x0 + jnp.sqrt(1.0 - alpha_bar_prev) * eps, x0
