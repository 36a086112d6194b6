"""train.run: data-parallel equivalence, config overrides, checkpoints (the exact resume after SIGKILL
and SIGTERM: tests/test_distributed.py)."""

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from train.config import PRESETS, apply_overrides

pytestmark = pytest.mark.cli

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["synthetic_train_scenes=20", "synthetic_eval_scenes=2", "synthetic_size=32x32", "micro_batch=2",
         "accumulation=2", "log_every=5", "progress=false", "keep=5"]


def _run(workdir, *extra, wait=True):
    cmd = [sys.executable, "-m", "train.run", "--workdir", str(workdir), *SMALL, *extra]
    if wait:
        return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _two_cpu_devices() -> dict:
    """This environment with two CPU devices (the suite's XLA_FLAGS kept)."""
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2".strip()
    return {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}


def test_overrides_and_presets():
    cfg = apply_overrides(PRESETS["demo"], ["steps=7", "synthetic_size=64x48", "remat=true", "lr_unet=1e-5"])
    assert (cfg.steps, cfg.synthetic_size, cfg.remat, cfg.lr_unet) == (7, (48, 64), True, 1e-5)
    with pytest.raises(ValueError, match="unknown config key 'stepz'"):
        apply_overrides(cfg, ["stepz=3"])
    p = PRESETS["paper"]
    assert (p.lr_decoder, p.lr_unet, p.warmup_steps, p.steps, p.weight_decay, p.grad_clip) == (3e-5, 3e-6, 100, 20000, 1e-2, 1.0)
    assert p.micro_batch * p.accumulation == 32 and (p.density_min, p.density_max) == (0.0016, 0.05)
    assert PRESETS["paper_low_density"].density_max == 0.005


def test_build_model_takes_the_configured_condition_variant(tmp_path):
    """A converted checkpoint of either variant trains in the configured one: a zero mask channel
    is added, an untrained one dropped; a trained mask channel cannot be dropped."""
    from convert.__main__ import main as convert_main
    from convert.make_random import make_random_pipeline
    from ssd_jax.checkpoint import load_checkpoint, save_checkpoint
    from ssd_jax.models.conditional_decoder import has_condition_mask
    from train.build import build_model

    make_random_pipeline(tmp_path / "src", tiny=True, text_encoder=False, seed=2)
    ckpt = tmp_path / "ckpt"
    assert convert_main(["--src", str(tmp_path / "src"), "--out", str(ckpt), "--text-embedding",
                         str(tmp_path / "src" / "text_embedding.npy")]) == 0
    base = apply_overrides(PRESETS["paper"], [f"init={ckpt}"])
    params, config = build_model(base)
    assert not config.condition_mask and not has_condition_mask(params["conditional_decoder"])
    params, config = build_model(apply_overrides(base, ["condition_mask=true"]))
    assert config.condition_mask and has_condition_mask(params["conditional_decoder"])
    params["conditional_decoder"]["condition_encoder"]["conv_in"]["kernel"][..., 3, :] = 0.1  # "trained"
    save_checkpoint(tmp_path / "masked", params, config)
    with pytest.raises(SystemExit, match="trained validity-mask weights"):
        build_model(apply_overrides(base, [f"init={tmp_path / 'masked'}"]))
    assert load_checkpoint(tmp_path / "masked")[1].condition_mask


