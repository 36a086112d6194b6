"""The interface of a model variant and the registry of them by name.

A variant says what its params tree holds (``groups``), what fine-tuning trains (``trained``) and
how the condition C enters the networks (:meth:`Variant.condition_depth`, :meth:`Variant.relative`).
:class:`ssd_jax.model.SSDModel` builds the networks once and asks its variant to compose them.
"""

from __future__ import annotations

from typing import Any, ClassVar

from ..configs import VARIANTS, ConfigError
from ..depth.normalize import normalize_depth

REGISTRY: dict[str, Variant] = {}


class Variant:
    """One way the sparse condition C enters the model. Subclasses set the class attributes and
    :meth:`relative`; :func:`register` makes them known by ``name``."""

    name: ClassVar[str]
    groups: ClassVar[tuple[str, ...]]  # the params tree's top-level groups
    trained: ClassVar[tuple[str, ...]]  # the groups fine-tuning updates; the others are frozen
    pre_completes: ClassVar[bool] = False  # C is the points completed by interpolation, made on the host
    condition_group: ClassVar[str | None] = None  # whose encoder turns C into the UNet's extra latent

    @property
    def frozen(self) -> tuple[str, ...]:
        return tuple(g for g in self.groups if g not in self.trained)

    def condition_depth(self, sparse: Any, valid: Any, dense: Any = None) -> tuple[Any, Any]:
        """The sparse points ``[B, H, W]`` metres on the processing grid (and, where the variant
        pre-completes C, their completion ``dense``) -> C's depth in [-1, 1] and its validity
        ``[B, H, W]``: the points normalised by their own 2nd/98th percentiles."""
        norm, _, _ = normalize_depth(sparse, valid)
        return norm, valid

    def relative(self, model: Any, params: Any, rgb_latent: Any, cond: Any) -> Any:
        """Relative depth ``[B, H, W]`` in [-1, 1] from the scaled RGB latent ``[B, h, w, 4]`` and the
        condition image ``[B, H, W, 3|4]`` (``model.condition``), by ``model``'s networks."""
        raise NotImplementedError

    def __str__(self) -> str:
        return self.name


def register(cls: type[Variant]) -> type[Variant]:
    """Class decorator: make ``cls`` known by its ``name`` (one of ``ssd_jax.configs.VARIANTS``)."""
    if cls.name not in VARIANTS:
        raise ConfigError(f"variant {cls.name!r} is not one of ssd_jax.configs.VARIANTS; add its name there")
    if cls.name in REGISTRY:
        raise ValueError(f"variant {cls.name!r} is registered twice")
    REGISTRY[cls.name] = cls()
    return cls


def get(name: str) -> Variant:
    """The registered variant ``name``; ``ConfigError`` naming the known ones."""
    if name not in REGISTRY:
        raise ConfigError(f"variant {name!r} is unknown (one of {', '.join(v for v in VARIANTS if v in REGISTRY)})")
    return REGISTRY[name]


def check_variant(variant: str) -> str:
    return get(variant).name


def groups(variant: str) -> tuple[str, ...]:
    """The top-level groups of a ``variant`` model's params tree."""
    return get(variant).groups


def trained_groups(variant: str) -> tuple[str, ...]:
    """The groups fine-tuning updates; the others are frozen (no gradient, no optimizer state)."""
    return get(variant).trained


def frozen_groups(variant: str) -> tuple[str, ...]:
    return get(variant).frozen


def condition_encoder_group(variant: str) -> str:
    """The group whose encoder turns an early variant's C into the UNet's extra latent."""
    group = get(variant).condition_group
    if group is None:
        raise ValueError(f"the {variant} model has no condition latent: D_C takes C")
    return group
