"""Convert a benchmark's own release into the common evaluation layout (``eval/layout.py``).

    python -m eval.prepare --dataset nyu --src RAW --out data/nyu
    python -m eval.prepare --dataset scannet --src scans/ --split marigold_dc_scannet.txt --out data/scannet
    python -m eval.prepare --dataset void1500 --src void_release/ --out data/void1500
    python -m eval.prepare --dataset synthetic --out data/synthetic [--count 16]

Datasets: nyu, scannet, ibims, void150, void500, void1500, kitti, ddad, synthetic (see
``eval/datasets.py`` for what each reads). ``meta.json`` records the protocol's processing
resolution (NYUv2 and DDAD at 768; the others at their native resolution), which ``eval.run`` uses.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from tqdm import tqdm

from . import datasets
from .layout import LayoutError, LayoutWriter

# dataset -> (processing resolution, expected count in the full release or None, description)
PROTOCOL = {
    "nyu": (768, 654, "NYUv2 test, 304x228, 500 stored hints (sparsity-agnostic-DC bundles)"),
    "scannet": (0, 745, "ScanNet, Marigold-DC split, 640x480, 500 points of GT (seed 2024)"),
    "ibims": (0, 100, "iBims-1 core, 640x480, 1000 points of GT (seed 2024)"),
    "void150": (0, 800, "VOID test, 640x480, 150-point sparse maps of the release"),
    "void500": (0, 800, "VOID test, 640x480, 500-point sparse maps of the release"),
    "void1500": (0, 800, "VOID test, 640x480, 1500-point sparse maps of the release"),
    "kitti": (0, 1000, "KITTI-DC val_selection_cropped, 1216x352, velodyne_raw filtered (7x7, 1.5 m)"),
    "ddad": (768, 3950, "DDAD val (VPP4DC pregenerated), 1936x1216, hints filtered (7x7, 1.5 m)"),
    "synthetic": (0, None, "ray-cast synthetic rooms and streets, 500 points of GT (seed 2024)"),
}


def samples(name: str, src: Path | None, args):
    if name == "synthetic":
        h, w = (int(x) for x in args.size.lower().split("x"))
        return datasets.synthetic(args.count, (h, w), args.num_points or 500)
    if src is None:
        raise SystemExit(f"error: --src is required for --dataset {name}")
    if not src.exists():
        raise SystemExit(f"error: --src {src} does not exist")
    if name == "nyu":
        return datasets.nyu(src)
    if name == "scannet":
        return datasets.scannet(src, args.split, args.num_points or 500)
    if name == "ibims":
        return datasets.ibims(src, args.num_points or 1000)
    if name.startswith("void"):
        return datasets.void(src, int(name[4:]))
    if name == "kitti":
        return datasets.kitti(src)
    return datasets.ddad(src)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.prepare", description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", required=True, choices=sorted(PROTOCOL))
    ap.add_argument("--src", type=Path, help="the dataset's release as downloaded (not needed for synthetic)")
    ap.add_argument("--out", type=Path, required=True, help="new folder for the common layout")
    ap.add_argument("--split", type=Path, help="ScanNet: the frame list (lines 'sceneXXXX_XX/frame')")
    ap.add_argument("--num-points", type=int, help="points sampled from GT (ScanNet 500, iBims-1 1000, synthetic 500)")
    ap.add_argument("--count", type=int, default=16, help="synthetic: number of scenes")
    ap.add_argument("--size", default="240x320", help="synthetic: HxW")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    resolution, expected, description = PROTOCOL[args.dataset]
    try:
        writer = LayoutWriter(args.out, args.dataset, resolution, description=description,
                              source=str(args.src) if args.src else None)
        for s in tqdm(samples(args.dataset, args.src, args), desc=f"prepare {args.dataset}", unit="img"):
            writer.write(s)
        if writer.count == 0:
            raise datasets.RawDataError(f"no samples found in {args.src}")
        meta = writer.close()
    except (datasets.RawDataError, LayoutError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    note = "" if expected is None or meta["count"] == expected else f" (the full release has {expected})"
    print(f"{args.dataset}: {meta['count']} images{note} -> {args.out}; sparse points per image "
          f"min {meta['sparse_points']['min']}, median {meta['sparse_points']['median']:g}, max {meta['sparse_points']['max']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
