"""What a training run starts from: the initial model, the datasets and the param shardings."""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
from pathlib import Path

import jax
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from ssd_jax.checkpoint import decoder_is_vae, load_checkpoint
from ssd_jax.configs import SSDConfig, config_from_dict
from ssd_jax.models.build import init_params
from ssd_jax.models.conditional_decoder import conditional_decoder_from_vae, has_condition_mask, with_condition_mask
from ssd_jax.params import TEXT_TOKENS, inference_params
from ssd_jax.runtime import hosts
from ssd_jax.runtime.folders import staging_path
from ssd_jax.sizes import format_size
from ssd_jax.variants import LATE_FUSION, from_late_fusion

from .config import TrainConfig
from .data.datasets import Hypersim, VirtualKITTI2
from .data.synthetic import write_hypersim_layout, write_vkitti_layout

log = logging.getLogger("train")

TINY_VAE = {"_class_name": "AutoencoderKL", "block_out_channels": [16, 32, 32], "layers_per_block": 1,
            "down_block_types": ["DownEncoderBlock2D"] * 3, "up_block_types": ["UpDecoderBlock2D"] * 3,
            "latent_channels": 4, "norm_num_groups": 8}
TINY_UNET = {"_class_name": "UNet2DConditionModel", "attention_head_dim": [2, 4, 4], "block_out_channels": [32, 64, 64],
             "cross_attention_dim": 32, "layers_per_block": 1, "in_channels": 8, "out_channels": 4, "norm_num_groups": 8,
             "down_block_types": ["CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"],
             "up_block_types": ["UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"], "use_linear_projection": True}


def build_model(cfg: TrainConfig) -> tuple[dict, SSDConfig]:
    """Initial inference params and config in ``cfg.variant`` (:func:`ssd_jax.variants.from_late_fusion`
    of the late-fusion start), or a checkpoint of that variant as it is."""
    params, config = _late_fusion_start(cfg) if cfg.model == "tiny" or cfg.variant == LATE_FUSION else _checkpoint(cfg)
    if config.variant == cfg.variant:
        return params, config
    if config.variant != LATE_FUSION:
        raise SystemExit(f"error: --init {cfg.init} is a {config.variant} model, not {cfg.variant}: start from a "
                         "converted Marigold-E2E checkpoint")
    if cfg.model != "tiny" and not decoder_is_vae(cfg.init, params):
        raise SystemExit(f"error: --init {cfg.init} is a fine-tuned Marigold-SSD model; the {cfg.variant} variant starts "
                         "from a converted Marigold-E2E checkpoint (its D_C decoder is the VAE's D)")
    params, config = from_late_fusion(params, config, cfg.variant)
    log.info("%s variant built from the late-fusion start: UNet conv_in widened to %d channels",
             cfg.variant, config.unet.in_channels)
    return params, config


def _checkpoint(cfg: TrainConfig) -> tuple[dict, SSDConfig]:
    if not cfg.init:
        raise SystemExit("error: this preset starts from a converted checkpoint: pass --init CKPT "
                         "(python -m convert --src MARIGOLD_E2E_DIR --out CKPT)")
    params, config = load_checkpoint(cfg.init)
    if config.model_family == "marigold" or config.prompt_padding == "do_not_pad":
        log.warning("%s holds a Marigold model's %d-token (%s) empty-prompt embedding; Marigold-SSD is fine-tuned "
                    "from Marigold-E2E, trained with the padded 77-token one (python -m convert --src DIR --out "
                    "CKPT --prompt-padding max-length)", cfg.init, config.prompt_tokens, config.prompt_padding)
    return params, config


def _late_fusion_start(cfg: TrainConfig) -> tuple[dict, SSDConfig]:
    """Tiny random init, or a converted checkpoint. D_C takes ``cfg.condition_mask``'s condition:
    a checkpoint of the other variant is converted exactly (a zero mask channel added, or an
    untrained one dropped)."""
    if cfg.model == "tiny":
        vae_cfg, unet_cfg = config_from_dict(TINY_VAE), config_from_dict(TINY_UNET)
        k1, k2, k3 = jax.random.split(jax.random.PRNGKey(cfg.seed), 3)
        vae = jax.tree_util.tree_map(np.asarray, init_params(vae_cfg, k1))
        unet = jax.tree_util.tree_map(np.asarray, init_params(unet_cfg, k2))
        emb = np.asarray(jax.random.normal(k3, (TEXT_TOKENS, unet_cfg.cross_attention_dim_tuple[0])), np.float32)
        params = inference_params(vae, unet, conditional_decoder_from_vae(vae, vae_cfg, cfg.condition_mask), emb)
        return params, SSDConfig(vae_cfg, unet_cfg, condition_mask=cfg.condition_mask)
    params, config = _checkpoint(cfg)
    if config.variant != LATE_FUSION:
        return params, config  # refused by build_model
    if has_condition_mask(params["conditional_decoder"]) != cfg.condition_mask:
        try:
            params["conditional_decoder"] = with_condition_mask(params["conditional_decoder"], cfg.condition_mask)
        except ValueError as e:
            raise SystemExit(f"error: --init {cfg.init}: {e}") from None
        log.info("D_C of %s converted to the %s condition", cfg.init, "4-channel" if cfg.condition_mask else "3-channel")
    return params, dataclasses.replace(config, condition_mask=cfg.condition_mask)


SYNTHETIC_DONE = "complete.json"  # written last: what the folder holds


