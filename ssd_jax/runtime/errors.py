"""The errors a user sees as one line: bad input (``InputError``) and an operating-system error
(a full disk, an unwritable or unreadable path)."""

from __future__ import annotations

import errno
import logging


class InputError(ValueError):
    """An image, sparse depth map or setting that the pipeline cannot use; the message names the problem."""


def os_error_line(e: OSError) -> str:
    """One line for a failed read or write: the file, then the system's reason (``Permission
    denied``, ``No space left on device``, ``Read-only file system``)."""
    where = " -> ".join(str(f) for f in (e.filename, e.filename2) if f)
    reason = e.strerror or str(e) or type(e).__name__
    return f"{where}: {reason}" if where else reason


def no_space(error: BaseException | None) -> bool:
    """Whether ``error`` or one it was raised from is a full disk (Orbax and TensorStore wrap the
    errors of their writer threads, some only in their text)."""
    seen = set()
    while error is not None and id(error) not in seen:
        seen.add(id(error))
        if isinstance(error, OSError) and error.errno == errno.ENOSPC:
            return True
        if "No space left on device" in str(error):
            return True
        error = error.__cause__ or error.__context__
    return False


class HideNoSpace(logging.Filter):
    """Orbax logs a full disk from its save threads as ERRORs with tracebacks; the save raises one
    named line for it instead. Other errors are logged as Orbax logs them."""

    def filter(self, record: logging.LogRecord) -> bool:
        error = record.exc_info[1] if record.exc_info else None
        return not (no_space(error) or "No space left on device" in record.getMessage())
