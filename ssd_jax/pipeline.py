"""Marigold-SSD inference: RGB + sparse depth -> dense metric depth in one jitted forward pass.

Pure, jittable pieces:
- :meth:`SSDModel.relative_depth` ``(params, rgb [B,H,W,3] in [-1,1], cond [B,H,W,3|4]) -> [B,H,W]``
  in [-1, 1]: ``m = E(rgb) * s``; UNet on ``concat(m, 0)`` at t = 999 with the empty-prompt
  embedding; ``x0 = sqrt(abar) x_t - sqrt(1 - abar) v``; ``D_C(x0 / s, cond)``; channel mean; clip.
- :meth:`SSDModel.predict` adds the condition normalisation, the resize back to the input
  resolution and the least-squares metric fit. ``method="e2e-ls"`` is the paper's single-step
  baseline (Table 2, Marigold-E2E + LS): the plain VAE decoder, no condition, then the same fit.

:class:`Pipeline` is the user-facing API: ``Pipeline.from_checkpoint(path)(image, sparse) -> depth``
with Marigold's processing resolution (longer side to N, bilinear + antialias, edge padding to a
multiple of 8) and input checks.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import winograd
from .align import align
from .checkpoint import CheckpointError, SSDConfig, decoder_is_vae, load_checkpoint
from .conditional_decoder import ConditionalDecoder, condition_input
from .normalize import normalize_depth
from .scheduler import predicted_x0
from .unet import UNet2DConditionModel
from .vae import AutoencoderKL

log = logging.getLogger(__name__)
DEFAULT_PROCESSING_RESOLUTION = 768
LATENT_FACTOR = 8
METHODS = ("ssd", "e2e-ls")  # Marigold-SSD; Marigold-E2E + least squares (the plain decoder D)


class InputError(ValueError):
    """An image or sparse depth map that the pipeline cannot use; the message names the problem."""


class SSDModel:
    """The three networks and the single-step constants; methods are pure functions of params."""

    def __init__(self, config: SSDConfig, dtype: Any = jnp.float32, remat: bool = False,
                 conv_algorithm: str | None = None):
        """``remat``: rematerialise UNet and D_C blocks in the backward pass (training memory).
        ``conv_algorithm``: ``ssd_jax.winograd.ALGORITHMS``; None: the default now
        (``SSD_JAX_CONV`` or ``set_conv_algorithm``). It is fixed for this model's functions."""
        self.config = config
        self.dtype = jnp.dtype(dtype)
        self.conv_algorithm = winograd.check_algorithm(conv_algorithm or winograd.conv_algorithm())
        conv = self.conv_algorithm
        self.vae = AutoencoderKL(config.vae, self.dtype, conv_algorithm=conv)
        self.unet = UNet2DConditionModel(config.unet, self.dtype, remat, conv_algorithm=conv)
        self.decoder = ConditionalDecoder(config.vae, self.dtype, remat, config.condition_mask, conv_algorithm=conv)
        self.alpha_bar = config.scheduler.alpha_bar(config.timestep)
        self.scaling = config.vae.scaling_factor

    def condition(self, normalised: jax.Array, valid: jax.Array) -> jax.Array:
        """``[B, H, W]`` normalised sparse depth + validity -> D_C's condition in the model's variant."""
        return condition_input(normalised, valid, self.config.condition_mask).astype(self.dtype)

    def encode_rgb(self, params: Mapping, rgb: jax.Array) -> jax.Array:
        """``[B, H, W, 3]`` in [-1, 1] -> scaled latent ``[B, H/8, W/8, 4]`` (posterior mean * s)."""
        return self.vae.apply({"params": params["vae_encoder"]}, rgb, method=AutoencoderKL.encode) * self.scaling

    def denoise(self, params: Mapping, rgb_latent: jax.Array) -> jax.Array:
        """Single step from x_T = 0: scaled depth latent x0 ``[B, h, w, 4]``."""
        x_t = jnp.zeros_like(rgb_latent)
        emb = jnp.asarray(params["text_embedding"]).reshape((1,) + tuple(params["text_embedding"].shape[-2:]))
        emb = jnp.broadcast_to(emb, (rgb_latent.shape[0],) + emb.shape[1:])
        out = self.unet.apply({"params": params["unet"]}, jnp.concatenate([rgb_latent, x_t], axis=-1),
                              jnp.full((rgb_latent.shape[0],), self.config.timestep), emb)
        return predicted_x0(out.astype(jnp.float32), x_t.astype(jnp.float32), self.alpha_bar,
                            self.config.scheduler.prediction_type)

    def decode(self, params: Mapping, x0: jax.Array, cond: jax.Array) -> jax.Array:
        """Scaled depth latent + condition ``[B, H, W, 3|4]`` -> relative depth ``[B, H, W]`` in [-1, 1]."""
        img = self.decoder.apply({"params": params["conditional_decoder"]}, x0 / self.scaling, cond)
        return jnp.clip(jnp.mean(img.astype(jnp.float32), axis=-1), -1.0, 1.0)

    def decode_plain(self, params: Mapping, x0: jax.Array) -> jax.Array:
        """Scaled depth latent -> relative depth ``[B, H, W]`` through the plain VAE decoder D, run
        from D_C's ``post_quant_conv`` + ``decoder`` params (D itself when D_C is untrained)."""
        dc = params["conditional_decoder"]
        vae_params = {k: dc[k] for k in ("decoder", "post_quant_conv") if k in dc}
        img = self.vae.apply({"params": vae_params}, x0 / self.scaling, method=AutoencoderKL.decode)
        return jnp.clip(jnp.mean(img.astype(jnp.float32), axis=-1), -1.0, 1.0)

    def relative_depth(self, params: Mapping, rgb: jax.Array, cond: jax.Array | None, method: str = "ssd") -> jax.Array:
        x0 = self.denoise(params, self.encode_rgb(params, rgb))
        if method == "e2e-ls":
            return self.decode_plain(params, x0)
        if method != "ssd":
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        return self.decode(params, x0, cond)

    def predict(self, params: Mapping, rgb: jax.Array, sparse_proc: jax.Array, valid_proc: jax.Array,
                sparse: jax.Array, valid: jax.Array, crop: tuple[int, int] | None = None, method: str = "ssd"):
        """Full forward.

        rgb ``[B, Hp, Wp, 3]`` in [-1, 1] (processing grid, padded to a multiple of 8);
        sparse_proc/valid_proc ``[B, Hp, Wp]`` the sparse metres moved onto that grid;
        sparse/valid ``[B, H, W]`` the original sparse metres (the fit happens there);
        crop: the unpadded processing size; method: ``"ssd"`` or ``"e2e-ls"`` (no condition).
        Returns ``(depth [B, H, W] metres, relative [B, H, W] in [-1, 1], degenerate [B] bool)``.
        """
        cond = None
        if method == "ssd":
            norm, _, _ = normalize_depth(sparse_proc, valid_proc)
            cond = self.condition(norm, valid_proc)
        rel = self.relative_depth(params, rgb, cond, method)
        if crop is not None:
            rel = rel[:, : crop[0], : crop[1]]
        if rel.shape[1:] != sparse.shape[1:]:
            rel = jax.image.resize(rel, (rel.shape[0],) + tuple(sparse.shape[1:]), "linear", antialias=False)
        depth, degenerate = align(rel, sparse, valid)
        return depth, rel, degenerate


