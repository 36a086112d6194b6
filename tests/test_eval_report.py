"""eval.report on eval.run output folders written by hand (no model): the names it shows, Table 2's
time column, the reproduction table, the sweep plots and what it prints."""

import json

import numpy as np
import pytest
from PIL import Image

from eval import report as report_module
from eval.report import main as report_main
from eval.results import checkpoint_label, display_name, legacy_run_names, run_name

pytestmark = pytest.mark.cli

SAMPLING = {"steps": 50, "ensemble": 1, "seed": 2024, "ensembling": "points"}


def _setting(mae, rmse, latency=0.25, images=4):
    return {"images": images, "evaluated": images, "not_evaluated": {}, "num_points_median": 500.0, "mae": mae,
            "rmse": rmse, "pooled_mae": mae, "pooled_rmse": rmse, "latency_mean_s": latency,
            "latency_median_s": latency, "latency_first_s": 30.0}


def _folder(root, name, **summary):
    """An eval.run --out folder holding only its summary.json (what eval.report reads)."""
    folder = root / name
    folder.mkdir()
    (folder / "summary.json").write_text(json.dumps({"complete": True, "dtype": "float32", **summary}))
    return folder


@pytest.fixture
def runs(tmp_path):
    """Runs as this version's eval.run names them, and runs an earlier version named ``ssd:export``."""
    ssd = {"method": "Marigold-SSD (demo/export)", "algorithm": "ssd", "checkpoint": "/w/runs/demo/export",
           "protocol": {"name": "paper"}, "prompt": {"tokens": 77, "padding": "max_length"}}
    dc_old = {"method": "marigold-dc(50 steps, E=1, seed 2024):marigold", "algorithm": "marigold-dc",
              "checkpoint": "/w/marigold", "sampling": SAMPLING}
    interp_old = {"method": "interpolation", "dtype": None}  # from before the algorithm was recorded
    sweep = {"100": _setting(0.30, 0.60), "500": _setting(0.20, 0.45), "5000": _setting(0.10, 0.30)}
    return [
        _folder(tmp_path, "ssd", dataset="synthetic", settings={"stored": _setting(0.123, 0.456, latency=0.0421)}, **ssd),
        _folder(tmp_path, "ssd_nyu", dataset="nyu", settings={"stored": _setting(0.05, 0.13, latency=1.5)}, **ssd),
        _folder(tmp_path, "ssd_sweep", dataset="synthetic", settings=sweep, **ssd),
        _folder(tmp_path, "dc", dataset="synthetic", settings={"stored": _setting(0.2, 0.5, latency=12.34, images=1)},
                **dc_old),
        _folder(tmp_path, "dc_sweep", dataset="synthetic",
                settings={k: _setting(v["mae"] * 1.5, v["rmse"] * 1.2) for k, v in sweep.items()}, **dc_old),
        _folder(tmp_path, "interp", dataset="synthetic",
                settings={"stored": {k: v for k, v in _setting(0.4, 0.9).items() if not k.startswith("latency")}},
                **interp_old),
        _folder(tmp_path, "interp_sweep", dataset="synthetic",
                settings={k: _setting(v["mae"] * 2, v["rmse"] * 2, latency=0.003) for k, v in sweep.items()}, **interp_old),
    ]


