"""A benchmark run in named phases: :func:`open_run` (the folder, the protocol, what identifies
the run), :func:`check_resumable`, :func:`pending` (what ``results.csv`` already holds),
:func:`load_method`, :func:`score` (one row per image and setting, appended as it goes),
:func:`write_outputs` and :func:`report`; :func:`run` does them in order. ``eval.run`` is its CLI.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ssd_jax.depth.metrics import mae_rmse
from ssd_jax.runtime.reading import read_json_object

from .layout import EvalSet, LayoutError
from .methods import SSD, Interpolation
from .protocols import Protocol, ProtocolError
from .results import (
    STORED,
    RowWriter,
    legacy_run_names,
    processing_label,
    read_rows,
    run_name,
    setting_order,
    summarize,
    sweep_curve,
    sweep_plot,
    table2,
)
from .sampling import SEED, sparse_from_gt

log = logging.getLogger("eval")


UNREADABLE = "unreadable sample: "


class EvalError(Exception):
    """A run that cannot start; the message names the file and the problem."""


@dataclasses.dataclass(frozen=True)
class EvalRequest:
    """What the user asked for (``python -m eval.run``'s options)."""

    data: Path  # a folder written by eval.prepare
    out: Path  # the results folder
    method: str = "ssd"  # ssd | e2e-ls | marigold-ls | marigold-optim | marigold-dc | interpolation
    checkpoint: Path | None = None
    processing_resolution: int | None = None  # None: the protocol's
    settings: tuple[str, ...] = (STORED,)  # "stored" and/or point counts as strings
    limit: int | None = None
    dtype: str = "float32"
    name: str | None = None
    progress: bool = True
    sampling: tuple | None = None  # marigold-*: (steps, ensemble, seed[, ensembling])
    shard: tuple[int, int] | None = None  # (I, N): every N-th image from I, of those --limit leaves; None: all
    batch_size: int = 1  # consecutive images of one size per call, where the method batches (ssd, e2e-ls)


@dataclasses.dataclass
class Run:
    request: EvalRequest
    evalset: EvalSet
    config: dict  # what identifies the run (run.json)
    names: list[str]  # the images, sorted (this shard's: every N-th)
    resolution: int
    processing_hw: tuple[int, int] | None
    total: int  # the images of the benchmark, of all shards (after --limit)

    @property
    def protocol(self) -> Protocol:
        return self.evalset.protocol

    @property
    def wanted(self) -> set[tuple[str, str]]:
        return {(s, n) for s in self.request.settings for n in self.names}


def open_run(req: EvalRequest) -> Run:
    """Read the prepared folder and decide the processing size (the protocol's unless overridden)."""
    if req.processing_resolution is not None and req.processing_resolution < 0:
        raise EvalError(f"--processing-resolution must be >= 0 (0 = native), got {req.processing_resolution}")
    try:
        evalset = EvalSet(req.data)
    except LayoutError as e:
        raise EvalError(str(e)) from None
    if req.method != "interpolation" and not req.checkpoint.exists():
        raise EvalError(f"checkpoint {req.checkpoint} does not exist")
    protocol = evalset.protocol
    meta = checkpoint_meta(req.checkpoint) if req.checkpoint and req.method != "interpolation" else None
    trained = meta["processing_resolution"] if meta is not None else None
    if req.processing_resolution is None and trained is not None:  # a model trained at its own size (the demo's)
        resolution, processing_hw = trained, None
        log.info("processing at longer side %d, the resolution %s was trained at (--processing-resolution "
                 "overrides it)", trained, req.checkpoint)
    elif req.processing_resolution is None:
        resolution, processing_hw = protocol.processing_resolution, protocol.processing_size
    else:
        resolution, processing_hw = req.processing_resolution, None
    if req.sampling:
        from ssd_jax.pipeline import InputError, Sampling

        try:
            sampling = Sampling(*req.sampling).for_method(req.method)
        except InputError as e:
            raise EvalError(f"--{e}") from None
    model = meta["config"] if meta is not None else None
    variant = model.get("variant", "late_fusion") if model is not None else None
    config = {"data": str(Path(req.data).resolve()), "dataset": evalset.dataset, "method": req.name,
              "algorithm": req.method, "checkpoint": str(Path(req.checkpoint).resolve()) if req.checkpoint else None,
              "dtype": req.dtype if req.checkpoint else None, "processing_resolution": resolution,
              "processing_size": list(processing_hw) if processing_hw else None,
              "protocol": protocol.to_dict(), "seed": SEED}
    if req.sampling:
        config["sampling"] = {"steps": sampling.steps, "ensemble": sampling.ensemble, "seed": sampling.seed,
                              "ensembling": sampling.ensembling}
    if variant not in (None, "late_fusion"):
        config["variant"] = variant
    if model is not None:  # the empty prompt it was converted with (padding None: before it was recorded)
        config["prompt"] = {"tokens": model.get("prompt_tokens", 77), "padding": model.get("prompt_padding")}
    if not req.name:  # what ran, readably: "Marigold-SSD (demo/export)", "Marigold-DC, 50 steps (marigold)"
        config["method"] = run_name(config)
    config["shard"] = {"index": req.shard[0], "count": req.shard[1]} if req.shard else None
    names = evalset.names[: req.limit] if req.limit else evalset.names
    total = len(names)
    if req.shard:
        names = names[req.shard[0]::req.shard[1]]
        if not names:
            raise EvalError(f"--shard {req.shard[0]}/{req.shard[1]}: the benchmark's {total} image(s) leave this shard "
                            f"none; use at most {total} shards")
    return Run(req, evalset, config, names, resolution, processing_hw, total)


def checkpoint_meta(checkpoint: Path) -> dict:
    """What a checkpoint's meta records, read once: ``config`` (the model config as JSON: its fusion
    variant, its empty prompt) and ``processing_resolution`` (the one it was trained at, or None)."""
    from ssd_jax.checkpoint import CheckpointError, read_meta, recorded_resolution

    try:
        meta = read_meta(checkpoint)
        return {"config": meta["config"], "processing_resolution": recorded_resolution(meta, checkpoint)}
    except CheckpointError as e:
        raise EvalError(str(e)) from None


def as_recorded_now(before: dict, config: dict) -> dict:
    """An older ``run.json`` with what its run meant where it lacks a key this version records: the
    checkpoint's prompt (read from the same checkpoint now), the per-member fit its multi-step
    runs ensembled with (``points``; one member is the same either way) and, for a run under the
    default name, the default name an earlier version gave it (``ssd:export``, a bfloat16 run's
    without the dtype): this version's."""
    before = dict(before)
    if "prompt" not in before and "prompt" in config:
        before["prompt"] = config["prompt"]
    sampling = before.get("sampling")
    if isinstance(sampling, dict) and "ensembling" not in sampling and "sampling" in config:
        old = "points" if sampling.get("ensemble", 1) > 1 else config["sampling"]["ensembling"]
        before["sampling"] = {**sampling, "ensembling": old}
    if isinstance(before.get("method"), str) and config["method"] == run_name(config) and \
            before["method"] in legacy_run_names(config):
        before["method"] = config["method"]
    return before


def check_resumable(run: Run) -> None:
    """Refuse an ``--out`` holding another run's results (or an unreadable ``run.json``)."""
    run_file = run.request.out / "run.json"
    if run_file.is_file():
        try:
            before = read_json_object(run_file, EvalError)
        except EvalError as e:
            raise EvalError(f"{e}: not a run record; use another --out") from None
        before = as_recorded_now(before, run.config)
        diff = {k: (before.get(k), v) for k, v in run.config.items() if before.get(k) != v}
        if diff:
            changes = ", ".join(f"{k}: {shown(k, a)} -> {shown(k, b)}" for k, (a, b) in diff.items())
            raise EvalError(f"{run.request.out} holds results of a different run ({changes}); use another --out")
    elif run.request.out.exists() and not run.request.out.is_dir():
        raise EvalError(f"--out {run.request.out} is a file, not a folder")
    elif run.request.out.is_dir() and any(run.request.out.iterdir()):
        entries = sorted(p.name for p in run.request.out.iterdir())
        raise EvalError(f"--out {run.request.out} holds files eval.run did not write ({', '.join(entries[:3])}"
                        f"{', ...' if len(entries) > 3 else ''}; no run.json): give a new or empty folder")


def shown(key: str, value) -> str:
    """A recorded setting as a message shows it: a shard as ``I/N`` (``none``: all images), the rest as repr."""
    if key == "shard" and (value is None or isinstance(value, dict)):
        return f"{value.get('index')}/{value.get('count')}" if value else "none"
    return repr(value)


def record_run(run: Run) -> None:
    """``run.json``: written once the method has loaded, so a run that fails before it leaves nothing."""
    run.request.out.mkdir(parents=True, exist_ok=True)
    _write_atomic(run.request.out / "run.json", json.dumps(run.config, indent=2))


def _write_atomic(path: Path, text: str) -> None:
    """A temporary file renamed: a full disk or a kill leaves the old file or none, never half of one."""
    tmp = path.with_name(f".{path.name}.partial")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def pending(run: Run) -> tuple[list[dict], set, list[str]]:
    """(rows already in ``results.csv``, their (setting, name) keys, the images still to score)."""
    rows, seen = [], set()
    for r in read_rows(run.request.out / "results.csv"):
        key = (r["setting"], r["name"])
        if r["error"].startswith(UNREADABLE):
            continue  # an unreadable sample is tried again (the user may have fixed the file)
        if key not in seen:  # a row twice counts once; rows of other images or settings are kept, not counted
            rows.append(r)
            seen.add(key)
    done = seen
    todo = [n for n in run.names if any((s, n) not in done for s in run.request.settings)]
    if done & run.wanted:
        log.info("resuming: %d of %d results already in %s", len(done & run.wanted), len(run.wanted),
                 run.request.out / "results.csv")
    return rows, done, todo


def load_method(run: Run):
    """The callable ``(rgb [H, W, 3] uint8, sparse [H, W] metres) -> depth [H, W] metres``."""
    req = run.request
    if req.method == "interpolation":
        return Interpolation()
    from ssd_jax.checkpoint import CheckpointError
    from ssd_jax.configs import ConfigError

    try:
        return SSD(req.checkpoint, req.dtype, run.resolution, run.processing_hw, req.method, req.sampling)
    except (CheckpointError, ConfigError) as e:
        raise EvalError(str(e)) from None


def evaluate_one(method, rgb: np.ndarray, sparse: np.ndarray, gt: np.ndarray, protocol: Protocol | None = None) -> dict:
    """One prediction, mapped onto the GT grid by the protocol, and its metrics; a prediction that
    fails is recorded (NaN + the reason). The latency is the method's call alone."""
    t0 = time.perf_counter()
    try:
        pred = np.asarray(method(rgb, sparse))
        error = ""
    except ValueError as e:  # e.g. ssd_jax.pipeline.InputError: too few points
        pred, error = None, f"{type(e).__name__}: {e}"
    return figures(pred, error, time.perf_counter() - t0, gt, protocol)


def evaluate_batch(method, items: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]], protocol: Protocol | None = None,
                   pad_to: int | None = None) -> list[dict]:
    """``items`` of one image size, ``(name, rgb, sparse, gt)``: each prepared (one that fails is
    recorded, with its preparation's time), the rest predicted in one call (``pad_to``: padded to
    that batch size) and scored as :func:`evaluate_one` scores. Their latency is the batch's time,
    preparations included, over its size."""
    out: list[dict | None] = [None] * len(items)
    prepared, spent = [], 0.0
    for i, (name, rgb, sparse, gt) in enumerate(items):
        t0 = time.perf_counter()
        try:
            prepared.append((i, method.prepare(rgb, sparse, label=name)))
            spent += time.perf_counter() - t0
        except ValueError as e:  # e.g. too few points
            out[i] = figures(None, f"{type(e).__name__}: {e}", time.perf_counter() - t0, gt, protocol)
    if prepared:
        t0 = time.perf_counter()
        try:
            preds = method.run([p for _, p in prepared], pad_to)
        except ValueError as e:  # e.g. the batch's forward does not fit in memory: each image alone
            if len(prepared) == 1 and not pad_to:
                out[prepared[0][0]] = figures(None, f"{type(e).__name__}: {e}", time.perf_counter() - t0 + spent,
                                              items[prepared[0][0]][3], protocol)
                return out
            log.warning("a batch of %d did not run (%s); its images run one at a time", max(len(prepared), pad_to or 0), e)
            for i, p in prepared:
                t0 = time.perf_counter()
                try:
                    pred, error = method.run([p])[0], ""
                except ValueError as e:
                    pred, error = None, f"{type(e).__name__}: {e}"
                out[i] = figures(pred, error, time.perf_counter() - t0, items[i][3], protocol)
            return out
        latency = (time.perf_counter() - t0 + spent) / len(prepared)
        for (i, _), pred in zip(prepared, preds):
            out[i] = figures(pred, "", latency, items[i][3], protocol)
    return out


