"""The torch-free core on its own: a random tiny model made by ssd_jax alone, saved, loaded and run
through every method, the registries, and the inference CLI in a real process. CI also runs the
``core`` tests in a venv without torch (``pip install -e ".[test]"``), which proves the light core."""

import argparse
import dataclasses
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ssd_jax import checkpoint, methods, variants
from ssd_jax.checkpoint import save_checkpoint
from ssd_jax.configs import VARIANTS, SSDConfig, config_from_dict
from ssd_jax.model import fit_relative
from ssd_jax.models.build import init_params
from ssd_jax.models.conditional_decoder import conditional_decoder_from_vae
from ssd_jax.params import inference_params
from ssd_jax.pipeline import InputError, Pipeline, Sampling
from ssd_jax.sizes import size_arg, sizes_arg

pytestmark = pytest.mark.core
ROOT = Path(__file__).resolve().parents[1]

VAE = {"_class_name": "AutoencoderKL", "block_out_channels": [8, 16, 16], "layers_per_block": 1, "latent_channels": 4,
       "down_block_types": ["DownEncoderBlock2D"] * 3, "up_block_types": ["UpDecoderBlock2D"] * 3, "norm_num_groups": 4}
UNET = {"_class_name": "UNet2DConditionModel", "attention_head_dim": [2, 4], "block_out_channels": [16, 32],
        "cross_attention_dim": 16, "layers_per_block": 1, "in_channels": 8, "out_channels": 4, "norm_num_groups": 4,
        "down_block_types": ["CrossAttnDownBlock2D", "DownBlock2D"], "up_block_types": ["UpBlock2D", "CrossAttnUpBlock2D"],
        "use_linear_projection": True}


def tiny_model(seed: int = 0, fusion: float = 0.3) -> tuple[dict, SSDConfig]:
    """A random late-fusion model whose D_C decoder is D (as a fresh conversion); its fusion convs
    random with this scale (0: as initialised, D_C equals D), so that the condition matters."""
    vae_cfg, unet_cfg = config_from_dict(VAE), config_from_dict(UNET)
    vae, unet = init_params(vae_cfg, seed), init_params(unet_cfg, seed + 1)
    dc = conditional_decoder_from_vae(vae, vae_cfg)
    rng = np.random.default_rng(seed + 2)
    for name, conv in dc.items():
        if name.startswith("fusion."):
            conv["kernel"] = (rng.normal(size=conv["kernel"].shape) * fusion).astype(np.float32)
    emb = np.random.default_rng(seed).normal(size=(2, 16)).astype(np.float32)
    config = SSDConfig(vae_cfg, unet_cfg, prompt_tokens=2, prompt_padding="do_not_pad", model_family="marigold")
    return inference_params(vae, unet, dc, emb), config


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    params, config = tiny_model()
    return save_checkpoint(tmp_path_factory.mktemp("core") / "ckpt", params, config, decoder_is_vae=True)


def sample(h=20, w=28, seed=0):
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    sparse = np.where(rng.uniform(size=(h, w)) < 0.1, rng.uniform(1, 9, (h, w)), 0).astype(np.float32)
    return img, sparse


def test_every_registered_method_runs_from_a_checkpoint_made_without_torch(ckpt):
    img, sparse = sample()
    valid = sparse > 0
    preds = {}
    for name in methods.names():
        sampling = Sampling(2, 2, 3) if methods.get(name).multistep else None
        pred = Pipeline.from_checkpoint(ckpt, processing_resolution=16, method=name, sampling=sampling).predict(img, sparse)
        assert pred.depth.shape == sparse.shape and pred.relative.shape == sparse.shape, name
        assert np.all(np.isfinite(pred.depth)) and not pred.scale_shift_degenerate, name
        assert np.ptp(pred.relative[valid]) > 1e-3, name  # not a constant map, whose fit would hold trivially
        if name in ("ssd", "e2e-ls", "marigold-ls"):  # least squares: the residual is orthogonal to (relative, 1) there
            r = pred.depth[valid] - sparse[valid]
            assert abs(np.dot(r, pred.relative[valid])) < 1e-3 * valid.sum() and abs(r.mean()) < 1e-3, name
        preds[name] = pred.depth
    for a, b in (("ssd", "e2e-ls"), ("marigold-ls", "marigold-optim"), ("marigold-ls", "marigold-dc")):
        assert np.abs(preds[a] - preds[b]).max() > 1e-3, (a, b)  # each runs its own computation


