"""Typed training configs, presets, and ``key=value`` command-line overrides."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from ssd_jax.configs import VARIANTS
from ssd_jax.sizes import format_size, parse_size

from .data.datasets import VKITTI_CAMERAS, VKITTI_VARIATIONS


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run. Learning rates are the peak values of the IterExponential schedule."""

    name: str = "demo"
    # Model: "tiny" random init (demo) or an inference checkpoint to start from (paper).
    model: str = "tiny"
    init: str = ""  # path of a converted ssd-jax checkpoint (python -m convert)
    # D_C's condition: C replicated to 3 channels (the paper), or true: + a validity-mask channel.
    condition_mask: bool = False
    # How C enters (ssd_jax.variants): late_fusion (the paper's D_C), or an early-fusion ablation:
    # frozen_vae_sparse, frozen_vae_interpolated (UNet only), conditional_encoder (UNet + a copy of E).
    variant: str = "late_fusion"
    # Data
    data: str = "synthetic"  # "synthetic" or "hypersim_vkitti"
    hypersim: str = ""
    # Marigold's Hypersim training list (data_split/hypersim_depth/filename_list_train_filtered.txt: the
    # paper's 365 scenes, 54K samples); empty: every sample of <hypersim>/train/filename_meta_train.csv.
    hypersim_list: str = ""
    vkitti: str = ""
    vkitti_variations: tuple[str, ...] = VKITTI_VARIATIONS  # the paper's 5 weather variations
    vkitti_cameras: tuple[str, ...] = VKITTI_CAMERAS  # both cameras (>21K samples)
    synthetic_dir: str = ""  # default: <workdir>/synthetic
    synthetic_train_scenes: int = 192
    synthetic_eval_scenes: int = 16
    synthetic_size: tuple[int, int] = (64, 64)  # (H, W); an override is WxH: synthetic_size=128x96
    hypersim_fraction: float = 0.9  # of batches; the rest from Virtual KITTI 2
    density_min: float = 0.0016  # sparse points per pixel, drawn per sample uniformly
    density_max: float = 0.05
    hflip: bool = True
    skip_corrupt: bool = False  # count and skip unreadable samples instead of failing
    num_workers: int = 0  # grain background worker processes (0: in process)
    # Optimisation
    steps: int = 240  # optimizer steps
    micro_batch: int = 8  # per device
    accumulation: int = 1
    lr_decoder: float = 1e-3  # D_C, or the conditional_encoder variant's encoder
    lr_unet: float = 1e-4  # the UNet beside a trained condition branch (late_fusion, conditional_encoder)
    lr_unet_alone: float = 1e-3  # the UNet of the frozen_vae_* variants, the only network they train
    warmup_steps: int = 10
    final_lr_ratio: float = 0.01
    weight_decay: float = 1e-2
    adam_b1: float = 0.9
    adam_b2: float = 0.999
    adam_eps: float = 1e-8
    grad_clip: float = 1.0
    # Clip by one scalar factor that XLA fuses into the Adam updates (ssd_jax.training.optim.clip_by_global_norm):
    # 2.3 GB less memory for the full model's step, but the demo trained 22% slower on CPU.
    grad_clip_fused: bool = False
    dtype: str = "float32"  # compute dtype; params and optimizer state stay float32
    remat: bool = False
    shard_params: bool = False  # shard params/optimizer state over the data axis (saves memory)
    seed: int = 0
    # Checkpoints and feedback
    save_every: int = 100
    keep: int = 3
    log_every: int = 10
    eval_every: int = 0  # 0: only at the start and the end
    progress: bool = True

    def __post_init__(self):
        positive = ("synthetic_train_scenes", "synthetic_eval_scenes", "steps", "micro_batch", "accumulation",
                    "save_every", "keep", "log_every")
        for name in positive:
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        for name in ("eval_every", "warmup_steps", "num_workers", "seed"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0 < self.density_min <= self.density_max <= 1:
            raise ValueError(f"densities must satisfy 0 < density_min <= density_max <= 1, got "
                             f"{self.density_min} and {self.density_max}")
        if not 0 <= self.hypersim_fraction <= 1:
            raise ValueError(f"hypersim_fraction must be in [0, 1], got {self.hypersim_fraction}")
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {', '.join(VARIANTS)}, got {self.variant!r}")
        if self.condition_mask and self.variant != "late_fusion":
            raise ValueError(f"condition_mask is a late-fusion (D_C) option; the {self.variant} variant takes C x3")
        # final_lr_ratio 0: log(0) in the decay
        for name in ("lr_decoder", "lr_unet", "lr_unet_alone", "adam_eps", "grad_clip", "final_lr_ratio"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("weight_decay",):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("adam_b1", "adam_b2"):
            if not 0 <= getattr(self, name) < 1:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)}")
        if self.seed > 2**31 - 1:
            raise ValueError(f"seed must be < 2^31, got {self.seed}")
        if max(self.synthetic_size) > 2048:
            raise ValueError(f"synthetic_size must be at most 2048 on each side, got {format_size(self.synthetic_size)}")
        if min(self.synthetic_size) < 8 or any(v % 8 for v in self.synthetic_size):
            raise ValueError(f"synthetic_size must be a multiple of 8 on both sides, got {format_size(self.synthetic_size)}")
        if self.model not in ("tiny", "checkpoint"):
            raise ValueError(f"model must be tiny or checkpoint, got {self.model!r}")
        if self.data not in ("synthetic", "hypersim_vkitti"):
            raise ValueError(f"data must be synthetic or hypersim_vkitti, got {self.data!r}")
        if self.init and self.model != "checkpoint":
            raise ValueError(f"--init is read only with model=checkpoint; the {self.name} preset trains a tiny random "
                             "model: use --config paper (or model=checkpoint) to start from a checkpoint")
        given = [k for k in ("hypersim", "vkitti", "hypersim_list") if getattr(self, k)]
        if given and self.data != "hypersim_vkitti":
            raise ValueError(f"{', '.join('--' + k.replace('_', '-') if k != 'hypersim_list' else k for k in given)} "
                             f"is read only with data=hypersim_vkitti; the {self.name} preset trains on synthetic "
                             "scenes: use --config paper (or data=hypersim_vkitti)")
        if self.dtype not in ("float32", "bfloat16"):
            raise ValueError(f"dtype must be float32 or bfloat16, got {self.dtype!r}")

    @property
    def effective_batch(self) -> int:
        import jax

        return self.micro_batch * self.accumulation * jax.device_count()


