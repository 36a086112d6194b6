"""train.run's faults and resumes, and train.run on JAX's distributed runtime with real processes:
each a process of its own with one CPU device, joined through a coordinator on localhost, their
collectives over gloo.

The reference is one uninterrupted process with two CPU devices on the same global batch (2 = 1
sample x 2 devices). Checked: two processes train as the reference does; a run killed (SIGKILL)
and stopped (SIGTERM) in one process and in two, resumed across process counts each time, ends
with the reference's state bit for bit; a SIGKILL of either process stops the other in one line
within the heartbeat timeout; a SIGTERM to one stops both at one step, saved; a run of one
process resumes in two with ``shard_params=true``.
"""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = [pytest.mark.cli, pytest.mark.training, pytest.mark.xdist_group("distributed")]

ROOT = Path(__file__).resolve().parents[1]
HEARTBEAT_S = 20
STEPS, SAVE_EVERY = 8, 2
SHARDED_TOLERANCE = 2e-5  # shard_params=true against the replicated reference, max |diff| after 6 steps
SMALL = ["synthetic_train_scenes=8", "synthetic_eval_scenes=2", "synthetic_size=32x32", "micro_batch=1",
         "log_every=1", "progress=false", f"steps={STEPS}", "keep=10"]


def _env(devices: int) -> dict:
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f)
    if devices > 1:
        flags += f" --xla_force_host_platform_device_count={devices}"
    return {**os.environ, "XLA_FLAGS": flags.strip(), "JAX_PLATFORMS": "cpu"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Processes:
    """``n`` train.run processes of one run; each one's stdout and stderr in files beside the workdir."""

    def __init__(self, workdir: Path, n: int, *extra: str, tag: str = "run"):
        self.workdir, port = workdir, _free_port()
        self.logs = [(workdir.parent / f"{workdir.name}.{tag}.p{i}.out", workdir.parent / f"{workdir.name}.{tag}.p{i}.err")
                     for i in range(n)]
        self.procs = []
        for i, (out, err) in enumerate(self.logs):
            cmd = [sys.executable, "-m", "train.run", "--workdir", str(workdir), "--coordinator", f"127.0.0.1:{port}",
                   "--num-processes", str(n), "--process-id", str(i), "--heartbeat-timeout", str(HEARTBEAT_S),
                   "--join-timeout", "120", *SMALL, f"save_every={SAVE_EVERY}", *extra]
            with open(out, "w") as o, open(err, "w") as e:
                self.procs.append(subprocess.Popen(cmd, cwd=ROOT, stdout=o, stderr=e, env=_env(1)))

    def wait(self, timeout: float = 900) -> list[int]:
        return [p.wait(timeout=timeout) for p in self.procs]

    def out(self, i: int) -> str:
        return self.logs[i][0].read_text()

    def err(self, i: int) -> str:
        return self.logs[i][1].read_text()

    def wait_for(self, ready, what: str, timeout: float = 600) -> None:
        deadline = time.time() + timeout
        while not ready() and all(p.poll() is None for p in self.procs) and time.time() < deadline:
            time.sleep(0.05)
        assert ready(), f"no {what}: " + " | ".join(self.out(i) + self.err(i) for i in range(len(self.procs)))

    def kill_and_time(self, victim: int, survivor: int) -> tuple[int, float]:
        """SIGKILL process ``victim``: ``survivor``'s exit code and how long after the kill it came."""
        self.procs[victim].send_signal(signal.SIGKILL)
        killed = time.monotonic()
        code = self.procs[survivor].wait(timeout=3 * HEARTBEAT_S)
        return code, time.monotonic() - killed

    def kill_all(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
                p.wait()


def _one_process(workdir: Path, *extra: str, wait: bool = True):
    """One process with two devices (``save_every`` as given, else :data:`SAVE_EVERY`)."""
    cmd = [sys.executable, "-m", "train.run", "--workdir", str(workdir), *SMALL, f"save_every={SAVE_EVERY}", *extra]
    if wait:
        return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900, env=_env(2))
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=_env(2))


def _saved(workdir: Path, step: int) -> bool:
    return (workdir / "checkpoints" / str(step) / "_CHECKPOINT_METADATA").exists()


def _export_params(workdir: Path) -> list[np.ndarray]:
    import jax

    from ssd_jax.checkpoint import load_checkpoint

    params, _ = load_checkpoint(workdir / "export")
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(params)]


def _checkpoint(workdir: Path, step: int) -> tuple[list[np.ndarray], dict]:
    """A training checkpoint's state (on this process's one device, whatever the run's topology) and data position."""
    import jax
    import orbax.checkpoint as ocp

    step_dir, one = workdir.resolve() / "checkpoints" / str(step), jax.sharding.SingleDeviceSharding(jax.devices()[0])
    with ocp.PyTreeCheckpointer() as c:
        tree = c.metadata(step_dir / "state").item_metadata.tree
        state = c.restore(step_dir / "state", args=ocp.args.PyTreeRestore(
            restore_args=jax.tree_util.tree_map(lambda _: ocp.ArrayRestoreArgs(sharding=one), tree)))
    with ocp.CheckpointManager(workdir.resolve() / "checkpoints") as m:
        data = m.restore(step, args=ocp.args.Composite(data=ocp.args.JsonRestore()))["data"]
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(state)], data


