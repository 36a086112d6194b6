"""The web demo (``python -m ssd_jax.demo``): its logic without a browser (the same named errors as
``ssd_jax.infer``, the same depth as a direct Pipeline call, the GT sampling), its command line,
and the page itself in a real headless Chromium driven by playwright (``browser``: .ci/run runs it
as its own job, after installing Debian's chromium and the demo extra).

``SSD_JAX_DEMO_SCREENSHOT=docs/images/demo.png`` makes the browser test write its screenshot of
the page with a result there (the docs' picture); by default it goes to the test's tmp_path."""

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from test_core import tiny_model

from ssd_jax import demo as demo_module
from ssd_jax.checkpoint import save_checkpoint
from ssd_jax.demo import Demo, sample_points
from ssd_jax.depth.interpolation import barycentric_interpolate
from ssd_jax.depth.metrics import mae_rmse
from ssd_jax.pipeline import InputError, Pipeline

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "samples" / "room"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    """The core tests' random tiny model, recording the demo's training resolution (64, the
    sample's size) as train.run's export does, with its plain decoder: ssd and e2e-ls both run."""
    params, config = tiny_model()
    return save_checkpoint(tmp_path_factory.mktemp("demo") / "ckpt", params, config, decoder_is_vae=True,
                           processing_resolution=64)


@pytest.fixture(scope="module")
def demo(ckpt, tmp_path_factory):
    return Demo.from_checkpoint(ckpt, tmp_path_factory.mktemp("demo_out"))


def test_a_run_is_the_pipelines_depth_written_as_float32_npy(demo, ckpt):
    assert demo.methods == ["ssd", "e2e-ls", "interpolation"] and demo.processing_resolution == 64
    r = demo.run(SAMPLE / "image.png", SAMPLE / "sparse.npy", SAMPLE / "gt.npy")
    saved = np.load(r.npy)
    assert saved.dtype == np.float32 and saved.shape == (64, 64) and np.all(np.isfinite(saved))
    assert r.npy.parent.parent == demo.out_dir and Image.open(r.picture).format == "PNG"
    direct = Pipeline.from_checkpoint(ckpt)(SAMPLE / "image.png", SAMPLE / "sparse.npy")
    np.testing.assert_allclose(saved, direct, atol=1e-5)
    mae, rmse, _ = mae_rmse(direct, np.load(SAMPLE / "gt.npy"))
    assert r.lines[0].startswith("time ") and "41 points from sparse.npy" in r.lines[1]
    assert r.lines[2].endswith(f"MAE {mae:.3f} m, RMSE {rmse:.3f} m")
    plain = demo.run(SAMPLE / "image.png", SAMPLE / "sparse.npy", method="e2e-ls")
    assert np.abs(plain.depth - saved).max() > 1e-3 and len(plain.lines) == 2  # its own computation; no GT, no scores


def test_interpolation_is_eval_runs_baseline_at_the_input_size(demo):
    r = demo.run(SAMPLE / "image.png", SAMPLE / "sparse.npy", method="interpolation")
    np.testing.assert_array_equal(r.depth, barycentric_interpolate(np.load(SAMPLE / "sparse.npy"), strict=True))
    assert not r.compiled and "0 outside the points' hull" in r.lines[1]


def test_points_are_sampled_uniformly_among_valid_gt_pixels_with_a_seed(demo):
    gt = np.load(SAMPLE / "gt.npy")
    gt[:, :32] = 0  # only the right half is valid
    points = sample_points(gt, 50, seed=3)
    chosen = points > 0
    assert chosen.sum() == 50 and not chosen[:, :32].any() and np.array_equal(points[chosen], gt[chosen])
    assert np.array_equal(sample_points(gt, 50, seed=3), points) and not np.array_equal(sample_points(gt, 50, seed=4), points)
    counts = np.zeros(4)
    small = np.array([[0.0, 1.0, 2.0], [3.0, 0.0, 4.0]])
    for seed in range(2000):  # one point of four valid pixels: each about 500 times (binomial sd 19)
        counts[[1, 2, 3, 4].index(int(sample_points(small, 1, seed).max()))] += 1
    assert np.all(np.abs(counts - 500) < 100), counts
    with pytest.raises(InputError, match="GT has 2048 valid"):
        sample_points(gt, 3000)
    r = demo.run(SAMPLE / "image.png", gt=SAMPLE / "gt.npy", method="interpolation", points=200, seed=1)
    assert (r.sparse > 0).sum() == 200 and "200 points sampled from gt.npy (seed 1)" in r.lines[1]


