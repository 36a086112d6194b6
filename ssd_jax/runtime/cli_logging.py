"""Logging for the command-line tools: this project's INFO lines, third-party ones only when asked.

Orbax, absl and JAX log a dozen INFO lines per checkpoint load (one, "Unable to initialize backend
'tpu'", reads like an error); ``--verbose`` shows them.
"""

from __future__ import annotations

import logging
import sys

from .errors import HideNoSpace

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
    for name in ("absl", "asyncio"):  # a full disk: the tool's own line names it
        logger = logging.getLogger(name)
        if not any(isinstance(f, HideNoSpace) for f in logger.filters):
            logger.addFilter(HideNoSpace())
    asyncio_log = logging.getLogger("asyncio")
    if not any(isinstance(f, HideAbandonedReads) for f in asyncio_log.filters):
        asyncio_log.addFilter(HideAbandonedReads())
    if not verbose:
        for noisy in ("absl", "orbax", "jax"):
            logging.getLogger(noisy).setLevel(logging.WARNING)


class HideAbandonedReads(logging.Filter):
    """After an Orbax restore has failed (a truncated checkpoint), the reads it had started are
    garbage-collected with their exceptions unretrieved, and asyncio logs each as an ERROR with a
    traceback ("Task exception was never retrieved"), before or after the tool's own line naming
    the failure, as the collector runs. Those of Orbax's reads are dropped; any other is logged."""

    def filter(self, record: logging.LogRecord) -> bool:
        if not record.getMessage().startswith("Task exception was never retrieved"):
            return True
        tb = record.exc_info[2] if record.exc_info else None
        while tb is not None:
            if "/orbax/" in tb.tb_frame.f_code.co_filename.replace("\\", "/"):
                return False
            tb = tb.tb_next
        return True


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

