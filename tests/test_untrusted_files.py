"""Careless and hostile files: each size a file claims is checked before anything is allocated, each
path it names stays in its folder, each value is in range, and each problem is one named line."""

import json
import shutil
import time

import numpy as np
import pytest
from numpy.lib import format as npy
from PIL import Image

from convert.__main__ import main as convert_main
from convert.make_random import make_random_pipeline, write_demo_inputs
from eval.prepare import main as prepare_main

pytestmark = pytest.mark.cli


@pytest.fixture(scope="module")
def src(tmp_path_factory):
    """A tiny random-weight Marigold folder (no text encoder: its embedding as a file)."""
    d = tmp_path_factory.mktemp("untrusted") / "src"
    make_random_pipeline(d, tiny=True, text_encoder=False, seed=11)
    write_demo_inputs(d.parent / "demo", 24, 32, 40)
    return d


def _convert(src, out, capsys, *extra):
    t0 = time.perf_counter()
    code = convert_main(["--src", str(src), "--out", str(out), "--text-embedding", str(src / "text_embedding.npy"), *extra])
    err = capsys.readouterr().err
    return code, err, time.perf_counter() - t0


def _edited(src, tmp_path, name, edit):
    d = tmp_path / name
    shutil.copytree(src, d)
    edit(d)
    return d


def _config_edit(sub, file="config.json", **changes):
    def edit(d):
        path = d / sub / file
        path.write_text(json.dumps({**json.loads(path.read_text()), **changes}))
    return edit


def test_sizes_and_values_a_config_claims_are_checked_before_anything_is_built(src, tmp_path, capsys):
    cases = {
        "layers": (_config_edit("vae", layers_per_block=100000), "layers_per_block=100000 is out of range"),
        "widths": (_config_edit("vae", block_out_channels=[100000], down_block_types=["DownEncoderBlock2D"],
                                up_block_types=["UpDecoderBlock2D"]), "block_out_channels=(100000,) is out of range"),
        "in_channels": (_config_edit("unet", in_channels=10**30), "in_channels=" + str(10**30) + " is out of range"),
        "timesteps": (_config_edit("scheduler", "scheduler_config.json", num_train_timesteps=10**12),
                      "num_train_timesteps=1000000000000 is out of range"),
        "beta nan": (_config_edit("scheduler", "scheduler_config.json", beta_end=float("nan")),
                     "beta_end=nan is not a finite number"),
        "beta 5": (_config_edit("scheduler", "scheduler_config.json", beta_end=5.0), "0 < beta_start <= beta_end < 1"),
        "scale nan": (_config_edit("vae", scaling_factor=float("nan")), "scaling_factor=nan is not a finite number"),
        "scale 0": (_config_edit("vae", scaling_factor=0), "scaling_factor=0 must be > 0"),
        "nested": (lambda d: (d / "unet" / "config.json").write_text("[" * 100_000 + "]" * 100_000),
                   "unet/config.json is not valid JSON: nested too deeply"),
        "digits": (lambda d: (d / "unet" / "config.json").write_text('{"in_channels": ' + "9" * 5000 + "}"),
                   "unet/config.json is not valid JSON: Exceeds the limit (4300 digits)"),
        "groups": (_config_edit("unet", norm_num_groups=7), "not divisible by norm_num_groups 7"),
        "padding": (_config_edit("unet", downsample_padding=3), "downsample_padding=3 is not implemented (0 or 1)"),
        "contexts": (_config_edit("unet", cross_attention_dim=[32, 64, 64]), "one context width per block is not"),
    }
    for name, (edit, message) in cases.items():
        code, err, seconds = _convert(_edited(src, tmp_path, name, edit), tmp_path / f"out_{name}", capsys)
        assert code == 2 and message in err, (name, err)
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1 and seconds < 30, (name, err, seconds)
        assert not (tmp_path / f"out_{name}").exists()