def _write_bad_inputs(folder: Path) -> dict[str, tuple[Path, Path, Path | None]]:
    """Each bad case: (image, sparse, gt) files as a user would upload them."""
    folder.mkdir()
    image, sparse = SAMPLE / "image.png", SAMPLE / "sparse.npy"
    np.save(folder / "wrong_size.npy", np.ones((20, 28), np.float32))
    np.save(folder / "three_d.npy", np.ones((64, 64, 2), np.float32))
    (folder / "text.npy").write_text("depth,1.0\n")
    one = np.zeros((64, 64), np.float32)
    one[3, 4] = 2.0
    np.save(folder / "one_point.npy", one)
    (folder / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n not an image")
    np.save(folder / "gt_small.npy", np.ones((8, 8), np.float32))
    return {"wrong size": (image, folder / "wrong_size.npy", None), "3-D": (image, folder / "three_d.npy", None),
            "not npy": (image, folder / "text.npy", None), "too few points": (image, folder / "one_point.npy", None),
            "corrupt image": (folder / "broken.png", sparse, None), "GT size": (image, sparse, folder / "gt_small.npy")}


def test_bad_inputs_are_the_inference_clis_named_errors(demo, ckpt, tmp_path, capsys):
    """For each bad file, the demo's message is ``ssd_jax.infer``'s line for the same files: the CLI
    prefixes the image's path, the demo the name of the file at fault, and names files, not paths."""
    from ssd_jax import infer

    for case, (image, sparse, gt) in _write_bad_inputs(tmp_path / "bad").items():
        with pytest.raises(InputError) as e:
            demo.run(image, sparse, gt)
        argv = ["--checkpoint", str(ckpt), "--image", str(image), "--sparse", str(sparse), "--out", str(tmp_path / "d.npy"),
                *(["--gt", str(gt)] if gt else [])]
        assert infer.main(argv) == 2, case
        line = capsys.readouterr().err.strip().splitlines()[-1]
        at_fault = gt or (image if case == "corrupt image" else sparse)
        cli = line.removeprefix(f"error: {image}: ")
        for path in (image, sparse, gt):
            cli = cli.replace(str(path), path.name) if path else cli
        assert str(e.value) == f"{at_fault.name}: {cli}", case
    with pytest.raises(InputError, match="^no sparse depth: upload its .npy"):
        demo.run(SAMPLE / "image.png")
    two = np.zeros((64, 64), np.float32)
    two[3, 4] = two[9, 9] = 2.0
    np.save(tmp_path / "two_points.npy", two)
    with pytest.raises(InputError, match=r"^two_points.npy: 2 sparse point\(s\): at least 3 non-collinear"):
        demo.run(SAMPLE / "image.png", tmp_path / "two_points.npy", method="interpolation")
    with pytest.raises(InputError, match="^gt.npy: sparse depth has 1 valid point"):
        demo.run(SAMPLE / "image.png", gt=SAMPLE / "gt.npy", points=1)


def test_the_pipelines_warnings_are_shown_with_the_result(demo, tmp_path):
    sparse = np.load(SAMPLE / "sparse.npy")
    sparse[0, :3] = [np.nan, -1.0, np.inf]
    np.save(tmp_path / "odd.npy", sparse)
    r = demo.run(SAMPLE / "image.png", tmp_path / "odd.npy", method="interpolation")
    assert r.warnings == ["sparse depth: 2 NaN/inf and 1 negative value(s) treated as missing"]
    assert "<p>warning: sparse depth: 2 NaN/inf and 1 negative value(s) treated as missing</p>" in r.html()


def test_a_checkpoint_without_a_plain_decoder_offers_no_e2e_ls(tmp_path):
    params, config = tiny_model()
    trained = save_checkpoint(tmp_path / "trained", params, config, decoder_is_vae=False)
    assert Demo.from_checkpoint(trained, tmp_path).methods == ["ssd", "interpolation"]


@pytest.mark.cli
def test_the_module_loads_without_gradio_and_says_how_to_install_it():
    code = ("import sys; import ssd_jax, ssd_jax.demo; assert 'gradio' not in sys.modules, 'gradio imported'; "
            "sys.modules['gradio'] = None; sys.exit(ssd_jax.demo.main(['--checkpoint', 'ckpt']))")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and r.stderr == "error: the demo needs gradio: pip install -e '.[demo]'\n", r.stderr


def test_a_bad_checkpoint_is_the_inference_clis_line(ckpt, tmp_path, capsys, monkeypatch):
    from ssd_jax import infer

    monkeypatch.setattr(demo_module, "_gradio_missing", lambda: False)  # the check this test is not about
    monkeypatch.setenv("GRADIO_TEMP_DIR", str(tmp_path / "gradio"))
    monkeypatch.setenv("GRADIO_ANALYTICS_ENABLED", "False")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "meta").mkdir()
    for bad in (tmp_path / "missing", tmp_path / "junk"):
        assert demo_module.main(["--checkpoint", str(bad), "--port", str(_free_port())]) == 2
        line = capsys.readouterr().err
        assert infer.main(["--checkpoint", str(bad), "--image", str(SAMPLE / "image.png"), "--sparse",
                           str(SAMPLE / "sparse.npy"), "--out", str(tmp_path / "d.npy")]) == 2
        assert line == capsys.readouterr().err and line.startswith("error: ") and line.count("\n") == 1, line
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    with taken:
        assert demo_module.main(["--checkpoint", str(ckpt), "--port", str(taken.getsockname()[1])]) == 2
    assert capsys.readouterr().err.endswith("Address already in use (choose another --port or --host)\n")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --------------------------------------------------------------------------------------------
