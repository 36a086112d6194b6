"""The diffusion constants the single step needs, from a diffusers ``scheduler_config.json``.

Marigold-E2E: DDIM-style config, ``scaled_linear`` betas 0.00085..0.012 over 1000 steps,
``v_prediction``; the single step runs at t = 999 from x_T = 0.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from .configs import ConfigError

PREDICTION_TYPES = ("v_prediction", "epsilon", "sample")
# Keys that only matter for multi-step sampling, not for x0 at one fixed timestep.
_SAMPLING_ONLY = frozenset({
    "_class_name", "_diffusers_version", "_use_default_values", "clip_sample", "clip_sample_range", "set_alpha_to_one",
    "steps_offset",
    "timestep_spacing", "thresholding", "dynamic_thresholding_ratio", "sample_max_value", "skip_prk_steps",
    "interpolation_type", "use_karras_sigmas", "timestep_type", "variance_type", "final_sigmas_type",
    "algorithm_type", "solver_order", "solver_type", "lower_order_final", "euler_at_final",
    "use_exponential_sigmas", "use_beta_sigmas", "use_lu_lambdas", "lambda_min_clipped", "sigma_min",
    "sigma_max", "original_inference_steps", "rescale_betas_zero_snr_applied",
})


@dataclasses.dataclass(frozen=True)
class SchedulerConfig:
    num_train_timesteps: int = 1000
    beta_start: float = 0.00085
    beta_end: float = 0.012
    beta_schedule: str = "scaled_linear"
    prediction_type: str = "v_prediction"

    def __post_init__(self):
        if self.beta_schedule not in ("scaled_linear", "linear"):
            raise ConfigError(f"scheduler beta_schedule={self.beta_schedule!r} is not implemented "
                              "(supported: 'scaled_linear', 'linear')")
        if self.prediction_type not in PREDICTION_TYPES:
            raise ConfigError(f"scheduler prediction_type={self.prediction_type!r} is not supported "
                              f"(supported: {', '.join(PREDICTION_TYPES)})")

    @classmethod
    def from_diffusers(cls, raw: Mapping[str, Any]) -> SchedulerConfig:
        fields = {f.name for f in dataclasses.fields(cls)}
        kwargs = {}
        for key, value in raw.items():
            if key in fields:
                kwargs[key] = value
            elif key == "trained_betas" and value is not None:
                raise ConfigError("scheduler trained_betas is not implemented")
            elif key == "rescale_betas_zero_snr" and value:
                raise ConfigError("scheduler rescale_betas_zero_snr=True is not implemented")
            elif key not in _SAMPLING_ONLY and key not in ("trained_betas", "rescale_betas_zero_snr"):
                raise ConfigError(f"scheduler config option {key!r} is unknown to ssd_jax")
        return cls(**kwargs)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def alphas_cumprod(self) -> np.ndarray:
        """``abar_t`` for t = 0..N-1 (float64), as diffusers computes it."""
        n = self.num_train_timesteps
        if self.beta_schedule == "scaled_linear":
            betas = np.linspace(self.beta_start ** 0.5, self.beta_end ** 0.5, n, dtype=np.float64) ** 2
        else:
            betas = np.linspace(self.beta_start, self.beta_end, n, dtype=np.float64)
        return np.cumprod(1.0 - betas)

    def alpha_bar(self, t: int) -> float:
        if not 0 <= t < self.num_train_timesteps:
            raise ValueError(f"timestep {t} outside [0, {self.num_train_timesteps})")
        return float(self.alphas_cumprod()[t])


def predicted_x0(model_output, x_t, alpha_bar: float, prediction_type: str):
    """x0 from the UNet output at one timestep (any array type)."""
    a, s = alpha_bar ** 0.5, (1.0 - alpha_bar) ** 0.5
    if prediction_type == "v_prediction":
        return a * x_t - s * model_output
    if prediction_type == "epsilon":
        return (x_t - s * model_output) / a
    if prediction_type == "sample":
        return model_output
    raise ConfigError(f"prediction_type {prediction_type!r} is not supported")