def test_weights_files_are_checked_by_their_headers_and_stay_in_their_folder(src, tmp_path, capsys):
    from safetensors.numpy import load_file, save_file

    def float8(d):
        import ml_dtypes

        weights = d / "unet" / "diffusion_pytorch_model.safetensors"
        state = load_file(weights)
        key = sorted(state)[0]
        state[key] = state[key].astype(ml_dtypes.float8_e4m3fn)
        save_file(state, weights)

    def outside_shard(d):
        weights = d / "unet" / "diffusion_pytorch_model.safetensors"
        state = load_file(weights)
        save_file(state, tmp_path / "outside.safetensors")  # the same weights, outside the folder
        weights.unlink()
        index = {"metadata": {}, "weight_map": {k: "../../outside.safetensors" for k in state}}
        (d / "unet" / "diffusion_pytorch_model.safetensors.index.json").write_text(json.dumps(index))

    def pickled_text_encoder(d):
        (d / "text_encoder").mkdir()
        (d / "tokenizer").mkdir()
        (d / "text_encoder" / "pytorch_model.bin").write_bytes(b"\x80\x04\x95 not loaded")

    for name, edit, message in (
            ("float8", float8, "is stored as F8_E4M3; weights are read in F32, F16, BF16, F64"),
            ("shard", outside_shard, "names shard '../../outside.safetensors', which is not a file name in")):
        code, err, _ = _convert(_edited(src, tmp_path, name, edit), tmp_path / f"out_{name}", capsys)
        assert code == 2 and message in err and "Traceback" not in err, (name, err)
    folder = _edited(src, tmp_path, "pickle", pickled_text_encoder)
    code = convert_main(["--src", str(folder), "--out", str(tmp_path / "out_pickle")])
    err = capsys.readouterr().err
    assert code == 2 and "holds pytorch_model.bin: a pickle, which is never loaded" in err, err


def test_checkpoint_meta_is_read_with_its_types(src, tmp_path, capsys):
    from ssd_jax.infer import main as infer_main

    code, err, _ = _convert(src, tmp_path / "ckpt", capsys)
    assert code == 0, err
    image, sparse = src.parent / "demo" / "image.png", src.parent / "demo" / "sparse.npy"
    for name, change, message in (
            ("flag", lambda m: m.update(decoder_is_vae="no"), "decoder_is_vae must be true or false, got 'no'"),
            ("timestep", lambda m: m["config"].update(timestep=999.7), "timestep must be an integer, got 999.7"),
            ("layers", lambda m: m["config"]["vae"].update(layers_per_block=100000), "layers_per_block=100000 is out of range")):
        ckpt = tmp_path / f"ckpt_{name}"
        shutil.copytree(tmp_path / "ckpt", ckpt)
        meta_file = ckpt / "meta" / "metadata"
        meta = json.loads(meta_file.read_text())
        change(meta)
        meta_file.write_text(json.dumps(meta))
        t0 = time.perf_counter()
        code = infer_main(["--checkpoint", str(ckpt), "--image", str(image), "--sparse", str(sparse), "--out",
                           str(tmp_path / f"{name}.npy"), "--processing-resolution", "32", "--method", "e2e-ls"])
        err = capsys.readouterr().err
        assert code == 2 and message in err and time.perf_counter() - t0 < 30, (name, err)


def test_npy_headers_are_checked_against_bounds_and_the_file(tmp_path):
    from ssd_jax.pipeline import InputError, prepare_sparse

    with open(tmp_path / "bomb.npy", "wb") as f:  # claims 10^10 float32, holds 16 bytes
        npy.write_array_header_1_0(f, {"descr": "<f4", "fortran_order": False, "shape": (100_000, 100_000)})
        f.write(b"\0" * 16)
    np.save(tmp_path / "ok.npy", np.ones((4, 4), np.float32))
    (tmp_path / "cut.npy").write_bytes((tmp_path / "ok.npy").read_bytes()[:-4])
    np.save(tmp_path / "objects.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    for name, message in (("bomb", "claims shape (100000, 100000), more than"),
                          ("cut", "(192 bytes), the file holds 188: truncated"),
                          ("objects", "holds Python objects (a pickle)")):
        with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)")):
            prepare_sparse(tmp_path / f"{name}.npy", (4, 4))


def test_images_are_read_upright_and_deep_greyscale_is_read_or_refused_by_name(tmp_path):
    from ssd_jax.pipeline import InputError, prepare_image
    from ssd_jax.runtime.reading import read_rgb

    rng = np.random.default_rng(0)
    upright = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
    stored = np.rot90(upright, k=1)  # a phone's sensor image, stored 90 degrees off with EXIF Orientation 6
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 CW to display"
    Image.fromarray(np.ascontiguousarray(stored)).save(tmp_path / "phone.png", exif=exif)
    np.testing.assert_array_equal(read_rgb(tmp_path / "phone.png"), upright)  # as diffusers' load_image shows it
    with Image.open(tmp_path / "phone.png") as im:
        np.testing.assert_array_equal(prepare_image(im), upright.astype(np.float32) / 127.5 - 1)

    grey = rng.uniform(0, 1, (8, 9)).astype(np.float32)
    Image.fromarray(grey, mode="F").save(tmp_path / "float.tif")
    got = read_rgb(tmp_path / "float.tif")
    np.testing.assert_array_equal(got[..., 0], np.round(grey.astype(np.float64) * 255).astype(np.uint8))
    Image.fromarray((grey * 3).astype(np.float32), mode="F").save(tmp_path / "float3.tif")
    Image.fromarray(np.full((8, 9), 100_000, np.int32), mode="I").save(tmp_path / "int32.tif")
    for name, message in (("float3", "a 32-bit float image with values in"), ("int32", "beyond 16 bits")):
        with pytest.raises(InputError, match=message):
            prepare_image(tmp_path / f"{name}.tif")

    Image.new("L", (20000, 10000)).save(tmp_path / "bomb.png")  # 2e8 pixels: beyond PIL's bomb limit
    with pytest.raises(InputError, match="is refused: Image size"):
        prepare_image(tmp_path / "bomb.png")