def test_default_names_say_what_ran_and_an_earlier_versions_names_read_alike():
    ssd = {"algorithm": "ssd", "checkpoint": "/w/runs/demo/export", "dtype": "float32"}
    assert run_name(ssd) == "Marigold-SSD (demo/export)" and legacy_run_names(ssd) == {"ssd:export"}
    assert run_name({**ssd, "checkpoint": "/w/ckpt", "algorithm": "e2e-ls"}) == "Marigold-E2E + LS (ckpt)"
    assert run_name({**ssd, "dtype": "bfloat16", "variant": "frozen_vae_interpolated"}) == \
        "Marigold-SSD, frozen_vae_interpolated variant, bfloat16 (demo/export)"
    dc = {**ssd, "algorithm": "marigold-dc", "checkpoint": "/w/marigold_ckpt", "sampling": SAMPLING}
    assert run_name(dc) == "Marigold-DC, 50 steps (marigold_ckpt)"
    assert legacy_run_names(dc) == {"marigold-dc(50 steps, E=1, seed 2024):marigold_ckpt"}
    mls = {**dc, "algorithm": "marigold-ls", "sampling": {**SAMPLING, "ensemble": 10, "ensembling": "marigold"}}
    assert run_name(mls) == "Marigold + LS, 50 steps, ensemble 10 (marigold_ckpt)"
    optim = {**mls, "algorithm": "marigold-optim", "sampling": {**SAMPLING, "ensemble": 10, "seed": 7}}
    assert run_name(optim) == "Marigold + optim, 50 steps, ensemble 10, points ensembling, seed 7 (marigold_ckpt)"
    assert legacy_run_names(optim) == {"marigold-optim(50 steps, E=10, seed 7, points ensembling):marigold_ckpt"}
    assert run_name({"algorithm": "interpolation", "checkpoint": None}) == "barycentric interpolation"
    assert checkpoint_label("/w/run/checkpoints/1000") == "checkpoints/1000" and checkpoint_label("/export") == "export"
    # The report shows an earlier default name as this version's; a name the user chose stays.
    assert display_name({"method": "ssd:export", **ssd}) == "Marigold-SSD (demo/export)"
    assert display_name({"method": "ssd bfloat16:export", **ssd, "dtype": "bfloat16"}) == "Marigold-SSD, bfloat16 (demo/export)"
    assert display_name({"method": "interpolation"}) == "barycentric interpolation"
    assert display_name({"method": "mine", **ssd}) == "mine"
    assert display_name({"method": "x:y", "algorithm": "unknown", "checkpoint": "/y"}) == "x:y"


