"""Logging for the command-line tools: this project's INFO lines, third-party ones only when asked.

Orbax, absl and JAX log a dozen INFO lines per checkpoint load (one, "Unable to initialize backend
'tpu'", reads like an error); ``--verbose`` shows them.
"""

from __future__ import annotations

import logging
import sys

OWN_LOGGERS = ("ssd_jax", "train", "eval", "convert")


def setup_logging(verbose: bool = False, fmt: str = "%(message)s") -> None:
    """Root logger at WARNING (INFO with ``verbose``); this project's loggers at INFO. A handler
    on stderr only where the root logger has none yet (a host program's or pytest's are kept)."""
    quiet_aborted_reads()
    root = logging.getLogger()
    if not root.handlers:
        logging.basicConfig(format=fmt)
    root.setLevel(logging.INFO if verbose else logging.WARNING)
    for name in OWN_LOGGERS:
        logging.getLogger(name).setLevel(logging.INFO)
    if not verbose:
        for noisy in ("absl", "orbax", "jax"):
            logging.getLogger(noisy).setLevel(logging.WARNING)


def os_error_line(e: OSError) -> str:
    """One line for a failed read or write: the file, then the system's reason (``Permission
    denied``, ``No space left on device``, ``Read-only file system``)."""
    where = " -> ".join(str(f) for f in (e.filename, e.filename2) if f)
    reason = e.strerror or str(e) or type(e).__name__
    return f"{where}: {reason}" if where else reason


def quiet_aborted_reads() -> None:
    """Drop the "Event loop is closed" errors that TensorStore's pending reads raise after an
    Orbax restore or save has failed (a truncated checkpoint, a full disk): the failure itself is
    reported as one line, and these would follow it as a screen of tracebacks. Every other
    unraisable error goes to the hook that was there."""
    before = sys.unraisablehook
    if getattr(before, "_ssd_jax", False):
        return

    def hook(unraisable):
        if isinstance(unraisable.exc_value, RuntimeError) and "Event loop is closed" in str(unraisable.exc_value):
            return
        before(unraisable)

    hook._ssd_jax = True
    sys.unraisablehook = hook
