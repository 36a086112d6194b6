"""The host a benchmark ran on: CPU model, cores, the ISA flags that decide the fast kernels, caches.

A speed figure holds for the host it was measured on: XLA's convolutions and oneDNN's run at
different fractions of each CPU's peak (AVX2 only, AVX-512, AMX), so every benchmark records this
next to its figures and prints :func:`describe` with its tables. Linux (``/proc/cpuinfo`` and
``/sys/devices/system/cpu``); elsewhere the record holds what ``platform`` says.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

# The flags that decide which kernels XLA:CPU and oneDNN can use for fp32 and bf16.
ISA_FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16")
_UNITS = {"K": 2**10, "M": 2**20, "G": 2**30}


def _cpuinfo_blocks(text: str) -> list[dict]:
    """``/proc/cpuinfo`` -> one dict per logical CPU."""
    blocks = []
    for chunk in text.strip().split("\n\n"):
        fields = {}
        for line in chunk.splitlines():
            key, sep, value = line.partition(":")
            if sep:
                fields[key.strip()] = value.strip()
        if fields:
            blocks.append(fields)
    return blocks


def _caches(cpu0: Path) -> list[dict]:
    """CPU 0's caches: level, type, size (bytes), how many logical CPUs share each (a cache whose
    files are missing or unreadable is left out: the record is descriptive, never a reason to stop)."""
    out = []
    for index in sorted(cpu0.glob("cache/index*")):
        try:
            level, kind, size, shared = ((index / f).read_text().strip()
                                         for f in ("level", "type", "size", "shared_cpu_list"))
            size_bytes = int(size[:-1]) * _UNITS[size[-1]] if size[-1:] in _UNITS else int(size)
            out.append({"level": int(level), "type": kind, "size_bytes": size_bytes, "shared_by": _count_cpus(shared)})
        except (OSError, ValueError):
            continue
    return out


def _count_cpus(cpu_list: str) -> int:
    """'0-3,8' -> 5."""
    n = 0
    for part in cpu_list.split(","):
        lo, _, hi = part.partition("-")
        n += int(hi or lo) - int(lo) + 1
    return n


def cpu_record(cpuinfo: Path = Path("/proc/cpuinfo"), sysfs: Path = Path("/sys/devices/system/cpu")) -> dict:
    """This host's CPU: ``model``, ``logical_cpus``, ``physical_cores``, ``usable_cpus`` (this
    process's affinity), ``isa`` ({flag: present} for :data:`ISA_FLAGS`) and ``caches``."""
    try:
        blocks = _cpuinfo_blocks(cpuinfo.read_text())
    except OSError:
        blocks = []
    first = blocks[0] if blocks else {}
    flags = set(first.get("flags", "").split())
    cores = {(b.get("physical id"), b.get("core id")) for b in blocks if "core id" in b}
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"model": first.get("model name") or platform.processor() or platform.machine(),
            "logical_cpus": len(blocks) or os.cpu_count(), "physical_cores": len(cores) or None,
            "usable_cpus": usable, "isa": {f: f in flags for f in ISA_FLAGS} if flags else {},
            "caches": _caches(sysfs / "cpu0")}


def _size(n: int) -> str:
    return f"{n // 2**20} MiB" if n >= 2**20 and n % 2**20 == 0 else f"{n // 2**10} KiB"


def _rate(tflops: float, unit: str) -> str:
    value = tflops * (1e3 if unit == "GFLOP/s" else 1.0)
    return f"{value:.0f}" if value >= 10 else f"{value:.2g}"


def _peaks(matmul_tflops: dict, unit: str) -> list[str]:
    """'float32 matmul: XLA 82, torch 151 GFLOP/s' per dtype, from {framework: {dtype: TFLOP/s}}."""
    dtypes = dict.fromkeys(d for per in matmul_tflops.values() for d in per)
    return [f"{dtype} matmul: " + ", ".join(f"{fw} {_rate(per[dtype], unit)}" for fw, per in matmul_tflops.items()
                                           if dtype in per) + f" {unit}" for dtype in dtypes]


def describe(record: dict, matmul_tflops: dict | None = None, device: str | None = None) -> str:
    """One line naming the host, e.g. ``host: AMD EPYC, 2 usable CPUs of 2 (2 cores); avx2 fma, no
    avx512f avx512_vnni avx512_bf16 amx_tile amx_bf16; L1d 32 KiB, L2 512 KiB, L3 32 MiB (shared
    by 2); float32 matmul: XLA 82, torch 151 GFLOP/s``. ``matmul_tflops``: {framework: {dtype:
    TFLOP/s}}, the CPU's in GFLOP/s, or with ``device`` (a GPU's name) that device's, in TFLOP/s."""
    isa = record.get("isa") or {}
    have = " ".join(f for f, on in isa.items() if on) or "none"
    lacks = " ".join(f for f, on in isa.items() if not on)
    cores = f" ({record['physical_cores']} cores)" if record.get("physical_cores") else ""
    parts = [f"host: {record['model']}, {record['usable_cpus']} usable CPUs of {record['logical_cpus']}{cores}",
             have + (f", no {lacks}" if lacks else "") if isa else "ISA flags unknown"]
    caches = [f"L{c['level']}{'d' if c['type'] == 'Data' else ''} {_size(c['size_bytes'])}"
              + (f" (shared by {c['shared_by']})" if c["shared_by"] > 1 else "")
              for c in record.get("caches", []) if c["type"] != "Instruction"]
    if caches:
        parts.append(", ".join(caches))
    if device is None:
        parts += _peaks(matmul_tflops or {}, "GFLOP/s")
    else:
        parts.append(f"device {device}" + (": " + ", ".join(_peaks(matmul_tflops, "TFLOP/s")) if matmul_tflops else ""))
    return "; ".join(parts)
