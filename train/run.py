"""Fine-tune Marigold-SSD.

    python -m train.run [--config demo|paper|paper_low_density] [--workdir DIR]
                        [--init CKPT] [--hypersim DIR] [--vkitti DIR] [key=value ...]

``demo`` (default): a tiny random-init model on built-in synthetic scenes, minutes on a CPU.
``paper``: from a converted checkpoint on Hypersim + Virtual KITTI 2 with the paper's recipe.
``--distributed``: one process per host of a multi-host run (docs/distributed.md), all on one workdir.
Everything is written under ``--workdir``: ``checkpoints/`` (Orbax, resumable: run the same
command again), ``metrics.jsonl``, ``tb/`` (TensorBoard), ``predictions.png``, ``export/``
(an inference checkpoint for ``python -m ssd_jax.infer``) and ``summary.json``.
"""

from __future__ import annotations

import argparse
import logging
import shlex
import signal
import sys
import traceback
from pathlib import Path

from ssd_jax.checkpoint import CheckpointError
from ssd_jax.runtime import compile_cache, cpu_process, distributed, hosts
from ssd_jax.runtime.cli_logging import OWN_LOGGERS, setup_logging
from ssd_jax.runtime.errors import os_error_line
from ssd_jax.runtime.locks import LockedError
from ssd_jax.runtime.paths import check_apart

from .checkpointing import TrainCheckpointError
from .config import PRESETS, apply_overrides
from .data.datasets import DataError
from .loop import Stopped, WorkdirError, claim_workdir, run

SAMPLE = Path(__file__).resolve().parents[1] / "samples" / "room"  # held-out scene 0 of the demo's scenes


def _shown(path: Path) -> str:
    """``path`` for a command to copy: relative to the working directory when it lies below it, quoted."""
    try:
        text = str(Path(path).resolve().relative_to(Path.cwd()))
    except ValueError:
        text = str(path)
    return shlex.quote(text)


def print_summary(s: dict, cfg=None) -> None:
    """The run's summary (its scores in metres beside the held-out GT's range), then what to run next."""
    def fmt(d):
        return f"MAE {d['mae']:.3f} m, RMSE {d['rmse']:.3f} m" if d else "n/a"

    print("---- summary ----")
    if s.get("loss_first") is not None:
        print(f"loss: first step {s['loss_first']:.4f} -> last 10 steps {s['loss_last_10']:.4f}")
    final = s.get("final")
    if final:
        if final.get("gt_min") is not None:
            scenes = f"{s['eval_scenes']} " if s.get("eval_scenes") else ""
            print(f"held-out: {scenes}scenes, GT depth {final['gt_min']:.2f}..{final['gt_max']:.2f} m "
                  f"(mean {final['gt_mean']:.2f} m), 1% of the pixels as points")
        print(f"held-out, at init:              {fmt(s.get('init', {}))}")
        print(f"held-out, trained:              {fmt(final)}")
        print(f"held-out, trained, no condition: {fmt(s.get('final_zero_condition', {}))}")
        print(f"held-out, barycentric interp.:  MAE {final['interp_mae']:.3f} m, RMSE {final['interp_rmse']:.3f} m")
    resolution = f" (it processes at {s['processing_resolution']} px, as trained)" if s.get("processing_resolution") else ""
    print(f"inference checkpoint: {_shown(Path(s['export']))}{resolution}")
    if cfg is not None and cfg.data == "synthetic":
        _print_next_steps(s, cfg)


