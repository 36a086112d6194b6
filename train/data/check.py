"""Check the training data before a long run: every file listed, read once, of the release's size.

    python -m train.data.check --hypersim data/Hypersim/processed --vkitti data/vkitti2
        [--hypersim-list filename_list_train_filtered.txt] [--vkitti-variations morning,fog,...]
        [--vkitti-cameras Camera_0,Camera_1]

Prints one line per dataset, ``hypersim: N samples, ...`` / ``vkitti: N samples, ...`` (scenes,
variations, cameras, depth range of the valid pixels), with a progress bar while it reads every
file. Exits 1 listing each missing, unreadable or mis-sized file (0 when all are good, 2 when a
dataset cannot be listed at all). What it checks is what ``python -m train.run --config paper``
reads, with the same config fields (``hypersim_list``, ``vkitti_variations``, ``vkitti_cameras``).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from ssd_jax.runtime.cli_logging import setup_logging

from .datasets import (
    HYPERSIM_RELEASE_SIZE,
    VKITTI_CAMERAS,
    VKITTI_RELEASE_SIZE,
    VKITTI_VARIATIONS,
    DataError,
    Hypersim,
    VirtualKITTI2,
)


@dataclasses.dataclass
class Report:
    """What a check found for one dataset."""

    name: str
    samples: int = 0
    scenes: set = dataclasses.field(default_factory=set)
    variations: set = dataclasses.field(default_factory=set)
    cameras: set = dataclasses.field(default_factory=set)
    depth_min: float = float("inf")
    depth_max: float = float("-inf")
    problems: list[str] = dataclasses.field(default_factory=list)

    def line(self) -> str:
        parts = [f"{self.name}: {self.samples} samples", f"{len(self.scenes)} scenes"]
        if self.variations:
            parts.append(f"variations {','.join(sorted(self.variations))}")
        parts.append(f"cameras {','.join(sorted(self.cameras))}")
        if np.isfinite(self.depth_min):
            parts.append(f"depth {self.depth_min:.3f}-{self.depth_max:.3f} m (valid pixels)")
        parts.append(f"{len(self.problems)} problem(s)")
        return ", ".join(parts)


def _size_of(path: Path) -> tuple[int, int]:
    """(H, W) of an image, read whole (so a truncated file is found)."""
    with Image.open(path) as im:
        im.load()
        return im.size[1], im.size[0]


def _check_pair(report: Report, rgb: Path, depth: Path, release_size: tuple[int, int], units: float,
                max_depth: float) -> None:
    """Read one sample's two files; record its depth range or each problem."""
    sizes = {}
    for path, what in ((rgb, "image"), (depth, "depth")):
        if not path.is_file():
            report.problems.append(f"missing {what} file {path}")
            continue
        try:
            if what == "image":
                sizes[what] = _size_of(path)
            else:
                with Image.open(path) as im:
                    arr = np.asarray(im)
                if arr.ndim != 2 or arr.dtype not in (np.uint16, np.int32, np.uint32):
                    report.problems.append(f"unreadable depth file {path}: not a single-channel 16-bit PNG "
                                           f"({arr.dtype} {arr.shape})")
                    continue
                sizes[what] = arr.shape
                d = arr.astype(np.float32) / units
                valid = d[(d > 1e-5) & (d < max_depth)]
                if valid.size:
                    report.depth_min = min(report.depth_min, float(valid.min()))
                    report.depth_max = max(report.depth_max, float(valid.max()))
        except Exception as e:  # PIL raises several types for corrupt files
            report.problems.append(f"unreadable {what} file {path}: {e}")
    for what, hw in sizes.items():
        if tuple(hw) != tuple(release_size):
            path = rgb if what == "image" else depth
            report.problems.append(f"mis-sized {what} file {path}: {hw[1]}x{hw[0]}, the release's is "
                                   f"{release_size[1]}x{release_size[0]}")


