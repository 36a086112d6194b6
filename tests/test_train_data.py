"""Loaders read fixtures in the real Hypersim / Virtual KITTI 2 layouts; the grain pipeline."""

import numpy as np
import pytest
from PIL import Image

from train.data.datasets import DataError, Hypersim, VirtualKITTI2
from train.data.loader import sample_sparse, training_iterator
from train.data.synthetic import (
    render_scene,
    write_hypersim_layout,
    write_vkitti_layout,
)


@pytest.fixture(scope="module")
def hypersim_root(tmp_path_factory):
    """Two frames at Hypersim's real 768x1024, depth_plane uint16 mm, Marigold's csv."""
    root = tmp_path_factory.mktemp("hypersim")
    write_hypersim_layout(root, "train", 2, 768, 1024, seed=3)
    return root


@pytest.fixture(scope="module")
def vkitti_root(tmp_path_factory):
    """Two frames at VKITTI2's real 375x1242, depth uint16 cm with sky = 65535."""
    root = tmp_path_factory.mktemp("vkitti")
    write_vkitti_layout(root, 2, 375, 1242, seed=4)
    return root


def test_hypersim_reader(hypersim_root):
    ds = Hypersim(hypersim_root, "train")
    assert len(ds) == 2
    s = ds.load(1)
    assert s["rgb"].shape == (480, 640, 3) and s["rgb"].dtype == np.uint8
    assert s["depth"].shape == (480, 640) and s["depth"].dtype == np.float32
    mm = np.asarray(Image.open(ds.items[1][1]))
    assert mm.dtype == np.uint16 and mm.shape == (768, 1024)
    # Nearest resize: every depth value is one of the stored millimetre values, in metres.
    stored = set(np.unique(mm).tolist())
    assert set(np.unique(np.round(s["depth"] * 1000).astype(int)).tolist()) <= stored
    _, depth_m = render_scene(1, "room", 768, 1024, 3)
    np.testing.assert_allclose(s["depth"][240, 320], depth_m[384, 512], atol=0.05)
    np.testing.assert_array_equal(s["valid"], (s["depth"] > 1e-5) & (s["depth"] < 65))


def test_vkitti_reader_crop_units_and_sky(vkitti_root):
    ds = VirtualKITTI2(vkitti_root)
    s = ds.load(0)
    assert s["rgb"].shape == (352, 1216, 3) and s["depth"].shape == (352, 1216)
    raw = np.asarray(Image.open(ds.items[0][1]))
    assert raw.shape == (375, 1242) and (raw == 65535).any()  # sky stored as 655.35 m
    top, left = 375 - 352, (1242 - 1216) // 2
    np.testing.assert_allclose(s["depth"], raw[top:, left:left + 1216] / 100.0, rtol=1e-6)
    sky = raw[top:, left:left + 1216] == 65535
    assert sky.any() and not s["valid"][sky].any()  # the sky is excluded (>= 80 m)
    assert s["valid"][~sky & (raw[top:, left:left + 1216] < 8000)].all()


def test_missing_and_corrupt_files_named(tmp_path):
    write_hypersim_layout(tmp_path, "train", 3, 24, 32)
    ds = Hypersim(tmp_path, "train", size=None)
    rgb1, depth2 = ds.items[1][0], ds.items[2][1]
    rgb1.write_bytes(b"not a png")
    depth2.unlink()
    with pytest.raises(DataError, match=rgb1.name):
        ds.load(1)
    with pytest.raises(DataError, match=f"missing depth file .*{depth2.name}"):
        ds.load(2)
    with pytest.raises(DataError, match="filename_meta_val.csv"):
        Hypersim(tmp_path, "val")
    with pytest.raises(DataError, match="no Scene"):
        VirtualKITTI2(tmp_path)
    # The pipeline fails naming the file, or counts a skip when asked to.
    it = training_iterator([ds], [1.0], 3, 0, (0.01, 0.05), skip_corrupt=False)
    with pytest.raises(DataError, match="rgb_cam_00_fr0001.png|depth_plane_cam_00_fr0002.png"):
        for _ in range(2):
            next(it)
    it = training_iterator([ds], [1.0], 3, 0, (0.01, 0.05), skip_corrupt=True)
    skipped = sum(int(next(it)["skipped"].sum()) for _ in range(4))
    assert skipped > 0


