"""`python -m convert` then `python -m ssd_jax.infer` end to end, the reverse export, and errors."""

import dataclasses
import json
import logging
import re
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from convert.__main__ import main as convert_main
from convert.make_random import make_random_pipeline
from convert.text_embedding import empty_prompt_embedding
from ssd_jax.checkpoint import CheckpointError, load_checkpoint
from ssd_jax.infer import main as infer_main
from ssd_jax.pipeline import InputError, Pipeline

pytestmark = pytest.mark.cli


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    make_random_pipeline(d / "src", tiny=True, conditional_decoder=True)
    assert convert_main(["--src", str(d / "src"), "--out", str(d / "ckpt")]) == 0
    rng = np.random.default_rng(0)
    (d / "imgs").mkdir()
    (d / "sparse").mkdir()
    for name, (h, w) in {"a": (30, 45), "b": (37, 29)}.items():
        Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(d / "imgs" / f"{name}.png")
        sp = np.where(rng.uniform(size=(h, w)) < 0.08, rng.uniform(1, 8, (h, w)), 0).astype(np.float32)
        np.save(d / "sparse" / f"{name}.npy", sp)
    return d


def test_convert_then_infer_end_to_end_repeatable(setup, tmp_path):
    d = setup
    cmd = [sys.executable, "-m", "ssd_jax.infer", "--checkpoint", str(d / "ckpt"), "--image", str(d / "imgs" / "a.png"),
           "--sparse", str(d / "sparse" / "a.npy"), "--processing-resolution", "64"]
    for i in range(2):
        r = subprocess.run(cmd + ["--out", str(tmp_path / f"run{i}.npy"), "--vis", str(tmp_path / f"run{i}.png")],
                           capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
    a, b = np.load(tmp_path / "run0.npy"), np.load(tmp_path / "run1.npy")
    assert a.shape == (30, 45) and a.dtype == np.float32 and np.all(np.isfinite(a))
    np.testing.assert_array_equal(a, b)
    vis = np.asarray(Image.open(tmp_path / "run0.png"))
    # A figure: the 45x30 map upscaled 9x (256 px or more on its short side) and its colour bar.
    assert vis.shape[0] >= 30 * 9 and vis.shape[1] > 45 * 9 + 60 and vis.dtype == np.uint8


def test_infer_folder_mode(setup, tmp_path):
    d = setup
    assert infer_main(["--checkpoint", str(d / "ckpt"), "--image", str(d / "imgs"), "--sparse", str(d / "sparse"),
                       "--out", str(tmp_path / "out"), "--vis", str(tmp_path / "vis"), "--processing-resolution", "32"]) == 0
    assert np.load(tmp_path / "out" / "b.npy").shape == (37, 29)
    assert (tmp_path / "vis" / "a.png").is_file()


def test_infer_e2e_ls_needs_the_plain_decoder(setup, tmp_path, capsys):
    """--method e2e-ls runs on a fresh conversion (as SSD does there) and refuses a trained D_C."""
    d = setup
    args = ["--image", str(d / "imgs" / "a.png"), "--sparse", str(d / "sparse" / "a.npy"), "--processing-resolution", "32"]
    assert infer_main(["--checkpoint", str(d / "ckpt"), *args, "--out", str(tmp_path / "x.npy"), "--method", "e2e-ls"]) == 2
    assert "fine-tuned Marigold-SSD checkpoint" in capsys.readouterr().err and not (tmp_path / "x.npy").exists()
    make_random_pipeline(tmp_path / "e2e", tiny=True, seed=4)
    assert convert_main(["--src", str(tmp_path / "e2e"), "--out", str(tmp_path / "e2e_ckpt")]) == 0
    for method in ("ssd", "e2e-ls"):
        assert infer_main(["--checkpoint", str(tmp_path / "e2e_ckpt"), *args, "--out", str(tmp_path / f"{method}.npy"),
                           "--method", method]) == 0
    np.testing.assert_allclose(np.load(tmp_path / "e2e-ls.npy"), np.load(tmp_path / "ssd.npy"), rtol=1e-5, atol=1e-5)
    # Marigold + LS from the same Marigold-style folder: seeded, so the same command gives the same map.
    mls = ["--checkpoint", str(tmp_path / "e2e_ckpt"), *args, "--method", "marigold-ls", "--steps", "2", "--ensemble", "2"]
    for i in (0, 1):
        assert infer_main([*mls, "--out", str(tmp_path / f"mls{i}.npy")]) == 0
    a = np.load(tmp_path / "mls0.npy")
    assert a.shape == (30, 45) and np.all(np.isfinite(a))
    np.testing.assert_array_equal(a, np.load(tmp_path / "mls1.npy"))
    assert infer_main([*mls, "--seed", "7", "--out", str(tmp_path / "mls7.npy")]) == 0
    assert np.abs(np.load(tmp_path / "mls7.npy") - a).max() > 1e-4  # another x_T
    capsys.readouterr()
    assert infer_main([*mls, "--steps", "0", "--out", str(tmp_path / "bad.npy")]) == 2
    assert "--steps must be an integer in [1, 100000], got 0" in capsys.readouterr().err
    assert infer_main([*mls, "--steps", "5000", "--out", str(tmp_path / "bad.npy")]) == 2
    assert "sampling steps must be in [1, 1000], got 5000" in capsys.readouterr().err
    assert infer_main([*mls, "--checkpoint", str(d / "ckpt"), "--out", str(tmp_path / "bad.npy")]) == 2
    assert "so marigold-ls cannot run from it; convert the Marigold folder itself" in capsys.readouterr().err
    # Marigold-DC from the same folder: the guided loop, end to end.
    assert infer_main(["--checkpoint", str(tmp_path / "e2e_ckpt"), *args, "--method", "marigold-dc", "--steps", "2",
                       "--out", str(tmp_path / "dc.npy")]) == 0
    dc = np.load(tmp_path / "dc.npy")
    assert dc.shape == (30, 45) and np.all(np.isfinite(dc)) and np.abs(dc - a).max() > 1e-4
    # Marigold + optim in bfloat16, its two members ensembled as Marigold does; Marigold-DC has only its own ensembling.
    assert infer_main([*mls, "--method", "marigold-optim", "--dtype", "bfloat16", "--out", str(tmp_path / "mo.npy")]) == 0
    mo = np.load(tmp_path / "mo.npy")
    assert mo.shape == (30, 45) and np.all(np.isfinite(mo)) and np.abs(mo - a).max() > 1e-4
    capsys.readouterr()
    assert infer_main([*mls, "--method", "marigold-dc", "--ensembling", "marigold", "--out", str(tmp_path / "x.npy")]) == 2
    assert "--ensembling marigold (members aligned to each other) is for marigold-ls/-optim" in capsys.readouterr().err
    # A checkpoint converted before the sampling options were kept: the multi-step methods refuse it.
    meta_file = tmp_path / "e2e_ckpt" / "meta" / "metadata"
    meta = json.loads(meta_file.read_text())
    meta["config"]["scheduler"] = {k: v for k, v in meta["config"]["scheduler"].items() if k != "timestep_spacing"}
    meta_file.write_text(json.dumps(meta))
    assert infer_main([*mls, "--out", str(tmp_path / "old.npy")]) == 2
    assert "was converted before ssd-jax kept the scheduler's sampling options" in capsys.readouterr().err


def test_embedding_is_the_padded_77_token_clip_output(setup):
    params, config = load_checkpoint(setup / "ckpt")
    emb = np.asarray(params["text_embedding"])
    assert emb.shape == (77, config.text_embedding_dim)
    np.testing.assert_array_equal(emb, empty_prompt_embedding(setup / "src"))
    # The tokens past the 2-token prompt are padding, and they differ from the EOS position.
    assert np.abs(emb[2:] - emb[1]).max() > 0


def test_conditional_decoder_is_ported_not_reinitialised(setup):
    params, _ = load_checkpoint(setup / "ckpt")
    assert np.abs(np.asarray(params["conditional_decoder"]["fusion.0"]["kernel"])).max() > 0


def test_export_then_import_round_trip(setup, tmp_path):
    assert convert_main(["--export", str(setup / "ckpt"), "--out", str(tmp_path / "exported")]) == 0
    for sub in ("vae", "unet", "scheduler", "conditional_decoder"):
        assert (tmp_path / "exported" / sub).is_dir()
    from diffusers import AutoencoderKL, UNet2DConditionModel

    AutoencoderKL.from_pretrained(tmp_path / "exported" / "vae")
    UNet2DConditionModel.from_pretrained(tmp_path / "exported" / "unet")
    assert convert_main(["--src", str(tmp_path / "exported"), "--out", str(tmp_path / "ckpt2"), "--text-embedding",
                         str(tmp_path / "exported" / "text_embedding.npy")]) == 0
    p1, c1 = load_checkpoint(setup / "ckpt")
    p2, c2 = load_checkpoint(tmp_path / "ckpt2")
    assert c1 == c2
    import jax

    for a, b in zip(jax.tree_util.tree_leaves(p1), jax.tree_util.tree_leaves(p2)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert jax.tree_util.tree_structure(p1) == jax.tree_util.tree_structure(p2)


def test_condition_variants_convert_export_and_load(tmp_path, capsys):
    """The paper's 3-channel condition is the default; --condition-mask opts into the 4-channel one;
    a conditional_decoder/ folder brings its own (config.json condition_channels) and a conflicting
    flag is refused; both variants export and come back identical."""
    from ssd_jax.models.conditional_decoder import has_condition_mask

    src = tmp_path / "src"
    make_random_pipeline(src, tiny=True, seed=7)
    for flag, mask in (([], False), (["--condition-mask"], True)):
        ckpt = tmp_path / f"ckpt_{mask}"
        assert convert_main(["--src", str(src), "--out", str(ckpt), *flag]) == 0
        params, config = load_checkpoint(ckpt)
        assert config.condition_mask is mask and has_condition_mask(params["conditional_decoder"]) is mask
        out = tmp_path / f"exported_{mask}"
        assert convert_main(["--export", str(ckpt), "--out", str(out)]) == 0
        dc_cfg = json.loads((out / "conditional_decoder" / "config.json").read_text())
        assert dc_cfg["condition_channels"] == (4 if mask else 3)
        assert convert_main(["--src", str(out), "--out", str(tmp_path / f"again_{mask}"), "--text-embedding",
                             str(out / "text_embedding.npy")]) == 0
        p2, c2 = load_checkpoint(tmp_path / f"again_{mask}")
        assert c2 == config
        k1 = params["conditional_decoder"]["condition_encoder"]["conv_in"]["kernel"]
        np.testing.assert_array_equal(k1, p2["conditional_decoder"]["condition_encoder"]["conv_in"]["kernel"])
    assert convert_main(["--src", str(tmp_path / "exported_False"), "--out", str(tmp_path / "clash"), "--condition-mask",
                         "--text-embedding", str(tmp_path / "exported_False" / "text_embedding.npy")]) == 2
    assert "3-channel condition" in capsys.readouterr().err


def test_conditional_decoder_folder_without_condition_channels_reads_as_the_mask_variant(tmp_path):
    """A conditional_decoder/config.json written before the key existed is the 4-channel D_C."""
    from convert.torch_conditional_decoder import TorchConditionalDecoder

    src = tmp_path / "src"
    make_random_pipeline(src, tiny=True, text_encoder=False, conditional_decoder=True, condition_mask=True, seed=9)
    cfg_file = src / "conditional_decoder" / "config.json"
    cfg = json.loads(cfg_file.read_text())
    assert cfg.pop("condition_channels") == 4
    cfg_file.write_text(json.dumps(cfg))
    assert TorchConditionalDecoder.from_pretrained(src / "conditional_decoder").condition_channels == 4
    assert convert_main(["--src", str(src), "--out", str(tmp_path / "ckpt"), "--text-embedding",
                         str(src / "text_embedding.npy")]) == 0
    assert load_checkpoint(tmp_path / "ckpt")[1].condition_mask


def test_checkpoint_of_version_1_loads_as_the_mask_variant(tmp_path):
    """Checkpoints written before the 3-channel condition (meta version 1, no condition_mask) load
    as the mask variant, and their untrained D_C still counts as the plain decoder (e2e-ls)."""
    from ssd_jax.checkpoint import decoder_is_vae
    from ssd_jax.pipeline import Pipeline

    src = tmp_path / "src"
    make_random_pipeline(src, tiny=True, seed=8)
    ckpt = tmp_path / "ckpt"
    assert convert_main(["--src", str(src), "--out", str(ckpt), "--condition-mask"]) == 0
    meta_file = ckpt / "meta" / "metadata"
    meta = json.loads(meta_file.read_text())
    assert meta["version"] == 2 and meta["decoder_is_vae"] is True
    del meta["config"]["condition_mask"], meta["decoder_is_vae"]
    meta_file.write_text(json.dumps({**meta, "version": 1}))
    params, config = load_checkpoint(ckpt)
    assert config.condition_mask is True and decoder_is_vae(ckpt, params)
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)
    sp = np.where(rng.uniform(size=(32, 32)) < 0.1, rng.uniform(1, 9, (32, 32)), 0).astype(np.float32)
    ssd = Pipeline.from_checkpoint(ckpt, processing_resolution=0)(img, sp)
    e2e = Pipeline.from_checkpoint(ckpt, processing_resolution=0, method="e2e-ls")(img, sp)
    np.testing.assert_allclose(e2e, ssd, rtol=1e-5, atol=1e-5)  # D_C == D at init, in either variant


def test_converter_errors(setup, tmp_path, capsys):
    assert convert_main(["--src", str(tmp_path / "nope"), "--out", str(tmp_path / "c")]) == 2
    assert "does not exist" in capsys.readouterr().err
    # No text encoder and no --text-embedding.
    src = tmp_path / "src"
    make_random_pipeline(src, tiny=True, text_encoder=False)
    assert convert_main(["--src", str(src), "--out", str(tmp_path / "c")]) == 2
    assert "--text-embedding" in capsys.readouterr().err
    bad = tmp_path / "bad.npy"
    np.save(bad, np.zeros((77, 16), np.float32))
    assert convert_main(["--src", str(src), "--out", str(tmp_path / "c"), "--text-embedding", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "[T, 32]" in err and "[77, 16]" in err
    # A padding its token count contradicts: "" unpadded is 2 tokens.
    assert convert_main(["--src", str(src), "--out", str(tmp_path / "c"), "--text-embedding",
                         str(src / "text_embedding.npy"), "--prompt-padding", "do-not-pad"]) == 2
    err = capsys.readouterr().err
    assert f"{src / 'text_embedding.npy'} holds a 77-token embedding: an empty prompt tokenised do_not_pad has 2 tokens" in err
    assert not (tmp_path / "c").exists()
    ok = ["--src", str(src), "--out", str(tmp_path / "c"), "--text-embedding", str(src / "text_embedding.npy")]
    assert convert_main(ok) == 0
    assert convert_main(ok) == 2  # refuses to overwrite what a user saved
    assert "exists" in capsys.readouterr().err
    assert convert_main(ok + ["--force"]) == 0


def test_missing_or_foreign_checkpoint(setup, tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        Pipeline.from_checkpoint(tmp_path / "nope")
    with pytest.raises(CheckpointError, match="diffusers folder: convert it first"):
        Pipeline.from_checkpoint(setup / "src")
    (tmp_path / "other" / "params").mkdir(parents=True)
    (tmp_path / "other" / "meta").mkdir()
    (tmp_path / "other" / "meta" / "metadata").write_text(json.dumps({"format": "someone-else"}))
    with pytest.raises(CheckpointError, match="someone-else"):
        Pipeline.from_checkpoint(tmp_path / "other")
    assert infer_main(["--checkpoint", str(tmp_path / "nope"), "--image", "x.png", "--sparse", "x.npy",
                       "--out", str(tmp_path / "o.npy")]) == 2


@pytest.fixture(scope="module")
def pipe(setup):
    return Pipeline.from_checkpoint(setup / "ckpt", processing_resolution=32)


def _sparse(h, w, density=0.1, seed=1):
    rng = np.random.default_rng(seed)
    return np.where(rng.uniform(size=(h, w)) < density, rng.uniform(1, 8, (h, w)), 0).astype(np.float32)


def test_bad_inputs_named(pipe):
    img = np.zeros((20, 30, 3), np.uint8)
    with pytest.raises(InputError, match="sparse depth is 31x20 but the image is 30x20"):
        pipe(img, np.zeros((20, 31), np.float32))
    with pytest.raises(InputError, match="0 valid point"):
        pipe(img, np.zeros((20, 30), np.float32))
    one = np.zeros((20, 30), np.float32)
    one[3, 4] = 2.0
    with pytest.raises(InputError, match="1 valid point"):
        pipe(img, one)
    with pytest.raises(InputError, match="all were NaN/inf/negative"):
        pipe(img, np.full((20, 30), np.nan, np.float32))
    with pytest.raises(InputError, match="shape"):
        pipe(np.zeros((20, 30, 5), np.uint8), _sparse(20, 30))
    with pytest.raises(InputError, match=r"\[0, 1\]"):
        pipe(np.full((20, 30, 3), 3.0, np.float32), _sparse(20, 30))


def test_a_negative_resolution_and_a_non_finite_prediction_are_errors(setup, pipe, tmp_path, capsys, monkeypatch):
    d = setup
    with pytest.raises(InputError, match="processing resolution must be an integer >= 0"):
        pipe(np.zeros((20, 30, 3), np.uint8), _sparse(20, 30), processing_resolution=-32)
    with pytest.raises(InputError, match="processing resolution must be an integer >= 0"):
        Pipeline(pipe.params, pipe.model.config, processing_resolution=-1)
    base = ["--checkpoint", str(d / "ckpt"), "--image", str(d / "imgs" / "a.png"), "--sparse", str(d / "sparse" / "a.npy"),
            "--out", str(tmp_path / "a.npy")]
    assert infer_main([*base, "--processing-resolution", "-32"]) == 2
    assert "--processing-resolution must be >= 0 (0 = native), got -32" in capsys.readouterr().err
    # A NaN in the prediction (e.g. a diverged fine-tune): named, nothing written, exit 1.
    real = Pipeline.run

    def with_nan(self, *a, **k):
        return [dataclasses.replace(p, depth=np.where(np.eye(30, 45) > 0, np.nan, p.depth)) for p in real(self, *a, **k)]

    monkeypatch.setattr(Pipeline, "run", with_nan)
    assert infer_main([*base, "--processing-resolution", "32"]) == 1
    err = capsys.readouterr().err
    assert "a.png: the prediction has 30 non-finite pixel(s); nothing written" in err and not (tmp_path / "a.npy").exists()


def test_a_full_disk_is_one_samples_named_error_and_leaves_no_partial_file(setup, small_disk, capsys):
    d = setup
    disk = small_disk(64)
    (disk / "filler").write_bytes(b"x" * 65536)
    out = disk / "out"
    assert infer_main(["--checkpoint", str(d / "ckpt"), "--image", str(d / "imgs"), "--sparse", str(d / "sparse"),
                       "--out", str(out), "--processing-resolution", "32"]) == 1
    err = capsys.readouterr().err
    for name in ("a", "b"):
        assert f"error: {d / 'imgs' / name}.png: could not write {out / name}.npy (No space left on device)" in err
    assert "2 of 2 sample(s) failed" in err and "Traceback" not in err
    assert list(out.iterdir()) == []


def test_nan_inf_negative_are_missing_with_a_warning(pipe, caplog):
    sp = _sparse(20, 30)
    clean = pipe(np.zeros((20, 30, 3), np.uint8), sp)
    dirty = sp.copy()
    zeros = np.argwhere(sp == 0)[:4]
    for (y, x), v in zip(zeros, [np.nan, np.inf, -3.0, -np.inf]):
        dirty[y, x] = v
    with caplog.at_level(logging.WARNING):
        out = pipe(np.zeros((20, 30, 3), np.uint8), dirty)
    assert "3 NaN/inf and 1 negative" in caplog.text
    np.testing.assert_array_equal(out, clean)


def test_grayscale_rgba_and_odd_sizes(pipe):
    rng = np.random.default_rng(2)
    rgb = rng.integers(0, 256, (21, 35, 3), dtype=np.uint8)
    sp = _sparse(21, 35)
    base = pipe(rgb, sp)
    assert base.shape == (21, 35)  # not a multiple of 8: padded inside, cropped back
    rgba = np.concatenate([rgb, np.full((21, 35, 1), 7, np.uint8)], -1)
    np.testing.assert_array_equal(pipe(rgba, sp), base)
    gray = rgb[..., 0]
    np.testing.assert_array_equal(pipe(gray, sp), pipe(np.repeat(gray[..., None], 3, -1), sp))
    np.testing.assert_allclose(pipe(rgb.astype(np.float32) / 255, sp), base, atol=1e-4)


def test_infer_never_overwrites_an_input_or_an_unforced_output(setup, tmp_path, capsys):
    d = setup
    img, sp = d / "imgs" / "a.png", d / "sparse" / "a.npy"
    before = sp.read_bytes(), img.read_bytes()
    base = ["--checkpoint", str(d / "ckpt"), "--processing-resolution", "32"]
    for extra in (["--image", str(img), "--sparse", str(sp), "--out", str(sp)],
                  ["--image", str(img), "--sparse", str(sp), "--out", str(tmp_path / "o.npy"), "--vis", str(img)],
                  ["--image", str(d / "imgs"), "--sparse", str(d / "sparse"), "--out", str(d / "sparse")]):
        assert infer_main(base + extra + ["--force"]) == 2
        assert "is an input; it will not be overwritten" in capsys.readouterr().err
    assert (sp.read_bytes(), img.read_bytes()) == before and not (tmp_path / "o.npy").exists()

    # --out without .npy: the path written is the path printed.
    assert infer_main(base + ["--image", str(img), "--sparse", str(sp), "--out", str(tmp_path / "x")]) == 0
    assert f"-> {tmp_path / 'x.npy'} (" in capsys.readouterr().out and (tmp_path / "x.npy").is_file()
    # An existing output needs --force; a folder is not a file.
    mine = tmp_path / "mine.npy"
    mine.write_bytes(b"the user's file")
    assert infer_main(base + ["--image", str(img), "--sparse", str(sp), "--out", str(mine)]) == 2
    assert "mine.npy exists; pass --force" in capsys.readouterr().err and mine.read_bytes() == b"the user's file"
    assert infer_main(base + ["--image", str(img), "--sparse", str(sp), "--out", str(mine), "--force"]) == 0
    assert np.load(mine).shape == (30, 45)
    assert infer_main(base + ["--image", str(img), "--sparse", str(sp), "--out", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err
    assert not list(tmp_path.glob(".*.partial"))
    # One sample is read and checked before the model loads: the input's error, not the checkpoint's.
    assert infer_main(["--checkpoint", str(tmp_path / "no_ckpt"), "--image", str(img), "--sparse", str(img),
                       "--out", str(tmp_path / "y.npy")]) == 2
    assert f"sparse depth file {img} is not a .npy array" in capsys.readouterr().err


def test_infer_folder_mode_goes_on_past_a_bad_sample_and_continues_a_run(setup, tmp_path, capsys):
    d = setup
    imgs, sparse = tmp_path / "imgs", tmp_path / "sparse"
    imgs.mkdir(), sparse.mkdir()
    for name in ("a", "b"):
        (imgs / f"{name}.png").write_bytes((d / "imgs" / f"{name}.png").read_bytes())
    (sparse / "a.npy").write_bytes((d / "sparse" / "a.npy").read_bytes())
    (sparse / "b.npy").write_text("not an array")  # unreadable
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(imgs / "c.png")  # no sparse map at all
    args = ["--checkpoint", str(d / "ckpt"), "--image", str(imgs), "--sparse", str(sparse), "--out", str(tmp_path / "out"),
            "--processing-resolution", "32"]
    assert infer_main(args) == 1
    captured = capsys.readouterr()
    assert f"error: {imgs / 'c.png'}: sparse depth file {sparse / 'c.npy'} does not exist" in captured.err
    assert f"{imgs / 'b.png'}:" in captured.err
    assert "2 of 3 sample(s) failed: b.png, c.png (the reasons are above)" in captured.err
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["a.npy"]
    written = (tmp_path / "out" / "a.npy").stat().st_mtime_ns
    assert infer_main(args) == 2 and "a.npy exists; pass --force to replace it or --skip-existing" in capsys.readouterr().err
    assert infer_main(args + ["--skip-existing"]) == 1
    assert "1 of 3 sample(s) already have their outputs: skipped" in capsys.readouterr().out
    assert (tmp_path / "out" / "a.npy").stat().st_mtime_ns == written
    # Adding --vis on a rerun: the samples lacking a PNG are redone with --skip-existing.
    assert infer_main(args + ["--skip-existing", "--vis", str(tmp_path / "vis")]) == 1
    assert (tmp_path / "vis" / "a.png").is_file()
    # Two images of one name would write one output.
    (imgs / "a.jpg").write_bytes((d / "imgs" / "a.png").read_bytes())
    assert infer_main(args + ["--force"]) == 2
    assert "would both write" in capsys.readouterr().err


def test_bad_files_are_named_and_16_bit_images_are_scaled(pipe, tmp_path):
    from ssd_jax.pipeline import prepare_image

    sp = _sparse(20, 30)
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "text.png").write_text("not an image")
    for bad in ("empty.png", "text.png"):
        with pytest.raises(InputError, match=f"image file {tmp_path / bad} is not a readable image"):
            pipe(tmp_path / bad, sp)
    Image.fromarray(np.zeros((20, 30, 3), np.uint8)).save(tmp_path / "img.png")
    np.save(tmp_path / "sp.npy", sp)
    for bad in ("img.png", "empty.png"):  # an image given as the sparse map
        with pytest.raises(InputError, match=f"sparse depth file {tmp_path / bad} is not a .npy array"):
            pipe(tmp_path / "img.png", tmp_path / bad)
    np.savez(tmp_path / "both.npz", a=sp, b=sp)
    with pytest.raises(InputError, match="an .npz archive"):
        pipe(tmp_path / "img.png", tmp_path / "both.npz")
    # 16-bit greyscale PNG: scaled by 1/257 (convert("RGB") would clip everything above 255 to white).
    grey16 = np.linspace(0, 65535, 20 * 30).reshape(20, 30).astype(np.uint16)
    Image.fromarray(grey16).save(tmp_path / "g16.png")
    got = prepare_image(tmp_path / "g16.png")
    want = np.round(grey16 / 257.0).astype(np.uint8).astype(np.float32) / 127.5 - 1.0
    np.testing.assert_array_equal(got[..., 0], want)
    assert np.array_equal(got[..., 0], got[..., 2]) and 0.4 < float((got > 0).mean()) < 0.6


def test_converter_names_every_bad_file(tmp_path, capsys):
    import shutil

    from safetensors.numpy import load_file, save_file

    src = tmp_path / "src"
    make_random_pipeline(src, tiny=True, text_encoder=False, seed=5)
    emb = src / "text_embedding.npy"

    def convert(source=src, embedding=emb):
        code = convert_main(["--src", str(source), "--out", str(tmp_path / "out"), "--text-embedding", str(embedding)])
        return code, capsys.readouterr().err

    def variant(name, edit):
        d = tmp_path / name
        shutil.copytree(src, d)
        edit(d)
        return d

    cases = {
        "binary config": (variant("bin", lambda d: (d / "unet" / "config.json").write_bytes(b"\x89PNG\x00\xff")),
                          "unet/config.json is not valid JSON"),
        "list config": (variant("list", lambda d: (d / "vae" / "config.json").write_text("[1, 2]")),
                        "vae/config.json holds a JSON list, not an object"),
        "wrong type": (variant("type", lambda d: (d / "vae" / "config.json").write_text(json.dumps(
            {**json.loads((src / "vae" / "config.json").read_text()), "layers_per_block": "two"}))),
            "vae/config.json: VAE config option layers_per_block='two' is not a int"),
        "scheduler list": (variant("sched", lambda d: (d / "scheduler" / "scheduler_config.json").write_text("[]")),
                           "scheduler_config.json holds a JSON list"),
        "scheduler type": (variant("stype", lambda d: (d / "scheduler" / "scheduler_config.json").write_text(
            json.dumps({"beta_start": "small"}))), "scheduler config option beta_start='small' is not a float"),
        "scheduler too short": (variant("short", lambda d: (d / "scheduler" / "scheduler_config.json").write_text(
            json.dumps({"num_train_timesteps": 500}))), "timestep 999 is outside the scheduler's [0, 500)"),
        "zero groups": (variant("zero", lambda d: (d / "vae" / "config.json").write_text(json.dumps(
            {**json.loads((src / "vae" / "config.json").read_text()), "norm_num_groups": 0}))),
            "norm_num_groups=0: every value must be >= 1"),
    }
    for name, (folder, message) in cases.items():
        code, err = convert(folder)
        assert code == 2 and message in err and "Traceback" not in err, (name, err)
    (tmp_path / "emb.txt").write_text("not an array")
    np.save(tmp_path / "int_emb.npy", np.zeros((77, 32), np.int64))
    for bad, message in ((tmp_path / "emb.txt", "is not a .npy array"), (tmp_path / "int_emb.npy", "must hold a float")):
        code, err = convert(embedding=bad)
        assert code == 2 and message in err, err

    def poison(d):
        weights = next((d / "unet").glob("*.safetensors"))
        state = load_file(weights)
        key = sorted(state)[0]
        state[key] = state[key].copy()
        state[key].flat[0] = np.nan
        save_file(state, weights)

    code, err = convert(variant("nan", poison))
    assert code == 2 and "NaN or inf in 1 tensor(s)" in err, err
    assert not (tmp_path / "out").exists()


def test_an_input_too_large_for_free_memory_is_refused_before_it_runs(setup, monkeypatch, caplog):
    from ssd_jax.runtime import memory

    assert memory.free_bytes(__import__("jax").devices()[0]) > 0
    pipe = Pipeline.from_checkpoint(setup / "ckpt", processing_resolution=48)
    monkeypatch.setattr(memory, "free_bytes", lambda device: 1000)  # the input alone does not fit: refused unbuilt
    with pytest.raises(InputError, match=r"at processing size 48x32 the forward needs more than .* GiB \(its first "
                                         r"activation alone\)"):
        pipe(np.zeros((32, 48, 3), np.uint8), _sparse(32, 48))
    monkeypatch.setattr(memory, "free_bytes", lambda device: 500_000)  # it does, the compiled forward does not
    with pytest.raises(InputError, match=r"at processing size 48x32 the forward needs .* GiB beyond the weights"):
        pipe(np.zeros((32, 48, 3), np.uint8), _sparse(32, 48))
    monkeypatch.undo()
    with caplog.at_level(logging.WARNING):
        pipe(np.zeros((32, 48, 3), np.uint8), _sparse(32, 48) * 1000)  # millimetres
    assert "looks like millimetres (divide by 1000)" in caplog.text


def test_marigold_dc_recomputes_d_only_where_its_activations_do_not_fit(setup, monkeypatch):
    """The pipeline compiles the guided loop with D's activations kept, and only when that does not
    fit in free memory (here: a stand-in figure) with D rematerialised; both give the same map."""
    from ssd_jax.pipeline import Sampling
    from ssd_jax.runtime import memory

    params, config = load_checkpoint(setup / "ckpt")
    image, sparse = np.full((32, 48, 3), 90, np.uint8), _sparse(32, 48)
    real = memory.needed_bytes

    def predict(free: int):
        pipe = Pipeline(params, config, processing_resolution=48, method="marigold-dc", sampling=Sampling(steps=2))
        compiled = []
        monkeypatch.setattr(memory, "needed_bytes", lambda c: compiled.append(c) or real(c))
        monkeypatch.setattr(memory, "free_bytes", lambda device: free)
        return pipe(image, sparse), compiled

    fast, compiled = predict(2**50)
    assert len(compiled) == 1  # the first variant (activations kept) fits
    kept_need = real(compiled[0])
    lean, compiled = predict(kept_need - 1)
    assert len(compiled) == 2 and real(compiled[1]) < kept_need  # remat needs less
    np.testing.assert_allclose(lean, fast, rtol=1e-5, atol=1e-5)
    with pytest.raises(InputError, match="the forward needs"):
        predict(1000)


def test_a_sparse_map_in_centimetres_or_millimetres_is_named(caplog):
    from ssd_jax.pipeline import prepare_sparse

    for factor, unit in ((1, None), (100, "centimetres (divide by 100)"), (1000, "millimetres (divide by 1000)")):
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            prepare_sparse(_sparse(32, 48) * factor, (32, 48))  # 1..8 m, a median near 4.5 m
        assert (f"looks like {unit}" in caplog.text) if unit else "looks like" not in caplog.text


def test_a_damaged_checkpoint_is_named_wherever_it_is_loaded(setup, tmp_path, capsys):
    import shutil

    from train.build import build_model
    from train.config import PRESETS, apply_overrides

    truncated = tmp_path / "truncated"
    shutil.copytree(setup / "ckpt", truncated)
    arrays = sorted((p for p in (truncated / "params").rglob("*") if p.is_file() and p.stat().st_size > 1000),
                    key=lambda p: -p.stat().st_size)
    arrays[0].write_bytes(arrays[0].read_bytes()[:100])
    mismatched = tmp_path / "mismatched"
    shutil.copytree(setup / "ckpt", mismatched)
    meta_file = mismatched / "meta" / "metadata"
    meta = json.loads(meta_file.read_text())
    meta["config"]["unet"]["block_out_channels"] = [2 * c for c in meta["config"]["unet"]["block_out_channels"]]
    meta_file.write_text(json.dumps(meta))
    for ckpt, message in ((truncated, "is unreadable: a file is missing or truncated"),
                          (mismatched, "its params do not match the model its meta describes")):
        with pytest.raises(CheckpointError, match=message):
            load_checkpoint(ckpt)
        with pytest.raises(CheckpointError, match=message):  # train --init
            build_model(apply_overrides(PRESETS["paper"], [f"init={ckpt}"]))
        img, sp = setup / "imgs" / "a.png", setup / "sparse" / "a.npy"
        assert infer_main(["--checkpoint", str(ckpt), "--image", str(img), "--sparse", str(sp),
                           "--out", str(tmp_path / "o.npy")]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err


def test_infer_folder_mode_in_batches_gives_what_one_by_one_gives(setup, tmp_path, capsys, monkeypatch):
    """--batch-size 2 in a real process on a folder of two image sizes and a bad sample: each size in
    batches of 2 (a size's last, single image padded to reuse its forward), the bad sample named,
    the rest written; the depths are --batch-size 1's within float rounding."""
    d = setup
    imgs, sparse, gt = tmp_path / "imgs", tmp_path / "sparse", tmp_path / "gt"
    for folder in (imgs, sparse, gt):
        folder.mkdir()
    rng = np.random.default_rng(7)
    sizes = {"a1": (30, 45), "b1": (37, 29), "a2": (30, 45), "a3": (30, 45), "b2": (37, 29), "a4": (30, 45)}
    for name, (h, w) in sizes.items():
        Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(imgs / f"{name}.png")
        np.save(sparse / f"{name}.npy", _sparse(h, w, seed=int(rng.integers(1000))))
        np.save(gt / f"{name}.npy", rng.uniform(1, 8, (h, w)).astype(np.float32))
    one = np.zeros((30, 45), np.float32)
    one[3, 4] = 2.0
    np.save(sparse / "a3.npy", one)  # one point: no fit
    args = ["--checkpoint", str(d / "ckpt"), "--image", str(imgs), "--sparse", str(sparse), "--gt", str(gt),
            "--processing-resolution", "32"]
    r = subprocess.run([sys.executable, "-m", "ssd_jax.infer", *args, "--out", str(tmp_path / "two"), "--batch-size", "2"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 1, r.stderr[-2000:]
    assert f"error: {imgs / 'a3.png'}: sparse depth has 1 valid point(s)" in r.stderr
    assert "1 of 6 sample(s) failed: a3.png" in r.stderr
    lines = {line.split(":")[0]: line for line in r.stdout.splitlines() if line.split(":")[0].endswith(".png")}
    assert sorted(lines) == ["a1.png", "a2.png", "a4.png", "b1.png", "b2.png"]
    for name in ("a1", "a2", "b1", "b2"):  # the first batch of each size compiles its forward
        assert "s per sample, batch of 2, including compilation)" in lines[f"{name}.png"], lines[name + ".png"]
    assert re.search(r"-> \S+ \(\d+\.\d\d s\); against GT", lines["a4.png"])  # padded to 2: a1 and a2's forward
    assert "in batches of up to 2 of one size" in r.stdout
    assert r.stdout.splitlines()[-1].startswith(f"5 of 6 sample(s) written to {tmp_path / 'two'}; mean over them")
    assert infer_main([*args, "--out", str(tmp_path / "one")]) == 1
    for name in lines:  # 1.6e-6: XLA's kernels round in a batch-dependent order (and this process's flags differ: 1.8e-6)
        a, b = np.load(tmp_path / "two" / name.replace(".png", ".npy")), np.load(tmp_path / "one" / name.replace(".png", ".npy"))
        assert float(np.abs(a - b).max() / np.abs(b).max()) <= 1e-5, name
    assert not (tmp_path / "two" / "a3.npy").exists()
    capsys.readouterr()
    assert infer_main([*args, "--out", str(tmp_path / "zero"), "--batch-size", "0"]) == 2
    assert capsys.readouterr().err == "error: --batch-size must be >= 1, got 0\n" and not (tmp_path / "zero").exists()
    # A non-finite prediction (here: the first of each batch's) costs its sample, not its batch's others.
    real = Pipeline.run

    def first_nan(self, samples, pad_to=None):
        out = real(self, samples, pad_to)
        return [dataclasses.replace(out[0], depth=np.full_like(out[0].depth, np.nan)), *out[1:]]

    monkeypatch.setattr(Pipeline, "run", first_nan)
    assert infer_main([*args, "--out", str(tmp_path / "nan"), "--batch-size", "2"]) == 1
    assert sorted(p.name for p in (tmp_path / "nan").iterdir()) == ["a2.npy", "b2.npy"]  # [a1 a2] [a4] [b1 b2]
    assert "4 of 6 sample(s) failed: a1.png, a3.png, a4.png, b1.png" in capsys.readouterr().err
    # A batch whose forward does not fit (the Pipeline's InputError for B > 1): its samples run one at a time.
    def too_big(self, samples, pad_to=None):
        if max(len(samples), pad_to or 0) > 1:
            raise InputError("the forward for a batch of 2 needs 9.0 GiB beyond the weights, and 1.0 GiB are free")
        return real(self, samples, pad_to)

    monkeypatch.setattr(Pipeline, "run", too_big)
    assert infer_main([*args, "--out", str(tmp_path / "alone"), "--batch-size", "2"]) == 1
    err = capsys.readouterr().err
    assert "warning: a batch of 2 did not run (the forward for a batch of 2 needs 9.0 GiB" in err
    assert "1 of 6 sample(s) failed: a3.png" in err
    assert sorted(p.name for p in (tmp_path / "alone").iterdir()) == sorted(n.replace(".png", ".npy") for n in lines)


def test_infer_scores_against_gt_says_what_its_time_includes_and_counts_what_it_wrote(setup, tmp_path, capsys):
    from ssd_jax.depth.metrics import mae_rmse

    d = setup
    (tmp_path / "gt").mkdir()
    rng = np.random.default_rng(5)
    gts = {}
    for name, (h, w) in {"a": (30, 45), "b": (37, 29)}.items():
        gts[name] = np.where(rng.uniform(size=(h, w)) < 0.9, rng.uniform(1, 8, (h, w)), 0).astype(np.float32)
        np.save(tmp_path / "gt" / f"{name}.npy", gts[name])
    args = ["--checkpoint", str(d / "ckpt"), "--processing-resolution", "32"]
    assert infer_main([*args, "--image", str(d / "imgs"), "--sparse", str(d / "sparse"), "--gt", str(tmp_path / "gt"),
                       "--out", str(tmp_path / "out")]) == 0
    lines = capsys.readouterr().out.splitlines()
    scores = [mae_rmse(np.load(tmp_path / "out" / f"{n}.npy"), gts[n])[:2] for n in ("a", "b")]
    for line, name, (mae, rmse) in zip(lines[1:3], ("a", "b"), scores):
        assert line.startswith(f"{name}.png: ") and f"MAE {mae:.3f} m, RMSE {rmse:.3f} m" in line
        assert f"against GT ({gts[name][gts[name] > 0].min():.2f}..{gts[name].max():.2f} m)" in line
    assert "including compilation" in lines[1] and "including compilation" in lines[2]  # two image sizes: two compiles
    assert lines[-1] == (f"2 of 2 sample(s) written to {tmp_path / 'out'}; mean over them against GT: "
                         f"MAE {np.mean([s[0] for s in scores]):.3f} m, RMSE {np.mean([s[1] for s in scores]):.3f} m")
    one = [*args, "--image", str(d / "imgs" / "a.png"), "--sparse", str(d / "sparse" / "a.npy")]
    np.save(tmp_path / "wrong.npy", np.ones((5, 5), np.float32))
    assert infer_main([*one, "--gt", str(tmp_path / "wrong.npy"), "--out", str(tmp_path / "x.npy")]) == 2  # before the model
    assert f"GT {tmp_path / 'wrong.npy'} is float32 [5, 5], not numbers [H, W] on the image's grid [30, 45]" in \
        capsys.readouterr().err
    assert not (tmp_path / "x.npy").exists()
    assert infer_main([*one, "--gt", str(tmp_path / "gt"), "--out", str(tmp_path / "x.npy")]) == 2
    assert "must be a file, as --image is" in capsys.readouterr().err
    assert infer_main([*one, "--vis-points", "--out", str(tmp_path / "x.npy")]) == 2
    assert "give --vis too" in capsys.readouterr().err


def test_a_bad_gt_file_costs_its_score_not_its_depth(setup, tmp_path, capsys):
    import shutil

    d = setup
    (tmp_path / "imgs").mkdir()
    (tmp_path / "gt").mkdir()
    shutil.copy(d / "imgs" / "a.png", tmp_path / "imgs" / "a.png")  # a folder of one image
    np.save(tmp_path / "gt" / "a.npy", np.full((30, 45), 3.0, np.float32))
    args = ["--checkpoint", str(d / "ckpt"), "--processing-resolution", "32", "--image", str(tmp_path / "imgs"),
            "--sparse", str(d / "sparse"), "--gt", str(tmp_path / "gt")]
    assert infer_main([*args, "--out", str(tmp_path / "one")]) == 0
    assert capsys.readouterr().out.splitlines()[-1].startswith(f"1 of 1 sample(s) written to {tmp_path / 'one'}; mean")
    np.save(tmp_path / "gt" / "a.npy", np.ones((3, 3), np.float32))  # now on another grid
    assert infer_main([*args, "--out", str(tmp_path / "two")]) == 2  # one sample: refused before the model loads
    assert "is float32 [3, 3], not numbers [H, W] on the image's grid [30, 45]" in capsys.readouterr().err
    shutil.copy(d / "imgs" / "b.png", tmp_path / "imgs" / "b.png")
    np.save(tmp_path / "gt" / "b.npy", np.full((37, 29), 3.0, np.float32))
    assert infer_main([*args, "--out", str(tmp_path / "three")]) == 1
    out, err = capsys.readouterr()
    assert "(its depth was written, not scored)" in err and out.splitlines()[-1].startswith("2 of 2 sample(s) written")
    assert np.load(tmp_path / "three" / "a.npy").shape == (30, 45)