# The page in a real browser.


def _playwright():
    """playwright's sync API and Chromium's path; a clear failure (never a skip) where either is missing."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail("the browser test needs playwright: pip install -e '.[demo]' playwright (never `playwright install`: "
                    "it drives Debian's chromium)")
    if not (os.access(CHROMIUM, os.X_OK) and shutil.which("chromedriver")):
        pytest.fail(f"the browser test needs Debian's Chromium at {CHROMIUM}: apt-get install -y chromium chromium-driver")
    return sync_playwright


def _start_demo(ckpt: Path, port: int, folder: Path) -> tuple[subprocess.Popen, Path]:
    """The demo as a user starts it, in its own process; returns it and its results folder once it serves."""
    out, err = open(folder / "demo.out", "w"), open(folder / "demo.err", "w")
    env = {k: v for k, v in os.environ.items() if k != "GRADIO_TEMP_DIR"}
    # XLA's own CPU flags, as this process runs with: the YNNPACK convolutions the CLIs choose round
    # differently (2e-5 m at 5 m on the 64x64 sample), and the depth is compared with this process's.
    env["SSD_JAX_DEFAULT_XLA_FLAGS"] = "1"
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    # From the checkpoint's folder, as a user names one: the page (and the docs' screenshot) shows `ckpt`.
    proc = subprocess.Popen([sys.executable, "-m", "ssd_jax.demo", "--checkpoint", ckpt.name, "--port", str(port)],
                            cwd=ckpt.parent, stdout=out, stderr=err, env=env, stdin=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        line = re.search(r"results in (\S+) \(removed at exit\); open (\S+)", (folder / "demo.out").read_text())
        if line:
            assert line.group(2) == f"http://127.0.0.1:{port}", line.group(0)
            return proc, Path(line.group(1))
        if proc.poll() is not None:
            pytest.fail(f"the demo exited with {proc.returncode}: {(folder / 'demo.err').read_text()[-3000:]}")
        time.sleep(0.2)
    proc.kill()
    pytest.fail(f"the demo did not serve within 120 s: {(folder / 'demo.err').read_text()[-3000:]}")


def _upload(page, elem_id: str, path: Path) -> None:
    """``path`` into the file box ``elem_id`` as a user drops it there (clearing what it held)."""
    box = page.locator(f"#{elem_id}")
    clear = box.locator("button[aria-label=Clear]")
    if clear.count():
        clear.click()
    box.locator("input[type=file]").set_input_files(str(path))
    box.get_by_text(path.stem, exact=True).wait_for(timeout=30_000)  # uploaded: its name is shown


def _run(page) -> str:
    """Click run; the result's or the error's text once they change (each run here changes them)."""
    texts = ("() => ['#result-text p', '#error-text p'].map(s => Array.from(document.querySelectorAll(s), p => p.innerText)"
             ".join('\\n'))")
    before = page.evaluate(texts)
    page.click("#run-button")
    page.wait_for_function(f"before => JSON.stringify(({texts})()) !== JSON.stringify(before)", arg=before, timeout=90_000)
    result, error = page.evaluate(texts)
    return result.strip() or error.strip()


def _result_image_size(page) -> tuple[int, int]:
    page.wait_for_function("() => { const i = document.querySelector('#depth-output img'); "
                           "return i && i.complete && i.naturalWidth > 0; }", timeout=30_000)
    return tuple(page.eval_on_selector("#depth-output img", "i => [i.naturalWidth, i.naturalHeight]"))


@pytest.mark.browser
@pytest.mark.cli
def test_the_page_in_a_real_browser(ckpt, tmp_path):
    sync_playwright = _playwright()
    port = _free_port()
    proc, results = _start_demo(ckpt, port, tmp_path)
    direct = Pipeline.from_checkpoint(ckpt)(SAMPLE / "image.png", SAMPLE / "sparse.npy")  # while the demo starts
    bad = tmp_path / "wrong_size.npy"
    np.save(bad, np.ones((20, 28), np.float32))
    shot = Path(os.environ.get("SSD_JAX_DEMO_SCREENSHOT") or tmp_path / "demo.png")
    outside: list[str] = []
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch_persistent_context(tmp_path / "profile", executable_path=CHROMIUM, args=CHROMIUM_ARGS,
                                                           accept_downloads=True, viewport={"width": 1280, "height": 900})
            page = browser.new_page()
            page.on("request", lambda r: outside.append(r.url) if not r.url.startswith((f"http://127.0.0.1:{port}/",
                                                                                        "data:", "blob:")) else None)
            page.goto(f"http://127.0.0.1:{port}/", wait_until="networkidle")
            page.locator("#method input[type=radio]").last.wait_for(timeout=30_000)  # the page has rendered
            assert page.locator("#method input[type=radio]").evaluate_all("r => r.map(x => x.value)") == \
                ["ssd", "e2e-ls", "interpolation"]

            # Upload the sample's image and points, run ssd, download the depth.
            _upload(page, "image-input", SAMPLE / "image.png")
            _upload(page, "sparse-input", SAMPLE / "sparse.npy")
            text = _run(page)
            assert re.search(r"^time \d+\.\d\d s, including compilation$", text, re.M), text
            assert "Marigold-SSD (ssd) on image.png, 64x64, 41 points from sparse.npy" in text, text
            assert min(_result_image_size(page)) > 64
            with page.expect_download() as download:
                page.click("#depth-download a[download]")
            assert download.value.suggested_filename == "image_depth.npy"
            download.value.save_as(tmp_path / "downloaded.npy")
            got = np.load(tmp_path / "downloaded.npy")
            assert got.dtype == np.float32 and got.shape == (64, 64) and np.all(np.isfinite(got))
            np.testing.assert_allclose(got, direct, atol=1e-5)

            # A sparse map of another size: the named error, and no result left on the page.
            _upload(page, "sparse-input", bad)
            assert _run(page) == ("error: wrong_size.npy: sparse depth is 28x20 but the image is 64x64: they must have "
                                  "the same size")
            assert page.locator("#depth-output img").count() == 0 and page.locator("#depth-download a[download]").count() == 0

            # The shipped sample by its button, 200 points sampled from its GT, the interpolation baseline.
            page.click("#sample-button")
            page.locator("#gt-input").get_by_text("gt", exact=True).wait_for(timeout=30_000)
            page.locator("#source").get_by_text("N points sampled from the GT").click()
            page.locator("#points input[type=number]").fill("200")
            page.locator("#points input[type=number]").press("Enter")
            page.locator("#method").get_by_text("interpolation", exact=True).click()
            text = _run(page)
            assert "barycentric interpolation (interpolation) on image.png, 64x64, 200 points sampled from gt.npy (seed 0)" \
                in text, text
            assert re.search(r"against GT gt\.npy \(\d+\.\d\d\.\.\d+\.\d\d m\): MAE \d+\.\d{3} m, RMSE \d+\.\d{3} m", text), text
            assert page.locator("#error-text p").count() == 0
            _result_image_size(page)
            page.wait_for_load_state("networkidle")
            shot.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(shot), full_page=True)
            browser.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            code = proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = None
    assert not outside, outside  # nothing but the demo's own address: no fonts, analytics or CDN
    assert code == 0 and not results.exists(), (code, (tmp_path / "demo.err").read_text()[-3000:])
    picture = np.asarray(Image.open(shot).convert("RGB"), np.float64)
    assert Image.open(shot).format == "PNG" and picture.shape[0] > 600 and picture.shape[1] == 1280
    assert picture.std() > 20 and len(np.unique(picture.reshape(-1, 3), axis=0)) > 500  # a page, not a blank one
