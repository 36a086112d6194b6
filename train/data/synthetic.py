"""Synthetic scenes (``ssd_jax.synthetic``) written in real dataset layouts.

Rooms go into the Marigold Hypersim layout and streets into the Virtual KITTI 2 layout, so the
demo and the tests read them through the real loaders.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from PIL import Image

from ssd_jax.synthetic import HELD_OUT_SEED, render_scene

__all__ = ["render_scene", "write_hypersim_layout", "write_vkitti_layout"]


def write_hypersim_layout(root: str | Path, split: str, n: int, h: int, w: int, seed: int = 0) -> Path:
    """Rooms as Marigold's preprocessed Hypersim: ``root/<split>/<scene>/rgb_cam_00_frNNNN.png``,
    ``depth_plane_cam_00_frNNNN.png`` (uint16 mm) and ``filename_meta_<split>.csv``."""
    out = Path(root) / split
    rows = []
    for i in range(n):
        scene = f"ai_{900 + i // 10:03d}_{(i % 10) + 1:03d}" if split == "train" else f"ai_{800 + i // 10:03d}_{(i % 10) + 1:03d}"
        rgb, depth = render_scene(i, "room", h, w, seed + (0 if split == "train" else HELD_OUT_SEED))
        (out / scene).mkdir(parents=True, exist_ok=True)
        rgb_rel, depth_rel = f"{scene}/rgb_cam_00_fr{i:04d}.png", f"{scene}/depth_plane_cam_00_fr{i:04d}.png"
        Image.fromarray(rgb).save(out / rgb_rel)
        Image.fromarray(np.round(depth * 1000).astype(np.uint16)).save(out / depth_rel)
        rows.append({"scene_name": scene, "camera_name": "cam_00", "frame_id": i, "included_in_public_release": True,
                     "split_partition_name": split, "rgb_path": rgb_rel, "depth_path": depth_rel,
                     "invalid_ratio": float((depth <= 0).mean())})
    with open(out / f"filename_meta_{split}.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["", *rows[0].keys()])
        writer.writeheader()
        for k, r in enumerate(rows):
            writer.writerow({"": k, **r})
    return out


def write_vkitti_layout(root: str | Path, n: int, h: int, w: int, seed: int = 0, scene: str = "Scene01",
                        variation: str = "morning", cameras: tuple[str, ...] = ("Camera_0",),
                        release_trees: bool = False) -> Path:
    """Streets as Virtual KITTI 2: ``root/<Scene>/<variation>/frames/{rgb,depth}/<camera>/``
    ``rgb_NNNNN.jpg`` and ``depth_NNNNN.png`` (uint16 cm, sky = 65535). ``release_trees``: RGB and
    depth in the release's two trees, ``root/vkitti_2.0.3_rgb/...`` and ``root/vkitti_2.0.3_depth/...``."""
    rgb_root, depth_root = (Path(root) / "vkitti_2.0.3_rgb", Path(root) / "vkitti_2.0.3_depth") if release_trees \
        else (Path(root), Path(root))
    for k, cam in enumerate(cameras):
        rgb_dir = rgb_root / scene / variation / "frames" / "rgb" / cam
        depth_dir = depth_root / scene / variation / "frames" / "depth" / cam
        rgb_dir.mkdir(parents=True, exist_ok=True)
        depth_dir.mkdir(parents=True, exist_ok=True)
        for i in range(n):
            rgb, depth = render_scene(i, "street", h, w, seed + 100 * k)
            Image.fromarray(rgb).save(rgb_dir / f"rgb_{i:05d}.jpg", quality=95)
            cm = np.where(depth > 0, np.minimum(np.round(depth * 100), 65534), 65535).astype(np.uint16)
            Image.fromarray(cm).save(depth_dir / f"depth_{i:05d}.png")
    return Path(root)
