"""A training run in named phases: :func:`setup`, :func:`restore`, :func:`evaluate_initial`,
:func:`train_loop`, :func:`evaluate_final`, :func:`export`; :func:`run` does them in order.

Everything is written under the workdir: ``config.json``, ``checkpoints/`` (Orbax, resumable),
``metrics.jsonl``, ``tb/``, ``init_eval.json``, ``predictions.png``, ``export/`` (an inference
checkpoint) and ``summary.json``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import shutil
import signal
import sys
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np
import optax
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from ssd_jax.checkpoint import save_checkpoint
from ssd_jax.configs import SSDConfig
from ssd_jax.model import SSDModel
from ssd_jax.params import split_params
from ssd_jax.runtime import hosts
from ssd_jax.training.optim import current_lrs, make_optimizer
from ssd_jax.training.step import make_train_step
from ssd_jax.variants import INTERPOLATED

from .build import build_datasets, build_model, param_shardings
from .checkpointing import TrainCheckpointError, TrainCheckpoints
from .config import TrainConfig, config_differences, to_dict
from .data.loader import training_iterator
from .evaluate import SCORE_KEYS, evaluate, evaluate_modes, save_predictions_png
from .metrics_log import MetricsLog

log = logging.getLogger("train")


@dataclasses.dataclass
class Session:
    """One run's configuration, models, device placement, data and mutable training state."""

    cfg: TrainConfig
    workdir: Path
    ssd_config: SSDConfig
    model: SSDModel  # the training model (``remat`` as configured)
    eval_model: SSDModel
    tx: optax.GradientTransformation
    frozen: dict  # {vae_encoder, text_embedding} (+ an early variant's vae_decoder), on the mesh
    data_sharding: NamedSharding
    ckpts: TrainCheckpoints
    iterator: Any  # grain's DatasetIterator: next() -> a local batch; get_state/set_state
    eval_set: Any
    local_batch: int
    trainable: dict  # {unet, conditional_decoder} (an early variant's: ssd_jax.variants.trained_groups)
    opt_state: Any
    rng: jax.Array
    step: int = 0  # optimizer steps done
    start_step: int = 0  # where this process started

    def full_params(self) -> dict:
        return {**self.frozen, **self.trainable}

    def eval_params(self) -> dict:
        """The params the held-out evaluation runs with: in several processes, a copy on this one's
        first device (each process evaluates alone; process 0 writes the files)."""
        if jax.process_count() == 1:
            return self.full_params()
        return jax.device_put(hosts.host_copy(self.full_params()), jax.local_devices()[0])

    def train_state(self) -> dict:
        return {"trainable": self.trainable, "opt_state": self.opt_state,
                "step": replicated(np.int32(self.step), self.data_sharding), "rng": self.rng}


def replicated(value: np.ndarray, sharding: NamedSharding) -> jax.Array:
    """``value`` (the same on every process) on every device of ``sharding``'s mesh, as Orbax saves it."""
    full = NamedSharding(sharding.mesh, P())
    return jax.make_array_from_callback(np.shape(value), full, lambda index: np.asarray(value)[index])