def test_mask_variant_trains_exports_and_an_old_run_resumes_as_it(tmp_path, caplog):
    import logging

    from ssd_jax.checkpoint import load_checkpoint

    synth = f"synthetic_dir={tmp_path / 's'}"
    out = _run(tmp_path / "w", "steps=2", "save_every=2", "condition_mask=true", synth)
    assert out.returncode == 0, out.stdout + out.stderr
    params, config = load_checkpoint(tmp_path / "w" / "export")
    assert config.condition_mask
    assert params["conditional_decoder"]["condition_encoder"]["conv_in"]["kernel"].shape[2] == 4
    # A run started before the 3-channel condition: its checkpoint's config has no condition_mask.
    meta_file = tmp_path / "w" / "checkpoints" / "2" / "meta" / "metadata"
    meta = json.loads(meta_file.read_text())
    del meta["config"]["condition_mask"]
    meta_file.write_text(json.dumps(meta))
    # The same command without condition_mask: the run's setup and restore phases, in this process.
    from train import loop

    cfg = apply_overrides(PRESETS["demo"], [*SMALL, "steps=3", "save_every=3", synth])
    assert not cfg.condition_mask
    caplog.set_level(logging.INFO, logger="train")
    session = loop.setup(cfg, (tmp_path / "w").resolve())
    assert "predates the 3-channel condition" in caplog.text
    assert session.cfg.condition_mask and session.ssd_config.condition_mask
    assert loop.restore(session) == 2  # the 4-channel params and optimizer state restore into it
    assert session.trainable["conditional_decoder"]["condition_encoder"]["conv_in"]["kernel"].shape[2] == 4
    (tmp_path / "w" / "config.json").unlink()
    loop.record_config(session)  # written once the restore has passed, with the config the run resumed as
    assert json.loads((tmp_path / "w" / "config.json").read_text())["condition_mask"] is True
    session.ckpts.close()


def test_interrupted_save_is_ignored(tmp_path):
    """A temporary (unfinished) Orbax step directory is never taken as the latest checkpoint."""
    from train.checkpointing import TrainCheckpoints

    d = tmp_path / "checkpoints"
    ck = TrainCheckpoints(d, keep=3)
    ck.save(2, {"x": np.arange(3.0)}, {"next_index": 4}, {"config": {}})
    (d / "4.orbax-checkpoint-tmp-123").mkdir()
    (d / "4.orbax-checkpoint-tmp-123" / "state").mkdir()
    ck.close()
    again = TrainCheckpoints(d, keep=3)
    assert again.latest_step() == 2
    state, data, _ = again.restore(2, {"x": np.zeros(3)})
    np.testing.assert_array_equal(state["x"], np.arange(3.0))
    assert data == {"next_index": 4}


DP_SCRIPT = textwrap.dedent("""
    import os, sys, json
    import jax, jax.numpy as jnp, numpy as np, optax
    from jax.sharding import NamedSharding, PartitionSpec as P
    sys.path.insert(0, os.getcwd())
    jax.config.update("jax_default_matmul_precision", "highest")
    from train.config import PRESETS, apply_overrides
    from train.build import build_model, param_shardings
    from ssd_jax.params import split_params
    from ssd_jax.training.optim import make_optimizer
    from ssd_jax.model import SSDModel
    assert jax.device_count() == 2, jax.devices()
    cfg = apply_overrides(PRESETS["demo"], ["accumulation=1", "micro_batch=2", "warmup_steps=0"])
    params, ssd = build_model(cfg)
    model = SSDModel(ssd)
    tx = make_optimizer(cfg)
    rng = np.random.default_rng(0)
    B, H, W = 4, 16, 16
    depth = rng.uniform(1, 9, (B, H, W)).astype(np.float32)
    batch = {"rgb": rng.uniform(-1, 1, (B, H, W, 3)).astype(np.float32), "depth": depth,
             "valid": rng.uniform(size=(B, H, W)) < 0.95, "sparse": rng.uniform(size=(B, H, W)) < 0.05}
    results, grads = {}, {}
    from ssd_jax.training.step import loss_fn
    for name, devices, shard in (("one", jax.devices()[:1], False), ("two", jax.devices(), False),
                                 ("two_sharded", jax.devices(), True)):
        mesh = jax.make_mesh((len(devices),), ("data",), axis_types=(jax.sharding.AxisType.Auto,), devices=devices)
        tr, fr = split_params(params)
        tr = jax.device_put(tr, param_shardings(tr, mesh, shard))
        fr = jax.device_put(fr, param_shardings(fr, mesh, shard))
        opt = jax.jit(tx.init)(tr)
        b = {k: jax.device_put(v, NamedSharding(mesh, P("data"))) for k, v in batch.items()}
        def grad_and_step(tr, opt, fr, b):  # the train step's maths, also returning the gradient
            g = jax.grad(lambda t: loss_fn(t, fr, b, model)[0])(tr)
            updates, _ = tx.update(g, opt, tr)
            return g, optax.apply_updates(tr, updates)
        g, new = jax.jit(grad_and_step)(tr, opt, fr, b)
        grads[name] = [np.asarray(x) for x in jax.tree_util.tree_leaves(g)]
        results[name] = [np.asarray(x) for x in jax.tree_util.tree_leaves(new)]
        if shard:
            n_sharded = sum(1 for x in jax.tree_util.tree_leaves(tr) if not x.sharding.is_fully_replicated)
            assert n_sharded > 0
    start = [np.asarray(x) for x in jax.tree_util.tree_leaves(split_params(params)[0])]
    g_top = max(float(np.abs(x).max()) for x in grads["one"])
    lr = max(cfg.lr_decoder, cfg.lr_unet)
    out = {}
    for name in ("two", "two_sharded"):
        # Adam's g / (|g| + eps) turns the float noise of a different reduction order on a tiny
        # gradient into an update error of ~lr * noise / |g|; elements with |g| < 1e-4 max|g| are
        # only bounded (|update| <= lr), the others compared.
        p_err, n_noise, n_all, noise_upd = 0.0, 0, 0, 0.0
        for a, b, s, g in zip(results[name], results["one"], start, grads["one"]):
            noise = np.abs(g) < 1e-4 * g_top
            n_noise += int(noise.sum())
            n_all += noise.size
            if noise.any():
                noise_upd = max(noise_upd, float(np.abs(a - s)[noise].max()))
            if (~noise).any():
                p_err = max(p_err, float(np.abs(a - b)[~noise].max()))
        scale = max(float(np.abs(b).max()) for b in results["one"])
        g_err = max(float(np.abs(a - b).max()) for a, b in zip(grads[name], grads["one"])) / g_top
        moved = max(float(np.abs(a - s).max()) for a, s in zip(results["one"], start))
        out[name] = {"rel_err": p_err / scale, "grad_rel_err": g_err, "moved": moved,
                     "noise_fraction": n_noise / n_all, "noise_update_over_lr": noise_upd / lr}
    print("DP", json.dumps(out))
""")


