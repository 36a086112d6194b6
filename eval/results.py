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


INTERPOLATION_TITLE = "barycentric interpolation"
# A checkpoint folder named like this says little alone: its name is shown with its parent's
# (train.run's ``<workdir>/export`` -> ``demo/export``).
GENERIC_FOLDERS = frozenset({"export", "checkpoint", "checkpoints", "final", "latest", "best", "model", "inference"})


def checkpoint_label(checkpoint: str | Path) -> str:
    """The checkpoint's part of a run name: its folder's name, with the parent's when the name is
    generic (``export``, a step number)."""
    parts = Path(checkpoint).parts
    name = parts[-1] if parts else str(checkpoint)
    if (name.lower() in GENERIC_FOLDERS or is_count(name)) and len(parts) > 1 and parts[-2] not in ("", "/", "\\"):
        return f"{parts[-2]}/{name}"
    return name


def _run_fields(run: dict) -> tuple[str, str | None, dict, str | None, str | None]:
    """(algorithm, checkpoint, sampling, dtype, variant) of a ``run.json`` / ``summary.json`` (an older
    one without ``algorithm``: ``interpolation`` or ``ssd``, as the report reads it)."""
    algorithm = run.get("algorithm") or ("interpolation" if run.get("method") == "interpolation" else "ssd")
    checkpoint = run.get("checkpoint") if algorithm != "interpolation" else None
    dtype = run.get("dtype") if checkpoint else None
    return algorithm, checkpoint, run.get("sampling") or {}, dtype, run.get("variant")


def run_name(run: dict) -> str:
    """The default name of an ``eval.run`` run in the tables, from what its ``run.json`` records: the
    method's title (``ssd_jax.methods``), the sampling settings that differ between runs (steps; the
    ensemble, its ensembling and the seed where not the defaults), the dtype and fusion variant where
    not the defaults, and the checkpoint (:func:`checkpoint_label`): ``Marigold-SSD (demo/export)``,
    ``Marigold + LS, 50 steps, ensemble 10 (marigold)``, ``barycentric interpolation``. ``ValueError``
    for an algorithm ``ssd_jax.methods`` does not know."""
    algorithm, checkpoint, sampling, dtype, variant = _run_fields(run)
    if algorithm == "interpolation":
        return INTERPOLATION_TITLE
    from ssd_jax import methods

    cls = methods.get(algorithm)
    parts = [getattr(cls, "title", algorithm)]
    if variant not in (None, "late_fusion"):
        parts.append(f"{variant} variant")
    if sampling:
        default = cls.settings(methods.Sampling())
        parts.append(f"{sampling.get('steps')} steps")
        if sampling.get("ensemble", 1) > 1:
            parts.append(f"ensemble {sampling['ensemble']}")
            if sampling.get("ensembling") not in (None, default.ensembling):
                parts.append(f"{sampling['ensembling']} ensembling")
        if sampling.get("seed", default.seed) != default.seed:
            parts.append(f"seed {sampling['seed']}")
    if dtype and dtype != "float32":
        parts.append(dtype)
    name = ", ".join(parts)
    return f"{name} ({checkpoint_label(checkpoint)})" if checkpoint else name


def legacy_run_names(run: dict) -> set[str]:
    """The default names earlier versions gave this run (``<method>(settings):<checkpoint folder>``,
    with or without the dtype), so that their folders resume and their tables read alike."""
    algorithm, checkpoint, sampling, dtype, variant = _run_fields(run)
    label = algorithm
    if sampling:
        from ssd_jax import methods

        chooses = algorithm in methods.names() and len(getattr(methods.get(algorithm), "ensemblings", ())) > 1
        label += f"({sampling.get('steps')} steps, E={sampling.get('ensemble')}, seed {sampling.get('seed')}"
        ensemble = sampling.get("ensemble") or 1
        label += f", {sampling['ensembling']} ensembling)" if ensemble > 1 and chooses and sampling.get("ensembling") \
            else ")"
    labels = [label]
    if dtype and dtype != "float32":
        labels.append(f"{label} {dtype}")
    if variant not in (None, "late_fusion"):
        labels = [f"{x}[{variant}]" for x in labels]
    return {f"{x}:{Path(checkpoint).name}" if checkpoint else x for x in labels}


def display_name(summary: dict) -> str:
    """The name a run is shown under: the one it recorded, or this version's default name for a run
    that recorded an earlier version's default (``ssd:export`` -> ``Marigold-SSD (demo/export)``)."""
    name = summary["method"]
    try:
        if name in legacy_run_names(summary):
            return run_name(summary)
    except (ValueError, TypeError, AttributeError):  # an algorithm or a record this version does not know: as recorded
        pass
    return name


def processing_label(resolution: int, size: tuple | None) -> str:
    """How a run was processed, for its tables and lines: ``size`` (H, W) as WxH, else the longer side
    ``resolution``, 0 = the image's own size."""
    if size:
        return f"{size[1]}x{size[0]}"
    return f"longer side {resolution}" if resolution else "native size"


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


