"""Metrics, the interpolation baseline, eval.run end to end (checkpoint and baseline), resume, reports."""

import csv
import json
import math

import numpy as np
import pytest
from PIL import Image

from convert.__main__ import main as convert_main
from convert.make_random import make_random_pipeline
from eval.prepare import main as prepare_main
from eval.report import main as report_main
from eval.results import summarize
from eval.run import main as run_main
from ssd_jax.depth.interpolation import barycentric_interpolate
from ssd_jax.depth.metrics import mae_rmse

pytestmark = pytest.mark.cli


def test_metrics_equal_hand_computed_values():
    gt = np.array([[1.0, 2.0], [0.0, 4.0]])
    pred = np.array([[1.5, 1.0], [9.0, 4.0]])  # errors 0.5, -1, (ignored: gt 0), 0
    mae, rmse, n = mae_rmse(pred, gt)
    assert n == 3 and mae == pytest.approx(0.5) and rmse == pytest.approx(math.sqrt(1.25 / 3))
    assert all(math.isnan(x) for x in mae_rmse(pred, np.zeros((2, 2)))[:2]) and mae_rmse(pred, np.zeros((2, 2)))[2] == 0
    assert math.isnan(mae_rmse(np.full((2, 2), np.nan), gt)[0])
    with pytest.raises(ValueError, match="shape"):
        mae_rmse(pred, gt[:1])


def test_summary_averages_per_image_and_reports_empty_gt():
    rows = [{"setting": "stored", "name": "a", "num_points": 5, "mae": 1.0, "rmse": 2.0, "n_pixels": 10, "latency_s": 0.5,
             "error": ""},
            {"setting": "stored", "name": "b", "num_points": 5, "mae": 3.0, "rmse": 4.0, "n_pixels": 30, "latency_s": 0.1,
             "error": ""},
            {"setting": "stored", "name": "c", "num_points": 0, "mae": float("nan"), "rmse": float("nan"), "n_pixels": 0,
             "latency_s": 0.1, "error": "no valid GT pixel"}]
    s = summarize(rows)["stored"]
    assert s["images"] == 3 and s["evaluated"] == 2 and s["not_evaluated"] == {"c": "no valid GT pixel"}
    assert s["mae"] == pytest.approx(2.0) and s["rmse"] == pytest.approx(3.0)  # mean over images
    assert s["pooled_mae"] == pytest.approx((10 + 90) / 40)
    assert s["pooled_rmse"] == pytest.approx(math.sqrt((4 * 10 + 16 * 30) / 40))
    assert s["latency_first_s"] == 0.5 and s["latency_median_s"] == pytest.approx(0.1)
    # A batch's rows share its time: the first batch is the first call, left out of the mean; a
    # merge of 2 shards (compiled=2) leaves out each shard's first batch, interleaved.
    timed = [{**rows[0], "name": str(i), "latency_s": t} for i, t in enumerate([0.5, 0.5, 0.1, 0.2])]
    s = summarize(timed)["stored"]
    assert s["latency_first_s"] == 0.5 and s["latency_mean_s"] == pytest.approx(0.15)
    timed = [{**rows[0], "name": str(i), "latency_s": t} for i, t in enumerate([0.5, 0.7, 0.5, 0.7, 0.1])]
    s = summarize(timed, compiled=2)["stored"]
    assert s["latency_first_s"] == pytest.approx(0.6) and s["latency_mean_s"] == pytest.approx(0.1)


