"""Several processes on one shared folder: process 0 writes the run's files, all meet at barriers.

On one process (the usual case) :func:`is_primary` is true, :func:`barrier` does nothing and the
agreements return this process's own value. Callers use ``hosts.is_primary()`` and
``hosts.barrier(...)`` so a test can play another process.
"""

from __future__ import annotations

import itertools

import jax
import numpy as np

BARRIER_TIMEOUT_S = 3600  # a peer that is gone is found sooner, by ssd_jax.runtime.distributed's watchdog
_barriers = itertools.count()  # every process passes the same barriers in the same order


def is_primary() -> bool:
    """Whether this process is the one that writes, renames and deletes shared files (process 0)."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Every process reaches ``name`` before any goes on (a no-op in one process). A barrier of the
    coordinator's key-value store, not a device collective: it waits as long as process 0 writes.
    Its id is a count and the name's first word: a path in the name may read differently on each host."""
    if jax.process_count() > 1:
        from jax._src.distributed import global_state

        label = name.split(" ", 1)[0]
        global_state.client.wait_at_barrier(f"ssd_jax/barrier/{next(_barriers)}/{label}", BARRIER_TIMEOUT_S * 1000)


def _gathered(value) -> np.ndarray:
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(np.asarray(value)))


def all_agree(flag: bool) -> bool:
    """Whether ``flag`` holds on every process (``flag`` itself in one process)."""
    return bool(np.all(_gathered(flag))) if jax.process_count() > 1 else flag


def largest(value: int) -> int:
    """The largest of every process's ``value`` (``value`` itself in one process)."""
    return int(np.max(_gathered(np.int64(value)))) if jax.process_count() > 1 else value


def total(value: int) -> int:
    """The sum of every process's ``value`` (``value`` itself in one process)."""
    return int(np.sum(_gathered(np.int64(value)))) if jax.process_count() > 1 else value


def from_primary(value: bool) -> bool:
    """Process 0's ``value`` on every process."""
    if jax.process_count() == 1:
        return value
    from jax.experimental import multihost_utils

    return bool(multihost_utils.broadcast_one_to_all(np.asarray(value)))


def host_copy(tree):
    """``tree``'s arrays as NumPy arrays on every process: a fully replicated array from the shard
    this process holds, a sharded one gathered from every process (all processes call this together)."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    def one(x):
        if not isinstance(x, jax.Array) or x.is_fully_addressable:
            return np.asarray(x)
        if x.is_fully_replicated:
            return np.asarray(x.addressable_shards[0].data)
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))

    return jax.tree_util.tree_map(one, tree)