def test_data_parallel_step_equals_single_device(tmp_path):
    env = _two_cpu_devices()
    r = subprocess.run([sys.executable, "-c", DP_SCRIPT], cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout + r.stderr
    res = json.loads(r.stdout.split("DP ", 1)[1])
    print(res)
    for name in ("two", "two_sharded"):
        r = res[name]
        assert r["moved"] > 0
        assert r["grad_rel_err"] <= 1e-4, (name, r)  # float32 all-reduce order (seen 6e-6 to 1.2e-5)
        assert r["rel_err"] <= 1e-6, (name, r)
        assert r["noise_fraction"] < 0.5 and r["noise_update_over_lr"] <= 1.1, (name, r)


def test_a_signal_before_the_training_steps_is_one_line_too(tmp_path, capsys, monkeypatch):
    """SIGTERM while the run sets up (here: delivered from inside setup) is one line, exit 143."""
    import train.loop
    from train.run import main

    def preempted(cfg, workdir):
        os.kill(os.getpid(), signal.SIGTERM)
        raise AssertionError("the signal did not stop the run")

    monkeypatch.setattr(train.loop, "setup", preempted)
    before = signal.getsignal(signal.SIGTERM)
    assert main(["--workdir", str(tmp_path / "w"), *SMALL]) == 128 + signal.SIGTERM
    out = capsys.readouterr()
    assert "stopped before a checkpoint of the step reached was saved (while setting up" in out.out
    assert "rerun the same command to resume" in out.out and "Traceback" not in out.out + out.err
    assert signal.getsignal(signal.SIGTERM) is before  # the handler is put back


def test_an_unreadable_latest_checkpoint_is_set_aside_and_the_previous_one_used(tmp_path, caplog):
    import logging

    import jax.numpy as jnp

    from train.checkpointing import TrainCheckpointError, TrainCheckpoints

    like = {"w": jnp.zeros(4, jnp.float32), "step": jnp.asarray(0, jnp.int32)}
    ckpts = TrainCheckpoints(tmp_path / "c", keep=5)
    for step in (1, 2, 3):
        state = {"w": jnp.full(4, step, jnp.float32), "step": jnp.asarray(step, jnp.int32)}
        ckpts.save(step, state, {"pos": step}, {"config": {}})
    ckpts.close()
    for f in (tmp_path / "c" / "3" / "state").rglob("*"):  # truncate every array file of step 3
        if f.is_file() and f.stat().st_size > 0 and "metadata" not in f.name:
            f.write_bytes(f.read_bytes()[:3])
    (tmp_path / "c" / "4").mkdir()  # an empty step folder
    caplog.set_level(logging.WARNING, logger="train")
    ckpts = TrainCheckpoints(tmp_path / "c", keep=5)
    with pytest.raises(TrainCheckpointError, match="does not restore into this run's training state"):
        ckpts.restore_newest({**like, "extra": jnp.zeros(2)})  # a changed command: nothing is set aside
    assert (tmp_path / "c" / "2").is_dir() and not (tmp_path / "c" / "2.unreadable").exists()
    step, state, data, _ = ckpts.restore_newest(like)
    assert (step, data, int(state["step"])) == (2, {"pos": 2}, 2)
    np.testing.assert_array_equal(state["w"], np.full(4, 2, np.float32))
    assert f"training checkpoint {tmp_path / 'c' / '3'} is unreadable" in caplog.text
    assert (tmp_path / "c" / "3.unreadable").is_dir() and (tmp_path / "c" / "4.unreadable").is_dir()
    again = {"w": jnp.full(4, 9, jnp.float32), "step": jnp.asarray(3, jnp.int32)}
    ckpts.save(3, again, {"pos": 3}, {"config": {}})  # the step again
    assert ckpts.restore_newest(like)[0] == 3
    ckpts.close()
    for step in (1, 2, 3):
        (tmp_path / "c" / str(step) / "state" / "_METADATA").unlink(missing_ok=True)
        for f in (tmp_path / "c" / str(step) / "state").rglob("*"):
            if f.is_file():
                f.write_bytes(b"")
    ckpts = TrainCheckpoints(tmp_path / "c", keep=5)
    with pytest.raises(TrainCheckpointError, match="no training checkpoint in .* can be read"):
        ckpts.restore_newest(like)
    # The run's setup reads the newest meta first: none readable is the same error, not a silent step 0.
    for step in (5, 6):
        ckpts.save(step, like, {"pos": step}, {"config": {}})
        (tmp_path / "c" / str(step) / "meta" / "metadata").write_bytes(b"\x00")
    ckpts.manager.reload()
    with pytest.raises(TrainCheckpointError, match=r"no training checkpoint in .* can be read \(steps 6, 5 were set aside"):
        ckpts.newest_meta()
    ckpts.close()


def test_synthetic_scenes_are_complete_or_absent(tmp_path):
    """A first run killed while writing the demo's scenes leaves only a hidden staging folder."""
    from ssd_jax.runtime.folders import staging_path
    from train.build import SYNTHETIC_DONE, synthetic_scenes

    cfg = apply_overrides(PRESETS["demo"], SMALL)
    root = tmp_path / "synthetic"
    (staging_path(root) / "hypersim").mkdir(parents=True)  # what a kill leaves
    assert synthetic_scenes(cfg, root) == root
    assert (root / SYNTHETIC_DONE).is_file() and not staging_path(root).exists()
    assert len(list((root / "hypersim" / "train").rglob("rgb_*.png"))) == 18
    assert synthetic_scenes(cfg, root) == root  # reused as it is
    with pytest.raises(SystemExit, match="written with .* set synthetic_dir= to another folder"):
        synthetic_scenes(apply_overrides(cfg, ["synthetic_size=48x32"]), root)
    (tmp_path / "half").mkdir()
    with pytest.raises(SystemExit, match="is not a complete set of synthetic scenes"):
        synthetic_scenes(cfg, tmp_path / "half")
    (root / SYNTHETIC_DONE).unlink()  # scenes written by an earlier version: taken as complete
    assert synthetic_scenes(cfg, root) == root and (root / SYNTHETIC_DONE).is_file()


def test_a_resumed_run_logs_no_step_twice(tmp_path):
    from train.metrics_log import MetricsLog

    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps({"step": s, "loss": 1.0}) + "\n" for s in (5, 10, 15, 20))
                                            + '{"step": 2')  # the last line cut by a kill
    log = MetricsLog(tmp_path, start_step=12)
    log.write(15, {"loss": 0.5})
    log.close()
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [(r["step"], r["loss"]) for r in rows] == [(5, 1.0), (10, 1.0), (15, 0.5)]


