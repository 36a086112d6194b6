"""The paper's late-vs-early fusion ablation (Sec. 5), small: every variant fine-tuned the same way
on the synthetic scenes, then scored held out at several condition densities.

    python -m train.ablation --out runs/ablation [--densities 0.005,0.02,0.05] [--variants ...] [key=value ...]

Each variant is a ``train.run`` of the ``demo`` preset (tiny random model, 64x64 synthetic
scenes, 240 steps; ``key=value`` overrides apply to all) with ``variant=...`` in ``OUT/<variant>/``,
all on the same scenes (``OUT/synthetic``) and seed. Rerunning the command resumes an
interrupted run and skips finished ones. It writes ``OUT/ablation.json``, ``OUT/ablation.md``
(MAE / RMSE per variant and density, the barycentric baseline, each variant's train step time
against late fusion) and ``OUT/ablation.png`` (MAE against density).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from pathlib import Path

import numpy as np

from ssd_jax.checkpoint import CheckpointError, load_checkpoint
from ssd_jax.configs import VARIANTS
from ssd_jax.runtime import compile_cache, cpu_process
from ssd_jax.runtime.cli_logging import setup_logging
from ssd_jax.runtime.errors import os_error_line
from ssd_jax.runtime.locks import LockedError
from ssd_jax.variants import variants_arg

from .build import build_datasets
from .checkpointing import TrainCheckpointError
from .config import PRESETS, TrainConfig, apply_overrides
from .data.datasets import DataError
from .evaluate import evaluate
from .loop import Stopped, WorkdirError, run

log = logging.getLogger("train")
MARK = ".ssd-jax-ablation"
OUTPUTS = ("ablation.json", "ablation.md", "ablation.png", "synthetic", *VARIANTS)
DENSITIES = (0.005, 0.02, 0.05)  # of the pixels: ~20, ~80, ~200 points at 64x64


def claim(out: Path, force: bool) -> None:
    """``out`` new, empty, this command's (its mark), or ``force``; else ``WorkdirError`` naming it."""
    if out.exists() and not out.is_dir():
        raise WorkdirError(f"--out {out} is a file, not a folder")
    entries = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
    foreign = [e for e in entries if e not in OUTPUTS and e != MARK]
    if entries and MARK not in entries and not force:
        raise WorkdirError(f"--out {out} holds files train.ablation did not write ({', '.join((foreign or entries)[:3])}); "
                           "use another folder, or pass --force (only " + ", ".join(OUTPUTS) + " are written)")
    out.mkdir(parents=True, exist_ok=True)
    (out / MARK).write_text("a train.ablation folder: rerun the same command to resume\n")


def step_seconds(workdir: Path, cfg: TrainConfig) -> float | None:
    """Median seconds per optimizer step from ``metrics.jsonl``, the first logged interval (the
    compilation) left out (and that of each resume, which starts a new log interval at a compile)."""
    path = workdir / "metrics.jsonl"
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []
    rates = [r["samples_per_s"] for r in rows if r.get("samples_per_s")][1:]
    return float(np.median([cfg.effective_batch / r for r in rates])) if rates else None


def score(cfg: TrainConfig, workdir: Path, densities) -> dict:
    """Held-out MAE / RMSE (metres) of ``workdir/export`` at each density, and the interpolation's."""
    from ssd_jax.model import SSDModel

    params, config = load_checkpoint(workdir / "export")
    _, _, eval_set = build_datasets(cfg, workdir)
    model = SSDModel(config)
    out = {}
    for d in densities:
        ev = evaluate(model, params, eval_set, cfg.synthetic_eval_scenes, density=d)
        out[f"{d:g}"] = {k: ev[k] for k in ("mae", "rmse", "interp_mae", "interp_rmse")}
    return out


