"""Several processes as one JAX run (``jax.distributed``): joining it, CPU collectives, and a
watchdog that stops every process when one is gone.

:func:`initialize` joins the run: with a coordinator address, a process count and this process's
id, or with none of them where JAX finds the cluster itself (Slurm, Open MPI, a TPU pod) or reads
its own environment variables (``JAX_COORDINATOR_ADDRESS``, ``JAX_LOCAL_DEVICE_IDS``, ...). It
turns on the CPU backend's gloo collectives first, so that N processes on one machine form a real
multi-host run (how the tests run it, and how to try a launch script before renting a cluster).

JAX itself ends a process whose peer died with a fatal log and a stack trace, after its heartbeat
timeout, or hangs in a collective until then. The watchdog, a thread in each process, sends a
heartbeat every second through the coordinator's key-value store and reads the others': a process
whose heartbeat stops for ``heartbeat_timeout`` seconds, or that reported an error
(:func:`report_failure`), ends this one with one line naming it (exit code :data:`PEER_GONE_EXIT`).
JAX's own timeouts are set to twice ours, as a backstop. When the coordinator itself is gone, JAX's
runtime ends the others at once (exit code 134, SIGABRT), from C++; their stderr passes through
:mod:`ssd_jax.runtime.fatal_line`, which prints that fatal log as the same one line, and drops the
C++ runtime's one-line logs unless ``verbose``.
"""

from __future__ import annotations

import dataclasses
import os
import socket
import sys
import threading
import time

import jax

PEER_GONE_EXIT = 75  # EX_TEMPFAIL: a peer is gone; the same command on every process resumes
_PREFIX = "ssd_jax/"


class LaunchError(ValueError):
    """A launch that cannot start: the message is one line naming what is wrong."""


@dataclasses.dataclass(frozen=True)
class Launch:
    """How this process joins a run: ``coordinator`` (``HOST:PORT``, process 0's; else JAX's
    ``JAX_COORDINATOR_ADDRESS``) with ``num_processes`` and ``process_id``, or none of them (JAX
    detects the cluster); timeouts in seconds."""

    coordinator: str | None = None
    num_processes: int | None = None
    process_id: int | None = None
    heartbeat_timeout: float = 60.0  # a process silent this long is gone
    join_timeout: float = 300.0  # every process joins within this

    def __post_init__(self):
        if (self.num_processes is None) != (self.process_id is None):
            raise LaunchError("--num-processes and --process-id go together: give both (with --coordinator), or "
                              "neither to let JAX detect the cluster (Slurm, Open MPI, a TPU pod)")
        if self.num_processes is not None and self.coordinator is None and not os.environ.get("JAX_COORDINATOR_ADDRESS"):
            raise LaunchError("--num-processes and --process-id need --coordinator HOST:PORT (process 0's address)")
        if self.coordinator is not None:
            host, _, port = self.coordinator.rpartition(":")
            if not host or not port.isdigit() or not 0 < int(port) < 65536:
                raise LaunchError(f"--coordinator {self.coordinator!r} is not HOST:PORT (e.g. node0:1234)")
        if self.num_processes is not None and self.num_processes < 1:
            raise LaunchError(f"--num-processes {self.num_processes}: needs at least 1")
        if self.process_id is not None and self.num_processes is not None and not 0 <= self.process_id < self.num_processes:
            raise LaunchError(f"--process-id {self.process_id}: needs 0 <= id < --num-processes {self.num_processes}")
        if self.heartbeat_timeout <= 0 or self.join_timeout <= 0:
            raise LaunchError("--heartbeat-timeout and --join-timeout need positive seconds")


_watchdog: _Watchdog | None = None


def active() -> bool:
    """Whether this process joined a run of several processes through :func:`initialize`."""
    return _watchdog is not None


