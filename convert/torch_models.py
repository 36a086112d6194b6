"""torch side: build diffusers reference models with random weights, and run them NHWC in/out."""

from __future__ import annotations

from typing import Mapping

import numpy as np
import torch


def build_diffusers_model(config: Mapping, seed: int = 0, perturb_norms: bool = True) -> torch.nn.Module:
    """A diffusers ``AutoencoderKL`` / ``UNet2DConditionModel`` with random weights, in eval mode.

    Default torch init already gives random non-symmetric conv/linear weights; with
    ``perturb_norms`` the 1-D params (norm scales, biases) are perturbed too, so a swapped
    scale/bias or an untransposed square matrix cannot go unnoticed.
    """
    import diffusers

    cls = getattr(diffusers, config["_class_name"])
    torch.manual_seed(seed)
    model = cls.from_config({k: v for k, v in config.items() if k != "_class_name"})
    if perturb_norms:
        randomize_vectors_(model, seed)
    return model.eval()


def randomize_vectors_(module: torch.nn.Module, seed: int = 0, scale: float = 0.1) -> torch.nn.Module:
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for p in module.parameters():
            if p.ndim == 1:
                p.add_(scale * torch.randn(p.shape, generator=g))
    return module


def to_nchw(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(np.moveaxis(np.asarray(x, np.float32), -1, 1)))


def to_nhwc(x: torch.Tensor) -> np.ndarray:
    return x.detach().float().permute(0, 2, 3, 1).numpy()


def state_dict_numpy(module: torch.nn.Module) -> dict[str, np.ndarray]:
    """Copies (``Tensor.numpy()`` shares memory: an in-place torch update would change them)."""
    return {k: v.detach().cpu().float().numpy().copy() for k, v in module.state_dict().items()}
