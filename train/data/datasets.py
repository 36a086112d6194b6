"""Hypersim and Virtual KITTI 2 readers in the layouts Marigold(-E2E) trains on.

Each reader lists its samples at construction (paths only) and loads one sample by index:
``{"rgb": uint8 [H, W, 3], "depth": float32 [H, W] metres, "valid": bool [H, W]}``.

- Hypersim (Marigold preprocessing, 1024x768): ``<root>/<split>/filename_meta_<split>.csv``
  (columns ``rgb_path``, ``depth_path`` relative to the split folder), or a filename list
  (lines ``rgb_path depth_path``, e.g. Marigold's ``filename_list_train_filtered.txt``: the paper's
  365 scenes, 54K samples), tone-mapped RGB PNG, ``depth_plane`` uint16 millimetres; resized to
  640x480 (RGB bilinear, depth nearest); valid where 1e-5 < d < 65 m.
- Virtual KITTI 2 (1242x375): ``<Scene>/<variation>/frames/rgb/Camera_<k>/rgb_<n>.jpg`` and
  ``.../frames/depth/Camera_<k>/depth_<n>.png`` uint16 centimetres (sky = 655.35 m), in one tree
  or in the release's two (``vkitti_2.0.3_rgb/`` and ``vkitti_2.0.3_depth/``, or ``rgb/`` and
  ``depth/``) under the root. The paper's set: every scene in the weather variations morning, fog,
  rain, sunset and overcast (not clone or the rotated ones), both cameras; KITTI benchmark crop
  1216x352 (bottom-centre: top = H - 352, left = (W - 1216) / 2); valid where 1e-5 < d < 80 m (so
  the sky is excluded).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from PIL import Image

from ssd_jax.runtime.paths import inside
from ssd_jax.runtime.reading import pil_to_rgb

HYPERSIM_RELEASE_SIZE = (768, 1024)  # H, W of Marigold's preprocessed Hypersim
VKITTI_RELEASE_SIZE = (375, 1242)  # H, W of Virtual KITTI 2's frames
VKITTI_VARIATIONS = ("morning", "fog", "rain", "sunset", "overcast")  # the paper's weather variations
VKITTI_CAMERAS = ("Camera_0", "Camera_1")


class DataError(RuntimeError):
    """A dataset file is missing or unreadable; the message names it."""


def _read_rgb(path: Path) -> np.ndarray:
    try:
        with Image.open(path) as im:
            return pil_to_rgb(im)  # 16-bit greyscale scaled to 8 bit, not clipped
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
    release_size = HYPERSIM_RELEASE_SIZE

    def __init__(self, root: str | Path, split: str = "train", size: tuple[int, int] | None = (480, 640),
                 filenames: str | Path | None = None):
        """``filenames``: a list of ``rgb_path depth_path`` lines relative to ``root/split``
        (Marigold's ``filename_list_train_filtered.txt``); default: ``filename_meta_<split>.csv``."""
        self.dir = Path(root) / split
        if filenames:
            self.items = self._from_list(Path(filenames))
        else:
            self.items = self._from_csv(self.dir / f"filename_meta_{split}.csv")
        self.size = size

    def _from_csv(self, meta: Path) -> list[tuple[Path, Path]]:
        if not meta.is_file():
            raise DataError(f"Hypersim: no {meta} (expected Marigold's preprocessed layout)")
        try:
            with open(meta, newline="") as f:
                rows = list(csv.DictReader(f))
        except (UnicodeDecodeError, csv.Error, OSError) as e:
            raise DataError(f"Hypersim: {meta} is not a readable CSV file ({e})") from None
        if not rows or "rgb_path" not in rows[0] or "depth_path" not in rows[0]:
            raise DataError(f"Hypersim: {meta} lacks rgb_path/depth_path columns")
        return [(self._listed(meta, n, r["rgb_path"]), self._listed(meta, n, r["depth_path"]))
                for n, r in enumerate(rows, 2) if r.get("included_in_public_release", "True") not in ("False", "false", "0")]

    def _listed(self, listing: Path, line: int, name: str | None) -> Path:
        """A file a CSV or list names, inside the split folder (absolute paths and ``..`` are refused)."""
        path = inside(self.dir, name) if name else None
        if path is None:
            raise DataError(f"Hypersim: {listing} line {line} names {name!r}, not a file inside {self.dir}")
        return path

    def _from_list(self, path: Path) -> list[tuple[Path, Path]]:
        if not path.is_file():
            raise DataError(f"Hypersim: filename list {path} does not exist")
        items = []
        try:
            lines = path.read_text().splitlines()
        except (UnicodeDecodeError, OSError) as e:
            raise DataError(f"Hypersim: filename list {path} is not a readable text file ({e})") from None
        for n, line in enumerate(lines, 1):
            parts = line.split()
            if not parts:
                continue
            if len(parts) < 2:
                raise DataError(f"Hypersim: {path} line {n} is not 'rgb_path depth_path': {line!r:.80}")
            items.append((self._listed(path, n, parts[0]), self._listed(path, n, parts[1])))
        if not items:
            raise DataError(f"Hypersim: filename list {path} lists no samples")
        return items

    @staticmethod
    def scene_of(item: tuple[Path, Path]) -> str:
        return item[0].parent.name

    def __len__(self) -> int:
        return len(self.items)

    def load(self, i: int) -> dict:
        rgb_path, depth_path = self.items[i]
        rgb, depth = _read_pair(rgb_path, depth_path, 1000.0)  # millimetres
        if self.size:
            rgb, depth = _resize(rgb, depth, self.size)
        return {"rgb": rgb, "depth": depth.astype(np.float32), "valid": (depth > 1e-5) & (depth < self.max_depth)}


def vkitti_roots(root: Path) -> tuple[Path, Path]:
    """(RGB tree, depth tree) of a Virtual KITTI 2 root: one merged tree, or the release's two."""
    for rgb_name, depth_name in (("vkitti_2.0.3_rgb", "vkitti_2.0.3_depth"), ("rgb", "depth")):
        if (root / rgb_name).is_dir() and (root / depth_name).is_dir():
            return root / rgb_name, root / depth_name
    return root, root


class VirtualKITTI2:
    name = "vkitti"
    max_depth = 80.0
    crop_size = (352, 1216)
    release_size = VKITTI_RELEASE_SIZE

    def __init__(self, root: str | Path, crop: bool = True, variations: tuple[str, ...] = VKITTI_VARIATIONS,
                 cameras: tuple[str, ...] = VKITTI_CAMERAS):
        """Every ``Scene*`` in each of ``variations`` (folder names, e.g. ``morning`` or
        ``15-deg-left``) and ``cameras``, frames in order."""
        root = Path(root)
        if not root.is_dir():
            raise DataError(f"Virtual KITTI 2: {root} does not exist")
        self.rgb_root, self.depth_root = vkitti_roots(root)
        self.scenes = sorted(p.name for p in self.rgb_root.glob("Scene*") if p.is_dir())
        self.variations, self.cameras = tuple(variations), tuple(cameras)
        self.items = []
        for scene in self.scenes:
            for variation in self.variations:
                for cam in self.cameras:
                    for rgb in sorted((self.rgb_root / scene / variation / "frames" / "rgb" / cam).glob("rgb_*.jpg")):
                        self.items.append((rgb, self.depth_path(rgb)))
        if not self.items:
            raise DataError(f"Virtual KITTI 2: no Scene*/<{'|'.join(self.variations)}>/frames/rgb/"
                            f"<{'|'.join(self.cameras)}>/rgb_*.jpg under {root}")
        self.crop = crop

    def depth_path(self, rgb: Path) -> Path:
        """``.../Scene01/fog/frames/rgb/Camera_0/rgb_00042.jpg`` -> its ``depth_00042.png``."""
        rel = rgb.relative_to(self.rgb_root)
        scene, variation, _, _, cam = rel.parts[:5]
        n = rgb.stem.split("_")[-1]
        return self.depth_root / scene / variation / "frames" / "depth" / cam / f"depth_{n}.png"

    @staticmethod
    def scene_of(item: tuple[Path, Path]) -> str:
        return item[0].parents[4].name

    def __len__(self) -> int:
        return len(self.items)

    def load(self, i: int) -> dict:
        rgb_path, depth_path = self.items[i]
        rgb, depth = _read_pair(rgb_path, depth_path, 100.0)  # centimetres
        if self.crop:
            h, w = depth.shape
            ch, cw = self.crop_size
            if h < ch or w < cw:
                raise DataError(f"{rgb_path} is {w}x{h}, smaller than the KITTI crop {cw}x{ch}")
            top, left = h - ch, (w - cw) // 2
            rgb, depth = rgb[top:top + ch, left:left + cw], depth[top:top + ch, left:left + cw]
        return {"rgb": rgb, "depth": depth.astype(np.float32), "valid": (depth > 1e-5) & (depth < self.max_depth)}
