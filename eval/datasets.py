"""Readers for each benchmark's own release, following the Marigold-DC evaluation protocol.

Each reader is a generator of :class:`eval.layout.Sample` (RGB uint8, sparse and GT in float32
metres, 0 = missing). A missing file or folder raises :class:`RawDataError` naming it.

| dataset | source (``--src``) | sparse condition |
| --- | --- | --- |
| nyu | ``nyu_img_gt.h5``, ``nyu_pred_with_500.h5`` (paper: + ``nyu_depth_v2_labeled.mat``, ``splits.mat``) | 500 hints |
| scannet | ``sceneXXXX_XX/{color,depth}/`` frames (+ a ``scene/frame`` split list) | 500 points of GT |
| ibims | ``*.mat`` (``data.rgb/depth/mask_invalid/mask_transp/calib``) | 1000 points of GT |
| void150/500/1500 | ``void_release/`` with ``void_N/test_*.txt`` lists | the release's sparse maps |
| kitti | ``depth_selection/val_selection_cropped/`` | ``velodyne_raw``, outlier-filtered |
| ddad | VPP4DC ``pregenerated/val/{rgb,gt,hints,intrinsics}`` | ``hints``, outlier-filtered |
| synthetic | none: the demo's held-out ray-cast rooms | 1% of the pixels of GT, as train.run draws them |
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from PIL import Image

from ssd_jax.runtime.paths import inside
from ssd_jax.runtime.reading import read_rgb as read_rgb_file
from ssd_jax.synthetic import HELD_OUT_SIZE, held_out_scene

from .layout import Sample
from .lidar_filter import filter_lidar_outliers
from .protocols import NYU_CROP, NYU_HALF, nyu_hints_to_full
from .sampling import SEED, sparse_from_gt

log = logging.getLogger(__name__)

# NYUv2 colour camera (the dataset's published calibration) at half resolution, cropped 320x240 -> 304x228.
NYU_INTRINSICS = np.array([[518.8579 / 2, 0, 325.5824 / 2 - 8], [0, 519.4696 / 2, 253.7362 / 2 - 6], [0, 0, 1]])
SCANNET_SIZE = (640, 480)  # (W, H) of the evaluated frames


class RawDataError(ValueError):
    """A dataset release that is missing files or has an unexpected format; the message names them."""


def _need(path: Path, what: str) -> Path:
    if not path.exists():
        raise RawDataError(f"{what} not found: {path}")
    return path


def read_png_depth(path: Path, scale: float) -> np.ndarray:
    """uint16 depth PNG -> float32 metres (``value / scale``; 0 stays 0 = missing)."""
    _need(path, "depth PNG")
    try:
        with Image.open(path) as im:
            arr = np.asarray(im)
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as e:
        raise RawDataError(f"{path} is not a readable depth PNG ({e})") from None
    if arr.ndim != 2 or arr.dtype not in (np.uint16, np.int32, np.uint8, np.int16):
        raise RawDataError(f"{path}: expected a single-channel 16-bit depth PNG, got shape {arr.shape} dtype {arr.dtype}")
    return (arr.astype(np.float64) / scale).astype(np.float32)


def read_rgb(path: Path) -> np.ndarray:
    _need(path, "image")
    return read_rgb_file(path, RawDataError)  # 16-bit greyscale scaled to 8 bit, not clipped


def _h5(path: Path):
    """An HDF5 file opened for reading; not HDF5 (or damaged) -> :class:`RawDataError` naming it."""
    import h5py

    try:
        return h5py.File(path, "r")
    except (OSError, ValueError) as e:
        raise RawDataError(f"{path} is not a readable HDF5 file ({str(e).splitlines()[0][:160]})") from None


def _mat(path: Path) -> dict:
    """A MATLAB (v5) file's variables; anything else -> :class:`RawDataError` naming it."""
    from scipy.io import loadmat

    try:
        return loadmat(path)
    except Exception as e:  # scipy raises ValueError, MatReadError, TypeError, NotImplementedError (v7.3) ...
        raise RawDataError(f"{path} is not a readable MATLAB file ({type(e).__name__}: "
                           f"{str(e).splitlines()[0][:160] if str(e) else ''})") from None


