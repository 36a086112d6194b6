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


CLIS = ["ssd_jax.infer", "convert.__main__", "convert.verify", "convert.verify_variants", "convert.make_random",
        "train.run", "train.ablation", "train.data.check", "eval.prepare", "eval.run", "eval.report", "speed.timing",
        "speed.variants"]


@pytest.mark.parametrize("name", CLIS)
def test_every_option_says_what_it_does_and_its_default(name):
    import argparse
    import importlib

    parser = importlib.import_module(name).build_parser()
    problems = []
    for a in parser._actions:
        if isinstance(a, argparse._HelpAction) or a.help == argparse.SUPPRESS:
            continue
        opt = "/".join(a.option_strings) or a.dest
        if not a.help:
            problems.append(f"{opt}: no help")
        elif a.default not in (None, False, [], argparse.SUPPRESS) and not a.required and "default" not in a.help:
            problems.append(f"{opt}: its default {a.default!r} is not in the help")
    assert not problems, problems
