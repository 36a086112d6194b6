"""``metrics.jsonl`` (one JSON line per logged step, appended across resumes) and TensorBoard."""

from __future__ import annotations

import json
from pathlib import Path


class MetricsLog:
    def __init__(self, workdir: Path):
        self.file = open(workdir / "metrics.jsonl", "a")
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
