"""``ssd``: Marigold-SSD, the paper's method. One step of the UNet, C through the model's variant
(D_C for the paper's late fusion), then the least-squares fit to the points."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..depth.interpolation import interpolate_batch
from .base import Method, register


@register
class SSD(Method):
    name = "ssd"
    title = "Marigold-SSD"
    summary = "Marigold-SSD: one step, the sparse condition through the model's variant, least squares"
    batches = True

    @classmethod
    def config_problem(cls, config):
        return None  # every variant runs as ssd

    def build(self):
        model = self.model

        def forward(params, rgb, sparse_proc, valid_proc, sparse, valid, dense_proc=None, crop=None):
            return model.predict(params, rgb, sparse_proc, valid_proc, sparse, valid, crop, dense_proc)

        return [jax.jit(forward, static_argnames=("crop",))]

    def arguments(self, inputs):
        args = (inputs.rgb, jnp.asarray(inputs.grid), jnp.asarray(inputs.grid_valid), jnp.asarray(inputs.sparse),
                jnp.asarray(inputs.valid))
        if self.model.variant.pre_completes:  # C completed on the host by the barycentric interpolation
            args += (jnp.asarray(interpolate_batch(inputs.grid, inputs.grid_valid, inputs.size)),)
        return args
