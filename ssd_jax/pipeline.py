"""The user-facing inference API: ``Pipeline.from_checkpoint(path)(image, sparse) -> depth``.

Host side (numpy) shared by every method: input checks, Marigold's processing resolution (longer
side to N, bilinear + antialias, edge padding to a multiple of the VAE's downsampling factor, 8
for SD2's, as diffusers' Marigold pipelines pad), the sparse points moved onto that grid, and the
choice of the method's compiled forward that fits in memory. What runs on that sample is the
method's (:mod:`ssd_jax.methods`).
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

from . import methods
from .checkpoint import read_checkpoint, recorded_resolution
from .configs import SSDConfig
from .methods import Inputs, Sampling
from .model import SSDModel
from .runtime import memory
from .runtime.errors import InputError
from .runtime.reading import pil_to_rgb, read_npy, read_rgb
from .sizes import format_size

log = logging.getLogger(__name__)
DEFAULT_PROCESSING_RESOLUTION = 768
LATENT_FACTOR = 8


# --------------------------------------------------------------------------------------------
# Host-side preparation (numpy): checks, processing grid, sparse points.


def processing_size(h: int, w: int, resolution: int) -> tuple[int, int]:
    """Longer side to ``resolution`` by ``floor(h * N / max(h, w))`` (Marigold); 0 keeps (h, w)."""
    if resolution <= 0:
        return h, w
    long = max(h, w)
    return max(1, math.floor(h * resolution / long)), max(1, math.floor(w * resolution / long))


def _check_resolution(resolution: int) -> int:
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or resolution < 0:
        raise InputError(f"processing resolution must be an integer >= 0 (0 = native), got {resolution!r}")
    return int(resolution)


def padded(n: int, multiple: int = LATENT_FACTOR) -> int:
    return -(-n // multiple) * multiple


def prepare_image(image: Any) -> np.ndarray:
    """uint8 ``[H, W]``, ``[H, W, 3]`` or ``[H, W, 4]`` (or float in [0, 1], a PIL image or a path)
    -> float32 ``[H, W, 3]`` in [-1, 1]. Grayscale is repeated, alpha dropped."""
    if isinstance(image, (str, Path)):
        image = read_rgb(image, InputError, "image file")
    elif hasattr(image, "convert") and hasattr(image, "mode"):  # PIL
        try:
            image = pil_to_rgb(image)
        except ValueError as e:
            raise InputError(f"image: {e}") from None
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
        sparse = read_npy(sparse, InputError, "sparse depth file")
    arr = np.asarray(sparse)
    if arr.ndim == 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    if arr.ndim != 2:
        raise InputError(f"sparse depth must be [H, W] metres, got shape {arr.shape}")
    if tuple(arr.shape) != tuple(hw):
        raise InputError(f"sparse depth is {format_size(arr.shape)} but the image is {format_size(hw)}: "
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
    median = float(np.median(arr[valid])) if n else 0.0
    if median > 100:  # scenes in metres rarely have a median point beyond 100 m
        unit, factor = ("millimetres", 1000) if median > 1000 else ("centimetres", 100)
        log.warning("sparse depth: the median point is %.0f; it looks like %s (divide by %d), and the pipeline "
                    "takes metres", median, unit, factor)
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


__all__ = ["DEFAULT_PROCESSING_RESOLUTION", "InputError", "Pipeline", "Prediction", "Sampling", "padded", "prepare_image",
           "prepare_sparse", "processing_size", "resize_and_pad", "sparse_to_grid"]


class Pipeline:
    """``Pipeline.from_checkpoint(path)(image, sparse) -> depth [H, W] float32 metres``.

    ``method``: a name of :mod:`ssd_jax.methods` (``methods.names()``): ``"ssd"`` (Marigold-SSD),
    ``"e2e-ls"`` (Marigold-E2E + LS on a freshly converted checkpoint), ``"marigold-ls"`` /
    ``"marigold-optim"`` / ``"marigold-dc"`` (Marigold's multi-step sampling with ``sampling``'s
    settings, on a converted Marigold checkpoint). The method object is ``self.runner``.
    """

    def __init__(self, params: Mapping, config: SSDConfig, dtype: Any = jnp.float32,
                 processing_resolution: int = DEFAULT_PROCESSING_RESOLUTION, method: str = "ssd",
                 conv_algorithm: str | None = None, sampling: Sampling | None = None):
        kind = methods.get(method)
        problem = kind.config_problem(config)
        if problem:
            raise ValueError(f"{method} cannot run this model: {problem}")
        _check_resolution(processing_resolution)
        self.model = SSDModel(config, dtype, conv_algorithm=conv_algorithm)
        self.params = jax.device_put(jax.tree_util.tree_map(jnp.asarray, dict(params)))
        self.processing_resolution = processing_resolution
        self.method = method
        self.runner = kind(self.model, sampling)
        self.sampling = self.runner.sampling
        self._compiled: dict = {}  # (input shapes, processing size) -> compiled forward
        self.last_call_compiled = False  # whether the last call compiled a forward (its time includes that)

    def _compiled_for(self, args: tuple, size: tuple[int, int]):
        """The forward compiled for these shapes: the first of the method's forwards (fastest
        first) that fits in free memory."""
        key = (tuple(a.shape for a in args[1:]), size)
        if key not in self._compiled:
            for forward in self.runner.forwards:
                compiled = forward.lower(*args, crop=size).compile()
                short = memory.shortfall(compiled, jax.devices()[0])
                if short is None:
                    break
            else:
                need, free = short
                raise InputError(f"at processing size {format_size(size)} the forward{self.runner.workload()} needs "
                                 f"{need / 2**30:.1f} GiB beyond the weights, and {free / 2**30:.1f} GiB are free: "
                                 f"{self.runner.memory_advice()} (the default resolution is "
                                 f"{DEFAULT_PROCESSING_RESOLUTION})")
            self._compiled[key] = compiled
        return self._compiled[key]

    @classmethod
    def from_checkpoint(cls, path: str | Path, dtype: Any = jnp.float32,
                        processing_resolution: int | None = None, method: str = "ssd",
                        conv_algorithm: str | None = None, sampling: Sampling | None = None) -> Pipeline:
        """A checkpoint the method cannot run raises ``CheckpointError`` naming why (``e2e-ls`` and
        the Marigold methods need a fresh conversion, whose D_C decoder is still the VAE's).
        ``processing_resolution`` None: the one the checkpoint records it was trained at (``train.run``'s
        demo records 64), else ``DEFAULT_PROCESSING_RESOLUTION`` (Marigold's 768)."""
        kind = methods.get(method)
        params, config, meta = read_checkpoint(path)
        kind.check_checkpoint(path, params, config, meta)
        if processing_resolution is None:
            processing_resolution = recorded_resolution(meta, path) or DEFAULT_PROCESSING_RESOLUTION
        return cls(params, config, dtype, processing_resolution, method, conv_algorithm, sampling)

    def __call__(self, image: Any, sparse: Any, processing_resolution: int | None = None,
                 processing_hw: tuple[int, int] | None = None) -> np.ndarray:
        return self.predict(image, sparse, processing_resolution, processing_hw).depth

    def predict(self, image: Any, sparse: Any, processing_resolution: int | None = None,
                processing_hw: tuple[int, int] | None = None) -> Prediction:
        """``processing_hw``: an explicit (H, W) processing size (e.g. DDAD's (480, 768), 768x480) instead of
        the longer side to ``processing_resolution``."""
        rgb = prepare_image(image)
        h, w = rgb.shape[:2]
        depth, valid = prepare_sparse(sparse, (h, w))
        if processing_hw is not None:
            size = (int(processing_hw[0]), int(processing_hw[1]))
            if min(size) < 1:
                raise InputError(f"processing size must be positive, got {format_size(size)}")
        else:
            res = self.processing_resolution if processing_resolution is None else _check_resolution(processing_resolution)
            size = processing_size(h, w, res)
        factor = self.model.latent_factor
        psize = (padded(size[0], factor), padded(size[1], factor))
        self._check_input_fits(psize, size)
        grid, grid_valid = sparse_to_grid(depth, valid, size, psize)
        inputs = Inputs(resize_and_pad(jnp.asarray(rgb[None]), size, psize), grid, grid_valid, depth, valid, size, psize)
        args = (self.params, *self.runner.arguments(inputs))
        known = len(self._compiled)
        compiled = self._compiled_for(args, size)
        self.last_call_compiled = len(self._compiled) > known
        out, rel, degenerate = self.runner.finish(compiled(*args), inputs)
        degenerate = bool(np.asarray(degenerate)[0])
        if degenerate:
            log.warning("the prediction is constant over the sparse points: depth set to their mean")
        depth_out = np.asarray(out[0], np.float32)
        negative = int((depth_out < 0).sum())
        if negative:
            log.warning("the scale and shift fitted to %d sparse point(s) give negative depth at %d pixel(s) (%.1f%%, "
                        "down to %.2f m): the fit extrapolates beyond the points' range; more or better-spread points "
                        "are needed for a metric map there", int(valid.sum()), negative,
                        100 * negative / depth_out.size, float(depth_out.min()))
        return Prediction(depth_out, np.asarray(rel[0], np.float32), degenerate)

    def initial_noise(self, padded_size: tuple[int, int]) -> jax.Array:
        """A multi-step method's members' x_T ``[1, E, h, w, C]`` for a padded processing size."""
        if not self.runner.multistep:
            raise ValueError(f"{self.method} samples no noise: its single step starts from x_T = 0")
        return self.runner.initial_noise(padded_size)

    def _check_input_fits(self, psize: tuple[int, int], size: tuple[int, int]) -> None:
        """Refuse a processing size before anything of its size is allocated: its first VAE
        activation alone (``[H, W, C0]`` float32, with the input) exceeding free memory is a lower
        bound of what the forward needs. The compiled forward's own check follows."""
        first = self.model.config.vae.block_out_channels[0]
        need = psize[0] * psize[1] * (first + 3) * 4
        free = memory.free_bytes(jax.devices()[0])
        if free is not None and need > free:
            raise InputError(f"at processing size {format_size(size)} the forward needs more than {need / 2**30:.1f} GiB "
                             f"(its first activation alone), and {free / 2**30:.1f} GiB are free: lower the processing "
                             f"resolution (the default is {DEFAULT_PROCESSING_RESOLUTION})")
