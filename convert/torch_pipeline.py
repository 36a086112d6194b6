"""torch reference of the Marigold-SSD single step (diffusers UNet + VAE, torch D_C, lstsq).

Independent of the JAX code: the same maths written with torch ops, for parity tests and the
timing benchmark. Inputs NCHW; ``rgb`` in [-1, 1]; ``sparse`` metres with 0 = missing.
"""

from __future__ import annotations

import torch

from .torch_conditional_decoder import TorchConditionalDecoder


class TorchSSD(torch.nn.Module):
    def __init__(self, vae, unet, decoder: TorchConditionalDecoder, text_embedding: torch.Tensor,
                 alpha_bar: float, timestep: int = 999):
        super().__init__()
        self.vae, self.unet, self.decoder = vae, unet, decoder
        self.register_buffer("text_embedding", text_embedding.reshape(1, *text_embedding.shape[-2:]).float())
        self.alpha_bar, self.timestep = float(alpha_bar), timestep
        self.scaling = vae.config.scaling_factor

    @staticmethod
    def normalise(sparse: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """2nd/98th percentiles of each sample's valid points to -1/1, clipped, 0 where missing."""
        out = torch.zeros_like(sparse)
        for i in range(sparse.shape[0]):
            v = sparse[i][valid[i]]
            lo, hi = torch.quantile(v, 0.02), torch.quantile(v, 0.98)
            n = 2 * (sparse[i] - lo) / torch.clamp(hi - lo, min=1e-6) - 1
            out[i] = torch.where(valid[i], n.clamp(-1, 1), torch.zeros_like(n))
        return out

    def condition(self, c: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """``[B, H, W]`` normalised C (0 where missing) -> D_C's ``[B, 3, H, W]`` (or 4 with the mask)."""
        return torch.stack([c, c, c, valid.float()] if self.decoder.condition_channels == 4 else [c, c, c], dim=1)

    def relative_depth(self, rgb: torch.Tensor, sparse: torch.Tensor) -> torch.Tensor:
        valid = sparse > 0
        cond = self.condition(self.normalise(sparse, valid), valid)
        latent = self.vae.encode(rgb).latent_dist.mean * self.scaling
        x_t = torch.zeros_like(latent)
        emb = self.text_embedding.expand(rgb.shape[0], -1, -1)
        t = torch.full((rgb.shape[0],), self.timestep, dtype=torch.long)
        v = self.unet(torch.cat([latent, x_t], dim=1), t, emb).sample
        x0 = self.alpha_bar ** 0.5 * x_t - (1 - self.alpha_bar) ** 0.5 * v
        img = self.decoder(x0 / self.scaling, cond)
        return img.mean(dim=1).clamp(-1, 1)

    def forward(self, rgb: torch.Tensor, sparse: torch.Tensor) -> torch.Tensor:
        """Metric depth ``[B, H, W]``: relative depth fitted to the sparse points by lstsq."""
        rel = self.relative_depth(rgb, sparse)
        out = torch.empty_like(rel)
        for i in range(rel.shape[0]):
            m = sparse[i] > 0
            a = torch.stack([rel[i][m], torch.ones_like(rel[i][m])], dim=1)
            sol = torch.linalg.lstsq(a.double(), sparse[i][m].double()[:, None]).solution[:, 0]
            out[i] = (sol[0] * rel[i] + sol[1]).float()
        return out