def _batch_error(batch, singles) -> float:
    """The largest over the samples of max |batch - single| / max |single| of the depth and of the
    relative map (in [-1, 1]); inf where a degenerate flag differs."""
    if [p.scale_shift_degenerate for p in batch] != [p.scale_shift_degenerate for p in singles]:
        return float("inf")
    return max(float(np.abs(getattr(b, k) - getattr(s, k)).max() / np.abs(getattr(s, k)).max())
               for b, s in zip(batch, singles) for k in ("depth", "relative"))


def test_a_batch_equals_its_samples_one_by_one(ckpt):
    """Three different samples of one size in one call, as an array and as a list, give what three
    single calls give: within float32 rounding for the methods whose forward takes the batch (XLA's
    CPU kernels accumulate in a batch-dependent order: up to 4e-6 of the relative map here, 5e-7 of
    the depth), exactly for a multi-step one, which the Pipeline runs one sample at a time."""
    samples = [sample(seed=i) for i in range(3)]
    images, sparse = np.stack([s[0] for s in samples]), np.stack([s[1] for s in samples])
    for name in ("ssd", "e2e-ls", "marigold-ls"):
        sampling = Sampling(2, 2, 3) if methods.get(name).multistep else None
        pipe = Pipeline.from_checkpoint(ckpt, processing_resolution=16, method=name, sampling=sampling)
        singles = [pipe.predict(*s) for s in samples]
        depth = pipe(images, sparse)
        assert depth.shape == (3, 20, 28) and depth.dtype == np.float32, name
        listed = pipe.predict_batch(list(images), list(sparse))
        as_float = pipe.predict_batch(images.astype(np.float32) / 255, sparse)  # float images in [0, 1]
        for batch in (listed, as_float):
            assert _batch_error(batch, singles) <= 1e-5, name
        assert float(np.abs(depth - np.stack([p.depth for p in listed])).max()) == 0.0, name
        one = pipe(images[:1], sparse[:1])
        assert one.shape == (1, 20, 28) and float(np.abs(one[0] - singles[0].depth).max()) == 0.0, name
        batch_sizes = sorted({shapes[0][0] for shapes, _ in pipe._compiled})  # the rgb argument's B, per forward
        assert batch_sizes == ([1, 3] if pipe.runner.batches else [1]), name
        if name == "marigold-ls":
            assert _batch_error(listed, singles) == 0.0
    assert [n for n in methods.names() if methods.get(n).batches] == ["ssd", "e2e-ls"]
    # An early-fusion variant whose condition is completed on the host, sample by sample.
    params, config = variants.from_late_fusion(*tiny_model(), "frozen_vae_interpolated")
    pipe = Pipeline(params, config, processing_resolution=16)
    assert _batch_error(pipe.predict_batch(images, sparse), [pipe.predict(*s) for s in samples]) <= 1e-5


def test_a_short_batch_padded_to_a_compiled_size_reuses_its_forward(ckpt):
    pipe = Pipeline.from_checkpoint(ckpt, processing_resolution=16)
    prepared = [pipe.prepare(*sample(seed=i)) for i in range(3)]
    pipe.run(prepared)
    assert pipe.last_call_compiled
    padded = pipe.run(prepared[:2], pad_to=3)
    assert not pipe.last_call_compiled and len(padded) == 2  # the batch of 3's forward; the copy's output dropped
    alone = pipe.run(prepared[:2])
    assert pipe.last_call_compiled and _batch_error(padded, alone) <= 1e-5


