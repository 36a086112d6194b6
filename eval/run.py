"""Evaluate a checkpoint or a baseline on a prepared benchmark folder.

    python -m eval.run --data data/nyu --checkpoint ckpt/ --out results/nyu_ssd
    python -m eval.run --data data/nyu --method e2e-ls --checkpoint e2e_ckpt/ --out results/nyu_e2e_ls
    python -m eval.run --data data/nyu --method interpolation --out results/nyu_interp
    python -m eval.run --data data/kitti --checkpoint ckpt/ --out results/kitti_sweep --num-points 100,500,5000

Methods: ``ssd`` (Marigold-SSD, the default with ``--checkpoint``), ``e2e-ls`` (Marigold-E2E +
least squares: the plain VAE decoder of a freshly converted Marigold-E2E checkpoint, no
condition) and ``interpolation`` (barycentric, no checkpoint). Metrics are per-image MAE and RMSE
in metres over ``gt > 0`` on the GT grid, averaged over images, plus the figures pooled over all
pixels. The folder's protocol (``meta.json``, ``eval/protocols.py``) sets the processing size and
where the prediction is scored (NYUv2, paper protocol: downscaled and cropped to 304x228);
``--processing-resolution`` overrides the processing size. Time per image: the mean over the
images after the first call, which compiles and is reported apart.
``--num-points`` re-samples the condition from valid GT at each count (seed 2024) instead of using
the prepared sparse maps. Writes into ``--out``: ``results.csv`` (one row per image and setting,
appended as it goes: running the same command again resumes), ``summary.json``, ``table.md``
(the paper's Table 2 layout) and, for a sweep, ``sweep.png``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ssd_jax import cpu_process
from ssd_jax.cli_logging import setup_logging
from ssd_jax.metrics import mae_rmse

from .layout import EvalSet, LayoutError
from .methods import SSD, Interpolation
from .protocols import Protocol
from .results import (
    STORED,
    RowWriter,
    read_rows,
    setting_order,
    summarize,
    sweep_curve,
    sweep_plot,
    table2,
)
from .sampling import SEED, sparse_from_gt

log = logging.getLogger("eval")


def parse_points(text: str | None) -> list[str]:
    if not text:
        return [STORED]
    try:
        counts = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise SystemExit(f"error: --num-points takes comma-separated integers, got {text!r}") from None
    if not counts or min(counts) < 1:
        raise SystemExit(f"error: --num-points needs positive counts, got {text!r}")
    return [str(k) for k in dict.fromkeys(counts)]


def evaluate_one(method, rgb: np.ndarray, sparse: np.ndarray, gt: np.ndarray, protocol: Protocol | None = None) -> dict:
    """One prediction, mapped onto the GT grid by the protocol, and its metrics; a prediction that
    fails is recorded (NaN + the reason). The latency is the method's call alone."""
    t0 = time.perf_counter()
    try:
        pred = np.asarray(method(rgb, sparse))
        error = ""
    except ValueError as e:  # e.g. ssd_jax.pipeline.InputError: too few points
        pred, error = None, f"{type(e).__name__}: {e}"
    latency = time.perf_counter() - t0
    if pred is not None and protocol is not None:
        pred = protocol.to_gt_grid(pred)
    if pred is None:
        mae, rmse, n = float("nan"), float("nan"), int((gt > 0).sum())
    else:
        mae, rmse, n = mae_rmse(pred, gt)
        if n and not np.isfinite(mae):
            error = "non-finite prediction on valid GT pixels"
        elif n == 0:
            error = "no valid GT pixel"
    return {"mae": mae, "rmse": rmse, "n_pixels": n, "latency_s": latency, "error": error}


def run_config(args, evalset: EvalSet, method_name: str, resolution: int, processing_hw) -> dict:
    """What identifies a run: resuming with a different one would mix results."""
    return {"data": str(Path(args.data).resolve()), "dataset": evalset.dataset, "method": method_name,
            "algorithm": args.method, "checkpoint": str(Path(args.checkpoint).resolve()) if args.checkpoint else None,
            "dtype": args.dtype if args.checkpoint else None, "processing_resolution": resolution,
            "processing_size": list(processing_hw) if processing_hw else None,
            "protocol": evalset.protocol.to_dict(), "seed": SEED}


