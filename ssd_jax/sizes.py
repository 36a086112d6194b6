"""Image sizes as users read and type them: ``WxH`` (width x height, as the paper writes 640x480),
in every option, message and table. Arrays and size tuples in code stay ``(H, W)``."""

from __future__ import annotations

import argparse
from collections.abc import Callable


def parse_size(text: str, multiple: int = 1) -> tuple[int, int]:
    """``"640x480"`` -> ``(480, 640)`` (H, W). Raises ``ValueError`` naming the text."""
    try:
        w, h = (int(v) for v in text.lower().strip().split("x"))
    except ValueError:
        raise ValueError(f"size {text!r} is not WxH (width x height in pixels, e.g. 640x480)") from None
    if w < 1 or h < 1:
        raise ValueError(f"size {text!r} must be positive")
    if w % multiple or h % multiple:
        raise ValueError(f"size {text!r} must be a multiple of {multiple} on both sides")
    return h, w


def format_size(hw) -> str:
    """``(H, W)`` or an array's ``shape[:2]`` -> ``"WxH"``."""
    return f"{int(hw[1])}x{int(hw[0])}"


def size_arg(multiple: int = 1) -> Callable[[str], tuple[int, int]]:
    """An argparse ``type=`` for one ``WxH``: the option's value becomes ``(H, W)``; a bad one is
    argparse's one-line usage error (exit 2) naming the option."""
    def wxh(text: str) -> tuple[int, int]:
        try:
            return parse_size(text, multiple)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    return wxh


def sizes_arg(multiple: int = 1) -> Callable[[str], list[tuple[int, int]]]:
    """As :func:`size_arg` for a comma-separated list (``640x480,256x256``): ``[(H, W), ...]``."""
    one = size_arg(multiple)

    def wxh_list(text: str) -> list[tuple[int, int]]:
        return [one(item) for item in text.split(",")]

    return wxh_list
