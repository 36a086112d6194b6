"""The evaluation protocols: how each benchmark's images are processed and where they are scored.

Two protocols, chosen at ``eval.prepare --protocol`` and written into the prepared folder's
``meta.json`` (``eval.run`` reads it from there and copies it into its results):

- ``paper`` (default), Marigold-SSD's Sec. 4: the indoor sets processed at 640x480 (their native
  size), NYUv2 from the official labelled set's 640x480 images with the prediction downscaled to
  320x240 and centre-cropped to 304x228 for scoring, KITTI-DC at 1216x352, DDAD processed at
  768x480 and upsampled back to 1936x1216;
- ``marigold-dc``, Marigold-DC's scripts: as above but NYUv2 from the 304x228 bundles, processed at
  768 (upscaled), and DDAD processed with its longer side at 768 (768x482, padded to 488).

A prediction is made at the prepared image's resolution (``Pipeline`` resizes back from the
processing size); :meth:`Protocol.to_gt_grid` then maps it onto the GT grid when the protocol
scores elsewhere (NYUv2, paper protocol).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np
from PIL import Image

from ssd_jax.sizes import format_size

PROTOCOLS = ("paper", "marigold-dc")
DEFAULT = "paper"

# NYUv2: 640x480 -> 320x240 (half) -> centre crop 304x228 (the sparse-to-dense convention the
# Marigold-DC bundles were made with): rows 6..233, columns 8..311 of the 320x240 image.
NYU_HALF = (240, 320)
NYU_CROP = (6, 8, 228, 304)  # top, left, height, width


class ProtocolError(ValueError):
    """A protocol name or a ``meta.json`` protocol entry that is not valid; the message names it."""


@dataclasses.dataclass(frozen=True)
class Protocol:
    """One dataset's protocol. Sizes are (H, W) pixels."""

    name: str
    processing_resolution: int = 0  # longer side; 0 = the image's own size
    processing_size: tuple[int, int] | None = None  # (H, W), an explicit size instead (DDAD: (480, 768), i.e. 768x480)
    eval_resize: tuple[int, int] | None = None  # the prediction resized to this before scoring
    eval_crop: tuple[int, int, int, int] | None = None  # then cropped: top, left, height, width
    description: str = ""

    def __post_init__(self):
        def ints(value, n, low):
            return (isinstance(value, tuple) and len(value) == n
                    and all(isinstance(v, int) and not isinstance(v, bool) and v >= low for v in value))

        checks = {"name": isinstance(self.name, str), "description": isinstance(self.description, str),
                  "processing_resolution": isinstance(self.processing_resolution, int)
                  and not isinstance(self.processing_resolution, bool) and self.processing_resolution >= 0,
                  "processing_size": self.processing_size is None or ints(self.processing_size, 2, 1),
                  "eval_resize": self.eval_resize is None or ints(self.eval_resize, 2, 1),
                  "eval_crop": self.eval_crop is None or (ints(self.eval_crop, 4, 0) and min(self.eval_crop[2:]) >= 1)}
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ProtocolError(f"protocol {bad[0]}={getattr(self, bad[0])!r} is not valid")

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any]) -> Protocol:
        """The protocol of a prepared folder's ``meta.json``; folders prepared before protocols
        were recorded: Marigold-DC's, at their ``processing_resolution``."""
        raw = meta.get("protocol")
        if raw is None:
            resolution = meta.get("processing_resolution", 768)
            if not isinstance(resolution, int) or isinstance(resolution, bool):
                raise ProtocolError(f"meta.json 'processing_resolution' must be an integer, got {resolution!r}")
            return cls("marigold-dc", resolution, description="prepared before protocols were recorded (Marigold-DC's)")
        if not isinstance(raw, Mapping):
            raise ProtocolError(f"meta.json 'protocol' must be an object, got {type(raw).__name__}")
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(raw) - fields)
        if unknown:
            raise ProtocolError(f"meta.json 'protocol' has unknown keys {unknown}")
        try:
            return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in raw.items()})
        except ProtocolError as e:
            raise ProtocolError(f"meta.json 'protocol': {e}") from None
        except TypeError as e:
            raise ProtocolError(f"meta.json 'protocol' is not valid: {e}") from None

    def check_image(self, image_hw: tuple[int, int]) -> None:
        """Refuse an ``eval_resize`` beyond 4x the image's size (a hand-edited meta.json could make
        every prediction gigabytes) and an ``eval_crop`` outside the grid it crops."""
        grid = tuple(self.eval_resize) if self.eval_resize is not None else tuple(image_hw)
        if self.eval_resize is not None and any(r > 4 * i for r, i in zip(grid, image_hw)):
            raise ProtocolError(f"protocol eval_resize {format_size(grid)} is beyond 4x the {format_size(image_hw)} image")
        if self.eval_crop is not None:
            top, left, h, w = self.eval_crop
            if top + h > grid[0] or left + w > grid[1]:
                raise ProtocolError(f"protocol eval_crop {w}x{h} at (top {top}, left {left}) does not fit the "
                                    f"{format_size(grid)} grid it crops")

    def gt_size(self, image_hw: tuple[int, int]) -> tuple[int, int]:
        """The size the GT must have for an image of ``image_hw``."""
        if self.eval_crop is not None:
            return self.eval_crop[2], self.eval_crop[3]
        return self.eval_resize if self.eval_resize is not None else tuple(image_hw)

    def to_gt_grid(self, pred: np.ndarray) -> np.ndarray:
        """``[H, W]`` metres at the image's resolution -> ``[h, w]`` at the GT's. The resize is
        bilinear with antialiasing (PIL, float), as the 304x228 NYUv2 GT was made."""
        pred = np.asarray(pred, np.float32)
        if self.eval_resize is not None and pred.shape != tuple(self.eval_resize):
            h, w = self.eval_resize
            pred = np.asarray(Image.fromarray(pred).resize((w, h), Image.BILINEAR), np.float32)
        if self.eval_crop is not None:
            top, left, h, w = self.eval_crop
            if top + h > pred.shape[0] or left + w > pred.shape[1]:
                raise ProtocolError(f"cannot crop {w}x{h} at (top {top}, left {left}) from a "
                                    f"{format_size(pred.shape)} prediction")
            pred = pred[top:top + h, left:left + w]
        return pred


    def points_to_image(self, sparse_gt: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
        """Sparse points on the GT grid ``[h, w]`` (metres, 0 = none) -> the same points on the
        image grid ``image_hw``: each lands on the top-left pixel of the block of image pixels its
        GT pixel was made from (undoing the crop, then the resize)."""
        sparse_gt = np.asarray(sparse_gt, np.float32)
        if sparse_gt.shape != self.gt_size(image_hw):
            raise ProtocolError(f"points on a {format_size(sparse_gt.shape)} grid, but the {self.name} "
                                f"protocol scores at {format_size(self.gt_size(image_hw))}")
        if sparse_gt.shape == tuple(image_hw):
            return sparse_gt
        top, left = self.eval_crop[:2] if self.eval_crop is not None else (0, 0)
        rh, rw = self.eval_resize if self.eval_resize is not None else tuple(image_hw)
        ys, xs = np.nonzero(sparse_gt > 0)
        out = np.zeros(tuple(image_hw), np.float32)
        out[(ys + top) * image_hw[0] // rh, (xs + left) * image_hw[1] // rw] = sparse_gt[ys, xs]
        return out


def nyu_hints_to_full(hints: np.ndarray) -> np.ndarray:
    """``[228, 304]`` hints (metres, 0 = none) of the 304x228 crop -> ``[480, 640]`` hints: each
    lands on the top-left pixel of the 2x2 block of the 640x480 image it was taken from
    (row ``2 (y + 6)``, column ``2 (x + 8)``)."""
    return protocol_for("nyu", "paper").points_to_image(hints, (2 * NYU_HALF[0], 2 * NYU_HALF[1]))


def _table() -> dict[str, dict[str, Protocol]]:
    def native(text: str) -> dict[str, Protocol]:  # processed and scored at the image's own size
        return {p: Protocol(p, 0, description=text) for p in PROTOCOLS}

    nyu_paper = Protocol("paper", 0, eval_resize=NYU_HALF, eval_crop=NYU_CROP,
                         description="NYUv2 test (654), the official 640x480 images, 500 bundle hints mapped to "
                                     "640x480; prediction downscaled to 320x240 and cropped to 304x228 for scoring")
    nyu_dc = Protocol("marigold-dc", 768, description="NYUv2 test (654) from the 304x228 bundles, 500 hints, "
                                                      "processed at 768 (upscaled)")
    ddad = "DDAD val (VPP4DC pregenerated), 1936x1216, hints outlier-filtered (7x7, 1.5 m)"
    return {
        "nyu": {"paper": nyu_paper, "marigold-dc": nyu_dc},
        "scannet": native("ScanNet, Marigold-DC's 745 frames, colour Lanczos to 640x480, 500 points of GT"),
        "ibims": native("iBims-1 core (100), 640x480, 1000 points of GT"),
        "void150": native("VOID test (800), 640x480, the release's 150-point maps"),
        "void500": native("VOID test (800), 640x480, the release's 500-point maps"),
        "void1500": native("VOID test (800), 640x480, the release's 1500-point maps"),
        "kitti": native("KITTI-DC val_selection_cropped (1000), 1216x352, velodyne_raw outlier-filtered"),
        "ddad": {"paper": Protocol("paper", 0, processing_size=(480, 768), description=ddad + "; processed at 768x480"),
                 "marigold-dc": Protocol("marigold-dc", 768, description=ddad + "; longer side to 768")},
        "synthetic": native("ray-cast rooms (by default the demo's held-out scenes and points)"),
    }


TABLE = _table()


def protocol_for(dataset: str, name: str = DEFAULT) -> Protocol:
    if name not in PROTOCOLS:
        raise ProtocolError(f"unknown protocol {name!r} (choose from {', '.join(PROTOCOLS)})")
    if dataset not in TABLE:
        raise ProtocolError(f"no protocol for dataset {dataset!r}")
    return TABLE[dataset][name]