def test_release_files_that_are_garbage_are_named(tmp_path, capsys):
    def prepare(dataset, root, *extra):
        code = prepare_main(["--dataset", dataset, "--src", str(root), "--out", str(tmp_path / f"out_{dataset}"), *extra])
        err = capsys.readouterr().err
        assert not (tmp_path / f"out_{dataset}").exists(), dataset  # nothing half-written is left
        return code, err

    nyu = tmp_path / "nyu"
    nyu.mkdir()
    for name in ("nyu_img_gt.h5", "nyu_pred_with_500.h5", "nyu_depth_v2_labeled.mat", "splits.mat"):
        (nyu / name).write_bytes(b"neither HDF5 nor MATLAB")
    ibims = tmp_path / "ibims"
    ibims.mkdir()
    (ibims / "room_01.mat").write_bytes(b"MATLAB garbage" * 20)
    kitti = tmp_path / "kitti" / "val_selection_cropped"
    name = "2011_09_26_drive_0002_sync_image_0000000005_image_02.png"
    for sub in ("image", "velodyne_raw", "groundtruth_depth", "intrinsics"):
        (kitti / sub).mkdir(parents=True)
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(kitti / "image" / name)
    (kitti / "velodyne_raw" / name.replace("_sync_image_", "_sync_velodyne_raw_")).write_bytes(b"\x89PNG garbage")
    (kitti / "groundtruth_depth" / name.replace("_sync_image_", "_sync_groundtruth_depth_")).write_bytes(b"x")
    void = tmp_path / "void" / "void_150"
    void.mkdir(parents=True)
    outside = tmp_path / "outside.png"
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(outside)
    for k in ("image", "sparse_depth", "ground_truth"):
        (void / f"test_{k}.txt").write_text(f"{outside}\n")  # an absolute path out of the release
    code, err = prepare("nyu", nyu, "--protocol", "marigold-dc")
    assert code == 2 and "nyu_img_gt.h5 is not a readable HDF5 file" in err and "Traceback" not in err, err
    for dataset, root, message in (
            ("nyu", nyu, "splits.mat is not a readable MATLAB file"),
            ("ibims", ibims, "room_01.mat is not a readable MATLAB file"),
            ("kitti", tmp_path / "kitti", "is not a readable depth PNG"),
            ("void150", tmp_path / "void", f"VOID list entry '{outside}' points outside the release")):
        code, err = prepare(dataset, root)
        assert code == 2 and message in err and "Traceback" not in err, (dataset, err)
    for sub, kind in (("velodyne_raw", "_sync_velodyne_raw_"), ("groundtruth_depth", "_sync_groundtruth_depth_")):
        Image.fromarray(np.zeros((8, 8), np.uint16)).save(kitti / sub / name.replace("_sync_image_", kind))
    (kitti / "intrinsics" / name.replace(".png", ".txt")).write_text("7 a matrix? no\n")
    code, err = prepare("kitti", tmp_path / "kitti")
    assert code == 2 and "is not a camera matrix" in err, err


def test_training_lists_are_read_or_named_and_stay_in_their_folder(tmp_path):
    from train.data.datasets import DataError, Hypersim

    split = tmp_path / "hs" / "train"
    split.mkdir(parents=True)
    (split / "filename_meta_train.csv").write_bytes(b"\x00\xff\xfe binary \x00" * 50)
    with pytest.raises(DataError, match="is not a readable CSV file"):
        Hypersim(tmp_path / "hs")
    (split / "filename_meta_train.csv").write_text("rgb_path,depth_path\n../../../etc/passwd,a.png\n")
    with pytest.raises(DataError, match=r"line 2 names '../../../etc/passwd', not a file inside"):
        Hypersim(tmp_path / "hs")
    (tmp_path / "list.txt").write_text("/etc/hostname a.png\n")
    with pytest.raises(DataError, match="line 1 names '/etc/hostname'"):
        Hypersim(tmp_path / "hs", filenames=tmp_path / "list.txt")


