"""What the multi-step Marigold methods share: Marigold's DDIM sampling from ``x_T ~ N(0, I)``
(``Sampling``: steps, members, seed), the checkpoint they need (a converted Marigold folder with
its scheduler options and the empty-prompt embedding its UNet was trained with) and the members'
initial noise."""

from __future__ import annotations

import logging

import jax

from .. import marigold
from ..checkpoint import CheckpointError
from ..configs import SAMPLING_OPTIONS
from .base import ENSEMBLINGS, Method

log = logging.getLogger(__name__)


class MultiStep(Method):
    """A Marigold method: DDIM from the members' x_T, decoded by the plain D (``plain_decoder_from``).
    Its host work (the members' noise, Marigold's ensembling) is per sample, so the Pipeline gives it
    one sample at a time (``batches`` False: ``Inputs`` of B = 1)."""

    multistep = True
    plain_decoder_from = "Marigold"
    timestep_spacing: str | None = None  # None: the checkpoint's scheduler's
    ensemblings: tuple[str, ...] = ENSEMBLINGS  # the ways it can combine its members (Sampling.ensembling)

    @classmethod
    def config_problem(cls, config):
        return super().config_problem(config) or cls.prompt_problem(config)

    @classmethod
    def prompt_problem(cls, config) -> str | None:
        """Why the checkpoint's empty-prompt embedding is not the one its Marigold UNet was trained
        with (recorded, and for a Marigold model the 2-token ``do_not_pad`` one), or None. A model of
        unknown kind runs with the embedding it was converted with (with a warning)."""
        again = ("convert the Marigold folder again (python -m convert --src DIR --out CKPT; a Marigold folder gets its "
                 "2-token embedding)")
        if config.prompt_padding is None:
            return (f"it was converted before ssd-jax recorded how the empty prompt was tokenised, and {cls.name} needs "
                    f"the embedding its UNet was trained with (Marigold's: 2 tokens, not padded): {again}")
        if config.model_family == "marigold" and config.prompt_padding != "do_not_pad":
            return (f"it is a Marigold model converted with the {config.prompt_tokens}-token ({config.prompt_padding}) "
                    f"empty-prompt embedding, but Marigold's UNet was trained with the 2-token one (do_not_pad): {again}")
        return None

    @classmethod
    def check_checkpoint(cls, path, params, config, meta):
        if config.variant == "late_fusion" and not set(SAMPLING_OPTIONS) <= set(meta["config"]["scheduler"]):
            raise CheckpointError(
                f"{path} was converted before ssd-jax kept the scheduler's sampling options (timestep_spacing, "
                f"steps_offset, ...), which {cls.name} needs: convert the Marigold folder again")
        super().check_checkpoint(path, params, config, meta)
        if config.model_family is None and config.prompt_padding != "do_not_pad":
            log.warning("%s: %s runs with the checkpoint's %d-token (%s) empty-prompt embedding; convert could not "
                        "tell the folder's kind, and a Marigold v1-0 UNet was trained with the 2-token one "
                        "(convert --prompt-padding do-not-pad)", path, cls.name, config.prompt_tokens, config.prompt_padding)

    def schedule(self) -> marigold.DDIMSchedule:
        """The checkpoint's DDIM schedule for ``sampling.steps`` (with this method's spacing, if it sets one)."""
        return marigold.schedule_for(self.model, self.sampling.steps, self.timestep_spacing)

    def initial_noise(self, padded_size: tuple[int, int]) -> jax.Array:
        """The members' x_T ``[1, E, h, w, C]`` for a padded processing size: ``jax.random.normal`` of the seed."""
        s = self.sampling
        shape = (1, s.ensemble, *marigold.latent_size(self.model, padded_size), self.model.config.vae.latent_channels)
        return jax.random.normal(jax.random.PRNGKey(s.seed), shape)

    def workload(self):
        return f" for {self.sampling.ensemble} ensemble members"

    def memory_advice(self):
        return "lower the processing resolution or --ensemble"