def summarize(rows: list[dict], compiled: int = 1) -> dict:
    """Per setting: MAE and RMSE averaged over images (Marigold-DC's convention: the reported RMSE is a
    mean of per-image RMSEs) and pooled over all valid pixels; images with no valid GT or a failed
    prediction are counted and named, not silently dropped. ``compiled``: the first rows per setting
    whose call compiled (a merge of N shards: N), timed apart from the mean (``latency_first_s``: their
    mean), with the rows of their batches (``eval.run --batch-size``: a batch's rows share its time)."""
    out = {}
    for setting in dict.fromkeys(r["setting"] for r in rows):
        rs = [r for r in rows if r["setting"] == setting]
        good = [math.isfinite(r["mae"]) and math.isfinite(r["rmse"]) and r["n_pixels"] > 0 for r in rs]
        ok = [r for r, g in zip(rs, good) if g]
        n_pix = sum(r["n_pixels"] for r in ok)
        lat = [r["latency_s"] for r in rs if math.isfinite(r["latency_s"])]
        first = set(lat[:compiled])
        later = [x for x in lat if x not in first]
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
            "latency_mean_s": float(np.mean(later or lat)) if lat else float("nan"),
            "latency_median_s": float(np.median(later or lat)) if lat else float("nan"),
            "latency_first_s": (lat[0] if compiled == 1 else float(np.mean(lat[:compiled]))) if lat else float("nan"),
        }
    return out


def setting_order(settings) -> list[str]:
    return sorted(settings, key=lambda s: (s != STORED, int(s) if is_count(s) else 0))


def _f(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:.3f}"


TIME_HEADER = "s/image, after compilation"


def _seconds(summary: dict) -> str:
    """A setting's mean time per image (``latency_mean_s``: the first call, which compiles, left
    out), or "" where not recorded; ``‡``: one image only, so its time includes the compilation."""
    x = summary.get("latency_mean_s")
    if not isinstance(x, (int, float)) or not math.isfinite(x):
        return ""
    text = f"{x:.3g}" if x < 1000 else f"{x:.0f}"
    return f"{text} ‡" if summary.get("images", 2) <= 1 else text


def table2(entries: list[dict], times: bool = False) -> str:
    """Markdown laid out like the paper's Table 2: a row per method, MAE / RMSE (m) per dataset,
    and with ``times`` the mean time per image (s, after the compiling first call) beside them.

    ``entries``: dicts with ``method``, ``dataset``, ``summary`` (one setting's summary) and ``label``
    (the column's sparsity note)."""
    columns = list(dict.fromkeys((e["dataset"], e["label"]) for e in entries))
    order = list(DATASET_TITLES)
    def points(label: str) -> tuple[int, str]:  # "(200 pts)" before "(1000 pts)"; the stored condition first
        digits = "".join(ch for ch in label if ch.isascii() and ch.isdigit())
        return (int(digits) if digits else -1), label

    columns.sort(key=lambda c: (order.index(c[0]) if c[0] in order else len(order), points(c[1])))
    methods = list(dict.fromkeys(e["method"] for e in entries))
    cell = {(e["method"], e["dataset"], e["label"]): e["summary"] for e in entries}
    time_title = f" | {TIME_HEADER}" if times else ""
    titles = (f"{DATASET_TITLES.get(d, d)}{' ' + label if label else ''} MAE ↓ | RMSE ↓{time_title}" for d, label in columns)
    head = "| Method | " + " | ".join(titles) + " |"
    rule = "| --- |" + (" ---: | ---: | ---: |" if times else " ---: | ---: |") * len(columns)
    lines = [head, rule]
    one_image = False
    for m in methods:
        vals = []
        for d, label in columns:
            s = cell.get((m, d, label))
            vals += [_f(s["mae"]), _f(s["rmse"])] if s else ["", ""]
            if times:
                vals.append(_seconds(s) if s else "")
                one_image |= vals[-1].endswith("‡")
        lines.append(f"| {m} | " + " | ".join(vals) + " |")
    if one_image:
        lines.append("\n‡ one image only: its time includes the compilation.")
    return "\n".join(lines) + "\n"


def sweep_plot(path: Path, curves: dict[str, list[tuple[int, float, float]]], title: str) -> list[str]:
    """MAE and RMSE (m) against the number of sparse points (log axis, ticks at the counts run), one
    curve per method, its name in the legend below the plots. Returns the legend's labels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FixedLocator, NullFormatter, NullLocator

    counts = sorted({p[0] for pts in curves.values() for p in pts})
    ncol = 1 if max((len(m) for m in curves), default=0) > 45 else min(len(curves), 2) or 1
    legend_h = 0.24 * math.ceil(len(curves) / ncol) + 0.1  # inches below the plots for the legend
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2 + legend_h))
    for method, pts in curves.items():
        pts = sorted(pts)
        for ax, k in ((axes[0], 1), (axes[1], 2)):
            ax.plot([p[0] for p in pts], [p[k] for p in pts], marker="o", label=method)
    for ax, metric in ((axes[0], "MAE"), (axes[1], "RMSE")):
        ax.set(xscale="log", xlabel="number of sparse points", ylabel=f"{metric} (m)", title=f"{title}: {metric} ↓")
        if counts:
            ax.xaxis.set_major_locator(FixedLocator(counts))
            ax.xaxis.set_major_formatter(matplotlib.ticker.FixedFormatter([str(c) for c in counts]))
            ax.xaxis.set_minor_locator(NullLocator())
            ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_ylim(bottom=0)
        ax.grid(True, alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    legend = fig.legend(handles, labels, loc="lower center", ncol=ncol, frameon=False)
    fig.tight_layout(rect=(0, legend_h / (4.2 + legend_h), 1, 1))
    tmp = path.with_name(f".{path.name}.partial")
    try:  # renamed when whole: a full disk leaves the old plot or none
        fig.savefig(tmp, dpi=110, format="png")
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)
    return [t.get_text() for t in legend.get_texts()]


def sweep_curve(summary: dict) -> list[tuple[int, float, float]]:
    return [(int(s), v["mae"], v["rmse"]) for s, v in summary["settings"].items() if is_count(s)]
