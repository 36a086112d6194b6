"""ssd_jax.runtime.fatal_line: JAX's fatal log for a gone peer becomes one line; the rest passes."""

import io
import subprocess
import sys
from pathlib import Path

from ssd_jax.runtime.fatal_line import gone_line, watch

FATAL = (b"F1223 21:16:47.513586    6181 client.h:80] Terminating process because the JAX distributed service "
         b"detected fatal errors. This most likely indicates that another task died; see the other task logs\n")


def _watched(data: bytes, verbose: bool = False) -> bytes:
    out = io.BytesIO()
    watch(io.BufferedReader(io.BytesIO(data)), out, 1, 3, verbose)
    return out.getvalue()


def test_the_fatal_log_becomes_one_line_naming_the_process():
    coordinator = b"absl::Status: UNAVAILABLE: Failed to send RPC to coordination service. Either the leader task\n"
    out = _watched(b"INFO:train:devices: 2 x cpu\n" + FATAL + coordinator + b"*** Check failure stack trace: ***\n"
                   b"    @     0x7f3aba240634  absl::LogMessage::SendToLog()\n")
    assert out.decode().splitlines() == ["INFO:train:devices: 2 x cpu", gone_line(coordinator, 1, 3)]
    assert gone_line(coordinator, 1, 3).startswith("error: process 0 of 3 is gone (the coordinator stopped answering)")
    heartbeat = b"UNAVAILABLE: Task 2 heartbeat timeout. This indicates that the remote task has failed\n"
    assert _watched(FATAL + heartbeat).decode().startswith("error: process 2 of 3 is gone (no heartbeat)")


def test_the_runtimes_one_line_logs_are_dropped_unless_verbose_and_a_progress_bar_goes_on():
    noise = b"E1223 21:24:43.253484    7150 coordination_service_agent.cc:289] Polled an error\n"
    data = b"error: a line of ours\n" + noise + b"train:  10%\rtrain:  20%\r"
    assert _watched(data) == b"error: a line of ours\ntrain:  10%\rtrain:  20%\r"
    assert _watched(data, verbose=True) == data


def test_the_filter_process_ignores_sigterm_and_ends_with_its_input(tmp_path):
    script = Path(__file__).resolve().parents[1] / "ssd_jax" / "runtime" / "fatal_line.py"
    proc = subprocess.Popen([sys.executable, "-I", str(script), "0", "2"], stdin=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdin.write(b"before\n")
    proc.stdin.flush()
    assert proc.stderr.readline() == b"before\n"  # it runs: its handlers are set
    proc.terminate()  # SIGTERM: for the run's processes, not for it
    proc.stdin.write(b"after\n")
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0 and err == b"after\n"
