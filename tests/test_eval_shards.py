"""eval.run --shard I/N and --merge: N shards joined give the rows, summary and table of one run of
all images; a missing, doubled, foreign or unfinished shard is refused by name; a lone shard is not
a result (interpolation baseline, no model)."""

import csv
import hashlib
import json
import shutil
from types import SimpleNamespace

import numpy as np
import pytest

from eval.prepare import main as prepare_main
from eval.report import main as report_main
from eval.run import main as run_main

pytestmark = pytest.mark.cli

TIMES = ("latency_mean_s", "latency_median_s", "latency_first_s")


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """7 synthetic images, one without valid GT and one unreadable (failures recorded as rows), the
    three shards of the interpolation baseline and the same run of all images."""
    d = tmp_path_factory.mktemp("shards")
    assert prepare_main(["--dataset", "synthetic", "--out", str(d / "data"), "--count", "7", "--size", "32x24"]) == 0
    names = sorted(p.stem for p in (d / "data" / "gt").glob("*.npy"))
    np.save(d / "data" / "gt" / f"{names[1]}.npy", np.zeros((24, 32), np.float32))
    (d / "data" / "rgb" / f"{names[4]}.png").write_bytes((d / "data" / "rgb" / f"{names[4]}.png").read_bytes()[:40])
    base = ["--data", str(d / "data"), "--method", "interpolation", "--no-progress"]
    assert run_main([*base, "--out", str(d / "full")]) == 1  # two images not evaluated
    for i in range(3):  # shard 1 holds both failed images
        assert run_main([*base, "--shard", f"{i}/3", "--out", str(d / f"s{i}of3")]) == (1 if i == 1 else 0)
    return SimpleNamespace(root=d, names=names, base=base)


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _hashes(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def _without_times(summary):
    return {**summary, "settings": {s: {k: v for k, v in x.items() if k not in TIMES} for s, x in summary["settings"].items()}}


def _assert_same_run(merged, full):
    """The rows (all but the time), run.json, summary.json (all but the times) and table.md of two results folders."""
    drop = ("latency_s",)
    assert [{k: v for k, v in r.items() if k not in drop} for r in _rows(merged / "results.csv")] == \
        [{k: v for k, v in r.items() if k not in drop} for r in _rows(full / "results.csv")]
    assert json.loads((merged / "run.json").read_text()) == json.loads((full / "run.json").read_text())
    a, b = (json.loads((f / "summary.json").read_text()) for f in (merged, full))
    assert _without_times(a).keys() == _without_times(b).keys() and a["shard"] is None and a["complete"]
    for s, x in _without_times(b)["settings"].items():
        got = _without_times(a)["settings"][s]
        for k, v in x.items():
            assert got[k] == (pytest.approx(v, rel=0, abs=1e-12) if isinstance(v, float) else v), (s, k)
    assert {k: v for k, v in a.items() if k != "settings"} == {k: v for k, v in b.items() if k != "settings"}
    assert (merged / "table.md").read_text() == (full / "table.md").read_text()


def test_three_shards_merged_equal_one_run_of_all_images(bench, tmp_path, capsys):
    d, names = bench.root, bench.names
    for i in range(3):
        shard = d / f"s{i}of3"
        assert [r["name"] for r in _rows(shard / "results.csv")] == names[i::3]
        record = json.loads((shard / "summary.json").read_text())["shard"]
        assert record == {"index": i, "count": 3, "expected": len(names[i::3]), "scored": len(names[i::3]), "total": 7,
                          "settings": ["stored"], "names": names[i::3]}
        assert f"(shard {i} of 3)" in (shard / "table.md").read_text()
    before = {i: _hashes(d / f"s{i}of3") for i in range(3)}
    out = tmp_path / "merged"
    shards = [str(d / f"s{i}of3") for i in (2, 0, 1)]  # in any order
    assert run_main(["--merge", *shards, "--out", str(out)]) == 1  # the two failed images, as the full run
    assert "merged 3 shards" in capsys.readouterr().out
    _assert_same_run(out, d / "full")
    st = json.loads((out / "summary.json").read_text())["settings"]["stored"]
    assert st["images"] == 7 and st["evaluated"] == 5 and set(st["not_evaluated"]) == {names[1], names[4]}
    assert all(_hashes(d / f"s{i}of3") == before[i] for i in range(3))  # the shards are only read
    # The merged folder is a results folder like any other: a merge again replaces what the last one wrote, the
    # report reads it, and eval.run resumes it (scoring again only the unreadable image, as for its own folder).
    rows = (out / "results.csv").read_text()
    assert run_main(["--merge", *shards, "--out", str(out)]) == 1 and (out / "results.csv").read_text() == rows
    assert report_main([str(out), "--out", str(tmp_path / "report")]) == 0
    assert run_main([*bench.base, "--out", str(out)]) == 1
    assert json.loads((out / "summary.json").read_text())["settings"]["stored"]["mae"] == st["mae"]
    # --shard 0/1 is the run of all images: it resumes that run's folder.
    assert run_main([*bench.base, "--shard", "0/1", "--out", str(d / "full")]) == 1


def test_a_sweep_with_limit_merged_equals_one_run(bench, tmp_path):
    """--limit 6 takes the first 6 images, then each shard every 3rd of those; the settings keep the order asked."""
    args = [*bench.base, "--num-points", "40,10", "--limit", "6"]
    assert run_main([*args, "--out", str(tmp_path / "full")]) == 1
    for i in range(3):
        assert run_main([*args, "--shard", f"{i}/3", "--out", str(tmp_path / f"s{i}")]) == (1 if i == 1 else 0)
        record = json.loads((tmp_path / f"s{i}" / "summary.json").read_text())["shard"]
        assert record["names"] == bench.names[:6][i::3] and record["total"] == 6 and record["settings"] == ["40", "10"]
    out = tmp_path / "merged"
    assert run_main(["--merge", *(str(tmp_path / f"s{i}") for i in range(3)), "--out", str(out)]) == 1
    _assert_same_run(out, tmp_path / "full")
    assert [r["setting"] for r in _rows(out / "results.csv")][:2] == ["40", "10"]
    assert (out / "sweep.png").stat().st_size > 1000


def _merge_error(capsys, *args):
    code = run_main(["--merge", *map(str, args[:-1]), "--out", str(args[-1])])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    return err


def test_merge_refuses_missing_doubled_foreign_and_unfinished_shards(bench, tmp_path, capsys):
    d, base = bench.root, bench.base
    s0, s1, s2, out = d / "s0of3", d / "s1of3", d / "s2of3", tmp_path / "out"
    assert "shard 1 of 3 is missing (given: 0, 2)" in _merge_error(capsys, s0, s2, out)
    assert "shards 1, 2 of 3 are missing" in _merge_error(capsys, s0, out)
    assert f"shard 0 of 3 is given twice: {s0} and {s0}" in _merge_error(capsys, s0, s0, s1, s2, out)
    # Shards of another count, of another run (another name), of the full run, an unfinished shard.
    assert run_main([*base, "--shard", "1/2", "--out", str(tmp_path / "s1of2")]) == 1
    err = _merge_error(capsys, s0, tmp_path / "s1of2", s2, out)
    assert f"{s0} is shard 0 of 3 but {tmp_path / 's1of2'} is shard 1 of 2" in err
    assert run_main([*base, "--shard", "1/3", "--name", "mine", "--out", str(tmp_path / "mine")]) == 1
    err = _merge_error(capsys, s0, tmp_path / "mine", s2, out)
    assert "are shards of different runs (method: 'barycentric interpolation' -> 'mine')" in err
    assert "holds a run of all images (no --shard)" in _merge_error(capsys, s0, s1, d / "full", out)
    cut = tmp_path / "cut"
    shutil.copytree(s1, cut)
    lines = (cut / "results.csv").read_text().splitlines(keepends=True)
    (cut / "results.csv").write_text("".join(lines[:-1]))  # one of its two rows lost
    assert f"{cut} is incomplete: 1 of the 2 images of shard 1 of 3 have results" in _merge_error(capsys, s0, cut, s2, out)
    (cut / "summary.json").unlink()  # a shard still running, or killed
    assert f"{cut} has no summary.json" in _merge_error(capsys, s0, cut, s2, out)
    (cut / "summary.json").write_text('{"shard": {"index": 1}}')
    assert "its 'shard' record is not one eval.run --shard writes" in _merge_error(capsys, s0, cut, s2, out)
    assert not out.exists()  # nothing written by a refused merge
    # An --out the merge did not write is replaced only with --force; an --out inside a shard is refused.
    other = tmp_path / "other"
    shutil.copytree(d / "full", other)
    (other / "notes.txt").write_text("mine")
    assert "holds run.json, results.csv, summary.json, ..., which eval.run --merge did not write" in \
        _merge_error(capsys, s0, s1, s2, other)
    assert run_main(["--merge", str(s0), str(s1), str(s2), "--out", str(other), "--force"]) == 1
    assert (other / "notes.txt").read_text() == "mine"
    assert "may not overlap an input" in _merge_error(capsys, s0, s1, s2, s1 / "merged")
    with pytest.raises(SystemExit) as e:
        run_main(["--merge", str(s0), str(s1), str(s2), "--method", "interpolation", "--out", str(out)])
    assert e.value.code == 2 and "--merge takes the shards' settings from their folders: leave out --method" in \
        capsys.readouterr().err


@pytest.mark.parametrize("value, message", [("3/3", "I counts from 0 to N - 1 (here 0 to 2), got '3/3'"),
                                            ("-1/3", "takes I/N"), ("1/0", "needs N >= 1 shards"), ("a", "takes I/N"),
                                            ("1/2/3", "takes I/N"), ("1.5/3", "takes I/N"), ("", "takes I/N")])
def test_a_bad_shard_is_one_argparse_line(bench, tmp_path, capsys, value, message):
    with pytest.raises(SystemExit) as e:
        run_main([*bench.base, f"--shard={value}", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.splitlines()
    assert e.value.code == 2 and err[-1].startswith("python -m eval.run: error: argument --shard: ") and message in err[-1]
    assert not (tmp_path / "out").exists()


def test_a_shard_resumes_only_as_that_shard_and_is_no_result_alone(bench, tmp_path, capsys):
    d, base = bench.root, bench.base
    out = tmp_path / "s1"
    assert run_main([*base, "--shard", "1/3", "--out", str(out)]) == 1
    rows = (out / "results.csv").read_text()
    assert run_main([*base, "--shard", "1/3", "--out", str(out)]) == 1  # the same shard resumes
    capsys.readouterr()
    for other, shown in (["--shard", "2/3"], "1/3 -> 2/3"), (["--shard", "1/4"], "1/3 -> 1/4"), ([], "1/3 -> none"):
        assert run_main([*base, *other, "--out", str(out)]) == 2
        assert f"holds results of a different run (shard: {shown}); use another --out" in capsys.readouterr().err
    assert (out / "results.csv").read_text() == rows
    # A shard holding no image (more shards than images) is refused before anything is written.
    assert run_main([*base, "--limit", "2", "--shard", "2/3", "--out", str(tmp_path / "empty")]) == 2
    assert "the benchmark's 2 image(s) leave this shard none; use at most 2 shards" in capsys.readouterr().err
    assert not (tmp_path / "empty").exists()
    # eval.report takes a merged folder, not a lone shard.
    assert report_main([str(d / "full"), str(out), "--out", str(tmp_path / "report")]) == 2
    err = capsys.readouterr().err
    assert f"{out} holds shard 1 of 3 of a benchmark, not its result" in err and "eval.run --merge" in err
    assert not (tmp_path / "report").exists()


def test_a_merges_mean_time_leaves_out_each_shards_compiling_call():
    from eval.results import summarize

    rows = [{"setting": "stored", "name": str(i), "num_points": 5, "mae": 1.0, "rmse": 1.0, "n_pixels": 4,
             "latency_s": t, "error": ""} for i, t in enumerate([5.0, 3.0, 1.0, 2.0])]
    one, merged = summarize(rows)["stored"], summarize(rows, compiled=2)["stored"]
    assert one["latency_first_s"] == 5.0 and one["latency_mean_s"] == pytest.approx(2.0)
    assert merged["latency_first_s"] == pytest.approx(4.0) and merged["latency_mean_s"] == pytest.approx(1.5)
    assert summarize(rows[:2], compiled=2)["stored"]["latency_mean_s"] == pytest.approx(4.0)  # no call after them: all
