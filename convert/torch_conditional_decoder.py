"""torch reference of the conditional decoder D_C, built from diffusers' blocks (NCHW).

Same architecture and parameter names as ``ssd_jax.models.conditional_decoder`` (see its docstring for
the design), so a D_C trained in either framework moves to the other with ``convert.weights``.
On disk (``conditional_decoder/`` of a pipeline folder): ``config.json`` ({"_class_name":
"ConditionalDecoder", "vae": <AutoencoderKL config>, "condition_channels": 3 or 4}) and
``diffusion_pytorch_model.safetensors``. ``condition_channels`` 3 is the paper's condition (C
replicated), 4 adds the validity mask; a config without the key is 4 (written before the
3-channel condition).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping

import torch
from diffusers.models.autoencoders.vae import Decoder
from diffusers.models.downsampling import Downsample2D
from diffusers.models.unets.unet_2d_blocks import DownEncoderBlock2D, UNetMidBlock2D
from safetensors.torch import load_file, save_file
from torch import nn

CLASS_NAME = "ConditionalDecoder"
LEGACY_CONDITION_CHANNELS = 4  # config.json files written before the key existed


class TorchConditionEncoder(nn.Module):
    """F: ``[B, condition_channels, H, W]`` -> feature maps by fusion level 0..n_blocks."""

    def __init__(self, vae_config: Mapping, condition_channels: int = 3):
        super().__init__()
        widths = list(vae_config["block_out_channels"])
        groups = vae_config.get("norm_num_groups", 32)
        layers = vae_config.get("layers_per_block", 1)
        self.conv_in = nn.Conv2d(condition_channels, widths[0], 3, padding=1)
        self.down_blocks = nn.ModuleList()
        prev = widths[0]
        for i, w in enumerate(widths):
            block = DownEncoderBlock2D(in_channels=prev, out_channels=w, num_layers=layers, resnet_eps=1e-6,
                                       resnet_groups=groups, add_downsample=False)
            if i >= 1:  # the downsampler, moved to the end of block i (after its feature is taken)
                block.downsamplers = nn.ModuleList([Downsample2D(w, use_conv=True, out_channels=w, padding=0, name="op")])
            self.down_blocks.append(block)
            prev = w
        self.mid_block = UNetMidBlock2D(in_channels=widths[-1], resnet_eps=1e-6, resnet_act_fn="silu",
                                        output_scale_factor=1, resnet_time_scale_shift="default",
                                        attention_head_dim=widths[-1], resnet_groups=groups, temb_channels=None,
                                        add_attention=vae_config.get("mid_block_add_attention", True))

    def forward(self, cond: torch.Tensor) -> list[torch.Tensor]:
        n = len(self.down_blocks)
        x = self.conv_in(cond)
        by_level = {}
        for i, block in enumerate(self.down_blocks):
            for resnet in block.resnets:
                x = resnet(x, temb=None)
            by_level[n - i] = x
            if block.downsamplers is not None:
                x = block.downsamplers[0](x)
        by_level[0] = self.mid_block(x)
        return [by_level[k] for k in range(n + 1)]


class TorchConditionalDecoder(nn.Module):
    """D_C: unscaled latent ``[B, 4, h, w]`` + condition ``[B, 3 or 4, 8h, 8w]`` -> ``[B, 3, 8h, 8w]``."""

    def __init__(self, vae_config: Mapping, condition_channels: int = 3):
        super().__init__()
        if condition_channels not in (3, 4):
            raise ValueError(f"condition_channels must be 3 or 4, got {condition_channels!r}")
        self.vae_config = dict(vae_config)
        self.condition_channels = condition_channels
        widths = list(vae_config["block_out_channels"])
        latent = vae_config.get("latent_channels", 4)
        self.post_quant_conv = nn.Conv2d(latent, latent, 1) if vae_config.get("use_post_quant_conv", True) else None
        self.decoder = Decoder(in_channels=latent, out_channels=vae_config.get("out_channels", 3),
                               up_block_types=tuple(vae_config["up_block_types"]), block_out_channels=tuple(widths),
                               layers_per_block=vae_config.get("layers_per_block", 1),
                               norm_num_groups=vae_config.get("norm_num_groups", 32), act_fn="silu",
                               mid_block_add_attention=vae_config.get("mid_block_add_attention", True))
        self.condition_encoder = TorchConditionEncoder(vae_config, condition_channels)
        rw = widths[::-1]
        self.fusion = nn.ModuleList([nn.Conv2d(2 * c, c, 1) for c in [rw[0]] + rw])
        for f in self.fusion:
            nn.init.zeros_(f.weight)
            nn.init.zeros_(f.bias)

    def forward(self, z: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        feats = self.condition_encoder(cond)
        def fuse(level, x):
            return x + self.fusion[level](torch.cat([x, feats[level]], dim=1))
        d = self.decoder
        if self.post_quant_conv is not None:
            z = self.post_quant_conv(z)
        x = d.conv_in(z)
        x = fuse(0, d.mid_block(x, None))
        for i, up in enumerate(d.up_blocks):
            x = fuse(i + 1, up(x, None))
        x = d.conv_act(d.conv_norm_out(x))
        return d.conv_out(x)

    # --- on-disk format -------------------------------------------------------------------
    def save_pretrained(self, folder: str | Path) -> None:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        save_file({k: v.contiguous() for k, v in self.state_dict().items()}, folder / "diffusion_pytorch_model.safetensors",
                  metadata={"format": "pt"})
        (folder / "config.json").write_text(json.dumps(
            {"_class_name": CLASS_NAME, "vae": self.vae_config, "condition_channels": self.condition_channels},
            indent=2))

    @classmethod
    def from_pretrained(cls, folder: str | Path) -> "TorchConditionalDecoder":
        folder = Path(folder)
        cfg = json.loads((folder / "config.json").read_text())
        model = cls(cfg["vae"], cfg.get("condition_channels", LEGACY_CONDITION_CHANNELS))
        model.load_state_dict(load_file(folder / "diffusion_pytorch_model.safetensors"), strict=True)
        return model.eval()
