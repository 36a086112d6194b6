"""The user-facing inference API: ``Pipeline.from_checkpoint(path)(image, sparse) -> depth``, for
one sample or a batch of same-size ones.

Host side (numpy) shared by every method: input checks, Marigold's processing resolution (longer
side to N, bilinear + antialias, edge padding to a multiple of the VAE's downsampling factor, 8
for SD2's, as diffusers' Marigold pipelines pad), the sparse points moved onto that grid, and the
choice of the method's compiled forward that fits in memory. :meth:`Pipeline.prepare` does that
per sample (:class:`Prepared`), :meth:`Pipeline.run` stacks prepared samples of one size along B
for the method's forward; what runs on them is the method's (:mod:`ssd_jax.methods`).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from collections.abc import Mapping, Sequence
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


def grid_cell(index: np.ndarray, n: int, size: int) -> np.ndarray:
    """Rows (or columns) ``index`` of an input ``n`` pixels long -> the row (column) of a processing
    grid ``size`` long holding each one's pixel centre, int64."""
    return np.minimum(((index + 0.5) * size / n).astype(np.int64), size - 1)


def sparse_to_grid(sparse: np.ndarray, valid: np.ndarray, size: tuple[int, int],
                   padded_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Move each valid point to the processing grid cell holding its pixel centre; no blending:
    where several land in one cell the nearest (smallest depth) is kept. Zero-padded."""
    h, w = sparse.shape
    ys, xs = np.nonzero(valid)
    py, px = grid_cell(ys, h, size[0]), grid_cell(xs, w, size[1])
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


@dataclasses.dataclass(frozen=True)
class Prepared:
    """One sample checked and moved onto its processing grid on the host (:meth:`Pipeline.prepare`),
    ready to run in a batch of samples of the same :attr:`key` (:meth:`Pipeline.run`)."""

    rgb: np.ndarray  # [H, W, 3] float32 in [-1, 1], at the input size (resized on the device, in the batch)
    sparse: np.ndarray  # [H, W] metres, 0 where missing
    valid: np.ndarray  # [H, W] bool
    grid: np.ndarray  # [Hp, Wp] metres: the points on the processing grid, 0 elsewhere
    grid_valid: np.ndarray  # [Hp, Wp] bool
    size: tuple[int, int]  # the processing size (H', W'), before padding
    padded_size: tuple[int, int]  # (Hp, Wp)
    label: str | None = None  # names the sample in its warnings ("sample 2", a file name); None: unnamed

    @property
    def hw(self) -> tuple[int, int]:
        return tuple(self.sparse.shape)

    @property
    def key(self) -> tuple:
        """(input size, processing size): samples of one key run as one batch."""
        return self.hw, self.size


def _is_batch(images: Any) -> bool:
    """A list or tuple of images, or an array ``[B, H, W, C]`` (a path, a PIL image, ``[H, W(, C)]``: one)."""
    return isinstance(images, (list, tuple)) or (not isinstance(images, (str, Path)) and getattr(images, "ndim", 0) == 4)


def _as_list(items: Any, what: str, shape: str) -> list:
    """A batch's samples: a list or tuple as given, an array ``shape`` (``"[B, H, W, 3]"``) split along B;
    anything else is ``InputError``."""
    if isinstance(items, (list, tuple)):
        return list(items)
    if isinstance(items, (str, Path)) or getattr(items, "ndim", 0) != shape.count(",") + 1:
        got = getattr(items, "shape", None)
        raise InputError(f"a batch's {what} must be a list or an array {shape}, got "
                         + (f"shape {list(got)}" if got is not None else type(items).__name__))
    return list(np.asarray(items))


__all__ = ["DEFAULT_PROCESSING_RESOLUTION", "InputError", "Pipeline", "Prediction", "Prepared", "Sampling", "padded",
           "prepare_image", "prepare_sparse", "processing_size", "resize_and_pad", "sparse_to_grid"]


class Pipeline:
    """``Pipeline.from_checkpoint(path)(image, sparse) -> depth [H, W] float32 metres``; a batch
    (``images [B, H, W, 3]`` or a list of same-size images, ``sparse [B, H, W]`` or a list) ->
    ``[B, H, W]``.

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
        """The forward compiled for these shapes (the batch size included): the first of the
        method's forwards (fastest first) that fits in free memory."""
        key = (tuple(a.shape for a in args[1:]), size)
        if key not in self._compiled:
            for forward in self.runner.forwards:
                compiled = forward.lower(*args, crop=size).compile()
                short = memory.shortfall(compiled, jax.devices()[0])
                if short is None:
                    break
            else:
                need, free = short
                batch = args[1].shape[0]
                what = f" for a batch of {batch}" if batch > 1 else ""
                raise InputError(f"at processing size {format_size(size)} the forward{what}{self.runner.workload()} "
                                 f"needs {need / 2**30:.1f} GiB beyond the weights, and {free / 2**30:.1f} GiB are free: "
                                 f"{self.runner.memory_advice()}{' or the batch size' if batch > 1 else ''} (the default "
                                 f"resolution is {DEFAULT_PROCESSING_RESOLUTION})")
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
        """One sample -> ``[H, W]`` float32 metres; a batch (``image`` a list or tuple, or an array
        ``[B, H, W, 3]``) -> ``[B, H, W]``: :meth:`predict_batch`'s depths, stacked."""
        if _is_batch(image):
            return np.stack([p.depth for p in self.predict_batch(image, sparse, processing_resolution, processing_hw)])
        return self.predict(image, sparse, processing_resolution, processing_hw).depth

    def predict(self, image: Any, sparse: Any, processing_resolution: int | None = None,
                processing_hw: tuple[int, int] | None = None) -> Prediction:
        """One sample. ``processing_hw``: an explicit (H, W) processing size (e.g. DDAD's (480, 768),
        768x480) instead of the longer side to ``processing_resolution``."""
        return self.run([self.prepare(image, sparse, processing_resolution, processing_hw)])[0]

    def predict_batch(self, images: Any, sparses: Any, processing_resolution: int | None = None,
                      processing_hw: tuple[int, int] | None = None) -> list[Prediction]:
        """A batch of same-size samples in one forward (``ssd``, ``e2e-ls``; the multi-step methods
        run them one by one). ``images``: ``[B, H, W, 3]`` (uint8, or float in [0, 1]) or a list of
        what :func:`prepare_image` takes; ``sparses``: ``[B, H, W]`` metres or a list. A bad sample
        raises ``InputError`` naming its index, as do images of different sizes."""
        images, sparses = _as_list(images, "images", "[B, H, W, 3]"), _as_list(sparses, "sparse maps", "[B, H, W]")
        if len(images) != len(sparses):
            raise InputError(f"a batch of {len(images)} image(s) takes as many sparse maps, got {len(sparses)}")
        if not images:
            raise InputError("the batch is empty: no images")
        prepared: list[Prepared] = []
        for i, (image, sparse) in enumerate(zip(images, sparses)):
            try:
                p = self.prepare(image, sparse, processing_resolution, processing_hw, label=f"sample {i}")
            except InputError as e:
                raise InputError(f"sample {i}: {e}") from None
            if prepared and p.hw != prepared[0].hw:
                raise InputError(f"a batch takes same-size images: sample {i} is {format_size(p.hw)}, sample 0 is "
                                 f"{format_size(prepared[0].hw)}")
            prepared.append(p)
        return self.run(prepared)

    def prepare(self, image: Any, sparse: Any, processing_resolution: int | None = None,
                processing_hw: tuple[int, int] | None = None, label: str | None = None) -> Prepared:
        """One sample's host work before the forward: the checks (``InputError`` for a bad sample),
        the processing size, the points on its grid. ``label`` names it in :meth:`run`'s warnings."""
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
        return Prepared(rgb, depth, valid, grid, grid_valid, size, psize, label)

    def run(self, samples: Sequence[Prepared], pad_to: int | None = None) -> list[Prediction]:
        """Prepared samples of one :attr:`Prepared.key` -> their predictions, in order. A method that
        batches (``runner.batches``) runs them in one forward, compiled for the batch size; the others
        one by one. ``pad_to``: run a smaller batch padded to this size with copies of its last
        sample (their outputs dropped), so that it reuses the forward compiled for a full batch
        instead of compiling one of its own. ``last_call_compiled`` says whether a forward was compiled."""
        samples = list(samples)
        if not samples:
            return []
        for i, s in enumerate(samples[1:], 1):
            if s.key != samples[0].key:
                raise InputError(f"a batch takes samples of one input and processing size: sample {i} is "
                                 f"{format_size(s.hw)} processed at {format_size(s.size)}, sample 0 is "
                                 f"{format_size(samples[0].hw)} at {format_size(samples[0].size)}")
        known = len(self._compiled)
        try:
            if not self.runner.batches:
                return [self._run_batch([s], 1)[0] for s in samples]
            return self._run_batch(samples + samples[-1:] * max(0, (pad_to or 0) - len(samples)), len(samples))
        finally:
            self.last_call_compiled = len(self._compiled) > known

    def _run_batch(self, batch: list[Prepared], real: int) -> list[Prediction]:
        """One forward over ``batch`` stacked along B -> the predictions of its first ``real`` samples
        (the rest pad it), each warned about under its label."""
        first = batch[0]
        size, psize = first.size, first.padded_size
        if len(batch) > 1:  # prepare checked one
            self._check_input_fits(psize, size, len(batch))
        rgb = resize_and_pad(jnp.asarray(np.stack([s.rgb for s in batch])), size, psize)
        inputs = Inputs(rgb, np.stack([s.grid for s in batch]), np.stack([s.grid_valid for s in batch]),
                        np.stack([s.sparse for s in batch]), np.stack([s.valid for s in batch]), size, psize)
        args = (self.params, *self.runner.arguments(inputs))
        compiled = self._compiled_for(args, size)
        out, rel, degenerate = self.runner.finish(compiled(*args), inputs)
        out, rel, degenerate = np.asarray(out, np.float32), np.asarray(rel, np.float32), np.asarray(degenerate)
        predictions = [Prediction(out[i], rel[i], bool(degenerate[i])) for i in range(real)]
        for prediction, sample in zip(predictions, batch):
            _warn(prediction, sample)
        return predictions

    def initial_noise(self, padded_size: tuple[int, int]) -> jax.Array:
        """A multi-step method's members' x_T ``[1, E, h, w, C]`` for a padded processing size."""
        if not self.runner.multistep:
            raise ValueError(f"{self.method} samples no noise: its single step starts from x_T = 0")
        return self.runner.initial_noise(padded_size)

    def _check_input_fits(self, psize: tuple[int, int], size: tuple[int, int], batch: int = 1) -> None:
        """Refuse a processing size (and batch size) before anything of its size is allocated: its
        first VAE activation alone (``[B, H, W, C0]`` float32, with the input) exceeding free memory
        is a lower bound of what the forward needs. The compiled forward's own check follows."""
        first = self.model.config.vae.block_out_channels[0]
        need = batch * psize[0] * psize[1] * (first + 3) * 4
        free = memory.free_bytes(jax.devices()[0])
        if free is not None and need > free:
            what, advice = (f" for a batch of {batch}", "lower the batch size or the processing resolution") if batch > 1 \
                else ("", "lower the processing resolution")
            raise InputError(f"at processing size {format_size(size)} the forward{what} needs more than "
                             f"{need / 2**30:.1f} GiB (its first activation alone), and {free / 2**30:.1f} GiB are free: "
                             f"{advice} (the default is {DEFAULT_PROCESSING_RESOLUTION})")


def _warn(prediction: Prediction, sample: Prepared) -> None:
    """A sample's warnings about its fit, prefixed by its label where it has one."""
    name = f"{sample.label}: " if sample.label else ""
    if prediction.scale_shift_degenerate:
        log.warning("%sthe prediction is constant over the sparse points: depth set to their mean", name)
    depth = prediction.depth
    negative = int((depth < 0).sum())
    if negative:
        log.warning("%sthe scale and shift fitted to %d sparse point(s) give negative depth at %d pixel(s) (%.1f%%, "
                    "down to %.2f m): the fit extrapolates beyond the points' range; more or better-spread points "
                    "are needed for a metric map there", name, int(sample.valid.sum()), negative,
                    100 * negative / depth.size, float(depth.min()))
