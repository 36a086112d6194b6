"""``marigold-dc``: Marigold-DC's guided sampling (its authors' ``marigold_dc.py``) on a converted
Marigold checkpoint: at each DDIM step the latent and an affine scale and shift are optimised
against the points (:func:`ssd_jax.marigold.predict_dc`); members combined by the median of their
metric maps. It back-propagates at inference."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from .. import marigold
from ..runtime.errors import InputError
from .base import register
from .multistep import MultiStep


@register
class MarigoldDC(MultiStep):
    name = "marigold-dc"
    title = "Marigold-DC"
    summary = "Marigold-DC: DDIM steps guided by the points (latent, scale and shift optimised at each)"
    differentiates = True
    timestep_spacing = "trailing"  # DDIMScheduler.from_config(..., timestep_spacing="trailing") in its code
    ensemblings = ("points",)  # the median of the members' metric maps

    @classmethod
    def settings(cls, sampling):
        if sampling.ensembling == "marigold":
            raise InputError("ensembling marigold (members aligned to each other) is for marigold-ls/-optim; "
                             "marigold-dc combines its members by the median of their metric maps (points)")
        return dataclasses.replace(sampling, ensembling="points")

    def build(self):
        """D's activations kept for its backward where they fit, else recomputed (``remat``)."""
        model, schedule = self.model, self.schedule()
        return [jax.jit(lambda params, rgb, noise, sparse, valid, crop=None, remat=remat: marigold.predict_dc(
            model, params, rgb, noise, sparse, valid, schedule, crop, remat=remat), static_argnames=("crop",))
            for remat in (False, True)]

    def arguments(self, inputs):
        return inputs.rgb, self.initial_noise(inputs.padded_size), jnp.asarray(inputs.sparse), jnp.asarray(inputs.valid)

    def finish(self, outputs, inputs):
        depth, rel, degenerate = outputs
        return depth, marigold.to_input_size(rel[:, 0], inputs.hw), degenerate  # the first member's relative depth
