"""Reading a user's file with one named error: a JSON object, one ``.npy`` array, an RGB image.

Each reader raises the caller's exception class (``error``) with a one-line message that names
the file and the problem, so every CLI reports a bad file the same way. Nothing here writes.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

MAX_JSON_BYTES = 64 * 2**20  # a config, a record, a safetensors index: kilobytes to a few MiB


def read_json_object(path: str | Path, error: type[Exception] = ValueError, what: str = "") -> dict[str, Any]:
    """A JSON file holding an object -> the dict; unreadable, not JSON, or not an object -> ``error``."""
    path = Path(path)
    name = f"{what} {path}" if what else str(path)
    try:
        size = path.stat().st_size
    except OSError as e:
        raise error(f"{name} cannot be read ({e.strerror or e})") from None
    if size > MAX_JSON_BYTES:
        raise error(f"{name} is {size / 2**20:.0f} MiB: not a config or record this tool reads "
                    f"(at most {MAX_JSON_BYTES // 2**20} MiB)")
    try:
        raw = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise error(f"{name} is not valid JSON: {e}") from None
    except ValueError as e:  # e.g. an integer of more than 4300 digits
        raise error(f"{name} is not valid JSON: {str(e).splitlines()[0][:120]}") from None
    except RecursionError:
        raise error(f"{name} is not valid JSON: nested too deeply") from None
    except OSError as e:
        raise error(f"{name} cannot be read ({e.strerror or e})") from None
    if not isinstance(raw, dict):
        raise error(f"{name} holds a JSON {type(raw).__name__}, not an object")
    return raw


def read_npy(path: str | Path, error: type[Exception] = ValueError, what: str = "") -> np.ndarray:
    """One ``.npy`` array (no pickles); missing, unreadable, truncated or an ``.npz`` -> ``error``."""
    path = Path(path)
    name = f"{what} {path}" if what else str(path)
    if not path.is_file():
        raise error(f"{name} does not exist")
    problem = _npy_header_problem(path)
    if problem:
        raise error(f"{name} is not a .npy array this tool reads ({problem})")
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise error(f"{name} is not a .npy array ({e})") from None
    if not isinstance(arr, np.ndarray):  # np.load returns an NpzFile for an .npz archive
        arr.close()
        raise error(f"{name} is an .npz archive, not one .npy array")
    return arr


MAX_ARRAY_ELEMENTS = 2**28  # a depth map of 16384 x 16384; a header claiming more is refused unread


def _npy_header_problem(path: Path) -> str | None:
    """What is wrong with a ``.npy`` header, checked before any array is allocated: a claimed size
    beyond :data:`MAX_ARRAY_ELEMENTS` or beyond what the file holds, an object (pickle) dtype.
    None for a sound header, and for a file that is not a ``.npy`` at all (``np.load`` names it)."""
    from numpy.lib import format as npy

    try:
        with open(path, "rb") as f:
            if f.read(6) != npy.MAGIC_PREFIX:
                return None  # an .npz, or not numpy's: np.load says which
            f.seek(0)
            version = npy.read_magic(f)
            reader = npy.read_array_header_1_0 if version == (1, 0) else npy.read_array_header_2_0
            shape, _, dtype = reader(f, max_header_size=10_000)
            offset = f.tell()
    except (ValueError, OSError, SyntaxError) as e:
        return f"a damaged header: {str(e).splitlines()[0][:120] if str(e) else type(e).__name__}"
    if dtype.hasobject:
        return "it holds Python objects (a pickle), which are not read"
    count = int(np.prod(shape, dtype=np.float64)) if shape else 1
    if count > MAX_ARRAY_ELEMENTS:
        return f"its header claims shape {tuple(shape)}, more than {MAX_ARRAY_ELEMENTS} elements"
    need, have = offset + count * dtype.itemsize, path.stat().st_size
    if have < need:
        return f"its header claims shape {tuple(shape)} {dtype} ({need} bytes), the file holds {have}: truncated"
    return None


def read_rgb(path: str | Path, error: type[Exception] = ValueError, what: str = "") -> np.ndarray:
    """An image file -> ``[H, W, 3]`` uint8, turned upright by its EXIF orientation (as diffusers'
    ``load_image``). 16-bit greyscale is scaled to 8 bit, a float image in [0, 1] to [0, 255]
    (see :func:`pil_to_rgb`); an image beyond PIL's decompression-bomb limit is refused."""
    from PIL import Image

    path = Path(path)
    name = f"{what} {path}" if what else str(path)
    if not path.is_file():
        raise error(f"{name} does not exist")
    try:
        with Image.open(path) as im:
            im.load()
            return pil_to_rgb(im)
    except Image.DecompressionBombError as e:
        raise error(f"{name} is refused: {e}") from None
    except (OSError, ValueError, SyntaxError) as e:  # UnidentifiedImageError is an OSError; so is truncation
        raise error(f"{name} is not a readable image ({e})") from None


def pil_to_rgb(image) -> np.ndarray:
    """A PIL image -> ``[H, W, 3]`` uint8, after its EXIF orientation is applied. Greyscale of more
    than 8 bits is scaled, not clipped as ``convert("RGB")`` would: 16-bit (PNG mode ``I;16``, or
    ``I`` within [0, 65535]) by /257, float (TIFF mode ``F``) in [0, 1] by x255. Other float or
    32-bit ranges raise ``ValueError`` naming the range: their scale is not known."""
    from PIL import ImageOps

    image = ImageOps.exif_transpose(image)
    if image.mode.startswith("I;16") or image.mode in ("I", "F"):
        arr = np.asarray(image).astype(np.float64)
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"a {image.mode}-mode image holding NaN or inf")
        low, high = (float(arr.min()), float(arr.max())) if arr.size else (0.0, 0.0)
        if image.mode == "F":
            if low < 0 or high > 1:
                raise ValueError(f"a 32-bit float image with values in [{low:.4g}, {high:.4g}]; float images are read "
                                 "in [0, 1]: save it as an 8- or 16-bit image")
            arr = arr * 255.0
        else:
            if low < 0 or high > 65535:
                raise ValueError(f"a 32-bit integer image with values in [{low:.0f}, {high:.0f}], beyond 16 bits: save "
                                 "it as an 8- or 16-bit image")
            arr = arr / 257.0
        arr = np.clip(np.round(arr), 0, 255).astype(np.uint8)
        return np.repeat(arr[..., None], 3, axis=-1)
    return np.asarray(image.convert("RGB"))