def test_a_batch_names_its_bad_sample(ckpt, caplog, monkeypatch):
    import logging

    from ssd_jax.runtime import memory

    pipe = Pipeline.from_checkpoint(ckpt, processing_resolution=16)
    (a, sa), (b, sb), (c, sc) = (sample(seed=i) for i in range(3))
    small, s_small = sample(h=20, w=24, seed=3)
    with pytest.raises(InputError, match="a batch takes same-size images: sample 2 is 24x20, sample 0 is 28x20"):
        pipe([a, b, small, c], [sa, sb, s_small, sc])
    with pytest.raises(InputError, match="sample 1: sparse depth has 0 valid point"):
        pipe(np.stack([a, b]), np.stack([sa, np.zeros_like(sb)]))
    with pytest.raises(InputError, match="sample 1: sparse depth is 24x20 but the image is 28x20"):
        pipe((a, b), (sa, s_small))
    with pytest.raises(InputError, match="a batch of 2 image.s. takes as many sparse maps, got 1"):
        pipe([a, b], [sa])
    with pytest.raises(InputError, match=r"a batch's sparse maps must be a list or an array \[B, H, W\], got shape \[20, 28\]"):
        pipe([a, b], sa)
    with pytest.raises(InputError, match="the batch is empty"):
        pipe([], [])
    with pytest.raises(InputError, match="a batch takes samples of one input and processing size: sample 1 is 24x20"):
        pipe.run([pipe.prepare(a, sa), pipe.prepare(small, s_small)])
    # A fit that extrapolates below zero: warned about, naming the sample of the batch.
    two = np.zeros_like(sb)
    two[2, 3], two[15, 20] = 0.5, 9.0
    with caplog.at_level(logging.WARNING):
        pipe([a, b], [sa, two])
    assert "sample 1: the scale and shift fitted to 2 sparse point(s) give negative depth" in caplog.text
    assert "sample 0:" not in caplog.text
    # A batch whose forward does not fit: the advice includes the batch size.
    per_sample = 16 * 16 * (8 + 3) * 4  # the first activation of one 16x16 sample, float32
    monkeypatch.setattr(memory, "free_bytes", lambda device: 2 * per_sample)
    with pytest.raises(InputError, match="the forward for a batch of 3 needs more than .* lower the batch size or the "
                                         "processing resolution"):
        pipe([a, b, c], [sa, sb, sc])
    monkeypatch.undo()
    monkeypatch.setattr(memory, "shortfall", lambda compiled, device: (2**31, 2**30))  # when it compiles
    with pytest.raises(InputError, match=r"the forward for a batch of 3 needs 2.0 GiB beyond the weights, and 1.0 GiB are "
                                         "free: lower the processing resolution or the batch size"):
        pipe([a, b, c], [sa, sb, sc])


def test_the_registries_list_each_method_and_variant_once():
    assert methods.names() == ("ssd", "e2e-ls", "marigold-ls", "marigold-optim", "marigold-dc")
    assert [n for n in methods.names() if methods.get(n).differentiates] == ["marigold-dc"]
    assert all(methods.get(n).summary for n in methods.names())
    with pytest.raises(ValueError, match="method must be one of ssd, e2e-ls"):
        methods.get("nope")
    assert set(variants.REGISTRY) == set(VARIANTS)
    assert variants.EARLY_FUSION == ("frozen_vae_sparse", "frozen_vae_interpolated", "conditional_encoder")
    assert variants.INTERPOLATED == ("frozen_vae_interpolated",)
    assert variants.trained_groups("conditional_encoder") == ("unet", "conditional_encoder")
    assert variants.frozen_groups("late_fusion") == ("vae_encoder", "text_embedding")
    assert Sampling(ensemble=3).for_method("marigold-ls").ensembling == "marigold"
    assert Sampling(ensemble=3).for_method("marigold-dc").ensembling == "points"
    with pytest.raises(InputError, match="marigold-dc combines its members"):
        Sampling(ensembling="marigold").for_method("marigold-dc")


class ZeroCondition(methods.Method):
    """A toy method, as a user would add one: Marigold-SSD with an empty condition (no points
    given to D_C), the fit to the points as usual. One class, registered; nothing else changes."""

    name = "ssd-zero-condition"
    summary = "Marigold-SSD with no points in the condition, then least squares"

    def build(self):
        model = self.model

        def forward(params, rgb, sparse, valid, crop=None):
            zeros = jnp.zeros(rgb.shape[:3])
            rel = model.relative_depth(params, rgb, model.condition_from_points(zeros, zeros > 0))
            return fit_relative(rel, sparse, valid, crop)

        return [jax.jit(forward, static_argnames=("crop",))]

    def arguments(self, inputs):
        return inputs.rgb, jnp.asarray(inputs.sparse), jnp.asarray(inputs.valid)


