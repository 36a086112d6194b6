"""JAX's fatal error for a gone peer, as one line: a small process between a distributed run's
process and its stderr.

When the coordinator (process 0) is gone, JAX's runtime in every other process ends that process
at once with a fatal log: a paragraph, gRPC details and a stack trace, from C++, before any
Python code can answer. Everything else passes through as it is; from that fatal log on, this
filter prints one line naming the process that is gone instead. It ends when the process it
watches has closed its stderr (it exited), so it never outlives it.

    python ssd_jax/runtime/fatal_line.py PROCESS_ID NUM_PROCESSES [--verbose]   # its stdin: the run's stderr
"""

from __future__ import annotations

import re
import sys

FATAL = b"Terminating process because the JAX distributed service detected fatal errors"
_TASK = re.compile(rb"Task (\d+) heartbeat timeout|stopped sending heartbeats\):\s*(\d+)")
_RUNTIME_LOG = re.compile(rb"^[IWE]\d{4} \d\d:\d\d:\d\d\.\d+ +\d+ [\w.]+:\d+\] ")  # the C++ runtime's info/warning/error


def gone_line(block: bytes, process: int, count: int) -> str:
    """The one line for JAX's fatal log ``block`` in process ``process`` of ``count``."""
    found = _TASK.search(block)
    k = next(int(g) for g in found.groups() if g) if found else 0
    why = "no heartbeat" if found else "the coordinator stopped answering"
    return (f"error: process {k} of {count} is gone ({why}); stopping this one (process {process}): "
            "rerun the same command on every process to resume from the last checkpoint")


def watch(source, sink, process: int, count: int, verbose: bool = False) -> None:
    """Copy ``source`` (a binary stream) to ``sink`` until JAX's fatal log, then print its one line
    instead. The C++ runtime's one-line logs (gRPC, the coordination service) are dropped unless
    ``verbose``. What has no newline yet but a carriage return (a progress bar) goes on at once."""
    pending = b""
    while chunk := (source.read1(1 << 16) if hasattr(source, "read1") else source.read(1 << 16)):
        pending += chunk
        *lines, pending = pending.split(b"\n")
        for line in lines:
            if FATAL in line:
                rest = b"\n".join(lines) + b"\n" + pending + (source.read1(1 << 16) if hasattr(source, "read1") else b"")
                sink.write(gone_line(rest, process, count).encode() + b"\n")
                sink.flush()
                return
            if verbose or not _RUNTIME_LOG.match(line):
                sink.write(line + b"\n")
        if b"\r" in pending:  # a progress bar's update: show it now, keep what follows its last \r
            cut = pending.rindex(b"\r") + 1
            sink.write(pending[:cut])
            pending = pending[cut:]
        sink.flush()
    if pending:
        sink.write(pending)
        sink.flush()


if __name__ == "__main__":
    import signal

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):  # a signal to the run's processes is for them
        signal.signal(sig, signal.SIG_IGN)
    watch(sys.stdin.buffer, sys.stderr.buffer, int(sys.argv[1]), int(sys.argv[2]), "--verbose" in sys.argv[3:])