def test_a_checkpoint_array_claiming_more_than_its_model_is_not_read(src, tmp_path, capsys):
    """An array's stored metadata (zarr, as Orbax writes without OCDBT) may claim gigabytes in a
    file of kilobytes: it is refused from the metadata, before the restore allocates it."""
    import orbax.checkpoint as ocp

    from ssd_jax.checkpoint import CheckpointError, load_checkpoint

    code, err, _ = _convert(src, tmp_path / "ckpt", capsys)
    assert code == 0, err
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as c:
        r = c.restore((tmp_path / "ckpt").resolve(), args=ocp.args.Composite(params=ocp.args.StandardRestore(),
                                                                              meta=ocp.args.JsonRestore()))
    handler = ocp.CompositeCheckpointHandler(params=ocp.StandardCheckpointHandler(use_ocdbt=False),
                                             meta=ocp.JsonCheckpointHandler())
    with ocp.Checkpointer(handler) as c:
        c.save((tmp_path / "zarr").resolve(), args=ocp.args.Composite(params=ocp.args.StandardSave(r["params"]),
                                                                      meta=ocp.args.JsonSave(r["meta"])))
    params, _ = load_checkpoint(tmp_path / "zarr")  # this layout loads as it is
    assert params["text_embedding"].shape == (77, 32) and params["text_embedding"].flags.writeable
    zarray = tmp_path / "zarr" / "params" / "text_embedding" / ".zarray"
    meta = json.loads(zarray.read_text())
    zarray.write_text(json.dumps({**meta, "shape": [7_700_000, 32], "chunks": [7_700_000, 32]}))  # 0.9 GiB claimed
    with pytest.raises(CheckpointError, match=r"array text_embedding claims shape \(7700000, 32\) \(246400000 "
                                              r"elements\), more than the model its meta describes holds \(2464\)"):
        load_checkpoint(tmp_path / "zarr")


def test_a_prepared_sets_protocol_and_a_releases_names_are_checked(tmp_path, capsys):
    from eval.layout import EvalSet, LayoutError

    assert prepare_main(["--dataset", "synthetic", "--out", str(tmp_path / "s"), "--count", "1", "--size", "32x24"]) == 0
    meta = json.loads((tmp_path / "s" / "meta.json").read_text())
    for change, message in (({"eval_resize": [20000, 20000]}, "eval_resize 20000x20000 is beyond 4x the 32x24 image"),
                            ({"eval_crop": [10, 0, 24, 32]}, "eval_crop 32x24 at (top 10, left 0) does not fit")):
        (tmp_path / "s" / "meta.json").write_text(json.dumps({**meta, "protocol": {**meta["protocol"], **change}}))
        with pytest.raises(LayoutError, match=message.replace("(", r"\(").replace(")", r"\)")):
            EvalSet(tmp_path / "s").load("0000")

    scans = tmp_path / "scans" / "scene0000_00"  # one frame listed twice, in ScanNet's two namings
    for sub in ("color", "depth"):
        (scans / sub).mkdir(parents=True)
    Image.fromarray(np.zeros((480, 640, 3), np.uint8)).save(scans / "color" / "343.jpg")
    Image.fromarray(np.full((480, 640), 1000, np.uint16)).save(scans / "depth" / "343.png")
    (tmp_path / "split.txt").write_text("scene0000_00/343\nscene0000_00/0343\n")
    code = prepare_main(["--dataset", "scannet", "--src", str(tmp_path / "scans"), "--split", str(tmp_path / "split.txt"),
                         "--out", str(tmp_path / "sn")])
    assert code == 2 and "two samples of the release are named 'scene0000_00_343'" in capsys.readouterr().err
    assert not (tmp_path / "sn").exists()
    for extra, message in ((["--num-points", "0"], "--num-points must be >= 1"), (["--count", "-3"], "--count must be >= 1"),
                           (["--size", "60000x60000"], "at most 4096 pixels on a side")):
        with pytest.raises(SystemExit) as e:
            prepare_main(["--dataset", "synthetic", "--out", str(tmp_path / "x"), *extra])
        assert e.value.code == 2 or message in str(e.value.code), extra
        assert message in capsys.readouterr().err + str(e.value.code), extra
