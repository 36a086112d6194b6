"""Read and write diffusers model folders: ``config.json`` + safetensors weights.

Reads ``diffusion_pytorch_model.safetensors``, a variant such as
``diffusion_pytorch_model.fp16.safetensors``, and sharded checkpoints described by
``diffusion_pytorch_model.safetensors.index[.variant].json``. Tensors are read lazily, one at a
time, with numpy (bf16 via ml_dtypes), so no torch is needed to read.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np
from safetensors import safe_open
from safetensors.numpy import save_file

from ssd_jax.runtime import reading
from ssd_jax.runtime.paths import inside

WEIGHTS = "diffusion_pytorch_model"
_VARIANT_RE = re.compile(rf"^{WEIGHTS}\.(?:safetensors\.index\.)?([A-Za-z0-9_]+)\.(?:safetensors|json)$")


class CheckpointFormatError(ValueError):
    """A model folder is missing, incomplete or not in the diffusers safetensors format."""


def _variant_name(name: str, variant: str | None) -> str:
    """diffusers' ``_add_variant``: insert the variant before the last extension."""
    if not variant:
        return name
    parts = name.split(".")
    return ".".join(parts[:-1] + [variant, parts[-1]])


class LazyStateDict(Mapping[str, Any]):
    """Read-only ``{torch key: np.ndarray}`` over one or more safetensors files."""

    def __init__(self, files: Mapping[str, Path]):
        self._files = dict(files)  # key -> file

    def __getitem__(self, key: str) -> np.ndarray:
        path = self._files[key]
        with safe_open(str(path), framework="np") as f:
            return f.get_tensor(key)

    def __iter__(self) -> Iterator[str]:
        return iter(self._files)

    def __len__(self) -> int:
        return len(self._files)

    @property
    def files(self) -> list[Path]:
        return sorted(set(self._files.values()))


# The dtypes a diffusers checkpoint stores weights in (read with numpy; BF16 via ml_dtypes).
READABLE_DTYPES = ("F32", "F16", "BF16", "F64")


def _keys_of(path: Path) -> list[str]:
    """The tensor names of a safetensors file, after its header is checked: every tensor of a
    float dtype numpy reads (safetensors itself checks each tensor's bytes lie in the file)."""
    try:
        with safe_open(str(path), framework="np") as f:
            keys = list(f.keys())
            dtypes = {k: f.get_slice(k).get_dtype() for k in keys}
    except Exception as e:  # safetensors raises its own error types for corrupt headers
        raise CheckpointFormatError(f"{path} is not a readable safetensors file: {e}") from None
    odd = {k: d for k, d in dtypes.items() if d not in READABLE_DTYPES}
    if odd:
        k = sorted(odd)[0]
        raise CheckpointFormatError(f"{path}: tensor {k} is stored as {odd[k]}; weights are read in "
                                    f"{', '.join(READABLE_DTYPES)} ({len(odd)} tensor(s) in other dtypes)")
    return keys


def read_config(folder: str | Path) -> dict:
    folder = Path(folder)
    if not folder.is_dir():
        raise CheckpointFormatError(f"model folder {folder} does not exist")
    cfg = folder / "config.json"
    if not cfg.is_file():
        raise CheckpointFormatError(f"{folder} has no config.json: not a diffusers model folder")
    return read_json_object(cfg)


def read_json_object(cfg: Path) -> dict:
    """A JSON file holding an object; anything else raises :class:`CheckpointFormatError` naming it."""
    return reading.read_json_object(cfg, CheckpointFormatError)


def find_weights(folder: str | Path, variant: str | None = None) -> LazyStateDict:
    """Locate the weights of a diffusers model folder and index their tensors.

    With ``variant=None`` the plain files are used; if only one variant exists (e.g. only
    ``*.fp16.safetensors``), that one. A sharded index must list only existing shard files and
    each key must be in its shard.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise CheckpointFormatError(f"model folder {folder} does not exist")
    candidates = [variant] if variant is not None else [None]
    if variant is None:
        plain = [folder / f"{WEIGHTS}.safetensors", folder / f"{WEIGHTS}.safetensors.index.json"]
        if not any(p.is_file() for p in plain):
            found = sorted({m.group(1) for p in folder.iterdir() if (m := _VARIANT_RE.match(p.name))})
            if len(found) == 1:
                candidates = found
            elif len(found) > 1:
                raise CheckpointFormatError(f"{folder} holds several weight variants {found}: choose one")
    for v in candidates:
        single = folder / _variant_name(f"{WEIGHTS}.safetensors", v)
        index = folder / _variant_name(f"{WEIGHTS}.safetensors.index.json", v)
        if single.is_file():
            return LazyStateDict({k: single for k in _keys_of(single)})
        if index.is_file():
            return _read_index(index)
    others = sorted(p.name for p in folder.iterdir())
    hint = " (PyTorch .bin weights are not read: re-save them with safetensors)" if any(
        n.endswith(".bin") for n in others) else ""
    raise CheckpointFormatError(
        f"no {_variant_name(WEIGHTS + '.safetensors', variant)} (or sharded index) in {folder}{hint}; found: {others}")


def _read_index(index: Path) -> LazyStateDict:
    weight_map = read_json_object(index).get("weight_map")
    if not isinstance(weight_map, dict) or not all(isinstance(v, str) for v in weight_map.values()):
        raise CheckpointFormatError(f"{index} is not a valid safetensors index (no 'weight_map' of key -> shard file)")
    files: dict[str, Path] = {}
    by_shard: dict[str, list[str]] = {}
    for key, shard in weight_map.items():
        by_shard.setdefault(shard, []).append(key)
    for shard, keys in by_shard.items():
        path = inside(index.parent, shard)
        if path is None or Path(shard).name != shard:
            raise CheckpointFormatError(f"{index} names shard {shard!r}, which is not a file name in {index.parent}: "
                                        "an index may only name shards beside it")
        if not path.is_file():
            raise CheckpointFormatError(f"shard {shard} listed in {index.name} is missing from {index.parent}")
        present = set(_keys_of(path))
        absent = [k for k in keys if k not in present]
        if absent:
            raise CheckpointFormatError(f"shard {shard} lacks {len(absent)} key(s) its index lists, e.g. {absent[:3]}")
        files.update({k: path for k in keys})
    return LazyStateDict(files)


def write_model_folder(folder: str | Path, config: Mapping[str, Any], state: Mapping[str, np.ndarray]) -> Path:
    """Write ``config.json`` and ``diffusion_pytorch_model.safetensors`` into ``folder``.

    Each file is written to a temporary name and renamed, so an interrupted write never leaves
    a half-written file under the real name (nor clobbers the old one).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    _atomic_write(folder / f"{WEIGHTS}.safetensors", lambda p: save_file(dict(state), p, metadata={"format": "pt"}))
    _atomic_write(folder / "config.json", lambda p: Path(p).write_text(json.dumps(dict(config), indent=2) + "\n"))
    return folder


def _atomic_write(path: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
