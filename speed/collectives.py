"""What a step of two processes costs against one process with two devices, on this machine.

    python -m speed.collectives                       # the demo model, 32x32, 1 sample per device
    python -m speed.collectives --steps 16 --size 64x64 --micro-batch 2

Both train the same global batch with ``train.run``, the same number of steps: once as two
processes of one CPU device each (a real multi-host run: JAX's distributed runtime on localhost,
gradients all-reduced over gloo, a stop flag exchanged per step, a heartbeat thread), once as one
process with two CPU devices (``--xla_force_host_platform_device_count=2``, collectives in
memory). The step time is the median over the logged steps after the first two (compilation)
and before the last (its checkpoint save), from ``metrics.jsonl``'s ``samples_per_s``. This shows
what the collectives cost here, on one machine's loopback, not what they cost on a cluster.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _overrides(args) -> list[str]:
    return [f"steps={args.steps}", f"save_every={args.steps}", "log_every=1", f"micro_batch={args.micro_batch}",
            f"synthetic_size={args.size}", "synthetic_train_scenes=16", "synthetic_eval_scenes=1", "progress=false"]


def _env(devices: int) -> dict:
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f)
    if devices > 1:
        flags += f" --xla_force_host_platform_device_count={devices}"
    return {**os.environ, "XLA_FLAGS": flags.strip(), "JAX_PLATFORMS": "cpu"}


def step_seconds(workdir: Path, global_batch: int) -> float:
    """The median seconds per step of a finished run, compilation and the final save left out."""
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    rates = [r["samples_per_s"] for r in rows[2:-1]]
    if not rates:
        raise SystemExit(f"error: {workdir} logged too few steps to time: use more --steps")
    return global_batch / statistics.median(rates)


def _run(cmds: list[list[str]], env: dict) -> None:
    procs = [subprocess.Popen(c, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for c in cmds]
    try:
        for p in procs:
            _, err = p.communicate()
            if p.returncode:
                last = err.strip().splitlines()[-1] if err.strip() else ""
                raise SystemExit(f"error: a run failed (exit {p.returncode}): {last}")
    finally:
        for p in procs:  # the others of a failed run
            if p.poll() is None:
                p.kill()
                p.wait()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m speed.collectives", description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=12, help="steps per run (default: %(default)s)")
    ap.add_argument("--size", default="32x32", help="synthetic scene size, WxH (default: %(default)s)")
    ap.add_argument("--micro-batch", type=int, default=1, help="samples per device (default: %(default)s)")
    args = ap.parse_args(argv)
    if args.steps < 4:
        ap.error("--steps needs at least 4 (the first two compile, the last saves)")
    with tempfile.TemporaryDirectory(prefix="ssd_jax_collectives_") as tmp:
        base = [sys.executable, "-m", "train.run", *_overrides(args)]
        synth = f"synthetic_dir={Path(tmp) / 'scenes'}"
        one = Path(tmp) / "one_process"
        _run([[*base, synth, "--workdir", str(one)]], _env(2))
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        two = Path(tmp) / "two_processes"
        _run([[*base, synth, "--workdir", str(two), "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
               "--process-id", str(i)] for i in range(2)], _env(1))
        batch = 2 * args.micro_batch
        t_one, t_two = step_seconds(one, batch), step_seconds(two, batch)
    print(f"global batch {batch} ({args.micro_batch} per device), {args.size}, median of steps 3..{args.steps - 1}:")
    print(f"  one process, two devices:    {t_one * 1000:8.1f} ms per step")
    print(f"  two processes, one device each: {t_two * 1000:5.1f} ms per step")
    print(f"  ratio (two processes / one): {t_two / t_one:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
