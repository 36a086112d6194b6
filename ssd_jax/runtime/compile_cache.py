"""Persistent XLA compilation cache, so a second process starts without recompiling."""

from __future__ import annotations

import os
from pathlib import Path

import jax

ENV = "SSD_JAX_COMPILE_CACHE"  # a directory, or "off"


def enable(directory: str | Path | None = None, min_compile_seconds: float = 1.0) -> Path | None:
    """Cache every compilation that took at least ``min_compile_seconds`` under ``directory``
    (default ``$SSD_JAX_COMPILE_CACHE`` or ``~/.cache/ssd_jax/xla``). Returns the directory, or
    None when disabled with ``SSD_JAX_COMPILE_CACHE=off``."""
    env = os.environ.get(ENV)
    if env == "off":
        return None
    path = Path(directory or env or Path.home() / ".cache" / "ssd_jax" / "xla").expanduser()
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_seconds)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
