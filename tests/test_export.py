"""The exported forward (``python -m ssd_jax.export``) and its loader (``ssd_jax.serving``): written
by the CLI in a real process for CPU, CUDA and TPU, loaded by a process that imports neither Flax
nor ssd-jax's model code, equal to the Pipeline, and refused with a named error where it cannot run."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_core import sample, tiny_model

from ssd_jax import serving
from ssd_jax.checkpoint import save_checkpoint
from ssd_jax.pipeline import Pipeline

pytestmark = pytest.mark.core
ROOT = Path(__file__).resolve().parents[1]
H, W, RESOLUTION = 20, 28, 40
PARITY = 1e-6  # of the depth's magnitude: max |artefact - Pipeline| <= PARITY * max |depth|

LOADER = """
import sys
import numpy as np
from ssd_jax import serving
forward = serving.load(sys.argv[1])
data = np.load(sys.argv[2])
np.save(sys.argv[3], forward(data["images"], data["sparse"]))
np.save(sys.argv[4], forward(data["images"][:1], data["sparse"][:1]))
heavy = sorted(m for m in sys.modules if m.split(".")[0] in ("flax", "optax", "orbax", "torch")
               or m.startswith(("ssd_jax.model", "ssd_jax.pipeline", "ssd_jax.checkpoint", "ssd_jax.methods")))
