"""Hypersim and Virtual KITTI 2 readers in the layouts Marigold(-E2E) trains on.

Each reader lists its samples at construction (paths only) and loads one sample by index:
``{"rgb": uint8 [H, W, 3], "depth": float32 [H, W] metres, "valid": bool [H, W]}``.

- Hypersim (Marigold preprocessing): ``<root>/<split>/filename_meta_<split>.csv`` (columns
  ``rgb_path``, ``depth_path`` relative to the split folder), tone-mapped RGB PNG,
  ``depth_plane`` uint16 millimetres; resized to 480x640 (RGB bilinear, depth nearest); valid
  where 1e-5 < d < 65 m.
- Virtual KITTI 2: ``<root>/<Scene>/<variation>/frames/rgb/Camera_<k>/rgb_<n>.jpg`` and
  ``.../frames/depth/Camera_<k>/depth_<n>.png`` uint16 centimetres (sky = 655.35 m); KITTI
  benchmark crop 352x1216 (top = H - 352, left = (W - 1216) / 2); valid where 1e-5 < d < 80 m
  (so the sky is excluded).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from PIL import Image


class DataError(RuntimeError):
    """A dataset file is missing or unreadable; the message names it."""


def _read_rgb(path: Path) -> np.ndarray:
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))
    except FileNotFoundError:
        raise DataError(f"missing image file {path}") from None
    except Exception as e:  # PIL raises several error types for corrupt files
        raise DataError(f"cannot read image {path}: {e}") from None


def _read_uint16(path: Path) -> np.ndarray:
    try:
        with Image.open(path) as im:
            arr = np.asarray(im)
    except FileNotFoundError:
        raise DataError(f"missing depth file {path}") from None
    except Exception as e:
        raise DataError(f"cannot read depth {path}: {e}") from None
    if arr.ndim != 2 or arr.dtype not in (np.uint16, np.int32, np.uint32):
        raise DataError(f"depth {path} is not a single-channel 16-bit PNG (got {arr.dtype} {arr.shape})")
    return arr.astype(np.float32)


def _read_pair(rgb_path: Path, depth_path: Path, units_per_metre: float) -> tuple[np.ndarray, np.ndarray]:
    """RGB uint8 and depth in metres of one frame; sizes must agree."""
    rgb, depth = _read_rgb(rgb_path), _read_uint16(depth_path) / units_per_metre
    if rgb.shape[:2] != depth.shape:
        raise DataError(f"{rgb_path} is {rgb.shape[:2]} but {depth_path} is {depth.shape}")
    return rgb, depth


def _resize(rgb: np.ndarray, depth: np.ndarray, size: tuple[int, int]):
    h, w = size
    if rgb.shape[:2] == (h, w):
        return rgb, depth
    rgb = np.asarray(Image.fromarray(rgb).resize((w, h), Image.BILINEAR))
    depth = np.asarray(Image.fromarray(depth).resize((w, h), Image.NEAREST))
    return rgb, depth


class Hypersim:
    name = "hypersim"
    max_depth = 65.0

    def __init__(self, root: str | Path, split: str = "train", size: tuple[int, int] | None = (480, 640)):
        self.dir = Path(root) / split
        meta = self.dir / f"filename_meta_{split}.csv"
        if not meta.is_file():
            raise DataError(f"Hypersim: no {meta} (expected Marigold's preprocessed layout)")
        with open(meta, newline="") as f:
            rows = list(csv.DictReader(f))
        if not rows or "rgb_path" not in rows[0] or "depth_path" not in rows[0]:
            raise DataError(f"Hypersim: {meta} lacks rgb_path/depth_path columns")
        self.items = [(self.dir / r["rgb_path"], self.dir / r["depth_path"]) for r in rows
                      if r.get("included_in_public_release", "True") not in ("False", "false", "0")]
        self.size = size

    def __len__(self) -> int:
        return len(self.items)

    def load(self, i: int) -> dict:
        rgb_path, depth_path = self.items[i]
        rgb, depth = _read_pair(rgb_path, depth_path, 1000.0)  # millimetres
        if self.size:
            rgb, depth = _resize(rgb, depth, self.size)
        return {"rgb": rgb, "depth": depth.astype(np.float32), "valid": (depth > 1e-5) & (depth < self.max_depth)}


class VirtualKITTI2:
    name = "vkitti"
    max_depth = 80.0
    crop_size = (352, 1216)

    def __init__(self, root: str | Path, crop: bool = True, cameras: tuple[str, ...] = ("Camera_0",)):
        root = Path(root)
        if not root.is_dir():
            raise DataError(f"Virtual KITTI 2: {root} does not exist")
        self.items = []
        for cam in cameras:
            for rgb in sorted(root.glob(f"Scene*/*/frames/rgb/{cam}/rgb_*.jpg")):
                n = rgb.stem.split("_")[-1]
                self.items.append((rgb, rgb.parents[2] / "depth" / cam / f"depth_{n}.png"))
        if not self.items:
            raise DataError(f"Virtual KITTI 2: no Scene*/*/frames/rgb/Camera_*/rgb_*.jpg under {root}")
        self.crop = crop

    def __len__(self) -> int:
        return len(self.items)

    def load(self, i: int) -> dict:
        rgb_path, depth_path = self.items[i]
        rgb, depth = _read_pair(rgb_path, depth_path, 100.0)  # centimetres
        if self.crop:
            h, w = depth.shape
            ch, cw = self.crop_size
            if h < ch or w < cw:
                raise DataError(f"{rgb_path} is {h}x{w}, smaller than the KITTI crop {ch}x{cw}")
            top, left = h - ch, (w - cw) // 2
            rgb, depth = rgb[top:top + ch, left:left + cw], depth[top:top + ch, left:left + cw]
        return {"rgb": rgb, "depth": depth.astype(np.float32), "valid": (depth > 1e-5) & (depth < self.max_depth)}
