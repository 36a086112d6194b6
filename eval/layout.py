"""The common evaluation layout that ``eval.prepare`` writes and ``eval.run`` reads.

    DIR/meta.json            {"dataset", "protocol" (eval.protocols), "processing_resolution", "count", ...}
    DIR/rgb/<name>.png       uint8 RGB
    DIR/sparse/<name>.npy    [H, W] float32 metres, 0 = missing (the benchmark's condition)
    DIR/gt/<name>.npy        [H, W] float32 metres, 0 = missing; [h, w] where the protocol scores on
                             another grid (NYUv2, paper protocol: 304x228 for 640x480 images)
    DIR/intrinsics/<name>.txt  optional 3x3 camera matrix
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import shutil
from pathlib import Path

import numpy as np
from PIL import Image

from ssd_jax.runtime.reading import read_json_object, read_npy, read_rgb

from .protocols import Protocol, ProtocolError


class LayoutError(ValueError):
    """An evaluation folder that is missing, incomplete or inconsistent; the message names it."""


@dataclasses.dataclass
class Sample:
    name: str
    rgb: np.ndarray  # [H, W, 3] uint8
    sparse: np.ndarray  # [H, W] float32 metres, 0 = missing
    gt: np.ndarray  # [H, W] float32 metres, 0 = missing
    intrinsics: np.ndarray | None = None  # [3, 3]


def _atomic(path: Path, write) -> None:
    """``write(file object)`` into memory, then a temporary file renamed: no half-written file is
    left, and a full disk is an ``OSError`` naming ``path`` (numpy's and PIL's own short writes
    say neither)."""
    buffer = io.BytesIO()
    write(buffer)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(buffer.getvalue())
        os.replace(tmp, path)
    except OSError as e:
        raise OSError(e.errno, e.strerror or str(e), str(path)) from None
    finally:
        tmp.unlink(missing_ok=True)


PARTIAL_MARK = ".ssd-jax-prepare-partial"  # an eval.prepare in progress (meta.json marks a finished one)


def check_new_layout(root: Path) -> None:
    """``root`` may be written by eval.prepare: new, empty, or an unfinished prepare's (its mark).
    A finished set (meta.json) or a folder holding other files is refused by name."""
    if root.exists() and not root.is_dir():
        raise LayoutError(f"--out {root} is a file, not a folder")
    if (root / "meta.json").exists():
        raise LayoutError(f"{root} already holds a prepared dataset (meta.json): choose another --out "
                          "or remove it first")
    entries = sorted(p.name for p in root.iterdir()) if root.is_dir() else []
    if entries and PARTIAL_MARK not in entries:
        raise LayoutError(f"--out {root} holds files eval.prepare did not write ({', '.join(entries[:3])}"
                          f"{', ...' if len(entries) > 3 else ''}): give a new or empty folder")


class LayoutWriter:
    """Writes samples one by one; ``close()`` writes ``meta.json`` (its presence marks a complete set)."""

    def __init__(self, root: str | Path, dataset: str, protocol: Protocol, **meta):
        self.root = Path(root)
        self.protocol = protocol
        check_new_layout(self.root)
        self._existed = self.root.is_dir() and not (self.root / PARTIAL_MARK).exists()  # a user's empty folder
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / PARTIAL_MARK).write_text("an eval.prepare in progress: rerun it to start again\n")
        for sub in ("rgb", "sparse", "gt", "intrinsics"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        self.meta = {"dataset": dataset, "protocol": protocol.to_dict(),
                     "processing_resolution": protocol.processing_resolution, **meta}
        self.count = 0
        self.points: list[int] = []
        self._names: set[str] = set()

    def write(self, s: Sample) -> None:
        if s.name in self._names:
            raise LayoutError(f"two samples of the release are named {s.name!r} (the same frame listed twice, or "
                              "two files of one name): the second would replace the first")
        self._names.add(s.name)
        h, w = s.sparse.shape
        gt_hw = self.protocol.gt_size((h, w))
        if s.rgb.shape != (h, w, 3) or s.rgb.dtype != np.uint8 or s.gt.shape != gt_hw:
            raise LayoutError(f"sample {s.name}: rgb {s.rgb.shape} {s.rgb.dtype}, sparse {s.sparse.shape} and "
                              f"gt {s.gt.shape} do not agree (need [H, W, 3] uint8, [H, W], {list(gt_hw)})")
        _atomic(self.root / "rgb" / f"{s.name}.png", lambda f: Image.fromarray(s.rgb).save(f, format="PNG"))
        for sub, arr in (("sparse", s.sparse), ("gt", s.gt)):
            arr = np.where(np.isfinite(arr) & (arr > 0), arr, 0).astype(np.float32)
            _atomic(self.root / sub / f"{s.name}.npy", lambda f, a=arr: np.save(f, a))
        if s.intrinsics is not None:
            _atomic(self.root / "intrinsics" / f"{s.name}.txt", lambda f: np.savetxt(f, np.asarray(s.intrinsics, np.float64)))
        self.count += 1
        self.points.append(int((s.sparse > 0).sum()))

    def close(self) -> dict:
        pts = np.asarray(self.points or [0])
        self.meta.update(count=self.count, sparse_points={"min": int(pts.min()), "median": float(np.median(pts)),
                                                          "max": int(pts.max())})
        _atomic(self.root / "meta.json", lambda f: f.write(json.dumps(self.meta, indent=2).encode()))
        (self.root / PARTIAL_MARK).unlink(missing_ok=True)
        return self.meta

    def discard(self) -> None:
        """Remove what this writer wrote (the folder was new, empty or an unfinished prepare's); a
        user's empty folder stays, empty."""
        if not self._existed:
            shutil.rmtree(self.root, ignore_errors=True)
            return
        for entry in self.root.iterdir():
            shutil.rmtree(entry, ignore_errors=True) if entry.is_dir() else entry.unlink(missing_ok=True)


class EvalSet:
    """Reads a prepared folder: ``names``, ``meta`` and ``load(name) -> Sample``."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        meta = self.root / "meta.json"
        if not self.root.is_dir():
            raise LayoutError(f"{self.root} does not exist" if not self.root.exists() else f"{self.root} is not a folder")
        if not meta.is_file():
            raise LayoutError(f"{self.root} is not a prepared evaluation folder (no meta.json): "
                              "run python -m eval.prepare first")
        self.meta = read_json_object(meta, LayoutError)
        try:
            self.protocol = Protocol.from_meta(self.meta)
        except ProtocolError as e:
            raise LayoutError(f"{meta}: {e}") from None
        self.names = sorted(p.stem for p in (self.root / "rgb").glob("*.png"))
        if not self.names:
            raise LayoutError(f"{self.root / 'rgb'} holds no images")
        for sub in ("sparse", "gt"):
            missing = [n for n in self.names if not (self.root / sub / f"{n}.npy").is_file()]
            if missing:
                raise LayoutError(f"{len(missing)} image(s) have no {sub}/<name>.npy, e.g. {self.root / sub / missing[0]}.npy")

    def _array(self, sub: str, name: str) -> np.ndarray:
        path = self.root / sub / f"{name}.npy"
        arr = read_npy(path, LayoutError)
        if arr.ndim != 2 or not np.issubdtype(arr.dtype, np.number):
            raise LayoutError(f"{path} is not a [H, W] array of metres")
        return arr.astype(np.float32)

    @property
    def dataset(self) -> str:
        return self.meta.get("dataset", self.root.name)

    def __len__(self) -> int:
        return len(self.names)

    def load(self, name: str) -> Sample:
        """Raises :class:`LayoutError` naming the file for an unreadable or mis-shaped sample."""
        path = self.root / "rgb" / f"{name}.png"
        rgb = read_rgb(path, LayoutError)
        sparse, gt = (self._array(sub, name) for sub in ("sparse", "gt"))
        try:
            self.protocol.check_image(rgb.shape[:2])
        except ProtocolError as e:
            raise LayoutError(f"{self.root / 'meta.json'}: {e}") from None
        if sparse.shape != rgb.shape[:2] or gt.shape != self.protocol.gt_size(rgb.shape[:2]):
            raise LayoutError(f"{name}: rgb {rgb.shape[:2]}, sparse {sparse.shape}, gt {gt.shape} do not agree "
                              f"(the {self.protocol.name} protocol scores at {self.protocol.gt_size(rgb.shape[:2])})")
        k = self.root / "intrinsics" / f"{name}.txt"
        intrinsics = None
        if k.is_file():
            try:
                intrinsics = np.loadtxt(k).reshape(3, 3)
            except ValueError as e:  # not numbers, or not 9 of them
                raise LayoutError(f"{k} is not a 3x3 camera matrix ({e})") from None
        return Sample(name, rgb, sparse, gt, intrinsics)