print("imported:", ",".join(heavy) or "none")
print("ssd_jax modules:", ",".join(sorted(m for m in sys.modules if m.startswith("ssd_jax"))))
"""


def batch():
    """Three samples of one size; the last has NaN, inf and negative points (treated as missing)."""
    images, sparse = zip(*(sample(H, W, seed) for seed in range(3)))
    images, sparse = np.stack(images), np.stack(sparse)
    sparse[2, 0, :3] = [np.nan, np.inf, -1.0]
    return images, sparse


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """(checkpoint, artefact folder, the export command's stdout) for CPU, CUDA and TPU."""
    root = tmp_path_factory.mktemp("export")
    params, config = tiny_model()
    ckpt = save_checkpoint(root / "ckpt", params, config, decoder_is_vae=True)
    r = subprocess.run([sys.executable, "-m", "ssd_jax.export", "--checkpoint", str(ckpt), "--out", str(root / "art"),
                        "--size", f"{W}x{H}", "--platforms", "cpu,cuda,tpu", "--processing-resolution", str(RESOLUTION)],
                       capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr
    return ckpt, root / "art", r.stdout


def test_the_artefact_lists_its_files_platforms_and_versions(exported):
    _, art, out = exported
    assert sorted(p.name for p in art.iterdir()) == ["artefact.json", "forward.jaxexport", "weights.safetensors"]
    assert "platforms cpu, cuda, tpu; input 28x20, any batch; processed at 40x28" in out
    assert "only cpu can run here" in out
    info = json.loads((art / "artefact.json").read_text())
    assert info["platforms"] == ["cpu", "cuda", "tpu"] and info["conv_algorithm"] == "direct"
    assert info["input_size"] == {"height": H, "width": W} and info["processing_size"] == {"height": 28, "width": 40}
    assert info["config"]["vae"]["block_out_channels"] == [8, 16, 16]
    import jax

    import ssd_jax
    assert info["jax_version"] == jax.__version__ and info["ssd_jax_version"] == ssd_jax.__version__
    stored = serving.read_safetensors(art / "weights.safetensors")  # the numpy reader against safetensors' writer
    from safetensors.numpy import load_file
    reference = load_file(str(art / "weights.safetensors"))
    assert sorted(stored) == sorted(reference) == sorted(info["weights"])
    assert all(np.array_equal(stored[k], reference[k]) for k in stored)


def test_a_process_without_flax_runs_it_as_the_pipeline_does(exported, tmp_path):
    ckpt, art, _ = exported
    images, sparse = batch()
    np.savez(tmp_path / "in.npz", images=images, sparse=sparse)
    r = subprocess.run([sys.executable, "-c", LOADER, str(art), str(tmp_path / "in.npz"), str(tmp_path / "b3.npy"),
                        str(tmp_path / "b1.npy")], capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "imported: none" in r.stdout, r.stdout
    assert "ssd_jax modules: ssd_jax,ssd_jax.serving\n" in r.stdout, r.stdout
    pipe = Pipeline.from_checkpoint(ckpt, processing_resolution=RESOLUTION, conv_algorithm="direct")
    reference = np.stack([pipe(i, s) for i, s in zip(images, sparse)])
    for got in (np.load(tmp_path / "b3.npy"), np.load(tmp_path / "b1.npy")):
        assert got.dtype == np.float32 and got.shape == (len(got), H, W)
        want = reference[: len(got)]
        assert np.abs(got - want).max() <= PARITY * np.abs(want).max()


def test_bad_inputs_are_named(exported):
    forward = serving.load(exported[1])
    images, sparse = batch()
    with pytest.raises(serving.ArtefactError, match=r"images must be uint8 \[B, 20, 28, 3\] .*got uint8 \[3, 20, 20, 3\]"):
        forward(images[:, :, :20], sparse[:, :, :20])
    with pytest.raises(serving.ArtefactError, match=r"images must be uint8 .* got float32"):
        forward(images.astype(np.float32), sparse)
    with pytest.raises(serving.ArtefactError, match=r"sparse must be numbers \[B, 20, 28\]"):
        forward(images, sparse[:2])
    few = sparse.copy()
    few[1] = 0
    few[1, 3, 4] = 2.0
    with pytest.raises(serving.ArtefactError, match="sample 1 has 1 valid point"):
        forward(images, few)
    with pytest.raises(serving.ArtefactError, match="the batch is empty"):
        forward(images[:0], sparse[:0])
    depth, relative, degenerate = forward.predict(images[0], sparse[0])  # one sample without its batch axis
    assert depth.shape == relative.shape == (H, W) and not degenerate and np.abs(relative).max() <= 1


def test_an_artefact_this_jax_cannot_run_is_refused_by_name(exported, tmp_path, monkeypatch):
    from jax import export as jax_export

    art = tmp_path / "art"
    shutil.copytree(exported[1], art)
    info = json.loads((art / "artefact.json").read_text())
    version = info["calling_convention_version"]
    monkeypatch.setattr(jax_export, "maximum_supported_calling_convention_version", version - 1)
    with pytest.raises(serving.ArtefactError, match=rf"exported by jax {info['jax_version']} \(calling convention "
                                                    rf"{version}\); this jax .* reads conventions"):
        serving.load(art)
    monkeypatch.undo()
    (art / "forward.jaxexport").write_bytes(b"\0" * 64)
    with pytest.raises(serving.ArtefactError, match="forward.jaxexport cannot be read by jax"):
        serving.load(art)
    (art / "artefact.json").write_text(json.dumps({**info, "platforms": ["tpu"]}))
    with pytest.raises(serving.ArtefactError, match="lowered for tpu, not for this machine's cpu: export it with "
                                                    "--platforms cpu"):
        serving.load(art)
    (art / "artefact.json").write_text(json.dumps({k: v for k, v in info.items() if k != "weights"}))
    with pytest.raises(serving.ArtefactError, match="lacks the artefact's platforms or weight names"):
        serving.load(art)
    (art / "weights.safetensors").unlink()
    with pytest.raises(serving.ArtefactError, match="weights.safetensors missing"):
        serving.load(art)


def test_a_damaged_weights_file_is_named(exported, tmp_path):
    art = tmp_path / "art"
    shutil.copytree(exported[1], art)
    data = (art / "weights.safetensors").read_bytes()
    (art / "weights.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(serving.ArtefactError, match="weights.safetensors is not a readable safetensors file"):
        serving.load(art)


def test_the_command_keeps_what_it_did_not_write(exported, tmp_path):
    ckpt, _, _ = exported
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")

    def run(*extra):
        return subprocess.run([sys.executable, "-m", "ssd_jax.export", "--checkpoint", str(ckpt), "--out", str(out),
                               "--size", "16x16", "--processing-resolution", "16", *extra],
                              capture_output=True, text=True, cwd=ROOT, timeout=600)

    r = run()
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        f"error: {out} exists and is not empty; pass --force to replace the artefact's files in it"]
    r = run("--force", "--dtype", "bfloat16")
    assert r.returncode == 0, r.stderr
    assert (out / "notes.txt").read_text() == "mine"
    info = json.loads((out / "artefact.json").read_text())
    assert info["dtype"] == "bfloat16" and info["platforms"] == ["cpu"] and info["conv_algorithm"] == "auto"
    images, sparse = (a[None] for a in sample(16, 16, 5))
    fp32 = Pipeline.from_checkpoint(ckpt, processing_resolution=16)(images[0], sparse[0])
    assert np.abs(serving.load(out)(images, sparse)[0] - fp32).max() < 0.05 * np.ptp(fp32) + 1e-3  # bf16 compute
    r = subprocess.run([sys.executable, "-m", "ssd_jax.export", "--checkpoint", str(tmp_path / "nothing"), "--out",
                        str(tmp_path / "x"), "--size", "16x16"], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "nothing" in r.stderr
    assert not (tmp_path / "x").exists()
