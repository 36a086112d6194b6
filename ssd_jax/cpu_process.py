"""The command-line entry points' CPU settings, which only take effect from a process's start.

Two: the kept heap (``host_malloc``, ``GLIBC_TUNABLES``) and the YNNPACK fusion types
(``xla_cpu_flags``, ``XLA_FLAGS``). ``reexec_with_cpu_settings`` re-runs the command line once with
whichever of them is missing.
"""

from __future__ import annotations

import os
import sys

from . import host_malloc, xla_cpu_flags


def cpu_environment(environ: dict, xla_flags: bool = True) -> tuple[dict, list[str]]:
    """``environ`` with the CPU settings it lacks (the YNNPACK flags only with ``xla_flags``), and
    one line per setting added (empty where nothing changes)."""
    on_cpu = host_malloc.jax_runs_on_cpu(environ)
    env, added = environ, []
    heap = host_malloc.kept_heap_environment(env, host_malloc.glibc_version(), on_cpu)
    if heap is not None:
        env = heap
        added.append(f"GLIBC_TUNABLES={env['GLIBC_TUNABLES']} (keeps XLA:CPU's freed memory: fewer page "
                     f"faults, peak memory held until exit; {host_malloc.OPT_OUT}=1 opts out)")
    flags = xla_cpu_flags.ynn_flags_environment(env, on_cpu) if xla_flags else None
    if flags is not None:
        env = flags
        added.append(f"XLA_FLAGS+={xla_cpu_flags.SETTING} (YNNPACK for convolutions only: faster dots "
                     f"and cache loads; {xla_cpu_flags.OPT_OUT}=1 opts out)")
    return env, added


def reexec_with_cpu_settings(xla_flags: bool = True) -> None:
    """At a command-line entry point's start (``if __name__ == "__main__"``, never in a library
    call): re-run this same command line with the missing CPU settings, or return where none is
    missing. ``xla_flags=False`` for long-running training: the YNNPACK flags speed up the cached
    load but slowed the demo's training ~37% (206 -> 283 s). Flushes stdout/stderr first; open
    files, the working directory and the arguments carry over."""
    env, added = cpu_environment(dict(os.environ), xla_flags)
    if not added:
        return
    for line in added:
        print(f"ssd-jax: re-running with {line}", file=sys.stderr)
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)