def initialize(launch: Launch, verbose: bool = False) -> None:
    """Join the run (before anything starts a JAX backend), then start the watchdog. A process
    that cannot join within ``join_timeout`` (the coordinator unreachable, a process missing) ends
    with one line naming the address, exit code 2; so does a launch without a cluster to detect."""
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    # JAX's preemption service would take SIGTERM from Python's handler (a C++ one, for the whole
    # run); train.run stops all processes at one step on a signal itself.
    jax.config.update("jax_enable_preemption_service", False)
    address = launch.coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS")
    timer = threading.Timer(launch.join_timeout, _not_joined, (launch, address))
    timer.daemon = True
    timer.start()
    try:
        jax.distributed.initialize(launch.coordinator, launch.num_processes, launch.process_id,
                                   initialization_timeout=int(2 * launch.join_timeout) + 1,
                                   heartbeat_timeout_seconds=int(2 * launch.heartbeat_timeout) + 1)
    except (ValueError, RuntimeError) as e:  # nothing to detect, or a refused argument
        raise LaunchError(f"--distributed: {str(e).splitlines()[0]} (no cluster detected: pass --coordinator "
                          "HOST:PORT --num-processes N --process-id I)") from None
    finally:
        timer.cancel()
    if jax.process_count() > 1:
        global _watchdog
        from jax._src.distributed import global_state  # the coordinator's key-value store (Orbax uses it too)

        _filter_stderr(jax.process_index(), jax.process_count(), verbose)
        _watchdog = _Watchdog(global_state.client, jax.process_index(), jax.process_count(),
                              launch.heartbeat_timeout, address or "the coordinator")
        _watchdog.start()


_stderr_filter = None  # the fatal_line process


def _filter_stderr(process: int, count: int, verbose: bool) -> None:
    """This process's stderr (fd 2, for Python and C++ alike) through :mod:`.fatal_line`, in a
    session of its own (a Ctrl-C to the terminal's process group does not reach it; it ignores
    SIGTERM too, and ends when this process has closed fd 2)."""
    import subprocess
    from pathlib import Path

    global _stderr_filter
    script = Path(__file__).with_name("fatal_line.py")
    sys.stderr.flush()
    _stderr_filter = subprocess.Popen(
        [sys.executable, "-I", str(script), str(process), str(count), *(["--verbose"] * verbose)], stdin=subprocess.PIPE,
        stdout=sys.__stderr__.fileno(), stderr=sys.__stderr__.fileno(), close_fds=True, start_new_session=True)
    os.dup2(_stderr_filter.stdin.fileno(), 2)
    _stderr_filter.stdin.close()  # fd 2 holds the pipe now


def peers_alive() -> bool:
    """After an error in a collective: whether every other process is still alive (its heartbeat
    moves). Where one is gone the watchdog ends this process first, within its timeout, naming it."""
    if _watchdog is None:
        return True
    first = _watchdog.heartbeats()
    deadline = time.monotonic() + _watchdog.timeout + 5
    while time.monotonic() < deadline:
        time.sleep(_watchdog.interval)
        now = _watchdog.heartbeats()
        if all(now.get(k) != v or k in _watchdog.finished() for k, v in first.items()):
            return True
    return False


def _reachable(address: str | None) -> bool:
    host, _, port = (address or "").rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=2):
            return True
    except (OSError, ValueError):
        return False


def _not_joined(launch: Launch, address: str | None) -> None:
    """The join timer: one line and exit 2 (JAX's own failure is a fatal log, later)."""
    from jax._src.distributed import global_state  # a detected cluster's address and id are set before the join

    address = address or global_state.coordinator_address
    process = launch.process_id if launch.process_id is not None else global_state.process_id
    count = launch.num_processes or getattr(global_state, "num_processes", None)
    n = f"all {count} processes" if count else "every process"
    if process == 0:
        line = f"{n} did not join the coordinator at {address} within {launch.join_timeout:.0f} s (this is process 0)"
    elif _reachable(address):
        line = f"the coordinator at {address} answers, but {n} did not join within {launch.join_timeout:.0f} s"
    else:
        line = f"cannot reach the coordinator at {address} within {launch.join_timeout:.0f} s"
    _exit(f"error: {line}", 2)