def figures(pred: np.ndarray | None, error: str, latency: float, gt: np.ndarray, protocol: Protocol | None) -> dict:
    """A prediction (None: it failed, for ``error``) mapped onto the GT grid and scored: a row's figures."""
    if pred is not None and protocol is not None:
        try:
            pred = protocol.to_gt_grid(pred)
        except ProtocolError as e:
            pred, error = None, f"{type(e).__name__}: {e}"
    if pred is None:
        mae, rmse, n = float("nan"), float("nan"), int((gt > 0).sum())
    else:
        mae, rmse, n = mae_rmse(pred, gt)
        if n and not np.isfinite(mae):
            error = "non-finite prediction on valid GT pixels"
        elif n == 0:
            error = "no valid GT pixel"
    return {"mae": mae, "rmse": rmse, "n_pixels": n, "latency_s": latency, "error": error}




def write_outputs(out: Path, config: dict, rows: list[dict], total: int, shard: dict | None = None,
                  compiled: int = 1, batch_size: int | list[int] = 1) -> dict:
    """``summary.json``, ``table.md`` and, for a sweep, ``sweep.png`` from the rows of the run's
    images (``total``: how many rows a complete run has). ``shard``: a shard's record (its
    summary's ``shard``; its tables say which shard). ``compiled``: the rows per setting whose
    call compiled (a merge's: one per shard), left out of the mean time with their batches'.
    ``batch_size``: the images per call the times are of (a merge of shards that differ: theirs)."""
    settings = summarize(rows, compiled)
    summary = {**config, "batch_size": batch_size, "complete": len(rows) >= total,
               "settings": {s: settings[s] for s in setting_order(settings)}}
    if shard:
        summary["shard"] = shard
    method = f"{config['method']} (shard {shard['index']} of {shard['count']})" if shard else config["method"]
    _write_atomic(out / "summary.json", json.dumps(summary, indent=2))
    entries = [{"method": method, "dataset": config["dataset"], "summary": v,
                "label": "" if s == STORED else f"({s} pts)"} for s, v in summary["settings"].items()]
    _write_atomic(out / "table.md", table2(entries))
    curve = sweep_curve(summary)
    if curve:
        sweep_plot(out / "sweep.png", {method: curve}, config["dataset"])
    return summary


