"""The paper's fusion ablation variants (ssd_jax.variants): parity with the torch reference through
convert's import and export, the widened UNet's init, what each trains, the interpolated condition
in the data pipeline, checkpoints and the pipeline."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from diffusers import AutoencoderKL as TorchVAE
from diffusers import UNet2DConditionModel as TorchUNet

from convert.make_random import make_random_pipeline
from convert.pipeline_folder import export_pipeline, import_pipeline
from convert.torch_early_fusion import TorchConditionalEncoder, TorchEarlyFusion
from convert.torch_models import to_nchw
from ssd_jax import variants
from ssd_jax.checkpoint import CheckpointError, load_checkpoint
from ssd_jax.depth.interpolation import barycentric_interpolate, interpolate_batch
from ssd_jax.model import SSDModel
from ssd_jax.params import split_params
from ssd_jax.pipeline import Pipeline
from ssd_jax.training.optim import make_optimizer, peak_lrs
from ssd_jax.training.step import make_train_step
from train.build import build_model
from train.config import PRESETS, TrainConfig
from train.data.loader import LoadAugment

EARLY = variants.EARLY_FUSION


def torch_reference(folder, variant, alpha_bar):
    enc = folder / "conditional_encoder"
    return TorchEarlyFusion(TorchVAE.from_pretrained(folder / "vae").eval(), TorchUNet.from_pretrained(folder / "unet").eval(),
                            TorchConditionalEncoder.from_pretrained(enc) if enc.is_dir() else None,
                            torch.from_numpy(np.load(folder / "text_embedding.npy")), alpha_bar,
                            interpolated=variant in variants.INTERPOLATED).eval()


def inputs(seed=0, b=2, h=32, w=40, density=0.08):
    rng = np.random.default_rng(seed)
    rgb = rng.uniform(-1, 1, (b, h, w, 3)).astype(np.float32)
    valid = rng.uniform(size=(b, h, w)) < density
    sparse = np.where(valid, rng.uniform(0.5, 20, (b, h, w)), 0).astype(np.float32)
    return rgb, sparse, valid


@pytest.mark.parity
@pytest.mark.parametrize("variant", EARLY)
def test_variant_matches_torch_through_import_export_and_pipeline(tmp_path, variant):
    """Random weights in a folder (the conditional encoder's not E's) -> checkpoint -> export: the
    pipeline on the checkpoint equals the torch reference read from either folder, the export
    imports back exactly, moving the points changes the prediction (the condition is used), and
    the baselines refuse the model."""
    make_random_pipeline(tmp_path / "src", tiny=True, text_encoder=False, variant=variant)
    import_pipeline(tmp_path / "src", tmp_path / "ckpt", tmp_path / "src" / "text_embedding.npy")
    params, config = load_checkpoint(tmp_path / "ckpt")
    assert config.variant == variant and config.unet.in_channels == 12
    assert set(params) == set(variants.groups(variant))
    export_pipeline(tmp_path / "ckpt", tmp_path / "export")
    import_pipeline(tmp_path / "export", tmp_path / "again", tmp_path / "export" / "text_embedding.npy")
    again, config_again = load_checkpoint(tmp_path / "again")
    assert config_again == config
    for (k, a), (_, b) in zip(jax.tree_util.tree_leaves_with_path(params), jax.tree_util.tree_leaves_with_path(again)):
        np.testing.assert_array_equal(a, b, err_msg=jax.tree_util.keystr(k))
    rgb, sparse, valid = inputs(b=1)
    img = ((rgb[0] + 1) * 127.5).round().astype(np.uint8)
    pipe = Pipeline.from_checkpoint(tmp_path / "ckpt", processing_resolution=0)
    ours = pipe.predict(img, sparse[0])
    for folder in ("src", "export"):
        ref = torch_reference(tmp_path / folder, variant, config.scheduler.alpha_bar(config.timestep))
        with torch.no_grad():
            want = ref(to_nchw(img.astype(np.float32)[None] / 127.5 - 1), torch.from_numpy(sparse)).numpy()[0]
        err = float(np.abs(ours.depth - want).max() / np.abs(want).max())
        print(f"VARIANT PARITY tiny {variant} {folder}: {err:.2e}")
        assert err <= 1e-4
    moved = np.where(valid, sparse * 1.7 + np.linspace(0, 5, sparse.shape[2])[None, None], 0).astype(np.float32)
    assert np.abs(pipe.predict(img, moved[0]).relative - ours.relative).max() > 1e-4
    with pytest.raises(CheckpointError, match="early-fusion ablation variant"):
        Pipeline.from_checkpoint(tmp_path / "ckpt", method="e2e-ls")


def test_widened_unet_starts_as_marigold_widens_it():
    """conv_in's 4 new channels copy the depth latent's weights and both copies are halved: on
    ``concat(m, 0, c)`` the widened UNet gives what the late-fusion UNet gives on ``concat(m, c / 2)``."""
    params, config = build_model(TrainConfig())
    wide, wide_config = variants.from_late_fusion(params, config, "frozen_vae_sparse")
    k = np.asarray(params["unet"]["conv_in"]["kernel"])
    kw = np.asarray(wide["unet"]["conv_in"]["kernel"])
    assert kw.shape == (*k.shape[:2], 12, k.shape[3])
    np.testing.assert_array_equal(kw[:, :, :4], k[:, :, :4])
    np.testing.assert_array_equal(kw[:, :, 8:], k[:, :, 4:] / 2)
    rng = np.random.default_rng(1)
    m, c = (jnp.asarray(rng.standard_normal((1, 4, 5, 4)), jnp.float32) for _ in range(2))
    t = jnp.array([999])
    got = SSDModel(wide_config).unet_output(wide, m, jnp.zeros_like(m), t, c)
    want = SSDModel(config).unet_output(params, m, c / 2, t)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
    # E, D and the embedding are the late-fusion model's; the conditional encoder starts as E.
    enc, _ = variants.from_late_fusion(params, config, "conditional_encoder")
    for a, b in zip(jax.tree_util.tree_leaves(enc["conditional_encoder"]), jax.tree_util.tree_leaves(params["vae_encoder"])):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(enc["vae_decoder"]["decoder"]["conv_out"]["kernel"],
                                  params["conditional_decoder"]["decoder"]["conv_out"]["kernel"])


@pytest.mark.training
@pytest.mark.parametrize("variant,trained,lrs", [
    ("late_fusion", {"unet", "conditional_decoder"}, {"unet": 3e-6, "conditional_decoder": 3e-5}),
    ("frozen_vae_sparse", {"unet"}, {"unet": 3e-5}),
    ("frozen_vae_interpolated", {"unet"}, {"unet": 3e-5}),
    ("conditional_encoder", {"unet", "conditional_encoder"}, {"unet": 3e-6, "conditional_encoder": 3e-5}),
])
def test_each_variant_trains_what_the_paper_trains(variant, trained, lrs):
    """The paper's groups and learning rates per variant, and one real step of the early ones that
    no other test trains (late fusion's step is checked against torch in tests/test_train_step.py,
    frozen_vae_interpolated's runs in tests/test_ablation.py): the trained groups change; E, D and
    the embedding are not in the optimizer."""
    assert set(variants.trained_groups(variant)) == trained
    assert peak_lrs(dataclasses.replace(PRESETS["paper"], variant=variant)) == lrs
    if variant in ("late_fusion", "frozen_vae_interpolated"):
        return
    cfg = TrainConfig(variant=variant, steps=3, warmup_steps=0)
    params, config = build_model(cfg)
    model = SSDModel(config)
    trainable, frozen = split_params(params, variant)
    assert set(trainable) == trained and set(frozen) | trained == set(variants.groups(variant))
    tx = make_optimizer(cfg)
    rng = np.random.default_rng(2)
    depth = rng.uniform(1, 9, (2, 32, 32)).astype(np.float32)
    valid = np.ones((2, 32, 32), bool)
    sparse = rng.uniform(size=(2, 32, 32)) < 0.05
    batch = {"rgb": rng.uniform(-1, 1, (2, 32, 32, 3)).astype(np.float32), "depth": depth, "valid": valid, "sparse": sparse}
    if model.interpolates:
        batch["interpolated"] = interpolate_batch(np.where(sparse, depth, 0), sparse)
    step = jax.jit(make_train_step(model, tx))
    new, _, metrics = step(trainable, tx.init(trainable), frozen, jax.tree_util.tree_map(jnp.asarray, batch))
    assert np.isfinite(float(metrics["loss"])) and float(metrics["grad_norm"]) > 0
    for group in trained:
        moved = max(float(np.abs(np.asarray(a) - np.asarray(b)).max())
                    for a, b in zip(jax.tree_util.tree_leaves(new[group]), jax.tree_util.tree_leaves(trainable[group])))
        assert moved > 0, group


def test_interpolated_condition_is_made_in_the_data_workers():
    class One:
        items = [("x", "sample")]

        def __len__(self):
            return 1

        def load(self, i):
            yy, xx = np.mgrid[0:24, 0:32]
            return {"rgb": np.zeros((24, 32, 3), np.uint8), "depth": (2 + yy / 10 + xx / 20).astype(np.float32),
                    "valid": np.ones((24, 32), bool)}

    out = LoadAugment(One(), (0.05, 0.05), False, False, interpolate=True).random_map(0, np.random.default_rng(0))
    want = barycentric_interpolate(np.where(out["sparse"], out["depth"], 0), out["sparse"])
    np.testing.assert_array_equal(out["interpolated"], want)
    inside = out["interpolated"] > 0
    assert inside.mean() > 0.3  # a plane, linearly interpolated: exact inside the hull
    np.testing.assert_allclose(out["interpolated"][inside], out["depth"][inside], rtol=1e-5)
    assert "interpolated" not in LoadAugment(One(), (0.05, 0.05), False, False).random_map(0, np.random.default_rng(0))


def test_density_presets_are_the_papers():
    got = {name: (PRESETS[name].density_min, PRESETS[name].density_max)
           for name in ("paper", "paper_low_density", "paper_density_a", "paper_density_b", "paper_density_c")}
    assert got == {"paper": (0.0016, 0.05), "paper_low_density": (0.0016, 0.005), "paper_density_a": (0.0016, 0.0016),
                   "paper_density_b": (0.0016, 0.0032), "paper_density_c": (0.005, 0.005)}
    for name in ("paper_density_a", "paper_density_b", "paper_density_c"):
        assert dataclasses.replace(PRESETS[name], density_min=0.0016, density_max=0.05, name="paper") == PRESETS["paper"]
    with pytest.raises(ValueError, match="variant must be one of"):
        TrainConfig(variant="early")
    with pytest.raises(ValueError, match="late-fusion"):
        TrainConfig(variant="frozen_vae_sparse", condition_mask=True)


@pytest.mark.training
def test_an_early_variant_starts_from_a_converted_checkpoint_only(tmp_path):
    make_random_pipeline(tmp_path / "e2e", tiny=True, text_encoder=False)
    # D_C's decoder is still the VAE's D
    import_pipeline(tmp_path / "e2e", tmp_path / "e2e_ckpt", tmp_path / "e2e" / "text_embedding.npy")
    params, config = build_model(TrainConfig(model="checkpoint", init=str(tmp_path / "e2e_ckpt"),
                                             variant="conditional_encoder"))
    assert config.variant == "conditional_encoder" and set(params) == set(variants.groups("conditional_encoder"))
    src, _ = load_checkpoint(tmp_path / "e2e_ckpt")
    np.testing.assert_array_equal(params["vae_decoder"]["decoder"]["conv_out"]["kernel"],
                                  src["conditional_decoder"]["decoder"]["conv_out"]["kernel"])
    make_random_pipeline(tmp_path / "ssd", tiny=True, text_encoder=False, conditional_decoder=True)
    # a trained D_C: its D is not the VAE's
    import_pipeline(tmp_path / "ssd", tmp_path / "ssd_ckpt", tmp_path / "ssd" / "text_embedding.npy")
    with pytest.raises(SystemExit, match="fine-tuned Marigold-SSD model"):
        build_model(TrainConfig(model="checkpoint", init=str(tmp_path / "ssd_ckpt"), variant="frozen_vae_sparse"))
    make_random_pipeline(tmp_path / "early", tiny=True, text_encoder=False, variant="frozen_vae_sparse")
    import_pipeline(tmp_path / "early", tmp_path / "early_ckpt", tmp_path / "early" / "text_embedding.npy")
    with pytest.raises(SystemExit, match="is a frozen_vae_sparse model, not frozen_vae_interpolated"):
        build_model(TrainConfig(model="checkpoint", init=str(tmp_path / "early_ckpt"), variant="frozen_vae_interpolated"))
    same, same_config = build_model(TrainConfig(model="checkpoint", init=str(tmp_path / "early_ckpt"),
                                                variant="frozen_vae_sparse"))
    assert same_config.variant == "frozen_vae_sparse"


def test_a_run_stored_before_the_variants_resumes_without_differences():
    from train.config import config_differences, to_dict

    old = {k: v for k, v in to_dict(TrainConfig()).items() if k not in ("variant", "lr_unet_alone")}
    assert config_differences(old, TrainConfig()) == []
    assert config_differences(old, TrainConfig(variant="frozen_vae_sparse")) == ["variant: 'late_fusion' -> 'frozen_vae_sparse'"]
