"""One writer per output: an advisory lock (``flock``) on a hidden file beside the output.

The kernel drops a ``flock`` when its process dies, so a killed run never leaves a lock stuck:
the next run takes it at once. The lock file is removed when the lock is released; a process that
opened it just before is told by the inode check and takes the new one.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from pathlib import Path


class LockedError(RuntimeError):
    """Another live process holds the lock of this output; the message names it and that process."""


def lock_path(target: str | Path) -> Path:
    target = Path(target).resolve()
    return target.with_name(f".{target.name}.ssd-jax-lock")


@contextlib.contextmanager
def exclusive(target: str | Path, what: str):
    """Hold the lock of ``target`` (a file or folder, existing or not) while the block runs; raises
    :class:`LockedError` at once if another process holds it. ``what``: the tool, for the message."""
    path = lock_path(target)
    while True:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:  # named by the output, not by the lock file
            raise OSError(e.errno, e.strerror, str(target)) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
            finally:
                os.close(fd)
            raise LockedError(f"{target} is in use by another {what} (process {holder}, lock {path}); wait for it "
                              "to finish or stop it") from None
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # the holder released and removed it after this process opened it: take the new one
    try:
        with contextlib.suppress(OSError):  # the holder's pid, for the message of a refused run (a full disk: none)
            os.ftruncate(fd, 0)
            os.pwrite(fd, str(os.getpid()).encode(), 0)
        yield path
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
        os.close(fd)
