"""What ``eval.run`` can evaluate: ``method(rgb [H, W, 3] uint8, sparse [H, W] metres) -> [H, W] metres``.

A method whose ``batches`` is true also runs images of one size together: ``prepare`` each (a bad
one raises ``ValueError``), then ``run`` the prepared ones in one forward."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ssd_jax.depth.interpolation import barycentric_interpolate


class Interpolation:
    """Barycentric interpolation inside the Delaunay triangulation of the points, 0 outside the hull."""

    batches = False

    def __call__(self, rgb: np.ndarray, sparse: np.ndarray) -> np.ndarray:
        return barycentric_interpolate(sparse, strict=True)  # degenerate: not evaluated, as SSD's too-few-points


class SSD:
    """Marigold-SSD from an inference checkpoint (``python -m convert`` or ``train.run``'s export);
    ``method="e2e-ls"``: its single-step baseline, the plain VAE decoder + least squares (a freshly
    converted Marigold-E2E checkpoint only); ``method="marigold-ls"`` / ``"marigold-optim"`` /
    ``"marigold-dc"``: Marigold + LS / + optim / Marigold-DC with
    ``sampling = (steps, ensemble, seed[, ensembling])``. ``processing_hw``: an explicit (H, W) processing size."""

    def __init__(self, checkpoint: str | Path, dtype: str = "float32", processing_resolution: int = 768,
                 processing_hw: tuple[int, int] | None = None, method: str = "ssd",
                 sampling: tuple | None = None):
        from ssd_jax.pipeline import Pipeline, Sampling
        from ssd_jax.runtime import compile_cache

        compile_cache.enable()
        self.pipeline = Pipeline.from_checkpoint(checkpoint, dtype=dtype, processing_resolution=processing_resolution,
                                                 method=method, sampling=Sampling(*sampling) if sampling else None)
        self.processing_hw = processing_hw

    def __call__(self, rgb: np.ndarray, sparse: np.ndarray) -> np.ndarray:
        return self.pipeline(rgb, sparse, processing_hw=self.processing_hw)

    @property
    def batches(self) -> bool:
        """Whether its forward runs a batch at once (``ssd``, ``e2e-ls``); the others run one by one."""
        return self.pipeline.runner.batches

    def prepare(self, rgb: np.ndarray, sparse: np.ndarray, label: str | None = None):
        """One image's host work (``ssd_jax.pipeline.Prepared``); ``InputError`` for a bad one."""
        return self.pipeline.prepare(rgb, sparse, processing_hw=self.processing_hw, label=label)

    def run(self, prepared: list, pad_to: int | None = None) -> list[np.ndarray]:
        """Prepared images of one size -> their depths ``[H, W]`` metres, in one forward
        (``pad_to``: padded to that batch size, to reuse its compiled forward)."""
        return [p.depth for p in self.pipeline.run(prepared, pad_to)]
