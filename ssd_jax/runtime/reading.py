"""Reading a user's file with one named error: a JSON object, one ``.npy`` array, an RGB image.

Each reader raises the caller's exception class (``error``) with a one-line message that names
the file and the problem, so every CLI reports a bad file the same way. Nothing here writes.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np


def read_json_object(path: str | Path, error: type[Exception] = ValueError, what: str = "") -> dict[str, Any]:
    """A JSON file holding an object -> the dict; unreadable, not JSON, or not an object -> ``error``."""
    path = Path(path)
    name = f"{what} {path}" if what else str(path)
    try:
        raw = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise error(f"{name} is not valid JSON: {e}") from None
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
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise error(f"{name} is not a .npy array ({e})") from None
    if not isinstance(arr, np.ndarray):  # np.load returns an NpzFile for an .npz archive
        arr.close()
        raise error(f"{name} is an .npz archive, not one .npy array")
    return arr


def read_rgb(path: str | Path, error: type[Exception] = ValueError, what: str = "") -> np.ndarray:
    """An image file -> ``[H, W, 3]`` uint8. 16-bit greyscale is scaled to 8 bit (see :func:`pil_to_rgb`)."""
    from PIL import Image

    path = Path(path)
    name = f"{what} {path}" if what else str(path)
    if not path.is_file():
        raise error(f"{name} does not exist")
    try:
        with Image.open(path) as im:
            im.load()
            return pil_to_rgb(im)
    except (OSError, ValueError) as e:  # PIL.UnidentifiedImageError is an OSError; so is truncation
        raise error(f"{name} is not a readable image ({e})") from None


def pil_to_rgb(image) -> np.ndarray:
    """A PIL image -> ``[H, W, 3]`` uint8. 16-bit greyscale (PNG mode ``I;16``/``I``) is scaled
    to 8 bit (/257), not clipped, as ``convert("RGB")`` would."""
    if image.mode.startswith("I;16") or image.mode == "I":
        arr = np.asarray(image).astype(np.float64)
        arr = np.clip(np.round(np.clip(arr, 0, 65535) / 257.0), 0, 255).astype(np.uint8)
        return np.repeat(arr[..., None], 3, axis=-1)
    return np.asarray(image.convert("RGB"))