def read_intrinsics(path: Path) -> np.ndarray:
    """A camera matrix text file (3x3, or a 3x4 / 4x4 whose top-left 3x3 is K) -> ``[3, 3]``;
    anything else -> :class:`RawDataError` naming it."""
    try:
        k = np.loadtxt(path, ndmin=2)
    except (ValueError, OSError, UnicodeDecodeError) as e:
        raise RawDataError(f"{path} is not a camera matrix ({str(e).splitlines()[0][:160] if str(e) else e})") from None
    if k.size == 9:
        k = k.reshape(3, 3)
    if k.shape[0] < 3 or k.shape[1] < 3 or not np.all(np.isfinite(k[:3, :3])):
        raise RawDataError(f"{path} is not a camera matrix (shape {list(k.shape)}, need 3x3)")
    return k[:3, :3]


def _hw_first(x: np.ndarray, channels: int | None) -> np.ndarray:
    """HDF5 samples stored CHW or HWC (or with a singleton channel) -> HWC / HW."""
    x = np.asarray(x)
    if channels is None:
        return np.squeeze(x)
    if x.ndim == 3 and x.shape[0] == channels and x.shape[-1] != channels:
        x = np.transpose(x, (1, 2, 0))
    return x


# ------------------------------------------------------------------------------------------


def _nyu_bundle(src: Path) -> Iterator[tuple[int, np.ndarray, np.ndarray, np.ndarray]]:
    """``(i, rgb [228, 304, 3] uint8, hints [228, 304], gt [228, 304])`` from the sparsity-agnostic-DC
    HDF5 bundles, in their order (that of the official test split)."""
    img_gt = _need(src / "nyu_img_gt.h5", "NYUv2 RGB+GT bundle")
    hints = _need(src / "nyu_pred_with_500.h5", "NYUv2 500-hint bundle")
    with _h5(img_gt) as f, _h5(hints) as g:
        for key, file, name in (("img", f, img_gt), ("gt", f, img_gt), ("hints", g, hints)):
            if key not in file:
                raise RawDataError(f"{name} has no dataset '{key}' (it has {sorted(file.keys())})")
        n = len(f["gt"])
        if len(f["img"]) != n or len(g["hints"]) != n:
            raise RawDataError(f"NYUv2 bundles disagree: {len(f['img'])} images, {n} GT maps, {len(g['hints'])} hint maps")
        for i in range(n):
            rgb = _hw_first(f["img"][i], 3)
            if rgb.dtype != np.uint8:
                rgb = np.clip(np.round(rgb * (255.0 if rgb.max() <= 1.0 else 1.0)), 0, 255).astype(np.uint8)
            yield (i, rgb, _hw_first(g["hints"][i], None).astype(np.float32),
                   _hw_first(f["gt"][i], None).astype(np.float32))


def nyu(src: Path) -> Iterator[Sample]:
    """NYUv2 test set (654 images, 304x228) from the sparsity-agnostic-DC HDF5 bundles (Marigold-DC's protocol)."""
    for i, rgb, hints, gt in _nyu_bundle(src):
        yield Sample(f"{i:04d}", rgb, hints, gt, NYU_INTRINSICS)


NYU_FULL_INTRINSICS = np.array([[518.8579, 0, 325.5824], [0, 519.4696, 253.7362], [0, 0, 1]])
NYU_MATCH_TOLERANCE = 12.0  # mean |difference| (of 255) between a bundle image and its official image


def nyu_crop_of(rgb: np.ndarray) -> np.ndarray:
    """``[480, 640, 3]`` uint8 -> the 304x228 crop of its 320x240 half (bilinear, antialiased)."""
    half = np.asarray(Image.fromarray(rgb).resize(NYU_HALF[::-1], Image.BILINEAR))
    top, left, h, w = NYU_CROP
    return half[top:top + h, left:left + w]