def test_mixing_sparsity_flip_and_resumable_state(tmp_path):
    write_hypersim_layout(tmp_path / "h", "train", 12, 16, 24)
    write_vkitti_layout(tmp_path / "v", 4, 20, 30)
    sets = [Hypersim(tmp_path / "h", "train", size=None), VirtualKITTI2(tmp_path / "v", crop=False)]
    it = training_iterator(sets, [0.9, 0.1], 2, 0, (0.0016, 0.05))
    shapes = [next(it)["rgb"].shape[1:3] for _ in range(100)]
    assert shapes.count((20, 30)) == 10 and shapes.count((16, 24)) == 90  # 9:1 by whole batches
    state = it.get_state()
    a = [next(it) for _ in range(3)]
    it2 = training_iterator(sets, [0.9, 0.1], 2, 0, (0.0016, 0.05))
    it2.set_state(state)
    b = [next(it2) for _ in range(3)]
    for x, y in zip(a, b):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    batch = a[0]
    assert batch["rgb"].dtype == np.float32 and -1 <= batch["rgb"].min() and batch["rgb"].max() <= 1
    assert not np.any(batch["sparse"] & ~batch["valid"])


def test_processes_load_their_rows_of_the_same_global_batches(tmp_path):
    """Two processes' shares of each global batch, side by side, are one process's batch of both
    (mixed datasets, per-sample randomness and all); the state of either restores under any count."""
    write_hypersim_layout(tmp_path / "h", "train", 12, 16, 24)
    write_vkitti_layout(tmp_path / "v", 4, 20, 30)
    sets = [Hypersim(tmp_path / "h", "train", size=None), VirtualKITTI2(tmp_path / "v", crop=False)]
    whole = training_iterator(sets, [0.9, 0.1], 4, 0, (0.0016, 0.05))
    shares = [training_iterator(sets, [0.9, 0.1], 2, 0, (0.0016, 0.05), share=(i, 2)) for i in range(2)]
    for _ in range(12):
        batch, parts = next(whole), [next(it) for it in shares]
        for k in batch:
            np.testing.assert_array_equal(batch[k], np.concatenate([p[k] for p in parts]))
    assert shares[0].get_state() == shares[1].get_state() == whole.get_state()
    one = training_iterator(sets, [0.9, 0.1], 4, 0, (0.0016, 0.05))
    one.set_state(shares[1].get_state())  # a run of 2 processes resumed in 1
    batch, parts = next(one), [next(it) for it in shares]
    np.testing.assert_array_equal(batch["rgb"], np.concatenate([p["rgb"] for p in parts]))


def test_random_horizontal_flip(tmp_path):
    write_hypersim_layout(tmp_path, "train", 1, 16, 24)
    ds = Hypersim(tmp_path, "train", size=None)
    orig = ds.load(0)["rgb"].astype(np.float32) / 127.5 - 1
    it = training_iterator([ds], [1.0], 1, 0, (0.01, 0.05), hflip=True)
    seen = [next(it)["rgb"][0] for _ in range(24)]
    n_plain = sum(np.array_equal(x, orig) for x in seen)
    n_flip = sum(np.array_equal(x, orig[:, ::-1]) for x in seen)
    assert n_plain + n_flip == 24 and 4 <= n_flip <= 20


def test_sparse_density():
    rng = np.random.default_rng(0)
    valid = np.ones((48, 64), bool)
    valid[:5] = False
    for density in (0.0016, 0.05):
        m = sample_sparse(valid, density, rng)
        assert m.sum() == max(2, round(density * valid.size)) and not (m & ~valid).any()


# ------------------------------------------------------------------------------------------ the paper's training set


def _vkitti_release(root, frames=2, h=375, w=1242):
    """A Virtual KITTI 2 release in its two trees: 2 scenes x (the 5 weather variations, clone and a
    rotated one) x 2 cameras x ``frames`` frames."""
    for s, scene in enumerate(("Scene01", "Scene02")):
        for v, variation in enumerate(("morning", "fog", "rain", "sunset", "overcast", "clone", "15-deg-left")):
            write_vkitti_layout(root, frames, h, w, seed=10 * s + v, scene=scene, variation=variation,
                                cameras=("Camera_0", "Camera_1"), release_trees=True)
    return root


