"""Compare methods and checkpoints across several eval.run output folders, and with the paper.

    python -m eval.report results/nyu_ssd results/nyu_interp results/kitti_ssd ... --out report/
    python -m eval.report results/* --out report/ --paper-row "Marigold-SSD (ckpt_low)=ssd-low-density"

Writes ``report.md`` (the paper's Table 2 layout: a row per method, MAE / RMSE per dataset, from
each run's prepared sparse condition, and the mean time per image after the compiling first call;
then the reproduction table: each measured row beside the paper's figures,
``eval/paper_results.json``, with the difference; then a table per sparsity sweep) and, for every
dataset with a sweep, ``sweep_<dataset>.png``: MAE and RMSE against the number of points, a curve
per method. The tables are printed too. Runs are shown under their names (eval.run's default
says what ran, ``Marigold-SSD (demo/export)``; a run under an earlier version's default name,
``ssd:export``, is shown under this one's).

A run is compared with the paper's row of its algorithm (``ssd``, ``e2e-ls``, ``interpolation``);
``--paper-row NAME=KEY`` picks another for the run named NAME, as shown or as its summary.json
records it (e.g. ``ssd-low-density`` for a model trained with ``--config paper_low_density``);
without it a run meets its algorithm's row, whatever its name. Each paper row records what it was
produced under (``produced_under``: who measured it, the protocol, the dtype, the empty prompt, the sampling):
a run set up otherwise is marked with what differs, and a dataset the row has no figure for is
said so.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

from ssd_jax.runtime.cli_logging import setup_logging
from ssd_jax.runtime.errors import os_error_line
from ssd_jax.runtime.paths import check_apart
from ssd_jax.runtime.reading import read_json_object

from .results import (
    DATASET_TITLES,
    STORED,
    TIME_HEADER,
    display_name,
    is_count,
    processing_label,
    sweep_curve,
    sweep_plot,
    table2,
)

PAPER_RESULTS = Path(__file__).with_name("paper_results.json")


def load_paper_results(path: Path = PAPER_RESULTS) -> dict:
    """The paper's Table 2 as data: ``{"datasets": [...], "methods": {key: {"label", "results": {dataset: [MAE, RMSE]}}}}``."""
    return json.loads(path.read_text())


def _cell(x: float) -> str:
    return "" if x is None or not math.isfinite(x) else f"{x:.3f}"


def _delta(measured: float, paper: float | None) -> str:
    if paper is None or not math.isfinite(measured):
        return ""
    return f"{measured - paper:+.3f}"


def _protocol_settings(protocol: dict) -> dict:
    return {k: (tuple(v) if isinstance(v, list) else v) for k, v in protocol.items() if k not in ("name", "description")}




def setup_differences(summary: dict, dataset: str, produced_under: dict) -> list[str]:
    """How a measured run's setup differs from the one its paper row was produced under
    (``paper_results.json``'s ``produced_under``): the protocol's settings for this dataset, the
    compute dtype, the empty prompt's padding, the multi-step sampling. What the row does not
    state is not compared; what the run did not record (an older run) is named."""
    from .protocols import ProtocolError, protocol_for

    out = []
    run_protocol = summary.get("protocol") or {"name": "marigold-dc"}  # a folder prepared before protocols were kept
    want = produced_under.get("protocol")
    try:
        row_protocol = protocol_for(dataset, want).to_dict() if want else None
    except ProtocolError:  # a dataset the protocols do not know: the names decide
        row_protocol = None
    if want and run_protocol.get("name") != want:
        if not _protocol_settings(run_protocol):  # a name alone: its settings as this version has them
            try:
                run_protocol = protocol_for(dataset, run_protocol.get("name", "")).to_dict()
            except ProtocolError:
                pass
        if row_protocol is None or _protocol_settings(row_protocol) != _protocol_settings(run_protocol):
            out.append(f"protocol {run_protocol.get('name', '?')} (the row's: {want})")
    if not out and row_protocol is not None and "processing_resolution" in summary:  # eval.run --processing-resolution
        size = summary.get("processing_size")
        ran = (summary["processing_resolution"], tuple(size) if size else None)
        row = (row_protocol["processing_resolution"], tuple(row_protocol["processing_size"] or ()) or None)
        if ran != row:
            out.append(f"processed at {processing_label(*ran)} (the row's: {processing_label(*row)})")
    if produced_under.get("dtype") and summary.get("dtype") and summary["dtype"] != produced_under["dtype"]:
        out.append(f"{summary['dtype']} (the row's: {produced_under['dtype']})")
    if produced_under.get("prompt_padding") and summary.get("checkpoint"):  # a checkpoint's run
        padding = (summary.get("prompt") or {}).get("padding")
        if padding != produced_under["prompt_padding"]:
            out.append(f"prompt {padding or 'not recorded'} (the row's: {produced_under['prompt_padding']})")
    sampling = summary.get("sampling") or {}
    for key, value in (produced_under.get("sampling") or {}).items():
        if value is not None and key in ("steps", "ensemble") and sampling.get(key) != value:
            out.append(f"{key} {sampling.get(key, 'not recorded')} (the row's: {value})")
        elif value is not None and key == "ensembling" and (produced_under["sampling"].get("ensemble") or 1) > 1 \
                and sampling.get(key) != value:
            out.append(f"{sampling.get(key) or 'not recorded'} ensembling (the row's: {value})")
    return out