def test_config_errors_are_named_and_an_identical_resume_differs_in_nothing():
    from train.config import config_differences, to_dict

    for bad, message in (("save_every=0", "save_every must be a positive integer"),
                         ("micro_batch=0", "micro_batch must be a positive integer"),
                         ("density_max=2", "density_max <= 1"), ("synthetic_size=30x30", "multiple of 8"),
                         ("steps=abc", "steps expects an integer, got 'abc'"), ("lr_unet=x", "lr_unet expects a number"),
                         ("grad_clip=nan", "grad_clip expects a finite number"), ("grad_clip=0", "grad_clip must be > 0"),
                         ("weight_decay=-1", "weight_decay must be >= 0"), ("adam_b2=1", r"adam_b2 must be in \[0, 1\)")):
        with pytest.raises(ValueError, match=message):
            apply_overrides(PRESETS["demo"], [bad])
    cfg = PRESETS["paper"]
    stored = json.loads(json.dumps(to_dict(cfg)))  # as read back from a checkpoint: lists, not tuples
    assert config_differences(stored, cfg) == []
    assert config_differences(stored, apply_overrides(cfg, ["steps=5"])) == ["steps: 20000 -> 5"]


FINITE_SCRIPT = textwrap.dedent("""
    import jax, numpy as np
    from jax.sharding import NamedSharding, PartitionSpec as P
    from train.checkpointing import _all_finite
    mesh = jax.make_mesh((2,), ("data",))
    good = np.arange(8, dtype=np.float32)
    first, second = good.copy(), good.copy()
    first[0] = second[7] = np.nan  # on the first device's shard, on the second's
    split, copies = NamedSharding(mesh, P("data")), NamedSharding(mesh, P())
    print(_all_finite([jax.device_put(good, split), jax.device_put(good, copies)]),
          _all_finite([jax.device_put(first, split)]), _all_finite([jax.device_put(second, split)]),
          _all_finite([jax.device_put(second, copies)]))
""")