def shard_record(run: Run, rows: list[dict]) -> dict | None:
    """A shard's summary record: which shard, its images (``expected``) and those with a row for
    every setting (``scored``), the benchmark's image count, the settings in the order run and the
    images' names (what ``eval.run --merge`` checks and joins by); None for a run of all images."""
    shard = run.config["shard"]
    if not shard:
        return None
    done = {(r["setting"], r["name"]) for r in rows}
    scored = sum(all((s, n) in done for s in run.request.settings) for n in run.names)
    return {**shard, "expected": len(run.names), "scored": scored, "total": run.total,
            "settings": list(run.request.settings), "names": run.names}


def batch_size(req: EvalRequest) -> int:
    """Images per call: ``--batch-size`` where the method's forward takes a batch (ssd, e2e-ls), else 1."""
    from ssd_jax import methods

    return req.batch_size if req.method in methods.names() and methods.get(req.method).batches else 1


def score(run: Run, method, rows: list[dict], done: set, todo: list[str]) -> None:
    """Score each pending (image, setting), appending a row to ``results.csv`` (and ``rows``) as it
    goes; with a batch size above 1, up to that many consecutive images of one size per call."""
    req, protocol = run.request, run.protocol
    writer = RowWriter(req.out / "results.csv", rows)
    bar = tqdm(total=len(run.wanted), initial=len(done & run.wanted), desc=f"{run.config['method']} on "
               f"{run.evalset.dataset}", unit="img", disable=not req.progress)
    size, full = batch_size(req), set()  # full: the image sizes a whole batch ran at

    def write(row: dict) -> None:
        writer.write(row)
        rows.append(row)
        bar.update(1)

    def unreadable(n: str, e: LayoutError) -> None:  # one unreadable sample: recorded, and the rest go on
        log.warning("%s", e)
        for setting in req.settings:
            if (setting, n) not in done:
                write({"setting": setting, "name": n, "num_points": 0, "mae": float("nan"), "rmse": float("nan"),
                       "n_pixels": 0, "latency_s": float("nan"), "error": f"{UNREADABLE}{e}"})

    try:
        for chunk in _chunks(run, todo, size, unreadable):
            hw = chunk[0][1].rgb.shape[:2]
            for setting in req.settings:
                items = []
                for n, s in chunk:
                    if (setting, n) not in done:
                        sparse = (s.sparse if setting == STORED else
                                  protocol.points_to_image(sparse_from_gt(s.gt, int(setting), SEED), s.rgb.shape[:2]))
                        items.append((n, s.rgb, sparse, s.gt))
                if size == 1:
                    results = [evaluate_one(method, rgb, sparse, gt, protocol) for _, rgb, sparse, gt in items]
                else:  # a whole batch's forward serves a short one too: one less to compile
                    results = evaluate_batch(method, items, protocol, size if len(chunk) == size or hw in full else None)
                    full.update([hw] if len(chunk) == size else [])
                for (n, _, sparse, _), result in zip(items, results):
                    write({"setting": setting, "name": n, "num_points": int((sparse > 0).sum()), **result})
                    bar.set_postfix(mae=f"{result['mae']:.3f}")
    finally:
        bar.close()
        writer.close()


