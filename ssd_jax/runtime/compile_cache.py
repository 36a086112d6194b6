"""Persistent XLA compilation cache, so a second process starts without recompiling."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import jax

log = logging.getLogger(__name__)
ENV = "SSD_JAX_COMPILE_CACHE"  # a directory, or "off"


def enable(directory: str | Path | None = None, min_compile_seconds: float = 1.0) -> Path | None:
    """Cache every compilation that took at least ``min_compile_seconds`` under ``directory``
    (default ``$SSD_JAX_COMPILE_CACHE`` or ``~/.cache/ssd_jax/xla``). Returns the directory, or
    None when disabled with ``SSD_JAX_COMPILE_CACHE=off``."""
    env = os.environ.get(ENV)
    if env == "off":
        return None
    try:
        path = Path(directory or env or Path.home() / ".cache" / "ssd_jax" / "xla").expanduser()
        path.mkdir(parents=True, exist_ok=True)
        if not os.access(path, os.W_OK | os.X_OK):
            raise PermissionError(13, "Permission denied", str(path))
    except (OSError, RuntimeError) as e:  # an unusable HOME: Path.home() raises RuntimeError without one
        where = getattr(e, "filename", None) or directory or env or "~/.cache/ssd_jax/xla"
        log.warning("the compilation cache %s cannot be used (%s): compiling without it (set %s to a writable "
                    "folder, or to off)", where, getattr(e, "strerror", None) or e, ENV)
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_seconds)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