def _print_next_steps(s: dict, cfg) -> None:
    """The commands to run the export next, writing beside the workdir (never inside it: a resume
    refuses a workdir holding files train.run did not write), named after it."""
    workdir = Path(s["export"]).parent
    export, name = _shown(Path(s["export"])), workdir.name or "demo"
    ours = cfg.seed == 0 and tuple(cfg.synthetic_size) == (64, 64)  # the sample is scene 0 of these held-out scenes
    if SAMPLE.is_dir():
        sample, out = _shown(SAMPLE), _shown(workdir.parent / f"{name}_room_depth")
        scene0 = (s.get("final") or {}).get("maes", [None])[0] if ours else None
        said = (f"held-out scene 0 (its MAE above: {scene0:.3f} m)" if scene0 is not None else
                "held-out scene 0 of the demo's scenes" + ("" if ours else ", not of this run's"))
        print(f"next: the export on the sample {sample}, {said}:")
        print(f"  python -m ssd_jax.infer --checkpoint {export} --image {sample}/image.png --sparse {sample}/sparse.npy "
              f"--gt {sample}/gt.npy --out {out}.npy --vis {out}.png --vis-points")
    size = f" --size {cfg.synthetic_size[1]}x{cfg.synthetic_size[0]}" if tuple(cfg.synthetic_size) != (64, 64) else ""
    seed = f" --seed {cfg.seed}" if cfg.seed else ""
    data, results = shlex.quote(f"data/{name}_synthetic"), shlex.quote(f"results/{name}_synthetic")
    print(f"and on all {cfg.synthetic_eval_scenes} held-out scenes with the evaluation tools (pip install -e \".[eval]\"):")
    print(f"  python -m eval.prepare --dataset synthetic --count {cfg.synthetic_eval_scenes}{size}{seed} "
          f"--out {data} && python -m eval.run --data {data} --checkpoint {export} --out {results}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m train.run", description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="demo", choices=sorted(PRESETS),
                   help="preset: demo (tiny model, synthetic scenes), paper, paper_low_density, or the paper's density "
                        "ablation paper_density_a|b|c; any of them with variant=... for the fusion ablation "
                        "(default: %(default)s)")
    p.add_argument("--workdir", type=Path, default=None, help="default: runs/<preset>")
    p.add_argument("--init", help="converted ssd-jax checkpoint to start from")
    p.add_argument("--hypersim", help="Hypersim root (Marigold preprocessed: train/filename_meta_train.csv)")
    p.add_argument("--vkitti", help="Virtual KITTI 2 root")
    g = p.add_argument_group("several processes (docs/distributed.md)")
    g.add_argument("--distributed", action="store_true",
                   help="one process of a multi-host run: JAX detects the cluster (Slurm, Open MPI, a TPU pod, its "
                        "JAX_COORDINATOR_ADDRESS...) unless the next three are given (they imply --distributed)")
    g.add_argument("--coordinator", metavar="HOST:PORT", help="process 0's address, the same on every process")
    g.add_argument("--num-processes", type=int, metavar="N", help="how many processes the run has")
    g.add_argument("--process-id", type=int, metavar="I", help="this process's id, 0..N-1 (0 writes the workdir's files)")
    g.add_argument("--heartbeat-timeout", type=float, default=60.0, metavar="S",
                   help="a process silent this long is gone, and the others stop (default: %(default)s s)")
    g.add_argument("--join-timeout", type=float, default=300.0, metavar="S",
                   help="every process must join within this (default: %(default)s s)")
    p.add_argument("overrides", nargs="*", help="key=value config overrides, e.g. steps=100 micro_batch=4")
    p.add_argument("--redo-final", action="store_true",
                   help="a finished run: evaluate and export it again (otherwise it only prints its summary)")
    p.add_argument("--force", action="store_true",
                   help="write into a --workdir that holds files train.run did not write (its outputs there are "
                        "replaced; other files stay)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (the same as progress=false)")
    p.add_argument("--verbose", action="store_true",
                   help="also name the CPU settings the tool restarts with, and third-party INFO logs (Orbax, JAX)")
    return p