def write_outputs(out: Path, config: dict, rows: list[dict], total: int) -> dict:
    settings = summarize(rows)
    summary = {**config, "complete": len(rows) >= total,
               "settings": {s: settings[s] for s in setting_order(settings)}}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    entries = [{"method": config["method"], "dataset": config["dataset"], "summary": v,
                "label": "" if s == STORED else f"({s} pts)"} for s, v in summary["settings"].items()]
    (out / "table.md").write_text(table2(entries))
    curve = sweep_curve(summary)
    if curve:
        sweep_plot(out / "sweep.png", {config["method"]: curve}, config["dataset"])
    return summary


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.run", description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, type=Path, help="a folder written by python -m eval.prepare")
    ap.add_argument("--checkpoint", type=Path, help="an inference checkpoint (for ssd and e2e-ls)")
    ap.add_argument("--method", choices=["ssd", "e2e-ls", "interpolation"], default="ssd",
                    help="ssd: Marigold-SSD; e2e-ls: Marigold-E2E + least squares (the plain VAE decoder of a "
                         "freshly converted checkpoint); interpolation: barycentric, no checkpoint (default: %(default)s)")
    ap.add_argument("--out", required=True, type=Path, help="results folder (rerun the same command to resume)")
    ap.add_argument("--processing-resolution", type=int,
                    help="longer side in pixels, 0 = native (default: the protocol's, in the folder's meta.json)")
    ap.add_argument("--num-points", help="sparsity sweep: comma-separated point counts, e.g. 100,500,5000")
    ap.add_argument("--limit", type=int, help="only the first M images (sorted by name)")
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"], help="compute dtype of the checkpoint")
    ap.add_argument("--name", help="method name in the tables (default: <method>:<checkpoint folder>, or interpolation)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--verbose", action="store_true", help="also third-party INFO logs (Orbax, JAX)")
    args = ap.parse_args(argv)
    setup_logging(args.verbose)

    try:
        evalset = EvalSet(args.data)
    except LayoutError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.method == "interpolation":
        if args.checkpoint is not None:
            ap.error("--method interpolation takes no --checkpoint")
    elif args.checkpoint is None:
        ap.error(f"--method {args.method} needs --checkpoint")
    elif not args.checkpoint.exists():
        print(f"error: checkpoint {args.checkpoint} does not exist", file=sys.stderr)
        return 2
    protocol = evalset.protocol
    if args.processing_resolution is None:
        resolution, processing_hw = protocol.processing_resolution, protocol.processing_size
    else:
        resolution, processing_hw = args.processing_resolution, None
    name = args.name or (f"{args.method}:{args.checkpoint.resolve().name}" if args.checkpoint else args.method)
    config = run_config(args, evalset, name, resolution, processing_hw)
    settings = parse_points(args.num_points)
    names = evalset.names[: args.limit] if args.limit else evalset.names

    args.out.mkdir(parents=True, exist_ok=True)
    run_file = args.out / "run.json"
    if run_file.is_file():
        before = json.loads(run_file.read_text())
        diff = {k: (before.get(k), v) for k, v in config.items() if before.get(k) != v}
        if diff:
            changes = ", ".join(f"{k}: {a!r} -> {b!r}" for k, (a, b) in diff.items())
            print(f"error: {args.out} holds results of a different run ({changes}); "
                  "use another --out", file=sys.stderr)
            return 2
    run_file.write_text(json.dumps(config, indent=2))

    wanted = {(s, n) for s in settings for n in names}
    rows = [r for r in read_rows(args.out / "results.csv")]
    done = {(r["setting"], r["name"]) for r in rows}
    todo = [n for n in names if any((s, n) not in done for s in settings)]
    if done & wanted:
        log.info("resuming: %d of %d results already in %s", len(done & wanted), len(wanted), args.out / "results.csv")

    if todo:
        if args.method == "interpolation":
            method = Interpolation()
        else:
            from ssd_jax.checkpoint import CheckpointError

            try:
                method = SSD(args.checkpoint, args.dtype, resolution, processing_hw, args.method)
            except CheckpointError as e:
                print(f"error: {e}", file=sys.stderr)
                return 2
        writer = RowWriter(args.out / "results.csv", rows)
        bar = tqdm(total=len(wanted), initial=len(done & wanted), desc=f"{name} on {evalset.dataset}", unit="img",
                   disable=args.no_progress)
        try:
            for n in todo:
                s = evalset.load(n)
                for setting in settings:
                    if (setting, n) in done:
                        continue
                    sparse = (s.sparse if setting == STORED else
                              protocol.points_to_image(sparse_from_gt(s.gt, int(setting), SEED), s.rgb.shape[:2]))
                    row = {"setting": setting, "name": n, "num_points": int((sparse > 0).sum()),
                           **evaluate_one(method, s.rgb, sparse, s.gt, protocol)}
                    writer.write(row)
                    rows.append(row)
                    bar.update(1)
                    bar.set_postfix(mae=f"{row['mae']:.3f}")
        finally:
            bar.close()
            writer.close()

    summary = write_outputs(args.out, config, [r for r in rows if (r["setting"], r["name"]) in wanted], len(wanted))
    print((args.out / "table.md").read_text())
    for s, v in summary["settings"].items():
        names = ", ".join(list(v["not_evaluated"])[:5])
        bad = f", {len(v['not_evaluated'])} not evaluated: {names}" if v["not_evaluated"] else ""
        print(f"{s}: {v['evaluated']}/{v['images']} images, MAE {v['mae']:.4f} RMSE {v['rmse']:.4f} m "
              f"(pooled {v['pooled_mae']:.4f} / {v['pooled_rmse']:.4f}), time per image: mean "
              f"{v['latency_mean_s'] * 1e3:.1f} ms, median {v['latency_median_s'] * 1e3:.1f} ms "
              f"(first call, with compilation: {v['latency_first_s'] * 1e3:.0f} ms){bad}")
    print(f"protocol: {protocol.name} ({protocol.description})")
    return 0


if __name__ == "__main__":
    cpu_process.reexec_with_cpu_settings()
    sys.exit(main())
