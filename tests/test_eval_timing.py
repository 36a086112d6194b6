"""eval.timing runs end to end (tiny configs: a smoke run of the harness, not a benchmark)."""

import json

import numpy as np
import pytest

from eval.timing import main
from eval.timing_workers import Worker, WorkerError, _load_leaves, _save_leaves


def test_timing_harness_writes_interleaved_figures(tmp_path):
    out = tmp_path / "timing.json"
    assert main(["--unet", "tiny", "--sizes", "32x32", "--warmup", "1", "--repeats", "2",
                 "--train", "--train-unet", "tiny", "--train-size", "32x32", "--second-process", "--json", str(out),
                 "--worker-env", "SSD_JAX_TIMING_PROBE=a=b"]) == 0
    rep = json.loads(out.read_text())
    assert rep["machine"]["processes"] == "a JAX and a torch worker"
    env = rep["machine"]["jax_worker_env"]
    assert env == rep["machine"]["torch_worker_env"] and env["SSD_JAX_TIMING_PROBE"] == "a=b"
    assert "GLIBC_TUNABLES" in env  # the malloc setting each worker ran under is always recorded
    fwd = {(r["setting"], r["runner"]): r for r in rep["forward"]}
    assert {s for s, _ in fwd} == {"32x32 float32 b1"}
    for setting in ("32x32 float32 b1",):
        jax_row = fwd[(setting, "jax float32")]
        torch_rows = [fwd[(setting, f"torch float32 {lay}")] for lay in ("nchw", "channels_last")]
        assert jax_row["stats"]["n"] == 2 and jax_row["flops"] > 0 and jax_row["compile_s"] > 0
        assert len(jax_row["stats"]["times_s"]) == 2 and all(t > 0 for t in jax_row["stats"]["times_s"])
        assert len(jax_row["stats"]["user_s"]) == len(jax_row["stats"]["system_s"]) == 2
        assert sum(jax_row["stats"]["user_s"]) > 0 and len(jax_row["stats"]["minor_faults"]) == 2
        best = min(t["stats"]["median_s"] for t in torch_rows)
        assert abs(jax_row["ratio"] - jax_row["stats"]["median_s"] / best) < 1e-12
    train = {r["runner"]: r for r in rep["train"]}
    assert train["jax train float32"]["stats"]["median_s"] > 0 and train["jax train float32"]["ratio"] > 0
    sp = rep["second_process"]
    assert sp["first"]["compile_s"] > 0 and sp["second"]["compile_s"] >= 0 and sp["compile_ratio"] > 0
    assert rep["machine"]["jax_conv_algorithm"] == "auto" and rep["machine"]["matmul_peak_tflops"]["float32"] > 0


def test_one_process_mode(tmp_path):
    out = tmp_path / "timing.json"
    assert main(["--unet", "tiny", "--sizes", "32x24", "--warmup", "0", "--repeats", "1", "--one-process",
                 "--torch-layouts", "nchw", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["machine"]["processes"] == "one"
    assert [r["runner"] for r in rep["forward"]] == ["jax float32", "torch float32 nchw"]
    assert rep["forward"][0]["setting"] == "32x24 float32 b1" and rep["forward"][0]["stats"]["n"] == 1


def test_weights_round_trip_through_the_folder(tmp_path):
    tree = {"unet": {"conv_in": {"kernel": np.arange(6.0).reshape(2, 3), "bias": np.ones(2)}}, "text_embedding": np.zeros((3, 4))}
    _save_leaves(tree, tmp_path)
    back = _load_leaves(tmp_path)
    assert back.keys() == tree.keys() and back["unet"]["conv_in"].keys() == {"kernel", "bias"}
    np.testing.assert_array_equal(back["unet"]["conv_in"]["kernel"], tree["unet"]["conv_in"]["kernel"])
    assert back["text_embedding"].shape == (3, 4) and back["text_embedding"].dtype == np.float32


def test_worker_env_must_be_key_value_and_needs_workers(tmp_path):
    with pytest.raises(SystemExit, match="not KEY=VALUE"):
        main(["--worker-env", "NOEQUALS", "--json", str(tmp_path / "t.json")])
    with pytest.raises(SystemExit, match="needs the worker processes"):
        main(["--worker-env", "A=1", "--one-process", "--json", str(tmp_path / "t.json")])


def test_worker_failures_name_the_command():
    w = Worker("probe")
    try:
        with pytest.raises(WorkerError, match=r"probe worker's 'once' failed:(.|\n)*KeyError"):
            w.request("once", "no such runner", True)
        w.request("drop_runners")  # still serving after an error
        w._proc.kill()
        w._proc.join()
        with pytest.raises(WorkerError, match="probe worker died during 'drop_runners'"):
            w.request("drop_runners")
    finally:
        w.close()