class _Signalled(BaseException):
    """SIGTERM outside the training steps (setup, evaluation, export), raised like Ctrl-C's KeyboardInterrupt."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _raise_signalled(signum, frame):
    raise _Signalled(signum)


_failure: list[str] = []  # this process's error line, told to the other processes of a distributed run


def _error(line: str) -> int:
    print(f"error: {line}", file=sys.stderr, flush=True)
    _failure.append(line)
    return 2


def main(argv=None, *, restart_for_cpu: bool = False) -> int:
    """``restart_for_cpu``: the command-line entry point's (``cpu_process``), once the command line is checked.
    In a distributed run, a process that stops on an error tells the others (which then stop too) and
    ends at once; those that finish, or stop together at a signal, end normally."""
    before = signal.signal(signal.SIGTERM, _raise_signalled)  # the training loop defers it to a step boundary
    _failure.clear()
    try:
        code = _main(argv, restart_for_cpu)
    except BaseException as e:
        if not distributed.active():
            raise
        if isinstance(e, SystemExit):  # a refusal from the build ("error: ..."), or an exit code
            if isinstance(e.code, str):
                print(e.code, file=sys.stderr, flush=True)
            distributed.report_failure(e.code.removeprefix("error: ") if isinstance(e.code, str) else f"exit code {e.code}")
            distributed.exit_now(2 if isinstance(e.code, str) else int(e.code or 0))
        if distributed.peers_alive():  # else the watchdog ends this process, naming the one gone
            traceback.print_exc()
        distributed.report_failure(f"{type(e).__name__}: {e}".splitlines()[0])
        distributed.exit_now(1)
    finally:
        signal.signal(signal.SIGTERM, before)
    if distributed.active():
        if _failure:
            distributed.report_failure(_failure[-1])
            distributed.exit_now(code)
        distributed.finish()
    return code


def _main(argv, restart_for_cpu: bool) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    setup_logging(args.verbose)
    cfg = PRESETS[args.config]
    extra = [f"{k}={v}" for k, v in (("init", args.init), ("hypersim", args.hypersim), ("vkitti", args.vkitti)) if v]
    if args.no_progress:
        extra.append("progress=false")
    try:
        cfg = apply_overrides(cfg, extra + args.overrides)
    except ValueError as e:
        p.error(str(e))
    workdir = args.workdir or Path("runs") / cfg.name
    try:
        check_apart({"--workdir": workdir}, {"--init": cfg.init or None, "--hypersim": cfg.hypersim or None,
                                             "--vkitti": cfg.vkitti or None}, WorkdirError)
        claim_workdir(workdir.resolve(), args.force)  # a refusal answers before any re-run or JAX start (writes nothing)
    except WorkdirError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        launch = _launch(args)
    except distributed.LaunchError as e:
        p.error(str(e))
    if restart_for_cpu:
        cpu_process.reexec_with_cpu_settings(differentiates=True, verbose=args.verbose)  # training: the kept heap only
    if launch is not None:
        try:
            distributed.initialize(launch, args.verbose)
        except distributed.LaunchError as e:
            return _error(str(e))
        if not hosts.is_primary():  # process 0 logs the run; the others only their warnings and errors
            for name in ("", *OWN_LOGGERS):
                logging.getLogger(name).setLevel(logging.WARNING)
    compile_cache.enable()
    try:
        summary = run(cfg, workdir, args.redo_final, args.force)
    except Stopped as e:
        if hosts.is_primary():
            print(str(e), flush=True)
        return 128 + e.signum
    except (KeyboardInterrupt, _Signalled) as e:
        print("stopped before a checkpoint of the step reached was saved (while setting up, evaluating, exporting, "
              "or at a second Ctrl-C); the checkpoints saved before are kept: rerun the same command to resume",
              flush=True)
        name = signal.Signals(getattr(e, "signum", signal.SIGINT)).name
        _failure.append(f"{name} while setting up, evaluating or exporting")
        return 128 + getattr(e, "signum", signal.SIGINT)
    except (TrainCheckpointError, CheckpointError, WorkdirError, DataError, LockedError) as e:
        return _error(str(e))
    except OSError as e:  # an unwritable or full workdir outside a checkpoint save
        return _error(os_error_line(e))
    if hosts.is_primary():
        print_summary(summary, cfg)
    return 0


def _launch(args) -> distributed.Launch | None:
    """How this process joins a distributed run; None for a run of one process."""
    if not (args.distributed or args.coordinator or args.num_processes is not None or args.process_id is not None):
        return None
    return distributed.Launch(args.coordinator, args.num_processes, args.process_id,
                              args.heartbeat_timeout, args.join_timeout)


if __name__ == "__main__":
    sys.exit(main(restart_for_cpu=True))
