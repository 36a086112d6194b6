"""eval.prepare on fixtures in each dataset's real raw format; sampling and the LiDAR filter."""

import json

import h5py
import numpy as np
import pytest
from PIL import Image
from scipy.io import savemat

from eval.datasets import NYU_INTRINSICS, nyu_crop_of
from eval.layout import EvalSet
from eval.lidar_filter import filter_lidar_outliers
from eval.prepare import main as prepare_main
from eval.sampling import select_points, sparse_from_gt

RNG = np.random.default_rng(7)


def _png16(path, metres, scale):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.round(metres * scale).astype(np.uint16)).save(path)


def _rgb(path, h, w, fmt=None):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(RNG.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(path, format=fmt)


def _depth(h, w, lo=0.5, hi=8.0, holes=0.2):
    d = RNG.uniform(lo, hi, (h, w))
    return np.where(RNG.uniform(size=(h, w)) < holes, 0.0, d)


def _out(tmp_path, name):
    """An output folder beside the test's release folder (an output inside --src is refused)."""
    return tmp_path.parent / f"{tmp_path.name}_{name}"


def _prepare(dataset, src, out, *extra):
    assert prepare_main(["--dataset", dataset, "--src", str(src), "--out", str(out), *extra]) == 0
    return EvalSet(out)


# ------------------------------------------------------------------------------------------ sampling


def test_sampling_matches_marigold_dc_seeded_shuffle_and_leaves_global_state():
    valid = RNG.uniform(size=(40, 50)) < 0.3
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    mask = select_points(valid, 100)
    np.testing.assert_array_equal(np.random.get_state()[1], before)  # global stream untouched
    idx = np.argwhere(valid)  # Marigold-DC's recipe, literally
    np.random.seed(2024)
    np.random.shuffle(idx)
    ref = np.zeros_like(valid)
    ref[tuple(idx[:100].T)] = True
    np.testing.assert_array_equal(mask, ref)
    assert mask.sum() == 100 and not (mask & ~valid).any()
    np.testing.assert_array_equal(select_points(valid, 100), mask)  # the same points every time
    assert select_points(valid, 10**6).sum() == valid.sum()
    gt = np.where(valid, RNG.uniform(1, 5, valid.shape), 0)
    sp = sparse_from_gt(gt, 50)
    assert (sp > 0).sum() == 50 and np.all(sp[sp > 0] == gt[sp > 0].astype(np.float32))


# ------------------------------------------------------------------------------------------ LiDAR filter


def _filter_loop(d, window=7, th=1.5):
    """The filter as Conti et al. describe it, pixel by pixel (reference for the vectorised one)."""
    r = window // 2
    delta = np.zeros_like(d)
    for y, x in zip(*np.nonzero(d > 0)):
        win = d[max(0, y - r): y + r + 1, max(0, x - r): x + r + 1]
        pos = win[win > 1e-3]
        dmin = pos.min() if pos.size else np.inf
        sl = (slice(max(0, y - r), y + r + 1), slice(max(0, x - r), x + r + 1))
        delta[sl] = np.maximum(delta[sl], d[sl] - dmin)
    return np.where((d > 0) & ~(delta > th), d, 0)


def test_lidar_filter_removes_background_behind_foreground_edge():
    d = np.zeros((30, 40))
    d[10:20:2, 5:15:2] = 5.0  # a foreground object at 5 m
    d[10:20:2, 25:35:2] = 20.0  # a background wall at 20 m, far from the object
    d[15, 16] = 20.0  # a background return seen through the object's edge (2 px from it)
    d[12, 17] = 5.8  # a foreground point 0.8 m behind: kept (< 1.5 m)
    out = filter_lidar_outliers(d)
    assert out[15, 16] == 0
    kept = d.copy()
    kept[15, 16] = 0
    np.testing.assert_array_equal(out, kept)  # everything else survives
    sparse = np.where(RNG.uniform(size=(60, 80)) < 0.15, RNG.uniform(1, 40, (60, 80)), 0)
    np.testing.assert_array_equal(filter_lidar_outliers(sparse), _filter_loop(sparse))
    assert (filter_lidar_outliers(sparse) > 0).sum() < (sparse > 0).sum()  # the random map does lose points
    with pytest.raises(ValueError, match="odd"):
        filter_lidar_outliers(sparse, window=6)


# ------------------------------------------------------------------------------------------ datasets


def _nyu_bundles(folder, img):
    """The sparsity-agnostic-DC bundles for 304x228 images ``img``: GT and 500 hints of it."""
    n, h, w = img.shape[:3]
    gt = np.stack([_depth(h, w) for _ in range(n)]).astype(np.float32)
    hints = np.zeros((n, 1, h, w), np.float32)
    for i in range(n):
        m = select_points(gt[i] > 0, 500)
        hints[i, 0][m] = gt[i][m]
    with h5py.File(folder / "nyu_img_gt.h5", "w") as f:
        f["img"], f["gt"] = img, gt[:, None]
    with h5py.File(folder / "nyu_pred_with_500.h5", "w") as f:
        f["hints"] = hints
    return gt, hints


def test_prepare_nyu_hdf5(tmp_path):
    img = RNG.integers(0, 256, (3, 228, 304, 3), dtype=np.uint8)
    gt, hints = _nyu_bundles(tmp_path, img)
    es = _prepare("nyu", tmp_path, _out(tmp_path, "out"), "--protocol", "marigold-dc")
    assert es.names == ["0000", "0001", "0002"] and es.meta["processing_resolution"] == 768
    assert es.meta["protocol"]["name"] == "marigold-dc" and es.protocol.eval_crop is None
    s = es.load("0001")
    np.testing.assert_array_equal(s.rgb, img[1])
    np.testing.assert_array_equal(s.gt, gt[1])
    np.testing.assert_array_equal(s.sparse, hints[1, 0])
    assert (s.sparse > 0).sum() == 500 and s.gt.shape == (228, 304)
    np.testing.assert_allclose(s.intrinsics, NYU_INTRINSICS)


def _nyu_official(folder, test_ndxs, n_total=6):
    """The official labelled set as released: ``nyu_depth_v2_labeled.mat`` (MATLAB v7.3, i.e. HDF5
    behind a 512-byte MATLAB header; ``images`` stored [N, 3, 640, 480]) and ``splits.mat`` (v5,
    1-based ``testNdxs``). Images are smooth so their 304x228 crops are distinct."""
    yy, xx = np.mgrid[0:480, 0:640].astype(np.float32)
    full = np.stack([np.stack([128 + 100 * np.sin(xx / (20 + 7 * k) + c) * np.cos(yy / (15 + 3 * k))
                               for c in range(3)], -1) for k in range(n_total)]).astype(np.uint8)
    path = folder / "nyu_depth_v2_labeled.mat"
    with h5py.File(path, "w", userblock_size=512) as f:
        f["images"] = np.transpose(full, (0, 3, 2, 1))
        f["depths"] = RNG.uniform(0.5, 9, (n_total, 640, 480)).astype(np.float32)
    with open(path, "r+b") as f:
        f.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2012 HDF5 schema 1.00 .".ljust(116))
    savemat(folder / "splits.mat", {"testNdxs": np.asarray(test_ndxs, np.float64)[:, None],
                                    "trainNdxs": np.asarray([i for i in range(1, n_total + 1) if i not in test_ndxs],
                                                            np.float64)[:, None]})
    return full


def test_prepare_nyu_paper_protocol_official_images_mapped_hints_and_crop(tmp_path):
    test_ndxs = [5, 2, 6]
    full = _nyu_official(tmp_path, test_ndxs)
    crops = np.stack([nyu_crop_of(full[k - 1]) for k in test_ndxs])
    gt, hints = _nyu_bundles(tmp_path, crops)
    es = _prepare("nyu", tmp_path, _out(tmp_path, "out"))  # the paper's protocol is the default
    p = es.protocol
    assert es.meta["protocol"]["name"] == "paper" and p.processing_resolution == 0
    assert p.eval_resize == (240, 320) and p.eval_crop == (6, 8, 228, 304)
    for i, k in enumerate(test_ndxs):
        s = es.load(f"{i:04d}")
        np.testing.assert_array_equal(s.rgb, full[k - 1])  # the model sees the official 640x480 image
        np.testing.assert_array_equal(s.gt, gt[i])  # scored against the bundle's 304x228 GT
        ys, xs = np.nonzero(hints[i, 0])
        assert len(ys) == 500 and (s.sparse > 0).sum() == 500  # the same 500 hints...
        np.testing.assert_array_equal(s.sparse[2 * (ys + 6), 2 * (xs + 8)], hints[i, 0][ys, xs])  # ...on 640x480
    # The crop: a linear ramp over the 640x480 prediction comes back, on the 304x228 grid, as the
    # ramp at the centres of the 2x2 blocks the crop's pixels were made from.
    yy, xx = np.mgrid[0:480, 0:640].astype(np.float32)
    ramp = 2.0 + 0.01 * yy + 0.003 * xx
    got = p.to_gt_grid(ramp)
    cy, cx = np.mgrid[0:228, 0:304].astype(np.float32)
    want = 2.0 + 0.01 * (2 * (cy + 6) + 0.5) + 0.003 * (2 * (cx + 8) + 0.5)
    assert got.shape == (228, 304) and np.abs(got - want).max() < 1e-4
    # Hints taken on the GT grid (a --num-points sweep) land where the bundles' do.
    np.testing.assert_array_equal(p.points_to_image(hints[1, 0], (480, 640)), es.load("0001").sparse)


def test_prepare_nyu_paper_protocol_refuses_bundles_of_another_order(tmp_path, capsys):
    full = _nyu_official(tmp_path, [5, 2, 6])
    _nyu_bundles(tmp_path, np.stack([nyu_crop_of(full[k - 1]) for k in (2, 5, 6)]))
    assert prepare_main(["--dataset", "nyu", "--src", str(tmp_path), "--out", str(_out(tmp_path, "o"))]) == 2
    err = capsys.readouterr().err
    assert "bundle image 0 does not match official test image 5" in err
    (tmp_path / "splits.mat").unlink()
    assert prepare_main(["--dataset", "nyu", "--src", str(tmp_path), "--out", str(_out(tmp_path, "o2"))]) == 2
    assert "NYUv2 official splits not found" in capsys.readouterr().err


def test_prepare_nyu_missing_key_is_named(tmp_path, capsys):
    with h5py.File(tmp_path / "nyu_img_gt.h5", "w") as f:
        f["img"] = np.zeros((1, 4, 4, 3), np.uint8)
    with h5py.File(tmp_path / "nyu_pred_with_500.h5", "w") as f:
        f["hints"] = np.zeros((1, 4, 4), np.float32)
    assert prepare_main(["--dataset", "nyu", "--protocol", "marigold-dc", "--src", str(tmp_path),
                         "--out", str(_out(tmp_path, "o"))]) == 2
    assert "no dataset 'gt'" in capsys.readouterr().err


def test_prepare_scannet_frames_split_and_units(tmp_path):
    src = tmp_path / "scans"
    depths = {}
    # Frames on disk in both naming styles: ScanNet's exporter ("15.jpg") and Marigold-DC's ("0045.jpg").
    for scene, frame, file in (("scene0707_00", "15", "15"), ("scene0708_00", "30", "30"), ("scene0708_00", "45", "0045")):
        _rgb(src / scene / "color" / f"{file}.jpg", 968, 1296, "JPEG")  # ScanNet's colour size
        d = _depth(480, 640, 0.3, 6.0)
        _png16(src / scene / "depth" / f"{file}.png", d, 1000)  # uint16 millimetres
        depths[f"{scene}_{frame}"] = np.round(d * 1000) / 1000
        (src / scene / "intrinsic").mkdir(exist_ok=True)
        np.savetxt(src / scene / "intrinsic" / "intrinsic_depth.txt", np.diag([577.6, 578.7, 1, 1]))
    split = tmp_path / "split.txt"
    split.write_text("scene0707_00/0015\nscene0708_00/45\n")  # and both styles in the list
    es = _prepare("scannet", src, _out(tmp_path, "out"), "--split", str(split))
    assert es.names == ["scene0707_00_15", "scene0708_00_45"]
    s = es.load("scene0708_00_45")
    assert s.rgb.shape == (480, 640, 3)
    lanczos = Image.open(src / "scene0708_00" / "color" / "0045.jpg").convert("RGB").resize((640, 480), Image.LANCZOS)
    np.testing.assert_array_equal(s.rgb, np.asarray(lanczos))  # Marigold-DC's resize
    np.testing.assert_allclose(s.gt, depths["scene0708_00_45"], atol=1e-6)
    assert (s.sparse > 0).sum() == 500 and np.all(s.sparse[s.sparse > 0] == s.gt[s.sparse > 0])
    np.testing.assert_array_equal(s.sparse > 0, select_points(s.gt > 0, 500))  # seed 2024
    assert s.intrinsics[0, 0] == pytest.approx(577.6)


def test_prepare_ibims_mat(tmp_path):
    h, w = 48, 64
    depth = RNG.uniform(0.5, 10, (h, w))
    depth[:2] = 0  # missing depth
    mask_invalid = np.ones((h, w), np.uint8)
    mask_invalid[10:14] = 0  # 0 = invalid
    mask_transp = np.ones((h, w), np.uint8)
    mask_transp[:, 30:33] = 0  # 0 = transparent
    calib = np.array([[559.6, 0, 0], [0, 558.4, 0], [320.5, 240.5, 1]])  # stored transposed
    rgb = RNG.integers(0, 256, (h, w, 3), dtype=np.uint8)
    (tmp_path / "ibims1_core_mat").mkdir()
    savemat(tmp_path / "ibims1_core_mat" / "corridor_01.mat",
            {"data": {"rgb": rgb, "depth": depth, "mask_invalid": mask_invalid, "mask_transp": mask_transp,
                      "calib": calib, "edges": np.zeros((h, w), np.uint8)}})
    es = _prepare("ibims", tmp_path, _out(tmp_path, "out"), "--num-points", "300")
    s = es.load("corridor_01")
    valid = (depth != 0) & (mask_invalid == 1) & (mask_transp == 1)
    np.testing.assert_array_equal(s.gt > 0, valid)
    np.testing.assert_allclose(s.gt[valid], depth[valid], rtol=1e-6)
    np.testing.assert_array_equal(s.rgb, rgb)
    assert (s.sparse > 0).sum() == 300 and not ((s.sparse > 0) & ~valid).any()
    np.testing.assert_allclose(s.intrinsics, calib.T)


def test_prepare_void_lists(tmp_path):
    root = tmp_path / "void_release"
    lines = {k: [] for k in ("image", "sparse_depth", "ground_truth", "intrinsics")}
    truth = {}
    for seq, ts in (("birthplace_of_internet", "1552097915.1017"), ("mechanical_lab", "1552096515.0586")):
        base = root / "void_150" / "data" / seq
        _rgb(base / "image" / f"{ts}.png", 48, 64)
        gt = _depth(48, 64, 0.2, 5.0)
        sp = np.where(select_points(gt > 0, 150), gt, 0)
        _png16(base / "ground_truth" / f"{ts}.png", gt, 256)
        _png16(base / "sparse_depth" / f"{ts}.png", sp, 256)
        np.savetxt(base / "K.txt", np.array([[514.6, 0, 315.2], [0, 517.3, 243.0], [0, 0, 1]]))
        for k, rel in (("image", f"image/{ts}.png"), ("sparse_depth", f"sparse_depth/{ts}.png"),
                       ("ground_truth", f"ground_truth/{ts}.png"), ("intrinsics", "K.txt")):
            lines[k].append(f"void_150/data/{seq}/{rel}")
        truth[f"{seq}_{ts}"] = (np.round(gt * 256) / 256, np.round(sp * 256) / 256)
    for k, v in lines.items():
        (root / "void_150" / f"test_{k}.txt").write_text("\n".join(v) + "\n")
    es = _prepare("void150", root, _out(tmp_path, "out"))
    assert len(es) == 2
    for name, (gt, sp) in truth.items():
        s = es.load(name)
        np.testing.assert_allclose(s.gt, gt, atol=1e-6)
        np.testing.assert_allclose(s.sparse, sp, atol=1e-6)
        assert (s.sparse > 0).sum() == 150 and s.intrinsics[0, 0] == pytest.approx(514.6)
    assert prepare_main(["--dataset", "void500", "--src", str(root), "--out", str(_out(tmp_path, "o5"))]) == 2  # absent


def test_prepare_kitti_tree_filters_velodyne(tmp_path):
    root = tmp_path / "depth_selection" / "val_selection_cropped"
    h, w = 352, 1216
    stem = "2011_09_26_drive_0002_sync_{}_0000000005_image_02"
    _rgb(root / "image" / f"{stem.format('image')}.png", h, w)
    gt = _depth(h, w, 2, 60, 0.7)
    lidar = np.zeros((h, w))
    lidar[100:200:4, 300:400:4] = 8.0  # a car
    lidar[150, 398] = 30.0  # background return next to the car's edge: must go
    lidar[100:200:4, 700:800:4] = 30.0  # background far away from it: stays
    _png16(root / "groundtruth_depth" / f"{stem.format('groundtruth_depth')}.png", gt, 256)
    _png16(root / "velodyne_raw" / f"{stem.format('velodyne_raw')}.png", lidar, 256)
    (root / "intrinsics").mkdir()
    (root / "intrinsics" / f"{stem.format('image')}.txt").write_text("721.5377 0.0 596.5593 0.0 721.5377 149.854 0.0 0.0 1.0\n")
    es = _prepare("kitti", tmp_path, _out(tmp_path, "out"))
    s = es.load(stem.format("image"))
    assert s.rgb.shape == (352, 1216, 3) and es.meta["processing_resolution"] == 0
    np.testing.assert_allclose(s.gt, np.round(gt * 256) / 256, atol=1e-5)
    expected = lidar.copy()
    expected[150, 398] = 0
    np.testing.assert_array_equal(s.sparse, expected.astype(np.float32))
    assert s.intrinsics[1, 2] == pytest.approx(149.854)


def test_prepare_ddad_pregenerated(tmp_path):
    root = tmp_path / "pregenerated" / "val"
    h, w = 1216, 1936
    gt = _depth(h, w, 1, 150, 0.9)
    hints = np.zeros((h, w))
    hints[500:520:3, 900:960:3] = 12.0
    hints[510, 959] = 80.0  # through the edge: removed
    _rgb(root / "rgb" / "0000000000.png", h, w)
    _png16(root / "gt" / "0000000000.png", gt, 256)
    _png16(root / "hints" / "0000000000.png", hints, 256)
    (root / "intrinsics").mkdir()
    np.savetxt(root / "intrinsics" / "0000000000.txt", np.eye(3) * 2000)
    es = _prepare("ddad", tmp_path, _out(tmp_path, "out"))
    s = es.load("0000000000")
    assert s.gt.shape == (1216, 1936) and es.protocol.processing_size == (480, 768)  # the paper: 768x480
    dc = _prepare("ddad", tmp_path, _out(tmp_path, "out_dc"), "--protocol", "marigold-dc")
    assert dc.protocol.processing_resolution == 768 and dc.protocol.processing_size is None
    assert s.sparse[510, 959] == 0 and (s.sparse > 0).sum() == (hints > 0).sum() - 1
    np.testing.assert_allclose(s.gt, np.round(gt * 256) / 256, atol=1e-5)
    meta = json.loads((_out(tmp_path, "out") / "meta.json").read_text())
    assert meta["count"] == 1 and meta["dataset"] == "ddad"


def test_prepare_refuses_to_overwrite_and_names_missing_src(tmp_path, capsys):
    assert prepare_main(["--dataset", "synthetic", "--out", str(tmp_path / "s"), "--count", "1", "--size", "16x16"]) == 0
    assert prepare_main(["--dataset", "synthetic", "--out", str(tmp_path / "s"), "--count", "1", "--size", "16x16"]) == 2
    assert "already holds a prepared dataset" in capsys.readouterr().err
    assert prepare_main(["--dataset", "kitti", "--src", str(tmp_path), "--out", str(_out(tmp_path, "k"))]) == 2
    assert "val_selection_cropped" in capsys.readouterr().err


def test_the_synthetic_benchmark_is_the_scenes_and_points_train_run_scores(tmp_path):
    """eval.prepare --dataset synthetic writes the demo's held-out rooms: the images, GT and points
    that train.run's evaluation reads from its Hypersim-layout val split (the same files, the same
    seeded draw of 1% of the pixels), so train.run, eval.run and infer score the same inputs."""
    from train.data.datasets import Hypersim
    from train.data.loader import sample_sparse
    from train.data.synthetic import write_hypersim_layout

    write_hypersim_layout(tmp_path / "hypersim", "val", 3, 64, 64, seed=0)  # as train.run's build_datasets
    val = Hypersim(tmp_path / "hypersim", "val", size=None)
    assert prepare_main(["--dataset", "synthetic", "--out", str(tmp_path / "s"), "--count", "3"]) == 0
    es = EvalSet(tmp_path / "s")
    assert es.names == ["0000", "0001", "0002"] and es.protocol.processing_resolution == 0  # native, 64x64
    for i, name in enumerate(es.names):
        s, t = es.load(name), val.load(i)
        points = sample_sparse(t["valid"], 0.01, np.random.default_rng([1234, i]))  # train/evaluate.py's draw
        np.testing.assert_array_equal(s.rgb, t["rgb"])
        np.testing.assert_array_equal(s.gt, np.where(t["valid"], t["depth"], 0))
        np.testing.assert_array_equal(s.sparse, np.where(points, t["depth"], 0))
        assert s.rgb.shape == (64, 64, 3) and int((s.sparse > 0).sum()) == 41
