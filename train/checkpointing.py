"""Training checkpoints with Orbax's CheckpointManager.

Each step directory holds ``state`` (trainable params, optimizer state, step, RNG key), ``data``
(the grain iterator state, JSON) and ``meta`` (the run config, JSON). Orbax writes a step into a
temporary directory and renames it only when complete, so an interrupted save leaves nothing
that ``latest_step`` would pick up. A step that cannot be read anyway (a file deleted or
truncated, an empty folder) is moved aside to ``N.unreadable`` with a warning, and the newest
readable one is used.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from ssd_jax.runtime import hosts
from ssd_jax.runtime.errors import HideNoSpace, no_space

from .config import TrainConfig, config_differences

log = logging.getLogger("train")


# TrainConfig fields that change the training state's tree, shapes or dtypes (the rest, such as
# steps or learning rates, restore into the same state).
STATE_FIELDS = ("accumulation", "grad_clip_fused", "condition_mask", "variant", "model", "init")


class TrainCheckpointError(Exception):
    """No training checkpoint in the folder can be read."""


_DAMAGE = ("not_found", "data_loss", "not found in the checkpoint", "does not exist", "no such file", "failed to decode",
           "error reading", "error opening", "truncated", "unexpected end", "corrupt", "expecting value",
           "checksum")


def _damaged(error: BaseException) -> bool:
    """Whether a restore failed on the files (missing, truncated, undecodable), not on the tree."""
    seen = set()
    while error is not None and id(error) not in seen:
        seen.add(id(error))
        if isinstance(error, (FileNotFoundError, EOFError, TrainCheckpointError)) or "json" in type(error).__name__.lower():
            return True
        if any(k in str(error).lower() for k in _DAMAGE) and "tree structure" not in str(error).lower():
            return True
        error = error.__cause__ or error.__context__
    return False


def _all_finite(leaves: list) -> bool:
    """Whether every element of the float arrays ``leaves`` is finite, read on the host: each
    process reads one copy of each shard it holds (CPU arrays in place), then the processes
    agree. One jitted reduction over the state would compile a kernel per leaf: 47 s on a cold
    cache for the demo's 1,912 leaves, at every save of a run whose state has a new shape."""
    def pieces(x):  # one at a time: a GPU's state is not copied to host memory whole
        if not isinstance(x, jax.Array):
            yield x
        else:
            yield from (s.data for s in x.addressable_shards if s.replica_id == 0)

    return hosts.all_agree(all(bool(np.isfinite(np.asarray(p)).all()) for x in leaves for p in pieces(x)))