def nyu_official(src: Path) -> Iterator[Sample]:
    """NYUv2 test set, the paper's protocol: the 654 test images of the official labelled set
    (``nyu_depth_v2_labeled.mat``, MATLAB v7.3: ``images`` [1449, 3, 640, 480] uint8, ordered by
    ``splits.mat``'s 1-based ``testNdxs``) at 640x480, the bundles' 500 hints mapped onto that grid
    (:func:`eval.protocols.nyu_hints_to_full`) and the bundles' 304x228 GT. Each bundle image must
    match the crop of its official image, else the files are of different releases or orders."""
    labelled = _need(src / "nyu_depth_v2_labeled.mat", "NYUv2 official labelled set")
    splits = _need(src / "splits.mat", "NYUv2 official splits")
    try:
        test = np.asarray(_mat(splits)["testNdxs"]).reshape(-1).astype(np.int64)
    except (KeyError, ValueError, TypeError) as e:
        raise RawDataError(f"{splits}: no readable 'testNdxs' ({e})") from None
    if test.size == 0:
        raise RawDataError(f"{splits}: 'testNdxs' is empty")
    with _h5(labelled) as f:
        if "images" not in f:
            raise RawDataError(f"{labelled} has no dataset 'images' (it has {sorted(f.keys())})")
        images = f["images"]
        if images.ndim != 4 or tuple(images.shape[1:]) != (3, 640, 480):
            raise RawDataError(f"{labelled}: 'images' is {tuple(images.shape)}, expected [N, 3, 640, 480]")
        if test.min() < 1 or test.max() > images.shape[0]:
            raise RawDataError(f"{splits}: testNdxs range {test.min()}..{test.max()} exceeds the {images.shape[0]} images")
        for i, crop_rgb, hints, gt in _nyu_bundle(src):
            if i >= len(test):
                raise RawDataError(f"the bundles hold more images than {splits} lists test indices ({len(test)})")
            rgb = np.ascontiguousarray(np.transpose(images[test[i] - 1], (2, 1, 0)))  # [480, 640, 3]
            diff = float(np.abs(nyu_crop_of(rgb).astype(np.float32) - crop_rgb.astype(np.float32)).mean())
            if diff > NYU_MATCH_TOLERANCE:
                raise RawDataError(f"bundle image {i} does not match official test image {test[i]} of {labelled} "
                                   f"(mean difference {diff:.1f} of 255): not the same release or order")
            yield Sample(f"{i:04d}", rgb, nyu_hints_to_full(hints), gt, NYU_FULL_INTRINSICS)


def _scannet_frames(src: Path, split: Path | None) -> list[tuple[str, str]]:
    if split is None:
        log.warning("no --split given: using every frame under %s, not Marigold-DC's 745-frame split", src)
        return [(p.parent.parent.name, p.stem) for p in sorted(src.glob("*/depth/*.png"))]
    frames = []
    for line in _need(split, "ScanNet split list").read_text().splitlines():
        parts = line.split()
        if not parts:
            continue
        first = Path(parts[0])  # "sceneXXXX_XX/frame" or "sceneXXXX_XX/color/frame.jpg ..."
        if inside(src, parts[0]) is None or first.parts[0] in ("..", "."):
            raise RawDataError(f"{split}: entry {parts[0]!r} is not a 'scene/frame' name (a path out of the scans "
                               "folder is refused)")
        frames.append((first.parts[0], first.stem))
    if not frames:
        raise RawDataError(f"{split} lists no frames")
    return frames


def _frame_file(folder: Path, frame: str, suffixes: tuple[str, ...], what: str) -> Path:
    """``folder/<frame><suffix>``, the frame named as listed or in the other style: ScanNet's
    exporter writes ``343.png``, Marigold-DC's copy ``0343.png``."""
    names = [frame]
    if frame.isascii() and frame.isdigit():
        names += [str(int(frame)), f"{int(frame):04d}"]
    for name in dict.fromkeys(names):
        for ext in suffixes:
            if (folder / f"{name}{ext}").is_file():
                return folder / f"{name}{ext}"
    others = ", ".join(dict.fromkeys(names[1:])) or "-"
    raise RawDataError(f"{what} not found: {folder / (frame + suffixes[0])} (nor as {others})")


