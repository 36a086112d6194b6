"""``metrics.jsonl`` (one JSON line per logged step, appended across resumes) and TensorBoard.

A resumed run first drops the rows logged after the step it resumes from (a run killed between
a log and the next checkpoint logged steps it will log again), so no step appears twice.
"""

from __future__ import annotations

import json
import os
from pathlib import Path


class MetricsLog:
    def __init__(self, workdir: Path, start_step: int = 0):
        path = workdir / "metrics.jsonl"
        if path.is_file():
            _keep_rows_up_to(path, start_step)
        self.file = open(path, "a")
        try:
            from tensorboardX import SummaryWriter

            self.tb = SummaryWriter(str(workdir / "tb"))
        except ImportError:  # optional at runtime
            self.tb = None

    def write(self, step: int, values: dict) -> None:
        self.file.write(json.dumps({"step": step, **values}) + "\n")
        self.file.flush()
        if self.tb:
            for k, v in values.items():
                self.tb.add_scalar(k, v, step)
            self.tb.flush()

    def close(self):
        self.file.close()
        if self.tb:
            self.tb.close()


def _keep_rows_up_to(path: Path, step: int) -> None:
    lines = path.read_text().splitlines()
    kept = []
    for line in lines:
        try:
            if json.loads(line)["step"] <= step:
                kept.append(line)
        except (ValueError, KeyError, TypeError):
            continue  # a line cut by a kill
    if len(kept) != len(lines):
        tmp = path.with_name(f".{path.name}.partial")
        tmp.write_text("".join(f"{x}\n" for x in kept))
        os.replace(tmp, path)
