"""One benchmark shared by N machines: ``eval.run --shard I/N`` scores every N-th image from I (of
those ``--limit`` leaves), and :func:`merge` (``eval.run --merge``) joins the N shard folders into
the results folder one run of all images writes, through the same summary and table code."""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
from pathlib import Path

from ssd_jax.runtime.reading import read_json_object

from .benchmark import UNREADABLE, EvalError, _write_atomic, report, shown, write_outputs
from .results import RowWriter, read_rows

MARK = ".ssd-jax-merge"
WRITTEN = ("run.json", "results.csv", "summary.json", "table.md", "sweep.png")  # what a merge writes into --out


def parse_shard(text: str) -> tuple[int, int] | None:
    """``--shard I/N`` -> ``(I, N)``; ``0/1`` -> None (all images). ``ArgumentTypeError`` for anything
    else: not two integers, N < 1, I not in 0..N-1."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text, re.ASCII)
    if not m:
        raise argparse.ArgumentTypeError(f"takes I/N, this machine's shard I of N (0 <= I < N), got {text!r}")
    index, count = int(m.group(1)), int(m.group(2))
    if count < 1:
        raise argparse.ArgumentTypeError(f"needs N >= 1 shards, got {text!r}")
    if index >= count:
        raise argparse.ArgumentTypeError(f"I counts from 0 to N - 1 (here 0 to {count - 1}), got {text!r}")
    return None if count == 1 else (index, count)


@dataclasses.dataclass
class Shard:
    folder: Path
    config: dict  # its run.json
    record: dict  # its summary's "shard": index, count, expected, scored, total, settings, names
    batch_size: int = 1  # its summary's: the images per call its times are of

    @property
    def label(self) -> str:
        return f"shard {self.record['index']} of {self.record['count']}"


def _is_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) and x >= 0


def read_shard(folder: Path) -> Shard:
    """A folder ``eval.run --shard`` finished: its ``run.json`` and its summary's shard record, checked."""
    if not folder.is_dir():
        raise EvalError(f"{folder} does not exist" if not folder.exists() else f"{folder} is not a folder (an eval.run --out)")
    for name in ("run.json", "summary.json"):
        if not (folder / name).is_file():
            raise EvalError(f"{folder} has no {name}: not an eval.run --shard folder, or its run has not finished "
                            "(rerun its command)")
    config = read_json_object(folder / "run.json", EvalError)
    summary = read_json_object(folder / "summary.json", EvalError)
    record, batch = summary.get("shard"), summary.get("batch_size", 1)
    if config.get("shard") is None:
        raise EvalError(f"{folder} holds a run of all images (no --shard): nothing to merge")
    fields = ("index", "count", "expected", "scored", "total")
    ok = isinstance(record, dict) and all(_is_int(record.get(k)) for k in fields) and all(
        isinstance(record.get(k), list) and record[k] and all(isinstance(x, str) for x in record[k])
        for k in ("settings", "names")) and config["shard"] == {"index": record["index"], "count": record["count"]}
    if not ok or len(record["names"]) != record["expected"] or record["index"] >= record["count"] or \
            record["expected"] != len(range(record["index"], record["total"], record["count"])):
        raise EvalError(f"{folder / 'summary.json'}: its 'shard' record is not one eval.run --shard writes for its "
                        "run.json (rerun the shard's command)")
    return Shard(folder, config, record, batch if _is_int(batch) and batch >= 1 else 1)


def check_shards(shards: list[Shard]) -> None:
    """One clear line for shards of different counts, a shard given twice, a missing shard, and
    shards of different runs (what ``eval.run``'s resume compares, the benchmark's images, the settings)."""
    first = shards[0]
    for s in shards[1:]:
        if s.record["count"] != first.record["count"]:
            raise EvalError(f"{first.folder} is {first.label} but {s.folder} is {s.label}: shards of different "
                            "--shard counts")
    by_index: dict[int, Shard] = {}
    for s in shards:
        if s.record["index"] in by_index:
            raise EvalError(f"{s.label} is given twice: {by_index[s.record['index']].folder} and {s.folder}")
        by_index[s.record["index"]] = s
    count = first.record["count"]
    missing = [i for i in range(count) if i not in by_index]
    if missing:
        which = ", ".join(map(str, missing))
        raise EvalError(f"shard{'s' if len(missing) > 1 else ''} {which} of {count} {'are' if len(missing) > 1 else 'is'} "
                        f"missing (given: {', '.join(str(i) for i in sorted(by_index))})")

    def identity(s: Shard) -> dict:
        return {**{k: v for k, v in s.config.items() if k != "shard"}, "images": s.record["total"],
                "settings": sorted(s.record["settings"])}

    want = identity(first)
    for s in shards[1:]:
        have = identity(s)
        diff = {k: (want.get(k), have.get(k)) for k in {**want, **have} if want.get(k) != have.get(k)}
        if diff:
            changes = ", ".join(f"{k}: {shown(k, a)} -> {shown(k, b)}" for k, (a, b) in diff.items())
            raise EvalError(f"{first.folder} and {s.folder} are shards of different runs ({changes}): merge the "
                            "shards of one command")