def _newest(workdir: Path) -> int:
    return max(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())


def _max_difference(a: list[np.ndarray], b: list[np.ndarray]) -> float:
    assert len(a) == len(b)
    return max(float(np.max(np.abs(x.astype(np.float64) - y.astype(np.float64)))) if x.size else 0.0
               for x, y in zip(a, b, strict=True))


def _logged_steps(workdir: Path) -> list[int]:
    metrics = workdir / "metrics.jsonl"
    lines = metrics.read_text().splitlines() if metrics.is_file() else []
    return [json.loads(x)["step"] for x in lines if x.endswith("}")]


def _wait_for(proc, ready, what: str, timeout: float = 600) -> None:
    deadline = time.time() + timeout
    while not ready() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, f"the run ended before {what}: " + proc.communicate()[0]
    assert ready(), f"no {what} in {timeout} s"


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """One process, two devices, the same global batch: the run every multi-process run must equal."""
    workdir = tmp_path_factory.mktemp("distributed") / "one_process"
    done = _one_process(workdir)
    assert done.returncode == 0, done.stdout + done.stderr
    return workdir


def test_two_processes_train_as_one_process_with_two_devices(reference, tmp_path):
    run = Processes(tmp_path / "two", 2)
    try:
        codes = run.wait()
    finally:
        run.kill_all()
    assert codes == [0, 0], [run.out(i) + run.err(i) for i in range(2)]
    difference = _max_difference(_export_params(reference), _export_params(tmp_path / "two"))
    assert difference <= 1e-6, difference
    state_a, data_a = _checkpoint(reference, STEPS)  # the optimizer state too
    state_b, data_b = _checkpoint(tmp_path / "two", STEPS)
    assert _max_difference(state_a, state_b) <= 1e-6 and data_a == data_b
    # The workdir is written once, by process 0; the other logs nothing but its warnings.
    assert _logged_steps(tmp_path / "two") == list(range(1, STEPS + 1))
    assert "---- summary ----" in run.out(0) and "---- summary ----" not in run.out(1)
    assert "INFO:train" in run.err(0) and "INFO:train" not in run.err(1) and "Traceback" not in run.err(1)
    for name in ("config.json", "predictions.png", "summary.json", "init_eval.json", "export", "synthetic"):
        assert (tmp_path / "two" / name).exists(), name
    assert not list((tmp_path / "two").glob("*.partial")) and not list((tmp_path / "two").glob(".*partial*"))


def test_killed_and_stopped_runs_resume_exactly_in_one_process_or_two(reference, tmp_path):
    """One run, interrupted three ways and resumed each time, ends with the reference's state bit
    for bit, no step logged twice:

    1. one process, SIGKILL after its first checkpoint;
    2. resumed in two processes (1 -> 2); SIGKILL process 1 after the next checkpoint: process 0
       ends within the heartbeat timeout in one line;
    3. resumed in two processes; SIGTERM to process 1 between two periodic saves: both stop at
       one step, saved on the signal;
    4. resumed in one process (2 -> 1), to the end.
    """
    workdir = tmp_path / "w"
    proc = _one_process(workdir, wait=False)
    _wait_for(proc, lambda: _saved(workdir, SAVE_EVERY), "its first checkpoint")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    first = _newest(workdir)
    assert first < STEPS - 2 * SAVE_EVERY, "killed too late to test the resumes"

    run = Processes(workdir, 2, tag="killed")
    try:
        run.wait_for(lambda: _saved(workdir, first + SAVE_EVERY), "a checkpoint after the resume")
        code, took = run.kill_and_time(1, 0)
    finally:
        run.kill_all()
    err = run.err(0)
    assert f"resuming from step {first}" in run.out(0)
    assert code == 75 and took <= HEARTBEAT_S, (code, took, err)
    assert "error: process 1 of 2 is gone (no heartbeat for" in err and "Traceback" not in err, err
    assert [line for line in err.splitlines() if line.startswith("error:")] == [err.strip().splitlines()[-1]], err
    second = _newest(workdir)
    assert second < STEPS - SAVE_EVERY, "killed too late to test a resume"

    again = Processes(workdir, 2, tag="stopped")
    try:
        again.wait_for(lambda: _saved(workdir, second + SAVE_EVERY), "a checkpoint after the second resume")
        again.procs[1].send_signal(signal.SIGTERM)
        codes = again.wait(timeout=300)
    finally:
        again.kill_all()
    assert codes == [143, 143], [again.out(i) + again.err(i) for i in range(2)]
    assert f"resuming from step {second}" in again.out(0) and "Traceback" not in again.err(0) + again.err(1)
    stopped = int(again.out(0).split("stopped at step ")[1].split(";")[0])
    assert second < stopped <= STEPS and _saved(workdir, stopped) and not _saved(workdir, stopped + 1)
    assert stopped % SAVE_EVERY, "stopped on a periodic save: the save on the signal went untested"

    finished = _one_process(workdir)
    assert finished.returncode == 0, finished.stdout + finished.stderr
    assert f"resuming from step {stopped}" in finished.stdout and "differs" not in finished.stdout + finished.stderr
    assert (workdir / "predictions.png").is_file()  # drawn from the trained model alone, also after a resume
    assert _logged_steps(workdir) == list(range(1, STEPS + 1))  # every row whole, none twice
    (a_state, a_data), (b_state, b_data) = _checkpoint(reference, STEPS), _checkpoint(workdir, STEPS)
    assert a_data == b_data
    for x, y in zip(a_state, b_state, strict=True):
        np.testing.assert_array_equal(x, y)
    assert _max_difference(_export_params(reference), _export_params(workdir)) == 0
    again = _one_process(workdir)  # a finished run
    assert again.returncode == 0 and f"is finished (step {STEPS} of {STEPS}): nothing to do" in again.stdout, again.stdout