def markdown(results: dict, densities, steps: int) -> str:
    ds = [f"{d:g}" for d in densities]
    late = results.get("late_fusion", {}).get("step_s")
    lines = [f"Held-out MAE / RMSE (m) on the synthetic scenes, {steps} steps each, by condition density "
             "(fraction of pixels given); step time: median seconds per optimizer step.", "",
             "| variant | " + " | ".join(f"{d} MAE | {d} RMSE" for d in ds) + " | step s | / late fusion |",
             "| --- | " + " | ".join("---: | ---:" for _ in ds) + " | ---: | ---: |"]
    for variant, r in results.items():
        cells = [f"{r['scores'][d]['mae']:.3f} | {r['scores'][d]['rmse']:.3f}" for d in ds]
        ratio = f"{r['step_s'] / late:.2f}" if late and r.get("step_s") else ""
        step = f"{r['step_s']:.3f}" if r.get("step_s") else ""
        lines.append(f"| {variant} | " + " | ".join(cells) + f" | {step} | {ratio} |")
    first = next(iter(results.values()))
    lines.append("| barycentric interpolation | " + " | ".join(
        f"{first['scores'][d]['interp_mae']:.3f} | {first['scores'][d]['interp_rmse']:.3f}" for d in ds) + " | | |")
    return "\n".join(lines) + "\n"


def plot(results: dict, densities, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ds = [f"{d:g}" for d in densities]
    x = [100 * d for d in densities]
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for variant, r in results.items():
        ax.plot(x, [r["scores"][d]["mae"] for d in ds], marker="o", label=variant)
    first = next(iter(results.values()))
    ax.plot(x, [first["scores"][d]["interp_mae"] for d in ds], "k--", label="barycentric interpolation")
    ax.set_xlabel("condition density (% of pixels)")
    ax.set_ylabel("held-out MAE (m)")
    ax.set_xscale("log")
    ax.set_xticks(x, [f"{v:g}" for v in x])
    ax.minorticks_off()
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m train.ablation", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True, help="folder for the runs and the table")
    p.add_argument("--variants", type=variants_arg(), default=",".join(VARIANTS),
                   help="comma-separated (default: all of them)")
    p.add_argument("--densities", default=",".join(f"{d:g}" for d in DENSITIES),
                   help="held-out condition densities, fractions of the pixels (default: %(default)s)")
    p.add_argument("--force", action="store_true", help="write into an --out that holds other files")
    p.add_argument("--verbose", action="store_true",
                   help="also name the CPU settings the tool restarts with, and third-party INFO logs (Orbax, JAX)")
    p.add_argument("overrides", nargs="*", help="key=value overrides of the demo preset, for every variant")
    return p


def main(argv=None, *, restart_for_cpu: bool = False) -> int:
    """``restart_for_cpu``: the command-line entry point's (``cpu_process``), once the command line is checked."""
    try:
        return _main(argv, restart_for_cpu)
    except OSError as e:  # an unwritable or full --out
        print(f"error: {os_error_line(e)}", file=sys.stderr)
        return 2


def _main(argv, restart_for_cpu: bool) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    setup_logging(args.verbose)
    names = args.variants
    try:
        densities = [float(d) for d in args.densities.split(",") if d.strip()]
    except ValueError:
        p.error(f"--densities: comma-separated numbers, got {args.densities!r}")
    if not densities or any(not 0 < d <= 1 for d in densities):
        p.error("--densities: each in (0, 1]")
    out = args.out.resolve()
    try:
        base = apply_overrides(PRESETS["demo"], [*args.overrides, f"synthetic_dir={out / 'synthetic'}"])
        claim(out, args.force)
    except ValueError as e:  # WorkdirError included
        print(f"error: {e}", file=sys.stderr)
        return 2
    if restart_for_cpu:
        cpu_process.reexec_with_cpu_settings(differentiates=True, verbose=args.verbose)  # as train.run: the kept heap
    compile_cache.enable()
    results = {}
    for variant in names:
        cfg = dataclasses.replace(base, name=f"ablation_{variant}", variant=variant)
        print(f"== {variant}", flush=True)
        try:
            run(cfg, out / variant)
            results[variant] = {"scores": score(cfg, out / variant, densities), "step_s": step_seconds(out / variant, cfg)}
        except Stopped as e:
            print(str(e), flush=True)
            return 128 + e.signum
        except (TrainCheckpointError, CheckpointError, WorkdirError, DataError, LockedError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    (out / "ablation.json").write_text(json.dumps({"steps": base.steps, "densities": densities, "results": results},
                                                  indent=2))
    table = markdown(results, densities, base.steps)
    (out / "ablation.md").write_text(table)
    plot(results, densities, out / "ablation.png")
    print(table)
    print(f"wrote {out / 'ablation.md'}, {out / 'ablation.json'} and {out / 'ablation.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main(restart_for_cpu=True))
