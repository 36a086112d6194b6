"""Logging for the command-line tools: this project's INFO lines, third-party ones only when asked.

Orbax, absl and JAX log a dozen INFO lines per checkpoint load (one, "Unable to initialize backend
'tpu'", reads like an error); ``--verbose`` shows them.
"""

from __future__ import annotations

import logging

OWN_LOGGERS = ("ssd_jax", "train", "eval", "convert")


def setup_logging(verbose: bool = False, fmt: str = "%(message)s") -> None:
    """Root logger at WARNING (INFO with ``verbose``); this project's loggers at INFO. A handler
    on stderr only where the root logger has none yet (a host program's or pytest's are kept)."""
    root = logging.getLogger()
    if not root.handlers:
        logging.basicConfig(format=fmt)
    root.setLevel(logging.INFO if verbose else logging.WARNING)
    for name in OWN_LOGGERS:
        logging.getLogger(name).setLevel(logging.INFO)
    if not verbose:
        for noisy in ("absl", "orbax", "jax"):
            logging.getLogger(noisy).setLevel(logging.WARNING)
