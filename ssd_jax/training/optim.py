"""Marigold's learning-rate schedule and the AdamW optimizer over two labelled param groups."""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp
import optax

# Trainable groups are labelled by their top-level name (ssd_jax.variants.trained_groups); frozen
# ones (E, the text embedding, an early variant's D) are not in the trainable tree at all (no
# gradient, no optimizer state).


def iter_exponential(peak: float, total_steps: int, final_ratio: float = 0.01, warmup_steps: int = 100) -> optax.Schedule:
    """Marigold's ``IterExponential`` times ``peak``: linear warm-up from 0 over ``warmup_steps``,
    then ``exp((n - warmup) / (total - warmup) * ln(final_ratio))``, ``final_ratio`` from ``total``
    on. ``n`` is the number of optimizer updates already applied (as torch's LambdaLR)."""
    effective = total_steps - warmup_steps
    log_ratio = jnp.log(final_ratio)

    def schedule(n):
        n = jnp.asarray(n, jnp.float32)
        warm = n / max(warmup_steps, 1)
        decay = jnp.exp((n - warmup_steps) / max(effective, 1) * log_ratio)
        alpha = jnp.where((warmup_steps > 0) & (n < warmup_steps), warm,
                          jnp.where(n >= total_steps, final_ratio, decay))
        return peak * alpha

    return schedule


def clip_by_global_norm(max_norm: float, eps: float = 1e-6) -> optax.GradientTransformation:
    """All gradients times ``min(1, max_norm / (norm + eps))``, ``norm`` their global L2 norm: the
    rule of torch's ``clip_grad_norm_``. ``optax.clip_by_global_norm`` divides every leaf by the
    norm, a division that XLA does not duplicate into its two consumers (the Adam moment updates),
    so every clipped gradient is written to memory (half again as many temporaries for the full model's
    step). One scalar factor multiplies here, and the multiply fuses into both updates. Opt-in
    (``grad_clip_fused``), as the demo's tiny model trains slower with it on CPU (figures:
    ``docs/performance.md``)."""

    def update(updates, state, params=None):
        del params
        factor = jnp.minimum(1.0, max_norm / (optax.global_norm(updates) + eps))
        return jax.tree_util.tree_map(lambda g: g * factor.astype(g.dtype), updates), state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update)


def param_labels(trainable: Mapping) -> dict:
    """Label every leaf by its top-level group."""
    return {group: jax.tree_util.tree_map(lambda _: group, sub) for group, sub in trainable.items()}


def peak_lrs(cfg) -> dict[str, float]:
    """Each trained group of ``cfg.variant`` -> its peak learning rate: the condition branch (D_C, or
    the conditional encoder) ``lr_decoder``; the UNet ``lr_unet`` beside it, or ``lr_unet_alone``
    where it trains alone (the frozen-VAE variants; the paper: 3e-5)."""
    from ..variants import trained_groups

    groups = trained_groups(getattr(cfg, "variant", "late_fusion"))
    return {g: (cfg.lr_decoder if g != "unet" else cfg.lr_unet if len(groups) > 1 else cfg.lr_unet_alone) for g in groups}


def make_optimizer(cfg) -> optax.GradientTransformation:
    """clip(global norm) -> per-group AdamW with its own schedule (:func:`peak_lrs`), wrapped in
    MultiSteps for accumulation. ``cfg.grad_clip_fused`` (default off) clips with
    ``clip_by_global_norm`` instead of optax's."""
    def adamw(peak):
        return optax.adamw(iter_exponential(peak, cfg.steps, cfg.final_lr_ratio, cfg.warmup_steps),
                           b1=cfg.adam_b1, b2=cfg.adam_b2, eps=cfg.adam_eps, weight_decay=cfg.weight_decay)

    tx = optax.chain(
        (clip_by_global_norm if getattr(cfg, "grad_clip_fused", False) else optax.clip_by_global_norm)(cfg.grad_clip),
        optax.multi_transform({g: adamw(lr) for g, lr in peak_lrs(cfg).items()}, param_labels),
    )
    if cfg.accumulation > 1:
        tx = optax.MultiSteps(tx, every_k_schedule=cfg.accumulation)
    return tx


def current_lrs(cfg, step) -> dict[str, float]:
    """The learning rates at optimizer step ``step``: ``lr_unet``, and ``lr_decoder`` for the condition
    branch (D_C or the conditional encoder) where one trains."""
    return {("lr_unet" if g == "unet" else "lr_decoder"):
            float(iter_exponential(lr, cfg.steps, cfg.final_lr_ratio, cfg.warmup_steps)(step))
            for g, lr in peak_lrs(cfg).items()}