def test_a_new_method_is_one_class_and_its_registration(ckpt):
    methods.register(ZeroCondition)
    try:
        assert "ssd-zero-condition" in methods.names()
        img, sparse = sample(seed=1)
        # From a checkpoint, through the base class's checks: with the model's random fusion convs
        # the points in the condition matter, so the toy differs from ssd.
        toy = Pipeline.from_checkpoint(ckpt, processing_resolution=0, method="ssd-zero-condition")(img, sparse)
        assert np.abs(toy - Pipeline.from_checkpoint(ckpt, processing_resolution=0)(img, sparse)).max() > 1e-3
        # With the fusion convs zero (as initialised) D_C is D and the condition cannot matter: the same.
        params, config = tiny_model(fusion=0.0)
        without = Pipeline(params, config, processing_resolution=0, method="ssd-zero-condition")(img, sparse)
        np.testing.assert_allclose(without, Pipeline(params, config, processing_resolution=0)(img, sparse), atol=1e-5)
        with pytest.raises(ValueError, match="registered twice"):
            methods.register(ZeroCondition)
    finally:
        methods.REGISTRY.pop("ssd-zero-condition", None)


def test_a_checkpoint_meta_is_read_once_per_load(ckpt, monkeypatch):
    """Counted where any Python code reads a file: ``Path.read_text`` / ``read_bytes`` and ``open``."""
    import builtins
    import pathlib

    reads = []
    meta = ckpt / "meta" / "metadata"

    def counting(original):
        def read(path, *args, **kwargs):
            if isinstance(path, (str, Path)) and Path(path).resolve() == meta.resolve():
                reads.append(original.__name__)
            return original(path, *args, **kwargs)
        return read

    for owner, name in ((pathlib.Path, "read_text"), (pathlib.Path, "read_bytes"), (builtins, "open")):
        monkeypatch.setattr(owner, name, counting(getattr(owner, name)))
    Pipeline.from_checkpoint(ckpt, method="marigold-ls", sampling=Sampling(2))
    assert len(reads) == 1, reads


def test_methods_refuse_what_they_cannot_run(ckpt, tmp_path):
    params, config = tiny_model()
    trained = save_checkpoint(tmp_path / "trained", params, config, decoder_is_vae=False)
    for name in ("e2e-ls", "marigold-ls"):
        with pytest.raises(checkpoint.CheckpointError, match=f"has no plain VAE decoder, so {name} cannot run"):
            Pipeline.from_checkpoint(trained, method=name)
    unrecorded = save_checkpoint(tmp_path / "old", params, dataclasses.replace(config, prompt_padding=None),
                                 decoder_is_vae=True)
    with pytest.raises(checkpoint.CheckpointError, match="recorded how the empty prompt was tokenised"):
        Pipeline.from_checkpoint(unrecorded, method="marigold-dc")
    early, early_config = variants.from_late_fusion(params, config, "frozen_vae_sparse")
    with pytest.raises(ValueError, match="frozen_vae_sparse model .* runs as ssd"):
        Pipeline(early, early_config, method="e2e-ls")


def test_size_options_are_one_argparse_type(capsys):
    p = argparse.ArgumentParser(prog="x")
    p.add_argument("--size", type=size_arg(8), default="64x32")
    p.add_argument("--sizes", type=sizes_arg())
    assert p.parse_args([]).size == (32, 64) and p.parse_args(["--sizes", "3x2,5x4"]).sizes == [(2, 3), (4, 5)]
    for bad, why in (("12x8", "must be a multiple of 8"), ("640", "is not WxH"), ("0x8", "must be positive")):
        with pytest.raises(SystemExit) as e:
            p.parse_args(["--size", bad])
        assert e.value.code == 2
        assert f"x: error: argument --size: size '{bad}' {why}" in capsys.readouterr().err
    v = argparse.ArgumentParser(prog="v")
    v.add_argument("--variants", type=variants.variants_arg(variants.EARLY_FUSION), default="frozen_vae_sparse")
    assert v.parse_args([]).variants == ["frozen_vae_sparse"]
    with pytest.raises(SystemExit) as e:
        v.parse_args(["--variants", "late_fusion"])
    assert e.value.code == 2 and "v: error: argument --variants: late_fusion: each must be one of frozen_vae_sparse" in \
        capsys.readouterr().err