def setup(cfg: TrainConfig, workdir: Path) -> Session:
    """Devices and mesh, the initial model, the optimizer, the data iterator. Writes nothing of the
    run's own yet (``config.json`` is written by :func:`record_config` once the restore has passed)."""
    n_dev = jax.device_count()
    mesh = jax.make_mesh((n_dev,), ("data",), axis_types=(jax.sharding.AxisType.Auto,))
    log.info("devices: %d x %s; effective batch %d = %d micro x %d accumulation x %d devices",
             n_dev, jax.devices()[0].platform, cfg.effective_batch, cfg.micro_batch, cfg.accumulation, n_dev)
    ckpts = TrainCheckpoints(workdir / "checkpoints", cfg.keep)
    newest = ckpts.newest_meta()
    if newest is not None and "condition_mask" not in newest[1].get("config", {}):
        # Runs started before the 3-channel condition trained the mask variant: resume them as such.
        log.info("the run in %s predates the 3-channel condition: resuming it with condition_mask=true", workdir)
        cfg = dataclasses.replace(cfg, condition_mask=True)
    stored_variant = newest[1].get("config", {}).get("variant", "late_fusion") if newest is not None else cfg.variant
    if stored_variant != cfg.variant:  # frozen_vae_sparse and _interpolated even have the same trees
        raise TrainCheckpointError(f"the run in {workdir} trains the {stored_variant} variant, not {cfg.variant}: "
                                   "use another --workdir for another variant")
    datasets, weights, eval_set = build_datasets(cfg, workdir)  # first: a wrong data path costs no model load
    params, ssd_config = build_model(cfg)
    trainable, frozen = split_params(params, ssd_config.variant)
    trainable = jax.device_put(trainable, param_shardings(trainable, mesh, cfg.shard_params))
    frozen = jax.device_put(frozen, param_shardings(frozen, mesh, cfg.shard_params))
    tx = make_optimizer(cfg)
    opt_state = jax.jit(tx.init)(trainable)
    # Commit every optimizer leaf to the mesh (replicated unless XLA sharded it like its param),
    # so the step's outputs have the same shardings as its inputs: one compilation, not two.
    replicated_sharding = NamedSharding(mesh, P())
    opt_state = jax.device_put(opt_state, jax.tree_util.tree_map(
        lambda x: x.sharding if isinstance(x.sharding, NamedSharding) else replicated_sharding, opt_state))
    local_batch = cfg.micro_batch * jax.local_device_count()  # this process's rows of each global batch
    it = training_iterator(datasets, weights, local_batch, cfg.seed, (cfg.density_min, cfg.density_max), cfg.hflip,
                           cfg.skip_corrupt, cfg.num_workers, interpolate=cfg.variant in INTERPOLATED,
                           share=(jax.process_index(), jax.process_count()))
    return Session(cfg, workdir, ssd_config, SSDModel(ssd_config, cfg.dtype, remat=cfg.remat),
                   SSDModel(ssd_config, cfg.dtype), tx, frozen, NamedSharding(mesh, P("data")), ckpts, it, eval_set,
                   local_batch, trainable, opt_state, replicated(np.asarray(jax.random.PRNGKey(cfg.seed)), replicated_sharding))


def restore(s: Session) -> int:
    """Resume from the latest training checkpoint, if any (its params, optimizer, RNG and data
    position). Returns the step to start from."""
    newest = s.ckpts.restore_newest(s.train_state(), s.cfg)
    if newest is not None:
        latest, state, data_state, meta = newest
        s.iterator.set_state(data_state)
        s.trainable, s.opt_state, s.rng = state["trainable"], state["opt_state"], state["rng"]
        s.step = int(state["step"])
        changed = config_differences(meta.get("config", {}), s.cfg)
        if changed:
            log.warning("resuming with a config that differs from the checkpoint's: %s", "; ".join(changed))
        saved_batch = _saved_global_batch(meta)
        if saved_batch is not None and saved_batch != s.cfg.effective_batch and hosts.is_primary():
            log.warning("the run was saved with a global batch of %d samples and resumes with %d (micro_batch x "
                        "accumulation x %d devices): set micro_batch or accumulation to keep it", saved_batch,
                        s.cfg.effective_batch, jax.device_count())
        if hosts.is_primary():
            print(f"resuming from step {s.step} ({s.ckpts.directory / str(latest)})", flush=True)
    s.start_step = s.step
    return s.step


def _saved_global_batch(meta: dict) -> int | None:
    """The global batch a checkpoint was trained with (None for one saved before it was recorded)."""
    config, devices = meta.get("config", {}), meta.get("devices")
    try:
        return int(config["micro_batch"]) * int(config["accumulation"]) * int(devices)
    except (KeyError, TypeError, ValueError):
        return None


def record_config(s: Session) -> None:
    """``config.json`` and the workdir's mark, once every check of the run has passed."""
    if hosts.is_primary():
        _write_atomic(s.workdir / "config.json", json.dumps(to_dict(s.cfg), indent=2))
        if not (s.workdir / MARK).exists():  # a folder taken with --force
            (s.workdir / MARK).write_text(MARK_TEXT)
    hosts.barrier(f"config {s.workdir}")


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_text(text)
    os.replace(tmp, path)


def read_record(path: Path, what: str) -> dict | None:
    """A JSON object this run wrote (``init_eval.json``, ``summary.json``); None, with a warning
    naming it, when it is missing, truncated or not an object (it is then redone or left out)."""
    if not path.is_file():
        return None
    try:
        raw = json.loads(path.read_text())
    except (ValueError, RecursionError, OSError) as e:
        log.warning("%s %s is unreadable (%s): %s", what, path, str(e).splitlines()[0][:120] if str(e) else type(e).__name__,
                    "it is redone" if what == "the summary" else "left out")
        return None
    if not isinstance(raw, dict):
        log.warning("%s %s holds a JSON %s, not an object: left out", what, path, type(raw).__name__)
        return None
    return raw