def test_interpolation_reproduces_a_plane_inside_the_hull_and_zero_outside():
    h, w = 40, 50
    yy, xx = np.mgrid[0:h, 0:w]
    plane = 2.0 + 0.05 * yy + 0.03 * xx
    sparse = np.zeros((h, w))
    for y, x in [(5, 5), (5, 40), (35, 8), (30, 44), (20, 25), (12, 30)]:
        sparse[y, x] = plane[y, x]
    dense = barycentric_interpolate(sparse)
    from scipy.spatial import Delaunay

    inside = Delaunay(np.argwhere(sparse > 0)).find_simplex(np.stack([yy.ravel(), xx.ravel()], 1)).reshape(h, w) >= 0
    assert inside.sum() > 500 and (~inside).sum() > 200
    np.testing.assert_allclose(dense[inside], plane[inside], rtol=1e-5)
    assert np.all(dense[~inside] == 0)
    line = np.zeros((h, w))
    line[5, [3, 20, 41]] = [2.0, 3.0, 4.0]
    assert np.all(barycentric_interpolate(line) == 0)  # collinear points span no triangle
    assert np.all(barycentric_interpolate(np.where(yy + xx == 0, 1.0, 0.0)) == 0)  # fewer than 3 points


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("eval")
    make_random_pipeline(d / "src", tiny=True, conditional_decoder=True)
    assert convert_main(["--src", str(d / "src"), "--out", str(d / "ckpt")]) == 0
    assert prepare_main(["--dataset", "synthetic", "--out", str(d / "data"), "--count", "4", "--size", "64x48"]) == 0
    return d


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_eval_run_checkpoint_and_interpolation_end_to_end_with_report(setup, tmp_path):
    d = setup
    ssd, interp = tmp_path / "ssd", tmp_path / "interp"
    assert run_main(["--data", str(d / "data"), "--checkpoint", str(d / "ckpt"), "--out", str(ssd),
                     "--processing-resolution", "64", "--no-progress"]) == 0
    assert run_main(["--data", str(d / "data"), "--method", "interpolation", "--out", str(interp), "--no-progress"]) == 0
    for out in (ssd, interp):
        rows = _rows(out / "results.csv")
        assert len(rows) == 4 and {r["setting"] for r in rows} == {"stored"}
        assert all(int(r["num_points"]) == round(0.01 * 64 * 48) for r in rows)  # 1% of the pixels
        assert all(float(r["latency_s"]) > 0 for r in rows)
        summary = json.loads((out / "summary.json").read_text())
        st = summary["settings"]["stored"]
        assert summary["complete"] and st["evaluated"] == 4 and st["mae"] > 0 and st["rmse"] >= st["mae"]
        assert st["mae"] == pytest.approx(np.mean([float(r["mae"]) for r in rows]))
        table = (out / "table.md").read_text()
        assert "| Method | Synthetic MAE ↓ | RMSE ↓ |" in table and f"{st['mae']:.3f}" in table
    # The per-image figures are what the metric gives on the saved prediction of the baseline.
    from eval.layout import EvalSet

    es = EvalSet(d / "data")
    s = es.load(es.names[0])
    mae, rmse, _ = mae_rmse(barycentric_interpolate(s.sparse), s.gt)
    row = _rows(interp / "results.csv")[0]
    assert float(row["mae"]) == pytest.approx(mae) and float(row["rmse"]) == pytest.approx(rmse)

    sweep = tmp_path / "interp_sweep"
    assert run_main(["--data", str(d / "data"), "--method", "interpolation", "--out", str(sweep),
                     "--num-points", "20,100", "--no-progress"]) == 0
    rows = _rows(sweep / "results.csv")
    assert sorted(int(r["num_points"]) for r in rows) == [20] * 4 + [100] * 4
    img = np.asarray(Image.open(sweep / "sweep.png"))
    assert img.ndim == 3 and img.shape[0] > 100
    s20 = json.loads((sweep / "summary.json").read_text())["settings"]
    assert s20["20"]["mae"] > s20["100"]["mae"]  # more points, better interpolation

    ssd_sweep = tmp_path / "ssd_sweep"
    assert run_main(["--data", str(d / "data"), "--checkpoint", str(d / "ckpt"), "--out", str(ssd_sweep), "--num-points",
                     "20,100", "--processing-resolution", "64", "--no-progress", "--limit", "2"]) == 0
    assert report_main([str(ssd), str(interp), str(sweep), str(ssd_sweep), "--out", str(tmp_path / "report")]) == 0
    report = (tmp_path / "report" / "report.md").read_text()
    assert "| Marigold-SSD (ckpt) |" in report and "| barycentric interpolation |" in report
    assert "Sparsity sweep: Synthetic" in report
    assert (tmp_path / "report" / "sweep_synthetic.png").is_file()