def check_hypersim(root: Path, filenames: Path | None = None, progress: bool = True) -> Report:
    """Every sample of the training split (or of ``filenames``): both files readable, 1024x768."""
    report = Report("hypersim", cameras=set())
    ds = Hypersim(root, "train", filenames=filenames)
    for rgb, depth in tqdm(ds.items, desc="hypersim", unit="sample", disable=not progress):
        report.scenes.add(rgb.parent.name)
        report.cameras.add(rgb.stem.split("_fr")[0].removeprefix("rgb_"))  # rgb_cam_00_fr0000 -> cam_00
        _check_pair(report, rgb, depth, HYPERSIM_RELEASE_SIZE, 1000.0, Hypersim.max_depth)
    report.samples = len(ds.items)
    return report


def check_vkitti(root: Path, variations=VKITTI_VARIATIONS, cameras=VKITTI_CAMERAS, progress: bool = True) -> Report:
    """Every scene x variation x camera folder present, with its depth frames; every frame readable
    and 1242x375; depth frames without their image are listed too."""
    report = Report("vkitti")
    ds = VirtualKITTI2(root, variations=variations, cameras=cameras)
    for scene in ds.scenes:
        for variation in ds.variations:
            for cam in ds.cameras:
                rgb_dir = ds.rgb_root / scene / variation / "frames" / "rgb" / cam
                depth_dir = ds.depth_root / scene / variation / "frames" / "depth" / cam
                for folder in (rgb_dir, depth_dir):
                    if not folder.is_dir():
                        report.problems.append(f"missing folder {folder}")
                if depth_dir.is_dir():
                    wanted = {ds.depth_path(p) for p in rgb_dir.glob("rgb_*.jpg")} if rgb_dir.is_dir() else set()
                    for extra in sorted(set(depth_dir.glob("depth_*.png")) - wanted):
                        report.problems.append(f"missing image file for {extra} "
                                               f"({rgb_dir / extra.name.replace('depth_', 'rgb_').replace('.png', '.jpg')})")
    for rgb, depth in tqdm(ds.items, desc="vkitti", unit="sample", disable=not progress):
        rel = rgb.relative_to(ds.rgb_root).parts
        report.scenes.add(rel[0])
        report.variations.add(rel[1])
        report.cameras.add(rel[4])
        _check_pair(report, rgb, depth, VKITTI_RELEASE_SIZE, 100.0, VirtualKITTI2.max_depth)
    report.samples = len(ds.items)
    return report


def _names(text: str) -> tuple[str, ...]:
    return tuple(p.strip() for p in text.split(",") if p.strip())


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m train.data.check", description=__doc__.split("\n\n")[0])
    ap.add_argument("--hypersim", type=Path, help="Hypersim root, Marigold-preprocessed (train/filename_meta_train.csv)")
    ap.add_argument("--hypersim-list", type=Path,
                    help="a filename list (lines 'rgb_path depth_path' relative to train/), e.g. Marigold's "
                         "filename_list_train_filtered.txt (default: every sample of the csv)")
    ap.add_argument("--vkitti", type=Path, help="Virtual KITTI 2 root (one tree, or vkitti_2.0.3_rgb/ + vkitti_2.0.3_depth/)")
    ap.add_argument("--vkitti-variations", type=_names, default=VKITTI_VARIATIONS,
                    help=f"comma-separated variation folders (default: {','.join(VKITTI_VARIATIONS)})")
    ap.add_argument("--vkitti-cameras", type=_names, default=VKITTI_CAMERAS,
                    help=f"comma-separated cameras (default: {','.join(VKITTI_CAMERAS)})")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--verbose", action="store_true", help="also third-party INFO logs (Orbax, JAX)")
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    setup_logging(args.verbose)
    if not args.hypersim and not args.vkitti:
        ap.error("give --hypersim DIR and/or --vkitti DIR")
    reports = []
    try:
        if args.hypersim:
            reports.append(check_hypersim(args.hypersim, args.hypersim_list, not args.no_progress))
        if args.vkitti:
            reports.append(check_vkitti(args.vkitti, args.vkitti_variations, args.vkitti_cameras, not args.no_progress))
    except DataError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for r in reports:
        print(r.line())
    problems = [p for r in reports for p in r.problems]
    for p in problems:
        print(f"  {p}")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