def _chunks(run: Run, todo: list[str], size: int, unreadable):
    """Up to ``size`` consecutive loaded images of one size at a time, ``[(name, sample)]``; an
    unreadable one goes to ``unreadable(name, error)`` and is skipped."""
    chunk: list = []
    for n in todo:
        try:
            s = run.evalset.load(n)
        except LayoutError as e:
            unreadable(n, e)
            continue
        if chunk and chunk[0][1].rgb.shape[:2] != s.rgb.shape[:2]:
            yield chunk
            chunk = []
        chunk.append((n, s))
        if len(chunk) == size:
            yield chunk
            chunk = []
    if chunk:
        yield chunk


def report(out: Path, summary: dict) -> None:
    """Print ``table.md``, one line per setting and the protocol (from ``summary``'s run record)."""
    print((out / "table.md").read_text())
    for s, v in summary["settings"].items():
        names = ", ".join(list(v["not_evaluated"])[:5])
        bad = f", {len(v['not_evaluated'])} not evaluated: {names}" if v["not_evaluated"] else ""
        print(f"{s}: {v['evaluated']}/{v['images']} images, MAE {v['mae']:.4f} RMSE {v['rmse']:.4f} m "
              f"(pooled {v['pooled_mae']:.4f} / {v['pooled_rmse']:.4f}), time per image: mean "
              f"{v['latency_mean_s'] * 1e3:.1f} ms, median {v['latency_median_s'] * 1e3:.1f} ms "
              f"(first call, with compilation: {v['latency_first_s'] * 1e3:.0f} ms){bad}")
    used = f"; processed at {processing_label(summary['processing_resolution'], summary['processing_size'])}" \
        if summary["algorithm"] != "interpolation" else ""
    protocol = summary.get("protocol") or {}
    print(f"protocol: {protocol.get('name')} ({protocol.get('description', '')}){used}")
    shard = summary.get("shard")
    if shard:
        print(f"shard {shard['index']} of {shard['count']}: {shard['scored']} of {shard['expected']} images scored; "
              f"once all {shard['count']} are done, join them: python -m eval.run --merge SHARD_DIR ... --out DIR")


def run(req: EvalRequest) -> dict:
    """All phases; returns the summary. Raises :class:`EvalError`. An image that could not be
    evaluated (unreadable, too few points, no valid GT) is named in the summary's ``not_evaluated``."""
    r = open_run(req)
    check_resumable(r)
    rows, done, todo = pending(r)
    if batch_size(req) < req.batch_size:
        log.warning("%s runs its images one at a time: --batch-size %d is not used", req.method, req.batch_size)
    if todo:
        method = load_method(r)
        record_run(r)
        score(r, method, rows, done, todo)
    rows = [x for x in rows if (x["setting"], x["name"]) in r.wanted]
    summary = write_outputs(req.out, r.config, rows, len(r.wanted), shard_record(r, rows), batch_size=batch_size(req))
    report(req.out, summary)
    return summary
