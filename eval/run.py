"""Evaluate a checkpoint or a baseline on a prepared benchmark folder.

    python -m eval.run --data data/nyu --checkpoint ckpt/ --out results/nyu_ssd
    python -m eval.run --data data/nyu --method e2e-ls --checkpoint e2e_ckpt/ --out results/nyu_e2e_ls
    python -m eval.run --data data/nyu --method marigold-ls --checkpoint marigold_ckpt/ --ensemble 10 --out results/nyu_mls
    python -m eval.run --data data/nyu --method interpolation --out results/nyu_interp
    python -m eval.run --data data/kitti --checkpoint ckpt/ --out results/kitti_sweep --num-points 100,500,5000
    python -m eval.run --data data/nyu --checkpoint ckpt/ --shard 0/4 --out results/nyu_ssd.shard0of4  # 1 of 4 machines
    python -m eval.run --merge results/nyu_ssd.shard*of4 --out results/nyu_ssd

Methods: ``ssd`` (Marigold-SSD, the default with ``--checkpoint``), ``e2e-ls`` (Marigold-E2E +
least squares: the plain VAE decoder of a freshly converted Marigold-E2E checkpoint, no
condition) and ``interpolation`` (barycentric, no checkpoint). Metrics are per-image MAE and RMSE
in metres over ``gt > 0`` on the GT grid, averaged over images, plus the figures pooled over all
pixels. The folder's protocol (its ``meta.json``) sets where the prediction is scored (NYUv2, paper
protocol: downscaled and cropped to 304x228) and the processing size, unless the checkpoint records
the resolution it was trained at (``train.run``'s demo export: 64), which is then used;
``--processing-resolution`` overrides both. Time per image: the mean over the
images after the first call, which compiles and is reported apart.
``--batch-size N`` (ssd, e2e-ls) runs up to N consecutive images of one size per call, with the
same results within float32 rounding; an image's time is then its batch's over the batch's size
(the first batch's images are the first call's), the summary records N, and a run resumes at any
batch size.
``--num-points`` re-samples the condition from valid GT at each count (seed 2024) instead of using
the prepared sparse maps. Writes into ``--out``: ``results.csv`` (one row per image and setting,
appended as it goes: running the same command again resumes), ``summary.json``, ``table.md``
(the paper's Table 2 layout) and, for a sweep, ``sweep.png``. An image that cannot be evaluated
(unreadable, too few points, no valid GT) is named and the rest go on; the exit code is then 1.

``--shard I/N`` scores every N-th image from image I (of the first M with ``--limit M``), for N
machines sharing one benchmark, each into its own ``--out``; its summary records the shard and
``eval.report`` refuses it alone. ``--merge SHARD_DIR ...`` joins the N shard folders into ``--out``
as one run of all images writes it, after checking that each shard is there once, finished, and
of the same run (``--force``: replace results in an ``--out`` a merge did not write).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ssd_jax import methods
from ssd_jax.runtime import cpu_process
from ssd_jax.runtime.cli_logging import setup_logging
from ssd_jax.runtime.errors import os_error_line
from ssd_jax.runtime.locks import LockedError, exclusive
from ssd_jax.runtime.paths import check_apart

from .benchmark import EvalError, EvalRequest, run
from .results import STORED
from .shards import merge, parse_shard

MERGE_OPTIONS = {"merge", "out", "force", "no_progress", "verbose", "help"}  # the rest come from the shards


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


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m eval.run", description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, help="a folder written by python -m eval.prepare (required but with --merge)")
    ap.add_argument("--checkpoint", type=Path, help="an inference checkpoint (every method but interpolation)")
    ap.add_argument("--method", choices=[*methods.names(), "interpolation"], default="ssd",
                    help="; ".join(f"{name}: {methods.get(name).summary}" for name in methods.names())
                         + "; interpolation: barycentric, no checkpoint (default: %(default)s; e2e-ls needs a freshly "
                           "converted Marigold-E2E checkpoint, the marigold-* methods a converted Marigold one)")
    ap.add_argument("--steps", type=int, default=methods.DEFAULT_STEPS, help="marigold-*: DDIM steps (default: %(default)s)")
    ap.add_argument("--ensemble", type=int, default=1,
                    help="marigold-*: ensemble members (default: %(default)s; the paper's Marigold + LS/optim rows: 10)")
    ap.add_argument("--ensembling", choices=methods.ENSEMBLINGS,
                    help="marigold-ls/-optim: members aligned to each other, then one fit (marigold, the default) or "
                         "each fitted to the points, then their median (points, marigold-dc's own)")
    ap.add_argument("--seed", type=int, default=2024,
                    help="marigold-*: the seed of the members' initial noise (default: %(default)s)")
    ap.add_argument("--out", required=True, type=Path, help="results folder (rerun the same command to resume)")
    ap.add_argument("--processing-resolution", type=int,
                    help="longer side in pixels, 0 = native (default: the one the checkpoint was trained at when it "
                         "records one, as train.run's demo export does, else the protocol's, in the folder's meta.json)")
    ap.add_argument("--num-points", help="sparsity sweep: comma-separated point counts, e.g. 100,500,5000")
    ap.add_argument("--limit", type=int, help="only the first M images (sorted by name); with --shard, the shard's "
                                               "share of those")
    ap.add_argument("--shard", type=parse_shard, metavar="I/N",
                    help="score only images I, I+N, I+2N, ... (counted from 0, sorted by name), one machine's share "
                         "of N; give each shard its own --out and join them with --merge")
    ap.add_argument("--merge", nargs="+", type=Path, metavar="SHARD_DIR",
                    help="join the --out folders of the N shards of one run into --out, as one run of all images "
                         "writes it (only --out and --force go with it)")
    ap.add_argument("--force", action="store_true",
                    help="with --merge: replace the results in an --out that eval.run --merge did not write")
    ap.add_argument("--batch-size", type=int, default=1, metavar="N",
                    help="ssd, e2e-ls: run up to N consecutive images of one size per call (the other methods run "
                         "one at a time); the results are the same, each image's time is its batch's over its size, "
                         "and a run resumes at any batch size (default: %(default)s)")
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"],
                    help="compute dtype of the checkpoint (default: %(default)s)")
    ap.add_argument("--name", help="method name in the tables (default: what ran, e.g. 'Marigold-SSD (demo/export)' or "
                         "'barycentric interpolation')")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--verbose", action="store_true",
                    help="also name the CPU settings the tool restarts with, and third-party INFO logs (Orbax, JAX)")
    return ap


def main(argv=None, *, restart_for_cpu: bool = False) -> int:
    """``restart_for_cpu``: the command-line entry point's (``cpu_process``), once the command line is checked."""
    ap = build_parser()
    args = ap.parse_args(argv)
    setup_logging(args.verbose)
    if args.merge:
        return merge_main(ap, args)
    if args.data is None:
        ap.error("the following arguments are required: --data (or --merge SHARD_DIR ...)")
    if args.force:
        ap.error("--force goes with --merge only (a run resumes its own --out and refuses another run's)")

    if args.method == "interpolation":
        if args.checkpoint is not None:
            ap.error("--method interpolation takes no --checkpoint")
    elif args.checkpoint is None:
        ap.error(f"--method {args.method} needs --checkpoint")
    if args.batch_size < 1:
        ap.error(f"--batch-size takes a number of images >= 1, got {args.batch_size}")
    if args.limit is not None and args.limit < 1:
        ap.error(f"--limit takes a number of images >= 1, got {args.limit} (leave it out for all)")
    multistep = args.method in methods.names() and methods.get(args.method).multistep
    sampling = (args.steps, args.ensemble, args.seed, args.ensembling) if multistep else None
    req = EvalRequest(args.data, args.out, args.method, args.checkpoint, args.processing_resolution,
                      tuple(parse_points(args.num_points)), args.limit, args.dtype, args.name, not args.no_progress,
                      sampling, args.shard, args.batch_size)
    try:
        check_apart({"--out": args.out}, {"--data": args.data, "--checkpoint": args.checkpoint}, EvalError)
        if restart_for_cpu:
            cpu_process.reexec_with_cpu_settings(differentiates=methods.differentiates(args.method), verbose=args.verbose)
        with exclusive(args.out, "eval.run"):
            summary = run(req)
    except (EvalError, LockedError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # an unwritable --out, a full disk (results.csv keeps every row written whole)
        print(f"error: {os_error_line(e)}", file=sys.stderr)
        return 2
    return 1 if any(v["not_evaluated"] for v in summary["settings"].values()) else 0


def merge_main(ap: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    """``--merge``: the shards' own settings are used, so the options that set a run are refused."""
    given = [a.option_strings[0] for a in ap._actions
             if a.option_strings and a.dest not in MERGE_OPTIONS and getattr(args, a.dest) != a.default]
    if given:
        ap.error(f"--merge takes the shards' settings from their folders: leave out {', '.join(given)}")
    try:
        check_apart({"--out": args.out}, {f"shard folder #{i + 1}": f for i, f in enumerate(args.merge)}, EvalError)
        with exclusive(args.out, "eval.run"):
            summary = merge(args.merge, args.out, args.force)
    except (EvalError, LockedError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"error: {os_error_line(e)}", file=sys.stderr)
        return 2
    return 1 if any(v["not_evaluated"] for v in summary["settings"].values()) else 0


if __name__ == "__main__":
    sys.exit(main(restart_for_cpu=True))
