"""Per-image result rows (CSV, appended as they come, so runs resume), summaries, tables and plots."""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path

import numpy as np

FIELDS = ["setting", "name", "num_points", "mae", "rmse", "n_pixels", "latency_s", "error"]
STORED = "stored"  # the prepared set's own sparse condition; a number = re-sampled from GT with that many points
DATASET_TITLES = {"nyu": "NYUv2", "scannet": "ScanNet", "ibims": "iBims-1", "void150": "VOID 150",
                  "void500": "VOID 500", "void1500": "VOID 1500", "kitti": "KITTI-DC", "ddad": "DDAD",
                  "synthetic": "Synthetic"}


def read_rows(path: Path) -> list[dict]:
    """Rows of a results CSV; a last line cut off by an interruption is dropped (it is redone)."""
    if not path.is_file():
        return []
    rows = []
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            try:
                rows.append({"setting": r["setting"], "name": r["name"], "num_points": int(r["num_points"]),
                             "mae": float(r["mae"]), "rmse": float(r["rmse"]), "n_pixels": int(r["n_pixels"]),
                             "latency_s": float(r["latency_s"]), "error": r.get("error") or ""})
            except (KeyError, TypeError, ValueError):
                continue
    return rows


class RowWriter:
    """Appends rows to the CSV and flushes each to disk, so an interrupted run loses at most one."""

    def __init__(self, path: Path, rows: list[dict]):
        self.path = path
        tmp = path.with_name(f".{path.name}.tmp")
        with open(tmp, "w", newline="") as f:  # rewrite the kept rows: drops a truncated last line
            w = csv.DictWriter(f, FIELDS)
            w.writeheader()
            w.writerows(rows)
        os.replace(tmp, path)
        self.file = open(path, "a", newline="")  # noqa: SIM115 (closed by close())
        self.writer = csv.DictWriter(self.file, FIELDS)

    def write(self, row: dict) -> None:
        self.writer.writerow(row)
        self.file.flush()
        os.fsync(self.file.fileno())

    def close(self) -> None:
        self.file.close()


def summarize(rows: list[dict]) -> dict:
    """Per setting: MAE and RMSE averaged over images (Marigold-DC's convention: the reported RMSE is a
    mean of per-image RMSEs) and pooled over all valid pixels; images with no valid GT or a failed
    prediction are counted and named, not silently dropped."""
    out = {}
    for setting in dict.fromkeys(r["setting"] for r in rows):
        rs = [r for r in rows if r["setting"] == setting]
        good = [math.isfinite(r["mae"]) and math.isfinite(r["rmse"]) and r["n_pixels"] > 0 for r in rs]
        ok = [r for r, g in zip(rs, good) if g]
        n_pix = sum(r["n_pixels"] for r in ok)
        lat = [r["latency_s"] for r in rs if math.isfinite(r["latency_s"])]
        out[setting] = {
            "images": len(rs), "evaluated": len(ok),
            "not_evaluated": {r["name"]: r["error"] or "no valid GT pixel or non-finite prediction"
                              for r, g in zip(rs, good) if not g},
            "num_points_median": float(np.median([r["num_points"] for r in rs])),
            "mae": float(np.mean([r["mae"] for r in ok])) if ok else float("nan"),
            "rmse": float(np.mean([r["rmse"] for r in ok])) if ok else float("nan"),
            "pooled_mae": sum(r["mae"] * r["n_pixels"] for r in ok) / n_pix if n_pix else float("nan"),
            "pooled_rmse": math.sqrt(sum(r["rmse"] ** 2 * r["n_pixels"] for r in ok) / n_pix) if n_pix else float("nan"),
            # The paper's runtime (Table 3) is the mean time per image; the first call, which compiles,
            # is reported apart.
            "latency_mean_s": float(np.mean(lat[1:] if len(lat) > 1 else lat)) if lat else float("nan"),
            "latency_median_s": float(np.median(lat[1:] if len(lat) > 1 else lat)) if lat else float("nan"),
            "latency_first_s": lat[0] if lat else float("nan"),
        }
    return out


def setting_order(settings) -> list[str]:
    return sorted(settings, key=lambda s: (s != STORED, int(s) if s.isdigit() else 0))


def _f(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:.3f}"


def table2(entries: list[dict]) -> str:
    """Markdown laid out like the paper's Table 2: a row per method, MAE / RMSE (m) per dataset.

    ``entries``: dicts with ``method``, ``dataset``, ``summary`` (one setting's summary) and ``label``
    (the column's sparsity note)."""
    columns = list(dict.fromkeys((e["dataset"], e["label"]) for e in entries))
    order = list(DATASET_TITLES)
    columns.sort(key=lambda c: (order.index(c[0]) if c[0] in order else len(order), c[1]))
    methods = list(dict.fromkeys(e["method"] for e in entries))
    cell = {(e["method"], e["dataset"], e["label"]): e["summary"] for e in entries}
    titles = (f"{DATASET_TITLES.get(d, d)}{' ' + label if label else ''} MAE ↓ | RMSE ↓" for d, label in columns)
    head = "| Method | " + " | ".join(titles) + " |"
    rule = "| --- |" + " ---: | ---: |" * len(columns)
    lines = [head, rule]
    for m in methods:
        vals = []
        for d, label in columns:
            s = cell.get((m, d, label))
            vals += [_f(s["mae"]), _f(s["rmse"])] if s else ["", ""]
        lines.append(f"| {m} | " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


def sweep_plot(path: Path, curves: dict[str, list[tuple[int, float, float]]], title: str) -> None:
    """MAE and RMSE against the number of points (log axis), one line per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for method, pts in curves.items():
        pts = sorted(pts)
        for ax, k, metric in ((axes[0], 1, "MAE"), (axes[1], 2, "RMSE")):
            ax.plot([p[0] for p in pts], [p[k] for p in pts], marker="o", label=method)
            ax.set(xscale="log", xlabel="sparse points", ylabel=f"{metric} (m)", title=f"{title}: {metric}")
            ax.grid(True, which="both", alpha=0.3)
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def sweep_curve(summary: dict) -> list[tuple[int, float, float]]:
    return [(int(s), v["mae"], v["rmse"]) for s, v in summary["settings"].items() if s.isdigit()]
