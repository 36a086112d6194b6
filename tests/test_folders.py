"""Replacing outputs: only what the program writes, and never without one whole copy."""

import json
import os

import numpy as np
import pytest

from ssd_jax.runtime.folders import _backup_path, publish_folder, recover, staging_path


def _tree(root, files):
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)


def _read(root):
    return {str(p.relative_to(root)): p.read_text() for p in sorted(root.rglob("*")) if p.is_file()}


def test_publish_replaces_only_its_own_entries(tmp_path):
    out = tmp_path / "out"
    _tree(out, {"vae/w.bin": "old", "notes.txt": "the user's", "mine/a.txt": "the user's too"})
    _tree(tmp_path / ".out.old", {"backup.txt": "the user's own backup"})  # not taken for an interrupted publish
    new = staging_path(out)
    _tree(new, {"vae/w.bin": "new", "unet/w.bin": "new"})
    publish_folder(new, out)
    assert _read(out) == {"mine/a.txt": "the user's too", "notes.txt": "the user's", "unet/w.bin": "new",
                          "vae/w.bin": "new"}
    assert not new.exists() and not _backup_path(out).exists()
    assert _read(tmp_path / ".out.old") == {"backup.txt": "the user's own backup"}


def test_a_kill_at_any_point_of_a_publish_is_recovered(tmp_path):
    out = tmp_path / "out"
    # Killed after the old copy was moved aside, before the new one was moved in: the old comes back.
    _tree(_backup_path(out), {"vae/w.bin": "old", "notes.txt": "the user's"})
    recover(out)
    assert _read(out) == {"notes.txt": "the user's", "vae/w.bin": "old"}
    # Killed after the new copy was moved in, before the user's files were moved back.
    os.rename(out, _backup_path(out))
    _tree(out, {"vae/w.bin": "new"})
    recover(out)
    assert _read(out) == {"notes.txt": "the user's", "vae/w.bin": "new"} and not _backup_path(out).exists()


def test_checkpoint_and_export_with_force_keep_the_users_files(tmp_path):
    from convert.make_random import make_random_pipeline
    from convert.pipeline_folder import export_pipeline, import_pipeline
    from ssd_jax.checkpoint import load_checkpoint

    make_random_pipeline(tmp_path / "src", tiny=True, text_encoder=False, seed=3)
    emb = tmp_path / "src" / "text_embedding.npy"
    ckpt = tmp_path / "ckpt"
    import_pipeline(tmp_path / "src", ckpt, emb)
    (ckpt / "README.txt").write_text("the user's")
    with pytest.raises(FileExistsError):
        import_pipeline(tmp_path / "src", ckpt, emb)
    import_pipeline(tmp_path / "src", ckpt, emb, overwrite=True)
    assert (ckpt / "README.txt").read_text() == "the user's"
    params, config = load_checkpoint(ckpt)
    # NaN params (a diverged fine-tune) are refused before anything is written.
    from ssd_jax.checkpoint import CheckpointError, save_checkpoint

    bad = {**params, "text_embedding": np.where(np.arange(params["text_embedding"].size).reshape(
        params["text_embedding"].shape) == 3, np.nan, params["text_embedding"])}
    with pytest.raises(CheckpointError, match=r"1 param array\(s\) hold NaN or inf, e.g. \['text_embedding'\]"):
        save_checkpoint(tmp_path / "nan_ckpt", bad, config)
    assert not (tmp_path / "nan_ckpt").exists()

    folder = tmp_path / "export"
    _tree(folder, {"notes.txt": "the user's", "vae/config.json": json.dumps({"stale": True})})
    with pytest.raises(FileExistsError, match="only what the export writes is replaced"):
        export_pipeline(ckpt, folder)
    (tmp_path / "a_file").write_text("the user's")
    with pytest.raises(FileExistsError, match="is a file, not a folder"):
        export_pipeline(ckpt, tmp_path / "a_file", overwrite=True)
    assert (tmp_path / "a_file").read_text() == "the user's"
    export_pipeline(ckpt, folder, overwrite=True)
    assert (folder / "notes.txt").read_text() == "the user's"
    assert "stale" not in json.loads((folder / "vae" / "config.json").read_text())
    np.testing.assert_array_equal(np.load(folder / "text_embedding.npy"), params["text_embedding"])
    assert not list(tmp_path.glob(".*"))


def test_on_several_hosts_only_the_first_replaces_a_checkpoint(tmp_path, monkeypatch):
    """Two hosts saving one checkpoint into a shared folder, played in turn: process 1 writes its
    part into the staging copy and waits at the barriers; only process 0 moves the copy into place."""
    from convert.make_random import make_random_pipeline
    from convert.pipeline_folder import import_pipeline
    from ssd_jax.checkpoint import load_checkpoint, save_checkpoint
    from ssd_jax.runtime import hosts

    make_random_pipeline(tmp_path / "src", tiny=True, text_encoder=False, seed=3)
    ckpt = tmp_path / "ckpt"
    import_pipeline(tmp_path / "src", ckpt, tmp_path / "src" / "text_embedding.npy")
    old, config = load_checkpoint(ckpt)
    new = {**old, "text_embedding": old["text_embedding"] + 1}
    barriers = []
    monkeypatch.setattr(hosts, "barrier", barriers.append)
    monkeypatch.setattr(hosts, "is_primary", lambda: False)
    save_checkpoint(ckpt, new, config, overwrite=True)
    assert barriers == [f"recover {ckpt}", f"publish {ckpt}"]
    np.testing.assert_array_equal(load_checkpoint(ckpt)[0]["text_embedding"], old["text_embedding"])  # untouched
    assert staging_path(ckpt).is_dir()  # its part, for process 0 to publish
    monkeypatch.setattr(hosts, "is_primary", lambda: True)
    save_checkpoint(ckpt, new, config, overwrite=True)
    np.testing.assert_array_equal(load_checkpoint(ckpt)[0]["text_embedding"], new["text_embedding"])
    assert not staging_path(ckpt).exists() and not _backup_path(ckpt).exists()
