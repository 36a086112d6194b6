"""The verify command end to end on tiny random-weight models written by diffusers."""

import pytest

from convert.verify import main

pytestmark = pytest.mark.cli


def test_verify_make_random_tiny(tmp_path, capsys):
    assert main(["--make-random", str(tmp_path), "--tiny", "--size", "32x48"]) == 0
    out = capsys.readouterr().out
    assert "PASS" in out and "UNet2DConditionModel" in out and "AutoencoderKL" in out
    assert (tmp_path / "unet" / "config.json").is_file()
    # A second check of the written folder, as a user would run it.
    assert main(["--src", str(tmp_path / "unet"), "--size", "32x32"]) == 0


def test_verify_rejects_a_non_model_folder(tmp_path):
    import pytest

    with pytest.raises(SystemExit, match="neither a diffusers model folder"):
        main(["--src", str(tmp_path)])