class TrainCheckpoints:
    def __init__(self, directory: str | Path, keep: int):
        self.directory = Path(directory).resolve()
        self.manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True))

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, step: int, state: Any, data_state: dict, meta: dict) -> None:
        """Raises :class:`TrainCheckpointError` on a full disk (the older checkpoints stay whole:
        a step is written to a temporary folder first) and for a state holding NaN or inf (a
        diverged run: saving it would rotate a good checkpoint out)."""
        leaves = [x for x in jax.tree_util.tree_leaves(state) if jnp.issubdtype(jnp.result_type(x), jnp.floating)]
        if not _all_finite(leaves):
            raise TrainCheckpointError(f"the training state at step {step} holds NaN or inf (the run diverged?): not "
                                       f"saved; the older checkpoints in {self.directory} are kept")
        quiet, absl_log = HideNoSpace(), logging.getLogger("absl")
        absl_log.addFilter(quiet)
        try:
            self.manager.save(step, args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), data=ocp.args.JsonSave(data_state),
                meta=ocp.args.JsonSave(meta)), force=True)
            self.manager.wait_until_finished()
        except Exception as e:
            if no_space(e):
                raise TrainCheckpointError(f"no space left on device while saving step {step} (in {self.directory})") from None
            raise
        finally:
            absl_log.removeFilter(quiet)

    def meta(self, step: int) -> dict:
        """The run config and the rest of a step's ``meta``, without its arrays."""
        return self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]

    def restore(self, step: int, like_state: Any) -> tuple[Any, dict, dict]:
        """Restore into the structure, dtypes and shardings of ``like_state``."""
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, like_state)
        out = self.manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract), data=ocp.args.JsonRestore(), meta=ocp.args.JsonRestore()))
        return out["state"], out["data"], out["meta"]

    def _set_aside(self, step: int, error: Exception) -> None:
        bad = self.directory / str(step)
        aside, n = self.directory / f"{step}.unreadable", 1
        while aside.exists():
            n += 1
            aside = self.directory / f"{step}.unreadable.{n}"
        reason = str(error).strip().splitlines()[0][:200] if str(error).strip() else type(error).__name__
        log.warning("training checkpoint %s is unreadable (%s): moved to %s; resuming from an older one",
                    bad, reason, aside.name)
        if bad.exists() and hosts.is_primary():
            bad.rename(aside)
        hosts.barrier(f"set aside {bad}")
        self.manager.reload()

    def newest_meta(self) -> tuple[int, dict] | None:
        """(step, meta) of the newest step whose meta reads; unreadable steps are set aside."""
        steps = sorted(self.manager.all_steps(), reverse=True)
        for step in steps:
            try:
                return step, self.meta(step)
            except Exception as e:  # Orbax raises many types for missing or truncated files
                self._set_aside(step, e)
        if steps:
            raise self._none_readable(steps)
        return None

    def restore_newest(self, like_state: Any, config: TrainConfig | None = None) -> tuple[int, Any, dict, dict] | None:
        """(step, state, data, meta) of the newest readable step; None when there is none at all.
        A step whose files are damaged is set aside. One that does not fit ``like_state`` is told
        apart by its stored config: where ``config`` (this run's) differs from it in a field that
        shapes the training state, the command changed and :class:`TrainCheckpointError` lists
        the fields (nothing is moved); where they agree, its files are damaged (e.g. Orbax's tree
        metadata gone) and it is set aside. Raises too when there are steps and none reads."""
        steps = sorted(self.manager.all_steps(), reverse=True)
        for step in steps:
            try:
                restored, e = (step, *self.restore(step, like_state)), None
            except Exception as error:  # Orbax raises many types for missing or truncated files
                restored, e = None, error
            # Each process reads its own shards: one that fails fails the step on all (they then
            # set it aside together, meeting at the same barrier).
            if hosts.all_agree(e is None):
                return restored
            if e is None:
                e = TrainCheckpointError(f"another process could not read step {step}")
            if config is None:
                changed = None if _damaged(e) else ["the training state"]
            else:  # by the stored config: without Orbax's tree metadata a changed tree reads as a missing file
                changed = self._state_changes(step, config)
            if changed:
                reason = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
                raise TrainCheckpointError(
                    f"training checkpoint {self.directory / str(step)} does not restore into this run's training "
                    f"state ({type(e).__name__}: {reason}): this command changed {'; '.join(changed)}; rerun with "
                    "the original command or use another --workdir") from None
            self._set_aside(step, e)
        if steps:
            raise self._none_readable(steps)
        return None

    def _state_changes(self, step: int, config: TrainConfig) -> list[str] | None:
        """The differences between step ``step``'s stored config and ``config`` in the fields that
        shape the training state; None (damaged) when they agree or the stored config is unreadable."""
        try:
            stored = self.meta(step).get("config")
        except Exception:  # the meta is damaged too
            return None
        if not isinstance(stored, dict):
            return None
        changed = [d for d in config_differences(stored, config) if d.split(":")[0] in STATE_FIELDS]
        return changed or None

    def _none_readable(self, steps: list[int]) -> TrainCheckpointError:
        return TrainCheckpointError(f"no training checkpoint in {self.directory} can be read (steps "
                                    f"{', '.join(map(str, steps))} were set aside as N.unreadable); "
                                    "rerun to start from step 0")

    def close(self) -> None:
        self.manager.close()
