"""speed.timing runs end to end (tiny configs: a smoke run of the harness, not a benchmark)."""

import json

import numpy as np
import pytest

from speed import workers
from speed.host import cpu_record
from speed.timing import main
from speed.workers import Worker, WorkerError, _load_leaves, _save_leaves

pytestmark = pytest.mark.cli


def test_timing_harness_writes_interleaved_figures(tmp_path, capsys):
    out = tmp_path / "timing.json"
    assert main(["--unet", "tiny", "--sizes", "32x32", "--warmup", "0", "--repeats", "2",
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
    assert rep["machine"]["jax_conv_algorithm"] == "auto"
    peaks = rep["machine"]["matmul_peak_tflops"]
    assert set(peaks) == {"XLA", "torch"} and peaks["XLA"]["float32"] > 0 and peaks["torch"]["float32"] > 0
    # the host is recorded and named in every table printed
    assert rep["machine"]["host"] == cpu_record() and rep["machine"]["host_line"].startswith("host: ")
    printed = capsys.readouterr().out
    tables = printed.count("median ms") + printed.count("compile, fresh cache vs second process")
    assert tables == 3 and printed.count(rep["machine"]["host_line"]) == 1 + tables


def test_one_process_mode_with_marigold_dc(tmp_path, capsys):
    out = tmp_path / "timing.json"
    assert main(["--unet", "tiny", "--sizes", "32x24", "--warmup", "0", "--repeats", "1", "--one-process",
                 "--torch-layouts", "nchw", "--methods", "ssd,marigold-dc", "--dc-steps", "2", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["machine"]["processes"] == "one"
    assert [r["runner"] for r in rep["forward"]] == ["jax float32", "torch float32 nchw"]
    assert rep["forward"][0]["setting"] == "32x24 float32 b1" and rep["forward"][0]["stats"]["n"] == 1
    # Marigold-DC timed in the same interleaved run, and the runtime table built from both
    dc = {r["runner"]: r for r in rep["marigold_dc"]}
    assert set(dc) == {"jax marigold-dc float32", "torch marigold-dc float32 nchw"}
    assert dc["jax marigold-dc float32"]["setting"] == "32x24 float32 b1 marigold-dc 2 step(s)"
    assert dc["jax marigold-dc float32"]["xla_memory_bytes"] > 0
    assert dc["jax marigold-dc float32"]["d_remat"] is False  # D's activations fit: kept, as the pipeline does
    row, = rep["runtime"]
    assert row["size"] == "32x24" and row["projected"] and row["dc_steps_timed"] == 2
    jax_dc, jax_ssd = dc["jax marigold-dc float32"]["stats"]["median_s"], rep["forward"][0]["stats"]["median_s"]
    assert row["jax"]["dc_50_median_s"] == pytest.approx(jax_dc * 25) and row["jax"]["dc_per_step_median_s"] == jax_dc / 2
    assert row["jax"]["dc_over_ssd"] == pytest.approx(jax_dc * 25 / jax_ssd)
    torch_dc = dc["torch marigold-dc float32 nchw"]["stats"]["median_s"]
    assert row["jax_over_torch_dc_per_step"] == pytest.approx(jax_dc / torch_dc)
    printed = capsys.readouterr().out
    assert "runtime, seconds per image" in printed and "*(2)" in printed  # the projection is marked
    assert printed.count(rep["machine"]["host_line"]) == 4  # at the start, SSD's, Marigold-DC's and the runtime table
    with pytest.raises(SystemExit, match="--methods takes"):
        main(["--methods", "ssd,marigold", "--json", str(tmp_path / "t.json")])


def test_no_torch_leaves_no_torch_process_holding_the_weights(tmp_path, monkeypatch):
    """--no-torch: by the time JAX loads the weights and runs, no torch process is alive."""
    started, checked = [], []

    class Tracked(Worker):
        def __init__(self, name, env=None):
            super().__init__(name, env)
            started.append(self)

        def request(self, command, *args):
            if command in ("load_jax", "jax_forward"):
                checked.append([w._proc.is_alive() for w in started if w.name == "torch"])
            return super().request(command, *args)

    monkeypatch.setattr(workers, "Worker", Tracked)
    out = tmp_path / "timing.json"
    assert main(["--unet", "tiny", "--sizes", "32x32", "--warmup", "0", "--repeats", "1", "--no-torch",
                 "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["machine"]["processes"] == "a JAX worker (the weights built by a torch process that exits)"
    assert rep["machine"]["torch"].startswith("2.")  # the closed worker's versions are recorded
    assert [r["runner"] for r in rep["forward"]] == ["jax float32"] and set(rep["machine"]["matmul_peak_tflops"]) == {"XLA"}
    assert [w.name for w in started] == ["jax", "torch", "torch"]  # the worker, then the builder that exits
    assert checked == [[False, False], [False, False]]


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


def test_train_alone_runs_each_step_in_a_fresh_process(tmp_path, monkeypatch):
    monkeypatch.setenv("SSD_JAX_COMPILE_CACHE", str(tmp_path / "cache"))  # JAX's first process compiles
    out = tmp_path / "timing.json"
    assert main(["--no-forward", "--train", "--train-alone", "--train-unet", "tiny", "--train-size", "32x32",
                 "--warmup", "0", "--repeats", "2", "--torch-layouts", "nchw", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    rows = {r["runner"]: r for r in rep["train"]}
    assert set(rows) == {"jax train float32", "torch train float32 nchw"}
    assert all(r["setting"] == "train 32x32 float32 b1 unet=tiny alone" for r in rows.values())
    pids = {name: r["stats"]["pid"] for name, r in rows.items()}
    assert all(len(p) == 2 and len(set(p)) == 2 for p in pids.values())  # one process per timed step
    assert not set(pids["jax train float32"]) & set(pids["torch train float32 nchw"])
    jax_row = rows["jax train float32"]
    assert jax_row["stats"]["n"] == 2 and jax_row["compile_s"] > 0 and len(jax_row["cached_compile_s"]) == 1
    assert jax_row["ratio"] == jax_row["stats"]["median_s"] / rows["torch train float32 nchw"]["stats"]["median_s"]


def test_train_alone_needs_train_and_workers(tmp_path):
    with pytest.raises(SystemExit, match="--train-alone .* needs --train"):
        main(["--train-alone", "--json", str(tmp_path / "t.json")])
    with pytest.raises(SystemExit, match="no --one-process"):
        main(["--train", "--train-alone", "--one-process", "--json", str(tmp_path / "t.json")])


def test_torch_reference_alone_has_the_weights_of_the_pair():
    """--train-alone's torch processes rebuild the reference from its seed: the JAX side loads the
    pair's Flax params, so both must hold the same weights."""
    from flax import traverse_util

    from convert import reference_configs as rc
    from convert.reference_pair import flax_params_of, reference_pair, reference_torch

    ref, params, _ = reference_pair(rc.TINY_VAE, rc.TINY_UNET, seed=3)
    alone, config = reference_torch(rc.TINY_VAE, rc.TINY_UNET, seed=3)
    a, b = ref.state_dict(), alone.state_dict()
    assert a.keys() == b.keys() and all(bool((a[k] == b[k]).all()) for k in a)
    flat, again = (traverse_util.flatten_dict(p) for p in (params, flax_params_of(alone, config)))
    assert flat.keys() == again.keys() and all(np.array_equal(flat[k], again[k]) for k in flat)
    other, _ = reference_torch(rc.TINY_VAE, rc.TINY_UNET, seed=4)
    assert not bool((other.state_dict()["unet.conv_in.weight"] == a["unet.conv_in.weight"]).all())


def test_dc_parts_are_each_timed(tmp_path):
    from speed.dc_parts import main as parts_main

    out = tmp_path / "parts.json"
    assert parts_main(["--unet", "tiny", "--size", "32x24", "--repeats", "1", "--json", str(out)]) == 0
    parts = json.loads(out.read_text())["median_s"]
    names = ("unet forward", "unet forward+backward", "D forward")
    assert {f"jax {n}" for n in names} | {"jax D forward+backward, remat", "jax D forward+backward, no remat"} <= set(parts)
    assert {f"torch {lay} {n}" for lay in ("nchw", "channels_last") for n in (*names, "D forward+backward")} <= set(parts)
    assert all(v > 0 for v in parts.values()) and len(parts) == 13



def test_batching_times_the_pipeline_and_the_artefact_per_image(tmp_path, capsys):
    from speed.batching import main as batching_main

    out = tmp_path / "batching.json"
    assert batching_main(["--unet", "tiny", "--size", "32x32", "--batch-sizes", "1,3", "--repeats", "1",
                          "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [(r["system"], r["batch"]) for r in rows] == [("Pipeline", 1), ("Pipeline", 3), ("exported", 1), ("exported", 3)]
    assert all(r["s_per_image"] > 0 for r in rows) and rows[0]["ratio_to_first"] == rows[2]["ratio_to_first"] == 1.0
    assert "| exported | 3 |" in capsys.readouterr().out
    assert batching_main(["--batch-sizes", "0,2"]) == 2
