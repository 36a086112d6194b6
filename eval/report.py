"""Compare methods and checkpoints across several ``eval.run`` output folders.

    python -m eval.report results/nyu_ssd results/nyu_interp results/kitti_ssd ... --out report/

Writes ``report.md`` (the paper's Table 2 layout: a row per method, MAE / RMSE per dataset, from
each run's prepared sparse condition; then a table per sparsity sweep) and, for every dataset
with a sweep, ``sweep_<dataset>.png`` with one curve per method.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .results import DATASET_TITLES, STORED, sweep_curve, sweep_plot, table2


def load_summaries(folders: list[Path]) -> list[dict]:
    out = []
    for f in folders:
        path = f / "summary.json"
        if not path.is_file():
            raise SystemExit(f"error: {f} has no summary.json (not an eval.run output folder, or not run yet)")
        s = json.loads(path.read_text())
        if not s.get("complete", False):
            print(f"warning: {f} is incomplete (interrupted run): its figures cover only the images done", file=sys.stderr)
        out.append(s)
    return out


def build_report(summaries: list[dict], out: Path) -> str:
    out.mkdir(parents=True, exist_ok=True)
    main_entries = [{"method": s["method"], "dataset": s["dataset"], "summary": s["settings"][STORED], "label": ""}
                    for s in summaries if STORED in s["settings"]]
    parts = ["# Depth completion results\n", "MAE / RMSE in metres over gt > 0, averaged over images.\n"]
    if main_entries:
        parts += ["## Benchmarks (prepared sparse condition)\n", table2(main_entries)]
    by_dataset: dict[str, dict] = {}
    for s in summaries:
        curve = sweep_curve(s)
        if curve:
            by_dataset.setdefault(s["dataset"], {})[s["method"]] = curve
    for dataset, curves in by_dataset.items():
        title = DATASET_TITLES.get(dataset, dataset)
        sweep_plot(out / f"sweep_{dataset}.png", curves, title)
        counts = sorted({k for c in curves.values() for k, _, _ in c})
        lines = [f"## Sparsity sweep: {title}\n", "| Method | " + " | ".join(f"{k} pts MAE / RMSE" for k in counts) + " |",
                 "| --- |" + " ---: |" * len(counts)]
        for method, c in curves.items():
            val = {k: (a, b) for k, a, b in c}
            lines.append(f"| {method} | " + " | ".join(f"{val[k][0]:.3f} / {val[k][1]:.3f}" if k in val else "" for k in counts) + " |")
        parts += ["\n".join(lines) + "\n", f"![sweep](sweep_{dataset}.png)\n"]
    text = "\n".join(parts)
    (out / "report.md").write_text(text)
    return text


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.report", description=__doc__.split("\n")[0])
    ap.add_argument("folders", nargs="+", type=Path, help="eval.run --out folders")
    ap.add_argument("--out", required=True, type=Path)
    args = ap.parse_args(argv)
    print(build_report(load_summaries(args.folders), args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
