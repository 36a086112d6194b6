"""Load an artefact of ``python -m ssd_jax.export`` and run it: only jax and numpy are needed.

    from ssd_jax import serving
    forward = serving.load("artefact/")
    depth = forward(images, sparse)   # [B, H, W, 3] uint8, [B, H, W] metres (0 = missing) -> [B, H, W] metres

Nothing of ssd-jax's model code (Flax, the networks, the checkpoint reader) is imported: the
forward is the artefact's serialised StableHLO, its weights are read from the safetensors file
with numpy. ``H, W`` are the artefact's (``forward.input_size``); the batch is any size.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

import numpy as np

FORMAT, VERSION = "ssd-jax-exported-forward", 1  # as ssd_jax.export writes
FORWARD_FILE, WEIGHTS_FILE, INFO_FILE = "forward.jaxexport", "weights.safetensors", "artefact.json"
_SAFETENSORS_DTYPES = {"F32": np.float32, "F16": np.float16, "F64": np.float64, "I32": np.int32, "I64": np.int64,
                       "U8": np.uint8, "BOOL": np.bool_}


class ArtefactError(ValueError):
    """A folder that is not a loadable artefact here (missing or damaged files, another jax, a
    platform it was not lowered for), or inputs it cannot take; the message names the file and why."""


def read_safetensors(path: Path) -> dict[str, np.ndarray]:
    """``{name: array}`` of a safetensors file (an 8-byte little-endian header length, a JSON
    header of dtypes, shapes and byte offsets, then the data), read with numpy alone."""
    try:
        data = memoryview(path.read_bytes())
    except OSError as e:
        raise ArtefactError(f"{path} cannot be read ({e.strerror or e})") from None
    try:
        (n,) = struct.unpack("<Q", data[:8])
        header = json.loads(bytes(data[8:8 + n]))
        body = data[8 + n:]
        out = {}
        for name, entry in header.items():
            if name == "__metadata__":
                continue
            start, end = entry["data_offsets"]
            dtype = np.dtype(_SAFETENSORS_DTYPES[entry["dtype"]]).newbyteorder("<")
            count = int(np.prod(entry["shape"], dtype=np.int64))
            if not 0 <= start <= end <= len(body) or end - start != count * dtype.itemsize:
                raise ValueError(f"{name}'s bytes {start}..{end} do not hold {entry['dtype']} {entry['shape']}")
            out[name] = np.frombuffer(body[start:end], dtype).reshape(entry["shape"]).astype(dtype.newbyteorder("="))
        return out
    except (struct.error, json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError) as e:
        raise ArtefactError(f"{path} is not a readable safetensors file ({e})") from None


def _platform() -> str:
    """This machine's platform as jax.export names it (``cpu``, ``cuda``, ``rocm``, ``tpu``)."""
    from jax import export as jax_export

    return jax_export.default_export_platform()


def _deserialize(path: Path, info: dict):
    """The ``jax.export.Exported`` in ``path``; a jax that cannot read it gives a named error."""
    import jax
    from jax import export as jax_export

    version = info.get("calling_convention_version")
    low, high = jax_export.minimum_supported_calling_convention_version, jax_export.maximum_supported_calling_convention_version
    if not isinstance(version, int) or not low <= version <= high:
        raise ArtefactError(f"{path} was exported by jax {info.get('jax_version')} (calling convention {version}); this "
                            f"jax {jax.__version__} reads conventions {low}..{high}: install a jax that reads it, or "
                            "export it again with this one")
    try:
        return jax_export.deserialize(bytearray(path.read_bytes()))
    except Exception as e:  # flatbuffer or version errors of another jax: one line naming the file
        raise ArtefactError(f"{path} cannot be read by jax {jax.__version__} (it was exported by jax "
                            f"{info.get('jax_version')}): {type(e).__name__}: {e}") from None