# --------------------------------------------------------------------------------------------
# Host-side preparation (numpy): checks, processing grid, sparse points.


def processing_size(h: int, w: int, resolution: int) -> tuple[int, int]:
    """Longer side to ``resolution`` by ``floor(h * N / max(h, w))`` (Marigold); 0 keeps (h, w)."""
    if resolution <= 0:
        return h, w
    long = max(h, w)
    return max(1, math.floor(h * resolution / long)), max(1, math.floor(w * resolution / long))


def padded(n: int, multiple: int = LATENT_FACTOR) -> int:
    return -(-n // multiple) * multiple


def prepare_image(image: Any) -> np.ndarray:
    """uint8 ``[H, W]``, ``[H, W, 3]`` or ``[H, W, 4]`` (or float in [0, 1], a PIL image or a path)
    -> float32 ``[H, W, 3]`` in [-1, 1]. Grayscale is repeated, alpha dropped."""
    if isinstance(image, (str, Path)):
        from PIL import Image

        if not Path(image).is_file():
            raise InputError(f"image file {image} does not exist")
        image = Image.open(image)
    if hasattr(image, "convert") and hasattr(image, "mode"):  # PIL
        image = np.asarray(image.convert("RGB"))
    arr = np.asarray(image)
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=-1)
    elif arr.ndim == 3 and arr.shape[-1] == 1:
        arr = np.repeat(arr, 3, axis=-1)
    elif arr.ndim == 3 and arr.shape[-1] == 4:
        arr = arr[..., :3]
    if arr.ndim != 3 or arr.shape[-1] != 3:
        raise InputError(f"image must be [H, W], [H, W, 3] or [H, W, 4], got shape {arr.shape}")
    if arr.dtype == np.uint8:
        return arr.astype(np.float32) / 127.5 - 1.0
    if np.issubdtype(arr.dtype, np.floating):
        if not np.all(np.isfinite(arr)):
            raise InputError("image contains NaN or inf")
        if arr.min() < 0 or arr.max() > 1:
            raise InputError(f"float image must be in [0, 1], got range [{arr.min():.3g}, {arr.max():.3g}]")
        return arr.astype(np.float32) * 2.0 - 1.0
    raise InputError(f"image dtype {arr.dtype} not supported (uint8, or float in [0, 1])")


