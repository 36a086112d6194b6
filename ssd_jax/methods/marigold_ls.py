"""``marigold-ls``: Marigold + LS (Marigold-DC's Sec. 4.3, the paper's Table 2 row): Marigold's
multi-step sampling, the members ensembled, then least squares to the points.

``ensembling="marigold"`` (the default): the members aligned to each other with no points, on the
host (``ssd_jax.depth.ensemble``), between two jitted parts, and the ensembled map fitted once.
``"points"``, or one member: each member fitted to the points and their median, in one forward.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .. import marigold
from ..depth.ensemble import ensemble_marigold
from .base import register
from .multistep import MultiStep


@register
class MarigoldLS(MultiStep):
    name = "marigold-ls"
    title = "Marigold + LS"
    summary = "Marigold + LS: Marigold's DDIM sampling, the members ensembled, then least squares"
    fit = "ls"  # ssd_jax.marigold.fit_to_points

    @classmethod
    def settings(cls, sampling):
        return dataclasses.replace(sampling, ensembling=sampling.ensembling or "marigold")

    @property
    def aligns_members(self) -> bool:
        """Marigold's ensembling of several members: aligned to each other on the host, then one fit."""
        return self.sampling.ensembling == "marigold" and self.sampling.ensemble > 1

    def build(self):
        model, schedule, fit = self.model, self.schedule(), self.fit
        if self.aligns_members:
            self._fit = jax.jit(lambda unit, sparse, valid: marigold.fit_to_points(unit, sparse, valid, fit))
            return [jax.jit(lambda params, rgb, noise, crop=None: marigold.sample_relative(
                model, params, rgb, noise, schedule, crop), static_argnames=("crop",))]
        return [jax.jit(lambda params, rgb, noise, sparse, valid, crop=None: marigold.predict_ls(
            model, params, rgb, noise, sparse, valid, schedule, crop, fit), static_argnames=("crop",))]

    def arguments(self, inputs):
        noise = self.initial_noise(inputs.padded_size)
        if self.aligns_members:
            return inputs.rgb, noise
        return inputs.rgb, noise, jnp.asarray(inputs.sparse), jnp.asarray(inputs.valid)

    def finish(self, outputs, inputs):
        if not self.aligns_members:
            depth, rel, degenerate = outputs
            return depth, marigold.to_input_size(rel[:, 0], inputs.hw), degenerate  # the first member's relative depth
        members = np.asarray(outputs, np.float32)[0]  # [E, H', W'] in [-1, 1] of the batch's one sample
        unit = ensemble_marigold((members + 1.0) / 2.0)
        depth, degenerate = self._fit(jnp.asarray(unit[None]), jnp.asarray(inputs.sparse), jnp.asarray(inputs.valid))
        return depth, marigold.to_input_size(unit[None] * 2.0 - 1.0, inputs.hw), degenerate