def _scores(ev: dict) -> dict:
    return {k: v for k, v in ev.items() if k != "examples"}


def evaluate_initial(s: Session) -> dict:
    """Held-out scores of the initial model (with and without the condition, one pass), kept in
    ``init_eval.json``; a resumed run reads them back. Returns the summary's entries."""
    cfg, path = s.cfg, s.workdir / "init_eval.json"
    if s.start_step > 0:
        prev = read_record(path, "the initial model's scores") or {}
        return {k: v for k, v in prev.items() if k.startswith("init") and isinstance(v, dict)}
    t0 = time.perf_counter()
    ev = evaluate_modes(s.eval_model, s.eval_params(), s.eval_set, cfg.synthetic_eval_scenes, examples=0)
    entries = {"start_step": 0, "init": ev.get("condition", {}), "init_zero_condition": _zero_scores(ev)}
    if hosts.is_primary():
        _write_atomic(path, json.dumps(entries))
    log.info("evaluated the initial model (%.0f s)", time.perf_counter() - t0)
    return {k: v for k, v in entries.items() if k.startswith("init")}


def _zero_scores(ev: dict) -> dict:
    """The zero-condition scores as the summary keeps them: MAE/RMSE and the interpolation's."""
    return {k: v for k, v in ev.get("zero_condition", {}).items() if k in SCORE_KEYS}


class Stopped(Exception):
    """SIGTERM or SIGINT during training: a checkpoint of the step reached was saved."""

    def __init__(self, step: int, signum: int):
        super().__init__(f"stopped at step {step}; rerun the same command to resume")
        self.step, self.signum = step, signum


class _StopRequests:
    """While active, a first SIGTERM or SIGINT only sets a flag: the loop stops at the next step
    boundary and saves it. A SIGINT after that ends the process at once."""

    def __init__(self):
        self.signum: int | None = None
        self._before: dict = {}

    def __enter__(self):
        for sig in (signal.SIGTERM, signal.SIGINT):
            self._before[sig] = signal.signal(sig, self._request)
        return self

    def _request(self, signum, frame):
        if self.signum is None:
            self.signum = signum
            # A second Ctrl-C stops the process at once, by the signal's default action: a raised
            # KeyboardInterrupt would wait for the step or save under way, or be caught on its way up.
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            print(f"{signal.Signals(signum).name}: stopping at the end of this step, which is saved; Ctrl-C again "
                  "stops at once (the checkpoints saved before are kept)", file=sys.stderr, flush=True)

    def __exit__(self, *exc):
        for sig, handler in self._before.items():
            signal.signal(sig, handler)
        return False


