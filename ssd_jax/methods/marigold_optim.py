"""``marigold-optim``: Marigold + optim (Marigold-DC's Sec. 4.3: "a L1 + L2 optimization for scale
and shift"): Marigold + LS with the least squares replaced by :func:`ssd_jax.marigold.fit_optim`."""

from __future__ import annotations

from .base import register
from .marigold_ls import MarigoldLS


@register
class MarigoldOptim(MarigoldLS):
    name = "marigold-optim"
    title = "Marigold + optim"
    summary = "Marigold + optim: Marigold + LS with scale and shift fitted by Adam on the L1 + L2 loss"
    fit = "optim"
