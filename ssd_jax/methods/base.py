"""The interface of an inference method, the settings of the multi-step ones and the registry.

A method turns a batch of prepared samples of one size (:class:`Inputs`: the images on the
processing grid, the sparse points on that grid and at the input size) into metric depth. It owns its jitted forward(s), the
arguments it takes from the sample, the host work after them, and what it needs of a checkpoint.
``ssd_jax.pipeline.Pipeline`` does the shared preparation (resize, pad, points to the grid), picks
the forward that fits in memory and delegates the rest; a method that does not batch
(``batches = False``) gets one sample at a time, B = 1.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, ClassVar

import jax
import numpy as np

from ..checkpoint import CheckpointError, plain_decoder
from ..configs import SSDConfig
from ..runtime.errors import InputError
from ..variants import LATE_FUSION

DEFAULT_STEPS = 50  # the paper's Sec. 3: "DDIM sampler for 50 denoising steps"
ENSEMBLINGS = ("marigold", "points")  # members aligned to each other, then one fit; or each fitted, then the median

REGISTRY: dict[str, type[Method]] = {}


@dataclasses.dataclass(frozen=True)
class Sampling:
    """Multi-step settings (``marigold-ls``, ``marigold-optim``, ``marigold-dc``): DDIM steps,
    ensemble members, the seed of their x_T, and how members are combined (``ensembling``:
    ``"marigold"``, aligned to each other and then fitted once, Marigold's and the default of
    ``marigold-ls``/``-optim``; ``"points"``, each fitted to the points and then their median,
    Marigold-DC's own and its only one; None: the method's default)."""

    steps: int = DEFAULT_STEPS
    ensemble: int = 1
    seed: int = 2024  # Marigold-DC's default
    ensembling: str | None = None

    def __post_init__(self):
        for name, low, high in (("steps", 1, 100_000), ("ensemble", 1, 10_000), ("seed", 0, 2**32 - 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not low <= value <= high:
                raise InputError(f"{name} must be an integer in [{low}, {high}], got {value!r}")
        if self.ensembling is not None and self.ensembling not in ENSEMBLINGS:
            raise InputError(f"ensembling must be one of {', '.join(ENSEMBLINGS)}, got {self.ensembling!r}")

    def for_method(self, method: str) -> Sampling:
        """These settings as the method ``method`` runs them (its own ensembling filled in)."""
        return get(method).settings(self)


@dataclasses.dataclass(frozen=True)
class Inputs:
    """A batch of B samples of one input and processing size as the Pipeline prepares it for a method."""

    rgb: jax.Array  # [B, Hp, Wp, 3] in [-1, 1]: the processing grid, padded to the VAE's factor
    grid: np.ndarray  # [B, Hp, Wp] metres: the points moved onto the processing grid, 0 elsewhere
    grid_valid: np.ndarray  # [B, Hp, Wp] bool
    sparse: np.ndarray  # [B, H, W] metres, 0 where missing: the points at the input size (the fit is there)
    valid: np.ndarray  # [B, H, W] bool
    size: tuple[int, int]  # the processing size (H', W'), before padding
    padded_size: tuple[int, int]  # (Hp, Wp)

    @property
    def hw(self) -> tuple[int, int]:
        return tuple(self.sparse.shape[1:])

    @property
    def batch(self) -> int:
        return self.sparse.shape[0]


Output = tuple[Any, Any, Any]  # depth [B, H, W] metres, relative [B, H, W] in [-1, 1], degenerate [B] bool


class Method:
    """One inference method on an ``ssd_jax.model.SSDModel``. Subclasses set the class attributes,
    :meth:`build` and :meth:`arguments`, and :func:`register` makes them known by ``name``."""

    name: ClassVar[str]
    title: ClassVar[str]  # a short display name, e.g. in eval.run's run names ("Marigold-SSD")
    summary: ClassVar[str]  # one line for --help and the docs
    differentiates: ClassVar[bool] = False  # back-propagates at inference (CPU processes keep XLA's flags)
    multistep: ClassVar[bool] = False  # takes Sampling settings
    batches: ClassVar[bool] = False  # runs a batch of B samples in one forward; False: the Pipeline gives it B = 1
    plain_decoder_from: ClassVar[str | None] = None  # runs D itself: needs a fresh conversion of this model

    def __init__(self, model: Any, sampling: Sampling | None = None):
        self.model = model
        self.sampling = self.settings(sampling or Sampling())
        self.forwards = self.build()

    @classmethod
    def settings(cls, sampling: Sampling) -> Sampling:
        """``sampling`` as this method runs it; ``InputError`` for settings it refuses."""
        return sampling

    @classmethod
    def config_problem(cls, config: SSDConfig) -> str | None:
        """Why this method cannot run a model of ``config``, or None. Only ``ssd`` runs the
        early-fusion ablation variants; the others run a converted Marigold(-E2E) model."""
        if config.variant != LATE_FUSION:
            return (f"it is a {config.variant} model (an early-fusion ablation variant), which runs as ssd; "
                    f"{cls.name} runs from a converted Marigold(-E2E) checkpoint")
        return None

    @classmethod
    def check_checkpoint(cls, path: str | Path, params: Mapping, config: SSDConfig, meta: Mapping) -> None:
        """Raise ``CheckpointError`` if the checkpoint at ``path`` (its params, config and meta) cannot
        run this method; log a warning where it runs with a caveat."""
        problem = cls.config_problem(config)
        if problem:
            raise CheckpointError(f"{path}: {problem}")
        if cls.plain_decoder_from and not plain_decoder(meta, params):
            raise CheckpointError(
                f"{path} is a fine-tuned Marigold-SSD checkpoint: it has no plain VAE decoder, so {cls.name} cannot "
                f"run from it; convert the {cls.plain_decoder_from} folder itself (python -m convert --src DIR --out CKPT)")

    def build(self) -> list[Callable]:
        """The jitted forwards, fastest first, each ``f(params, *self.arguments(inputs), crop=size)``;
        the Pipeline runs the first whose compiled form fits in free memory."""
        raise NotImplementedError

    def arguments(self, inputs: Inputs) -> tuple:
        """The forward's arguments after ``params``, from the prepared batch."""
        raise NotImplementedError

    def finish(self, outputs: Any, inputs: Inputs) -> Output:
        """The forward's outputs -> ``(depth, relative, degenerate)`` at the input size (host work
        between or after jitted parts goes here)."""
        return outputs

    def workload(self) -> str:
        """What the forward holds beyond one image, for an out-of-memory message ("" or " for ...")."""
        return ""

    def memory_advice(self) -> str:
        return "lower the processing resolution"


def register(cls: type[Method]) -> type[Method]:
    """Class decorator: make ``cls`` known by its ``name``."""
    if cls.name in REGISTRY:
        raise ValueError(f"method {cls.name!r} is registered twice")
    REGISTRY[cls.name] = cls
    return cls


def get(name: str) -> type[Method]:
    """The registered method ``name``; ``ValueError`` naming the known ones."""
    if name not in REGISTRY:
        raise ValueError(f"method must be one of {', '.join(REGISTRY)}, got {name!r}")
    return REGISTRY[name]


def names() -> tuple[str, ...]:
    return tuple(REGISTRY)


def differentiates(name: str) -> bool:
    """Whether the method ``name`` back-propagates at inference (an unknown name: False, the CLI refuses it)."""
    return name in REGISTRY and REGISTRY[name].differentiates
