"""torch reference of one Marigold-SSD training step (for the step-parity test and the timing benchmark)."""

from __future__ import annotations

import torch

from .torch_pipeline import TorchSSD


def torch_loss(ref: TorchSSD, batch) -> torch.Tensor:
    """The loss of ``ssd_jax.training.step.loss_fn`` written with torch ops (GT-percentile normalisation,
    L1 on valid GT). ``batch``: numpy ``rgb [B, H, W, 3]`` in [-1, 1], ``depth [B, H, W]`` metres,
    ``valid`` / ``sparse [B, H, W]`` bool. E runs without gradient (frozen)."""
    depth, valid = torch.from_numpy(batch["depth"]), torch.from_numpy(batch["valid"])
    sparse = torch.from_numpy(batch["sparse"]) & valid
    target = torch.zeros_like(depth)
    cond_c = torch.zeros_like(depth)
    for i in range(depth.shape[0]):
        v = depth[i][valid[i]]
        lo, hi = torch.quantile(v, 0.02), torch.quantile(v, 0.98)
        n = (2 * (depth[i] - lo) / torch.clamp(hi - lo, min=1e-6) - 1).clamp(-1, 1)
        target[i] = torch.where(valid[i], n, 0.0)
        cond_c[i] = torch.where(sparse[i], n, 0.0)
    cond = ref.condition(cond_c, sparse)
    rgb = torch.from_numpy(batch["rgb"]).permute(0, 3, 1, 2)
    with torch.no_grad():
        latent = ref.vae.encode(rgb).latent_dist.mean * ref.scaling
    x_t = torch.zeros_like(latent)
    emb = ref.text_embedding.expand(rgb.shape[0], -1, -1)
    t = torch.full((rgb.shape[0],), 999, dtype=torch.long)
    v = ref.unet(torch.cat([latent, x_t], 1), t, emb).sample
    x0 = ref.alpha_bar ** 0.5 * x_t - (1 - ref.alpha_bar) ** 0.5 * v
    pred = ref.decoder(x0 / ref.scaling, cond).mean(1).clamp(-1, 1)
    vf = valid.float()
    return (torch.abs(pred - target) * vf).sum() / vf.sum()


def torch_optimizer(ref: TorchSSD, lr_decoder: float = 3e-5, lr_unet: float = 3e-6, betas=(0.9, 0.999),
                    eps: float = 1e-8, weight_decay: float = 1e-2) -> torch.optim.AdamW:
    """AdamW with the paper's two groups (D_C, UNet); E is frozen (``requires_grad=False``)."""
    for p in ref.vae.parameters():
        p.requires_grad_(False)
    return torch.optim.AdamW([{"params": list(ref.decoder.parameters()), "lr": lr_decoder},
                              {"params": list(ref.unet.parameters()), "lr": lr_unet}],
                             betas=betas, eps=eps, weight_decay=weight_decay)


def torch_train_step(ref: TorchSSD, opt: torch.optim.Optimizer, batch, grad_clip: float = 1.0) -> float:
    """Forward, backward, global-norm clip and one AdamW update (accumulation 1); returns the loss."""
    opt.zero_grad(set_to_none=True)
    loss = torch_loss(ref, batch)
    loss.backward()
    torch.nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], grad_clip)
    opt.step()
    return float(loss.detach())