def test_report_tables_times_names_and_sweep_plot(runs, tmp_path, capsys, monkeypatch):
    legends = {}

    def recording(path, curves, title):
        legends[path.name] = plot(path, curves, title)
        return legends[path.name]

    plot = report_module.sweep_plot
    monkeypatch.setattr(report_module, "sweep_plot", recording)
    out = tmp_path / "report"
    assert report_main([*map(str, runs), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    text = (out / "report.md").read_text()
    assert printed.strip() == text.strip()  # both tables (and the sweep's) on the terminal too

    # Table 2: MAE | RMSE | time per dataset, the time the mean after the compiling first call.
    assert "| Method | NYUv2 MAE ↓ | RMSE ↓ | s/image, after compilation | Synthetic MAE ↓ | RMSE ↓ | " \
           "s/image, after compilation |\n| --- | ---: | ---: | ---: | ---: | ---: | ---: |" in printed
    assert "| Marigold-SSD (demo/export) | 0.050 | 0.130 | 1.5 | 0.123 | 0.456 | 0.0421 |" in printed
    assert "| Marigold-DC, 50 steps (marigold) |  |  |  | 0.200 | 0.500 | 12.3 ‡ |" in printed
    assert "‡ one image only: its time includes the compilation." in printed
    assert "| barycentric interpolation |  |  |  | 0.400 | 0.900 |  |" in printed  # an older summary: no time recorded
    assert "ssd:export" not in printed and "marigold-dc(" not in printed and "| interpolation |" not in printed

    # The reproduction table: each run beside the paper row of its algorithm (not of its name).
    assert "## Reproduction: measured against the paper (Table 2)" in printed
    assert "| Marigold-SSD (demo/export) (ssd) | NYUv2 | 0.050 | 0.052 | -0.002 | 0.130 | 0.134 | -0.004 |" in printed
    assert "| Marigold-DC, 50 steps (marigold) (marigold-dc) | Synthetic † |" in printed  # its summary has no prompt
    assert "- † Marigold-DC, 50 steps (marigold) on Synthetic: prompt not recorded (the row's: do_not_pad)" in printed
    assert "| barycentric interpolation (interpolation) | Synthetic |" in printed

    # The sweep: a table, and a plot embedded in report.md with a curve per method named in its legend.
    assert "## Sparsity sweep: Synthetic\n\n| Method | 100 pts MAE / RMSE | 500 pts MAE / RMSE | 5000 pts MAE / RMSE |" in text
    assert "| Marigold-DC, 50 steps (marigold) | 0.450 / 0.720 | 0.300 / 0.540 | 0.150 / 0.360 |" in text
    assert "![Synthetic: MAE and RMSE against the number of sparse points](sweep_synthetic.png)" in text
    assert legends == {"sweep_synthetic.png": ["Marigold-SSD (demo/export)", "Marigold-DC, 50 steps (marigold)",
                                               "barycentric interpolation"]}
    png = out / "sweep_synthetic.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = np.asarray(Image.open(png))
    assert img.shape[0] > 400 and img.shape[1] > 1000 and len(np.unique(img.reshape(-1, img.shape[-1]), axis=0)) > 10
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == ["report.md", "sweep_synthetic.png"]


def test_paper_row_by_shown_or_recorded_name(runs, tmp_path, capsys):
    paper = json.loads((report_module.PAPER_RESULTS).read_text())
    low = paper["methods"]["ssd-low-density"]["results"]["nyu"]
    args = [*map(str, runs[:2]), "--out", str(tmp_path / "rep")]
    assert report_main([*args, "--paper-row", "Marigold-SSD (demo/export)=ssd-low-density"]) == 0
    out = capsys.readouterr()
    row = f"| Marigold-SSD (demo/export) (ssd-low-density) | NYUv2 | 0.050 | {low[0]:.3f} | {0.05 - low[0]:+.3f} |"
    assert row in out.out and "warning" not in out.err
    # An older run, by the name its summary recorded; a name no run has is said so.
    assert report_main([*map(str, runs[3:4]), "--out", str(tmp_path / "rep"), "--paper-row",
                        "marigold-dc(50 steps, E=1, seed 2024):marigold=marigold-dc-ensemble", "--paper-row",
                        "ssd:nothing=ssd"]) == 0
    out = capsys.readouterr()
    assert "| Marigold-DC, 50 steps (marigold) (marigold-dc-ensemble) | Synthetic † |" in out.out
    assert "warning: --paper-row ssd:nothing=...: no run is named 'ssd:nothing' (runs: " \
           "'Marigold-DC, 50 steps (marigold)')" in out.err


def test_two_runs_shown_under_one_name_are_refused(runs, tmp_path, capsys):
    # An old run and a new one of the same checkpoint: one name, one table cell.
    again = json.loads((runs[0] / "summary.json").read_text())
    again["method"] = "ssd:export"
    _folder(tmp_path, "old_ssd", **again)
    assert report_main([str(runs[0]), str(tmp_path / "old_ssd"), "--out", str(tmp_path / "rep")]) == 2
    assert "are both 'Marigold-SSD (demo/export)' on synthetic" in capsys.readouterr().err


def test_time_cell_formats():
    from eval.results import table2

    entries = [{"method": "m", "dataset": "nyu", "label": "", "summary": _setting(0.1, 0.2, latency=x)}
               for x in (float("nan"),)]
    assert table2(entries, times=True).splitlines()[2] == "| m | 0.100 | 0.200 |  |"
    assert "s/image" not in table2(entries)  # eval.run's table.md: as before
    for latency, cell in ((0.000432, "0.000432"), (2.5, "2.5"), (1234.5, "1234")):
        e = [{"method": "m", "dataset": "nyu", "label": "", "summary": _setting(0.1, 0.2, latency=latency)}]
        assert table2(e, times=True).splitlines()[2].endswith(f" | {cell} |"), latency


def test_a_sweeps_columns_go_by_the_number_of_points():
    from eval.results import table2

    entries = [{"method": "m", "dataset": "synthetic", "label": f"({k} pts)", "summary": {"mae": k, "rmse": k}}
               for k in (10, 1000, 200, 41)]
    head = table2(entries).splitlines()[0]
    where = [head.index(f"({k} pts)") for k in (10, 41, 200, 1000)]
    assert where == sorted(where)