def report_failure(line: str) -> None:
    """Tell the other processes that this one is stopping on an error (``line``, shown by theirs),
    and give them a moment to read it (process 0's exit ends their connection to the coordinator)."""
    if _watchdog is not None:
        _watchdog.stop()
        try:
            _watchdog.client.key_value_set(f"{_PREFIX}failed/{_watchdog.process}", line[:300], allow_overwrite=True)
        except Exception:  # the coordinator is gone too: the others find this process silent
            return
        time.sleep(3 * _watchdog.interval)


def finish() -> None:
    """This process ends normally: the others no longer wait for its heartbeat."""
    if _watchdog is not None:
        _watchdog.stop()
        try:
            _watchdog.client.key_value_set(f"{_PREFIX}done/{_watchdog.process}", "1", allow_overwrite=True)
        except Exception:
            pass


def exit_now(code: int) -> None:
    """End this process at once with ``code`` (JAX's shutdown at exit would wait for every peer),
    once the stderr filter has written what it was given."""
    sys.stdout.flush()
    sys.stderr.flush()
    if _stderr_filter is not None:
        os.close(2)  # the filter's end of file, unless a child process holds the pipe too
        try:
            _stderr_filter.wait(timeout=2)
        except Exception:
            pass
    os._exit(code)


def _exit(line: str, code: int) -> None:
    print(line, file=sys.stderr, flush=True)
    exit_now(code)


class _Watchdog(threading.Thread):
    """Heartbeats through the key-value store; ends the process when a peer is gone."""

    def __init__(self, client, process: int, count: int, timeout: float, address: str):
        super().__init__(name="ssd_jax-watchdog", daemon=True)
        self.client, self.process, self.count, self.timeout, self.address = client, process, count, timeout, address
        self.interval = max(0.2, min(1.0, timeout / 10))
        self.silence = timeout - 4 * self.interval  # found within a beat or two more: gone within timeout
        self._stopped = threading.Event()

    def stop(self) -> None:
        self._stopped.set()

    def _values(self, kind: str) -> dict[int, str]:
        return {int(k.rsplit("/", 1)[1]): v for k, v in self.client.key_value_dir_get(f"{_PREFIX}{kind}/")}

    def heartbeats(self) -> dict[int, str]:
        """Every other process's last heartbeat value ("" before its first)."""
        try:
            alive = self._values("alive")
        except Exception:
            alive = {}
        return {k: alive.get(k, "") for k in range(self.count) if k != self.process}

    def finished(self) -> set[int]:
        try:
            return {*self._values("done"), *self._values("failed")}
        except Exception:
            return set()

    def run(self) -> None:
        beat, start = 0, time.monotonic()
        seen: dict[int, tuple[str, float]] = {}
        last_answer = start
        while not self._stopped.wait(self.interval if beat else 0):
            beat += 1
            now = time.monotonic()
            try:
                self.client.key_value_set(f"{_PREFIX}alive/{self.process}", str(beat), allow_overwrite=True)
                alive, failed, done = self._values("alive"), self._values("failed"), self._values("done")
            except Exception:  # the coordinator does not answer (JAX's runtime ends this process first, as a rule)
                if self.process != 0 and time.monotonic() - last_answer > self.timeout:
                    self._gone(0, f"the coordinator at {self.address} does not answer")
                continue
            last_answer = time.monotonic()
            if self._stopped.is_set():
                return
            for k, line in sorted(failed.items()):
                if k != self.process:
                    self._gone(k, f"stopped: {line}")
            for k in range(self.count):
                if k == self.process or k in done:
                    continue
                value = alive.get(k, "")
                if seen.get(k, (None,))[0] != value:
                    seen[k] = (value, now)
                silent = now - (seen[k][1] if value else start)
                if silent > self.silence:
                    self._gone(k, f"no heartbeat for {silent:.0f} s")

    def _gone(self, k: int, why: str) -> None:
        if self._stopped.is_set():
            return
        _exit(f"error: process {k} of {self.count} is gone ({why}); stopping this one (process {self.process}): "
              "rerun the same command on every process to resume from the last checkpoint", PEER_GONE_EXIT)
