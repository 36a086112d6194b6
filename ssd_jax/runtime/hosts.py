"""Several hosts writing one shared folder: one process renames and deletes, all meet at barriers.

On one host (the usual case) :func:`is_primary` is true and :func:`barrier` does nothing. Callers
use ``hosts.is_primary()`` and ``hosts.barrier(...)`` so a test can play another host.
"""

from __future__ import annotations

import jax


def is_primary() -> bool:
    """Whether this process is the one that renames and deletes shared files (process 0)."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Every process reaches ``name`` before any goes on (a no-op on one host)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(f"ssd_jax {name}")


def all_agree(flag: bool) -> bool:
    """Whether ``flag`` holds on every process (``flag`` itself on one host)."""
    if jax.process_count() > 1:
        import numpy as np
        from jax.experimental import multihost_utils

        return bool(np.all(multihost_utils.process_allgather(np.asarray(flag))))
    return flag
