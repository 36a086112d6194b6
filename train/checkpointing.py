"""Training checkpoints with Orbax's CheckpointManager.

Each step directory holds ``state`` (trainable params, optimizer state, step, RNG key), ``data``
(the grain iterator state, JSON) and ``meta`` (the run config, JSON). Orbax writes a step into a
temporary directory and renames it only when complete, so an interrupted save leaves nothing
that ``latest_step`` would pick up.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp


class TrainCheckpoints:
    def __init__(self, directory: str | Path, keep: int):
        self.directory = Path(directory).resolve()
        self.manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True))

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, step: int, state: Any, data_state: dict, meta: dict) -> None:
        self.manager.save(step, args=ocp.args.Composite(
            state=ocp.args.StandardSave(state), data=ocp.args.JsonSave(data_state), meta=ocp.args.JsonSave(meta)),
            force=True)
        self.manager.wait_until_finished()

    def meta(self, step: int) -> dict:
        """The run config and the rest of a step's ``meta``, without its arrays."""
        return self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]

    def restore(self, step: int, like_state: Any) -> tuple[Any, dict, dict]:
        """Restore into the structure, dtypes and shardings of ``like_state``."""
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, like_state)
        out = self.manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract), data=ocp.args.JsonRestore(), meta=ocp.args.JsonRestore()))
        return out["state"], out["data"], out["meta"]

    def close(self) -> None:
        self.manager.close()
