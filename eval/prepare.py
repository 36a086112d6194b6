"""Convert a benchmark's own release into the common evaluation layout (rgb/, sparse/, gt/, meta.json).

    python -m eval.prepare --dataset nyu --src RAW --out data/nyu
    python -m eval.prepare --dataset scannet --src scans/ --split marigold_dc_scannet.txt --out data/scannet
    python -m eval.prepare --dataset void1500 --src void_release/ --out data/void1500
    python -m eval.prepare --dataset synthetic --out data/synthetic    # the demo's 16 held-out rooms, no --src
    python -m eval.prepare --dataset nyu --protocol marigold-dc --src RAW --out data/nyu_dc

Datasets: nyu, scannet, ibims, void150, void500, void1500, kitti, ddad, synthetic (see
``eval/datasets.py`` for what each reads). ``--protocol`` (``eval/protocols.py``): ``paper``
(default, Marigold-SSD's Sec. 4) or ``marigold-dc``; ``meta.json`` records it (processing size,
where the prediction is scored), and ``eval.run`` follows it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tqdm import tqdm

from ssd_jax.runtime.cli_logging import setup_logging
from ssd_jax.runtime.errors import os_error_line
from ssd_jax.runtime.locks import LockedError, exclusive
from ssd_jax.runtime.paths import check_apart
from ssd_jax.sizes import format_size, size_arg

from . import datasets
from .layout import LayoutError, LayoutWriter, check_new_layout
from .protocols import DEFAULT, PROTOCOLS, TABLE, protocol_for

# The number of images in each full release (None: any), for the closing line's check.
EXPECTED_COUNT = {"nyu": 654, "scannet": 745, "ibims": 100, "void150": 800, "void500": 800, "void1500": 800,
                  "kitti": 1000, "ddad": 3950, "synthetic": None}


def samples(name: str, src: Path | None, args):
    if name == "synthetic":
        h, w = args.size
        if max(h, w) > 4096:
            raise SystemExit(f"error: --size {format_size(args.size)}: the synthetic scenes are at most 4096 pixels on a side")
        return datasets.synthetic(args.count, (h, w), args.num_points, args.seed)
    if src is None:
        raise SystemExit(f"error: --src is required for --dataset {name}")
    if not src.exists():
        raise SystemExit(f"error: --src {src} does not exist")
    if name == "nyu":
        return datasets.nyu_official(src) if args.protocol == "paper" else datasets.nyu(src)
    if name == "scannet":
        return datasets.scannet(src, args.split, args.num_points or 500)
    if name == "ibims":
        return datasets.ibims(src, args.num_points or 1000)
    if name.startswith("void"):
        return datasets.void(src, int(name[4:]))
    if name == "kitti":
        return datasets.kitti(src)
    return datasets.ddad(src)


def _prepare(args, protocol) -> dict:
    """Every sample into ``args.out``; on any failure the folder is removed again (it was new, or
    an unfinished prepare's), so no partial set is left."""
    writer = LayoutWriter(args.out, args.dataset, protocol, description=protocol.description,
                          source=str(args.src) if args.src else None)
    try:
        for s in tqdm(samples(args.dataset, args.src, args), desc=f"prepare {args.dataset}", unit="img"):
            writer.write(s)
        if writer.count == 0:
            raise datasets.RawDataError(f"no samples found in {args.src}")
        return writer.close()
    except BaseException:
        writer.discard()
        raise


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m eval.prepare", description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", required=True, choices=sorted(TABLE), help="which benchmark the release is")
    ap.add_argument("--protocol", default=DEFAULT, choices=PROTOCOLS,
                    help="paper: Marigold-SSD's (NYUv2 needs nyu_depth_v2_labeled.mat + splits.mat beside the "
                         "bundles; DDAD processed at 768x480); marigold-dc: Marigold-DC's scripts (default: %(default)s)")
    ap.add_argument("--src", type=Path, help="the dataset's release as downloaded (not needed for synthetic)")
    ap.add_argument("--out", type=Path, required=True, help="new folder for the common layout")
    ap.add_argument("--split", type=Path, help="ScanNet: the frame list (lines 'sceneXXXX_XX/frame')")
    ap.add_argument("--num-points", type=int,
                    help="points sampled from GT (ScanNet 500, iBims-1 1000; synthetic: 1%% of the pixels, as train.run "
                         "scores)")
    ap.add_argument("--count", type=int, default=16,
                    help="synthetic: number of scenes (default: %(default)s, as train.run's demo)")
    ap.add_argument("--size", type=size_arg(), default="64x64",
                    help="synthetic: image size WxH (default: %(default)s, the demo's training size)")
    ap.add_argument("--seed", type=int, default=0, help="synthetic: the train.run seed whose held-out scenes to write "
                                                        "(default: %(default)s, the demo's)")
    ap.add_argument("--verbose", action="store_true", help="also third-party INFO logs")
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    setup_logging(args.verbose)

    if args.num_points is not None and args.num_points < 1:
        ap.error(f"--num-points must be >= 1, got {args.num_points} (leave it out for the dataset's default)")
    if args.count < 1:
        ap.error(f"--count must be >= 1, got {args.count}")
    protocol, expected = protocol_for(args.dataset, args.protocol), EXPECTED_COUNT[args.dataset]
    try:
        if args.src is not None:
            check_apart({"--out": args.out}, {"--src": args.src, "--split": args.split}, LayoutError)
        check_new_layout(args.out)
        with exclusive(args.out, "eval.prepare"):
            meta = _prepare(args, protocol)
    except (datasets.RawDataError, LayoutError, LockedError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # an unwritable --out, a full disk: what was written is removed
        print(f"error: {os_error_line(e)}", file=sys.stderr)
        return 2
    note = "" if expected is None or meta["count"] == expected else f" (the full release has {expected})"
    print(f"{args.dataset} ({protocol.name} protocol): {meta['count']} images{note} -> {args.out}; sparse points per image "
          f"min {meta['sparse_points']['min']}, median {meta['sparse_points']['median']:g}, max {meta['sparse_points']['max']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