def prepare_sparse(sparse: Any, hw: tuple[int, int], min_points: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """``[H, W]`` metres, 0 = missing -> (float32 depth with invalid set to 0, valid bool).

    NaN, inf and negative values are treated as missing, with a warning giving their count.
    """
    if isinstance(sparse, (str, Path)):
        if not Path(sparse).is_file():
            raise InputError(f"sparse depth file {sparse} does not exist")
        sparse = np.load(sparse)
    arr = np.asarray(sparse)
    if arr.ndim == 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    if arr.ndim != 2:
        raise InputError(f"sparse depth must be [H, W] metres, got shape {arr.shape}")
    if tuple(arr.shape) != tuple(hw):
        raise InputError(f"sparse depth is {arr.shape[0]}x{arr.shape[1]} but the image is {hw[0]}x{hw[1]}: "
                         "they must have the same size")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise InputError(f"sparse depth dtype {arr.dtype} not supported")
    arr = arr.astype(np.float32)
    bad = ~np.isfinite(arr) | (arr < 0)
    if bad.any():
        n_nan, n_neg = int((~np.isfinite(arr)).sum()), int((np.isfinite(arr) & (arr < 0)).sum())
        log.warning("sparse depth: %d NaN/inf and %d negative value(s) treated as missing", n_nan, n_neg)
    valid = ~bad & (arr > 0)
    n = int(valid.sum())
    if n < min_points:
        raise InputError(f"sparse depth has {n} valid point(s); at least {min_points} are needed to fit "
                         "scale and shift" + (" (all were NaN/inf/negative)" if bad.any() and n == 0 else ""))
    return np.where(valid, arr, 0.0).astype(np.float32), valid


def sparse_to_grid(sparse: np.ndarray, valid: np.ndarray, size: tuple[int, int],
                   padded_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Move each valid point to the processing grid cell holding its pixel centre; no blending:
    where several land in one cell the nearest (smallest depth) is kept. Zero-padded."""
    h, w = sparse.shape
    ys, xs = np.nonzero(valid)
    py = np.minimum(((ys + 0.5) * size[0] / h).astype(np.int64), size[0] - 1)
    px = np.minimum(((xs + 0.5) * size[1] / w).astype(np.int64), size[1] - 1)
    grid = np.full(padded_size, np.inf, np.float32)
    np.minimum.at(grid, (py, px), sparse[ys, xs])
    ok = np.isfinite(grid)
    return np.where(ok, grid, 0.0).astype(np.float32), ok


@functools.partial(jax.jit, static_argnames=("size", "padded_size"))
def resize_and_pad(rgb: jax.Array, size: tuple[int, int], padded_size: tuple[int, int]) -> jax.Array:
    """``[B, H, W, 3]`` -> bilinear + antialias to ``size``, edge-replicated to ``padded_size``."""
    b, h, w, c = rgb.shape
    if (h, w) != tuple(size):
        rgb = jax.image.resize(rgb, (b, *size, c), "linear", antialias=True)
    ph, pw = padded_size[0] - size[0], padded_size[1] - size[1]
    if ph or pw:
        rgb = jnp.pad(rgb, ((0, 0), (0, ph), (0, pw), (0, 0)), mode="edge")
    return rgb


@dataclasses.dataclass
class Prediction:
    depth: np.ndarray  # [H, W] float32 metres
    relative: np.ndarray  # [H, W] float32 in [-1, 1], before the metric fit
    scale_shift_degenerate: bool


class Pipeline:
    """``Pipeline.from_checkpoint(path)(image, sparse) -> depth [H, W] float32 metres``.

    ``method``: ``"ssd"`` (Marigold-SSD) or ``"e2e-ls"`` (the plain VAE decoder without the
    condition, then the least-squares fit: Marigold-E2E + LS on a freshly converted checkpoint).
    """

    def __init__(self, params: Mapping, config: SSDConfig, dtype: Any = jnp.float32,
                 processing_resolution: int = DEFAULT_PROCESSING_RESOLUTION, method: str = "ssd",
                 conv_algorithm: str | None = None):
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        self.model = SSDModel(config, dtype, conv_algorithm=conv_algorithm)
        self.params = jax.device_put(jax.tree_util.tree_map(jnp.asarray, dict(params)))
        self.processing_resolution = processing_resolution
        self.method = method
        self._predict = jax.jit(functools.partial(self.model.predict, method=method), static_argnames=("crop",))

    @classmethod
    def from_checkpoint(cls, path: str | Path, dtype: Any = jnp.float32,
                        processing_resolution: int = DEFAULT_PROCESSING_RESOLUTION, method: str = "ssd",
                        conv_algorithm: str | None = None) -> Pipeline:
        """``method="e2e-ls"`` needs a checkpoint whose D_C decoder is still the VAE's (``python -m
        convert`` of a Marigold-E2E folder): a fine-tuned SSD checkpoint raises ``CheckpointError``."""
        params, config = load_checkpoint(path)
        if method == "e2e-ls" and not decoder_is_vae(path, params):
            raise CheckpointError(
                f"{path} is a fine-tuned Marigold-SSD checkpoint: it has no plain VAE decoder, so e2e-ls cannot run "
                "from it; convert the Marigold-E2E folder itself (python -m convert --src DIR --out CKPT)")
        return cls(params, config, dtype, processing_resolution, method, conv_algorithm)

    def __call__(self, image: Any, sparse: Any, processing_resolution: int | None = None,
                 processing_hw: tuple[int, int] | None = None) -> np.ndarray:
        return self.predict(image, sparse, processing_resolution, processing_hw).depth

    def predict(self, image: Any, sparse: Any, processing_resolution: int | None = None,
                processing_hw: tuple[int, int] | None = None) -> Prediction:
        """``processing_hw``: an explicit (H, W) processing size (e.g. DDAD's 480x768) instead of
        the longer side to ``processing_resolution``."""
        rgb = prepare_image(image)
        h, w = rgb.shape[:2]
        depth, valid = prepare_sparse(sparse, (h, w))
        if processing_hw is not None:
            size = (int(processing_hw[0]), int(processing_hw[1]))
            if min(size) < 1:
                raise InputError(f"processing size must be positive, got {size[0]}x{size[1]}")
        else:
            res = self.processing_resolution if processing_resolution is None else processing_resolution
            size = processing_size(h, w, res)
        psize = (padded(size[0]), padded(size[1]))
        grid, grid_valid = sparse_to_grid(depth, valid, size, psize)
        rgb_proc = resize_and_pad(jnp.asarray(rgb[None]), size, psize)
        out, rel, degenerate = self._predict(self.params, rgb_proc, jnp.asarray(grid[None]), jnp.asarray(grid_valid[None]),
                                             jnp.asarray(depth[None]), jnp.asarray(valid[None]), crop=size)
        degenerate = bool(np.asarray(degenerate)[0])
        if degenerate:
            log.warning("the prediction is constant over the sparse points: depth set to their mean")
        return Prediction(np.asarray(out[0], np.float32), np.asarray(rel[0], np.float32), degenerate)
