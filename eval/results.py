"""Per-image result rows (CSV, appended as they come, so runs resume), summaries, tables and plots."""

from __future__ import annotations

import csv
import logging
import math
import os
from pathlib import Path

import numpy as np

log = logging.getLogger("eval")

FIELDS = ["setting", "name", "num_points", "mae", "rmse", "n_pixels", "latency_s", "error"]
STORED = "stored"  # the prepared set's own sparse condition; a number = re-sampled from GT with that many points
DATASET_TITLES = {"nyu": "NYUv2", "scannet": "ScanNet", "ibims": "iBims-1", "void150": "VOID 150",
                  "void500": "VOID 500", "void1500": "VOID 1500", "kitti": "KITTI-DC", "ddad": "DDAD",
                  "synthetic": "Synthetic"}


def is_count(text: str) -> bool:
    """Whether a setting names a point count (ASCII digits: ``"²".isdigit()`` is true too)."""
    return text.isascii() and text.isdigit()


def read_rows(path: Path) -> list[dict]:
    """Rows of a results CSV. A row that is not one this program writes (a field that is not a
    number, a negative error or count, an unknown setting) is named in a warning and dropped, so
    its image is scored again; a last line cut off by an interruption is dropped quietly."""
    if not path.is_file():
        return []
    rows, bad = [], []
    try:
        with open(path, newline="", errors="replace") as f:
            lines = list(csv.DictReader(f))
    except csv.Error as e:  # e.g. NUL bytes: not a CSV this program wrote
        log.warning("%s is not a results CSV (%s): every image is scored again", path, e)
        return []
    for i, r in enumerate(lines):
        problem = _row_problem(r)
        if problem is None:
            rows.append({"setting": r["setting"], "name": r["name"], "num_points": int(r["num_points"]),
                         "mae": float(r["mae"]), "rmse": float(r["rmse"]), "n_pixels": int(r["n_pixels"]),
                         "latency_s": float(r["latency_s"]), "error": r.get("error") or ""})
        elif i < len(lines) - 1 or None not in r.values():  # not the truncated last line of a killed run
            bad.append(f"line {i + 2} ({problem})")
    if bad:
        log.warning("%s: %d row(s) are not results this program wrote and are scored again: %s", path, len(bad),
                    "; ".join(bad[:5]) + (" ..." if len(bad) > 5 else ""))
    return rows


def _row_problem(r: dict) -> str | None:
    """Why a CSV row is not a result row, or None."""
    if any(r.get(k) is None for k in FIELDS[:-1]):
        return "fields missing"
    if not r["name"] or not (r["setting"] == STORED or is_count(r["setting"])):
        return f"setting {r['setting']!r}"
    for key, kind in (("num_points", int), ("n_pixels", int), ("mae", float), ("rmse", float), ("latency_s", float)):
        try:
            value = kind(r[key])
        except ValueError:
            return f"{key} {r[key]!r} is not a number"
        if value < 0:  # NaN passes: a failed prediction's row
            return f"{key} {r[key]} is negative"
    return None


class RowWriter:
    """Appends rows to the CSV and flushes each to disk, so an interrupted run loses at most one."""

    def __init__(self, path: Path, rows: list[dict]):
        self.path = path
        tmp = path.with_name(f".{path.name}.tmp")
        try:
            with open(tmp, "w", newline="") as f:  # rewrite the kept rows: drops a truncated last line
                w = csv.DictWriter(f, FIELDS)
                w.writeheader()
                w.writerows(rows)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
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
    return sorted(settings, key=lambda s: (s != STORED, int(s) if is_count(s) else 0))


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
    tmp = path.with_name(f".{path.name}.partial")
    try:  # renamed when whole: a full disk leaves the old plot or none
        fig.savefig(tmp, dpi=100, format="png")
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)


def sweep_curve(summary: dict) -> list[tuple[int, float, float]]:
    return [(int(s), v["mae"], v["rmse"]) for s, v in summary["settings"].items() if is_count(s)]
