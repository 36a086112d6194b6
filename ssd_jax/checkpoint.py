"""The inference checkpoint: one Orbax checkpoint holding params, configs, the empty-prompt
embedding and the scheduler constants.

Layout (an Orbax composite checkpoint directory):
- ``params``: the inference params tree (:mod:`ssd_jax.params`) of the config's variant
  (:mod:`ssd_jax.variants`; a config without one is late fusion), float32;
- ``meta`` (JSON): ``{"format": "ssd-jax", "version": 2, "config": SSDConfig.to_dict(),
  "decoder_is_vae": bool}``, and ``"processing_resolution": int`` (1..8192) where the checkpoint
  records the longer side it was trained at. ``decoder_is_vae``: D_C's decoder is the VAE's own (a
  fresh conversion), so the plain VAE decoder can be run from it (the E2E + LS baseline).

Version 1 checkpoints (written before the 3-channel condition) load as the mask variant.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Mapping
from glob import escape as glob_escape
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from .configs import ConfigError, SSDConfig
from .models.conditional_decoder import has_condition_mask
from .params import inference_param_shapes, missing_groups
from .runtime import hosts
from .runtime.folders import publish_folder, recover, staging_path
from .runtime.reading import read_json_object
from .variants import LATE_FUSION, groups

FORMAT, VERSION = "ssd-jax", 2
READABLE_VERSIONS = (1, 2)


class CheckpointError(ValueError):
    """A path is not an ssd-jax checkpoint, or is incomplete."""


def save_checkpoint(path: str | Path, params: Mapping, config: SSDConfig, overwrite: bool = False,
                    decoder_is_vae: bool = False, processing_resolution: int | None = None) -> Path:
    """Write an inference checkpoint. Refuses to replace an existing path unless ``overwrite``.
    ``decoder_is_vae``: D_C was initialised from the VAE and not trained (see the module docstring).
    ``processing_resolution``: the longer side the model was trained at, recorded for the tools'
    default (:func:`recorded_resolution`); None records none (they then use Marigold's 768).

    Orbax writes to a temporary directory and renames it when complete, so an interrupted save
    never leaves a checkpoint that loads. Replacing one builds the new copy beside it and then
    replaces only the entries the save writes (``ssd_jax.runtime.folders``): other files stay, and
    the old copy is whole until the new one is in place.
    """
    import orbax.checkpoint as ocp

    path = Path(path).resolve()
    missing = missing_groups(params, config.variant)
    if missing:
        raise CheckpointError(f"params lack the {config.variant} model's group(s) {missing}")
    primary = hosts.is_primary()  # on several hosts, one renames and deletes
    if primary:
        recover(path)
        if staging_path(path).exists():  # a killed save's; removed before any process writes there
            shutil.rmtree(staging_path(path))
    hosts.barrier(f"recover {path}")
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True (CLI: --force) to replace it")
    target = staging_path(path) if path.exists() else path  # the old copy stays whole until the new one is
    tree = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float32), {g: params[g] for g in groups(config.variant)})
    bad = [jax.tree_util.keystr(k) for k, a in jax.tree_util.tree_leaves_with_path(tree) if not np.all(np.isfinite(a))]
    if bad:  # e.g. a diverged fine-tune: refused before anything is written
        raise CheckpointError(f"{len(bad)} param array(s) hold NaN or inf, e.g. {bad[0]}: nothing written to {path}")
    if config.variant == LATE_FUSION and has_condition_mask(params["conditional_decoder"]) != config.condition_mask:
        raise CheckpointError(f"the conditional decoder's params do not match condition_mask={config.condition_mask}")
    meta = {"format": FORMAT, "version": VERSION, "config": config.to_dict(), "decoder_is_vae": bool(decoder_is_vae)}
    if processing_resolution is not None:
        meta["processing_resolution"] = _valid_resolution(processing_resolution, "processing_resolution")
    try:
        with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckpt:
            ckpt.save(target, args=ocp.args.Composite(params=ocp.args.StandardSave(tree), meta=ocp.args.JsonSave(meta)))
    except BaseException:  # a full disk, an unwritable folder, a signal: no partial copy is left
        if primary:
            _remove_partial(target)
        raise
    if target != path and primary:
        publish_folder(target, path)  # replaces only what the save wrote; a user's other files stay
    hosts.barrier(f"publish {path}")
    return path


def _remove_partial(target: Path) -> None:
    """What a failed save left: Orbax's temporary folder(s) of ``target``, and ``target`` itself
    (a new path or the staging copy, never an old checkpoint: that one is replaced only after)."""
    for _ in range(50):  # Orbax's writer threads may still be creating files for a moment
        leftovers = [*target.parent.glob(f"{glob_escape(target.name)}.orbax-checkpoint-tmp*"),
                     *([target] if target.exists() else [])]
        if not leftovers:
            return
        for folder in leftovers:
            shutil.rmtree(folder, ignore_errors=True)
        time.sleep(0.1)


def read_meta(path: str | Path) -> dict:
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist")
    meta_file = path / "meta" / "metadata"
    if not path.is_dir() or not (path / "params").is_dir() or not meta_file.is_file():
        hint = ""
        if path.is_dir() and (path / "unet").is_dir():
            hint = " (it looks like a diffusers folder: convert it first with `python -m convert --src DIR --out CKPT`)"
        elif path.is_dir() and (path / "export" / "meta" / "metadata").is_file():
            hint = f" (it looks like a train.run workdir: its inference checkpoint is {path / 'export'})"
        raise CheckpointError(f"{path} is not an ssd-jax checkpoint{hint}")
    meta = read_json_object(meta_file, CheckpointError, "checkpoint meta")
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path} is a checkpoint of format {meta.get('format')!r}, not {FORMAT!r}")
    if meta.get("version") not in READABLE_VERSIONS:
        raise CheckpointError(f"{path} has checkpoint version {meta.get('version')}, this ssd-jax reads "
                              f"{', '.join(map(str, READABLE_VERSIONS))}")
    if not isinstance(meta.get("config"), dict):
        raise CheckpointError(f"{meta_file}: 'config' is not an object")
    if "decoder_is_vae" in meta and not isinstance(meta["decoder_is_vae"], bool):
        raise CheckpointError(f"{meta_file}: decoder_is_vae must be true or false, got {meta['decoder_is_vae']!r}")
    if meta["version"] == 1:
        meta["config"] = {**meta["config"], "condition_mask": True}
    return meta


def decoder_is_vae(path: str | Path, params: Mapping) -> bool:
    """Whether the checkpoint's D_C decoder is the VAE decoder itself (a fresh conversion)."""
    return plain_decoder(read_meta(path), params)


def plain_decoder(meta: Mapping, params: Mapping) -> bool:
    """:func:`decoder_is_vae` from a checkpoint's meta (:func:`read_meta`) and params. A version-1
    checkpoint does not say: it counts as one when all its fusion convs are zero."""
    if "decoder_is_vae" in meta:
        return bool(meta["decoder_is_vae"])
    dc = params["conditional_decoder"]
    return not any(np.any(np.asarray(v["kernel"])) or np.any(np.asarray(v["bias"]))
                   for k, v in dc.items() if k.startswith("fusion."))


class Checkpoint(NamedTuple):
    """An inference checkpoint as read: params (numpy float32), the config and the meta it came from."""

    params: dict
    config: SSDConfig
    meta: dict


def load_checkpoint(path: str | Path) -> tuple[dict, SSDConfig]:
    """``(params, config)``; params as numpy float32 arrays."""
    params, config, _ = read_checkpoint(path)
    return params, config


def _valid_resolution(value, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 < value <= MAX_RECORDED_RESOLUTION:
        raise CheckpointError(f"{what} must be an integer in 1..{MAX_RECORDED_RESOLUTION}, got {value!r}")
    return value


MAX_RECORDED_RESOLUTION = 8192


def recorded_resolution(meta: Mapping, path: str | Path = "") -> int | None:
    """The processing resolution (longer side, pixels) a checkpoint records it was trained at, or
    None (a converted checkpoint records none). A malformed value raises :class:`CheckpointError`."""
    if meta.get("processing_resolution") is None:
        return None
    return _valid_resolution(meta["processing_resolution"], f"checkpoint {path}: its meta's processing_resolution")


def read_checkpoint(path: str | Path) -> Checkpoint:
    """``(params, config, meta)``, the meta read once; params as numpy float32 arrays."""
    import orbax.checkpoint as ocp

    path = Path(path).resolve()
    meta = read_meta(path)
    try:
        config = SSDConfig.from_dict(meta["config"])
    except (ConfigError, KeyError, TypeError, AttributeError) as e:
        raise CheckpointError(f"checkpoint {path}: its meta holds no valid model config ({type(e).__name__}: {e})") from None
    shapes = inference_param_shapes(config)
    params = _restore_as(path, shapes)
    if params is not None:
        return Checkpoint(params, config, meta)
    # It does not restore as its meta describes: find out why, and say it.
    _check_stored_sizes(path, shapes)
    try:
        with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckpt:
            restored = ckpt.restore(path, args=ocp.args.Composite(params=ocp.args.StandardRestore()))
        params = restored["params"]
    except Exception as e:  # Orbax/TensorStore raise many types for a missing or truncated file
        reason = str(e).strip().splitlines()[0][:300] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"checkpoint {path} is unreadable: a file is missing or truncated ({reason})") from None
    missing = missing_groups(params, config.variant)
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks the {config.variant} model's param group(s) {missing}")
    if config.variant == LATE_FUSION and has_condition_mask(params["conditional_decoder"]) != config.condition_mask:
        raise CheckpointError(f"checkpoint {path}: its meta says condition_mask={config.condition_mask} but the "
                              "conditional decoder's conv_in does not match")
    mismatched = _shape_mismatches(params, inference_param_shapes(config))
    if mismatched:
        raise CheckpointError(f"checkpoint {path}: its params do not match the model its meta describes "
                              f"({len(mismatched)} difference(s), e.g. {'; '.join(mismatched[:3])})")
    return Checkpoint(dict(params), config, meta)  # it restores only without a target (an older Orbax layout)


def _restore_as(path: Path, shapes: Mapping) -> dict | None:
    """The params restored into exactly the tree and shapes of the model (so nothing larger than
    the model is ever allocated, and a mismatch is refused by Orbax before any array is read), as
    numpy float32 arrays; None when they do not restore so (the caller names the reason)."""
    import orbax.checkpoint as ocp

    try:
        device = jax.sharding.SingleDeviceSharding(jax.devices("cpu")[0])  # host memory, as numpy arrays are
    except RuntimeError:  # a process limited to accelerators (JAX_PLATFORMS)
        device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = jax.tree_util.tree_map(lambda s: jax.ShapeDtypeStruct(s.shape, np.float32, sharding=device), dict(shapes))
    try:
        with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckpt:
            restored = ckpt.restore(path, args=ocp.args.Composite(params=ocp.args.StandardRestore(target)))
    except Exception:  # a damaged file, another tree or other shapes
        return None
    # Copies: a CPU array's numpy view is read-only, and callers may edit or hand the arrays on (torch).
    return jax.tree_util.tree_map(lambda a: np.array(a, np.float32), dict(restored["params"]))


def _check_stored_sizes(path: Path, shapes: Mapping) -> None:
    """Refuse, before anything is restored, an array whose stored metadata claims more elements
    than the model's array of that name (or than the model's largest, for a name it lacks): a
    file of kilobytes may claim gigabytes. Other mismatches are named after the restore."""
    import logging

    import orbax.checkpoint as ocp
    from flax import traverse_util

    absl = logging.getLogger("absl")
    level = absl.level
    absl.setLevel(logging.ERROR)  # Orbax warns that a composite's item has no step metadata of its own
    try:
        with ocp.StandardCheckpointer() as ckpt:
            stored = ckpt.metadata(path / "params").item_metadata
        claimed = {"/".join(map(str, k)): tuple(v.shape) for k, v in traverse_util.flatten_dict(dict(stored)).items()
                   if hasattr(v, "shape")}
    except Exception:  # unreadable metadata: the restore below names the damage
        return
    finally:
        absl.setLevel(level)
    want = {"/".join(k): int(np.prod(v.shape)) for k, v in traverse_util.flatten_dict(dict(shapes)).items()}
    largest = max(want.values(), default=0)
    for key, shape in claimed.items():
        count = int(np.prod(shape, dtype=np.float64))
        if count > want.get(key, largest):
            raise CheckpointError(f"checkpoint {path}: array {key} claims shape {shape} ({count} elements), more than "
                                  f"the model its meta describes holds ({want.get(key, largest)}): not read")


def _shape_mismatches(params: Mapping, shapes: Mapping) -> list[str]:
    from flax import traverse_util

    have = {"/".join(k): tuple(np.shape(v)) for k, v in traverse_util.flatten_dict(dict(params)).items()}
    want = {"/".join(k): tuple(v.shape) for k, v in traverse_util.flatten_dict(dict(shapes)).items()}
    out = [f"{k}: missing" for k in sorted(set(want) - set(have))]
    out += [f"{k}: unexpected" for k in sorted(set(have) - set(want))]
    out += [f"{k}: {have[k]} in the file, {want[k]} in the model" for k in sorted(set(have) & set(want)) if have[k] != want[k]]
    return out