def _legacy_scenes(root: Path) -> tuple[int, int] | None:
    """(H, W) of the first training image of an earlier version's scenes; None when unreadable."""
    from PIL import Image

    try:
        import csv

        with open(root / "hypersim" / "train" / "filename_meta_train.csv", newline="") as f:
            first = next(csv.DictReader(f))
        with Image.open(root / "hypersim" / "train" / first["rgb_path"]) as im:
            return im.size[1], im.size[0]
    except Exception:  # any damage: the caller refuses the folder by name
        return None


def synthetic_scenes(cfg: TrainConfig, root: Path) -> Path:
    """The demo's synthetic scenes at ``root``, written on first use into a hidden sibling and
    renamed when complete, so a killed first run leaves nothing half-written to train on."""
    h, w = cfg.synthetic_size
    want = {"train_scenes": cfg.synthetic_train_scenes, "eval_scenes": cfg.synthetic_eval_scenes,
            "size": format_size((h, w)), "seed": cfg.seed}
    done = root / SYNTHETIC_DONE
    if done.is_file():
        try:
            have = json.loads(done.read_text())
        except (ValueError, RecursionError) as e:  # an empty or cut-off record: the folder's state is unknown
            raise SystemExit(f"error: {done} is unreadable ({e}); remove {root} to write the synthetic scenes again, "
                             "or set synthetic_dir= to another folder") from None
        if have != want:
            raise SystemExit(f"error: {root} holds synthetic scenes written with {have}, not {want}; "
                             "set synthetic_dir= to another folder")
        return root
    legacy = [root / "hypersim" / "train" / "filename_meta_train.csv", root / "hypersim" / "val" / "filename_meta_val.csv",
              root / "vkitti"]
    if all(p.exists() for p in legacy):  # written before complete.json, by this same command
        found = _legacy_scenes(root)
        if found != (h, w):
            raise SystemExit(f"error: {root} holds synthetic scenes of an earlier version at "
                             f"{format_size(found) if found else 'an unreadable size'}, not {format_size((h, w))}; "
                             "set synthetic_dir= to another folder")
        log.info("%s: synthetic scenes of an earlier version, taken as complete", root)
        done.write_text(json.dumps(want))
        return root
    if root.exists():
        raise SystemExit(f"error: {root} exists but is not a complete set of synthetic scenes (no {SYNTHETIC_DONE}; "
                         "a run killed while writing them?); remove it or set synthetic_dir= to another folder")
    staging = staging_path(root)
    if staging.exists():  # a killed first run's
        shutil.rmtree(staging)
    log.info("writing %d synthetic training scenes to %s", cfg.synthetic_train_scenes, root)
    n_street = max(1, cfg.synthetic_train_scenes // 10)
    write_hypersim_layout(staging / "hypersim", "train", cfg.synthetic_train_scenes - n_street, h, w, cfg.seed)
    write_hypersim_layout(staging / "hypersim", "val", cfg.synthetic_eval_scenes, h, w, cfg.seed)
    write_vkitti_layout(staging / "vkitti", n_street, h, w, cfg.seed)
    (staging / SYNTHETIC_DONE).write_text(json.dumps(want))
    root.parent.mkdir(parents=True, exist_ok=True)
    os.rename(staging, root)
    return root


def build_datasets(cfg: TrainConfig, workdir: Path):
    """(train datasets, weights, eval dataset or None)."""
    if cfg.data == "synthetic":
        root = Path(cfg.synthetic_dir) if cfg.synthetic_dir else workdir / "synthetic"
        if hosts.is_primary():  # process 0 writes them; the others check them once written
            synthetic_scenes(cfg, root)
        hosts.barrier(f"synthetic {root}")
        if not hosts.is_primary():
            synthetic_scenes(cfg, root)
        train = [Hypersim(root / "hypersim", "train", size=None),
                 VirtualKITTI2(root / "vkitti", crop=False, variations=cfg.vkitti_variations, cameras=cfg.vkitti_cameras)]
        return train, [cfg.hypersim_fraction, 1 - cfg.hypersim_fraction], Hypersim(root / "hypersim", "val", size=None)
    if cfg.data == "hypersim_vkitti":
        if not cfg.hypersim or not cfg.vkitti:
            raise SystemExit("error: the paper preset needs --hypersim DIR and --vkitti DIR")
        hs = Hypersim(cfg.hypersim, "train", filenames=cfg.hypersim_list or None)
        val = Hypersim(cfg.hypersim, "val") if (Path(cfg.hypersim) / "val" / "filename_meta_val.csv").is_file() else None
        vk = VirtualKITTI2(cfg.vkitti, variations=cfg.vkitti_variations, cameras=cfg.vkitti_cameras)
        return [hs, vk], [cfg.hypersim_fraction, 1 - cfg.hypersim_fraction], val
    raise SystemExit(f"error: unknown data {cfg.data!r} (synthetic or hypersim_vkitti)")


def param_shardings(tree, mesh, shard: bool):
    """Replicated, or (``shard``) each large param split over the data axis along its largest
    dimension divisible by the number of devices."""
    n = mesh.devices.size

    def spec(x):
        if shard and n > 1 and np.size(x) >= 2 ** 14:
            dims = sorted(range(np.ndim(x)), key=lambda d: -np.shape(x)[d])
            for d in dims:
                if np.shape(x)[d] % n == 0:
                    return NamedSharding(mesh, P(*([None] * d + ["data"])))
        return NamedSharding(mesh, P())

    return jax.tree_util.tree_map(spec, tree)
