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


HELP_ONLY = ["convert.verify_marigold", "convert.verify_diffusers_marigold", "speed.dc_parts"]  # parsers built in main


def _without_cpu_settings() -> dict:
    """This environment as a user's shell has it: none of the settings the tools re-run for."""
    import os

    from ssd_jax.runtime import host_malloc, xla_cpu_flags

    drop = ("GLIBC_TUNABLES", host_malloc.OPT_OUT, xla_cpu_flags.OPT_OUT)
    return {k: v for k, v in os.environ.items() if k not in drop}


@pytest.mark.parametrize("name", CLIS + HELP_ONLY)
def test_every_help_names_verbose_and_no_internal_file(name, capsys):
    import importlib

    with pytest.raises(SystemExit) as e:
        importlib.import_module(name).main(["--help"])
    text = capsys.readouterr().out
    assert e.value.code == 0 and "--verbose" in text  # every tool has it
    assert "``" not in text and ".py" not in text.replace("python -m", ""), text  # no internal references


@pytest.mark.parametrize("name", ["ssd_jax.infer", "train.run", "eval.run"])
def test_help_answers_at_once_without_a_rerun(name):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", name, "--help"], capture_output=True, text=True,
                       env=_without_cpu_settings(), timeout=120)
    assert r.returncode == 0 and "usage:" in r.stdout
    assert "ssd-jax:" not in r.stderr, r.stderr  # no "restarting" line: --help re-runs nothing


def test_a_refused_command_line_answers_before_any_rerun_or_jax_start(tmp_path):
    import subprocess
    import sys

    import numpy as np
    from PIL import Image

    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(tmp_path / "img.png")
    np.save(tmp_path / "sparse.npy", np.ones((8, 8), np.float32))
    (tmp_path / "depth.npy").write_bytes(b"the user's")
    (tmp_path / "ckpt").mkdir()
    (tmp_path / "workdir").mkdir()
    (tmp_path / "workdir" / "notes.txt").write_text("mine")
    commands = {"ssd_jax.infer": ["--checkpoint", "ckpt", "--image", "img.png", "--sparse", "sparse.npy", "--out", "depth.npy"],
                "train.run": ["--workdir", "workdir"]}
    for name, args in commands.items():
        probe = (f"import runpy, sys; sys.argv = ['{name}', *{args!r}]\n"
                 f"try:\n    runpy.run_module('{name}', run_name='__main__')\n"
                 f"finally:\n    from jax._src import xla_bridge\n    print('backends', len(xla_bridge._backends))")
        r = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, capture_output=True, text=True,
                           env=_without_cpu_settings(), timeout=120)
        assert r.returncode == 2, r.stderr
        assert "pass --force" in r.stderr and "restarting" not in r.stderr and "ssd-jax:" not in r.stderr, r.stderr
        assert "backends 0" in r.stdout  # answered before JAX started a backend
    assert (tmp_path / "depth.npy").read_bytes() == b"the user's"