def train_loop(s: Session) -> dict:
    """Optimizer steps from ``s.step`` to ``cfg.steps``: logs every ``log_every``, evaluates every
    ``eval_every``, saves a training checkpoint every ``save_every`` and at the end. On SIGTERM
    or SIGINT it saves the step reached and raises :class:`Stopped`."""
    from tqdm import tqdm

    cfg = s.cfg
    step_fn = jax.jit(make_train_step(s.model, s.tx), donate_argnums=(0, 1))
    primary = hosts.is_primary()  # the one process that logs
    metrics_log = MetricsLog(s.workdir, s.step) if primary else None
    bar = tqdm(total=cfg.steps, initial=s.step, disable=not (cfg.progress and primary), dynamic_ncols=True, desc="train")
    losses, first_loss, skipped_total = [], None, 0
    t0 = t_last = time.perf_counter()
    samples = 0
    saved = s.step
    meta = {"config": to_dict(cfg), "devices": jax.device_count()}
    with _StopRequests() as stop:
        try:
            for opt_step in range(s.step, cfg.steps):
                stopping = hosts.largest(stop.signum or 0)  # a signal to any process stops all at this boundary
                if stopping:
                    break
                for _ in range(cfg.accumulation):
                    local = next(s.iterator)
                    skipped_total += int(np.sum(local.pop("skipped")))
                    batch = {k: jax.make_array_from_process_local_data(s.data_sharding, v) for k, v in local.items()}
                    s.trainable, s.opt_state, m = step_fn(s.trainable, s.opt_state, s.frozen, batch)
                    samples += s.local_batch * jax.process_count()
                loss = float(m["loss"])
                first_loss = loss if first_loss is None else first_loss
                losses.append(loss)
                s.step = done = opt_step + 1
                if done % cfg.log_every == 0 or done == cfg.steps:
                    now = time.perf_counter()
                    rate = samples / (now - t_last)
                    t_last, samples = now, 0
                    values = {"loss": loss, "grad_norm": float(m["grad_norm"]), "samples_per_s": rate,
                              **current_lrs(cfg, opt_step), "skipped_samples": hosts.total(skipped_total)}
                    if metrics_log is not None:
                        metrics_log.write(done, values)
                    lr = values.get("lr_decoder", values["lr_unet"])
                    bar.set_postfix(loss=f"{loss:.4f}", lr=f"{lr:.2e}", sps=f"{rate:.1f}")
                bar.update(1)
                if cfg.eval_every and done % cfg.eval_every == 0 and done != cfg.steps:
                    ev = evaluate(s.eval_model, s.eval_params(), s.eval_set, cfg.synthetic_eval_scenes)
                    if metrics_log is not None:
                        metrics_log.write(done, {f"eval_{k}": v for k, v in _scores(ev).items()})
                if done % cfg.save_every == 0 or done == cfg.steps:
                    s.ckpts.save(done, s.train_state(), s.iterator.get_state(), meta)
                    saved = done
            else:
                stopping = hosts.largest(stop.signum or 0)  # a signal during the last step
            if stopping:
                if s.step != saved:
                    s.ckpts.save(s.step, s.train_state(), s.iterator.get_state(), meta)
                raise Stopped(s.step, stopping)
        finally:
            bar.close()
            s.ckpts.close()
            if metrics_log is not None:
                metrics_log.close()
    log.info("trained %d steps (%.0f s)", cfg.steps - s.start_step, time.perf_counter() - t0)
    return {"loss_first": first_loss, "loss_last_10": float(np.mean(losses[-10:])) if losses else None,
            "skipped_samples": hosts.total(skipped_total)}


def evaluate_final(s: Session) -> dict:
    """Held-out scores of the trained model with and without the condition (one pass), with the
    conditioned model's MAE per scene (``maes``), and ``predictions.png`` of its first held-out scenes."""
    t0 = time.perf_counter()
    ev = evaluate_modes(s.eval_model, s.eval_params(), s.eval_set, s.cfg.synthetic_eval_scenes)
    if ev.get("examples") and hosts.is_primary():
        save_predictions_png(s.workdir / "predictions.png", ev["examples"])
    log.info("evaluated the trained model (%.0f s)", time.perf_counter() - t0)
    final = {**ev["condition"], "maes": ev["maes"]["condition"]} if ev else {}
    return {"final": final, "final_zero_condition": _zero_scores(ev)}


def export(s: Session) -> Path:
    """The trained model as an inference checkpoint, ``workdir/export``. A model trained on the
    synthetic scenes records their longer side as its processing resolution (the tools' default for
    it); one trained on Hypersim and Virtual KITTI records none, so the tools use Marigold's 768."""
    path = s.workdir / "export"
    params = hosts.host_copy(s.full_params())  # a sharded param gathered from every process
    save_checkpoint(path, params, s.ssd_config, overwrite=True, processing_resolution=trained_resolution(s.cfg))
    return path


def trained_resolution(cfg: TrainConfig) -> int | None:
    """The processing resolution an export records: the synthetic scenes' longer side, or None."""
    return max(cfg.synthetic_size) if cfg.data == "synthetic" else None


# What a run writes in its workdir (and the hidden staging copy of ``export/``), and its mark.
OUTPUTS = ("config.json", "checkpoints", "synthetic", "metrics.jsonl", "tb", "init_eval.json", "predictions.png",
           "export", "summary.json")
LEGACY_OUTPUTS = ("init_examples.npz",)  # what earlier versions wrote there too
MARK = ".ssd-jax-train-run"
MARK_TEXT = "a train.run workdir: rerun the same command to resume\n"


class WorkdirError(ValueError):
    """A ``--workdir`` that train.run may not write into; the message names it."""


def _legacy_run(workdir: Path, entries: list[str]) -> bool:
    """A train.run workdir from before the mark: nothing but train.run's outputs, and a
    ``config.json`` that is a train.run config (its keys are TrainConfig's fields)."""
    known = {*OUTPUTS, *LEGACY_OUTPUTS, ".export.ssd-jax-partial"}
    if not {"config.json", "checkpoints"} <= set(entries) or not set(entries) <= known:
        return False
    try:
        raw = json.loads((workdir / "config.json").read_text())
    except (ValueError, RecursionError, OSError):
        return False
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    return isinstance(raw, dict) and {"name", "model", "steps"} <= set(raw) and set(raw) <= fields