def scannet(src: Path, split: Path | None = None, num_points: int = 500) -> Iterator[Sample]:
    """ScanNet frames: colour resized to 640x480 with Lanczos (Marigold-DC's script), depth
    uint16 mm at 640x480; frames named ``343`` or ``0343`` alike."""
    for scene, frame in _scannet_frames(src, split):
        base = src / scene
        rgb_img = Image.fromarray(read_rgb(_frame_file(base / "color", frame, (".jpg", ".png"), "ScanNet colour frame")))
        if rgb_img.size != SCANNET_SIZE:
            rgb_img = rgb_img.resize(SCANNET_SIZE, Image.LANCZOS)
        depth_file = _frame_file(base / "depth", frame, (".png",), "ScanNet depth frame")
        gt = read_png_depth(depth_file, 1000.0)
        if gt.shape[::-1] != SCANNET_SIZE:
            raise RawDataError(f"{depth_file} is {gt.shape[1]}x{gt.shape[0]}, expected 640x480")
        k_file = base / "intrinsic" / "intrinsic_depth.txt"
        k = read_intrinsics(k_file) if k_file.is_file() else None
        name = str(int(frame)) if frame.isascii() and frame.isdigit() else frame
        yield Sample(f"{scene}_{name}", np.asarray(rgb_img), sparse_from_gt(gt, num_points, SEED), gt, k)


def ibims(src: Path, num_points: int = 1000) -> Iterator[Sample]:
    """iBims-1 core set (100 images, 640x480): valid = mask_transp * mask_invalid * (depth != 0)."""
    files = sorted(src.rglob("*.mat"))
    if not files:
        raise RawDataError(f"no iBims-1 .mat files under {src}")
    for path in files:
        mat = _mat(path)
        if "data" not in mat:
            raise RawDataError(f"{path} has no 'data' struct")
        data = mat["data"]
        fields = getattr(data.dtype, "names", None) or ()
        missing = [k for k in ("rgb", "depth", "mask_invalid", "mask_transp") if k not in fields]
        if missing:
            raise RawDataError(f"{path}: the data struct lacks {missing} (has {list(fields)})")
        try:
            depth = np.asarray(data["depth"][0][0], np.float64)
            valid = (np.asarray(data["mask_transp"][0][0]) != 0) & (np.asarray(data["mask_invalid"][0][0]) != 0) & (depth != 0)
            rgb = np.asarray(data["rgb"][0][0])
            calib = np.asarray(data["calib"][0][0], np.float64).T if "calib" in fields else None  # stored transposed
        except (ValueError, TypeError, IndexError) as e:
            raise RawDataError(f"{path}: the data struct's fields are not arrays of the iBims-1 layout ({e})") from None
        if depth.ndim != 2 or rgb.shape != (*depth.shape, 3) or valid.shape != depth.shape:
            raise RawDataError(f"{path}: rgb {list(rgb.shape)}, depth {list(depth.shape)} and its masks do not agree "
                               "(need [H, W, 3], [H, W])")
        if calib is not None and calib.shape != (3, 3):
            raise RawDataError(f"{path}: calib is {list(calib.shape)}, not 3x3")
        gt = np.where(valid & np.isfinite(depth), depth, 0).astype(np.float32)
        yield Sample(path.stem, np.clip(rgb, 0, 255).astype(np.uint8), sparse_from_gt(gt, num_points, SEED), gt, calib)


def _resolve(root: Path, listed: str) -> Path:
    """A path from a VOID list, inside the release ``root``: relative to it, or with leading
    folders stripped (lists name ``void_release/void_1500/...`` or ``void_1500/...``). A path that
    leaves ``root`` (absolute, or ``..``) is refused: a list may not pull in files from elsewhere."""
    rel = Path(listed)
    if inside(root, listed) is None:
        raise RawDataError(f"VOID list entry {listed!r} points outside the release {root}: refused")
    for k in range(len(rel.parts)):
        candidate = inside(root, Path(*rel.parts[k:]))
        if candidate is not None and candidate.exists():
            return candidate
    raise RawDataError(f"VOID list entry {listed!r} not found under {root}")


