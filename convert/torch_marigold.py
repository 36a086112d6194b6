"""torch reference of Marigold + LS: diffusers' UNet, VAE and DDIMScheduler, torch.linalg.lstsq.

Written from the algorithm (Marigold's DDIM sampling from a given x_T, the plain decoder, a
least-squares fit per member, the pixel-wise median), independent of the JAX code, for parity
tests and timing. Inputs NCHW; ``rgb`` in [-1, 1]; ``sparse`` metres with 0 = missing.
"""

from __future__ import annotations

import torch


def lstsq_fit(rel: torch.Tensor, sparse: torch.Tensor) -> torch.Tensor:
    """``[H, W]`` relative depth -> ``a * rel + b`` fitted to ``sparse``'s valid points (float64 solve)."""
    m = sparse > 0
    a = torch.stack([rel[m], torch.ones_like(rel[m])], dim=1)
    sol = torch.linalg.lstsq(a.double(), sparse[m].double()[:, None]).solution[:, 0]
    return (sol[0] * rel + sol[1]).float()


class TorchMarigoldLS(torch.nn.Module):
    def __init__(self, vae, unet, text_embedding: torch.Tensor, scheduler):
        """``scheduler``: a diffusers ``DDIMScheduler`` (its config decides spacing, offset, clipping)."""
        super().__init__()
        self.vae, self.unet, self.scheduler = vae, unet, scheduler
        self.register_buffer("text_embedding", text_embedding.reshape(1, *text_embedding.shape[-2:]).float())
        self.scaling = vae.config.scaling_factor

    def sample(self, rgb: torch.Tensor, noise: torch.Tensor, steps: int) -> torch.Tensor:
        """``[1, 3, H, W]`` image, ``[E, 4, h, w]`` x_T -> the final scaled depth latents ``[E, 4, h, w]``."""
        latent = self.vae.encode(rgb).latent_dist.mean * self.scaling
        latent = latent.expand(noise.shape[0], -1, -1, -1)
        emb = self.text_embedding.expand(noise.shape[0], -1, -1)
        self.scheduler.set_timesteps(steps)
        x = noise
        for t in self.scheduler.timesteps:
            v = self.unet(torch.cat([latent, x], dim=1), t, emb).sample
            x = self.scheduler.step(v, t, x).prev_sample
        return x

    def relative_depth(self, latent: torch.Tensor) -> torch.Tensor:
        img = self.vae.decode(latent / self.scaling).sample
        return img.mean(dim=1).clamp(-1, 1)

    def forward(self, rgb: torch.Tensor, sparse: torch.Tensor, noise: torch.Tensor, steps: int) -> torch.Tensor:
        """Metric depth ``[H, W]`` of one image (``rgb [1, 3, H, W]``, ``sparse [H, W]``) at its own
        resolution: each member fitted by lstsq, then the pixel-wise median (``torch.median``)."""
        rel = self.relative_depth(self.sample(rgb, noise, steps))
        members = torch.stack([lstsq_fit(r, sparse) for r in rel])
        return members.median(dim=0).values
