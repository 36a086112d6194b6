"""Where a tool may write and what a file may name: outputs apart from inputs, listed paths inside their folder.

Paths are compared after ``resolve()`` (symlinks followed), so a link does not hide an overlap.
"""

from __future__ import annotations

import os
from pathlib import Path


def _within(child: Path, parent: Path) -> bool:
    return child == parent or parent in child.parents


def overlap(output: str | Path, input: str | Path) -> str | None:
    """How ``output`` and ``input`` overlap ("is", "lies inside", "holds"), or None when they are apart."""
    out, inp = Path(output).resolve(), Path(input).resolve()
    if out == inp:
        return "is"
    if _within(out, inp):
        return "lies inside"
    if _within(inp, out):
        return "holds"
    return None


def check_apart(outputs: dict[str, str | Path | None], inputs: dict[str, str | Path | None], error: type[Exception],
                may_hold: bool = False) -> None:
    """Raise ``error`` naming the pair when an output is, lies inside, or (unless ``may_hold``:
    the tool writes only its own file names there) holds an input.

    ``outputs`` and ``inputs``: ``{label: path}`` (e.g. ``{"--out": ...}``); None entries are skipped."""
    for out_label, out in outputs.items():
        for in_label, inp in inputs.items():
            if out is None or inp is None:
                continue
            how = overlap(out, inp)
            if how and not (may_hold and how == "holds"):
                raise error(f"{out_label} {out} {how} the input {in_label} {inp}: an output may not overlap an "
                            "input (choose another output path)")


def inside(root: str | Path, listed: str | Path) -> Path | None:
    """``root / listed`` when it stays inside ``root`` lexically (no absolute path, no ``..`` out of
    it); None otherwise. Symlinks a user put inside ``root`` are theirs to follow."""
    root = Path(os.path.abspath(root))
    text = str(listed)
    if os.path.isabs(text) or (len(text) > 1 and text[1] == ":"):  # POSIX or a Windows drive
        return None
    candidate = Path(os.path.normpath(root / text))
    return candidate if _within(candidate, root) else None