def reproduction_table(summaries: list[dict], paper: dict, rows: dict[str, str] | None = None) -> str:
    """Each measured method beside the paper's row: per dataset, MAE and RMSE measured / paper /
    difference (measured - paper), and the plain average over the paper's datasets when a method
    has all of them. ``rows``: run name (as shown, or as its summary recorded it) -> paper key
    (default: the run's algorithm, not its name). A cell whose
    run was set up otherwise than the paper row (:func:`setup_differences`) is marked, and a
    dataset the paper row has no figure for is said so."""
    rows = rows or {}
    by_method: dict[str, dict] = {}
    for s in summaries:
        if STORED not in s["settings"]:
            continue
        recorded = s.get("recorded_method", s["method"])
        chosen = rows.get(s["method"], rows.get(recorded))
        key = chosen or s.get("algorithm") or ("interpolation" if recorded == "interpolation" else "ssd")
        if key == "marigold-dc" and (s.get("sampling") or {}).get("ensemble", 1) > 1 and chosen is None:
            key = "marigold-dc-ensemble"
        entry = by_method.setdefault(s["method"], {"key": key, "cells": {}})
        entry["cells"][s["dataset"]] = s
    if not by_method:
        return ""
    datasets = paper["datasets"]
    lines = ["## Reproduction: measured against the paper (Table 2)\n",
             "MAE / RMSE in metres; difference = measured - paper. `†`: run otherwise than the paper's row was "
             "produced (listed below the table).\n",
             "| Method (paper row) | Dataset | MAE | paper | diff | RMSE | paper | diff |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    notes, missing = [], []
    for method, entry in by_method.items():
        row = paper["methods"].get(entry["key"], {})
        ref = row.get("results", {})
        label = f"{method} ({entry['key']})" if row else f"{method} (no paper row)"
        maes, rmses = [], []
        for d in [*datasets, *sorted(set(entry["cells"]) - set(datasets))]:
            if d not in entry["cells"]:
                continue
            s = entry["cells"][d]
            summary = s["settings"][STORED]
            title = DATASET_TITLES.get(d, d)
            differs = setup_differences(s, d, row.get("produced_under") or {}) if row else []
            if differs:
                notes.append(f"- † {method} on {title}: " + "; ".join(differs))
            if row and d not in ref:
                missing.append(f"- {method}: the paper row {entry['key']!r} has no figure for {title}")
            p_mae, p_rmse = ref.get(d, (None, None))
            none = "no figure" if row else ""
            lines.append(f"| {label} | {title}{' †' if differs else ''} | {_cell(summary['mae'])} | "
                         f"{_cell(p_mae) or none} | {_delta(summary['mae'], p_mae)} | {_cell(summary['rmse'])} | "
                         f"{_cell(p_rmse) or none} | {_delta(summary['rmse'], p_rmse)} |")
            if d in datasets:
                maes.append(summary["mae"])
                rmses.append(summary["rmse"])
        if len(maes) == len(datasets) and "average" in ref:
            mae, rmse = sum(maes) / len(maes), sum(rmses) / len(rmses)
            lines.append(f"| {label} | Average | {_cell(mae)} | {_cell(ref['average'][0])} | "
                         f"{_delta(mae, ref['average'][0])} | {_cell(rmse)} | {_cell(ref['average'][1])} | "
                         f"{_delta(rmse, ref['average'][1])} |")
    extra = (["\nSet up otherwise than the paper's row:\n", *notes] if notes else []) + \
        (["\nNo paper figure:\n", *missing] if missing else [])
    return "\n".join(lines + extra) + "\n"


class ReportError(ValueError):
    """A folder that is not a readable ``eval.run`` output; the message names the file."""


def _check_summary(s: dict, path: Path) -> None:
    """The keys the report reads, with their types; a hand-edited or foreign file is named."""
    for key, kind in (("method", str), ("dataset", str), ("settings", dict)):
        if not isinstance(s.get(key), kind):
            raise ReportError(f"{path} is not an eval.run summary (no {kind.__name__} {key!r})")
    if not isinstance(s.get("protocol") or {}, dict):
        raise ReportError(f"{path}: 'protocol' is not an object")
    sampling = s.get("sampling") or {}
    if not isinstance(sampling, dict) or not all(
            isinstance(v, int) and not isinstance(v, bool) for k, v in sampling.items() if k != "ensembling") or \
            not isinstance(sampling.get("ensembling", ""), (str, type(None))):
        raise ReportError(f"{path}: 'sampling' is not an object of integers (steps, ensemble, seed) and an "
                          "ensembling name")
    for key, kind in (("dtype", str), ("prompt", dict)):
        if s.get(key) is not None and not isinstance(s[key], kind):
            raise ReportError(f"{path}: {key!r} is not a{'n object' if kind is dict else ' string'}")
    if not s["dataset"] or Path(s["dataset"]).name != s["dataset"] or s["dataset"] in (".", ".."):
        raise ReportError(f"{path}: dataset {s['dataset']!r} is not a plain name (it names the report's files)")
    if s.get("algorithm") is not None and not isinstance(s["algorithm"], str):
        raise ReportError(f"{path}: 'algorithm' is not a string")
    for setting, entry in s["settings"].items():
        if setting != STORED and not is_count(setting):
            raise ReportError(f"{path}: setting {setting!r} is neither {STORED!r} nor a point count")
        ok = isinstance(entry, dict) and all(isinstance(entry.get(k), (int, float)) for k in ("mae", "rmse"))
        if not ok:
            raise ReportError(f"{path}: settings[{setting!r}] has no numeric mae and rmse")


def load_summaries(folders: list[Path]) -> list[dict]:
    """Each folder's ``summary.json``, checked; a run under an earlier version's default name
    (``ssd:export``) is shown under this version's (:func:`eval.results.display_name`), the name it
    recorded kept as ``recorded_method``."""
    out = []
    for f in folders:
        path = f / "summary.json"
        if not f.is_dir():
            raise ReportError(f"{f} does not exist" if not f.exists() else f"{f} is not a folder (an eval.run --out)")
        if not path.is_file():
            raise ReportError(f"{f} has no summary.json (not an eval.run output folder, or not run yet)")
        s = read_json_object(path, ReportError)
        _check_summary(s, path)
        shard = s.get("shard")
        if shard is not None:  # one machine's share (eval.run --shard): its figures are not the benchmark's
            which = f"shard {shard.get('index')} of {shard.get('count')}" if isinstance(shard, dict) else "a shard"
            raise ReportError(f"{f} holds {which} of a benchmark, not its result: join the shards first "
                              "(python -m eval.run --merge SHARD_DIR ... --out DIR) and report that folder")
        if not s.get("complete", False):
            print(f"warning: {f} is incomplete (interrupted run): its figures cover only the images done", file=sys.stderr)
        s["algorithm"] = s.get("algorithm") or ("interpolation" if s["method"] == "interpolation" else "ssd")
        s["recorded_method"], s["method"] = s["method"], display_name(s)
        out.append(s)
    return out


def build_report(summaries: list[dict], out: Path, paper_rows: dict[str, str] | None = None) -> str:
    out.mkdir(parents=True, exist_ok=True)
    main_entries = [{"method": s["method"], "dataset": s["dataset"], "summary": s["settings"][STORED], "label": ""}
                    for s in summaries if STORED in s["settings"]]
    parts = ["# Depth completion results\n", "MAE / RMSE in metres over gt > 0, averaged over images; time: the mean "
             f"seconds per image ({TIME_HEADER}: the first call, which compiles, left out).\n"]
    if main_entries:
        parts += ["## Benchmarks (prepared sparse condition)\n", table2(main_entries, times=True),
                  reproduction_table(summaries, load_paper_results(), paper_rows)]
    by_dataset: dict[str, dict] = {}
    for s in summaries:
        curve = sweep_curve(s)
        if curve:
            by_dataset.setdefault(s["dataset"], {})[s["method"]] = curve
    for dataset, curves in by_dataset.items():
        title = DATASET_TITLES.get(dataset, dataset)
        sweep_plot(out / f"sweep_{dataset}.png", curves, title)  # one curve per method, named in its legend
        counts = sorted({k for c in curves.values() for k, _, _ in c})
        lines = [f"## Sparsity sweep: {title}\n", "| Method | " + " | ".join(f"{k} pts MAE / RMSE" for k in counts) + " |",
                 "| --- |" + " ---: |" * len(counts)]
        for method, c in curves.items():
            val = {k: (a, b) for k, a, b in c}
            cells = (f"{val[k][0]:.3f} / {val[k][1]:.3f}" if k in val else "" for k in counts)
            lines.append(f"| {method} | " + " | ".join(cells) + " |")
        parts += ["\n".join(lines) + "\n", f"![{title}: MAE and RMSE against the number of sparse points]"
                  f"(sweep_{dataset}.png)\n"]
    text = "\n".join(parts)
    tmp = out / ".report.md.partial"
    try:
        tmp.write_text(text)
        os.replace(tmp, out / "report.md")
    finally:
        tmp.unlink(missing_ok=True)
    (out / MARK).write_text("written by eval.report: its report.md and sweep_*.png are replaced by the next report\n")
    return text


MARK = ".ssd-jax-report"


def check_out(out: Path, force: bool) -> None:
    """``--out`` may hold the user's other files, but a ``report.md`` or ``sweep_*.png`` there that
    eval.report did not write (no mark) is replaced only with ``--force``."""
    if out.exists() and not out.is_dir():
        raise ReportError(f"--out {out} is a file, not a folder (the report writes report.md and plots into it)")
    if not out.is_dir() or (out / MARK).exists() or force:
        return
    ours = sorted(p.name for p in out.iterdir() if p.name == "report.md" or (p.name.startswith("sweep_") and p.suffix == ".png"))
    if ours:
        raise ReportError(f"--out {out} holds {', '.join(ours[:3])}, which eval.report did not write; use another "
                          "folder, or pass --force to replace them")


def check_unique(summaries: list[dict], folders: list[Path]) -> None:
    """Two runs of one method name on one dataset with a setting in common would share a table cell
    (or a sweep's curve): refuse, naming both."""
    seen: dict[tuple[str, str, str], Path] = {}
    for s, folder in zip(summaries, folders):
        for setting in s["settings"]:
            key = (s["method"], s["dataset"], STORED if setting == STORED else "sweep")
            if key in seen and seen[key] != folder:
                raise ReportError(f"{seen[key]} and {folder} are both {s['method']!r} on {s['dataset']}"
                                  f"{'' if setting == STORED else ' (a sweep)'}: one would hide the other; give each "
                                  "run its own name (eval.run --name NAME)")
            seen[key] = folder


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m eval.report", description=__doc__.split("\n")[0])
    ap.add_argument("folders", nargs="+", type=Path, help="eval.run --out folders")
    ap.add_argument("--out", required=True, type=Path, help="folder for report.md and the sweep plots")
    ap.add_argument("--paper-row", action="append", default=[], metavar="NAME=KEY",
                    help="compare the run named NAME with the paper's row KEY (" + ", ".join(load_paper_results()["methods"])
                         + "); repeatable")
    ap.add_argument("--force", action="store_true",
                    help="replace a report.md or sweep_*.png in --out that eval.report did not write")
    ap.add_argument("--verbose", action="store_true", help="also third-party INFO logs (Orbax, JAX)")
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    setup_logging(args.verbose)
    paper = load_paper_results()
    rows = {}
    for item in args.paper_row:
        name, sep, key = item.rpartition("=")
        if not sep or not name:
            ap.error(f"--paper-row takes NAME=KEY, got {item!r}")
        if key not in paper["methods"]:
            ap.error(f"--paper-row: no paper row {key!r} (rows: {', '.join(paper['methods'])})")
        rows[name] = key
    try:
        check_out(args.out, args.force)
        check_apart({"--out": args.out}, {f"folder #{i + 1}": f for i, f in enumerate(args.folders)}, ReportError, may_hold=True)
        summaries = load_summaries(args.folders)
        check_unique(summaries, args.folders)
        known = {n for s in summaries for n in (s["method"], s["recorded_method"])}
        for name in rows:
            if name not in known:
                print(f"warning: --paper-row {name}=...: no run is named {name!r} (runs: "
                      f"{', '.join(repr(s['method']) for s in summaries)})", file=sys.stderr)
        text = build_report(summaries, args.out, rows)
    except ReportError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"error: {os_error_line(e)}", file=sys.stderr)
        return 2
    print(text)  # both tables (Table 2's layout, the reproduction) and the sweeps' tables, as in report.md
    print(f"written: {args.out / 'report.md'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
