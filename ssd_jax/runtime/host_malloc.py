"""glibc malloc settings that keep XLA:CPU's freed buffers in the process ("kept heap").

By default glibc serves each large block with a fresh ``mmap`` and unmaps it on ``free``, so
every XLA:CPU call faults its buffers in again: ~4.8M page faults per 640x480 forward, which
cost JAX up to 1.6x its time on a loaded CPU. ``GLIBC_TUNABLES`` is read only when a process
starts (``mallopt`` later does not help), so the command-line entry points re-run themselves
once with it set, through ``cpu_process.reexec_with_cpu_settings``. The cost: the process keeps
its peak resident memory until it exits.
"""

from __future__ import annotations

import importlib.metadata
import os

TUNABLES = ("glibc.malloc.arena_max=1:glibc.malloc.mmap_max=0"
            ":glibc.malloc.trim_threshold=1099511627776")
HUGETLB = ":glibc.malloc.hugetlb=1"  # transparent huge pages for the heap; glibc >= 2.35
OPT_OUT = "SSD_JAX_DEFAULT_MALLOC"  # set to 1 to keep glibc's defaults
ACCELERATOR_PLUGINS = ("jax-cuda12-plugin", "jax-cuda13-plugin", "jax-rocm6-plugin", "jax-rocm7-plugin", "libtpu")


def glibc_version() -> tuple[int, int] | None:
    """``(major, minor)`` of the running glibc, ``None`` on other C libraries."""
    try:
        name, version = os.confstr("CS_GNU_LIBC_VERSION").split()
    except (AttributeError, ValueError, OSError):
        return None
    if name != "glibc":
        return None
    major, minor = version.split(".")[:2]
    return int(major), int(minor)


def jax_runs_on_cpu(environ: dict) -> bool:
    """Whether JAX's default backend here will be the CPU: ``JAX_PLATFORMS`` says so, or no GPU/TPU
    plugin is installed (decided without importing jax)."""
    platforms = environ.get("JAX_PLATFORMS", "").strip()
    if platforms:
        return platforms.split(",")[0].strip() == "cpu"
    for dist in ACCELERATOR_PLUGINS:
        try:
            importlib.metadata.distribution(dist)
            return False
        except importlib.metadata.PackageNotFoundError:
            pass
    return True


def kept_heap_environment(environ: dict, glibc: tuple[int, int] | None, on_cpu: bool) -> dict | None:
    """``environ`` plus the kept-heap ``GLIBC_TUNABLES``, or ``None`` where nothing should change:
    not glibc (or older than 2.26, which has no tunables), not on CPU, ``GLIBC_TUNABLES`` already set
    (the user's choice, or this module's after a re-run) or ``SSD_JAX_DEFAULT_MALLOC`` set to 1."""
    if glibc is None or glibc < (2, 26) or not on_cpu:
        return None
    if "GLIBC_TUNABLES" in environ or environ.get(OPT_OUT, "0") not in ("", "0"):
        return None
    return {**environ, "GLIBC_TUNABLES": TUNABLES + (HUGETLB if glibc >= (2, 35) else "")}

