"""The command-line entry points' CPU settings, which only take effect from a process's start.

Two: the kept heap (``host_malloc``, ``GLIBC_TUNABLES``, which glibc reads only when a process
starts) and the YNNPACK fusion types (``xla_cpu_flags``, ``XLA_FLAGS``, which XLA reads when JAX
starts its CPU backend). ``reexec_with_cpu_settings`` sets ``XLA_FLAGS`` in the running process
when that is all that is missing, and re-runs the command line once when the heap needs it.
"""

from __future__ import annotations

import os
import sys

from . import host_malloc, xla_cpu_flags


def cpu_environment(environ: dict, *, differentiates: bool = False) -> tuple[dict, list[str]]:
    """``environ`` with the CPU settings it lacks (the YNNPACK flags only where the process does not
    ``differentiate``: ``xla_cpu_flags``), and one line per setting added (empty where nothing changes)."""
    on_cpu = host_malloc.jax_runs_on_cpu(environ)
    env, added = environ, []
    heap = host_malloc.kept_heap_environment(env, host_malloc.glibc_version(), on_cpu)
    if heap is not None:
        env = heap
        added.append(f"GLIBC_TUNABLES={env['GLIBC_TUNABLES']} (keeps XLA:CPU's freed memory: fewer page "
                     f"faults, peak memory held until exit; {host_malloc.OPT_OUT}=1 opts out)")
    flags = None if differentiates else xla_cpu_flags.ynn_flags_environment(env, on_cpu)
    if flags is not None:
        env = flags
        added.append(f"XLA_FLAGS+={xla_cpu_flags.SETTING} (YNNPACK for convolutions only: faster dots "
                     f"and cache loads; {xla_cpu_flags.OPT_OUT}=1 opts out)")
    return env, added


def _jax_backend_started() -> bool:
    """Whether JAX has created a backend in this process (after which ``XLA_FLAGS`` is read)."""
    bridge = sys.modules.get("jax._src.xla_bridge")
    return bool(getattr(bridge, "_backends", None))


def reexec_with_cpu_settings(*, differentiates: bool = False, verbose: bool = False) -> None:
    """In a command-line tool, once its arguments are parsed and checked (so ``--help`` and a refused
    command line answer at once) and before JAX starts its backend: apply the missing CPU settings.
    ``XLA_FLAGS`` alone is set in this process, silently; the kept heap needs a re-run of this same
    command line, which then gets both, announced in one short line (each setting under ``verbose``).
    ``differentiates``: the process runs backward passes (training, Marigold-DC), which the YNNPACK
    flags slow down (``xla_cpu_flags``), so it keeps XLA's. Before a re-run stdout/stderr are
    flushed; open files, the working directory and the arguments carry over. Never in a library call."""
    env, added = cpu_environment(dict(os.environ), differentiates=differentiates)
    if not added:
        return
    if env.get("GLIBC_TUNABLES") == os.environ.get("GLIBC_TUNABLES") and not _jax_backend_started():
        if verbose:
            for line in added:
                print(f"ssd-jax: using {line}", file=sys.stderr)
        os.environ.update(env)
        return
    if verbose:
        for line in added:
            print(f"ssd-jax: re-running with {line}", file=sys.stderr)
    else:
        print(f"ssd-jax: restarting once with faster CPU memory settings (--verbose: which; "
              f"{host_malloc.OPT_OUT}=1: none)", file=sys.stderr)
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)