def test_the_finite_check_reads_every_shard():
    """Sharded and replicated over two devices: a NaN on either device's piece is seen."""
    env = _two_cpu_devices()
    out = subprocess.run([sys.executable, "-c", FINITE_SCRIPT], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True", "False", "False", "False"], out.stdout


def test_a_full_disk_is_named_and_the_older_checkpoint_stays(tmp_path, monkeypatch):
    import errno

    import jax.numpy as jnp

    from train.checkpointing import TrainCheckpointError, TrainCheckpoints

    ckpts = TrainCheckpoints(tmp_path / "c", keep=5)
    state = {"w": jnp.ones(4, jnp.float32), "step": jnp.asarray(1, jnp.int32)}
    ckpts.save(1, state, {"pos": 1}, {"config": {}})

    def full(*args, **kwargs):
        raise RuntimeError("save failed") from OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(TrainCheckpointError, match="the training state at step 2 holds NaN or inf"):
        ckpts.save(2, {**state, "w": state["w"] * jnp.nan}, {"pos": 2}, {"config": {}})
    monkeypatch.setattr(ckpts.manager, "save", full)
    with pytest.raises(TrainCheckpointError, match=rf"no space left on device while saving step 2 \(in {tmp_path / 'c'}\)"):
        ckpts.save(2, state, {"pos": 2}, {"config": {}})
    monkeypatch.undo()
    assert ckpts.restore_newest(state)[0] == 1
    ckpts.close()


def test_a_real_full_disk_keeps_the_older_checkpoint_and_the_run_goes_on_once_space_is_freed(small_disk, caplog):
    """On a 1.2 MB filesystem: step 1 fits, step 2 does not (the arrays are incompressible)."""
    import logging

    import jax.numpy as jnp

    from train.checkpointing import TrainCheckpointError, TrainCheckpoints

    disk = small_disk(1200)
    filler = disk / "filler"
    filler.write_bytes(np.random.default_rng(1).bytes(400_000))
    state = {"w": jnp.asarray(np.random.default_rng(0).normal(size=120_000), jnp.float32),
             "step": jnp.asarray(1, jnp.int32)}
    ckpts = TrainCheckpoints(disk / "c", keep=5)
    ckpts.save(1, state, {"pos": 1}, {"config": {}})
    two = {**state, "w": state["w"] + 1, "step": jnp.asarray(2, jnp.int32)}
    with caplog.at_level(logging.INFO):
        with pytest.raises(TrainCheckpointError, match=rf"^no space left on device while saving step 2 \(in {disk / 'c'}\)$"):
            ckpts.save(2, two, {"pos": 2}, {"config": {}})
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR], "Orbax's tracebacks were shown"
    ckpts.close()
    step, restored, data, _ = TrainCheckpoints(disk / "c", keep=5).restore_newest(state)
    assert step == 1 and data == {"pos": 1}
    np.testing.assert_array_equal(np.asarray(restored["w"]), np.asarray(state["w"]))
    # The user frees space and reruns: step 2 is saved over the half-written attempt.
    filler.unlink()
    ckpts = TrainCheckpoints(disk / "c", keep=5)
    ckpts.save(2, two, {"pos": 2}, {"config": {}})
    step, restored, data, _ = ckpts.restore_newest(state)
    assert step == 2 and data == {"pos": 2}
    np.testing.assert_array_equal(np.asarray(restored["w"]), np.asarray(two["w"]))
    ckpts.close()


