"""What users really have: folders other tools wrote, two runs on one output, outputs inside inputs,
unwritable and full disks, a second Ctrl-C. Every user file is hashed before and after."""

import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from convert.__main__ import main as convert_main
from convert.make_random import make_random_pipeline, write_demo_inputs
from eval.prepare import main as prepare_main
from eval.run import main as eval_main
from ssd_jax.infer import main as infer_main
from train.run import main as train_main

pytestmark = pytest.mark.cli
ROOT = Path(__file__).resolve().parents[1]
SMALL = ["synthetic_train_scenes=20", "synthetic_eval_scenes=2", "synthetic_size=32x32", "micro_batch=2",
         "log_every=1", "progress=false"]


def hashes(folder: Path) -> dict[str, str]:
    """{relative path: sha256} of every file under ``folder`` (the folder itself if a file)."""
    folder = Path(folder)
    files = [folder] if folder.is_file() else sorted(p for p in folder.rglob("*") if p.is_file())
    return {str(p.relative_to(folder.parent if folder.is_file() else folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in files}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A tiny converted checkpoint, one demo sample, and a small prepared evaluation set."""
    d = tmp_path_factory.mktemp("users")
    make_random_pipeline(d / "src", tiny=True, text_encoder=False, seed=12)
    assert convert_main(["--src", str(d / "src"), "--out", str(d / "ckpt"), "--text-embedding",
                         str(d / "src" / "text_embedding.npy")]) == 0
    write_demo_inputs(d / "demo", 24, 32, 40)
    assert prepare_main(["--dataset", "synthetic", "--out", str(d / "data"), "--count", "2", "--size", "32x24"]) == 0
    return d


def _infer(world, out, *extra):
    return infer_main(["--checkpoint", str(world / "ckpt"), "--image", str(world / "demo" / "image.png"), "--sparse",
                       str(world / "demo" / "sparse.npy"), "--out", str(out), "--processing-resolution", "32", *extra])


# --- Data loss and corruption ----------------------------------------------------------------


def test_a_folder_another_tool_wrote_is_not_a_workdir_and_a_refused_run_writes_nothing(tmp_path, capsys):
    other = tmp_path / "other_tool"
    (other / "checkpoints" / "1000").mkdir(parents=True)
    (other / "checkpoints" / "1000" / "model.bin").write_bytes(b"another tool's weights")
    (other / "config.json").write_text(json.dumps({"lr": 0.1, "epochs": 3}))
    (other / "notes.txt").write_text("mine")
    before = hashes(other)
    assert train_main(["--workdir", str(other), *SMALL]) == 2
    assert "holds files train.run did not write (notes.txt)" in capsys.readouterr().err
    without_notes = tmp_path / "no_notes"  # config.json + checkpoints/ alone, not a TrainConfig: not a run either
    (without_notes / "checkpoints" / "1000").mkdir(parents=True)
    (without_notes / "config.json").write_text(json.dumps({"lr": 0.1}))
    assert train_main(["--workdir", str(without_notes), *SMALL]) == 2
    assert "holds files train.run did not write (checkpoints, config.json)" in capsys.readouterr().err
    assert hashes(other) == before and sorted(p.name for p in (other / "checkpoints").iterdir()) == ["1000"]

    # A run's workdir, refused by a later check (its data is missing): config.json stays as it was.
    marked = tmp_path / "marked"
    marked.mkdir()
    (marked / ".ssd-jax-train-run").write_text("")
    (marked / "config.json").write_text('{"the": "first run\'s"}')
    before = hashes(marked)
    args = ["--config", "paper", "--init", str(tmp_path / "ckpt"), "--hypersim", str(tmp_path / "none"),
            "--vkitti", str(tmp_path / "none")]
    assert train_main(["--workdir", str(marked), *args]) == 2
    assert hashes(marked) == before
    assert train_main(["--workdir", str(tmp_path / "new"), *args]) == 2  # a new workdir is not even made
    assert not (tmp_path / "new").exists() and "Hypersim" in capsys.readouterr().err


def test_one_writer_per_output_and_a_killed_writer_leaves_no_lock(world, tmp_path, capsys):
    workdir, out, results = tmp_path / "w", tmp_path / "depth.npy", tmp_path / "results"
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import contextlib, sys, time
        from ssd_jax.runtime.locks import exclusive
        with contextlib.ExitStack() as stack:
            for target in {[str(workdir), str(out), str(results)]!r}:
                stack.enter_context(exclusive(target, "test"))
            print("held", flush=True)
            time.sleep(600)
        """)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert train_main(["--workdir", str(workdir), *SMALL]) == 2
        assert f"{workdir} is in use by another train.run (process {holder.pid}" in capsys.readouterr().err
        assert _infer(world, out) == 2
        assert f"{out} is in use by another ssd_jax.infer (process {holder.pid}" in capsys.readouterr().err
        assert eval_main(["--data", str(world / "data"), "--method", "interpolation", "--out", str(results)]) == 2
        assert f"{results} is in use by another eval.run" in capsys.readouterr().err
        assert not out.exists() and not results.exists() and not workdir.exists()
    finally:
        holder.kill()  # SIGKILL: the kernel drops its locks
        holder.wait()
    assert _infer(world, out) == 0 and out.is_file()
    assert _infer(world, out) == 2 and "exists; pass --force" in capsys.readouterr().err  # the second: refused by name


def test_two_real_infer_processes_on_one_new_output_do_not_both_write(world, tmp_path):
    out = tmp_path / "race.npy"
    cmd = [sys.executable, "-m", "ssd_jax.infer", "--checkpoint", str(world / "ckpt"), "--image",
           str(world / "demo" / "image.png"), "--sparse", str(world / "demo" / "sparse.npy"), "--out", str(out),
           "--processing-resolution", "32"]
    procs = [subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [(p.wait(timeout=600), p.stderr.read()) for p in procs]
    codes = sorted(code for code, _ in results)
    assert codes == [0, 2], results  # one writes; the other is refused while it runs, or finds the output after
    refused = next(err for code, err in results if code == 2)
    assert "is in use by another ssd_jax.infer" in refused or "exists; pass --force" in refused, refused
    assert out.is_file()


def test_an_output_inside_an_input_is_refused(world, tmp_path, capsys):
    ckpt_before = hashes(world / "ckpt")
    assert _infer(world, tmp_path / "d.npy", "--vis", str(world / "ckpt" / "meta" / "metadata"), "--force") == 2
    assert f"lies inside the input {world / 'ckpt'}" in capsys.readouterr().err
    assert _infer(world, world / "ckpt" / "meta" / "depth.npy", "--force") == 2
    assert f"lies inside the input {world / 'ckpt'}" in capsys.readouterr().err
    assert hashes(world / "ckpt") == ckpt_before

    src = tmp_path / "release"  # eval.prepare --out equal to, or inside, the release it reads
    (src / "val_selection_cropped" / "image").mkdir(parents=True)
    Image.new("RGBA", (8, 8), (1, 2, 3, 4)).save(src / "val_selection_cropped" / "image" / "x_sync_image_0_image_02.png")
    src_before = hashes(src)
    for out in (src, src / "val_selection_cropped", src / "prepared"):
        assert prepare_main(["--dataset", "kitti", "--src", str(src), "--out", str(out)]) == 2
        assert "an output may not overlap an input" in capsys.readouterr().err
    assert hashes(src) == src_before and not (src / "prepared").exists()
    with Image.open(src / "val_selection_cropped" / "image" / "x_sync_image_0_image_02.png") as im:
        assert im.mode == "RGBA"
    assert eval_main(["--data", str(world / "data"), "--method", "interpolation", "--out", str(world / "data" / "r")]) == 2
    assert "lies inside the input --data" in capsys.readouterr().err
    assert convert_main(["--export", str(world / "ckpt"), "--out", str(world / "ckpt" / "exported")]) == 2
    assert "lies inside the input --export" in capsys.readouterr().err
    assert hashes(world / "ckpt") == ckpt_before


def test_a_checkpoint_without_its_tree_metadata_is_damaged_not_a_changed_command(tmp_path, caplog):
    import dataclasses
    import logging

    import jax.numpy as jnp
    import optax

    from train.checkpointing import TrainCheckpointError, TrainCheckpoints
    from train.config import PRESETS, to_dict

    cfg = PRESETS["demo"]

    def state(step):  # an optimizer state of named tuples, as a run's: without the tree metadata it does not restore
        w = jnp.full(4, step, jnp.float32)
        return {"w": w, "opt": optax.adam(1e-3).init(w), "step": jnp.asarray(step, jnp.int32)}

    like = state(0)
    ckpts = TrainCheckpoints(tmp_path / "c", keep=5)
    for step in (1, 2):
        ckpts.save(step, state(step), {"pos": step}, {"config": to_dict(cfg)})
    ckpts.close()
    (tmp_path / "c" / "2" / "state" / "_METADATA").unlink()
    ckpts = TrainCheckpoints(tmp_path / "c", keep=5)
    changed = dataclasses.replace(cfg, accumulation=2)
    with pytest.raises(TrainCheckpointError, match="this command changed accumulation: 1 -> 2; rerun with the original"):
        ckpts.restore_newest({**like, "extra": jnp.zeros(2)}, changed)  # a changed command: nothing is moved
    assert (tmp_path / "c" / "2").is_dir()
    caplog.set_level(logging.WARNING, logger="train")
    step, state, data, _ = ckpts.restore_newest(like, cfg)  # the same command: step 2 is damaged, set aside
    assert (step, data) == (1, {"pos": 1}) and (tmp_path / "c" / "2.unreadable").is_dir()
    assert f"training checkpoint {tmp_path / 'c' / '2'} is unreadable" in caplog.text
    ckpts.close()


# --- Unwritable places and full disks --------------------------------------------------------


def test_an_unwritable_output_is_one_line_in_every_tool(world, read_only_dir, capsys):
    ro = read_only_dir
    runs = {
        "infer": lambda: _infer(world, ro / "d.npy"),
        "eval.run": lambda: eval_main(["--data", str(world / "data"), "--method", "interpolation", "--out", str(ro / "r")]),
        "eval.prepare": lambda: prepare_main(["--dataset", "synthetic", "--out", str(ro / "p"), "--count", "1",
                                              "--size", "16x16"]),
        "convert": lambda: convert_main(["--src", str(world / "src"), "--out", str(ro / "c"), "--text-embedding",
                                         str(world / "src" / "text_embedding.npy")]),
        "convert --export": lambda: convert_main(["--export", str(world / "ckpt"), "--out", str(ro / "e")]),
        "train.run": lambda: train_main(["--workdir", str(ro / "w"), *SMALL]),
    }
    for tool, run in runs.items():
        code = run()
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and err and err[-1].startswith("error: ") and "Read-only file system" in err[-1], (tool, err)
        assert "Traceback" not in "\n".join(err), (tool, err)
    assert list(ro.iterdir()) == []


def test_a_full_disk_is_one_line_and_leaves_no_partial_output(world, small_disk, capsys):
    disk = small_disk(600)
    runs = {
        "eval.prepare": (lambda: prepare_main(["--dataset", "synthetic", "--out", str(disk / "p"), "--count", "40",
                                               "--size", "160x120"]), "No space left on device"),
        "convert": (lambda: convert_main(["--src", str(world / "src"), "--out", str(disk / "c"), "--text-embedding",
                                          str(world / "src" / "text_embedding.npy")]), "no space left on device"),
        "convert --export": (lambda: convert_main(["--export", str(world / "ckpt"), "--out", str(disk / "e")]),
                             "no space left on device"),
    }
    for tool, (run, message) in runs.items():
        code = run()
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and err[-1].startswith("error: ") and message in err[-1], (tool, err)
        assert "Traceback" not in "\n".join(err), (tool, err)
        assert sorted(p.name for p in disk.iterdir()) == [], (tool, list(disk.iterdir()))
    filler = disk / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT)
    try:  # the disk full to the last byte
        while os.write(fd, b"x" * 4096):
            pass
    except OSError:
        pass
    finally:
        os.close(fd)
    code = eval_main(["--data", str(world / "data"), "--method", "interpolation", "--out", str(disk / "r"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err[-1].startswith("error: ") and "No space left on device" in err[-1], err
    assert [p for p in disk.rglob("*") if p.is_file()] == [filler]


def test_an_unusable_compile_cache_folder_is_a_warning(tmp_path, monkeypatch, caplog):
    import logging

    import jax

    from ssd_jax.runtime import compile_cache

    before = jax.config.jax_compilation_cache_dir
    (tmp_path / "home").write_text("HOME is a file")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.delenv(compile_cache.ENV, raising=False)
    with caplog.at_level(logging.WARNING):
        assert compile_cache.enable() is None
    assert "cannot be used (Not a directory): compiling without it" in caplog.text
    assert jax.config.jax_compilation_cache_dir == before


# --- Resource bombs and signals --------------------------------------------------------------


def test_a_huge_processing_resolution_is_refused_before_it_allocates(world, tmp_path, capsys):
    t0 = time.perf_counter()
    assert _infer(world, tmp_path / "d.npy", "--processing-resolution", "200000") == 1
    err = capsys.readouterr().err
    assert "(its first activation alone)" in err and "lower the processing resolution" in err, err
    assert eval_main(["--data", str(world / "data"), "--checkpoint", str(world / "ckpt"), "--out", str(tmp_path / "r"),
                      "--processing-resolution", "200000", "--no-progress"]) == 1
    rows = (tmp_path / "r" / "results.csv").read_text()
    assert rows.count("(its first activation alone)") == 2 and time.perf_counter() - t0 < 120


def test_a_truncated_checkpoint_is_the_last_line_printed(world, tmp_path):
    import shutil

    ckpt = tmp_path / "ckpt"
    shutil.copytree(world / "ckpt", ckpt)
    for f in (ckpt / "params").rglob("*"):
        if f.is_file() and f.parent.name == "d":
            f.write_bytes(f.read_bytes()[:100])
    r = subprocess.run([sys.executable, "-m", "ssd_jax.infer", "--checkpoint", str(ckpt), "--image",
                        str(world / "demo" / "image.png"), "--sparse", str(world / "demo" / "sparse.npy"), "--out",
                        str(tmp_path / "d.npy")], cwd=ROOT, capture_output=True, text=True, timeout=300)
    last = r.stderr.strip().splitlines()[-1]
    assert r.returncode == 2 and last.startswith(f"error: checkpoint {ckpt} is unreadable"), r.stderr
    assert "Event loop is closed" not in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_a_second_ctrl_c_stops_training_at_once(tmp_path):
    workdir = tmp_path / "w"
    proc = subprocess.Popen([sys.executable, "-m", "train.run", "--workdir", str(workdir), *SMALL, "steps=500",
                             "save_every=1000"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    metrics = workdir / "metrics.jsonl"
    deadline = time.time() + 600
    while proc.poll() is None and time.time() < deadline and not (metrics.is_file() and metrics.read_text().count("\n") >= 2):
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()[0]
    proc.send_signal(signal.SIGINT)
    seen = []
    for line in proc.stdout:  # the first Ctrl-C's handler has run once it says so
        seen.append(line)
        if "Ctrl-C again stops at once" in line:
            break
    assert "Ctrl-C again stops at once" in "".join(seen), "".join(seen)
    t0 = time.perf_counter()
    proc.send_signal(signal.SIGINT)
    out = "".join(seen) + proc.communicate(timeout=60)[0]
    assert proc.returncode == -signal.SIGINT and time.perf_counter() - t0 < 5, out
    from ssd_jax.runtime.locks import exclusive

    with exclusive(workdir, "test"):  # the killed run left no lock behind
        pass


# --- Silent wrong answers --------------------------------------------------------------------


def test_a_fit_that_extrapolates_to_negative_depth_is_named(world, caplog):
    import logging

    from ssd_jax.pipeline import Pipeline

    pipe = Pipeline.from_checkpoint(world / "ckpt", processing_resolution=32)  # D_C = D: C does not change it
    rgb = np.asarray(Image.open(world / "demo" / "image.png").convert("RGB"))
    rel = pipe.predict(rgb, np.load(world / "demo" / "sparse.npy")).relative
    middle = np.unravel_index(np.argmin(np.abs(rel - np.median(rel))), rel.shape)
    top = np.unravel_index(np.argmax(rel), rel.shape)
    sparse = np.zeros(rel.shape, np.float32)
    sparse[middle], sparse[top] = 1.0, 30.0  # two points: the line through them falls below 0 m under the middle
    with caplog.at_level(logging.WARNING):
        depth = pipe(rgb, sparse)
    negative = int((depth < 0).sum())
    assert negative > 0
    assert f"the scale and shift fitted to 2 sparse point(s) give negative depth at {negative} pixel(s)" in caplog.text


def test_eval_options_and_hand_edited_rows_are_checked(world, tmp_path, capsys, caplog):
    import logging

    out = tmp_path / "r"
    base = ["--data", str(world / "data"), "--method", "interpolation", "--no-progress"]
    for limit in ("0", "-1"):
        with pytest.raises(SystemExit) as e:
            eval_main([*base, "--out", str(out), "--limit", limit])
        assert e.value.code == 2 and "--limit takes a number of images >= 1" in capsys.readouterr().err
    assert eval_main([*base, "--out", str(out)]) == 0
    good = json.loads((out / "summary.json").read_text())["settings"]["stored"]["mae"]
    lines = (out / "results.csv").read_text().splitlines()
    lines[1] = lines[1].replace(lines[1].split(",")[3], "-50", 1)
    lines[2] = lines[2].replace(lines[2].split(",")[3], "0.12x", 1)
    (out / "results.csv").write_text("\n".join(lines) + "\n")
    with caplog.at_level(logging.WARNING, logger="eval"):
        assert eval_main([*base, "--out", str(out)]) == 0
    assert "2 row(s) are not results this program wrote and are scored again: line 2 (mae -50 is negative); " \
           "line 3 (mae '0.12x' is not a number)" in caplog.text
    assert json.loads((out / "summary.json").read_text())["settings"]["stored"]["mae"] == pytest.approx(good)


def test_options_a_preset_does_not_read_are_refused(tmp_path, capsys):
    for option in ("--init", "--hypersim", "--vkitti"):
        with pytest.raises(SystemExit) as e:
            train_main(["--workdir", str(tmp_path / "w"), option, str(tmp_path)])
        assert e.value.code == 2 and "is read only with" in capsys.readouterr().err
    assert not (tmp_path / "w").exists()


def test_damaged_records_in_a_workdir_or_a_results_folder_are_named(tmp_path, capsys, caplog):
    import logging

    from eval.report import main as report_main
    from train.build import synthetic_scenes
    from train.config import PRESETS
    from train.loop import read_record

    (tmp_path / "init_eval.json").write_text('{"init": {"mae": 1.')
    (tmp_path / "summary.json").write_text("[]")
    with caplog.at_level(logging.WARNING, logger="train"):
        assert read_record(tmp_path / "init_eval.json", "the initial model's scores") is None
        assert read_record(tmp_path / "summary.json", "the summary") is None
    assert "init_eval.json is unreadable" in caplog.text and "holds a JSON list, not an object" in caplog.text
    (tmp_path / "synthetic").mkdir()
    (tmp_path / "synthetic" / "complete.json").write_text("")
    with pytest.raises(SystemExit, match="complete.json is unreadable"):
        synthetic_scenes(PRESETS["demo"], tmp_path / "synthetic")

    run = tmp_path / "run"
    run.mkdir()
    summary = {"method": "m", "dataset": "nyu", "settings": {"stored": {"mae": 1.0, "rmse": 2.0}}, "complete": True}
    for name, change, message in (("sampling", {"sampling": "50 steps"}, "'sampling' is not an object of integers"),
                                  ("dataset", {"dataset": "../../x"}, "dataset '../../x' is not a plain name")):
        (run / "summary.json").write_text(json.dumps({**summary, **change}))
        assert report_main([str(run), "--out", str(tmp_path / "rep")]) == 2
        assert message in capsys.readouterr().err, name
    (run / "summary.json").write_text(json.dumps(summary))
    (tmp_path / "a_file").write_text("x")
    assert report_main([str(run), "--out", str(tmp_path / "a_file")]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
    assert report_main([str(run), "--out", str(run / "report")]) == 2
    assert "lies inside the input folder #1" in capsys.readouterr().err
    assert report_main([str(run), "--out", str(tmp_path / "rep")]) == 0 and os.path.isfile(tmp_path / "rep" / "report.md")


def test_skip_existing_writes_only_what_is_missing(world, tmp_path):
    mine = tmp_path / "mine.npy"
    np.save(mine, np.arange(6))  # the user's own file where the output goes
    before = hashes(mine)
    assert _infer(world, mine, "--vis", str(tmp_path / "v.png"), "--skip-existing") == 0
    assert hashes(mine) == before and (tmp_path / "v.png").is_file()


def test_eval_report_keeps_files_it_did_not_write_and_refuses_runs_that_would_hide_each_other(world, tmp_path, capsys):
    from eval.report import main as report_main

    for name in ("a", "b"):
        assert eval_main(["--data", str(world / "data"), "--method", "interpolation", "--out", str(tmp_path / name),
                          "--no-progress"]) == 0
    capsys.readouterr()
    assert report_main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "rep")]) == 2
    assert "are both 'barycentric interpolation' on synthetic: one would hide the other" in capsys.readouterr().err
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "report.md").write_text("the user's notes")
    assert report_main([str(tmp_path / "a"), "--out", str(docs)]) == 2
    assert "holds report.md, which eval.report did not write" in capsys.readouterr().err
    assert (docs / "report.md").read_text() == "the user's notes"
    assert report_main([str(tmp_path / "a"), "--out", str(docs), "--force"]) == 0
    assert report_main([str(tmp_path / "a"), "--out", str(docs)]) == 0  # its own report from then on
    assert (docs / "report.md").read_text().startswith("# Depth completion results")


def test_seeds_sizes_and_old_scene_folders_are_checked(world, tmp_path, capsys):
    from train.build import synthetic_scenes
    from train.config import PRESETS, apply_overrides
    from train.data.synthetic import write_hypersim_layout, write_vkitti_layout

    with pytest.raises(SystemExit) as e:
        train_main(["--workdir", str(tmp_path / "w"), "seed=18446744073709551616"])
    assert e.value.code == 2 and "seed must be < 2^31" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        train_main(["--workdir", str(tmp_path / "w"), "synthetic_size=60000x60000"])
    assert e.value.code == 2 and "at most 2048 on each side" in capsys.readouterr().err
    assert _infer(world, tmp_path / "d.npy", "--method", "marigold-ls", "--steps", "1", "--seed", str(2**64)) == 2
    assert "seed must be an integer in [0, 4294967295]" in capsys.readouterr().err
    legacy = tmp_path / "legacy"  # scenes of an earlier version (no complete.json), at 64x64
    write_hypersim_layout(legacy / "hypersim", "train", 2, 64, 64, 0)
    write_hypersim_layout(legacy / "hypersim", "val", 1, 64, 64, 0)
    write_vkitti_layout(legacy / "vkitti", 1, 64, 64, 0)
    cfg = apply_overrides(PRESETS["demo"], ["synthetic_size=32x32"])
    with pytest.raises(SystemExit, match="synthetic scenes of an earlier version at 64x64, not 32x32"):
        synthetic_scenes(cfg, legacy)
    assert not (legacy / "complete.json").exists()


def test_the_other_tools_name_an_unwritable_out(read_only_dir, capsys):
    from convert.make_random import main as make_random_main
    from train.ablation import main as ablation_main

    with pytest.raises(SystemExit, match="Read-only file system"):
        make_random_main(["--out", str(read_only_dir / "m"), "--tiny"])
    assert ablation_main(["--out", str(read_only_dir / "a")]) == 2
    assert "Read-only file system" in capsys.readouterr().err
