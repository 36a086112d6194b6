"""Fine-tune Marigold-SSD.

    python -m train.run [--config demo|paper|paper_low_density] [--workdir DIR]
                        [--init CKPT] [--hypersim DIR] [--vkitti DIR] [key=value ...]

``demo`` (default): a tiny random-init model on built-in synthetic scenes, minutes on a CPU.
``paper``: from a converted checkpoint on Hypersim + Virtual KITTI 2 with the paper's recipe.
Everything is written under ``--workdir``: ``checkpoints/`` (Orbax, resumable: run the same
command again), ``metrics.jsonl``, ``tb/`` (TensorBoard), ``predictions.png``, ``export/``
(an inference checkpoint for ``python -m ssd_jax.infer``) and ``summary.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from ssd_jax import compile_cache, cpu_process
from ssd_jax.checkpoint import SSDConfig, load_checkpoint, save_checkpoint
from ssd_jax.cli_logging import setup_logging
from ssd_jax.conditional_decoder import conditional_decoder_from_vae, has_condition_mask, with_condition_mask
from ssd_jax.configs import config_from_dict
from ssd_jax.interpolation import barycentric_interpolate
from ssd_jax.metrics import mae_rmse
from ssd_jax.modeling import init_params
from ssd_jax.optim import current_lrs, make_optimizer
from ssd_jax.pipeline import SSDModel
from ssd_jax.training import make_train_step, split_params

from .checkpointing import TrainCheckpoints
from .config import PRESETS, TrainConfig, apply_overrides, to_dict
from .data.datasets import Hypersim, VirtualKITTI2
from .data.loader import sample_sparse, training_iterator
from .data.synthetic import write_hypersim_layout, write_vkitti_layout

log = logging.getLogger("train")

TINY_VAE = {"_class_name": "AutoencoderKL", "block_out_channels": [16, 32, 32], "layers_per_block": 1,
            "down_block_types": ["DownEncoderBlock2D"] * 3, "up_block_types": ["UpDecoderBlock2D"] * 3,
            "latent_channels": 4, "norm_num_groups": 8}
TINY_UNET = {"_class_name": "UNet2DConditionModel", "attention_head_dim": [2, 4, 4], "block_out_channels": [32, 64, 64],
             "cross_attention_dim": 32, "layers_per_block": 1, "in_channels": 8, "out_channels": 4, "norm_num_groups": 8,
             "down_block_types": ["CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"],
             "up_block_types": ["UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"], "use_linear_projection": True}


# ------------------------------------------------------------------------------------------
# Model, data, devices


def build_model(cfg: TrainConfig) -> tuple[dict, SSDConfig]:
    """Initial inference params and config: tiny random init, or a converted checkpoint. D_C takes
    ``cfg.condition_mask``'s condition: a checkpoint of the other variant is converted exactly
    (a zero mask channel added, or an untrained one dropped)."""
    if cfg.model == "tiny":
        vae_cfg, unet_cfg = config_from_dict(TINY_VAE), config_from_dict(TINY_UNET)
        k1, k2, k3 = jax.random.split(jax.random.PRNGKey(cfg.seed), 3)
        vae = jax.tree_util.tree_map(np.asarray, init_params(vae_cfg, k1))
        unet = jax.tree_util.tree_map(np.asarray, init_params(unet_cfg, k2))
        emb = np.asarray(jax.random.normal(k3, (77, 32)), np.float32)
        params = {"vae_encoder": {"encoder": vae["encoder"], "quant_conv": vae["quant_conv"]}, "unet": unet,
                  "conditional_decoder": conditional_decoder_from_vae(vae, vae_cfg, cfg.condition_mask),
                  "text_embedding": emb}
        return params, SSDConfig(vae_cfg, unet_cfg, condition_mask=cfg.condition_mask)
    if not cfg.init:
        raise SystemExit("error: this preset starts from a converted checkpoint: pass --init CKPT "
                         "(python -m convert --src MARIGOLD_E2E_DIR --out CKPT)")
    params, config = load_checkpoint(cfg.init)
    if has_condition_mask(params["conditional_decoder"]) != cfg.condition_mask:
        try:
            params["conditional_decoder"] = with_condition_mask(params["conditional_decoder"], cfg.condition_mask)
        except ValueError as e:
            raise SystemExit(f"error: --init {cfg.init}: {e}") from None
        log.info("D_C of %s converted to the %s condition", cfg.init, "4-channel" if cfg.condition_mask else "3-channel")
    return params, dataclasses.replace(config, condition_mask=cfg.condition_mask)


def build_datasets(cfg: TrainConfig, workdir: Path):
    """(train datasets, weights, eval dataset or None)."""
    if cfg.data == "synthetic":
        root = Path(cfg.synthetic_dir) if cfg.synthetic_dir else workdir / "synthetic"
        h, w = cfg.synthetic_size
        if not (root / "hypersim" / "train" / "filename_meta_train.csv").is_file():
            log.info("writing %d synthetic training scenes to %s", cfg.synthetic_train_scenes, root)
            n_street = max(1, cfg.synthetic_train_scenes // 10)
            write_hypersim_layout(root / "hypersim", "train", cfg.synthetic_train_scenes - n_street, h, w, cfg.seed)
            write_hypersim_layout(root / "hypersim", "val", cfg.synthetic_eval_scenes, h, w, cfg.seed)
            write_vkitti_layout(root / "vkitti", n_street, h, w, cfg.seed)
        train = [Hypersim(root / "hypersim", "train", size=None),
                 VirtualKITTI2(root / "vkitti", crop=False, variations=cfg.vkitti_variations, cameras=cfg.vkitti_cameras)]
        return train, [cfg.hypersim_fraction, 1 - cfg.hypersim_fraction], Hypersim(root / "hypersim", "val", size=None)
    if cfg.data == "hypersim_vkitti":
        if not cfg.hypersim or not cfg.vkitti:
            raise SystemExit("error: the paper preset needs --hypersim DIR and --vkitti DIR")
        hs = Hypersim(cfg.hypersim, "train", filenames=cfg.hypersim_list or None)
        val = Hypersim(cfg.hypersim, "val") if (Path(cfg.hypersim) / "val" / "filename_meta_val.csv").is_file() else None
        vk = VirtualKITTI2(cfg.vkitti, variations=cfg.vkitti_variations, cameras=cfg.vkitti_cameras)
        return [hs, vk], [cfg.hypersim_fraction, 1 - cfg.hypersim_fraction], val
    raise SystemExit(f"error: unknown data {cfg.data!r} (synthetic or hypersim_vkitti)")


def param_shardings(tree, mesh, shard: bool):
    """Replicated, or (``shard``) each large param split over the data axis along its largest
    dimension divisible by the number of devices."""
    n = mesh.devices.size

    def spec(x):
        if shard and n > 1 and np.size(x) >= 2 ** 14:
            dims = sorted(range(np.ndim(x)), key=lambda d: -np.shape(x)[d])
            for d in dims:
                if np.shape(x)[d] % n == 0:
                    return NamedSharding(mesh, P(*([None] * d + ["data"])))
        return NamedSharding(mesh, P())

    return jax.tree_util.tree_map(spec, tree)


# ------------------------------------------------------------------------------------------
# Evaluation on held-out scenes


_PREDICT_CACHE: dict = {}


def _jitted_predict(model: SSDModel):
    """One compiled ``model.predict`` per model (evaluation runs several times per run)."""
    if id(model) not in _PREDICT_CACHE:
        _PREDICT_CACHE[id(model)] = (model, jax.jit(model.predict))
    return _PREDICT_CACHE[id(model)][1]


def evaluate(model: SSDModel, params, dataset, n: int, density: float = 0.01, seed: int = 1234,
             zero_condition: bool = False) -> dict:
    """Held-out MAE/RMSE (metres, mean over images) with sparse points at ``density``."""
    if dataset is None:
        return {}
    fwd = _jitted_predict(model)
    maes, rmses, b_maes, b_rmses, preds = [], [], [], [], []
    for i in range(min(n, len(dataset))):
        s = dataset.load(i)
        sp_mask = sample_sparse(s["valid"], density, np.random.default_rng([seed, i]))
        sparse = np.where(sp_mask, s["depth"], 0.0).astype(np.float32)
        rgb = s["rgb"].astype(np.float32)[None] / 127.5 - 1.0
        cond_valid = np.zeros_like(sp_mask) if zero_condition else sp_mask
        depth, _, _ = fwd(params, jnp.asarray(rgb), jnp.asarray(sparse[None]), jnp.asarray(cond_valid[None]),
                          jnp.asarray(sparse[None]), jnp.asarray(sp_mask[None]))
        depth = np.asarray(depth[0])
        gt = np.where(s["valid"], s["depth"], 0.0)
        mae, rmse, _ = mae_rmse(depth, gt)
        maes.append(mae)
        rmses.append(rmse)
        b_mae, b_rmse, _ = mae_rmse(barycentric_interpolate(sparse), gt)
        b_maes.append(b_mae)
        b_rmses.append(b_rmse)
        preds.append((s["rgb"], gt, depth))
    return {"mae": float(np.mean(maes)), "rmse": float(np.mean(rmses)), "interp_mae": float(np.mean(b_maes)),
            "interp_rmse": float(np.mean(b_rmses)), "examples": preds}


def save_predictions_png(path: Path, before: list, after: list) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = min(4, len(after))
    fig, axes = plt.subplots(rows, 4, figsize=(10, 2.6 * rows), squeeze=False)
    for r in range(rows):
        rgb, gt, pred = after[r]
        vmax = np.percentile(gt[gt > 0], 98) if (gt > 0).any() else 1.0
        for c, (img, title) in enumerate([(rgb, "RGB"), (gt, "GT depth"), (before[r][2], "at init"), (pred, "trained")]):
            ax = axes[r, c]
            if c == 0:
                ax.imshow(img)
            else:
                ax.imshow(img, cmap="Spectral", vmin=0, vmax=vmax)
            ax.set_axis_off()
            if r == 0:
                ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


# ------------------------------------------------------------------------------------------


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


def run(cfg: TrainConfig, workdir: Path) -> dict:
    workdir = workdir.resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    n_dev = jax.device_count()
    mesh = jax.make_mesh((n_dev,), ("data",), axis_types=(jax.sharding.AxisType.Auto,))
    data_sharding = NamedSharding(mesh, P("data"))
    log.info("devices: %d x %s; effective batch %d = %d micro x %d accumulation x %d devices",
             n_dev, jax.devices()[0].platform, cfg.effective_batch, cfg.micro_batch, cfg.accumulation, n_dev)

    ckpts = TrainCheckpoints(workdir / "checkpoints", cfg.keep)
    latest = ckpts.latest_step()
    if latest is not None and "condition_mask" not in ckpts.meta(latest).get("config", {}):
        # Runs started before the 3-channel condition trained the mask variant: resume them as such.
        log.info("the run in %s predates the 3-channel condition: resuming it with condition_mask=true", workdir)
        cfg = dataclasses.replace(cfg, condition_mask=True)
    (workdir / "config.json").write_text(json.dumps(to_dict(cfg), indent=2))
    params, ssd_config = build_model(cfg)
    model = SSDModel(ssd_config, cfg.dtype, remat=cfg.remat)
    eval_model = SSDModel(ssd_config, cfg.dtype)
    trainable, frozen = split_params(params)
    trainable = jax.device_put(trainable, param_shardings(trainable, mesh, cfg.shard_params))
    frozen = jax.device_put(frozen, param_shardings(frozen, mesh, cfg.shard_params))
    tx = make_optimizer(cfg)
    opt_state = jax.jit(tx.init)(trainable)
    # Commit every optimizer leaf to the mesh (replicated unless XLA sharded it like its param),
    # so the step's outputs have the same shardings as its inputs: one compilation, not two.
    replicated = NamedSharding(mesh, P())
    opt_state = jax.device_put(opt_state, jax.tree_util.tree_map(
        lambda x: x.sharding if isinstance(x.sharding, NamedSharding) else replicated, opt_state))
    rng = jax.random.PRNGKey(cfg.seed)

    datasets, weights, eval_set = build_datasets(cfg, workdir)
    local_batch = cfg.micro_batch * jax.local_device_count()
    it = training_iterator(datasets, weights, local_batch, cfg.seed + 1000 * jax.process_index(),
                           (cfg.density_min, cfg.density_max), cfg.hflip, cfg.skip_corrupt, cfg.num_workers)

    start = 0
    state = {"trainable": trainable, "opt_state": opt_state, "step": jnp.asarray(0, jnp.int32), "rng": rng}
    if latest is not None:
        state, data_state, meta = ckpts.restore(latest, state)
        it.set_state(data_state)
        start = int(state["step"])
        if meta.get("config") != to_dict(cfg):
            log.warning("resuming with a config that differs from the checkpoint's")
        print(f"resuming from step {start} ({ckpts.directory / str(latest)})", flush=True)
    trainable, opt_state, rng = state["trainable"], state["opt_state"], state["rng"]

    def full_params(tr):
        return {**frozen, **tr}

    t0 = time.perf_counter()
    step_fn = jax.jit(make_train_step(model, tx), donate_argnums=(0, 1))
    metrics_log = MetricsLog(workdir)
    summary: dict = {"start_step": start}
    if start == 0:
        init_eval = evaluate(eval_model, full_params(trainable), eval_set, cfg.synthetic_eval_scenes)
        init_zero = evaluate(eval_model, full_params(trainable), eval_set, cfg.synthetic_eval_scenes, zero_condition=True)
        summary["init"] = {k: v for k, v in init_eval.items() if k != "examples"}
        summary["init_zero_condition"] = {k: v for k, v in init_zero.items() if k not in ("examples",)}
        (workdir / "init_eval.json").write_text(json.dumps(summary))
        init_examples = init_eval.get("examples", [])
        log.info("evaluated the initial model (%.0f s)", time.perf_counter() - t0)
    else:
        prev = workdir / "init_eval.json"
        summary.update({k: v for k, v in (json.loads(prev.read_text()) if prev.is_file() else {}).items()
                        if k.startswith("init")})
        init_examples = []

    from tqdm import tqdm

    bar = tqdm(total=cfg.steps, initial=start, disable=not cfg.progress, dynamic_ncols=True, desc="train")
    losses, first_loss, skipped_total = [], None, 0
    t_last, samples = time.perf_counter(), 0
    for opt_step in range(start, cfg.steps):
        for _ in range(cfg.accumulation):
            local = next(it)
            skipped_total += int(np.sum(local.pop("skipped")))
            batch = {k: jax.make_array_from_process_local_data(data_sharding, v) for k, v in local.items()}
            trainable, opt_state, m = step_fn(trainable, opt_state, frozen, batch)
            samples += local_batch * jax.process_count()
        loss = float(m["loss"])
        first_loss = loss if first_loss is None else first_loss
        losses.append(loss)
        done = opt_step + 1
        if done % cfg.log_every == 0 or done == cfg.steps:
            now = time.perf_counter()
            rate = samples / (now - t_last)
            t_last, samples = now, 0
            values = {"loss": loss, "grad_norm": float(m["grad_norm"]), "samples_per_s": rate,
                      **current_lrs(cfg, opt_step), "skipped_samples": skipped_total}
            metrics_log.write(done, values)
            bar.set_postfix(loss=f"{loss:.4f}", lr=f"{values['lr_decoder']:.2e}", sps=f"{rate:.1f}")
        bar.update(1)
        if cfg.eval_every and done % cfg.eval_every == 0 and done != cfg.steps:
            ev = evaluate(eval_model, full_params(trainable), eval_set, cfg.synthetic_eval_scenes)
            metrics_log.write(done, {f"eval_{k}": v for k, v in ev.items() if k != "examples"})
        if done % cfg.save_every == 0 or done == cfg.steps:
            ckpts.save(done, {"trainable": trainable, "opt_state": opt_state, "step": jnp.asarray(done, jnp.int32),
                              "rng": rng}, it.get_state(), {"config": to_dict(cfg)})
    bar.close()
    ckpts.close()
    log.info("trained %d steps (%.0f s since start)", cfg.steps - start, time.perf_counter() - t0)

    final = evaluate(eval_model, full_params(trainable), eval_set, cfg.synthetic_eval_scenes)
    final_zero = evaluate(eval_model, full_params(trainable), eval_set, cfg.synthetic_eval_scenes, zero_condition=True)
    if final.get("examples") and init_examples:
        save_predictions_png(workdir / "predictions.png", init_examples, final["examples"])
    log.info("evaluated the trained model (%.0f s since start)", time.perf_counter() - t0)
    export = workdir / "export"
    save_checkpoint(export, full_params(jax.device_get(trainable)), ssd_config, overwrite=True)
    summary.update({"final": {k: v for k, v in final.items() if k != "examples"},
                    "final_zero_condition": {k: v for k, v in final_zero.items() if k != "examples"},
                    "loss_first": first_loss, "loss_last_10": float(np.mean(losses[-10:])) if losses else None,
                    "steps": cfg.steps, "skipped_samples": skipped_total, "export": str(export)})
    (workdir / "summary.json").write_text(json.dumps(summary, indent=2))
    metrics_log.close()
    return summary


def print_summary(s: dict) -> None:
    def fmt(d):
        return f"MAE {d['mae']:.3f} m, RMSE {d['rmse']:.3f} m" if d else "n/a"

    print("---- summary ----")
    if s.get("loss_first") is not None:
        print(f"loss: first step {s['loss_first']:.4f} -> last 10 steps {s['loss_last_10']:.4f}")
    if s.get("final"):
        print(f"held-out, at init:              {fmt(s.get('init', {}))}")
        print(f"held-out, trained:              {fmt(s['final'])}")
        print(f"held-out, trained, no condition: {fmt(s.get('final_zero_condition', {}))}")
        print(f"held-out, barycentric interp.:  MAE {s['final']['interp_mae']:.3f} m, RMSE {s['final']['interp_rmse']:.3f} m")
    print(f"inference checkpoint: {s['export']}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m train.run", description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="demo", choices=sorted(PRESETS),
                   help="preset: demo (tiny model, synthetic scenes), paper, paper_low_density (default: %(default)s)")
    p.add_argument("--workdir", type=Path, default=None, help="default: runs/<preset>")
    p.add_argument("--init", help="converted ssd-jax checkpoint to start from")
    p.add_argument("--hypersim", help="Hypersim root (Marigold preprocessed: train/filename_meta_train.csv)")
    p.add_argument("--vkitti", help="Virtual KITTI 2 root")
    p.add_argument("--distributed", action="store_true", help="call jax.distributed.initialize() (multi-host)")
    p.add_argument("overrides", nargs="*", help="key=value config overrides, e.g. steps=100 micro_batch=4")
    p.add_argument("--verbose", action="store_true", help="also third-party INFO logs (Orbax, JAX)")
    args = p.parse_args(argv)
    setup_logging(args.verbose)
    if args.distributed:
        jax.distributed.initialize()
    compile_cache.enable()
    cfg = PRESETS[args.config]
    extra = [f"{k}={v}" for k, v in (("init", args.init), ("hypersim", args.hypersim), ("vkitti", args.vkitti)) if v]
    try:
        cfg = apply_overrides(cfg, extra + args.overrides)
    except ValueError as e:
        p.error(str(e))
    workdir = args.workdir or Path("runs") / cfg.name
    summary = run(cfg, workdir)
    print_summary(summary)
    return 0


if __name__ == "__main__":
    cpu_process.reexec_with_cpu_settings(xla_flags=False)  # the kept heap only: see cpu_process
    sys.exit(main())