def test_on_several_hosts_only_the_first_sets_a_damaged_checkpoint_aside(tmp_path, monkeypatch):
    """Two hosts on one shared folder, simulated in turn: each skips the damaged step and meets the
    others at a barrier; only process 0 renames it (two renames of one folder would race)."""
    import jax.numpy as jnp

    from ssd_jax.runtime import hosts
    from train.checkpointing import TrainCheckpoints

    like = {"w": jnp.zeros(4, jnp.float32)}
    ckpts = TrainCheckpoints(tmp_path / "c", keep=5)
    for step in (1, 2):
        ckpts.save(step, {"w": jnp.full(4, step, jnp.float32)}, {"pos": step}, {"config": {}})
    ckpts.close()
    for f in (tmp_path / "c" / "2" / "state").rglob("*"):
        if f.is_file() and f.stat().st_size > 0 and "metadata" not in f.name:
            f.write_bytes(f.read_bytes()[:3])
    barriers = []
    monkeypatch.setattr(hosts, "barrier", barriers.append)
    for process in (1, 0):
        monkeypatch.setattr(hosts, "is_primary", lambda p=process: p == 0)
        ckpts = TrainCheckpoints(tmp_path / "c", keep=5)
        step, state, _, _ = ckpts.restore_newest(like)
        ckpts.close()
        assert step == 1 and np.all(np.asarray(state["w"]) == 1)
        assert f"set aside {tmp_path / 'c' / '2'}" in barriers
        assert (tmp_path / "c" / "2").is_dir() == (process == 1)  # process 1 left it for process 0
        barriers.clear()
    assert (tmp_path / "c" / "2.unreadable").is_dir()