PRESETS: dict[str, TrainConfig] = {
    "demo": TrainConfig(),
    # Marigold-SSD fine-tuning (the paper's recipe): effective batch 32 = micro x accumulation x devices.
    "paper": TrainConfig(
        name="paper", model="checkpoint", data="hypersim_vkitti", steps=20_000, micro_batch=2, accumulation=16,
        lr_decoder=3e-5, lr_unet=3e-6, lr_unet_alone=3e-5, warmup_steps=100, final_lr_ratio=0.01, save_every=500, keep=3,
        log_every=10, eval_every=0, remat=True),
}
# The paper's density ranges: its default, its low-density models (*), and its density ablation (Sec. 5,
# "Sampling Condition Density": A constant 0.16%, B [0.16%, 0.32%], C constant 0.5%). Any variant
# combines with any of them (variant=...).
DENSITIES: dict[str, tuple[float, float]] = {
    "paper_low_density": (0.0016, 0.005),
    "paper_density_a": (0.0016, 0.0016), "paper_density_b": (0.0016, 0.0032), "paper_density_c": (0.005, 0.005)}
for _name, (_low, _high) in DENSITIES.items():
    PRESETS[_name] = dataclasses.replace(PRESETS["paper"], name=_name, density_min=_low, density_max=_high)


def _parse_value(field: dataclasses.Field, text: str) -> Any:
    typ = field.type if isinstance(field.type, str) else getattr(field.type, "__name__", str(field.type))
    if typ == "bool":
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"{field.name} expects true/false, got {text!r}")
    if typ in ("int", "float"):
        try:
            value = int(text) if typ == "int" else float(text)
        except ValueError:
            raise ValueError(f"{field.name} expects {'an integer' if typ == 'int' else 'a number'}, got {text!r}") from None
        if typ == "float" and not math.isfinite(value):
            raise ValueError(f"{field.name} expects a finite number, got {text!r}")
        return value
    if typ.startswith("tuple[str"):
        return tuple(p.strip() for p in text.split(",") if p.strip())
    if field.name == "synthetic_size":
        return parse_size(text)
    if typ.startswith("tuple"):
        return tuple(int(p) for p in text.split(","))
    return text


def apply_overrides(config: TrainConfig, overrides: list[str]) -> TrainConfig:
    """``["steps=100", "lr_unet=1e-5", "synthetic_size=128x96", "vkitti_cameras=Camera_0"]`` -> new
    config (string lists comma-separated). Unknown keys error."""
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    changes = {}
    for item in overrides:
        key, sep, value = item.partition("=")
        key = key.lstrip("-").replace("-", "_")
        if not sep:
            raise ValueError(f"override {item!r} is not key=value")
        if key not in fields:
            raise ValueError(f"unknown config key {key!r}; known: {', '.join(sorted(fields))}")
        changes[key] = _parse_value(fields[key], value)
    return dataclasses.replace(config, **changes)


def to_dict(config: TrainConfig) -> dict:
    """JSON-ready (tuples as lists), so a config read back from a checkpoint compares equal."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(config).items()}


def config_differences(stored: dict, config: TrainConfig) -> list[str]:
    """``key: stored -> now`` for each key whose value really differs (compared as JSON); a key the
    stored config lacks (written before the field existed) counts as the field's default."""
    import json

    now = json.loads(json.dumps(to_dict(config)))
    defaults = json.loads(json.dumps(to_dict(TrainConfig())))
    stored = {**{k: defaults[k] for k in now if k not in stored and k in defaults}, **json.loads(json.dumps(stored))}
    return [f"{k}: {stored.get(k)!r} -> {now.get(k)!r}" for k in sorted(set(now) | set(stored))
            if stored.get(k) != now.get(k)]