def test_eval_run_resumes_after_interruption(setup, tmp_path):
    d = setup
    out = tmp_path / "ssd"
    args = ["--data", str(d / "data"), "--checkpoint", str(d / "ckpt"), "--out", str(out), "--processing-resolution", "64",
            "--no-progress", "--num-points", "30,200"]
    assert run_main(args) == 0
    full = _rows(out / "results.csv")
    assert len(full) == 8
    # An interruption: two complete rows kept, the third cut off mid-line.
    lines = (out / "results.csv").read_text().splitlines(keepends=True)
    (out / "results.csv").write_text("".join(lines[:3]) + lines[3][:12])
    assert run_main(args) == 0
    again = _rows(out / "results.csv")
    assert len(again) == 8
    def key(r):
        return (r["setting"], r["name"])
    assert {key(r): (r["mae"], r["rmse"]) for r in again} == {key(r): (r["mae"], r["rmse"]) for r in full}
    assert [key(r) for r in again[:2]] == [key(r) for r in full[:2]]  # kept rows were not redone
    # A different run into the same folder is refused, results kept.
    assert run_main(["--data", str(d / "data"), "--method", "interpolation", "--out", str(out), "--no-progress"]) == 2
    assert len(_rows(out / "results.csv")) == 8


def test_eval_run_in_batches_scores_as_one_by_one_and_resumes_at_any_batch_size(setup, tmp_path, capsys, caplog):
    """--batch-size 2 on 4 images of one size, the second with no points: its error row as one by
    one, the others' figures within float32 rounding (measured: 6e-7), a batch's rows sharing its
    time; the summary records the batch size, and a run resumes at another batch size."""
    import shutil

    data = tmp_path / "data"
    shutil.copytree(setup / "data", data)
    names = sorted(p.stem for p in (data / "gt").glob("*.npy"))
    np.save(data / "sparse" / f"{names[1]}.npy", np.zeros((48, 64), np.float32))
    common = ["--data", str(data), "--checkpoint", str(setup / "ckpt"), "--processing-resolution", "64", "--no-progress"]
    assert run_main([*common, "--out", str(tmp_path / "one")]) == 1
    assert run_main([*common, "--out", str(tmp_path / "two"), "--batch-size", "2"]) == 1
    one, two = _rows(tmp_path / "one" / "results.csv"), _rows(tmp_path / "two" / "results.csv")
    assert [r["name"] for r in two] == names and [r["error"] for r in two] == [r["error"] for r in one]
    assert "valid point" in two[1]["error"] and two[1]["mae"] == "nan"
    for a, b in zip(one, two):
        if a["error"]:
            continue
        assert a["num_points"] == b["num_points"] and a["n_pixels"] == b["n_pixels"]
        for k in ("mae", "rmse"):
            assert float(b[k]) == pytest.approx(float(a[k]), rel=1e-5, abs=0), (b["name"], k)
    assert two[2]["latency_s"] == two[3]["latency_s"] != two[0]["latency_s"]  # [0 (1 alone)] [2 3]
    summary = json.loads((tmp_path / "two" / "summary.json").read_text())
    assert summary["batch_size"] == 2 and json.loads((tmp_path / "one" / "summary.json").read_text())["batch_size"] == 1
    assert "batch_size" not in json.loads((tmp_path / "two" / "run.json").read_text())
    st = summary["settings"]["stored"]
    assert st["evaluated"] == 3 and st["latency_first_s"] == pytest.approx(float(two[0]["latency_s"]))
    # An interrupted batched run, resumed one by one: the kept rows stay, the rest as before.
    lines = (tmp_path / "two" / "results.csv").read_text().splitlines(keepends=True)
    (tmp_path / "two" / "results.csv").write_text("".join(lines[:3]) + lines[3][:12])
    assert run_main([*common, "--out", str(tmp_path / "two")]) == 1
    again = _rows(tmp_path / "two" / "results.csv")
    assert again[:2] == two[:2] and [r["name"] for r in again] == names
    assert float(again[3]["mae"]) == pytest.approx(float(two[3]["mae"]), rel=1e-5, abs=0)
    assert json.loads((tmp_path / "two" / "summary.json").read_text())["batch_size"] == 1
    # The baselines that do not batch run one by one, and say so.
    assert run_main(["--data", str(data), "--method", "interpolation", "--out", str(tmp_path / "i"), "--no-progress",
                     "--batch-size", "4"]) == 1
    assert "interpolation runs its images one at a time: --batch-size 4 is not used" in caplog.text
    capsys.readouterr()
    assert json.loads((tmp_path / "i" / "summary.json").read_text())["batch_size"] == 1
    with pytest.raises(SystemExit) as e:
        run_main([*common, "--out", str(tmp_path / "zero"), "--batch-size", "0"])
    assert e.value.code == 2 and "--batch-size takes a number of images >= 1, got 0" in capsys.readouterr().err


