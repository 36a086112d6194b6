"""Replacing an output folder without destroying what the program did not write.

:func:`publish_folder` moves a complete new folder into place. Where the destination exists,
only the entries the new folder holds are replaced: a user's other files stay. The old copy is
kept whole until the new one is in place, so a kill at any moment leaves at least one whole copy,
and :func:`recover` (run first by every publish) finishes or undoes an interrupted one.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path


def staging_path(out: Path) -> Path:
    """Where to build the new copy of ``out``: a hidden sibling (same filesystem, so renames are atomic)."""
    return out.with_name(f".{out.name}.ssd-jax-partial")


def _backup_path(out: Path) -> Path:
    return out.with_name(f".{out.name}.ssd-jax-replaced")


def recover(out: Path) -> None:
    """Finish or undo a publish of ``out`` that was killed: the old copy back where there is no
    new one; the user's files moved back where the new one is in place."""
    out, backup = Path(out), _backup_path(Path(out))
    if not backup.exists():
        return
    if not out.exists():
        os.rename(backup, out)
        return
    for entry in backup.iterdir():
        if not (out / entry.name).exists():
            os.rename(entry, out / entry.name)
    shutil.rmtree(backup)


def publish_folder(new: Path, out: Path) -> Path:
    """Move the complete folder ``new`` to ``out``, replacing only ``out``'s entries of the same
    names (the caller decides whether an existing ``out`` may be written into)."""
    new, out = Path(new), Path(out)
    recover(out)
    if not out.exists():
        os.rename(new, out)
        return out
    if not out.is_dir():
        raise FileExistsError(f"{out} is a file, not a folder")
    backup = _backup_path(out)
    os.rename(out, backup)  # the old copy, whole, with the user's files
    os.rename(new, out)  # the new copy, whole
    recover(out)  # the user's files back; our old entries go
    return out
