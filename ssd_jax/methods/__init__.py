"""The inference methods, one class each (:class:`Method`), registered by name.

=================  ====================================================================
``ssd``            Marigold-SSD, the paper's method (:mod:`.ssd`)
``e2e-ls``         Marigold-E2E + LS, its single-step baseline (:mod:`.e2e_ls`)
``marigold-ls``    Marigold + LS (:mod:`.marigold_ls`)
``marigold-optim`` Marigold + optim (:mod:`.marigold_optim`)
``marigold-dc``    Marigold-DC (:mod:`.marigold_dc`)
=================  ====================================================================

A new method is one module with a registered :class:`Method` subclass, imported below, and its
tests; the CLIs list ``names()``.
"""

# isort: off
from . import ssd, e2e_ls, marigold_ls, marigold_optim, marigold_dc  # noqa: F401  (registration, listed in this order)
# isort: on
from .base import DEFAULT_STEPS, ENSEMBLINGS, REGISTRY, Inputs, Method, Sampling, differentiates, get, names, register
from .multistep import MultiStep

__all__ = ["DEFAULT_STEPS", "ENSEMBLINGS", "REGISTRY", "Inputs", "Method", "MultiStep", "Sampling", "differentiates",
           "get", "names", "register"]