def test_a_run_of_one_process_resumes_in_two_with_sharded_params(reference, tmp_path):
    """The reference's checkpoint at step 2 resumes in two processes with ``shard_params=true``
    (every large param and its Adam moments split over the processes' devices):
    restored with the new sharding, saved by both together, and equal to the reference at the end."""
    workdir = tmp_path / "w"
    shutil.copytree(reference, workdir)
    for entry in [*(workdir / "checkpoints" / str(s) for s in range(3, STEPS + 1)), workdir / "export",
                  workdir / "summary.json"]:
        if entry.is_dir():
            shutil.rmtree(entry)
        elif entry.exists():
            entry.unlink()
    run = Processes(workdir, 2, "shard_params=true")
    try:
        codes = run.wait()
    finally:
        run.kill_all()
    assert codes == [0, 0], [run.out(i) + run.err(i) for i in range(2)]
    assert "resuming from step 2" in run.out(0)
    # Sharded, XLA reduces the gradients in another order (a reduce-scatter, not an all-reduce):
    # float32 rounding, which Adam's division by sqrt(v) enlarges on near-zero gradients. Seen:
    # 5.0e-6 after 6 steps (params up to 3.6); replicated, the two runs are identical.
    difference = _max_difference(_export_params(reference), _export_params(workdir))
    assert difference <= SHARDED_TOLERANCE, difference
    state_a, _ = _checkpoint(reference, STEPS)
    state_b, _ = _checkpoint(workdir, STEPS)  # every shard was written
    assert _max_difference(state_a, state_b) <= SHARDED_TOLERANCE


def test_a_killed_coordinator_stops_the_others_in_one_line(tmp_path):
    run = Processes(tmp_path / "w", 2, tag="coordinator")
    try:
        run.wait_for(lambda: "devices:" in run.err(0), "joined run")
        code, took = run.kill_and_time(0, 1)
    finally:
        run.kill_all()
    err = run.err(1)
    assert code != 0 and took <= HEARTBEAT_S, (code, took, err)
    assert err.strip().splitlines()[-1].startswith("error: process 0 of 2 is gone"), err
    assert "Check failure stack trace" not in err and "Terminating process" not in err, err


def test_a_process_that_cannot_reach_the_coordinator_says_so_in_time(tmp_path):
    port = _free_port()
    cmd = [sys.executable, "-m", "train.run", "--workdir", str(tmp_path / "w"), "--coordinator", f"127.0.0.1:{port}",
           "--num-processes", "2", "--process-id", "1", "--join-timeout", "5", *SMALL]
    t0 = time.monotonic()
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120, env=_env(1))
    took = time.monotonic() - t0
    assert done.returncode == 2 and took < 60, (took, done.stderr)
    assert done.stderr.strip().splitlines()[-1] == f"error: cannot reach the coordinator at 127.0.0.1:{port} within 5 s"
    assert not (tmp_path / "w").exists()


@pytest.mark.parametrize("argv, message", [
    (["--num-processes", "2"], "--num-processes and --process-id go together"),
    (["--coordinator", "node0", "--num-processes", "2", "--process-id", "0"], "is not HOST:PORT"),
    (["--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"], "needs 0 <= id < --num-processes 2"),
    (["--num-processes", "2", "--process-id", "0"], "need --coordinator HOST:PORT"),
])
def test_a_wrong_launch_is_one_argparse_line(argv, message, tmp_path, capsys):
    from train.run import main

    with pytest.raises(SystemExit) as e:
        main(["--workdir", str(tmp_path / "w"), *argv])
    assert e.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "w").exists()
