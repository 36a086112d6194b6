"""The training input pipeline (grain): per-sample load, flip and sparse sampling, batches of
one dataset at a time mixed by weight, background workers, checkpointable iterator state.

A batch: ``rgb`` float32 [B, H, W, 3] in [-1, 1], ``depth`` float32 [B, H, W] metres, ``valid``
bool [B, H, W] (dense GT), ``sparse`` bool [B, H, W] (the GT pixels given as the condition),
``skipped`` int32 [B] (corrupt samples replaced, when ``skip_corrupt``); with ``interpolate``
(the ``frozen_vae_interpolated`` variant) also ``interpolated`` float32 [B, H, W] metres, the
sparse GT pre-completed by the barycentric interpolation (0 outside the points' hull), made here in
the input pipeline (grain's prefetch threads, or its worker processes with ``num_workers``), not on
the training step's path.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import grain
import numpy as np

from ssd_jax.depth.interpolation import barycentric_interpolate
from ssd_jax.synthetic import sample_sparse

from .datasets import DataError

log = logging.getLogger(__name__)
MAX_SKIPS = 16


class LoadAugment(grain.transforms.RandomMap):
    """Index -> loaded, flipped, sparse-sampled sample (deterministic given grain's seed)."""

    def __init__(self, dataset, density: tuple[float, float], hflip: bool, skip_corrupt: bool, interpolate: bool = False):
        self.dataset, self.density, self.hflip, self.skip_corrupt = dataset, density, hflip, skip_corrupt
        self.interpolate = interpolate

    def random_map(self, index: int, rng: np.random.Generator) -> dict:
        skipped = 0
        n = len(self.dataset)
        while True:
            try:
                s = self.dataset.load((index + skipped) % n)
                if s["valid"].sum() < 2:
                    raise DataError(f"{self.dataset.items[(index + skipped) % n][1]} has fewer than 2 valid depth pixels")
                break
            except DataError as e:
                if not self.skip_corrupt or skipped >= MAX_SKIPS:
                    raise
                log.warning("skipping corrupt sample: %s", e)
                skipped += 1
        rgb, depth, valid = s["rgb"], s["depth"], s["valid"]
        if self.hflip and rng.uniform() < 0.5:
            rgb, depth, valid = rgb[:, ::-1], depth[:, ::-1], valid[:, ::-1]
        density = rng.uniform(*self.density)
        depth = np.ascontiguousarray(np.where(valid, depth, 0.0), np.float32)
        sparse = sample_sparse(valid, density, rng)
        out = {"rgb": np.ascontiguousarray(rgb, np.float32) / 127.5 - 1.0, "depth": depth,
               "valid": np.ascontiguousarray(valid), "sparse": sparse, "skipped": np.int32(skipped)}
        if self.interpolate:
            out["interpolated"] = barycentric_interpolate(np.where(sparse, depth, 0.0), sparse)
        return out


def dataset_stream(dataset, batch_size: int, seed: int, density: tuple[float, float], hflip: bool = True,
                   skip_corrupt: bool = False, interpolate: bool = False, share: tuple[int, int] = (0, 1)) -> grain.MapDataset:
    """Infinite shuffled (per epoch) batches of one dataset. ``share`` (process index, count): a
    global batch is ``count`` consecutive batches of ``batch_size`` samples, and this process loads
    only its own, the ``index``-th, so the global batches do not depend on how many processes share them."""
    if len(dataset) == 0:
        raise DataError(f"{dataset.name}: no samples")
    ds = grain.MapDataset.range(len(dataset)).shuffle(seed=seed).repeat()
    ds = ds.random_map(LoadAugment(dataset, density, hflip, skip_corrupt, interpolate), seed=seed + 1)
    index, count = share
    return ds.batch(batch_size, drop_remainder=True)[index::count]


def training_iterator(datasets: Sequence, weights: Sequence[float], batch_size: int, seed: int,
                      density: tuple[float, float], hflip: bool = True, skip_corrupt: bool = False,
                      num_workers: int = 0, interpolate: bool = False, share: tuple[int, int] = (0, 1)):
    """Batches of whole datasets mixed by ``weights`` (e.g. Hypersim 0.9, VKITTI 0.1); an
    iterator with ``get_state()`` / ``set_state()``. ``interpolate``: batches hold ``interpolated``.
    ``share``: (process index, count), this process's ``batch_size`` rows of each global batch of
    ``count x batch_size`` (:func:`dataset_stream`); the state (the number of global batches read)
    is the same on every process and restores under any count."""
    streams = [dataset_stream(d, batch_size, seed + 7 * i, density, hflip, skip_corrupt, interpolate, share)
               for i, d in enumerate(datasets)]
    mixed = streams[0] if len(streams) == 1 else grain.MapDataset.mix(streams, list(weights))
    it = mixed.to_iter_dataset()
    if num_workers > 0:
        it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=num_workers))
    return iter(it)