@pytest.mark.cli
def test_the_inference_cli_runs_in_a_real_process(ckpt, tmp_path):
    img, sparse = sample()
    from PIL import Image

    Image.fromarray(img).save(tmp_path / "a.png")
    np.save(tmp_path / "a.npy", sparse)
    r = subprocess.run([sys.executable, "-m", "ssd_jax.infer", "--checkpoint", str(ckpt), "--image", str(tmp_path / "a.png"),
                        "--sparse", str(tmp_path / "a.npy"), "--out", str(tmp_path / "d.npy"), "--processing-resolution", "16"],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    expected = Pipeline.from_checkpoint(ckpt, processing_resolution=16)(img, sparse)
    np.testing.assert_allclose(np.load(tmp_path / "d.npy"), expected, atol=1e-5)


def test_only_orbax_reads_abandoned_after_a_failed_restore_are_kept_quiet():
    """asyncio logs a task garbage-collected with its exception unretrieved; those of Orbax's reads
    after a failed restore are dropped (the tool names the failure in one line), any other is kept."""
    import logging

    from ssd_jax.runtime.cli_logging import HideAbandonedReads

    def record(filename):
        scope = {}
        exec(compile("def read():\n    raise ValueError('OUT_OF_RANGE: byte range not valid')\n", filename, "exec"), scope)
        try:
            scope["read"]()
        except ValueError:
            info = sys.exc_info()
        return logging.LogRecord("asyncio", logging.ERROR, __file__, 1, "Task exception was never retrieved\nfuture: <Task>",
                                 None, info)

    hide = HideAbandonedReads()
    assert not hide.filter(record("/venv/site-packages/orbax/checkpoint/_src/serialization/serialization.py"))
    assert hide.filter(record("/venv/site-packages/someone_else/tasks.py"))
    assert hide.filter(logging.LogRecord("asyncio", logging.ERROR, __file__, 1, "another asyncio error", None, None))


def test_a_checkpoint_records_the_resolution_it_was_trained_at_and_the_tools_use_it(tmp_path):
    import json

    params, config = tiny_model()
    trained = save_checkpoint(tmp_path / "trained", params, config, decoder_is_vae=True, processing_resolution=48)
    assert Pipeline.from_checkpoint(trained).processing_resolution == 48  # as train.run's demo export records 64
    assert Pipeline.from_checkpoint(trained, processing_resolution=0).processing_resolution == 0  # the caller's wins
    converted = save_checkpoint(tmp_path / "converted", params, config, decoder_is_vae=True)  # convert records none
    assert Pipeline.from_checkpoint(converted).processing_resolution == 768
    meta_file = Path(trained) / "meta" / "metadata"
    for bad in ("64", 0, True, 10**6):  # an untrusted meta: named, never used
        meta = json.loads(meta_file.read_text())
        meta_file.write_text(json.dumps({**meta, "processing_resolution": bad}))
        with pytest.raises(checkpoint.CheckpointError, match="processing_resolution must be an integer"):
            Pipeline.from_checkpoint(trained)
    with pytest.raises(checkpoint.CheckpointError, match="processing_resolution must be an integer"):
        save_checkpoint(tmp_path / "refused", params, config, processing_resolution=-1)
    assert not (tmp_path / "refused").exists()


def test_the_shipped_sample_is_the_demos_held_out_scene_0():
    from PIL import Image

    from ssd_jax.synthetic import held_out_scene

    rgb, gt, sparse = held_out_scene(0)
    folder = ROOT / "samples" / "room"
    np.testing.assert_array_equal(np.asarray(Image.open(folder / "image.png")), rgb)
    np.testing.assert_array_equal(np.load(folder / "gt.npy"), gt)
    np.testing.assert_array_equal(np.load(folder / "sparse.npy"), sparse)
    assert rgb.shape == (64, 64, 3) and int((sparse > 0).sum()) == 41  # 1% of 4096 pixels
    assert np.all(sparse[sparse > 0] == gt[sparse > 0]) and 1.0 < gt[gt > 0].min() < gt.max() < 65.0


def test_the_version_is_the_packages():
    import tomllib

    import ssd_jax

    assert ssd_jax.__version__ == tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]


def test_a_train_run_workdir_given_as_the_checkpoint_points_at_its_export(ckpt, tmp_path):
    import shutil

    shutil.copytree(ckpt, tmp_path / "demo" / "export")
    with pytest.raises(checkpoint.CheckpointError, match="looks like a train.run workdir: its inference checkpoint is "
                                                         f"{tmp_path / 'demo' / 'export'}"):
        Pipeline.from_checkpoint(tmp_path / "demo")
