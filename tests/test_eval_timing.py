"""eval.timing runs end to end (tiny configs: a smoke run of the harness, not a benchmark)."""

import json

from eval.timing import main


def test_timing_harness_writes_interleaved_figures(tmp_path):
    out = tmp_path / "timing.json"
    assert main(["--unet", "tiny", "--sizes", "32x32", "--warmup", "1", "--repeats", "2",
                 "--train", "--train-unet", "tiny", "--train-size", "32x32", "--second-process", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    fwd = {(r["setting"], r["runner"]): r for r in rep["forward"]}
    assert {s for s, _ in fwd} == {"32x32 float32 b1"}
    for setting in ("32x32 float32 b1",):
        jax_row = fwd[(setting, "jax float32")]
        torch_rows = [fwd[(setting, f"torch float32 {lay}")] for lay in ("nchw", "channels_last")]
        assert jax_row["stats"]["n"] == 2 and jax_row["flops"] > 0 and jax_row["compile_s"] > 0
        best = min(t["stats"]["median_s"] for t in torch_rows)
        assert abs(jax_row["ratio"] - jax_row["stats"]["median_s"] / best) < 1e-12
    train = {r["runner"]: r for r in rep["train"]}
    assert train["jax train float32"]["stats"]["median_s"] > 0 and train["jax train float32"]["ratio"] > 0
    sp = rep["second_process"]
    assert sp["first"]["compile_s"] > 0 and sp["second"]["compile_s"] >= 0 and sp["compile_ratio"] > 0
    assert rep["machine"]["jax_conv_algorithm"] == "auto" and rep["machine"]["matmul_peak_tflops"]["float32"] > 0