def test_eval_run_records_images_without_gt_and_bad_input(setup, tmp_path, capsys):
    import shutil

    data = tmp_path / "data"
    shutil.copytree(setup / "data", data)
    names = sorted(p.stem for p in (data / "gt").glob("*.npy"))
    np.save(data / "gt" / f"{names[0]}.npy", np.zeros((48, 64), np.float32))  # no valid GT
    np.save(data / "sparse" / f"{names[1]}.npy", np.zeros((48, 64), np.float32))  # empty condition
    (data / "rgb" / f"{names[2]}.png").write_bytes((data / "rgb" / f"{names[2]}.png").read_bytes()[:40])  # truncated
    out = tmp_path / "out"
    args = ["--data", str(data), "--checkpoint", str(setup / "ckpt"), "--out", str(out), "--processing-resolution", "64",
            "--no-progress"]
    assert run_main(args) == 1  # some images were not evaluated
    st = json.loads((out / "summary.json").read_text())["settings"]["stored"]
    assert st["images"] == 4 and st["evaluated"] == 1
    assert st["not_evaluated"][names[0]] == "no valid GT pixel"
    assert "valid point" in st["not_evaluated"][names[1]]
    assert f"{data / 'rgb' / names[2]}.png is not a readable image" in st["not_evaluated"][names[2]]
    assert "3 not evaluated" in capsys.readouterr().out
    # The unreadable image, fixed, is evaluated by the same command.
    (data / "rgb" / f"{names[2]}.png").write_bytes((setup / "data" / "rgb" / f"{names[2]}.png").read_bytes())
    assert run_main(args) == 1
    st = json.loads((out / "summary.json").read_text())["settings"]["stored"]
    assert st["evaluated"] == 2 and names[2] not in st["not_evaluated"]
    # The interpolation baseline lists degenerate samples as not evaluated too (< 3 points).
    assert run_main(["--data", str(data), "--method", "interpolation", "--out", str(tmp_path / "i"), "--no-progress"]) == 1
    st = json.loads((tmp_path / "i" / "summary.json").read_text())["settings"]["stored"]
    assert "at least 3 non-collinear" in st["not_evaluated"][names[1]]
    capsys.readouterr()
    # Named errors, exit 2, nothing left behind.
    assert run_main(["--data", str(tmp_path / "nowhere"), "--method", "interpolation", "--out", str(out)]) == 2
    assert f"{tmp_path / 'nowhere'} does not exist" in capsys.readouterr().err
    garbage = tmp_path / "garbage"
    shutil.copytree(setup / "data", garbage)
    (garbage / "meta.json").write_bytes(b"\x00\xff binary")
    assert run_main(["--data", str(garbage), "--method", "interpolation", "--out", str(tmp_path / "g")]) == 2
    assert f"{garbage / 'meta.json'} is not valid JSON" in capsys.readouterr().err
    meta = json.loads((setup / "data" / "meta.json").read_text())
    for edit, message in (({"protocol": {**meta["protocol"], "eval_crop": [0, 0, "all"]}}, "protocol eval_crop="),
                          ({"protocol": None, "processing_resolution": "high"}, "'processing_resolution' must be an integer")):
        (garbage / "meta.json").write_text(json.dumps({k: v for k, v in {**meta, **edit}.items() if v is not None}))
        assert run_main(["--data", str(garbage), "--method", "interpolation", "--out", str(tmp_path / "g")]) == 2
        err = capsys.readouterr().err
        assert f"{garbage / 'meta.json'}: " in err and message in err and "Traceback" not in err
    (out / "run.json").write_text("[1, 2")
    assert run_main(args) == 2 and f"{out / 'run.json'} is not valid JSON" in capsys.readouterr().err
    fresh = tmp_path / "fresh"
    assert run_main(["--data", str(data), "--checkpoint", str(setup / "src"), "--out", str(fresh), "--no-progress"]) == 2
    assert "convert it first" in capsys.readouterr().err and not (fresh / "run.json").exists()