def shard_rows(s: Shard) -> dict[tuple[str, str], dict]:
    """The shard's row per (setting, image) of its record, as its run's summary counts them: the
    first row of a key, an unreadable sample's only where no later row replaced it. Raises for
    an incomplete shard."""
    wanted = {(setting, n) for setting in s.record["settings"] for n in s.record["names"]}
    best: dict[tuple[str, str], dict] = {}
    for r in read_rows(s.folder / "results.csv"):
        key = (r["setting"], r["name"])
        if key in wanted and (key not in best or best[key]["error"].startswith(UNREADABLE)):
            best[key] = r
    scored = sum(all((setting, n) in best for setting in s.record["settings"]) for n in s.record["names"])
    if scored < s.record["expected"]:
        raise EvalError(f"{s.folder} is incomplete: {scored} of the {s.record['expected']} images of {s.label} have "
                        "results (rerun its command to finish it)")
    return best


def check_out(out: Path, force: bool) -> None:
    """``--out``: new, empty, a merge's own (its mark), or with ``--force``; other files there are
    kept, but results a merge did not write are replaced only with ``--force``."""
    if out.exists() and not out.is_dir():
        raise EvalError(f"--out {out} is a file, not a folder")
    if not out.is_dir() or (out / MARK).exists() or force:
        return
    theirs = [name for name in WRITTEN if (out / name).exists()]
    if theirs:
        raise EvalError(f"--out {out} holds {', '.join(theirs[:3])}{', ...' if len(theirs) > 3 else ''}, which "
                        "eval.run --merge did not write; use another folder, or pass --force to replace them")


def merge(folders: list[Path], out: Path, force: bool = False) -> dict:
    """Join the shard folders into ``out``: ``run.json``, ``results.csv`` (rows in the order one run
    of all images writes them), ``summary.json``, ``table.md`` and, for a sweep, ``sweep.png``.
    Returns the summary; raises :class:`EvalError` before writing anything. The shards are only read."""
    check_out(out, force)
    shards = [read_shard(f) for f in folders]
    check_shards(shards)
    shards.sort(key=lambda s: s.record["index"])
    found = [shard_rows(s) for s in shards]
    count, total, settings = len(shards), shards[0].record["total"], shards[0].record["settings"]
    names = [shards[i % count].record["names"][i // count] for i in range(total)]
    bad = next((i for i in range(1, total) if names[i - 1] >= names[i]), None)
    if bad is not None:
        raise EvalError(f"the shards' images do not interleave into one sorted list ({names[bad - 1]!r} before "
                        f"{names[bad]!r}): did the data folder change between shards?")
    rows = [found[i % count][(setting, n)] for i, n in enumerate(names) for setting in settings]
    config = {**shards[0].config, "shard": None}
    out.mkdir(parents=True, exist_ok=True)
    (out / MARK).write_text("written by eval.run --merge: its run.json, results.csv, summary.json, table.md and "
                            "sweep.png are replaced by the next merge\n")
    (out / "sweep.png").unlink(missing_ok=True)  # a sweep's merge writes it again
    _write_atomic(out / "run.json", json.dumps(config, indent=2))
    RowWriter(out / "results.csv", rows).close()
    sizes = [s.batch_size for s in shards]
    summary = write_outputs(out, config, rows, len(rows), compiled=count,
                            batch_size=sizes[0] if len(set(sizes)) == 1 else sizes)
    report(out, summary)
    print(f"merged {count} shards ({', '.join(str(s.folder) for s in shards)}) into {out}")
    return summary