def claim_workdir(workdir: Path, force: bool = False) -> bool:
    """Check that ``workdir`` may be this run's: new or empty, marked by train.run, a train.run
    workdir from before the mark, or ``force``. Otherwise it holds files another tool or the user
    wrote and :class:`WorkdirError` says so. Writes nothing (:func:`run` marks a new or empty one,
    :func:`record_config` one taken with ``force``). Returns whether the folder was new or empty."""
    if workdir.exists() and not workdir.is_dir():
        raise WorkdirError(f"--workdir {workdir} is a file, not a folder")
    try:
        entries = sorted(p.name for p in workdir.iterdir()) if workdir.is_dir() else []
    except OSError as e:
        raise WorkdirError(f"--workdir {workdir} cannot be read ({e.strerror or e})") from None
    ours = MARK in entries or _legacy_run(workdir, entries)
    if entries and not ours and not force:
        foreign = [e for e in entries if e not in (*OUTPUTS, *LEGACY_OUTPUTS)] or entries
        raise WorkdirError(
            f"--workdir {workdir} holds files train.run did not write ({', '.join(foreign[:3])}"
            f"{', ...' if len(foreign) > 3 else ''}); use another folder, or pass --force to write there "
            f"(train.run writes only {', '.join(OUTPUTS)}; other files stay)")
    return not entries


def _remove_new_workdir(workdir: Path, existed: bool) -> None:
    """A run refused before it trained, in a folder that was new or empty: leave it as it was.
    Process 0 alone, and no barrier: on an error path the others may be anywhere (they stop when
    they learn that this process stopped)."""
    if hosts.is_primary() and workdir.is_dir():
        for entry in workdir.iterdir():
            shutil.rmtree(entry) if entry.is_dir() and not entry.is_symlink() else entry.unlink()
        if not existed:
            workdir.rmdir()


def run(cfg: TrainConfig, workdir: Path, redo_final: bool = False, force: bool = False) -> dict:
    """All phases; returns (and writes to ``summary.json``) the run's summary. A finished run
    (its last step, ``summary.json`` and ``export/`` there) is not evaluated or exported again
    unless ``redo_final``. ``force``: write into a workdir that holds a user's files. One run at a
    time per workdir (a lock beside it, :mod:`ssd_jax.runtime.locks`)."""
    from ssd_jax.runtime import locks

    workdir = workdir.resolve()
    lock = locks.exclusive(workdir, "train.run") if hosts.is_primary() else contextlib.nullcontext()
    with lock:  # first: a run still setting up has not marked its workdir yet
        existed = workdir.exists()
        fresh = hosts.from_primary(claim_workdir(workdir, force))  # process 0's answer: it decides, and cleans up
        if fresh and hosts.is_primary():  # new or empty: this run's from now on (a kill in setup leaves it resumable)
            workdir.mkdir(parents=True, exist_ok=True)
            (workdir / MARK).write_text(MARK_TEXT)
        hosts.barrier(f"claim {workdir}")
        try:
            s = setup(cfg, workdir)
            start = restore(s)
            record_config(s)
        except BaseException:
            if fresh:
                _remove_new_workdir(workdir, existed)
            raise
        return _run_phases(s, start, redo_final)


def _run_phases(s: Session, start: int, redo_final: bool) -> dict:
    workdir = s.workdir
    done = read_record(workdir / "summary.json", "the summary") if start >= s.cfg.steps else None
    if done is not None and (workdir / "export").is_dir() and not redo_final:
        if hosts.is_primary():
            print(f"the run in {workdir} is finished (step {start} of {s.cfg.steps}): nothing to do "
                  "(--redo-final evaluates and exports it again)", flush=True)
        s.ckpts.close()
        return done
    summary: dict = {"start_step": start}
    summary.update(evaluate_initial(s))
    summary.update(train_loop(s))
    summary.update(evaluate_final(s))
    summary.update({"steps": s.cfg.steps, "export": str(export(s)), "processing_resolution": trained_resolution(s.cfg),
                    "eval_scenes": min(s.cfg.synthetic_eval_scenes, len(s.eval_set)) if s.eval_set is not None else 0})
    if hosts.is_primary():
        _write_atomic(workdir / "summary.json", json.dumps(summary, indent=2))
    hosts.barrier(f"summary {workdir}")
    return summary