def test_a_workdir_holding_a_users_files_needs_force(tmp_path, capsys):
    from train.loop import MARK, WorkdirError, claim_workdir
    from train.run import main

    users = tmp_path / "users"
    users.mkdir()
    (users / "summary.json").write_text("the user's")
    (users / "notes.txt").write_text("the user's")
    assert main(["--workdir", str(users), *SMALL]) == 2
    err = capsys.readouterr().err
    assert f"error: --workdir {users} holds files train.run did not write (notes.txt); use another folder, or pass --force" in err
    assert sorted(p.name for p in users.iterdir()) == ["notes.txt", "summary.json"]  # nothing written
    (tmp_path / "file").write_text("x")
    assert main(["--workdir", str(tmp_path / "file"), *SMALL]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
    assert claim_workdir(users, force=True) is False  # --force: allowed, nothing written yet
    assert sorted(p.name for p in users.iterdir()) == ["notes.txt", "summary.json"]
    (users / MARK).write_text("")  # what a run writes once its checks pass: from then on it is a run's workdir
    claim_workdir(users)
    for fresh in (tmp_path / "new", tmp_path / "empty"):
        if fresh.name == "empty":
            fresh.mkdir()
        assert claim_workdir(fresh) is True
        assert not fresh.exists() or list(fresh.iterdir()) == []
    legacy = tmp_path / "legacy"  # a run's workdir from before the mark: its config.json is a TrainConfig's
    (legacy / "checkpoints").mkdir(parents=True)
    (legacy / "config.json").write_text(json.dumps({"name": "demo", "model": "tiny", "steps": 240}))
    assert claim_workdir(legacy) is False
    (legacy / "config.json").write_text("{}")  # config.json and checkpoints/ of another tool
    with pytest.raises(WorkdirError, match="holds files train.run did not write"):
        claim_workdir(legacy)


def test_a_missing_data_folder_is_named_before_the_model_loads(tmp_path, capsys):
    from train.run import main

    hs = tmp_path / "hypersim"
    (hs / "train").mkdir(parents=True)
    args = ["--config", "paper", "--workdir", str(tmp_path / "w"), "--init", str(tmp_path / "no_ckpt"),
            "--hypersim", str(hs), "--vkitti", str(tmp_path / "nowhere")]
    assert main(args) == 2  # --init does not exist either: the data is checked first, in a second
    err = capsys.readouterr().err
    assert f"error: Hypersim: no {hs / 'train' / 'filename_meta_train.csv'} (expected Marigold's preprocessed layout)" in err
    (hs / "train" / "filename_meta_train.csv").write_text("rgb_path,depth_path\na.png,a.png\n")
    assert main(args) == 2
    assert f"error: Virtual KITTI 2: {tmp_path / 'nowhere'} does not exist" in capsys.readouterr().err


def test_the_commands_train_run_prints_next_score_its_scenes_as_it_did(tmp_path):
    """train.run's last lines give the commands to run next; run as printed, infer reports on the
    shipped sample (held-out scene 0 of a demo-sized run) the MAE train.run gave that scene, and
    eval.run the held-out MAE train.run printed (the same scenes, points and processing size). The
    summary gives the held-out GT's depth range beside the errors."""
    import csv

    workdir = tmp_path / "run"
    cmd = [sys.executable, "-m", "train.run", "--workdir", str(workdir), "synthetic_train_scenes=20",
           "synthetic_eval_scenes=3", "micro_batch=2", "accumulation=1", "steps=3", "--no-progress"]
    r = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads((workdir / "summary.json").read_text())
    final = summary["final"]
    assert summary["processing_resolution"] == 64 and len(final["maes"]) == 3
    assert np.isclose(np.mean(final["maes"]), final["mae"])
    assert f"held-out: 3 scenes, GT depth {final['gt_min']:.2f}..{final['gt_max']:.2f} m" in r.stdout
    assert f"held-out, trained:              MAE {final['mae']:.3f} m" in r.stdout
    assert "inference checkpoint: run/export (it processes at 64 px, as trained)" in r.stdout  # relative to the cwd
    assert f"held-out scene 0 (its MAE above: {final['maes'][0]:.3f} m)" in r.stdout
    commands = [line.strip() for line in r.stdout.splitlines() if line.startswith("  python -m ")]
    assert len(commands) == 2 and "--dataset synthetic --count 3 --out data/run_synthetic" in commands[1], r.stdout
    outputs = []
    for command in commands:
        done = subprocess.run(command, shell=True, cwd=tmp_path, capture_output=True, text=True, timeout=900)
        assert done.returncode == 0, (command, done.stderr[-3000:])
        outputs.append(done.stdout)
    assert f"MAE {final['maes'][0]:.3f} m" in outputs[0], (outputs[0], final["maes"][0])  # infer on samples/room
    assert (tmp_path / "run_room_depth.png").is_file() and not (workdir / "run_room_depth.npy").exists()
    evaluated = json.loads((tmp_path / "results" / "run_synthetic" / "summary.json").read_text())
    assert evaluated["processing_resolution"] == 64  # the export's
    assert np.isclose(evaluated["settings"]["stored"]["mae"], final["mae"], rtol=1e-4, atol=1e-5)
    with open(tmp_path / "results" / "run_synthetic" / "results.csv", newline="") as f:
        per_scene = [float(row["mae"]) for row in sorted(csv.DictReader(f), key=lambda row: row["name"])]
    np.testing.assert_allclose(per_scene, final["maes"], rtol=1e-4, atol=1e-5)