def void(src: Path, density: int) -> Iterator[Sample]:
    """VOID test set at 150, 500 or 1500 points: the release's lists, PNG depth / 256."""
    root = src / f"void_{density}" if (src / f"void_{density}").is_dir() else src
    lists = {k: root / f"test_{k}.txt" for k in ("image", "sparse_depth", "ground_truth", "intrinsics")}
    for k in ("image", "sparse_depth", "ground_truth"):
        _need(lists[k], f"VOID test_{k}.txt")
    read = {k: [x.strip() for x in p.read_text().splitlines() if x.strip()] for k, p in lists.items() if p.is_file()}
    n = len(read["image"])
    if len(read["sparse_depth"]) != n or len(read["ground_truth"]) != n:
        raise RawDataError(f"VOID lists disagree under {root}: {n} images, {len(read['sparse_depth'])} sparse, "
                           f"{len(read['ground_truth'])} ground truth")
    release = src
    for i in range(n):
        image = _resolve(release, read["image"][i])
        k = read_intrinsics(_resolve(release, read["intrinsics"][i])) if "intrinsics" in read else None
        yield Sample(f"{image.parent.parent.name}_{image.stem}", read_rgb(image),
                     read_png_depth(_resolve(release, read["sparse_depth"][i]), 256.0),
                     read_png_depth(_resolve(release, read["ground_truth"][i]), 256.0), k)


def kitti(src: Path, window: int = 7, threshold: float = 1.5) -> Iterator[Sample]:
    """KITTI-DC ``val_selection_cropped`` (1000 images, 1216x352); LiDAR hints outlier-filtered."""
    root = next((p for p in (src / "depth_selection" / "val_selection_cropped", src / "val_selection_cropped", src)
                 if (p / "image").is_dir()), None)
    if root is None:
        raise RawDataError(f"no val_selection_cropped/image folder under {src}")
    images = sorted((root / "image").glob("*.png"))
    if not images:
        raise RawDataError(f"{root / 'image'} holds no PNG images")
    for image in images:
        if "_sync_image_" not in image.name:
            raise RawDataError(f"{image.name}: not a KITTI-DC selection name (…_sync_image_NNNNNNNNNN_image_0X.png)")
        hints = read_png_depth(root / "velodyne_raw" / image.name.replace("_sync_image_", "_sync_velodyne_raw_", 1), 256.0)
        gt = read_png_depth(root / "groundtruth_depth" / image.name.replace("_sync_image_", "_sync_groundtruth_depth_", 1), 256.0)
        k_file = root / "intrinsics" / f"{image.stem}.txt"
        k = read_intrinsics(k_file) if k_file.is_file() else None
        yield Sample(image.stem, read_rgb(image), filter_lidar_outliers(hints, window, threshold), gt, k)


def ddad(src: Path, window: int = 7, threshold: float = 1.5) -> Iterator[Sample]:
    """DDAD validation (front camera, 1936x1216) as pregenerated by VPP4DC; hints outlier-filtered."""
    root = next((p for p in (src / "pregenerated" / "val", src / "val", src) if (p / "gt").is_dir()), None)
    if root is None:
        raise RawDataError(f"no pregenerated/val/gt folder under {src}")
    names = sorted(p.stem for p in (root / "gt").glob("*.png"))
    if not names:
        raise RawDataError(f"{root / 'gt'} holds no PNG depth maps")
    for name in names:
        k_file = root / "intrinsics" / f"{name}.txt"
        k = read_intrinsics(k_file) if k_file.is_file() else None
        hints = read_png_depth(root / "hints" / f"{name}.png", 256.0)
        yield Sample(name, read_rgb(root / "rgb" / f"{name}.png"), filter_lidar_outliers(hints, window, threshold),
                     read_png_depth(root / "gt" / f"{name}.png", 256.0), k)


def synthetic(count: int = 16, size: tuple[int, int] = HELD_OUT_SIZE, num_points: int | None = None,
              seed: int = 0) -> Iterator[Sample]:
    """The demo's held-out rooms (``ssd_jax.synthetic.held_out_scene``: the scenes and points that
    ``python -m train.run`` scores with ``seed``, its run's), or with ``num_points`` seeded points of
    their GT instead of its 1% of the pixels."""
    for i in range(count):
        rgb, gt, sparse = held_out_scene(i, size, seed)
        yield Sample(f"{i:04d}", rgb, sparse if num_points is None else sparse_from_gt(gt, num_points, SEED), gt)