def test_vkitti_takes_the_papers_variations_and_both_cameras(tmp_path):
    root = _vkitti_release(tmp_path, frames=2, h=20, w=30)
    ds = VirtualKITTI2(root, crop=False)
    assert len(ds) == 2 * 5 * 2 * 2  # scenes x weather variations x cameras x frames: not clone, not rotated
    variations = {p[0].relative_to(ds.rgb_root).parts[1] for p in ds.items}
    assert variations == {"morning", "fog", "rain", "sunset", "overcast"}
    assert {p[0].parent.name for p in ds.items} == {"Camera_0", "Camera_1"}
    assert all(d.is_file() and "vkitti_2.0.3_depth" in str(d) for _, d in ds.items)
    one = VirtualKITTI2(root, crop=False, variations=("clone",), cameras=("Camera_1",))
    assert len(one) == 2 * 2 and ds.load(3)["depth"].shape == (20, 30)


def test_hypersim_filename_list(tmp_path):
    write_hypersim_layout(tmp_path, "train", 4, 16, 24)
    full = Hypersim(tmp_path, "train", size=None)
    listing = tmp_path / "filename_list_train_filtered.txt"
    rel = [(r.relative_to(tmp_path / "train"), d.relative_to(tmp_path / "train")) for r, d in full.items]
    listing.write_text("\n".join(f"{r} {d}" for r, d in rel[1:3]) + "\n")
    ds = Hypersim(tmp_path, "train", size=None, filenames=listing)
    assert ds.items == full.items[1:3]
    listing.write_text("just_one_column.png\n")
    with pytest.raises(DataError, match="line 1"):
        Hypersim(tmp_path, "train", filenames=listing)


def test_config_lists_parse():
    from train.config import PRESETS, apply_overrides

    cfg = apply_overrides(PRESETS["paper"], ["vkitti_cameras=Camera_0", "vkitti_variations=fog, rain"])
    assert cfg.vkitti_cameras == ("Camera_0",) and cfg.vkitti_variations == ("fog", "rain")
    assert PRESETS["paper"].vkitti_variations == ("morning", "fog", "rain", "sunset", "overcast")
    assert PRESETS["paper"].vkitti_cameras == ("Camera_0", "Camera_1") and not PRESETS["paper"].condition_mask


def test_data_check_counts_and_lists_every_bad_file(tmp_path, capsys):
    from train.data.check import main as check_main

    hs = tmp_path / "Hypersim" / "processed"
    write_hypersim_layout(hs, "train", 3, 768, 1024)  # 3 frames at the release's size, one scene each
    vk = _vkitti_release(tmp_path / "vkitti2", frames=1)
    argv = ["--hypersim", str(hs), "--vkitti", str(vk), "--no-progress"]
    assert check_main(argv) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("hypersim: 3 samples, 3 scenes, cameras cam_00, depth ")
    assert out[1].startswith("vkitti: 20 samples, 2 scenes, variations fog,morning,overcast,rain,sunset, "
                             "cameras Camera_0,Camera_1, depth ")
    assert len(out) == 2
    # Break four files and one folder: each is named, and the exit code says so.
    ds = Hypersim(hs, "train", size=None)
    ds.items[0][1].unlink()  # missing depth
    ds.items[1][0].write_bytes(ds.items[1][0].read_bytes()[:200])  # truncated image
    Image.fromarray(np.zeros((10, 12), np.uint16)).save(ds.items[2][1])  # mis-sized depth
    vds = VirtualKITTI2(vk)
    vds.items[0][1].write_bytes(b"garbage")  # unreadable depth
    rain_cam1 = vds.rgb_root / "Scene02" / "rain" / "frames" / "rgb" / "Camera_1"
    for p in rain_cam1.iterdir():
        p.unlink()
    rain_cam1.rmdir()  # a whole camera folder of one variation missing (its depth stays)
    assert check_main(argv) == 1
    text = capsys.readouterr().out
    assert text.startswith("hypersim: 3 samples") and "\nvkitti: 19 samples" in text
    assert f"missing depth file {ds.items[0][1]}" in text
    assert f"unreadable image file {ds.items[1][0]}" in text
    assert f"mis-sized depth file {ds.items[2][1]}: 12x10, the release's is 1024x768" in text
    assert f"unreadable depth file {vds.items[0][1]}" in text
    assert f"missing folder {rain_cam1}" in text
    assert "missing image file for " in text and "Scene02/rain/frames/depth/Camera_1/depth_00000.png" in text
    assert check_main(["--vkitti", str(tmp_path / "nowhere"), "--no-progress"]) == 2
