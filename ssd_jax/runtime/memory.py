"""Free device memory and what a compiled program needs, to refuse an input before it runs out."""

from __future__ import annotations

from pathlib import Path


def free_bytes(device) -> int | None:
    """Bytes a new allocation can still take on ``device``; None when unknown. GPU/TPU: the
    allocator's limit minus what is in use; CPU: ``MemAvailable``, within the cgroup's limit."""
    try:
        stats = device.memory_stats()
    except Exception:  # not every backend implements it
        stats = None
    if stats and "bytes_limit" in stats:
        return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
    if device.platform != "cpu":
        return None
    free = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                free = int(line.split()[1]) * 1024
    except OSError:
        return None
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        used = int(Path("/sys/fs/cgroup/memory.current").read_text())
        if limit != "max":
            free = min(free, int(limit) - used) if free is not None else int(limit) - used
    except (OSError, ValueError):
        pass
    return free


def needed_bytes(compiled) -> int | None:
    """Bytes a compiled program allocates beyond its (resident) arguments: temporaries + outputs."""
    try:
        stats = compiled.memory_analysis()
        return int(stats.temp_size_in_bytes) + int(stats.output_size_in_bytes)
    except Exception:  # memory_analysis is optional for backends
        return None


def shortfall(compiled, device) -> tuple[int, int] | None:
    """``(needed, free)`` bytes when ``compiled`` needs more beyond its arguments than ``device``
    has free; None when it fits or either figure is unknown (then it is run and may still fail)."""
    need, free = needed_bytes(compiled), free_bytes(device)
    return None if need is None or free is None or need <= free else (need, free)
