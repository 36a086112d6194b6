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
    if not verbose:
        for noisy in ("absl", "orbax", "jax"):
            logging.getLogger(noisy).setLevel(logging.WARNING)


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

