"""``e2e-ls``: the paper's single-step baseline (Table 2, Marigold-E2E + LS). The plain VAE decoder
D without the condition, then the same least-squares fit; from a freshly converted Marigold-E2E
checkpoint, whose D_C decoder is still D."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..model import fit_relative
from .base import Method, register


@register
class E2ELS(Method):
    name = "e2e-ls"
    title = "Marigold-E2E + LS"
    summary = "Marigold-E2E + LS: one step, the plain VAE decoder without the condition, least squares"
    plain_decoder_from = "Marigold-E2E"
    batches = True

    def build(self):
        model = self.model

        def forward(params, rgb, sparse, valid, crop=None):
            return fit_relative(model.relative_plain(params, rgb), sparse, valid, crop)

        return [jax.jit(forward, static_argnames=("crop",))]

    def arguments(self, inputs):
        return inputs.rgb, jnp.asarray(inputs.sparse), jnp.asarray(inputs.valid)