def test_eval_run_names_corrupt_arrays_a_non_finite_prediction_and_bad_options(setup, tmp_path, capsys, monkeypatch):
    """A corrupt gt/ or sparse/ file and a NaN prediction are one sample's named error; the rest is scored."""
    import shutil

    import eval.methods

    data = tmp_path / "data"
    shutil.copytree(setup / "data", data)
    names = sorted(p.stem for p in (data / "gt").glob("*.npy"))
    (data / "gt" / f"{names[0]}.npy").write_text("not an array")
    (data / "sparse" / f"{names[1]}.npy").write_bytes((data / "sparse" / f"{names[1]}.npy").read_bytes()[:100])
    np.save(data / "gt" / f"{names[2]}.npy", np.ones((48, 64, 3), np.float32))  # an image, not [H, W] metres
    plain = eval.methods.Interpolation.__call__

    def nan_for_the_last(self, rgb, sparse):
        out = plain(self, rgb, sparse)
        return np.full_like(out, np.nan) if np.array_equal(sparse, np.load(data / "sparse" / f"{names[3]}.npy")) else out

    monkeypatch.setattr(eval.methods.Interpolation, "__call__", nan_for_the_last)
    out = tmp_path / "out"
    assert run_main(["--data", str(data), "--method", "interpolation", "--out", str(out), "--no-progress"]) == 1
    st = json.loads((out / "summary.json").read_text())["settings"]["stored"]
    assert st["images"] == 4 and st["evaluated"] == 0
    assert f"{data / 'gt' / names[0]}.npy is not a .npy array" in st["not_evaluated"][names[0]]
    assert f"{data / 'sparse' / names[1]}.npy is not a .npy array" in st["not_evaluated"][names[1]]
    assert f"{data / 'gt' / names[2]}.npy is not a [H, W] array of metres" in st["not_evaluated"][names[2]]
    assert st["not_evaluated"][names[3]] == "non-finite prediction on valid GT pixels"
    assert math.isnan(st["mae"])
    # A corrupt camera matrix is that sample's error too.
    (data / "gt" / f"{names[0]}.npy").write_bytes((setup / "data" / "gt" / f"{names[0]}.npy").read_bytes())
    (data / "intrinsics").mkdir(exist_ok=True)
    (data / "intrinsics" / f"{names[0]}.txt").write_text("1 2 three\n")
    assert run_main(["--data", str(data), "--method", "interpolation", "--out", str(tmp_path / "k"), "--no-progress"]) == 1
    st = json.loads((tmp_path / "k" / "summary.json").read_text())["settings"]["stored"]
    assert f"{data / 'intrinsics' / names[0]}.txt is not a 3x3 camera matrix" in st["not_evaluated"][names[0]]
    capsys.readouterr()
    # A negative processing resolution is refused before anything is read or written.
    bad = tmp_path / "neg"
    assert run_main(["--data", str(data), "--checkpoint", str(setup / "ckpt"), "--out", str(bad),
                     "--processing-resolution", "-64"]) == 2
    assert "--processing-resolution must be >= 0" in capsys.readouterr().err and not bad.exists()
    # eval.report on a folder whose summary.json is garbage, a list, or foreign JSON: one named line, exit 2.
    for content, message in ((b"\x00\xff", "is not valid JSON"), (b"[1, 2]", "holds a JSON list, not an object"),
                             (b'{"method": "x"}', "is not an eval.run summary (no str 'dataset')"),
                             (b'{"method": "x", "dataset": "d", "settings": {"stored": {"mae": "1"}}}',
                              "settings['stored'] has no numeric mae and rmse")):
        (out / "summary.json").write_bytes(content)
        assert report_main([str(out), "--out", str(tmp_path / "report")]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: {out / 'summary.json'}") and message in err and "Traceback" not in err
    assert report_main([str(tmp_path / "nowhere"), "--out", str(tmp_path / "report")]) == 2
    assert f"{tmp_path / 'nowhere'} does not exist" in capsys.readouterr().err and not (tmp_path / "report").exists()
    assert report_main([str(data), "--out", str(tmp_path / "report")]) == 2
    assert f"{data} has no summary.json" in capsys.readouterr().err


def test_e2e_ls_equals_ssd_on_a_fresh_conversion_and_is_refused_for_a_trained_decoder(setup, tmp_path, capsys):
    """Marigold-E2E + LS (the plain decoder, no condition) is what SSD computes while D_C equals D."""
    d = setup
    make_random_pipeline(tmp_path / "e2e", tiny=True, seed=5)  # no conditional_decoder/: D_C initialised from D
    assert convert_main(["--src", str(tmp_path / "e2e"), "--out", str(tmp_path / "e2e_ckpt")]) == 0
    common = ["--data", str(d / "data"), "--checkpoint", str(tmp_path / "e2e_ckpt"), "--processing-resolution", "64",
              "--no-progress", "--limit", "2"]
    assert run_main([*common, "--out", str(tmp_path / "ssd")]) == 0
    assert run_main([*common, "--method", "e2e-ls", "--out", str(tmp_path / "e2e_ls")]) == 0
    ssd, e2e = _rows(tmp_path / "ssd" / "results.csv"), _rows(tmp_path / "e2e_ls" / "results.csv")
    for a, b in zip(ssd, e2e):
        assert float(b["mae"]) == pytest.approx(float(a["mae"]), rel=1e-5)
        assert float(b["rmse"]) == pytest.approx(float(a["rmse"]), rel=1e-5)
    summary = json.loads((tmp_path / "e2e_ls" / "summary.json").read_text())
    assert summary["algorithm"] == "e2e-ls" and summary["method"] == "Marigold-E2E + LS (e2e_ckpt)"
    assert summary["protocol"]["name"] == "paper"
    st = summary["settings"]["stored"]
    lat = [float(r["latency_s"]) for r in e2e]
    assert st["latency_first_s"] == pytest.approx(lat[0]) and st["latency_mean_s"] == pytest.approx(np.mean(lat[1:]))
    assert "time per image: mean" in capsys.readouterr().out
    # Marigold + LS: its settings name the run and are kept in run.json.
    assert run_main([*common, "--method", "marigold-ls", "--steps", "2", "--out", str(tmp_path / "mls")]) == 0
    summary = json.loads((tmp_path / "mls" / "summary.json").read_text())
    assert summary["method"] == "Marigold + LS, 2 steps (e2e_ckpt)" and summary["algorithm"] == "marigold-ls"
    assert summary["sampling"] == {"steps": 2, "ensemble": 1, "seed": 2024, "ensembling": "marigold"}
    assert summary["settings"]["stored"]["evaluated"] == 2 and summary["prompt"] == {"tokens": 77, "padding": "max_length"}
    assert run_main([*common, "--method", "marigold-ls", "--steps", "3", "--out", str(tmp_path / "mls")]) == 2
    assert "holds results of a different run" in capsys.readouterr().err
    # A results folder recorded before the prompt, the ensembling and the readable names were kept: the same
    # command resumes it (nothing scored again), under this version's name.
    record = json.loads((tmp_path / "mls" / "run.json").read_text())
    record.pop("prompt")
    record["sampling"].pop("ensembling")
    record["method"] = "marigold-ls(2 steps, E=1, seed 2024):e2e_ckpt"
    (tmp_path / "mls" / "run.json").write_text(json.dumps(record))
    before = _rows(tmp_path / "mls" / "results.csv")
    assert run_main([*common, "--method", "marigold-ls", "--steps", "2", "--out", str(tmp_path / "mls")]) == 0
    assert _rows(tmp_path / "mls" / "results.csv") == before
    assert json.loads((tmp_path / "mls" / "summary.json").read_text())["method"] == "Marigold + LS, 2 steps (e2e_ckpt)"
    assert run_main([*common, "--method", "marigold-ls", "--steps", "2", "--name", "mine", "--out", str(tmp_path / "mls")]) == 2
    assert "method: 'marigold-ls(2 steps, E=1, seed 2024):e2e_ckpt' -> 'mine'" in capsys.readouterr().err
    # A checkpoint with a trained D_C (the fixture's random fusion weights) has no plain decoder.
    assert run_main(["--data", str(d / "data"), "--checkpoint", str(d / "ckpt"), "--method", "e2e-ls",
                     "--out", str(tmp_path / "refused"), "--no-progress"]) == 2
    assert "has no plain VAE decoder" in capsys.readouterr().err
    # The reproduction table puts each run beside the paper's row of its algorithm.
    from eval.report import load_paper_results, reproduction_table

    paper = load_paper_results()
    runs = [json.loads((tmp_path / f / "summary.json").read_text()) for f in ("ssd", "e2e_ls")]
    for r in runs:
        r["dataset"] = "nyu"  # as if on NYUv2 at the protocol's processing size, to meet the paper's figures
        r.pop("processing_resolution")
    table = reproduction_table(runs, paper, {"Marigold-SSD (e2e_ckpt)": "ssd-low-density"})
    e2e_mae = runs[1]["settings"]["stored"]["mae"]
    assert f"| Marigold-E2E + LS (e2e_ckpt) (e2e-ls) | NYUv2 | {e2e_mae:.3f} | 0.134 | {e2e_mae - 0.134:+.3f} |" in table
    assert "| Marigold-SSD (e2e_ckpt) (ssd-low-density) | NYUv2 |" in table and "| 0.045 |" in table
    assert "Set up otherwise" not in table and "No paper figure" not in table  # SSD's runs: as the paper's
    # Marigold + LS's row is Marigold-DC's: its protocol (NYUv2 at 768), 10 members, Marigold's prompt.
    mls = json.loads((tmp_path / "mls" / "summary.json").read_text())
    mls["dataset"] = "nyu"
    mls.pop("processing_resolution")
    synthetic = {**runs[0], "dataset": "synthetic"}
    table = reproduction_table([mls, synthetic], paper)
    name = "Marigold + LS, 2 steps (e2e_ckpt)"
    assert f"| {name} (marigold-ls) | NYUv2 † |" in table
    assert (f"- † {name} on NYUv2: protocol paper (the row's: marigold-dc); prompt max_length (the row's: do_not_pad); "
            "ensemble 1 (the row's: 10)") in table
    assert "- Marigold-SSD (e2e_ckpt): the paper row 'ssd' has no figure for Synthetic" in table
    assert "| no figure |" in table
    mls["sampling"]["ensemble"], mls["prompt"]["padding"], mls["protocol"]["name"] = 10, "do_not_pad", "marigold-dc"
    assert "Set up otherwise" not in reproduction_table([mls], paper)  # now as the row's
    mls["dataset"], mls["protocol"]["name"] = "kitti", "paper"  # KITTI: the two protocols' settings are the same
    assert "Set up otherwise" not in reproduction_table([mls], paper)
    dc = {**mls, "algorithm": "marigold-dc", "method": "dc", "dtype": "bfloat16",
          "sampling": {"steps": 50, "ensemble": 1, "seed": 2024, "ensembling": "points"}}
    assert "- † dc on KITTI-DC: bfloat16 (the row's: float32)\n" in reproduction_table([dc], paper)
    dc["processing_resolution"] = 256  # eval.run --processing-resolution 256
    assert "processed at longer side 256 (the row's: native size)" in reproduction_table([dc], paper)
    old = {k: v for k, v in dc.items() if k not in ("protocol", "prompt", "processing_resolution")}
    old["dataset"] = "nyu"  # a summary from before protocols and prompts were recorded: Marigold-DC's layout
    assert "- † dc on NYUv2: bfloat16 (the row's: float32); prompt not recorded (the row's: do_not_pad)\n" in \
        reproduction_table([old], paper)


def test_paper_results_transcribe_table_2():
    """The shipped figures are the paper's Table 2 (spot checks, and each Avg is the plain mean)."""
    from eval.report import load_paper_results

    paper = load_paper_results()
    m = paper["methods"]
    assert m["ssd"]["results"]["kitti"] == [0.454, 1.496] and m["e2e-ls"]["results"]["ddad"] == [7.901, 14.231]
    assert m["ssd-low-density"]["results"]["nyu"] == [0.045, 0.128] and m["interpolation"]["results"]["ddad"] == [1.598, 6.831]
    for key in ("ssd", "ssd-low-density", "marigold-dc", "marigold-dc-ensemble", "e2e-ls", "marigold-ls", "vpp4dc"):
        res = m[key]["results"]
        for k in (0, 1):
            assert np.mean([res[d][k] for d in paper["datasets"]]) == pytest.approx(res["average"][k], abs=6e-4), key


def test_eval_run_takes_an_early_fusion_checkpoint_and_names_its_variant(setup, tmp_path):
    d = setup
    make_random_pipeline(tmp_path / "src", tiny=True, text_encoder=False, variant="frozen_vae_interpolated")
    assert convert_main(["--src", str(tmp_path / "src"), "--out", str(tmp_path / "ckpt"), "--text-embedding",
                         str(tmp_path / "src" / "text_embedding.npy")]) == 0
    out = tmp_path / "run"
    assert run_main(["--data", str(d / "data"), "--checkpoint", str(tmp_path / "ckpt"), "--out", str(out),
                     "--processing-resolution", "64", "--no-progress", "--limit", "2"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["method"] == "Marigold-SSD, frozen_vae_interpolated variant (ckpt)"
    assert summary["variant"] == "frozen_vae_interpolated"
    st = summary["settings"]["stored"]
    assert st["evaluated"] == 2 and st["mae"] > 0


def test_a_batch_that_does_not_run_scores_its_images_one_at_a_time():
    from eval.benchmark import evaluate_batch

    class TooBig:  # a method whose forward for a batch of more than one does not fit
        batches = True

        def prepare(self, rgb, sparse, label=None):
            if (sparse > 0).sum() < 2:
                raise ValueError("sparse depth has 0 valid point(s)")
            return sparse

        def run(self, samples, pad_to=None):
            if max(len(samples), pad_to or 0) > 1:
                raise ValueError("the forward for a batch of 2 needs 9.0 GiB beyond the weights")
            return [np.where(samples[0] > 0, samples[0], 2.0)]

    gt = np.full((4, 4), 2.0, np.float32)
    sparse = np.zeros((4, 4), np.float32)
    sparse[0, :2] = 2.0
    items = [("a", None, sparse, gt), ("b", None, np.zeros_like(sparse), gt), ("c", None, sparse, gt)]
    rows = evaluate_batch(TooBig(), items, pad_to=4)
    assert [r["error"] for r in rows] == ["", "ValueError: sparse depth has 0 valid point(s)", ""]
    assert rows[0]["mae"] == rows[2]["mae"] == 0.0 and np.isnan(rows[1]["mae"])
    alone = evaluate_batch(TooBig(), items[:1], pad_to=2)  # a short batch padded to a size that does not fit
    assert alone[0]["error"] == "" and alone[0]["mae"] == 0.0