class Forward:
    """The loaded artefact: ``forward(images [B, H, W, 3] uint8, sparse [B, H, W] float32 metres) ->
    depth [B, H, W] float32 metres``. ``info``: its ``artefact.json``; ``platforms``: those it was
    lowered for; ``input_size``: (H, W)."""

    def __init__(self, folder: Path, exported: Any, weights: list, info: dict):
        import jax

        self.folder, self.info, self.exported = folder, info, exported
        self.platforms = tuple(exported.platforms)
        self.input_size = tuple(int(d) for d in exported.in_avals[-2].shape[1:3])  # the images' [B, H, W, 3]
        self.min_points = int(info.get("min_points", 2))
        self._weights = [jax.device_put(w) for w in weights]
        self._call = jax.jit(exported.call)

    def __call__(self, images: Any, sparse: Any) -> np.ndarray:
        return self.predict(images, sparse)[0]

    def predict(self, images: Any, sparse: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(depth [B, H, W] float32 metres, relative [B, H, W] in [-1, 1] before the fit,
        degenerate [B] bool)``; ``degenerate``: the prediction was constant over the sample's points,
        and its depth is their mean. A single ``[H, W, 3]`` image with an ``[H, W]`` map is one
        sample, returned without the batch axis."""
        images, sparse = np.asarray(images), np.asarray(sparse)
        single = images.ndim == 3
        if single:
            images, sparse = images[None], sparse[None]
        h, w = self.input_size
        if images.dtype != np.uint8 or images.ndim != 4 or images.shape[1:] != (h, w, 3):
            raise ArtefactError(f"images must be uint8 [B, {h}, {w}, 3] (this artefact's size, {w}x{h}); got "
                                f"{images.dtype} {list(images.shape)}")
        if sparse.shape != images.shape[:3] or not np.issubdtype(sparse.dtype, np.number):
            raise ArtefactError(f"sparse must be numbers [B, {h}, {w}] metres as the images; got {sparse.dtype} "
                                f"{list(sparse.shape)}")
        if len(images) == 0:
            raise ArtefactError("the batch is empty: no images")
        sparse = sparse.astype(np.float32)
        counts = (np.isfinite(sparse) & (sparse > 0)).reshape(len(sparse), -1).sum(1)
        few = np.nonzero(counts < self.min_points)[0]
        if len(few):
            raise ArtefactError(f"sample {int(few[0])} has {int(counts[few[0]])} valid point(s); at least "
                                f"{self.min_points} are needed to fit scale and shift")
        outputs = tuple(np.asarray(o) for o in self._call(self._weights, images, sparse))
        return tuple(o[0] for o in outputs) if single else outputs


def load(folder: str | Path) -> Forward:
    """The artefact in ``folder`` (``python -m ssd_jax.export``'s ``--out``), its weights on the
    default device. ``ArtefactError`` names the file and the problem: a missing or damaged file,
    an artefact of another jax, or one not lowered for this machine's platform."""
    folder = Path(folder)
    paths = {name: folder / name for name in (INFO_FILE, FORWARD_FILE, WEIGHTS_FILE)}
    missing = [str(p) for p in paths.values() if not p.is_file()]
    if missing:
        raise ArtefactError(f"{folder} is not an ssd-jax artefact: {', '.join(missing)} missing (python -m ssd_jax.export "
                            "writes them)")
    try:
        info = json.loads(paths[INFO_FILE].read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ArtefactError(f"{paths[INFO_FILE]} is not readable JSON ({e})") from None
    if not isinstance(info, dict) or info.get("format") != FORMAT:
        raise ArtefactError(f"{paths[INFO_FILE]} is not an ssd-jax artefact's record")
    if not isinstance(info.get("platforms"), list) or not isinstance(info.get("weights"), list):
        raise ArtefactError(f"{paths[INFO_FILE]} lacks the artefact's platforms or weight names")
    if info.get("version") != VERSION:
        raise ArtefactError(f"{paths[INFO_FILE]} is version {info.get('version')} of the artefact; this ssd-jax reads "
                            f"version {VERSION}")
    here = _platform()
    if here not in info["platforms"]:
        raise ArtefactError(f"{folder} was lowered for {', '.join(info['platforms']) or 'no platform'}, not for "
                            f"this machine's {here}: export it with --platforms {here}")
    exported = _deserialize(paths[FORWARD_FILE], info)
    stored = read_safetensors(paths[WEIGHTS_FILE])
    names = info["weights"]
    if len(exported.in_avals) < 3 or len(exported.in_avals[-2].shape) != 4:
        raise ArtefactError(f"{paths[FORWARD_FILE]} is not an ssd-jax forward (weights, images, sparse)")
    absent = [n for n in names if n not in stored]
    if absent or len(names) != len(exported.in_avals) - 2:
        raise ArtefactError(f"{paths[WEIGHTS_FILE]} does not hold the forward's weights "
                            f"({len(absent)} of {len(names)} missing, e.g. {absent[:1]})")
    weights = [stored[n] for n in names]
    for name, array, aval in zip(names, weights, exported.in_avals):
        if tuple(array.shape) != tuple(aval.shape) or array.dtype != aval.dtype:
            raise ArtefactError(f"{paths[WEIGHTS_FILE]}: {name} is {array.dtype} {list(array.shape)}, the forward takes "
                                f"{aval.dtype} {list(aval.shape)}")
    return Forward(folder, exported, weights, info)
